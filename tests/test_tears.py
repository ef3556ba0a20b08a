"""The tear repair (sphere_patch.trace.tears): on real meshes the paper's surface folds over itself
or jumps where corner normals lean far from their faces; at the defaults those patches are
mended (their corners creased, crack-free), the rest of the mesh keeps the paper's surface,
and the repair is reported. ``mend_tears=False`` keeps the paper's surface."""

import os
import warnings

import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.mesh.creases import split_creases
from sphere_patch.trace.hulls import build_hulls
from sphere_patch.trace.tears import mend_tears, switching_patches, torn_patches
from sphere_patch.mesh.topology import position_ids

from conftest import ROOT, icosphere
from helpers import crack

CORPUS = os.path.join(ROOT, "data", "corpus")


def load(name, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", sp.MeshWarning)
        m = sp.PatchMesh.load(os.path.join(CORPUS, name), **kw)
    return m, [str(w.message) for w in caught if issubclass(w.category, sp.MeshWarning)]


@pytest.fixture(scope="module")
def llvm():
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.register()
    return mi


@pytest.fixture(scope="module")
def suzanne():
    """The monkey head (its file normals) at the defaults, and as the paper builds it."""
    return load("suzanne.obj"), load("suzanne.obj", mend_tears=False)


def test_the_paper_surface_of_real_meshes_tears_and_the_defaults_mend_it(suzanne):
    """suzanne.obj's paper surface has folding and jumping patches; at the defaults none is
    left, the repair is a MeshWarning naming the file and in ``prepared.repairs``."""
    (m, caught), (paper, _) = suzanne
    from sphere_patch.trace.sheets import folding_patches

    assert folding_patches(paper).sum() >= 10 and switching_patches(paper).sum() >= 5
    assert not torn_patches(m).any()
    said = [w for w in caught if "mended" in w]
    assert len(said) == 1 and "suzanne.obj" in said[0] and "torn patches" in said[0]
    assert any("mended" in r for r in m.prepared.repairs)
    assert not any("mended" in r for r in paper.prepared.repairs)


def test_mended_surface_is_crack_free_and_elsewhere_the_papers(suzanne):
    """Every edge's two sides meet (by position, sharp edges included), and every patch whose
    corner normals and sharp edges the repair left alone is the paper's patch, point for
    point: most of the mesh."""
    (m, _), (paper, _) = suzanne
    assert crack(m) <= 1e-12 * m.prepared.bbox_diagonal
    assert m.face_count == paper.face_count
    same = np.all(m.normals[m.faces] == paper.normals[paper.faces], axis=(1, 2))
    sharp = lambda x: np.zeros(x.faces.shape, bool) if x.sharp is None else x.sharp
    same &= np.all(sharp(m) == sharp(paper), axis=1)
    keep = np.flatnonzero(same & m.valid)
    assert len(keep) > 0.5 * m.face_count, len(keep)
    rng = np.random.default_rng(1)
    b = rng.dirichlet(np.ones(3), len(keep))
    assert np.array_equal(m.evaluate(keep, b), paper.evaluate(keep, b))


def test_torn_patches_blow_up_the_prisms_and_the_defaults_do_not(suzanne):
    """The cause of the exact mode's cliffs: the bounding prisms of torn patches reach far
    outside the mesh, so a random line through its box meets thousands of prism boxes
    (Cauchy's formula: their areas over the box's); at the defaults a few."""
    import sys

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from bench_real_meshes import expected_candidates

    (m, _), (paper, _) = suzanne
    assert expected_candidates(paper) > 1000
    assert expected_candidates(m) < 10


def test_tessellated_mode_loads_the_mended_mesh_and_refuses_the_torn_one(llvm):
    """``mode="tessellated"`` at max_error_rel 1e-4: suzanne.obj loads at the defaults; with
    ``mend_tears`` false the shape (the paper's surface) is refused, naming the tear."""
    import mitsuba as mi

    path = os.path.join(CORPUS, "suzanne.obj")
    shape = {"type": "spherepatch", "filename": path, "mode": "tessellated",
             "max_error_rel": 1e-4}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        scene = mi.load_dict({"type": "scene", "s": shape})
        assert scene.shapes()[0].face_count() > 0
        with pytest.raises(Exception, match="of them are torn .*mend_tears=True"):
            mi.load_dict({"type": "scene", "s": dict(shape, mend_tears=False)})


def test_a_mesh_without_tears_is_left_as_it_is():
    """An icosphere with exact normals: nothing tears, the defaults give the paper's arrays
    and no warning."""
    v, f, n = icosphere(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", sp.MeshWarning)
        m = sp.PatchMesh(v, f, n)
    paper = sp.PatchMesh(v, f, n, mend_tears=False)
    assert not torn_patches(paper).any()
    for a, b in ((m.vertices, paper.vertices), (m.faces, paper.faces), (m.normals, paper.normals)):
        assert np.array_equal(a, b)
    assert m.sharp is None and m.prepared.repairs == ()


def test_split_creases_at_marked_vertices_only():
    """A cube (Gouraud normals, every edge a 90 degree crease) split at one marked corner: that
    corner gets one vertex per fan (3), with its fan's face normal; every other corner keeps
    its one vertex and its averaged normal."""
    import trimesh

    cube = trimesh.creation.box()
    v, f = np.asarray(cube.vertices, float), np.asarray(cube.faces)
    m = sp.PatchMesh(v, f)
    at = np.zeros(len(m.vertices), bool)
    at[0] = True
    V, F, N, creases = split_creases(m.vertices, m.faces, m.normals, m.valid, 30.0, at=at)
    assert len(V) == len(m.vertices) + 2 and creases == 3
    pos = position_ids(V)
    at0 = np.flatnonzero(np.all(V == m.vertices[0], axis=1))
    assert len(at0) == 3 and len(np.unique(pos[at0])) == 1
    assert np.allclose(np.abs(N[at0]).max(axis=1), 1.0)             # axis-aligned face normals
    others = [i for i in range(len(V)) if i not in at0]
    assert np.allclose(np.abs(N[others]), 1 / np.sqrt(3))            # still the averaged normal
    V2, _, N2, _ = split_creases(m.vertices, m.faces, m.normals, m.valid, 30.0)
    assert len(V2) == 3 * len(m.vertices)                            # unmarked: every corner


def test_mend_tears_splits_corners_where_creasing_is_not_enough():
    """A nearly flat fan (faces meeting at a few degrees: no crease at any of the repair's
    angles) whose rim normals lean 60 degrees sideways, along the rim (a twist: the guide
    lines cross): every patch tears; the repair splits the leaning corners off with their
    face's normal, and then nothing tears, and no edge cracks."""
    r = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 9)[:-1]])
    v = np.vstack([[0.0, 0.0, 0.1], r])
    f = np.array([[0, 1 + i, 1 + (i + 1) % 8] for i in range(8)])
    n = np.tile([0.0, 0.0, 1.0], (9, 1))
    along = np.column_stack([-r[:, 1], r[:, 0], np.zeros(8)])
    n[1:] = np.sin(np.radians(60.0)) * along + np.cos(np.radians(60.0)) * n[1:]
    paper = sp.PatchMesh(v, f, n, mend_tears=False)
    assert torn_patches(paper).all()
    make = lambda p: sp.PatchMesh(None, None, mend_tears=False, _prepared=p)
    prep, message = mend_tears(paper.prepared, make)
    assert "splitting" in message
    mended = make(prep)
    assert not torn_patches(mended).any() and crack(mended) <= 1e-12


