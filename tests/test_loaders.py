"""The mesh loaders' properties (issue 37), each against Mitsuba's own ``obj`` / ``ply`` shape
of the same file (sphere_patch.mitsuba.loaders): flip_tex_coords, face_normals, flip_normals and
to_world (orientation), PLY vertex and face attributes, unreferenced properties.

Compared where both meshes have the file's own vertices: a tessellation's patch corners are
the control mesh's vertices (the surface interpolates them), so there uv and attributes are
the file's exactly; elsewhere the orientation is compared by rays."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import sphere_patch as sp
from sphere_patch.mesh import prepare as _mesh

from conftest import icosphere, mesh_path

mi = pytest.importorskip("mitsuba")

#: float32 positions and uv as both meshes store them
TOL = 1e-5


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


def T():
    return mi.ScalarTransform4f()


def write_ply(path, vertex_fields, faces, face_fields=()):
    """A binary PLY: ``vertex_fields`` and ``face_fields`` [(name, (N,) array)], float32 each
    (``uchar`` where the array is uint8), and the triangles ``faces``."""
    def struct(fields):
        return np.dtype([(name, "u1" if a.dtype == np.uint8 else "<f4") for name, a in fields])

    vs = struct(vertex_fields)
    fs = np.dtype([("n", "u1"), ("i", "<i4", (3,))] + struct(face_fields).descr)
    V = np.zeros(len(vertex_fields[0][1]), vs)
    for name, a in vertex_fields:
        V[name] = a
    F = np.zeros(len(faces), fs)
    F["n"], F["i"] = 3, faces
    for name, a in face_fields:
        F[name] = a
    kind = {"u1": "uchar", "<f4": "float"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(V)}"]
    header += [f"property {kind[vs[k].str.replace('|', '')]} {k}" for k in vs.names]
    header += [f"element face {len(F)}", "property list uchar int vertex_indices"]
    header += [f"property float {name}" for name, _ in face_fields]
    with open(path, "wb") as f:
        f.write(("\n".join(header + ["end_header"]) + "\n").encode())
        f.write(V.tobytes() + F.tobytes())
    return str(path)


@pytest.fixture(scope="module")
def spot_files(tmp_path_factory):
    """spot.obj, and the same vertices, faces and uv as a PLY (u, v fields)."""
    v, f, _, uv = _mesh.read_mesh_file(mesh_path("spot.obj"))
    folder = tmp_path_factory.mktemp("spot")
    ply = write_ply(folder / "spot_uv.ply", [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2]),
                                             ("u", uv[:, 0]), ("v", uv[:, 1])], f)
    return {"obj": mesh_path("spot.obj"), "ply": ply}


def ours(filename, **props):
    d = {"type": "spherepatch", "filename": filename, "mode": "tessellated",
         "max_error_rel": 3e-3}
    d.update(props)
    return mi.load_dict(d)


def buffers(shape, *keys):
    params = mi.traverse(shape)
    dims = {"faces": 3, "vertex_positions": 3, "vertex_normals": 3, "vertex_texcoords": 2}
    return [np.array(params[k], np.float64).reshape(-1, dims.get(k, 1)) if k in dims
            else np.array(params[k], np.float64) for k in keys]


def same_pairs_at(p_ref, x_ref, p, x, scale):
    """Largest difference, over every reference vertex (position ``p_ref``, value ``x_ref``),
    between its value and the nearest value among the vertices ``p`` at its position (within
    TOL * scale); and how many reference vertices have a vertex there at all."""
    near = cKDTree(p).query_ball_point(p_ref, TOL * scale)
    worst, found = 0.0, 0
    for i, js in enumerate(near):
        if js:
            found += 1
            worst = max(worst, float(np.abs(x[js] - x_ref[i]).max(axis=1).min()))
    return worst, found


# ---------------------------------------------------------------------------------------
# flip_tex_coords


@pytest.mark.parametrize("flip", [None, True, False])
@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_flip_tex_coords_as_mitsubas_loader(fmt, flip, spot_files):
    """At every vertex of Mitsuba's ``obj`` / ``ply`` of the file, the tessellated shape has
    a vertex with the same uv (at UV seams, one of the copies there), and every one of its
    vertices at a file vertex has one of Mitsuba's uv there: with Mitsuba's default (obj:
    flipped, ply: not) and with the property given either way. The exact mode's corner uv
    (the prepared mesh's, which both modes are built from) agree too."""
    filename = spot_files[fmt]
    extra = {} if flip is None else {"flip_tex_coords": flip}
    native = mi.load_dict({"type": fmt, "filename": filename, **extra})
    p_ref, uv_ref = buffers(native, "vertex_positions", "vertex_texcoords")
    scale = float(np.linalg.norm(np.ptp(p_ref, axis=0)))
    shape = ours(filename, **extra)
    p, uv = buffers(shape, "vertex_positions", "vertex_texcoords")
    worst, found = same_pairs_at(p_ref, uv_ref, p, uv, scale)
    assert found == len(p_ref) and worst < TOL, (worst, found)
    at_file = cKDTree(p_ref).query(p)[0] < TOL * scale
    worst, found = same_pairs_at(p[at_file], uv[at_file], p_ref, uv_ref, scale)
    assert found == at_file.sum() > len(p_ref) / 2 and worst < TOL
    # and the file's v would not do: Mitsuba's obj flips it (v differs by far more than TOL)
    flipped = (fmt == "obj") if flip is None else flip
    assert same_pairs_at(p_ref, uv_ref, p, np.column_stack([uv[:, 0], 1 - uv[:, 1]]),
                         scale)[0] > 0.1
    if flip is None:
        assert flipped == sp.mitsuba.loaders.flip_tex_coords_default(filename)
        # the exact (native) shape's interactions carry the same uv: rays through the box
        # meet both shapes at nearly the same point, with nearly the same uv (off seams)
        exact = mi.load_dict({"type": "scene",
                              "s": {"type": "spherepatch", "filename": filename}})
        tess = mi.load_dict({"type": "scene", "s": shape})
        rng = np.random.default_rng(3)
        lo, hi = p_ref.min(0), p_ref.max(0)
        o = 0.5 * (lo + hi) + scale * np.array([0.3, 0.4, 1.5])
        d = rng.uniform(lo, hi, size=(4000, 3)) - o
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ray = mi.Ray3f(mi.Point3f(np.tile(o, (4000, 1)).T.astype(np.float32)),
                       mi.Vector3f(d.T.astype(np.float32)))
        a, b = exact.ray_intersect(ray), tess.ray_intersect(ray)
        both = np.array(a.is_valid()) & np.array(b.is_valid())
        near = np.linalg.norm(np.array(a.p).T - np.array(b.p).T, axis=1) < 1e-3 * scale
        duv = np.abs(np.array(a.uv).T - np.array(b.uv).T).max(axis=1)[both & near]
        assert len(duv) > 1000 and np.median(duv) < 1e-3 and np.mean(duv < 1e-2) > 0.95


def test_flip_tex_coords_defaults_by_format():
    d = sp.mitsuba.loaders.flip_tex_coords_default
    assert d("a.obj") and d("B.OBJ") and d("c.glb") and d("c.gltf")
    assert not d("a.ply") and not d("a.stl") and not d("a.off")


def test_textured_render_is_mitsubas(spot_files):
    """spot with a texture whose v matters (red on top of the image, blue below), rendered
    in tessellated mode, against Mitsuba's ``obj`` of the same tessellation written back as
    an OBJ (v in the OBJ convention, which Mitsuba's loader flips): the same picture; with
    the file's v (flip_tex_coords=false) it is mirrored, and far off."""
    folder = spot_files["ply"].rsplit("/", 1)[0]
    texture = np.zeros((2, 1, 3), np.float32)
    texture[0, 0], texture[1, 0] = (0.9, 0.05, 0.05), (0.05, 0.05, 0.9)
    bsdf = {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(texture),
                                              "filter_type": "nearest", "raw": True}}
    shape = ours(spot_files["obj"], bsdf=bsdf)
    p, uv, faces = buffers(shape, "vertex_positions", "vertex_texcoords", "faces")
    obj = f"{folder}/spot_tessellated.obj"
    with open(obj, "w") as f:
        f.write("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in p))
        f.write("".join(f"vt {a:.9g} {1 - b:.9g}\n" for a, b in uv))
        f.write("".join(f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in faces.astype(int) + 1))

    def render(shape_dict):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "aov", "aovs": "a:albedo"},
            "sensor": {"type": "perspective", "fov": 35,
                       "to_world": T().look_at([2.2, 1.0, 2.2], [0, 0.1, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 40, "height": 40,
                                "rfilter": {"type": "box"}}},
            "s": shape_dict})
        return np.array(mi.render(scene, spp=4))[..., :3]

    mine = render({"type": "spherepatch", "filename": spot_files["obj"],
                   "mode": "tessellated", "max_error_rel": 3e-3, "bsdf": bsdf})
    ref = render({"type": "obj", "filename": obj, "bsdf": bsdf})
    mirrored = render({"type": "spherepatch", "filename": spot_files["obj"],
                       "mode": "tessellated", "max_error_rel": 3e-3, "bsdf": bsdf,
                       "flip_tex_coords": False})
    covered = ref.sum(axis=2) > 0.1
    assert covered.mean() > 0.2
    assert np.abs(mine - ref)[covered].mean() < 0.02
    assert np.abs(mirrored - ref)[covered].mean() > 0.2


