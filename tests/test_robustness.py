"""Issue 7: real files, sharp edges, boundaries, hostile geometry and bad scene input.

Item 5 (bad scene input) is mostly in test_render.py: test_broken_shapes_fail_at_load_with_a_clear_message
(missing file, missing filename, unknown normals/method value, an unreferenced property) and
test_scalar_variant_is_refused_clearly; the crease_angle property is tested here."""

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import sphere_patch as sp
from sphere_patch.surface.geometry import unit_face_normals
from sphere_patch.mesh.topology import position_ids, position_interior_edges
from sphere_patch.tools.probes import across_ray_ulps, kernel_slips, rays_at_surface

from conftest import icosphere, mesh_path
from helpers import (central_difference_tolerance, TANGENT_COS, crack, position_edge_pairs,
                     random_bary, vertex_samples)

#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")


# ---- helpers ---------------------------------------------------------------------------

def finite_everywhere(m, rays=4000, seed=0):
    """evaluate, normal and intersect give no NaN/Inf (rays from all around at the mesh)."""
    rng = np.random.default_rng(seed)
    ok = np.flatnonzero(m.valid) if m.valid.any() else np.arange(m.face_count)
    fid = rng.choice(np.arange(m.face_count), 2000)
    b = random_bary(rng, len(fid))
    assert np.all(np.isfinite(m.evaluate(fid, b))) and np.all(np.isfinite(m.normal(fid, b)))
    c = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    D = max(m.prepared.bbox_diagonal, 1e-300)
    target = m.evaluate(rng.choice(ok, rays), random_bary(rng, rays))
    o = rng.normal(size=(rays, 3))
    o = c + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    hit = m.intersect(o, target - o)
    assert not np.isnan(hit.point[hit.mask]).any() and not np.isnan(hit.normal[hit.mask]).any()
    assert np.all(np.isfinite(hit.t[hit.mask]))
    return hit


def pinholes(m, n=10 ** 6, seed=4):
    """The intersection issue's pinhole test, with edges paired by position (sharp edges
    included): rays from outside at vertices, at edge points and at points just inside. Near a
    sharp edge "just inside" is at most 0.1 x the distance to the edge (a point 1e-3 of the
    diagonal below one face of a convex crease can lie above the other face).
    Returns |cos| (ray against surface normal at the target) of every pinhole."""
    rng = np.random.default_rng(seed)
    fv, bv = vertex_samples(m.face_count)
    f0, b0, _, _ = position_edge_pairs(m, steps=7)
    k = 35 * n // 100
    iv, ie = rng.integers(0, len(fv), k), rng.integers(0, len(f0), k)
    fi = rng.integers(0, m.face_count, n - 2 * k)
    faces = np.concatenate([fv[iv], f0[ie], fi])
    bary = np.concatenate([bv[iv], b0[ie], random_bary(rng, len(fi), include_edges=False)])
    keep = m.valid[faces]
    faces, bary = faces[keep], bary[keep]
    D = m.prepared.bbox_diagonal
    depth = np.where(np.arange(len(faces)) < 2 * k, 0.0, 1e-3 * D)
    if m.sharp is not None:
        P = m.vertices[m.faces[faces]]
        area2 = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
        for e in range(3):
            i, j, kk = e, (e + 1) % 3, (e + 2) % 3
            height = area2 / np.linalg.norm(P[:, j] - P[:, i], axis=1)
            depth = np.where(m.sharp[faces, e], np.minimum(depth, 0.1 * bary[:, kk] * height), depth)
    inward = -m.normal(faces, bary)
    targets = m.evaluate(faces, bary) + depth[:, None] * inward
    c = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    o = rng.normal(size=targets.shape)
    o = c + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = targets - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_target = np.einsum("ij,ij->i", targets - o, d)
    hit = m.intersect(o, d)
    holes = ~hit.mask | (hit.t > t_target + 1e-6 * D)
    cos = np.abs(np.einsum("ij,ij->i", d, inward))
    assert np.count_nonzero(cos >= 0.05) > 0.95 * len(d)     # most rays cross transversally
    return cos[holes]


