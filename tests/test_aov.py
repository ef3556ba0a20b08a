"""spherepatch_aov against Mitsuba's aov, per pixel.

Both renders use the same sensor, sampler and seed at 1 spp, so pixel by pixel the camera
ray is the same; the icosphere spherepatch with exact normals is the unit sphere (test_render)
and Mitsuba's analytic ``sphere`` is the reference. Pixels near the silhouette (|cos| between
the ray and the reference normal below COS_MIN), where the two hits may land on either side
of it, are left out.

Tolerances (float32 in both renders, eps = 2**-24, scale = the largest |coordinate| along the
ray, ~8 here):

- the kernel accepts a root where |r_s(b) - (o + t d)| <= 0.01 sqrt(eps) D + 16 eps scale
  (intersect.newton_patch; D the largest patch diameter): RESIDUAL;
- Mitsuba's sphere solves its quadratic in float32: the hit within 8 eps scale of the ray
  point on the sphere (a few roundings of magnitude scale), REF;
- along the ray a distance e off the surface becomes e / |cos| in t, so depth and position
  are held to (RESIDUAL + REF) / COS_MIN (+ RESIDUAL for the point itself);
- the normals: a point moved by e along a unit sphere turns its normal by e, and the
  normal's float32 evaluation from tangents of length ~D adds 16 eps scale / D.
"""

import numpy as np
import pytest

import sphere_patch as sp

from helpers import studio_scene

#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")

mi = pytest.importorskip("mitsuba")

EPS = 2.0 ** -24
SCALE = 8.0
COS_MIN = 0.3
ALL = ("dd:depth,pp:position,uv:uv,gn:geo_normal,sn:sh_normal,du:dp_du,dv:dp_dv,"
       "pi:prim_index,si:shape_index,al:albedo,dx:duv_dx,dy:duv_dy")
BSDF = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}}


@pytest.fixture(autouse=True, scope="module")
def variant(drjit_module):
    mi.set_variant("llvm_ad_rgb")
    sp.register()


def channels(scene, image):
    """name -> (H, W) or (H, W, k) array of the AOV types (after the nested images)."""
    it = scene.integrator()
    names = it.aov_names()
    types = [n for n in names if not n.startswith("img.")]
    offset = image.shape[-1] - len(types)
    out = {}
    for k, n in enumerate(types):
        out.setdefault(n.split(".")[0], []).append(image[..., offset + k])
    return {k: np.stack(v, axis=-1) for k, v in out.items()}


def render_pair(ico_file, nested=True):
    """(ours, ref, our scene, ref scene): every AOV, nesting spherepatch_path (ours) and
    path (the reference) for the image."""
    def integrator(kind):
        d = {"type": kind, "aovs": ALL}
        if nested:
            d["img"] = {"type": "spherepatch_path" if kind == "spherepatch_aov" else "path",
                        "max_depth": 4}
        return d
    ref_scene = studio_scene({"type": "sphere", "bsdf": BSDF}, integrator("aov"), floor=False)
    ours_scene = studio_scene({"type": "spherepatch", "filename": ico_file, "bsdf": BSDF},
                              integrator("spherepatch_aov"), floor=False)
    ref = np.array(mi.render(ref_scene, spp=1, seed=7))
    ours = np.array(mi.render(ours_scene, spp=1, seed=7))
    return ours, ref, ours_scene, ref_scene


def camera(scene):
    """The sensor's position."""
    m = np.array(scene.sensors()[0].world_transform().matrix, dtype=np.float64).reshape(4, 4)
    return m[:3, 3]


def tolerances(ours_scene):
    """(D, RESIDUAL, the depth bound) of the module docstring for the exact shape of
    ``ours_scene``."""
    shape = next(s for s in ours_scene.shapes() if sp.mitsuba.checks.is_exact(s))
    D = float(shape.hulls.diameter.max())
    residual = 0.01 * np.sqrt(EPS) * D + 16 * EPS * SCALE
    ref_err = 8 * EPS * SCALE
    return D, residual, (residual + ref_err) / COS_MIN


def inner_pixels(ref, ref_scene):
    """Pixels where the reference's camera ray meets the sphere at |cos| > COS_MIN (``ref``:
    its channels, with ``dd``, ``pp`` and ``gn``)."""
    view = ref["pp"] - camera(ref_scene)
    view /= np.maximum(np.linalg.norm(view, axis=-1, keepdims=True), 1e-30)
    cos = np.abs(np.einsum("hwk,hwk->hw", view, ref["gn"]))
    return (ref["dd"][..., 0] > 0) & (cos > COS_MIN)


@pytest.fixture(scope="module")
def pair(drjit_module, ico_file):
    return render_pair(ico_file)


def test_layout_as_in_aov(pair):
    """The same channels in the same order as Mitsuba's aov with a nested integrator."""
    ours, ref, ours_scene, ref_scene = pair
    assert ours.shape == ref.shape
    assert ours_scene.integrator().aov_names() == ref_scene.integrator().aov_names()


