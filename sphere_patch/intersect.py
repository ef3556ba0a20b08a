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
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from .surface import PackedRows, array4_type, array_types, pooled, surface_normal

#: Newton iterations per candidate (the loop stops earlier when converged; see the benchmark
#: for the count actually needed).
NEWTON_ITERATIONS = 12
#: Iterates stay within the triangle enlarged by this much in barycentric units.
CLAMP_MARGIN = 0.1
#: From the fourth iteration on, Newton stops when the residual shrinks by less than this
#: factor in one step (no root: the ray passes the patch by inside its prism).
STALL_RATIO = 0.9
#: Newton has converged once its step (barycentric units) is below CONVERGED * sqrt(eps):
#: the next one would be below eps (quadratic convergence).
CONVERGED = 3.0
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
#: on cubes29.obj), with 1e-4 neither.
EDGE_TOLERANCE_MAX = 1e-4
#: A root converged on the patch's extension at most this far past an edge (barycentric
#: units) sends the walk to the neighbour across that edge; farther roots are misses.
ACROSS_MARGIN = 0.05
#: At most this many consecutive jumps across edges (a ray skimming past a ridge can be met
#: by the extensions of patch after patch; the skipped neighbour is always one or two away).
MAX_HOPS = 2
#: Upper bound on the steps of the candidate walk per ray (termination guarantee).
MAX_STEPS = 64
#: The walk continues past a prism crossing at x from t + STEP_EPS * (extent + max|x|): a
#: few float32 ulps, so Embree does not report the same triangle again but nearby crossings
#: are still seen (Mitsuba's RayEpsilon, 9e-5, skips whole prisms on fine meshes). x is taken
#: in the frame of the prisms (PatchSet.frame_origin): in world coordinates far from the
#: origin the step would skip whole prisms (a unit sphere at 1e5: steps of 0.1). extent, the
#: largest coordinate of the prisms in that frame, makes the step scale with the scene (an
#: absolute 1 instead skipped the prisms of a mesh 1e-4 across).
STEP_EPS = 2.0 ** -20
INVALID = 0xFFFFFFFF
#: ``wall_patch`` of a wall between two prisms of the same patch.
INTERNAL = 0xFFFFFFFE
#: Layout of a prism's record in ``PatchSet.prisms`` (one packet of four values each):
#: Newton's guess map (plane, then the affine maps x -> b1, x -> b2), the normal cone (axis,
#: sin stop), the ball (centre, radius), the clearance (thresholds W, sin alpha), then
#: (diameter, sin spread, k << 16 | local index, patch) and the patches across its three
#: walls (the last two packets' integers stored bit for bit).
PLANE, MAP1, MAP2, CONE, BALL, CLEAR, INFO, WALLS = range(8)


@dataclasses.dataclass
class PatchSet:
    """What the kernel needs to know about the patches in a scene.

    Per patch: ``table`` (every patch's constants), ``diameter`` (its size, for the
    acceptance tolerance) and ``neighbor[3f + e]`` (the patch across edge e, corners e and
    e+1, of patch f; INVALID on boundaries); ``patch_first[f]`` and ``patch_level[f]``: the
    first prism of patch f and its k.

    Per prism q (:mod:`sphere_patch.hulls`, k^2 per patch), one record of ``prisms``
    (:class:`~sphere_patch.surface.PackedRows`, packets named by :data:`PLANE` ..
    :data:`WALLS`): the plane through the surface points at its sub-triangle's corners and
    the affine map from space to the patch's (b1, b2) of the projection onto it (Newton's
    start, :func:`guess_maps`; rows Q + f hold patch f's level set T(s_mid) instead); the
    axis of the surface normals around it and the sine of their spread inside it, the
    centre and radius of a ball holding it, its clearance thresholds and own cone, and the
    sine of the spread in the ball, which decide whether a hit found through it ends the
    walk (:mod:`sphere_patch.sheets`); its diameter, its patch's k (high 16 bits) and its
    index among that patch's prisms, its patch, and the patch across each wall a (INTERNAL
    where the wall lies inside the patch, INVALID on a boundary).
    Per triangle of the hull meshes: ``face_code``, its prism << 3 | which face of that
    prism it is. ``hulls`` lists ``(mi.ShapePtr, first triangle)`` for each hull mesh in the
    scene; ``reach`` is the largest prism diameter, ``extent`` the largest coordinate of the
    prisms (the scale of the walk's steps).

    ``scene`` is a Mitsuba scene of its own holding only the hull meshes: its Embree queries
    find the prism crossings. The ``spherepatch`` shapes of the world scene hold no
    triangles that a ray can meet (:mod:`sphere_patch.shape`), so a query of the world
    scene meets its other shapes only; ``shape_count`` is how many of the world scene's
    shapes are smooth ones (a world scene with more holds other shapes).

    ``frame_origin`` (3,) float64: the world position of the origin of the frame in which
    the hull meshes and the tables are given (:func:`local_frame_origin`; zero for a scene
    near the origin). Rays are moved into that frame before anything else, so the float32
    walk and solve have the spacing of the patches' own size wherever they sit."""

    table: object
    diameter: object
    neighbor: object
    prisms: object
    face_code: object
    patch_first: object
    patch_level: object
    hulls: list
    reach: float
    prism_count: int
    scene: object = None
    shape_count: int = 1
    extent: float = 1.0
    frame_origin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    def classify(self, pi):
        """(is_hull, prism, face kind) of a preliminary intersection (see
        :class:`~sphere_patch.hulls.Hulls`: 0, 1 the caps, 2 + 2a and 3 + 2a wall a)."""
        is_hull = mi.Bool(False)
        face = mi.UInt32(0)
        for ptr, first in self.hulls:
            mine = pi.is_valid() & (pi.shape == ptr)
            is_hull |= mine
            face = dr.select(mine, first + pi.prim_index, face)
        code = dr.gather(mi.UInt32, self.face_code, face, is_hull)
        return is_hull, code >> 3, code & 7

    def record(self, prism, packet, active=True):
        """One packet of prism records (a ``mi.Vector4f``)."""
        return mi.Vector4f(self.prisms.packet(prism, packet, active))


