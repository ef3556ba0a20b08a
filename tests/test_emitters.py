"""Area emitters on exact-mode spherepatch shapes (issue 17).

An icosphere with exact normals is a sphere exactly (test_render), so an emitting icosphere
``spherepatch`` must light a scene as Mitsuba's emitting ``sphere`` of the same radius and
radiance does. The coarsest icosphere (20 faces) is used: there the curved patches' area
element departs most from the flat triangles' (the sphere's area is 1/0.76 times the
icosahedron's), so a sampler that used the flat element is told apart. Images are compared
per block of pixels against the pass-to-pass standard error (helpers.block_t)."""

import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.mitsuba import emission

from conftest import icosphere_ply
from helpers import T_LIMIT, block_t, passes

mi = pytest.importorskip("mitsuba")
dr = pytest.importorskip("drjit")

#: The emitting sphere: centre, radius, radiance.
CENTRE, RADIUS = np.array([0.0, 0.0, 0.2]), 0.5
RADIANCE = [4.0, 3.0, 2.0]


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


@pytest.fixture(scope="module")
def ico0(tmp_path_factory):
    return icosphere_ply(tmp_path_factory.mktemp("ico0"), 0)


def flat_element(patch, b1, b2):
    """The mutant: the flat triangle's area element (twice its area) in place of the curved
    patch's, |dr_s/db1 x dr_s/db2|."""
    r, t1, t2 = patch.jet(b1, b2)
    return r, t1, t2, dr.norm(dr.cross(patch.p[0] - patch.p[2], patch.p[1] - patch.p[2]))


def light(kind, path=None):
    em = {"type": "area", "radiance": {"type": "rgb", "value": RADIANCE}}
    if kind == "sphere":
        return {"type": "sphere", "radius": RADIUS, "center": CENTRE.tolist(), "emitter": em}
    T = mi.ScalarTransform4f
    return {"type": "spherepatch", "filename": path, "emitter": em,
            "to_world": T().translate(CENTRE.tolist()).scale(RADIUS)}