# ---------------------------------------------------------------------------------------
# face_normals, flip_normals, to_world


def hits(shape_dict, centre=(0.0, 0.0, 0.0), count=64):
    """Rays from a sphere of radius 8 around ``centre`` towards it: (valid, geometric
    normal . direction to the ray's origin, shading normal . same, si)."""
    scene = mi.load_dict({"type": "scene", "s": shape_dict})
    rng = np.random.default_rng(7)
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.asarray(centre) + 8 * d
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)),
                                      mi.Vector3f(*(-d).T.astype(np.float32))))
    n, sh = np.array(si.n).T, np.array(si.sh_frame.n).T
    return (np.array(si.is_valid()), np.einsum("ij,ij->i", n, d), np.einsum("ij,ij->i", sh, d),
            si)


def test_face_normals_flat_in_tessellated_mode_refused_in_exact(ico_file):
    """As Mitsuba's ply with face_normals: no vertex normals, shading normal = geometric
    normal of the hit triangle. The exact surface cannot be faceted: refused by name."""
    native = mi.load_dict({"type": "ply", "filename": ico_file, "face_normals": True})
    shape = ours(ico_file, face_normals=True)
    assert not native.has_vertex_normals() and not shape.has_vertex_normals()
    assert shape.has_face_normals() == native.has_face_normals()
    for d in ({"type": "ply", "filename": ico_file, "face_normals": True},
              {"type": "spherepatch", "filename": ico_file, "mode": "tessellated",
               "max_error_rel": 3e-3, "face_normals": True}):
        valid, n, sh, si = hits(d)
        assert valid.all()
        np.testing.assert_allclose(np.array(si.sh_frame.n), np.array(si.n), atol=1e-6)
    # smooth without it: the shading normal is not the triangle's
    valid, n, sh, si = hits({"type": "spherepatch", "filename": ico_file,
                             "mode": "tessellated", "max_error_rel": 3e-3})
    assert np.abs(np.array(si.sh_frame.n) - np.array(si.n)).max() > 1e-4
    with pytest.raises(Exception, match="face_normals=true cannot apply to the smooth surface"):
        mi.load_dict({"type": "spherepatch", "filename": ico_file, "face_normals": True})
    mi.load_dict({"type": "spherepatch", "filename": ico_file, "face_normals": False})


