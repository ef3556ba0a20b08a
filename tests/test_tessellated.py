"""The error-bounded tessellation (sphere_patch.mesh.tessellate) and the shape's tessellated mode.

What the bound says: every output triangle's affine map A and the surface r_s at the same
patch barycentrics are at most max_error apart, which bounds the distance of every mesh point
to the surface and of every surface point to the mesh. It is held by sampling each triangle
on its 4-step grid (tessellate.SAMPLE_STEPS) against max_error / (16/15); these tests measure
at other, denser points: the 12-step grid of every output triangle (91 points, 15 of them the
construction's) and random points.

Distances measured:
* vertices: PatchMesh.intersect (the ray kernel, not the evaluation the tessellation used)
  along the vertex normal finds the surface at the vertex;
* mesh -> surface: closest point of the patch, by Gauss-Newton on |r_s(b) - q|^2 started at
  the triangle point's own barycentrics (an upper bound of the distance to the surface);
* surface -> mesh: exact point-triangle distance from r_s(b) to the output triangle over b.
"""

import warnings

import numpy as np
import pytest
import trimesh

import sphere_patch as sp
from sphere_patch.mesh import tessellate as tz

from conftest import icosphere, mesh_path
from helpers import T_LIMIT, block_t, passes, studio_scene

mi = pytest.importorskip("mitsuba")

DENSE = 12
#: float64 rounding of the evaluation and of the distances (relative to the diagonal)
ROUNDING = 1e-12


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


def torus():
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scripts"))
    from bench_intersect import torus_mesh

    return sp.PatchMesh(*torus_mesh())


def diagonal(m):
    return float(np.linalg.norm(np.ptp(m.vertices, axis=0)))


# ---------------------------------------------------------------------------------------
# templates and the sampling factor


def test_templates_tile_the_patch():
    """Every pattern (level n, edge segments m_e >= n) is a triangulation of the patch: all
    triangles counter-clockwise, areas summing to the patch's, each edge's m_e segments on
    the boundary, edge points at the exact quotients k / m_e."""
    levels = [1, 2, 3, 4, 5, 7, 8, 10, 16]
    for n in levels:
        bigger = [m for m in levels if m >= n][:4] + [3 * n]
        rng = np.random.default_rng(n)
        for m in [(n, n, n)] + [tuple(rng.choice(bigger, 3)) for _ in range(12)]:
            t = tz.template(n, *map(int, m))
            b = t.bary[t.tris]
            x, y = b[..., 0], b[..., 1]
            area = 0.5 * ((x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0])
                          - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0]))
            assert area.min() > 0, (n, m)
            assert abs(area.sum() - 0.5) < 1e-12, (n, m)
            e = np.sort(np.concatenate([t.tris[:, [0, 1]], t.tris[:, [1, 2]], t.tris[:, [2, 0]]]), 1)
            _, count = np.unique(e, axis=0, return_counts=True)
            assert count.max() <= 2 and (count == 1).sum() == sum(m), (n, m)
            edge = t.kind == 1
            for k in range(3):
                pts = edge & (t.where == k)
                assert pts.sum() == m[k] - 1
                np.testing.assert_array_equal(t.bary[pts, (k + 1) % 3], t.step[pts] / m[k])
    with pytest.raises(ValueError, match="at least the patch level"):
        tz.template(4, 4, 3, 4)


def test_quadratic_factor_bounds_what_the_grid_misses():
    """For E(l) = sum_{i<j} l_i l_j c_ij (the quadratic part of the interpolation error), the
    maximum of |E| over the triangle is at most D^2 / (D^2 - 1) times its maximum over the
    grid of D steps, and the all-equal c_ij reach it."""
    from scipy.optimize import minimize

    def pairs(w):
        return np.stack([w[:, 0] * w[:, 1], w[:, 1] * w[:, 2], w[:, 2] * w[:, 0]], 1)

    fine = pairs(tz.grid_weights(96) / 96)
    grid = pairs(tz.grid_weights(tz.SAMPLE_STEPS) / tz.SAMPLE_STEPS)

    def ratio(c):
        c = c.reshape(3, 3)
        return np.linalg.norm(fine @ c, axis=1).max() / np.linalg.norm(grid @ c, axis=1).max()

    assert ratio(np.ones(9)) == pytest.approx(tz.QUADRATIC_FACTOR, rel=1e-12)
    rng = np.random.default_rng(0)
    worst = max(ratio(c) for c in rng.normal(size=(2000, 9)))
    for c0 in rng.normal(size=(6, 9)):
        worst = max(worst, -minimize(lambda c: -ratio(c), c0, method="Nelder-Mead").fun)
    assert worst <= tz.QUADRATIC_FACTOR * (1 + 1e-9)


