"""The cost of one ``mi.render`` call that does not scale with the rays, taken apart (issue 19).

The scene of ``scripts/bench_render.py`` (spot on a floor, an area light, a sky; rough plastic,
max_depth 6), in one process, three cases:

============  ===================================================================
``smooth``    spot as a ``spherepatch`` through ``spherepatch_path`` (the walk)
``tess-ours`` its 8-segment tessellation, a native mesh, through ``spherepatch_path``
              (our integrator in Python, Embree's intersection: no walk)
``path``      the same tessellation through Mitsuba's ``path`` (C++)
============  ===================================================================

1. **Line fit.** Per case, the hot render time (best of --repeat after a warm-up at the same
   size) at several sizes n = pixels x spp, and the least-squares line t = a + b n: the
   intercept a is the fixed cost of a call, the slope b the cost per sample.
2. **The fixed cost split**, at the smallest size (16x12 pixels, 1 spp), per case:
   ``kernels``: what Dr.Jit's kernel history (``JitFlag.KernelHistory``) reports for one hot
   call: launches, by type, the largest kernel's operations, and its time in code
   generation plus cache lookup (``codegen_time + backend_time``, all cache hits when hot)
   and in execution; ``python``: a cProfile of one hot call: the time inside the
   integrator's ``sample`` (Python tracing of the integrator, the query layer and the walk,
   C++ calls it makes included) and the number of loop-body recordings
   (``@dr.syntax``'s ``_loop_body`` functions called: one per loop per recording; a loop
   Dr.Jit re-records to drop unchanged state variables counts twice, and every loop nested
   in it twice again).
3. With ``--freeze``: ``dr.freeze`` around ``mi.render`` (the smooth scene's kernel tables
   passed as an input, as frozen functions require of every array they read): the time of
   its first calls and its number of recordings.

Not a test: run it by hand, on a machine as idle as can be had (read the ratios, which come
from one process, before the absolute times):

    .venv/bin/python scripts/bench_overhead.py [--repeat 3] [--freeze | --freeze-only]
                                               [--label TEXT] [--output docs/bench/bench_overhead.txt]

Output goes to stdout and, with --output, to that file (appended, the command at the top of
the section; docs/bench/bench_overhead.txt holds the runs the docs quote). A quick run:
``--repeat 1 --sizes 16x12x1,32x24x1``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

#: (width, height, spp) of the line fit: 192 to 307,200 samples
SIZES = ((16, 12, 1), (40, 30, 4), (80, 60, 4), (160, 120, 4), (160, 120, 16))


def scenes(mi, sizes_wh):
    """{case: {(w, h): scene}}: the three cases at each film size."""
    import sphere_patch as sp
    from bench_render import BSDF, SPOT, native_mesh, placement, scene_dict

    T = placement(mi)
    pm = sp.PatchMesh.load(SPOT)
    tess = pm.tessellate(8)
    args = (np.asarray(tess.vertices), np.asarray(tess.faces), np.asarray(tess.vertex_normals), T)
    out = {"smooth": {}, "tess-ours": {}, "path": {}}
    for w, h in sizes_wh:
        smooth = {"type": "spherepatch", "filename": SPOT, "to_world": T, "bsdf": BSDF}
        out["smooth"][w, h] = mi.load_dict(scene_dict(mi, smooth, "spherepatch_path", w, h, 6),
                                           parallel=False)
        for case, integrator in (("tess-ours", "spherepatch_path"), ("path", "path")):
            out[case][w, h] = mi.load_dict(
                scene_dict(mi, native_mesh(mi, *args), integrator, w, h, 6), parallel=False)
    return out


def hot_time(mi, scene, spp, repeat):
    """Best of ``repeat`` renders (s) after one warm-up render at the same size."""
    np.array(mi.render(scene, spp=spp, seed=0))
    best = np.inf
    for k in range(repeat):
        t0 = time.perf_counter()
        np.array(mi.render(scene, spp=spp, seed=k + 1))
        best = min(best, time.perf_counter() - t0)
    return best


def kernel_split(dr, mi, scene, spp):
    """One hot call under Dr.Jit's kernel history: (wall s, launches by type, the largest
    JIT kernel's operation count, its codegen + lookup ms, all launches' execution ms,
    every JIT launch a cache hit)."""
    np.array(mi.render(scene, spp=spp, seed=0))
    dr.kernel_history()                                 # (clears it)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        t0 = time.perf_counter()
        np.array(mi.render(scene, spp=spp, seed=1))
        wall = time.perf_counter() - t0
        history = dr.kernel_history()
    kinds = {}
    for e in history:
        kinds[str(e["type"]).split(".")[-1]] = kinds.get(str(e["type"]).split(".")[-1], 0) + 1
    jit = [e for e in history if str(e["type"]).endswith("JIT")]
    big = max(jit, key=lambda e: e.get("operation_count", 0))
    codegen = sum(e.get("codegen_time", 0.0) + e.get("backend_time", 0.0) for e in jit)
    execution = sum(e.get("execution_time", 0.0) for e in history)
    hits = all(e.get("cache_hit", False) for e in jit)
    return wall, kinds, big.get("operation_count", 0), codegen, execution, hits


def python_split(mi, scene, spp):
    """One hot call under cProfile: (seconds inside the integrator's ``sample``, loop-body
    recordings in sphere_patch's code, Python function calls)."""
    import sphere_patch

    package = os.path.dirname(sphere_patch.__file__)
    np.array(mi.render(scene, spp=spp, seed=0))
    prof = cProfile.Profile()
    prof.enable()
    np.array(mi.render(scene, spp=spp, seed=1))
    prof.disable()
    stats = pstats.Stats(prof, stream=io.StringIO())
    sample = 0.0
    bodies = calls = 0
    for (path, _, name), (cc, nc, tt, ct, callers) in stats.stats.items():
        calls += nc
        if not path.startswith(package):
            continue
        if name == "_loop_body":
            bodies += nc
        if name == "sample" and path.endswith(("integrator.py", "volpath.py")):
            sample = max(sample, ct)
    return sample, bodies, calls


def freeze_run(dr, mi, scene, spp, calls=6):
    """``dr.freeze`` of ``mi.render`` with the smooth scene's geometry as an input: the
    seconds of each of ``calls`` frozen calls in a row (seeds 1, 2, ... as ``mi.UInt32``:
    an opaque input, not a Python int, which would be a new key each call), its recordings,
    then the largest difference from the unfrozen images of the same seeds."""
    integrator = scene.integrator()
    geometry = integrator.smooth(scene).geometry
    # (the integrator's cache holds the scene: a cycle that Dr.Jit's traversal of the scene
    # for the frozen function's inputs would follow forever)
    cache = integrator._geometry
    integrator._geometry = _Opaque(cache)
    try:
        frozen = dr.freeze(lambda scene, geometry, seed: mi.render(scene, spp=spp, seed=seed))
        times, images = [], []
        for k in range(calls):
            t0 = time.perf_counter()
            images.append(np.array(frozen(scene, geometry, mi.UInt32(k + 1))))
            times.append(time.perf_counter() - t0)
        diff = max(float(np.abs(img - np.array(mi.render(scene, spp=spp, seed=k + 1))).max())
                   for k, img in enumerate(images))
        return times, frozen.n_recordings, diff
    finally:
        integrator._geometry = cache


class _Opaque:
    """The integrator's geometry cache as :func:`sphere_patch.mitsuba.query.smooth_scene` uses it
    (``get``, item assignment), hidden from Dr.Jit's traversal: a plain object, which it
    does not look into, unlike a dict."""

    def __init__(self, cache):
        self._cache = cache

    def get(self, key):
        return self._cache.get(key)

    def __setitem__(self, key, value):
        self._cache[key] = value


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--freeze", action="store_true", help="also time dr.freeze(mi.render)")
    ap.add_argument("--freeze-only", action="store_true", help="only that (section 3)")
    ap.add_argument("--label", default="", help="a line saying what tree was measured")
    ap.add_argument("--output", help="append the report to this file")
    ap.add_argument("--sizes", default=",".join("x".join(map(str, s)) for s in SIZES),
                    help="WxHxSPP of the line fit, comma-separated, the smallest first "
                         "(default %(default)s)")
    args = ap.parse_args()
    from bench_render import take_the_drjit_route

    take_the_drjit_route()
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    import sphere_patch

    lines = []

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    say(f"$ .venv/bin/python scripts/bench_overhead.py {' '.join(sys.argv[1:])}")
    if args.label:
        say(args.label)
    say(f"variant {args.variant}, package {os.path.dirname(sphere_patch.__file__)}, "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start; "
        f"drjit {dr.__version__}, mitsuba {mi.__version__}")
    sizes = tuple(tuple(int(x) for x in size.split("x")) for size in args.sizes.split(","))
    if len(sizes) < 2 or any(len(size) != 3 for size in sizes):
        raise SystemExit("--sizes: at least two WxHxSPP, comma-separated")
    all_scenes = scenes(mi, sorted({(w, h) for w, h, _ in sizes}))
    if not args.freeze_only:
        sections(args, dr, mi, all_scenes, sizes, say)
    if args.freeze or args.freeze_only:
        say("\n3. dr.freeze(mi.render), the smooth scene's geometry an input: 6 calls in a row "
            "(s), recordings, largest difference from the unfrozen images of the same seeds")
        for w, h, spp in (sizes[0], sizes[-1]):
            scene = all_scenes["smooth"][w, h]
            times, recordings, diff = freeze_run(dr, mi, scene, spp)
            plain = hot_time(mi, scene, spp, args.repeat)
            say(f"{w}x{h}x{spp}: frozen " + ", ".join(f"{x:.4f}" for x in times)
                + f"; {recordings} recordings; unfrozen hot {plain:.4f}; max |diff| {diff:.2e}")
    say(f"(load average {os.getloadavg()[0]:.1f} at the end)")
    if args.output:
        with open(args.output, "a") as f:
            f.write("\n".join(lines) + "\n\n")


def sections(args, dr, mi, all_scenes, sizes, say):
    """Sections 1 (the line fit over ``sizes``, (w, h, spp) triples) and 2 (one hot call at
    the first size taken apart)."""
    say("\n1. hot render time (s, best of %d after a warm-up) against n = pixels x spp; "
        "line fit t = a + b n" % args.repeat)
    say("| case | " + " | ".join(f"{w}x{h}x{s}" for w, h, s in sizes)
        + " | a: fixed (s) | b: per sample (us) |")
    say("|---|" + "---:|" * (len(sizes) + 2))
    fits = {}
    for case, by_size in all_scenes.items():
        n = np.array([w * h * s for w, h, s in sizes], dtype=np.float64)
        t = np.array([hot_time(mi, by_size[w, h], s, args.repeat) for w, h, s in sizes])
        b, a = np.polyfit(n, t, 1)
        fits[case] = (a, b)
        say(f"| {case} | " + " | ".join(f"{x:.4f}" for x in t) + f" | {a:.4f} | {b * 1e6:.3f} |")
    a_s, b_s = fits["smooth"]
    a_p, b_p = fits["path"]
    say(f"smooth / path: fixed cost {a_s / a_p:.1f}x, per sample {b_s / b_p:.2f}x; "
        f"tess-ours / path: fixed {fits['tess-ours'][0] / a_p:.1f}x, per sample "
        f"{fits['tess-ours'][1] / b_p:.2f}x")

    w, h, spp = sizes[0]
    say(f"\n2. one hot call at {w}x{h}, {spp} spp, taken apart")
    say("| case | wall (s) | launches (by type) | largest kernel: ops | codegen + cache "
        "lookup (ms) | execution, all launches (ms) | cache hits | in sample(): Python "
        "tracing (s) | loop-body recordings | Python calls |")
    say("|---|---:|---|---:|---:|---:|---|---:|---:|---:|")
    for case, by_size in all_scenes.items():
        scene = by_size[w, h]
        wall, kinds, ops, codegen, execution, hits = kernel_split(dr, mi, scene, spp)
        sample, bodies, calls = python_split(mi, scene, spp)
        kinds_s = ", ".join(f"{v} {k}" for k, v in sorted(kinds.items()))
        say(f"| {case} | {wall:.4f} | {sum(kinds.values())}: {kinds_s} | {ops} | {codegen:.1f} | "
            f"{execution:.1f} | {'all' if hits else 'NOT all'} | "
            f"{sample:.4f} | {bodies} | {calls} |")
    say("(path's sample() is C++: no Python time, no recordings of ours)")


if __name__ == "__main__":
    main()
