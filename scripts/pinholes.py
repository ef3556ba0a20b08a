"""Pinholes in the smooth surfaces of the real-mesh corpus (``data/corpus``, SOURCES.md).

Per mesh, rays from a sphere of twice the diagonal aimed at vertices, edge points, interior
points and (closed meshes) points 1e-3 of the diagonal just inside
(:func:`sphere_patch.probes.pinhole_rays`), traced two ways on the surface the
``spherepatch`` shape builds from the file (file normals, the automatic repairs):

- the NumPy API, ``PatchMesh.intersect`` (float64);
- the renderer's float32 kernel, the walk of ``spherepatch_path``.

A pinhole is a miss, or a hit beyond the target by more than 1e-4 of the diagonal; counted
apart: transversal (|cos| >= 0.05 between ray and surface normal at the target) / grazing.

On open meshes the probes aimed at a vertex or edge point of the open boundary (the rim)
are counted apart too: a ray aimed exactly at the rim of an open surface passes on the side
its float32 rounding picks, on a native Mitsuba mesh as on ours, so a miss there says
nothing. The same probes are traced once more aimed a float32-derived distance inside the
rim (:func:`sphere_patch.probes.rim_inset_of`: the ray's rounding displacement over
|cos| >= 0.05 and the face's smallest height, plus twice the float32 root's barycentric
uncertainty), where they must hit: column "moved inside the rim" (transversal / grazing
pinholes, API then kernel, of the rim probes). No probe is dropped.
Then the other way round, N/4 rays aimed 1e-4 of the diagonal off the surface
(:func:`sphere_patch.probes.near_miss_rays`): false hits of the kernel, where the exact
float64 trace of the same float32 rays sees no surface or sees it farther by more than 1e-4
of the diagonal (a leak must not be closed by seeing surface that is not there).

    .venv/bin/python scripts/pinholes.py [--rays N] [--crease-angle DEG] [mesh names]
    (output: docs/bench/pinholes.txt, with the command at its top)
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time
import warnings

import numpy as np

import sphere_patch as sp
from sphere_patch.mesh import read_mesh_file
from sphere_patch.topology import position_topology
from sphere_patch.probes import (TRANSVERSAL_COS, api_pinholes, kernel_false_hits,
                                 kernel_pinholes, near_miss_rays, pinhole_rays)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "data", "corpus")
CHUNK = 250_000          # rays per trace call (bounds one Dr.Jit launch's memory)


def corpus_files(names=()):
    files = sorted(f for f in glob.glob(os.path.join(CORPUS, "*")) if not f.endswith(".md"))
    if names:   # in the order given
        by_name = {os.path.splitext(os.path.basename(f))[0]: f for f in files}
        files = [by_name[n] for n in names if n in by_name]
    return files


def shape_scene(path, crease_angle=None):
    import mitsuba as mi

    shape = {"type": "spherepatch", "filename": path, "bsdf": {"type": "diffuse"}}
    if crease_angle is not None:
        shape["crease_angle"] = float(crease_angle)
    return mi.load_dict({"type": "scene", "obj": shape})


def probe(path, rays, seed=22, crease_angle=None):
    """Counts for one mesh: dict with faces, closed, repairs, and per API (transversal,
    grazing) pinholes and the rays traced."""
    v, f, _, _ = read_mesh_file(path)
    closed = position_topology(v, f)["closed"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        scene = shape_scene(path, crease_angle)
    m = scene.shapes()[0].patch_mesh
    out = {"faces": len(f), "closed": closed, "repairs": len(m.prepared.repairs),
           "api": np.zeros(2, np.int64), "kernel": np.zeros(2, np.int64), "rays": 0,
           "boundary": np.zeros(2, np.int64), "inset": np.zeros((2, 2), np.int64),
           "rim_rays": 0}
    for a in range(0, rays, CHUNK):
        n = min(CHUNK, rays - a)
        o, d, L, cos, on_boundary = pinhole_rays(m, n, seed + a, closed, return_boundary=True)
        steep = cos >= TRANSVERSAL_COS
        for i, (key, holes) in enumerate((("api", api_pinholes(m, o, d, L)),
                                          ("kernel", kernel_pinholes(scene, o, d, L)))):
            out[key] += [np.count_nonzero(holes & steep), np.count_nonzero(holes & ~steep)]
            out["boundary"][i] += np.count_nonzero(holes & on_boundary)
        out["rays"] += len(o)
        if on_boundary.any():   # the same rays, boundary probes moved inside the rim
            o, d, L, cos = (x[on_boundary] for x in
                            pinhole_rays(m, n, seed + a, closed, rim_inset=True))
            steep = cos >= TRANSVERSAL_COS
            for i, holes in enumerate((api_pinholes(m, o, d, L), kernel_pinholes(scene, o, d, L))):
                out["inset"][i] += [np.count_nonzero(holes & steep), np.count_nonzero(holes & ~steep)]
            out["rim_rays"] += len(o)
    out["false"], out["near"] = 0, 0
    for a in range(0, rays // 4, CHUNK):
        o, d = near_miss_rays(m, min(CHUNK, rays // 4 - a), seed + 7 + a)
        out["false"] += int(np.count_nonzero(kernel_false_hits(scene, o, d)))
        out["near"] += len(o)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--crease-angle", type=float, default=None)
    ap.add_argument("names", nargs="*", help="corpus meshes (file names without extension)")
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.plugins.register()
    print(f"{args.rays} rays per mesh, crease_angle {args.crease_angle}; pinholes "
          "transversal / grazing")
    print("| mesh | faces | closed | repairs | NumPy API (float64) | render kernel (float32) "
          "| of them aimed at the open boundary (API, kernel) | those moved inside the rim: "
          "API, kernel | kernel false hits | s |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for path in corpus_files(args.names):
        t0 = time.perf_counter()
        r = probe(path, args.rays, crease_angle=args.crease_angle)
        name = os.path.basename(path)
        (a1, a2), (k1, k2) = r["inset"]
        inset = (f"{a1} / {a2}, {k1} / {k2} of {r['rim_rays']}" if r["rim_rays"] else "-")
        print(f"| {name} | {r['faces']} | {'yes' if r['closed'] else 'no'} | {r['repairs']} | "
              f"{r['api'][0]} / {r['api'][1]} | {r['kernel'][0]} / {r['kernel'][1]} | "
              f"{r['boundary'][0]}, {r['boundary'][1]} | {inset} | {r['false']} of {r['near']} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
