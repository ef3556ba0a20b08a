"""Where the candidate walk may stop at its first hit: isolated prisms and the normal spread
of the surface around them (NumPy, once per scene).

The walk over prism crossings (:func:`sphere_patch.trace.intersect.trace`) normally goes on past a
hit until no nearer one is possible, which costs one more Embree query per ray. It may stop
at a hit x_h once it has seen every crossing up to one at t_c and can show that the surface
has no point on the segment between the ray points at t_c and t_h. Three ways, all resting on
one fact: a connected sheet of surface whose true normals all lie within an angle Delta of an
axis a is a graph over the plane normal to a, and a line that makes an angle of more than
Delta with that plane crosses it at most once (along the line, the height above the plane
grows faster than the sheet's).

*Own prism* (the common case). Let the crossing at t_c be of prism q and x_h lie on q's own
piece of surface, which q holds up to the second-order gap of its walls between prisms of a
patch: the segment lies in the convex hull of q's corners grown by that gap
(:data:`SEPARATION_MARGIN` bounds it). Its walls are quads split in two, not quite planar,
so q need not be convex; where the hull reaches out of q by more than :data:`CONVEX_TOL` of
q's size, q does not stop the walk. H_q, q's face half-spaces pushed out until they hold
every corner (:func:`prism_planes`), holds that hull and serves the separation tests. The
surface there is q's own piece, its continuation across those walls, and the pieces of
other patches whose prisms come that near (:func:`_separated`). Call q *isolated* when those
patches all share a vertex with q's patch (its *vertex star*) and no other shape of the
scene comes near: the surface in q is then one sheet, and its normals lie within
``stop_q = max(alpha_q, max_p angle(axis_q, axis_p) + alpha_p)`` of axis_q, over the
other-patch prisms p that overlap q, where (axis, alpha) are normal cones sampled on each
sub-triangle grown by :data:`CONE_GROW` (which holds the same-patch overlaps). So
``|d . axis_q| > sin(stop_q)`` makes x_h the nearest hit.

*Clear of the neighbours* (the own-prism case for rays too oblique for stop_q). Across a
patch edge the paper's surface has a kink, so stop_q of the prisms along an edge takes in
the neighbour's tilted normals, though the neighbour's surface only reaches a sliver of q.
Where the segment provably misses every other-patch prism p that comes near q, only q's
own sheet can cross it, and ``|d . axis_q| > sin(alpha_q)`` suffices. The proof is a
threshold per barycentric: q's guess map x -> b (affine: the projection onto the plane of
its sub-triangle's surface corners, :func:`sphere_patch.trace.records.guess_maps`) sends p's
corners, hence all of p, to b_i <= W_i for the i that keeps p farthest; a segment whose
two ends map to b_i > W_i for every i then misses p (``clear_q``).

*Ball* (for hits off the crossed prism's own piece, and for rays leaving the surface). Take
a ball holding q (centre c_q, radius r_q: :func:`prism_balls`) and the prisms whose balls
meet it; with the same isolation test, every normal in the ball lies within ``spread_q =
max_a angle(axis_q, axis_a) + alpha_a`` of axis_q, and ``|d . axis_q| > sin(spread_q)`` makes
a hit x_h in the ball the nearest (x_c is in the ball too, hence the segment). A ray that
leaves the sheet that steeply from a point in the ball meets it nowhere else in the ball.
"""

from __future__ import annotations

import numpy as np

from ..cache import cached
from ..surface.geometry import grid_bary
from .records import GUESS_MAPS, map_points

#: Sampling steps per sub-triangle edge for the normal cones.
NORMAL_STEPS = 3
#: The cones are sampled on each sub-triangle scaled about its centroid by 1 + CONE_GROW
#: (clipped to its patch), which holds the parts of its same-patch neighbours' surface that
#: enter its prism (the prisms overlap by HULL_GROWTH and the mitred offsets, far less).
CONE_GROW = 0.05
#: A prism counts as nearly convex when no corner lies outside one of its face planes by more
#: than this fraction of its size (a quarter of the separation margin: its hull H_q then
#: stays within reach of the cone widening, CONE_WIDEN and CONE_PAD, which covers q's
#: same-patch neighbours' surface near its walls). Twisted wall quads of shared-corner
#: prisms reach 0.4 % on the 12x8 torus.
CONVEX_TOL = 0.005
#: Two prisms count as apart when a face plane of one has the other more than this fraction
#: of the first one's diameter outside it.
SEPARATION_MARGIN = 0.02
#: Prism pairs per batch of the overlap test.
PAIR_BATCH = 200_000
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
#: The clearance thresholds are raised by this much (barycentric units) on top of a bound
#: on the float32 rounding of the kernel's guess map.
CLEAR_PAD = 1e-4


