"""Evaluation cost of the surface constructions: points per second of ``PatchMesh.evaluate``
(the point only) and ``PatchMesh.normal`` (point and analytic tangents) on spot.obj, for
``paper`` and ``smooth``, same random sample points, float64 (or --float32) on the LLVM
backend; and ``smooth`` as it was evaluated before the per-face polynomial table
(``tests/smooth_reference.py``: the same surface from the 3D vertex forms), in the same process.

The Dr.Jit kernel is timed directly (gather + jet + dr.eval), best of --repeat runs after a
warm-up, so JIT compilation and the NumPy conversions are excluded. Not a test.

    .venv/bin/python scripts/bench_smooth.py [--points 1000000] [--repeat 5] [--float32] [--cpu-time]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import sphere_patch as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def bench(table, face, bary, derivatives, repeat, Float, clock=time.perf_counter):
    import drjit as dr

    from sphere_patch.surface import array_types

    _, _, UInt32, _ = array_types(Float)
    f = UInt32(face.astype(np.uint32))
    b1, b2 = Float(bary[:, 0]), Float(bary[:, 1])
    dr.eval(f, b1, b2)
    best = np.inf
    for _ in range(repeat + 1):
        t0 = clock()
        r, t1, t2 = table.fetch(f).jet(b1, b2, derivatives=derivatives)
        dr.eval(r, t1, t2) if derivatives else dr.eval(r)
        dr.sync_thread()
        best = min(best, clock() - t0)
    return len(face) / best


def main():
    import drjit as dr

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--mesh", default=os.path.join(ROOT, "scenes", "meshes", "spot.obj"))
    ap.add_argument("--float32", action="store_true", help="float32 instead of float64")
    ap.add_argument("--cpu-time", action="store_true",
                    help="points per second of the process's CPU time (all threads), which a "
                         "machine shared with other jobs disturbs less than wall time")
    args = ap.parse_args()
    Float = dr.llvm.Float if args.float32 else dr.llvm.Float64
    rng = np.random.default_rng(0)
    base = sp.PatchMesh.load(args.mesh)
    face = rng.integers(0, base.face_count, args.points)
    bary = rng.dirichlet([1.0, 1.0, 1.0], args.points)
    print(f"{args.mesh}: {base.face_count} faces, {args.points} points, "
          f"{'float32' if args.float32 else 'float64'}, LLVM, {dr.thread_count()} threads, "
          f"{'CPU' if args.cpu_time else 'wall'} time")
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from smooth_reference import ReferenceTable

    prep = base.prepared
    tables = {m: sp.PatchMesh(None, None, method=m, _prepared=prep).dr_table(Float)
              for m in ("paper", "smooth")}
    tables["smooth-before"] = ReferenceTable(
        sp.smooth.smooth_constants(prep.vertices, prep.faces, prep.normals, prep.valid), Float)
    rates = {}
    for method, table in tables.items():
        for deriv in (False, True):
            rates[method, deriv] = bench(table, face, bary, deriv, args.repeat, Float,
                                         time.process_time if args.cpu_time else time.perf_counter)
            print(f"  {method:13s} {'point + tangents' if deriv else 'point only':17s} "
                  f"{rates[method, deriv] / 1e6:8.2f} M points/s")
    for method in ("smooth", "smooth-before"):
        for deriv in (False, True):
            print(f"  {method} / paper cost ({'point + tangents' if deriv else 'point only'}): "
                  f"{rates['paper', deriv] / rates[method, deriv]:.2f}x")


if __name__ == "__main__":
    main()
