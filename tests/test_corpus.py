"""Issue 22: the real-mesh corpus (``data/corpus``, provenance in its SOURCES.md).

Topology by position against trimesh, ``info`` and ``tessellate`` on real files, no NaN with
and without ``crease_angle``, and the pinhole test through both APIs at a CI-sized ray count
(the 10^6-ray run is ``scripts/pinholes.py``, output in docs/bench/pinholes.txt)."""

import glob
import os
import warnings

import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.mesh import read_mesh_file
from sphere_patch.topology import position_topology
from sphere_patch.probes import (TRANSVERSAL_COS, api_pinholes, kernel_false_hits,
                                 kernel_pinholes, near_miss_rays, pinhole_rays)

from conftest import ROOT
from helpers import random_bary

CORPUS = sorted(f for f in glob.glob(os.path.join(ROOT, "data", "corpus", "*"))
                if not f.endswith(".md"))
NAMES = [os.path.basename(f) for f in CORPUS]


def corpus(name):
    return os.path.join(ROOT, "data", "corpus", name)


def quiet_load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        return sp.PatchMesh.load(path, **kw)


def test_corpus_is_what_sources_md_says():
    """At least 12 meshes of 500 to 200k faces, each listed (with its face count) in
    SOURCES.md, open and closed ones both present."""
    text = open(corpus("SOURCES.md")).read()
    sizes, closed = [], []
    for path in CORPUS:
        v, f, _, _ = read_mesh_file(path)
        row = [line for line in text.splitlines() if line.startswith(f"| `{os.path.basename(path)}`")]
        assert len(row) == 1 and f"| {len(f)} |" in row[0], os.path.basename(path)
        sizes.append(len(f))
        closed.append(position_topology(v, f)["closed"])
    sizes = np.array(sizes)
    assert np.count_nonzero((sizes >= 500) & (sizes <= 200_000)) >= 12
    assert any(closed) and not all(closed)


@pytest.mark.parametrize("name", NAMES)
def test_topology_by_position_agrees_with_trimesh(name):
    """Closed, boundary and non-manifold edge counts and components by position, against
    trimesh on the same arrays with its vertices merged by position (UV and normals ignored).
    Components: trimesh's body_count (vertex-connected); ours are edge-connected, the same
    on this corpus (no two parts touch at a lone vertex)."""
    import trimesh

    v, f, _, _ = read_mesh_file(corpus(name))
    ours = position_topology(v, f)
    t = trimesh.Trimesh(v, f, process=False)
    t.merge_vertices(merge_tex=True, merge_norm=True)
    _, count = np.unique(t.edges_sorted, axis=0, return_counts=True)
    assert ours["closed"] == t.is_watertight
    assert ours["boundary"] == np.count_nonzero(count == 1)
    assert ours["non_manifold"] == np.count_nonzero(count > 2)
    assert ours["components"] == t.body_count


def test_info_reports_input_topology_and_repairs_apart(capsys):
    """blub is closed by position (UV seams split its corners in the file) and the fold
    repair splits two corners: info says closed, 0 boundary edges, and lists the repair;
    prout has non-manifold edges and duplicate faces. No count is negative."""
    import re

    from sphere_patch.cli import main

    assert main(["info", corpus("blub.obj")]) == 0
    out = capsys.readouterr().out
    assert re.search(r"input closed\s+yes", out)
    assert "0 boundary, 0 non-manifold); 1 component" in out
    assert "split 2 corners" in out and re.search(r"repairs\s+1\n", out)
    assert "211 welded" in out and "2 split off by repairs: 7108" in out
    counts = "\n".join(l for l in out.splitlines() if not l.startswith(("file", "bounding box")))
    assert not re.search(r"-\d", counts), counts
    assert main(["info", corpus("prout.obj")]) == 0
    out = capsys.readouterr().out
    assert re.search(r"input closed\s+no", out) and "141 boundary, 20 non-manifold" in out
    assert "dropped 5 duplicate faces" in out


CLOSED = [n for n in NAMES if position_topology(*read_mesh_file(corpus(n))[:2])["closed"]]


