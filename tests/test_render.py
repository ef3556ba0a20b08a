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
from sphere_patch.tools.render import load_scene

from conftest import ROOT
from helpers import T_LIMIT, block_t, passes, studio_scene

from sphere_patch.study import references as refs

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
    """Without any spherepatch, spherepatch_path is Mitsuba's path tracer: per block within
    noise. Power (64 spp per pass): a uniform 2% bias gives a block |t| of about 10, and the
    last bounce dropped (path at max_depth 5 against 6: 2% darker, most in the shadows) about
    20; both are rendered or applied here and must fail the same statistic."""
    box = mi.cornell_box()
    box["sensor"]["film"]["width"] = box["sensor"]["film"]["height"] = 48
    box["integrator"] = {"type": "path", "max_depth": 6}
    a = passes(mi.load_dict(box), 64, 0)
    box["integrator"] = {"type": "spherepatch_path", "max_depth": 6}
    b = passes(mi.load_dict(box), 64, 1000)
    assert np.all(np.isfinite(b))
    assert np.abs(block_t(a, b)).max() < T_LIMIT
    assert np.abs(block_t(1.02 * a, b)).max() > T_LIMIT             # a uniform 2% bias
    box["integrator"] = {"type": "path", "max_depth": 5}
    shorter = passes(mi.load_dict(box), 64, 2000)
    assert np.abs(block_t(shorter, b)).max() > T_LIMIT              # one bounce fewer


SAME_SAMPLES = {
    "cornell_rr1": ("cornell", None, {"max_depth": 8, "rr_depth": 1}),
    "cornell_rr3": ("cornell", None, {"max_depth": 8, "rr_depth": 3}),
    "roughconductor": ("studio", {"type": "roughconductor", "material": "Cu", "alpha": 0.2},
                       {"max_depth": 6, "rr_depth": 2}),
    "roughplastic_hidden": ("studio", {"type": "roughplastic", "alpha": 0.3},
                            {"max_depth": 6, "rr_depth": 2, "hide_emitters": True}),
    "dielectric": ("studio", {"type": "dielectric", "int_ior": 1.5}, {"max_depth": 6}),
}


@pytest.mark.parametrize("case", list(SAME_SAMPLES))
def test_same_samples_as_path(case):
    """Without spherepatch shapes spherepatch_path draws the same samples in the same order
    as Mitsuba's path and weighs them the same, so at the same seed the two images agree
    pixel for pixel, to float32 rounding of a few bounces' sums: measured 4.8e-7 at most
    (the rough conductor's highlight). Allowed: 1e-5 of max(1, the pixel) (80 float32
    spacings), except in at most 5 of the pixels, where a roulette draw within an ulp of its
    probability may go the other way. Each case exercises a part of path: both MIS weights
    (the rough BSDFs' highlights of a large area light), Russian roulette from rr_depth 1, 2
    and 3, delta BSDFs, hide_emitters. Any change to them moves most lit pixels: roulette
    started one bounce late (as the integrator did before it counted depth first, as path
    does) by up to 0.3."""
    kind, bsdf, options = SAME_SAMPLES[case]
    images = []
    for integrator in ("path", "spherepatch_path"):
        if kind == "cornell":
            box = mi.cornell_box()
            box["sensor"]["film"]["width"] = box["sensor"]["film"]["height"] = 48
            box["integrator"] = dict(options, type=integrator)
            scene = mi.load_dict(box)
        else:
            scene = studio_scene({"type": "sphere", "bsdf": bsdf}, dict(options, type=integrator))
        images.append(np.array(mi.render(scene, spp=4, seed=3)))
    ref, ours = images
    differ = (np.abs(ref - ours) > 1e-5 * np.maximum(1.0, np.abs(ref))).any(axis=-1)
    assert ref.mean() > 0.05 and np.count_nonzero(differ) <= 5