@pytest.mark.parametrize("placement", ["none", "affine", "mirror"])
@pytest.mark.parametrize("flip", [False, True])
def test_orientation_as_mitsubas_loader(flip, placement, ico_file):
    """With flip_normals and to_world as given to Mitsuba's ply of the same file, rays from
    outside meet the tessellated shape's surface on the same side: the shading normal (from
    the vertex normals) and, for a to_world that keeps handedness, the geometric one (the
    face's winding). A mirroring to_world is where they part: Mitsuba keeps the winding, so
    its faces turn inwards while its (transformed) vertex normals stay outwards; ours keeps
    the two together (the winding is reversed with the mirror, sphere_patch.mitsuba.shape.
    placed_patch_mesh), on the shading normal's side."""
    M = {"none": T(), "affine": T().translate([0.5, 0, 0]).rotate([1, 1, 0], 30).scale([1, 2, 1]),
         "mirror": T().translate([0.5, 0, 0]).scale([-1, 1, 1])}[placement]
    props = {"filename": ico_file, "flip_normals": flip, "to_world": M}
    valid_ref, n_ref, sh_ref, _ = hits({"type": "ply", **props}, centre=(0.5, 0, 0))
    valid, n, sh, _ = hits({"type": "spherepatch", "mode": "tessellated",
                            "max_error_rel": 3e-3, **props}, centre=(0.5, 0, 0))
    assert valid_ref.all() and valid.all()
    side = -1 if flip else 1
    assert (np.sign(sh) == side).all() and (np.sign(sh_ref) == side).all()
    assert (np.sign(n) == side).all()
    assert (np.sign(n_ref) == (-side if placement == "mirror" else side)).all()