def lit_scene(kind, integrator, path=None, fog=None, hide=False):
    """The emitting sphere above a diffuse floor (a gap of 0.7), seen by the camera with the
    floor it lights, and a dim sky (so that Mitsuba chooses between two emitters); ``fog``:
    a scattering medium of that density around the sphere (a null sphere of radius 1.2
    bounds it)."""
    T = mi.ScalarTransform4f
    d = {"type": "scene",
         "integrator": {"type": integrator, "max_depth": 4, "hide_emitters": hide},
         "sensor": {"type": "perspective", "fov": 40,
                    "to_world": T().look_at([0, -4, 1.5], [0, 0, -0.5], [0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": 48, "height": 32,
                             "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent"}},
         "light": light(kind, path),
         "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                   "to_world": T().translate([0, 0, -1]).scale(4)},
         "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.05] * 3}}}
    if fog is not None:
        d["bound"] = {"type": "sphere", "radius": 1.2, "center": CENTRE.tolist(),
                      "bsdf": {"type": "null"},
                      "interior": {"type": "homogeneous", "sigma_t": fog, "albedo": 0.8}}
    return mi.load_dict(d, parallel=False)


# ---- sampling on the smooth surface -------------------------------------------------------

def emitter_samples(scene, n, seed):
    """Emitter samples of ``scene`` from reference points around the sphere (at distance 1
    to 3 of its centre, above it): (smooth scene, refs, ds, weight, on the area light)."""
    smooth = scene.integrator().smooth(scene)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u[:, 2] = np.abs(u[:, 2])        # above the sphere's centre: the floor hides none
    ref_p = CENTRE + u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(1, 3, (n, 1))
    ref = dr.zeros(mi.Interaction3f, n)
    ref.p = mi.Point3f(*[mi.Float(c) for c in ref_p.T.astype(np.float32)])
    sample = mi.Point2f(mi.Float(rng.random(n, np.float32)), mi.Float(rng.random(n, np.float32)))
    ds, weight = smooth.sample_emitter_direction(ref, sample, False, True)
    mine = np.array(ds.emitter == area_light_of(scene))
    return smooth, ref, ds, weight, mine


def area_light_of(scene):
    """The emitter of the scene's spherepatch shape, as an ``mi.EmitterPtr``."""
    shape = next(s for s in scene.shapes() if type(s).__name__ == "SpherePatchShape")
    return mi.EmitterPtr(shape.emitter())


def test_samples_lie_on_the_smooth_surface_with_the_pdf_of_their_hits(ico0):
    """Emitter samples on an emitting icosphere spherepatch lie on the sphere (its exact
    surface, not the flat triangles nor the stand-in mesh's degenerate triangle, which
    Mitsuba's own sampling would draw: NaN), with its radial normal; the ray from the
    reference point to a sample that faces it hits the surface there, and the pdf of that
    hit (the BSDF side of the MIS) is the sample's pdf."""
    scene = lit_scene("patch", "spherepatch_path", ico0)
    smooth, ref, ds, weight, mine = emitter_samples(scene, 20000, 1)
    area_light = area_light_of(scene)
    # Mitsuba chooses between the two emitters (sky, area light) uniformly
    assert 0.45 < mine.mean() < 0.55
    p = np.array(ds.p).T[mine]
    # float32 evaluation of r_s at coordinates of size < 1 in the shape's frame: an error of
    # a few eps (1.2e-7) per operation over the ~100 operations of the jet; allowed 64 eps of
    # the radius (measured 1.5 eps; the flat triangles are up to 0.2 R inside the sphere, the
    # stand-in's triangle at a corner of its box, 0.7 R outside, or NaN)
    radial = np.linalg.norm(p - CENTRE, axis=1)
    assert np.abs(radial - RADIUS).max() < 64 * 2.0 ** -23 * RADIUS
    # Power: Mitsuba's own sampling of the same emitter (the stand-in mesh) fails the check
    sample = mi.Point2f(*[mi.Float(x) for x in np.random.default_rng(4).random((2, 20000),
                                                                             np.float32)])
    ds_mitsuba, _ = scene.sample_emitter_direction(ref, sample, False, True)
    p_mitsuba = np.array(ds_mitsuba.p).T[np.array(ds_mitsuba.emitter == area_light)]
    assert len(p_mitsuba) > 1000
    assert not np.any(np.abs(np.linalg.norm(p_mitsuba - CENTRE, axis=1) - RADIUS)
                      < 64 * 2.0 ** -23 * RADIUS)        # (NaN compares false)
    n = np.array(ds.n).T[mine]
    # the tangents' normalised cross product in float32: within 16 eps of the radial
    # direction (measured 1.2 eps)
    cos = np.einsum("ij,ij->i", n, (p - CENTRE) / radial[:, None])
    assert cos.min() > 1 - 16 * 2.0 ** -23
    # The BSDF side: intersect the ray towards each sample that faces its reference point
    d = np.array(ds.d).T
    facing = mine & (np.einsum("ij,ij->i", np.array(ds.n).T, d) < -0.1)
    ray = mi.Ray3f(ref.p, ds.d)
    si, here = smooth.ray_intersect(ray, mi.Bool(facing))
    hit_p = np.array(si.p).T
    # The hit is the sample: the kernel's root lies within its acceptance delta = 0.01
    # sqrt(eps) D + 16 eps s of the ray (D the patch diameter, s < 3.3 the largest
    # coordinate; intersect.newton_patch), so within delta / |cos| <= 10 delta of the sample
    # along the surface; allowed twice that.
    eps = 2.0 ** -23
    (em,) = smooth.geometry.emitting
    bound = 2 * 10 * (0.01 * np.sqrt(eps) * em.diameter + 16 * eps * 3.3)
    assert np.linalg.norm(hit_p - np.array(ds.p).T, axis=1)[facing].max() < bound
    ds_hit = mi.DirectionSample3f(scene, si=si, ref=ref)
    pdf_hit = np.array(smooth.pdf_emitter_direction(ref, ds_hit, mi.Bool(facing), at=here))
    pdf = np.array(ds.pdf)
    # pdf = P dist^2 / (|cos| J): moving the point by x along the sphere changes J by ~2 x / R
    # relative (the patch's Jacobian varies on the scale of R), |cos| >= 0.1 by x / (0.1 R)
    # and dist by x: 12 x / R in all. (With si.n, Newton's last-iterate normal up to 1e-3 rad
    # off, in place of the jet's at the hit, the pdfs part by 1e-2.)
    assert np.allclose(pdf_hit[facing], pdf[facing], rtol=12 * bound / RADIUS, atol=0)
    assert np.all(np.isfinite(np.array(weight)))


def test_shadow_rays_are_not_blocked_by_the_sample_itself(ico0):
    """A shadow ray to a sample on the smooth surface stops short of it by the derived
    margin (SmoothScene._shadow_margin), not only by Mitsuba's ShadowEpsilon (8.9e-4) of the
    distance. From 1e-3 R above the sphere the samples that face the point lie 5e-4 R to
    0.05 R away, where ShadowEpsilon of that (2e-7 to 2e-5) falls below the error of the
    kernel's root at the sample (up to its acceptance, ~3e-6, over |cos|). Power: without
    the margin 55 of 534 such samples (of 2e6) were blocked by their own surface; here 1e6
    samples, ~270 facing: none may be."""
    scene = lit_scene("patch", "spherepatch_path", ico0)
    smooth = scene.integrator().smooth(scene)
    rng = np.random.default_rng(3)
    n = 1000000
    u = rng.normal(size=(n, 3))
    u[:, 2] = np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ref = dr.zeros(mi.Interaction3f, n)
    ref.p = mi.Point3f(*[mi.Float(c) for c in
                         (CENTRE + u * RADIUS * (1 + 1e-3)).T.astype(np.float32)])
    sample = mi.Point2f(mi.Float(rng.random(n, np.float32)), mi.Float(rng.random(n, np.float32)))
    ds, weight = smooth.sample_emitter_direction(ref, sample, True, True)
    ds0, weight0 = smooth.sample_emitter_direction(ref, sample, False, True)
    area_light = area_light_of(scene)
    facing = np.einsum("ij,ij->i", np.array(ds0.n).T, np.array(ds0.d).T) < 0
    facing &= (np.array(weight0).max(axis=0) > 0) & np.array(ds0.emitter == area_light)
    assert facing.sum() > 150
    assert np.all(np.array(weight).max(axis=0)[facing] > 0)


def area_estimate(ds, mine):
    """Monte Carlo estimate of the emitter's area: the mean of 1{area light} / p_A over all
    samples, p_A = pdf |cos| / dist^2 (the pdf per unit area, with the emitter's choice
    probability), is the area exactly when the pdf is the density of the samples; and its
    standard error."""
    pdf = np.array(ds.pdf)
    cos = np.abs(np.einsum("ij,ij->i", np.array(ds.n).T, np.array(ds.d).T))
    p_area = pdf * cos / np.array(ds.dist) ** 2
    x = np.where(mine & (p_area > 0), 1.0 / np.where(p_area > 0, p_area, 1.0), 0.0)
    return x.mean(), x.std(ddof=1) / np.sqrt(len(x))


def test_area_and_the_density_of_the_samples(ico0, monkeypatch):
    """The patch areas, integrated once per geometry build, sum to the sphere's 4 pi r^2
    within the quadrature's own error estimate; and the pdf is the samples' density: the
    mean of 1 / p_A over them (with Mitsuba's probability of choosing the emitter) estimates
    the area without bias. Power: with the flat triangle's area element in the pdf the same
    estimate is the icosahedron's area, 24% short, told apart by far more than 6 standard
    errors."""
    scene = lit_scene("patch", "spherepatch_path", ico0)
    smooth = scene.integrator().smooth(scene)
    (em,) = smooth.geometry.emitting
    exact = 4 * np.pi * RADIUS ** 2
    # float64 summation of 20 x 112 terms: ~1e-14 relative, far below the estimate (measured:
    # error 3.9e-8, estimate 1.3e-5 of the area)
    assert abs(em.area - exact) <= em.area_error + 1e-12 * exact
    assert em.area_error < 1e-4 * exact     # the rule converged (an estimate, not a bound)
    _, _, ds, _, mine = emitter_samples(scene, 40000, 2)
    est, se = area_estimate(ds, mine)
    assert abs(est - exact) < 6 * se, (est, exact, se)
    monkeypatch.setattr(emission, "surface_element", flat_element)
    _, _, ds, _, mine = emitter_samples(scene, 40000, 2)
    est_flat, se_flat = area_estimate(ds, mine)
    assert abs(est_flat - exact) > 6 * se_flat, (est_flat, exact)


# ---- rendering ----------------------------------------------------------------------------

def test_emitting_spherepatch_lights_as_an_emitting_sphere(ico0, monkeypatch):
    """spherepatch_path: the emitting icosphere (seen directly, and lighting the floor by
    emitter sampling and BSDF sampling under MIS) renders as Mitsuba's emitting sphere.
    hide_emitters hides it as path does. Power: the flat triangle's area element in the pdf
    (sampling and MIS alike) is told apart."""
    # (16 spp a pass: a pass costs mostly its tracing in Python, not its samples)
    ref = passes(lit_scene("sphere", "spherepatch_path"), 16, 0)
    ours = passes(lit_scene("patch", "spherepatch_path", ico0), 16, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    # hide_emitters: camera rays see through area emitters, as in Mitsuba's path (and prb:
    # Integrator::skip_area_emitters), so the floor behind the sphere shows where it stood
    hidden_ref = passes(lit_scene("sphere", "path", hide=True), 4, 3000)
    hidden = passes(lit_scene("patch", "spherepatch_path", ico0, hide=True), 4, 4000)
    assert np.abs(block_t(hidden, hidden_ref)).max() < T_LIMIT
    seen = np.all(np.abs(ref - np.array(RADIANCE)).max(axis=-1) < 1e-6, axis=0)  # all sphere
    assert seen.sum() > 20
    # (emission merely dropped at depth 0 would leave all those pixels black: the sphere's
    # BSDF is black, Mitsuba's default on an emitter; seen through, the floor shows in many)
    for image in (hidden, hidden_ref):
        behind = image.mean(axis=0)[seen].max(axis=-1)
        assert (behind > 0).mean() > 0.2, (behind > 0).mean()
    monkeypatch.setattr(emission, "surface_element", flat_element)
    flat = passes(lit_scene("patch", "spherepatch_path", ico0), 16, 2000)
    assert np.abs(block_t(flat, ref)).max() > T_LIMIT


def test_emitting_spherepatch_in_a_fog_under_volpath(ico0):
    """spherepatch_volpath: the same scene with the sphere in a ball of scattering fog
    (emitter sampling from medium vertices, the shadow rays' ratio tracking through the fog
    and its null boundary up to the smooth surface) renders as Mitsuba's volpath with the
    emitting sphere. Power: the fog half as dense is told apart (|t| ~ 35; the flat area
    element, |t| ~ 10, is left to the spherepatch_path test, for time)."""
    ref = passes(lit_scene("sphere", "volpath", fog=0.6), 16, 0)
    ours = passes(lit_scene("patch", "spherepatch_volpath", ico0, fog=0.6), 16, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    thinner = passes(lit_scene("sphere", "volpath", fog=0.3), 16, 2000)
    assert np.abs(block_t(thinner, ref)).max() > T_LIMIT


def test_traverse_exposes_the_emitter(ico0):
    """mi.traverse lists the emitter of an exact-mode shape as Mitsuba lists a mesh's
    (``light.emitter.radiance.value``), and params.update() after changing it changes what
    the shape emits: the sphere seen directly takes the new radiance exactly (its pixels
    see the emitter and nothing else: the shape's BSDF is black)."""
    scene = lit_scene("patch", "spherepatch_path", ico0)
    params = mi.traverse(scene)
    key = "light.emitter.radiance.value"
    assert key in params
    before = np.array(mi.render(scene, spp=1))
    params[key] = mi.Color3f(1.0, 2.0, 0.5)
    params.update()
    after = np.array(mi.render(scene, spp=1))
    seen = np.all(np.abs(before - np.array(RADIANCE)) < 1e-6, axis=-1)
    assert seen.sum() > 20
    assert np.allclose(after[seen], [1.0, 2.0, 0.5], rtol=1e-6)