# ---------------------------------------------------------------------------------------
# the bound, measured


def dense_points(tess, rng, random_per_triangle=4):
    """(triangle index, weights on its corners) of the 12-step grid of every output triangle
    and a few random points on each."""
    w = tz.grid_weights(DENSE) / DENSE
    T = len(tess.faces)
    tri = np.concatenate([np.repeat(np.arange(T), len(w)),
                          np.repeat(np.arange(T), random_per_triangle)])
    lam = np.concatenate([np.tile(w, (T, 1)), rng.dirichlet(np.ones(3), T * random_per_triangle)])
    return tri, lam


def closest_on_patch(m, face, bary, q, iterations=6):
    """Distance from q (n, 3) to patch ``face`` by Gauss-Newton on |r_s(b) - q|^2 from
    ``bary``, kept inside the patch; the smallest distance met (an upper bound of the
    distance to the surface)."""
    b = bary.copy()
    best = np.linalg.norm(m.evaluate(face, b) - q, axis=1)
    for _ in range(iterations):
        r = m.evaluate(face, b)
        t1, t2 = m.tangents(face, b)
        J = np.stack([t1, t2], axis=2)                                  # (n, 3, 2)
        step = np.linalg.solve(np.einsum("nki,nkj->nij", J, J) + 1e-30 * np.eye(2),
                               np.einsum("nki,nk->ni", J, q - r)[..., None])[..., 0]
        b = b + np.column_stack([step[:, 0], step[:, 1], -step.sum(axis=1)])
        b = np.clip(b, 0.0, None)
        b /= b.sum(axis=1, keepdims=True)
        best = np.minimum(best, np.linalg.norm(m.evaluate(face, b) - q, axis=1))
    return best


