"""Render cost of the smooth surface against what users would render instead.

The same scene (spot on a floor, an area light, a sky; rough plastic; equal spp, max_depth
and resolution), rendered in one process with:

1. spot as a ``spherepatch`` through ``spherepatch_path`` (the smooth surface, traced directly);
2. spot's 8-segment tessellation of that surface (64 x the triangles, vertex normals) as a
   native Mitsuba mesh through Mitsuba's ``path``;
3. the control mesh (vertex normals) through Mitsuba's ``path``.

Times are the best of --repeat renders after a warm-up; the first render's time (JIT
compilation and preprocessing included: the run has a preprocessing cache of its own, empty
at its start, unless SPHERE_PATCH_CACHE names one) is reported separately, and so is a second process's time from its
start to its image (the preprocessing cache and Dr.Jit's kernel cache on disk, filled by this
one), beside Mitsuba's own load and render of the tessellation from a PLY file. Not a test: run it by hand.
The smooth shapes take the Dr.Jit route (:func:`take_the_drjit_route`; SPHERE_PATCH_NATIVE=1
measures the native shape instead, as scripts/bench_native.py does on the corpus).

    .venv/bin/python scripts/bench_render.py [--spp 16] [--resolution 320x240] [--smooth-method] [--second-only]

Prints Markdown tables and the time ratios on stdout (docs/bench/bench_render.txt holds the
default run's); writes nothing else. A quick run: ``--spp 1 --resolution 16x12 --repeat 1``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPOT = os.path.join(ROOT, "scenes", "meshes", "spot.obj")


def take_the_drjit_route():
    """Make the exact-mode ``spherepatch`` shapes of this process and of its children take
    the Dr.Jit route (the walk of the ``spherepatch_*`` integrators), which the benchmarks
    built on this scene measure, unless ``SPHERE_PATCH_NATIVE`` is set already: on the CPU
    variants they would otherwise be native shapes (``scripts/bench_native.py`` measures
    those)."""
    os.environ.setdefault("SPHERE_PATCH_NATIVE", "0")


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
    from sphere_patch.surface.geometry import mitsuba_mesh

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
    """A second process: import, load and first render of the smooth scene (its parent has
    filled the preprocessing cache and Dr.Jit's kernel cache), or with ``--child-ply`` of the
    scene holding that PLY mesh under Mitsuba's ``path`` (Mitsuba's own load and render).
    Prints the three phases' times."""
    t0 = time.perf_counter()
    import mitsuba as mi

    if not args.child_ply:
        import sphere_patch  # noqa: F401  (registers the plugins)
    mi.set_variant(args.variant)
    t1 = time.perf_counter()
    w, h = args.res
    if args.child_ply:
        obj, integrator = {"type": "ply", "filename": args.child_ply, "bsdf": BSDF}, "path"
    else:
        obj = {"type": "spherepatch", "filename": SPOT, "to_world": placement(mi), "bsdf": BSDF}
        integrator = "spherepatch_path"
    scene = mi.load_dict(scene_dict(mi, obj, integrator, w, h, args.max_depth))
    t2 = time.perf_counter()
    np.array(mi.render(scene, spp=args.spp, seed=0))
    t3 = time.perf_counter()
    print(f"CHILD {t1 - t0:.3f} {t2 - t1:.3f} {t3 - t2:.3f}")


def second_process(args, ply=None):
    """Wall time of a :func:`child` process from its start to its image, and its phases."""
    cmd = [sys.executable, __file__, "--child", "--spp", str(args.spp), "--resolution",
           args.resolution, "--max-depth", str(args.max_depth), "--variant", args.variant]
    r0, t0 = child_cpu(), time.perf_counter()
    out = subprocess.run(cmd + (["--child-ply", ply] if ply else []), capture_output=True,
                         text=True)
    total, cpu = time.perf_counter() - t0, child_cpu() - r0
    line = [l for l in out.stdout.splitlines() if l.startswith("CHILD ")]
    if not line:
        return None
    return (total, *map(float, line[0].split()[1:]), cpu)


