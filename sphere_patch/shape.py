"""The ``spherepatch`` Mitsuba shape: a mesh file turned into smooth patches.

Mitsuba 3.9.1 cannot take a shape whose intersection is defined in Python, but it can take a
Python subclass of ``mi.Mesh``. So the shape *is* a mesh, of no area: the eight corners of the
box around its bounding prisms (:mod:`sphere_patch.hulls`), which give Mitsuba the shape's
bounds, and one degenerate triangle. The prisms themselves go to a Mitsuba scene of their own
(:func:`sphere_patch.intersect.hull_scene`, in a frame centred on the shapes when they lie far
from the origin), where Embree finds which patches a ray may meet, and the
``spherepatch_path`` integrator (:mod:`sphere_patch.integrator`) intersects the smooth
surface itself with the Newton kernel (:mod:`sphere_patch.intersect`).

Any other integrator sees nothing of the shape (no surface, no shadow), and ``mi.render``
warns, at render time, that the surface is invisible to that integrator. The mesh carries a
pass-through BSDF (``spherepatch_proxy``), so nothing of it is ever shaded as a surface.

Properties (XML or ``mi.load_dict``):

================ ========= =====================================================
filename         string    mesh file (any format trimesh reads)
to_world         transform placement in the scene (default: identity)
flip_normals     boolean   flip the surface's orientation (default: false)
normals          string    "file" (use the file's normals, else Gouraud) or "gouraud"
method           string    surface construction (default "paper")
crease_angle     float     degrees: sharper edges stay sharp and crack-free (default: none)
sharp_boundaries boolean   straight boundary curves, so touching meshes meet (default: false)
bsdf             BSDF      nested or referenced; required
================ ========= =====================================================
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np

from .errors import SpherePatchError

_WARNED = set()

WRONG_INTEGRATOR = ("sphere_patch: this scene has 'spherepatch' shapes, which only the "
                    "'spherepatch_path' integrator renders; {name} sees through them (they are "
                    "missing from the image). Use <integrator type=\"spherepatch_path\"/>.")


def check_integrator(scene, integrator=None):
    """Warn (once per integrator type) when a scene with ``spherepatch`` shapes is rendered by
    an integrator that cannot see them. Called by the ``mi.render`` wrapper installed by
    :func:`sphere_patch.plugins.install` (Dr.Jit traces every BSDF instance when it records a
    virtual call, so the proxy BSDF itself cannot tell whether a render really uses it)."""
    import mitsuba as mi

    integrator = integrator or scene.integrator()
    if integrator is None or type(integrator).__name__ == "SpherePatchPathIntegrator":
        return
    if not any(type(s).__name__ == "SpherePatchShape" for s in scene.shapes()):
        return
    name = integrator.class_().name() if hasattr(integrator, "class_") else type(integrator).__name__
    if name not in _WARNED:
        _WARNED.add(name)
        msg = WRONG_INTEGRATOR.format(name=f"the {name!r} integrator")
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
        mi.Log(mi.LogLevel.Warn, msg)


class SceneError(SpherePatchError, ValueError):
    """A ``spherepatch`` shape or the scene around it is misconfigured."""


def _transform_matrix(to_world):
    if to_world is None:
        return np.eye(4)
    m = np.array(to_world.matrix, dtype=np.float64)
    return m.reshape(4, 4)


def world_patch_mesh(filename, to_world=None, flip_normals=False, normals="file", method="paper",
                     crease_angle=None, sharp_boundaries=False):
    """Load ``filename`` and place it in world space: a :class:`~sphere_patch.PatchMesh` whose
    vertices and normals are transformed by ``to_world`` (so the patches are built on the
    placed mesh; the construction commutes with rigid motions and uniform scaling)."""
    from . import mesh as _mesh
    from .patchmesh import PatchMesh

    prep = _mesh.load(filename, normals=normals, crease_angle=crease_angle,
                      sharp_boundaries=sharp_boundaries)
    M = _transform_matrix(to_world)
    v = prep.vertices @ M[:3, :3].T + M[:3, 3]
    n = prep.normals @ np.linalg.inv(M[:3, :3])          # inverse transpose, row vectors
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    faces = prep.faces
    if np.linalg.det(M[:3, :3]) < 0:                      # mirroring flips the winding
        flip_normals = not flip_normals
    corner_uv = prep.corner_uv
    if flip_normals:
        # Reversing the winding flips the orientation of the surface (its normal is
        # cross(dr/db1, dr/db2)) while the vertex normals, which build it, stay.
        faces = faces[:, [0, 2, 1]]
        corner_uv = None if corner_uv is None else corner_uv[:, [0, 2, 1]]
    prep2 = dataclasses.replace(prep, vertices=v, faces=faces, normals=n, corner_uv=corner_uv)
    return PatchMesh(None, None, method=method, _prepared=prep2)


def _float32_out(x, towards):
    """``x`` (float64 array) rounded to float32 away from the box it bounds (towards
    ``towards``), so the float32 box still holds what the float64 one did."""
    x32 = x.astype(np.float32)
    inside = (x32 > x) if towards < 0 else (x32 < x)
    return np.where(inside, np.nextafter(x32, np.float32(towards)), x32)


def make_classes(mi):
    """The shape and proxy-BSDF classes for the current Mitsuba variant (Python subclasses bind
    to one variant's base classes)."""
    from .hulls import build_hulls
    from .intersect import local_frame_origin

    class ProxyBSDF(mi.BSDF):
        """Pass-through BSDF of the bounding prisms, seen only by integrators other than
        ``spherepatch_path``: rays go through (the render warns, see check_integrator)."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.m_flags = mi.BSDFFlags.Null | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            self.m_components = [self.m_flags]

        def sample(self, ctx, si, sample1, sample2, active=True):
            import drjit as dr

            bs = dr.zeros(mi.BSDFSample3f)
            bs.wo = -si.wi
            bs.pdf = mi.Float(1.0)
            bs.eta = mi.Float(1.0)
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.Null)
            bs.sampled_component = mi.UInt32(0)
            return bs, mi.Spectrum(1.0)

        def eval(self, ctx, si, wo, active=True):
            return mi.Spectrum(0.0)

        def pdf(self, ctx, si, wo, active=True):
            return mi.Float(0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return mi.Spectrum(0.0), mi.Float(0.0)

        def to_string(self):
            return "SpherePatchProxyBSDF[]"

    class SpherePatchShape(mi.Mesh):
        """See the module docstring."""

        def __init__(self, props):
            filename = props.get("filename", None)
            where = f"spherepatch{' ' + repr(props.id()) if props.id() else ''}"
            if not filename:
                raise SceneError(f"{where}: the 'filename' property is required")
            filename = str(filename)
            if not os.path.isabs(filename):
                resolver = mi.file_resolver()
                filename = str(resolver.resolve(filename))
            normals = str(props.get("normals", "file"))
            if normals not in ("file", "gouraud"):
                raise SceneError(f"{where}: normals must be 'file' or 'gouraud', got {normals!r}")
            method = str(props.get("method", "paper"))
            from .surface import CONSTRUCTIONS
            if method not in CONSTRUCTIONS:
                raise SceneError(f"{where}: unknown method {method!r}; choose from "
                                 f"{sorted(CONSTRUCTIONS)}")
            crease_angle = props.get("crease_angle", None)
            if crease_angle is not None:
                try:
                    crease_angle = float(crease_angle)
                except (TypeError, ValueError):
                    crease_angle = None
                if crease_angle is None or not 0.0 <= crease_angle <= 180.0:
                    raise SceneError(f"{where}: crease_angle must be a number of degrees in "
                                     f"[0, 180], got {props.get('crease_angle')!r}")
            sharp_boundaries = bool(props.get("sharp_boundaries", False))
            bsdf = None
            for name, obj in props.objects():
                if isinstance(obj, mi.Emitter):
                    raise SceneError(f"{where}: an emitter on a spherepatch shape is not "
                                     "supported (area lights on the smooth surface have no "
                                     "sampling routine yet); use a mesh or analytic emitter")
                if isinstance(obj, mi.BSDF):
                    bsdf = obj
            if bsdf is None:
                raise SceneError(f"{where}: a nested or referenced <bsdf> is required "
                                 f"({filename})")
            to_world = props.get("to_world", None)
            self.patch_mesh = world_patch_mesh(
                filename, to_world, bool(props.get("flip_normals", False)), normals, method,
                crease_angle, sharp_boundaries)
            # The prisms are built and traced in a frame centred on the shape when it lies
            # far from the origin (float32 spacing of its own size; intersect.PatchSet).
            self.hulls_origin = local_frame_origin(self.patch_mesh.vertices)
            self.hulls = build_hulls(self.patch_mesh.translated(-self.hulls_origin)
                                     if self.hulls_origin.any() else self.patch_mesh)
            self.user_bsdf = bsdf
            self.filename = filename
            for key in props.keys():
                props.mark_queried(key)

            inner = mi.Properties()
            inner["bsdf"] = mi.load_dict({"type": "spherepatch_proxy"})
            # What the world scene holds of the shape: the corners of its prisms' bounding
            # box, and one degenerate triangle that no ray meets. Mitsuba takes the shape's
            # bounds from them (emitters that cover the scene use those); our integrators
            # find the prisms in a scene of their own (intersect.hull_scene).
            lo = self.hulls.vertices.min(axis=0) + self.hulls_origin
            hi = self.hulls.vertices.max(axis=0) + self.hulls_origin
            lo, hi = _float32_out(lo, -np.inf), _float32_out(hi, np.inf)
            corners = np.array([[(lo, hi)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])
            super().__init__(f"spherepatch:{os.path.basename(filename)}", 8, 1, inner)
            params = mi.traverse(self)
            params["vertex_positions"] = mi.Float(corners.astype(np.float32).ravel())
            params["faces"] = mi.UInt32([0, 0, 0])
            params.update()

        def to_string(self):
            return (f"SpherePatchShape[filename={self.filename!r}, "
                    f"patches={self.patch_mesh.face_count}, method={self.patch_mesh.method}]")

    return SpherePatchShape, ProxyBSDF


def make_scalar_refusal(mi):
    """For scalar variants: a shape plugin that explains which variants work."""

    def refuse(props):
        raise SceneError(f"spherepatch: the Mitsuba variant {mi.variant()!r} is scalar; "
                         "sphere_patch needs a vectorized variant (llvm_ad_rgb, cuda_ad_rgb, ...):"
                         " call mi.set_variant('llvm_ad_rgb') before loading the scene")
    return refuse
