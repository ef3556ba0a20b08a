"""Direct ray intersection with the smooth surface (Newton along the patch, Embree candidates)."""

import numpy as np
import pytest

import sphere_patch as sp

from conftest import icosphere
from helpers import SPHERE_REL, TANGENT_COS, acceptance, edge_pairs, random_bary, vertex_samples


def sphere_hits(o, d, radius=1.0):
    """Analytic first hit of unit-direction rays with the sphere |x| = radius (inf: miss), and
    the distance of each ray's line from the centre."""
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - radius ** 2
    disc = b * b - c
    t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t = np.where((t < 0) & (disc >= 0), -b + np.sqrt(np.maximum(disc, 0)), t)
    t = np.where(t < 0, np.inf, t)
    line_dist = np.sqrt(np.maximum(c + radius ** 2 - b * b, 0))
    return t, line_dist


def rays_at(rng, targets, distance):
    """Rays from random points on a sphere of the given radius towards the targets."""
    o = rng.normal(size=targets.shape)
    o *= distance / np.linalg.norm(o, axis=1, keepdims=True)
    d = targets - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def ico():
    v, f, n = icosphere(2)
    return sp.PatchMesh(v, f, n)


def test_sphere_million_rays(ico):
    """General rays (random origins 3 R away, random targets in a cube): the same hits and
    misses as the analytic sphere, and docs/python.md's claim that the float64 hits agree with it
    to 1e-9. A hit lies within the acceptance distance a (~5e-11 here) of its ray and on the
    surface, which is the sphere to SPHERE_REL (helpers), so its t is off by at most
    (a + SPHERE_REL R) / |cos| (|cos| at the hit): below 1e-9 for |cos| > 0.06, which is
    99.8% of the hits; every hit is held to its own bound. (Measured: 4e-13 at worst, at
    |cos| ~ 1e-3.)"""
    rng = np.random.default_rng(0)
    n = 10 ** 6
    o, d = rays_at(rng, rng.uniform(-1.2, 1.2, (n, 3)), 3.0)
    hit = ico.intersect(o, d)
    t_ref, line_dist = sphere_hits(o, d)
    clear = np.abs(line_dist - 1.0) > 1e-5          # not within 1e-5 R of tangency
    assert np.isfinite(t_ref).sum() > 0.4 * n and (~np.isfinite(t_ref)).sum() > 0.3 * n
    assert np.count_nonzero((hit.mask != np.isfinite(t_ref)) & clear) == 0
    both = hit.mask & np.isfinite(t_ref)
    err = np.abs(hit.t[both] - t_ref[both])
    p = o[both] + t_ref[both, None] * d[both]                   # the sphere's own hit point
    cos = np.abs(np.einsum("ij,ij->i", p, d[both]))
    bound = (acceptance(ico, hit.face[both], o[both], p) + SPHERE_REL) / cos
    assert np.all(err <= bound)
    claim = bound <= 1e-9                                       # where the bound gives 1e-9
    assert claim.mean() > 0.99 and err[claim].max() <= 1e-9