def child_cpu():
    """CPU seconds (user + system) of the waited-for children so far: a child's share of
    the cores, which a loaded machine stretches less than its wall time."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--smooth-method", action="store_true",
                    help="also render the surface of method=\"smooth\" (same scene)")
    ap.add_argument("--second-only", action="store_true",
                    help="only the second-process figures (no hot renders)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-ply", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.res = tuple(int(x) for x in args.resolution.split("x"))
    take_the_drjit_route()
    if args.child:
        return child(args)
    # A preprocessing cache of this run's own (unless one is named): the shared default is
    # trimmed, least recently used first, by whatever else runs, which could evict the entries
    # between the processes timed here. Dr.Jit's kernel cache (~/.drjit) is not trimmed.
    own = "SPHERE_PATCH_CACHE" not in os.environ
    if own:
        os.environ["SPHERE_PATCH_CACHE"] = tempfile.mkdtemp(prefix="bench_render_cache_")
    try:
        run(args)
    finally:
        if own:
            import shutil

            shutil.rmtree(os.environ.pop("SPHERE_PATCH_CACHE"), ignore_errors=True)


def run(args):
    import drjit as dr
    import mitsuba as mi

    import sphere_patch as sp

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
    if args.smooth_method:   # the tangent-continuous construction, same scene
        cases["method=smooth surface, spherepatch_path"] = (
            {"type": "spherepatch", "filename": SPOT, "to_world": T, "bsdf": BSDF,
             "method": "smooth"}, "spherepatch_path", pm.face_count)
    print(f"variant {args.variant}, {w}x{h}, {args.spp} spp, max_depth {args.max_depth}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; drjit {dr.__version__}, "
          f"mitsuba {mi.__version__}")
    if args.second_only:   # the caches filled by a child instead of the hot renders here
        second_process(args)
        return second_processes(args, T, tess)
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
    if args.smooth_method:
        r3 = times["method=smooth surface, spherepatch_path"] / times["smooth surface, spherepatch_path"]
        print(f"time ratio method=smooth / method=paper: {r3:.2f} (target <= 1.3)")
    second_processes(args, T, tess)


def second_processes(args, T, tess):
    """Time a second process of the smooth scene and one of Mitsuba's own load and render of
    the tessellation ``tess`` (placed by ``T``) from a PLY file; print the table."""
    import trimesh

    with tempfile.TemporaryDirectory() as tmp:
        ply = os.path.join(tmp, "tess8.ply")
        M = np.array(T.matrix, dtype=np.float64).reshape(4, 4)
        n = np.asarray(tess.vertex_normals) @ np.linalg.inv(M[:3, :3])
        trimesh.Trimesh(np.asarray(tess.vertices) @ M[:3, :3].T + M[:3, 3], np.asarray(tess.faces),
                        vertex_normals=n / np.linalg.norm(n, axis=1, keepdims=True),
                        process=False).export(ply)
        second_process(args, ply)   # (its kernels into Dr.Jit's cache, as the smooth ones are)
        runs = {"smooth surface, spherepatch_path": second_process(args),
                "8-segment tessellation (PLY), path": second_process(args, ply)}
    print("\nsecond process, from its start to its image (s; the preprocessing and kernel caches "
          "filled by this one):")
    print("| scene | total | import | load | first render | CPU time (user + system) |")
    print("|---|---|---|---|---|---|")
    for name, run in runs.items():
        if run is not None:
            print(f"| {name} | {run[0]:.2f} | {run[1]:.2f} | {run[2]:.2f} | {run[3]:.2f} | "
                  f"{run[4]:.2f} |")
    if None not in runs.values():
        a, b = runs["smooth surface, spherepatch_path"], runs["8-segment tessellation (PLY), path"]
        print(f"second process, smooth - Mitsuba on the tessellation: {a[0] - b[0]:.2f} s wall, "
              f"{a[4] - b[4]:.2f} s CPU (target <= 2 s)")


if __name__ == "__main__":
    main()