def point_triangle_distance(p, a, b, c):
    """Exact distance from points p to triangles (a, b, c), all (n, 3) (Ericson's regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    out = np.empty(len(p))
    done = np.zeros(len(p), bool)

    def put(mask, point):
        nonlocal done
        mask = mask & ~done
        out[mask] = np.linalg.norm(p[mask] - point[mask], axis=1)
        done |= mask

    safe = lambda x: np.where(x == 0, 1.0, x)
    put((d1 <= 0) & (d2 <= 0), a)
    put((d3 >= 0) & (d4 <= d3), b)
    put((d6 >= 0) & (d5 <= d6), c)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + (d1 / safe(d1 - d3))[:, None] * ab)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + (d2 / safe(d2 - d6))[:, None] * ac)
    put((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
        b + ((d4 - d3) / safe((d4 - d3) + (d5 - d6)))[:, None] * (c - b))
    denom = safe(va + vb + vc)
    inside = a + (vb / denom)[:, None] * ab + (vc / denom)[:, None] * ac
    put(np.ones(len(p), bool), inside)
    return out


def check_bound(m, tess, max_error, seed=0):
    """Measure the distances of the module docstring; return the largest of each."""
    rng = np.random.default_rng(seed)
    diag = diagonal(m)
    p = tess.plan
    X = tess.vertices[tess.faces]                                  # (T, 3, 3) corners
    tri, lam = dense_points(tess, rng)
    q = np.matmul(lam[:, None], X[tri])[:, 0]                       # mesh points
    b = np.matmul(lam[:, None], p.tri_bary[tri])[:, 0]              # their patch barycentrics
    face = p.tri_face[tri]
    surf = m.evaluate(face, b)
    parametric = np.linalg.norm(q - surf, axis=1)
    assert parametric.max() <= max_error * (1 + ROUNDING), parametric.max() / max_error
    # mesh -> surface, closest point (at a random 10% of the points)
    sub = np.flatnonzero(rng.random(len(tri)) < 0.1)
    closest = closest_on_patch(m, face[sub], b[sub], q[sub])
    assert closest.max() <= max_error * (1 + ROUNDING)
    assert np.all(closest <= parametric[sub] * (1 + ROUNDING) + ROUNDING * diag)
    # surface -> mesh: the surface point to the output triangle over it (a random 30%)
    sub = np.flatnonzero(rng.random(len(tri)) < 0.3)
    A, B, C = (X[tri[sub], k] for k in range(3))
    back = point_triangle_distance(surf[sub], A, B, C)
    assert back.max() <= max_error * (1 + ROUNDING)
    # vertices lie on the surface: the ray kernel finds them along their normals
    v, n = tess.vertices, tess.normals
    off = 2e-6 * diag   # close enough that a crease's other side cannot come in between
    hit = m.intersect(v + off * n, -n, 0.0, 2 * off)
    assert np.all(hit.mask)
    # At a crease the ray may meet the other side (at the same point) at a grazing angle,
    # where a root's error along the ray grows like 1 / |cos|: a point within 1e-9 diag of
    # the surface lies up to that over |cos| along the ray from the exact root (no floor on
    # |cos|: a ray tangent to a patch at a vertex, |cos| ~ 1e-9, may be hit 1e-7 diag off
    # along itself and still within 1e-16 of the surface).
    cos = np.maximum(np.abs(np.einsum("ij,ij->i", hit.normal, n)), 1e-300)
    assert np.all(np.abs(hit.t - off) <= 1e-9 * diag / cos)
    return parametric.max(), closest.max(), back.max()


@pytest.mark.parametrize("name, rel", [("spot", 1e-3), ("torus", 1e-3), ("torus", 1e-4),
                                       ("ico-gouraud", 1e-4), ("fandisk-creases", 1e-3)])
def test_every_triangle_is_within_max_error(name, rel):
    if name == "spot":
        m = sp.PatchMesh.load(mesh_path("spot.obj"))
    elif name == "torus":
        m = torus()
    elif name == "ico-gouraud":          # not a sphere: Gouraud normals of a coarse icosphere
        v, f, _ = icosphere(1)
        m = sp.PatchMesh(v, f)
    else:
        m = sp.PatchMesh.load(mesh_path("fandisk.obj"), crease_angle=30)
    max_error = rel * diagonal(m)
    tess = tz.tessellate(m, max_error=max_error)
    assert tess.error_bound <= max_error
    check_bound(m, tess, max_error)
    # the levels differ from patch to patch, and some edges join unequal levels
    lv = tess.plan.levels[m.valid]
    if name not in ("torus", "ico-gouraud"):          # there all patches are alike
        assert lv.min() < lv.max()
        assert (tess.plan.edge_segments.max(axis=1) > tess.plan.levels)[m.valid].any()
    # adaptive beats the uniform tessellation that the finest patch needs
    assert len(tess.faces) <= lv.max() ** 2 * m.valid.sum()
    if lv.min() < lv.max():
        assert len(tess.faces) < 0.8 * lv.max() ** 2 * m.valid.sum()


def test_watertight_for_closed_input():
    """Shared points are shared vertices: a closed mesh gives a closed, consistently wound
    tessellation; with creases the two sides of a sharp edge are separate vertices (own
    normals) at bit-identical positions, closed once merged by position."""
    for m in (sp.PatchMesh.load(mesh_path("spot.obj")), torus(),
              sp.PatchMesh(*icosphere(2))):
        out = m.tessellate(max_error=3e-4 * diagonal(m))
        assert out.is_watertight and out.is_winding_consistent
        assert out.metadata["error_bound"] <= out.metadata["max_error"]
    m = sp.PatchMesh.load(mesh_path("fandisk.obj"), crease_angle=30)
    out = m.tessellate(max_error=1e-3 * diagonal(m))
    _, pos = np.unique(out.vertices, axis=0, return_inverse=True)
    merged = trimesh.Trimesh(out.vertices, pos.ravel()[out.faces], process=False)
    assert merged.is_watertight and not out.is_watertight


def test_exact_normals_and_uniform_mode():
    """On an icosphere with exact normals the surface is the sphere: the vertices and their
    normals are the sphere's; uniform tessellation keeps its count."""
    v, f, n = icosphere(2)
    m = sp.PatchMesh(v, f, n)
    out = m.tessellate(max_error=1e-4)
    r = np.linalg.norm(out.vertices, axis=1)
    assert np.abs(r - 1).max() < 1e-14
    assert np.abs(np.einsum("ij,ij->i", out.vertex_normals, out.vertices / r[:, None]) - 1).max() < 1e-12
    assert len(m.tessellate(3).faces) == 9 * len(f)
    with pytest.raises(ValueError, match="exactly one"):
        tz.tessellate(m, segments=2, max_error=1e-3)
    with pytest.raises(ValueError, match="give segments or max_error"):
        m.tessellate()
    with pytest.raises(ValueError, match="positive"):
        m.tessellate(max_error=-1.0)