def test_info_reports_the_tear_repair(capsys):
    """``sphere-patch info`` lists the repair at the defaults, not with --keep-tears."""
    from sphere_patch.cli import main

    path = os.path.join(CORPUS, "suzanne.obj")
    assert main(["info", path]) == 0
    assert "mended" in capsys.readouterr().out
    assert main(["info", path, "--keep-tears"]) == 0
    assert "mended" not in capsys.readouterr().out


def test_native_shape_traces_the_mended_surface(llvm):
    """The native shape at the defaults traces the mended surface, and with ``mend_tears``
    false the paper's: on rays at the mended patches, its hits are the Dr.Jit kernel's
    (float64, the same float32 rays) on that surface, and the two surfaces differ there."""
    import mitsuba as mi

    path = os.path.join(CORPUS, "suzanne.obj")
    (m, _), (paper, _) = load("suzanne.obj"), load("suzanne.obj", mend_tears=False)
    changed = np.flatnonzero(~np.all(m.normals[m.faces] == paper.normals[paper.faces],
                                     axis=(1, 2)))
    rng = np.random.default_rng(3)
    fid = rng.choice(changed, 400)
    b = rng.dirichlet(np.ones(3), len(fid))
    target = m.evaluate(fid, b)
    o = (target + 0.05 * m.prepared.bbox_diagonal * m.normal(fid, b)).astype(np.float32)
    d = (target - o).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    points = {}
    for surface, flag in ((m, True), (paper, False)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.MeshWarning)
            scene = mi.load_dict({"type": "scene", "s": {"type": "spherepatch", "filename": path,
                                                        "mend_tears": flag}})
        si = scene.ray_intersect(ray)
        ref = surface.intersect(o.astype(np.float64), d.astype(np.float64))
        hit = np.array(si.is_valid())
        p = np.array(si.p).T
        both = hit & ref.mask
        assert np.mean(hit == ref.mask) > 0.99 and both.mean() > 0.9
        gap = np.linalg.norm(p[both] - ref.point[both], axis=1)
        assert np.mean(gap < 1e-5 * m.prepared.bbox_diagonal) > 0.99, np.sort(gap)[-5:]
        points[flag] = np.where(both[:, None], ref.point, np.nan)
    moved = np.linalg.norm(points[True] - points[False], axis=1)
    assert np.nanmedian(moved) > 1e-4 * m.prepared.bbox_diagonal
