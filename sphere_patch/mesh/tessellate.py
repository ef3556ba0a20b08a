"""Crack-free tessellation of the patches, uniform or error-bounded (vectorized over patches).

Every patch is cut on its own barycentric pattern (a *template*) chosen by its level n
(segments per edge inside the patch) and the subdivision counts ``m_0, m_1, m_2`` of its three
edges (edge e joins corners e and e+1):

* ``m_e == n`` on all three edges: the regular grid of :func:`barycentric_grid`;
* otherwise (edges with more segments, ``m_e >= n``), for ``n >= 3``: the grid points of
  level n strictly inside the patch (a regular grid of level n - 3 on a smaller, parallel
  triangle), and a ring of one row between it and the boundary: at each corner the regular
  grid's two triangles, along each edge the inner side (n - 2 points) zipped to the edge's
  points (a zipper between two rows of points on parallel lines gives only positively
  oriented triangles); with ``m_e == n`` everywhere this is the regular grid again;
* for ``n <= 2``: a fan from the patch's centroid to the boundary points.

An edge shared by two patches gets one count, the larger of their levels, and its points
(at steps k / m_e) are the same vertices for both: the tessellation is watertight wherever
the surface is crack-free. Edges are matched by vertex id, and sharp edges
(:mod:`sphere_patch.mesh.creases`, straight and crack-free between split corners) by position;
points at one position are evaluated once, so split corners and crease edges have
bit-identical positions on both sides.

The error-bounded mode (:func:`adaptive_levels`) picks n per patch so that the parametric
distance ``|A(b) - r_s(b)|`` between each output triangle (A the affine interpolation of its
corners) and the surface point at the same barycentrics is at most ``max_error``. That
distance bounds the Hausdorff distance between mesh and surface both ways (every mesh point
has the surface point r_s(b) that close, and every surface point the mesh point A(b)). It is
verified on every output triangle at the points of its barycentric grid of
:data:`SAMPLE_STEPS` steps (:func:`triangle_errors`); for an error that is quadratic over the
triangle (the leading term of the interpolation error of a smooth surface) the maximum over
the triangle exceeds the maximum over those points by at most :data:`QUADRATIC_FACTOR`, so the
sampled error is held to ``max_error / QUADRATIC_FACTOR``.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..errors import MeshError
from ..surface.geometry import barycentric_grid, grid_weights
from .topology import position_ids

#: Patch levels (segments per edge) the error-bounded mode chooses from: every integer to 8,
#: then about four per octave, so a level overshoots what is needed by at most 25 %.
LEVELS = np.array(sorted({1, 2, 3} | {k << a for k in (4, 5, 6, 7) for a in range(9)}
                         | {1024}))
LEVELS = LEVELS[LEVELS <= 1024]
MAX_LEVEL = int(LEVELS[-1])
#: Steps per edge of the sampling grid on every output triangle (12 points besides corners).
SAMPLE_STEPS = 4
#: For E(l) = sum_{i<j} l_i l_j c_ij (a quadratic vanishing at the corners), max over the
#: triangle / max over the grid of D steps is at most D^2 / (D^2 - 1) (16/15 for D = 4: the
#: all-equal c_ij, largest at the centroid, which the grid misses; tests/test_tessellated.py
#: checks the ratio by optimisation).
QUADRATIC_FACTOR = SAMPLE_STEPS ** 2 / (SAMPLE_STEPS ** 2 - 1)
#: Level of the first estimate of each patch's error (its regular grid of this many segments).
BASE_LEVEL = 2
#: Rounds of verification and refinement before giving up.
MAX_ROUNDS = 24
#: From this round on, patches still over the bound aim at it divided by ZIPPER_FACTOR (how
#: much worse the zipped ring to a finer neighbour can be than the patch's own grid: up to
#: 1.5x on spot).
SETTLE_ROUNDS = 4
ZIPPER_FACTOR = 1.5
#: The most triangles an error-bounded tessellation may have.
MAX_TRIANGLES = 20_000_000
#: Points per Dr.Jit evaluation launch (bounds the memory of one launch).
CHUNK = 1_000_000




# --------------------------------------------------------------------------------------
# Templates: the pattern of one patch


@dataclasses.dataclass(frozen=True)
class Template:
    """One patch's pattern. ``bary`` (G, 3) barycentric coordinates of its points; ``kind``
    (G,) 0 corner, 1 edge point, 2 inner point; ``where`` (G,) the corner or edge; ``step``
    (G,) for edge points, steps from the edge's first corner (edge e: corner e); ``tris``
    (T, 3) counter-clockwise like the face."""

    bary: np.ndarray
    kind: np.ndarray
    where: np.ndarray
    step: np.ndarray
    tris: np.ndarray


def _boundary(m):
    """The boundary points of a patch whose edges have ``m`` (3,) segments: corners and edge
    points in counter-clockwise order from corner 0, as (bary, kind, where, step); edge
    coordinates are exact quotients (k / m_e), the same on both sides of a shared edge."""
    bary, kind, where, step = [], [], [], []
    for e in range(3):
        me = int(m[e])
        k = np.arange(me)                            # corner e, then the edge's inner points
        b = np.zeros((me, 3))
        b[:, e] = (me - k) / me
        b[:, (e + 1) % 3] = k / me
        bary.append(b)
        kind.append(np.where(k == 0, 0, 1))
        where.append(np.full(me, e))
        step.append(k)
    return (np.concatenate(bary), np.concatenate(kind), np.concatenate(where),
            np.concatenate(step))


def _zipper(t_outer, t_inner):
    """Triangles of the strip between two rows of points on parallel lines (``t_outer`` (a,),
    ``t_inner`` (b,), their increasing positions along the lines). Returns (T, 3) indices,
    outer points as 0..a-1 and inner points as a..a+b-1, counter-clockwise when the inner row
    lies to the left of the outer row's direction. Each triangle advances one row by one
    segment, the rows' segments taken in the order of their midpoints: of the two diagonals
    a step can add, that picks the shorter (a Delaunay-like strip, no needless shear)."""
    a, b = len(t_outer), len(t_inner)
    mid = np.concatenate([0.5 * (t_outer[1:] + t_outer[:-1]), 0.5 * (t_inner[1:] + t_inner[:-1])])
    outer = np.concatenate([np.ones(a - 1, bool), np.zeros(b - 1, bool)])
    outer = outer[np.argsort(mid, kind="stable")]
    i = np.cumsum(outer)                             # outer index after each step
    j = np.cumsum(~outer)                            # inner index after each step
    return np.where(outer[:, None],
                    np.stack([i - 1, i, a + j], axis=1),          # (O_i-1, O_i, I_j)
                    np.stack([i, a + j, a + j - 1], axis=1))      # (O_i, I_j, I_j-1)


@functools.lru_cache(maxsize=4096)
def template(n: int, m0: int, m1: int, m2: int) -> Template:
    """The pattern of a patch of level ``n`` whose edges have ``m0, m1, m2`` segments (see
    the module docstring). Cached: a mesh uses a few hundred distinct ones."""
    m = (m0, m1, m2)
    if m0 == m1 == m2 == n:
        w = grid_weights(n)
        nz = w > 0
        corner = nz.sum(axis=1) == 1
        edge = nz.sum(axis=1) == 2
        kind = np.where(corner, 0, np.where(edge, 1, 2))
        # edge e (corners e, e+1) is where corner e+2 has no weight
        e = np.argmin(w, axis=1)
        e = (e + 1) % 3
        where = np.where(corner, np.argmax(w, axis=1), np.where(edge, e, -1))
        step = np.where(edge, w[np.arange(len(w)), (e + 1) % 3], 0)
        _, tris = barycentric_grid(n)
        return Template(w / n, kind, where, step, tris)
    if min(m) < n:
        raise ValueError(f"edge segments {m} must be at least the patch level {n}")
    bary, kind, where, step = _boundary(m)
    B = len(bary)
    if n <= 2:
        # a fan from the centroid over the boundary loop
        bary = np.vstack([bary, np.full((1, 3), 1.0 / 3.0)])
        loop = np.arange(B)
        tris = np.stack([np.full(B, B), loop, np.roll(loop, -1)], axis=1)
        return Template(bary, np.append(kind, 2), np.append(where, -1), np.append(step, 0),
                        tris)
    # inner grid: level n - 3 on the triangle of the level-n points with every weight >= 1
    wi = grid_weights(n - 3)
    _, inner_tris = barycentric_grid(n - 3)
    first_corner = np.concatenate([[0], np.cumsum(m)])     # boundary index of corner e
    tris = [inner_tris + B]
    for e in range(3):
        # inner row e: the inner points with weight 1 on corner e+2 (the level-n grid's row
        # next to edge e, without its two ends), from corner e's side, placed along the edge
        # by their projection onto it (b_{e+1} + b_{e+2} / 2)
        side = np.flatnonzero(wi[:, (e + 2) % 3] == 0)
        side = side[np.argsort(wi[side, (e + 1) % 3])]
        t_inner = (wi[side, (e + 1) % 3] + 1.5) / n
        # outer row: the edge's points without its corners, zipped to the inner row
        outer = first_corner[e] + np.arange(1, m[e])
        z = _zipper(np.arange(1, m[e]) / m[e], t_inner)
        tris.append(np.concatenate([outer, B + side])[z])
        # corner e as in the regular grid: the corner triangle (c, P, Q) and (P, inner, Q),
        # P and Q the edge points next to it (the short diagonal PQ, not the long c-inner)
        c = first_corner[e]
        P, Q = c + 1, (c - 1) % B
        tris.append(np.array([[c, P, Q], [P, B + side[0], Q]]))
    bary = np.vstack([bary, (wi + 1) / n])
    G = len(wi)
    return Template(bary, np.append(kind, np.full(G, 2)), np.append(where, np.full(G, -1)),
                    np.append(step, np.zeros(G, np.int64)), np.concatenate(tris))


# --------------------------------------------------------------------------------------
# Plan: which points, shared how, and the triangles


@dataclasses.dataclass(frozen=True)
class Plan:
    """The connectivity of a tessellation, before anything is evaluated.

    Attributes
    ----------
    point_face, point_bary : (P,), (P, 3)
        Where each distinct *position* is evaluated (points shared by patches appear once).
    vertex_point, vertex_occ : (V,), (V,)
        The position of each output vertex, and one of its incidences (below). Vertices are points as the patches see them by
        vertex id: the two sides of a sharp edge or split corner are two vertices (their own
        normals) at one position.
    occ_face, occ_bary, occ_vertex : (K,), (K, 3), (K,)
        Every (patch, point) incidence, and its vertex (normals are averaged over them).
    triangles, tri_occ : (T, 3), (T, 3)
        Vertex indices, counter-clockwise like the faces, and the corners' incidences (whence
        the properties ``tri_face`` (T,), each triangle's patch, and ``tri_bary`` (T, 3, 3),
        its corners' barycentric coordinates in that patch).
    levels, edge_segments : (F,), (F, 3)
        n of each patch and m_e of its edges (0 for dropped faces).
    """

    point_face: np.ndarray
    point_bary: np.ndarray
    vertex_point: np.ndarray
    vertex_occ: np.ndarray
    occ_face: np.ndarray
    occ_bary: np.ndarray
    occ_vertex: np.ndarray
    triangles: np.ndarray
    tri_occ: np.ndarray
    levels: np.ndarray
    edge_segments: np.ndarray

    @property
    def tri_face(self):
        return self.occ_face[self.tri_occ[:, 0]]

    @property
    def tri_bary(self):
        return self.occ_bary[self.tri_occ]


def _edge_ids(lo, hi):
    """Ids of the distinct (lo, hi) pairs, (S,) for S slots."""
    _, inv = np.unique(np.stack([lo, hi], axis=1), axis=0, return_inverse=True)
    return inv.ravel()


def _slots(faces, fids, sharp, pos):
    """Per valid face-edge slot (F', 3): the edge id by vertex id, whether its first corner
    is the edge's lower end by vertex id, and the same by the *position* matching (sharp
    edges by position ids, others by vertex ids, in two separate ranges)."""
    a = faces[fids]
    b = np.roll(a, -1, axis=1)
    v_id = _edge_ids(np.minimum(a, b).ravel(), np.maximum(a, b).ravel()).reshape(a.shape)
    v_first_lo = a < b
    if sharp is None:
        return v_id, v_first_lo, v_id, v_first_lo
    sh = sharp[fids]
    pa, pb = pos[a], pos[b]
    lo = np.where(sh, np.minimum(pa, pb), np.minimum(a, b))
    hi = np.where(sh, np.maximum(pa, pb), np.maximum(a, b))
    p_id = _edge_ids(np.where(sh, -1 - lo, lo).ravel(), hi.ravel()).reshape(a.shape)
    return v_id, v_first_lo, p_id, np.where(sh, pa < pb, v_first_lo)


def _edge_segments(p_id, fids, levels, F):
    """(F, 3) segments of every edge slot: the largest level among the patches that share the
    edge (``p_id`` (F', 3) the edge ids of the valid faces ``fids``); 0 on dropped faces."""
    m = np.zeros(int(p_id.max()) + 1 if p_id.size else 0, np.int64)
    np.maximum.at(m, p_id.ravel(), np.repeat(levels[fids], 3))
    out = np.zeros((F, 3), np.int64)
    out[fids] = m[p_id]
    return out


def plan(faces, valid, levels, sharp=None, vertices=None) -> Plan:
    """The tessellation of the valid faces with ``levels`` (F,) segments per patch, each edge
    at the largest level of its patches. ``sharp`` (F, 3) flags edges matched by position
    (``vertices`` needed then); corners at one position always share their position."""
    faces = np.asarray(faces, np.int64)
    levels = np.asarray(levels, np.int64)
    fids = np.flatnonzero(valid)
    if (levels[fids] < 1).any() or (levels[fids] > MAX_LEVEL).any():
        raise ValueError(f"levels must lie in [1, {MAX_LEVEL}]")
    V = int(faces.max()) + 1 if faces.size else 0
    if vertices is None:
        pos, sharp = np.arange(V), None
    else:
        pos = position_ids(vertices)
    v_id, v_first_lo, p_id, p_first_lo = _slots(faces, fids, sharp, pos)
    segs = _edge_segments(p_id, fids, levels, len(faces))
    S = MAX_LEVEL + 1
    E = max(int(v_id.max()), int(p_id.max())) + 1 if v_id.size else 0
    inner_base = V + E * S                           # keys: corners, edge points, inner points
    combos, combo_of = np.unique(np.column_stack([levels[fids], segs[fids]]), axis=0,
                                 return_inverse=True)
    combo_of = combo_of.ravel()
    occ_f, occ_b, pkeys, vkeys, tris = [], [], [], [], []
    base = 0
    for c, (n, m0, m1, m2) in enumerate(combos):     # a few hundred patterns at most
        rows = np.flatnonzero(combo_of == c)         # rows into fids
        tp = template(int(n), int(m0), int(m1), int(m2))
        f = fids[rows]
        G = len(tp.bary)
        pk = np.empty((len(f), G), np.int64)
        vk = np.empty((len(f), G), np.int64)
        corner = tp.kind == 0
        vid = faces[f][:, tp.where[corner]]
        vk[:, corner] = vid
        pk[:, corner] = pos[vid]
        edge = tp.kind == 1
        if edge.any():
            e, k = tp.where[edge], tp.step[edge]
            me = segs[f][:, e]                       # (f, Ge)
            for key, ids, first_lo in ((vk, v_id, v_first_lo), (pk, p_id, p_first_lo)):
                step = np.where(first_lo[rows][:, e], k, me - k)
                key[:, edge] = V + ids[rows][:, e] * S + step
        inner = tp.kind == 2
        if inner.any():
            local = inner_base + base + np.arange(len(f))[:, None] * G + np.flatnonzero(inner)
            vk[:, inner] = local
            pk[:, inner] = local
        occ_f.append(np.repeat(f, G))
        occ_b.append(np.tile(tp.bary, (len(f), 1)))
        pkeys.append(pk.ravel())
        vkeys.append(vk.ravel())
        tris.append((base + G * np.arange(len(f))[:, None, None] + tp.tris[None]).reshape(-1, 3))
        base += len(f) * G
    def cat(parts, shape, dtype=None):
        """Concatenate the per-pattern parts, emptying the list (the parts are freed)."""
        out = np.concatenate(parts) if parts else np.zeros(shape)
        parts.clear()
        return out if dtype is None else out.astype(dtype, copy=False)

    # indices as int32 where they fit (they are most of the memory of a large plan)
    index = np.int32 if base < 2 ** 31 else np.int64
    occ_f = cat(occ_f, (0,), np.int64)
    occ_b = cat(occ_b, (0, 3))
    tris = cat(tris, (0, 3), index)
    _, v_first, vertex_of = np.unique(cat(vkeys, (0,)), return_index=True, return_inverse=True)
    vertex_of = vertex_of.ravel().astype(index)
    if sharp is None and (pos == np.arange(V)).all():   # no two vertices at one position:
        pkeys.clear()                                   # positions are the vertices
        p_first, point_of = v_first, vertex_of
    else:
        _, p_first, point_of = np.unique(cat(pkeys, (0,)), return_index=True,
                                         return_inverse=True)
        point_of = point_of.ravel().astype(index)
    return Plan(point_face=occ_f[p_first], point_bary=occ_b[p_first],
                vertex_point=point_of[v_first], vertex_occ=v_first, occ_face=occ_f, occ_bary=occ_b,
                occ_vertex=vertex_of, triangles=vertex_of[tris], tri_occ=tris,
                levels=np.where(valid, levels, 0), edge_segments=segs)


def grid_points(faces, valid, segments):
    """The distinct points of the uniform tessellation (every patch and edge at ``segments``)
    of the valid faces, matched by vertex id: ``(face_of, bary, triangles)``, each point as
    (face id, barycentrics) on one face that has it, and the triangles ``(T, 3)`` indexing
    them, ``segments**2`` per valid face. For evaluators other than the patches'."""
    s = int(segments)
    if s < 1:
        raise ValueError("segments must be >= 1")
    p = plan(faces, valid, np.full(len(faces), s))
    return p.occ_face[p.vertex_occ], p.occ_bary[p.vertex_occ], p.triangles


# --------------------------------------------------------------------------------------
# Evaluation, verification, and the two modes


def _evaluate(fn, face, bary, chunk=CHUNK):
    """``fn(face, bary)`` (a PatchMesh's evaluate or normal) in launches of ``chunk`` points."""
    out = np.empty((len(face), 3))
    for a in range(0, len(face), chunk):             # chunks bound one launch's memory
        out[a:a + chunk] = fn(face[a:a + chunk], bary[a:a + chunk])
    return out


def vertex_normals(patch_mesh, p: Plan):
    """(V, 3) unit normals: at each vertex the normalised mean of its patches' own surface
    normals there. Where the surface is tangent-continuous (inside a patch, at its corners,
    ``method="smooth"``, spheres) that is the exact normal; on the edges of the paper's
    patches, whose normals jump, it is the mean of the two sides."""
    n = _evaluate(patch_mesh.normal, p.occ_face[p.vertex_occ], p.occ_bary[p.vertex_occ])
    V = len(n)
    shared = np.flatnonzero(np.bincount(p.occ_vertex, minlength=V)[p.occ_vertex] > 1)
    if len(shared):   # vertices on patch edges: the mean over their incidences
        ns = _evaluate(patch_mesh.normal, p.occ_face[shared], p.occ_bary[shared])
        vertex, slot = np.unique(p.occ_vertex[shared], return_inverse=True)
        acc = np.stack([np.bincount(slot.ravel(), ns[:, k], len(vertex)) for k in range(3)], 1)
        length = np.linalg.norm(acc, axis=1, keepdims=True)
        # opposite normals cancel only at folds of a non-orientable input: keep one side's
        ok = length[:, 0] > 1e-6
        n[vertex[ok]] = acc[ok] / length[ok]
    return n


def _sample_weights(steps=SAMPLE_STEPS):
    """(M, 3) weights of the sampling grid's points other than the triangle's corners."""
    w = grid_weights(steps)
    return w[w.max(axis=1) < steps] / steps


def triangle_errors(patch_mesh, tri_face, tri_bary, tri_points, chunk=CHUNK):
    """(T,) largest sampled parametric error of each triangle: ``|A(l) - r_s(b(l))|`` over the
    points l of its grid of :data:`SAMPLE_STEPS` steps, A the affine interpolation of its
    corners ``tri_points`` (T, 3, 3) and ``b(l)`` that of their barycentrics ``tri_bary``
    (T, 3, 3) in patch ``tri_face`` (T,)."""
    lam = _sample_weights()
    M = len(lam)
    out = np.empty(len(tri_face))
    step = max(1, chunk // M)
    for a in range(0, len(tri_face), step):          # chunks of triangles, not a loop over them
        sl = slice(a, a + step)
        b = np.matmul(lam, tri_bary[sl]).reshape(-1, 3)
        flat = np.matmul(lam, tri_points[sl])
        surf = patch_mesh.evaluate(np.repeat(tri_face[sl], M), b).reshape(flat.shape)
        out[sl] = np.linalg.norm(flat - surf, axis=2).max(axis=1)
    return out


def _ladder(x):
    """The least of :data:`LEVELS` >= x (elementwise; MAX_LEVEL + 1 where none is)."""
    i = np.searchsorted(LEVELS, np.ceil(np.asarray(x, np.float64) - 1e-9))
    return np.where(i < len(LEVELS), LEVELS[np.minimum(i, len(LEVELS) - 1)], MAX_LEVEL + 1)


def patch_errors(patch_mesh, fids, patterns):
    """(len(fids),) the largest sampled error over the triangles of each patch ``fids`` cut
    on its pattern ``patterns`` (len(fids), 4) (level and edge segments, :func:`template`),
    its points evaluated on the patch itself. Where a neighbour shares them, the final mesh
    takes them from one side; the surface is crack-free, so that moves them by rounding."""
    if len(fids) == 0:
        return np.zeros(0)
    combos, combo_of = np.unique(patterns, axis=0, return_inverse=True)
    face, bary, tri_face, tri_bary, tri_local, owner = [], [], [], [], [], []
    base = 0
    for c, pattern in enumerate(combos):           # a few hundred patterns at most: gather
        rows = np.flatnonzero(combo_of.ravel() == c)
        f = fids[rows]
        tp = template(*map(int, pattern))
        G, T = len(tp.bary), len(tp.tris)
        face.append(np.repeat(f, G))
        bary.append(np.tile(tp.bary, (len(f), 1)))
        tri_face.append(np.repeat(f, T))
        tri_bary.append(np.tile(tp.bary[tp.tris], (len(f), 1, 1)))
        tri_local.append((base + G * np.arange(len(f))[:, None, None] + tp.tris).reshape(-1, 3))
        owner.append(np.repeat(rows, T))
        base += len(f) * G
    pts = _evaluate(patch_mesh.evaluate, np.concatenate(face), np.concatenate(bary))
    err = triangle_errors(patch_mesh, np.concatenate(tri_face), np.concatenate(tri_bary),
                          pts[np.concatenate(tri_local)])
    out = np.zeros(len(fids))
    np.maximum.at(out, np.concatenate(owner), err)
    return out


def _predict(error, n, target):
    """Level at which an error ``error`` at level ``n`` falls to ``target``, assuming it falls
    like 1/n^2 (second order), as a ladder level."""
    want = n * np.sqrt(np.maximum(error, 0.0) / target)
    return np.maximum(_ladder(want), 1)


@dataclasses.dataclass(frozen=True)
class Tessellation:
    """A tessellation and what is known of its error.

    ``vertices`` (V, 3), ``normals`` (V, 3) unit, ``faces`` (T, 3); ``plan`` its
    :class:`Plan` (``plan.tri_face``, ``plan.tri_bary`` map triangles back to the patches);
    ``sampled_error`` the largest parametric error found at the sampling points (None for a
    uniform tessellation, which is not measured); ``error_bound`` that times
    :data:`QUADRATIC_FACTOR`; ``max_error`` the bound asked for (or None)."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    plan: Plan
    sampled_error: float | None = None
    error_bound: float | None = None
    max_error: float | None = None


def adaptive_levels(patch_mesh, max_error, max_triangles=MAX_TRIANGLES):
    """Per-patch levels whose tessellation keeps every triangle within ``max_error`` (scene
    units) of the surface, and that tessellation's plan and vertex positions.

    Each patch's error is first measured on its regular grid of :data:`BASE_LEVEL` segments
    and extrapolated at second order to a level (:func:`_predict`); then every output
    triangle is verified (:func:`triangle_errors`), and patches with a triangle above
    ``max_error / QUADRATIC_FACTOR`` get the level their measured error predicts, at least
    one more, until none has one. Refining a patch gives its neighbours' shared edges more
    segments, and the zipped ring that then joins them to their own grid can be worse than
    their regular grid (up to 1.5x on spot), so a few rounds follow; patches whose pattern
    did not change are not verified again.

    A patch whose error falls by less than 2x while its level grows 4x (second order gives
    16x; a kink inside the patch, where a sharp edge meets its corner, first order, 4x) does
    not converge: its surface is torn or folded inside (:mod:`sphere_patch.trace.tears`); that, and
    a need of more than :data:`MAX_LEVEL` segments or
    ``max_triangles`` triangles, raises a :class:`~sphere_patch.MeshError` that says which
    patches. Returns ``(plan, positions (P, 3), largest sampled error)``."""
    max_error = float(max_error)
    if not np.isfinite(max_error) or max_error <= 0:
        raise ValueError(f"max_error must be a positive number, got {max_error!r}")
    target = max_error / QUADRATIC_FACTOR
    pm = patch_mesh
    fids = np.flatnonzero(pm.valid)
    F = pm.face_count
    levels = np.ones(F, np.int64)
    if len(fids):
        base = np.full((len(fids), 4), BASE_LEVEL)
        levels[fids] = _predict(patch_errors(pm, fids, base), BASE_LEVEL, target)
    p_id = _slots(pm.faces, fids, pm.sharp, position_ids(pm.vertices))[2]
    known = np.full((F, 4), -1, np.int64)            # the pattern each patch was verified with
    err = np.zeros(F)                                # and its largest sampled error there
    first = np.zeros((F, 2))                         # (level, error) when first verified
    for round_ in range(MAX_ROUNDS):
        _check_levels(pm, levels, err, first, max_error, max_triangles)
        pattern = np.column_stack([levels, _edge_segments(p_id, fids, levels, F)])
        changed = (pattern != known).any(axis=1) & pm.valid
        ids = np.flatnonzero(changed)
        err[ids] = patch_errors(pm, ids, pattern[ids])
        known[ids] = pattern[ids]
        new = changed & (first[:, 0] == 0)
        first[new] = np.column_stack([levels[new], err[new]])
        bad = pm.valid & (err > target)
        if not bad.any():
            p = plan(pm.faces, pm.valid, levels, pm.sharp, pm.vertices)
            positions = _evaluate(pm.evaluate, p.point_face, p.point_bary)
            return p, positions, float(err.max(initial=0.0))
        stalled = bad & (levels >= 4 * first[:, 0]) & (err > first[:, 1] / 2)
        if stalled.any():
            raise _refusal(pm, stalled, levels, err, first, max_error,
                           "the error does not fall as the level grows: the surface is torn or "
                           "folded inside them",
                           "sharp edges (crease_angle) or other vertex normals may mend it")
        # After a few rounds, what is still bad was pushed over by its neighbours' finer
        # edges (the zipped ring): aim below the target by that ring's factor, so that the
        # next neighbour's refinement does not push it over again (noisy_sphere.obj: a front
        # of such patches crossed the mesh one level a round and outlasted MAX_ROUNDS).
        goal = target if round_ < SETTLE_ROUNDS else target / ZIPPER_FACTOR
        levels[bad] = np.maximum(_predict(err[bad], levels[bad], goal),
                                 _ladder(levels[bad] + 1))
    raise _refusal(pm, bad, levels, err, first, max_error,
                   f"they still exceed it after {MAX_ROUNDS} rounds of refinement",
                   "give a larger max_error")


def _refusal(pm, which, levels, err, first, max_error, why, remedy):
    """The MeshError that names the patches ``which`` (F,) bool, their levels and errors."""
    ids = np.flatnonzero(which)
    torn = np.flatnonzero(pm.torn_patches(only=which))
    if len(torn):   # the cause, and its remedy, whatever limit the refinement ran into
        remedy = (f"{len(torn)} of them are torn (the paper's surface folds over itself or "
                  f"jumps there, sphere_patch.trace.tears): mend_tears=True, the default, mends them")
    diag = float(np.linalg.norm(np.ptp(pm.vertices, axis=0)))
    f = ids[np.argmax(err[ids])]
    history = (f"from {int(first[f, 0])} to {int(levels[f])} segments per edge its error went "
               f"from {first[f, 1]:.3g} to {err[f]:.3g}" if first[f, 0] else "")
    return MeshError(pm.prepared.source,
                     f"max_error={max_error:g} ({max_error / diag:.3g} of the diagonal) cannot "
                     f"be met on {len(ids)} patches (faces {ids[:8].tolist()}"
                     f"{', ...' if len(ids) > 8 else ''}): {why}"
                     f"{'; on face ' + str(f) + ', ' + history if history else ''}; "
                     f"{remedy}")


def _check_levels(pm, levels, err, first, max_error, max_triangles):
    """Refuse levels beyond :data:`MAX_LEVEL` or more than ``max_triangles`` triangles."""
    over = pm.valid & (levels > MAX_LEVEL)
    if over.any():
        raise _refusal(pm, over, levels, err, first, max_error,
                       f"they would need more than {MAX_LEVEL} segments per edge",
                       "give a larger max_error")
    count = int(np.sum(levels[pm.valid].astype(np.int64) ** 2))
    if count > max_triangles:
        raise MeshError(pm.prepared.source,
                        f"max_error={max_error:g} needs about {count:,} triangles, more than "
                        f"the limit of {max_triangles:,}: give a larger max_error")


def tessellate(patch_mesh, segments=None, max_error=None) -> Tessellation:
    """The smooth surface as a triangle mesh, uniform (``segments`` per patch edge) or
    error-bounded (``max_error``, see :func:`adaptive_levels`); exactly one of them. Vertex
    positions on the surface, normals from :func:`vertex_normals`."""
    pm = patch_mesh
    if (segments is None) == (max_error is None):
        raise ValueError("give exactly one of segments and max_error")
    if segments is not None:
        s = int(segments)
        if s < 1 or s > MAX_LEVEL:
            raise ValueError(f"segments must lie in [1, {MAX_LEVEL}], got {segments!r}")
        p = plan(pm.faces, pm.valid, np.full(pm.face_count, s), pm.sharp, pm.vertices)
        positions = _evaluate(pm.evaluate, p.point_face, p.point_bary)
        sampled = None
    else:
        p, positions, sampled = adaptive_levels(pm, max_error)
    normals = vertex_normals(pm, p)
    return Tessellation(vertices=positions[p.vertex_point], normals=normals, faces=p.triangles,
                        plan=p, sampled_error=sampled,
                        error_bound=None if sampled is None else sampled * QUADRATIC_FACTOR,
                        max_error=None if max_error is None else float(max_error))


def weld_points(tess: Tessellation):
    """The tessellation with one vertex per surface point: ``(vertices, faces, normals)``.
    The plan keeps the two sides of a sharp edge as separate vertices (own normals) at one
    point; here they merge, each point's normal the normalised mean of its vertices' (one
    side's where they cancel, at a fold of a non-orientable input), so that patches that
    share an edge share its vertices and a closed input gives a closed mesh by index."""
    p = tess.plan
    point = np.asarray(p.vertex_point, np.int64)
    P = int(point.max()) + 1 if point.size else 0
    vertices = np.empty((P, 3))
    vertices[point] = tess.vertices                  # one point's vertices: identical bits
    acc = np.stack([np.bincount(point, tess.normals[:, k], P) for k in range(3)], axis=1)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    normals = np.empty((P, 3))
    normals[point] = tess.normals                    # fallback: one vertex's own normal
    ok = length[:, 0] > 1e-6
    normals[ok] = acc[ok] / length[ok]
    return vertices, point[tess.faces], normals


def split_by_uv(tess: Tessellation, corner_uv):
    """The tessellation with texture coordinates carried over from the patches' corners
    (``corner_uv`` (F, 3, 2)): ``(vertices, normals, uv, faces)``, a vertex split in copies
    where the triangles around it see different coordinates (the mesh's UV seams).

    Each triangle corner's coordinates are ``b0 uv0 + b1 uv1 + b2 uv2`` of its patch, summed in
    that order: at a point two patches share, their weights are the same quotients and the
    one zero term adds nothing, so equal corner coordinates give bit-equal results and the
    vertex stays one. (:func:`split_by_corners` with uv alone.)"""
    v, n, uv, _, faces = split_by_corners(tess, corner_uv)
    return v, n, uv, faces


def _interpolate_corners(p: Plan, corner_values):
    """(T, 3, k): every triangle corner's ``b0 x0 + b1 x1 + b2 x2`` of its patch's corner
    values ``corner_values`` (F, 3, k), summed in that order (see :func:`split_by_uv`)."""
    b = p.tri_bary                                   # (T, 3 corners, 3 weights)
    X = np.asarray(corner_values, np.float64)[p.tri_face]   # (T, 3 weights, k)
    x = (b[..., 0:1] * X[:, None, 0] + b[..., 1:2] * X[:, None, 1]) + b[..., 2:3] * X[:, None, 2]
    return x + 0.0                                   # -0.0 -> 0.0, so equal values have equal bits


def split_by_corners(tess: Tessellation, corner_uv=None, corner_values=None):
    """The tessellation with per-corner data of the patches carried over, interpolated by
    each tessellation vertex's barycentrics in its patch as :func:`split_by_uv` does:
    ``corner_uv`` (F, 3, 2) texture coordinates and ``corner_values`` (F, 3, k) any other
    vertex data (mesh attributes), each None or given. Returns ``(vertices, normals, uv,
    values, faces)`` (``uv``, ``values`` None where not given), a vertex split in copies
    where the triangles around it see different uv or values; the triangles keep their
    order (row t is the plan's triangle t, in patch ``tess.plan.tri_face[t]``)."""
    p = tess.plan
    parts = [x for x in (corner_uv, corner_values) if x is not None]
    if not parts:
        return tess.vertices, tess.normals, None, None, tess.faces
    x = _interpolate_corners(p, np.concatenate([np.asarray(a, np.float64) for a in parts],
                                               axis=2))
    k = x.shape[2]
    rows = np.column_stack([tess.faces.reshape(-1), x.reshape(-1, k).view(np.int64)])
    _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    vertex = tess.faces.reshape(-1)[first]
    x = x.reshape(-1, k)[first]
    uv = x[:, :2] if corner_uv is not None else None
    values = x[:, 2 if corner_uv is not None else 0:] if corner_values is not None else None
    return tess.vertices[vertex], tess.normals[vertex], uv, values, inverse.reshape(-1, 3)
