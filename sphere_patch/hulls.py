"""Bounding hulls of the patches: the candidates that Embree traces (NumPy, once per mesh).

In guide-field coordinates a point is ``X(b, s) = p(b) + s vg(b)``; for a constant offset s the
level set is the flat triangle with corners ``p_i + s n_i`` (METHOD.md section 4). A patch is
the graph ``s = h(b)``, so it lies in the *prism* between the triangles at ``s_min <= h`` and
``s_max >= h``, whose side walls are the bilinear (ruled) surfaces swept by the corner normal
lines. Each wall is replaced by the pair of triangles on its outer side (of the two ways to
split a skew quad, the one whose diagonal lies further out), so the 8-triangle polyhedron
contains the curved prism and therefore the patch.

The offset range comes from sampling h on a barycentric grid; the margin covers what lies
between samples (h is smooth, and its second derivative over a patch is bounded by the range
of h itself times a small factor; the tests check containment on dense grids).
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Triangles of a prism, as indices into its 6 corners (0-2 bottom B_i, 3-5 top T_i), for the
#: two caps. Walls are added per edge with the outer diagonal.
_CAPS = np.array([[0, 2, 1], [3, 4, 5]])

#: Barycentric grid steps used to sample h for the offset range.
SAMPLE_STEPS = 8
#: Faces per evaluation launch when sampling the offsets.
CHUNK_FACES = 50000

#: Relative margin added on both sides of the sampled offset range, and the absolute margin
#: as a fraction of the longest edge (so flat patches get a hull of non-zero thickness).
MARGIN_REL = 0.25
MARGIN_ABS = 1e-4

#: Each prism is scaled by 1 + HULL_GROWTH about its centre, so neighbours overlap instead
#: of sharing faces and edges exactly. Embree (in Mitsuba's non-robust mode) can let a ray
#: slip between two triangles along a shared edge; a ray lying in the plane of a wall (radial
#: rays through the edges of a sphere mesh do) would otherwise slip through both caps.
HULL_GROWTH = 1e-3


@dataclasses.dataclass(frozen=True)
class Hulls:
    """Prisms around the valid patches.

    Attributes
    ----------
    vertices : (6P, 3) float64
        Corners of P prisms: ``p_i + s_min n_i`` (i = 0..2), then ``p_i + s_max n_i``.
    faces : (8P, 3) int64
        8 triangles per prism, prism q owning rows 8q .. 8q+7.
    patch : (P,) int64
        Face id (row of the mesh) of each prism.
    s_range : (P, 2) float64
        The offset range [s_min, s_max] of each prism.
    diameter : (P,) float64
        Diameter of each prism's corner set (bounds every chord through it).
    s_mean : (P,) float64
        Mean sampled offset of each patch (where Newton's first guess is taken).
    """

    vertices: np.ndarray
    faces: np.ndarray
    patch: np.ndarray
    s_range: np.ndarray
    diameter: np.ndarray
    s_mean: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.vertices, self.faces, self.patch, self.s_range,
                                      self.diameter, self.s_mean))


def offset_samples(patch_mesh, steps=SAMPLE_STEPS, chunk=CHUNK_FACES):
    """Offsets h of every valid patch on a barycentric grid: (P, G) array, and the face ids.

    Evaluated ``chunk`` faces at a time, which bounds the memory of one Dr.Jit launch (a
    million-triangle mesh would otherwise need tens of GiB at once)."""
    from .tessellate import barycentric_grid

    fids = np.flatnonzero(patch_mesh.valid)
    ij, _ = barycentric_grid(steps)
    bary = np.stack([ij[:, 0], ij[:, 1], steps - ij.sum(axis=1)], axis=1) / steps
    G = len(bary)
    h = np.empty((len(fids), G))
    for a in range(0, len(fids), chunk):   # chunks of faces, not a loop over faces
        f = fids[a:a + chunk]
        face = np.repeat(f, G)
        b = np.tile(bary, (len(f), 1))
        r = patch_mesh.evaluate(face, b).reshape(len(f), G, 3)
        P = patch_mesh.vertices[patch_mesh.faces[f]]                 # (f, 3, 3) corners
        N = patch_mesh.normals[patch_mesh.faces[f]]
        p = np.einsum("gi,fik->fgk", bary, P)
        vg = np.einsum("gi,fik->fgk", bary, N)
        h[a:a + chunk] = (np.einsum("fgk,fgk->fg", r - p, vg) /
                          np.maximum(np.einsum("fgk,fgk->fg", vg, vg), 1e-300))
    return h, fids


def build_hulls(patch_mesh, steps=SAMPLE_STEPS) -> Hulls:
    """Bounding prisms of all valid patches of a :class:`~sphere_patch.PatchMesh`."""
    h, fids = offset_samples(patch_mesh, steps)
    P = patch_mesh.vertices[patch_mesh.faces[fids]]          # (P, 3, 3)
    N = patch_mesh.normals[patch_mesh.faces[fids]]
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    lo, hi = h.min(axis=1), h.max(axis=1)
    mean = h.mean(axis=1)
    pad = MARGIN_REL * (hi - lo) + MARGIN_ABS * edge
    lo, hi = np.minimum(lo, 0.0) - pad, np.maximum(hi, 0.0) + pad
    bottom = P + lo[:, None, None] * N
    top = P + hi[:, None, None] * N
    corners = np.concatenate([bottom, top], axis=1)          # (P, 6, 3)
    centre = corners.mean(axis=1, keepdims=True)
    # Grow by HULL_GROWTH, and by at least a few float32 ulps of the position: Embree
    # traces the prisms in float32, which far from the origin is coarser than HULL_GROWTH.
    radius = np.linalg.norm(corners - centre, axis=2).max(axis=1, keepdims=True)
    ulps = 4.0 * 2.0 ** -24 * np.abs(centre).max(axis=2)
    growth = np.maximum(HULL_GROWTH, ulps / np.maximum(radius, 1e-300))
    corners = centre + (1.0 + growth[:, :, None]) * (corners - centre)
    bottom, top = corners[:, :3], corners[:, 3:]

    # Walls: for edge (i, j), quad B_i B_j T_j T_i. Outer diagonal = the one whose midpoint
    # lies further from the opposite corner, measured across the edge within the face plane.
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    walls = []
    for i in range(3):   # the three edges of every prism at once
        j, k = (i + 1) % 3, (i + 2) % 3
        e = P[:, j] - P[:, i]
        out = np.cross(e, fn)                                  # in-plane, away from p_k
        out *= np.sign(np.einsum("pk,pk->p", out, P[:, i] - P[:, k]))[:, None]
        m1 = 0.5 * (bottom[:, i] + top[:, j])                  # diagonal B_i - T_j
        m2 = 0.5 * (top[:, i] + bottom[:, j])                  # diagonal T_i - B_j
        use1 = np.einsum("pk,pk->p", m1 - m2, out) >= 0
        Bi, Bj, Ti, Tj = i, j, 3 + i, 3 + j
        # outward-facing winding is not needed (Embree reports both sides); keep it tidy
        t1 = np.where(use1[:, None], [Bi, Bj, Tj], [Bi, Bj, Ti])
        t2 = np.where(use1[:, None], [Bi, Tj, Ti], [Bj, Tj, Ti])
        walls += [t1, t2]
    local = np.concatenate([np.broadcast_to(_CAPS, (len(fids), 2, 3)),
                            np.stack(walls, axis=1)], axis=1)  # (P, 8, 3)
    faces = (local + 6 * np.arange(len(fids))[:, None, None]).reshape(-1, 3)
    diameter = np.max(np.linalg.norm(corners[:, :, None] - corners[:, None, :], axis=-1), axis=(1, 2))
    return Hulls(vertices=corners.reshape(-1, 3), faces=faces.astype(np.int64), patch=fids,
                 s_range=np.stack([lo, hi], axis=1), diameter=diameter, s_mean=mean)
