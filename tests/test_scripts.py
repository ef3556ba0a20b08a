"""Smoke tests of the maintained scripts in ``scripts/``: each is run as a user runs it, as a
subprocess on a tiny input, and must exit 0 and print or write what its ``--help`` promises
(a figure parsed from its output, a file with the expected header), so that a script which
rots fails the suite. What the figures are is not checked here (a tiny run's times mean
nothing); the properties behind them have their own tests.

The setup scripts' behaviour is tested in test_setup.py and test_setup_compiler.py (against
a fake apt); here they only show their ``--help``. ``mutants.py`` is run with ``--list``
(a full run takes long) and its mutants are checked to apply to today's code.

The subprocesses share the suite's preprocessing cache (``SPHERE_PATCH_CACHE``, set by
conftest.py) and Dr.Jit's kernel cache.
"""

import json
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = os.path.join(ROOT, "scripts")

#: every script and whether its --help must name an output option (it writes a file)
HELP = {
    "accuracy_figures.sh": None, "main.sh": None, "test.sh": None, "setup.sh": None,
    "setup_llvm.sh": None, "setup_compiler.sh": None,
    "bench_corpus.py": "--output", "bench_dask.py": "--out", "bench_evaluate.py": None,
    "bench_far.py": None, "bench_gradients.py": "--output", "bench_intersect.py": None,
    "bench_native.py": "--output", "bench_overhead.py": "--output", "bench_render.py": None,
    "bench_scale.py": None, "bench_shells.py": "--output", "bench_smooth.py": None,
    "bench_tessellated.py": None, "bench_volpath.py": "--out", "check_cuda.py": "--out",
    "figures.py": "--gallery", "grazing_reference.py": None, "make_scenes.py": "--out",
    "mutants.py": "--no-write", "pinholes.py": None, "pinholes_native.py": "--output",
    "bench_real_meshes.py": "--output", "plugin_reference.py": "--check",
}


#: The smoke runs that take more than a few seconds (renders, corpus meshes, subprocesses of
#: their own) are in the slow tier, which .ci/run runs; the fast tier keeps every --help and
#: the quick ones.
SLOW = pytest.mark.slow


def run(script, *args, timeout=600, env=None):
    """Run ``scripts/<script>`` with ``args`` from the repository root; its stdout. Fails
    the test, with the script's output, unless it exits 0."""
    path = os.path.join(SCRIPTS, script)
    cmd = (["bash", path] if script.endswith(".sh") else [sys.executable, path]) + list(args)
    # (a crash of a script prints where it was: Python's fault handler, unbuffered output)
    env = {**os.environ, "PYTHONFAULTHANDLER": "1", "PYTHONUNBUFFERED": "1", **(env or {})}
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    assert p.returncode == 0, (f"{' '.join(cmd)} exited {p.returncode}\n--- stdout\n"
                               f"{p.stdout[-4000:]}\n--- stderr\n{p.stderr[-4000:]}")
    return p.stdout


def number(pattern, text):
    """The float after ``pattern`` (a regex) in ``text``; fails if there is none."""
    m = re.search(pattern + r"\s*(-?[0-9.]+(?:e[-+]?[0-9]+)?)", text)
    assert m, f"no {pattern!r} in:\n{text[-3000:]}"
    return float(m.group(1))


def table_rows(text, first_cell):
    """The Markdown table rows of ``text`` whose first cell starts with ``first_cell``."""
    return [l for l in text.splitlines() if l.startswith("| " + first_cell)]


def test_every_script_is_smoke_tested():
    assert sorted(os.listdir(SCRIPTS)) == sorted(HELP), \
        "a script in scripts/ without a smoke test here (or one listed that is gone)"


@pytest.mark.parametrize("script", sorted(HELP))
def test_help(script):
    """``--help`` exits 0 without doing anything else, and says what the script prints or
    writes: the scripts that write a file name the option that moves it."""
    out = run(script, "--help", timeout=120)
    assert len(out.splitlines()) >= 3, out
    if script.endswith(".py"):
        assert out.startswith("usage: "), out
    if HELP[script]:
        assert HELP[script] in out, out


# ---- the Quickstart commands and the accuracy study ------------------------------------------

