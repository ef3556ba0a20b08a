"""The native exact-mode shape against the tessellations, on the real-mesh corpus
(``data/corpus``), under Mitsuba's own ``path``.

Per mesh and setup (``alone``, ``floor``, ``close``: the framings of
``scripts/bench_corpus.py``), the same scene rendered in this process with the object as

=============== ================================================================
``native``      ``spherepatch`` in exact mode: the native shape (sphere_patch/native)
``tess 1e-4``   ``spherepatch`` with ``mode="tessellated"``, ``max_error_rel`` 1e-4
``tess 8``      its 8-segment tessellation (64 triangles a patch) as a Mitsuba mesh
``drjit``       (``--drjit``) the Dr.Jit route: ``spherepatch_path`` with
                ``SPHERE_PATCH_NATIVE=0`` (its own integrator and walk)
=============== ================================================================

hot render time = best of ``--repeat`` after a warm-up at the same spp; and per mesh the cost
of one ``scene.ray_intersect`` of 2^18 random rays through the mesh's box (hot), in Mrays/s.
Then per mesh, in fresh processes (``--children``): the time from the process's start to
its first rendered image and its peak resident memory, for ``native`` and ``tess 1e-4``
(both with the preprocessing cache filled by a first process: a second process).
Ratios are native / other; the summary gives the median and the worst over the meshes.

    .venv/bin/python scripts/bench_native.py                      # the whole corpus
    .venv/bin/python scripts/bench_native.py --meshes avocado.obj --spp 4 --resolution 64x48

Output goes to stdout and to ``--output`` (default ``docs/bench/bench_native.txt``): one JSON
line per mesh, then the tables. A quick run: ``--meshes cuboid.obj --setups alone --spp 1
--resolution 16x12 --repeat 1 --output /tmp/bench_native.txt``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
from bench_corpus import SETUPS, corpus_meshes, peak_rss_mb, scene_dict  # noqa: E402

BSDF = {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": [0.6, 0.5, 0.4]}}
METHODS = ("native", "tess 1e-4", "tess 8")


def objects(mi, path, tess8_path):
    spherepatch = {"type": "spherepatch", "filename": path, "bsdf": BSDF}
    return {"native": spherepatch,
            "tess 1e-4": dict(spherepatch, mode="tessellated", max_error_rel=1e-4),
            "tess 8": {"type": "ply", "filename": tess8_path, "bsdf": BSDF},
            "drjit": spherepatch}


def hot(fn, repeat):
    import drjit as dr

    fn()
    dr.sync_thread()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        dr.sync_thread()
        best = min(best, time.perf_counter() - t0)
    return best


def numpy_rays(vertices, n, seed=0):
    """``n`` random rays (origins, unit directions; float64 NumPy) from a sphere of the mesh
    box's diagonal around its centre, aimed at uniform points of the box."""
    import numpy as np

    rng = np.random.default_rng(seed)
    lo, hi = vertices.min(0), vertices.max(0)
    c, diag = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    o = rng.normal(size=(n, 3))
    o = c + diag * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = c + rng.uniform(-0.5, 0.5, size=(n, 3)) * (hi - lo) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def rays(mi, vertices, n, seed=0):
    """:func:`numpy_rays` as a float32 ``mi.Ray3f``."""
    import numpy as np

    o, d = numpy_rays(vertices, n, seed)
    return mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))


def bench_mesh(args, path, work):
    import drjit as dr
    import mitsuba as mi

    import sphere_patch as sp

    pm = sp.PatchMesh.load(path)
    tess8 = os.path.join(work, os.path.basename(path) + ".tess8.ply")
    pm.tessellate(8).export(tess8)
    width, height = map(int, args.resolution.split("x"))
    objs = objects(mi, path, tess8)
    methods = list(METHODS) + (["drjit"] if args.drjit else [])
    row = {"mesh": os.path.basename(path), "faces": int(pm.face_count)}
    for method in methods:
        os.environ["SPHERE_PATCH_NATIVE"] = "0" if method == "drjit" else "1"
        integrator = "spherepatch_path" if method == "drjit" else "path"
        t0 = time.perf_counter()
        try:
            scenes = {s: mi.load_dict(scene_dict(mi, objs[method], integrator, pm.vertices, s,
                                                 width, height, args.max_depth))
                      for s in args.setups.split(",")}
        except Exception as exc:    # the tessellated mode refuses some meshes: say which
            row[f"{method} error"] = f"{type(exc).__name__}: {exc}"[-300:]
            continue
        row[f"{method} load"] = time.perf_counter() - t0
        for setup, scene in scenes.items():
            row[f"{method} {setup}"] = hot(lambda: mi.render(scene, spp=args.spp), args.repeat)
        scene = scenes[next(iter(scenes))]
        if method != "drjit":
            r = rays(mi, pm.vertices, 1 << 18)
            t = hot(lambda: dr.eval(scene.ray_intersect_preliminary(r).t), args.repeat)
            row[f"{method} Mrays/s"] = (1 << 18) / t / 1e6
    os.environ.pop("SPHERE_PATCH_NATIVE", None)
    if args.children:
        for method in ("native", "tess 1e-4"):
            if f"{method} error" in row:
                continue
            for k in range(2):      # the first fills the preprocessing cache; report the second
                out = subprocess.run([sys.executable, __file__, "--child", method, "--child-mesh",
                                      path, "--spp", str(args.spp), "--resolution",
                                      args.resolution], capture_output=True, text=True,
                                     timeout=args.timeout)
            child = json.loads(out.stdout.strip().splitlines()[-1])
            row[f"{method} first image"] = child["first_image"]
            row[f"{method} peak MB"] = child["peak_mb"]
    return row


