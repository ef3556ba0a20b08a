"""The spherepatch shape in Mitsuba's scene graph, as a Mitsuba user meets it: typed and
checked properties, the default BSDF, scalar variants, ``mi.traverse`` and
``params.update()``, shapegroups, and the command line's sensor overrides.

Images compared here are rendered with the same seed and sample count, so the same sample
paths are traced: a scene changed through ``params.update()`` and the same scene loaded
fresh with the changed values give equal images (both build the surface from the same
float32 values, through the same code), while a stale scene differs by far more."""

import numpy as np
import pytest
import trimesh

import sphere_patch as sp
from sphere_patch.mitsuba.properties import PropertyError
from sphere_patch.tools.render import load_scene, render_pass
from sphere_patch.errors import SceneError

from conftest import icosphere, icosphere_ply, mesh_path
from helpers import studio_scene

#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")

mi = pytest.importorskip("mitsuba")


def T():
    return mi.ScalarTransform4f()


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


@pytest.fixture(scope="module")
def ico80(tmp_path_factory):
    """An 80-face icosphere with exact normals (PLY)."""
    return icosphere_ply(tmp_path_factory.mktemp("ico80"), 1)


def load_error_of(load, *args):
    with pytest.raises(Exception) as info:
        load(*args)
    return str(info.value)


def load_error(d):
    return load_error_of(mi.load_dict, d)


# ---- properties -----------------------------------------------------------------------
@pytest.mark.parametrize("name, value, expected", [
    ("flip_normals", "false", "boolean"), ("sharp_boundaries", 1, "boolean"),
    ("crease_angle", "30", "float"), ("normals", True, "string"), ("to_world", 1.0, "transform"),
])
def test_a_property_of_the_wrong_type_is_named(name, value, expected):
    """As Mitsuba's obj shape says for <string name="flip_normals" value="false"/> (which
    Python's bool() would have taken for True)."""
    native = load_error({"type": "obj", "filename": mesh_path("spot.obj"), "flip_normals": "false"})
    assert 'The property "flip_normals" has the wrong type (expected boolean, got string)' in native
    msg = load_error({"type": "spherepatch", "filename": mesh_path("spot.obj"), name: value})
    assert f'the property "{name}" has the wrong type (expected {expected}' in msg


def test_the_xml_of_the_issue_fails_naming_the_property(ico80):
    """<string name="flip_normals" value="false"/> once flipped the surface silently."""
    def xml(body):
        return load_error_of(mi.load_string, f'<scene version="3.0.0">{body}</scene>')
    msg = xml(f'<shape type="spherepatch"><string name="filename" value="{ico80}"/>'
              '<string name="flip_normals" value="false"/></shape>')
    assert 'the property "flip_normals" has the wrong type (expected boolean, got string ' \
           '"false"); write <boolean name="flip_normals"' in msg
    msg = xml('<integrator type="spherepatch_path"><string name="max_depth" value="six"/>'
              '</integrator>')
    assert 'the property "max_depth" has the wrong type (expected integer' in msg


def test_unreferenced_properties_fail_as_in_mitsuba():
    native = load_error({"type": "obj", "filename": mesh_path("spot.obj"), "radius": 1.0})
    ours = load_error({"type": "spherepatch", "filename": mesh_path("spot.obj"), "radius": 1.0})
    for msg in (native, ours):
        assert "unreferenced property" in msg and '"radius"' in msg
    msg = load_error({"type": "spherepatch_path", "maxdepth": 6})
    assert "unreferenced property" in msg and '"maxdepth"' in msg


def test_integrator_properties_are_typed():
    msg = load_error({"type": "spherepatch_path", "max_depth": "six"})
    assert 'spherepatch_path: the property "max_depth" has the wrong type (expected integer, ' \
           'got string "six")' in msg and "invalid literal" not in msg
    msg = load_error({"type": "spherepatch_path", "hide_emitters": "true"})
    assert '"hide_emitters" has the wrong type (expected boolean' in msg


