"""The native exact-mode shape (sphere_patch/native): Mitsuba's own ray tracer, integrators,
instancing and loaders against references we did not make (the analytic sphere, a fine
tessellation, the Dr.Jit kernel in float64)."""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

import sphere_patch as sp
from sphere_patch import native
from sphere_patch.mitsuba.native_records import PATCH_WIDTH, PRISM_WIDTH

from conftest import mesh_path
from helpers import T_LIMIT, block_t, passes, studio_scene

CORPUS = __import__("os").path.join(__import__("os").path.dirname(__file__), "..", "data",
                                    "corpus")


@pytest.fixture(autouse=True)
def _variant():
    mi.set_variant("llvm_ad_rgb")


def _rays(o, d):
    return mi.Ray3f(mi.Point3f(np.asarray(o, np.float32).T),
                    mi.Vector3f(np.asarray(d, np.float32).T))


def _sphere_rays(n, seed, radius=3.0, spread=0.9):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = radius * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-spread, spread, size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _hits(scene, o, d):
    si = scene.ray_intersect(_rays(o, d))
    t = np.array(si.t)
    return t, np.array(si.p).T, np.array(si.n).T, np.array(si.sh_frame.n).T, si


def test_the_exact_shape_is_native_and_mitsubas_path_sees_it(ico_file):
    scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": ico_file}})
    shape = scene.shapes()[0]
    assert "SpherePatchNative" in str(shape)
    assert not shape.is_mesh()


def test_icosphere_with_radial_normals_traces_as_the_analytic_sphere(ico_file):
    """Every ray that meets the unit sphere meets the surface (no pinhole in 2^17), on the
    sphere to float32 rounding, with the sphere's normal; no ray that misses it hits."""
    scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": ico_file}})
    o, d = _sphere_rays(1 << 17, seed=1)
    t, p, n, _, _ = _hits(scene, o, d)
    b = (o * d).sum(1)
    disc = b * b - ((o * o).sum(1) - 1.0)
    # rays within float32 rounding of tangency may go either way
    sure_hit, sure_miss = disc > 1e-5, disc < -1e-5
    hit = np.isfinite(t)
    assert hit[sure_hit].all() and not hit[sure_miss].any()
    m = hit & sure_hit
    eps = np.finfo(np.float32).eps
    assert np.abs(np.linalg.norm(p[m], axis=1) - 1.0).max() < 4 * eps
    assert (1.0 - (n[m] * p[m]).sum(1)).max() < 1e-5
    t_true = -b - np.sqrt(np.maximum(disc, 0.0))
    assert np.median(np.abs(t[m] - t_true[m])) < 8 * eps * 3.0


def _corpus_files():
    import glob
    import os

    return sorted(os.path.basename(f) for f in glob.glob(f"{CORPUS}/*") if not f.endswith(".md"))


@pytest.mark.parametrize("name", _corpus_files())
def test_native_hits_are_the_drjit_kernels_hits(name):
    """The native shape and ``PatchMesh.intersect`` (the Dr.Jit kernel, float64) trace one
    surface: on rays through the mesh's box, the same rays hit, at the same points to a
    bound derived from float32 (the ray's own rounding, ~1e-6 of the scene's size, amplified
    by grazing), except on rays that graze within that bound."""
    path = f"{CORPUS}/{name}"
    scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": path}})
    pm = sp.PatchMesh.load(path)
    lo, hi = pm.vertices.min(0), pm.vertices.max(0)
    c, size = 0.5 * (lo + hi), np.linalg.norm(hi - lo)
    rng = np.random.default_rng(7)
    n = 20000
    o = rng.normal(size=(n, 3))
    o = c + size * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = c + rng.uniform(-0.5, 0.5, size=(n, 3)) * (hi - lo) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # the reference traces the float32 rays the native shape saw
    o32, d32 = o.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)
    ref = pm.intersect(o32, d32)
    t, p, ng, _, _ = _hits(scene, o, d)
    hit, ref_hit = np.isfinite(t), np.isfinite(ref.t)
    both = hit & ref_hit
    cos = np.abs((ref.normal * d32).sum(1))
    close = np.linalg.norm(p[both] - ref.point[both], axis=1)
    bound = 1e-5 * size / np.maximum(cos[both], 1e-3)
    assert np.mean(close <= bound) > 0.999, np.sort(close / bound)[-10:]
    differ = hit != ref_hit
    # where they disagree the ray grazes the surface the other one found
    graze = np.where(ref_hit, cos, 0.0)
    assert differ.sum() <= max(3, 2e-4 * n), (differ.sum(), graze[differ & ref_hit])