def prism_balls(hulls):
    """Centre (Q, 3) and radius (Q,) of a ball around each prism (its corners' centroid and
    the farthest corner, which bound the polyhedron: its faces are spanned by the corners)."""
    corners = hulls.corners
    centre = corners.mean(axis=1)
    return centre, np.linalg.norm(corners - centre[:, None], axis=2).max(axis=1)


def normal_cones(patch_mesh, hulls, steps=NORMAL_STEPS, grow=CONE_GROW):
    """Axis (Q, 3) and half-angle (Q,) of the true normals sampled on each prism's piece of
    surface (its sub-triangle of the patch, scaled about its centroid by 1 + ``grow``)."""
    lam = grid_bary(steps)                                            # (G, 3)
    lam = 1.0 / 3.0 + (1.0 + grow) * (lam - 1.0 / 3.0)
    Q, G = len(hulls.patch), len(lam)
    axis = np.empty((Q, 3))
    half = np.empty(Q)
    for a in range(0, Q, BATCH):   # batches of prisms, not a loop over prisms
        sl = slice(a, a + BATCH)
        bary = np.maximum(np.einsum("ga,qai->qgi", lam, hulls.corner_bary[sl]), 0.0)
        bary = (bary / bary.sum(axis=2, keepdims=True)).reshape(-1, 3)
        n = patch_mesh.normal(np.repeat(hulls.patch[sl], G), bary).reshape(-1, G, 3)
        mean = n.sum(axis=1)
        ax = mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
        cos = np.clip(np.einsum("qgk,qk->qg", n, ax), -1.0, 1.0)
        axis[sl], half[sl] = ax, np.arccos(cos.min(axis=1))
    return axis, CONE_WIDEN * half + CONE_PAD


#: Sampling steps per patch edge of :func:`folding_patches` (91 samples a patch: 8 steps
#: missed 3 of the 28 folding patches of thingi68254.stl that 12 and 40 steps find).
FOLD_STEPS = 12
#: Patches per batch of :func:`folding_patches`.
FOLD_BATCH = 20_000


def folding_patches(patch_mesh, steps=FOLD_STEPS, only=None):
    """(F,) bool: patches on which the tangent pair's orientation, cross(dr1, dr2), turns
    against the face normal somewhere (sampled on a grid of ``steps`` per edge; dropped
    faces False). ``only`` ((F,) bool): check those patches alone (the others False).

    On such a patch the parameterization folds, or its surface turns past the face's plane:
    a line can meet it three times (a pleat: down through the sheet, up through the sheet
    folded back, down again), and the first and third crossings point the same way through
    the normal cross(dr1, dr2). The walk's parity check (which root is the first,
    :func:`sphere_patch.trace.intersect.trace`) cannot tell them apart there, so it looks for a
    nearer root on these patches whatever the parity says."""
    lam = grid_bary(steps)
    G = len(lam)
    out = np.zeros(patch_mesh.face_count, dtype=bool)
    ok = np.flatnonzero(patch_mesh.valid if only is None else patch_mesh.valid & only)
    P = patch_mesh.vertices[patch_mesh.faces]
    face_normal = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    for a in range(0, len(ok), FOLD_BATCH):   # batches of patches, not a loop over patches
        f = ok[a:a + FOLD_BATCH]
        t1, t2 = patch_mesh.tangents(np.repeat(f, G), np.tile(lam, (len(f), 1)))
        turn = np.einsum("ij,ij->i", np.cross(t1, t2), np.repeat(face_normal[f], G, axis=0))
        out[f] = turn.reshape(len(f), G).min(axis=1) < 0.0
    return out


def patch_cones(axis, half, prism_patch, face_count):
    """Axis (F, 3) and half-angle (F,) of a cone holding the normal cones (``axis``, ``half``
    per prism, :func:`normal_cones`) of every prism of each patch: the mean of its prisms'
    axes, and the largest angle to a prism's axis plus that prism's half-angle (each prism's
    cone lies inside). pi/2 (no cone) for a patch without prisms or whose cone reaches past
    :data:`MAX_SPREAD`.

    The walk uses it for a ray that found a patch's root behind its start (a ray leaving
    that patch, :func:`sphere_patch.trace.intersect.trace`): a line steeper than the cone against
    the plane normal to its axis meets the patch's sheet (a graph over that plane) at most
    once, so it meets that patch nowhere ahead."""
    F = face_count
    total = np.zeros((F, 3))
    np.add.at(total, prism_patch, axis)
    length = np.linalg.norm(total, axis=1, keepdims=True)
    mean = np.where(length > 0, total / np.maximum(length, 1e-300), 0.0)
    cos = np.clip(np.einsum("qk,qk->q", axis, mean[prism_patch]), -1.0, 1.0)
    out = np.zeros(F)
    has = np.zeros(F, dtype=bool)
    has[prism_patch] = True
    np.maximum.at(out, prism_patch, np.arccos(cos) + half)
    out = np.where(has & (length[:, 0] > 0) & (out < MAX_SPREAD), out, np.pi / 2)
    return mean, out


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