@pytest.mark.parametrize("bsdf", [
    {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}},
    {"type": "roughconductor", "material": "Cu", "alpha": 0.2},
    {"type": "dielectric", "int_ior": 1.5},
], ids=["diffuse", "roughconductor", "dielectric"])
@pytest.mark.parametrize("route", ["native", "drjit"])
def test_icosphere_renders_as_the_analytic_sphere(bsdf, route, ico_file, monkeypatch):
    """Per route: the native shape (the CPU variants' default) and the Dr.Jit route (its walk
    and query layer, which the CUDA variants take)."""
    if route == "drjit":
        monkeypatch.setenv("SPHERE_PATCH_NATIVE", "0")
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


@pytest.mark.parametrize("ours, theirs", [("spherepatch_path", "path"),
                                          ("spherepatch_volpath", "volpath")])
@pytest.mark.parametrize("depth", [0, 1])
def test_shallow_max_depth_as_in_mitsuba(ours, theirs, depth, ico_file):
    """max_depth 0 and 1 as Mitsuba's integrators give them, colour and alpha, per pixel (the
    same camera rays at equal seeds; at depth 1 only emitters are seen, by the camera rays
    alone, so the two images differ only where a silhouette ray parts).
    path returns nothing at depth 0, not even the emitters in view, alpha 0; volpath the same
    image with alpha 1."""
    bsdf = {"type": "diffuse"}
    def render(kind, integrator):
        obj = ({"type": "spherepatch", "filename": ico_file, "bsdf": bsdf} if kind == "patch"
               else {"type": "sphere", "bsdf": bsdf})
        scene = studio_scene(obj, {"type": integrator, "max_depth": depth}, pixel_format="rgba")
        return np.array(mi.render(scene, spp=4, seed=5))
    a, b = render("patch", ours), render("sphere", theirs)
    if depth == 0:
        assert np.all(a[..., :3] == 0) and np.array_equal(a, b)
    else:
        assert a[..., :3].max() > 0
        # (the sphere's silhouette partly covers about 60 of the 3072 pixels: 59 at 1024 spp)
        assert (np.abs(a - b).max(axis=-1) > 1e-5).sum() <= 60


def as_tessellated_under_path(scene_file, folder):
    """The same scene with its spherepatch shape in tessellated mode (within 1e-3 of the
    diagonal), under the same integrator (Mitsuba's path): a file in ``folder``."""
    text = open(scene_file, encoding="utf-8").read()
    for old, new in (('<integrator type="path">', '<integrator type="path">'),
                     ('<string name="shading" value="$shading"/>', ''),
                     ('<shape type="spherepatch">', '<shape type="spherepatch">\n<string '
                      'name="mode" value="tessellated"/><float name="max_error_rel" value="1e-3"/>')):
        assert text.count(old) == 1, (scene_file, old)
        text = text.replace(old, new)
    out = os.path.join(folder, os.path.basename(scene_file))
    if not os.path.exists(os.path.join(folder, "meshes")):
        os.symlink(os.path.join(ROOT, "scenes", "meshes"), os.path.join(folder, "meshes"))
    with open(out, "w", encoding="utf-8") as f:
        f.write(text)
    return out


@pytest.mark.parametrize("scene_file", sorted(glob.glob(os.path.join(ROOT, "scenes", "*.xml"))),
                         ids=os.path.basename)
def test_every_scene_loads_and_renders_finite(scene_file):
    """A smoke test of every shipped scene (one spherepatch shape, a finite, lit image); what
    the image is, is checked on the torus below (two 16-pass renders each; spot's, against
    its tessellation too, in test_textures_follow_the_mesh_uvs)."""
    scene = load_scene(scene_file, spp=2, resolution=(40, 30))
    img = np.array(mi.render(scene))
    assert img.shape[:2] == (30, 40) and np.all(np.isfinite(img))
    assert img.mean() > 0.01                       # lit, not black
    shapes = [s for s in scene.shapes() if s.class_name() == "SpherePatchNative"]
    assert len(shapes) == 1