def _compare(native_obj, tess_obj, integrator, spp=16, **kw):
    a = passes(studio_scene(native_obj, integrator, **kw), spp)
    b = passes(studio_scene(tess_obj, integrator, **kw), spp, seed0=100)
    tt = block_t(a, b)
    assert np.isfinite(a).all()
    assert np.abs(tt).max() < T_LIMIT, np.abs(tt).max()
    return a, b


@pytest.mark.parametrize("integrator", [
    {"type": "path", "max_depth": 5}, {"type": "direct"}, {"type": "volpath", "max_depth": 5},
    {"type": "volpathmis", "max_depth": 5}, {"type": "prb", "max_depth": 5},
    {"type": "ptracer", "max_depth": 5}])
def test_mitsubas_integrators_render_it_as_its_fine_tessellation(integrator, ico_file):
    exact = {"type": "spherepatch", "filename": ico_file, "bsdf": {"type": "roughplastic"}}
    tess = dict(exact, mode="tessellated", max_error_rel=1e-4)
    _compare(exact, tess, integrator)


def test_volpath_renders_its_media_as_the_analytic_spheres(ico_file):
    """A glass icosphere filled with a scattering medium (its ``interior``) under Mitsuba's
    volpath, against the analytic sphere with the same BSDF and medium; the same sphere with
    a medium 40% thinner is told apart."""
    def obj(kind, sigma_t):
        medium = {"type": "homogeneous", "sigma_t": sigma_t, "albedo": 0.6}
        d = {"type": kind, "bsdf": {"type": "dielectric"}, "interior": medium}
        if kind == "spherepatch":
            d["filename"] = ico_file
        return d

    integrator = {"type": "volpath", "max_depth": 12}
    a, b = _compare(obj("spherepatch", 1.5), obj("sphere", 1.5), integrator)
    thin = passes(studio_scene(obj("sphere", 0.9), integrator), 16, seed0=200)
    assert np.abs(block_t(a, thin)).max() > T_LIMIT


def test_aov_depth_and_normals_match_the_analytic_sphere(ico_file):
    aov = {"type": "aov", "aovs": "dd:depth,nn:geo_normal,sh:sh_normal"}
    exact = {"type": "spherepatch", "filename": ico_file}
    a = np.array(mi.render(studio_scene(exact, aov, floor=False), spp=4))
    b = np.array(mi.render(studio_scene({"type": "sphere"}, aov, floor=False), spp=4))
    # depth, geometric and shading normal equal away from the silhouette (box filter)
    inner = (a[..., 3] > 0) & (b[..., 3] > 0)
    inner &= np.abs(a[..., 3] - b[..., 3]) < 0.05
    assert inner.sum() > 0.2 * inner.size
    assert np.abs(a[inner] - b[inner]).max() < 2e-3


def test_vertex_shading_is_the_blended_corner_normal(tmp_path):
    """shading="vertex": the shading normal at a hit is the corner normals blended by its
    barycentrics (read back from Mitsuba's mesh convention u, v = b2, b3), the geometric
    normal the surface's own; on an icosphere with tilted normals the two differ."""
    import trimesh

    from conftest import icosphere

    v, f, n = icosphere(2)
    rng = np.random.default_rng(5)
    n = n + 0.15 * rng.normal(size=n.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    path = str(tmp_path / "tilted.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    pm = sp.PatchMesh.load(path)
    for shading in ("vertex", "true"):
        scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": path,
                                                     "shading": shading}})
        o, d = _sphere_rays(4000, seed=2, spread=0.5)
        t, _, ng, ns, si = _hits(scene, o, d)
        hit = np.isfinite(t)
        face = np.array(si.prim_index)[hit]
        u, w = np.array(si.uv)[:, hit]
        b = np.stack([1.0 - u - w, u, w], axis=1)
        blend = np.einsum("hc,hck->hk", b, pm.normals[pm.faces[face]])
        blend /= np.linalg.norm(blend, axis=1, keepdims=True)
        err = np.linalg.norm(ns[hit] - blend, axis=1)
        if shading == "vertex":
            assert err.max() < 1e-4
            assert np.median(np.linalg.norm(ng[hit] - ns[hit], axis=1)) > 0.02
        else:
            assert np.median(err) > 0.02 and np.abs(ng[hit] - ns[hit]).max() < 1e-6