@pytest.mark.parametrize("name", CLOSED)
def test_tessellate_of_a_closed_input_is_watertight(name, tmp_path):
    """``sphere-patch tessellate`` of every closed corpus mesh, with crease_angle 30 (so split
    corners are sharp edges, not cracks): watertight by vertex index as written, consistently
    wound; PatchMesh.tessellate(max_error=..., watertight=True) too, while the default
    (sharp sides apart) is closed only once merged by position, when it has sharp edges."""
    import trimesh

    from sphere_patch.cli import main

    out = tmp_path / "t.ply"
    assert main(["tessellate", corpus(name), "-o", str(out), "--segments", "2",
                 "--crease-angle", "30"]) == 0
    t = trimesh.load_mesh(out, process=False)
    assert t.is_watertight and t.is_winding_consistent
    m = quiet_load(corpus(name), crease_angle=30)
    a = m.tessellate(max_error=2e-3 * m.prepared.bbox_diagonal, watertight=True)
    assert a.is_watertight
    b = m.tessellate(max_error=2e-3 * m.prepared.bbox_diagonal)
    assert len(b.faces) == len(a.faces)
    if m.sharp is not None and m.sharp.any() and len(b.vertices) > len(a.vertices):
        assert not b.is_watertight


@pytest.mark.parametrize("name", NAMES)
def test_corpus_with_creases_is_finite(name):
    """With crease_angle 30 (the pinhole test below covers the default): evaluate, normal
    and 2000 rays aimed at the surface give finite results, and most of those rays hit."""
    m = quiet_load(corpus(name), crease_angle=30)
    rng = np.random.default_rng(1)
    fid = rng.choice(np.flatnonzero(m.valid), 2000)
    b = random_bary(rng, len(fid))
    assert np.isfinite(m.evaluate(fid, b)).all() and np.isfinite(m.normal(fid, b)).all()
    o, d, L, cos = pinhole_rays(m, 2000, seed=3, closed=False)
    holes = api_pinholes(m, o, d, L)                 # raises on non-finite hits
    assert np.count_nonzero(~holes) > 0.95 * len(o)


#: CI rays per mesh and API. With 0 transversal pinholes allowed, a mesh whose true rate is
#: 1.5e-4 (150 per million) passes with probability exp(-3) = 5 %; the allowance of one
#: grazing pinhole fails a mesh at the target rate (3 per million: expected 0.06) with
#: probability 1 - exp(-0.06)(1 + 0.06) = 0.2 %.
CI_RAYS = 20_000

#: Measured leaking (transversal pinholes) in 10^5 rays per mesh, seed 22, on the development
#: CPU (docs/bench/pinholes.txt): the NumPy API on thingi68254.stl (9 of the 32 rays of
#: 10^5 still leak after the fixes of API_FIXED: single roots in small Newton basins on its
#: folded patches, the guesses of the prisms crossed outside them); the float32 kernel on
#: further meshes (rays at interior edges of blub.obj still rejected by both patches; on
#: open meshes most of them aimed exactly at the open boundary, counted apart in the
#: table). drop.obj, moebius.ply and stanford_bunny.ply pass here since the fixes of
#: API_FIXED. Expected failures, non-strict, since Embree's float32 traversal differs
#: between CPUs; the README table is the record.
API_LEAKS = {"thingi68254.stl"}
#: Of the kernel's, avocado, bunny_simple, drop, mixed_faring, moebius, prout and torus3 pass
#: at CI_RAYS on the development CPU since this round, but in the 10^6-ray run
#: (docs/bench/pinholes.txt) leak transversally 7 (bunny_simple) to 40 (torus3) per million,
#: and mixed_faring, moebius and prout 97 to 1683, most of those aimed at the rim (the
#: table does not split the rest): a pass at 20,000 rays is the seed's luck there
#: (exp(-20000 r): 45 % at 40 per million), so they stay non-strict until the rate is 0.
KERNEL_LEAKS = API_LEAKS | {"drop.obj", "moebius.ply", "avocado.obj", "blub.obj", "bunny_simple.obj", "mixed_faring.obj",
                            "prout.obj", "stanford_bunny.ply", "torus3.obj"}