@pytest.fixture(scope="module")
def fandisk():
    return sp.PatchMesh.load(mesh_path("fandisk.obj"), crease_angle=30)


# ---- item 1: real files ---------------------------------------------------------------

@pytest.mark.parametrize("name, crease", [("spot", None), ("teapot", None), ("fandisk", 30)])
def test_real_files_load_build_intersect_render(name, crease):
    import mitsuba as mi

    m = sp.PatchMesh.load(mesh_path(f"{name}.obj"), crease_angle=crease)
    hit = finite_everywhere(m)
    assert hit.mask.mean() > 0.9
    mi.set_variant("llvm_ad_rgb")
    sp.register()
    shape = {"type": "spherepatch", "filename": mesh_path(f"{name}.obj"),
             "bsdf": {"type": "diffuse"}}
    if crease is not None:
        shape["crease_angle"] = float(crease)
    c = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    D = m.prepared.bbox_diagonal
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "spherepatch_path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(list(c + [0.3 * D, -1.2 * D, 0.6 * D]),
                                                              list(c), [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 24, "rfilter": {"type": "box"}}},
        "obj": shape, "env": {"type": "constant"}})
    img = np.array(mi.render(scene, spp=4))
    assert np.all(np.isfinite(img)) and img.mean() > 0.01
    # the object is in the picture: its pixels differ from the constant background
    assert np.mean(np.abs(img - 1.0).max(axis=-1) > 0.05) > 0.05


def test_fandisk_has_no_pinholes(fandisk):
    assert np.all(pinholes(fandisk) < TANGENT_COS)


# ---- item 2: sharp edges --------------------------------------------------------------

def test_fandisk_creases_are_crack_free_and_flat_faces_flat(fandisk):
    m = fandisk
    # Sharp slots: both sides of every edge whose faces' normals differ by more than 30 deg,
    # counted independently by trimesh on the welded file (722 edges, docs/robustness.md's 1444
    # slots; the dihedral angles keep clear of 30 deg: 29.4 below, 30.4 above).
    import trimesh

    welded = trimesh.load(mesh_path("fandisk.obj"), process=True)
    creases = int(np.count_nonzero(np.degrees(welded.face_adjacency_angles) > 30))
    assert m.sharp is not None and m.sharp.sum() == 2 * creases == 1444
    # Both patches of a sharp edge take the straight edge as their boundary, so they meet up
    # to the rounding of evaluating it from each side: measured 1.9e-15 of the diagonal
    # (9 eps). Allowed 1e-13 (450 eps, 50x); a crack of the unrepaired kind is 1e-3 or more.
    assert crack(m) <= 1e-13 * m.prepared.bbox_diagonal
    # flat faces (every corner normal is the face normal) stay flat
    fn, _ = unit_face_normals(m.vertices, m.faces)
    flat = np.all(np.einsum("fk,fik->fi", fn, m.normals[m.faces]) > 1 - 1e-12, axis=1)
    assert flat.sum() > 0.25 * m.face_count
    rng = np.random.default_rng(1)
    fid = np.repeat(np.flatnonzero(flat), 10)
    b = random_bary(rng, len(fid))
    off = np.einsum("nk,nk->n", m.evaluate(fid, b) - m.vertices[m.faces[fid, 0]], fn[fid])
    # rounding of r_s on a plane (measured 2e-16 of the diagonal); allowed 1e-13 as above
    assert np.abs(off).max() <= 1e-13 * m.prepared.bbox_diagonal
    # without the crease angle the same faces bulge (the test can fail)
    m0 = sp.PatchMesh.load(mesh_path("fandisk.obj"))
    off0 = np.einsum("nk,nk->n", m0.evaluate(fid, b) - m0.vertices[m0.faces[fid, 0]], fn[fid])
    assert np.abs(off0).max() > 1e-3 * m.prepared.bbox_diagonal