@pytest.mark.parametrize("name", ["torus.xml"])
def test_scene_renders_as_its_tessellation_under_path(name, tmp_path):
    """A shipped scene (the native exact shape under Mitsuba's path), per block within noise of the same scene with the shape tessellated
    within 1e-3 of its diagonal under Mitsuba's path (16 passes of 2 spp at 40x30): the
    torus (96 large, strongly curved patches; the other scenes would cost 10-50 s each, and
    the teapot's surface is torn at 3 faces, so its tessellation is refused). Power: the reference
    brightened by 10% fails (a missing shadow, bounce or object moves blocks by more)."""
    scene_file = os.path.join(ROOT, "scenes", name)
    ours = passes(load_scene(scene_file, spp=2, resolution=(40, 30)), 2, 0)
    assert np.all(np.isfinite(ours))
    ref = passes(load_scene(as_tessellated_under_path(scene_file, str(tmp_path)), spp=2,
                            resolution=(40, 30)), 2, 1000)
    assert np.abs(block_t(ours, ref)).max() < T_LIMIT
    assert np.abs(block_t(ours, 1.1 * ref)).max() > T_LIMIT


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


@pytest.mark.usefixtures("drjit_route")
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


@pytest.mark.usefixtures("drjit_route")
def test_refusal_survives_a_variant_change(ico_file):
    """Mitsuba re-imports its Python integrators (prb, ...) as new classes when the variant
    changes; their render() called directly still refuses afterwards."""
    mi.set_variant("scalar_rgb")
    mi.set_variant("llvm_ad_rgb")
    scene = sphere_scene("patch", {"type": "diffuse"}, "spherepatch_path", path=ico_file)
    with pytest.raises(sp.SpherePatchError, match="'prb'"):
        mi.load_dict({"type": "prb"}).render(scene, seed=0, spp=1)


@pytest.mark.usefixtures("drjit_route")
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
])
def test_broken_shapes_fail_at_load_with_a_clear_message(props, match, ico_file):
    d = {"type": "spherepatch", "bsdf": {"type": "diffuse"}}
    d.update({k: (ico_file if v == "ICO" else v) for k, v in props.items()})
    with pytest.raises(Exception, match=match):
        mi.load_dict({"type": "scene", "s": d})


def test_scalar_variant_is_refused_clearly(ico_file):
    """The scalar variants trace the native exact shape (test_native.py); what only the
    vectorized ones do (tessellated mode, the Dr.Jit route) is refused naming them."""
    mi.set_variant("scalar_rgb")
    try:
        with pytest.raises(Exception, match="vectorized variant.*tessellated mode"):
            mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": ico_file,
                                                  "mode": "tessellated", "max_error_rel": 1e-3,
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


def test_render_command_writes_every_channel(tmp_path):
    """An aov scene's EXR holds each channel of the image under Mitsuba's name (the nested
    image, then the AOVs: they were dropped, all but the first three); a mono variant's holds
    Y, and its PNG is grey (writing it failed)."""
    import OpenEXR
    from PIL import Image

    from sphere_patch.cli import main

    folder = os.path.join(ROOT, "scenes")
    text = open(os.path.join(folder, "icosphere.xml")).read()
    text = text.replace('value="meshes/', f'value="{folder}/meshes/')
    start, end = text.index("<integrator"), text.index("</integrator>") + len("</integrator>")
    aov = ('<integrator type="spherepatch_aov"><string name="aovs" value="dd:depth,nn:sh_normal"/>'
           '<integrator type="spherepatch_path" name="img"/></integrator>')
    scene = tmp_path / "aov.xml"
    scene.write_text(text[:start] + aov + text[end:])
    args = ["--spp", "2", "--resolution", "32x24", "--passes", "1"]
    assert main(["render", str(scene), "-o", str(tmp_path / "aov.exr")] + args) == 0
    with OpenEXR.File(str(tmp_path / "aov.exr")) as f:
        channels = {k: np.array(v.pixels) for k, v in f.channels().items()}
    # (OpenEXR reads the layer img's R, G, B as one array "img")
    assert sorted(channels) == ["dd.T", "img", "nn.X", "nn.Y", "nn.Z"]
    depth = channels["dd.T"]
    assert depth.shape == (24, 32) and depth.max() > 3         # the sphere and the floor
    # means of two unit normals: at most 1, and near 1 where both samples met one surface
    # (the sphere's normal turns by ~0.1 rad across a pixel here)
    length = np.linalg.norm(np.stack([channels[f"nn.{c}"] for c in "XYZ"], axis=-1), axis=-1)
    assert np.all(length < 1 + 1e-5) and np.median(length) > 0.99
    mono = tmp_path / "mono.exr"
    try:
        assert main(["render", str(scene), "-o", str(mono), "--variant", "llvm_ad_mono"] + args) == 0
    finally:
        mi.set_variant("llvm_ad_rgb")        # the command set the variant of this process
    with OpenEXR.File(str(mono)) as f:
        assert sorted(f.channels()) == ["dd.T", "img.Y", "nn.X", "nn.Y", "nn.Z"]
    assert Image.open(tmp_path / "mono.png").mode == "L"


