"""The Mitsuba integration: spherepatch shape + spherepatch_path integrator.

Image comparisons are statistical: each image is the mean of P independent passes, and the
difference of two renders is tested per block of pixels against the pass-to-pass standard
error (Student t with P - 1 degrees of freedom; |t| > 6 over ~100 blocks has a false-alarm
probability below 1%)."""

import glob
import os

import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.render import load_scene

from conftest import ROOT
from helpers import T_LIMIT, block_t, passes, studio_scene

mi = pytest.importorskip("mitsuba")


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


def sphere_scene(kind, bsdf, integrator="spherepatch_path", radius=1.0, path=None,
                 hide_emitters=False, pixel_format="rgb"):
    if kind == "patch":
        obj = {"type": "spherepatch", "filename": path, "bsdf": bsdf}
    else:
        obj = {"type": "sphere", "radius": radius, "bsdf": bsdf}
    return studio_scene(obj, {"type": integrator, "max_depth": 6,
                              "hide_emitters": hide_emitters}, pixel_format=pixel_format)


def test_matches_mitsuba_path_on_the_cornell_box():
    """Without any spherepatch, spherepatch_path is Mitsuba's path tracer."""
    box = mi.cornell_box()
    box["sensor"]["film"]["width"] = box["sensor"]["film"]["height"] = 48
    box["integrator"] = {"type": "path", "max_depth": 6}
    a = passes(mi.load_dict(box), 4, 0)
    box["integrator"] = {"type": "spherepatch_path", "max_depth": 6}
    b = passes(mi.load_dict(box), 4, 1000)
    t = block_t(a, b)
    assert np.abs(t).max() < T_LIMIT
    assert np.all(np.isfinite(b))


@pytest.mark.parametrize("bsdf", [
    {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}},
    {"type": "roughconductor", "material": "Cu", "alpha": 0.2},
    {"type": "dielectric", "int_ior": 1.5},
], ids=["diffuse", "roughconductor", "dielectric"])
def test_icosphere_renders_as_the_analytic_sphere(bsdf, ico_file):
    ref = passes(sphere_scene("sphere", bsdf, "path"), 4, 0)
    ours = passes(sphere_scene("patch", bsdf, path=ico_file), 4, 1000)
    assert np.all(np.isfinite(ours))
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    # the comparison can fail: a sphere 2% larger is told apart (its silhouette moves)
    if bsdf["type"] == "diffuse":
        bigger = passes(sphere_scene("sphere", bsdf, "path", radius=1.02), 4, 2000)
        assert np.abs(block_t(bigger, ref)).max() > T_LIMIT


@pytest.mark.parametrize("hide", [False, True], ids=["shown", "hidden"])
def test_hide_emitters_and_alpha_as_in_path(hide, ico_file):
    """hide_emitters and the alpha channel as in Mitsuba's path, on the icosphere against the
    analytic sphere: the colour per block within noise, the environment seen directly black
    when hidden, and alpha 1 everywhere while the environment is visible, else the coverage
    of what the camera rays meet (per block within noise). Power: an image black or lit as
    if nothing were hidden, or alpha 0 on the sky, fails (the colour of the sky pixels alone
    moves blocks by far more than 6 standard errors)."""
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}}
    ref = passes(sphere_scene("sphere", bsdf, "path", hide_emitters=hide, pixel_format="rgba"),
                 4, 0)
    ours = passes(sphere_scene("patch", bsdf, path=ico_file, hide_emitters=hide,
                               pixel_format="rgba"), 4, 1000)
    assert ours.shape[-1] == 4                                  # RGBA film
    assert np.abs(block_t(ours[..., :3], ref[..., :3])).max() < T_LIMIT
    sky = ref[..., 3].mean(axis=0) == 0 if hide else None       # pixels that see only sky
    if hide:
        assert sky.sum() > 100 and np.all(ours.mean(axis=0)[sky][:, :3] == 0)
        assert np.abs(block_t(ours[..., 3:], ref[..., 3:])).max() < T_LIMIT
    else:
        assert np.all(ours[..., 3] == 1) and np.all(ref[..., 3] == 1)


@pytest.mark.parametrize("scene_file", sorted(glob.glob(os.path.join(ROOT, "scenes", "*.xml"))),
                         ids=os.path.basename)
