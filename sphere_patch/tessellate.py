"""Cut every patch into a regular barycentric grid of triangles (vectorized over faces)."""

from __future__ import annotations

import numpy as np


def barycentric_grid(segments: int):
    """Grid of a triangle cut into ``segments**2`` sub-triangles.

    Returns ``(ij, tris)``: ``ij`` (G, 2) integer steps (i along corner 1, j along corner 2;
    b = (i, j, s - i - j) / s) of the G = (s+1)(s+2)/2 grid points, and ``tris`` (s^2, 3)
    indices into them, counter-clockwise like the face."""
    s = int(segments)
    ii, jj = np.meshgrid(np.arange(s + 1), np.arange(s + 1), indexing="ij")
    keep = ii + jj <= s
    ij = np.stack([ii[keep], jj[keep]], axis=1)
    index = -np.ones((s + 2, s + 2), dtype=np.int64)
    index[ij[:, 0], ij[:, 1]] = np.arange(len(ij))
    i, j = ii[keep], jj[keep]
    up = (i + j) < s          # triangle (i,j) (i+1,j) (i,j+1)
    down = (i + j) < s - 1    # triangle (i+1,j) (i+1,j+1) (i,j+1)
    t_up = np.stack([index[i[up], j[up]], index[i[up] + 1, j[up]], index[i[up], j[up] + 1]], 1)
    t_dn = np.stack([index[i[down] + 1, j[down]], index[i[down] + 1, j[down] + 1],
                     index[i[down], j[down] + 1]], 1)
    # b = (i, j, k)/s with corner 1 weight i: moving i+1 goes towards corner 1, so the
    # order (i,j)->(i+1,j)->(i,j+1) runs 3->1->2, which is counter-clockwise like 1->2->3.
    return ij, np.concatenate([t_up, t_dn])


def grid_keys(faces, ij, segments):
    """A global id per (face, grid point) that is equal for points shared by faces: vertices
    by vertex id, edge points by (edge, step from the lower vertex id), interior points by
    (face, point). Returns (F, G) int64 keys."""
    s = segments
    F = len(faces)
    i, j = ij[:, 0], ij[:, 1]
    k = s - i - j
    w = np.stack([i, j, k], axis=1)                     # weights of corners 1, 2, 3
    nz = w > 0
    V = faces.max() + 1
    keys = np.empty((F, len(ij)), dtype=np.int64)
    # vertex points
    vert = nz.sum(axis=1) == 1
    corner = np.argmax(w, axis=1)
    keys[:, vert] = faces[:, corner[vert]]
    # edge points: exactly two non-zero weights
    edge = nz.sum(axis=1) == 2
    if edge.any():
        we = w[edge]
        # the two corners with non-zero weight, in corner order
        ca = np.argmax(nz[edge], axis=1)
        cb = 2 - np.argmax(nz[edge][:, ::-1], axis=1)
        va, vb = faces[:, ca], faces[:, cb]               # (F, E)
        wa = we[np.arange(len(we)), ca]
        wb = we[np.arange(len(we)), cb]
        lo = np.minimum(va, vb)
        hi = np.maximum(va, vb)
        step_from_lo = np.where(va < vb, wb, wa)         # steps away from the lower id
        keys[:, edge] = V + (lo * V + hi) * (s + 1) + step_from_lo
    inner = nz.sum(axis=1) == 3
    if inner.any():
        base = V + V * V * (s + 1)
        keys[:, inner] = base + np.arange(F)[:, None] * len(ij) + np.flatnonzero(inner)[None, :]
    return keys


def grid_points(faces, valid, segments):
    """The distinct grid points of a crack-free tessellation of the valid faces.

    Returns ``(face_of, bary, triangles)``: each distinct point as (face id, barycentrics) on
    the first face that has it (points on shared edges and vertices appear once), and the
    output triangles ``(T, 3)`` indexing those points, ``segments**2`` per valid face."""
    s = int(segments)
    if s < 1:
        raise ValueError("segments must be >= 1")
    fids = np.flatnonzero(valid)
    ij, tris = barycentric_grid(s)
    keys = grid_keys(faces[fids], ij, s)
    _, first, inverse = np.unique(keys.ravel(), return_index=True, return_inverse=True)
    inverse = inverse.reshape(keys.shape)
    face_of = fids[first // len(ij)]
    pt = first % len(ij)
    bary = np.stack([ij[pt, 0], ij[pt, 1], s - ij[pt, 0] - ij[pt, 1]], axis=1) / s
    return face_of, bary, inverse[:, tris].reshape(-1, 3)


def tessellate(patch_mesh, segments: int, progress: bool = False, chunk: int = 20000):
    import trimesh

    face_of, bary, out_faces = grid_points(patch_mesh.faces, patch_mesh.valid, segments)
    points = np.empty((len(face_of), 3))
    normals = np.empty((len(face_of), 3))
    starts = range(0, len(face_of), chunk)
    if progress and len(face_of) > chunk:
        from tqdm import tqdm
        starts = tqdm(starts, desc="tessellating", unit="chunk")
    for a in starts:   # chunks bound the memory of one Dr.Jit launch; not a loop over faces
        sl = slice(a, a + chunk)
        points[sl] = patch_mesh.evaluate(face_of[sl], bary[sl])
        normals[sl] = patch_mesh.normal(face_of[sl], bary[sl])
    return trimesh.Trimesh(points, out_faces, vertex_normals=normals, process=False)
