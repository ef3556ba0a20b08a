import re
import subprocess
import sys

import trimesh

from sphere_patch.cli import main

from conftest import mesh_path


def test_info(capsys):
    assert main(["info", mesh_path("spot.obj")]) == 0
    out = capsys.readouterr().out
    assert "3225 in the file, 295 welded" in out and "split off by repairs: 2930" in out and "gouraud" in out
    assert re.search(r"input closed\s+yes", out) and "0 boundary, 0 non-manifold); 1 component" in out


def test_tessellate(tmp_path):
    out = tmp_path / "spot.ply"
    assert main(["tessellate", mesh_path("spot.obj"), "-o", str(out), "--segments", "2"]) == 0
    t = trimesh.load_mesh(out, process=False)
    assert len(t.faces) == 4 * 5856 and t.is_watertight


def test_missing_file_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sphere_patch.cli", "info", str(tmp_path / "x.obj")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "x.obj: no such file" in r.stderr and "Traceback" not in r.stderr


def test_unusable_variant_is_a_clear_error(tmp_path):
    """An unknown variant, and a CUDA variant where no CUDA device is (each in its own
    process: a failed CUDA initialisation is not undone), fail with the variant named and no
    traceback."""
    import os

    from conftest import ROOT

    scene = os.path.join(ROOT, "scenes", "icosphere.xml")
    for variant, message in (("llvm_ad_nothing", "unknown Mitsuba variant 'llvm_ad_nothing'"),
                             ("cuda_ad_rgb", "needs a CUDA device")):
        r = subprocess.run([sys.executable, "-m", "sphere_patch.cli", "render", scene, "-o",
                            str(tmp_path / "x.exr"), "--variant", variant, "--spp", "1",
                            "--resolution", "8x6", "--passes", "1"],
                           capture_output=True, text=True)
        if variant.startswith("cuda") and r.returncode == 0:
            continue                                   # a machine with a CUDA device
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
