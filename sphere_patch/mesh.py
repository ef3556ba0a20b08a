"""Mesh preparation: read, validate, weld and give normals to a triangle mesh.

Everything here is NumPy over whole arrays; the result, :class:`PreparedMesh`, is what the
surface construction (:mod:`sphere_patch.surface`) is built from.

Why welding matters: the construction puts one *support sphere* on every edge, computed from
the edge's two vertices and their normals. Two faces that share an edge must see the same
vertices and normals there, or their patches disagree on the edge (a crack). Real files split
vertices along UV seams, so corners that share a position are merged when their normals
agree (or are to be computed). Corners at one position with different given normals (sharp
edges, cone apices) are left split on purpose.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np

from .errors import MeshError

#: Two given normals at one position are "the same" (corners welded) above this cosine
#: (about 0.08 degrees): tighter than any intended crease, looser than float noise in files.
WELD_COS = 1.0 - 1e-6

#: Faces with twice-area below this fraction of the squared bounding-box diagonal are
#: degenerate: they have no plane, so no patch. They are dropped with a warning.
DEGENERATE_REL_AREA = 1e-12


class MeshWarning(UserWarning):
    """Something in the input was repaired; the message says what changed."""


@dataclasses.dataclass(frozen=True)
class PreparedMesh:
    """A welded triangle mesh with one unit normal per vertex.

    Attributes
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
        In the order given; ``face_ids`` of the API index these rows.
    normals : (V, 3) float64
        Unit vertex normals.
    valid : (F,) bool
        False for degenerate (zero-area) faces, which were dropped: they get no patch, are
        evaluated as the flat (degenerate) triangle and are never hit by rays.
    corner_uv : (F, 3, 2) float64 or None
        Texture coordinates per face corner, kept through welding.
    normal_source : str
        "file" (read from the mesh file), "given" (array argument) or "gouraud" (computed).
    source : str
        File name, or "<arrays>".
    corners_in : int
        Vertex count before welding.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    valid: np.ndarray
    corner_uv: np.ndarray | None
    normal_source: str
    source: str
    corners_in: int

    @property
    def corners_welded(self) -> int:
        """How many input vertices were merged into others by welding."""
        return self.corners_in - len(self.vertices)

    @property
    def bbox_diagonal(self) -> float:
        return float(np.linalg.norm(np.ptp(self.vertices, axis=0)))


# --------------------------------------------------------------------------------------
# Reading files


def read_mesh_file(path: str | os.PathLike):
    """Read any mesh format trimesh reads (OBJ, PLY, STL, OFF, GLB, ...).

    Returns ``(vertices, faces, normals, uv)``: per-vertex arrays as stored in the file
    (corners split at UV seams), ``normals`` None when the file has none, ``uv`` None when it
    has no texture coordinates. Several meshes in one file (a GLB scene, OBJ groups) are
    concatenated with their scene transforms applied.
    """
    import trimesh

    source = os.fspath(path)
    if not os.path.isfile(source):
        raise MeshError(source, "no such file")
    try:
        # load_scene keeps the normals stored in the file; load_mesh recomputes them.
        scene = trimesh.load_scene(source, process=False)
    except Exception as exc:  # trimesh raises many types for unreadable input
        raise MeshError(source, f"cannot read mesh ({type(exc).__name__}: {exc})") from exc

    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if geom is None or not hasattr(geom, "faces") or len(geom.faces) == 0:
            continue
        parts.append((np.asarray(transform, dtype=np.float64), geom))
    if not parts:
        raise MeshError(source, "the file contains no triangles")

    verts, faces, normals, uvs = [], [], [], []
    has_normals = all("vertex_normals" in g._cache for _, g in parts)
    has_uv = all(getattr(g.visual, "uv", None) is not None and len(g.visual.uv) == len(g.vertices)
                 for _, g in parts)
    offset = 0
    for transform, geom in parts:
        v = np.asarray(geom.vertices, dtype=np.float64)
        verts.append(v @ transform[:3, :3].T + transform[:3, 3])
        faces.append(np.asarray(geom.faces, dtype=np.int64) + offset)
        if has_normals:
            # Normals transform with the inverse transpose.
            inv_t = np.linalg.inv(transform[:3, :3]).T
            normals.append(np.asarray(geom.vertex_normals, dtype=np.float64) @ inv_t.T)
        if has_uv:
            uvs.append(np.asarray(geom.visual.uv, dtype=np.float64))
        offset += len(v)
    return (np.concatenate(verts), np.concatenate(faces),
            np.concatenate(normals) if has_normals else None,
            np.concatenate(uvs) if has_uv else None)