def test_every_scene_loads_and_renders_finite(scene_file):
    scene = load_scene(scene_file, spp=2, resolution=(40, 30))
    img = np.array(mi.render(scene))
    assert img.shape[:2] == (30, 40) and np.all(np.isfinite(img))
    assert img.mean() > 0.01                       # lit, not black
    shapes = [s for s in scene.shapes() if type(s).__name__ == "SpherePatchShape"]
    assert len(shapes) == 1


def test_two_spherepatch_shapes_with_different_bsdfs(ico_file):
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "spherepatch_path"},
        "sensor": {"type": "perspective", "fov": 50,
                   "to_world": mi.ScalarTransform4f().look_at([0, -6, 0], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 48, "height": 24, "rfilter": {"type": "box"}}},
        "red": {"type": "spherepatch", "filename": ico_file,
                "to_world": mi.ScalarTransform4f().translate([-1.5, 0, 0]),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.9, 0.05, 0.05]}}},
        "blue": {"type": "spherepatch", "filename": ico_file,
                 "to_world": mi.ScalarTransform4f().translate([1.5, 0, 0]),
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.05, 0.05, 0.9]}}},
        "env": {"type": "constant"},
    })
    img = np.array(mi.render(scene, spp=16))
    left, right = img[8:16, 8:16].mean(axis=(0, 1)), img[8:16, 32:40].mean(axis=(0, 1))
    assert left[0] > 3 * left[2] and right[2] > 3 * right[0]


@pytest.mark.parametrize("integrator, ours", [
    ({"type": "path"}, "spherepatch_path"),
    ({"type": "volpath"}, "spherepatch_volpath"),
    ({"type": "volpathmis"}, "spherepatch_volpath"),
    ({"type": "aov", "aovs": "dd:depth"}, "spherepatch_aov"),
    ({"type": "aov", "aovs": "dd:depth", "img": {"type": "spherepatch_path"}}, "spherepatch_aov"),
    ({"type": "depth"}, "spherepatch_aov"),
    ({"type": "direct"}, "no equivalent"),
    ({"type": "ptracer"}, "no equivalent"),
    ({"type": "prb"}, "no equivalent"),
    ({"type": "spherepatch_aov", "aovs": "dd:depth", "img": {"type": "path"}}, "spherepatch_path"),
], ids=lambda x: x["type"] if isinstance(x, dict) else None)
def test_other_integrators_are_refused_every_time(integrator, ours, ico_file):
    """In exact mode Mitsuba's integrators cannot see the surface: a render through one is
    refused when it starts, by mi.render and by the integrator's own render(), every time
    (not once per process), naming the integrator's plugin name, ours to use instead (or
    that there is none) and the tessellated mode. The aov nesting spherepatch_path is
    refused too: aov's own rays would still miss the surface; and ours nesting path, whose
    rays would."""
    scene = sphere_scene("patch", {"type": "diffuse"}, "spherepatch_path", path=ico_file)
    it = mi.load_dict(integrator)
    # ours nesting path: path is named
    name = "path" if integrator["type"] == "spherepatch_aov" else integrator["type"]
    for _ in range(2):
        with pytest.raises(sp.SpherePatchError, match=rf"'{name}'.*{ours}.*mode.*tessellated"):
            mi.render(scene, spp=1, integrator=it)
    with pytest.raises(sp.SpherePatchError, match=rf"'{name}'"):
        it.render(scene, seed=0, spp=1)
    own = studio_scene({"type": "spherepatch", "filename": ico_file, "bsdf": {"type": "diffuse"}},
                       integrator)                      # the scene's own integrator
    with pytest.raises(sp.SpherePatchError, match=rf"'{name}'"):
        mi.render(own, spp=1)


def test_refusal_survives_a_variant_change(ico_file):
    """Mitsuba re-imports its Python integrators (prb, ...) as new classes when the variant
    changes; their render() called directly still refuses afterwards."""
    mi.set_variant("scalar_rgb")
    mi.set_variant("llvm_ad_rgb")
    scene = sphere_scene("patch", {"type": "diffuse"}, "spherepatch_path", path=ico_file)
    with pytest.raises(sp.SpherePatchError, match="'prb'"):
        mi.load_dict({"type": "prb"}).render(scene, seed=0, spp=1)