def test_hits_lie_on_their_patch_and_on_the_ray(spot):
    rng = np.random.default_rng(1)
    lo, hi = spot.vertices.min(axis=0), spot.vertices.max(axis=0)
    o, d = rays_at(rng, rng.uniform(lo, hi, (200000, 3)), 4.0)
    d *= rng.uniform(0.5, 2.0, (len(d), 1))          # non-unit directions: t in their units
    hit = spot.intersect(o, d)
    assert hit.mask.mean() > 0.3
    m = hit.mask
    assert np.all(hit.bary[m] >= 0) and np.allclose(hit.bary[m].sum(axis=1), 1)
    # The point is the root, on its ray: within newton_patch's acceptance distance of it
    # (~1e-10 of the patch; measured 2.6e-15). t is in units of |d|, so the ray point is
    # o + t d.
    on_ray = o[m] + hit.t[m, None] * d[m]
    assert np.all(np.linalg.norm(on_ray - hit.point[m], axis=1) <=
                  acceptance(spot, hit.face[m], o[m], hit.point[m]))
    # On its patch: a root up to EDGE_TOLERANCE past an edge is reported with clamped
    # barycentrics, which moves b by at most 2 EDGE_TOLERANCE per coordinate (b1, b2 up from
    # -EDGE_TOLERANCE, or both scaled down by (1 + EDGE_TOLERANCE)), so the surface point at
    # them lies within 2 EDGE_TOLERANCE (|dr/db1| + |dr/db2|) of the root, to first order
    # (margin 10% for the tangents' change over that step; measured 0.3 of the bound).
    # Strictly inside, nothing is clamped: the two agree to the acceptance distance ("inside":
    # every barycentric above 1e-12, since a clamped b3 = 1 - b1 - b2 rounds to 0 +- 2 eps).
    from sphere_patch.trace.newton import EDGE_TOLERANCE

    t1, t2 = spot.tangents(hit.face[m], hit.bary[m])
    gap = np.linalg.norm(spot.evaluate(hit.face[m], hit.bary[m]) - hit.point[m], axis=1)
    moved = 2 * EDGE_TOLERANCE * (np.linalg.norm(t1, axis=1) + np.linalg.norm(t2, axis=1))
    assert np.all(gap <= 1.1 * moved)
    inner = hit.bary[m].min(axis=1) > 1e-12
    assert inner.mean() > 0.99
    assert np.all(gap[inner] <= acceptance(spot, hit.face[m][inner], o[m][inner],
                                           hit.point[m][inner]))
    np.testing.assert_allclose(hit.normal[m], spot.normal(hit.face[m], hit.bary[m]), atol=1e-9)
    assert np.all(np.isinf(hit.t[~m])) and np.all(hit.face[~m] == -1)


def test_first_hit_matches_dense_tessellation(spot):
    """Against Mitsuba's Embree on the 64-segment tessellation: same hits, same t within the
    tessellation's own error, and no hit of ours lies behind a nearer surface."""
    import mitsuba as mi

    from sphere_patch.trace.tracer import ensure_variant
    from sphere_patch.surface.geometry import barycentric_grid, mitsuba_mesh

    ensure_variant()
    seg = 64
    tess = spot.tessellate(seg)
    mesh = mitsuba_mesh("tess", tess.vertices, tess.faces)
    scene = mi.load_dict({"type": "scene", "m": mesh})
    del tess

    # The tessellation's own error: the surface's deviation from its sub-triangles, sampled
    # at sub-triangle edge midpoints on every patch (bounds the chord error to ~10%).
    ij, _ = barycentric_grid(2 * seg)
    mid = (ij % 2).sum(axis=1) > 0
    bm = np.stack([ij[mid, 0], ij[mid, 1], 2 * seg - ij[mid].sum(axis=1)], 1) / (2 * seg)
    rng = np.random.default_rng(2)
    fs = rng.choice(spot.face_count, 300, replace=False)
    face = np.repeat(fs, len(bm))
    bary = np.tile(bm, (len(fs), 1))
    surf = spot.evaluate(face, bary)
    # the flat sub-triangle point at a midpoint is the mean of the two grid neighbours
    i2, j2 = ij[mid, 0], ij[mid, 1]
    ia, ja = i2 // 2, j2 // 2
    ib, jb = (i2 + 1) // 2, (j2 + 1) // 2
    ga = np.stack([ia, ja, seg - ia - ja], 1) / seg
    gb = np.stack([ib, jb, seg - ib - jb], 1) / seg
    chord = 0.5 * (spot.evaluate(face, np.tile(ga, (len(fs), 1))) +
                   spot.evaluate(face, np.tile(gb, (len(fs), 1))))
    err_bound = 1.5 * np.linalg.norm(surf - chord, axis=1).max() + 1e-6

    n = 300000
    lo, hi = spot.vertices.min(axis=0), spot.vertices.max(axis=0)
    o, d = rays_at(rng, rng.uniform(lo, hi, (n, 3)), 4.0)
    hit = spot.intersect(o, d)
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    si = scene.ray_intersect(ray)
    t_tess = np.where(si.is_valid().numpy(), si.t.numpy(), np.inf)
    cos = np.abs(np.einsum("ij,ij->i", si.n.numpy().T, d))
    steep = np.isfinite(t_tess) & (cos > 0.2)
    # every non-grazing hit of the tessellation is ours too, at the same t within the bound
    assert steep.sum() > 0.3 * n
    assert np.all(hit.mask[steep])
    off = steep & (np.abs(hit.t - t_tess) > err_bound / 0.2 + 1e-5)
    # Where they differ, Embree slipped through the tessellation between two of its
    # triangles (it is not watertight at float32): our hit is nearer, and the tessellation
    # is there, as a ray started just before our hit point shows. (How often Embree slips
    # depends on the CPU, 6e-5 of these rays on one Xeon: each one is checked, not counted.)
    assert np.all(hit.t[off] < t_tess[off])
    back = 1e-2
    o2 = o[off] + (hit.t[off, None] - back) * d[off]
    si2 = scene.ray_intersect(mi.Ray3f(mi.Point3f(o2.T.astype(np.float32)),
                                       mi.Vector3f(d[off].T.astype(np.float32))))
    assert np.all(np.abs(si2.t.numpy() - back) <= err_bound / 0.2 + 1e-5)
    # and we never return a hit behind a nearer tessellated surface, but for rays tangent
    # to it (TANGENT_COS: a nearly double root within Newton's tolerance)
    both = hit.mask & np.isfinite(t_tess)
    late = both & (hit.t > t_tess + err_bound / np.maximum(cos, 1e-3) + 1e-5)
    assert np.all(cos[late] < TANGENT_COS)
    # misses where the tessellation hits happen only at grazing incidence
    assert np.all(cos[np.isfinite(t_tess) & ~hit.mask] < 0.2)


