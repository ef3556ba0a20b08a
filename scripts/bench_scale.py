"""Scale (issue 7, item 6): a mesh of >= 1e6 triangles, built and rendered, against Mitsuba's
own mesh loading of the same triangles.

    .venv/bin/python scripts/bench_scale.py [--levels 4] [--mesh scenes/meshes/spot.obj]

The mesh is spot.obj subdivided ``levels`` times (4 levels: 5856 * 4^4 = 1,499,136 triangles),
written to a temporary PLY. Each measurement runs in its own subprocess, so that peak memory
(ru_maxrss of that process) belongs to it alone:

* ``mitsuba``: ``mi.load_dict({"type": "ply", ...})`` of the same triangles, then a 64x48,
  1 spp render with Mitsuba's ``path`` integrator;
* ``spherepatch``: ``PatchMesh.load`` (welding, normals, table), the bounding prisms, the
  ``spherepatch`` shape through ``mi.load_dict`` (which rebuilds both; the Dr.Jit route,
  ``bench_render.take_the_drjit_route``), then a 64x48, 1 spp render with ``spherepatch_path``.

Prints one table, then its numbers as one JSON line, on stdout (docs/bench/bench_scale.txt
holds the default run's); writes nothing else. Times are wall seconds on this machine. A quick
run: ``--levels 0 --mesh scenes/meshes/icosphere.ply``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r'''
import json, resource, sys, time
import numpy as np
import sphere_patch as sp
import mitsuba as mi
mode, path = sys.argv[1], sys.argv[2]
mi.set_variant("llvm_ad_rgb"); sp.register()
out = {}
def peak():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20   # GiB (KiB units)
t0 = time.perf_counter()
if mode == "mitsuba":
    shape = {"type": "ply", "filename": path, "bsdf": {"type": "diffuse"}}
    mi.load_dict({"type": "scene", "s": shape})
    out["load_s"] = time.perf_counter() - t0
    integrator = "path"
else:
    m = sp.PatchMesh.load(path)
    out["build_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    from sphere_patch.trace.hulls import build_hulls
    build_hulls(m)
    out["hulls_s"] = time.perf_counter() - t1
    out["faces"] = m.face_count
    del m
    shape = {"type": "spherepatch", "filename": path, "bsdf": {"type": "diffuse"}}
    t1 = time.perf_counter()
    mi.load_dict({"type": "scene", "s": shape})
    out["load_s"] = time.perf_counter() - t1
    integrator = "spherepatch_path"
out["peak_load_gib"] = peak()
scene = mi.load_dict({
    "type": "scene", "integrator": {"type": integrator, "max_depth": 3},
    "sensor": {"type": "perspective", "fov": 35,
               "to_world": mi.ScalarTransform4f().look_at([0.3, -2.5, 1.0], [0, 0, 0.2], [0, 0, 1]),
               "film": {"type": "hdrfilm", "width": 64, "height": 48, "rfilter": {"type": "box"}}},
    "s": shape, "env": {"type": "constant"}})
t1 = time.perf_counter()
img = np.array(mi.render(scene, spp=1))
out["render_s"] = time.perf_counter() - t1
out["finite"] = bool(np.all(np.isfinite(img)))
out["peak_gib"] = peak()
print("RESULT", json.dumps(out))
'''


def run(mode, path):
    proc = subprocess.run([sys.executable, "-c", CHILD, mode, path], capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{mode} failed (exit status {proc.returncode}; -9: killed, out of memory):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap.add_argument("--mesh", default=os.path.join(root, "scenes", "meshes", "spot.obj"))
    ap.add_argument("--levels", type=int, default=4)
    args = ap.parse_args(argv)
    from bench_render import take_the_drjit_route   # (scripts/ is on the path: sys.path[0])

    take_the_drjit_route()
    import numpy as np
    import trimesh

    import sphere_patch as sp

    m = sp.PatchMesh.load(args.mesh)
    v, f = m.vertices, m.faces
    for _ in range(args.levels):
        v, f = trimesh.remesh.subdivide(v, f)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "big.ply")
        trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False).export(path)
        print(f"{os.path.basename(args.mesh)} subdivided {args.levels}x: {len(f):,} triangles, "
              f"{len(v):,} vertices")
        res = {mode: run(mode, path) for mode in ("mitsuba", "spherepatch")}
    mit, sp_ = res["mitsuba"], res["spherepatch"]
    print(f"{'':28s}{'Mitsuba ply':>14s}{'spherepatch':>14s}")
    print(f"{'PatchMesh.load (s)':28s}{'-':>14s}{sp_['build_s']:14.2f}")
    print(f"{'bounding prisms (s)':28s}{'-':>14s}{sp_['hulls_s']:14.2f}")
    print(f"{'scene load (s)':28s}{mit['load_s']:14.2f}{sp_['load_s']:14.2f}")
    print(f"{'peak memory after load (GiB)':28s}{mit['peak_load_gib']:14.2f}{sp_['peak_load_gib']:14.2f}")
    print(f"{'64x48 1 spp render (s)':28s}{mit['render_s']:14.2f}{sp_['render_s']:14.2f}")
    print(f"{'peak memory (GiB)':28s}{mit['peak_gib']:14.2f}{sp_['peak_gib']:14.2f}")
    print(f"{'image finite':28s}{str(mit['finite']):>14s}{str(sp_['finite']):>14s}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