def _bits(x):
    return dr.reinterpret_array(mi.UInt32, x)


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
    plane = Array4(ps.record(row, PLANE, active))     # unit normal, offset
    m1 = Array4(ps.record(row, MAP1, active))         # b1 = m1.xyz . x + m1.w
    m2 = Array4(ps.record(row, MAP2, active))
    nrm = Array3(plane.x, plane.y, plane.z)
    dn = dr.dot(d, nrm)
    cos = dr.abs(dn)
    steep = cos > 0.2
    t_plane = (plane.w - dr.dot(nrm, o)) / dr.select(steep, dn, 1.0)

    def bary(t):
        x = o + t * d
        return _clamp(dr.dot(Array3(m1.x, m1.y, m1.z), x) + m1.w,
                      dr.dot(Array3(m2.x, m2.y, m2.z), x) + m2.w, 0.0)

    far = dr.select(from_prism, Float(prism_diameter),
                    dr.gather(Float, ps.diameter, candidate, active & ~from_prism))
    return (bary(dr.select(steep, t_plane, t_entry)),
            bary(dr.select(steep, t_entry, t_entry + 0.5 * far)), cos < 0.5, far, bary)


def _clamp(b1, b2, margin):
    b1 = dr.maximum(b1, -margin)
    b2 = dr.maximum(b2, -margin)
    s = b1 + b2
    scale = dr.select(s > 1.0 + margin, (1.0 + margin) / s, 1.0)
    return b1 * scale, b2 * scale


@dr.syntax
def newton_patch(patch, o, d, e1, e2, b1, b2, diameter, active,
                 iterations: int = NEWTON_ITERATIONS):
    """Intersect ray (o, d) (d unit, e1/e2 completing an orthonormal frame) with one patch
    per lane, starting from barycentric (b1, b2).

    Returns a :class:`NewtonResult`; (b1, b2) are clamped into the patch."""
    it = mi.UInt32(0)
    strikes = mi.UInt32(0)
    prev_residual = dr.full(type(b1), dr.inf, dr.width(b1))
    done = mi.Bool(~active)
    by_step = mi.Bool(False)      # ended on a step below `converged`
    gave_up = mi.Bool(False)      # ended pushed out of the patch
    Array3 = type(patch.p[0])
    r = dr.zeros(Array3, dr.width(b1))            # the last jet, at the iterate before b
    t1 = dr.zeros(Array3, dr.width(b1))
    t2 = dr.zeros(Array3, dr.width(b1))
    db1 = dr.zeros(type(b1), dr.width(b1))        # b minus that iterate
    db2 = dr.zeros(type(b1), dr.width(b1))
    converged = CONVERGED * dr.sqrt(dr.epsilon(type(b1)))
    while ~done & (it < iterations):
        r, t1, t2 = patch.jet(b1, b2)
        v = r - o
        g1, g2 = dr.dot(v, e1), dr.dot(v, e2)
        j11, j12 = dr.dot(t1, e1), dr.dot(t2, e1)
        j21, j22 = dr.dot(t1, e2), dr.dot(t2, e2)
        det = j11 * j22 - j12 * j21
        inv = dr.select(det != 0, dr.rcp(det), 0.0)
        s1 = (j22 * g1 - j12 * g2) * inv
        s2 = (j11 * g2 - j21 * g1) * inv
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
        small = size < converged
        by_step |= small
        # (a stalled residual may have stalled at rounding level: that one is checked below)
        gave_up |= (strikes >= 2) & ~small
        done |= small | (det == 0) | (strikes >= 2) | stalled
        it += 1

    eps = dr.epsilon(type(b1))
    # Converged Newton lands at rounding level; the sqrt(eps) term admits the slower,
    # linear convergence at grazing incidence, where the ray is nearly tangent.
    tol = 0.01 * dr.sqrt(eps) * diameter
    # After a step below `converged` the surface at b is the last jet moved along its
    # tangents, to second order in that step (~1e-10 relative): no new evaluation. Where the
    # residual stalled or the budget ran out (slow convergence at grazing incidence),
    # evaluate it.
    r = r + t1 * db1 + t2 * db2
    if active & ~by_step & ~gave_up:
        r, t1, t2 = patch.jet(b1, b2)
    v = r - o
    t = dr.dot(v, d)
    scale = dr.maximum(dr.max(dr.abs(r)), dr.max(dr.abs(o)))
    converged = active & ~gave_up & (dr.norm(v - t * d) <= tol + 16.0 * eps * scale)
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
    uncertain = dr.select(dr.abs(det) * EDGE_TOLERANCE_MAX > spread,
                          spread / dr.maximum(dr.abs(det), 1e-30), EDGE_TOLERANCE_MAX)
    inside = b_min >= -EDGE_TOLERANCE
    near = ~inside & (b_min >= -dr.maximum(EDGE_TOLERANCE, uncertain))
    # A root on the patch's extension lies across the edge opposite the most negative
    # barycentric: edge e joins corners e and e+1, so corner k faces edge k+1.
    exit_edge = dr.select((b1 <= b2) & (b1 <= b3), mi.UInt32(1),
                          dr.select(b2 <= b3, mi.UInt32(2), mi.UInt32(0)))
    # Report the root itself, which lies on the ray, with its barycentrics clamped into the
    # patch (a hit lies at most EDGE_TOLERANCE outside, on the patch's smooth extension, which
    # parts from the neighbour only to second order). Moving the point to the clamped
    # barycentrics instead would move it along the surface, off the ray, by up to
    # EDGE_TOLERANCE times the patch's size: to first order.
    c1, c2 = _clamp(b1, b2, 0.0)
    hit = converged & inside
    return NewtonResult(hit=hit, t=t, b1=c1, b2=c2,
                        iterations=it, across=converged & ~inside & (b_min >= -ACROSS_MARGIN),
                        exit_edge=exit_edge, point=r, dr1=t1, dr2=t2, near=converged & near)


