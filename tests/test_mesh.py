"""Mesh preparation: formats, welding, normals, bad input, LLVM discovery."""

import os
import warnings

import numpy as np
import pytest
import trimesh

import sphere_patch as sp
from sphere_patch import _llvm
from sphere_patch.mesh.prepare import gouraud_normals
from sphere_patch.mesh.topology import edge_topology

from conftest import icosphere, mesh_path


def test_spot_is_welded_closed_and_keeps_uvs(spot):
    p = spot.prepared
    assert len(p.vertices) == 2930 and p.corners_in == 3225
    assert p.corner_uv is not None and p.corner_uv.shape == (len(p.faces), 3, 2)
    topo = edge_topology(p.faces)
    assert topo["boundary"] == 0 and topo["non_manifold"] == 0


def test_teapot_has_boundaries(teapot):
    assert edge_topology(teapot.faces)["boundary"] > 0
    assert np.allclose(np.linalg.norm(teapot.normals, axis=1), 1)


@pytest.mark.parametrize("ext", ["ply", "stl", "off", "glb", "obj"])
def test_formats_round_trip(tmp_path, ext):
    v, f, n = icosphere(1)
    path = tmp_path / f"ico.{ext}"
    trimesh.Trimesh(v, f, process=False).export(path)
    m = sp.PatchMesh.load(path)
    assert m.face_count == len(f)
    # STL stores triangle soup: welding recovers the shared vertices
    assert len(m.vertices) == len(v)
    # the same surface as from the arrays (Gouraud normals both): faces matched by their
    # flat centroids, the surface compared at the centroids and at the edge midpoints. STL
    # and GLB store float32 (6e-8 relative, the vertices of a unit sphere), which moves the
    # Gouraud normals and the surface by a few times that: 1e-6 allowed; a format that lost
    # or permuted faces, or a wrong weld, moves points by 0.1 or more.
    from scipy.spatial import cKDTree

    ref = sp.PatchMesh(v, f)
    match = cKDTree(ref.vertices[ref.faces].mean(axis=1)).query(m.vertices[m.faces].mean(axis=1))[1]
    assert len(np.unique(match)) == len(f)
    F = len(f)
    centre = np.full((F, 3), 1 / 3)
    np.testing.assert_allclose(m.evaluate(np.arange(F), centre), ref.evaluate(match, centre),
                               atol=1e-6)
    # edge midpoints: the corner order of a face may rotate between formats, so each of ours
    # must have one of the matched face's three within the bound
    mids = [np.tile(b, (F, 1)) for b in ([0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5])]
    ours = np.stack([m.evaluate(np.arange(F), b) for b in mids], 1)
    theirs = np.stack([ref.evaluate(match, b) for b in mids], 1)
    gap = np.linalg.norm(ours[:, :, None] - theirs[:, None, :], axis=-1).min(axis=2)
    assert gap.max() <= 1e-6


def test_file_normals_are_used(tmp_path):
    v, f, n = icosphere(1)
    path = tmp_path / "ico.ply"
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    m = sp.PatchMesh.load(path)
    assert m.prepared.normal_source == "file"
    np.testing.assert_allclose(m.normals, n, atol=1e-6)
    assert sp.PatchMesh.load(path, normals="gouraud").prepared.normal_source == "gouraud"


def test_gouraud_is_angle_weighted_unit():
    v, f, n = icosphere(2)
    g = gouraud_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1, rtol=1e-12)
    assert np.min(np.einsum("ij,ij->i", g, n)) > 0.999


def _bad(match, *args, **kwargs):
    with pytest.raises(sp.MeshError, match=match):
        sp.PatchMesh(*args, **kwargs)


def test_bad_arrays():
    v, f, n = icosphere(1)
    _bad("empty", np.zeros((0, 3)), np.zeros((0, 3), int))
    bad = v.copy(); bad[3, 1] = np.nan
    _bad("NaN or Inf", bad, f)
    _bad("out of range", v, f + len(v))
    _bad("out of range", v, f - 1)
    z = n.copy(); z[0] = 0
    _bad("zero-length normals", v, f, z)
    _bad(r"shape \(V, 3\)", v[:, :2], f)
    _bad(r"<arrays>", v, f + 1000)


def test_bad_files(tmp_path):
    with pytest.raises(sp.MeshError, match="nope.obj: no such file"):
        sp.PatchMesh.load(tmp_path / "nope.obj")
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a ply file\n")
    with pytest.raises(sp.MeshError, match="junk.ply"):
        sp.PatchMesh.load(junk)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(sp.MeshError, match="empty.obj"):
        sp.PatchMesh.load(empty)


def test_degenerate_faces_dropped_with_warning():
    v, f, n = icosphere(1)
    f2 = np.vstack([f, [[0, 0, 1]], [[1, 2, 1]]])
    with pytest.warns(sp.MeshWarning, match="dropped 2 degenerate"):
        m = sp.PatchMesh(v, f2, n)
    assert m.face_count == len(f) + 2 and m.valid.sum() == len(f)
    r = m.evaluate([len(f), len(f) + 1], [[0.2, 0.3, 0.5]] * 2)
    assert np.all(np.isfinite(r)) and np.all(np.isfinite(m.normal([len(f)], [[0.2, 0.3, 0.5]])))
    assert len(m.tessellate(2).faces) == 4 * len(f)


def test_llvm_discovery(monkeypatch):
    assert os.path.exists(os.environ["DRJIT_LIBLLVM_PATH"])
    assert _llvm.llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM-19.so") == 19
    assert _llvm.llvm_major("/usr/lib/llvm-17/lib/libLLVM.so.17.0") == 17
    assert _llvm.llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1") == 19
    # a user's setting wins; a wrong one is reported with the package to install
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", "/nonexistent/libLLVM.so")
    with pytest.raises(sp.LLVMNotFoundError, match="libllvm19"):
        _llvm.configure()
    # no suitable library: the error names the package
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH")
    monkeypatch.setattr(_llvm, "candidates", lambda: [(14, "/usr/lib/libLLVM-14.so")])
    monkeypatch.setattr(_llvm.sys, "platform", "linux")
    with pytest.raises(sp.LLVMNotFoundError, match="apt-get install libllvm19"):
        _llvm.configure()