def test_torn_surface_is_refused_with_the_patches_named():
    """The teapot with Gouraud normals, as the paper builds it (``mend_tears=False``), has
    patches whose surface tears (the error stays at 0.7% of the diagonal at any level):
    refused, naming them and the remedy; at the defaults the tear repair mends them, and the
    same bound is met."""
    paper = sp.PatchMesh.load(mesh_path("teapot.obj"), normals="gouraud", mend_tears=False)
    with pytest.raises(sp.MeshError, match=r"3 patches.*\[2981, 3198, 3199\].*mend_tears=True"):
        paper.tessellate(max_error=1e-4 * diagonal(paper))
    with pytest.warns(sp.MeshWarning, match="mended"):
        m = sp.PatchMesh.load(mesh_path("teapot.obj"), normals="gouraud")
    t = m.tessellate(max_error=1e-4 * diagonal(m))
    assert t.metadata["error_bound"] <= 1e-4 * diagonal(m)
    with pytest.raises(sp.MeshError, match="more than 1024 segments"):
        m.tessellate(max_error=1e-10 * diagonal(m))


def test_cli_tessellate_max_error(tmp_path):
    from sphere_patch.cli import main

    out = tmp_path / "spot.ply"
    assert main(["tessellate", mesh_path("spot.obj"), "-o", str(out), "--max-error-rel", "1e-3"]) == 0
    mesh = trimesh.load(str(out), process=False)
    m = sp.PatchMesh.load(mesh_path("spot.obj"))
    ref = m.tessellate(max_error=1e-3 * diagonal(m))
    assert len(mesh.faces) == len(ref.faces) and mesh.is_watertight
    with pytest.raises(SystemExit):
        main(["tessellate", mesh_path("spot.obj"), "-o", str(out), "--max-error", "0"])


# ---------------------------------------------------------------------------------------
# the Mitsuba shape in tessellated mode


T = lambda: mi.ScalarTransform4f()   # noqa: E731
#: Relative error of the icosphere renders: 3.5e-4 in a unit sphere's units, 0.01 pixel.
REL = 1e-4


def tess_obj(path, bsdf, **extra):
    return {"type": "spherepatch", "filename": path, "mode": "tessellated",
            "max_error_rel": REL, "bsdf": bsdf, **extra}


GLASS = {"type": "dielectric", "int_ior": 1.5}
ABSORBING = {"type": "homogeneous", "albedo": 0.0, "scale": 2.0,
             "sigma_t": {"type": "rgb", "value": [0.1, 0.45, 0.8]}}


