"""The guide cubic along a ray: a patch's guide coordinates of a point, the guide residual
whose sign changes bracket the roots of the ray with the surface, and the bracket itself
(:func:`bracket_root`, with the tears of the surface split off), for the candidates that
Newton alone misses (:func:`sphere_patch.trace.intersect.trace`).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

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
    x = p(b) + s vg(b), vg(b) = b1 n1 + b2 n2 + b3 n3 (:mod:`sphere_patch.surface.paper`), the
    exact inverse of the field that the prisms' affine maps approximate.

    x lies in the offset triangle T(s) (corners p_i + s n_i) where det[p_i + s n_i - x],
    a cubic in s, vanishes; Newton on it from the given s (GUIDE_STEPS steps, each at most
    a tenth of the patch's corner spread, so it does not jump to another root), then b are
    x's barycentrics in T(s). Generic over precision; no derivatives of the surface. The
    shells' NumPy counterpart is :func:`sphere_patch.trace.prisms.guide_coordinates`."""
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