def test_a_users_own_python_integrator_sees_it(ico_file):
    """An integrator written in Python with scene.ray_intersect and scene.ray_test."""

    class Coverage(mi.SamplingIntegrator):
        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(mi.Ray3f(ray))
            shadow = scene.ray_test(si.spawn_ray(mi.Vector3f(0, 0, 1)), si.is_valid())
            value = dr.select(si.is_valid(), dr.select(shadow, 0.5, 1.0), 0.0)
            return mi.Spectrum(value), si.is_valid(), []

    mi.register_integrator("sp_coverage", lambda props: Coverage(props))
    a = np.array(mi.render(studio_scene({"type": "spherepatch", "filename": ico_file},
                                        {"type": "sp_coverage"}, floor=False), spp=16))
    b = np.array(mi.render(studio_scene({"type": "sphere"}, {"type": "sp_coverage"},
                                        floor=False), spp=16))
    # the same coverage and self-shadowing, but for silhouette pixels
    assert np.mean(np.abs(a - b) > 0.1) < 0.02
    assert (a[..., 0] == 0.5).sum() > 100


def test_instances_of_a_shapegroup(ico_file):
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "group": {"type": "shapegroup", "s": {"type": "spherepatch", "filename": ico_file}},
        "a": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([-3, 0, 0])},
        "b": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([3, 0, 0]).scale(0.5)}})
    o = np.array([[-3, 0, 5], [3, 0, 5], [3.8, 0, 5]], float)
    d = np.array([[0, 0, -1]] * 3, float)
    t = np.array(scene.ray_intersect(_rays(o, d)).t)
    assert np.allclose(t[:2], [4.0, 4.5], atol=1e-5) and np.isinf(t[2])


@pytest.mark.parametrize("shared", ["nested", "referenced"])
def test_scene_optimisation_keeps_every_shape(shared, ico_file):
    """``mi.load_dict``'s default optimisation merges meshes that share a BSDF; the smooth
    surfaces are shapes of their own and must all survive."""
    T = mi.ScalarTransform4f
    d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"}}
    for k in range(3):
        bsdf = {"type": "ref", "id": "mat"} if shared == "referenced" else {"type": "diffuse"}
        d[f"s{k}"] = {"type": "spherepatch", "filename": ico_file, "bsdf": bsdf,
                      "to_world": T().translate([3.0 * k, 0, 0])}
    d["floor"] = {"type": "rectangle", "bsdf": {"type": "diffuse"}}
    scene = mi.load_dict(d)
    o = np.array([[3.0 * k, 0, 5] for k in range(3)], float)
    t = np.array(scene.ray_intersect(_rays(o, [[0, 0, -1]] * 3)).t)
    assert np.allclose(t, 4.0, atol=1e-5)
    assert sum("SpherePatchNative" in str(s) for s in scene.shapes()) == 3


def test_scalar_variant_traces_it(ico_file):
    mi.set_variant("scalar_rgb")
    try:
        scene = mi.load_dict({"type": "scene",
                              "s": {"type": "spherepatch", "filename": ico_file}})
        si = scene.ray_intersect(mi.Ray3f([0.3, 0.2, 5.0], [0, 0, -1]))
        assert si.is_valid()
        assert abs(dr.norm(si.p) - 1.0) < 1e-6
        assert abs(si.t - (5.0 - np.sqrt(1 - 0.13))) < 1e-5
    finally:
        mi.set_variant("llvm_ad_rgb")


def test_what_the_native_shape_cannot_serve_takes_the_drjit_route(ico_file):
    """method="smooth" and area emitters stay on the Dr.Jit route, which Mitsuba's
    integrators refuse by name (never a picture without them)."""
    from sphere_patch.errors import SceneError

    for extra in ({"method": "smooth"},
                  {"emitter": {"type": "area", "radiance": 1.0}}):
        with pytest.raises(SceneError, match="spherepatch_path"):
            mi.render(studio_scene(dict({"type": "spherepatch", "filename": ico_file}, **extra),
                                   {"type": "path"}), spp=1)


def test_a_stale_library_is_refused_naming_both_builds(monkeypatch):
    native.load.cache_clear()
    monkeypatch.setattr(native, "expected_build_info", lambda: "mitsuba 0.0 | other")
    try:
        with pytest.raises(native.NativeError, match=r"built for \[mitsuba .*\].*has \[mitsuba 0\.0"):
            native.load()
    finally:
        native.load.cache_clear()