def test_default_bsdf_is_mitsubas_diffuse(ico80):
    """Without a BSDF the shape renders as with Mitsuba's default (diffuse, 0.5), the same
    paths with the same seed; a different reflectance does not."""
    def image(bsdf):
        obj = {"type": "spherepatch", "filename": ico80}
        if bsdf is not None:
            obj["bsdf"] = bsdf
        return render_pass(studio_scene(obj, {"type": "spherepatch_path", "max_depth": 3}), 2, 5)
    none = image(None)
    assert np.array_equal(none, image({"type": "diffuse"}))
    assert np.abs(none - image({"type": "diffuse", "reflectance": 0.3})).max() > 0.05
    shape = mi.load_dict({"type": "spherepatch", "filename": ico80})
    assert "reflectance.value" in "".join(mi.traverse(shape).keys())


@pytest.mark.parametrize("first", ["integrator", "shape"])
def test_scalar_variant_is_refused_whichever_plugin_comes_first(first, ico80):
    scene = {"type": "scene"}
    parts = {"integrator": {"type": "spherepatch_path"},
             "shape": {"type": "spherepatch", "filename": ico80}}
    scene[first] = parts[first]
    try:
        mi.set_variant("scalar_rgb")
        sp.register()
        msg = load_error(scene)
    finally:
        mi.set_variant("llvm_ad_rgb")
    plugin = "spherepatch_path" if first == "integrator" else "spherepatch"
    assert f"{plugin}: the Mitsuba variant 'scalar_rgb' is scalar" in msg
    assert "mi.set_variant('llvm_ad_rgb')" in msg and "not found" not in msg