def uv_texture(flip_v=False):
    """A bitmap whose red channel is u and green channel v (blue 0.5): every texture
    coordinate reads back as a colour, so a mirrored, swapped or shifted uv map changes it."""
    n = 64
    u = (np.arange(n) + 0.5) / n
    img = np.empty((n, n, 3), np.float32)
    img[..., 0] = u[None, :]
    img[..., 1] = (u[::-1] if flip_v else u)[:, None]
    img[..., 2] = 0.5
    return {"type": "bitmap", "bitmap": mi.Bitmap(img), "filter_type": "bilinear",
            "wrap_mode": "clamp", "raw": True}


@pytest.fixture(scope="module")
def uv_torus(tmp_path_factory):
    """The coarse torus (96 faces, exact normals, a unit sphere's size) as an OBJ with a
    planar projection for UVs: its triangles are large in uv, so any permutation of a face's
    corner uvs moves its texture by a large fraction of the face."""
    import trimesh


    v, f, n = refs.Torus().mesh(0)
    v = v / 3.0
    uv = 0.5 + 0.5 * v[:, :2]
    path = str(tmp_path_factory.mktemp("uv") / "torus.obj")
    trimesh.Trimesh(v, f, vertex_normals=n, visual=trimesh.visual.TextureVisuals(uv=uv),
                    process=False).export(path, include_normals=True)
    return path


