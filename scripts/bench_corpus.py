"""Render cost of the smooth surface on the real-mesh corpus (``data/corpus``, issue 19).

Per mesh, in three setups, each framed from the mesh's bounding box:

=========== ====================================================================
``alone``   the object alone under a constant environment
``floor``   the object resting on a floor (the plane z = its lowest z), an area
            light above, a dim sky
``close``   the floor setup seen from close by: the camera a quarter of the
            bounding-box diagonal in front of the surface point nearest to it
=========== ====================================================================

the same scene (rough plastic, equal spp, max_depth and resolution) rendered in this process
with three methods: the mesh as a ``spherepatch`` through ``spherepatch_path`` (the smooth
surface), its 8-segment tessellation (64 triangles per patch, the surface's normals) and the
control mesh (its vertex normals) as native meshes through Mitsuba's ``path``; and, a part
swapped out, the tessellation through ``spherepatch_path`` ("tess-ours": our integrator on a
scene without smooth shapes, which renders as ``path`` does), which splits the smooth
surface's extra time into the walk's and the integrator's shares (the smooth shapes take
the Dr.Jit route, ``bench_render.take_the_drjit_route``). Hot render =
best of --repeat renders after a warm-up, the three methods of a setup one after another.

Per mesh, in fresh processes (the ``floor`` setup; each prints its phases and its peak
resident memory, :func:`peak_rss_mb`):

- ``smooth cold``: a new ``HOME`` (so an empty Dr.Jit kernel cache, ``~/.drjit``) and an
  empty preprocessing cache (:mod:`sphere_patch.cache`): what a first-time user waits for;
  its load (mesh reading and prisms) plus the integrator's scene geometry (kernel arrays,
  walk analysis, the prisms' Embree scene) is the preprocessing time;
- ``smooth warm``: the same again, now with both caches filled (a second process);
- ``smooth new mesh``: an empty preprocessing cache, but a ``HOME`` shared by the meshes
  (its Dr.Jit kernel cache filled by the meshes before, and by a first render of this mesh
  where it is the first): a user's first render of a mesh new to them, on a machine that
  has rendered others (the walk's kernel does not depend on the mesh);
- ``native tess``, ``native control``: Mitsuba's ``path`` loading the tessellation and the
  control mesh from PLY files (written here beforehand) and rendering once, kernel cache
  warm (Mitsuba's own load-and-render time).

"total" is the wall time of the whole child process (interpreter, imports, load, render),
measured here, "CPU" its user + system time (what a loaded machine stretches less). Then per quantity min / median / max over the meshes, and the issue's
targets. Not a test: run it by hand. The default is the full measurement (every corpus
mesh, all setups, 160x120, 16 spp); a short run:

    .venv/bin/python scripts/bench_corpus.py --meshes blub,drop --spp 4 --resolution 64x48

Output goes to stdout and to --output (default ``docs/bench/bench_corpus.txt``, with the
command at its top). A quick run: ``--meshes cuboid --setups alone --spp 1 --resolution 16x12
--repeat 1 --no-children --output /tmp/bench_corpus.txt``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "data", "corpus")
SETUPS = ("alone", "floor", "close")
#: the setup the fresh processes render
CHILD_SETUP = "floor"
#: meshes up to this many faces are held to the second-process target (issue 19)
FIRST_PIXEL_FACES = 20_000
#: the camera's vertical field of view (degrees) and where it looks from (unit vector)
FOV = 35.0
VIEW = (0.62, -0.72, 0.31)


def corpus_meshes():
    return sorted(os.path.join(CORPUS, f) for f in os.listdir(CORPUS) if not f.endswith(".md"))


# ----------------------------------------------------------------------------------------
# Scenes: one description per (mesh, setup), given the mesh's vertices


def framing(vertices, setup):
    """(origin, target, fov) of the camera for ``setup``, from the bounding box of
    ``vertices`` (the control mesh's, which the smooth surface interpolates)."""
    import numpy as np

    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, diag = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    view = np.array(VIEW) / np.linalg.norm(VIEW)
    # far enough that the bounding sphere (radius diag / 2) fits the field of view
    distance = 1.05 * 0.5 * diag / np.sin(np.radians(FOV) / 2)
    origin = centre + distance * view
    if setup != "close":
        return origin, centre, FOV
    # the vertex closest to the camera among those near its axis (else any): a point of
    # the surface, so the close-up looks at the object, whatever its shape
    rel = vertices - origin
    along = rel @ -view
    off_axis = np.linalg.norm(rel + along[:, None] * view, axis=1)
    near = off_axis < 0.1 * diag
    pick = np.where(near, along, np.inf) if near.any() else np.linalg.norm(rel, axis=1)
    target = vertices[int(np.argmin(pick))]
    return target + 0.25 * diag * view, target, FOV


def scene_dict(mi, obj, integrator, vertices, setup, width, height, max_depth):
    import numpy as np

    T = mi.ScalarTransform4f
    origin, target, fov = framing(vertices, setup)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, diag = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    f = lambda a: [float(x) for x in a]
    scene = {"type": "scene",
             "integrator": {"type": integrator, "max_depth": max_depth},
             "sensor": {"type": "perspective", "fov": fov,
                        "to_world": T().look_at(f(origin), f(target), [0, 0, 1]),
                        "film": {"type": "hdrfilm", "width": width, "height": height},
                        "sampler": {"type": "independent"}},
             "obj": obj}
    if setup == "alone":
        scene["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
        return scene
    # a floor under the object, an area light above it in front (irradiance about 1.7
    # at the object, as in scripts/bench_render.py), a dim sky
    scene["floor"] = {"type": "rectangle",
                      "to_world": T().translate(f([centre[0], centre[1], lo[2]])).scale(3 * diag),
                      "bsdf": {"type": "diffuse",
                               "reflectance": {"type": "rgb", "value": [0.55, 0.55, 0.52]}}}
    light = centre + diag * np.array([0.8, -1.0, 1.6])
    scene["light"] = {"type": "rectangle",
                      "to_world": T().look_at(f(light), f(centre), [0, 0, 1]).scale(0.3 * diag),
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [20, 20, 19]}}}
    scene["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.25, 0.27, 0.32]}}
    return scene


def smooth_object(path):
    from bench_render import BSDF

    return {"type": "spherepatch", "filename": path, "bsdf": BSDF}


def ply_object(path):
    from bench_render import BSDF

    return {"type": "ply", "filename": path, "bsdf": BSDF}


# ----------------------------------------------------------------------------------------
# Fresh processes


def nbytes(x):
    """Bytes of the Dr.Jit arrays in ``x`` (a dataclass, list or array; 32-bit elements)."""
    import dataclasses

    import drjit as dr

    if dataclasses.is_dataclass(x):
        return sum(nbytes(getattr(x, f.name)) for f in dataclasses.fields(x))
    if isinstance(x, (list, tuple)):
        return sum(nbytes(y) for y in x)
    return 4 * dr.width(x) if dr.is_array_v(x) else 0


def peak_rss_mb():
    """This process's peak resident memory: ``VmHWM`` of its own address space (Linux).
    (``getrusage``'s ``ru_maxrss`` keeps the parent's peak across fork and exec, so a child
    of a large process would report at least the parent's size.)"""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child(args):
    """One fresh process: import, load, (smooth: build the scene's geometry), render once;
    prints a RESULT line of JSON."""
    t0 = time.perf_counter()
    import numpy as np

    if args.child == "smooth":   # (the native processes are Mitsuba's alone; the libLLVM
        import sphere_patch   # noqa: F401   sphere_patch found is in DRJIT_LIBLLVM_PATH)
    import mitsuba as mi

    mi.set_variant(args.variant)
    t_import = time.perf_counter()
    vertices = np.load(args.child_vertices)
    w, h = args.res
    if args.child == "smooth":
        obj, integrator = smooth_object(args.child_mesh), "spherepatch_path"
    else:
        obj, integrator = ply_object(args.child_mesh), "path"
    scene = mi.load_dict(scene_dict(mi, obj, integrator, vertices, CHILD_SETUP, w, h,
                                    args.max_depth))
    t_load = time.perf_counter()
    out = {}
    if args.child == "smooth":
        geo = scene.integrator().smooth(scene).geometry   # what the first render would build
        shape = [s for s in scene.shapes() if hasattr(s, "hulls")][0]
        F = shape.patch_mesh.face_count
        out["shell_triangles_per_patch"] = len(shape.hulls.faces) / F
        out["shell_bytes_per_patch"] = 4 * (shape.hulls.vertices.size + shape.hulls.faces.size) / F
        out["kernel_bytes_per_patch"] = nbytes(geo.ps) / F
    t_geo = time.perf_counter()
    img = np.array(mi.render(scene, spp=args.spp, seed=0))
    t_render = time.perf_counter()
    out.update(import_s=t_import - t0, load_s=t_load - t_import, geometry_s=t_geo - t_load,
               render_s=t_render - t_geo, finite=bool(np.isfinite(img).all()),
               max_rss_mb=peak_rss_mb())
    print("RESULT " + json.dumps(out), flush=True)


def run_child(args, kind, mesh_path, vertices_path, home, cache):
    """Run one fresh process; its RESULT plus ``total_s`` (its wall time), or ``error``."""
    env = dict(os.environ, HOME=home, SPHERE_PATCH_CACHE=cache)
    cmd = [sys.executable, os.path.abspath(__file__), "--child", kind,
           "--child-mesh", mesh_path, "--child-vertices", vertices_path,
           "--spp", str(args.spp), "--resolution", args.resolution,
           "--max-depth", str(args.max_depth), "--variant", args.variant]
    from bench_render import child_cpu

    r0, t0 = child_cpu(), time.perf_counter()
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {args.timeout} s"}
    total, cpu = time.perf_counter() - t0, child_cpu() - r0
    line = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
    if p.returncode != 0 or not line:
        tail = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"error": f"exit {p.returncode}: {tail[:300]}"}
    out = json.loads(line[0][len("RESULT "):])
    out["total_s"], out["cpu_s"] = total, cpu
    return out


