"""Edge topology of triangle meshes (NumPy): which faces share an edge, by vertex id or by
position. Edge ``local`` of a face joins its corners ``local`` and ``local + 1``.

Matching by *position* pairs the two sides of a split (sharp) edge, whose corners are
different vertices at one point (:mod:`sphere_patch.mesh.creases`); matching by vertex id does
not.
"""

from __future__ import annotations

import numpy as np


def position_ids(vertices):
    """Id of each vertex's position (bit-identical coordinates share one), (V,)."""
    _, pos = np.unique(vertices, axis=0, return_inverse=True)
    return pos.ravel()


def face_edges(faces, valid=None):
    """Face-edge slots of the valid faces: ``(face (S,), local (S,), a (S,), b (S,))`` with
    edge ``local`` joining corners local and local+1 (vertex ids a and b)."""
    fid = np.arange(len(faces)) if valid is None else np.flatnonzero(valid)
    f = faces[fid]
    return (np.repeat(fid, 3), np.tile(np.arange(3), len(fid)), f.reshape(-1),
            np.roll(f, -1, axis=1).reshape(-1))


def interior_edges(faces, valid=None):
    """Interior edges and their two faces: ``(edge (E, 2) vertex ids, faces (E, 2),
    local (E, 2) index of the edge's first vertex in each face)``. Non-manifold and
    boundary edges are left out."""
    fid = np.arange(len(faces))
    if valid is not None:
        fid = fid[valid]
    f = faces[fid]
    a = f.reshape(-1)
    b = np.roll(f, -1, axis=1).reshape(-1)
    owner = np.repeat(fid, 3)
    local = np.tile(np.arange(3), len(fid))
    key = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    twice = count[inv] == 2
    order = np.argsort(inv[twice], kind="stable")
    idx = np.flatnonzero(twice)[order].reshape(-1, 2)
    return key[idx[:, 0]], owner[idx], local[idx]


def position_interior_edges(vertices, faces, valid=None):
    """Like :func:`interior_edges`, but edges are matched by *position*, so
    that the two sides of a split (sharp) edge pair up: ``(faces (E, 2), local (E, 2),
    start (E, 2))``, with ``start[:, s]`` the vertex id at the edge's lower position as seen
    by face s. Edges used by exactly two faces only."""
    face, local, a, b = face_edges(faces, valid)
    pos = position_ids(vertices)
    pa, pb = pos[a], pos[b]
    key = np.stack([np.minimum(pa, pb), np.maximum(pa, pb)], axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    twice = np.flatnonzero(count[inv] == 2)
    order = np.argsort(inv[twice], kind="stable")
    idx = twice[order].reshape(-1, 2)
    start = np.where(pa[idx] <= pb[idx], a[idx], b[idx])
    return face[idx], local[idx], start


def edge_topology(faces, valid=None):
    """Counts of edges by the number of faces that use them.

    Returns a dict: ``edges`` (distinct undirected edges), ``boundary`` (used once),
    ``interior`` (twice), ``non_manifold`` (three times or more)."""
    f = faces if valid is None else faces[valid]
    e = np.sort(np.stack([f, np.roll(f, -1, axis=1)], axis=-1).reshape(-1, 2), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    return {"edges": int(len(count)), "boundary": int(np.sum(count == 1)),
            "interior": int(np.sum(count == 2)), "non_manifold": int(np.sum(count > 2))}


def _position_edges(vertices, faces, valid):
    """Face-edge slots matched by position: ``(face (S,), edge id (S,), use count (E,))``."""
    face, _, a, b = face_edges(faces, valid)
    pos = position_ids(vertices)
    pa, pb = pos[a], pos[b]
    key = np.stack([np.minimum(pa, pb), np.maximum(pa, pb)], axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return face, inv.ravel(), count


def position_components(vertices, faces, valid=None):
    """(F,) component label of every face: faces connected across edges matched by position
    (any number of faces per edge); -1 on faces left out by ``valid``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    face, edge, count = _position_edges(vertices, faces, valid)
    # a graph of faces and edges: each face-edge slot links its face to its edge
    n = len(faces) + len(count)
    graph = coo_matrix((np.ones(len(face)), (face, len(faces) + edge)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    out = np.full(len(faces), -1, np.int64)
    used = np.unique(face)
    _, out[used] = np.unique(label[used], return_inverse=True)
    return out


def position_topology(vertices, faces, valid=None):
    """The topology of a mesh by *position*: vertices with bit-identical coordinates are one
    vertex, whatever their normals or texture coordinates (UV seams, split corners and the
    fold repair's split corners are not boundaries).

    Returns a dict: ``edges``, ``boundary`` (used by one face), ``interior`` (two),
    ``non_manifold`` (three or more), ``components`` (faces connected across edges, any
    number of faces per edge) and ``closed`` (no boundary and no non-manifold edge: every
    edge used by exactly two faces, trimesh's ``is_watertight``)."""
    _, _, count = _position_edges(vertices, faces, valid)
    label = position_components(vertices, faces, valid)
    topo = {"edges": int(len(count)), "boundary": int(np.sum(count == 1)),
            "interior": int(np.sum(count == 2)), "non_manifold": int(np.sum(count > 2)),
            "components": int(label.max() + 1)}
    topo["closed"] = topo["boundary"] == 0 and topo["non_manifold"] == 0
    return topo