@pytest.mark.parametrize("name", ["spot", "ico"])
def test_watertight_no_pinholes(name, request, spot):
    """Rays from outside aimed at vertices, at points on edges, and at points just inside a
    closed surface must all hit it before (or at) the target: 0 pinholes in 10^6 rays."""
    m = spot if name == "spot" else request.getfixturevalue("ico")
    rng = np.random.default_rng(4)
    fv, bv = vertex_samples(m.face_count)
    f0, b0, _, _ = edge_pairs(m, steps=7)
    k = 350000
    iv = rng.integers(0, len(fv), k)
    ie = rng.integers(0, len(f0), k)
    fi = rng.integers(0, m.face_count, 10 ** 6 - 2 * k)
    bi = random_bary(rng, len(fi), include_edges=False)
    faces = np.concatenate([fv[iv], f0[ie], fi])
    bary = np.concatenate([bv[iv], b0[ie], bi])
    on_surface = m.evaluate(faces, bary)
    inward = -m.normal(faces, bary)
    depth = np.where(np.arange(len(faces)) < 2 * k, 0.0, 1e-3 * m.prepared.bbox_diagonal)
    targets = on_surface + depth[:, None] * inward
    centre = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    o, d = rays_at(rng, targets - centre, 2.0 * m.prepared.bbox_diagonal)
    o += centre
    t_target = np.einsum("ij,ij->i", targets - o, d)
    hit = m.intersect(o, d)
    slack = 1e-6 * m.prepared.bbox_diagonal
    pinholes = ~hit.mask | (hit.t > t_target + slack)
    # Only rays tangent to the surface at their target may pass (TANGENT_COS).
    cos = np.abs(np.einsum("ij,ij->i", d, inward))
    assert np.count_nonzero(cos >= 0.05) > 0.95 * len(d)
    assert np.all(cos[pinholes] < TANGENT_COS)