# ----------------------------------------------------------------------------------------
# One mesh


def timed(fn):
    t0 = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - t0


def bench_mesh(args, path, work, log):
    import warnings

    import numpy as np

    import sphere_patch as sp
    import mitsuba as mi
    from bench_render import native_mesh, timed_renders

    name = os.path.basename(path)
    with warnings.catch_warnings():   # repairs are reported by `sphere-patch info`
        warnings.simplefilter("ignore", sp.MeshWarning)
        pm = sp.PatchMesh.load(path)
    F = pm.face_count
    tess = pm.tessellate(8)
    ctrl_faces = pm.faces[pm.valid]
    row = {"mesh": name, "faces": F}
    # inputs of the fresh processes: the meshes as PLY, the framing's vertices
    import trimesh

    d = os.path.join(work, os.path.splitext(name)[0])
    os.makedirs(d, exist_ok=True)
    tess_ply, ctrl_ply = os.path.join(d, "tess8.ply"), os.path.join(d, "control.ply")
    trimesh.Trimesh(np.asarray(tess.vertices), np.asarray(tess.faces),
                    vertex_normals=np.asarray(tess.vertex_normals), process=False).export(tess_ply)
    trimesh.Trimesh(pm.vertices, ctrl_faces, vertex_normals=pm.normals,
                    process=False).export(ctrl_ply)
    vpath = os.path.join(d, "vertices.npy")
    np.save(vpath, pm.vertices)
    row["tess_triangles"] = len(tess.faces)
    # what the tessellation gives Embree and the shading per patch: float32 positions and
    # normals, uint32 faces
    row["tess_bytes_per_patch"] = 4 * (2 * tess.vertices.size + tess.faces.size) / F

    # this mesh's own preprocessing cache (the shared default is trimmed by whatever else
    # runs), filled by the fresh processes; the hot renders below reuse it
    cache = os.path.join(d, "cache")
    if not args.no_children:
        home = os.path.join(d, "home")
        os.makedirs(home)
        for kind, label in (("smooth", "smooth cold"), ("smooth", "smooth warm")):
            row[label] = run_child(args, kind, path, vpath, home, cache)
        smooth_home = os.path.join(work, "smooth-home")   # shared: kernels warm after mesh 1
        if not os.path.isdir(smooth_home):   # first use: fill Dr.Jit's kernel cache
            os.makedirs(smooth_home)
            run_child(args, "smooth", path, vpath, smooth_home, os.path.join(d, "cache-fill"))
        row["smooth new mesh"] = run_child(args, "smooth", path, vpath, smooth_home,
                                           os.path.join(d, "cache-new"))
        native_home = os.path.join(work, "native-home")   # shared: kernels warm after mesh 1
        os.makedirs(native_home, exist_ok=True)
        for label, ply in (("native tess", tess_ply), ("native control", ctrl_ply)):
            if not os.listdir(native_home):   # first use: fill Dr.Jit's kernel cache
                run_child(args, "native", ply, vpath, native_home, cache)
            row[label] = run_child(args, "native", ply, vpath, native_home, cache)
    os.environ["SPHERE_PATCH_CACHE"] = cache

    w, h = args.res
    I = mi.ScalarTransform4f()
    methods = {
        "smooth": (lambda: smooth_object(path), "spherepatch_path"),
        "tess": (lambda: native_mesh(mi, np.asarray(tess.vertices), np.asarray(tess.faces),
                                     np.asarray(tess.vertex_normals), I), "path"),
        "control": (lambda: native_mesh(mi, pm.vertices, ctrl_faces, pm.normals, I), "path"),
        # a part swapped out: the tessellation under our integrator (which renders a scene
        # without spherepatch shapes as path does), so smooth / tess-ours is the walk's
        # share and tess-ours / tess the integrator's
        "tess-ours": (lambda: native_mesh(mi, np.asarray(tess.vertices), np.asarray(tess.faces),
                                          np.asarray(tess.vertex_normals), I), "spherepatch_path"),
    }
    if args.smooth_method:   # the tangent-continuous construction, same scene
        methods["method-smooth"] = (lambda: dict(smooth_object(path), method="smooth"),
                                    "spherepatch_path")
    for setup in args.setups:
        for method, (obj, integrator) in methods.items():
            try:
                scene = mi.load_dict(scene_dict(mi, obj(), integrator, pm.vertices, setup, w, h,
                                                args.max_depth))
                first, best, img = timed_renders(mi, scene, args.spp, args.repeat)
                if method == "smooth":   # the prisms this process traced (--shells, defaults)
                    shape = [s for s in scene.shapes() if hasattr(s, "hulls")][0]
                    row["shell_triangles_per_patch"] = len(shape.hulls.faces) / F
                if not np.isfinite(img).all():
                    raise RuntimeError("non-finite pixels")
                row[f"{setup} {method}"] = {"first_s": first, "hot_s": best}
            except Exception as exc:   # one failing case must not end the run
                row[f"{setup} {method}"] = {"error": f"{type(exc).__name__}: {str(exc)[:300]}"}
            del scene
    return row


