"""Mesh preparation: read, validate, weld and give normals to a triangle mesh.

Everything here is NumPy over whole arrays; the result, :class:`PreparedMesh`, is what the
surface construction (:mod:`sphere_patch.surface.paper`) is built from.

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

from ..cache import cached
from ..errors import MeshError
from ..surface.geometry import corner_angles, face_normals, unit_face_normals
from . import creases as _creases
from .topology import edge_topology, face_edges, position_ids, position_interior_edges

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
    welded : int
        Input vertices merged into others by welding (before any repair adds split corners:
        ``len(vertices)`` can exceed ``corners_in - welded`` by the corners that crease and
        fold repairs split off).
    sharp_mode : bool
        True when edges whose two faces see different normals at an end are made sharp
        (straight common boundary, :mod:`sphere_patch.mesh.creases`): set by ``crease_angle``,
        ``sharp_boundaries``, or a repair that split corners.
    sharp_boundaries : bool
        Boundary edges are sharp (straight) too, so that meshes that touch meet exactly.
    crease_angle : float or None
        The crease angle (degrees) the mesh was split with, or None.
    repairs : tuple of str
        What was changed in the input, one sentence each (also issued as MeshWarnings).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    valid: np.ndarray
    corner_uv: np.ndarray | None
    normal_source: str
    source: str
    corners_in: int
    welded: int = 0
    sharp_mode: bool = False
    sharp_boundaries: bool = False
    crease_angle: float | None = None
    repairs: tuple = ()

    @property
    def corners_welded(self) -> int:
        """How many input vertices were merged into others by welding (never negative: the
        corners that repairs split off afterwards are :attr:`corners_split`)."""
        return self.welded

    @property
    def corners_split(self) -> int:
        """Vertices added after welding by crease and fold repairs (split corners)."""
        return len(self.vertices) - (self.corners_in - self.welded)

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

    Kept in :mod:`sphere_patch.cache`, keyed by the file's bytes and its extension (which
    picks trimesh's reader): a second process reading the same file neither imports trimesh
    (about 0.6 s) nor parses the file again.
    """
    source = os.fspath(path)
    if not os.path.isfile(source):
        raise MeshError(source, "no such file")
    try:
        with open(source, "rb") as f:
            data = np.frombuffer(f.read(), np.uint8)
    except OSError as exc:
        raise MeshError(source, f"cannot read mesh ({exc.strerror})") from exc

    def build():
        v, f, n, uv = _read_with_trimesh(source)
        out = {"vertices": v, "faces": f}
        if n is not None:
            out["normals"] = n
        if uv is not None:
            out["uv"] = uv
        return out

    out = cached("mesh-file", [os.path.splitext(source)[1].lower(), data], build)
    return out["vertices"], out["faces"], out.get("normals"), out.get("uv")


def _read_with_trimesh(source):
    import trimesh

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
            raise MeshError(source, f"{bad} normals have NaN or Inf components; pass normals=None "
                                    "(for a file: normals='gouraud') to compute them")
        length = np.linalg.norm(normals, axis=1)
        used = np.zeros(len(vertices), bool)
        used[faces.ravel()] = True
        zero = used & (length <= 1e-12)
        if zero.any():
            raise MeshError(source, f"{int(zero.sum())} zero-length normals (first at vertex "
                                    f"{int(np.flatnonzero(zero)[0])}); pass normals=None (for a file: normals='gouraud') "
                                    "to compute them")
        normals = normals / np.where(length > 0, length, 1.0)[:, None]
    return vertices, faces, normals