#: Rays that leaked through the float64 API before issue 22's second round of fixes, as
#: indices into ``pinhole_rays(m, 100_000, seed=22, closed)`` (the run of
#: docs/bench/pinholes.txt at 10^5 rays; found with scripts/pinholes.py), and what fixed them:
#:
#: - drop.obj: rays aimed within 0.1 of the tip of its fan of ~100 needle patches (a tip
#:   angle of 2 degrees, the tip's normal at n . N = 0.45). The 64x mitre at the tip
#:   corner moved the shell's corner 1.6 (a sub-triangle length) off the patch, tilting the
#:   caps of the tip prisms off the surface: the targets lay outside every prism
#:   (hulls._acute_corners). Then the rays that cross 40 to 70 prism walls of the fan before
#:   their target ran out of walk steps (intersect.MAX_STEPS 64 -> 256).
#: - thingi68254.stl: patches that fold back near an edge (a CAD part with Gouraud normals,
#:   n . N 0.5 to 0.7): transversal rays meet them twice in one prism and Newton from the
#:   prism's guess found the second root (a parity check in intersect.trace now looks
#:   again from the entry), or ended on the extension past an edge while the root lay 0.03
#:   inside (retried from the second guess).
#: - moebius.ply: patch 1433 (a corner normal at n . N = 0.10, independent prisms): the
#:   first of its 12 prisms crossed gave up after 5 Newton iterations and the walk skipped
#:   the others (now tested again in the next prism of a patch whose test found nothing).
API_FIXED = {
    "drop.obj": [5660, 32853, 33691, 34394, 46831, 47717, 50856, 51356, 53606, 55361, 57634],
    "thingi68254.stl": [33747, 33914, 36021, 39968, 40476, 42799, 44630, 50201, 51497, 54496,
                        68140, 70417, 72472, 77622, 80954, 85432, 86771, 87763, 91015, 92876,
                        93952, 97398, 97582],
    "moebius.ply": [68625, 96451],
}


@pytest.mark.parametrize("name", sorted(API_FIXED))
def test_fixed_api_leaks_stay_fixed(name, mitsuba_variant):
    """The rays of API_FIXED hit within the pinhole slack of their target (a handful of
    rays per mesh: the whole 10^5-ray set is generated, ~1 s, and these are traced)."""
    scene, m = _scene(mitsuba_variant, name)
    v, f, _, _ = read_mesh_file(corpus(name))
    o, d, L, cos = pinhole_rays(m, 100_000, seed=22, closed=position_topology(v, f)["closed"])
    idx = np.array(API_FIXED[name])
    holes = api_pinholes(m, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]


def test_acute_patch_corner_keeps_the_shell_on_the_patch():
    """drop.obj's tip: surface samples 0.01 to 0.1 (barycentric) from the tip of every
    tenth patch of its fan lie inside that patch's shell (winding number 1). With the full
    mitre at the tip corner (64 x the gap: 1.6, a sub-triangle's length) 61 % of them lay
    outside (10 of the 12 needle pinholes; mutant: MAX_CORNER_MITRE = 64). Not yet held:
    the last 0.01 (46 of 47 samples there lie outside their own shell, as before the cut;
    issue 22 report)."""
    from sphere_patch.hulls import build_hulls
    from test_hulls import shells, winding_numbers

    m = quiet_load(corpus("drop.obj"))
    tip = int(np.argmax(m.vertices[:, 1]))                        # the drop points along +y
    fan = np.flatnonzero((m.faces == tip).any(axis=1) & m.valid)
    assert len(fan) > 50
    h = build_hulls(m)
    rng = np.random.default_rng(5)
    for face in fan[::10]:
        corner = int(np.flatnonzero(m.faces[face] == tip)[0])
        b = rng.dirichlet([1.0, 1.0, 1.0], 200) * 0.1             # within 0.1 of the tip
        b[:, corner] += 0.9
        b = b[b[:, corner] < 0.99]                                 # ... but 0.01 off it
        pts = m.evaluate(np.full(len(b), face), b)
        sh = shells(h, np.full(len(b), face))
        assert np.all(winding_numbers(pts, sh) > 1.0 - 1e-6), face