def test_crease_tangents_are_the_derivatives(fandisk):
    rng = np.random.default_rng(2)
    fid = rng.choice(np.flatnonzero(fandisk.sharp.any(axis=1)), 2000)
    b = rng.dirichlet([2, 2, 2], len(fid))
    eps = 1e-6
    for d, tangent in zip(([1, 0, -1], [0, 1, -1]), fandisk.tangents(fid, b)):
        d = np.asarray(d, float)
        fd = (fandisk.evaluate(fid, b + eps * d) - fandisk.evaluate(fid, b - eps * d)) / (2 * eps)
        assert np.abs(fd - tangent).max() <= central_difference_tolerance(fandisk, eps)


def test_cone_apex_no_crack_and_straight_slant_edges():
    from sphere_patch.study import references as refs

    ref = refs.Cone(apex="faces")
    v, f, n = ref.mesh(0)
    with pytest.warns(sp.MeshWarning, match="split corners"):
        paper = sp.PatchMesh(v, f, n)
    assert crack(paper) > 1e-4                       # the paper's construction cracks here
    m = sp.PatchMesh(v, f, n, crease_angle=180)
    assert crack(m) <= 1e-14
    assert m.sharp[:, 1:].all() and not m.sharp[:, 0].any()   # slant edges only (corner 2: apex)
    t = np.linspace(0, 1, 33)
    for e in (1, 2):
        fid = np.repeat(np.arange(len(f)), len(t))
        tt = np.tile(t, len(f))
        b = np.zeros((len(fid), 3))
        b[np.arange(len(fid)), e], b[np.arange(len(fid)), (e + 1) % 3] = 1 - tt, tt
        r = m.evaluate(fid, b)
        assert ref.distance(r).max() <= 1e-14       # on the true cone's generators
    # the rest of each patch is untouched near the base edge: the base edge is the paper's
    tb = np.stack([1 - t, t, 0 * t], 1)
    np.testing.assert_allclose(m.evaluate(np.zeros(33, int), tb), paper.evaluate(np.zeros(33, int), tb),
                               atol=1e-15)
    finite_everywhere(m)


def test_paper_unchanged_without_creases(spot):
    """No crease or split corner: crease_angle changes nothing (the table is the paper's)."""
    m = sp.PatchMesh.load(mesh_path("spot.obj"), crease_angle=179)
    assert m.sharp is None and m._table_class is spot._table_class
    v, f, n = icosphere(2)
    a, b = sp.PatchMesh(v, f, n), sp.PatchMesh(v, f, n, crease_angle=30)
    assert b.sharp is None
    rng = np.random.default_rng(3)
    fid, bb = rng.integers(0, len(f), 1000), random_bary(rng, 1000)
    np.testing.assert_array_equal(a.evaluate(fid, bb), b.evaluate(fid, bb))


def test_smooth_method_with_creases():
    m = sp.PatchMesh.load(mesh_path("fandisk.obj"), crease_angle=30, method="smooth")
    assert crack(m) <= 1e-12 * m.prepared.bbox_diagonal
    rng = np.random.default_rng(4)
    fid, b = rng.integers(0, m.face_count, 5000), random_bary(rng, 5000)
    assert np.all(np.isfinite(m.evaluate(fid, b))) and np.all(np.isfinite(m.normal(fid, b)))


def test_bad_crease_angle():
    v, f, n = icosphere(1)
    with pytest.raises(sp.MeshError, match="crease_angle must be in"):
        sp.PatchMesh(v, f, crease_angle=-5)
    with pytest.raises(sp.MeshError, match="crease_angle must be a number"):
        sp.PatchMesh(v, f, crease_angle="sharp")


# ---- item 3: boundaries ---------------------------------------------------------------

def test_open_boundaries_are_well_defined(teapot):
    topo = sp.mesh.prepare.edge_topology(teapot.faces)
    assert topo["boundary"] > 0
    finite_everywhere(teapot)
    m = sp.PatchMesh.load(mesh_path("teapot.obj"), sharp_boundaries=True)
    assert m.sharp.sum() == topo["boundary"]
    finite_everywhere(m)