def prism_planes(hulls):
    """Planes (Q, 8, 4) bounding the convex hull H_q of each prism (outward unit normals of
    its triangles, offsets pushed out until every corner is on the inner side) and whether
    each prism is nearly convex (no corner outside the plane of one of its triangles by more
    than :data:`CONVEX_TOL` of its size). Degenerate triangles get a zero plane, which
    separates nothing."""
    return planes_of(hulls.corners, hulls.prism_faces)


def planes_of(corners, prism_faces):
    """:func:`prism_planes` of prisms given by their ``corners`` (Q, 6, 3) and triangles
    ``prism_faces`` (Q, 8, 3) (:class:`~sphere_patch.trace.prisms.Hulls` fields)."""
    tri = corners[np.arange(len(corners))[:, None, None], prism_faces]
    n = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-300)
    side = np.einsum("qfk,qck->qfc", n, corners)
    offset = side.max(axis=2)       # each plane through the farthest corner: H_q holds q
    excess = offset - np.einsum("qfk,qfk->qf", n, tri[:, :, 0])
    size = np.linalg.norm(corners.max(axis=1) - corners.min(axis=1), axis=1)
    convex = (excess <= CONVEX_TOL * size[:, None]).all(axis=1)
    return np.concatenate([n, offset[:, :, None]], axis=2), convex


def _separated(planes, corners, margin, i, j):
    """Whether a plane of H_i (:func:`prism_planes`) has every corner of prism j more than
    ``margin`` (one per pair) outside it: then the hull of j's corners, which holds j, lies
    apart from H_i grown by that margin."""
    side = np.matmul(planes[i, :, :3], corners[j].transpose(0, 2, 1)) - planes[i, :, 3:]
    return (side > margin[:, None, None]).all(axis=2).any(axis=1)


def _mapped_max(guess, q, corners):
    """(P, 3): the largest patch barycentrics, under prism q's guess map (the affine map
    x -> b of :func:`sphere_patch.trace.records.guess_maps`, rows ``guess[q]``), of the corners
    (P, 6, 3) of other prisms."""
    return map_points(guess[q], corners).max(axis=1)


def sheet_spreads(a, prism_patch, blockers=()):
    """Per prism q, ``(spread_q, stop_q, clear_q)`` (see the module docstring): the normal
    spread in q's ball and in q itself, in radians, each pi/2 (never stop) where q is not
    isolated in that sense or the spread exceeds :data:`MAX_SPREAD`, and ``clear_q`` (Q, 4):
    thresholds W (3) on the patch barycentrics of q's guess map and alpha_q (pi/2 where q
    does not stop the walk). A segment in q whose two ends both map to b_i > W_i (i = 1..3)
    meets no other patch's prism that comes near q, so there only q's own cone alpha_q
    counts. ``a`` holds the arrays of :func:`sphere_patch.trace.patchset.patch_arrays` (``ball``,
    ``cone_axis``, ``cone_half``, ``stars``, ``planes``, ``convex``, ``corners``,
    ``prism_guess``; one mesh's or a scene's concatenated), ``prism_patch`` patch ids unique
    across the scene, ``blockers`` (lo, hi) boxes of the scene's other shapes. Kept in
    :mod:`sphere_patch.cache`."""
    blockers = [(np.asarray(lo, np.float64), np.asarray(hi, np.float64)) for lo, hi in blockers]
    out = cached("sheet-spreads", [a, np.asarray(prism_patch), blockers],
                 lambda: dict(zip(("spread", "stop", "clear"),
                                  _sheet_spreads(a, prism_patch, blockers))))
    return out["spread"], out["stop"], out["clear"]


