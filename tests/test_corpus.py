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
from sphere_patch.mesh.prepare import read_mesh_file
from sphere_patch.mesh.topology import position_topology
from sphere_patch.tools.probes import (TRANSVERSAL_COS, api_pinholes, kernel_false_hits,
                                       kernel_pinholes, near_miss_rays, pinhole_rays)

from conftest import ROOT
from helpers import random_bary
from slow_tier import TEAR_MESHES

#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")

CORPUS = sorted(f for f in glob.glob(os.path.join(ROOT, "data", "corpus", "*"))
                if not f.endswith(".md"))
NAMES = [os.path.basename(f) for f in CORPUS]
#: The six meshes added for the tear repair (slow_tier.TEAR_MESHES, data/corpus/SOURCES.md):
#: their surfaces are swept through the NumPy API here, and through the native shape, which traces them on the
#: CPU variants, in test_native.py; the Dr.Jit render kernel (the CUDA variants' route) and
#: the crease_angle 30 preparation are swept on the other sixteen.
#: ... and without stanford_bunny.ply's 69,451 faces at crease_angle 30 (minutes of
#: preparation; its default preparation is swept).
KERNEL_NAMES = [n for n in NAMES if n not in TEAR_MESHES]
CREASE_NAMES = [n for n in KERNEL_NAMES if n != "stanford_bunny.ply"]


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
    Components: ours are edge-connected, against the edge-connected components of
    trimesh's merged faces."""
    import trimesh

    v, f, _, _ = read_mesh_file(corpus(name))
    ours = position_topology(v, f)
    t = trimesh.Trimesh(v, f, process=False)
    t.merge_vertices(merge_tex=True, merge_norm=True)
    _, count = np.unique(t.edges_sorted, axis=0, return_counts=True)
    assert ours["closed"] == t.is_watertight
    assert ours["boundary"] == np.count_nonzero(count == 1)
    assert ours["non_manifold"] == np.count_nonzero(count > 2)
    # edge-connected components of trimesh's merged mesh (faces joined through every edge
    # they share, non-manifold ones included); trimesh's body_count joins parts that touch
    # at a lone vertex too (suzanne.obj's eyes touch its head so), where ours do not
    import scipy.sparse as sps
    from scipy.sparse.csgraph import connected_components

    _, edge = np.unique(t.edges_sorted, axis=0, return_inverse=True)
    E, F = int(edge.max()) + 1, len(t.faces)
    incidence = sps.coo_matrix((np.ones(len(edge)), (t.edges_face, edge.ravel())), shape=(F, E))
    joined = (incidence @ incidence.T).tocsr()
    assert ours["components"] == connected_components(joined, directed=False)[0]


def test_info_reports_input_topology_and_repairs_apart(capsys):
    """blub is closed by position (UV seams split its corners in the file), the fold repair
    splits two corners and the tear repair creases two more: info says closed, 0 boundary
    edges, and lists both repairs;
    prout has non-manifold edges and duplicate faces. No count is negative."""
    import re

    from sphere_patch.cli import main

    assert main(["info", corpus("blub.obj")]) == 0
    out = capsys.readouterr().out
    assert re.search(r"input closed\s+yes", out)
    assert "0 boundary, 0 non-manifold); 1 component" in out
    assert "split 2 corners" in out and "mended 2 torn patches" in out
    assert re.search(r"repairs\s+2\n", out)
    assert "211 welded" in out and "4 split off by repairs: 7110" in out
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


@pytest.mark.parametrize("name", CREASE_NAMES)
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

#: Expected failures (transversal pinholes measured in 10^6 rays per mesh, scripts/pinholes.py's
#: seeds, the whole-corpus runs of docs/bench/pinholes.txt): none since issue 22l. Until then
#: thingi68254.stl was one (19 per million through the NumPy API after issue 22's fourth
#: round, 8 after 22j and 22k; a pass at CI_RAYS was the seed's luck, exp(-20000 r): 85 % at
#: 8 per million). Since 22l it leaks 1 per million through the NumPy API and 0 through the
#: kernel, and moebius.ply 1 through each (docs/robustness.md: roots closer together
#: than the bracket's samples): at that rate a strict test at CI_RAYS passes with
#: probability 98 %, so both are strict, like every other corpus mesh, and the table of
#: docs/robustness.md is the record of the rate. Every other mesh has had no transversal pinhole in 10^6
#: through either API since: blub, bunny_simple and torus3 the edge fix of KERNEL_EDGE_FIXED
#: and Newton measuring the ray from its prism entry; drop.obj, rounded_cube.obj and
#: avocado.obj issue 22f (KERNEL_FIXED_22F); mixed_faring, prout and stanford_bunny had none
#: off the rim even before (their 14 to 54 were all aimed at the rim), and none at the rim
#: either since the rim fix of KERNEL_FIXED_22I.
API_LEAKS: set = set()
#: The kernel's leaks are the API's (the same walk).
KERNEL_LEAKS = API_LEAKS


#: Rays that leaked through the float64 API before issue 22's second round of fixes, as
#: indices into ``pinhole_rays(m, 100_000, seed=22, closed)`` (a run of
#: scripts/pinholes.py at 10^5 rays, in the git history of docs/bench/pinholes.txt; found with scripts/pinholes.py), and what fixed them:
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
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _probe_set(m, name, 100_000)
    idx = np.array(API_FIXED[name])
    holes = api_pinholes(m, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]


def test_acute_patch_corner_keeps_the_shell_on_the_patch():
    """drop.obj's tip: surface samples 0.01 to 0.1 (barycentric) from the tip of every
    tenth patch of its fan lie inside that patch's shell (winding number 1). With the full
    mitre at the tip corner (64 x the gap: 1.6, a sub-triangle's length) 61 % of them lay
    outside (10 of the 12 needle pinholes; mutant: MAX_CORNER_MITRE = 64). The last 0.01
    (46 of 47 samples there lay outside their own shell) is held since
    hulls._keep_caps_outside: test_drop_tip_surface_lies_inside_its_own_shell."""
    from sphere_patch.trace.hulls import build_hulls
    from sphere_patch.surface.geometry import winding_numbers
    from test_hulls import shells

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
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _probe_set(m, name, 250_000)
    idx = np.array(API_FIXED_22D[name, fix])
    holes = api_pinholes(m, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]