# --------------------------------------------------------------------------------------
# Validation, welding, normals


def _check_arrays(source, vertices, faces, normals):
    try:
        vertices = np.asarray(vertices, dtype=np.float64)
        faces_in = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise MeshError(source, f"vertices/faces are not numeric arrays ({exc})") from exc
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(source, f"vertices must have shape (V, 3), got {vertices.shape}")
    if faces_in.ndim != 2 or faces_in.shape[1] != 3:
        raise MeshError(source, f"faces must have shape (F, 3), got {faces_in.shape}")
    if len(faces_in) == 0 or len(vertices) == 0:
        raise MeshError(source, "empty mesh (no faces or no vertices)")
    if not np.issubdtype(faces_in.dtype, np.integer):
        if not np.all(np.isfinite(faces_in)) or np.any(faces_in != np.round(faces_in)):
            raise MeshError(source, "face indices must be integers")
    faces = faces_in.astype(np.int64)
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.isfinite(vertices).all(axis=1)))
        raise MeshError(source, f"{bad} vertices have NaN or Inf coordinates")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= len(vertices):
        raise MeshError(source, f"face indices out of range: [{lo}, {hi}] for {len(vertices)} vertices")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != vertices.shape:
            raise MeshError(source, f"normals must have shape {vertices.shape}, got {normals.shape}")
        if not np.all(np.isfinite(normals)):
            bad = int(np.count_nonzero(~np.isfinite(normals).all(axis=1)))
            raise MeshError(source, f"{bad} normals have NaN or Inf components")
        length = np.linalg.norm(normals, axis=1)
        used = np.zeros(len(vertices), bool)
        used[faces.ravel()] = True
        zero = used & (length <= 1e-12)
        if zero.any():
            raise MeshError(source, f"{int(zero.sum())} zero-length normals (first at vertex "
                                    f"{int(np.flatnonzero(zero)[0])}); pass normals=None to compute them")
        normals = normals / np.where(length > 0, length, 1.0)[:, None]
    return vertices, faces, normals


def weld(vertices, faces, normals=None, cos_tol=WELD_COS):
    """Merge vertices that share a position (and, when normals are given, a normal).

    Returns ``(vertices, faces, normals, index)`` where ``index[old] = new``. Positions must
    be bit-identical to merge (what UV-seam splitting in files produces); normals agree when
    their cosine exceeds ``cos_tol``. The merged normal is the normalised mean.
    """
    _, pos_id = np.unique(vertices, axis=0, return_inverse=True)
    pos_id = pos_id.ravel()
    if normals is None:
        label = pos_id
    else:
        # Rounds: each position's first unassigned corner claims the corners whose normal
        # agrees with it. One round per distinct normal at a position (a few at most).
        label = np.full(len(vertices), -1, dtype=np.int64)
        while (free := np.flatnonzero(label < 0)).size:
            _, first = np.unique(pos_id[free], return_index=True)
            reps = free[first]
            rep_of_pos = np.full(pos_id.max() + 1, -1, dtype=np.int64)
            rep_of_pos[pos_id[reps]] = reps
            rep = rep_of_pos[pos_id[free]]
            agree = np.einsum("ij,ij->i", normals[free], normals[rep]) > cos_tol
            agree |= free == rep
            label[free[agree]] = rep[agree]
    _, first, index = np.unique(label, return_index=True, return_inverse=True)
    index = index.ravel()
    new_vertices = vertices[first]
    new_normals = None
    if normals is not None:
        acc = np.zeros((len(first), 3))
        np.add.at(acc, index, normals)
        new_normals = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    return new_vertices, index[faces], new_normals, index