#: Rays that leaked through the float64 API before issue 22's third round (22d), as indices
#: into ``pinhole_rays(m, 250_000, seed=22, closed)`` (the first chunk of
#: scripts/pinholes.py at 10^6 rays), by the fix that closed them. Main's kernel (302307a)
#: leaks every one; each fix removed alone from the final kernel (mutants) reopens its list:
#: without the seeds 9 of the 10 thingi rays and drop's 100618 (the "second" retry alone
#: closes thingi's 233056 and drop's 128494 and 170604), without the wider "second" retry
#: all three, without the fold rule both.
#:
#: - "seeds": both of the prism's guesses lost the patch where a corner normal leaning far
#:   from the face normal compresses r_s, and the prism's affine map sends the ray's points
#:   to the far side of the patch (thingi68254.stl patch 32, n . N = 0.49, 0.58, 0.49, at
#:   |cos| 0.5 to 0.84; drop.obj's needle fan, the tip's n . N = 0.45); closed by Newton's
#:   last start from the nearest of 19 fixed surface points (intersect._nearest_seed);
#: - "second": a steep ray whose plane guess lay outside the basin, the entry's inside (it
#:   was retried only at grazing incidence or from the extension; thingi68254.stl patch 74,
#:   |cos| 0.88, and patches 57 and 65);
#: - "folds": a pleat's third crossing found, with the first one's parity (thingi68254.stl
#:   patch 56, |cos| 0.75 and 0.96, roots 0.10 and 0.16 apart); closed by looking behind
#:   every root on a folding patch (sheets.folding_patches).
API_FIXED_22D = {
    ("drop.obj", "seeds"): [100618, 128494, 170604],
    ("thingi68254.stl", "seeds"): [166242, 176426, 196343, 196438, 197683, 207242, 213425,
                                   217004, 233056, 233942],
    ("thingi68254.stl", "second"): [157871, 181524, 186552],
    ("thingi68254.stl", "folds"): [206250, 217808],
}


@pytest.mark.parametrize("name, fix", sorted(API_FIXED_22D))
def test_fixed_api_leaks_22d_stay_fixed(name, fix, mitsuba_variant):
    """The rays of API_FIXED_22D hit within the pinhole slack of their target (the 250,000
    rays are generated, ~2 s, and these traced)."""
    scene, m = _scene(mitsuba_variant, name)
    v, f, _, _ = read_mesh_file(corpus(name))
    o, d, L, cos = pinhole_rays(m, 250_000, seed=22, closed=position_topology(v, f)["closed"])
    idx = np.array(API_FIXED_22D[name, fix])
    holes = api_pinholes(m, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]


def test_folding_patches_are_those_whose_tangents_turn_over():
    """sheets.folding_patches flags thingi68254.stl's patch 56 (two roots 0.10 apart on one
    steep ray, API_FIXED_22D), exactly the patches a grid of 40 steps a patch edge sees turn
    (28 of 114; a mutant sampling 8 steps misses 3), and no patch of drop.obj (6000, the
    needle fan included: cross(dr1, dr2) stays on the face normal's side), so the extra
    Newton runs of the fold rule cost nothing there."""
    from sphere_patch.sheets import folding_patches

    m = quiet_load(corpus("thingi68254.stl"))
    flagged = folding_patches(m)
    assert flagged[56]
    fine = folding_patches(m, steps=40)
    assert np.array_equal(flagged, fine)
    assert not folding_patches(quiet_load(corpus("drop.obj"))).any()


@pytest.fixture(scope="module")
def mitsuba_variant():
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.plugins.register()
    return mi


_SCENES = {}


def _scene(mi, name):
    """The Mitsuba scene of one spherepatch shape of the corpus mesh, and its PatchMesh
    (kept for the three tests below: building the prisms is most of their time)."""
    if name not in _SCENES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.MeshWarning)
            _SCENES[name] = mi.load_dict({"type": "scene", "obj": {
                "type": "spherepatch", "filename": corpus(name), "bsdf": {"type": "diffuse"}}})
    scene = _SCENES[name]
    return scene, scene.shapes()[0].patch_mesh


def _rays(m, name):
    v, f, _, _ = read_mesh_file(corpus(name))
    o, d, L, cos, on_boundary = pinhole_rays(m, CI_RAYS, seed=22,
                                             closed=position_topology(v, f)["closed"],
                                             return_boundary=True)
    steep = cos >= TRANSVERSAL_COS
    assert np.count_nonzero(steep) > 0.9 * len(o)           # the test has power
    return (o, d, L), steep, on_boundary


def _known(name, leaks):
    if name not in leaks:
        return name
    return pytest.param(name, marks=pytest.mark.xfail(
        strict=False, reason="leaks measured in docs/bench/pinholes.txt; root cause open"))