def test_record_widths_match_the_plugin():
    text = (native.HERE / "src" / "surface.h").read_text()
    assert f"PatchWidth = {PATCH_WIDTH}" in text
    assert f"PrismWidth = {PRISM_WIDTH}" in (native.HERE / "src" / "intersect.h").read_text()


#: A known defect, kept visible (strict: the test fails once it is fixed, so the mark goes):
#: on thingi68254.stl's surface at the defaults (32 torn patches mended: split corners,
#: sharp edges next to its needles and zero-area faces) the native shape misses 1 of these
#: 4,000 transversal probe rays that the exact trace meets; on the paper's surface it missed
#: none of them.
PINHOLE_KNOWN = {"thingi68254.stl": "1 own transversal pinhole in 4,000 on the mended surface"}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=PINHOLE_KNOWN[n]))
    if n in PINHOLE_KNOWN else n for n in _corpus_files()])
def test_no_transversal_pinholes_on_the_corpus(name):
    """scripts/pinholes_native.py's probe, 4000 rays a mesh at the defaults (vertices, edge
    points, interior points, points just inside): no transversal pinhole of the native shape's
    own (a miss or a hit past the target that the exact float64 trace of the same float32 ray
    does not also have), and no false hit among 1000 rays aimed just off the surface. Before
    the edge tolerance was the Dr.Jit kernel's (1e-7 instead of 1e-5), avocado.obj had 38 of
    20,000 at its convex creases."""
    import sys

    sys.path.insert(0, __import__("os").path.join(__import__("os").path.dirname(__file__),
                                                 "..", "scripts"))
    from pinholes_native import probe

    r = probe(f"{CORPUS}/{name}", 4000)
    assert r["own"][0] == 0, r
    assert r["false"] == 0, r


@pytest.mark.parametrize("offset", [0.0, 1e3, 1e5])
def test_far_from_the_origin_nothing_slips(offset, tmp_path):
    """The icosphere moved ``offset`` away: every float32 ray that the exact float64 trace of
    the same ray sees meeting the unit sphere clearly is a hit, on the sphere within what
    float32 positions there hold, and none that clearly misses is. "Clearly": the file's
    vertices are float32 (PLY), rounded by up to delta = sqrt(3)/2 float32 spacings at the
    offset, which moves the surface by about that much: a ray passing the centre at r meets
    it for sure where 1 - r^2 > 8 delta (and 1e-3 at the origin)."""
    from conftest import icosphere

    import trimesh

    v, f, n = icosphere(3)
    path = str(tmp_path / "far.ply")
    trimesh.Trimesh(v + offset, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": path}})
    o, d = _sphere_rays(1 << 15, seed=4)
    o32 = (o + offset).astype(np.float32)
    d32 = d.astype(np.float32)
    d32 /= np.linalg.norm(d32, axis=1, keepdims=True)
    t = np.array(scene.ray_intersect(_rays(o32, d32)).t)
    oc = o32.astype(np.float64) - offset
    dd = d32.astype(np.float64)
    b = (oc * dd).sum(1)
    disc = b * b - ((oc * oc).sum(1) - 1.0)
    delta = 0.5 * np.sqrt(3.0) * float(np.spacing(np.float32(offset + 1.0)))
    margin = max(1e-3, 8.0 * delta)
    hit = np.isfinite(t)
    assert hit[disc > margin].all(), (offset, np.count_nonzero(~hit[disc > margin]))
    assert not hit[disc < -margin].any()
    m = hit & (disc > margin)
    t_exact = -b[m] - np.sqrt(disc[m])
    # the surface moved by delta, seen along a ray at |cos| >= sqrt(margin) / 1
    assert np.abs(t[m] - t_exact).max() < 2.0 * delta / np.sqrt(margin) + 1e-5


def test_white_furnace_is_one(ico_file):
    """A white diffuse closed surface under a uniform unit sky reflects exactly 1 wherever it
    is seen; a ray that slipped into the inside, or met its own surface again where it left,
    would lose energy (Mitsuba's diffuse BSDF is one-sided). spot (non-convex: light bounces
    between its parts) and the icosphere."""
    T = mi.ScalarTransform4f
    for path, at in ((ico_file, [0, -4, 1.5]), (mesh_path("spot.obj"), [2.5, -3.0, 2.0])):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "path", "max_depth": 64, "rr_depth": 64},
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": T().look_at(at, [0, 0, 0.3], [0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 48, "height": 36,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": 64}},
            "s": {"type": "spherepatch", "filename": path,
                  "bsdf": {"type": "diffuse", "reflectance": 1.0}},
            "sky": {"type": "constant", "radiance": 1.0}})
        img = np.array(mi.render(scene))
        assert np.isfinite(img).all()
        # (not 1 in every pixel: path's emitter sampling is not a zero-variance estimator
        # here; Mitsuba's own mesh of the same surface gives a mean of 1.0003 and a minimum
        # of 0.92 in this scene, the native shape 1.0004 and 0.92)
        assert abs(img.mean() - 1.0) < 2e-3, (path, img.mean(), img.min())


