"""Claims of the docs (docs/robustness.md, docs/python.md) that had no test of their own: Gouraud weights, ``repair=False``, zero-area
faces never hit, the walk stopping at non-manifold edges, the non-orientable warning's count,
the shape's ``normals="gouraud"`` and ``to_world`` (rotation and non-uniform scale, against
Mitsuba's own mesh), and the shape's stand-in mesh that no ray meets. Each test says what
wrong code it catches."""

import re
import warnings

import numpy as np
import pytest
import trimesh

import sphere_patch as sp
from sphere_patch.mesh.prepare import gouraud_normals

from conftest import icosphere, mesh_path
from helpers import random_bary

#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")

mi = pytest.importorskip("mitsuba")


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


def caught_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn(*args, **kwargs)
    return out, [str(w.message) for w in caught if issubclass(w.category, sp.MeshWarning)]


def test_gouraud_normals_are_the_angle_weighted_mean():
    """docs/robustness.md: Gouraud = the angle-weighted mean of the incident faces' unit normals. Computed
    here independently (corner angles by arccos, np.add.at) on spot, whose corner angles
    differ a lot. Both are unit vectors from the same float64 sums in another order: they
    agree to rounding (1e-12 allowed, ~4500 eps). An area-weighted or unweighted mean
    differs by up to degrees there (checked: the test can fail)."""
    m = trimesh.load(mesh_path("spot.obj"), process=True)
    v, f = np.asarray(m.vertices, float), np.asarray(m.faces)
    e = [v[f[:, (k + 1) % 3]] - v[f[:, k]] for k in range(3)]
    fn = np.cross(e[0], -e[2])
    area2 = np.linalg.norm(fn, axis=1)
    fn /= area2[:, None]
    def corner_angle(a, b):
        return np.arccos(np.clip(np.einsum("ij,ij->i", a, b) /
                                 (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)), -1, 1))
    angles = np.stack([corner_angle(e[0], -e[2]), corner_angle(e[1], -e[0]),
                       corner_angle(e[2], -e[1])], axis=1)
    def mean_of(weights):
        acc = np.zeros_like(v)
        for k in range(3):
            np.add.at(acc, f[:, k], weights[:, k, None] * fn)
        return acc / np.linalg.norm(acc, axis=1, keepdims=True)
    want = mean_of(angles)
    got = gouraud_normals(v, f)
    assert np.abs(got - want).max() <= 1e-12
    for other in (np.repeat(area2[:, None], 3, axis=1), np.ones_like(angles)):
        worst = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", mean_of(other), want), -1, 1)))
        assert worst.max() > 1.0


def test_repair_false_skips_duplicate_winding_and_normal_repairs():
    """docs/robustness.md: ``repair=False`` skips the duplicate, winding and normal repairs
    (the tear repair has its own switch, ``mend_tears``); degenerate faces are always dropped. With repairs on, the same input is repaired (the test can fail
    both ways)."""
    v, f, n = icosphere(2)
    rng = np.random.default_rng(0)
    g = f.copy()
    flip = rng.random(len(f)) < 0.3
    g[flip] = g[flip][:, ::-1]                                   # inconsistent winding
    g = np.vstack([g, g[:5], [[0, 0, 1]]])                       # 5 duplicates, 1 degenerate
    bad_n = n.copy()
    bad_n[:10] *= -1                                             # normals against their faces
    kept, said = caught_warnings(sp.PatchMesh, v, g, bad_n, repair=False, mend_tears=False)
    assert kept.face_count == len(g)                             # rows kept
    np.testing.assert_array_equal(kept.faces[kept.valid], g[:-1])  # no face reversed or dropped
    assert not kept.valid[-1]                                    # the degenerate one dropped
    np.testing.assert_array_equal(kept.normals[:10], bad_n[:10])  # no normal flipped
    assert not any(re.search("duplicate|winding|flipped", s) for s in said), said
    assert any("degenerate" in s for s in said)
    fixed, said = caught_warnings(sp.PatchMesh, v, g, bad_n)
    assert any("duplicate" in s for s in said) and any("winding" in s for s in said)
    assert any("flipped" in s for s in said)
    assert np.allclose(fixed.normals, n)


def test_zero_area_faces_are_never_hit():
    """docs/robustness.md: zero-area faces are dropped: no patch, never hit. Rays aimed at points of the
    edges that two degenerate faces lie on (and at their vertices) hit only the real faces
    around them, never a degenerate face's index."""
    v, f, n = icosphere(2)
    degenerate = np.array([[0, 0, 1], [1, 2, 1], [f[5, 0], f[5, 1], f[5, 0]]])
    g = np.vstack([f, degenerate])
    m, said = caught_warnings(sp.PatchMesh, v, g, n)
    assert any("dropped 3 degenerate" in s for s in said)
    ids = np.arange(len(f), len(g))
    assert not m.valid[ids].any()
    rng = np.random.default_rng(1)
    t = rng.random(30000)
    a, b = degenerate[rng.integers(0, 3, len(t)), 0], degenerate[rng.integers(0, 3, len(t)), 1]
    targets = (1 - t)[:, None] * v[a] + t[:, None] * v[b]
    targets = np.vstack([targets, v[degenerate.ravel()]])
    o = targets * 3.0 + rng.normal(scale=0.3, size=targets.shape)
    d = targets - o
    hit = m.intersect(o, d / np.linalg.norm(d, axis=1, keepdims=True))
    assert hit.mask.mean() > 0.99                                # the real faces are there
    assert not np.isin(hit.face, ids).any()


