"""spherepatch_volpath against Mitsuba's volpath.

References are Mitsuba's own: the analytic ``sphere`` under ``volpath``, against which the
icosphere ``spherepatch`` with exact normals (a sphere exactly, see test_render) is rendered
by ``spherepatch_volpath``. Images are compared per block of pixels against the pass-to-pass
standard error (helpers.block_t; |t| > 6 over ~50 blocks has a false-alarm probability below
1%). Each test states its power: a reference render with the error named is told apart
from the reference (|t| > 6) by the same statistic."""

import numpy as np
import pytest

import sphere_patch as sp

from helpers import T_LIMIT, block_t, passes, studio_scene

mi = pytest.importorskip("mitsuba")
T = lambda: mi.ScalarTransform4f()   # noqa: E731  (after the variant is set)


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


GLASS = {"type": "dielectric", "int_ior": 1.5}


def absorbing(scale=1.0):
    """Chromatic (one sigma_t per channel: the channel sampling is exercised), no scattering."""
    return {"type": "homogeneous", "albedo": 0.0, "scale": 2.0 * scale,
            "sigma_t": {"type": "rgb", "value": [0.1, 0.45, 0.8]}}


def scattering(scale=1.0):
    return {"type": "homogeneous", "scale": 2.0 * scale, "sigma_t": 1.0,
            "albedo": {"type": "rgb", "value": [0.9, 0.7, 0.4]},
            "phase": {"type": "hg", "g": 0.3}}


def grid(scale=1.0):
    """A gridvolume density over the sphere's box, rising along x and varying along z
    (delta tracking with null collisions; the majorant is the grid's largest value)."""
    z, y, x = np.meshgrid(*[np.linspace(0, 1, 16)] * 3, indexing="ij")
    density = (0.2 + 0.8 * x * (0.5 + 0.5 * np.cos(6 * z))).astype(np.float32)[..., None]
    return {"type": "heterogeneous", "scale": 4.0 * scale,
            "albedo": {"type": "rgb", "value": [0.4, 0.4, 0.3]},
            "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(density),
                        "to_world": T().translate([-1, -1, -1]).scale(2)}}


def grey_scattering(scale=1.0):
    """As ``scattering``, declared grey (``has_spectral_extinction`` false): volpath's other
    branch, weighting a scattering event by the albedo without channel sampling."""
    return {**scattering(scale), "has_spectral_extinction": False}


MEDIA = {"absorbing": absorbing, "scattering": scattering, "grey-scattering": grey_scattering,
         "gridvolume": grid}


def glass_scene(kind, medium, integrator, path=None):
    extra = {} if medium is None else {"interior": medium}
    obj = ({"type": "sphere", "bsdf": GLASS, **extra} if kind == "sphere" else
           {"type": "spherepatch", "filename": path, "bsdf": GLASS, **extra})
    return studio_scene(obj, {"type": integrator, "max_depth": 8})