def _halves():
    """An icosphere cut into two separate meshes along a zig-zag of edges; Gouraud normals
    are computed per half, so the two disagree on the seam."""
    v, f, _ = icosphere(2)
    top = v[f].mean(axis=1)[:, 2] > 0
    return v, f[top], f[~top]


@pytest.mark.parametrize("sharp", [False, True])
def test_touching_meshes_do_not_leak(sharp):
    """Two separate meshes (halves of a sphere) that touch along a seam, each with its own
    Gouraud normals: rays aimed between their two boundary curves (at the midpoint of the
    seam points of both) meet one of them, with sharp_boundaries; without, they leak."""
    v, fa, fb = _halves()
    a = sp.PatchMesh(v, fa, sharp_boundaries=sharp)
    b = sp.PatchMesh(v, fb, sharp_boundaries=sharp)
    # both halves as one vertex-disjoint mesh, only to pair the seam edges of a and b
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        joint = sp.PatchMesh(np.vstack([a.vertices, b.vertices]),
                             np.vstack([a.faces, b.faces + len(a.vertices)]),
                             np.vstack([a.normals, b.normals]), weld_vertices=False,
                             sharp_boundaries=sharp)
    f0, b0, f1, b1 = position_edge_pairs(joint, steps=65)
    ra, rb = joint.evaluate(f0, b0), joint.evaluate(f1, b1)
    gap = np.linalg.norm(ra - rb, axis=1).max()
    target = 0.5 * (ra + rb)
    rng = np.random.default_rng(5)
    out = target / np.linalg.norm(target, axis=1, keepdims=True)
    o = target + 3 * (out + 0.4 * rng.normal(size=target.shape))
    d = target - o
    t_target = np.linalg.norm(d, axis=1)
    d /= t_target[:, None]
    t = np.minimum(a.intersect(o, d).t, b.intersect(o, d).t)
    holes = np.count_nonzero(t > t_target + 1e-6)
    if sharp:
        assert gap < 1e-15 and holes == 0
    else:
        assert gap > 1e-3 and holes > 500   # the paper's curves of the halves differ: 1332 leak


# ---- item 4: hostile geometry ---------------------------------------------------------

def _hostile(case):
    v, f, n = icosphere(2)
    rng = np.random.default_rng(7)
    if case == "degenerate":
        return (v, np.vstack([f, [[0, 0, 1]], [[1, 2, 1]]]), n), "dropped 2 degenerate"
    if case == "needle":
        q = np.vstack([v, 0.5 * (v[f[0, 0]] + v[f[0, 1]]) + 1e-9])
        # valid, kept; the sliver's plane is nearly perpendicular to its Gouraud normals, so
        # the paper's patch on it tears, and the tear repair mends it
        return (q, np.vstack([f[1:], [[f[0, 0], len(v), f[0, 2]], [len(v), f[0, 1], f[0, 2]],
                                      [f[0, 0], f[0, 1], len(v)]]]), None), "mended \\d+ torn"
    if case == "duplicate":
        return (v, np.vstack([f, f[:10], f[10:20, ::-1]]), None), "dropped 20 duplicate faces"
    if case == "non_manifold":
        q = np.vstack([v, [[0.0, 0.0, 3.0]]])
        return (q, np.vstack([f, [[f[0, 0], f[0, 1], len(v)]]]), None), "non-manifold edges"
    if case == "winding":
        g = f.copy()
        flip = rng.random(len(f)) < 0.3
        g[flip] = g[flip][:, ::-1]
        return (v, g, None), "reversed the winding of %d faces" % flip.sum()
    if case == "normals_against":
        m = n.copy()
        m[:20] *= -1
        return (v, f, m), "flipped 20 vertex normals"
    if case == "normals_random":
        return (v, f, rng.normal(size=v.shape)), "replaced .* by Gouraud normals"
    if case == "far":
        return (v + 1e5, f, n), "float32 steps"
    if case == "tiny":
        return (v * 1e-4, f, n), None
    raise KeyError(case)


