"""Render cost of the smooth surface against what users would render instead.

The same scene (spot on a floor, an area light, a sky; rough plastic; equal spp, max_depth
and resolution), rendered in one process with:

1. spot as a ``spherepatch`` through ``spherepatch_path`` (the smooth surface, traced directly);
2. spot's 8-segment tessellation of that surface (64 x the triangles, vertex normals) as a
   native Mitsuba mesh through Mitsuba's ``path``;
3. the control mesh (vertex normals) through Mitsuba's ``path``.

Times are the best of --repeat renders after a warm-up; the first render's time (JIT
compilation included) is reported separately, and so is that of a second process, which
finds Dr.Jit's kernel cache on disk. Not a test: run it by hand.

    .venv/bin/python scripts/bench_render.py [--spp 16] [--resolution 320x240]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

import sphere_patch as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPOT = os.path.join(ROOT, "scenes", "meshes", "spot.obj")


def scene_dict(mi, obj, integrator, width, height, max_depth):
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": integrator, "max_depth": max_depth},
        "sensor": {"type": "perspective", "fov": 32,
                   "to_world": T().look_at([3.4, -3.9, 2.1], [0, 0.05, 0.62], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": width, "height": height},
                   "sampler": {"type": "independent"}},
        "obj": obj,
        "floor": {"type": "rectangle", "to_world": T().scale(6),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.55, 0.55, 0.52]}}},
        "light": {"type": "rectangle",
                  "to_world": T().look_at([1.5, -3, 4], [0, 0.05, 0.62], [0, 0, 1]).scale(1.2),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [9, 9, 8.5]}}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.25, 0.27, 0.32]}},
    }


def placement(mi):
    return (mi.ScalarTransform4f().translate([0, 0, 0.737]).rotate([0, 0, 1], 160)
            .rotate([1, 0, 0], 90))


BSDF = {"type": "roughplastic", "alpha": 0.15,
        "diffuse_reflectance": {"type": "rgb", "value": [0.8, 0.42, 0.25]}}


def native_mesh(mi, vertices, faces, normals, to_world):
    M = np.array(to_world.matrix, dtype=np.float64).reshape(4, 4)
    v = vertices @ M[:3, :3].T + M[:3, 3]
    n = normals @ np.linalg.inv(M[:3, :3])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    from sphere_patch.geometry import mitsuba_mesh

    mesh = mitsuba_mesh("spot", v, faces, n)
    mesh.set_bsdf(mi.load_dict(BSDF))
    return mesh


def timed_renders(mi, scene, spp, repeat):
    t0 = time.perf_counter()
    img = np.array(mi.render(scene, spp=spp, seed=0))
    first = time.perf_counter() - t0
    best = np.inf
    for k in range(repeat):
        t0 = time.perf_counter()
        img = np.array(mi.render(scene, spp=spp, seed=k + 1))
        best = min(best, time.perf_counter() - t0)
    return first, best, img


def child(args):
    """Second process: time of the first render of the smooth scene (kernel cache on disk)."""
    import mitsuba as mi

    mi.set_variant(args.variant)
    w, h = args.res
    obj = {"type": "spherepatch", "filename": SPOT, "to_world": placement(mi), "bsdf": BSDF}
    scene = mi.load_dict(scene_dict(mi, obj, "spherepatch_path", w, h, args.max_depth))
    t0 = time.perf_counter()
    np.array(mi.render(scene, spp=args.spp, seed=0))
    print(f"CHILD_FIRST {time.perf_counter() - t0:.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.res = tuple(int(x) for x in args.resolution.split("x"))
    if args.child:
        return child(args)

    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    w, h = args.res
    T = placement(mi)
    pm = sp.PatchMesh.load(SPOT)
    tess = pm.tessellate(8)
    cases = {
        "smooth surface, spherepatch_path": (
            {"type": "spherepatch", "filename": SPOT, "to_world": T, "bsdf": BSDF}, "spherepatch_path",
            pm.face_count),
        "8-segment tessellation, path": (
            native_mesh(mi, np.asarray(tess.vertices), np.asarray(tess.faces),
                        np.asarray(tess.vertex_normals), T), "path", len(tess.faces)),
        "control mesh, path": (
            native_mesh(mi, pm.vertices, pm.faces, pm.normals, T), "path", pm.face_count),
    }
    print(f"variant {args.variant}, {w}x{h}, {args.spp} spp, max_depth {args.max_depth}, "
          f"{os.cpu_count()} cores; drjit {dr.__version__}, mitsuba {mi.__version__}")
    print("| scene | triangles / patches | first render (s, with JIT) | render (s) | M samples/s |")
    print("|---|---|---|---|---|")
    times = {}
    for name, (obj, integ, count) in cases.items():
        scene = mi.load_dict(scene_dict(mi, obj, integ, w, h, args.max_depth))
        first, best, img = timed_renders(mi, scene, args.spp, args.repeat)
        assert np.all(np.isfinite(img)), name
        times[name] = best
        print(f"| {name} | {count} | {first:.2f} | {best:.2f} | {w * h * args.spp / best / 1e6:.3f} |")
    r = times["smooth surface, spherepatch_path"] / times["8-segment tessellation, path"]
    r2 = times["smooth surface, spherepatch_path"] / times["control mesh, path"]
    print(f"\ntime ratio smooth / 8-segment tessellation: {r:.2f} (target <= 2)")
    print(f"time ratio smooth / control mesh: {r2:.2f}")
    out = subprocess.run([sys.executable, __file__, "--child", "--spp", str(args.spp),
                          "--resolution", args.resolution, "--max-depth", str(args.max_depth),
                          "--variant", args.variant], capture_output=True, text=True)
    line = [l for l in out.stdout.splitlines() if l.startswith("CHILD_FIRST")]
    if line:
        print(f"first render of the smooth scene in a second process: {float(line[0].split()[1]):.2f} s")


if __name__ == "__main__":
    main()