def test_folding_patches_are_those_whose_tangents_turn_over():
    """sheets.folding_patches flags thingi68254.stl's patch 56 (two roots 0.10 apart on one
    steep ray, API_FIXED_22D), exactly the patches a grid of 40 steps a patch edge sees turn
    (28 of 114; a mutant sampling 8 steps misses 3), and no patch of drop.obj (6000, the
    needle fan included: cross(dr1, dr2) stays on the face normal's side), so the extra
    Newton runs of the fold rule cost nothing there. On the paper's surface
    (``mend_tears=False``: the defaults mend those folds, test_tears.py)."""
    from sphere_patch.trace.sheets import folding_patches

    m = quiet_load(corpus("thingi68254.stl"), mend_tears=False)
    flagged = folding_patches(m)
    assert flagged[56]
    fine = folding_patches(m, steps=40)
    assert np.array_equal(flagged, fine)
    assert not folding_patches(quiet_load(corpus("drop.obj"), mend_tears=False)).any()


@pytest.fixture(scope="module")
def mitsuba_variant():
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    return mi


_SCENES = {}


def _probe_set(m, name, rays, seed=22):
    """``pinhole_rays(m, rays, seed, closed)`` of the corpus mesh ``name`` (closed by
    position, as scripts/pinholes.py takes it): the rays the fixed-leak lists index
    (scripts/pinholes.py draws chunk a of its rays with seed 22 + a)."""
    v, f, _, _ = read_mesh_file(corpus(name))
    return pinhole_rays(m, rays, seed=seed, closed=position_topology(v, f)["closed"])


def _scene(mi, name, paper=False):
    """The Mitsuba scene of one spherepatch shape of the corpus mesh, and its PatchMesh
    (kept for the tests below: building the prisms is most of their time). With ``paper``,
    the paper's surface (``mend_tears`` false): the fixed leaks were found, and index their
    rays, on it, and the walk must still trace it for users who keep it."""
    if (name, paper) not in _SCENES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.MeshWarning)
            _SCENES[name, paper] = mi.load_dict({"type": "scene", "obj": {
                "type": "spherepatch", "filename": corpus(name), "mend_tears": not paper,
                "bsdf": {"type": "diffuse"}}})
    scene = _SCENES[name, paper]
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


@pytest.mark.parametrize("name", [_known(n, KERNEL_LEAKS) for n in KERNEL_NAMES])
def test_corpus_pinholes_render_kernel(name, mitsuba_variant):
    """The same rays through the renderer's float32 kernel: no transversal pinhole off the
    open boundary (a ray aimed exactly at the boundary curve of an open surface passes on
    the side its rounding picks). Grazing ones are counted in docs/bench/pinholes.txt, not
    asserted: the kernel does not meet the target of 3 per million there yet."""
    scene, m = _scene(mitsuba_variant, name)
    rays, steep, on_boundary = _rays(m, name)
    holes = kernel_pinholes(scene, *rays)
    assert np.count_nonzero(holes & steep & ~on_boundary) == 0


@pytest.mark.parametrize("name", KERNEL_NAMES)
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
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d = near_miss_rays(m, 250_000, seed=29)
    idx = np.array(FALSE_HITS_FIXED[name])
    assert not kernel_false_hits(scene, o[idx], d[idx]).any()


#: Grazing rays (indices into ``pinhole_rays(m, 250_000, seed, closed)``, a chunk of
#: scripts/pinholes.py at 10^6 rays; closed meshes: the first chunk) that the float32 kernel
#: reported 1e-4 to 9e-4 of the diagonal beyond their target, at |cos| 9e-5 to 4e-3, on the
#: right patch (or the neighbour at the vertex aimed at), while the exact float64 trace of
#: the same float32 ray meets the surface within 4e-5 of the diagonal of it. Newton
#: measured the residual r_s - o from the ray's origin, two diagonals off: it rounds at an
#: ulp of that distance (here 5e-7 of 4.7 across the ray, 6 ulps of the mesh's coordinates),
#: and at |cos| 3e-4 that is 4e-4 of the diagonal along the ray. Newton now measures the ray
#: from where it enters the candidate's prism (intersect._solve); these rays then land
#: within 0.3 to 1.4 ulps of the mesh's coordinates across the ray of the exact root.
#: moebius.ply's (22n): the prism entry itself, o + t d, rounded t d first, at an ulp of
#: the distance to the origin: the kernel's hit 2.45 ulps across from the exact one, 0.9
#: after (intersect.ray_point, one rounding). thingi68254.stl's: Newton stopped with its
#: point 18 ulps off the ray (within the acceptance distance) at |cos| 1e-3, the hit 0.013
#: beyond the exact one; one more step where a grazing point lies that far off
#: (intersect._polish) brings it to 2.5 ulps off, 1.0 across from the exact hit.
GRAZING_FIXED = {
    "cuboid.obj": (22, True, [697, 10119, 14934, 16280, 29084, 30011, 35537, 54511, 54831,
                              54987, 69614, 72151, 80340, 82283, 82352, 87732, 109554, 146192]),
    "noisy_sphere.obj": (22, True, [12062, 136248, 154134, 177616, 195670]),
    "moebius.ply": (250_022, False, [156969]),
    "thingi68254.stl": (500_022, False, [157304]),
}


@pytest.mark.parametrize("name", sorted(GRAZING_FIXED))
def test_fixed_grazing_depth_errors_stay_fixed(name, mitsuba_variant):
    """The rays of GRAZING_FIXED: the exact (float64) trace of each float32-rounded ray
    meets the surface within half the pinhole slack of the target (so the ray itself is no
    pinhole, whatever traces it: the test's premise), and the float32 kernel is no pinhole
    on any of them (before the fixes every one was, by 1.0 to 9 slacks)."""
    from sphere_patch.tools.probes import PINHOLE_SLACK, rounded_ray_pinholes

    scene, m = _scene(mitsuba_variant, name, paper=True)
    seed, closed, idx = GRAZING_FIXED[name]
    o, d, L, cos = pinhole_rays(m, 250_000, seed=seed, closed=closed)
    idx = np.array(idx)
    o, d, L, cos = o[idx], d[idx], L[idx], cos[idx]
    assert (cos < TRANSVERSAL_COS).all()
    L_half = L - 0.5 * PINHOLE_SLACK * m.prepared.bbox_diagonal
    assert not rounded_ray_pinholes(m, o, d, L_half).any()
    holes = kernel_pinholes(scene, o, d, L)
    assert not holes.any(), idx[holes]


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


def _native(name):
    """The file's triangles as a native Mitsuba mesh holds them (float32 positions)."""
    m = quiet_load(corpus(name))
    return m.vertices.astype(np.float32).astype(np.float64), m.faces[m.valid]