HOSTILE = ["degenerate", "needle", "duplicate", "non_manifold", "winding", "normals_against",
           "normals_random", "far", "tiny"]


@pytest.mark.parametrize("case", HOSTILE)
def test_hostile_geometry_is_repaired_with_a_warning(case):
    args, match = _hostile(case)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = sp.PatchMesh(*args)
    messages = [str(w.message) for w in caught if issubclass(w.category, sp.MeshWarning)]
    if match is None:
        assert messages == []
    else:
        assert any(__import__("re").search(match, s) for s in messages), messages
        assert any(__import__("re").search(match, s) for s in m.prepared.repairs)
    finite_everywhere(m)
    if case in ("winding", "normals_against", "duplicate", "tiny", "degenerate"):
        # every ray aims at the surface: only a tangent one may miss it
        o, d, _, cos = rays_at_surface(m, 4000, seed=0)
        assert np.all(cos[~m.intersect(o, d).mask] < TANGENT_COS)
    if case == "winding":
        ref = sp.PatchMesh(*icosphere(2)[:2])
        np.testing.assert_allclose(m.normals, ref.normals, atol=1e-12)
        fn, _ = unit_face_normals(m.vertices, m.faces)
        assert np.all(np.einsum("fk,fk->f", fn, m.vertices[m.faces].mean(axis=1)) > 0)
    if case == "normals_against":
        assert np.allclose(m.normals, icosphere(2)[2])
    # case "far": the hits themselves are checked in test_far_from_the_origin_*


@pytest.mark.parametrize("radius", [1.0, 1e-4])
def test_far_from_the_origin_the_numpy_api_gives_the_hits_it_gives_at_the_origin(radius):
    """An icosphere at 1e5 (a float32 spacing of 0.008 there) is traced in a frame centred on
    it: every ray hits, where the same rays moved to the origin hit, to the float64 rounding
    of the shift. Bound: the shift rounds positions by 1e5 * 2^-53 ~ 1e-11, which moves a hit
    along its ray by that over |cos| (ray against surface normal); 1e-10 / |cos| allows 10x.
    The small sphere (1e-4) checks that nothing in the walk has an absolute scale. A ray moved
    by delta = 1e-10 may pass over a sphere of radius R that it met at |cos| < sqrt(2 delta/R)
    (it dipped less than delta below the surface): only such rays may miss far away."""
    v, f, n = icosphere(2, radius)
    far, near = sp.PatchMesh(v + 1e5, f, n), sp.PatchMesh(v, f, n)
    o, d, L, _ = rays_at_surface(near, 200000, seed=3)
    a, b = far.intersect(o + 1e5, d), near.intersect(o, d)
    assert b.mask.all()                               # no slip at the origin, grazing included
    cos = np.abs(np.einsum("ij,ij->i", b.normal, d))
    assert np.all(cos[~a.mask] < np.sqrt(2 * 1e-10 / radius))
    k = a.mask
    # none beyond its target (aimed at r_s in float64: 1e-10 / |cos| as above)
    assert np.all((a.t[k] - L[k]) * cos[k] <= 1e-10) and np.all((b.t - L) * cos <= 1e-10)
    assert np.all(np.abs(a.t[k] - b.t[k]) * cos[k] <= 1e-10)
    assert np.all(np.linalg.norm(a.point[k] - 1e5 - b.point[k], axis=1) * cos[k] <= 1e-10)
    # the hit point lies on its ray (the root itself, not moved to clamped barycentrics)
    for hit, origin in ((a, o + 1e5), (b, o)):
        off_ray = hit.point - (origin + hit.t[:, None] * d)
        assert np.abs(off_ray[hit.mask]).max() <= 1e-9 * radius


