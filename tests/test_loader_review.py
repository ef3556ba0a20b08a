"""Issue 37, "Review the rest": what Mitsuba 3.9.1's loaders do to meshes at load time
(src/core/parser.cpp: ``transform_merge_equivalent`` deduplicates every node but emitters and
shapes, ``transform_merge_meshes`` hands the scene's top-level children to the ``merge``
shape; src/shapes/merge.cpp merges the meshes of equal BSDF, media, emitter and sensor that
have no mesh attributes; src/render/shape.cpp and mesh.cpp: ``traverse`` and ``write_ply``),
checked item by item on ``spherepatch`` shapes. The table "Mitsuba's loaders, item by item" of
docs/mitsuba.md lists each item with the test here that checks it."""

import numpy as np
import pytest

import mitsuba as mi

import sphere_patch as sp

from conftest import icosphere_ply


@pytest.fixture(autouse=True)
def _variant():
    mi.set_variant("llvm_ad_rgb")


def T():
    return mi.ScalarTransform4f()


def _rays(o, d):
    return mi.Ray3f(mi.Point3f(np.asarray(o, np.float32).T),
                    mi.Vector3f(np.asarray(d, np.float32).T))


def _down(xs, z=5.0):
    """Rays straight down (-z) from (x, 0, z) for each x."""
    o = np.array([[x, 0.0, z] for x in xs], float)
    return _rays(o, [[0, 0, -1]] * len(xs))


def _medium():
    # a fresh dict each time: equal parameters, so the loader deduplicates them into one
    return {"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.5}


def _native_count(scene):
    return sum(s.class_name() == "SpherePatchNative" for s in scene.shapes())


def test_identical_interior_media_and_a_shared_bsdf_keep_both_native_shapes(ico_file):
    """The loader merges the two equal nested media into one node and both shapes reference
    the same BSDF, so Mitsuba's merge key (BSDF, media, emitter, sensor) is equal for both:
    two meshes would become one. The native shapes are not meshes and both survive, each
    with the (shared) medium."""
    d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"}}
    for k in range(2):
        d[f"s{k}"] = {"type": "spherepatch", "filename": ico_file,
                      "bsdf": {"type": "ref", "id": "mat"}, "interior": _medium(),
                      "to_world": T().translate([3.0 * k, 0, 0])}
    scene = mi.load_dict(d)
    assert _native_count(scene) == 2
    shapes = [s for s in scene.shapes() if s.class_name() == "SpherePatchNative"]
    assert all(s.interior_medium() is not None for s in shapes)
    # the loader did deduplicate them (so the test is about the merge, not two media)
    assert shapes[0].interior_medium() is shapes[1].interior_medium()
    si = scene.ray_intersect(_down([0.0, 3.0, 1.5]))
    t = np.array(si.t)
    assert np.allclose(t[:2], 4.0, atol=1e-5) and np.isinf(t[2])


def test_identical_media_on_the_drjit_route_are_refused_not_lost(ico_file, drjit_route):
    """The same scene on the Dr.Jit route: the stand-ins are meshes, Mitsuba merges them
    away, and the load is refused by name (sphere_patch.mitsuba.checks.check_merged)."""
    d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"}}
    for k in range(2):
        d[f"s{k}"] = {"type": "spherepatch", "filename": ico_file,
                      "bsdf": {"type": "ref", "id": "mat"}, "interior": _medium(),
                      "to_world": T().translate([3.0 * k, 0, 0])}
    with pytest.raises(sp.SpherePatchError, match=r"merged.*'s0', 's1'.*optimize=False"):
        mi.load_dict(d)
    kept = mi.load_dict(d, optimize=False)
    assert sum(sp.mitsuba.checks.is_exact(s) for s in kept.shapes()) == 2


def test_native_shape_in_a_shapegroup_beside_a_rectangle_of_the_same_bsdf(ico_file):
    """A shapegroup's shapes are not top-level, so Mitsuba's merge never sees them; the
    rectangle that shares the group's referenced BSDF is not a mesh either. Under the
    default optimisation both instances of the native shape are hit where placed, and
    the rectangle too."""
    scene = mi.load_dict({
        "type": "scene",
        "mat": {"type": "diffuse", "id": "mat"},
        "group": {"type": "shapegroup",
                  "s": {"type": "spherepatch", "filename": ico_file,
                        "bsdf": {"type": "ref", "id": "mat"}}},
        "a": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([-3, 0, 0])},
        "b": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"},
              "to_world": T().translate([3, 0, 0]).scale(0.5)},
        "floor": {"type": "rectangle", "bsdf": {"type": "ref", "id": "mat"},
                  "to_world": T().translate([0, 0, -2]).scale(10)}})
    si = scene.ray_intersect(_down([-3.0, 3.0, 0.0]))
    t = np.array(si.t)
    assert np.allclose(t, [4.0, 4.5, 7.0], atol=1e-5)
    # the two sphere hits are on the smooth surface (|p - centre| = radius), not the floor
    p = np.array(si.p).T
    assert np.allclose(np.linalg.norm(p[0] - [-3, 0, 0]), 1.0, atol=1e-5)
    assert np.allclose(np.linalg.norm(p[1] - [3, 0, 0]), 0.5, atol=1e-5)


