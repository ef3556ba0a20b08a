"""The comparison pipeline (sphere-patch compare): end to end on a tiny case, and the
statistical claim the pictures rest on: on the icosphere the directly traced smooth surface is
the analytic sphere within noise, while the flat control mesh is told apart."""

import json
import os

import numpy as np
import pytest

import sphere_patch as sp

from conftest import ROOT

mi = pytest.importorskip("mitsuba")
from sphere_patch.study import compare as cmp  # noqa: E402
from sphere_patch.study.figures import T_LIMIT  # noqa: E402


SCENE = os.path.join(ROOT, "scenes", "icosphere.xml")
FIGURES = ("side_by_side.png", "crop_silhouette.png", "crop_shadow.png", "difference.png",
           "summary.json")


@pytest.fixture(scope="module")
def ico_run(tmp_path_factory):
    """Every panel of the icosphere scene at 56x42, 16 independent passes of 4 spp."""
    mi.set_variant("llvm_ad_rgb")
    sp.register()
    out = tmp_path_factory.mktemp("compare_ico")
    summary = cmp.compare(SCENE, str(out), resolution=(56, 42), spp=64, passes=16, ss=2,
                          progress=None)
    return out, summary


def test_writes_every_file_it_promises(ico_run):
    out, summary = ico_run
    assert list(summary["panels"]) == list(cmp.PANELS)        # the reference was found
    assert summary["reference"] == "analytic sphere (Mitsuba)"
    for panel in cmp.PANELS:
        path = out / f"{panel}.exr"
        assert path.stat().st_size > 0
        import OpenEXR
        with OpenEXR.File(str(path)) as f:
            img = f.channels()["RGB"].pixels
            assert img.shape == (42, 56, 3) and np.all(np.isfinite(img)) and img.mean() > 0.01
    for name in FIGURES:
        assert (out / name).stat().st_size > 0
    from PIL import Image
    for name in FIGURES[:-1]:
        Image.open(out / name).verify()
    s = json.loads((out / "summary.json").read_text())
    assert set(s["crops"]) == {"silhouette", "shadow"}
    for panel, row in s["panels"].items():
        assert np.isfinite(row["silhouette_px"])
        if panel != "reference":
            assert {"mean_abs_diff", "noise_floor", "blocks_differ", "max_abs_t"} <= set(row)


def test_smooth_surface_is_the_sphere_within_noise_and_flat_is_not(ico_run):
    _, s = ico_run
    p = s["panels"]
    for panel in ("paper_true", "paper_vertex", "smooth_true"):
        r = p[panel]
        assert r["max_abs_t"] < T_LIMIT, (panel, r)
        assert r["mean_abs_diff"] < 1.1 * r["noise_floor"], (panel, r)
        assert r["silhouette_px"] < 0.01, (panel, r)            # exact geometry
    flat = p["flat"]
    assert flat["max_abs_t"] > T_LIMIT, flat
    assert flat["mean_abs_diff"] > 1.2 * flat["noise_floor"], flat
    assert flat["silhouette_px"] > 0.2, flat                    # a polygon's outline


def test_references_are_recognised():
    from sphere_patch.study import references as refs
    from sphere_patch.trace.patchmesh import PatchMesh

    def ref_of(v, f, n):
        return cmp.find_reference([(PatchMesh(v, f, n), None)])

    assert ref_of(*refs.Cylinder().mesh(0)).kind == "cylinder"
    assert "torus" in ref_of(*refs.Torus().mesh(0)).label
    assert "cone" in ref_of(*refs.Cone(apex="faces").mesh(0)).label
    v, f, n = refs.Torus().mesh(0)
    assert ref_of(v * 1.1, f, n) is None                         # not on the surface
    v, f, n = refs.Cylinder().mesh(0)
    tilted = n + [0.0, 0.0, 0.3]
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    assert ref_of(v, f, tilted) is None                          # not its normals


def test_tessellation_is_watertight_and_on_the_method_surface():
    import trimesh
    from sphere_patch.study import methods
    from sphere_patch.study import references as refs
    from sphere_patch.trace.patchmesh import PatchMesh

    pm = PatchMesh(*refs.Torus().mesh(0))
    V, F, N = cmp.tessellation(pm, "pn", 4)
    assert len(F) == 16 * pm.face_count
    assert trimesh.Trimesh(V, F, process=False).is_watertight
    ev = methods.build("pn", pm)
    assert np.allclose(ev.evaluate([0], [[1 / 4, 1 / 2, 1 / 4]]),
                       V[np.argmin(np.linalg.norm(V - ev.evaluate([0], [[1 / 4, 1 / 2, 1 / 4]]), axis=1))])
    assert np.allclose(np.linalg.norm(N, axis=1), 1)


def test_cli_compare(tmp_path, capsys):
    from sphere_patch.cli import main

    out = tmp_path / "c"
    assert main(["compare", os.path.join(ROOT, "scenes", "cylinder.xml"), "-o", str(out),
                 "--resolution", "32x24", "--spp", "4", "--passes", "2", "--ss", "1",
                 "--panels", "flat,vertex,pn,reference"]) == 0
    text = capsys.readouterr().out
    assert "analytic cylinder" in json.loads((out / "summary.json").read_text())["reference"]
    assert "silhouette px" in text and (out / "pn.exr").exists() and (out / "difference.png").exists()
    assert main(["compare", os.path.join(ROOT, "scenes", "cylinder.xml"), "-o", str(out),
                 "--panels", "nope"]) == 2