# ----------------------------------------------------------------------------------------
# Report


def fmt(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def get(row, *keys):
    v = row
    for k in keys:
        if not isinstance(v, dict) or k not in v:
            return None
        v = v[k]
    return v


def ratio(row, setup, against, method="smooth"):
    a, b = get(row, f"{setup} {method}", "hot_s"), get(row, f"{setup} {against}", "hot_s")
    return None if a is None or b is None else a / b


def report_mesh(row, setups, log):
    log(f"\n## {row['mesh']}: {row['faces']} patches")
    for key in sorted(k for k, v in row.items() if isinstance(v, dict) and "error" in v):
        log(f"ERROR {key}: {row[key]['error']}")
    log(f"shell: {fmt(get(row, 'smooth cold', 'shell_triangles_per_patch'), '.1f')} triangles per "
        f"patch in the fresh process ({fmt(row.get('shell_triangles_per_patch'), '.1f')} in this "
        f"one's hot renders), {fmt(get(row, 'smooth cold', 'shell_bytes_per_patch'), '.0f')} bytes per patch "
        f"(kernel arrays {fmt(get(row, 'smooth cold', 'kernel_bytes_per_patch'), '.0f')}); "
        f"8-segment tessellation: 64 triangles, {row['tess_bytes_per_patch']:.0f} bytes per patch")
    log("| process (floor setup) | total (s) | import | load | geometry | first render | "
        "CPU (s) | peak RSS (MB) |")
    log("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label in ("smooth cold", "smooth warm", "smooth new mesh", "native tess",
                  "native control"):
        c = row.get(label)
        if c is None or "error" in c:
            continue
        log(f"| {label} | {c['total_s']:.2f} | {c['import_s']:.2f} | {c['load_s']:.2f} | "
            f"{c['geometry_s']:.2f} | {c['render_s']:.2f} | {fmt(c.get('cpu_s'))} | "
            f"{c['max_rss_mb']:.0f} |")
    log("| setup | smooth first / hot (s) | tess first / hot (s) | control first / hot (s) "
        "| tess-ours first / hot (s) | smooth / tess | smooth / control | smooth / tess-ours "
        "| tess-ours / tess |")
    log("|---|---|---|---|---|---:|---:|---:|---:|")
    for s in setups:
        cells = [f"{fmt(get(row, f'{s} {m}', 'first_s'))} / {fmt(get(row, f'{s} {m}', 'hot_s'), '.3f')}"
                 for m in ("smooth", "tess", "control", "tess-ours")]
        log(f"| {s} | {' | '.join(cells)} | {fmt(ratio(row, s, 'tess'))} | "
            f"{fmt(ratio(row, s, 'control'))} | {fmt(ratio(row, s, 'tess-ours'))} | "
            f"{fmt(ratio(row, s, 'tess', 'tess-ours'))} |")
    for s in setups:
        if get(row, f"{s} method-smooth", "hot_s") is not None:
            log(f"{s}: method=smooth hot {get(row, f'{s} method-smooth', 'hot_s'):.3f} s, "
                f"{ratio(row, s, 'smooth', 'method-smooth'):.2f}x method=paper")


def summary(rows, setups, log):
    import numpy as np

    def stats(values):
        v = [x for x in values if x is not None]
        if not v:
            return "- | - | - | 0"
        return f"{min(v):.2f} | {float(np.median(v)):.2f} | {max(v):.2f} | {len(v)}"

    def preprocessing(r):
        c = r.get("smooth cold")
        return None if c is None or "error" in c else c["load_s"] + c["geometry_s"]

    def second_gap(r, native, what="total_s"):
        a, b = get(r, "smooth warm", what), get(r, native, what)
        return None if a is None or b is None else a - b

    log("\n## Summary over the meshes")
    log("| quantity | min | median | max | meshes |")
    log("|---|---:|---:|---:|---:|")
    for s in setups:
        log(f"| hot render smooth / 8-segment tessellation, {s} | "
            f"{stats([ratio(r, s, 'tess') for r in rows])} |")
    for s in setups:
        log(f"| hot render smooth / control mesh, {s} | "
            f"{stats([ratio(r, s, 'control') for r in rows])} |")
    log(f"| the walk's share: smooth / tessellation under spherepatch_path, every setup | "
        f"{stats([ratio(r, s, 'tess-ours') for r in rows for s in setups])} |")
    log(f"| the integrator's share: tessellation under spherepatch_path / under path | "
        f"{stats([ratio(r, s, 'tess', 'tess-ours') for r in rows for s in setups])} |")
    smooth_paper = [ratio(r, s, "smooth", "method-smooth") for r in rows for s in setups]
    if any(x is not None for x in smooth_paper):
        log(f"| hot render method=smooth / method=paper, every setup | {stats(smooth_paper)} |")
    all_tess = [ratio(r, s, "tess") for r in rows for s in setups]
    log(f"| hot render smooth / tessellation, every mesh and setup | {stats(all_tess)} |")
    log(f"| shell triangles per patch | "
        f"{stats([get(r, 'smooth cold', 'shell_triangles_per_patch') for r in rows])} |")
    log(f"| shell triangles per patch, this process's hot renders | "
        f"{stats([r.get('shell_triangles_per_patch') for r in rows])} |")
    log(f"| shell bytes per patch | "
        f"{stats([get(r, 'smooth cold', 'shell_bytes_per_patch') for r in rows])} |")
    log(f"| kernel array bytes per patch | "
        f"{stats([get(r, 'smooth cold', 'kernel_bytes_per_patch') for r in rows])} |")
    log(f"| preprocessing (s, cold load + geometry) | {stats([preprocessing(r) for r in rows])} |")
    for label in ("smooth cold", "smooth warm", "smooth new mesh", "native tess",
                  "native control"):
        log(f"| fresh process, {label}: total (s) | "
            f"{stats([get(r, label, 'total_s') for r in rows])} |")
    small = [r for r in rows if r["faces"] <= FIRST_PIXEL_FACES]
    for native in ("native tess", "native control"):
        log(f"| second process: smooth warm - {native} (s), meshes <= {FIRST_PIXEL_FACES} faces | "
            f"{stats([second_gap(r, native) for r in small])} |")
        log(f"| the same in CPU time (s) | "
            f"{stats([second_gap(r, native, 'cpu_s') for r in small])} |")
    for label in ("smooth warm", "native tess", "native control"):
        log(f"| peak RSS (MB), {label} | {stats([get(r, label, 'max_rss_mb') for r in rows])} |")

    v = [x for x in all_tess if x is not None]
    tri = [x for x in (get(r, "smooth cold", "shell_triangles_per_patch") or
                       r.get("shell_triangles_per_patch") for r in rows) if x is not None]
    gap = [x for x in (second_gap(r, "native tess") for r in small) if x is not None]
    log("\nissue 19 targets:")
    if v:
        log(f"- hot render <= 1.5x the tessellation in every case: worst {max(v):.2f} "
            f"({'met' if max(v) <= 1.5 else 'missed'}); median <= 1.2x: {float(np.median(v)):.2f} "
            f"({'met' if np.median(v) <= 1.2 else 'missed'})")
    if tri:
        log(f"- <= 24 shell triangles per patch on average over the corpus: {np.mean(tri):.1f} "
            f"({'met' if np.mean(tri) <= 24 else 'missed'})")
    if gap:
        log(f"- second process within 2 s of Mitsuba's load-and-render of the tessellation "
            f"(meshes <= {FIRST_PIXEL_FACES} faces): worst {max(gap):.2f} s "
            f"({'met' if max(gap) <= 2 else 'missed'})")


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", default="",
                    help="comma-separated corpus file names or stems (default: all)")
    ap.add_argument("--setups", default=",".join(SETUPS))
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--resolution", default="160x120")
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--timeout", type=float, default=900, help="per fresh process (s)")
    ap.add_argument("--smooth-method", action="store_true",
                    help='also render method="smooth" (hot renders; ratio to "paper")')
    ap.add_argument("--no-children", action="store_true",
                    help="hot renders only (no fresh processes: no preprocessing, first-render "
                         "or memory figures)")
    ap.add_argument("--shells", default=None, metavar="T[:K]",
                    help="the per-patch choice of the prisms with THICKNESS = T (and LEVELS up "
                         "to K only) instead of the module's settings (hot renders only: the "
                         "fresh processes keep the defaults)")
    ap.add_argument("--output", default=os.path.join(ROOT, "docs", "bench", "bench_corpus.txt"))
    ap.add_argument("--child", choices=("smooth", "native"), help=argparse.SUPPRESS)
    ap.add_argument("--child-mesh", help=argparse.SUPPRESS)
    ap.add_argument("--child-vertices", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.res = tuple(int(x) for x in args.resolution.split("x"))
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # bench_render
    from bench_render import take_the_drjit_route

    take_the_drjit_route()
    if args.child:
        return child(args)
    args.setups = [s for s in args.setups.split(",") if s]
    if set(args.setups) - set(SETUPS):
        ap.error(f"--setups: choose from {SETUPS}")
    paths = corpus_meshes()
    if args.meshes:
        wanted = [m.strip() for m in args.meshes.split(",") if m.strip()]
        by_name = {os.path.basename(p): p for p in paths}
        by_name.update({os.path.splitext(os.path.basename(p))[0]: p for p in paths})
        unknown = [m for m in wanted if m not in by_name]
        if unknown:
            ap.error(f"--meshes: not in {CORPUS}: {unknown}")
        paths = [by_name[m] for m in wanted]

    import drjit as dr
    import sphere_patch  # noqa: F401
    import mitsuba as mi

    mi.set_variant(args.variant)
    if args.shells:
        if not args.no_children:
            ap.error("--shells sets this process's choice only: give --no-children too")
        from bench_shells import set_shell_setting

        set_shell_setting(args.shells)   # for the rest of the process
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    out = open(args.output, "w")

    def log(line=""):
        print(line, flush=True)
        out.write(line + "\n")
        out.flush()

    log("$ .venv/bin/python scripts/bench_corpus.py " + " ".join(sys.argv[1:]))
    log(f"variant {args.variant}, {args.resolution}, {args.spp} spp, max_depth {args.max_depth}, "
        f"best of {args.repeat} after a warm-up; {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.1f} at the start; drjit {dr.__version__}, mitsuba {mi.__version__}")
    t_start = time.perf_counter()
    rows = []
    work = tempfile.mkdtemp(prefix="bench_corpus_")
    try:
        for path in paths:
            t0 = time.perf_counter()
            try:
                row = bench_mesh(args, path, work, log)
            except Exception as exc:   # a mesh that cannot be prepared: say so, go on
                log(f"\n## {os.path.basename(path)}: ERROR {type(exc).__name__}: {str(exc)[:300]}")
                continue
            rows.append(row)
            report_mesh(row, args.setups, log)
            log(f"({time.perf_counter() - t0:.0f} s for this mesh)")
            os.environ.pop("SPHERE_PATCH_CACHE", None)
            shutil.rmtree(os.path.join(work, os.path.splitext(row["mesh"])[0]), ignore_errors=True)
        summary(rows, args.setups, log)
        log(f"\n({time.perf_counter() - t_start:.0f} s in all; load average "
            f"{os.getloadavg()[0]:.1f} at the end)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
        out.close()


if __name__ == "__main__":
    main()