def _tess(filename, k):
    return {"type": "spherepatch", "filename": filename, "mode": "tessellated",
            "max_error_rel": 1e-3, "bsdf": {"type": "ref", "id": "mat"},
            "to_world": T().translate([3.0 * k, 0, 0])}


def _grid_rays(n=48):
    xs, ys = np.meshgrid(np.linspace(-1.5, 4.5, 2 * n), np.linspace(-1.5, 1.5, n))
    o = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 5.0)], axis=1)
    return _rays(o, [[0, 0, -1]] * len(o))


def test_tessellated_shapes_are_merged_as_mitsubas_own_and_nothing_is_lost(ico_file):
    """Tessellated shapes are Mitsuba meshes: two with the same BSDF are merged into one, as
    two of Mitsuba's own ``ply`` shapes are, and the merged mesh is hit exactly where the
    two unmerged ones are (the same t and normals over a grid of rays)."""
    def scene(kind, **kw):
        d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"}}
        for k in range(2):
            d[f"s{k}"] = (_tess(ico_file, k) if kind == "ours" else
                          {"type": "ply", "filename": ico_file,
                           "bsdf": {"type": "ref", "id": "mat"},
                           "to_world": T().translate([3.0 * k, 0, 0])})
        return mi.load_dict(d, **kw)

    merged, apart = scene("ours"), scene("ours", optimize=False)
    assert len(apart.shapes()) == 2
    assert len(merged.shapes()) == len(scene("ply").shapes()) == 1
    a, b = merged.ray_intersect(_grid_rays()), apart.ray_intersect(_grid_rays())
    hit_a, hit_b = np.array(a.is_valid()), np.array(b.is_valid())
    assert hit_a.sum() > 1000 and np.array_equal(hit_a, hit_b)
    assert np.allclose(np.array(a.t)[hit_a], np.array(b.t)[hit_b], atol=1e-5)
    assert np.allclose(np.array(a.sh_frame.n)[:, hit_a], np.array(b.sh_frame.n)[:, hit_b],
                       atol=1e-5)
    # and a render: the same image (same seed and paths; the merged mesh is the same
    # triangles)
    def img(s):
        d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"},
             "integrator": {"type": "path", "max_depth": 3},
             "sensor": {"type": "perspective", "fov": 40,
                        "to_world": T().look_at([1.5, -9, 2], [1.5, 0, 0], [0, 0, 1]),
                        "film": {"type": "hdrfilm", "width": 32, "height": 16,
                                 "rfilter": {"type": "box"}}},
             "env": {"type": "constant"}}
        for k in range(2):
            d[f"s{k}"] = _tess(ico_file, k)
        return np.array(mi.render(mi.load_dict(d, **s), spp=4, seed=3))
    x, y = img({}), img({"optimize": False})
    assert np.abs(x - y).max() < 1e-3 and x.mean() > 0


def test_traverse_keys_of_a_native_shape_hold_its_bsdf(ico_file):
    """``mi.traverse`` names a native shape's nested BSDF ``<id>.bsdf.*``, as for Mitsuba's
    own shapes, and ``params.update()`` reaches it."""
    scene = mi.load_dict({
        "type": "scene",
        "ball": {"type": "spherepatch", "filename": ico_file,
                 "bsdf": {"type": "diffuse", "reflectance": 0.7}}})
    params = mi.traverse(scene)
    assert "ball.bsdf.reflectance.value" in params.keys()
    # the native shape's geometry is baked in at load: no mesh buffers (docs/native.md)
    assert not any(k.startswith("ball.vertex_") or k == "ball.faces" for k in params.keys())
    params["ball.bsdf.reflectance.value"] = 0.1
    params.update()
    si = scene.ray_intersect(_down([0.0]))
    ctx = mi.BSDFContext()
    wo = mi.Vector3f(0, 0, 1)
    si.wi = mi.Vector3f(0, 0, 1)
    value = np.array(si.bsdf().eval(ctx, si, wo))
    assert np.allclose(value, 0.1 / np.pi, rtol=1e-4)


