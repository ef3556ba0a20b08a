"""Polarized variants: our integrators carry the Mueller matrices as Mitsuba's do.

In a polarized variant a BSDF returns a Mueller matrix in its local Stokes frames;
Mitsuba's ``path`` and ``volpath`` rotate it into the world's (``to_world_mueller``) before
multiplying it into the throughput. Without that rotation two polarizers are combined as if
their axes were parallel whatever their placement: the crossed pair below lets half the
light through instead of none. (Media in a polarized variant: tests/test_volpath.py.)"""

import numpy as np
import pytest

import sphere_patch as sp


mi = pytest.importorskip("mitsuba")

VARIANT = "llvm_ad_mono_polarized"


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant(VARIANT)
    sp.register()
    yield
    mi.set_variant("llvm_ad_rgb")


def polarizers(integrator, angle):
    """A camera looking through two linear polarizers (Mitsuba's ``polarizer`` BSDF, axis 0 in
    each rectangle's frame), the second rotated by ``angle`` degrees about the view axis,
    at a large uniform emitter. Malus: (1/2) cos^2(angle) of the emitted radiance."""
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene", "integrator": {"type": integrator, "max_depth": 6},
        "sensor": {"type": "perspective", "fov": 10,
                   "to_world": T().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "near": {"type": "rectangle", "to_world": T().translate([0, 0, 1]),
                 "bsdf": {"type": "polarizer"}},
        "far": {"type": "rectangle", "bsdf": {"type": "polarizer"},
                "to_world": T().translate([0, 0, 2]).rotate([0, 0, 1], angle)},
        "light": {"type": "rectangle", "flip_normals": True,
                  "to_world": T().translate([0, 0, 3]).scale(3),
                  "emitter": {"type": "area", "radiance": {"type": "spectrum", "value": 1.0}}},
    }, parallel=False)


@pytest.mark.parametrize("ours, theirs", [("spherepatch_path", "path"),
                                          ("spherepatch_volpath", "volpath")])
def test_crossed_polarizers_as_mitsuba(ours, theirs):
    """Parallel, 45-degree and crossed polarizers give Malus's 1/2 cos^2 as Mitsuba's
    integrator does. Every camera ray passes both polarizers and meets the emitter (delta
    BSDFs, no sampling noise), so the images agree to float32 rounding (1e-5 of the
    radiance is ~100 ulps). Power: without the rotation into world frames the crossed pair
    gives 1/2, not 0."""
    for angle in (0.0, 45.0, 90.0):
        a = np.array(mi.render(polarizers(ours, angle)))
        b = np.array(mi.render(polarizers(theirs, angle)))
        assert np.all(np.isfinite(a))
        assert np.abs(a - b).max() < 1e-5
        assert abs(a.mean() - 0.5 * np.cos(np.radians(angle)) ** 2) < 1e-4