def face_geometry(vertices, faces):
    """Unnormalised face normals (cross products, length = twice the area), (F, 3)."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def gouraud_normals(vertices, faces, valid=None):
    """Vertex normals by the Gouraud method: the angle-weighted mean of the unit normals of
    the incident faces (trimesh's ``weighted_vertex_normals``). Degenerate faces (``valid``
    False) do not vote. Vertices with no valid face get +z (they bound no patch)."""
    import trimesh

    cross = face_geometry(vertices, faces)
    length = np.linalg.norm(cross, axis=1)
    ok = length > 0 if valid is None else (valid & (length > 0))
    fn = np.zeros_like(cross)
    fn[ok] = cross[ok] / length[ok, None]
    angles = np.nan_to_num(trimesh.triangles.angles(vertices[faces]))
    angles[~ok] = 0.0
    normals = trimesh.geometry.weighted_vertex_normals(
        vertex_count=len(vertices), faces=faces, face_normals=fn, face_angles=angles)
    length = np.linalg.norm(normals, axis=1)
    normals[length < 0.5] = (0.0, 0.0, 1.0)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def prepare(vertices, faces, normals=None, uv=None, *, source="<arrays>",
            normal_source=None, weld_vertices=True) -> PreparedMesh:
    """Validate, weld and give normals to a mesh given as arrays.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    normals : (V, 3) float or None
        Per-vertex normals (normalised here); None computes Gouraud normals after welding.
    uv : (V, 2) float or None
        Per-vertex texture coordinates, kept per face corner.
    source : str
        Name used in error messages.
    """
    vertices, faces, normals = _check_arrays(source, vertices, faces, normals)
    corner_uv = None
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape == (len(vertices), 2):
            corner_uv = uv[faces]

    scale2 = float(np.sum(np.ptp(vertices, axis=0) ** 2))
    twice_area = np.linalg.norm(face_geometry(vertices, faces), axis=1)
    valid = twice_area > DEGENERATE_REL_AREA * max(scale2, 1e-300)
    if not valid.all():
        bad = np.flatnonzero(~valid)
        warnings.warn(f"{source}: dropped {len(bad)} degenerate (zero-area) faces "
                      f"(first: face {int(bad[0])}); they get no patch", MeshWarning, stacklevel=3)
    if not valid.any():
        raise MeshError(source, "every face is degenerate (zero area)")

    corners_in = len(vertices)
    if weld_vertices:
        vertices, faces, normals, _ = weld(vertices, faces, normals)
    if normals is None:
        normals = gouraud_normals(vertices, faces, valid)
        normal_source = "gouraud"
    return PreparedMesh(vertices=vertices, faces=faces, normals=normals, valid=valid,
                        corner_uv=corner_uv, normal_source=normal_source or "given",
                        source=source, corners_in=corners_in)


def load(path, normals="file", **kwargs) -> PreparedMesh:
    """Read and prepare a mesh file. ``normals="file"`` uses the file's normals when it has
    them (else Gouraud); ``normals="gouraud"`` always computes them."""
    if normals not in ("file", "gouraud"):
        raise MeshError(os.fspath(path), f"normals must be 'file' or 'gouraud', got {normals!r}")
    v, f, n, uv = read_mesh_file(path)
    if normals == "gouraud":
        n = None
    return prepare(v, f, n, uv, source=os.fspath(path),
                   normal_source="file" if n is not None else None, **kwargs)


# --------------------------------------------------------------------------------------
# Topology summary


def edge_topology(faces, valid=None):
    """Counts of edges by the number of faces that use them.

    Returns a dict: ``edges`` (distinct undirected edges), ``boundary`` (used once),
    ``interior`` (twice), ``non_manifold`` (three times or more)."""
    f = faces if valid is None else faces[valid]
    e = np.sort(np.stack([f, np.roll(f, -1, axis=1)], axis=-1).reshape(-1, 2), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    return {"edges": int(len(count)), "boundary": int(np.sum(count == 1)),
            "interior": int(np.sum(count == 2)), "non_manifold": int(np.sum(count > 2))}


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
