"""Size and compile time of the render kernel, per tree and integrator: what a change to the
walk costs in JIT compilation, which a cold first render (and the test suite) pays.

For each tree (a git revision, or ``.`` for the working tree; exported as by
scripts/bench_trees.py) and integrator, a fresh process with an empty kernel cache (a HOME
of its own) renders the test suite's studio scene around the 320-face icosphere
(``tests/helpers.studio_scene``: area light, floor, sky, 64 x 48, box filter; diffuse, or for
``spherepatch_volpath`` glass around a scattering medium) three times, seeds 1, 2 and 3, and
reports for each render the largest kernel's operation count, its LLVM IR size, whether it
was a cache hit, and the render's wall time (a miss is mostly LLVM's compile time).

Not a test: run by hand.

    .venv/bin/python scripts/kernel_size.py REV [REV ...] [--integrators spherepatch_path,spherepatch_volpath]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def child(integrator):
    """Render three times in this process; print one JSON line per render."""
    import pathlib
    import time

    import drjit as dr
    import mitsuba as mi

    sys.path.insert(0, os.path.join(ROOT, "tests"))
    mi.set_variant("llvm_ad_rgb")
    import sphere_patch as sp
    from conftest import icosphere_ply
    from helpers import studio_scene

    sp.register()
    ico = icosphere_ply(pathlib.Path(tempfile.mkdtemp()), 2)
    obj = {"type": "spherepatch", "filename": str(ico), "bsdf": {"type": "diffuse"}}
    if integrator == "spherepatch_volpath":
        obj.update(bsdf={"type": "dielectric", "int_ior": 1.5},
                   interior={"type": "homogeneous", "sigma_t": 2.0, "albedo": 0.8})
    scene = studio_scene(obj, {"type": integrator, "max_depth": 6})
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    for seed in (1, 2, 3):
        t0 = time.perf_counter()
        dr.eval(mi.render(scene, spp=4, seed=seed))
        wall = time.perf_counter() - t0
        kernels = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
        big = max(kernels, key=lambda k: k["operation_count"])
        print(json.dumps({"seed": seed, "operations": big["operation_count"],
                          "ir_kib": len(big["ir"].getvalue()) // 1024,
                          "hit": bool(big.get("cache_hit")), "wall": wall,
                          "module": os.path.dirname(sp.__file__)}), flush=True)


def main(argv=None):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_trees import export

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("revs", nargs="*", help="git revisions (. for the working tree)")
    ap.add_argument("--integrators", default="spherepatch_path,spherepatch_volpath")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.child)
    if not args.revs:
        ap.error("give one or more revisions")
    work = tempfile.mkdtemp(prefix="kernel_size_")
    try:
        print(f"# {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
        print("| tree | integrator | seed | operations | IR (KiB) | cache hit | render (s) |")
        print("|---|---|---:|---:|---:|---|---:|")
        for k, rev in enumerate(args.revs):
            label = rev if rev == "." else subprocess.run(
                ["git", "-C", ROOT, "rev-parse", "--short", rev], check=True,
                capture_output=True, text=True).stdout.strip()
            tree = os.path.join(work, str(k))
            export(rev, tree)
            for integrator in args.integrators.split(","):
                home = tempfile.mkdtemp(prefix="home_", dir=work)   # an empty kernel cache
                env = dict(os.environ, PYTHONPATH=tree, HOME=home, SPHERE_PATCH_CACHE="off")
                out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child",
                                      integrator], env=env, check=True, capture_output=True,
                                     text=True, cwd=ROOT).stdout
                for line in out.splitlines():
                    row = json.loads(line)
                    if not row["module"].startswith(tree):
                        raise SystemExit(f"tree {label} imported {row['module']}")
                    print(f"| {label} | {integrator} | {row['seed']} | {row['operations']} | "
                          f"{row['ir_kib']} | {'yes' if row['hit'] else 'no'} | "
                          f"{row['wall']:.2f} |", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