# ---- mi.traverse and params.update() --------------------------------------------------
def ico_scene(path, to_world=None, reflectance=(0.5, 0.5, 0.5)):
    obj = {"type": "spherepatch", "filename": path, "to_world": to_world or T(),
           "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(reflectance)}}}
    return studio_scene(obj, {"type": "spherepatch_path", "max_depth": 4})


def image(scene):
    return render_pass(scene, 4, 3)


def test_traverse_exposes_the_shape_like_a_native_mesh(ico80):
    scene = ico_scene(ico80)
    shape = [s for s in scene.shapes() if s.id() == "obj"]
    assert len(shape) == 1 and isinstance(shape[0], sp.mitsuba.registry.shape_class())
    params = mi.traverse(scene)
    for key in ("obj.bsdf.reflectance.value", "obj.to_world", "obj.vertex_positions",
                "obj.vertex_normals", "obj.faces"):
        assert key in params, key
    v, f, n = icosphere(1)
    # the control mesh (42 vertices), not the prisms nor the bounding box's corners
    assert np.allclose(np.array(params["obj.vertex_positions"]).reshape(-1, 3), v, atol=1e-6)
    assert np.allclose(np.array(params["obj.vertex_normals"]).reshape(-1, 3), n, atol=1e-6)
    assert np.array_equal(np.array(params["obj.faces"]).reshape(-1, 3), f)


def test_the_id_survives_xml(ico80, tmp_path):
    xml = tmp_path / "s.xml"
    xml.write_text(f'<scene version="3.0.0"><shape type="spherepatch" id="cow">'
                   f'<string name="filename" value="{ico80}"/></shape></scene>')
    scene = mi.load_file(str(xml), parallel=False)
    assert [s.id() for s in scene.shapes()] == ["cow"]
    assert "cow.bsdf.reflectance.value" in mi.traverse(scene)


def test_update_renders_the_changed_scene(ico80, tmp_path):
    """Reflectance, then placement, then the control mesh's vertices changed through
    params.update(): each render equals a fresh load of the changed scene (same seed) and
    differs from the render before the change (so a stale cache would fail)."""
    scene = ico_scene(ico80)
    params = mi.traverse(scene)
    before = image(scene)

    params["obj.bsdf.reflectance.value"] = mi.Color3f(0.2, 0.7, 0.3)
    params.update()
    now = image(scene)
    assert np.array_equal(now, image(ico_scene(ico80, reflectance=(0.2, 0.7, 0.3))))
    assert np.abs(now - before).max() > 0.1
    before = now

    to_world = T().translate([0.3, 0.0, 0.2]).scale(0.8)
    params["obj.to_world"] = to_world
    params.update()
    now = image(scene)
    fresh = ico_scene(ico80, to_world, (0.2, 0.7, 0.3))
    assert np.array_equal(now, image(fresh))
    assert np.abs(now - before).max() > 0.1
    # the scene's bounds (which emitters such as directional lights place rays by) follow
    assert np.array_equal(np.array(scene.bbox().max), np.array(fresh.bbox().max))
    assert np.array_equal(np.array(scene.bbox().min), np.array(fresh.bbox().min))
    before = now

    v = np.array(params["obj.vertex_positions"]).reshape(-1, 3) * np.float32([1.2, 1.0, 0.9])
    params["obj.vertex_positions"] = mi.Float(v.ravel())
    params.update()
    now = image(scene)
    n = np.array(params["obj.vertex_normals"]).reshape(-1, 3)
    path = str(tmp_path / "stretched.ply")
    trimesh.Trimesh(v, icosphere(1)[1], vertex_normals=n, process=False).export(
        path, vertex_normal=True)
    assert np.array_equal(now, image(ico_scene(path, to_world, (0.2, 0.7, 0.3))))
    assert np.abs(now - before).max() > 0.1


def test_update_of_a_mesh_without_normals_recomputes_them(tmp_path):
    """A file without normals: vertex_normals is empty (as on a native mesh without them),
    and moved vertices get the Gouraud normals a fresh load of the moved mesh computes."""
    v, f, _ = icosphere(1)
    path = str(tmp_path / "plain.ply")
    trimesh.Trimesh(v, f, process=False).export(path)
    scene = ico_scene(path)
    params = mi.traverse(scene)
    assert len(params["obj.vertex_normals"]) == 0
    before = image(scene)
    moved = np.array(params["obj.vertex_positions"]).reshape(-1, 3) * np.float32([1.0, 1.3, 1.0])
    params["obj.vertex_positions"] = mi.Float(moved.ravel())
    params.update()
    now = image(scene)
    path2 = str(tmp_path / "moved.ply")
    trimesh.Trimesh(moved, f, process=False).export(path2)
    assert np.array_equal(now, image(ico_scene(path2)))
    assert np.abs(now - before).max() > 0.1


def test_a_bad_control_mesh_update_is_named(ico80):
    scene = ico_scene(ico80)
    params = mi.traverse(scene)
    params["obj.vertex_positions"] = mi.Float(np.zeros(9, np.float32))
    with pytest.raises(SceneError, match="vertex_positions holds 9 values"):
        params.update()


# ---- shapegroups ----------------------------------------------------------------------
def group_scene(path, **extra):
    return {"type": "scene",
            "g": {"type": "shapegroup", "s": {"type": "spherepatch", "filename": path, **extra}},
            "a": {"type": "instance", "shapegroup": {"type": "ref", "id": "g"}},
            "b": {"type": "instance", "to_world": T().translate([2.5, 0, 0]),
                  "shapegroup": {"type": "ref", "id": "g"}}}


def test_exact_spherepatch_in_a_shapegroup_is_refused_at_load(ico80, tmp_path):
    """Mitsuba 3.9.1 hands Python only the Instances (scene.shapes()); the shapes inside a
    group are found by traversing the scene graph, and refused, naming the remedy."""
    msg = load_error(group_scene(ico80))
    assert "inside a shapegroup 'g'" in msg and '<string name="mode" value="tessellated"/>' in msg
    xml = tmp_path / "g.xml"
    xml.write_text(f'<scene version="3.0.0"><shape type="shapegroup" id="g">'
                   f'<shape type="spherepatch"><string name="filename" value="{ico80}"/>'
                   '</shape></shape>'
                   '<shape type="instance"><ref id="g"/></shape></scene>')
    with pytest.raises(Exception, match="inside a shapegroup"):
        mi.load_file(str(xml), parallel=False)


@pytest.mark.parametrize("mode", ["exact", "tessellated"])
def test_a_sensor_nested_in_a_spherepatch_is_refused(ico80, mode):
    """A Mitsuba shape hands a nested sensor (an irradiancemeter) to the scene; ours is not
    handed over (the scene had no sensor, or the next one), so it is refused, named."""
    extra = {} if mode == "exact" else {"mode": "tessellated", "max_error_rel": 1e-3}
    msg = load_error({"type": "scene", "s": {
        "type": "spherepatch", "filename": ico80, **extra,
        "meter": {"type": "irradiancemeter", "film": {"type": "hdrfilm", "width": 1, "height": 1}}}})
    assert "sensor nested in a spherepatch shape ('meter')" in msg


def test_tessellated_spherepatch_in_a_shapegroup_still_loads(ico80):
    scene = mi.load_dict(group_scene(ico80, mode="tessellated", max_error_rel=1e-3))
    lo, hi = np.array(scene.bbox().min), np.array(scene.bbox().max)
    # two unit spheres, the second 2.5 along x (the tessellation is within 1e-3 x diagonal)
    assert np.allclose(lo, [-1, -1, -1], atol=4e-3) and np.allclose(hi, [3.5, 1, 1], atol=4e-3)


# ---- sphere-patch render --spp / --resolution ------------------------------------------
SCENE = """<scene version="3.0.0">
    <integrator type="spherepatch_path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0,-4,1" target="0,0,0" up="0,0,1"/></transform>
        <sampler type="independent"><integer name="sample_count" value="{spp}"/></sampler>
        <film type="hdrfilm"><integer name="width" value="{w}"/><integer name="height" value="{h}"/>
            <rfilter type="box"/></film>
    </sensor>
    <shape type="spherepatch"><string name="filename" value="{mesh}"/></shape>
    <emitter type="constant"/>
</scene>"""


def test_render_overrides_a_sensor_without_defaults(ico80, tmp_path):
    """--spp/--resolution on a scene declaring no <default>: the image equals that of the
    scene written with those values (same seed; a box filter puts each sample in one pixel,
    which one thread fills, so the sums are taken in the same order)."""
    plain = tmp_path / "plain.xml"
    plain.write_text(SCENE.format(spp=64, w=64, h=48, mesh=ico80))
    written = tmp_path / "written.xml"
    written.write_text(SCENE.format(spp=2, w=40, h=20, mesh=ico80))
    ours = render_pass(load_scene(plain, spp=2, resolution=(40, 20)), 2, 7)
    assert ours.shape == (20, 40, 3)
    assert np.array_equal(ours, render_pass(load_scene(written), 2, 7))
    from sphere_patch.cli import main
    out = tmp_path / "o.exr"
    assert main(["render", str(plain), "-o", str(out), "--spp", "2", "--resolution", "40x20",
                 "--passes", "1"]) == 0
    assert out.exists()


def test_loaders_are_serial_unless_asked():
    """mi.load_* after import sphere_patch pass parallel=False unless the caller says
    otherwise (a spherepatch built on Mitsuba's loader threads crashed inside Dr.Jit)."""
    from sphere_patch.mitsuba import plugins

    seen = []
    def load(d, **kwargs):
        seen.append(kwargs.get("parallel"))
        return mi.load_dict.__wrapped__(d, **kwargs)
    checked = plugins._checked_load(load)
    checked({"type": "scene"})
    checked({"type": "scene"}, parallel=True)
    assert seen == [False, True]
    assert hasattr(mi.load_dict, "__wrapped__") and hasattr(mi.load_file, "__wrapped__")


@pytest.mark.parametrize("shared", ["nested", "referenced"])
def test_a_shape_merged_away_by_scene_optimisation_is_refused(shared, ico80):
    """On the Dr.Jit route the exact shape's stand-in is an ``mi.Mesh``, and the loaders'
    default optimisation merges meshes that share a BSDF: the scene would render without
    the smooth surfaces. The load is refused, naming the shapes and optimize=False; with it
    every shape is there (the native shape is never merged: test_native.py)."""
    T = mi.ScalarTransform4f

    def scene(**kw):
        d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"}}
        for k in range(2):
            bsdf = {"type": "ref", "id": "mat"} if shared == "referenced" else {"type": "diffuse"}
            d[f"s{k}"] = {"type": "spherepatch", "filename": ico80, "bsdf": bsdf,
                          "to_world": T().translate([3.0 * k, 0, 0])}
        return mi.load_dict(d, **kw)

    with pytest.raises(sp.SpherePatchError, match=r"merged.*'s0', 's1'.*optimize=False"):
        scene()
    kept = scene(optimize=False)
    assert sum(sp.mitsuba.checks.is_exact(s) for s in kept.shapes()) == 2
