"""Small pieces of triangle geometry shared across the package, one home each (NumPy, apart
from :func:`mitsuba_mesh`): the barycentric grid of a triangle cut k x k, unit vectors, face
normals, corner angles (the one Gouraud weighting), winding numbers, and an ``mi.Mesh`` from
arrays.
"""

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


def grid_weights(segments: int):
    """(G, 3) integer corner weights (summing to ``segments``) of :func:`barycentric_grid`'s
    points; divided by ``segments`` they are the barycentric coordinates."""
    ij, _ = barycentric_grid(segments)
    return np.stack([ij[:, 0], ij[:, 1], segments - ij.sum(axis=1)], axis=1)


def grid_bary(segments: int):
    """(G, 3) float barycentric coordinates of :func:`barycentric_grid`'s points."""
    return grid_weights(segments) / int(segments)


def winding_numbers(points, triangles):
    """Generalized winding number of closed, outward-wound triangle sets (n, t, 3, 3) at
    points (n, 3) (Van Oosterom and Strackee's solid angle): 1 inside, 0 outside, each
    triangle set with its point."""
    a, b, c = (triangles[:, :, i] - points[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    dot = lambda x, y: np.einsum("...k,...k->...", x, y)
    num = dot(a, np.cross(b, c))
    den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
    return (2.0 * np.arctan2(num, den)).sum(axis=1) / (4.0 * np.pi)


def unit(v, fallback=None):
    """``v`` (..., 3) scaled to unit length along the last axis. Rows of (near) zero length
    (below 1e-300) are divided by 1e-300 (so stay near zero), or, with ``fallback``, replaced
    by it."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    if fallback is None:
        return v / np.maximum(length, 1e-300)
    ok = length > 1e-300
    return np.where(ok, v / np.where(ok, length, 1.0), fallback)


def triangle_normals(tri):
    """Unnormalised normals (p1 - p0) x (p2 - p0) of triangles ``tri`` (..., 3, 3), their
    length twice the area."""
    return np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])


def face_normals(vertices, faces):
    """Unnormalised face normals (cross products, length = twice the area), (F, 3)."""
    return triangle_normals(vertices[faces])


def unit_face_normals(vertices, faces):
    """Unit face normals (F, 3) (zero for degenerate faces) and twice the areas (F,)."""
    cross = face_normals(vertices, faces)
    length = np.linalg.norm(cross, axis=1)
    return cross / np.where(length > 0, length, 1.0)[:, None], length


def corner_angles(vertices, faces):
    """Interior angle of every corner, (F, 3), as trimesh computes it
    (``trimesh.triangles.angles``: arccos of the unit edge dot products, the third angle pi
    minus the other two, all three 0 on a triangle with an angle below 1e-8): the weights of
    the Gouraud normals (:func:`sphere_patch.mesh.prepare.gouraud_normals`) and of every other
    angle-weighted mean of face normals here."""
    import trimesh

    return np.nan_to_num(trimesh.triangles.angles(vertices[faces]))


def mitsuba_mesh(name, vertices, faces, normals=None, props=None):
    """An ``mi.Mesh`` holding ``vertices`` (V, 3), ``faces`` (F, 3) and, where given, vertex
    ``normals`` (else Mitsuba shades it with face normals), in float32; ``props`` (an
    ``mi.Properties``) names its BSDF and the like."""
    import mitsuba as mi

    args = (props,) if props is not None else ()
    mesh = mi.Mesh(name, len(vertices), len(faces), *args,
                   has_vertex_normals=normals is not None, has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    if normals is not None:
        params["vertex_normals"] = mi.Float(np.asarray(normals, np.float32).ravel())
    params.update()
    return mesh
