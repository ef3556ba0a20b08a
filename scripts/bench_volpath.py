"""Render cost of spherepatch_volpath against Mitsuba's volpath on the mesh users would
render instead.

Spot as glass filled with a homogeneous medium (absorbing and scattering) on a floor, an
area light and a sky (the scene of scripts/bench_render.py), rendered in one process at
equal spp, max_depth and resolution with:

1. spot as a ``spherepatch`` (the smooth surface, traced directly) through
   ``spherepatch_volpath``;
2. spot's 8-segment tessellation of that surface (64 x the triangles, vertex normals, the
   same BSDF and interior medium) as a native Mitsuba mesh through Mitsuba's ``volpath``.

Times are the best of --repeat renders after a warm-up (the first render's time, JIT
compilation included, is reported apart). Not a test: run it by hand.

    .venv/bin/python scripts/bench_volpath.py [--spp 16] [--resolution 320x240]
                                              [--out docs/bench/bench_volpath.txt]

Prints the table and the ratio on stdout and writes them to --out (default
docs/bench/bench_volpath.txt). A quick run: ``--spp 1 --resolution 16x12 --repeat 1
--out /tmp/bench_volpath.txt``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import sphere_patch as sp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_render import (ROOT, SPOT, placement, scene_dict, take_the_drjit_route,  # noqa: E402
                          timed_renders)

GLASS = {"type": "dielectric", "int_ior": 1.5}
MEDIUM = {"type": "homogeneous", "scale": 4.0, "sigma_t": {"type": "rgb", "value": [0.2, 0.5, 0.9]},
          "albedo": {"type": "rgb", "value": [0.9, 0.8, 0.6]}}


def medium_mesh(mi, vertices, faces, normals, to_world):
    """A native Mitsuba mesh (world-space vertices and normals) with the glass BSDF and the
    medium inside."""
    M = np.array(to_world.matrix, dtype=np.float64).reshape(4, 4)
    v = vertices @ M[:3, :3].T + M[:3, 3]
    n = normals @ np.linalg.inv(M[:3, :3])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(GLASS)
    props["interior"] = mi.load_dict(MEDIUM)
    mesh = mi.Mesh("spot", len(v), len(faces), props, has_vertex_normals=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(v.astype(np.float32).ravel())
    p["vertex_normals"] = mi.Float(n.astype(np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    p.update()
    return mesh


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "bench", "bench_volpath.txt"))
    args = ap.parse_args()
    w, h = (int(x) for x in args.resolution.split("x"))
    take_the_drjit_route()

    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    T = placement(mi)
    pm = sp.PatchMesh.load(SPOT)
    tess = pm.tessellate(8)
    cases = {
        "smooth surface, spherepatch_volpath": (
            {"type": "spherepatch", "filename": SPOT, "to_world": T, "bsdf": GLASS,
             "interior": MEDIUM}, "spherepatch_volpath", pm.face_count),
        "8-segment tessellation, volpath": (
            medium_mesh(mi, np.asarray(tess.vertices), np.asarray(tess.faces),
                        np.asarray(tess.vertex_normals), T), "volpath", len(tess.faces)),
    }
    lines = [f"variant {args.variant}, {w}x{h}, {args.spp} spp, max_depth {args.max_depth}, "
             f"{os.cpu_count()} cores; drjit {dr.__version__}, mitsuba {mi.__version__}",
             "spot: glass (int_ior 1.5) around a homogeneous medium (sigma_t 4 x [0.2, 0.5, "
             "0.9], albedo [0.9, 0.8, 0.6])",
             "| scene | triangles / patches | first render (s, with JIT) | render (s) | M samples/s |",
             "|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    times = {}
    for name, (obj, integ, count) in cases.items():
        scene = mi.load_dict(scene_dict(mi, obj, integ, w, h, args.max_depth))
        first, best, img = timed_renders(mi, scene, args.spp, args.repeat)
        assert np.all(np.isfinite(img)), name
        times[name] = best
        lines.append(f"| {name} | {count} | {first:.2f} | {best:.2f} | "
                     f"{w * h * args.spp / best / 1e6:.3f} |")
        print(lines[-1], flush=True)
    r = times["smooth surface, spherepatch_volpath"] / times["8-segment tessellation, volpath"]
    lines += ["", f"time ratio smooth (spherepatch_volpath) / 8-segment tessellation "
                  f"(volpath): {r:.2f}"]
    print("\n".join(lines[-2:]))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
