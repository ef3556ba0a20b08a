"""Newton iterations and walk steps per ray of the renderer's float32 kernel on corpus meshes:
what a change to the walk's retries costs every ray (the render time follows the
iterations; timing the renders themselves is scripts/bench_render.py's job).

Rays from a sphere of twice the diagonal aimed at uniform random points of the mesh's
bounding box (as a frame's camera rays: most cross the surface, some graze it or miss);
the same rays (seed 5) in every tree, so two trees' outputs compare line by line.

    .venv/bin/python scripts/newton_cost.py [--rays N] [--method paper|smooth] [mesh names]
    (prints a table; docs/bench/pinholes_22d.txt holds the runs of issue 22d)

The tail columns say where the iterations go: the 99th percentile per ray, and the share
of all iterations spent on rays that take more than 50.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import sphere_patch as sp
from pinholes import corpus_files, shape_scene


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=200_000)
    ap.add_argument("--method", default="paper", help="the spherepatch shape's construction")
    ap.add_argument("names", nargs="*")
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    from sphere_patch.tools.probes import _traced
    from sphere_patch.mitsuba.query import scene_geometry
    from sphere_patch.trace.records import INVALID

    print(f"{args.rays} rays per mesh aimed at random points of its bounding box; "
          f"method={args.method}")
    print("| mesh | hits | Newton iterations per ray | walk steps per ray | iterations, 99th "
          "percentile | rays over 50 iterations | their share of the iterations |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for path in corpus_files(args.names):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.MeshWarning)
            scene = shape_scene(path, method=args.method)
        geo = scene_geometry(scene, sp.mitsuba.registry.shape_class())
        m = geo.shapes[0].patch_mesh
        lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
        D = m.prepared.bbox_diagonal
        rng = np.random.default_rng(5)
        target = lo + rng.random((args.rays, 3)) * (hi - lo)
        o = rng.normal(size=(args.rays, 3))
        o = 0.5 * (lo + hi) + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
        d = target - o
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        res = _traced(scene, geo.ps, o.astype(np.float32), d.astype(np.float32))
        import drjit as dr
        dr.eval(res.newton_iterations, res.steps)
        hits = np.count_nonzero((res.patch != INVALID).numpy())
        its, steps = res.newton_iterations.numpy(), res.steps.numpy()
        heavy = its > 50
        share = its[heavy].sum() / max(its.sum(), 1)
        print(f"| {os.path.basename(path)} | {hits} | {its.mean():.3f} | {steps.mean():.3f} | "
              f"{np.percentile(its, 99):.0f} | {heavy.mean():.4f} | {share:.3f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