@pytest.mark.parametrize("name", sorted(MEDIA))
def test_glass_with_a_medium_renders_as_volpath_on_the_analytic_sphere(name, ico_file):
    """A dielectric icosphere filled with an absorbing (chromatic), a scattering, or a
    gridvolume medium renders as Mitsuba's sphere with the same medium under volpath.
    Power: the same reference with the medium's density 40% lower, or without the medium
    (clear glass), is told apart, so a medium ignored, a transmittance or free-flight pdf
    wrong by that much, or a medium entered at the wrong crossing (interior/exterior
    swapped: no medium seen) fails."""
    make = MEDIA[name]
    ref = passes(glass_scene("sphere", make(), "volpath"), 4, 0)
    ours = passes(glass_scene("patch", make(), "spherepatch_volpath", ico_file), 4, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    thinner = passes(glass_scene("sphere", make(0.6), "volpath"), 4, 2000)
    assert np.abs(block_t(thinner, ref)).max() > T_LIMIT
    clear = passes(glass_scene("sphere", None, "volpath"), 4, 3000)
    assert np.abs(block_t(clear, ref)).max() > T_LIMIT


def fog_box(integrator, medium_scale=1.0):
    """Mitsuba's Cornell box with a cube of fog (null BSDF: it only bounds the medium) in
    front of the tall block, and the camera inside a thin fog of its own (the sensor's
    medium; a null sphere bounding it around the camera)."""
    box = mi.cornell_box()
    box["sensor"]["film"]["width"] = box["sensor"]["film"]["height"] = 48
    box["integrator"] = {"type": integrator, "max_depth": 8}
    box["fog"] = {"type": "homogeneous", "sigma_t": 2.0 * medium_scale, "albedo": 0.8}
    box["air"] = {"type": "homogeneous", "sigma_t": 0.3 * medium_scale, "albedo": 0.9}
    box["cube"] = {"type": "cube", "bsdf": {"type": "null"},
                   "interior": {"type": "ref", "id": "fog"},
                   "to_world": T().translate([0.3, -0.3, 0.3]).scale(0.3)}
    origin = box["sensor"]["to_world"] @ mi.ScalarPoint3f(0, 0, 0)
    box["bubble"] = {"type": "sphere", "center": origin, "radius": 0.4,
                     "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "air"}}
    box["sensor"]["medium"] = {"type": "ref", "id": "air"}
    return mi.load_dict(box)


def test_without_spherepatch_it_renders_as_volpath():
    """Without spherepatch shapes spherepatch_volpath is Mitsuba's volpath: null-interface
    shapes bounding a medium, the sensor's medium, scattering and emitter sampling in media.
    Power: the same box with both media half as dense is told apart."""
    ref = passes(fog_box("volpath"), 4, 0)
    ours = passes(fog_box("spherepatch_volpath"), 4, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    thinner = passes(fog_box("volpath", 0.5), 4, 2000)
    assert np.abs(block_t(thinner, ref)).max() > T_LIMIT


def test_hide_emitters_and_alpha_as_in_volpath(ico_file):
    """hide_emitters and alpha as in volpath (the environment seen directly is black, alpha
    0 where the camera ray meets nothing), on the absorbing glass. Power: hide_emitters
    ignored leaves the sky at 0.3, not 0; alpha would be 1 on the sky."""
    def scene(kind, integrator, path=None):
        obj = ({"type": "sphere", "bsdf": GLASS, "interior": absorbing()} if kind == "sphere"
               else {"type": "spherepatch", "filename": path, "bsdf": GLASS,
                     "interior": absorbing()})
        return studio_scene(obj, {"type": integrator, "max_depth": 8, "hide_emitters": True},
                            pixel_format="rgba")
    ref = passes(scene("sphere", "volpath"), 4, 0)
    ours = passes(scene("patch", "spherepatch_volpath", ico_file), 4, 1000)
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    sky = ref[..., 3].mean(axis=0) == 0
    assert sky.sum() > 100 and np.all(ours.mean(axis=0)[sky] == 0)


@pytest.mark.parametrize("variant_name, medium", [("llvm_ad_spectral", absorbing),
                                                   ("llvm_ad_mono_polarized", scattering)])
def test_other_variants(ico_file, variant_name, medium):
    """The absorbing glass in llvm_ad_spectral (hero-wavelength free-flight sampling,
    spectral upsampling of the RGB coefficients), and the scattering glass in
    llvm_ad_mono_polarized (the media's unpolarized coefficients as depolarizers in the
    Mueller throughput: without them it failed inside Dr.Jit), as Mitsuba's volpath renders
    them. Power: clear glass is told apart."""
    mi.set_variant(variant_name)
    try:
        ref = passes(glass_scene("sphere", medium(), "volpath"), 4, 0)
        ours = passes(glass_scene("patch", medium(), "spherepatch_volpath", ico_file), 4, 1000)
        assert np.all(np.isfinite(ours))
        assert np.abs(block_t(ours, ref)).max() < T_LIMIT
        clear = passes(glass_scene("sphere", None, "volpath"), 4, 3000)
        assert np.abs(block_t(clear, ref)).max() > T_LIMIT
    finally:
        mi.set_variant("llvm_ad_rgb")


def test_null_spherepatch_bounding_a_medium(ico_file):
    """An icosphere spherepatch with a null BSDF only bounds a scattering medium (a cloud
    ball): camera rays, scattered rays and shadow rays cross its surface (the shadow rays'
    transmittance through null interfaces, the departure bookkeeping at each crossing) as
    through Mitsuba's sphere under volpath. Power: a 40% thinner cloud is told apart."""
    def scene(kind, integrator, scale=1.0):
        obj = {"type": "sphere"} if kind == "sphere" else {"type": "spherepatch",
                                                           "filename": ico_file}
        obj.update(bsdf={"type": "null"}, interior=scattering(scale))
        return studio_scene(obj, {"type": integrator, "max_depth": 8})
    ref = passes(scene("sphere", "volpath"), 4, 0)
    ours = passes(scene("patch", "spherepatch_volpath"), 4, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    thinner = passes(scene("sphere", "volpath", 0.6), 4, 2000)
    assert np.abs(block_t(thinner, ref)).max() > T_LIMIT


def test_exterior_medium_and_the_sensors_medium(ico_file):
    """The glass icosphere (absorbing inside) standing in a fog: its exterior medium is the
    fog, which a null sphere of radius 8 bounds and the camera sits in (the sensor's
    medium). Rays leaving the patch outward enter the fog, inward the absorbing medium, as on
    Mitsuba's sphere under volpath. Power: a fog half as dense is told apart."""
    # the studio's camera, object and sky; a point light (inside the fog)
    def build(kind, integrator, fog_scale=1.0):
        T = mi.ScalarTransform4f
        fog = {"type": "homogeneous", "sigma_t": 0.25 * fog_scale, "albedo": 0.9}
        obj = {"type": "sphere"} if kind == "sphere" else {"type": "spherepatch",
                                                           "filename": ico_file}
        obj.update(bsdf=GLASS, interior=absorbing(), exterior={"type": "ref", "id": "fog"})
        return mi.load_dict({
            "type": "scene", "fog": fog,
            "integrator": {"type": integrator, "max_depth": 8},
            "sensor": {"type": "perspective", "fov": 32,
                       "to_world": T().look_at([0, -4, 1.5], [0, 0, 0], [0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 64, "height": 48,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent"},
                       "medium": {"type": "ref", "id": "fog"}},
            "obj": obj,
            "bound": {"type": "sphere", "radius": 8.0, "bsdf": {"type": "null"},
                      "interior": {"type": "ref", "id": "fog"}},
            "light": {"type": "point", "position": [2, -2, 4],
                      "intensity": {"type": "rgb", "value": [60, 60, 60]}},
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.3, 0.3, 0.35]}}})
    ref = passes(build("sphere", "volpath"), 4, 0)
    ours = passes(build("patch", "spherepatch_volpath"), 4, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    thinner = passes(build("sphere", "volpath", 0.5), 4, 2000)
    assert np.abs(block_t(thinner, ref)).max() > T_LIMIT