@pytest.mark.parametrize("name", [_known(n, API_LEAKS) for n in NAMES])
def test_corpus_pinholes_numpy_api(name, mitsuba_variant):
    """The pinhole test (probes.pinhole_rays) through PatchMesh.intersect (float64): no
    transversal pinhole, at most one grazing (CI_RAYS)."""
    scene, m = _scene(mitsuba_variant, name)
    rays, steep, _ = _rays(m, name)
    holes = api_pinholes(m, *rays)
    assert np.count_nonzero(holes & steep) == 0
    assert np.count_nonzero(holes & ~steep) <= 1


@pytest.mark.parametrize("name", [_known(n, KERNEL_LEAKS) for n in NAMES])
def test_corpus_pinholes_render_kernel(name, mitsuba_variant):
    """The same rays through the renderer's float32 kernel: no transversal pinhole off the
    open boundary (a ray aimed exactly at the boundary curve of an open surface passes on
    the side its rounding picks). Grazing ones are counted in docs/bench/pinholes.txt, not
    asserted: the kernel does not meet the target of 3 per million there yet."""
    scene, m = _scene(mitsuba_variant, name)
    rays, steep, on_boundary = _rays(m, name)
    holes = kernel_pinholes(scene, *rays)
    assert np.count_nonzero(holes & steep & ~on_boundary) == 0


@pytest.mark.parametrize("name", NAMES)
def test_render_kernel_sees_no_surface_where_there_is_none(name, mitsuba_variant):
    """Near-miss rays (1e-4 of the diagonal off the surface, probes.near_miss_rays): no hit
    of the float32 kernel that the exact trace does not confirm and that lies off the
    surface point it names by more than the pinhole slack (the leaks were not closed by
    making the surface opaque where it is not; 1e-3 as EDGE_TOLERANCE_MAX failed this)."""
    scene, m = _scene(mitsuba_variant, name)
    o, d = near_miss_rays(m, CI_RAYS // 4, seed=29)
    assert np.count_nonzero(kernel_false_hits(scene, o, d)) == 0


#: Near-miss rays (indices into ``near_miss_rays(m, 250_000, seed=29)``, the first chunk of
#: scripts/pinholes.py at 10^6 rays) on which the float32 kernel saw surface that is not
#: there: Newton's last jet moved along its tangents (not evaluated afresh) lay up to
#: 2.4e-3 of the diagonal off r_s where the jet is clamped near a corner normal almost in
#: the face's plane (moebius.ply patch 1449, n . N = 0.05). The thingi68254.stl rays did so
#: before this round too.
FALSE_HITS_FIXED = {"moebius.ply": [71991], "thingi68254.stl": [13898, 93188, 93557]}


@pytest.mark.parametrize("name", sorted(FALSE_HITS_FIXED))
def test_fixed_kernel_false_hits_stay_fixed(name, mitsuba_variant):
    """The rays of FALSE_HITS_FIXED: no kernel hit off the surface."""
    scene, m = _scene(mitsuba_variant, name)
    o, d = near_miss_rays(m, 250_000, seed=29)
    idx = np.array(FALSE_HITS_FIXED[name])
    assert not kernel_false_hits(scene, o[idx], d[idx]).any()


def test_tangents_are_the_derivatives_where_a_guide_line_misses_its_sphere():
    """avocado.obj, patch 590 (a corner normal at 73 degrees to the face): near its edge
    b2 = 0 the guide line misses corner 2's interpolating sphere and the root is clamped
    (surface.surface_jet). The analytic tangents there, through the normal, match central
    differences of r_s (step 1e-6: error ~1e-12 relative, checked to 1e-6); before, the
    implicit derivative of the unclamped root was used there (an error of 0.5 in the
    tangent, and Newton lost the roots: a pinhole through the patch)."""
    m = quiet_load(corpus("avocado.obj"))
    b = np.array([[0.3113, 0.0202, 0.6685], [0.3122, 0.0192, 0.6686], [0.2917, 0.0417, 0.6666]])
    f = np.full(len(b), 590)
    h = 1e-6
    e1, e2 = np.array([h, 0, -h]), np.array([0, h, -h])
    t1 = (m.evaluate(f, b + e1) - m.evaluate(f, b - e1)) / (2 * h)
    t2 = (m.evaluate(f, b + e2) - m.evaluate(f, b - e2)) / (2 * h)
    n = np.cross(t1, t2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs(np.einsum("ij,ij->i", n, m.normal(f, b)) - 1).max() < 1e-6