def test_media_on_a_patch_are_refused_by_spherepatch_path(ico_file):
    """spherepatch_path renders no media (as Mitsuba's path): on a spherepatch shape it would
    show clear glass, so the render is refused, naming spherepatch_volpath."""
    obj = {"type": "spherepatch", "filename": ico_file, "bsdf": {"type": "dielectric"},
           "interior": {"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.5}}
    scene = studio_scene(obj, {"type": "spherepatch_path"})
    with pytest.raises(sp.SpherePatchError, match="medium.*'spherepatch_path'.*spherepatch_volpath"):
        mi.render(scene, spp=1)


@pytest.mark.parametrize("props, match", [
    ({"filename": "/nonexistent/mesh.obj"}, "no such file"),
    ({}, "'filename' property is required"),
    ({"filename": "ICO", "normals": "magic"}, "normals must be"),
    ({"filename": "ICO", "method": "nope"}, "unknown method"),
    ({"filename": "ICO", "radius": 1.0}, '(?s)unreferenced property.*"radius"'),
    ({"filename": "ICO", "emitter": {"type": "area"}}, "emitter"),
])
def test_broken_shapes_fail_at_load_with_a_clear_message(props, match, ico_file):
    d = {"type": "spherepatch", "bsdf": {"type": "diffuse"}}
    d.update({k: (ico_file if v == "ICO" else v) for k, v in props.items()})
    with pytest.raises(Exception, match=match):
        mi.load_dict({"type": "scene", "s": d})


def test_scalar_variant_is_refused_clearly(ico_file):
    mi.set_variant("scalar_rgb")
    try:
        with pytest.raises(Exception, match="vectorized variant"):
            mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": ico_file,
                                                  "bsdf": {"type": "diffuse"}}})
    finally:
        mi.set_variant("llvm_ad_rgb")


def test_render_command_writes_exr_and_png(tmp_path):
    import OpenEXR

    from sphere_patch.cli import main

    out = tmp_path / "ico.exr"
    assert main(["render", os.path.join(ROOT, "scenes", "icosphere.xml"), "-o", str(out),
                 "--spp", "4", "--resolution", "32x24", "--passes", "2"]) == 0
    with OpenEXR.File(str(out)) as f:
        spp, scene = f.header()["spp"], f.header()["scene"]
        rgb = np.array(f.channels()["RGB"].pixels)
    assert rgb.shape == (24, 32, 3) and np.all(np.isfinite(rgb))
    assert spp == "4" and "icosphere.xml" in scene
    assert (tmp_path / "ico.png").exists()


def test_textures_follow_the_mesh_uvs():
    """A checkerboard on spot (whose UVs are kept per corner through welding) shows up on the
    smooth surface: the object's pixels split into dark and bright squares."""
    spot = os.path.join(ROOT, "scenes", "meshes", "spot.obj")
    def render(reflectance):
        return np.array(mi.render(mi.load_dict({
            "type": "scene", "integrator": {"type": "spherepatch_path", "max_depth": 2},
            "sensor": {"type": "perspective", "fov": 30,
                       "to_world": mi.ScalarTransform4f().look_at([0, 0.1, 4.5], [0, 0.1, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 64, "height": 64, "rfilter": {"type": "box"}}},
            "spot": {"type": "spherepatch", "filename": spot,
                     "bsdf": {"type": "diffuse", "reflectance": reflectance}},
            "env": {"type": "constant"}}), spp=32))[:, :, 0]
    checker = render({"type": "checkerboard", "color0": 0.05, "color1": 0.95,
                      "to_uv": mi.ScalarTransform4f().scale([8, 8, 1])})
    plain = render({"type": "rgb", "value": [0.5, 0.5, 0.5]})
    obj = plain < 0.99                                   # pixels on the cow, not the sky
    assert obj.sum() > 300
    vals = checker[obj]
    assert np.mean(vals < 0.2) > 0.15 and np.mean(vals > 0.6) > 0.15
    assert np.std(plain[obj]) < 0.5 * np.std(vals)


def test_flip_normals_turns_the_surface_inside_out(ico_file):
    """Mitsuba's diffuse BSDF is one-sided: with flipped normals the camera sees the back of
    the surface, which reflects nothing."""
    def render(flip):
        return np.array(mi.render(mi.load_dict({
            "type": "scene", "integrator": {"type": "spherepatch_path", "max_depth": 3},
            "sensor": {"type": "perspective", "fov": 30,
                       "to_world": mi.ScalarTransform4f().look_at([0, -5, 0], [0, 0, 0], [0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}}},
            "s": {"type": "spherepatch", "filename": ico_file, "flip_normals": flip,
                  "bsdf": {"type": "diffuse"}},
            "env": {"type": "constant"}}), spp=8))
    front, back = render(False), render(True)
    centre = (slice(12, 20), slice(12, 20))
    assert front[centre].mean() > 0.3 and back[centre].max() < 1e-6
