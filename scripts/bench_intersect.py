"""Ray-intersection throughput: the smooth surface traced directly vs Mitsuba's own Embree
intersection of (i) the control mesh and (ii) its 8-segment tessellation (64x the triangles).

Same rays, same process, same Mitsuba variant; times are the best of --repeat runs after a
warm-up (so JIT compilation is excluded; it is reported separately). Prints rays/s and the
ratios. Not a test: run it by hand.

    .venv/bin/python scripts/bench_intersect.py [--rays 4194304] [--variant llvm_ad_rgb]
                                                [--heap] [--method smooth] [--no-build]

``--heap`` copies the kernel's packed tables back into arrays built from NumPy (ordinary heap
memory instead of Dr.Jit's pool, see ``sphere_patch.surface.paper.pooled``), to see what the pool
is worth; where the heap puts them varies, so it prints the prism records' address.

Prints Markdown tables and ratios on stdout (docs/bench/bench_intersect.txt holds the default
run's); writes nothing else. A quick run: ``--rays 4096 --repeat 1 --build-faces 1``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import sphere_patch as sp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def torus_mesh(major=2.0, minor=1.0, n_ring=12, n_tube=8):
    """Torus vertices, faces and exact normals (n_ring x n_tube sections, 2 triangles each)."""
    u = 2 * np.pi * np.arange(n_ring) / n_ring
    v = 2 * np.pi * np.arange(n_tube) / n_tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    centre = np.stack([major * np.cos(uu), major * np.sin(uu), 0 * uu], -1)
    normal = np.stack([np.cos(vv) * np.cos(uu), np.cos(vv) * np.sin(uu), np.sin(vv)], -1)
    verts = (centre + minor * normal).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_ring), np.arange(n_tube), indexing="ij")
    a = i * n_tube + j
    b = ((i + 1) % n_ring) * n_tube + j
    c = ((i + 1) % n_ring) * n_tube + (j + 1) % n_tube
    d = i * n_tube + (j + 1) % n_tube
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces, normal.reshape(-1, 3)


def native_scene(mi, vertices, faces):
    from sphere_patch.surface.geometry import mitsuba_mesh

    return mi.load_dict({"type": "scene", "m": mitsuba_mesh("m", vertices, faces)})


def random_rays(rng, lo, hi, n):
    """Rays from a sphere around the box towards uniform points inside it."""
    centre, radius = 0.5 * (lo + hi), 1.5 * np.linalg.norm(hi - lo)
    o = rng.normal(size=(n, 3))
    o = centre + radius * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(lo, hi, (n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def best_time(fn, repeat):
    fn()   # warm-up: JIT compilation
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def on_heap(tracer):
    """The tracer's packed tables copied into arrays built from NumPy (heap memory)."""
    import dataclasses

    ps = tracer.patchset
    # (np.array: a real copy; a view of Dr.Jit's memory would be taken back as it is)
    heap = lambda rows: dataclasses.replace(
        rows, data=type(rows.data)(np.array(rows.data.numpy())))
    table = dataclasses.replace(ps.table, rows=heap(ps.table.rows))
    tracer.patchset = dataclasses.replace(ps, prisms=heap(ps.prisms), table=table)
    address = np.from_dlpack(tracer.patchset.prisms.data).ctypes.data
    print(f"(--heap: prism records at address {address:#x}, {address % 64} bytes past a "
          f"64-byte boundary)")


