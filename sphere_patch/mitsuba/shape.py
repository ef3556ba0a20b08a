"""The ``spherepatch`` Mitsuba shape: a mesh file turned into smooth patches.

On the CPU variants, exact mode is a native Mitsuba shape (:mod:`sphere_patch.native`): the
``spherepatch`` plugin prepares the mesh here and returns a ``spherepatch_native`` shape
(C++), which every Mitsuba integrator traces. The properties are read and checked for both
routes in :mod:`sphere_patch.mitsuba.shape_props` (:func:`~.shape_props.shape_props`,
:func:`~.shape_props.read_control_mesh`); this module holds the Python shape of the other two:

*The Dr.Jit route* (CUDA variants, ``method="smooth"``, an area emitter on the surface,
``SPHERE_PATCH_NATIVE=0``). Mitsuba 3.9.1 cannot take a shape whose intersection is defined
in Python, but it can take a Python subclass of ``mi.Mesh``. So the shape *is* a mesh, of no
area: the eight corners of the box around its bounding prisms (:mod:`sphere_patch.trace.hulls`),
which give Mitsuba the shape's bounds, and one degenerate triangle. The prisms themselves go
to a Mitsuba scene of their own (:func:`sphere_patch.trace.patchset.hull_scene`, in a frame centred
on the shapes when they lie far from the origin), where Embree finds which patches a ray may
meet, and the ``spherepatch_path`` integrator (:mod:`sphere_patch.mitsuba.integrator`) intersects the
smooth surface itself with the Newton kernel (:mod:`sphere_patch.trace.intersect`). Mitsuba's
integrators see nothing of such a shape (no surface, no shadow), so a render through one is
refused when it starts (:func:`~sphere_patch.mitsuba.checks.check_integrator`). The stand-in mesh carries the user's BSDF
and media, which the query layer's interactions reach through ``si.shape``.

With ``mode="tessellated"`` the shape is instead an ordinary Mitsuba mesh of the smooth
surface (:func:`sphere_patch.mesh.tessellate.adaptive_levels`): within ``max_error`` of it
everywhere, exact surface normals as vertex normals, the file's UVs, the user's BSDF. Every
integrator, instancing and ``mi.traverse`` see it as any mesh, and ``spherepatch_path`` too.

Properties (XML or ``mi.load_dict``): :data:`sphere_patch.mitsuba.parameters.SHAPE`, whose
records :func:`~sphere_patch.mitsuba.shape_props.shape_props` reads and ``docs/plugins.md``
lists (generated from them).

A PLY file's vertex and face attributes (``vertex_color``, ..., as Mitsuba's ``ply`` names
and reads them, :func:`sphere_patch.mitsuba.loaders.ply_attributes`) become the tessellated mesh's
attributes (``has_attribute``, ``mesh_attribute`` textures), vertex ones interpolated onto its
vertices by their barycentrics in their patch; an exact-mode shape of such a file is refused
by name (its interactions are on no mesh that could hold them).

Properties are typed (:mod:`sphere_patch.mitsuba.properties`) and unread ones are reported by
Mitsuba as unreferenced, as for its own plugins. ``mi.traverse`` sees a native exact shape's
BSDF and media only (its geometry is baked in at load: docs/native.md), and a Dr.Jit-route
shape as a native mesh: ``bsdf``, ``to_world`` and the control mesh's ``vertex_positions``,
``vertex_normals`` and ``faces``; ``params.update()`` rebuilds the surface and bumps
``version``, which the integrator's cache checks. A tessellated shape is traversed as the
mesh it holds. Dr.Jit-route shapes in a ``shapegroup`` are refused at load
(:func:`~sphere_patch.mitsuba.checks.check_instancing`); native ones are instanced as Mitsuba's own shapes.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import SceneError
from ..mesh import prepare as _mesh
from ..trace.hulls import build_hulls
from ..trace.patchset import local_frame_origin
from . import loaders
from .checks import _record_built
from .shape_props import (_Held, _float32_out, placed_patch_mesh, read_control_mesh, shape_props,
                          tessellated_arrays)


def make_classes(mi):
    """The shape class for the current Mitsuba variant (Python subclasses bind to one
    variant's base classes)."""
    class SpherePatchShape(mi.Mesh):
        """See the module docstring."""

        def __init__(self, props, opts=None):
            opts = opts or shape_props(mi, props)
            where, filename, self.mode, error = opts.where, opts.filename, opts.mode, opts.error
            emitter, media = opts.emitter, opts.media
            self.user_bsdf = opts.bsdf
            self.filename = filename
            self.where = where
            # What a rebuild needs (parameters_changed): the file's arrays as read, before
            # welding, in the file's space (the control mesh mi.traverse exposes), and how
            # they were prepared and placed.
            if self.mode == "exact" and opts.shading != "true":
                raise SceneError(f"{where}: shading={opts.shading!r} on the shape applies to the "
                                 "native exact shape; this one takes the Dr.Jit route (the "
                                 "spherepatch_* integrators), whose shading is the "
                                 "integrator's own 'shading' property")
            self._prepare = opts.prepare
            self._flip = opts.flip_normals
            self._method = opts.method
            self._mend_tears = opts.mend_tears
            v, f, n, uv, attributes = read_control_mesh(mi, opts)
            # the control mesh in float64 as read (traverse shows it in float32): a rebuild
            # takes from the parameters only what was changed, so that a change of to_world
            # alone places the file's own vertices, as a fresh load does
            self._file_v, self._file_n, self._file_faces, self._file_uv = v, n, f, uv
            # (in a holder Dr.Jit does not look into: Dr.Jit traverses the attributes of
            # Python plugins for the JIT arrays a loop or call captures, and these arrays of
            # the control mesh's size would then be taken for loop state)
            self._control = _Held({
                "vertex_positions": mi.Float(np.asarray(v, np.float32).ravel()),
                "vertex_normals": mi.Float(np.asarray(n, np.float32).ravel()
                                           if n is not None else np.zeros(0, np.float32)),
                "to_world": mi.Transform4f(opts.to_world.tolist()),
                "faces": mi.UInt32(np.asarray(f, np.uint32).ravel())})
            #: bumped whenever the smooth surface is rebuilt, so that the integrator's cache
            #: of the scene's patches (keyed on it) is rebuilt too
            self.version = 0
            # traverse/parameters_changed act on the Mesh's own buffers: always for a
            # tessellated shape (it is the mesh it holds), else only while we write them
            self._native = self.mode == "tessellated"
            self.patch_mesh = self._placed(v, n)
            name = f"spherepatch:{os.path.basename(filename)}"
            if self.mode == "tessellated":
                self._init_tessellated(name, error, emitter, media, where, opts.face_normals,
                                       attributes)
            else:
                self._init_exact(name, emitter, media)
            if props.id():   # the scene's name for it (mi.traverse keys, references)
                self.set_id(props.id())

        def _placed(self, v, n):
            """The world-space :class:`PatchMesh` of the control mesh ``(v, n)`` (float64
            arrays in the file's space; ``n`` None: Gouraud normals), prepared as a fresh
            load of a file with those arrays would be."""
            if self._prepare["normals"] == "gouraud":
                n = None
            prep = _mesh.prepare(v, self._file_faces, n, self._file_uv, source=self.filename,
                                 normal_source="file" if n is not None else None,
                                 crease_angle=self._prepare["crease_angle"],
                                 sharp_boundaries=self._prepare["sharp_boundaries"])
            M = np.array(self._control["to_world"].matrix, np.float64).reshape(4, 4)
            return placed_patch_mesh(prep, M, self._flip, self._method, self._mend_tears)

        def _corners(self):
            """The corners of the box around the prisms, as float32 that still bound them."""
            lo = self.hulls.vertices.min(axis=0) + self.hulls_origin
            hi = self.hulls.vertices.max(axis=0) + self.hulls_origin
            lo, hi = _float32_out(lo, -np.inf), _float32_out(hi, np.inf)
            return np.array([[(lo, hi)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])

        def _build_hulls(self):
            # The prisms are built and traced in a frame centred on the shape when it lies
            # far from the origin (float32 spacing of its own size; patchset.PatchSet).
            self.hulls_origin = local_frame_origin(self.patch_mesh.vertices)
            self.hulls = build_hulls(self.patch_mesh.translated(-self.hulls_origin)
                                     if self.hulls_origin.any() else self.patch_mesh)

        def _init_exact(self, name, emitter, media):
            """The exact mode's world mesh: bounds only; the prisms in a scene of their own.
            It carries the user's BSDF, emitter and media, which the query layer's
            interactions (:mod:`sphere_patch.mitsuba.query`) reach through ``si.shape`` as on any
            mesh. The emitter is sampled on the smooth surface by the query layer; Mitsuba's
            own sampling of it would draw points of the degenerate triangle (NaN), which no
            integrator of ours calls and Mitsuba's are refused (:func:`check_integrator`)."""
            self._build_hulls()
            _record_built(self)
            inner = mi.Properties()
            inner["bsdf"] = self.user_bsdf
            if emitter is not None:
                inner["emitter"] = emitter
            for key, medium in media.items():
                inner[key] = medium
            # What the world scene holds of the shape: the corners of its prisms' bounding
            # box, and one degenerate triangle that no ray meets. Mitsuba takes the shape's
            # bounds from them (emitters that cover the scene use those); our integrators
            # find the prisms in a scene of their own (patchset.hull_scene).
            super().__init__(name, 8, 1, inner)
            self._set_buffers(vertex_positions=self._corners().astype(np.float32).ravel(),
                              faces=np.zeros(3, np.uint32))

        def _set_buffers(self, **arrays):
            """Write the Mesh's own buffers (Mitsuba's traverse of the mesh, not ours)."""
            self._native = True
            try:
                params = mi.traverse(self)
                for key, value in arrays.items():
                    params[key] = (mi.UInt32 if key == "faces" else mi.Float)(value)
                params.update()
            finally:
                self._native = self.mode == "tessellated"

        def _init_tessellated(self, name, error, emitter, media, where, face_normals=False,
                              attributes=None):
            """The tessellated mode's world mesh: the surface itself, with the user's BSDF
            (and emitter, and interior/exterior media). ``face_normals``: no vertex normals
            (flat shading, as Mitsuba's loaders). ``attributes``: the file's mesh attributes
            ({name: rows of the file's vertices or faces}, :func:`loaders.ply_attributes`),
            carried onto the tessellation (:func:`tessellated_arrays`)."""
            self.hulls = self.hulls_origin = None
            if attributes:
                pm = self.patch_mesh
                M = np.array(self._control["to_world"].matrix, np.float64).reshape(4, 4)
                file_world = self._file_v @ M[:3, :3].T + M[:3, 3]
                sources = loaders.corner_sources(pm.vertices[pm.faces],
                                                 file_world[self._file_faces])
                attributes = loaders.corner_attributes(attributes, self._file_faces, sources)
            v, n, uv, faces, self.tessellation, extra = tessellated_arrays(
                self.patch_mesh, *error, where, attributes=attributes)
            inner = mi.Properties()
            if face_normals:
                inner["face_normals"] = True
            inner["bsdf"] = self.user_bsdf
            if emitter is not None:
                inner["emitter"] = emitter
            for key, medium in media.items():
                inner[key] = medium
            super().__init__(name, len(v), len(faces), inner,
                             has_vertex_normals=not face_normals,
                             has_vertex_texcoords=uv is not None)
            arrays = {"vertex_positions": v.ravel(), "faces": faces.ravel()}
            if not face_normals:
                arrays["vertex_normals"] = n.ravel()
            if uv is not None:
                arrays["vertex_texcoords"] = uv.ravel()
            for key, values in extra.items():
                # (a list: nanobind takes one far faster than an array; the values follow)
                self.add_attribute(key, values.shape[1], [0.0] * values.size)
                arrays[key] = values.ravel()
            self._set_buffers(**arrays)

        def write_ply(self, filename):
            """Tessellated mode: the mesh, as Mitsuba writes any mesh. Exact mode: the control
            mesh as prepared and placed (welded, repaired, its normals), not the stand-in's
            placeholder buffers."""
            if self._native:
                return super().write_ply(filename)
            pm = self.patch_mesh
            faces = pm.faces[pm.valid]
            control = mi.Mesh(f"{self.id() or 'spherepatch'}:control", len(pm.vertices),
                              len(faces), has_vertex_normals=True)
            params = mi.traverse(control)
            params["vertex_positions"] = mi.Float(pm.vertices.astype(np.float32).ravel())
            params["vertex_normals"] = mi.Float(pm.normals.astype(np.float32).ravel())
            params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
            params.update()
            control.write_ply(filename)

        # ---- mi.traverse: the shape as a Mitsuba user sees it --------------------------
        def traverse(self, callback):
            """Exact mode, like a native mesh: ``bsdf`` and ``emitter`` (their parameters),
            ``to_world``, the control mesh's ``vertex_positions`` and ``vertex_normals``
            (float32, x y z per vertex as the file stores them, before welding and
            ``to_world``; normals empty
            where the file has none and the surface uses Gouraud normals) and ``faces``
            (read-only). Not the prisms. Tessellated mode: the tessellation's own mesh
            buffers and BSDF, as Mitsuba traverses any mesh."""
            if self._native:
                return super().traverse(callback)
            flags = mi.ParamFlags
            callback.put("bsdf", self.user_bsdf, flags.Differentiable)
            if self.emitter() is not None:   # as Mitsuba's shapes list theirs
                callback.put("emitter", self.emitter(), flags.Differentiable)
            callback.put("to_world", self._control["to_world"], flags.NonDifferentiable)
            for key in ("vertex_positions", "vertex_normals"):
                callback.put(key, self._control[key], flags.NonDifferentiable)
            callback.put("faces", self._control["faces"], flags.ReadOnly)

        def parameters_changed(self, keys=()):
            """Exact mode: rebuild the smooth surface (patches, prisms, bounds; the
            integrator rebuilds its tables on the new ``version``) after ``to_world``,
            ``vertex_positions`` or ``vertex_normals`` changed; a BSDF change needs nothing
            here (the BSDF updates itself)."""
            if self._native:
                return super().parameters_changed(keys)
            keys = set(keys)
            if keys and not keys & {"to_world", "vertex_positions", "vertex_normals"}:
                return
            v, n = self._file_v, self._file_n
            if not keys or "vertex_positions" in keys:
                v = np.array(self._control["vertex_positions"], np.float64)
                count = len(self._file_faces) and int(self._file_faces.max()) + 1
                if v.size % 3 or v.size // 3 < count:
                    raise SceneError(f"{self.where}: vertex_positions holds {v.size} values; "
                                     f"the control mesh's faces need {count} vertices x 3")
                v = v.reshape(-1, 3)
            if not keys or "vertex_normals" in keys:
                n = np.array(self._control["vertex_normals"], np.float64)
                n = n.reshape(-1, 3) if n.size else None
            if n is not None and n.shape != v.shape:
                raise SceneError(f"{self.where}: vertex_normals holds {n.size} values; give "
                                 f"one normal per vertex ({v.size}) or none (Gouraud)")
            self.patch_mesh = self._placed(v, n)
            self._file_v, self._file_n = v, n
            self._build_hulls()
            self._set_buffers(vertex_positions=self._corners().astype(np.float32).ravel())
            self.version += 1

        def to_string(self):
            extra = ""
            if self.mode == "tessellated":
                t = self.tessellation
                extra = (f", triangles={t['triangles']}, max_error={t['max_error']:.3g}, "
                         f"error_bound={t['error_bound']:.3g}")
            return (f"SpherePatchShape[filename={self.filename!r}, mode={self.mode}, "
                    f"patches={self.patch_mesh.face_count}, method={self.patch_mesh.method}"
                    f"{extra}]")

    return SpherePatchShape


def make_scalar_refusal(mi, plugin):
    """For scalar variants: a ``plugin`` (shape or integrator) that explains which variants
    work; ``reason``, where given, says what of the shape needs one."""

    def refuse(props, reason=None):
        why = (f" ({reason}; the native exact-mode shape alone runs on the scalar variants)"
               if reason else "")
        raise SceneError(f"{plugin}: the Mitsuba variant {mi.variant()!r} is scalar; "
                         f"sphere_patch needs a vectorized variant (llvm_ad_rgb, cuda_ad_rgb, ...)"
                         f"{why}: call mi.set_variant('llvm_ad_rgb') before loading the scene")
    return refuse