@pytest.mark.parametrize("integrator", [
    {"type": "depth"}, {"type": "moment", "nested": {"type": "path", "max_depth": 4}}])
def test_wrapping_integrators_see_it_as_the_analytic_sphere(integrator, ico_file):
    """depth (first-hit distance) and moment (a nested path's first two moments) on the
    icosphere, against the analytic sphere, per pixel away from the silhouette (depth) and
    per block within noise (moment)."""
    native = {"type": "spherepatch", "filename": ico_file}
    if integrator["type"] == "depth":
        a = np.array(mi.render(studio_scene(native, integrator, floor=False), spp=4))
        b = np.array(mi.render(studio_scene({"type": "sphere"}, integrator, floor=False), spp=4))
        inner = (a[..., 0] > 0) & (np.abs(a[..., 0] - b[..., 0]) < 0.05)
        assert inner.sum() > 0.2 * inner[..., None].size // 1
        assert np.abs(a[inner] - b[inner]).max() < 2e-3
    else:
        _compare(native, {"type": "sphere"}, integrator, spp=8)


def test_stokes_in_a_polarized_variant(ico_file):
    """stokes (the Stokes vector of a nested path) in llvm_ad_mono_polarized, glass icosphere
    against the analytic glass sphere, per block within noise for every channel."""
    mi.set_variant("llvm_ad_mono_polarized")
    try:
        integ = {"type": "stokes", "nested": {"type": "path", "max_depth": 6}}
        bsdf = {"type": "dielectric"}
        _compare({"type": "spherepatch", "filename": ico_file, "bsdf": bsdf},
                 {"type": "sphere", "bsdf": bsdf}, integ, spp=8)
    finally:
        mi.set_variant("llvm_ad_rgb")


def test_prb_gradients_of_the_bsdf_match_finite_differences(ico_file):
    """prb's reverse-mode gradient of the mean image with respect to the icosphere's diffuse
    reflectance, against a central finite difference of renders with the same seed (the
    image is linear-ish in it, so the difference is exact up to noise); a 20 % scale error
    or a wrong sign fails."""
    scene = studio_scene({"type": "spherepatch", "filename": ico_file,
                          "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                      "value": [0.5, 0.5, 0.5]}}},
                         {"type": "prb", "max_depth": 4})
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("bsdf.reflectance.value")
               and k.startswith("obj"))
    x = mi.Color3f(params[key])
    dr.enable_grad(x)
    params[key] = x
    params.update()
    img = mi.render(scene, params, spp=64, seed=3)
    dr.backward(dr.mean(img, axis=None))
    grad = float(np.sum(np.array(dr.grad(x))))      # all three channels moved together below
    h = 0.05
    vals = []
    for s in (+h, -h):
        params[key] = mi.Color3f(0.5 + s)
        params.update()
        vals.append(float(np.mean(np.array(mi.render(scene, params, spp=64, seed=3)))))
    fd = (vals[0] - vals[1]) / (2 * h)
    assert fd > 0 and abs(grad - fd) < 0.1 * fd, (grad, fd)


def test_an_integrators_shading_that_native_shapes_would_ignore_is_refused(ico_file):
    """spherepatch_path's shading="vertex" acts on Dr.Jit-route shapes only; with native ones
    it would be ignored (a true-normal picture): refused, naming the shape's property."""
    from sphere_patch.errors import SceneError

    scene = studio_scene({"type": "spherepatch", "filename": ico_file},
                         {"type": "spherepatch_path", "shading": "vertex"})
    with pytest.raises(SceneError, match='shading.*<string name="shading" value="vertex"/>'):
        mi.render(scene, spp=1)