def bench_case(mi, dr, name, m, n, repeat, rng, heap=False):
    from sphere_patch.trace.intersect import trace
    from sphere_patch.trace.records import INVALID
    from sphere_patch.trace.tracer import Tracer

    lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
    o, d = random_rays(rng, lo, hi, n)
    O, D = mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32))
    ray = mi.Ray3f(O, D)

    t0 = time.perf_counter()
    tracer = Tracer(m, double=False)
    build = time.perf_counter() - t0
    if heap:
        on_heap(tracer)
    control = native_scene(mi, m.vertices, m.faces[m.valid])
    tess8 = m.tessellate(8)
    fine = native_scene(mi, tess8.vertices, tess8.faces)

    def native(scene):
        def run():
            si = scene.ray_intersect_preliminary(ray, coherent=False)
            dr.eval(si.t, si.prim_index)
            dr.sync_thread()   # LLVM launches are asynchronous
        return run

    stats = {}

    def smooth():
        res = trace(tracer.scene, tracer.patchset, O, D, mi.Float(0.0), mi.Float(dr.inf), True)
        dr.eval(res.t, res.patch, res.b1, res.b2, res.crossings, res.newton_iterations)
        dr.sync_thread()
        stats["res"] = res

    t_jit = time.perf_counter()
    smooth()
    t_jit = time.perf_counter() - t_jit
    times = {"control mesh (Embree)": best_time(native(control), repeat),
             "8-segment tessellation (Embree)": best_time(native(fine), repeat),
             "smooth surface (sphere-patch)": best_time(smooth, repeat)}
    # what one Embree query over the prism shell costs (the walk makes at least one)
    shell = best_time(native(tracer.scene), repeat)
    res = stats["res"]
    hit = (res.patch != INVALID).numpy()
    its = res.newton_iterations.numpy()
    crossings = res.crossings.numpy()

    print(f"\n## {name}: {m.face_count} patches, {n} rays, {hit.mean():.1%} hit")
    print(f"| method | triangles | Mrays/s | time (s) |")
    print(f"|---|---|---|---|")
    tri = {"control mesh (Embree)": int(m.valid.sum()),
           "8-segment tessellation (Embree)": len(tess8.faces),
           "smooth surface (sphere-patch)": len(tracer.hulls.faces)}
    for k, t in times.items():
        print(f"| {k} | {tri[k]} | {n / t / 1e6:.2f} | {t:.3f} |")
    r_ctrl = times["control mesh (Embree)"] / times["smooth surface (sphere-patch)"]
    r_fine = times["8-segment tessellation (Embree)"] / times["smooth surface (sphere-patch)"]
    print(f"\nthroughput ratio smooth / control mesh: {r_ctrl:.3f}")
    print(f"throughput ratio smooth / 8-segment tessellation: {r_fine:.3f} (target >= 0.333)")
    print(f"first call incl. JIT compile: {t_jit:.2f} s; preprocessing (prisms, kernel arrays): "
          f"{build:.2f} s; {len(tracer.hulls.patch) / m.face_count:.1f} prisms per patch")
    print(f"one Embree query over the prism shell alone: {shell:.3f} s "
          f"({times['8-segment tessellation (Embree)'] / shell:.2f}x the tessellation's throughput)")
    print(f"per ray: {crossings.mean():.2f} prism crossings, {its.mean():.2f} Newton iterations "
          f"({its[hit].mean():.2f} on hitting rays)")
    # exact totals, for comparing two versions of the kernel on the same rays
    print(f"totals: {int(hit.sum())} hits, {int(its.sum())} Newton iterations, "
          f"{int(crossings.sum())} prism crossings")
    return r_fine


def bench_build(mi, m, faces=90000):
    import dataclasses

    import drjit as dr
    import trimesh

    from sphere_patch.trace.hulls import build_hulls
    from sphere_patch.trace.tracer import Tracer

    big = trimesh.Trimesh(m.vertices, m.faces, process=False)
    while len(big.faces) < faces:   # 90000: spot x 16 = 93696 patches
        big = big.subdivide()
    bm = sp.PatchMesh(big.vertices, big.faces)
    t0 = time.perf_counter()
    h = build_hulls(bm)
    t1 = time.perf_counter()
    tracer = Tracer(bm, hulls=h, double=False)   # kernel arrays, walk analysis, Embree scene
    t2 = time.perf_counter()

    def nbytes(x):
        if dataclasses.is_dataclass(x):
            return sum(nbytes(getattr(x, f.name)) for f in dataclasses.fields(x))
        if isinstance(x, list):
            return sum(nbytes(y) for y in x)
        return 4 * dr.width(x) if dr.is_array_v(x) else 0

    kernel = nbytes(tracer.patchset)
    embree = 4 * (h.vertices.size + h.faces.size)
    print(f"\n## preprocessing of {bm.face_count} patches (spot subdivided)")
    print(f"bounding prisms: {len(h.patch)} ({len(h.patch) / bm.face_count:.2f} per patch), "
          f"built in {t1 - t0:.2f} s; kernel arrays and walk analysis {t2 - t1:.2f} s")
    print(f"device memory per patch: {kernel / bm.face_count:.0f} bytes of kernel arrays "
          f"(float32 table and prisms) and {embree / bm.face_count:.0f} bytes of prism "
          f"triangles for Embree before its BVH")


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=2 ** 22)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--heap", action="store_true",
                    help="kernel tables in heap memory instead of Dr.Jit's pool")
    ap.add_argument("--method", default="paper", help="the surface construction (paper, smooth)")
    ap.add_argument("--no-build", action="store_true", help="skip the preprocessing benchmark")
    ap.add_argument("--build-faces", type=int, default=90000,
                    help="the preprocessing benchmark's mesh: spot subdivided until it has at "
                         "least this many faces (default %(default)s)")
    args = ap.parse_args()
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    import platform
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"variant {args.variant}; drjit {dr.__version__}, mitsuba {mi.__version__}")
    rng = np.random.default_rng(0)
    spot = sp.PatchMesh.load(os.path.join(ROOT, "scenes", "meshes", "spot.obj"),
                             method=args.method)
    bench_case(mi, dr, f"spot.obj, method={args.method}", spot, args.rays, args.repeat, rng,
               args.heap)
    v, f, n = torus_mesh()
    bench_case(mi, dr, f"torus 12x8, method={args.method}", sp.PatchMesh(v, f, n, method=args.method),
               args.rays, args.repeat, rng, args.heap)
    if not args.no_build:
        bench_build(mi, spot, args.build_faces)


if __name__ == "__main__":
    main()