def test_rays_leaving_the_surface_do_not_return(ico, spot):
    """Rays spawned from hit points the way Mitsuba spawns them (origin offset along the normal
    by (1 + max|p|) * RayEpsilon) and leaving the surface never find their own origin again.
    On the sphere they hit nothing; on spot, a re-hit of the same patch within a few offsets
    happens only at grazing angles (other patches can be that close: the paper's surface has
    concave kinks along edges)."""
    rng = np.random.default_rng(5)
    for m, convex in ((ico, True), (spot, False)):
        fid = rng.integers(0, m.face_count, 100000)
        b = random_bary(rng, len(fid))
        p, nrm = m.evaluate(fid, b), m.normal(fid, b)
        d = rng.normal(size=p.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d *= np.sign(np.einsum("ij,ij->i", d, nrm))[:, None]    # away from the surface
        cos = np.einsum("ij,ij->i", d, nrm)
        offset = (1 + np.abs(p).max(axis=1)) * 89 * 2.0 ** -24
        hit = m.intersect(p + offset[:, None] * nrm, d)
        if convex:
            assert hit.mask.sum() == 0
        else:
            close = hit.mask & (hit.t < 4 * offset) & (hit.face == fid)
            assert np.all(cos[close] < 0.05)


def test_misses_tmax_and_origins_inside(ico):
    rng = np.random.default_rng(6)
    # rays far from every hull
    o = np.tile([5.0, 5.0, 5.0], (1000, 1))
    d = np.tile([1.0, 0.0, 0.0], (1000, 1))
    assert ico.intersect(o, d).mask.sum() == 0
    # tmax before the surface
    o = np.tile([0.0, 0.0, 3.0], (1000, 1))
    d = np.tile([0.0, 0.0, -1.0], (1000, 1))
    assert ico.intersect(o, d, tmax=1.9).mask.sum() == 0
    hit = ico.intersect(o, d, tmax=2.1)
    assert hit.mask.all() and np.allclose(hit.t, 2.0, atol=1e-9)
    # origins inside the prisms (just above and below the surface), both directions
    fid = rng.integers(0, ico.face_count, 20000)
    b = random_bary(rng, len(fid))
    p = ico.evaluate(fid, b)
    for offset, sign in ((1e-3, -1.0), (-1e-3, 1.0), (-1e-3, -1.0)):
        o = p * (1.0 + offset)
        d = sign * p
        hit = ico.intersect(o, d)
        t_ref, _ = sphere_hits(o, d / np.linalg.norm(d, axis=1, keepdims=True))
        assert hit.mask.all()
        np.testing.assert_allclose(hit.t * np.linalg.norm(d, axis=1), t_ref, atol=1e-9)


def test_bad_rays_are_misses_not_nan(ico):
    o = np.array([[0, 0, 3.0], [np.nan, 0, 0], [0, 0, 3.0]])
    d = np.array([[0, 0, 0.0], [0, 0, -1.0], [0, 0, -1.0]])
    hit = ico.intersect(o, d)
    assert list(hit.face[:2]) == [-1, -1] and hit.face[2] >= 0
    none = ico.intersect(np.zeros((0, 3)), np.zeros((0, 3)))
    assert none.t.shape == (0,) and none.point.shape == (0, 3)


def test_float32_render_path_is_accurate(ico):
    """The float32 kernel that the renderer uses: hits agree with the sphere at float32 level."""
    from sphere_patch.trace.tracer import Tracer

    tracer = Tracer(ico, double=False)
    rng = np.random.default_rng(7)
    o, d = rays_at(rng, rng.uniform(-0.9, 0.9, (200000, 3)), 3.0)
    hit = tracer.intersect(o, d)
    t_ref, line_dist = sphere_hits(o, d)
    clear = np.abs(line_dist - 1.0) > 1e-3
    assert np.count_nonzero((hit.mask != np.isfinite(t_ref)) & clear) == 0
    both = hit.mask & np.isfinite(t_ref) & clear
    # as in test_sphere_million_rays, in float32: a hit within the acceptance distance
    # (0.01 sqrt(2^-23) of the patch, 1.6e-6 here, plus 16 float32 spacings of |o| = 3, 6e-6)
    # of its ray, on a sphere that float32 r_s reproduces to about 8 spacings (1e-6), has t
    # off by at most their sum over |cos| at the hit.
    p = o[both] + t_ref[both, None] * d[both]
    cos = np.abs(np.einsum("ij,ij->i", p, d[both]))
    bound = (acceptance(ico, hit.face[both], o[both], p, np.float32) + 1e-6) / cos
    assert np.all(np.abs(hit.t[both] - t_ref[both]) <= bound)


@pytest.mark.parametrize("name", ["spot", "teapot"])
def test_rays_that_say_where_they_leave_from_find_the_same_hits(name, request):
    """A ray spawned on the surface may tell the walk its origin (patch, barycentrics, normal),
    which then starts past the ball of the origin's prism where the ray cannot meet the
    surface again there. That must not change any hit: same patch and t as the walk from the
    origin, for rays leaving to both sides, steep and grazing."""
    import drjit as dr
    import mitsuba as mi

    from sphere_patch.trace.intersect import Origin, trace
    from sphere_patch.trace.records import INVALID
    from sphere_patch.trace.tracer import Tracer

    m = request.getfixturevalue(name)
    tracer = Tracer(m, double=False)
    rng = np.random.default_rng(8)
    n = 200000
    fid = rng.integers(0, m.face_count, n)
    fid = fid[m.valid[fid]]
    b = random_bary(rng, len(fid))
    p, nrm = m.evaluate(fid, b), m.normal(fid, b)
    d = rng.normal(size=p.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    side = np.sign(np.einsum("ij,ij->i", d, nrm))
    o = p + ((1 + np.abs(p).max(axis=1)) * 89 * 2.0 ** -24 * side)[:, None] * nrm
    O, D = mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32))
    origin = Origin(mi.UInt32(fid.astype(np.uint32)), mi.Float(b[:, 0]), mi.Float(b[:, 1]),
                    mi.Vector3f(nrm.T.astype(np.float32)))
    results = []
    for kw in ({}, {"origin": origin}):
        res = trace(tracer.scene, tracer.patchset, O, D, mi.Float(0.0), mi.Float(dr.inf), True, **kw)
        dr.eval(res.t, res.patch, res.b1, res.b2)
        results.append((res.t.numpy(), res.patch.numpy(), res.b1.numpy(), res.b2.numpy()))
    (t0, f0, b1, b2), (t1, f1, _, _) = results
    assert (f0 != INVALID).mean() > 0.2
    hit = f0 != INVALID
    differ = (hit != (f1 != INVALID)) | (hit & (np.abs(np.where(hit, t0 - t1, 0.0)) >
                                                1e-5 * m.prepared.bbox_diagonal))
    # Only a ray that touches the surface tangentially (a near miss that float32 accepts)
    # may end differently: t is ill-conditioned there. In float32 Newton takes a point within
    # 0.01 sqrt(2^-23) ~ 3.5e-6 patch diameters of the ray for a root, which a ray dipping
    # c^2 R / 2 below a surface of curvature radius R reaches for c < 2.6e-3 at R = the
    # patch diameter; allowed: c < 0.05 (R down to 1/370 of it). Checked per ray, not counted.
    k = np.flatnonzero(differ & hit)
    bary = np.stack([b1[k], b2[k], 1.0 - b1[k] - b2[k]], axis=1)
    cos = np.abs(np.einsum("ij,ij->i", m.normal(f0[k].astype(np.int64), bary), d[k]))
    assert np.all(cos < 0.05) and np.count_nonzero(differ & ~hit) == 0, cos