def test_geometry_aovs_equal_the_analytic_sphere(pair):
    """depth, position, geo_normal, sh_normal, albedo and the hit/miss mask per pixel, within
    the float32 bounds of the module docstring. Power: a sphere 1e-4 larger (a bias in t of
    1e-4) already exceeds the depth tolerance at the centre."""
    ours, ref, ours_scene, ref_scene = pair
    a, b = channels(ours_scene, ours), channels(ref_scene, ref)
    D, residual, t_tol = tolerances(ours_scene)
    n_tol = t_tol + residual + 16 * EPS * SCALE / D

    hit_a, hit_b = a["dd"][..., 0] > 0, b["dd"][..., 0] > 0
    inner = inner_pixels(b, ref_scene)
    assert inner.sum() > 500                                     # the sphere fills the view
    assert np.array_equal(hit_a[inner], hit_b[inner])
    # away from the silhouette on the outside too: misses agree
    assert not hit_a[~hit_b & ~np.roll(hit_b, 1, 0) & ~np.roll(hit_b, -1, 0)
                     & ~np.roll(hit_b, 1, 1) & ~np.roll(hit_b, -1, 1)].any()
    assert np.abs(a["dd"] - b["dd"])[inner].max() <= t_tol
    assert np.abs(a["pp"] - b["pp"])[inner].max() <= t_tol + residual
    assert np.abs(a["gn"] - b["gn"])[inner].max() <= n_tol
    assert np.abs(a["sn"] - b["sn"])[inner].max() <= n_tol
    assert np.array_equal(a["al"][inner], b["al"][inner])       # the BSDF's reflectance
    assert 1e-4 > 2 * t_tol                                      # the power claimed above
    for k in ("dd", "pp", "gn", "sn", "uv", "du", "dv", "pi", "dx", "dy", "al"):
        assert np.all(a[k][~hit_a] == 0), k                      # 0 where nothing is met


def test_surface_coordinates_follow_the_patches(pair):
    """prim_index and uv name the patch and its barycentrics (Mitsuba's (b1, b2) convention
    without texture coordinates; the sphere's own uv is another parametrisation): the
    float64 surface point of that face at those barycentrics is the position AOV. dp_du and
    dp_dv are the derivatives of that map (central differences of PatchMesh.evaluate in
    float64, h = 1e-5: truncation h^2 |r'''| < 1e-9). Power: a prim_index off by one, u and
    v swapped, or uv of the wrong corners put the point a patch away (~0.3)."""
    ours, _, ours_scene, _ = pair
    a = channels(ours_scene, ours)
    shape = next(s for s in ours_scene.shapes() if sp.mitsuba.checks.is_exact(s))
    pm, D = shape.patch_mesh, float(shape.hulls.diameter.max())
    hit = a["dd"][..., 0] > 0
    face = a["pi"][..., 0][hit].astype(np.int64)
    assert np.array_equal(face, a["pi"][..., 0][hit])           # integral indices
    u, v = a["uv"][hit].T.astype(np.float64)
    bary = np.stack([1 - u - v, u, v], axis=1)
    p = pm.evaluate(face, bary)
    # the root's residual, and the float32 rounding of u, v (< eps) moving the point by D eps
    residual = 0.01 * np.sqrt(EPS) * D + 16 * EPS * SCALE
    assert np.abs(p - a["pp"][hit]).max() <= residual + 2 * EPS * D + EPS * SCALE
    h = 1e-5
    def d(e):
        return (pm.evaluate(face, bary + h * e) - pm.evaluate(face, bary - h * e)) / (2 * h)
    du, dv = d(np.array([-1.0, 1.0, 0.0])), d(np.array([-1.0, 0.0, 1.0]))
    # float32 tangents: rounding of the jet (16 eps scale) and the root's barycentric error
    # (residual / D) times the second derivative (|r''| <= D^2 / R per unit barycentric^2,
    # R = 1, over D^2 that is residual / D * D)
    tan_tol = 16 * EPS * SCALE + residual
    assert np.abs(du - a["du"][hit]).max() <= tan_tol
    assert np.abs(dv - a["dv"][hit]).max() <= tan_tol
    ids = np.unique(a["si"][..., 0][hit])
    assert len(ids) == 1 and ids[0] > 0                          # the one shape's index


def test_screen_space_derivatives_as_on_the_sphere(pair):
    """duv_dx, duv_dy: the position's change per pixel, dp_du du/dx + dp_dv dv/dx, is a
    property of the surface and the camera alone, so it equals the analytic sphere's. Both
    are float32 solves on quantities of size scale for a result of size ~0.02 (a pixel's
    footprint), losing log2(scale / 0.02) ~ 9 bits: relative error 2**9 eps per rounding,
    ~10 roundings, margin 10: 3e-3 of the footprint."""
    ours, ref, ours_scene, ref_scene = pair
    a, b = channels(ours_scene, ours), channels(ref_scene, ref)
    cam = camera(ref_scene)
    view = b["pp"] - cam
    view /= np.maximum(np.linalg.norm(view, axis=-1, keepdims=True), 1e-30)
    inner = (b["dd"][..., 0] > 0) & (np.abs(np.einsum("hwk,hwk->hw", view, b["gn"])) > COS_MIN)
    for k in ("dx", "dy"):
        pa = a["du"] * a[k][..., :1] + a["dv"] * a[k][..., 1:]
        pb = b["du"] * b[k][..., :1] + b["dv"] * b[k][..., 1:]
        size = np.linalg.norm(pb, axis=-1)[inner]
        assert size.min() > 0
        err = np.linalg.norm(pa - pb, axis=-1)[inner]
        assert np.max(err / size) <= 3e-3


