"""Ray probes of the smooth surface, for the tests and the benchmarks: rays aimed at points of
a :class:`~sphere_patch.patchmesh.PatchMesh`, and the slips of the renderer's float32 kernel
against the exact (float64) trace of the same rays."""

from __future__ import annotations

import numpy as np


def rays_at_surface(m, rays, seed, on_edges=0.25):
    """``rays`` rays from a sphere of twice the diagonal around ``m``, each aimed at a random
    point of a valid patch (a fraction ``on_edges`` of them exactly on an edge).

    Returns (origins (n, 3), unit directions (n, 3), distances to the target (n,), |cos|
    between ray and surface normal at the target (n,))."""
    rng = np.random.default_rng(seed)
    centre = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    D = m.prepared.bbox_diagonal
    faces = rng.choice(np.flatnonzero(m.valid), rays)
    bary = rng.dirichlet([1.0, 1.0, 1.0], rays)
    k = int(on_edges * rays)
    bary[np.arange(k), rng.integers(0, 3, k)] = 0.0
    bary[:k] /= bary[:k].sum(axis=1, keepdims=True)
    target = m.evaluate(faces, bary)
    o = rng.normal(size=(rays, 3))
    o = centre + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = target - o
    L = np.linalg.norm(d, axis=1)
    d /= L[:, None]
    return o, d, L, np.abs(np.einsum("ij,ij->i", m.normal(faces, bary), d))


def kernel_slips(scene, o, d):
    """Trace rays ``o``, ``d`` (float64 arrays, rounded to float32 here) with the kernel of
    ``spherepatch_path`` in the Mitsuba ``scene`` (whose one ``spherepatch`` shape is probed),
    and with the exact float64 API of that shape's surface on the same float32 rays.

    A slip: a ray the exact trace sees meet the surface, that the kernel misses or hits
    beyond that point by more than float32 rounding allows (4 float32 spacings of the largest
    local coordinate on the way, origins within 2 diagonals, across the surface: that over
    |cos| along the ray). Returns (slip (n,) bool, |cos| at the exact hit (n,), exact hit
    (n,) bool)."""
    import drjit as dr
    import mitsuba as mi

    from .integrator import scene_geometry
    from .intersect import trace
    from .records import INVALID
    from .plugins import shape_class

    geo = scene_geometry(scene, shape_class())
    m = geo.shapes[0].patch_mesh
    o32, d32 = np.asarray(o, np.float32), np.asarray(d, np.float32)
    exact = m.intersect(o32.astype(np.float64), d32.astype(np.float64))
    res = trace(scene, geo.ps, mi.Point3f(o32.T), mi.Vector3f(d32.T), 0.0, mi.Float(dr.inf), True)
    hit, t = (res.patch != INVALID).numpy(), res.t.numpy().astype(np.float64)
    scale = np.linalg.norm(d32.astype(np.float64), axis=1)        # exact.t is in units of d32
    cos = np.abs(np.einsum("ij,ij->i", np.nan_to_num(exact.normal), d32 / scale[:, None]))
    delta = 4 * np.spacing(np.float32(3 * m.prepared.bbox_diagonal))
    with np.errstate(invalid="ignore"):                          # inf - inf where missed
        slip = exact.mask & (~hit | ((t - exact.t * scale) * cos > delta))
    return slip, cos, exact.mask