#: The segments' length unit of test_bracket_finds_the_first_crossing_past_a_tear: the
#: diameters of patches 76 and 65's prisms when it was written (b01890b), which its
#: segments and the mutants' counts in its docstring are drawn with. (Those patches now
#: have larger enclosing prisms, hulls._enclosing_prisms; segments 0.3 of their surface's
#: box instead, 285 of them, hold one that Newton from the bracket misses at |cos| >= 0.2
#: on the tree before the prisms too: patch 76, root at t 1.483, Newton ended at 1.512.)
PRISM_DIAMETER_76_65 = {76: 19.98590795, 65: 8.07703704}


def test_bracket_finds_the_first_crossing_past_a_tear():
    """intersect.bracket_root, on segments of rays crossing thingi68254.stl's torn patches
    once, leads Newton to that crossing. A tear: where a corner's B changes sign the root of
    its quadratic nearest the triangle switches (surface.surface_jet's ``branches``), and on
    patches whose corner sphere is nearly flat h jumps there (patch 76: by 0.077, 1e-3 of
    the diagonal), and so does the guide residual. Segments through surface points next to
    a tear (their branches differ from a neighbour's 1/200 of the patch away), at |cos|
    >= 0.2, 0.3 of the patch's diameter long; the reference is the first sign change, in
    1024 samples, of a pair of samples on the same branches, and only segments with one
    such crossing, inside the patch, and a tear in the samples count. Reading the tear's
    jump as a crossing, or missing a crossing it cancels between two of the bracket's
    samples, fails here: with bracket_root blind to the branches (the tree before
    intersect._split_tear), 7 of the 104 segments; with one tear split per bracket instead
    of MAX_TEARS, 3 (patch 65: two tears, or one crossed twice, before the root). Since the
    reference's starts come from intersect.guide_start (the guide line nearest the given
    barycentrics; issue 22m), 213 segments qualify; one of the new ones (patch 76) failed
    until guide_residual checked each sample's b against its predecessor's (GUIDE_JUMP):
    its second sample had jumped to a far sheet of the guide cubic."""
    import drjit as dr
    import mitsuba as mi

    from sphere_patch.trace.guide import bracket_root, guide_coordinates, guide_residual, guide_start
    from sphere_patch.trace.newton import newton_patch
    from sphere_patch.trace.starts import _frame
    from sphere_patch.surface.geometry import grid_bary
    from test_corpus import corpus, quiet_load

    m = quiet_load(corpus("thingi68254.stl"), mend_tears=False)   # its torn patches
    tr = m.tracer()
    ps, F, A3 = tr.patchset, tr.Float, tr.Array3
    U = mi.UInt32
    rng = np.random.default_rng(3)
    G = grid_bary(200)
    segs = []
    for face in (76, 65):
        patch = ps.table.fetch(U(np.full(len(G), face, np.uint32)))
        r, code = patch.point_and_branches(F(G[:, 0]), F(G[:, 1]))
        code = code.numpy()
        # the point is the surface's own (thingi's table is creases.SharpPatch, whose
        # base patch's point differs where an edge is sharp)
        assert np.array_equal(r.numpy(), patch.jet(F(G[:, 0]), F(G[:, 1]), False)[0].numpy())
        # grid points whose step along b1 (the next grid row) takes other branches
        step = np.rint(G[:, :2] * 200).astype(int)
        lookup = -np.ones((202, 201), dtype=np.int64)
        lookup[step[:, 0], step[:, 1]] = np.arange(len(G))
        nb = lookup[step[:, 0] + 1, step[:, 1]]
        nb = np.where(nb >= 0, nb, np.arange(len(G)))
        near = np.flatnonzero(code != code[nb])
        assert len(near) > 20, face                  # the patch is torn
        pick = rng.choice(near, 2000)
        b = G[pick] + rng.normal(scale=2e-3, size=(2000, 3)) * [1, 1, 0]
        b[:, 2] = 1.0 - b[:, 0] - b[:, 1]
        b = b[(b >= 0.02).all(axis=1)]
        x0 = m.evaluate(np.full(len(b), face), b)
        n = m.normal(np.full(len(b), face), b)
        d = rng.normal(size=x0.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ok = np.abs(np.einsum("ij,ij->i", d, n)) >= 0.2
        span = 0.3 * PRISM_DIAMETER_76_65[face]
        shift = rng.uniform(-0.8, -0.2, len(b)) * span   # the root 20 % to 80 % along
        segs.append((np.full(ok.sum(), face), x0[ok] + shift[ok, None] * d[ok], d[ok], span))
    face = np.concatenate([s[0] for s in segs])
    o = np.concatenate([s[1] for s in segs])
    d = np.concatenate([s[2] for s in segs])
    span = np.concatenate([np.full(len(s[0]), s[3]) for s in segs])
    n = len(face)

    # the reference: dense samples of the residual, sign changes between samples on the
    # same branches (the tears are where they differ); the root within one sample spacing
    S = 1024
    t = span[:, None] * np.linspace(0.0, 1.0, S + 1)[None]
    lanes = np.repeat(np.arange(n), S + 1)
    pt = U(np.repeat(face, S + 1).astype(np.uint32))
    patch = ps.table.fetch(pt)
    O, Dd = A3(o[lanes].T), A3(d[lanes].T)
    x = O + F(t.ravel()) * Dd
    s0 = guide_start(patch, x, (F(np.full(len(lanes), 1 / 3)), F(np.full(len(lanes), 1 / 3))))
    for _ in range(3):
        s0 = guide_coordinates(patch, x, s0)[2]
    f, b1, b2, s, code = guide_residual(patch, x, s0)
    moved = np.abs((s - s0).numpy()).reshape(n, S + 1).max(axis=1)   # converged: 0
    f, code = f.numpy().reshape(n, S + 1), code.numpy().reshape(n, S + 1)
    b1, b2 = b1.numpy().reshape(n, S + 1), b2.numpy().reshape(n, S + 1)
    same = code[:, 1:] == code[:, :-1]
    cross = same & (np.sign(f[:, 1:]) * np.sign(f[:, :-1]) < 0)
    torn = (~same).any(axis=1)
    bmin = np.minimum(np.minimum(b1, b2), 1.0 - b1 - b2)
    first = np.argmax(cross, axis=1)
    inside = bmin[np.arange(n), first] > 0.01
    # only segments on one sheet of the guide field, near the patch (thingi's fields fold:
    # points far outside the patch have preimages elsewhere, and the walk starts the
    # bracket at a prism entry, on the patch's sheet)
    sheet = (bmin.min(axis=1) > -0.2) & (np.abs(np.diff(b1, axis=1)).max(axis=1) < 0.01) & \
        (np.abs(np.diff(b2, axis=1)).max(axis=1) < 0.01)
    use = (cross.sum(axis=1) == 1) & torn & inside & sheet & (moved < 1e-9)
    assert use.sum() > 60, use.sum()                   # the test has power
    t_ref = t[np.arange(n), first] + 0.5 * span / S

    # bracket_root over the segment, Newton from its start, per segment
    idx = np.flatnonzero(use)
    pt = U(face[idx].astype(np.uint32))
    patch = ps.table.fetch(pt)
    O, Dd = A3(o[idx].T), A3(d[idx].T)
    t_hi = F(span[idx])
    b_lo = (F(b1[idx, 0]), F(b2[idx, 0]))              # (the walk's: the prism map's)
    found, b = bracket_root(patch, O, Dd, F(0.0), t_hi, b_lo, mi.Bool(True), mi.Bool(True))
    e1, e2 = _frame(Dd)
    res = newton_patch(patch, O, Dd, e1, e2, b[0], b[1], dr.gather(F, ps.diameter, pt),
                         found)
    hit, t_got = res.hit.numpy(), res.t.numpy()
    wrong = ~hit | (np.abs(t_got - t_ref[idx]) > 2.0 * span[idx] / S)
    assert not wrong.any(), (np.count_nonzero(wrong), len(idx))


def test_cubic_pieces_and_their_roots_find_every_real_root_in_range():
    """intersect._cubic_pieces and _piece_root, guide_start's root finder, on cubics of known roots in
    [-1, 1] searched on [-4, 4]: every root found (to 1e-5, well inside
    the basin of guide_coordinates' Newton, which polishes it; two roots 1e-3 apart and a
    leading coefficient of 1e-3 included), none reported that is not one, and the
    degenerate cubics of a flat patch's parallel normals (c3 = c2 = 0, or c3 = 1e-9 beside
    a linear term) give their one root. A root finder that stalls (regula falsi alone,
    which guide_start first used, stayed 1e-2 off on wide pieces) or drops a piece fails."""
    import drjit as dr
    import mitsuba as mi

    from sphere_patch.trace.guide import _cubic_pieces, _piece_root

    mi.set_variant("llvm_ad_rgb")
    F = dr.float64_array_t(mi.Float)
    rng = np.random.default_rng(11)
    n = 4000
    roots = rng.uniform(-1.0, 1.0, (n, 3))
    roots[: n // 8, 1] = roots[: n // 8, 0] + 1e-3           # close pairs
    lead = rng.choice([1.0, 1e-3, 1e-9, 0.0], n)
    coeffs = np.stack([np.poly(r)[::-1] for r in roots]) * lead[:, None]
    flat = lead <= 1e-9                                        # plus a linear term
    coeffs[flat, 0] += -roots[flat, 0]
    coeffs[flat, 1] += 1.0
    c = tuple(F(coeffs[:, k]) for k in range(4))
    ends = _cubic_pieces(c, F(-4.0), F(4.0))
    out = [_piece_root(c, ends[j], ends[j + 1]) for j in range(3)]
    got = np.stack([t.numpy() for t, _ in out], axis=1)
    valid = np.stack([v.numpy() for _, v in out], axis=1)
    for i in range(n):
        ref = np.roots(coeffs[i, ::-1])
        ref = np.sort(ref[np.abs(ref.imag) < 1e-9].real)
        ref = ref[np.abs(ref) <= 4.0]
        g = np.sort(got[i, valid[i]])
        assert len(g) == len(ref), (i, g, ref)
        assert np.abs(g - ref).max() <= 1e-5, (i, g, ref)


def test_guide_start_takes_the_guide_line_nearest_the_prism_map():
    """intersect.guide_start, from barycentrics b' near the true b (Gaussian 0.03, clamped
    into the triangle as a prism entry's map is), on thingi68254.stl's patches (corner normals
    up to 60 degrees apart: the guide cubic has three real roots near the patch) at points
    X = p(b) + s vg(b), b up to 0.13 past the edges and s within 0.15 of the patch's size:
    guide_coordinates from that start recovers b wherever no other root of the cubic has
    barycentrics nearer b' (the rule it follows; 0.1 % of the points are so ambiguous).
    The start it replaced, X's offset along vg(b') from p(b'), led Newton to another root
    on about 10 % (thingi68254.stl's patch 25: a ray's points read a far sheet of the field
    and the bracket missed the patch), which is checked too, so the test has power."""
    import drjit as dr
    import mitsuba as mi

    from sphere_patch.trace.guide import guide_coordinates, guide_start
    from test_corpus import corpus, quiet_load

    m = quiet_load(corpus("thingi68254.stl"), mend_tears=False)   # its torn patches
    tr = m.tracer()
    ps, F, A3 = tr.patchset, tr.Float, tr.Array3
    rng = np.random.default_rng(1)
    n = 50000
    face = rng.choice(np.flatnonzero(m.valid), n)
    b = rng.dirichlet([1.0, 1.0, 1.0], n) * 1.2 - 0.4 / 3
    b[:, 2] = 1.0 - b[:, 0] - b[:, 1]
    patch = ps.table.fetch(mi.UInt32(face.astype(np.uint32)))
    P = [np.stack([c.numpy() for c in patch.p[k]], axis=1) for k in range(3)]
    N = [np.stack([c.numpy() for c in patch.n[k]], axis=1) for k in range(3)]
    size = np.linalg.norm(P[1] - P[0], axis=1) + np.linalg.norm(P[2] - P[0], axis=1)
    s = rng.uniform(-0.15, 0.15, n) * size
    x = sum(b[:, k, None] * (P[k] + s[:, None] * N[k]) for k in range(3))
    given = np.clip(b[:, :2] + rng.normal(scale=0.03, size=(n, 2)), 0.0, 1.0)
    given /= np.maximum(given.sum(axis=1, keepdims=True), 1.0)
    X, B = A3(x.T), (F(given[:, 0]), F(given[:, 1]))

    def dist(b1, b2):
        return (b1 - given[:, 0]) ** 2 + (b2 - given[:, 1]) ** 2 + \
            (b1 + b2 - given.sum(axis=1)) ** 2

    b1, b2, _ = guide_coordinates(patch, X, guide_start(patch, X, B))
    b1, b2 = b1.numpy(), b2.numpy()
    wrong = np.abs(b1 - b[:, 0]) + np.abs(b2 - b[:, 1]) > 1e-6
    assert (dist(b1, b2)[wrong] <= dist(b[:, 0], b[:, 1])[wrong]).all()
    assert wrong.mean() < 0.005, wrong.mean()

    b3 = 1.0 - given[:, 0] - given[:, 1]
    g = sum(w[:, None] * N[k] for k, w in enumerate((given[:, 0], given[:, 1], b3)))
    p = sum(w[:, None] * P[k] for k, w in enumerate((given[:, 0], given[:, 1], b3)))
    offset = np.einsum("ij,ij->i", x - p, g) / np.einsum("ij,ij->i", g, g)
    o1, o2, _ = guide_coordinates(patch, X, F(offset))
    assert (np.abs(o1.numpy() - b[:, 0]) + np.abs(o2.numpy() - b[:, 1]) > 1e-6).mean() > 0.05
