"""The accuracy study: exact references, exactness of the paper's surface on spheres, a
comparison that can fail, convergence under refinement, and the command's JSON output."""

import json
import os

import numpy as np
import pytest

import sphere_patch as sp  # noqa: F401  (configures Dr.Jit before anything else uses it)
from sphere_patch.study import accuracy as acc
from sphere_patch.study import methods as me
from sphere_patch.study import references as refs
from sphere_patch.surface.geometry import unit

from conftest import ROOT

def _surface_points(ref, n, rng):
    """Random points on ``ref`` away from its rims and apex (where the closest point of a point
    off the surface may be the rim, not the foot of the normal), with exact normals."""
    x, nrm = ref.sample(4 * n, rng)
    if isinstance(ref, refs.Cylinder):
        keep = np.abs(x[:, 2]) < 0.9 * ref.H / 2
    elif isinstance(ref, refs.Cone):
        keep = (x[:, 2] > 0.1 * ref.H) & (x[:, 2] < 0.9 * ref.H)
    else:
        keep = np.ones(len(x), bool)
    return x[keep][:n], nrm[keep][:n]


@pytest.mark.parametrize("ref", refs.REFERENCES(), ids=lambda r: r.name)
def test_reference_distance_is_exact(ref):
    rng = np.random.default_rng(7)
    x, nrm = _surface_points(ref, 2000, rng)
    # Points built on the surface are at distance 0, and their closest point is themselves.
    assert ref.distance(x).max() < 1e-14
    assert np.abs(ref.closest(x) - x).max() < 1e-14
    # Moved along the exact normal by d (less than the smallest radius of curvature), they
    # are at distance |d|, with the same normal; the line back along the normal meets the
    # surface at t = -d.
    d = rng.uniform(-0.1, 0.1, len(x))
    y = x + d[:, None] * nrm
    dist, n_y = ref.distance_normal(y, hint=x)
    assert np.abs(dist - np.abs(d)).max() < 1e-14
    assert np.abs(ref.distance(y) - np.abs(d)).max() < 1e-14
    assert np.abs(n_y - nrm).max() < 1e-13
    assert np.abs(ref.line_hit(y, nrm) + d).max() < 1e-13
    # An oblique line through a surface point meets it there (t = 0 is the nearest root).
    tilt = unit(nrm + 0.3 * rng.normal(size=nrm.shape))
    assert np.abs(ref.line_hit(x, tilt)).max() < 1e-12


@pytest.mark.parametrize("ref", refs.REFERENCES(), ids=lambda r: r.name)
@pytest.mark.parametrize("level", [0, 1])
def test_reference_meshes(ref, level):
    """Vertices on the surface, exact unit normals there, faces counter-clockwise from outside."""
    v, f, n = ref.mesh(level)
    assert ref.distance(v).max() < 1e-14
    apex = np.isclose(v[:, 2], getattr(ref, "H", np.inf)) & isinstance(ref, refs.Cone)
    assert np.abs(ref.normal(v[~apex]) - n[~apex]).max() < 1e-14
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, n[f].sum(axis=1)) > 0)
    counts = {"cylinder": 16, "cone": 8, "cone-axis": 8, "torus": 96, "sphere": 80, "ellipsoid": 80}
    if level == 0:
        assert len(f) == counts[ref.name]


def test_cone_apex_normals():
    """Per-face apex: one apex corner per face, normal along the face's middle generator (so
    the patches, welded nowhere there, crack along the slant edges); axis apex: one vertex."""
    ref = refs.Cone(apex="faces")
    v, f, n = ref.mesh(0)
    mesh = sp.PatchMesh(v, f, n)
    assert len(mesh.prepared.vertices) == 16
    apex = f[:, 2]
    mid = 0.5 * (v[f[:, 0]] + v[f[:, 1]])
    assert np.allclose(n[apex], ref.normal(mid))
    res = acc.measure(me.build("paper", mesh), ref, mesh, steps=20)
    assert res["crack_max"] > 1e-4
    assert res["edge_samples"] == 8 * 21          # the 8 slant edges, matched by position
    v, f, n = refs.Cone(apex="axis").mesh(0)
    assert len(v) == 9 and np.allclose(n[8], [0, 0, 1])


def test_methods_share_corners_and_normals():
    """Every method interpolates the mesh vertices and returns unit normals; the paper's
    surface and PN triangles have the vertex normals there (flat has its face normal, and
    Phong tessellation's geometric normal at a corner is not the vertex normal either)."""
    v, f, n = refs.Torus().mesh(0)
    mesh = sp.PatchMesh(v, f, n)
    fid = np.repeat(np.arange(len(f)), 3)
    bary = np.tile(np.eye(3), (len(f), 1))
    corner = mesh.prepared.faces[fid, np.tile(np.arange(3), len(f))]
    for name in me.available():
        m = me.build(name, mesh)
        assert np.abs(m.evaluate(fid, bary) - mesh.prepared.vertices[corner]).max() < 1e-12
        nm = m.normal(fid, bary)
        assert np.allclose(np.linalg.norm(nm, axis=1), 1)
        if name in ("paper", "pn"):
            assert np.abs(nm - mesh.prepared.normals[corner]).max() < 1e-9, name


def test_method_normals_match_finite_differences():
    """The analytic normals of flat/phong/pn are the normals of their own surfaces."""
    v, f, n = refs.Ellipsoid().mesh(0)
    mesh = sp.PatchMesh(v, f, n)
    rng = np.random.default_rng(3)
    fid = rng.integers(0, len(f), 500)
    b = rng.dirichlet([2, 2, 2], 500)
    h = 1e-6
    for name in ("flat", "phong", "pn"):
        m = me.build(name, mesh)
        d1 = (m.evaluate(fid, b + h * me.PARAM_DIRS[0]) - m.evaluate(fid, b - h * me.PARAM_DIRS[0])) / (2 * h)
        d2 = (m.evaluate(fid, b + h * me.PARAM_DIRS[1]) - m.evaluate(fid, b - h * me.PARAM_DIRS[1])) / (2 * h)
        fd = unit(np.cross(d1, d2))
        assert np.abs(fd - m.normal(fid, b)).max() < 1e-7, name