@pytest.mark.parametrize("case", ["path-diffuse", "volpath-absorbing-glass"])
def test_tessellated_icosphere_renders_as_the_analytic_sphere(case, ico_file):
    """Under Mitsuba's own integrators, the tessellated icosphere (exact normals) is the
    analytic sphere within Monte Carlo noise; the comparison tells a 2% larger sphere apart."""
    if case == "path-diffuse":
        bsdf, extra = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}}, {}
        integrator = {"type": "path", "max_depth": 6}
    else:
        bsdf, extra = GLASS, {"interior": ABSORBING}
        integrator = {"type": "volpath", "max_depth": 8}
    ref = passes(studio_scene({"type": "sphere", "bsdf": bsdf, **extra}, integrator), 4, 0)
    ours = passes(studio_scene(tess_obj(ico_file, bsdf, **extra), integrator), 4, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    bigger = passes(studio_scene({"type": "sphere", "radius": 1.02, "bsdf": bsdf, **extra},
                                 integrator), 4, 2000)
    assert np.abs(block_t(bigger, ref)).max() > T_LIMIT
    if case != "path-diffuse":   # the medium is seen: without it the glass is told apart
        clear = passes(studio_scene(tess_obj(ico_file, bsdf), integrator), 4, 3000)
        assert np.abs(block_t(clear, ref)).max() > T_LIMIT


def test_aov_depth_within_the_error_bound(ico_file):
    """Depth (Mitsuba's aov) of the tessellated sphere against the analytic one, ray by ray
    (same sensor, sampler and seed, 1 spp). The mesh lies in the shell R - e <= |x| <= R + e
    (e = max_error: every mesh point is that close to the sphere) and, closed around the
    inner ball, is met before it: a ray at distance p < R - e from the centre meets it
    between the shell's two spheres, so its depth differs from the sphere's by at most
    sqrt((R+e)^2 - p^2) - sqrt(R^2 - p^2) outwards, sqrt(R^2 - p^2) - sqrt((R-e)^2 - p^2)
    inwards, plus float32 rounding of the ray and the hit (4 ulps of the depth). p comes
    from the analytic depth; rays with p >= R - 2e (the outline, where one may miss what the
    other hits) are left out."""
    aov = {"type": "aov", "aovs": "dd:depth"}
    R = 1.0
    ours_scene = studio_scene(tess_obj(ico_file, {"type": "diffuse"}), aov, floor=False)
    e = next(s for s in ours_scene.shapes() if hasattr(s, "tessellation")).tessellation["max_error"]
    ref = np.array(mi.render(studio_scene({"type": "sphere", "bsdf": {"type": "diffuse"}}, aov,
                                          floor=False), spp=1, seed=5))[..., 0]
    ours = np.array(mi.render(ours_scene, spp=1, seed=5))[..., 0]
    c = np.linalg.norm([0, -4, 1.5])
    hit = ref > 0
    t = np.where(hit, ref, 1.0)
    t0 = (c ** 2 - R ** 2 + t ** 2) / (2 * t)        # from t = t0 - sqrt(R^2 - p^2)
    p2 = c ** 2 - t0 ** 2
    inside = hit & (p2 < (R - 2 * e) ** 2)
    assert inside.sum() > 600
    root = lambda r: np.sqrt(np.maximum(r ** 2 - p2, 0.0))   # noqa: E731
    bound = np.maximum(root(R + e) - root(R), root(R) - root(R - e))
    tol = bound + 4 * 2.0 ** -23 * t
    diff = np.abs(ours - ref)
    assert np.all(diff[inside] <= tol[inside]), (diff[inside] / tol[inside]).max()
    # and not loose: facing the camera (p < 0.8 R) the mesh, inside the sphere between its
    # vertices, is met up to more than half of e later
    facing = hit & (p2 < (0.8 * R) ** 2)
    assert (ours - ref)[facing].max() > 0.5 * e


def test_every_integrator_instancing_traverse_and_emitters(ico_file):
    """direct, ptracer, prb, aov and volpath render the tessellated shape; instances of a
    shapegroup holding it appear where placed; mi.traverse reaches its BSDF and vertices; an
    area emitter on it lights like one on the analytic sphere."""
    bsdf = {"type": "diffuse"}
    for integrator in ({"type": "direct"}, {"type": "ptracer", "max_depth": 4},
                       {"type": "prb", "max_depth": 4}, {"type": "aov", "aovs": "nn:sh_normal"}):
        img = np.array(mi.render(studio_scene(tess_obj(ico_file, bsdf), integrator), spp=2))
        assert np.all(np.isfinite(img)) and np.abs(img).max() > 0, integrator
    group = mi.load_dict({
        "type": "scene", "integrator": {"type": "path"},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at([0, -8, 0], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 48, "height": 24, "rfilter": {"type": "box"}}},
        "group": {"type": "shapegroup", "s": tess_obj(ico_file, {
            "type": "diffuse", "reflectance": {"type": "rgb", "value": [0.9, 0.1, 0.1]}})},
        "a": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([-1.6, 0, 0])},
        "b": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([1.6, 0, 0])},
        "env": {"type": "constant"}})
    img = np.array(mi.render(group, spp=8))
    left, mid, right = img[12, 12], img[12, 24], img[12, 36]
    assert left[0] > 3 * left[1] and right[0] > 3 * right[1] and mid[0] == pytest.approx(mid[1])
    # (a reflectance of its own: Mitsuba merges the BSDF with the floor's identical one)
    scene = studio_scene(tess_obj(ico_file, {"type": "diffuse", "reflectance": 0.7}),
                         {"type": "path"})
    params = mi.traverse(scene)
    assert {"obj.vertex_positions", "obj.bsdf.reflectance.value"} <= set(params.keys())
    before = np.array(mi.render(scene, spp=4, seed=1))
    params["obj.bsdf.reflectance.value"] = 0.05
    params.update()
    after = np.array(mi.render(scene, spp=4, seed=1))
    assert after.mean() < before.mean()
    # an area light on the tessellated sphere lights a floor like the analytic one
    light = {"type": "area", "radiance": {"type": "rgb", "value": [2, 2, 2]}}
    lit = lambda obj, seed: passes(mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": 50,
                   "to_world": T().look_at([0, -6, 3], [0, 0, -1], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 48, "height": 32, "rfilter": {"type": "box"}}},
        "s": obj, "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                            "to_world": T().translate([0, 0, -1.5]).scale(4)}}), 4, seed)
    ours = lit(tess_obj(ico_file, {"type": "diffuse"}, emitter=light), 0)
    ref = lit({"type": "sphere", "bsdf": {"type": "diffuse"}, "emitter": light}, 1000)
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT


