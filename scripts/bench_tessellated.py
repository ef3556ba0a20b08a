"""Tessellated mode against exact mode: triangles, memory, load and render time.

For spot and the 12 x 8 torus (exact normals, as in ``bench_intersect.py``), the same scene
as ``bench_render.py`` (the object on a floor, an area light, a sky; rough plastic; 320 x 240,
16 spp, max_depth 6) is rendered with the object as

* ``exact``: a ``spherepatch`` in exact mode through ``spherepatch_path``;
* ``tessellated``: a ``spherepatch`` with ``mode="tessellated"`` and ``max_error_rel`` 1e-3,
  1e-4 and 1e-5 (of the bounding-box diagonal) through Mitsuba's ``path``;
* ``no object``: the scene without it (what the rest of the scene costs).

Each case runs in its own process: it loads the scene (timed: the tessellation, or the
prisms and the walk analysis), renders once (JIT compilation), then --repeat times, and
reports the best (the hot render time). Memory: the object's own arrays (exact: the kernel's
float32 tables and prisms plus the prisms' triangles for Embree; tessellated: the mesh's
positions, normals, UVs and faces), and the process's peak resident memory; Embree's BVH is
in the latter only. Not a test: run it by hand.

    .venv/bin/python scripts/bench_tessellated.py [--spp 16] [--resolution 320x240] [--repeat 3]
        [--models spot,torus] [--levels 1e-3,1e-4,1e-5]

Prints one Markdown table per model on stdout; writes nothing else. A quick run:
``--models torus --levels 1e-3 --spp 1 --resolution 16x12 --repeat 1``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

import sphere_patch as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
from bench_intersect import torus_mesh  # noqa: E402
from bench_render import BSDF, placement, scene_dict, take_the_drjit_route  # noqa: E402

SPOT = os.path.join(ROOT, "scenes", "meshes", "spot.obj")
LEVELS = (1e-3, 1e-4, 1e-5)


def torus_file(directory):
    """The 12 x 8 torus (exact normals) as a PLY."""
    import trimesh

    v, f, n = torus_mesh()
    path = os.path.join(directory, "torus12x8.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    return path


def models(mi, directory):
    """name -> (mesh file, to_world): both stand on the floor in the middle of the view."""
    T = mi.ScalarTransform4f
    return {"spot": (SPOT, placement(mi)),
            "torus": (torus_file(directory),
                      T().translate([0, 0, 0.62]).rotate([1, 0, 0], 55).scale(0.3))}


def object_bytes(mi, scene, shape):
    """Bytes of the object's own arrays (see the module docstring)."""
    import drjit as dr

    if shape.mode == "tessellated":
        p = mi.traverse(shape)
        return 4 * sum(dr.width(p[k]) for k in ("vertex_positions", "vertex_normals",
                                                 "vertex_texcoords", "faces")
                       if k in set(p.keys()))
    from sphere_patch.mitsuba.query import scene_geometry

    from bench_corpus import nbytes

    geo = scene_geometry(scene, type(shape))
    return nbytes(geo.ps) + 4 * (shape.hulls.vertices.size + shape.hulls.faces.size)


def child(args):
    """One case; prints a JSON line."""
    import mitsuba as mi

    mi.set_variant(args.variant)
    with tempfile.TemporaryDirectory() as tmp:
        path, to_world = models(mi, tmp)[args.model]
        if args.case == "none":
            obj, integrator = {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(1e-6),
                               "bsdf": BSDF}, "path"
        elif args.case == "exact":
            obj = {"type": "spherepatch", "filename": path, "to_world": to_world, "bsdf": BSDF}
            integrator = "spherepatch_path"
        else:
            obj = {"type": "spherepatch", "filename": path, "to_world": to_world, "bsdf": BSDF,
                   "mode": "tessellated", "max_error_rel": float(args.case)}
            integrator = "path"
        w, h = args.res
        t0 = time.perf_counter()
        scene = mi.load_dict(scene_dict(mi, obj, integrator, w, h, args.max_depth))
        load = time.perf_counter() - t0
        t0 = time.perf_counter()
        img = np.array(mi.render(scene, spp=args.spp, seed=0))
        first = time.perf_counter() - t0
        best = np.inf
        for k in range(args.repeat):
            t0 = time.perf_counter()
            img = np.array(mi.render(scene, spp=args.spp, seed=k + 1))
            best = min(best, time.perf_counter() - t0)
        assert np.all(np.isfinite(img))
        out = {"load_s": load, "first_s": first, "render_s": best, "mean": float(img.mean()),
               "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        shape = next((s for s in scene.shapes() if type(s).__name__ == "SpherePatchShape"), None)
        if shape is not None:
            out["patches"] = shape.patch_mesh.face_count
            out["bytes"] = object_bytes(mi, scene, shape)
            if shape.mode == "tessellated":
                t = shape.tessellation
                out.update(triangles=t["triangles"], max_error=t["max_error"],
                           error_bound=t["error_bound"], levels=t["levels"])
    print("RESULT " + json.dumps(out))


def run_case(args, model, case):
    cmd = [sys.executable, __file__, "--child", "--model", model, "--case", case,
           "--spp", str(args.spp), "--resolution", args.resolution,
           "--max-depth", str(args.max_depth), "--repeat", str(args.repeat),
           "--variant", args.variant]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    if proc.returncode != 0 or not line:
        raise RuntimeError(f"{model} {case} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    return json.loads(line[0][len("RESULT "):])


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--models", default="spot,torus", help="comma-separated, of spot, torus")
    ap.add_argument("--levels", default=",".join(f"{e:g}" for e in LEVELS),
                    help="max_error_rel of the tessellated cases, comma-separated "
                         "(default %(default)s)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--model", help=argparse.SUPPRESS)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.res = tuple(int(x) for x in args.resolution.split("x"))
    take_the_drjit_route()   # the exact case (its kernel arrays are measured)
    if args.child:
        return child(args)

    import drjit as dr
    import mitsuba as mi

    w, h = args.res
    print(f"variant {args.variant}, {w}x{h}, {args.spp} spp, max_depth {args.max_depth}, hot "
          f"render = best of {args.repeat} after a warm-up, one process per case; "
          f"{os.cpu_count()} cores; drjit {dr.__version__}, mitsuba {mi.__version__}")
    for model in args.models.split(","):
        print(f"\n## {model}\n")
        print("| mode | max_error (of diagonal) | triangles | segments per patch edge | "
              "error bound (of diagonal) | object arrays (MiB) | peak RSS (MiB) | load (s) | "
              "first render (s) | hot render (s) | image mean |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        rows = [("none", "no object, path"), ("exact", "exact, spherepatch_path")] + \
            [(f"{float(e):g}", "tessellated, path") for e in args.levels.split(",")]
        for case, label in rows:
            r = run_case(args, model, case)
            if case in ("none", "exact"):
                err = tri = lev = bound = "-"
                if case == "exact":
                    tri = f"{r['patches']} patches"
            else:
                diag = r["max_error"] / float(case)
                err, tri = case, str(r["triangles"])
                lev = f"{r['levels'][0]} to {r['levels'][1]}"
                bound = f"{r['error_bound'] / diag:.3g}"
            mib = f"{r['bytes'] / 2 ** 20:.2f}" if "bytes" in r else "-"
            print(f"| {label} | {err} | {tri} | {lev} | {bound} | {mib} | {r['peak_mib']:.0f} | "
                  f"{r['load_s']:.2f} | {r['first_s']:.2f} | {r['render_s']:.3f} | "
                  f"{r['mean']:.4f} |", flush=True)


if __name__ == "__main__":
    main()