# ---------------------------------------------------------------------------------------
# PLY attributes


@pytest.fixture(scope="module")
def colored_ply(tmp_path_factory):
    """The 320-face icosphere with exact normals, a float RGB colour per vertex (red for
    x > 0, blue for x < 0, a ramp between), a one-channel vertex attribute and a face one."""
    v, f, n = icosphere(2)
    t = np.clip(0.5 + v[:, 0], 0, 1)
    fields = [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2]),
              ("nx", n[:, 0]), ("ny", n[:, 1]), ("nz", n[:, 2]),
              ("r", 0.05 + 0.85 * t), ("g", np.full(len(v), 0.05)), ("b", 0.9 - 0.85 * t),
              ("temperature_x", v[:, 2] + 2.0)]
    face = [("heat_x", np.arange(len(f), dtype=np.float64))]
    return write_ply(tmp_path_factory.mktemp("colored") / "colored.ply", fields, f, face)


@pytest.mark.parametrize("flip", [False, True])
def test_ply_attributes_carried_into_tessellated_mode(flip, colored_ply):
    """The attributes Mitsuba's ply gives the file (names and values) are the tessellated
    mesh's: at the file's vertices the same values (also with flip_normals and a to_world,
    which reorder the patches' corners), each triangle its patch's face value, and
    has_attribute / eval_attribute answer as on Mitsuba's mesh."""
    M = T().translate([0.3, 0, 0]).rotate([0, 0, 1], 40)
    props = {"filename": colored_ply, "flip_normals": flip, "to_world": M}
    native = mi.load_dict({"type": "ply", **props})
    shape = ours(colored_ply, flip_normals=flip, to_world=M)
    names = {k for k in mi.traverse(native).keys()
             if k.startswith(("vertex_", "face_")) and k not in sp.mitsuba.loaders.MESH_BUFFERS}
    assert names == {"vertex_color", "vertex_temperature", "face_heat"}
    assert names <= set(mi.traverse(shape).keys())
    for name in names:
        assert shape.has_attribute(name)
    assert not shape.has_attribute("vertex_nothing")
    p_ref, = buffers(native, "vertex_positions")
    p, = buffers(shape, "vertex_positions")
    scale = float(np.linalg.norm(np.ptp(p_ref, axis=0)))
    for name, dim in (("vertex_color", 3), ("vertex_temperature", 1)):
        ref = np.array(mi.traverse(native)[name], np.float64).reshape(-1, dim)
        x = np.array(mi.traverse(shape)[name], np.float64).reshape(-1, dim)
        assert len(x) == len(p)
        worst, found = same_pairs_at(p_ref, ref, p, x, scale)
        assert found == len(p_ref) and worst < 1e-6, name
    # a ray at each file face's centroid direction meets a triangle of that face's patch
    v, f, _ = icosphere(2)
    centre = np.asarray(M.matrix)[:3, 3]
    d = v[f].mean(axis=1)
    d = (np.asarray(M.matrix)[:3, :3] @ d.T).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for s in (native, shape):
        scene = mi.load_dict({"type": "scene", "s": s})
        o = centre + 8 * d
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)),
                                          mi.Vector3f(*(-d).T.astype(np.float32))))
        assert np.array(si.is_valid()).all()
        heat = np.array(s.eval_attribute_1("face_heat", si))
        np.testing.assert_array_equal(heat, np.arange(len(f)))
        color = np.array(s.eval_attribute_3("vertex_color", si))
        if s is native:
            color_ref = color
    assert np.abs(color - color_ref).max() < 0.05    # the centroid's colour, on two surfaces