def test_tessellated_mode_carries_uvs_and_placement():
    """spot's UVs reach the mesh (vertices split at the seams, each with its patches'
    coordinates); to_world places the surface; spherepatch_path renders a scene with a
    tessellated and an exact shape as it renders them apart."""
    spot = mesh_path("spot.obj")
    M = T().translate([3, 0, 0]).scale(2.0)
    scene = mi.load_dict({"type": "scene", "s": {
        "type": "spherepatch", "filename": spot, "mode": "tessellated", "max_error_rel": 1e-3,
        "to_world": M, "bsdf": {"type": "diffuse"}}})
    shape = scene.shapes()[0]
    params = mi.traverse(shape)
    v = np.array(params["vertex_positions"]).reshape(-1, 3)
    uv = np.array(params["vertex_texcoords"]).reshape(-1, 2)
    faces = np.array(params["faces"]).reshape(-1, 3)
    pm = sp.PatchMesh.load(spot)
    ref = pm.tessellate(max_error=1e-3 * diagonal(pm))
    assert len(faces) == len(ref.faces) and len(v) > len(ref.vertices)   # split at seams
    np.testing.assert_allclose(v, (2 * np.asarray(ref.vertices) + [3, 0, 0])[
        _match(v, 2 * np.asarray(ref.vertices) + [3, 0, 0])], atol=1e-5)
    # every corner's uv is its patch's interpolated uv
    t = shape.tessellation
    assert t["triangles"] == len(faces) and t["error_bound"] <= t["max_error"]
    p = tz.tessellate(shape.patch_mesh, max_error=t["max_error"] - 1e-12).plan
    want = np.einsum("tci,tik->tck", p.tri_bary, shape.patch_mesh.prepared.corner_uv[p.tri_face])
    assert np.abs(uv[faces] - want).max() < 1e-6


def _match(a, b):
    """Index into b of the nearest row for every row of a (small meshes)."""
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[1]


