"""Hot render cost of two or more trees of sphere_patch, side by side: what a change to the
walk costs, measured on a shared machine.

Each tree (a git revision, or ``.`` for the working tree) is exported to a temporary
directory (``git archive REV sphere_patch``) and imported from there (``PYTHONPATH``) by a
process of its own, which renders every mesh and setup of scripts/bench_corpus.py
(``spherepatch_path``, same scene, spp and resolution) once as a warm-up, then --repeat
times. The trees' processes alternate, --rounds times (tree A, B, A, B, ...), so load that
comes and goes falls on all of them, and each figure is the least process CPU time
(``time.process_time``: Dr.Jit's worker threads included) of any render of that tree in any
round: CPU time, not wall time, so that a second job on the machine slows the figure only
through the caches it shares, not by taking a core. Ratios are against the first tree.

Not a test: run by hand.

    .venv/bin/python scripts/bench_trees.py REV_A REV_B [...] [--meshes cubes29,drop]
        [--setups alone,floor] [--rounds 2] [--repeat 5]
    (docs/bench/bench_trees.txt holds its latest run)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_MESHES = "cubes29,drop,avocado,noisy_sphere"


def child(args):
    """Render every mesh and setup with the sphere_patch on ``PYTHONPATH``; print one JSON
    line per case: the least CPU and wall time of --repeat hot renders."""
    import warnings

    import numpy as np

    import mitsuba as mi

    mi.set_variant(args.variant)
    import sphere_patch as sp
    from bench_corpus import scene_dict, smooth_object

    w, h = (int(x) for x in args.resolution.split("x"))
    for name in args.meshes.split(","):
        path = corpus_path(name)
        with warnings.catch_warnings():   # repairs are reported by `sphere-patch info`
            warnings.simplefilter("ignore", sp.MeshWarning)
            pm = sp.PatchMesh.load(path)
            for setup in args.setups.split(","):
                scene = mi.load_dict(scene_dict(mi, smooth_object(path), "spherepatch_path",
                                                pm.vertices, setup, w, h, args.max_depth))
                np.array(mi.render(scene, spp=args.spp, seed=0))     # warm-up: JIT, caches
                cpu, wall = [], []
                for k in range(args.repeat):
                    c0, w0 = time.process_time(), time.perf_counter()
                    img = np.array(mi.render(scene, spp=args.spp, seed=k + 1))
                    cpu.append(time.process_time() - c0)
                    wall.append(time.perf_counter() - w0)
                if not np.isfinite(img).all():
                    raise RuntimeError(f"{name} {setup}: non-finite pixels")
                print(json.dumps({"mesh": os.path.basename(path), "setup": setup,
                                  "cpu": min(cpu), "wall": min(wall),
                                  "module": os.path.dirname(sp.__file__)}), flush=True)
                del scene


def corpus_path(name):
    corpus = os.path.join(ROOT, "data", "corpus")
    for f in sorted(os.listdir(corpus)):
        if f == name or os.path.splitext(f)[0] == name:
            return os.path.join(corpus, f)
    raise SystemExit(f"{name}: no such corpus mesh in {corpus}")


def export(rev, into):
    """The package of ``rev`` (``.``: the working tree's) copied into directory ``into``."""
    os.makedirs(into)
    if rev == ".":
        shutil.copytree(os.path.join(ROOT, "sphere_patch"), os.path.join(into, "sphere_patch"),
                        ignore=shutil.ignore_patterns("__pycache__"))
        return
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev, "sphere_patch"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("revs", nargs="*", help="git revisions (. for the working tree)")
    ap.add_argument("--meshes", default=DEFAULT_MESHES)
    ap.add_argument("--setups", default="alone,floor")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        return child(args)
    if len(args.revs) < 2:
        ap.error("give two or more revisions")
    work = tempfile.mkdtemp(prefix="bench_trees_")
    try:
        labels = []
        for k, rev in enumerate(args.revs):
            label = rev if rev == "." else subprocess.run(
                ["git", "-C", ROOT, "rev-parse", "--short", rev], check=True,
                capture_output=True, text=True).stdout.strip()
            export(rev, os.path.join(work, str(k)))
            labels.append(label)
        print(f"# {args.variant}, {args.resolution}, {args.spp} spp, max_depth {args.max_depth}; "
              f"least CPU time of {args.repeat} hot renders x {args.rounds} rounds, trees "
              f"alternating; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at "
              f"the start", flush=True)
        best = {}
        forward = ["--meshes", args.meshes, "--setups", args.setups, "--spp", str(args.spp),
                   "--resolution", args.resolution, "--max-depth", str(args.max_depth),
                   "--repeat", str(args.repeat), "--variant", args.variant]
        for r in range(args.rounds):
            for k, label in enumerate(labels):
                env = dict(os.environ, PYTHONPATH=os.path.join(work, str(k)))
                out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child",
                                      *forward], env=env, check=True, capture_output=True,
                                     text=True, cwd=ROOT).stdout
                for line in out.splitlines():
                    row = json.loads(line)
                    if not row["module"].startswith(os.path.join(work, str(k))):
                        raise SystemExit(f"tree {label} imported {row['module']}")
                    key = (row["mesh"], row["setup"])
                    best.setdefault(key, {}).setdefault(label, []).append(row["cpu"])
            print(f"# round {r + 1} done, load average {os.getloadavg()[0]:.1f}", flush=True)
        head = " | ".join(f"{label} CPU (s)" for label in labels)
        ratios = " | ".join(f"{label} / {labels[0]}" for label in labels[1:])
        print(f"| mesh | setup | {head} | {ratios} |")
        print("|---|---|" + "---:|" * (2 * len(labels) - 1))
        ratio_lists = {label: [] for label in labels[1:]}
        for (mesh, setup), per in best.items():
            cpu = [min(per[label]) for label in labels]
            for label, c in zip(labels[1:], cpu[1:]):
                ratio_lists[label].append(c / cpu[0])
            print(f"| {mesh} | {setup} | " + " | ".join(f"{c:.3f}" for c in cpu) + " | " +
                  " | ".join(f"{c / cpu[0]:.3f}" for c in cpu[1:]) + " |")
        for label, values in ratio_lists.items():
            values = sorted(values)
            print(f"# {label} / {labels[0]}: min {values[0]:.3f}, median "
                  f"{statistics.median(values):.3f}, max {values[-1]:.3f} over "
                  f"{len(values)} cases")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