def test_attribute_texture_renders_as_on_mitsubas_mesh(colored_ply):
    """A ``mesh_attribute`` texture of vertex_color: the tessellated shape renders as
    Mitsuba's ply of the file does (red right, blue left), within the difference of the
    surfaces."""
    def render(shape_dict):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "aov", "aovs": "a:albedo"},
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": T().look_at([0, -4, 0], [0, 0, 0], [0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 32, "height": 32,
                                "rfilter": {"type": "box"}}},
            "s": {**shape_dict, "bsdf": {"type": "diffuse", "reflectance": {
                "type": "mesh_attribute", "name": "vertex_color"}}}})
        return np.array(mi.render(scene, spp=4))[..., :3]

    ref = render({"type": "ply", "filename": colored_ply})
    mine = render({"type": "spherepatch", "filename": colored_ply, "mode": "tessellated",
                   "max_error_rel": 3e-3})
    covered = ref.sum(axis=2) > 0.1
    assert covered.mean() > 0.3
    assert np.abs(mine - ref)[covered].mean() < 0.03
    right, left = mine[14:18, 22:26].mean(axis=(0, 1)), mine[14:18, 6:10].mean(axis=(0, 1))
    assert right[0] > 3 * right[2] and left[2] > 3 * left[0]


def test_ply_attributes_refused_in_exact_mode(colored_ply, ico_file):
    with pytest.raises(Exception, match="PLY file has mesh attributes .*vertex_color.*"
                                        "mode 'exact' cannot carry"):
        mi.load_dict({"type": "spherepatch", "filename": colored_ply})
    assert sp.mitsuba.loaders.ply_extra_fields(ico_file) == []    # a plain PLY loads as before
    mi.load_dict({"type": "spherepatch", "filename": ico_file})


# ---------------------------------------------------------------------------------------
# properties


def test_new_properties_typed_and_unknown_ones_unreferenced(ico_file):
    """flip_tex_coords and face_normals are read (typed, as Mitsuba's loaders read them);
    a misspelt one is still reported by Mitsuba as unreferenced, in both modes."""
    for mode in ({}, {"mode": "tessellated", "max_error_rel": 3e-3}):
        d = {"type": "spherepatch", "filename": ico_file, **mode}
        mi.load_dict({**d, "flip_tex_coords": True, "face_normals": False})
        with pytest.raises(Exception, match='(?s)unreferenced property.*"flip_texcoords"'):
            mi.load_dict({**d, "flip_texcoords": True})
        with pytest.raises(Exception, match='"flip_tex_coords" has the wrong type '
                                            r'\(expected boolean, got string'):
            mi.load_dict({**d, "flip_tex_coords": "false"})