def test_traverse_keys_of_a_referenced_bsdf_on_native_shapes_as_on_mitsubas(ico_file):
    """A referenced BSDF keeps its id on a native shape, so mi.traverse keys it as Mitsuba's
    ply shape does (before: the inner mi.load_dict renamed it 'bsdf', keys 'bsdf.*' and
    'bsdf_1.*', also for a rectangle sharing it)."""
    def keys(kind):
        scene = mi.load_dict({
            "type": "scene",
            "m0": {"type": "diffuse", "id": "m0", "reflectance": 0.7},
            "m1": {"type": "diffuse", "id": "m1", "reflectance": 0.2},
            "s0": {"type": kind, "filename": ico_file, "bsdf": {"type": "ref", "id": "m0"}},
            "s1": {"type": kind, "filename": ico_file, "bsdf": {"type": "ref", "id": "m1"},
                   "to_world": T().translate([3, 0, 0])}})
        return {k for k in mi.traverse(scene).keys() if "reflectance" in k}

    assert keys("ply") == {"m0.reflectance.value", "m1.reflectance.value"}
    assert keys("spherepatch") == keys("ply")
    scene = mi.load_dict({
        "type": "scene", "m0": {"type": "diffuse", "id": "m0"},
        "s": {"type": "spherepatch", "filename": ico_file, "bsdf": {"type": "ref", "id": "m0"}},
        "r": {"type": "rectangle", "bsdf": {"type": "ref", "id": "m0"}}})
    assert [s.bsdf().id() for s in scene.shapes()] == ["m0", "m0"]


def test_write_ply_in_tessellated_mode_writes_the_tessellation(ico_file, tmp_path):
    """``Mesh.write_ply`` of a tessellated shape writes its tessellation, which Mitsuba's
    ``ply`` reads back as the same mesh; the native shape is no mesh and has none."""
    scene = mi.load_dict({"type": "scene", "mat": {"type": "diffuse", "id": "mat"},
                          "s": _tess(ico_file, 0)})
    shape = scene.shapes()[0]
    out = str(tmp_path / "tess.ply")
    shape.write_ply(out)
    back = mi.load_dict({"type": "ply", "filename": out})
    assert back.face_count() == shape.face_count() > 320
    assert np.allclose(np.array(back.vertex_positions_buffer()),
                       np.array(shape.vertex_positions_buffer()), atol=1e-6)
    native = mi.load_dict({"type": "scene",
                           "s": {"type": "spherepatch", "filename": ico_file}}).shapes()[0]
    assert native.class_name() == "SpherePatchNative" and not hasattr(native, "write_ply")


def test_write_ply_on_the_drjit_route_writes_the_control_mesh(ico_file, tmp_path, drjit_route):
    """write_ply of a Dr.Jit-route shape writes its control mesh (before: the stand-in's 8
    box corners and one degenerate triangle, silently)."""
    shape = mi.load_dict({"type": "scene",
                          "s": {"type": "spherepatch", "filename": ico_file}}).shapes()[0]
    out = str(tmp_path / "drjit.ply")
    shape.write_ply(out)
    assert mi.load_dict({"type": "ply", "filename": out}).face_count() == 320


def test_tessellated_shapes_with_ply_attributes_are_not_merged(tmp_path):
    """Mitsuba's merge leaves meshes with mesh attributes alone; tessellated shapes of a PLY
    with vertex colours carry them and are left alone too."""
    import trimesh
    from conftest import icosphere

    v, f, n = icosphere(1)
    colors = np.tile(np.array([[200, 30, 30, 255]], np.uint8), (len(v), 1))
    path = str(tmp_path / "col.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, vertex_colors=colors, process=False).export(
        path, vertex_normal=True)
    d = {"type": "scene", "mat": {"type": "diffuse", "id": "mat"}}
    for k in range(2):
        d[f"s{k}"] = _tess(path, k)
    shapes = mi.load_dict(d).shapes()
    assert len(shapes) == 2 and all(s.has_attribute("vertex_color") for s in shapes)