def test_walk_does_not_cross_non_manifold_edges():
    """docs/robustness.md: at a non-manifold edge (3+ faces) each patch uses its own corners and the ray
    walk does not cross it: the kernel's neighbour table has no patch across such an edge
    (INVALID), while every manifold interior edge has its neighbour. Rays at the fin face
    still hit it where it is nearest."""
    from sphere_patch.trace.patchset import patch_arrays
    from sphere_patch.trace.records import INVALID

    v, f, _ = icosphere(2)
    q = np.vstack([v, [[0.0, 0.0, 3.0]]])
    fin = [f[0, 0], f[0, 1], len(v)]
    m, said = caught_warnings(sp.PatchMesh, q, np.vstack([f, [fin]]))
    assert any("non-manifold" in s for s in said)
    neighbor = patch_arrays(m, m.tracer().hulls)["neighbor"].reshape(-1, 3)
    _, pos = np.unique(m.vertices, axis=0, return_inverse=True)     # welding renumbers
    pf = pos.ravel()[m.faces]
    key = np.sort(np.stack([pf, np.roll(pf, -1, axis=1)], axis=2), axis=2)
    ends = [int(pos.ravel()[np.flatnonzero((m.vertices == q[k]).all(axis=1))[0]]) for k in fin[:2]]
    edge_a, edge_b = sorted(ends)
    on_fin_edge = (key[..., 0] == edge_a) & (key[..., 1] == edge_b)
    assert on_fin_edge.sum() == 3                                 # three faces share it
    assert np.all(neighbor[on_fin_edge] == INVALID)
    sphere = np.arange(m.face_count)[:, None] < len(f)           # (the fin's two others are
    assert np.all(neighbor[~on_fin_edge & sphere] != INVALID)    # boundaries) the rest is closed
    rng = np.random.default_rng(2)
    b = random_bary(rng, 2000, include_edges=False)
    target = m.evaluate(np.full(2000, len(f)), b)
    o = target + np.array([1.0, 0.0, 0.0]) * 4.0
    o[:, 1:] += rng.normal(scale=1e-3, size=(2000, 2))
    d = target - o
    hit = m.intersect(o, d / np.linalg.norm(d, axis=1, keepdims=True))
    assert np.all(np.isfinite(hit.t[hit.mask]))


def test_non_orientable_warning_counts_the_edges_left_inconsistent():
    """docs/robustness.md: a non-orientable surface gets a warning with the count of edges no
    reorientation fixes. On a Moebius strip the count reported is the number of interior
    edges whose two faces still run along them the same way after the repair (at least one:
    no orientation is consistent)."""
    n, w = 24, 0.3
    s = np.arange(n) / n * 2 * np.pi
    rows = []
    for side in (-1.0, 1.0):
        r = 1 + side * w * np.cos(s / 2)
        rows.append(np.stack([r * np.cos(s), r * np.sin(s), side * w * np.sin(s / 2)], 1))
    v = np.concatenate(rows)                  # v[i]: inner row, v[n + i]: outer row
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, n + i
        c, d = (j, n + j) if j else (n + j, j)  # the half twist joins inner to outer
        faces += [[a, b, d], [a, d, c]]
    faces = np.array(faces)
    m, said = caught_warnings(sp.PatchMesh, v, faces)
    found = [re.search(r"(\d+) edges join faces of opposite winding", s) for s in said]
    counts = [int(x.group(1)) for x in found if x]
    assert len(counts) == 1 and counts[0] >= 1
    # by position: the repair may split fold corners off (bit-identical copies)
    _, pos = np.unique(m.vertices, axis=0, return_inverse=True)
    pf = pos.ravel()[m.faces]
    a, b = pf, np.roll(pf, -1, axis=1)
    directed = np.stack([a.ravel(), b.ravel()], 1)
    undirected = np.sort(directed, axis=1)
    _, inv, cnt = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    same_way = 0
    for e in np.flatnonzero(cnt == 2):        # 2n interior edges: a loop over a tiny strip
        k0, k1 = np.flatnonzero(inv == e)
        same_way += int(np.array_equal(directed[k0], directed[k1]))
    assert counts[0] == same_way