def _accept_near(ps, candidate, res, active):
    """A root past an edge by no more than its own uncertainty (``res.near``) is a hit
    where a patch lies across that edge: the ray meets the surface at the edge, and the
    patch's extension there parts from the neighbour only to second order. Past a boundary
    edge it stays a miss (the extension is no surface there: a ray passing the boundary
    would otherwise be stopped by nothing). Updates ``res`` in place."""
    near = active & res.near
    across = dr.gather(mi.UInt32, ps.neighbor, candidate * 3 + res.exit_edge, near)
    take = near & (across != INVALID)
    res.hit = res.hit | take
    res.across = res.across & ~take
    return res


@dataclasses.dataclass
class NewtonResult:
    """Outcome of :func:`newton_patch` per lane: ``hit`` (converged inside the patch) at
    ray parameter ``t`` and barycentrics ``(b1, b2)``; ``across``: converged on the patch's
    extension beyond edge ``exit_edge``, so the surface point is probably on the neighbour
    there; ``point``, ``dr1``, ``dr2``: r_s and its tangents at the returned barycentrics."""

    hit: object
    t: object
    b1: object
    b2: object
    iterations: object
    across: object
    exit_edge: object
    point: object       # r_s(b1, b2)
    dr1: object         # the tangents there (to first order in the last clamp)
    dr2: object
    near: object = None  # converged past an edge within its own uncertainty (_accept_near)


@dataclasses.dataclass
class TraceResult:
    """Per lane: ``t`` (inf where nothing was hit), ``patch`` (row of the table, INVALID
    where the hit is not a patch), ``b1``, ``b2``, and ``pi``: the preliminary intersection of
    another shape where that was hit first (its ``t`` measured from the original origin)."""

    t: object
    patch: object
    b1: object
    b2: object
    pi: object
    crossings: object
    newton_iterations: object
    steps: object        # steps of the walk (Embree queries and queued tests)
    point: object        # r_s at the hit, and its tangents (where ``patch`` is valid)
    dr1: object
    dr2: object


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
    cone = ps.record(prism, CONE, active)          # axis, sin(stop)
    ball = ps.record(prism, BALL, active)
    info = ps.record(prism, INFO, active)
    code = _bits(info.z)
    steep = dr.abs(dr.dot(dv, mi.Vector3f(cone.x, cone.y, cone.z)))
    own = sub_triangle(b1, b2, code >> 16) == (code & 0xFFFF)
    near = own & (steep <= cone.w)
    clear = mi.Bool(False)
    if near:
        w = ps.record(prism, CLEAR, near)          # thresholds W, sin(alpha)
        m1 = ps.record(prism, MAP1, near)
        m2 = ps.record(prism, MAP2, near)

        def mapped(x):
            c1 = dr.dot(mi.Vector3f(m1.x, m1.y, m1.z), x) + m1.w
            c2 = dr.dot(mi.Vector3f(m2.x, m2.y, m2.z), x) + m2.w
            return c1, c2, 1.0 - c1 - c2

        e1, e2, e3 = mapped(mi.Vector3f(x_c))
        h1, h2, h3 = mapped(mi.Vector3f(point))
        clear = near & (steep > w.w) & (dr.minimum(e1, h1) > w.x) & \
            (dr.minimum(e2, h2) > w.y) & (dr.minimum(e3, h3) > w.z)
    return active & ((own & (steep > cone.w)) | clear |
                     ((steep > info.y) & _in_ball(mi.Point3f(point), ball)))


def _in_ball(x, ball):
    return dr.norm(x - mi.Point3f(ball.x, ball.y, ball.z)) <= ball.w


