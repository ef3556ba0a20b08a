"""Where the candidate walk may stop at its first hit: isolated prisms and the normal spread
of the surface around them (NumPy, once per scene).

The walk over prism crossings (:func:`sphere_patch.intersect.trace`) normally goes on past a
hit until no nearer one is possible, which costs one more Embree query per ray. Around a
prism q take a ball holding it (centre c_q, radius r_q: :func:`prism_balls`). Call q *isolated* when
every prism whose ball meets q's belongs to a patch that shares a vertex with q's patch (its
*vertex star*) and no other shape of the scene comes near: inside the ball there is then only
the one connected sheet of surface around q. If the true normals of that sheet stay within
an angle Delta_q of each other, a straight line that meets it at an angle of more than
Delta_q to its tangent plane crosses it once inside the ball (along the line, the height
above the tangent plane is strictly monotonic). So a ray that enters q at t_e, meets q's
patch at a point in the ball at t_h with ``|cos(d, n)| > sin(Delta)``, Delta bounding the
angle between n (the normal at the hit) and every normal of the sheet, and whose walk has
seen every crossing before t_e, can have no nearer hit: any point between t_e and t_h lies
in the ball.

The bound comes from normal cones (axis and half-angle alpha of the sampled true normals)
of the prisms whose balls meet q's: every normal of the sheet lies within
``spread_q = max_a angle(axis_q, axis_a) + alpha_a`` of axis_q (:func:`sheet_spread`), so
``Delta = angle(n, axis_q) + spread_q``, evaluated per ray.
"""

from __future__ import annotations

import numpy as np

from .tessellate import barycentric_grid

#: Sampling steps per sub-triangle edge for the normal cones.
NORMAL_STEPS = 3
#: Half-angles of the sampled cones are widened by this factor and this many radians (the
#: normal between samples).
CONE_WIDEN = 1.25
CONE_PAD = np.radians(1.0)
#: The stop test is used only where spread_q is below this.
MAX_SPREAD = np.radians(70.0)
#: Above this many prisms the analysis is skipped (the walk then never stops early).
MAX_PRISMS = 1_000_000
#: Prisms per batch of normal evaluations.
BATCH = 50_000


def prism_balls(hulls):
    """Centre (Q, 3) and radius (Q,) of a ball around each prism (its corners' centroid and
    the farthest corner, which bound the polyhedron: its faces are spanned by the corners)."""
    corners = hulls.vertices.reshape(-1, 6, 3)
    centre = corners.mean(axis=1)
    return centre, np.linalg.norm(corners - centre[:, None], axis=2).max(axis=1)


def normal_cones(patch_mesh, hulls, steps=NORMAL_STEPS):
    """Axis (Q, 3) and half-angle (Q,) of the true normals sampled on each prism's piece of
    surface (its sub-triangle of the patch)."""
    ij, _ = barycentric_grid(steps)
    lam = np.stack([ij[:, 0], ij[:, 1], steps - ij.sum(axis=1)], axis=1) / steps   # (G, 3)
    Q, G = len(hulls.patch), len(lam)
    axis = np.empty((Q, 3))
    half = np.empty(Q)
    for a in range(0, Q, BATCH):   # batches of prisms, not a loop over prisms
        sl = slice(a, a + BATCH)
        bary = np.einsum("ga,qai->qgi", lam, hulls.corner_bary[sl]).reshape(-1, 3)
        n = patch_mesh.normal(np.repeat(hulls.patch[sl], G), bary).reshape(-1, G, 3)
        mean = n.sum(axis=1)
        ax = mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
        cos = np.clip(np.einsum("qgk,qk->qg", n, ax), -1.0, 1.0)
        axis[sl], half[sl] = ax, np.arccos(cos.min(axis=1))
    return axis, CONE_WIDEN * half + CONE_PAD


def star_keys(faces, valid, offset=0):
    """Sorted keys ``p * K + q`` (K = 2^32) of the pairs of patches that share a vertex (each
    patch with itself included), patch ids shifted by ``offset``."""
    import scipy.sparse

    rows = np.flatnonzero(valid)
    inc = scipy.sparse.csr_matrix(
        (np.ones(3 * len(rows)), (np.repeat(rows, 3), faces[rows].ravel())),
        shape=(len(faces), int(faces.max()) + 1 if len(faces) else 0))
    star = (inc @ inc.T).tocoo()
    return np.sort((star.row.astype(np.int64) + offset) * 2 ** 32 + star.col + offset)


def _ball_meets_box(centre, radius, lo, hi):
    nearest = np.clip(centre, lo, hi)
    return np.linalg.norm(centre - nearest, axis=1) <= radius


def _meeting_balls(centre, radius):
    """Yield index arrays (i, j), both orders, of the pairs of balls that meet (each ball with
    itself included). Balls are grouped by radius (factors of two), and each pair of groups
    is one k-d tree query at the sum of their largest radii, so a few big balls do not make
    every query wide."""
    from scipy.spatial import cKDTree

    group = np.floor(np.log2(np.maximum(radius, 1e-300) / max(radius.min(), 1e-300))).astype(np.int64)
    members = [np.flatnonzero(group == g) for g in np.unique(group)]
    trees = [cKDTree(centre[m]) for m in members]
    r_max = [radius[m].max() for m in members]
    for a in range(len(members)):   # a few radius groups
        for b in range(a, len(members)):
            pairs = trees[a].sparse_distance_matrix(trees[b], r_max[a] + r_max[b],
                                                    output_type="ndarray")
            i, j = members[a][pairs["i"]], members[b][pairs["j"]]
            meet = pairs["v"] <= radius[i] + radius[j]
            i, j = i[meet], j[meet]
            yield np.concatenate([i, j]), np.concatenate([j, i])


def sheet_spread(centre, radius, prism_patch, axis, half, stars, blockers=()):
    """Per prism q, the angle ``spread_q`` (radians) that bounds the angle between axis_q and
    every true normal of the surface in q's ball, where q is isolated; pi/2 (never stop)
    where it is not, or where the spread exceeds :data:`MAX_SPREAD`. See the module
    docstring; ``prism_patch`` are patch ids unique across the scene, ``stars`` the sorted
    keys of :func:`star_keys` for all of them, ``blockers`` (lo, hi) boxes of the scene's
    other shapes."""
    Q = len(centre)
    never = np.full(Q, np.pi / 2)
    if Q == 0 or Q > MAX_PRISMS:   # (the scene's prisms together)
        return never
    isolated = np.ones(Q, dtype=bool)
    for lo, hi in blockers:
        isolated &= ~_ball_meets_box(centre, radius, np.asarray(lo), np.asarray(hi))
    spread = half.copy()                                      # the prism's own cone
    for i, j in _meeting_balls(centre, radius):
        key = prism_patch[i].astype(np.int64) * 2 ** 32 + prism_patch[j]
        pos = np.minimum(np.searchsorted(stars, key), len(stars) - 1)
        np.logical_and.at(isolated, i, stars[pos] == key)
        angle = np.arccos(np.clip(np.einsum("pk,pk->p", axis[i], axis[j]), -1.0, 1.0)) + half[j]
        np.maximum.at(spread, i, angle)
    return np.where(isolated & (spread < MAX_SPREAD), spread, never)
