"""Evaluation cost of the surface constructions: points per second of ``PatchMesh.evaluate``
(the point only) and ``PatchMesh.normal`` (point and analytic tangents) on spot.obj, for
``paper`` and ``smooth``, same random sample points, float64 (or --float32) on the LLVM
backend; and ``smooth`` as it was evaluated before the per-face polynomial table
(``tests/smooth_reference.py``: the same surface from the 3D vertex forms), in the same process.

The Dr.Jit kernel is timed directly (gather + jet + dr.eval), best of --repeat runs after a
warm-up, so JIT compilation and the NumPy conversions are excluded. Not a test.

    .venv/bin/python scripts/bench_smooth.py [--points 1000000] [--repeat 5] [--float32]
        [--cpu-time] [--pad-before PACKETS]

Prints the rates and the cost ratios on stdout; writes nothing. A quick run:
``--points 2000 --repeat 1``.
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

    from sphere_patch.surface.paper import array_types

    _, _, UInt32, _ = array_types(Float)
    f = UInt32(face.astype(np.uint32))
    b1, b2 = Float(bary[:, 0]), Float(bary[:, 1])
    dr.eval(f, b1, b2)
    best = np.inf
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    for _ in range(repeat + 1):
        dr.kernel_history()                 # (clears it)
        t0 = clock()
        r, t1, t2 = table.fetch(f).jet(b1, b2, derivatives=derivatives)
        dr.eval(r, t1, t2) if derivatives else dr.eval(r)
        dr.sync_thread()
        best = min(best, clock() - t0)
        ops = sum(k.get("operation_count", 0) for k in dr.kernel_history()
                  if k.get("type") == dr.KernelType.JIT)
    return len(face) / best, ops


class _Padded:
    """A table whose patches also gather ``packets`` more packets of four per row (their
    values enter the result times an opaque 0, which Dr.Jit cannot fold away): what a wider
    row costs, apart from the arithmetic."""

    def __init__(self, table, count, packets, Float):
        from sphere_patch.surface.paper import PackedRows

        import drjit as dr

        self.table = table
        self.zero = dr.opaque(Float, 0.0)
        self.extra = PackedRows.from_blocks([np.ones((count, 4 * packets))], Float)

    def fetch(self, face, active=True):
        patch = self.table.fetch(face, active)
        total = sum(self.extra.fetch(face, active)[1:], self.extra.fetch(face, active)[0])
        patch.H = [patch.H[0] + self.zero * total] + list(patch.H[1:])
        return patch


def main():
    import drjit as dr

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--mesh", default=os.path.join(ROOT, "scenes", "meshes", "spot.obj"))
    ap.add_argument("--float32", action="store_true", help="float32 instead of float64")
    ap.add_argument("--pad-before", type=int, default=0, metavar="PACKETS",
                    help="also time smooth-before with PACKETS more packets of four gathered "
                         "per patch (the polynomial table's row is 6 packets wider)")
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
        sp.surface.smooth.smooth_constants(prep.vertices, prep.faces, prep.normals, prep.valid), Float)
    if args.pad_before:
        tables[f"smooth-before+{args.pad_before}"] = _Padded(
            tables["smooth-before"], len(prep.faces), args.pad_before, Float)
    print(f"  table row (values): paper {tables['paper'].rows.width}, smooth "
          f"{tables['smooth'].rows.width}, smooth-before {tables['smooth-before'].rows.width}")
    rates = {}
    for method, table in tables.items():
        for deriv in (False, True):
            rates[method, deriv], ops = bench(
                table, face, bary, deriv, args.repeat, Float,
                time.process_time if args.cpu_time else time.perf_counter)
            print(f"  {method:16s} {'point + tangents' if deriv else 'point only':17s} "
                  f"{rates[method, deriv] / 1e6:8.2f} M points/s, {ops:5d} kernel operations")
    for method in [m for m in tables if m != "paper"]:
        for deriv in (False, True):
            print(f"  {method} / paper cost ({'point + tangents' if deriv else 'point only'}): "
                  f"{rates['paper', deriv] / rates[method, deriv]:.2f}x")


if __name__ == "__main__":
    main()