def sub_triangle(b1, b2, k):
    """Index, in :func:`~sphere_patch.tessellate.barycentric_grid` order, of the sub-triangle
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

    patch: object
    b1: object
    b2: object
    normal: object


@dr.syntax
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
    :meth:`PatchMesh.intersect`; Embree always sees the float32 ray (in the prisms' frame)."""
    Float = type(o.x)
    e1, e2 = _frame(d)
    # o in the frame of the prisms and tables (PatchSet.frame_origin), for all but the
    # world scene's other shapes
    shifted = bool(ps.frame_origin.any())
    o_w = o                            # the world ray's origin (for the other shapes)
    o = o - type(o)(*map(float, ps.frame_origin)) if shifted else o
    active = mi.Bool(active)
    tmin = Float(tmin)
    t_cur = Float(tmin)
    if origin is not None:
        leaving = active & (origin.patch != INVALID)
        level = dr.gather(mi.UInt32, ps.patch_level, origin.patch, leaving)
        q0 = dr.gather(mi.UInt32, ps.patch_first, origin.patch, leaving) + \
            sub_triangle(origin.b1, origin.b2, level)
        cone = ps.record(q0, CONE, leaving)
        ball = ps.record(q0, BALL, leaving)
        once = leaving & _in_ball(mi.Point3f(o), ball) & (
            dr.abs(dr.dot(mi.Vector3f(d), mi.Vector3f(cone.x, cone.y, cone.z))) >
            ps.record(q0, INFO, leaving).y)
        oc = mi.Point3f(ball.x, ball.y, ball.z) - mi.Point3f(o)
        tc = dr.dot(oc, mi.Vector3f(d))
        t_exit = tc + dr.safe_sqrt(ball.w * ball.w - (dr.squared_norm(oc) - tc * tc))
        t_cur = dr.select(once, dr.maximum(t_cur, Float(t_exit)), t_cur)
    # prisms holding the walk's start are left within `reach`: go at least that far
    t_reach = t_cur + ps.reach
    best_t = dr.select(active, Float(tmax), dr.inf)
    best_patch = mi.UInt32(INVALID)
    best_b1 = Float(0.0)
    best_b2 = Float(0.0)
    _, Array3, _, _ = array_types(type(ps.diameter))
    best_p = dr.zeros(Array3, dr.width(best_t))
    best_dr1 = dr.zeros(Array3, dr.width(best_t))
    best_dr2 = dr.zeros(Array3, dr.width(best_t))
    # Shapes other than the smooth ones are opaque: the nearest of them bounds the walk.
    other_pi = dr.zeros(mi.PreliminaryIntersection3f)
    if dr.hint(scene is not None and len(scene.shapes()) > ps.shape_count, mode="scalar"):
        world = mi.Ray3f(mi.Point3f(o_w + tmin * d), mi.Vector3f(d))
        world.maxt = mi.Float(Float(tmax) - tmin)
        other_pi = scene.ray_intersect_preliminary(world, coherent=False, active=active)
        other_pi.t = mi.Float(tmin + Float(other_pi.t))
        best_t = dr.select(other_pi.is_valid(), Float(other_pi.t), best_t)
    last = mi.UInt32(INVALID)          # the patch tested last, and the prism it was tested from
    last_prism = mi.UInt32(INVALID)
    hops = mi.UInt32(0)
    pending = mi.UInt32(INVALID)
    t_pending = Float(0.0)
    crossings = mi.UInt32(0)
    steps = mi.UInt32(0)
    newton_its = mi.UInt32(0)
    walking = mi.Bool(active)
    if dr.hint(any_hit, mode="scalar"):
        walking &= ~other_pi.is_valid()
    while walking:
        # Either test the neighbour queued by the last wall crossing, or find the next
        # crossing. Neighbouring prisms can share a wall exactly (coplanar normals along an
        # edge, as on spheres and cylinders); Embree then reports one of the two coincident
        # triangles, and stepping past it would skip the other: so a wall crossing always
        # tests the patch across that wall too.
        use_pending = walking & (pending != INVALID)
        tracing = walking & ~use_pending
        ray = mi.Ray3f(mi.Point3f(o + t_cur * d), mi.Vector3f(d))
        ray.maxt = mi.Float(dr.maximum(best_t, t_reach) - t_cur)   # (3rd positional arg: time)
        pi = ps.scene.ray_intersect_preliminary(ray, coherent=False, active=tracing)
        hit = tracing & pi.is_valid()
        t_c = dr.select(use_pending, t_pending, t_cur + Float(pi.t))
        is_hull, prism, local = ps.classify(pi)
        is_hull &= hit
        info = ps.record(prism, INFO, is_hull)      # diameter, sin spread, local code, patch
        # Past the best hit (the walk goes on to `reach` to see the exits of prisms holding
        # the origin) only a prism entered before it can hold a nearer one: its entry lies
        # less than its diameter before this crossing.
        is_useful = is_hull & (t_c - Float(info.x) < best_t)
        wall = is_useful & (local >= 2)
        across_wall = ps.record(prism, WALLS, wall)
        side = (local - 2) // 2
        wall_neighbor = _bits(dr.select(side == 0, across_wall.x,
                                        dr.select(side == 1, across_wall.y, across_wall.z)))
        crossed = _bits(info.w)
        candidate = dr.select(use_pending, pending, dr.select(is_useful, crossed, INVALID))
        # The patch just tested is not tested again where the walk only leaves the prism it
        # was tested from, or passes into the next prism of the same patch; a ray that comes
        # back into the patch's shell elsewhere tests it again (a second root).
        again = (candidate == last) & (use_pending | (prism == last_prism) |
                                       (wall & (wall_neighbor == INTERNAL)))
        test = (candidate != INVALID) & ~again
        across = mi.UInt32(INVALID)
        stop = mi.Bool(False)
        behind = mi.Bool(False)
        if test:
            patch = ps.table.fetch(candidate, test)
            diameter = dr.gather(Float, ps.diameter, candidate, test)
            t_in = dr.maximum(t_c, tmin)
            first, second, oblique, far, to_bary = _initial_guesses(
                ps, candidate, prism, test & ~use_pending, info.x, o, d, t_in, test)
            res = _accept_near(ps, candidate, newton_patch(
                patch, o, d, e1, e2, first[0], first[1], diameter, test, iterations), test)
            newton_its += res.iterations
            # (also where the first run ended on the patch's extension: at grazing incidence
            # that can be a fold of the map rather than the neighbour's root)
            retry = test & ~res.hit & oblique
            if retry:
                res2 = _accept_near(ps, candidate, newton_patch(
                    patch, o, d, e1, e2, second[0], second[1], diameter, retry, iterations), retry)
                newton_its += res2.iterations
                if res2.hit | ~res.across:
                    res = res2
            # A grazing ray can meet a patch twice inside its shell, and Newton from near the
            # entry can land on the farther root: look again from halfway to it. And where
            # the root found lies before the crossing, the ray may have entered the shell
            # unseen (Embree can let a grazing ray slip through a cap sheet at an edge
            # between its triangles, float32): look again from half a prism before it.
            farther = test & res.hit & oblique & (res.t - t_in > 0.5 * far)
            nearer = test & res.hit & oblique & (res.t < t_in)
            if farther | nearer:
                mid = to_bary(dr.select(farther, t_in + 0.5 * (res.t - t_in), res.t - 0.5 * far))
                res3 = _accept_near(ps, candidate, newton_patch(
                    patch, o, d, e1, e2, mid[0], mid[1], diameter, farther | nearer,
                    iterations), farther | nearer)
                newton_its += res3.iterations
                if res3.hit & (res3.t >= tmin) & (res3.t < res.t):
                    res = res3
            behind = res.hit & (res.t < tmin)
            found = res.hit & (res.t >= tmin) & (res.t < best_t)
            if found:
                best_t = res.t
                best_patch = candidate
                best_b1 = res.b1
                best_b2 = res.b2
                best_p = res.point
                best_dr1 = res.dr1
                best_dr2 = res.dr2
            # Converged just past one of its edges: the ray meets the neighbour there, whose
            # prism crossing may have been too close to this one to be reported.
            go_across = res.across & (res.t >= tmin) & (res.t < best_t)
            if go_across:
                across = dr.gather(mi.UInt32, ps.neighbor, candidate * 3 + res.exit_edge, go_across)
                # Both extensions past a ridge can meet a ray that passes over it; going back
                # to the patch that sent us here would only repeat the pair.
                across = dr.select((across == last) | (hops >= MAX_HOPS), INVALID, across)
        # The best hit so far is final once the walk, past `reach`, crosses a prism of its
        # patch through which the ray meets the sheet only once (:mod:`sphere_patch.sheets`).
        check = is_useful & ~use_pending & (t_c >= t_reach) & (best_patch == crossed)
        if check:
            stop = _final(ps, prism, best_b1, best_b2, best_p, o + t_c * d, d, check)
        # A patch just tested is not tested again at its next crossing, unless Newton found
        # the root behind tmin (a ray leaving the patch finds its origin): another start,
        # from a crossing further on, can find a second root of the same patch.
        last = dr.select(test & ~behind, candidate, last)
        last_prism = dr.select(test | again, dr.select(use_pending, INVALID, prism), last_prism)
        # hops: consecutive jumps across edges since the last prism crossing
        hops = dr.select(across != INVALID, hops + 1, dr.select(hit, 0, hops))
        queued = wall & (wall_neighbor != INTERNAL)
        pending = dr.select(across != INVALID, across, dr.select(queued, wall_neighbor, INVALID))
        t_pending = t_c
        x_c = o + t_c * d
        t_cur = dr.select(hit, t_c + (ps.extent + dr.max(dr.abs(x_c))) * STEP_EPS, t_cur)
        crossings += dr.select(hit, 1, 0)
        steps += 1
        walking = (hit | use_pending | (pending != INVALID)) & (steps < MAX_STEPS) & ~stop
        if dr.hint(any_hit, mode="scalar"):
            # Shadow rays: any blocker will do, the nearest is not needed.
            walking &= best_patch == INVALID
    other_pi.t = dr.select(best_patch == INVALID, other_pi.t, dr.inf)
    best_t = dr.select((best_patch == INVALID) & ~other_pi.is_valid(), dr.inf, best_t)
    if shifted:
        best_p = best_p + type(best_p)(*map(float, ps.frame_origin))
    return TraceResult(t=best_t, patch=best_patch, b1=best_b1, b2=best_b2, pi=other_pi,
                       crossings=crossings, newton_iterations=newton_its, steps=steps,
                       point=best_p,
                       dr1=best_dr1, dr2=best_dr2)