def test_icosphere_paper_exact_and_peers_not():
    """On the 80-triangle icosphere every metric of the paper's surface is at float precision;
    PN triangles and Phong tessellation are not exact there (the comparison can fail)."""
    ref = refs.Sphere()
    v, f, n = ref.mesh(0)
    assert len(f) == 80
    mesh = sp.PatchMesh(v, f, n)
    paper = acc.measure(me.build("paper", mesh), ref, mesh, steps=40)
    assert paper["misses"] == 0
    assert paper["delta_max"] < 1e-14 and paper["dist_max"] < 1e-14
    assert paper["normal_max"] < 1e-10 and paper["jump_max"] < 1e-10   # degrees
    assert paper["crack_max"] < 1e-14
    for name in ("pn", "phong"):
        res = acc.measure(me.build(name, mesh), ref, mesh, steps=40)
        assert res["dist_max"] > 1e-3 and res["delta_max"] > 1e-3, name
        assert res["normal_max"] > 1.0 and res["jump_max"] > 1.0, name


#: the page of the accuracy study, which prints its tables
ACCURACY_PAGE = os.path.join(ROOT, "docs", "accuracy.md")


def readme_convergence():
    """The convergence table of docs/accuracy.md: {surface: {method: order or "exact"}}."""
    text = open(ACCURACY_PAGE, encoding="utf-8").read()
    table = text[text.index("## Convergence"):].split("\n\n")[2].splitlines()
    methods = [c.strip() for c in table[0].strip("|").split("|")][2:]
    out = {}
    for line in table[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        out[cells[0]] = dict(zip(methods, cells[2:]))
    return out


def test_convergence_on_torus_at_the_readme_orders():
    """Every method converges on the torus (4 levels, halving the edge length) at the order
    docs/accuracy.md states (paper 2.03, smooth 3.05, pn 3.80, ...). Margin 0.05: its orders
    come from 40 sampling steps per edge, this run from 8, which changes the largest distance
    per level by under 1% and so a 4-level least-squares slope by under 0.02 (measured: at
    most 0.01); printing adds 0.005. A method one order lower, or an error that stops falling,
    fails."""
    result = acc.study(steps=8, levels=4, surfaces=["torus"])
    by_method = {c["method"]: c for c in result["convergence"]}
    assert set(by_method) == set(me.available())
    assert by_method["paper"]["triangles"] == [96, 384, 1536, 6144]
    stated = readme_convergence()["torus"]
    assert set(stated) == set(by_method)
    for name, c in by_method.items():
        assert abs(c["order_dist_max"]["fit"] - float(stated[name])) <= 0.05, (name, c)


def test_readme_convergence_table_is_the_json():
    """The convergence orders of docs/accuracy.md are the committed JSON's (printed to 2
    decimals)."""
    data = json.load(open(os.path.join(ROOT, "docs", "accuracy", "accuracy.json")))
    stated = readme_convergence()
    for c in data["convergence"]:
        o = c["order_dist_max"]
        assert stated[c["surface"]][c["method"]] == ("exact" if o["exact"] else f"{o['fit']:.2f}")
    assert sum(len(v) for v in stated.values()) == len(data["convergence"])


def test_cli_json_has_every_pair_and_the_readme_rows(tmp_path, capsys):
    """The command at the study's sampling (40 steps, level 0) writes every (surface, method)
    pair, and its rows are docs/accuracy.md's Table 1 as printed (3 significant digits). Cells at
    rounding level (below 1e-10: cracks, normal jumps and errors of exact methods, ~1e-16 to
    1e-13, which FMA contraction changes between CPUs) need only be below 1e-10 in both."""
    from sphere_patch.cli import main

    path = tmp_path / "acc.json"
    assert main(["accuracy", "--levels", "1", "--steps", "40", "--json", str(path), "--quiet"]) == 0
    data = json.loads(path.read_text())
    pairs = {(r["surface"], r["method"]) for r in data["rows"]}
    surfaces = [r.name for r in refs.REFERENCES()]
    assert pairs == {(s, m) for s in surfaces for m in me.available()}
    assert len(data["rows"]) == len(pairs)
    for r in data["rows"]:
        assert all(np.isfinite(r[k]) for k in acc.METRICS), r
    out = capsys.readouterr().out
    assert "| surface | triangles | method |" in out
    for published in acc.PAPER_TABLE1.values():       # the paper's figures in their columns
        assert f"| {published['delta_max']:g} | {published['delta_mean']:g} |" in out
    readme = open(ACCURACY_PAGE, encoding="utf-8").read()
    # Table 1 as docs/accuracy.md prints it: its section only (other tables may have 13 columns)
    readme = readme.split("## Table 1, at the coarse meshes", 1)[1].split("\n## ", 1)[0]
    def rows(text):
        return {tuple(c.strip() for c in line.strip("|").split("|"))[:3]:
                [c.strip() for c in line.strip("|").split("|")][3:]
                for line in text.splitlines() if line.count("|") == 14 and "---" not in line
                and not line.startswith("| surface")}
    ours, stated = rows(out), rows(readme)
    assert len(ours) == len(pairs) and set(ours) == set(stated)
    for key, cells in ours.items():
        for a, b in zip(cells, stated[key]):
            if a == "-" or b == "-" or max(float(a), float(b)) >= 1e-10:
                assert a == b, (key, cells, stated[key])