@pytest.mark.parametrize("mesh", ["spot", "torus"])
@pytest.mark.parametrize("route", ["native", "drjit"])
def test_textures_follow_the_mesh_uvs(mesh, route, uv_torus, monkeypatch):
    """A texture that shows u in red and v in green, on spot (whose UVs are kept per corner
    through welding, seams included) and on the coarse torus (large faces in uv): exact mode
    under spherepatch_path is, per block and channel, within noise of Mitsuba's path on the
    tessellated mode (an ordinary mesh carrying the same UVs, within 1e-3 of the diagonal of
    the surface, interpolated by Mitsuba). Power: the same reference with v mirrored
    (v -> 1 - v, as a wrong uv map would give) fails by far; on the torus so does a face's
    corner uvs taken one corner off (on spot, with faces about a pixel wide, that moves the
    texture by under a pixel and the blocks cannot see it), and a u/v swap everywhere (the
    red and green channels differ)."""
    if route == "drjit":   # (the native shape's uvs, and the Dr.Jit route's query layer's)
        monkeypatch.setenv("SPHERE_PATCH_NATIVE", "0")
    filename = os.path.join(ROOT, "scenes", "meshes", "spot.obj") if mesh == "spot" else uv_torus

    def scene(mode, integrator, flip_v=False):
        obj = {"type": "spherepatch", "filename": filename,
               "bsdf": {"type": "diffuse", "reflectance": uv_texture(flip_v)}}
        if mode == "tessellated":
            obj.update(mode="tessellated", max_error_rel=1e-3)
        return mi.load_dict({
            "type": "scene", "integrator": {"type": integrator, "max_depth": 2},
            "sensor": {"type": "perspective", "fov": 30,
                       "to_world": mi.ScalarTransform4f().look_at([0, 0.1, 4.5], [0, 0.1, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 48, "height": 48, "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent"}},
            "obj": obj, "env": {"type": "constant"}})

    ours = passes(scene("exact", "spherepatch_path"), 4, 0, n=8)
    ref = passes(scene("tessellated", "path"), 4, 1000, n=8)
    mirrored = passes(scene("tessellated", "path", flip_v=True), 4, 2000, n=8)
    obj = ours.mean(axis=0)[..., 2] < 0.99                # the object, not the sky (1 in all)
    assert obj.sum() > 300 and np.all(np.isfinite(ours))
    for c in (0, 1):                                      # u in red, v in green
        assert np.abs(block_t(ours[..., c:c + 1], ref[..., c:c + 1])).max() < T_LIMIT, c
    assert np.abs(block_t(mirrored[..., 1:2], ref[..., 1:2])).max() > T_LIMIT
    # the texture is read: red and green vary over the object, beyond its shading
    ratio = ours.mean(axis=0)[obj][:, :2] / ours.mean(axis=0)[obj][:, 2:]
    assert np.all(np.percentile(ratio, 90, axis=0) - np.percentile(ratio, 10, axis=0) > 0.5)


@pytest.mark.usefixtures("drjit_route")
def test_vertex_shading_is_the_blended_vertex_normal(tmp_path):
    """``shading="vertex"`` shades with the normalised barycentric blend of the patch's vertex
    normals. On the coarse torus (96 faces, exact vertex normals) that blend differs from the
    true normal of r_s by up to 14 deg, so the option shows (on an icosphere with exact
    normals the two nearly coincide and an ignored option would pass). Reference: Mitsuba's
    ``path`` on the surface tessellated at 16 segments per patch edge, each vertex carrying
    the blend at its barycentrics (Mitsuba interpolates it linearly across a sub-triangle:
    off by the blend's curvature over 1/16 of a patch, far below the 14 deg). Per block within
    noise; the true-normal render (the option ignored) must be told apart from it."""
    import trimesh

    from sphere_patch.mesh.tessellate import barycentric_grid

    v, f, n = refs.Torus().mesh(0)
    v = v / 3.0                                        # a unit sphere's size for studio_scene
    m = sp.PatchMesh(v, f, n)
    path = str(tmp_path / "torus.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    seg = 16
    ij, tris = barycentric_grid(seg)
    bary = np.stack([ij[:, 0], ij[:, 1], seg - ij.sum(axis=1)], 1) / seg
    F, G = m.face_count, len(bary)
    face = np.repeat(np.arange(F), G)
    bb = np.tile(bary, (F, 1))
    blend = np.einsum("ni,nik->nk", bb, m.normals[m.faces[face]])
    blend /= np.linalg.norm(blend, axis=1, keepdims=True)
    true_n = m.normal(face, bb)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", blend, true_n), -1, 1))).max() > 5
    ref_path = str(tmp_path / "blend.ply")
    trimesh.Trimesh(m.evaluate(face, bb), (tris[None] + G * np.arange(F)[:, None, None]).reshape(-1, 3),
                    vertex_normals=blend, process=False).export(ref_path, vertex_normal=True)
    bsdf = {"type": "roughconductor", "material": "Al", "alpha": 0.2}
    integ = {"type": "path", "max_depth": 4}
    ref = passes(studio_scene({"type": "ply", "filename": ref_path, "face_normals": False,
                               "bsdf": bsdf}, integ), 4, 0)
    def ours(shading):
        return passes(studio_scene({"type": "spherepatch", "filename": path, "bsdf": bsdf},
                                   dict(integ, type="spherepatch_path", shading=shading)), 4, 1000)
    assert np.abs(block_t(ours("vertex"), ref)).max() < T_LIMIT     # measured 2.3
    assert np.abs(block_t(ours("true"), ref)).max() > T_LIMIT       # measured 18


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