def surface_at(ps: PatchSet, patch_id, b1, b2, active=True):
    """Point, unit true normal and the two tangents of the surface at a hit."""
    patch = ps.table.fetch(patch_id, active)
    r, t1, t2 = patch.jet(b1, b2)
    return r, surface_normal(patch, t1, t2), t1, t2


# --------------------------------------------------------------------------------------
# NumPy-facing intersection (PatchMesh.intersect)


def hull_mesh(name, vertices, faces):
    """An ``mi.Mesh`` of the prisms' triangles (what Embree traces as candidates)."""
    mesh = mi.Mesh(name, len(vertices), len(faces), has_vertex_normals=False,
                   has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    params.update()
    return mesh


def hull_scene(hull_list):
    """A Mitsuba scene of its own holding the triangles of all ``hull_list`` (a list of
    :class:`~sphere_patch.hulls.Hulls`, in one frame) as one mesh, triangles numbered in
    list order: where the walk's Embree queries go. Apart from the world scene, so the
    prisms can sit in a frame of their own (:func:`local_frame_origin`)."""
    starts = np.cumsum([0] + [len(h.vertices) for h in hull_list])
    vertices = np.concatenate([h.vertices for h in hull_list])
    faces = np.concatenate([h.faces + start for h, start in zip(hull_list, starts)])
    return mi.load_dict({"type": "scene",
                         "hulls": hull_mesh("spherepatch_hulls", vertices, faces)})


def ensure_variant():
    """The Mitsuba variant to trace with: the one set, or ``llvm_ad_rgb`` if none is."""
    variant = mi.variant()
    if variant is None:
        mi.set_variant("llvm_ad_rgb")
        variant = "llvm_ad_rgb"
    if variant.startswith("scalar"):
        from .errors import SpherePatchError

        raise SpherePatchError(f"sphere_patch needs a vectorized Mitsuba variant (llvm_* or "
                               f"cuda_*), not {variant!r}")
    return variant


@dataclasses.dataclass
class Hit:
    """Result of :meth:`PatchMesh.intersect`, NumPy arrays per ray."""

    t: np.ndarray        # (n,) inf where missed
    face: np.ndarray     # (n,) patch (face) index, -1 where missed
    bary: np.ndarray     # (n, 3)
    point: np.ndarray    # (n, 3) r_s
    normal: np.ndarray   # (n, 3) true surface normal at the hit
    crossings: np.ndarray
    newton_iterations: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0


def patch_arrays(patch_mesh, hulls):
    """Host-side (NumPy) arrays of the kernel for one PatchMesh and its prisms: per patch
    ``diameter`` (of the union of its prisms), ``neighbor`` (F, 3) (INVALID on boundaries)
    and ``patch_guess`` (F, 12) (:func:`guess_maps` of its level set at its mean offset); per
    prism ``wall_patch`` (Q, 3), ``prism_guess`` (Q, 12), ``prism_diameter`` (Q,), ``ball``
    (Q, 4), the normal cones ``cone_axis`` (Q, 3) and ``cone_half`` (Q,), the face ``planes`` (Q, 8, 4), ``convex`` (Q,) and ``corners``
    (Q, 6, 3) of the prisms, and the vertex ``stars`` (:mod:`sphere_patch.sheets`)."""
    from . import sheets
    from .creases import position_interior_edges

    F = patch_mesh.face_count
    corners = hulls.corners
    lo = np.full((F, 3), np.inf)
    hi = np.full((F, 3), -np.inf)
    np.minimum.at(lo, hulls.patch, corners.min(axis=1))       # the union of a patch's prisms
    np.maximum.at(hi, hulls.patch, corners.max(axis=1))
    diameter = np.where(np.isfinite(lo[:, 0]), np.linalg.norm(hi - lo, axis=1), 0.0)
    s_mid = np.zeros(F)
    s_mid[hulls.patch] = hulls.s_mean
    fv = patch_mesh.faces
    level_set = patch_mesh.vertices[fv] + s_mid[:, None, None] * patch_mesh.normals[fv]
    # neighbour[f, e]: the face across edge (e, e+1) of face f
    # matched by position: across a sharp edge (split vertices) the surface goes on, too
    neighbor = np.full((F, 3), INVALID, dtype=np.uint32)
    faces, local, _ = position_interior_edges(patch_mesh.vertices, patch_mesh.faces,
                                              patch_mesh.valid)
    neighbor[faces[:, 0], local[:, 0]] = faces[:, 1]
    neighbor[faces[:, 1], local[:, 1]] = faces[:, 0]
    edge = hulls.wall_edge.astype(np.int64)
    wall_patch = np.where(edge >= 0, neighbor[hulls.patch[:, None], np.maximum(edge, 0)], INTERNAL)
    first = np.zeros(F, dtype=np.uint32)
    level = np.ones(F, dtype=np.uint32)
    ids, start = np.unique(hulls.patch, return_index=True)   # a patch's prisms are consecutive
    first[ids] = start
    level[hulls.patch] = hulls.subdivisions
    prism_local = np.arange(len(hulls.patch)) - first[hulls.patch]
    centre, radius = sheets.prism_balls(hulls)
    Q = len(hulls.patch)
    if Q <= sheets.MAX_PRISMS:
        axis, half = sheets.normal_cones(patch_mesh, hulls)
        planes, convex = sheets.prism_planes(hulls)
    else:   # too many prisms for the walk analysis (sheets.sheet_spreads skips it)
        axis, half = np.zeros((Q, 3)), np.full(Q, np.pi / 2)
        planes, convex = np.zeros((Q, 8, 4)), np.zeros(Q, dtype=bool)
    return {"diameter": diameter, "neighbor": neighbor,
            "wall_patch": wall_patch.astype(np.uint32),
            "prism_guess": guess_maps(hulls.surface_corners, hulls.corner_bary),
            "patch_guess": guess_maps(level_set, np.broadcast_to(np.eye(3), (F, 3, 3))),
            "prism_diameter": hulls.diameter,
            "ball": np.concatenate([centre, radius[:, None]], axis=1),
            "cone_axis": axis, "cone_half": half, "planes": planes, "convex": convex,
            "corners": hulls.corners,
            "face_prism": hulls.face_prism, "face_kind": hulls.face_kind,
            "stars": sheets.star_keys(patch_mesh.faces, patch_mesh.valid),
            "patch_first": first, "patch_level": level, "prism_local": prism_local,
            "prism_level": hulls.subdivisions}


def guess_maps(corners, bary):
    """Newton's starting maps (:func:`_initial_guesses`) of triangles with ``corners`` (T, 3, 3)
    whose corners have patch barycentrics ``bary`` (T, 3, 3): (T, 12) rows of the unit normal
    and offset of the triangle's plane, then two affine maps x -> b1, x -> b2 (3 coefficients
    and a constant each) that give the patch barycentrics of x's orthogonal projection onto
    that plane. Degenerate triangles map every point to their first corner and have a zero
    normal (so no ray counts as steep)."""
    corners = np.asarray(corners, np.float64)
    bary = np.asarray(bary, np.float64)
    u, v = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    n = np.cross(u, v)
    length = np.linalg.norm(n, axis=1)
    ok = length > 0
    n = np.where(ok[:, None], n / np.where(ok, length, 1.0)[:, None], 0.0)
    # weights (w1, w2) of u, v in the projection of x: Gram^-1 [u; v] (x - X0)
    uu, uv, vv = (u * u).sum(1), (u * v).sum(1), (v * v).sum(1)
    det = uu * vv - uv * uv
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    w1 = (vv[:, None] * u - uv[:, None] * v) * inv
    w2 = (uu[:, None] * v - uv[:, None] * u) * inv
    rows = [n, (n * corners[:, 0]).sum(1, keepdims=True)]
    for c in range(2):   # b_c = bary[0, c] + w1 (bary[1, c] - bary[0, c]) + w2 (...)
        lin = (bary[:, 1, c] - bary[:, 0, c])[:, None] * w1 + \
              (bary[:, 2, c] - bary[:, 0, c])[:, None] * w2
        rows += [lin, (bary[:, 0, c] - (lin * corners[:, 0]).sum(1))[:, None]]
    return np.concatenate(rows, axis=1)


def build_patch_set(table, a, prism_patch, hull_scene, reach, Float, blockers=(),
                    frame_origin=None, shape_count=1) -> PatchSet:
    """A :class:`PatchSet` from the Dr.Jit ``table``, the arrays ``a`` of
    :func:`patch_arrays` (of one mesh, or of a scene's meshes concatenated), the prisms'
    patches (unique ids across the scene), the scene holding the one hull mesh of all of
    them (:func:`hull_scene`) and ``reach``; ``Float`` is the precision of the table,
    ``blockers`` the (lo, hi) boxes of the world scene's other shapes (for
    :func:`sphere_patch.sheets.sheet_spreads`), all in the frame whose origin lies at
    ``frame_origin`` (default: the world origin), and ``shape_count`` the number of smooth
    shapes in the world scene (see :class:`PatchSet`)."""
    from .sheets import sheet_spreads

    spread, stop, clear = sheet_spreads(a, prism_patch, blockers)
    # where the walk never stops (spread pi/2): 2, which no |cos| exceeds, even rounded
    sin_of = lambda angle: np.where(angle < np.pi / 2, np.sin(angle), 2.0)
    flat = lambda key, T: T(np.asarray(a[key]).ravel())
    Q, F = len(prism_patch), len(a["diameter"])
    rec = np.zeros((Q + F, 4 * (WALLS + 1)), np.float32)
    guess = np.concatenate([a["prism_guess"], a["patch_guess"]])
    rec[:, 4 * PLANE:4 * MAP2 + 4] = guess
    rec[:Q, 4 * CONE:4 * CONE + 3] = a["cone_axis"]
    rec[:Q, 4 * CONE + 3] = sin_of(stop)
    rec[:Q, 4 * BALL:4 * BALL + 4] = a["ball"]
    rec[:Q, 4 * CLEAR:4 * CLEAR + 3] = clear[:, :3]
    rec[:Q, 4 * CLEAR + 3] = sin_of(clear[:, 3])
    rec[:Q, 4 * INFO] = a["prism_diameter"]
    rec[:Q, 4 * INFO + 1] = sin_of(spread)
    bits = rec.view(np.uint32)
    bits[:Q, 4 * INFO + 2] = (a["prism_level"].astype(np.uint32) << 16) | \
        a["prism_local"].astype(np.uint32)
    bits[:Q, 4 * INFO + 3] = np.asarray(prism_patch, dtype=np.uint32)
    bits[:Q, 4 * WALLS:4 * WALLS + 3] = np.asarray(a["wall_patch"], np.uint32).reshape(Q, 3)
    prisms = PackedRows.from_rows(rec, mi.Float)
    face_prism = np.asarray(a["face_prism"], np.uint64)
    if len(face_prism) and face_prism.max() >= 2 ** 29:
        raise ValueError(f"{face_prism.max() + 1} prisms: more than the kernel's 2^29")
    face_code = (face_prism << 3) | np.asarray(a["face_kind"], np.uint64)
    return PatchSet(table=table,
                    diameter=pooled(flat("diameter", Float)),
                    neighbor=pooled(flat("neighbor", mi.UInt32)),
                    prisms=prisms, face_code=pooled(mi.UInt32(face_code.astype(np.uint32))),
                    prism_count=Q,
                    patch_first=pooled(flat("patch_first", mi.UInt32)),
                    patch_level=pooled(flat("patch_level", mi.UInt32)),
                    hulls=[(mi.ShapePtr(hull_scene.shapes()[0]), 0)], reach=float(reach),
                    scene=hull_scene, shape_count=shape_count,
                    extent=_extent(hull_scene),
                    frame_origin=np.zeros(3) if frame_origin is None
                    else np.asarray(frame_origin, np.float64))


def _extent(scene):
    """Largest coordinate (absolute) of the bounding box of ``scene``: the scale of the
    walk's steps (:data:`STEP_EPS`)."""
    box = scene.bbox()
    return float(max(max(abs(box.min[i]), abs(box.max[i])) for i in range(3)))


def patch_set(patch_mesh, hulls, scene, Float=None) -> PatchSet:
    """The kernel's view of one PatchMesh whose prisms ``hulls`` the :func:`hull_scene`
    ``scene`` holds; ``Float`` (default ``mi.Float``) is the precision of the table."""
    Float = Float or mi.Float
    a = patch_arrays(patch_mesh, hulls)
    return build_patch_set(patch_mesh.dr_table(Float), a, hulls.patch, scene,
                           hulls.diameter.max(), Float)


def local_frame_origin(vertices) -> np.ndarray:
    """Where :class:`Tracer` puts the origin of the frame it traces in: the centre of the
    bounding box when the mesh lies farther from the world origin than its own size (its
    largest coordinate above its bounding-box diagonal), else the world origin itself.

    Embree's float32 traversal and the kernel's float32 records (guess planes, balls) round
    positions to the float32 spacing of their magnitude: a unit sphere at 1e5 sees steps of
    0.008, so its prisms and early stops are off by about 1 % of its size. In a frame centred
    on the mesh the spacing is that of the mesh's own size, wherever the mesh sits. Meshes
    near the origin gain nothing from the shift and are traced where they are, bit for bit as
    before."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    if np.abs(v).max() > np.linalg.norm(hi - lo):
        return centre
    return np.zeros(3)


class Tracer:
    """A Mitsuba scene holding the prisms of one PatchMesh, and the kernel's PatchSet.

    Rays are traced in a frame centred on the mesh when it lies far from the world origin
    (:func:`local_frame_origin`): origins are shifted in float64 before anything is rounded
    to float32, and hit points shifted back, so the result does not depend on where the mesh
    sits. ``hulls``, when given, are in the mesh's (world) coordinates."""

    def __init__(self, patch_mesh, hulls=None, double=True):
        from .hulls import build_hulls

        self.variant = ensure_variant()
        #: (3,) float64, the world position of the traced frame's origin
        self.frame_origin = local_frame_origin(patch_mesh.vertices)
        if self.frame_origin.any():
            patch_mesh = patch_mesh.translated(-self.frame_origin)
            hulls = hulls.translated(-self.frame_origin) if hulls is not None else None
        self.hulls = hulls if hulls is not None else build_hulls(patch_mesh)
        self.scene = hull_scene([self.hulls])
        self.mesh = self.scene.shapes()[0]
        self.Float = dr.float64_array_t(mi.Float) if double else mi.Float
        self.Array3 = dr.float64_array_t(mi.Point3f) if double else mi.Point3f
        self.patchset = patch_set(patch_mesh, self.hulls, self.scene, self.Float)

    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf, iterations=NEWTON_ITERATIONS):
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
        length = np.linalg.norm(d, axis=1)
        ok = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1) & (length > 0)
        du = np.where(ok[:, None], d / np.where(length > 0, length, 1)[:, None], [0, 0, 1])
        o = np.where(ok[:, None], o - self.frame_origin, 0.0)
        scale = np.where(ok, length, 1.0)
        tmin_a = np.broadcast_to(np.asarray(tmin, float), len(o)) * scale
        tmax_a = np.broadcast_to(np.asarray(tmax, float), len(o)) * scale
        tmax_a = np.minimum(tmax_a, np.finfo(np.float32).max)

        if len(o) == 0:
            empty = np.zeros((0, 3))
            return Hit(t=np.zeros(0), face=np.zeros(0, np.int64), bary=empty, point=empty,
                       normal=empty, crossings=np.zeros(0, np.uint32),
                       newton_iterations=np.zeros(0, np.uint32))
        F, A3 = self.Float, self.Array3
        res = trace(None, self.patchset, A3(o.T), A3(du.T), F(tmin_a), F(tmax_a),
                    mi.Bool(ok), iterations)
        hit = res.patch != INVALID
        _, nrm, _, _ = surface_at(self.patchset, res.patch, res.b1, res.b2, hit)
        r = res.point      # the root, on the ray (in the traced frame)
        dr.eval(res.t, res.patch, res.b1, res.b2, r, nrm, res.crossings, res.newton_iterations)
        mask = hit.numpy()
        face = np.where(mask, res.patch.numpy().astype(np.int64), -1)
        b1, b2 = res.b1.numpy().astype(np.float64), res.b2.numpy().astype(np.float64)
        bary = np.where(mask[:, None], np.stack([b1, b2, np.maximum(1.0 - b1 - b2, 0.0)], axis=1), 0.0)
        t = np.where(mask, res.t.numpy().astype(np.float64) / scale, np.inf)
        point = np.where(mask[:, None], r.numpy().T.astype(np.float64) + self.frame_origin, np.nan)
        normal = np.where(mask[:, None], nrm.numpy().T.astype(np.float64), np.nan)
        return Hit(t=t, face=face, bary=bary, point=point, normal=normal,
                   crossings=res.crossings.numpy(), newton_iterations=res.newton_iterations.numpy())
