"""Cost of one reverse-mode gradient pass: ``spherepatch_path`` on spot's smooth surface
against Mitsuba's ``prb`` on the 8-segment tessellation of the same surface (64 triangles per
patch, 374,784 triangles, as a native mesh), in one process.

The scene is ``bench_render.py``'s (spot on a floor, an area light, a sky; rough plastic;
max_depth 6). One pass is: ``mi.render(scene, params, ...)`` with the BSDF's diffuse
reflectance gradient-enabled, then ``dr.backward`` of the image's sum, until the gradient is
evaluated. ``prb`` differentiates with its own adjoint pass (path replay); for
``spherepatch_path`` Mitsuba's default ``render_backward`` of a sampling integrator renders
again with naive AD (the AD graph of every path vertex kept; docs/mitsuba.md, Gradients).
Each is run once (JIT compilation) and then ``--repeat`` times; the best is reported, with
the ratio. Not a test: run it by hand.

    .venv/bin/python scripts/bench_gradients.py [--spp 4] [--resolution 64x48] [--repeat 2]
                                                [-o docs/bench/bench_gradients.txt]

Prints the table and the ratio on stdout and writes them to -o/--output (default
docs/bench/bench_gradients.txt). A quick run: ``--spp 1 --resolution 16x12 --repeat 1
-o /tmp/bench_gradients.txt``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

import sphere_patch as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
from bench_render import BSDF, native_mesh, placement, scene_dict, take_the_drjit_route  # noqa: E402

SPOT = os.path.join(ROOT, "scenes", "meshes", "spot.obj")
KEY = "obj.bsdf.diffuse_reflectance.value"


def reverse_pass(mi, dr, scene, spp, seed):
    """Seconds of one render + backward pass; the gradient's sum (a check that one came)."""
    params = mi.traverse(scene)
    dr.enable_grad(params[KEY])
    params.update()
    t0 = time.perf_counter()
    img = mi.render(scene, params, spp=spp, seed=seed)
    dr.backward(dr.sum(img, axis=None))
    grad = dr.grad(params[KEY])
    dr.eval(grad)
    seconds = time.perf_counter() - t0
    total = float(np.sum(np.array(grad, np.float64)))
    dr.disable_grad(params[KEY])
    params.update()
    return seconds, total


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--resolution", default="64x48")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("-o", "--output", default=os.path.join(ROOT, "docs", "bench",
                                                           "bench_gradients.txt"))
    args = ap.parse_args()
    w, h = (int(x) for x in args.resolution.split("x"))
    take_the_drjit_route()
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.register()
    exact = mi.load_dict(scene_dict(mi, {"type": "spherepatch", "filename": SPOT,
                                         "to_world": placement(mi), "bsdf": BSDF},
                                    "spherepatch_path", w, h, 6))
    tess = sp.PatchMesh.load(SPOT).tessellate(8)
    mesh = native_mesh(mi, np.asarray(tess.vertices), np.asarray(tess.faces),
                       np.asarray(tess.vertex_normals), placement(mi))
    native = mi.load_dict(scene_dict(mi, mesh, "prb", w, h, 6))
    rows = []
    for name, scene in (("spherepatch_path, exact", exact),
                        ("prb, 8-segment tessellation", native)):
        first, _ = reverse_pass(mi, dr, scene, args.spp, 0)
        times, grads = [], []
        for k in range(args.repeat):
            t, g = reverse_pass(mi, dr, scene, args.spp, 1 + k)
            times.append(t)
            grads.append(g)
        rows.append((name, first, min(times), float(np.mean(grads))))
    lines = [f"bench_gradients: one reverse pass (render + dr.backward) of {KEY}",
             f"{w}x{h}, {args.spp} spp, max_depth 6, best of {args.repeat} after one warm-up; "
             f"{platform.machine()}, {os.cpu_count()} CPUs, Dr.Jit threads "
             f"{dr.thread_count()}; triangles in the tessellation: {len(tess.faces)}",
             f"{'case':<30} {'first s':>9} {'best s':>9} {'sum of grad':>12}"]
    for name, first, best, g in rows:
        lines.append(f"{name:<30} {first:9.2f} {best:9.2f} {g:12.4g}")
    lines.append(f"ratio (spherepatch_path / prb): {rows[0][2] / rows[1][2]:.2f}")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    os.makedirs(os.path.dirname(args.output), exist_ok=True)
    with open(args.output, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