def test_shape_normals_gouraud_ignores_the_file_normals(tmp_path):
    """The shape's ``normals="gouraud"``: the file's (here deliberately wrong) normals are
    replaced by the Gouraud normals of the placed mesh; "file" keeps them."""
    v, f, n = icosphere(2)
    rng = np.random.default_rng(3)
    wrong = n + 0.1 * rng.normal(size=n.shape)     # off by ~6 deg: no repair needed
    wrong /= np.linalg.norm(wrong, axis=1, keepdims=True)
    path = str(tmp_path / "ico.ply")
    trimesh.Trimesh(v, f, vertex_normals=wrong, process=False).export(path, vertex_normal=True)
    def shape(normals):
        scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": path,
                                                     "normals": normals, "bsdf": {"type": "diffuse"}}})
        return [s for s in scene.shapes() if type(s).__name__ == "SpherePatchShape"][0].patch_mesh
    from_file, gouraud = shape("file"), shape("gouraud")
    np.testing.assert_allclose(from_file.normals, wrong, atol=1e-6)     # PLY stores float32
    np.testing.assert_allclose(gouraud.normals, gouraud_normals(gouraud.vertices, gouraud.faces),
                               atol=1e-12)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", gouraud.normals, wrong), -1, 1))).max() > 5


def test_to_world_with_rotation_and_non_uniform_scale_places_it_as_mitsuba_does(ico_file):
    """``to_world`` with a rotation, a non-uniform scale and a translation: the patch mesh's
    vertices and normals are those Mitsuba's own PLY loader gives the same file under the
    same transform (float32 there: 1e-6 of the size allowed, 4 float32 spacings at 2 units;
    normals to 1e-6), so the smooth surface is built on the mesh Mitsuba would place."""
    axis = list(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0))      # (Mitsuba assumes a unit axis)
    T = mi.ScalarTransform4f().translate([0.5, -1.0, 2.0]).rotate(axis, 40).scale([1.0, 0.6, 1.7])
    scene = mi.load_dict({
        "type": "scene",
        "ours": {"type": "spherepatch", "filename": ico_file, "to_world": T, "bsdf": {"type": "diffuse"}},
        "theirs": {"type": "ply", "filename": ico_file, "to_world": T, "face_normals": False}})
    ours = [s for s in scene.shapes() if type(s).__name__ == "SpherePatchShape"][0].patch_mesh
    theirs = [s for s in scene.shapes() if type(s).__name__ != "SpherePatchShape"][0]
    params = mi.traverse(theirs)
    tv = np.array(params["vertex_positions"]).reshape(-1, 3)
    tn = np.array(params["vertex_normals"]).reshape(-1, 3)
    tf = np.array(params["faces"]).reshape(-1, 3)
    # match vertices through the faces (both keep the file's face order)
    np.testing.assert_allclose(ours.vertices[ours.faces], tv[tf], atol=1e-6 * 2)
    np.testing.assert_allclose(ours.normals[ours.faces], tn[tf], atol=1e-6)
    # and the surface there is not the unplaced one scaled afterwards only by its corners:
    # the corner normals of a non-uniform scale are not the scaled radial directions
    radial = ours.vertices - np.array([0.5, -1.0, 2.0])
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", ours.normals, radial), -1, 1))).max() > 5


def test_a_scene_s_shape_carries_the_user_s_bsdf_on_a_triangle_no_ray_meets(ico_file):
    """The exact-mode shape's mesh (the one Mitsuba's scene holds) carries the user's BSDF,
    so ``si.bsdf()`` of a hit on the smooth surface is the user's; its one triangle is
    degenerate, so Embree never reports a hit on it (our integrators find the surface)."""
    scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": ico_file,
                                                 "bsdf": {"type": "roughconductor"}}})
    (shape,) = [s for s in scene.shapes() if type(s).__name__ == "SpherePatchShape"]
    assert "RoughConductor" in str(shape.bsdf())
    # rays through the centre from all sides: Mitsuba's own traversal sees nothing
    d = np.random.default_rng(0).normal(size=(256, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = mi.Ray3f(mi.Point3f(-3 * d.T), mi.Vector3f(d.T))
    assert not np.any(np.array(scene.ray_intersect(rays).is_valid()))


def test_gallery_lines_in_the_readme_are_the_summary_s():
    """The gallery's figures (docs/gallery.md) are scripts/figures.py's lines for the committed
    docs/gallery/summary.json (its own formatter, case_line), verbatim, one per case, and
    every picture it and the README show exists."""
    import importlib.util
    import json
    import os

    from conftest import ROOT

    spec = importlib.util.spec_from_file_location("figures", os.path.join(ROOT, "scripts", "figures.py"))
    figures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(figures)
    cases = json.load(open(os.path.join(ROOT, "docs", "gallery", "summary.json")))["cases"]
    gallery = open(os.path.join(ROOT, "docs", "gallery.md"), encoding="utf-8").read()
    assert set(cases) == set(figures.CASES)
    for s in cases.values():
        assert f"- {figures.case_line(s)}\n" in gallery, s["case"]
    shown = re.findall(r"\]\(([^)]+\.png)\)", gallery)
    assert len(shown) >= 4 * len(cases)
    for rel in shown:
        assert os.path.isfile(os.path.join(ROOT, "docs", rel)), rel
    readme = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    pictures = re.findall(r"\]\((docs/[^)]+\.png)\)", readme)
    assert pictures
    for rel in pictures:
        assert os.path.isfile(os.path.join(ROOT, rel)), rel