def test_mixed_scene_with_spherepatch_path(ico_file):
    red = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.9, 0.05, 0.05]}}
    blue = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.05, 0.05, 0.9]}}
    d = {"type": "scene", "integrator": {"type": "spherepatch_path"},
         "sensor": {"type": "perspective", "fov": 50,
                    "to_world": T().look_at([0, -6, 0], [0, 0, 0], [0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": 48, "height": 24, "rfilter": {"type": "box"}}},
         "red": {"type": "spherepatch", "filename": ico_file, "bsdf": red,
                 "to_world": T().translate([-1.5, 0, 0])},
         "blue": {**tess_obj(ico_file, blue), "to_world": T().translate([1.5, 0, 0])},
         "env": {"type": "constant"}}
    img = np.array(mi.render(mi.load_dict(d), spp=16))
    left, right = img[8:16, 8:16].mean(axis=(0, 1)), img[8:16, 32:40].mean(axis=(0, 1))
    assert left[0] > 3 * left[2] and right[2] > 3 * right[0]
    # only tessellated shapes: spherepatch_path is Mitsuba's path tracer on them
    only = studio_scene(tess_obj(ico_file, red), {"type": "spherepatch_path", "max_depth": 6})
    ref = studio_scene(tess_obj(ico_file, red), {"type": "path", "max_depth": 6})
    assert np.abs(block_t(passes(only, 4, 0, n=8), passes(ref, 4, 500, n=8))).max() < T_LIMIT


@pytest.mark.parametrize("props, match", [
    ({"mode": "smooth"}, "mode must be 'exact' or 'tessellated'"),
    ({"mode": "tessellated"}, "exactly one of max_error.*neither"),
    ({"mode": "tessellated", "max_error": 0.01, "max_error_rel": 0.001}, "both"),
    ({"mode": "tessellated", "max_error": -0.01}, "max_error must be a positive number"),
    ({"mode": "tessellated", "max_error": "lots"},
     'property "max_error" has the wrong type \\(expected float, got string'),
    ({"mode": "tessellated", "max_error_rel": 1.5}, "max_error_rel .* below 1"),
    ({"max_error": 0.01}, "apply only with .*tessellated"),
    # (exact mode takes interior/exterior media since spherepatch_volpath; test_volpath.py)
    ({"inside": {"type": "homogeneous"}}, "medium must be named 'interior' or 'exterior'"),
    ({"mode": "tessellated", "max_error": 1e-3, "to_world": "FAR"}, "max_error asks for .* float32"),
])
def test_bad_tessellation_properties_fail_at_load(props, match, ico_file):
    d = {"type": "spherepatch", "filename": ico_file, "bsdf": {"type": "diffuse"}}
    d.update(props)
    if d.get("to_world") == "FAR":
        d["to_world"] = T().translate([1e6, 0, 0])
    with pytest.raises(Exception, match=match):
        mi.load_dict({"type": "scene", "s": d})


def test_torn_surface_refused_at_load():
    """The teapot with Gouraud normals in tessellated mode at 1e-4: the paper's surface
    (``mend_tears`` false) is refused at load, naming the tear and the remedy; the defaults
    (tears mended) and a crease angle load within the bound."""
    d = {"type": "spherepatch", "filename": mesh_path("teapot.obj"), "normals": "gouraud",
         "mode": "tessellated", "max_error_rel": 1e-4, "bsdf": {"type": "diffuse"}}
    with pytest.raises(Exception, match="max_error_rel: .*cannot be met.*mend_tears=True"):
        mi.load_dict({"type": "scene", "s": dict(d, mend_tears=False)})
    for extra in ({}, {"crease_angle": 30}):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.MeshWarning)
            shape = mi.load_dict({"type": "scene", "s": dict(d, **extra)}).shapes()[0]
        assert shape.tessellation["error_bound"] <= shape.tessellation["max_error"]


def test_xml_and_flip_normals(ico_file):
    """The properties as an XML scene gives them; flip_normals turns the mesh inside out like
    the exact surface (Mitsuba's diffuse BSDF is one-sided: from outside the flipped sphere
    reflects nothing)."""
    xml = f"""<scene version="3.0.0">
        <integrator type="path"><integer name="max_depth" value="3"/></integrator>
        <sensor type="perspective"><float name="fov" value="30"/>
            <transform name="to_world"><lookat origin="0,-5,0" target="0,0,0" up="0,0,1"/></transform>
            <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>
                <rfilter type="box"/></film></sensor>
        <shape type="spherepatch" id="ball">
            <string name="filename" value="{ico_file}"/>
            <string name="mode" value="tessellated"/>
            <float name="max_error_rel" value="1e-3"/>
            <boolean name="flip_normals" value="$flip"/>
            <bsdf type="diffuse"/>
        </shape>
        <emitter type="constant"/>
    </scene>"""
    centre = (slice(12, 20), slice(12, 20))
    front = np.array(mi.render(mi.load_string(xml, flip="false"), spp=8))
    back = np.array(mi.render(mi.load_string(xml, flip="true"), spp=8))
    assert front[centre].mean() > 0.3 and back[centre].max() < 1e-6
