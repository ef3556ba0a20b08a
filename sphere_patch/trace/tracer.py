"""The NumPy face of the ray kernel: :class:`Tracer` (behind :meth:`PatchMesh.intersect`)
and its :class:`Hit`.

A Tracer builds one mesh's prisms, their Embree scene and its :class:`~sphere_patch.trace.patchset.PatchSet`,
and runs :func:`sphere_patch.trace.intersect.trace` on NumPy rays, in float64 by default.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import SpherePatchError
from .hulls import build_hulls
from .intersect import MAX_STEPS, surface_at, trace
from .newton import NEWTON_ITERATIONS
from .patchset import PatchSet, build_patch_set, hull_scene, local_frame_origin, patch_arrays
from .records import INVALID


def ensure_variant():
    """The Mitsuba variant to trace with: the one set, or ``llvm_ad_rgb`` if none is."""
    variant = mi.variant()
    if variant is None:
        mi.set_variant("llvm_ad_rgb")
        variant = "llvm_ad_rgb"
    if variant.startswith("scalar"):
        raise SpherePatchError(f"sphere_patch needs a vectorized Mitsuba variant (llvm_* or "
                               f"cuda_*), not {variant!r}")
    return variant


@dataclasses.dataclass
class Hit:
    """Result of :meth:`PatchMesh.intersect`, NumPy arrays per ray."""

    t: np.ndarray        # (n,) inf where missed
    face: np.ndarray     # (n,) patch (face) index, -1 where missed
    bary: np.ndarray     # (n, 3)
    point: np.ndarray    # (n, 3) r_s
    normal: np.ndarray   # (n, 3) true surface normal at the hit
    crossings: np.ndarray    # (n,) prism crossings the walk saw
    newton_iterations: np.ndarray   # (n,) Newton iterations over all candidates
    capped: np.ndarray = None   # (n,) bool: the walk reached its step budget
                                # (sphere_patch.trace.intersect.MAX_STEPS) before it ended

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0


def patch_set(patch_mesh, hulls, scene, Float=None) -> PatchSet:
    """The kernel's view of one PatchMesh whose prisms ``hulls`` the :func:`hull_scene`
    ``scene`` holds; ``Float`` (default ``mi.Float``) is the precision of the table."""
    Float = Float or mi.Float
    a = patch_arrays(patch_mesh, hulls)
    return build_patch_set(patch_mesh.dr_table(Float), a, hulls.patch, scene,
                           hulls.diameter.max(), Float)


class Tracer:
    """A Mitsuba scene holding the prisms of one PatchMesh, and the kernel's PatchSet.

    Rays are traced in a frame centred on the mesh when it lies far from the world origin
    (:func:`local_frame_origin`): origins are shifted in float64 before anything is rounded
    to float32, and hit points shifted back, so the result does not depend on where the mesh
    sits. ``hulls``, when given, are in the mesh's (world) coordinates."""

    def __init__(self, patch_mesh, hulls=None, double=True):
        self.variant = ensure_variant()
        #: (3,) float64, the world position of the traced frame's origin
        self.frame_origin = local_frame_origin(patch_mesh.vertices)
        if self.frame_origin.any():
            patch_mesh = patch_mesh.translated(-self.frame_origin)
            hulls = hulls.translated(-self.frame_origin) if hulls is not None else None
        self.hulls = hulls if hulls is not None else build_hulls(patch_mesh)
        self.scene = hull_scene([self.hulls])
        self.mesh = self.scene.shapes()[0]
        self.Float = dr.float64_array_t(mi.Float) if double else mi.Float
        self.Array3 = dr.float64_array_t(mi.Point3f) if double else mi.Point3f
        self.patchset = patch_set(patch_mesh, self.hulls, self.scene, self.Float)

    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf, iterations=NEWTON_ITERATIONS):
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
        length = np.linalg.norm(d, axis=1)
        ok = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1) & (length > 0)
        du = np.where(ok[:, None], d / np.where(length > 0, length, 1)[:, None], [0, 0, 1])
        o = np.where(ok[:, None], o - self.frame_origin, 0.0)
        scale = np.where(ok, length, 1.0)
        tmin_a = np.broadcast_to(np.asarray(tmin, float), len(o)) * scale
        tmax_a = np.broadcast_to(np.asarray(tmax, float), len(o)) * scale
        tmax_a = np.minimum(tmax_a, np.finfo(np.float32).max)

        if len(o) == 0:
            empty = np.zeros((0, 3))
            return Hit(t=np.zeros(0), face=np.zeros(0, np.int64), bary=empty, point=empty,
                       normal=empty, crossings=np.zeros(0, np.uint32),
                       newton_iterations=np.zeros(0, np.uint32), capped=np.zeros(0, bool))
        F, A3 = self.Float, self.Array3
        res = trace(None, self.patchset, A3(o.T), A3(du.T), F(tmin_a), F(tmax_a),
                    mi.Bool(ok), iterations)
        hit = res.patch != INVALID
        _, nrm, _, _ = surface_at(self.patchset, res.patch, res.b1, res.b2, hit)
        r = res.point      # the root, on the ray (in the traced frame)
        dr.eval(res.t, res.patch, res.b1, res.b2, r, nrm, res.crossings, res.newton_iterations,
                res.steps)
        mask = hit.numpy()
        face = np.where(mask, res.patch.numpy().astype(np.int64), -1)
        b1, b2 = res.b1.numpy().astype(np.float64), res.b2.numpy().astype(np.float64)
        bary = np.where(mask[:, None], np.stack([b1, b2, np.maximum(1.0 - b1 - b2, 0.0)], axis=1), 0.0)
        t = np.where(mask, res.t.numpy().astype(np.float64) / scale, np.inf)
        point = np.where(mask[:, None], r.numpy().T.astype(np.float64) + self.frame_origin, np.nan)
        normal = np.where(mask[:, None], nrm.numpy().T.astype(np.float64), np.nan)
        return Hit(t=t, face=face, bary=bary, point=point, normal=normal,
                   crossings=res.crossings.numpy(), newton_iterations=res.newton_iterations.numpy(),
                   capped=res.steps.numpy() >= MAX_STEPS)