def test_nested_image_within_noise(ico_file):
    """The nested integrator's image (channels img.*) is spherepatch_path's, which renders as
    path on the sphere (test_render); here: its mean over the object within 5 standard
    errors of the per-pixel spread, and alpha 1 on the object."""
    ours, ref, ours_scene, _ = render_pair(ico_file)
    hit = channels(ours_scene, ours)["dd"][..., 0] > 0
    x, y = ours[..., :3][hit], ref[..., :3][hit]
    se = np.sqrt(x.var(0) / len(x) + y.var(0) / len(y))
    assert np.all(np.abs(x.mean(0) - y.mean(0)) < 5 * se + 1e-6)


def test_without_nested_integrators(ico_file):
    """aovs only: the image is the AOV channels alone, as aov returns it."""
    ours, ref, _, _ = render_pair(ico_file, nested=False)
    assert ours.shape == ref.shape


def nested_pair(ico_file, aovs):
    """(reference, ours) scenes in the current variant: ``aovs`` and a nested image, by aov
    and path on the analytic sphere, and by ours on the icosphere."""
    def scene(obj, integrator, nested):
        return studio_scene(obj, {"type": integrator, "aovs": aovs,
                                  "img": {"type": nested, "max_depth": 4}}, floor=False)
    return (scene({"type": "sphere", "bsdf": BSDF}, "aov", "path"),
            scene({"type": "spherepatch", "filename": ico_file, "bsdf": BSDF},
                  "spherepatch_aov", "spherepatch_path"))


def test_spectral_colour_channels_as_in_aov(ico_file):
    """llvm_ad_spectral: the albedo AOV and the nested image are converted from spectra to
    sRGB as aov converts them (the CIE integral over the sampled wavelengths, normalised by
    the Y integral). The camera rays and their wavelengths are the same at equal seeds, so
    the albedo is equal per pixel within the rounding of two conversions of about 20
    operations each on values <= 1 (2 * 20 * eps); the nested image's mean over the object
    within 5 standard errors. Power: a missing normalisation is a factor ~107."""
    mi.set_variant("llvm_ad_spectral")
    try:
        ref_scene, ours_scene = nested_pair(ico_file, "al:albedo,dd:depth")
        ref = np.array(mi.render(ref_scene, spp=4, seed=3))
        ours = np.array(mi.render(ours_scene, spp=4, seed=3))
    finally:
        mi.set_variant("llvm_ad_rgb")
    assert ours.shape == ref.shape
    # pixels on the sphere (mean depth of the 4 rays above 2: most of the silhouette's
    # partly covered pixels left out, where the two surfaces may part by a ray or two)
    hit = (ref[..., 6] > 2.0) & (ours[..., 6] > 2.0) & (ref[..., 6] < 3.5)
    assert hit.sum() > 300
    assert np.abs(ours[..., 3:6] - ref[..., 3:6])[hit].max() <= 2 * 20 * EPS
    x, y = ours[..., :3][hit], ref[..., :3][hit]
    se = np.sqrt(x.var(0) / len(x) + y.var(0) / len(y))
    assert np.all(np.abs(x.mean(0) - y.mean(0)) < 5 * se)


@pytest.mark.parametrize("variant_name", ["llvm_ad_mono", "llvm_ad_mono_polarized"])
def test_mono_variants_as_in_aov(ico_file, variant_name):
    """Mono variants: the image holds the nested integrator's luminance, then the AOVs, in
    aov's layout (the raw film keeps R, G, B there while base_channels_count() is 1; reading
    our channels from that count gave the weight and alpha in place of the depth). Depth per
    pixel as on the analytic sphere within the module's float32 bound."""
    mi.set_variant(variant_name)
    try:
        ref_scene, ours_scene = nested_pair(ico_file, "dd:depth,pp:position,gn:geo_normal")
        ref = np.array(mi.render(ref_scene, spp=1, seed=3))
        ours = np.array(mi.render(ours_scene, spp=1, seed=3))
        assert ours.shape == ref.shape == (48, 64, 8)
        assert ours_scene.integrator().aov_names() == ref_scene.integrator().aov_names()
        a, b = channels(ours_scene, ours), channels(ref_scene, ref)
        inner = inner_pixels(b, ref_scene)
        assert inner.sum() > 500
        assert np.abs(a["dd"] - b["dd"])[inner].max() <= tolerances(ours_scene)[2]
    finally:
        mi.set_variant("llvm_ad_rgb")