def test_main_sh(tmp_path):
    out = run("main.sh", "--spp", "1", "--resolution", "16x12", "--passes", "1",
              "-o", str(tmp_path / "default.exr"))
    assert (tmp_path / "default.exr").stat().st_size > 0, out
    assert (tmp_path / "default.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@SLOW
def test_test_sh_runs_the_fast_tier():
    """The README's test command: setup, then pytest on the fast tier only, unless
    SPHERE_PATCH_SLOW=1 asks for both (as .ci/run does). Collected over the whole suite:
    every entry of tests/slow_tier.py names a test, and every test module keeps a fast test."""
    import runpy

    def collected(slow):
        out = run("test.sh", "--collect-only", "-q", "-p", "no:cacheprovider",
                  env={"SPHERE_PATCH_TEST_WORKERS": "0", "SPHERE_PATCH_SLOW": slow})
        return out, {l for l in out.splitlines() if "::" in l}

    fast_out, fast = collected("0")
    every_out, every = collected("1")
    slow = every - fast
    assert fast < every and "deselected" in fast_out and "deselected" not in every_out
    assert "tests/test_scripts.py::test_bench_dask" in slow
    tier = runpy.run_path(os.path.join(ROOT, "tests", "slow_tier.py"))
    for key in tier["SLOW"]:
        assert any(t == key or t.startswith(key + "[") for t in every), f"stale entry {key}"
    assert {t for t in slow if not t.startswith("tests/test_scripts.py::")} == \
        {t for t in every if tier["is_slow"](t)}
    modules = {t.split("::")[0] for t in every}
    assert modules == {t.split("::")[0] for t in fast}, "a module with no fast test"


@SLOW
def test_accuracy_figures_sh(tmp_path):
    out = run("accuracy_figures.sh", "--steps", "4", "--levels", "2", "--methods", "paper",
              "--quiet", "--figures", str(tmp_path), "--json", str(tmp_path / "accuracy.json"))
    data = json.loads((tmp_path / "accuracy.json").read_text())
    assert data, out
    assert (tmp_path / "convergence.png").exists() and (tmp_path / "torus_heatmap.png").exists()
    assert "|" in out                                  # the Markdown table


def test_make_scenes_reproduces_the_committed_meshes(tmp_path):
    out = run("make_scenes.py", "--out", str(tmp_path))
    for name in ("cylinder.ply", "cone.ply", "torus.ply", "icosphere.ply"):
        assert f"wrote {tmp_path / name}" in out
        assert (tmp_path / name).read_bytes() == \
            open(os.path.join(ROOT, "scenes", "meshes", name), "rb").read(), name


@SLOW
def test_figures(tmp_path):
    gallery = tmp_path / "gallery"
    out = run("figures.py", "--cases", "torus", "--resolution", "32x24", "--spp", "1",
              "--passes", "2", "--out", str(tmp_path / "compare"), "--gallery", str(gallery))
    summary = json.loads((gallery / "summary.json").read_text())
    assert list(summary["cases"]) == ["torus"], out
    assert (gallery / "summary.md").read_text().startswith("<!-- written by scripts/figures.py")
    for fig in ("side_by_side", "crop_silhouette", "crop_shadow", "difference"):
        assert (gallery / f"torus_{fig}.png").read_bytes()[:4] == b"\x89PNG"


def test_mutants_list_and_every_mutant_applies():
    """``--list`` names every mutant; each one's old text occurs exactly once in its
    file(s) today (else the full run would call it 'not applicable' and claim nothing)."""
    import runpy

    out = run("mutants.py", "--list", timeout=120)
    mutants = runpy.run_path(os.path.join(SCRIPTS, "mutants.py"), run_name="mutants")["MUTANTS"]
    assert len(out.splitlines()) == len(mutants) > 0
    for m in mutants:
        assert out.count(m.name + " ") >= 1, m.name
        homes = (m.file,) if isinstance(m.file, str) else m.file
        texts = [open(os.path.join(ROOT, h), encoding="utf-8").read() for h in homes
                 if os.path.exists(os.path.join(ROOT, h))]
        assert sum(t.count(m.old) for t in texts) == 1, f"mutant {m.name}: not applicable"


# ---- probes --------------------------------------------------------------------------------

@SLOW
def test_pinholes():
    out = run("pinholes.py", "--rays", "2000", "cuboid")
    (row,) = table_rows(out, "cuboid.obj")
    assert len(row.split("|")) == 15, row


def test_pinholes_native_reference():
    out = run("pinholes.py", "--native", "0", "--rays", "2000", "cuboid")
    (row,) = table_rows(out, "cuboid.obj")
    assert len(row.split("|")) == 11, row


@SLOW
def test_pinholes_native(tmp_path):
    path = tmp_path / "pinholes_native.txt"
    out = run("pinholes_native.py", "--rays", "2000", "--output", str(path), "cuboid")
    text = path.read_text()
    assert text.startswith("$ scripts/pinholes_native.py") and "cuboid.obj" in text, out
    assert re.search(r"own pinholes in all: \d+ transversal, \d+ grazing", text)


@SLOW
def test_grazing_reference():
    out = run("grazing_reference.py", "--rays", "2000", "--subdivisions", "1")
    assert len(table_rows(out, "Mitsuba `sphere`")) == 1
    assert len(table_rows(out, "spherepatch kernel")) == 1
    assert len(table_rows(out, "spherepatch NumPy API")) == 1


@SLOW
def test_bench_far():
    out = run("bench_far.py", "--rays", "2000", "--offsets", "0,1e5", "--spp", "1")
    assert len(table_rows(out, "radius")) == 4, out         # radius 1 and 1e-4, at 0 and 1e5
    assert len(re.findall(r"^\| (0|100000) \| [0-9.]+ \(\d+\) \| [0-9.]+ \(\d+\) \|$", out,
                          re.M)) == 2, out


@SLOW
def test_check_cuda_on_llvm(tmp_path):
    """The device check, run on the LLVM variant: every check passes there too."""
    path = tmp_path / "check_cuda.txt"
    out = run("check_cuda.py", "--variant", "llvm_ad_rgb", "--rays", "2000", "--out", str(path))
    text = path.read_text()
    assert text.startswith("# scripts/check_cuda.py --variant llvm_ad_rgb"), out
    assert text.rstrip().endswith("# 0 failed") and text.count("\nok  ") == 6, text


# ---- benchmarks ----------------------------------------------------------------------------

def test_bench_evaluate():
    out = run("bench_evaluate.py", "--points", "2000", "--repeat", "1")
    assert number(r"PatchMesh\.evaluate: 2000 points on spot\.obj in [0-9.]+ s =", out) > 0
    assert number(r"PatchMesh\.normal: 2000 points on spot\.obj in [0-9.]+ s =", out) > 0


def test_bench_smooth():
    out = run("bench_smooth.py", "--points", "2000", "--repeat", "1")
    assert number(r"smooth / paper cost \(point \+ tangents\):", out) > 0
    assert number(r"smooth-before / paper cost \(point only\):", out) > 0


@SLOW
def test_bench_intersect():
    out = run("bench_intersect.py", "--rays", "4096", "--repeat", "1", "--build-faces", "1")
    assert len(re.findall(r"throughput ratio smooth / 8-segment tessellation: [0-9.]+", out)) == 2
    assert number(r"bounding prisms:", out) > 0


@SLOW
def test_bench_shells(tmp_path):
    path = tmp_path / "bench_shells.txt"
    run("bench_shells.py", "--meshes", "cuboid", "--shells", "auto,1", "--rays", "1000",
        "--repeat", "1", "--output", str(path))
    text = path.read_text()
    assert text.startswith("$ .venv/bin/python scripts/bench_shells.py")
    for shell in ("auto", "1"):
        assert {r.split("|")[3].strip() for r in table_rows(text, shell + " ")} >= \
            {"camera", "bounce", "shadow"}, text


@SLOW
def test_bench_render():
    out = run("bench_render.py", "--spp", "1", "--resolution", "16x12", "--repeat", "1")
    assert number(r"time ratio smooth / 8-segment tessellation:", out) > 0
    assert number(r"second process, smooth - Mitsuba on the tessellation:", out) is not None


@SLOW
def test_bench_overhead(tmp_path):
    path = tmp_path / "bench_overhead.txt"
    run("bench_overhead.py", "--repeat", "1", "--sizes", "16x12x1,32x24x1", "--output", str(path))
    text = path.read_text()
    assert text.startswith("$ .venv/bin/python scripts/bench_overhead.py")
    assert number(r"smooth / path: fixed cost", text) is not None
    assert len(table_rows(text, "smooth |")) == 2, text       # sections 1 and 2


@SLOW
def test_bench_volpath(tmp_path):
    path = tmp_path / "bench_volpath.txt"
    run("bench_volpath.py", "--spp", "1", "--resolution", "16x12", "--repeat", "1",
        "--out", str(path))
    assert number(r"time ratio smooth \(spherepatch_volpath\) / 8-segment tessellation "
                  r"\(volpath\):", path.read_text()) > 0


@SLOW
def test_bench_gradients(tmp_path):
    path = tmp_path / "bench_gradients.txt"
    run("bench_gradients.py", "--spp", "1", "--resolution", "16x12", "--repeat", "1",
        "-o", str(path))
    text = path.read_text()
    assert text.startswith("bench_gradients: one reverse pass")
    assert number(r"ratio \(spherepatch_path / prb\):", text) > 0


@SLOW
def test_bench_tessellated():
    out = run("bench_tessellated.py", "--models", "torus", "--levels", "1e-3", "--spp", "1",
              "--resolution", "16x12", "--repeat", "1")
    assert len(table_rows(out, "no object")) == len(table_rows(out, "exact")) == 1, out
    assert len(table_rows(out, "tessellated, path | 0.001 |")) == 1, out


@SLOW
def test_bench_scale():
    out = run("bench_scale.py", "--levels", "0", "--mesh",
              os.path.join(ROOT, "scenes", "meshes", "icosphere.ply"))
    res = json.loads(out.strip().splitlines()[-1])
    assert res["mitsuba"]["finite"] and res["spherepatch"]["finite"], out


@SLOW
def test_bench_corpus(tmp_path):
    path = tmp_path / "bench_corpus.txt"
    out = run("bench_corpus.py", "--meshes", "cuboid", "--setups", "alone", "--spp", "1",
              "--resolution", "16x12", "--repeat", "1", "--no-children", "--output", str(path))
    text = path.read_text()
    assert text.startswith("$ .venv/bin/python scripts/bench_corpus.py"), out
    assert "## cuboid.obj" in text and "ERROR" not in text, text


@SLOW
@pytest.mark.xfail(strict=False, reason="in whole-suite runs (3 of 3) the script's process dies "
                   "of SIGSEGV inside a Dr.Jit evaluation while it builds the prisms of "
                   "suzanne.obj's paper surface; 14 runs alone did not; cause open "
                   "(docs/testing.md)")
def test_bench_real_meshes(tmp_path):
    """One small torn mesh through every column, the fresh processes included: the paper's
    surface of suzanne.obj tears and its prisms reach far, the defaults mend it, the
    tessellated mode loads, and each target line is printed.

    It runs in a home of its own (empty preprocessing and kernel caches, a first-time user's
    state). It is marked as an expected failure, not strictly: see the marker's reason."""
    path = tmp_path / "bench_real_meshes.txt"
    home = tmp_path / "home"
    out = run("bench_real_meshes.py", "--meshes", "suzanne.obj", "--spp", "1", "--resolution",
              "16x12", "--repeat", "1", "--output", str(path),
              env={"HOME": str(home), "SPHERE_PATCH_CACHE": str(home / "cache")})
    text = path.read_text()
    assert text.startswith("$ scripts/bench_real_meshes.py"), out
    row = json.loads(text.splitlines()[1])
    assert row["mesh"] == "suzanne.obj" and row["torn"] > 0, row
    assert row["cand paper"] > 100 * row["cand"] and isinstance(row["tess"], float), row
    assert row["first native"] > 0 and row["first drjit"] > 0 and row["capped"] == 0, row
    assert "loads at the defaults: 1 of 1 meshes -> met" in text, text


def test_plugin_reference_check():
    """``--check`` exits 0 on the committed docs/plugins.md (test_plugin_reference.py checks
    it fails when the file is stale)."""
    run("plugin_reference.py", "--check", timeout=120)


@SLOW
def test_bench_native(tmp_path):
    path = tmp_path / "bench_native.txt"
    out = run("bench_native.py", "--meshes", "cuboid.obj", "--setups", "alone", "--spp", "1",
              "--resolution", "16x12", "--repeat", "1", "--output", str(path))
    text = path.read_text()
    assert text.startswith("$ scripts/bench_native.py"), out
    row = json.loads(text.splitlines()[1])
    assert row["mesh"] == "cuboid.obj" and "FAILED" not in text, text


@SLOW
def test_bench_dask(tmp_path):
    path = tmp_path / "bench_dask.txt"
    run("bench_dask.py", "--spp", "1", "--passes", "2", "--repeat", "1", "--resolution", "16x12",
        "--out", str(path))
    text = path.read_text()
    for a, b in (("--workers 2", "--workers 1"), ("--workers 2", "plain"), ("--workers 1", "plain")):
        assert number(f"{a} / {b}: wall", text) > 0, text
