"""Newton's method on one candidate patch per lane: solve ``r_s(b) = o + t d`` for (b1, b2).

:func:`newton_patch` iterates on the two components of ``r_s(b) - o`` perpendicular to the
ray (t follows by projection), with the analytic tangent pair of
:func:`~sphere_patch.surface.paper.surface_jet` as its Jacobian, a trust region on the
barycentric step, iterates clamped to a slightly enlarged triangle and a fixed iteration
budget; a lane is a hit only when the residual is at float precision and b lies in the patch
(or past an edge by no more than the root's own uncertainty, :func:`_accept_near`). The walk
that gives it its candidates is :func:`sphere_patch.trace.intersect.trace`.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi

from .records import INVALID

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
# float64 twin for the NumPy API (:mod:`sphere_patch.trace.tracer`); Array3 likewise.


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