def test_native_reference_probe_is_watertight_under_robust_embree(mitsuba_variant):
    """The native reference of scripts/pinholes.py --native: on cuboid.obj's own triangles
    (sharp 90-degree creases), traced by Mitsuba with embree_use_robust_intersections
    (a watertight traversal), no transversal pinhole in 20,000 probes: the normal-cone
    |cos| at vertices and edge points (probes._cone_cos) classes the rays that only touch
    a convex crease as grazing (with the aimed face's |cos| alone, 477 of these were
    transversal pinholes). Mitsuba's default scene (robust off) lets rays aimed at vertices
    and edge points through where the float64 trace of the same float32 rays hits: the
    claim of docs/robustness.md that its traversal is not watertight."""
    from sphere_patch.tools.probes import (PINHOLE_SLACK, flat_pinhole_rays,
                                           flat_rounded_ray_pinholes, mitsuba_mesh_scene,
                                           mitsuba_pinholes)

    V, F = _native("cuboid.obj")
    D = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    o, d, L, cos = flat_pinhole_rays(V, F, 20_000, seed=22, closed=True)
    steep = cos >= TRANSVERSAL_COS
    assert np.count_nonzero(steep) > 0.85 * len(o)           # the test has power (90 %: 89.9)
    robust = mitsuba_pinholes(mitsuba_mesh_scene(V, F, robust=True), o, d, L, D)
    assert np.count_nonzero(robust & steep) == 0
    default = mitsuba_pinholes(mitsuba_mesh_scene(V, F), o, d, L, D)
    k = np.flatnonzero(default & steep)
    assert len(k) > 0 and (k < 6 * len(o) // 10).all()        # vertex and edge probes only
    assert not flat_rounded_ray_pinholes(V, F, o[k], d[k], L[k], D).any()


def test_flat_float64_trace_finds_what_brute_force_finds():
    """probes.flat_rounded_ray_pinholes (KD-tree candidates near the target) against
    Moller-Trumbore over every triangle, on 400 probes of torus3.obj's triangles, half of
    them told their target lies 0.005 of the diagonal short of where they were aimed (so
    that both verdicts occur): the same verdict as brute force counting the crossings
    within the search reach (0.01 of the diagonal) of the target, for every ray."""
    from sphere_patch.tools.probes import (PINHOLE_SLACK, flat_pinhole_rays,
                                           flat_rounded_ray_pinholes, rounded_rays)

    V, F = _native("torus3.obj")
    D = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    o, d, L, cos = flat_pinhole_rays(V, F, 400, seed=4, closed=True)
    L = L - np.where(np.arange(len(L)) % 2 == 1, 0.005 * D, 0.0)
    o32, d32 = (x.astype(np.float64) for x in rounded_rays(o, d))
    P = V[F]
    e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    pv = np.cross(d32[:, None], e2[None])                       # (rays, faces, 3)
    det = np.einsum("fk,rfk->rf", e1, pv)
    tv = o32[:, None] - P[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.einsum("rfk,rfk->rf", tv, pv) / det
        qv = np.cross(tv, e1[None])
        v = np.einsum("rk,rfk->rf", d32, qv) / det
        t = np.einsum("fk,rfk->rf", e2, qv) / det
        ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    target = o + L[:, None] * d
    x = o32[:, None] + np.where(ok, t, 0.0)[..., None] * d32[:, None]
    near = ok & (np.linalg.norm(x - target[:, None], axis=2) <= 0.01 * D)
    brute = ~(near & (t <= (L + PINHOLE_SLACK * D)[:, None])).any(axis=1)
    assert 50 < np.count_nonzero(brute) < 350                  # both verdicts occur
    assert np.array_equal(flat_rounded_ray_pinholes(V, F, o, d, L, D), brute)


#: Rays on which the float32 kernel leaked at interior edges (issue 22, third round), as
#: indices into ``pinhole_rays(m, 250_000, seed=22, closed)`` (the first chunk of
#: scripts/pinholes.py), all aimed at edge points or vertices, all hit by the exact float64
#: trace of the same float32 rays. Newton converged on both patches of the edge to roots
#: 2e-4 to 6e-4 (barycentric) past it, each patch sending the walk to the other, neither
#: accepting: a root is loose by up to 1e-2 there across the edge (det J 0.01 to 0.04 at
#: |cos| 0.05 to 0.14), past the acceptance window EDGE_TOLERANCE_MAX = 1e-4. Now the point
#: of the edge along the root's loose direction is tried, and taken where it lies on the ray
#: within Newton's acceptance distance (intersect.newton_patch). torus3: the 8 transversal
#: rays of that chunk (37 in 10^6) and its grazing ones at |cos| >= 1e-3 (tangent rays
#: below that are left out: where a root lies within the acceptance distance of a near miss
#: is decided by rounding, helpers.TANGENT_COS); blub.obj and avocado.obj likewise (4 and 2
#: transversal, 6 and 7 grazing; 8 and 4 transversal edge leaks in 5 x 10^5).
KERNEL_EDGE_FIXED = {
    "torus3.obj": [75533, 84642, 97633, 103358, 115007, 136395, 136881, 147173,
                   14702, 15963, 22683, 76073, 79683, 83153, 86050, 89683, 93569, 94184,
                   97249, 98347, 100381, 101453, 104393, 110902, 115894, 116728, 117142,
                   118660, 121116, 121829, 124896, 130635, 137408, 137562, 144970, 148475],
    "blub.obj": [84138, 84606, 112609, 134197, 17924, 90153, 98502, 113505, 128957, 132254],
    "avocado.obj": [81323, 128858, 19928, 41026, 83084, 86643, 89488, 121435, 135729],
}


@pytest.mark.parametrize("name", sorted(KERNEL_EDGE_FIXED))
def test_fixed_kernel_edge_leaks_stay_fixed(name, mitsuba_variant):
    """The rays of KERNEL_EDGE_FIXED hit within the pinhole slack of their target through the
    float32 kernel, at a point of the surface: r_s at the reported patch and barycentrics
    (float64) within float32 rounding of the reported point (16 float32 spacings of the
    largest coordinate on the way, origins within 2 diagonals: 3 D), and that point off the
    float32 ray by no more than Newton's acceptance distance (the same bound;
    _kernel_hits_on_surface_and_ray)."""
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _probe_set(m, name, 250_000)
    idx = np.array(KERNEL_EDGE_FIXED[name])
    holes = kernel_pinholes(scene, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]
    hit, off_surface, off_ray, bound = _kernel_hits_on_surface_and_ray(scene, m, o[idx], d[idx])
    assert hit.all()
    assert off_surface.max() <= bound and off_ray.max() <= bound


@pytest.mark.parametrize("name", ["torus3.obj", "rounded_cube.obj", "blub.obj"])
def test_render_kernel_edge_hits_lie_on_the_ray(name, mitsuba_variant):
    """Rays aimed 1e-5 of the diagonal off edge points (CI_RAYS / 4), where the kernel now
    takes a point of the edge for a root just past it (intersect.newton_patch): every kernel
    hit lies on its float32 ray within 16 float32 spacings of the largest coordinate on the
    way (3 D; Newton accepts 16 eps of it plus 1e-2 sqrt(eps) of the patch), so no ray
    passing an edge 1e-5 D (30 to 100 such spacings) away is stopped there; and no false hit
    (probes.kernel_false_hits). Accepting every root within its uncertainty of the edge,
    without the distance test, fails the first check."""
    scene, m = _scene(mitsuba_variant, name)
    o, d = near_miss_rays(m, CI_RAYS // 4, seed=31, offset=1e-5, on_edges=True)
    assert np.count_nonzero(kernel_false_hits(scene, o, d)) == 0
    hit, off_surface, off_ray, bound = _kernel_hits_on_surface_and_ray(scene, m, o, d)
    assert np.count_nonzero(hit) > 0.5 * len(o)                    # the test has power
    assert off_ray.max() <= bound


# -- issue 22i: the rim of open meshes ---------------------------------------------------------

#: Kernel pinholes of the first chunk of scripts/pinholes.py at 10^6 rays (indices into
#: ``pinhole_rays(m, 250_000, seed=22, closed=False)``) on the two open meshes, every one a
#: probe aimed exactly at the rim (an edge with no neighbour by position), as were all but 3
#: grazing ones (|cos| < 5e-3) of mixed_faring's 28 and all of prout's 12 (10^6 rays: 82 of 89
#: and 46 of 47; stanford_bunny.ply 14 of 17, its 3 others grazing rays the float32 ray
#: itself holes). 20 of them were "kernel-only": the float64 trace of the same float32 ray
#: hit, at a root past the rim by 4e-6 to 1e-5 (barycentric; 18 of 20, the ray passing
#: outside the rim, accepted by EDGE_TOLERANCE = 1e-5 on any edge) or inside it by 1e-5
#: and 5e-5 (mixed_faring 88794, 146708, grazing: the float32 root, uncertain by up to 1e-4,
#: landed past the rim and the walk went on to a second root 0.013 farther). A root past
#: the rim is now a hit, in either precision, only at the point of the rim along its loose
#: direction that lies on the ray within Newton's acceptance distance
#: (intersect.newton_patch): the float32 kernel meets every one of these rays on its ray,
#: at a point of the surface.
KERNEL_FIXED_22I = {
    "prout.obj": [16747, 70875, 75489, 85904, 86898, 94498, 98100, 101634, 124378, 125019,
                  143758, 146380],
    "mixed_faring.obj": [21229, 30517, 45849, 88372, 88794, 93547, 94931, 94951, 97963, 99152,
                         103566, 104194, 106339, 107891, 110925, 118520, 129821, 130091, 134805,
                         138428, 141923, 145996, 146708, 148360, 149293],
}


def _kernel_hits_on_surface_and_ray(scene, m, o, d):
    """The float32 kernel's hits of rays (o, d) (float64, rounded here): (hit mask, distance of
    each hit point from r_s at its reported patch and barycentrics (float64), distance of it
    from its float32 ray, and the bound both must keep: 16 float32 spacings of the largest
    coordinate on the way, origins within 2 diagonals, 3 D; Newton accepts 16 eps of it
    plus 1e-2 sqrt(eps) of the patch)."""
    from sphere_patch.tools.probes import _traced, rounded_rays
    from sphere_patch.mitsuba.query import scene_geometry
    from sphere_patch.trace.records import INVALID

    ps = scene_geometry(scene, sp.mitsuba.registry.shape_class()).ps
    o32, d32 = rounded_rays(o, d)
    res = _traced(scene, ps, o32, d32)
    hit = (res.patch != INVALID).numpy()
    b1 = res.b1.numpy().astype(np.float64)[hit]
    b2 = res.b2.numpy().astype(np.float64)[hit]
    named = m.evaluate(res.patch.numpy()[hit].astype(np.int64), np.stack([b1, b2, 1 - b1 - b2], 1))
    point = np.asarray(res.point.numpy(), np.float64).T[hit]
    dd = d32.astype(np.float64)[hit]
    dd /= np.linalg.norm(dd, axis=1, keepdims=True)
    w = point - o32.astype(np.float64)[hit]
    off = np.linalg.norm(w - np.einsum("ij,ij->i", w, dd)[:, None] * dd, axis=1)
    bound = 16 * np.spacing(np.float32(3 * m.prepared.bbox_diagonal))
    return hit, np.linalg.norm(point - named, axis=1), off, bound


@pytest.mark.parametrize("name", sorted(KERNEL_FIXED_22I))
def test_fixed_kernel_rim_leaks_22i_stay_fixed(name, mitsuba_variant):
    """The rays of KERNEL_FIXED_22I: no kernel pinhole (each was one), every hit a point of
    the surface on its float32 ray (_kernel_hits_on_surface_and_ray's bound)."""
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _probe_set(m, name, 250_000)
    idx = np.array(KERNEL_FIXED_22I[name])
    holes = kernel_pinholes(scene, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]
    hit, off_surface, off_ray, bound = _kernel_hits_on_surface_and_ray(scene, m, o[idx], d[idx])
    assert off_surface.max() <= bound and off_ray.max() <= bound


def _rim_points(m, rays, seed):
    """``rays`` random points of the rim (face-edge slots whose edge, by position, no other
    face uses; not non-manifold ones, which have surface across): (faces, edges e (corners
    e, e+1), positions along the edge in [0.1, 0.9], away from the corners, where the next
    rim patch begins)."""
    from sphere_patch.mesh.topology import _position_edges, face_edges

    face, local, _, _ = face_edges(m.faces, m.valid)
    _, edge, count = _position_edges(m.vertices, m.faces, m.valid)
    rim = np.flatnonzero(count[edge] == 1)
    rng = np.random.default_rng(seed)
    k = rim[rng.integers(0, len(rim), rays)]
    return face[k], local[k], rng.uniform(0.1, 0.9, rays)


def _off_rim(f, e, t, s):
    """Barycentrics of the point at position t along edge e of face f moved s (barycentric:
    the opposite corner's coordinate) inside the patch, or with s < 0 past the rim onto the
    patch's extension."""
    rows = np.arange(len(f))
    bary = np.zeros((len(f), 3))
    bary[rows, e] = (1.0 - t) * (1.0 - s)
    bary[rows, (e + 1) % 3] = t * (1.0 - s)
    bary[rows, (e + 2) % 3] = s
    return bary


#: Open corpus meshes whose rim the tests below probe.
RIM_MESHES = ["mixed_faring.obj", "prout.obj"]


@pytest.mark.parametrize("name", RIM_MESHES)
def test_numpy_api_surface_ends_at_the_rim(name, mitsuba_variant):
    """Float64 rays at |cos| >= 0.05 aimed 1e-6 (barycentric) inside the rim hit within the
    pinhole slack of their target, and the same rays aimed 1e-6 past it, at the patch's
    extension, do not meet that patch there (another face may: prout.obj's rim runs across
    flat faces of its own at T-junctions, faces 1853 and 870). 1e-6 is a tenth of
    EDGE_TOLERANCE, the band past every
    edge the float64 trace used to accept (it hit all the rays past the rim); past it by
    1e-6 of the face's height the ray passes the rim at >= 5e-8 of that height (|cos| >=
    0.05), 10^4 times Newton's float64 acceptance distance (1e-2 sqrt(eps) of the patch plus
    16 eps of the coordinates, ~1e-12 of the diagonal here)."""
    from sphere_patch.tools.probes import PINHOLE_SLACK, _rays_from_sphere

    scene, m = _scene(mitsuba_variant, name)
    D = m.prepared.bbox_diagonal
    f, e, t = _rim_points(m, 2000, seed=41)
    normal = m.normal(f, _off_rim(f, e, t, 0.0))
    for s in (1e-6, -1e-6):
        target = m.evaluate(f, _off_rim(f, e, t, s))
        o, d, L, cos = _rays_from_sphere(np.random.default_rng(43), m.vertices, D, target, normal)
        steep = cos >= TRANSVERSAL_COS
        assert np.count_nonzero(steep) > 0.8 * len(o)           # the test has power
        o, d, L = o[steep], d[steep], L[steep]
        if s > 0:
            assert not api_pinholes(m, o, d, L).any()
        else:
            hit = m.intersect(o, d)
            with np.errstate(invalid="ignore"):
                there = (hit.face == f[steep]) & (np.abs(hit.t - L) <= PINHOLE_SLACK * D)
            assert not there.any()


@pytest.mark.parametrize("name", RIM_MESHES)
def test_render_kernel_rim_is_no_thicker_than_its_acceptance(name, mitsuba_variant):
    """Rays at |cos| >= 0.2 aimed past the rim by 1e-4 of the diagonal (at the patch's
    extension: the rim point is about that far from the target) pass the rim at >= 2e-5 D,
    beyond Newton's float32 acceptance distance (at most 16 eps of 3 D plus 1e-2 sqrt(eps)
    of a patch: 6e-6 D): the kernel sees no surface the exact trace of the same float32 ray
    does not (no kernel hit nearer than that trace's by more than the pinhole slack), and
    every kernel hit is a point of the surface on its ray. So is every hit of rays aimed
    exactly at the rim (whether the float32 ray meets the rim is its rounding's: ~5e-7 D,
    about delta; most of them are hit, there the rim point along the root's loose direction,
    on the ray within delta)."""
    from sphere_patch.tools.probes import PINHOLE_SLACK, _rays_from_sphere, _traced, rounded_rays
    from sphere_patch.mitsuba.query import scene_geometry
    from sphere_patch.trace.records import INVALID

    scene, m = _scene(mitsuba_variant, name)
    D = m.prepared.bbox_diagonal
    f, e, t = _rim_points(m, 4000, seed=47)
    P = m.vertices[m.faces[f]]
    rows = np.arange(len(f))
    base = np.linalg.norm(P[rows, (e + 1) % 3] - P[rows, e], axis=1)
    height = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1) / base
    normal = m.normal(f, _off_rim(f, e, t, 0.0))
    for past in (True, False):
        s = -np.minimum(1e-4 * D / height, 0.1) if past else 0.0
        target = m.evaluate(f, _off_rim(f, e, t, s))
        o, d, L, cos = _rays_from_sphere(np.random.default_rng(53), m.vertices, D, target, normal)
        keep = cos >= 0.2
        o, d, L = o[keep], d[keep], L[keep]
        hit, off_surface, off_ray, bound = _kernel_hits_on_surface_and_ray(scene, m, o, d)
        assert off_surface.max() <= bound and off_ray.max() <= bound
        if not past:
            assert np.count_nonzero(hit) > 0.5 * len(o)        # the test has power
            continue
        o32, d32 = rounded_rays(o, d)
        exact = m.intersect(o32.astype(np.float64), d32.astype(np.float64))
        res = _traced(scene, scene_geometry(scene, sp.mitsuba.registry.shape_class()).ps, o32, d32)
        t_k = res.t.numpy().astype(np.float64)
        with np.errstate(invalid="ignore"):
            unconfirmed = (res.patch != INVALID).numpy() & (
                ~exact.mask | (t_k < exact.t - PINHOLE_SLACK * D))
        assert not unconfirmed.any()


#: Transversal rays that leaked through the float64 API before issue 22g (main at 817f7a2),
#: as indices into ``pinhole_rays(m, 250_000, seed=22 + a, closed)`` for the chunk starting
#: at ray a of scripts/pinholes.py at 10^6 rays (its seeds), all on thingi68254.stl. Closed
#: by intersect.bracket_root (the first crossing along the ray bracketed by the sign of the
#: exact guide residual, or, where that only touches zero, its local minimum narrowed):
#: roots on folding patches (65, 67, 56, 25, 76, 8, 20, 21) where Newton from the entry and
#: from halfway landed on a farther root or on none, and steep roots next to a fold line
#: (patch 64 at |cos| 0.96 and 0.39, patch 76 at 0.49), where the guide line through the
#: root is tangent to its interpolating sphere and Newton's basin is ~0.025 wide.
API_FIXED_22G = {
    0: [112219, 165234, 189505, 215262],
    250_000: [153113, 183890, 187678, 206362, 209413, 210436, 217643, 245981, 246694],
    500_000: [111971, 160005, 166569, 197179, 207282, 216361, 230008],
    750_000: [83714, 177545, 184862, 221715],
}


@pytest.mark.parametrize("chunk", sorted(API_FIXED_22G))
def test_fixed_api_leaks_22g_stay_fixed(chunk, mitsuba_variant):
    """The rays of API_FIXED_22G hit within the pinhole slack of their target through the
    NumPy API (each chunk's 250,000 rays are generated, ~2 s, and these traced); every one
    is transversal (|cos| >= TRANSVERSAL_COS), so a miss is a leak, not a grazing call."""
    name = "thingi68254.stl"
    scene, m = _scene(mitsuba_variant, name, paper=True)
    v, f, _, _ = read_mesh_file(corpus(name))
    o, d, L, cos = pinhole_rays(m, 250_000, seed=22 + chunk,
                                closed=position_topology(v, f)["closed"])
    idx = np.array(API_FIXED_22G[chunk])
    assert (cos[idx] >= TRANSVERSAL_COS).all()
    holes = api_pinholes(m, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]


#: Of API_FIXED_22G, two rays that issue 22g's branch closed and the merge with issue 22f's
#: branch opened again, through both APIs (500000:197179, 750000:184862; bisected to 22f's cap
#: move and walk changes, which only moved their prism entry and Newton's starts). Issue 22j:
#: both cross a tear of their patch (surface.surface_jet, ``branches``: corner 1 of patch
#: 76 and a corner of patch 65 have nearly flat spheres, and where their B changes sign the
#: root nearest the triangle switches, h and the surface jump, by 0.077 on patch 76) before
#: or next to their root, and intersect.bracket_root read the guide residual's jump there
#: as a crossing (197179: the tear 0.037 before the root, Newton from it lost the patch) or
#: missed the crossing it cancelled (184862: root and tear 0.14 apart between two samples
#: 0.33 apart, the next root 1.4 farther taken). bracket_root now splits the first pair of
#: samples holding a tear (intersect._split_tear); both rays are in the strict tests above
#: and below, and the bracket's property is test_intersect's
#: test_bracket_finds_the_first_crossing_past_a_tear.

#: Of API_FIXED_22G, the two rays that the float32 kernel still lets through (chunk 500,000:
#: 207282 and 216361, on folding patches 74 and 56); the other 22 it hits since issue 22g.
KERNEL_OPEN_22G = {500_000: [207282, 216361]}


@pytest.mark.parametrize("chunk", sorted(API_FIXED_22G))
def test_fixed_kernel_leaks_22g_stay_fixed(chunk, mitsuba_variant):
    """The rays of API_FIXED_22G but KERNEL_OPEN_22G hit within the pinhole slack through
    the float32 render kernel too (main at 817f7a2 let every one through)."""
    name = "thingi68254.stl"
    scene, m = _scene(mitsuba_variant, name, paper=True)
    v, f, _, _ = read_mesh_file(corpus(name))
    o, d, L, cos = pinhole_rays(m, 250_000, seed=22 + chunk,
                                closed=position_topology(v, f)["closed"])
    idx = np.array([i for i in API_FIXED_22G[chunk] if i not in KERNEL_OPEN_22G.get(chunk, ())])
    holes = kernel_pinholes(scene, o[idx], d[idx], L[idx])
    assert not holes.any(), idx[holes]


#: Rays that leaked through the float64 API (and the float32 kernel) on moebius.ply before
#: issue 22h, as indices into chunk a of scripts/pinholes.py's 10^6 rays
#: (``pinhole_rays(m, 250_000, seed=22 + a, closed)``), keyed by a. Patches 1385, 1401 and
#: 1417 have a corner normal at n . N = 0.05 to 0.2 (independent prisms, hulls.twisted_patches);
#: the rays (|cos| 0.08 to 0.80) meet them twice within 1e-3 to 6e-3 of the diagonal, and the
#: plane guesses of the prisms crossed first led Newton to the farther root, while the walk
#: skipped the patch's other prisms once it had a hit. Fixed by testing the patch again in
#: every prism crossed and starting Newton there from the prism's sub-triangle centroid too
#: (intersect._loose_start), the nearest root kept: either part alone fixes 191082 (chunk
#: 250000) and 187431 (chunk 750000); chunk 500000's rays need both (no plane guess of any
#: prism crossed lies in the first root's basin; the case fails with either part removed).
#: Not fixed: 162321 of chunk 750000, patch
#: 1449 (n . N = 0.049), a root on a line where the surface, its guide line clamped to its
#: sphere, turns sharply (Newton's basin 0.01 across in b).
API_FIXED_22H = {250_000: [191082], 500_000: [169560, 195906, 196466], 750_000: [187431]}


@pytest.mark.parametrize("chunk", sorted(API_FIXED_22H))
def test_fixed_api_leaks_22h_stay_fixed(chunk, mitsuba_variant):
    """The rays of API_FIXED_22H hit moebius.ply within the pinhole slack of their target,
    through the float64 API and the float32 kernel (both leaked them before: the same walk)."""
    scene, m = _scene(mitsuba_variant, "moebius.ply", paper=True)
    o, d, L, cos = _probe_set(m, "moebius.ply", 250_000, seed=22 + chunk)
    idx = np.array(API_FIXED_22H[chunk])
    assert (cos[idx] >= TRANSVERSAL_COS).all()                     # transversal leaks
    assert not api_pinholes(m, o[idx], d[idx], L[idx]).any(), idx
    assert not kernel_pinholes(scene, o[idx], d[idx], L[idx]).any(), idx


def _chunk_rays(m, name, seed):
    """``pinhole_rays(m, 250_000, seed, closed)``: one chunk of scripts/pinholes.py (seeds
    22, 250022, 500022, 750022 for its 10^6 rays), the rays the 22f lists index."""
    v, f, _, _ = read_mesh_file(corpus(name))
    return pinhole_rays(m, 250_000, seed=seed, closed=position_topology(v, f)["closed"])


#: Rays that leaked through the float64 API in the 10^6-ray run of issue 22's fourth round
#: (main at 817f7a2, in the git history of docs/bench/pinholes.txt: drop.obj 8 transversal / 2 grazing,
#: rounded_cube.obj 1 / 0), as (chunk seed, index into that chunk's 250,000 rays), by the fix
#: that closed them (each fix removed alone reopens its list; the cap fix's rays also leak
#: through the float32 kernel):
#:
#: - "caps": drop.obj's needle tip (2 degrees, the tip's normal at n . N = 0.45): the walls'
#:   push and the growth moved the cap sheets' grid points sideways at fixed height s, and
#:   where h rises 10 per barycentric unit the flat caps then cut into the surface: the
#:   targets lay outside every prism (hulls._keep_caps_outside);
#: - "steps": a ray through the whole fan of needle prisms, 170 crossings before its target,
#:   past intersect.MAX_STEPS = 256 steps (now 1024);
#: - "step": drop.obj's pole, 100 patches meeting at a vertex, their prisms 5e-5 deep along
#:   the ray, both walls skipped by the walk's step of 2e-5 (STEP_EPS of the scene's extent;
#:   now of the crossed prism's diameter, intersect._step);
#: - "centre": rays at |cos| 0.03 to 0.19 crossing a needle prism sideways, the root 0.08
#:   past the entry: the entry and half a diameter past it both map outside the prism's
#:   sub-triangle and lead Newton off the patch (intersect._nearest_centre); and
#:   rounded_cube.obj's one leak (a ray at |cos| 0.09; the cap fix alone closes it too).
API_FIXED_22F = {
    ("drop.obj", "caps"): [(22, 135634), (250022, 135652), (500022, 75107), (500022, 82883),
                           (500022, 233222), (750022, 93465)],
    ("drop.obj", "steps"): [(750022, 124736)],
    ("drop.obj", "step"): [(500022, 111199)],
    ("drop.obj", "centre"): [(22, 79832), (500022, 246252)],
    ("rounded_cube.obj", "centre"): [(22, 201354)],
}


def _fixed_rays(m, name, rays):
    """The rays (chunk seed, index) of a 22f list, concatenated: (o, d, L, cos)."""
    parts = []
    for seed in sorted({s for s, _ in rays}):
        idx = np.array([i for s, i in rays if s == seed])
        parts.append([x[idx] for x in _chunk_rays(m, name, seed)])
    return [np.concatenate(x) for x in zip(*parts)]


@pytest.mark.parametrize("name, fix", sorted(API_FIXED_22F))
def test_fixed_api_leaks_22f_stay_fixed(name, fix, mitsuba_variant):
    """The rays of API_FIXED_22F hit within the pinhole slack of their target (float64)."""
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _fixed_rays(m, name, API_FIXED_22F[name, fix])
    holes = api_pinholes(m, o, d, L)
    assert not holes.any(), np.array(API_FIXED_22F[name, fix])[holes]


#: The float32 kernel's transversal pinholes of the same run (drop.obj 7, rounded_cube.obj
#: 1, avocado.obj 1), by fix: drop's and rounded_cube's are the API's own (the float64
#: trace of the float32 ray leaked them too), closed by the same fixes; avocado.obj's
#: (157559, |cos| 0.98) was the kernel's alone: on patch 609 (corner normals at n . N =
#: 0.17, 0.18) float32 Newton converges linearly, and its stop on a step below sqrt(eps)
#: (steps 1.7e-2, 6.3e-4, 1.5e-4 still to go) ended it off the ray by more than the
#: acceptance distance ("rate": newton_patch now stops there only on an iterate on the ray
#: or a rate that puts the next step at rounding level). And drop.obj's grazing one at
#: |cos| 0.025 that the float32 ray's exact trace also leaked (79832, "centre").
KERNEL_FIXED_22F = {
    ("drop.obj", "caps"): [(22, 135634), (250022, 135652), (500022, 82883), (500022, 233222),
                           (750022, 93465)],
    ("drop.obj", "steps"): [(750022, 124736)],
    ("drop.obj", "centre"): [(22, 79832), (500022, 246252)],
    ("rounded_cube.obj", "centre"): [(22, 201354)],
    ("avocado.obj", "rate"): [(22, 157559)],
}


@pytest.mark.parametrize("name, fix", sorted(KERNEL_FIXED_22F))
def test_fixed_kernel_leaks_22f_stay_fixed(name, fix, mitsuba_variant):
    """The rays of KERNEL_FIXED_22F hit within the pinhole slack of their target through
    the float32 render kernel."""
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _fixed_rays(m, name, KERNEL_FIXED_22F[name, fix])
    holes = kernel_pinholes(scene, o, d, L)
    assert not holes.any(), np.array(KERNEL_FIXED_22F[name, fix])[holes]


def test_drop_tip_surface_lies_inside_its_own_shell():
    """Dense samples of every patch of drop.obj's needle fan (100 patches, 2 degree tip)
    lie inside that patch's own shell (winding number 1; 1e-6 is far above the rounding of
    a sum of 360 solid angles, ~1e-13, and far below the 0.5 of a point on the shell):
    random points within 1e-4, 1e-2, 0.1 and 1 (barycentric) of the tip, the tip's two
    edges and the far edge, and the other two corners. Before hulls._keep_caps_outside
    18,509 of 20,000 samples of the last 0.01 lay outside (the flat caps through grid
    points moved sideways at fixed s cut into a surface rising 10 per barycentric unit);
    the mutant skipping that correction fails here."""
    from sphere_patch.trace.hulls import build_hulls
    from sphere_patch.surface.geometry import winding_numbers
    from test_hulls import shells

    m = quiet_load(corpus("drop.obj"))
    tip = int(np.argmax(m.vertices[:, 1]))                        # the drop points along +y
    fan = np.flatnonzero((m.faces == tip).any(axis=1) & m.valid)
    assert len(fan) == 100
    h = build_hulls(m)
    rng = np.random.default_rng(7)
    outside = 0
    for face in fan:          # 100 patches, one shell each (360 triangles): bounded memory
        corner = int(np.flatnonzero(m.faces[face] == tip)[0])
        other = [(corner + 1) % 3, (corner + 2) % 3]
        parts = []
        for reach in (1e-4, 1e-2, 0.1, 1.0):                       # near the tip
            b = rng.dirichlet([1.0, 1.0, 1.0], 60) * reach
            b[:, corner] += 1.0 - reach
            parts.append(b)
        for a, c in ((corner, other[0]), (corner, other[1]), (other[0], other[1])):
            b = np.zeros((40, 3))                                   # on the edges
            w = np.concatenate([rng.random(30), 1.0 - 1e-3 * rng.random(10)])
            b[:, a], b[:, c] = w, 1.0 - w
            parts.append(b)
        for c in other:                                             # the other corners
            b = rng.dirichlet([1.0, 1.0, 1.0], 30) * 1e-2
            b[:, c] += 1.0 - 1e-2
            parts.append(b)
        b = np.concatenate(parts)
        pts = m.evaluate(np.full(len(b), face), b)
        w = winding_numbers(pts, shells(h, np.full(len(b), face)))
        outside += np.count_nonzero(w < 1.0 - 1e-6)
    assert outside == 0


#: The rays whose fixes are the seeded start (intersect._nearest_seed) and the bracket
#: (intersect.bracket_root), by chunk of scripts/pinholes.py's seeds: the walk runs both only
#: on hard patches (hulls.hard_patches), where the prism's starts found nothing.
_SEEDED_OR_BRACKETED = {
    "thingi68254.stl": [(22, i) for i in API_FIXED_22D["thingi68254.stl", "seeds"]] +
    [(22 + a, i) for a, rays in API_FIXED_22G.items() for i in rays],
    "drop.obj": [(22, i) for i in API_FIXED_22D["drop.obj", "seeds"]],
}


@pytest.mark.parametrize("name", sorted(_SEEDED_OR_BRACKETED))
def test_rays_that_needed_the_seeds_or_the_bracket_hit_hard_patches(name, mitsuba_variant):
    """Every ray closed by the seeded start or the bracket hits a patch that
    hulls.hard_patches flags (so the walk's gate keeps those starts there), and those
    patches include some that are neither folding nor twisted (patch 64 of thingi68254.stl,
    corner normals at n . N = 0.577; drop.obj's tip, 0.45): the corner-normal rule is what
    keeps them, and the gate's other members alone would reopen them; on the meshes without
    such corners the gate leaves no patch hard."""
    from sphere_patch.trace import hulls, sheets

    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _fixed_rays(m, name, _SEEDED_OR_BRACKETED[name])
    hit = m.intersect(o, d)
    assert hit.mask.all()
    folds = sheets.folding_patches(m)
    hard = hulls.hard_patches(m, folds)
    assert hard[hit.face].all(), np.unique(hit.face[~hard[hit.face]])
    plain = ~folds[hit.face] & ~hulls.twisted_patches(m)[hit.face]
    assert plain.any()
    assert (hulls.corner_cos(m)[hit.face[plain]].min(axis=1) < hulls.LEANING_COS).all()
    smooth = quiet_load(corpus("noisy_sphere.obj"))
    assert not hulls.hard_patches(smooth, sheets.folding_patches(smooth)).any()


#: Transversal rays that leaked through both APIs on thingi68254.stl after issue 22k (as
#: (chunk seed, index) of scripts/pinholes.py's 10^6 rays), by what closed them (issue 22l):
#: "tear": the walk's parity check read a root as the first crossing, but h jumps between
#: the prism entry and the root (patches 64 and 42: the entry's and the root's guide lines
#: take different corner roots), so the sign the parity compares jumps too; the check now
#: compares the two points' branches and brackets where they differ. "extension": the
#: bracket's first crossing lay on the patch's extension past an edge (no hit), the
#: patch's own crossing 0.4 to 0.9 farther, past a tear on three of the four; the bracket
#: now goes on past such a root (intersect.BRACKET_ROUNDS).
FIXED_22L = {"tear": [(250_022, 228045), (500_022, 182213), (750_022, 187998)],
             "extension": [(22, 205191), (250_022, 191336), (500_022, 215604),
                           (750_022, 182704)]}


@pytest.mark.parametrize("fix", sorted(FIXED_22L))
def test_fixed_leaks_22l_stay_fixed(fix, mitsuba_variant):
    """The rays of FIXED_22L hit thingi68254.stl within the pinhole slack of their target
    through both APIs; every one is transversal."""
    name = "thingi68254.stl"
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _fixed_rays(m, name, FIXED_22L[fix])
    assert (cos >= TRANSVERSAL_COS).all()
    assert not api_pinholes(m, o, d, L).any()
    assert not kernel_pinholes(scene, o, d, L).any()


#: The last two transversal rays that leaked at 10^6 after issue 22l, as (mesh, chunk seed,
#: index), by what closed them (issue 22m). "beside an extension root": thingi68254.stl,
#: patch 25, |cos| 0.061; the walk's Newton converged on the patch's extension 0.108 past
#: the patch's own root, both within one of the bracket's sample spacings; the bracket now
#: runs up to that root first, and its start at the prism entry (mapped to a corner) now
#: takes the guide line through the patch instead of a far sheet of the cubic
#: (intersect.guide_start). "strip between tears": moebius.ply, patch 1449, |cos| 0.19;
#: the root on a strip 0.002 long between two tears inside one sample spacing; the
#: bracket now splits the side past a tear again where a second one follows.
FIXED_22M = {"beside an extension root": ("thingi68254.stl", 500_022, 230023),
             "strip between tears": ("moebius.ply", 750_022, 162321)}


@pytest.mark.parametrize("fix", sorted(FIXED_22M))
def test_fixed_leaks_22m_stay_fixed(fix, mitsuba_variant):
    """The rays of FIXED_22M hit their mesh within the pinhole slack of their target
    through both APIs; both are transversal."""
    name, seed, index = FIXED_22M[fix]
    scene, m = _scene(mitsuba_variant, name, paper=True)
    o, d, L, cos = _fixed_rays(m, name, [(seed, index)])
    assert (cos >= TRANSVERSAL_COS).all()
    assert not api_pinholes(m, o, d, L).any()
    assert not kernel_pinholes(scene, o, d, L).any()


#: Grazing rays that the seeded start or the bracket close on plain patches, as (chunk
#: seed, index): avocado.obj patch 172 (corner normals at n . N >= 0.92; |cos| 0.016) and
#: bunny_simple.obj patches 4788 and 4703 (|cos| 0.026, 0.013). Each meets its patch twice
#: close together, and with those two starts gated to hard patches alone the walk took the
#: second root, 4e-4 to 1.4e-3 of the diagonal beyond the target, through both APIs (issue
#: 19f's 10^6-ray runs); both also run where the ray is oblique to the prism.
OBLIQUE_SEEDED = {"avocado.obj": [(500_022, 205422)],
                  "bunny_simple.obj": [(500_022, 180886), (500_022, 187568)]}


@pytest.mark.parametrize("name", sorted(OBLIQUE_SEEDED))
def test_grazing_rays_that_needed_the_seeds_or_the_bracket_stay_fixed(name, mitsuba_variant):
    """The rays of OBLIQUE_SEEDED hit within the pinhole slack of their target through both
    APIs."""
    scene, m = _scene(mitsuba_variant, name)
    o, d, L, cos = _fixed_rays(m, name, OBLIQUE_SEEDED[name])
    assert not api_pinholes(m, o, d, L).any()
    assert not kernel_pinholes(scene, o, d, L).any()