def weld(vertices, faces, normals=None, cos_tol=WELD_COS):
    """Merge vertices that share a position (and, when normals are given, a normal).

    Returns ``(vertices, faces, normals, index)`` where ``index[old] = new``. Positions must
    be bit-identical to merge (what UV-seam splitting in files produces); normals agree when
    their cosine exceeds ``cos_tol``. The merged normal is the normalised mean.
    """
    pos_id = position_ids(vertices)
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
        length = np.linalg.norm(acc, axis=1, keepdims=True)
        new_normals = np.where(length > 0, acc / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    return new_vertices, index[faces], new_normals, index


def gouraud_normals(vertices, faces, valid=None):
    """Vertex normals by the Gouraud method: the angle-weighted mean of the unit normals of
    the incident faces (trimesh's ``weighted_vertex_normals``). Degenerate faces (``valid``
    False) do not vote. Vertices with no valid face get +z (they bound no patch)."""
    import trimesh

    cross = face_normals(vertices, faces)
    length = np.linalg.norm(cross, axis=1)
    ok = length > 0 if valid is None else (valid & (length > 0))
    fn = np.zeros_like(cross)
    fn[ok] = cross[ok] / length[ok, None]
    angles = corner_angles(vertices, faces)
    angles[~ok] = 0.0
    normals = trimesh.geometry.weighted_vertex_normals(
        vertex_count=len(vertices), faces=faces, face_normals=fn, face_angles=angles)
    length = np.linalg.norm(normals, axis=1)
    normals[length < 0.5] = (0.0, 0.0, 1.0)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _warn(source, repairs, message):
    repairs.append(message)
    warnings.warn(f"{source}: {message}", MeshWarning, stacklevel=4)


def duplicate_faces(faces, valid, pos):
    """(F,) bool: valid faces that repeat an earlier valid face's three positions (in any
    order or winding)."""
    idx = np.flatnonzero(valid)
    key = np.sort(pos[faces[idx]], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    dup = valid.copy()
    dup[idx[first]] = False
    return dup


def consistent_winding(vertices, faces, valid, normals=None):
    """Faces to flip so that every edge shared by two faces is traversed in opposite
    directions by them (consistent winding), per connected component, by position.

    Each component keeps the orientation that agrees with the given normals (area-weighted
    majority), else, when it is closed, the outward one (positive volume), else its
    area-weighted majority. Returns ``(flip (F,) bool, conflicts)``: ``conflicts`` counts
    edges that no choice makes consistent (non-orientable input). Vectorized: one
    breadth-first search (SciPy) and pointer jumping for the parities."""
    import scipy.sparse as sps
    from scipy.sparse.csgraph import breadth_first_order, connected_components


    F = len(faces)
    flip = np.zeros(F, bool)
    pos = position_ids(vertices)
    pf, pl, _ = position_interior_edges(vertices, faces, valid)
    if len(pf) == 0:
        return flip, 0
    fwd = pos[faces[pf, pl]] < pos[faces[pf, (pl + 1) % 3]]
    inconsistent = fwd[:, 0] == fwd[:, 1]
    if not inconsistent.any():
        return flip, 0
    data = np.concatenate([inconsistent, inconsistent]).astype(np.int64) + 1
    rows = np.concatenate([pf[:, 0], pf[:, 1]])
    cols = np.concatenate([pf[:, 1], pf[:, 0]])
    G = sps.csr_matrix((data, (rows, cols)), shape=(F, F))
    ncomp, comp = connected_components(G, directed=False)
    # a super-root (node F) joined to one face of every component: one BFS covers all
    _, rep = np.unique(comp, return_index=True)
    R = sps.csr_matrix((np.ones(2 * len(rep), np.int64),
                        (np.concatenate([np.full(len(rep), F), rep]),
                         np.concatenate([rep, np.full(len(rep), F)]))), shape=(F + 1, F + 1))
    G2 = sps.bmat([[G, None], [None, sps.csr_matrix((1, 1), dtype=np.int64)]]).tocsr() + R
    _, pred = breadth_first_order(G2, F, directed=False, return_predecessors=True)
    jump = np.where(pred < 0, np.arange(F + 1), pred)
    jump[F] = F
    par = np.zeros(F + 1, np.int64)
    has = pred[:F] >= 0
    par[:F][has] = (np.asarray(G2[np.flatnonzero(has), pred[:F][has]]).ravel() == 2)
    while np.any(jump != jump[jump]):
        par = par ^ par[jump]
        jump = jump[jump]
    par = par ^ par[jump]   # the root's parity (0) closes the chain
    par = par[:F].astype(bool)
    conflicts = int(np.count_nonzero((par[pf[:, 0]] ^ par[pf[:, 1]]) != inconsistent))
    # orientation of each component
    fn, area2 = unit_face_normals(vertices, faces)
    sign = np.where(par, -1.0, 1.0)
    w = np.where(valid, area2, 0.0)
    if normals is not None:
        agree = np.sign(np.einsum("fk,fk->f", fn, normals[faces].sum(axis=1)))
        score = np.bincount(comp, w * sign * agree, minlength=ncomp)
    else:
        p = vertices[faces]
        vol = np.einsum("fk,fk->f", p[:, 0], np.cross(p[:, 1], p[:, 2])) * sign
        face_e, _, a, b = face_edges(faces, valid)
        pa, pb = pos[a], pos[b]
        key = np.stack([np.minimum(pa, pb), np.maximum(pa, pb)], axis=1)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        open_comp = np.bincount(comp[face_e], (cnt[inv.ravel()] == 1).astype(float),
                                minlength=ncomp) > 0
        score = np.where(open_comp, np.bincount(comp, w * sign, minlength=ncomp),
                         np.bincount(comp, np.where(valid, vol, 0.0), minlength=ncomp))
    flip = par ^ (score[comp] < 0)
    return flip & valid, conflicts


def repair_guides(vertices, faces, normals, valid, given, min_cos):
    """Corners whose normal points against (or along) their face, ``n . N <= min_cos``, where
    the guide field folds. Given normals that point against most of their faces are flipped;
    the normals of the remaining bad vertices are replaced by the Gouraud normal; corners
    still bad get their own vertex with the face normal (a split corner: sharp edges keep
    them crack-free). Returns ``(vertices, faces, normals, messages)``."""
    msgs = []
    fn, _ = unit_face_normals(vertices, faces)
    cosines = lambda nrm: np.einsum("fk,fik->fi", fn, nrm[faces])
    c = cosines(normals)
    bad = (c <= min_cos) & valid[:, None]
    if not bad.any():
        return vertices, faces, normals, msgs
    normals = normals.copy()
    if given:
        ang = corner_angles(vertices, faces)
        score = np.zeros(len(vertices))
        np.add.at(score, faces[valid].ravel(), (ang * c)[valid].ravel())
        flip = np.zeros(len(vertices), bool)
        flip[np.unique(faces[bad])] = True
        flip &= score < 0
        if flip.any():
            normals[flip] *= -1.0
            msgs.append(f"flipped {int(flip.sum())} vertex normals that pointed against "
                        "their faces")
            c = cosines(normals)
            bad = (c <= min_cos) & valid[:, None]
        if bad.any():
            bv = np.unique(faces[bad])
            normals[bv] = gouraud_normals(vertices, faces, valid)[bv]
            msgs.append(f"replaced {len(bv)} vertex normals at nearly 90 degrees or more to a "
                        "face (n . N <= %g, the guide field folds) by Gouraud normals" % min_cos)
            c = cosines(normals)
            bad = (c <= min_cos) & valid[:, None]
    if bad.any():
        f, l = np.nonzero(bad)
        new = len(vertices) + np.arange(len(f))
        vertices = np.concatenate([vertices, vertices[faces[f, l]]])
        normals = np.concatenate([normals, fn[f]])
        faces = faces.copy()
        faces[f, l] = new
        msgs.append(f"split {len(f)} corners that no vertex normal fits (a fold: n . N <= "
                    f"{min_cos:g} for every candidate) off with their face's normal; their "
                    "edges are made sharp (straight)")
    return vertices, faces, normals, msgs


#: A mesh whose extent is below this fraction of its largest coordinate (2^-12: under 2048
#: float32 steps across) is warned about: Mitsuba's world coordinates are float32.
FLOAT32_MIN_SPAN = 2.0 ** -12

#: Corners with n . N at or below this (about 89.4 degrees) fold the guide field: repaired.
GUIDE_MIN_COS = 1e-2


def prepare(vertices, faces, normals=None, uv=None, *, source="<arrays>",
            normal_source=None, weld_vertices=True, crease_angle=None,
            sharp_boundaries=False, repair=True) -> PreparedMesh:
    """Validate, weld, repair and give normals to a mesh given as arrays (see
    :func:`_prepare` for the parameters).

    Kept in :mod:`sphere_patch.cache`, keyed by every argument, when the arrays are numeric
    (anything else goes to :func:`_prepare`, which says what is wrong with it): a second
    process preparing the same mesh does no welding or repairs and imports neither trimesh
    nor SciPy. The MeshWarnings that preparing issued are stored with the result and issued
    again on every hit, so a cached mesh warns as a fresh one does."""
    kwargs = dict(source=source, normal_source=normal_source, weld_vertices=weld_vertices,
                  crease_angle=crease_angle, sharp_boundaries=sharp_boundaries, repair=repair)
    arrays = [vertices, faces, normals, uv]
    numeric = all(a is None or (isinstance(a, np.ndarray) and a.dtype.kind in "biuf")
                  for a in arrays)
    if not numeric:
        return _prepare(vertices, faces, normals, uv, **kwargs)
    built = []

    def build():
        issued = []   # (no catch_warnings: its global state is not thread-safe, and Mitsuba
        prep = _prepare(vertices, faces, normals, uv, issued=issued, **kwargs)   # loads
        built.append(True)                                           # shapes on threads)
        return _prepared_arrays(prep, issued)

    out = cached("prepared-mesh", [[a if a is not None else "none" for a in arrays], kwargs],
                 build)
    if not built:   # a hit: the warnings that preparing it issued
        for message in out["warnings"]:
            warnings.warn(str(message), MeshWarning, stacklevel=2)
    return _prepared_from_arrays(out)


def _prepared_arrays(prep, issued):
    """A :class:`PreparedMesh` and the MeshWarnings its preparation issued, as the numeric
    and string arrays :mod:`sphere_patch.cache` stores."""
    out = {f.name: getattr(prep, f.name) for f in dataclasses.fields(prep)}
    if out["corner_uv"] is None:
        del out["corner_uv"]
    out["crease_angle"] = np.nan if prep.crease_angle is None else prep.crease_angle
    out["repairs"] = np.array(prep.repairs, dtype=str)
    out["warnings"] = np.array(issued, dtype=str)
    return out


def _prepared_from_arrays(a):
    crease = float(a["crease_angle"])
    return PreparedMesh(vertices=a["vertices"], faces=a["faces"], normals=a["normals"],
                        valid=a["valid"], corner_uv=a.get("corner_uv"),
                        normal_source=str(a["normal_source"]), source=str(a["source"]),
                        corners_in=int(a["corners_in"]), welded=int(a["welded"]),
                        sharp_mode=bool(a["sharp_mode"]),
                        sharp_boundaries=bool(a["sharp_boundaries"]),
                        crease_angle=None if np.isnan(crease) else crease,
                        repairs=tuple(str(r) for r in a["repairs"]))


def _prepare(vertices, faces, normals=None, uv=None, *, source="<arrays>",
             normal_source=None, weld_vertices=True, crease_angle=None,
             sharp_boundaries=False, repair=True, issued=None) -> PreparedMesh:
    """Validate, weld, repair and give normals to a mesh given as arrays. ``issued``, a list:
    the text of every MeshWarning issued is appended to it, in order.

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
    crease_angle : float or None
        Degrees. Interior edges whose faces' normals differ by more are creases: the corners on
        either side get their own (Gouraud) normals, and every edge whose two faces see
        different normals at an end (creases, split corners from the file, a cone's apex) is
        *sharp*: both patches keep the straight edge as their common boundary, so nothing
        cracks. ``180`` joins split corners only. None (default): the paper's construction
        everywhere (split corners crack; a MeshWarning says where).
    sharp_boundaries : bool
        Boundary edges are straight too, so that separate meshes that touch meet exactly.
    repair : bool
        Drop duplicate faces, make the winding consistent and fix normals that fold the guide
        field (each with a MeshWarning saying what changed). Degenerate faces are always
        dropped.

    Refused (:class:`MeshError`): empty meshes, NaN/Inf coordinates or normals, zero-length
    normals, out-of-range or non-integer indices, bad shapes, every face degenerate.
    """
    vertices, faces, normals, = _check_arrays(source, vertices, faces, normals)
    if crease_angle is not None:
        try:
            crease_angle = float(crease_angle)
        except (TypeError, ValueError):
            raise MeshError(source, f"crease_angle must be a number of degrees, got {crease_angle!r}")
        if not (0.0 <= crease_angle <= 180.0):
            raise MeshError(source, f"crease_angle must be in [0, 180] degrees, got {crease_angle:g}")
    repairs = []
    corner_uv = None
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape == (len(vertices), 2):
            corner_uv = uv[faces]

    scale2 = float(np.sum(np.ptp(vertices, axis=0) ** 2))
    twice_area = np.linalg.norm(face_normals(vertices, faces), axis=1)
    valid = twice_area > DEGENERATE_REL_AREA * max(scale2, 1e-300)
    if not valid.all():
        bad = np.flatnonzero(~valid)
        _warn(source, repairs, f"dropped {len(bad)} degenerate (zero-area) faces "
                               f"(first: face {int(bad[0])}); they get no patch")
    if not valid.any():
        raise MeshError(source, "every face is degenerate (zero area)")

    extent = float(np.ptp(vertices, axis=0).max())
    far = float(np.abs(vertices).max())
    if extent < FLOAT32_MIN_SPAN * far:
        _warn(source, repairs, f"the mesh spans {extent:.3g} at distance {far:.3g} from the "
                               f"origin: {extent / (far * 2.0 ** -23):.0f} float32 steps. "
                               "Evaluation is float64, and rays are traced in a frame "
                               "centred on the mesh, but a Mitsuba scene rounds cameras, "
                               "lights, other shapes and hit points to float32 in world "
                               "coordinates; move the scene near the origin for full "
                               "precision")

    if repair:
        pos = position_ids(vertices)
        dup = duplicate_faces(faces, valid, pos)
        if dup.any():
            valid = valid & ~dup
            _warn(source, repairs, f"dropped {int(dup.sum())} duplicate faces (same three "
                                   f"positions as an earlier face; first: face "
                                   f"{int(np.flatnonzero(dup)[0])}); they get no patch")

    corners_in = len(vertices)
    if weld_vertices:
        vertices, faces, normals, _ = weld(vertices, faces, normals)
    welded = corners_in - len(vertices)

    if repair:
        flip, conflicts = consistent_winding(vertices, faces, valid, normals)
        if flip.any():
            faces = faces.copy()
            faces[flip] = faces[flip][:, [0, 2, 1]]
            if corner_uv is not None:
                corner_uv = corner_uv.copy()
                corner_uv[flip] = corner_uv[flip][:, [0, 2, 1]]
            _warn(source, repairs, f"reversed the winding of {int(flip.sum())} faces to agree "
                                   "with their neighbours (inconsistent winding; their corners "
                                   "1 and 2 are swapped, face rows are kept)")
        if conflicts:
            _warn(source, repairs, f"{conflicts} edges join faces of opposite winding that no "
                                   "reorientation fixes (a non-orientable surface)")
        topo = edge_topology(faces, valid)
        if topo["non_manifold"]:
            _warn(source, repairs, f"{topo['non_manifold']} non-manifold edges (three or more "
                                   "faces); each patch there is built from its own corners, and "
                                   "rays are not walked across them")

    given = normals is not None
    if normals is None:
        normals = gouraud_normals(vertices, faces, valid)
        normal_source = "gouraud"
    creases = 0
    if crease_angle is not None:
        vertices, faces, normals, creases = _creases.split_creases(
            vertices, faces, normals, valid, crease_angle)
    sharp_mode = crease_angle is not None or bool(sharp_boundaries)
    if repair:
        nv = len(vertices)
        vertices, faces, normals, msgs = repair_guides(vertices, faces, normals, valid, given,
                                                       GUIDE_MIN_COS)
        for msg in msgs:
            _warn(source, repairs, msg)
        if len(vertices) > nv:
            sharp_mode = True
    split_warning = None
    if not sharp_mode and (given or not weld_vertices):
        split = _creases.sharp_edges(vertices, faces, valid).any(axis=1).sum()
        if split:
            split_warning = (f"{source}: {int(split)} faces have an edge whose two faces give "
                             "different normals to one of its ends (split corners): the paper's "
                             "patches crack there. Pass crease_angle (180 to only join split "
                             "corners) to make such edges sharp and crack-free")
            warnings.warn(split_warning, MeshWarning, stacklevel=3)
    if issued is not None:   # every _warn is one of the repairs; the split corners come last
        issued.extend(f"{source}: {message}" for message in repairs)
        if split_warning is not None:
            issued.append(split_warning)
    return PreparedMesh(vertices=vertices, faces=faces, normals=normals, valid=valid,
                        corner_uv=corner_uv, normal_source=normal_source or "given",
                        source=source, corners_in=corners_in, welded=welded,
                        sharp_mode=sharp_mode,
                        sharp_boundaries=bool(sharp_boundaries), crease_angle=crease_angle,
                        repairs=tuple(repairs))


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

