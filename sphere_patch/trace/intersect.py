"""Ray intersection with the smooth surface itself: candidates from Embree, Newton on the patch.

Two pieces, both free of Python-level state so that they compile into the caller's kernel
(and could move into an ``mi.Shape`` once a Mitsuba release lets Python define one):

:func:`~sphere_patch.trace.newton.newton_patch`
    For one candidate patch per lane, solve ``r_s(b) = o + t d`` for (b1, b2) by Newton
    iteration on the two components of ``r_s(b) - o`` perpendicular to the ray (t follows by
    projection). The Jacobian is the analytic tangent pair of :func:`~sphere_patch.surface.paper.surface_jet`.
    Safeguards: a trust region on the barycentric step, iterates clamped to a slightly enlarged
    triangle, and a fixed iteration budget, so it cannot diverge; a lane is a hit only when the
    residual is at float precision and b lies in the patch.
:func:`trace`
    The candidate loop. Bounding prisms of the patches (:mod:`sphere_patch.trace.hulls`, a thin
    shell around the surface) are triangles of an ordinary Mitsuba mesh, so Embree (or OptiX)
    finds the next prism crossing; every prism crossed before the best hit so far gets its
    patch tested, the nearest hit wins. Other shapes in the same scene are opaque candidates.
    A ray that starts inside prisms (a ray leaving the surface does) meets their exits within
    ``reach`` (the largest prism diameter), so the walk goes on at least that far and tests
    exits too. Where the hit is found in an isolated prism and the ray crosses the surface
    steeply enough, no nearer hit is possible and the walk stops (:mod:`sphere_patch.trace.sheets`).

What the kernel reads: :class:`~sphere_patch.trace.patchset.PatchSet` (built on the host), its
prism records through the named accessors of :mod:`sphere_patch.trace.records`. The NumPy API on
top of it is :mod:`sphere_patch.trace.tracer`.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi

from .guide import (BRACKET_ROUNDS, BRACKET_SAMPLES, bracket_root, guide_residual, offset_start,
                    point_and_branches)
from .newton import NEWTON_ITERATIONS, NewtonResult, _accept_near, newton_patch, ray_point
from .patchset import PatchSet
from .records import INTERNAL, INVALID
from .starts import _frame, _initial_guesses, _loose_start, _nearest_seed
from ..surface.paper import array_types, surface_normal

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


# Float-typed fields below have the precision of the solve: ``mi.Float`` when rendering, its
# float64 twin for the NumPy API (:mod:`sphere_patch.trace.tracer`); Array3 likewise.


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
    (:mod:`sphere_patch.trace.sheets`)."""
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


def _nearer(a, b, tmin):
    """Lanes where Newton result ``a`` is a hit at or past ``tmin`` nearer than ``b``'s (or
    ``b`` found none there)."""
    return a.hit & (a.t >= tmin) & (~b.hit | (b.t < tmin) | (a.t < b.t))


def sub_triangle(b1, b2, k):
    """Index, in :func:`~sphere_patch.surface.geometry.barycentric_grid` order, of the sub-triangle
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
    only once (:mod:`sphere_patch.trace.sheets`), else ``t_cur``."""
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
    (:mod:`sphere_patch.trace.sheets`), the walk starts where it leaves that ball.

    The precision of ``o`` and ``d`` (and of ``ps.table``) is the precision of the Newton
    solve: ``mi.Point3f`` when rendering, float64 arrays for exact answers in
    :meth:`PatchMesh.intersect`; Embree always sees the float32 ray (in the prisms' frame).

    ===============  =============================================================
    ``scene``        the world scene (its other shapes are opaque), or None
    ``ps``           :class:`~sphere_patch.trace.patchset.PatchSet` of the smooth shapes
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
        # patch through which the ray meets the sheet only once (:mod:`sphere_patch.trace.sheets`).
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