def child(args):
    start = time.perf_counter()
    import mitsuba as mi
    import numpy as np

    import sphere_patch as sp  # noqa: F401

    mi.set_variant("llvm_ad_rgb")
    width, height = map(int, args.resolution.split("x"))
    from sphere_patch.mesh import prepare as _mesh

    v = _mesh.read_mesh_file(args.child_mesh)[0]
    obj = objects(mi, args.child_mesh, None)[args.child]
    scene = mi.load_dict(scene_dict(mi, obj, "path", np.asarray(v), "floor", width, height, 6))
    np.array(mi.render(scene, spp=args.spp))
    print(json.dumps({"first_image": time.perf_counter() - start, "peak_mb": peak_rss_mb()}))


def report(rows, args, log):
    import numpy as np

    setups = args.setups.split(",")
    log(f"{'mesh':<22}{'faces':>7}" + "".join(f"{s + ' /1e-4':>14}{s + ' /tess8':>14}" for s in setups)
        + f"{'rays /1e-4':>12}{'native Mr/s':>12}")
    def q(r, a, b):
        return r[a] / r[b] if a in r and b in r else float("nan")

    for r in rows:
        cells = "".join(f"{q(r, f'native {s}', f'tess 1e-4 {s}'):>14.2f}"
                        f"{q(r, f'native {s}', f'tess 8 {s}'):>14.2f}" for s in setups)
        log(f"{r['mesh']:<22}{r['faces']:>7}{cells}"
            f"{q(r, 'tess 1e-4 Mrays/s', 'native Mrays/s'):>12.2f}{r['native Mrays/s']:>12.3f}")
    for r in rows:
        if "tess 1e-4 error" in r:
            log(f"{r['mesh']}: tess 1e-4 refused ({r['tess 1e-4 error'][-160:]})")
    log("")
    for label, key in (("render native / tess 1e-4", "tess 1e-4"), ("render native / tess 8", "tess 8")):
        ratios = [q(r, f"native {s}", f"{key} {s}") for r in rows for s in setups]
        ratios = [x for x in ratios if np.isfinite(x)]
        log(f"{label}: median {np.median(ratios):.2f}, worst {max(ratios):.2f} "
            f"({len(ratios)} mesh-setups)")
    per_ray = [1 / r["native Mrays/s"] for r in rows]
    log(f"native per-ray cost, slowest / fastest mesh: {max(per_ray) / min(per_ray):.2f}; "
        f"Mrays/s min {min(1 / x for x in per_ray):.3f}, median {np.median([1 / x for x in per_ray]):.3f}")
    if args.drjit:
        ratios = [r[f"drjit {s}"] / r[f"tess 1e-4 {s}"] for r in rows for s in setups]
        log(f"render drjit route / tess 1e-4: median {np.median(ratios):.2f}, worst {max(ratios):.2f}")
    if args.children:
        for key in ("first image", "peak MB"):
            log(f"{key} (native vs tess 1e-4): " + ", ".join(
                f"{r['mesh']} {r.get(f'native {key}', float('nan')):.2f} vs "
                f"{r.get(f'tess 1e-4 {key}', float('nan')):.2f}" for r in rows))


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", default="", help="comma-separated corpus file names (default: all)")
    ap.add_argument("--setups", default=",".join(SETUPS))
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--drjit", action="store_true", help="also the Dr.Jit route")
    ap.add_argument("--children", action="store_true", help="fresh processes: first image, memory")
    ap.add_argument("--timeout", type=float, default=900)
    ap.add_argument("--output", default=os.path.join(ROOT, "docs", "bench", "bench_native.txt"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--child-mesh", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    import tempfile

    import mitsuba as mi

    import sphere_patch  # noqa: F401

    mi.set_variant("llvm_ad_rgb")
    meshes = corpus_meshes()
    if args.meshes:
        meshes = [m for m in meshes if os.path.basename(m) in args.meshes.split(",")]
    lines = [f"$ {' '.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])}"]

    def log(text):
        print(text, flush=True)
        lines.append(text)

    rows = []
    with tempfile.TemporaryDirectory() as work:
        for path in meshes:
            try:
                rows.append(bench_mesh(args, path, work))
                log(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                for k, v in rows[-1].items()}))
            except Exception as exc:    # a mesh that fails is reported, not skipped silently
                log(f"{os.path.basename(path)}: FAILED {type(exc).__name__}: {exc}"[:400])
    log("")
    report(rows, args, log)
    with open(args.output, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