@pytest.mark.parametrize("offset", [0.0, 1e3, 1e5])
def test_far_from_the_origin_the_render_kernel_lets_nothing_slip(offset, tmp_path):
    """The float32 kernel of the renderer on a unit icosphere shape placed at ``offset`` (the
    prisms and tables in a frame centred on it), against the exact (float64) trace of the
    same float32 rays: no ray that meets the surface transversally (|cos| >= 0.05) misses it
    or hits beyond it. A grazing ray may: the float32 surface point is off by a few float32
    spacings of the local coordinates (here ~1e-6), and a ray that dips less than that below
    the surface can pass over it; such a ray meets a unit sphere at |cos| <= sqrt(2 * 1e-6)
    ~ 1.4e-3, so every slip must have |cos| below 0.01 (7x margin)."""
    import mitsuba as mi
    import trimesh

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    v, f, n = icosphere(2)
    path = str(tmp_path / "ico.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path)
    scene = mi.load_dict({"type": "scene", "obj": {
        "type": "spherepatch", "filename": path, "bsdf": {"type": "diffuse"},
        "to_world": mi.ScalarTransform4f().translate([offset] * 3)}})
    o, d, _, _ = rays_at_surface(scene.shapes()[0].patch_mesh, 100000, seed=5)
    slip, cos, meets = kernel_slips(scene, o, d)      # criterion: sphere_patch.tools.probes
    assert meets.sum() > 0.95 * len(o)
    assert np.count_nonzero(slip & (cos >= 0.05)) == 0
    assert np.all(cos[slip] < 0.01), np.sort(cos[slip])[-5:]


def grazing_across_ulps(tmp_path, rays=100000):
    """Of the grazing hits (|cos| < 0.05) on rays the exact trace meets, how far each lies
    off that exact hit across the ray, in float32 ulps (probes.across_ray_ulps), for the
    render kernel on a unit icosphere with exact normals (its smooth surface is the unit
    sphere) and for Mitsuba's own analytic ``sphere``: the same float32 rays from two
    diagonals, aimed at points of our surface (at their radial projection for Mitsuba's).
    Returns (ours, Mitsuba's) absolute values."""
    import mitsuba as mi
    import trimesh

    from sphere_patch.tools.probes import float32_and_exact_hits, rounded_rays

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    v, f, n = icosphere(2)
    path = str(tmp_path / "ico.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path)
    ours = mi.load_dict({"type": "scene", "obj": {"type": "spherepatch", "filename": path,
                                                  "bsdf": {"type": "diffuse"}}})
    native = mi.load_dict({"type": "scene", "s": {"type": "sphere"}})
    o, d, L, _ = rays_at_surface(ours.shapes()[0].patch_mesh, rays, seed=23)
    radial = o + L[:, None] * d
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    out = []
    for scene, aim in ((ours, d), (native, radial - o)):
        o32, d32 = rounded_rays(o, aim)
        t, hit, te, pe, ne = float32_and_exact_hits(scene, o32, d32)
        k = hit & np.isfinite(te)
        d64 = d32.astype(np.float64)[k]
        cos = np.abs(np.einsum("ij,ij->i", ne[k], d64))
        out.append(np.abs(across_ray_ulps(t[k], te[k], pe[k], ne[k], d64)[cos < 0.05]))
    return out


def test_grazing_hits_of_the_render_kernel_are_as_precise_as_mitsubas_own_sphere(tmp_path):
    """At grazing incidence an error across the ray becomes one along it over |cos|, so a
    float32 tracer can place the crossing only to within its ulps across. The kernel's
    grazing hits (grazing_across_ulps) lie within twice Mitsuba's own sphere's distance
    from the exact hit, at the median and at the 99th percentile. Computing the ray's
    point as o + t d with t d rounded first (intersect.ray_point) made them 3 to 5 times
    Mitsuba's (docs/robustness.md, *Grazing rays*): Newton measures the ray from its prism entry,
    and that point was off the ray by an ulp of its distance to the origin."""
    ours, mitsuba = grazing_across_ulps(tmp_path)
    assert len(ours) > 3000 and len(mitsuba) > 3000       # 5 % of the rays graze
    for q in (0.5, 0.99):
        assert np.quantile(ours, q) <= 2.0 * np.quantile(mitsuba, q), (
            q, np.quantile(ours, q), np.quantile(mitsuba, q))


@pytest.mark.parametrize("bad, match", [("zero", "zero-length normals"),
                                        ("nan", "NaN or Inf components")])
def test_zero_or_nan_normals_are_refused_clearly(bad, match, tmp_path):
    v, f, n = icosphere(1)
    n = n.copy()
    n[4] = 0.0 if bad == "zero" else np.nan
    with pytest.raises(sp.MeshError, match=match + ".*normals=None"):
        sp.PatchMesh(v, f, n)


def test_fold_corners_are_split_and_sharp():
    """A vertex whose faces fold back over each other: no single normal has n . N > 0 for all
    of them; the offending corners get the face normal and their edges are straight."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0], [0.9, 0.9, 0.05]])
    f = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3], [2, 3, 4]])
    with pytest.warns(sp.MeshWarning):
        m = sp.PatchMesh(v, f)
    fn, _ = unit_face_normals(m.vertices, m.faces)
    assert np.all(np.einsum("fk,fik->fi", fn, m.normals[m.faces])[m.valid] > sp.mesh.prepare.GUIDE_MIN_COS)
    assert crack(m) <= 1e-14
    finite_everywhere(m)


# ---- property test: random meshes -----------------------------------------------------

coord = st.floats(-2, 2, allow_nan=False, width=64)
special = st.sampled_from(["none", "zero", "nan", "against", "random"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pts=st.lists(st.tuples(coord, coord, coord), min_size=4, max_size=9),
       seed=st.integers(0, 2 ** 31), kind=special, crease=st.sampled_from([None, 30.0, 180.0]),
       scale=st.sampled_from([1.0, 1e-4, 1e3]), dup=st.booleans())
def test_random_meshes_never_nan(pts, seed, kind, crease, scale, dup):
    rng = np.random.default_rng(seed)
    v = np.asarray(pts, float) * scale
    if dup:                                     # coincident points: degenerate/needle faces
        v[-1] = v[0]
    F = int(rng.integers(1, 3 * len(v)))
    f = rng.integers(0, len(v), (F, 3))
    n = None
    if kind != "none":
        n = rng.normal(size=v.shape)
        if kind == "zero":
            n[0] = 0.0
        elif kind == "nan":
            n[0] = np.nan
        elif kind == "against":
            n = -n
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        try:
            m = sp.PatchMesh(v, f, n, crease_angle=crease)
        except sp.MeshError:
            return
    fid = rng.integers(0, m.face_count, 200)
    b = random_bary(rng, len(fid))
    assert np.all(np.isfinite(m.evaluate(fid, b))) and np.all(np.isfinite(m.normal(fid, b)))
    assert np.all(np.isfinite(np.concatenate(m.tangents(fid, b))))


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31), kind=special, crease=st.sampled_from([None, 30.0]))
def test_random_meshes_intersect_without_nan(seed, kind, crease):
    """Random points on a sphere (Delaunay hull: a closed mesh), random or broken normals."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(seed)
    v = rng.normal(size=(int(rng.integers(8, 40)), 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = ConvexHull(v).simplices
    n = None if kind in ("none", "zero", "nan") else rng.normal(size=v.shape)
    if kind == "against":
        n = -v
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        m = sp.PatchMesh(v, f, n, crease_angle=crease)
    finite_everywhere(m, rays=1000, seed=seed % 1000)


# ---- item 5: bad scene input (the rest is in test_render.py) ---------------------------

@pytest.mark.parametrize("value, match", [
    (-3.0, "crease_angle must be"),
    ("steep", 'property "crease_angle" has the wrong type \\(expected float, got string')])
def test_bad_crease_angle_property_fails_at_load(value, match):
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.register()
    with pytest.raises(Exception, match=match):
        mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": mesh_path("fandisk.obj"),
                                             "crease_angle": value, "bsdf": {"type": "diffuse"}}})
