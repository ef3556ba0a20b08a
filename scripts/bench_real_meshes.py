"""Real meshes at the defaults: where the paper's surface tears, what that costs, and what the
defaults (the tear repair, ``sphere_patch.trace.tears``) make of it, per corpus mesh (``data/corpus``).

Per mesh, loaded as a user would (file normals, else Gouraud; every option at its default):

================ ==========================================================================
``torn``         patches of the paper's surface that fold over themselves or jump
                 (``mend_tears=False``: the paper's construction unchanged)
``cand paper``   the expected number of bounding prisms a random line through the mesh's box
                 meets, on the paper's surface: the sum of the prisms' box areas over the
                 mesh box's (Cauchy's formula); a torn patch's prisms reach far outside it
``cand``         the same at the defaults (the tears mended)
``tess``         seconds to load ``mode="tessellated"`` at ``max_error_rel`` 1e-4, or REFUSED
``drjit kr/s``   ``PatchMesh.intersect`` (the Dr.Jit kernel, float64), 2^15 random rays
                 through the mesh's box, hot (best of --repeat + 1 after a first call),
                 krays/s
``capped``       of those rays, the ones whose walk reached its step budget
                 (``sphere_patch.trace.intersect.MAX_STEPS``), reported, never silent misses
``native Mr/s``  ``scene.ray_intersect`` of the native shape, 2^16 such rays, hot, Mrays/s
``render/t8``    hot render of the native shape under ``path`` over the same scene with the
                 mesh's 8-segment tessellation (``floor`` setup of ``bench_corpus.py``)
``first native`` a fresh process with empty caches (preprocessing cache and Dr.Jit's kernel
                 cache, a new ``HOME``): from its start to its first image of that scene
``first drjit``  the same for the first ``PatchMesh.intersect`` of 2^15 rays
================ ==========================================================================

then the issue's targets over the corpus: the worst and the median of each, and whether it
holds. Not a test (minutes per mesh on a 2-core machine); a short run:

    .venv/bin/python scripts/bench_real_meshes.py --meshes suzanne.obj,cow.obj --spp 2

Output goes to stdout and to ``--output`` (default ``docs/bench/bench_real_meshes.txt``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
from bench_corpus import corpus_meshes, scene_dict  # noqa: E402
from bench_native import BSDF, hot, numpy_rays, rays  # noqa: E402

#: meshes up to this many faces are held to the first-call target
FIRST_CALL_FACES = 20_000
DRJIT_RAYS = 1 << 15
NATIVE_RAYS = 1 << 16


def box_area(lo, hi):
    import numpy as np

    e = np.maximum(np.asarray(hi) - np.asarray(lo), 0.0)
    return 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 0] * e[..., 2])


def expected_candidates(pm):
    """Mean number of prism boxes a uniformly random line through the mesh's box crosses:
    by Cauchy's formula, the sum of their surface areas over the box's (boxes inside it)."""
    from sphere_patch.trace.hulls import build_hulls

    hulls = build_hulls(pm)
    areas = box_area(hulls.corners.min(axis=1), hulls.corners.max(axis=1))
    return float(areas.sum() / box_area(pm.vertices.min(axis=0), pm.vertices.max(axis=0)))


def bench_mesh(args, path, work):
    import drjit as dr
    import mitsuba as mi

    import sphere_patch as sp
    from sphere_patch.trace.tears import torn_patches

    row = {"mesh": os.path.basename(path)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        paper = sp.PatchMesh.load(path, mend_tears=False)
        pm = sp.PatchMesh.load(path)
    row["faces"] = int(pm.face_count)
    row["torn"] = int(torn_patches(paper).sum())
    row["cand paper"] = expected_candidates(paper)
    row["cand"] = expected_candidates(pm)
    spherepatch = {"type": "spherepatch", "filename": path, "bsdf": BSDF}
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.MeshWarning)
            mi.load_dict({"type": "scene", "s": dict(spherepatch, mode="tessellated",
                                                     max_error_rel=1e-4)})
        row["tess"] = time.perf_counter() - t0
    except Exception as exc:   # the refusal is the finding: say which and why
        row["tess"] = "REFUSED"
        row["tess error"] = f"{type(exc).__name__}: {exc}"[-240:]
    o, d = numpy_rays(pm.vertices, DRJIT_RAYS)
    pm.intersect(o, d)   # (its second call still compiles kernels the first did not need)
    best = float("inf")
    for _ in range(args.repeat + 1):
        t0 = time.perf_counter()
        hit = pm.intersect(o, d)
        best = min(best, time.perf_counter() - t0)
    row["drjit kr/s"] = DRJIT_RAYS / best / 1e3
    row["capped"] = int(hit.capped.sum())
    width, height = map(int, args.resolution.split("x"))
    tess8 = os.path.join(work, row["mesh"] + ".tess8.ply")
    pm.tessellate(8).export(tess8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        native = mi.load_dict(scene_dict(mi, spherepatch, "path", pm.vertices, "floor",
                                         width, height, args.max_depth))
    t8 = mi.load_dict(scene_dict(mi, {"type": "ply", "filename": tess8, "bsdf": BSDF}, "path",
                                 pm.vertices, "floor", width, height, args.max_depth))
    r = rays(mi, pm.vertices, NATIVE_RAYS)
    row["native Mr/s"] = NATIVE_RAYS / hot(lambda: dr.eval(native.ray_intersect_preliminary(r).t),
                                           args.repeat) / 1e6
    row["render/t8"] = (hot(lambda: mi.render(native, spp=args.spp), args.repeat) /
                        hot(lambda: mi.render(t8, spp=args.spp), args.repeat))
    if not args.no_children:
        for what in ("native", "drjit"):
            row[f"first {what}"] = first_call(args, path, what)
    return row


def first_call(args, path, what):
    """Seconds from a fresh process's start to its first image (``native``) or its first
    ``PatchMesh.intersect`` (``drjit``), with empty caches: a first-time user."""
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home, SPHERE_PATCH_CACHE=os.path.join(home, "cache"))
        out = subprocess.run([sys.executable, __file__, "--child", what, "--child-mesh", path,
                              "--spp", str(args.spp), "--resolution", args.resolution],
                             capture_output=True, text=True, timeout=args.timeout, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"child {what} failed: {out.stderr[-400:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def child(args):
    start = time.perf_counter()
    warnings.simplefilter("ignore")
    import mitsuba as mi
    import numpy as np

    import sphere_patch as sp
    from sphere_patch.mesh.prepare import read_mesh_file

    mi.set_variant("llvm_ad_rgb")
    if args.child == "drjit":
        pm = sp.PatchMesh.load(args.child_mesh)
        pm.intersect(*numpy_rays(pm.vertices, DRJIT_RAYS))
    else:
        width, height = map(int, args.resolution.split("x"))
        v = read_mesh_file(args.child_mesh)[0]
        obj = {"type": "spherepatch", "filename": args.child_mesh, "bsdf": BSDF}
        scene = mi.load_dict(scene_dict(mi, obj, "path", np.asarray(v, np.float64), "floor",
                                        width, height, args.max_depth))
        np.array(mi.render(scene, spp=args.spp))
    print(json.dumps({"seconds": time.perf_counter() - start}))


COLUMNS = ("torn", "cand paper", "cand", "tess", "drjit kr/s", "capped", "native Mr/s", "render/t8",
           "first native", "first drjit")


def report(rows, log):
    import numpy as np

    def cell(v):
        if isinstance(v, str):
            return f"{v:>13}"
        if isinstance(v, int):
            return f"{v:>13d}"
        return f"{v:>13.3g}"

    log(f"{'mesh':<22}{'faces':>7}" + "".join(f"{c:>13}" for c in COLUMNS))
    for r in rows:
        log(f"{r['mesh']:<22}{r['faces']:>7}" + "".join(cell(r.get(c, "-")) for c in COLUMNS))
    for r in rows:
        if "tess error" in r:
            log(f"{r['mesh']}: tessellated mode refused: {r['tess error']}")
    log("")

    def spread(key, low_is_bad):
        x = np.array([r[key] for r in rows if isinstance(r.get(key), float)])
        worst = x.min() if low_is_bad else x.max()
        med = float(np.median(x))
        return worst, med, (med / worst if low_is_bad else worst / med)

    refused = [r["mesh"] for r in rows if r.get("tess") == "REFUSED"]
    log(f"tessellated mode at max_error_rel 1e-4 loads at the defaults: "
        f"{len(rows) - len(refused)} of {len(rows)} meshes"
        + (f" (refused: {', '.join(refused)})" if refused else "") +
        f" -> {'met' if not refused else 'MISSED'}")
    for key, unit, scale in (("drjit kr/s", "krays/s", 1.0), ("native Mr/s", "krays/s", 1e3)):
        worst, med, ratio = spread(key, True)
        log(f"{key[:-5]} per ray: slowest mesh {worst * scale:.0f} {unit}, median "
            f"{med * scale:.0f}; median / slowest {ratio:.2f} (target <= 3: "
            f"{'met' if ratio <= 3 else 'MISSED'}); >= 300 krays/s on every mesh: "
            f"{'met' if worst * scale >= 300 else 'MISSED'}")
    capped = sum(r.get("capped", 0) for r in rows)
    log(f"rays of the Dr.Jit walk that reached its step budget: {capped} of "
        f"{len(rows) * DRJIT_RAYS} (" + ", ".join(f"{r['mesh']} {r['capped']}" for r in rows
                                                 if r.get("capped")) + ")")
    worst, med, ratio = spread("render/t8", False)
    log(f"native render / 8-segment tessellation: worst {worst:.2f}, median {med:.2f}; worst / "
        f"median {ratio:.2f} (target <= 3: {'met' if ratio <= 3 else 'MISSED'})")
    for what in ("native", "drjit"):
        key = f"first {what}"
        held = [r for r in rows if key in r and r["faces"] <= FIRST_CALL_FACES]
        if held:
            x = [r[key] for r in held]
            slow = [r["mesh"] for r in held if r[key] > 10.0]
            log(f"{key} (meshes up to {FIRST_CALL_FACES:,} faces): worst {max(x):.1f} s, median "
                f"{np.median(x):.1f} s; at most 10 s on every one: "
                + ("met" if not slow else f"MISSED ({', '.join(slow)})"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", default="", help="comma-separated corpus file names (default: all)")
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--resolution", default="128x96")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-children", action="store_true", help="skip the fresh processes")
    ap.add_argument("--timeout", type=float, default=900)
    ap.add_argument("--output", default=os.path.join(ROOT, "docs", "bench", "bench_real_meshes.txt"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--child-mesh", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    import mitsuba as mi

    import sphere_patch  # noqa: F401

    mi.set_variant("llvm_ad_rgb")
    meshes = corpus_meshes()
    if args.meshes:
        want = args.meshes.split(",")
        meshes = [m for m in meshes if os.path.basename(m) in want]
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
            except Exception as exc:   # a mesh that fails is reported, not skipped silently
                log(f"{os.path.basename(path)}: FAILED {type(exc).__name__}: {exc}"[:400])
    log("")
    if rows:
        report(rows, log)
    with open(args.output, "w") as f:
        f.write("\n".join(lines) + "\n")
    return 0 if len(rows) == len(meshes) else 1


if __name__ == "__main__":
    sys.exit(main())