def _sheet_spreads(a, prism_patch, blockers):
    centre, radius = a["ball"][:, :3], a["ball"][:, 3]
    axis, half, stars = a["cone_axis"], a["cone_half"], np.sort(a["stars"])
    Q = len(centre)
    never = np.full(Q, np.pi / 2)
    clear = np.full((Q, 4), -np.inf)
    if Q == 0 or Q > MAX_PRISMS:   # (the scene's prisms together)
        clear[:, 3] = never
        return never, never, clear
    # (the face planes are computed here, where a cache hit of this analysis never needs
    # them, rather than stored with the kernel arrays: 256 bytes per prism)
    corners = a["corners"]
    planes, convex = planes_of(corners, a["prism_faces"])
    # q's own piece may leave q by the second-order gap between its flat walls and the
    # curved guide surfaces between prisms of a patch, far less than this
    margin = SEPARATION_MARGIN * a["prism_diameter"]
    box_lo, box_hi = corners.min(axis=1) - margin[:, None], corners.max(axis=1) + margin[:, None]
    isolated = np.ones(Q, dtype=bool)
    for lo, hi in blockers:
        isolated &= ~_ball_meets_box(centre, radius, np.asarray(lo), np.asarray(hi))
    alone = isolated & convex                                  # the own-prism test
    spread = half.copy()
    stop = half.copy()
    for I, J in _meeting_balls(centre, radius):
        for b in range(0, len(I), PAIR_BATCH):
            i, j = I[b:b + PAIR_BATCH], J[b:b + PAIR_BATCH]
            key = prism_patch[i].astype(np.int64) * 2 ** 32 + prism_patch[j]
            pos = np.minimum(np.searchsorted(stars, key), len(stars) - 1)
            in_star = stars[pos] == key
            angle = np.arccos(np.clip(np.einsum("pk,pk->p", axis[i], axis[j]), -1.0, 1.0)) + half[j]
            np.logical_and.at(isolated, i, in_star)
            np.maximum.at(spread, i, angle)
            # other patches' prisms that may come within the margin of q = i: not separated
            # by a plane of H_q or of H_p (same-patch overlaps are in q's grown cone). The
            # larger margin of the two, so that the test is symmetric.
            other = np.flatnonzero(prism_patch[i] != prism_patch[j])
            io, jo = i[other], j[other]
            # boxes apart (the cheap test first), else a face plane apart
            other = other[np.all((box_lo[io] <= box_hi[jo]) & (box_lo[jo] <= box_hi[io]), axis=1)]
            io, jo = i[other], j[other]
            gap = np.maximum(margin[io], margin[jo])
            sep = _separated(planes, corners, gap, io, jo)
            sep[~sep] = _separated(planes, corners, gap[~sep], jo[~sep], io[~sep])
            meets = other[~sep]
            np.logical_and.at(alone, i[meets], in_star[meets])
            np.maximum.at(stop, i[meets], angle[meets])
            # the barycentric that best keeps q's map of that prism away: its largest value
            # over the prism's corners bounds it over the prism (the map is affine)
            top = _mapped_max(a["prism_guess"], i[meets], corners[j[meets]])
            axis_b = np.argmin(top, axis=1)
            np.maximum.at(clear[:, :3], (i[meets], axis_b), top[np.arange(len(meets)), axis_b])
    # the kernel evaluates the maps in float32: pad by a bound on their rounding there
    g = a["prism_guess"]
    reach = np.abs(corners).max(axis=(1, 2))
    err = [16 * 2.0 ** -24 * (np.abs(g[:, lin]).sum(axis=1) * reach + np.abs(g[:, const]))
           for lin, const in GUESS_MAPS]
    clear[:, :3] += CLEAR_PAD + np.stack([err[0], err[1], err[0] + err[1]], axis=1)
    clear[:, 3] = np.where(alone & (half < MAX_SPREAD), half, never)
    return (np.where(isolated & (spread < MAX_SPREAD), spread, never),
            np.where(alone & (stop < MAX_SPREAD), stop, never), clear)


def sin_of(angle):
    """The sine the kernel compares |cos| with; where the walk never stops (pi/2): 2, which
    no |cos| exceeds, even rounded."""
    return np.where(angle < np.pi / 2, np.sin(angle), 2.0)


def stop_fields(a, prism_patch, blockers=()):
    """The early-stop fields of the prism records (:mod:`sphere_patch.trace.records`: ``cone_axis``,
    ``sin_stop``, ``ball``, ``clear``, ``sin_alpha``, ``sin_spread``) from the arrays ``a`` of
    :func:`sphere_patch.trace.patchset.patch_arrays`, as :func:`sheet_spreads` takes them."""
    spread, stop, clear = sheet_spreads(a, prism_patch, blockers)
    return {"cone_axis": a["cone_axis"], "sin_stop": sin_of(stop), "ball": a["ball"],
            "clear": clear[:, :3], "sin_alpha": sin_of(clear[:, 3]),
            "sin_spread": sin_of(spread)}
