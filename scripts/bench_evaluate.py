"""Throughput of the NumPy-facing API: ``PatchMesh.evaluate`` and ``PatchMesh.normal`` on
10^6 random points of spot.obj (float64, LLVM backend), NumPy in and out, best of --repeat
calls after a warm-up (JIT compilation excluded). Not a test.

    .venv/bin/python scripts/bench_evaluate.py [--points 1000000] [--repeat 5]

Prints one line per function on stdout (docs/bench/bench_evaluate.txt holds the default
run's); writes nothing. A quick run: ``--points 2000 --repeat 1``.
"""

import argparse
import os
import time

import numpy as np

import sphere_patch as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=10 ** 6)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    m = sp.PatchMesh.load(os.path.join(ROOT, "scenes", "meshes", "spot.obj"))
    rng = np.random.default_rng(0)
    face = rng.integers(0, m.face_count, args.points)
    bary = rng.dirichlet([1, 1, 1], args.points)
    for name, fn in (("evaluate", m.evaluate), ("normal", m.normal)):
        fn(face, bary)
        best = min(_time(fn, face, bary) for _ in range(args.repeat))
        print(f"PatchMesh.{name}: {args.points} points on spot.obj in {best:.3f} s = "
              f"{args.points / best / 1e6:.2f} M points/s ({os.cpu_count()} cores)")


def _time(fn, face, bary):
    t0 = time.perf_counter()
    fn(face, bary)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
