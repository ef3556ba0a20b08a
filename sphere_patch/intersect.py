"""Ray intersection with the smooth surface itself: candidates from Embree, Newton on the patch.

Two pieces, both free of Python-level state so that they compile into the caller's kernel
(and could move into an ``mi.Shape`` once a Mitsuba release lets Python define one):

:func:`newton_patch`
    For one candidate patch per lane, solve ``r_s(b) = o + t d`` for (b1, b2) by Newton
    iteration on the two components of ``r_s(b) - o`` perpendicular to the ray (t follows by
    projection). The Jacobian is the analytic tangent pair of :func:`~sphere_patch.surface.surface_jet`.
    Safeguards: a trust region on the barycentric step, iterates clamped to a slightly enlarged
    triangle, and a fixed iteration budget, so it cannot diverge; a lane is a hit only when the
    residual is at float precision and b lies in the patch.
:func:`trace`
    The candidate loop. Bounding prisms of the patches (:mod:`sphere_patch.hulls`, a thin
    shell around the surface) are triangles of an ordinary Mitsuba mesh, so Embree (or OptiX)
    finds the next prism crossing; every prism crossed before the best hit so far gets its
    patch tested, the nearest hit wins. Other shapes in the same scene are opaque candidates.
    A ray that starts inside prisms (a ray leaving the surface does) meets their exits within
    ``reach`` (the largest prism diameter), so the walk goes on at least that far and tests
    exits too. Where the hit is found in an isolated prism and the ray crosses the surface
    steeply enough, no nearer hit is possible and the walk stops (:mod:`sphere_patch.sheets`).

What the kernel reads: :class:`~sphere_patch.patchset.PatchSet` (built on the host), its
prism records through the named accessors of :mod:`sphere_patch.records`. The NumPy API on
top of it is :mod:`sphere_patch.tracer`.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi

from .patchset import PatchSet
from .records import INTERNAL, INVALID
from .surface import array4_type, array_types, surface_normal

#: Newton iterations per candidate (the loop stops earlier when converged; see the benchmark
#: for the count actually needed).
NEWTON_ITERATIONS = 12
#: A root is accepted within ACCEPT_SQRT_EPS sqrt(eps) of the patch diameter (plus 16 eps of
#: the coordinates) of the ray (newton_patch; the query layer's shadow margin uses it too).
ACCEPT_SQRT_EPS = 0.01
#: Iterates stay within the triangle enlarged by this much in barycentric units.
CLAMP_MARGIN = 0.1
#: From the fourth iteration on, Newton stops when the residual shrinks by less than this
#: factor in one step (no root: the ray passes the patch by inside its prism).
STALL_RATIO = 0.9
#: Newton has converged once its step (barycentric units) is below CONVERGED * sqrt(eps):
#: the next one would be below eps (quadratic convergence).
CONVERGED = 3.0
#: A converged point farther than this many float32 spacings of the coordinates off the ray
#: gets one more Newton step (:func:`_polish`).
POLISH_ULPS = 4.0
#: ... where the ray grazes the surface: |cos| below this between ray and surface normal.
POLISH_COS = 0.05
#: Largest barycentric step of one Newton iteration.
TRUST_STEP = 0.25
#: A converged point is accepted up to this far outside its patch (barycentric units): the
#: two patches of an edge both accept rays aimed at the edge, so none slips between them.
EDGE_TOLERANCE = 1e-5
#: ... or, where the precision of the solve is coarser (float32 in the renderer), as far as
#: the root's own uncertainty reaches (:func:`newton_patch`), up to this bound, and only
#: across an edge with a neighbour (:func:`_accept_near`). The hit reported is the root; the
#: surface point it names (clamped barycentrics) is then at most 1e-4 of the patch's size
#: away (first order), inside the pinhole slack of 1e-4 of the diagonal for any patch. With
#: 1e-3 the near-miss check (probes.kernel_false_hits) found surface where there is none
#: (2 to 4 of 25,000 rays on avocado.obj); with 1e-5 the edge leaks stay (62 of 20,000 rays
#: on cubes29.obj), with 1e-4 neither. Past it, up to the root's whole uncertainty, only a
#: point of the edge that lies on the ray is taken (:func:`newton_patch`).
EDGE_TOLERANCE_MAX = 1e-4
#: A root converged on the patch's extension at most this far past an edge (barycentric
#: units) sends the walk to the neighbour across that edge; farther roots are misses.
ACROSS_MARGIN = 0.05
#: At most this many consecutive jumps across edges (a ray skimming past a ridge can be met
#: by the extensions of patch after patch; the skipped neighbour is always one or two away).
MAX_HOPS = 2
#: Upper bound on the steps of the candidate walk per ray (termination guarantee). A ray
#: near the tip of drop.obj (a fan of ~100 needle patches around one vertex) crosses 40 to
#: 70 prism walls, each one or two steps, before its target: 64 steps ended those walks
#: early (misses); one grazing the whole fan crosses 170 (256 steps ended it), and with the
#: walk's finer step (:func:`_step`) a ray through drop.obj's pole of 100 patches needs
#: more than 256 too. The bound costs only the rays that need it.
MAX_STEPS = 1024
#: The walk continues past a prism crossing at x from t + STEP_EPS * (diameter + max|x|)
#: (:func:`_step`): a few float32 ulps of the coordinates Embree intersects there
#: (the crossing and its triangle's corners, within the prism's diameter of it), so Embree
#: does not report the same triangle again but nearby crossings are still seen (Mitsuba's
#: RayEpsilon, 9e-5, skips whole prisms on fine meshes). x is taken in the frame of the
#: prisms (PatchSet.frame_origin): in world coordinates far from the origin the step would
#: skip whole prisms (a unit sphere at 1e5: steps of 0.1). The prism's diameter makes the
#: step scale with the geometry (an absolute 1 instead skipped the prisms of a mesh 1e-4
#: across); the scene's extent there instead (20 on drop.obj, a step of 2e-5) skipped both
#: walls of prisms 5e-5 deep where 100 patches meet at a vertex next to the frame's origin.
STEP_EPS = 2.0 ** -20


def _step(ps, is_hull, info, o, x_c, t_c):
    """How far past a crossing x_c = o + t_c d (prism frame) the walk's next Embree query
    starts: STEP_EPS of the largest coordinate there plus the crossed prism's diameter (the
    scene's extent where the hit is no prism), which bounds the coordinates of the triangle
    Embree reported; and at least two roundings of the query's own arithmetic, o + t d in
    the walk's precision (float32 in the render kernel: at t = 50 an ulp of t is 4e-6, more
    than STEP_EPS of a small prism, and t + step would not move)."""
    Float = type(t_c)
    size = dr.select(is_hull, Float(info.diameter), ps.extent)
    rounding = 2.0 * dr.epsilon(Float) * (dr.max(dr.abs(o)) + dr.abs(t_c))
    return (size + dr.max(dr.abs(x_c))) * STEP_EPS + rounding


def _frame(d):
    """Two unit vectors completing unit d to an orthonormal frame (Duff et al. 2017); generic
    over precision, unlike ``mi.coordinate_system``."""
    sign = dr.sign(d.z)
    a = -1.0 / (sign + d.z)
    b = d.x * d.y * a
    Array3 = type(d)
    return (Array3(1.0 + sign * d.x * d.x * a, sign * b, -sign * d.x),
            Array3(b, sign + d.y * d.y * a, -d.y))


def _initial_guesses(ps, candidate, prism, from_prism, prism_diameter, o, d, t_entry, active):
    """Two starting points for Newton, whether the ray is oblique to the patch, the size of
    the prism (or patch) and the map from ray parameter to barycentrics.

    Reached through one of its prisms, a patch's first guess is where the ray meets the plane
    through the surface points at the corners of that prism's sub-triangle (for rays nearly
    parallel to it, the projection of the prism entry point), mapped to the patch's
    barycentrics: the prism is a thin shell around that piece of the surface, so the guess is
    next to the root. A patch reached otherwise (across an edge from its neighbour) starts
    likewise on the offset triangle T(s_mid) (corners p_i + s_mid n_i, the guide field's
    level set at the patch's mean offset), whose points have guide coordinates (b, s_mid)
    exactly. Both maps are precomputed (:func:`guess_maps`): three packets of the prism's
    record. The second guess (for a retry at grazing incidence, where the 2-D Newton map
    folds) maps the ray point half a prism diameter past the entry."""
    Float = type(t_entry)
    Array4 = array4_type(Float)
    Array3 = type(o)
    row = dr.select(from_prism, prism, ps.prism_count + candidate)
    plane = ps.records.plane(row, active, Array4)     # unit normal, offset
    map1 = ps.records.map(row, 0, active, Array4)     # x -> b1
    map2 = ps.records.map(row, 1, active, Array4)
    nrm = Array3(plane.x, plane.y, plane.z)
    dn = dr.dot(d, nrm)
    cos = dr.abs(dn)
    steep = cos > 0.2
    t_plane = (plane.w - dr.dot(nrm, o)) / dr.select(steep, dn, 1.0)

    def bary(t):
        x = Array3(o + t * d)
        return _clamp(map1(x), map2(x), 0.0)

    far = dr.select(from_prism, Float(prism_diameter),
                    dr.gather(Float, ps.diameter, candidate, active & ~from_prism))
    t_centre = _nearest_centre(ps, row, map1, map2, o, d, t_entry, far, active)
    return (bary(dr.select(steep, t_plane, t_entry)),
            bary(dr.select(steep, t_entry, t_centre)), cos < 0.5, far, bary)


def _nearest_centre(ps, row, map1, map2, o, d, t_entry, far, active):
    """The ray parameter in [t_entry, t_entry + far] whose point the prism's map sends
    nearest (in barycentrics) to where it sends the centre of the prism's ball: the ray's
    passage through the middle of the prism's piece of the patch, the second start of a
    ray that is not steep.

    Half a diameter past the entry instead (the start before) lies outside the prism
    where a ray crosses a needle prism sideways: drop.obj's tip sub-triangles, 0.53 long
    and 0.03 wide, whose walls the mitre pushes out by about their width; a ray at
    |cos| 0.19 crossed one over 0.17, its root 0.08 past the entry, and both starts (the
    entry maps 0.2 outside the sub-triangle, 0.3 past the entry maps 0.25 outside) led
    Newton off the patch. The map is affine, b(t) = b(t_entry) + (t - t_entry) b', so the
    nearest point is a projection."""
    Float = type(t_entry)
    Array3 = type(o)
    centre = Array3(ps.records.ball(row, active).centre)
    c1, c2 = map1(centre), map2(centre)
    x = Array3(o + t_entry * d)
    r1, r2 = c1 - map1(x), c2 - map2(x)
    p1, p2 = map1.packet, map2.packet
    g1 = dr.dot(Array3(p1.x, p1.y, p1.z), d)            # b' along the ray
    g2 = dr.dot(Array3(p2.x, p2.y, p2.z), d)
    norm2 = g1 * g1 + g2 * g2
    dt = dr.select(norm2 > 0.0, (r1 * g1 + r2 * g2) / dr.select(norm2 > 0.0, norm2, 1.0), 0.0)
    return t_entry + dr.clip(dt, 0.0, Float(far))


def _seed_points():
    """Barycentrics (b1, b2) of the seeds of :func:`_nearest_seed`: the grid of the patch cut
    3 x 3 (10 points), and 0.9, 0.97 and 0.995 of the way to each corner along its median
    (9 points), where a corner normal leaning far from the face normal packs much of the
    parameter triangle into little surface."""
    from .geometry import grid_bary

    pts = [tuple(b[:2]) for b in grid_bary(3)]
    for c in range(3):
        for w in (0.9, 0.97, 0.995):
            b = [0.5 * (1.0 - w)] * 3
            b[c] = w
            pts.append((b[0], b[1]))
    return tuple((float(x), float(y)) for x, y in pts)


#: The seeds of :func:`_nearest_seed` (19 points).
SEEDS = _seed_points()


def _nearest_seed(patch, o, d):
    """Of the patch's surface points at SEEDS, the barycentrics of the one nearest the ray
    (o, d): Newton's last start where both of the prism's guesses lost the patch.

    The guesses map the ray through one prism's affine map, which inverts r_s only near
    that prism's sub-triangle. Near a corner whose normal leans far from the face normal
    r_s compresses the parameter triangle (its Jacobian falls by 6x over the patch), and
    the map sends the ray's points to the far side of the patch, where Newton leaves it:
    thingi68254.stl, patch 32 (n . N = 0.49, 0.58, 0.49), a ray at |cos| 0.64 that enters
    its shell through the wall at one corner's sub-triangle, the guess clamped to another
    corner, the root at (0.63, 0.33); drop.obj, the needle fan at its tip (the tip's
    n . N = 0.45), roots at b3 = 0.89 to 0.999 with the guesses at b3 = 0.7. 19 surface
    points (no derivatives), only for candidates that found nothing."""
    Float = type(o.x)
    best = dr.full(Float, dr.inf, dr.width(o.x))
    b1, b2 = Float(SEEDS[0][0]), Float(SEEDS[0][1])
    for s1, s2 in SEEDS:
        r, _, _ = patch.jet(Float(s1), Float(s2), False)
        v = r - o
        t = dr.dot(v, d)
        dist = dr.squared_norm(v) - t * t
        closer = dist < best
        best = dr.select(closer, dist, best)
        b1, b2 = dr.select(closer, s1, b1), dr.select(closer, s2, b2)
    return b1, b2


#: Newton steps on the guide cubic per point (guide_coordinates), from a start near the
#: root (the previous point's s along the ray, or the prism map's): quadratic convergence.
GUIDE_STEPS = 4
#: guide_start looks for the guide cubic's roots s with |s| up to this many times the sum
#: of the patch's two edges from p_0 (a prism's points lie within a patch size of it) ...
GUIDE_START_REACH = 4.0
#: ... by this many steps of safeguarded Newton on each monotone piece of the cubic.
GUIDE_START_STEPS = 20
#: guide_residual's check on a continued point: guide coordinates b farther than this (L1)
#: from the previous point's are another root of the cubic, and guide_start is asked. The
#: far sheets seen lay 20 to 500 away in b; on a needle b can move farther than this
#: between two samples, where guide_start is asked for nothing (and agrees).
GUIDE_JUMP = 1.0
#: Points of the ray segment at which bracket_root samples the sign of the guide residual:
#: two roots closer together than a segment's eighth along the ray can pass unseen.
BRACKET_SAMPLES = 8
#: Regula falsi (Illinois) steps on the bracket found: enough to bring Newton's start into
#: the basin of the bracketed root (superlinear; the basins next to thingi68254.stl's fold
#: lines are 0.025 wide in barycentrics, the bracket a few hundredths of a prism).
BRACKET_STEPS = 6
#: Rounds of the bracket per candidate: a round whose root lies on the patch's extension
#: past an edge is followed by one on the rest of the segment, and where the walk's own
#: root lay there, the segments before and past it are two (:func:`_bracketed`).
BRACKET_ROUNDS = 3
#: Bisection steps that locate a tear of the surface (a jump of h, where a corner's root
#: switches: surface.surface_jet's ``branches``) between two samples of bracket_root: a root
#: within 2^-8 of a sample spacing of the tear is not told apart from it.
TEAR_STEPS = 8
#: Tears split per bracket, the first ones along the segment before its first sign change
#: (thingi68254.stl's patch 65 has two corners whose roots switch: rays meet two tears,
#: or one twice, before the root); past them the first sign change is taken as it is.
MAX_TEARS = 3
#: Splits per bracket in all: a pair of samples can hold two tears (:func:`bracket_root`).
TEAR_SPLITS = 2 * MAX_TEARS


@dr.syntax
def guide_coordinates(patch, x, s, active=True):
    """Guide coordinates of points x in a patch's guide field: (b1, b2, s) with
    x = p(b) + s vg(b), vg(b) = b1 n1 + b2 n2 + b3 n3 (:mod:`sphere_patch.surface`), the
    exact inverse of the field that the prisms' affine maps approximate.

    x lies in the offset triangle T(s) (corners p_i + s n_i) where det[p_i + s n_i - x],
    a cubic in s, vanishes; Newton on it from the given s (GUIDE_STEPS steps, each at most
    a tenth of the patch's corner spread, so it does not jump to another root), then b are
    x's barycentrics in T(s). Generic over precision; no derivatives of the surface. The
    shells' NumPy counterpart is :func:`sphere_patch.hulls.guide_coordinates`."""
    P, N = patch.p, patch.n
    reach = 0.1 * (dr.norm(P[1] - P[0]) + dr.norm(P[2] - P[0]))
    s = type(reach)(s)
    k = mi.UInt32(0)
    # a loop, not GUIDE_STEPS copies: the walk kernel holds a dozen guide_coordinates
    while dr.hint(active & (k < GUIDE_STEPS), exclude=[N, P, active, patch, reach, x]):
        q = [P[0] + s * N[0] - x, P[1] + s * N[1] - x, P[2] + s * N[2] - x]
        c12 = dr.cross(q[1], q[2])
        value = dr.dot(q[0], c12)
        slope = dr.dot(N[0], c12) + dr.dot(q[0], dr.cross(N[1], q[2]) + dr.cross(q[1], N[2]))
        step = dr.select(slope != 0, value / dr.select(slope != 0, slope, 1.0), 0.0)
        s = s - dr.clip(step, -reach, reach)
        k += 1
    b1, b2, _ = _offset_bary(P, N, x, s)
    return b1, b2, s


def _offset_bary(P, N, x, s):
    """x's barycentrics (b1, b2) in the offset triangle T(s), corners P_i + s N_i, and the
    squared norm of that triangle's normal (0 where it is degenerate, and b then 0)."""
    q = [P[0] + s * N[0] - x, P[1] + s * N[1] - x, P[2] + s * N[2] - x]
    nt = dr.cross(q[1] - q[0], q[2] - q[0])
    nn = dr.squared_norm(nt)
    inv = dr.select(nn > 0, dr.rcp(dr.select(nn > 0, nn, 1.0)), 0.0)
    return dr.dot(dr.cross(q[1], q[2]), nt) * inv, dr.dot(dr.cross(q[2], q[0]), nt) * inv, nn


def guide_residual(patch, x, s, b_ref=None):
    """Which side of the patch's surface point x lies on, along its guide line: with x's
    guide coordinates (b, s) (:func:`guide_coordinates`, Newton from the given s), the
    surface point on that line is r_s(b) = p(b) + h(b) vg(b), and x - r_s(b) = (s - h) vg(b)
    exactly, so f = (x - r_s(b)) . vg(b) = (s - h) |vg|^2 is zero exactly on the surface
    (its extension past the edges included) and changes sign wherever a line crosses it,
    and jumps where h does: where a corner's root switches between the two points of its
    guide line on its sphere (``branches``, surface.surface_jet; a tear of the surface,
    which a line passes through without meeting it). Returns (f, b1, b2, s, branches),
    ``branches`` 0 for a construction that does not say (``point_and_branches``).

    ``b_ref``, where given, is the guide coordinates b of a point near x (the previous
    sample along a ray): where Newton from s lands on guide coordinates farther than
    GUIDE_JUMP from them, or on none, it took another root of the guide cubic (a far sheet
    of the field; thingi68254.stl's patch 76, a step of 0.75 along a ray from b = (0.08,
    0.79) to b = (-477, 0.75)), and x's coordinates are found again from
    :func:`guide_start` at b_ref."""
    b1, b2, s = guide_coordinates(patch, x, s)
    if b_ref is not None:
        jump = ~(dr.abs(b1 - b_ref[0]) + dr.abs(b2 - b_ref[1]) <= GUIDE_JUMP)   # NaN too
        b1, b2, s = _restart(patch, x, b_ref, jump, b1, b2, s)
    r, branches = point_and_branches(patch, b1, b2)
    N = patch.n
    g = b1 * N[0] + b2 * N[1] + (1.0 - b1 - b2) * N[2]
    return dr.dot(x - r, g), b1, b2, s, branches


@dr.syntax
def _restart(patch, x, b_ref, jump, b1, b2, s):
    """(b1, b2, s) found again from :func:`guide_start` at b_ref on lanes ``jump``. A loop
    run once, not an ``if``: on the LLVM backend a symbolic ``if`` runs both sides for
    every lane, while a loop skips a packet with no lane in it (most have none)."""
    once = mi.Bool(jump)
    while dr.hint(once, exclude=[b_ref, jump, patch, x]):
        b1, b2, s = guide_coordinates(patch, x, guide_start(patch, x, b_ref, once), once)
        once = mi.Bool(False)
    return b1, b2, s


def point_and_branches(patch, b1, b2):
    """The patch's surface point at (b1, b2) and its ``branches`` (which root of each
    corner's quadratic it takes, surface.Patch.point_and_branches), 0 for a construction
    that does not say."""
    # (looked up on the class: creases.SharpPatch hands unknown names to its base patch,
    # whose point is not its own)
    if getattr(type(patch), "point_and_branches", None) is not None:
        return patch.point_and_branches(b1, b2)
    (r, _, _), branches = patch.jet(b1, b2, False), dr.uint32_array_t(type(b1))(0)
    return r, branches


@dr.syntax
def guide_start(patch, x, b, active=True):
    """A start for :func:`guide_coordinates` at point x from approximate barycentrics b (a
    prism's affine map): of the roots s of the guide cubic det[p_i + s n_i - x]
    (:func:`_guide_cubic`) within a few patch sizes, the one whose barycentrics in the
    offset triangle lie nearest b; where none does, the offset of x along vg(b) from p(b).

    Why not that offset alone: Newton from it takes the root nearest in s, which need not
    be x's guide line through the patch. On thingi68254.stl's patch 25 (corner normals
    60 degrees apart) a prism entry mapped to the corner b = (0, 1) gave the offset 0.043;
    the cubic's roots there are 0.408 (b = (-0.24, 1.20), the line through the patch) and
    -0.197 (b = (20.7, -19.6)), and Newton took the second: every sample of the bracket
    that continued from it read the residual of a far sheet of the field, and the ray
    passed the patch unseen. Only lanes ``active`` look for the cubic's roots (the walk asks
    where the offset's coordinates lie far from b: guide_residual's ``b_ref``)."""
    P, N = patch.p, patch.n
    s_best = offset_start(patch, x, b)
    reach = GUIDE_START_REACH * (dr.norm(P[1] - P[0]) + dr.norm(P[2] - P[0]))
    best = type(s_best)(dr.inf)             # loop state: the nearest barycentrics' distance
    j = mi.UInt32(0)                        # loop state: the piece
    # A loop over the pieces, so that the walk kernel holds one root search, not three; the
    # cubic inside it, so that a packet with no lane active skips all of it
    while dr.hint(active & (j < 3), exclude=[N, P, active, b, patch, reach, x]):
        c = _guide_cubic(patch, x)
        ends = _cubic_pieces(c, -reach, reach)
        s, valid = _piece_root(c, dr.select(j == 0, ends[0], dr.select(j == 1, ends[1], ends[2])),
                               dr.select(j == 0, ends[1], dr.select(j == 1, ends[2], ends[3])),
                               active)
        r1, r2, nn = _offset_bary(P, N, x, s)
        dist = dr.square(r1 - b[0]) + dr.square(r2 - b[1]) + dr.square(r1 + r2 - b[0] - b[1])
        closer = valid & (nn > 0) & (dist < best)
        best, s_best = dr.select(closer, dist, best), dr.select(closer, s, s_best)
        j += 1
    return s_best


def offset_start(patch, x, b):
    """The offset of point x along vg(b) from p(b): a start for :func:`guide_coordinates`
    from approximate barycentrics b, cheap, and right where b is near (see guide_start)."""
    P, N = patch.p, patch.n
    b3 = 1.0 - b[0] - b[1]
    g = b[0] * N[0] + b[1] * N[1] + b3 * N[2]
    p = b[0] * P[0] + b[1] * P[1] + b3 * P[2]
    gg = dr.squared_norm(g)
    return dr.dot(x - p, g) * dr.select(gg > 0, dr.rcp(dr.select(gg > 0, gg, 1.0)), 0.0)


def _guide_cubic(patch, x):
    """Coefficients (c0, c1, c2, c3) of the patch's guide cubic at point x,
    det[q_0 + s n_0, q_1 + s n_1, q_2 + s n_2] = c0 + c1 s + c2 s^2 + c3 s^3 with
    q_i = p_i - x: zero where x lies in the offset triangle T(s) (:func:`guide_coordinates`)."""
    N = patch.n
    q = [patch.p[i] - x for i in range(3)]
    qq, nn = dr.cross(q[1], q[2]), dr.cross(N[1], N[2])
    mixed = dr.cross(q[1], N[2]) + dr.cross(N[1], q[2])
    return (dr.dot(q[0], qq), dr.dot(N[0], qq) + dr.dot(q[0], mixed),
            dr.dot(q[0], nn) + dr.dot(N[0], mixed), dr.dot(N[0], nn))


def _cubic_pieces(c, lo, hi):
    """The ends of the monotone pieces of the cubic c0 + c1 s + c2 s^2 + c3 s^3 on
    [lo, hi], four per lane (empty pieces where it has fewer): lo, its critical points (the
    derivative's roots, by the cancellation-free quadratic formula; none where c3 and c2
    vanish, as for a flat patch's parallel normals) clipped into [lo, hi] in order, hi."""
    c0, c1, c2, c3 = c
    Float = type(c0)
    # the derivative 3 c3 s^2 + 2 c2 s + c1: roots q / a and c1 / q
    a, bb = 3.0 * c3, 2.0 * c2
    disc = bb * bb - 4.0 * a * c1
    q = -0.5 * (bb + dr.copysign(dr.sqrt(dr.maximum(disc, 0.0)), bb))
    real = disc >= 0
    k1 = dr.clip(dr.select(real & (a != 0), q / dr.select(a != 0, a, 1.0), lo), lo, hi)
    k2 = dr.clip(dr.select(real & (q != 0), c1 / dr.select(q != 0, q, 1.0), lo), lo, hi)
    return [Float(lo), dr.minimum(k1, k2), dr.maximum(k1, k2), Float(hi)]


@dr.syntax
def _piece_root(c, lo, hi, active=True):
    """The root of the cubic c on its monotone piece [lo, hi] (:func:`_cubic_pieces`), by
    GUIDE_START_STEPS steps of Newton safeguarded by bisection: (root, valid), valid where
    the piece changes sign (lanes ``active``; a packet with none skips the steps)."""
    f_lo = _cubic(c, lo)                    # loop state: the bracket's low end's value,
    valid = active & (lo < hi) & (f_lo * _cubic(c, hi) <= 0)
    lo, hi = type(f_lo)(lo), type(f_lo)(hi)    # the bracket,
    t = 0.5 * (lo + hi)                     # and the iterate
    step = mi.UInt32(0)
    # Newton kept inside the shrinking bracket, bisecting where it would leave it (the
    # ends' values can be far apart: regula falsi alone stalled on a wide piece)
    while dr.hint(valid & (step < GUIDE_START_STEPS), exclude=[c, valid]):
        f, df = _cubic(c, t), (3.0 * c[3] * t + 2.0 * c[2]) * t + c[1]
        left = f * f_lo <= 0
        lo, hi, f_lo = dr.select(left, lo, t), dr.select(left, t, hi), dr.select(left, f_lo, f)
        newton = t - f / dr.select(df != 0, df, 1.0)
        inside = (df != 0) & (newton >= lo) & (newton <= hi)
        t = dr.select(inside, newton, 0.5 * (lo + hi))
        step += 1
    return t, valid


def _cubic(c, s):
    """c0 + c1 s + c2 s^2 + c3 s^3."""
    return ((c[3] * s + c[2]) * s + c[1]) * s + c[0]


@dr.syntax
def bracket_root(patch, o, d, t_lo, t_hi, b_lo, include_end, active):
    """The first crossing of the patch (its extension past the edges included) by the ray
    o + t d on [t_lo, t_hi], bracketed: a start for Newton in the root's basin, whatever the
    size of the basin, and the nearest root along that segment by construction (roots
    closer together than the samples' spacing excepted).

    The guide residual f (:func:`guide_residual`) is sampled at BRACKET_SAMPLES + 1 evenly
    spaced points; the first pair of neighbouring samples of opposite sign brackets a
    crossing, narrowed by BRACKET_STEPS regula falsi (Illinois) steps. Where no pair
    changes sign, the first interior sample where |f| has a strict local minimum is
    narrowed instead by as many golden-section steps on |f|: where a corner normal leans
    far from its face, the guide line through the root can be tangent to its interpolating
    sphere (the fold line of surface.surface_jet's clamp), and f there touches zero
    without changing sign (thingi68254.stl, patch 64, a ray at |cos| 0.96: f falls to 0 at
    the root and jumps back up past it). ``include_end`` False leaves out the pair ending
    at t_hi (t_hi a root already found: f there is zero up to rounding, its sign
    meaningless). ``b_lo`` approximates the guide coordinates b at t_lo (the prism map's);
    each point starts from its predecessor's s, and is checked against its b
    (guide_residual's ``b_ref``).

    A pair whose samples take different roots of a corner's quadratic (``branches`` of
    :func:`guide_residual`) holds a tear of the surface, where f jumps: its sign there says
    nothing (a sign change without a crossing, or a crossing and the jump cancelling). Such
    pairs before the first sign change of a pair without a tear (the first MAX_TEARS) are
    split at their tear in order (:func:`_split_tear`), and each side tested on its own;
    the first crossing found so wins, and where none is, that sign change is taken. On thingi68254.stl's patch 76 (corner 1's sphere nearly flat,
    kappa 0.012) the first sign change was the tear, 0.037 before the root, and Newton from
    there lost the patch; on patch 65 a root and the tear 0.14 past it fell between two
    samples 0.33 apart, f of one sign at both, and the bracket took the next root, 1.4
    farther.

    Returns (found, (b1, b2)): a bracket or a minimum was found, and the guide coordinates
    of its last point (Newton's start)."""
    Float = type(t_lo)
    span = t_hi - t_lo
    h = span * (1.0 / BRACKET_SAMPLES)
    x_lo = o + t_lo * d
    f_prev, b1_lo, b2_lo, s, c_prev = guide_residual(patch, x_lo, offset_start(patch, x_lo, b_lo),
                                                     b_lo)
    UInt = type(c_prev)
    # The samples and the steps are symbolic loops, not unrolled: each compiles one guide
    # residual instead of BRACKET_SAMPLES or BRACKET_STEPS copies in every walk kernel.
    k = mi.UInt32(1)                     # loop state: the sample
    t_prev, s_prev = Float(t_lo), Float(s)   # the previous sample's t and guide coordinate s
    b_prev = (Float(b1_lo), Float(b2_lo))   # and its guide coordinates b
    found = mi.Bool(False)               # a sign change seen: the bracket [ta, tb]
    ta, fa, tb, fb, sa = Float(t_lo), Float(f_prev), Float(t_lo), Float(f_prev), Float(s)
    tears = mi.UInt32(0)                 # pairs with a tear seen before any sign change
    # the first MAX_TEARS of them: left end (t, f, s, branches), right end (t, f, branches,
    # usable)
    slots = [(Float(t_lo), Float(f_prev), Float(s), UInt(c_prev), Float(t_lo), Float(f_prev),
              UInt(c_prev), mi.Bool(False)) for j in range(MAX_TEARS)]
    dip = mi.Bool(False)                 # a strict local minimum of |f| seen (no bracket)
    t_dip, s_dip, a_dip = Float(t_lo), Float(s), Float(dr.inf)
    b_dip = b_prev
    a_prev2 = Float(dr.inf)              # |f| two samples back
    # Past the first sign change nothing the result reads changes: the loop stops there.
    while dr.hint(active & ~found & (k <= BRACKET_SAMPLES),
                  exclude=[Float, UInt, active, d, h, include_end, o, patch, t_lo]):
        t_k = t_lo + h * Float(k)
        f_k, k1, k2, s, c_k = guide_residual(patch, o + t_k * d, s, b_prev)
        usable = include_end | (k != BRACKET_SAMPLES)
        jump = c_k != c_prev
        seen = jump
        slots = _record_tear(slots, seen, tears,
                             (t_prev, f_prev, s_prev, c_prev, t_k, f_k, c_k, mi.Bool(usable)))
        tears = dr.select(seen, tears + 1, tears)
        change = usable & ~jump & (f_prev * f_k < 0)
        ta, fa, sa = dr.select(change, t_prev, ta), dr.select(change, f_prev, fa), \
            dr.select(change, s_prev, sa)
        tb, fb = dr.select(change, t_k, tb), dr.select(change, f_k, fb)
        found |= change
        a_prev = dr.abs(f_prev)
        low = ~dip & (k >= 2) & (a_prev < a_prev2) & (a_prev < dr.abs(f_k))
        t_dip, s_dip = dr.select(low, t_prev, t_dip), dr.select(low, s_prev, s_dip)
        a_dip = dr.select(low, a_prev, a_dip)
        b_dip = (dr.select(low, b_prev[0], b_dip[0]), dr.select(low, b_prev[1], b_dip[1]))
        dip |= low
        a_prev2 = a_prev
        t_prev, f_prev, s_prev, b_prev, c_prev = t_k, f_k, s, (k1, k2), c_k
        k += 1
    # Tears before the first sign change, in order: a crossing on either side of one comes
    # first (where none does, the ray passed the surface there, through the tear or off it).
    # Where the side past a tear takes other branches than the pair's right end, a second
    # tear lies between them: that side is split next, for the surface between two tears
    # can be a strip narrower than the samples' spacing (moebius.ply, patch 1449, |cos|
    # 0.19: the root on a strip 0.002 long, the samples 0.05 apart, f of one sign on both
    # sides of it). One split a turn, so that the kernel holds one guide residual for it.
    settled = mi.Bool(False)             # loop state: a crossing found beside a tear
    j = mi.UInt32(0)                     # loop state: the slot split
    t_l, f_l, s_l, c_l, t_r, f_r, c_r, usable_r = slots[0]   # loop state: the pair split
    splits = mi.UInt32(0)                # loop state: splits so far
    torn = active & (tears > 0)          # loop state: lanes splitting
    while dr.hint(torn, exclude=[active, d, o, patch, slots, tears]):
        u, fu, w, fw, sw, c_w = _split_tear(patch, o, d, t_l, s_l, c_l, t_r, f_l, f_r, c_r,
                                            torn)
        before = torn & (f_l * fu < 0)
        inner = torn & ~before & (c_w != c_r)
        after = torn & ~before & ~inner & usable_r & (fw * f_r < 0)
        ta, fa, sa = dr.select(before, t_l, dr.select(after, w, ta)), \
            dr.select(before, f_l, dr.select(after, fw, fa)), \
            dr.select(before, s_l, dr.select(after, sw, sa))
        tb, fb = dr.select(before, u, dr.select(after, t_r, tb)), \
            dr.select(before, fu, dr.select(after, f_r, fb))
        settled |= before | after
        # next: the side past this tear, or the next slot
        j = dr.select(torn & ~inner, j + 1, j)
        nxt = _slot(slots, j)
        t_l, f_l, s_l, c_l = dr.select(inner, w, nxt[0]), dr.select(inner, fw, nxt[1]), \
            dr.select(inner, sw, nxt[2]), dr.select(inner, c_w, nxt[3])
        t_r, f_r = dr.select(inner, t_r, nxt[4]), dr.select(inner, f_r, nxt[5])
        c_r, usable_r = dr.select(inner, c_r, nxt[6]), dr.select(inner, usable_r, nxt[7])
        splits += 1
        torn &= ~settled & (j < dr.minimum(tears, MAX_TEARS)) & (splits < TEAR_SPLITS)
    found |= settled
    dip &= ~found
    # Illinois: the end kept twice in a row has its residual halved, so both ends move.
    # Golden section on |f| over the two intervals beside the minimum, in the same steps.
    golden = 0.3819660112501051
    lo, hi = t_dip - h, t_dip + h
    tc, s = dr.select(dip, t_dip, tb), dr.select(dip, s_dip, sa)
    fm = Float(a_dip)
    # b at ta, whose s (converged there) falsi starts from: no Newton steps
    a1, a2, _ = guide_coordinates(patch, o + ta * d, sa, False)
    b1, b2 = dr.select(dip, b_dip[0], a1), dr.select(dip, b_dip[1], a2)
    step = mi.UInt32(0)
    while dr.hint(active & (found | dip) & (step < BRACKET_STEPS),
                  exclude=[active, d, dip, found, golden, o, patch]):
        den = fb - fa
        falsi = dr.select(den != 0, (ta * fb - tb * fa) / dr.select(den != 0, den, 1.0), tb)
        # the golden point in the larger of the two parts on either side of the best so far
        right = (hi - tc) > (tc - lo)
        probe = dr.select(right, tc + golden * (hi - tc), tc - golden * (tc - lo))
        tn = dr.select(dip, probe, falsi)
        fc, c1, c2, sn, cn = guide_residual(patch, o + tn * d, s, (b1, b2))
        flip = fc * fb < 0
        ta, fa = dr.select(flip, tb, ta), dr.select(flip, fb, 0.5 * fa)
        tb, fb = tn, fc
        better = dip & (dr.abs(fc) < fm)
        # the minimum stays in [lo, hi]: the new point replaces the side it falls on, or,
        # where better, the best point moves and its old place bounds that side
        lo = dr.select(dip & right & better, tc, dr.select(dip & ~right & ~better, tn, lo))
        hi = dr.select(dip & ~right & better, tc, dr.select(dip & right & ~better, tn, hi))
        keep = ~dip | better
        tc = dr.select(keep, tn, tc)
        fm = dr.select(better, dr.abs(fc), fm)
        b1, b2, s = dr.select(keep, c1, b1), dr.select(keep, c2, b2), dr.select(keep, sn, s)
        step += 1
    return found | dip, (b1, b2)


def _slot(slots, j):
    """bracket_root's tear slot ``j`` per lane (the last where j is past them)."""
    out = slots[-1]
    for k in range(len(slots) - 2, -1, -1):
        out = tuple(dr.select(j == k, a, b) for a, b in zip(slots[k], out))
    return out


def _record_tear(slots, seen, tears, pair):
    """bracket_root's tear slots with ``pair`` put into slot ``tears`` where ``seen`` (one
    home, outside the symbolic loop: Dr.Jit's ``syntax`` takes no tuple targets)."""
    return [tuple(dr.select(seen & (tears == j), new, old) for new, old in zip(pair, slot))
            for j, slot in enumerate(slots)]


@dr.syntax
def _split_tear(patch, o, d, t_l, s_l, c_l, t_r, f_l, f_r, c_r, active):
    """Where the ray's points at t_l and t_r take different roots of a corner's quadratic
    (branches c_l at t_l, c_r at t_r), the tear between them narrowed by TEAR_STEPS
    bisection steps on the branches: (u, f(u), w, f(w), s(w), branches(w)), u < w the last
    points on the left's branches and off them, f the guide residual there (f(u) and f(w)
    are then the surface's two sides of the tear as seen from the ray). ``s_l`` starts the
    guide coordinate s.
    Only lanes ``active`` pay for it (a tear is rare: a corner's root switches only where
    its sphere is nearly flat and the guide line near tangent to it)."""
    u, fu, su = type(t_l)(t_l), type(f_l)(f_l), type(s_l)(s_l)
    w, fw, sw, cw = type(t_r)(t_r), type(f_r)(f_r), type(s_l)(s_l), type(c_r)(c_r)
    bu1, bu2, _ = guide_coordinates(patch, o + t_l * d, s_l, False)   # u's b (s converged)
    step = mi.UInt32(0)
    # A loop, not TEAR_STEPS copies of the guide residual: unrolled, the three splits of
    # bracket_root put 24 of them into every walk kernel, which slowed every render, torn
    # or not (docs/performance.md).
    while dr.hint(active & (step < TEAR_STEPS), exclude=[active, c_l, d, o, patch]):
        tm = 0.5 * (u + w)
        fm, bm1, bm2, sm, cm = guide_residual(patch, o + tm * d, su, (bu1, bu2))
        left = cm == c_l
        u, fu, su = dr.select(left, tm, u), dr.select(left, fm, fu), dr.select(left, sm, su)
        bu1, bu2 = dr.select(left, bm1, bu1), dr.select(left, bm2, bu2)
        w, fw, sw = dr.select(left, w, tm), dr.select(left, fw, fm), dr.select(left, sw, sm)
        cw = dr.select(left, cw, cm)
        step += 1
    return u, fu, w, fw, sw, cw


def ray_point(o, d, t):
    """The ray's point o + t d, rounded once (a fused multiply-add), where Newton measures
    the ray from (:func:`_solve`). Rounding t d first moves the point off the ray by up to
    an ulp of |t d|, the distance from the origin, where one rounding moves it by half an
    ulp of the point's own coordinates; a grazing ray turns that across-ray error into one
    along it, over |cos| (docs/robustness.md, *Grazing rays*: the float32 kernel against Mitsuba's
    own sphere). The walk's Embree queries keep o + t d, whose two roundings :func:`_step`
    allows for: fused there too, the walk's steps through drop.obj's tip fan (a hundred
    needle prisms narrower than a step) changed, and one ray of 10^6 stepped over its
    patch's prisms."""
    return dr.fma(d, t, o)


def _newton_step(v, t1, t2, e1, e2):
    """Newton's step for r_s(b) = o + t d from the surface point's offset v = r_s - o and
    its tangents (t1, t2): the residual (g1, g2) across the ray (along e1, e2), the step
    (s1, s2) = J^-1 g in barycentrics (zero where J, the tangents seen across the ray, is
    singular) and det J."""
    g1, g2 = dr.dot(v, e1), dr.dot(v, e2)
    j11, j12 = dr.dot(t1, e1), dr.dot(t2, e1)
    j21, j22 = dr.dot(t1, e2), dr.dot(t2, e2)
    det = j11 * j22 - j12 * j21
    inv = dr.select(det != 0, dr.rcp(det), 0.0)
    return g1, g2, (j22 * g1 - j12 * g2) * inv, (j11 * g2 - j21 * g1) * inv, det


def _polish(patch, o, d, e1, e2, b1, b2, r, t1, t2, scale, active):
    """One more Newton step, kept where it brings the surface point nearer the ray, on lanes
    ``active`` where the ray grazes the surface (|cos| below POLISH_COS against the normal
    at r, from its tangents t1, t2 at b) and the point lies off the ray by more than
    POLISH_ULPS float32 spacings of the coordinates (``scale``); returns (b1, b2, r, t1, t2).

    Newton stops once its step is below ``converged`` and its iterate lies on the ray within
    the acceptance distance, which reaches 16 eps of the coordinates and more: where the ray
    grazes, J is near singular, the last step's remainder is large, and the distance left
    across the ray, over |cos|, is one along it (thingi68254.stl: 18 ulps off the ray at
    |cos| 1e-3, the hit 0.013 beyond the exact one; docs/robustness.md).
    Only grazing rays, since the error along the ray is the one across it over |cos|: at
    steeper incidence a few ulps across stay far below any slack, and a third of all hits
    lie more than 4 ulps off (polishing them all cost hot renders several percent). A loop
    run once, so a packet with no such lane skips it (the LLVM backend runs both sides of an
    ``if`` for every lane). In float64 (the NumPy API) a point that far off
    is far below the slacks, and nothing is polished."""
    eps = dr.epsilon(type(b1))
    if eps < 1e-10:
        return b1, b2, r, t1, t2
    n = dr.cross(t1, t2)
    grazing = dr.abs(dr.dot(n, d)) < POLISH_COS * dr.norm(n)
    v = r - o
    off = _off_ray(v, d)
    lanes = active & grazing & (off > POLISH_ULPS * 2.0 * eps * scale)
    return _polish_once(patch, o, d, e1, e2, b1, b2, r, t1, t2, v, off, lanes)


def _off_ray(v, d):
    """How far the offset v from the ray's origin lies off the ray (d unit)."""
    return dr.norm(v - dr.dot(v, d) * d)


@dr.syntax
def _polish_once(patch, o, d, e1, e2, b1, b2, r, t1, t2, v, off, once):
    """:func:`_polish`'s step on lanes ``once``, from r's offset v from o and its distance
    ``off`` from the ray."""
    while dr.hint(once, exclude=[d, e1, e2, o, off, patch, v]):
        _, _, s1, s2, _ = _newton_step(v, t1, t2, e1, e2)
        n1, n2 = _clamp(b1 - s1, b2 - s2, CLAMP_MARGIN)
        rn, tn1, tn2 = patch.jet(n1, n2)
        vn = rn - o
        better = once & (_off_ray(vn, d) < off)
        b1, b2 = dr.select(better, n1, b1), dr.select(better, n2, b2)
        r, t1, t2 = dr.select(better, rn, r), dr.select(better, tn1, t1), dr.select(better, tn2, t2)
        once = mi.Bool(False)
    return b1, b2, r, t1, t2


def _clamp(b1, b2, margin):
    b1 = dr.maximum(b1, -margin)
    b2 = dr.maximum(b2, -margin)
    s = b1 + b2
    scale = dr.select(s > 1.0 + margin, (1.0 + margin) / s, 1.0)
    return b1 * scale, b2 * scale


def _close_to_ray(r, o, g1, g2, diameter):
    """Whether r, off the ray (o, d) by (g1, g2) across it, lies on it within Newton's
    acceptance distance (the test after :func:`newton_patch`'s loop)."""
    eps = dr.epsilon(type(g1))
    scale = dr.maximum(dr.max(dr.abs(r)), dr.max(dr.abs(o)))
    tol = ACCEPT_SQRT_EPS * dr.sqrt(eps) * diameter + 16.0 * eps * scale
    return g1 * g1 + g2 * g2 <= tol * tol


@dr.syntax
def newton_patch(patch, o, d, e1, e2, b1, b2, diameter, active,
                 iterations: int = NEWTON_ITERATIONS, open_edge=None):
    """Intersect ray (o, d) (d unit, e1/e2 completing an orthonormal frame) with one patch
    per lane, starting from barycentric (b1, b2). ``open_edge(edge, active)``, when given,
    says where edge ``edge`` of the lane's patch has no neighbour (the rim of an open
    surface), where a root past it is a hit only at a point of the rim on the ray.

    Returns a :class:`NewtonResult`; (b1, b2) are clamped into the patch."""
    it = mi.UInt32(0)
    strikes = mi.UInt32(0)
    prev_residual = dr.full(type(b1), dr.inf, dr.width(b1))
    prev_size = dr.full(type(b1), dr.inf, dr.width(b1))
    done = mi.Bool(~active)
    gave_up = mi.Bool(False)      # ended pushed out of the patch
    Array3 = type(patch.p[0])
    r = dr.zeros(Array3, dr.width(b1))            # the last jet, at the iterate before b
    t1 = dr.zeros(Array3, dr.width(b1))
    t2 = dr.zeros(Array3, dr.width(b1))
    db1 = dr.zeros(type(b1), dr.width(b1))        # b minus that iterate
    db2 = dr.zeros(type(b1), dr.width(b1))
    converged = CONVERGED * dr.sqrt(dr.epsilon(type(b1)))
    # (the ray, the patch and the bounds are read, never written: outside the loop state,
    # or Dr.Jit records the body a second time without them; tests/test_recording.py)
    while dr.hint(~done & (it < iterations), exclude=[o, e1, e2, patch, converged, iterations]):
        r, t1, t2 = patch.jet(b1, b2)
        g1, g2, s1, s2, det = _newton_step(r - o, t1, t2, e1, e2)
        size = dr.maximum(dr.abs(s1), dr.abs(s2))
        # Newton converges at least linearly near a root (quadratically unless the ray grazes);
        # a residual that stops shrinking means there is no root here: give up early.
        residual = dr.abs(g1) + dr.abs(g2)
        stalled = (it >= 3) & (residual > STALL_RATIO * prev_residual)
        prev_residual = residual
        scale = dr.select(size > TRUST_STEP, TRUST_STEP / size, 1.0)
        n1, n2 = b1 - s1 * scale, b2 - s2 * scale
        # A root inside the patch attracts the iterates; being pushed out of the enlarged
        # triangle twice in a row means the ray passes the patch by: stop early.
        out = (n1 < -CLAMP_MARGIN) | (n2 < -CLAMP_MARGIN) | (n1 + n2 > 1.0 + CLAMP_MARGIN)
        strikes = dr.select(out, strikes + 1, 0)
        n1, n2 = _clamp(n1, n2, CLAMP_MARGIN)
        db1, db2 = n1 - b1, n2 - b2
        b1, b2 = n1, n2
        # Quadratic convergence: once the step is below sqrt(eps) the next would be below eps.
        # Where Newton converges only linearly that fails (avocado.obj, patch 609, corner
        # normals at n . N = 0.17 and 0.18, float32: steps 1.7e-2, 6.3e-4, then 1.5e-4 to
        # go, the final point off the ray by more than the acceptance distance: a miss). So
        # a step below sqrt(eps) stops only where its iterate already lies on the ray within
        # that distance, or where the rate seen, the next step C size^2 with C = size /
        # prev^2, is at rounding level (below converged^2 = 9 eps), as in the quadratic
        # case; the first step has no rate and stops as before.
        small = (size < converged) & (_close_to_ray(r, o, g1, g2, diameter) |
                                      (size * size * size <= converged * converged * prev_size * prev_size))
        prev_size = size
        # (a stalled residual may have stalled at rounding level: that one is checked below)
        gave_up |= (strikes >= 2) & ~small
        done |= small | (det == 0) | (strikes >= 2) | stalled
        it += 1

    eps = dr.epsilon(type(b1))
    # Converged Newton lands at rounding level; the sqrt(eps) term admits the slower,
    # linear convergence at grazing incidence, where the ray is nearly tangent.
    tol = ACCEPT_SQRT_EPS * dr.sqrt(eps) * diameter
    # The surface at the final b is evaluated afresh, also after a step below `converged`:
    # moving the last jet along its tangents is second order in that step only where the
    # jet is smooth, and it is not where a guide line misses an interpolating sphere (the
    # root clamped, surface.surface_jet) near a corner normal almost in the face's plane.
    # There the moved point lay 2.4e-3 of the diagonal off r_s(b), inside the acceptance
    # tolerance of the ray: a hit on no surface (moebius.ply, patch 1449, n . N = 0.05;
    # kernel_false_hits). One jet per converged candidate.
    r = r + t1 * db1 + t2 * db2
    if active & ~gave_up:
        r, t1, t2 = patch.jet(b1, b2)
    scale = dr.maximum(dr.max(dr.abs(r)), dr.max(dr.abs(o)))
    b1, b2, r, t1, t2 = _polish(patch, o, d, e1, e2, b1, b2, r, t1, t2, scale,
                                active & ~gave_up)
    v = r - o
    t = dr.dot(v, d)
    converged = active & ~gave_up & (_off_ray(v, d) <= tol + 16.0 * eps * scale)
    b3 = 1.0 - b1 - b2
    b_min = dr.minimum(dr.minimum(b1, b2), b3)
    # The root is known to within the distance accepted above, delta, across the ray; through
    # the inverse of the cross-ray Jacobian J (the Newton matrix: the tangents seen across the
    # ray) that is |db1|, |db2| <= row sums of |J^-1| delta, and |db3| <= their sum. A ray
    # aimed at an edge can thus converge outside both patches of the edge by that much (in
    # float32, ~1e-5 to 1e-4 on a patch 1/40 of a mesh viewed from two diagonals: each patch
    # then sent the walk to the other and neither took it). Accepted as inside up to that
    # uncertainty (at most EDGE_TOLERANCE_MAX) where a neighbour lies across that edge
    # (`near`, settled by _accept_near: past a boundary edge the extension is no surface);
    # in float64 it is ~1e-10, below EDGE_TOLERANCE.
    j11, j12 = dr.dot(t1, e1), dr.dot(t2, e1)
    j21, j22 = dr.dot(t1, e2), dr.dot(t2, e2)
    det = j11 * j22 - j12 * j21
    delta = tol + 16.0 * eps * scale
    spread = (dr.abs(j11) + dr.abs(j12) + dr.abs(j21) + dr.abs(j22)) * delta
    bound = dr.select(dr.abs(det) * ACROSS_MARGIN > spread,
                      spread / dr.maximum(dr.abs(det), 1e-30), ACROSS_MARGIN)
    uncertain = dr.minimum(bound, EDGE_TOLERANCE_MAX)
    # A root on the patch's extension lies across the edge opposite the most negative
    # barycentric: edge e joins corners e and e+1, so corner k faces edge k+1.
    exit_edge = dr.select((b1 <= b2) & (b1 <= b3), mi.UInt32(1),
                          dr.select(b2 <= b3, mi.UInt32(2), mi.UInt32(0)))
    # Past the rim (an edge without a neighbour) the extension is no surface, and no fixed
    # tolerance fits both precisions: EDGE_TOLERANCE (1e-5) there let the float64 trace hit
    # rays that pass outside the rim by up to 1e-5 (barycentric; exact roots at -4e-6 to
    # -1e-5 on mixed_faring.obj and prout.obj), while the float32 root, uncertain by 1e-5
    # to 1e-4, missed rays crossing just inside it. A root past the rim, up to its whole
    # uncertainty, is a hit only where the point of the rim along the loose direction (below)
    # lies on the ray within delta, in either precision (_rim_lanes).
    rim = _rim_lanes(open_edge, exit_edge, converged & (b_min < 0.0))
    inside = (b_min >= -EDGE_TOLERANCE) & ~rim
    near = ~inside & ~rim & (b_min >= -dr.maximum(EDGE_TOLERANCE, uncertain))
    # Past EDGE_TOLERANCE_MAX, up to the root's whole uncertainty (`bound`, at most
    # ACROSS_MARGIN), the root is as good as one on the patch where a point of the edge lies
    # on the ray within the same distance delta: then the ray meets the surface there as
    # closely as any accepted root does. On torus3.obj rays aimed at an edge at |cos| 0.05
    # to 0.14 converged in float32 to roots 2e-4 to 6e-4 past the edge on both patches
    # (det J 0.01 to 0.04: the root is loose along one direction of b, across the edge),
    # each sent the walk to the other and neither took it: a pinhole. The edge point tried
    # is the one the linearised residual moves least to: the step db onto the edge
    # (c . db = -b_min, c the gradient of the negative barycentric) minimising |J db|,
    # db = -b_min M^-1 c / (c' M^-1 c), M = J'J, i.e. along the loose direction (clamping
    # by scaling moved the point along a stiff one, 1.5e-4 off a ray that the float64
    # root meets inside the patch). The surface there, evaluated afresh, is the hit
    # reported (t its projection on the ray): on the surface, off the ray by at most delta.
    Float = type(b1)
    cx = dr.select(exit_edge == 1, Float(1.0), dr.select(exit_edge == 2, Float(0.0), Float(-1.0)))
    cy = dr.select(exit_edge == 1, Float(0.0), dr.select(exit_edge == 2, Float(1.0), Float(-1.0)))
    # With A = adj J (J^-1 = A / det) that is db = -b_min A A' c / |A' c|^2: no division by
    # det, finite where J is near singular (a grazing ray; the distance test decides).
    a1, a2 = j22 * cx - j21 * cy, j11 * cy - j12 * cx                  # A' c
    u1, u2 = j22 * a1 - j12 * a2, j11 * a2 - j21 * a1                  # A A' c
    k = -b_min / dr.maximum(a1 * a1 + a2 * a2, dr.smallest(type(b1)))
    e1b, e2b = _clamp(b1 + k * u1, b2 + k * u2, 0.0)
    beyond = converged & ~near & ~inside & (b_min >= -bound)
    onto = mi.Bool(False)
    if beyond:
        rc, tc1, tc2 = patch.jet(e1b, e2b)
        vc = rc - o
        tc = dr.dot(vc, d)
        onto = beyond & (_off_ray(vc, d) <= delta)
        r = dr.select(onto, rc, r)
        t1 = dr.select(onto, tc1, t1)
        t2 = dr.select(onto, tc2, t2)
        t = dr.select(onto, tc, t)
    near = near | (onto & ~rim)
    c1, c2 = _clamp(b1, b2, 0.0)
    c1, c2 = dr.select(onto, e1b, c1), dr.select(onto, e2b, c2)
    # Report the root itself, which lies on the ray, with its barycentrics clamped into the
    # patch (a hit lies at most EDGE_TOLERANCE outside, on the patch's smooth extension, which
    # parts from the neighbour only to second order). Moving the point to the clamped
    # barycentrics instead would move it along the surface, off the ray, by up to
    # EDGE_TOLERANCE times the patch's size: to first order.
    hit = converged & (inside | (rim & onto))
    return NewtonResult(hit=hit, t=t, b1=c1, b2=c2,
                        iterations=it, across=converged & ~hit & (b_min >= -ACROSS_MARGIN),
                        exit_edge=exit_edge, point=r, dr1=t1, dr2=t2, near=converged & near)


def _rim_lanes(open_edge, exit_edge, active):
    """Lanes of ``active`` (roots past edge ``exit_edge``) where that edge is the rim:
    ``open_edge(exit_edge, active)``, or none where the caller gave no ``open_edge``."""
    if open_edge is None:
        return mi.Bool(False)
    return active & open_edge(exit_edge, active)


def _accept_near(ps, candidate, res, active):
    """A root past an edge by no more than its own uncertainty (``res.near``: within
    EDGE_TOLERANCE_MAX, or farther with the edge point that lies on the ray, which is then
    the hit, :func:`newton_patch`) is a hit where a patch lies across that edge: the ray
    meets the surface at the edge, and the patch's extension there parts from the
    neighbour only to second order. Past a boundary
    edge it stays a miss (the extension is no surface there: a ray passing the boundary
    would otherwise be stopped by nothing; :func:`_solve` has newton_patch settle roots
    past the rim itself, by the rim point on the ray). Updates ``res`` in place."""
    near = active & res.near
    across = dr.gather(mi.UInt32, ps.neighbor, candidate * 3 + res.exit_edge, near)
    take = near & (across != INVALID)
    res.hit = res.hit | take
    res.across = res.across & ~take
    return res


# Float-typed fields below have the precision of the solve: ``mi.Float`` when rendering, its
# float64 twin for the NumPy API (:mod:`sphere_patch.tracer`); Array3 likewise.


@dataclasses.dataclass
class NewtonResult:
    """Outcome of :func:`newton_patch` per lane: ``hit`` (converged inside the patch) at
    ray parameter ``t`` and barycentrics ``(b1, b2)``; ``across``: converged on the patch's
    extension beyond edge ``exit_edge``, so the surface point is probably on the neighbour
    there; ``point``, ``dr1``, ``dr2``: r_s and its tangents at the returned barycentrics."""

    hit: mi.Bool
    t: mi.Float
    b1: mi.Float
    b2: mi.Float
    iterations: mi.UInt32
    across: mi.Bool
    exit_edge: mi.UInt32
    point: mi.Point3f       # r_s(b1, b2)
    dr1: mi.Vector3f        # the tangents there (to first order in the last clamp)
    dr2: mi.Vector3f
    near: mi.Bool           # converged past an edge within its own uncertainty (_accept_near)


@dataclasses.dataclass
class BestHit:
    """The nearest patch hit found so far by the walk of :func:`trace`, per lane: ray
    parameter ``t`` (the walk's bound: tmax, or the nearest other shape, until a patch is
    hit), ``patch`` (INVALID until one is), barycentrics, and r_s with its tangents there."""

    t: mi.Float
    patch: mi.UInt32
    b1: mi.Float
    b2: mi.Float
    point: mi.Point3f
    dr1: mi.Vector3f
    dr2: mi.Vector3f

    @classmethod
    def none(cls, t, Float, Array3):
        """No patch hit yet, the walk bounded by ``t``."""
        n = dr.width(t)
        return cls(t=t, patch=mi.UInt32(INVALID), b1=Float(0.0), b2=Float(0.0),
                   point=dr.zeros(Array3, n), dr1=dr.zeros(Array3, n), dr2=dr.zeros(Array3, n))

    @classmethod
    def of(cls, res: NewtonResult, patch):
        return cls(t=res.t, patch=patch, b1=res.b1, b2=res.b2, point=res.point, dr1=res.dr1,
                   dr2=res.dr2)


@dataclasses.dataclass
class TraceResult:
    """Per lane: ``t`` (inf where nothing was hit), ``patch`` (row of the table, INVALID
    where the hit is not a patch), ``b1``, ``b2``, and ``pi``: the preliminary intersection of
    another shape where that was hit first (its ``t`` measured from the original origin)."""

    t: mi.Float
    patch: mi.UInt32
    b1: mi.Float
    b2: mi.Float
    pi: mi.PreliminaryIntersection3f
    crossings: mi.UInt32         # prism crossings Embree reported
    newton_iterations: mi.UInt32  # over all candidates tested
    steps: mi.UInt32             # steps of the walk (Embree queries and queued tests)
    point: mi.Point3f            # r_s at the hit, and its tangents (where ``patch`` is valid)
    dr1: mi.Vector3f
    dr2: mi.Vector3f


@dr.syntax
def _final(ps, prism, b1, b2, point, x_c, d, active):
    """Whether a hit at ``point`` (barycentrics b1, b2 of the patch of ``prism``) of a ray of
    direction d, whose walk has seen every crossing up to one of that prism at ``x_c``, is the
    nearest: the hit is on the prism's own piece of surface and the ray meets the sheet
    through the prism only once (steep against the normals of every patch whose prisms come
    near, or, where the segment from x_c stays clear of those prisms, against the prism's own
    normals), or the hit is in the prism's ball and the ray meets the sheet there only once
    (:mod:`sphere_patch.sheets`)."""
    dv = mi.Vector3f(d)
    cone = ps.records.cone(prism, active)          # axis, sin(stop_q)
    ball = ps.records.ball(prism, active)
    info = ps.records.info(prism, active)
    steep = dr.abs(dr.dot(dv, cone.axis))
    own = sub_triangle(b1, b2, info.level) == info.local
    near = own & (steep <= cone.sin)
    clear = mi.Bool(False)
    if near:
        w = ps.records.clear(prism, near)          # thresholds W, sin(alpha_q)
        map1 = ps.records.map(prism, 0, near)
        map2 = ps.records.map(prism, 1, near)

        def mapped(x):
            c1, c2 = map1(x), map2(x)
            return c1, c2, 1.0 - c1 - c2

        e1, e2, e3 = mapped(mi.Vector3f(x_c))
        h1, h2, h3 = mapped(mi.Vector3f(point))
        w1, w2, w3 = w.w
        clear = near & (steep > w.sin_alpha) & (dr.minimum(e1, h1) > w1) & \
            (dr.minimum(e2, h2) > w2) & (dr.minimum(e3, h3) > w3)
    return active & ((own & (steep > cone.sin)) | clear |
                     ((steep > info.sin_spread) & ball.holds(mi.Point3f(point))))


def _loose_start(local, k, Float):
    """Newton's start in a prism of a patch with independent prisms: the barycentrics
    (b1, b2) of the centroid of its sub-triangle (index ``local`` of the patch cut k x k,
    the inverse of :func:`sub_triangle`).

    The prism's plane guess maps the ray through the affine map of its sub-triangle's
    surface corners, which a corner normal near the face's plane distorts (the surface
    packs much of the parameter triangle into little space there): on moebius.ply's
    patches 1385, 1401 and 1417 (n . N 0.05 to 0.2) the guesses of the prism holding the
    root lay 0.05 to 0.15 off it, in the basin of a second root 1e-3 to 6e-3 of the
    diagonal farther along the ray, and its own centroid in the root's basin."""
    up_count = (k * (k + 1)) // 2
    up = local < up_count
    m = dr.select(up, k, k - 1)                    # rows of up (down) triangles: m - i each
    rank = dr.select(up, local, local - up_count)
    before = lambda i: i * m - (i * (i - dr.minimum(i, 1))) // 2     # entries before row i
    a = 2.0 * Float(m) + 1.0
    i = mi.UInt32(dr.maximum(dr.floor(0.5 * (a - dr.safe_sqrt(a * a - 8.0 * Float(rank)))), 0.0))
    i = dr.select(before(i + 1) <= rank, i + 1, i)         # against rounding in the root
    i = dr.select((i > 0) & (before(i) > rank), i - 1, i)
    j = rank - before(i)
    third = dr.select(up, 1.0 / 3.0, 2.0 / 3.0)
    kf = Float(k)
    return (Float(i) + third) / kf, (Float(j) + third) / kf


def _nearer(a, b, tmin):
    """Lanes where Newton result ``a`` is a hit at or past ``tmin`` nearer than ``b``'s (or
    ``b`` found none there)."""
    return a.hit & (a.t >= tmin) & (~b.hit | (b.t < tmin) | (a.t < b.t))


def sub_triangle(b1, b2, k):
    """Index, in :func:`~sphere_patch.geometry.barycentric_grid` order, of the sub-triangle
    of a patch cut k x k (k a UInt32 per lane) that holds barycentrics (b1, b2)."""
    kf = mi.Float(k)
    x, y = mi.Float(b1) * kf, mi.Float(b2) * kf
    i = dr.minimum(mi.UInt32(dr.maximum(dr.floor(x), 0.0)), k - 1)
    j = dr.minimum(mi.UInt32(dr.maximum(dr.floor(y), 0.0)), k - 1 - i)
    fx, fy = x - mi.Float(i), y - mi.Float(j)
    up = (fx + fy <= 1.0) | (i + j + 1 >= k)
    # grid points (i, j) run by i, then j: i k - i (i - 1) / 2 + j of them precede (i, j)
    before = i * k - (i * (i - 1)) // 2 + j
    return dr.select(up, before, (k * (k + 1)) // 2 + before - i)


@dataclasses.dataclass
class Origin:
    """Where a ray leaves a patch: ``patch`` (INVALID where it does not start on one), the
    barycentrics (b1, b2) and the true normal there."""

    patch: mi.UInt32
    b1: mi.Float
    b2: mi.Float
    normal: mi.Vector3f


def _ball_exit(ps: PatchSet, origin: Origin, o, d, t_cur, active):
    """Where the walk of a ray leaving the surface at ``origin`` may start: past the ball of
    the origin's prism where the ray leaves steeply enough to meet the sheet in that ball
    only once (:mod:`sphere_patch.sheets`), else ``t_cur``."""
    Float = type(t_cur)
    leaving = active & (origin.patch != INVALID)
    level = dr.gather(mi.UInt32, ps.patch_level, origin.patch, leaving)
    q0 = dr.gather(mi.UInt32, ps.patch_first, origin.patch, leaving) + \
        sub_triangle(origin.b1, origin.b2, level)
    cone = ps.records.cone(q0, leaving)
    ball = ps.records.ball(q0, leaving)
    once = leaving & ball.holds(mi.Point3f(o)) & (
        dr.abs(dr.dot(mi.Vector3f(d), cone.axis)) > ps.records.info(q0, leaving).sin_spread)
    oc = ball.centre - mi.Point3f(o)
    tc = dr.dot(oc, mi.Vector3f(d))
    t_exit = tc + dr.safe_sqrt(ball.radius * ball.radius - (dr.squared_norm(oc) - tc * tc))
    return dr.select(once, dr.maximum(t_cur, Float(t_exit)), t_cur)


def _solve(ps, candidate, ray, b, diameter, active, iterations, t_base=0.0, inline=False):
    """:func:`newton_patch` of ``ray`` = (o, d, e1, e2) on patch ``candidate`` from
    barycentrics b = (b1, b2), a root just past an edge settled by :func:`_accept_near`.

    Newton measures the ray from its point at ``t_base`` (where it meets the candidate's
    prism), not from o: the residual r_s - o rounds at an ulp of the distance to o, and a
    grazing ray turns that across-ray error into one along it over |cos| (float32, rays
    from 2 diagonals: roots on the right patch 1e-4 to 9e-4 of the diagonal beyond the
    target at |cos| 1e-4 to 4e-3, cuboid.obj and noisy_sphere.obj). The point itself
    rounds once (:func:`ray_point`), at half an ulp of coordinates near the mesh.

    Newton runs as a symbolic call (``dr.switch`` with one target, :func:`one_body`), or
    ``inline``: the walk inlines its first start, which every candidate makes, and calls
    one body for the other seven, which few lanes need (a call passes its arguments
    through memory)."""
    o, d, e1, e2 = ray
    Float = type(b[0])

    def solve(active, candidate, o, d, e1, e2, b1, b2, diameter, t_base):
        patch = ps.table.fetch(candidate, active)

        def open_edge(edge, lanes):    # the candidate's edge has no patch across (the rim)
            return dr.gather(mi.UInt32, ps.neighbor, candidate * 3 + edge, lanes) == INVALID

        res = newton_patch(patch, ray_point(o, d, t_base), d, e1, e2, b1, b2, diameter,
                           active, iterations, open_edge)
        res.t = res.t + t_base
        return _accept_near(ps, candidate, res, active)

    args = (mi.Bool(active), candidate, o, d, e1, e2, Float(b[0]), Float(b[1]),
            Float(diameter), Float(t_base))
    return solve(*args) if inline else one_body(solve, *args)


def _entry_side(patch, o, d, t_in, to_bary):
    """The side of the patch's surface the ray's point at ``t_in`` (its prism entry) lies on,
    and the branches there: the sign of the guide residual (:func:`guide_residual`, exact;
    the surface normal at the prism map's barycentrics instead misjudged it where that map
    is coarse) and the corner roots its guide line's surface point takes."""
    x, b = o + t_in * d, to_bary(t_in)
    side, _, _, _, branches = guide_residual(patch, x, offset_start(patch, x, b), b)
    return side, branches


@dr.syntax
def _bracketed(ps, candidate, patch, ray, res, t_in, far, to_bary, diameter, active,
               iterations):
    """Newton (:func:`_solve`) from the first crossing bracketed (:func:`bracket_root`) on
    the ray's segment from the prism entry ``t_in`` to the root found (``res``: a hit, or
    one on the patch's extension past an edge), or, where none was, to a prism diameter
    ``far`` past the entry (the prism lies within it). Lanes without a bracket get no hit
    (Newton is not run for them).

    A crossing of the patch's extension past an edge is no hit: the segment past it is
    bracketed again (up to BRACKET_ROUNDS rounds in all), for the patch itself may come
    next. On thingi68254.stl the first crossing of patches 21, 67 and 74 by steep rays lay
    past an edge (0.01 to 0.05 in barycentrics), the patch's own 0.4 to 0.9 farther, beyond
    a tear; the bracket stopped at the first, and the walk took a farther patch or none.
    And where ``res`` is such a crossing, the segment before it is bracketed first, then the
    one past it: a root of the patch just before one of its extension (a grazing ray across
    an edge) shares a sample spacing with it, f has one sign at both samples, and the
    bracket over the whole segment saw neither (thingi68254.stl, patch 25, |cos| 0.061: the
    patch 0.108 before the extension root, the samples 0.138 apart). Where the crossings
    before that root are odd, the segment's ends differ in sign and the bracket finds one.
    (Bracketing the segment before only where f's sign just before the root says they are
    odd cost more than it saved: the check runs on every lane bracketed.)"""
    o, d, _, _ = ray
    t_far = t_in + far
    ext = ~res.hit & res.across & (res.t > t_in) & (res.t < t_far)
    out = dataclasses.replace(res, hit=mi.Bool(False))   # loop state: the last round's root
    t_lo = type(t_in)(t_in)                 # loop state: the round's segment [t_lo, t_hi]
    t_hi = dr.select(res.hit | ext, res.t, t_far)
    include_end = ~(res.hit | ext)          # loop state: t_hi is no root (bracket_root)
    rest = mi.Bool(ext)                     # loop state: the segment past res's root is to come
    going = mi.Bool(active)                 # loop state: lanes bracketing another round
    rounds = mi.UInt32(0)                   # loop state: rounds run
    its = mi.UInt32(0)                      # loop state: Newton iterations, all rounds
    while dr.hint(going & (rounds < BRACKET_ROUNDS),
                  exclude=[active, d, diameter, far, iterations, o, patch, ps, ray, res, t_far,
                           t_in]):
        found, b = bracket_root(patch, o, d, t_lo, t_hi, to_bary(t_lo), include_end, going)
        r = _solve(ps, candidate, ray, b, diameter, going & found, iterations, t_in)
        out = dr.select(going, r, out)
        its += dr.select(going, r.iterations, 0)
        # a root on the extension inside the segment: the rest of the segment next ...
        past = going & found & ~r.hit & r.across & (r.t > t_lo) & (r.t < t_hi)
        # ... else, with no hit before res's root on the extension, the segment past it
        on = going & ~r.hit & ~past & rest
        t_lo = dr.select(past, _just_past(r.t, t_hi),
                         dr.select(on, _just_past(res.t, t_far), t_lo))
        t_hi = dr.select(on, t_far, t_hi)
        include_end |= on
        rest &= ~on
        going = past | on
        rounds += 1
    out.iterations = its
    return out


def _just_past(t_root, t_end):
    """A start for the segment past a root at t_root towards t_end: past it by a 32nd of
    a bracket sample spacing (f is zero at the root up to rounding)."""
    return t_root + (t_end - t_root) * (1.0 / (32 * BRACKET_SAMPLES))


def trace(scene, ps: PatchSet, o, d, tmin, tmax, active=True,
          iterations: int = NEWTON_ITERATIONS, any_hit: bool = False,
          origin: Origin = None) -> TraceResult:
    """Nearest hit within [tmin, tmax) of ray (o, d), d unit (world coordinates), among the
    smooth patches of ``ps`` and the other shapes of the world ``scene`` (None, or a scene
    without other shapes: patches only). With ``any_hit`` the walk stops at the first hit
    found (for visibility tests).

    A ray leaving the surface may say where from (``origin``). Where it leaves steeply enough
    that it cannot meet the sheet of surface in the ball of its origin's prism again
    (:mod:`sphere_patch.sheets`), the walk starts where it leaves that ball.

    The precision of ``o`` and ``d`` (and of ``ps.table``) is the precision of the Newton
    solve: ``mi.Point3f`` when rendering, float64 arrays for exact answers in
    :meth:`PatchMesh.intersect`; Embree always sees the float32 ray (in the prisms' frame).

    ===============  =============================================================
    ``scene``        the world scene (its other shapes are opaque), or None
    ``ps``           :class:`~sphere_patch.patchset.PatchSet` of the smooth shapes
    ``o``, ``d``     ray origin and unit direction (world coordinates)
    ``tmin``         start of the ray segment (Float or float)
    ``tmax``         end of it
    ``active``       lanes to trace
    ``iterations``   Newton iterations per candidate at most
    ``any_hit``      stop at the first hit (shadow rays)
    ``origin``       where the ray leaves a patch (:class:`Origin`), or None
    ===============  =============================================================

    The walk runs as a symbolic call (:func:`one_body`): an integrator tracing several rays
    per bounce (the next hit, shadow rays) compiles it once per kind (nearest, any hit)."""
    Float = type(o.x)

    def walk(active, o, d, tmin, tmax, origin):
        return _walk(scene, ps, o, d, tmin, tmax, active, iterations, any_hit, origin)

    return one_body(walk, mi.Bool(active), o, d, Float(tmin), Float(tmax), origin)


def one_body(function, active, *args):
    """``function(active, *args)`` as a symbolic call (``dr.switch`` with one target).

    Dr.Jit records a symbolic call's body once per kernel whatever the number of call
    sites (identical bodies share one callable), where inlined code is compiled again at
    every site: the walk calls Newton from seven of its eight starts, and an integrator
    calls the walk for each ray it traces per bounce. The mask is an ordinary first argument, not
    ``dr.switch``'s ``active``: every lane makes the call, as if the code were inlined,
    and inactive lanes return what the function returns for them (``dr.switch`` would
    zero them)."""
    return dr.switch(mi.UInt32(0), [function], active, *args)


@dr.syntax
def _walk(scene, ps: PatchSet, o, d, tmin, tmax, active, iterations, any_hit, origin) -> TraceResult:
    """The body of :func:`trace`."""
    Float = type(o.x)
    e1, e2 = _frame(d)
    # o in the frame of the prisms and tables (PatchSet.frame_origin), for all but the
    # world scene's other shapes
    shifted = bool(ps.frame_origin.any())
    o_w = o                            # the world ray's origin (for the other shapes)
    o = o - type(o)(*map(float, ps.frame_origin)) if shifted else o
    ray = (o, d, e1, e2)               # what Newton sees of the ray
    active = mi.Bool(active)
    tmin = Float(tmin)
    t_cur = Float(tmin)                # loop state: where the next Embree query starts
    finished = mi.UInt32(INVALID)      # loop state: a patch the ray meets nowhere ahead
    if origin is not None:
        t_cur = _ball_exit(ps, origin, o, d, t_cur, active)
    # prisms holding the walk's start are left within `reach`: go at least that far
    t_reach = t_cur + ps.reach
    _, Array3, _, _ = array_types(type(ps.diameter))
    # loop state: the nearest patch hit so far, and the bound of the walk
    best = BestHit.none(dr.select(active, Float(tmax), dr.inf), Float, Array3)
    # Shapes other than the smooth ones are opaque: the nearest of them bounds the walk.
    other_pi = dr.zeros(mi.PreliminaryIntersection3f)
    if dr.hint(scene is not None and len(scene.shapes()) > ps.shape_count, mode="scalar"):
        world = mi.Ray3f(mi.Point3f(o_w + tmin * d), mi.Vector3f(d))
        world.maxt = mi.Float(Float(tmax) - tmin)
        other_pi = scene.ray_intersect_preliminary(world, coherent=False, active=active)
        other_pi.t = mi.Float(tmin + Float(other_pi.t))
        best.t = dr.select(other_pi.is_valid(), Float(other_pi.t), best.t)

    # The rest of the loop state:
    last = mi.UInt32(INVALID)          # the patch tested last
    last_prism = mi.UInt32(INVALID)    # the prism it was tested from (INVALID: from a queue)
    last_missed = mi.Bool(False)       # that test found no root on the patch (nor across)
    hops = mi.UInt32(0)                # consecutive jumps across patch edges
    pending = mi.UInt32(INVALID)       # a patch queued for testing at t_pending
    t_pending = Float(0.0)             # the crossing that queued it
    crossings = mi.UInt32(0)           # prism crossings Embree reported
    steps = mi.UInt32(0)               # Embree queries and queued tests
    newton_its = mi.UInt32(0)          # Newton iterations, all candidates
    walking = mi.Bool(active)          # lanes still walking
    if dr.hint(any_hit, mode="scalar"):
        walking &= ~other_pi.is_valid()
    # The ray, the tables and the bounds are read, never written, in the loop and its `if`s:
    # outside their state (`exclude`), or Dr.Jit, finding them unchanged, records the body
    # a second time without them (OptimizeLoops), and every nested loop with it.
    while dr.hint(walking, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
        # Either test the neighbour queued by the last wall crossing, or find the next
        # crossing. Neighbouring prisms can share a wall exactly (coplanar normals along an
        # edge, as on spheres and cylinders); Embree then reports one of the two coincident
        # triangles, and stepping past it would skip the other: so a wall crossing always
        # tests the patch across that wall too.
        use_pending = walking & (pending != INVALID)
        tracing = walking & ~use_pending
        query = mi.Ray3f(mi.Point3f(o + t_cur * d), mi.Vector3f(d))
        query.maxt = mi.Float(dr.maximum(best.t, t_reach) - t_cur)   # (3rd positional arg: time)
        pi = ps.scene.ray_intersect_preliminary(query, coherent=False, active=tracing)
        hit = tracing & pi.is_valid()
        t_c = dr.select(use_pending, t_pending, t_cur + Float(pi.t))
        is_hull, prism, local = ps.classify(pi)
        is_hull &= hit
        info = ps.records.info(prism, is_hull)
        # Past the best hit (the walk goes on to `reach` to see the exits of prisms holding
        # the origin) only a prism entered before it can hold a nearer one: its entry lies
        # less than its diameter before this crossing.
        is_useful = is_hull & (t_c - Float(info.diameter) < best.t)
        wall = is_useful & (local >= 2)
        wall_neighbor = ps.records.wall_patch(prism, (local - 2) // 2, wall)
        crossed = info.patch
        candidate = dr.select(use_pending, pending, dr.select(is_useful, crossed, INVALID))
        # The patch just tested is not tested again where the walk only leaves the prism it
        # was tested from, or passes into the next prism of the same patch in a shared
        # shell; a ray that comes back into the patch's shell elsewhere tests it again (a
        # second root). Into the next prism of a patch with independent prisms
        # (hulls._loose_prisms: the internal walls crossed are theirs) the test is repeated,
        # from that prism's guess and piece (_loose_start), the nearest root kept: such a
        # patch has a corner normal near its plane, and Newton's basins there are small
        # (moebius.ply, patch 1433, n . N = 0.10: the first of 12 prisms crossed gave up
        # after 5 iterations, the others were skipped: a pinhole) or lead to a second root
        # (patches 1385, 1401, 1417, n . N 0.05 to 0.2: rays at |cos| 0.08 to 0.80 meet
        # them twice within 1e-3 to 6e-3 of the diagonal, the first prisms' guesses lie in
        # the farther root's basin, and the prisms where Newton finds the first were
        # skipped once the patch had a hit).
        again = (candidate == last) & (use_pending | (prism == last_prism))
        test = (candidate != INVALID) & ~again & (candidate != finished)
        across = mi.UInt32(INVALID)
        stop = mi.Bool(False)
        behind = mi.Bool(False)
        missed = mi.Bool(False)
        if dr.hint(test, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
            patch = ps.table.fetch(candidate, test)
            diameter = dr.gather(Float, ps.diameter, candidate, test)
            t_in = dr.maximum(t_c, tmin)
            first, second, oblique, far, to_bary = _initial_guesses(
                ps, candidate, prism, test & ~use_pending, info.diameter, o, d, t_in, test)
            res = _solve(ps, candidate, ray, first, diameter, test, iterations, t_in, inline=True)
            newton_its += res.iterations
            loose = test & ~use_pending & (dr.gather(mi.UInt32, ps.patch_loose, candidate, test) != 0)
            if dr.hint(loose, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                res6 = _solve(ps, candidate, ray, _loose_start(info.local, info.level, Float),
                              diameter, loose, iterations, t_in)
                newton_its += res6.iterations
                if dr.hint(_nearer(res6, res, tmin), exclude=[Float, d, iterations, o, ps, ray,
                                                                t_reach, tmin]):
                    res = res6
            # A miss from the first guess is tried again from the second: at grazing
            # incidence the 2-D map folds; where the first run ended on the patch's
            # extension, the patch may fold back near that edge (thingi68254.stl, a ray at
            # |cos| 0.98 through a patch's shell near its edge, whose first guess led Newton
            # to a root on the extension while the patch's own lay 0.03 inside); and a steep
            # ray's plane guess can lie outside the root's basin where the entry's does not
            # (thingi68254.stl, patch 74, |cos| 0.88: Newton from the plane guess pushed out
            # past the edge b1 = 0 in 2 iterations, from the entry converged in 3). Only
            # candidates that found nothing pay for it.
            retry = test & ~res.hit
            if dr.hint(retry, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                res2 = _solve(ps, candidate, ray, second, diameter, retry, iterations, t_in)
                newton_its += res2.iterations
                if res2.hit | ~res.across:
                    res = res2
            # Both starts lost the patch: start once more from the surface point nearest
            # the ray among fixed seeds (_nearest_seed; only candidates that found nothing),
            # on a hard patch (hulls.hard_patches), or where the ray is oblique to the prism:
            # a grazing ray can meet a plain patch twice close together, where the seed or
            # the bracket below finds the first root (avocado.obj, patch 172, n . N 0.92,
            # |cos| 0.016; bunny_simple.obj patches 4788 and 4703, |cos| 0.026 and 0.013:
            # without them the walk took the second, 4e-4 to 1.4e-3 farther).
            hard = dr.gather(mi.UInt32, ps.patch_hard, candidate, test) != 0
            lost = test & ~res.hit & ~res.across & (hard | oblique)
            if dr.hint(lost, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                res5 = _solve(ps, candidate, ray, _nearest_seed(patch, o, d),
                              diameter, lost, iterations, t_in)
                newton_its += res5.iterations
                if res5.hit | res5.across:
                    res = res5
            # A grazing ray can meet a patch twice inside its shell, and Newton from near the
            # entry can land on the farther root: look again from halfway to it. And where
            # the root found lies before the crossing, the ray may have entered the shell
            # unseen (Embree can let a grazing ray slip through a cap sheet at an edge
            # between its triangles, float32): look again from half a prism before it.
            # (A root behind tmin, as a ray leaving the patch finds its origin, has no
            # nearer one that could count.)
            farther = test & res.hit & (res.t - t_in > 0.5 * far)
            nearer = test & res.hit & oblique & (res.t < t_in) & (res.t >= tmin)
            if dr.hint(farther | nearer, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                mid = to_bary(dr.select(farther, t_in + 0.5 * (res.t - t_in), res.t - 0.5 * far))
                res3 = _solve(ps, candidate, ray, mid, diameter, farther | nearer, iterations,
                              t_in)
                newton_its += res3.iterations
                nearer3 = res3.hit & (res3.t >= tmin) & (res3.t < res.t)
                if dr.hint(nearer3, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                    res = res3
            # Parity: the ray enters the shell on one side of the surface (the sign of the
            # entry point's offset from the surface point at its mapped barycentrics, along
            # the normal); its first root crosses the surface away from that side. A root
            # found crossing towards it is a second (or later) one: the ray met the patch
            # before (thingi68254.stl, a transversal ray at |cos| 0.71 on a patch that
            # folds back near its edge, the first guess next to the second root). Look
            # again from the entry and from halfway to the root; keep the nearest root.
            # On a patch that folds (sheets.folding_patches) the third crossing of a pleat
            # has the first one's parity: there every root past the entry is looked
            # behind (thingi68254.stl, patch 56: roots 0.10 apart at |cos| 0.75, b 0.013
            # apart, Newton on the farther one, the parity that of the first).
            later = test & res.hit & (res.t > t_in)
            if dr.hint(later, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                side, entry_branches = _entry_side(patch, o, d, t_in, to_bary)
                folds = dr.gather(mi.UInt32, ps.patch_folds, candidate, later) != 0
                # Where h jumps between the entry and the root (a tear: the two points'
                # guide lines take different corner roots, on a hard patch), the residual's
                # sign jumps with it and the parity says nothing (thingi68254.stl, patch
                # 64: a ray at |cos| 0.92 crossed it, passed a tear 0.07 on, and Newton
                # took the crossing 0.34 past the first, of the entry's parity).
                root_branches = point_and_branches(patch, res.b1, res.b2)[1]
                torn = hard & (root_branches != entry_branches)
                later &= folds | torn | (side * dr.dot(d, dr.cross(res.dr1, res.dr2)) > 0)
            suspect = later | mi.Bool(False)      # (a copy: `later` shrinks below)
            for frac in (0.0, 0.5):
                if dr.hint(later, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                    res4 = _solve(ps, candidate, ray, to_bary(t_in + frac * (res.t - t_in)),
                                  diameter, later, iterations, t_in)
                    newton_its += res4.iterations
                    nearer4 = later & res4.hit & (res4.t >= tmin) & (res4.t < res.t)
                    if nearer4:
                        res = res4
                    later &= ~nearer4
            # Still a root past the entry with a nearer one suspected (parity, or a folding
            # patch), or none found (lost, or past an edge): bracket the first crossing along the ray
            # (bracket_root, the exact guide residual's sign), so that Newton starts in the
            # nearest root's basin, however small (thingi68254.stl's folding patches).
            sought = test & (suspect | (~res.hit & (hard | oblique)))
            if dr.hint(sought, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                res6 = _bracketed(ps, candidate, patch, ray, res, t_in, far, to_bary, diameter,
                                  sought, iterations)
                newton_its += res6.iterations
                nearer6 = sought & res6.hit & (res6.t >= tmin) & (~res.hit | (res6.t < res.t))
                if dr.hint(nearer6, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                    res = res6
            behind = res.hit & (res.t < tmin)
            # That root behind tmin is where the line crosses the patch's sheet; a line
            # steeper than the patch's normal cone (records' patch rows) crosses it at most
            # once (a graph over the plane normal to the cone's axis): nowhere ahead, so the
            # patch is not tested again (a ray leaving a patch would test it at every
            # crossing of its prisms).
            if dr.hint(behind, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                cone = ps.records.cone(ps.prism_count + candidate, behind)
                once = behind & (dr.abs(dr.dot(mi.Vector3f(d), cone.axis)) > cone.sin)
                finished = dr.select(once, candidate, finished)
            missed = ~res.hit
            found = res.hit & (res.t >= tmin) & (res.t < best.t)
            if found:
                best = BestHit.of(res, candidate)
            # Converged just past one of its edges: the ray meets the neighbour there, whose
            # prism crossing may have been too close to this one to be reported.
            go_across = res.across & (res.t >= tmin) & (res.t < best.t)
            if dr.hint(go_across, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
                across = dr.gather(mi.UInt32, ps.neighbor, candidate * 3 + res.exit_edge, go_across)
                # Both extensions past a ridge can meet a ray that passes over it; going back
                # to the patch that sent us here would only repeat the pair.
                across = dr.select((across == last) | (hops >= MAX_HOPS), INVALID, across)
        # The best hit so far is final once the walk, past `reach`, crosses a prism of its
        # patch through which the ray meets the sheet only once (:mod:`sphere_patch.sheets`).
        check = is_useful & ~use_pending & (t_c >= t_reach) & (best.patch == crossed)
        if dr.hint(check, exclude=[Float, d, iterations, o, ps, ray, t_reach, tmin]):
            stop = _final(ps, prism, best.b1, best.b2, best.point, o + t_c * d, d, check)
        # A patch just tested is not tested again at its next crossing, unless Newton found
        # the root behind tmin (a ray leaving the patch finds its origin): another start,
        # from a crossing further on, can find a second root of the same patch.
        last = dr.select(test & ~behind, candidate, last)
        last_missed = dr.select(test, missed, last_missed)
        last_prism = dr.select(test | again, dr.select(use_pending, INVALID, prism), last_prism)
        hops = dr.select(across != INVALID, hops + 1, dr.select(hit, 0, hops))
        queued = wall & (wall_neighbor != INTERNAL)
        pending = dr.select(across != INVALID, across, dr.select(queued, wall_neighbor, INVALID))
        t_pending = t_c
        x_c = o + t_c * d
        t_cur = dr.select(hit, t_c + _step(ps, is_hull, info, o, x_c, t_c), t_cur)
        crossings += dr.select(hit, 1, 0)
        steps += 1
        walking = (hit | use_pending | (pending != INVALID)) & (steps < MAX_STEPS) & ~stop
        if dr.hint(any_hit, mode="scalar"):
            # Shadow rays: any blocker will do, the nearest is not needed.
            walking &= best.patch == INVALID
    other_pi.t = dr.select(best.patch == INVALID, other_pi.t, dr.inf)
    t = dr.select((best.patch == INVALID) & ~other_pi.is_valid(), dr.inf, best.t)
    point = best.point + type(best.point)(*map(float, ps.frame_origin)) if shifted else best.point
    return TraceResult(t=t, patch=best.patch, b1=best.b1, b2=best.b2, pi=other_pi,
                       crossings=crossings, newton_iterations=newton_its, steps=steps,
                       point=point, dr1=best.dr1, dr2=best.dr2)


def surface_at(ps: PatchSet, patch_id, b1, b2, active=True):
    """Point, unit true normal and the two tangents of the surface at a hit."""
    patch = ps.table.fetch(patch_id, active)
    r, t1, t2 = patch.jet(b1, b2)
    return r, surface_normal(patch, t1, t2), t1, t2


