"""Pinholes of the native exact-mode shape on the real-mesh corpus (``data/corpus``), through
Mitsuba's own ``scene.ray_intersect_preliminary`` (float32 rays, Embree, the native Newton
solve).

The probe of ``scripts/pinholes.py`` (:func:`sphere_patch.tools.probes.pinhole_rays`): rays from a
sphere of twice the diagonal aimed at vertices, edge points, interior points and (closed
meshes) points 1e-3 of the diagonal just inside, on the surface the ``spherepatch`` shape
builds from the file at the defaults. A pinhole is a miss, or a hit beyond the target by more
than 1e-4 of the diagonal; transversal (|cos| >= 0.05 between ray and surface normal at the
target) and grazing counted apart. Each pinhole is traced once more exactly (float64,
``PatchMesh.intersect``) on the *same float32 ray*: where that is a pinhole too, the rounding
of the ray to float32 moved it off the surface ("rounded": no tracer of that ray can do
better); the rest are the native shape's own. Probes aimed at the rim of an open surface
(where rounding alone decides the side) are counted apart. Then rays aimed 1e-4 of the
diagonal off the surface: false hits (the exact trace of the same float32 ray sees no surface
there, or sees it farther by more than 1e-4 of the diagonal).

    .venv/bin/python scripts/pinholes_native.py [--rays N] [--output PATH] [mesh names]

Prints one line per mesh and the total on stdout and writes them to --output (default
docs/bench/pinholes_native.txt, with the command at the top). A quick run: ``--rays 2000
--output /tmp/pinholes_native.txt cuboid``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

import sphere_patch as sp
from sphere_patch.mesh.prepare import read_mesh_file
from sphere_patch.mitsuba.native_shape import drjit_route
from sphere_patch.tools.probes import (PINHOLE_SLACK, TRANSVERSAL_COS, near_miss_rays, pinhole_rays,
                                       rounded_ray_pinholes, rounded_rays)
from sphere_patch.mesh.topology import position_topology

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
from pinholes import CHUNK, corpus_files, shape_scene  # noqa: E402


def native_holes(scene, o, d, L, D):
    """(hole (n,) bool, t (n,)): the native trace of the float32 rays misses, or hits beyond
    the target by more than the slack."""
    import mitsuba as mi

    o32, d32 = rounded_rays(o, d)
    pi = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(o32.T), mi.Vector3f(d32.T)))
    t = np.array(pi.t, np.float64)
    with np.errstate(invalid="ignore"):
        return ~np.isfinite(t) | (t > L + PINHOLE_SLACK * D), t


def probe(path, rays, seed=22):
    v, f, _, _ = read_mesh_file(path)
    closed = position_topology(v, f)["closed"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        scene = shape_scene(path)
        with drjit_route():          # the same surface's PatchMesh, for the probe and the exact trace
            m = shape_scene(path).shapes()[0].patch_mesh
    assert scene.shapes()[0].class_name() == "SpherePatchNative"
    D = m.prepared.bbox_diagonal
    out = {"faces": len(f), "closed": closed, "rays": 0, "holes": np.zeros(2, np.int64),
           "own": np.zeros(2, np.int64), "rim": 0, "false": 0, "near": 0, "seconds": 0.0}
    for a in range(0, rays, CHUNK):
        n = min(CHUNK, rays - a)
        o, d, L, cos, rim = pinhole_rays(m, n, seed + a, closed, return_boundary=True)
        t0 = time.perf_counter()
        holes, _ = native_holes(scene, o, d, L, D)
        out["seconds"] += time.perf_counter() - t0
        steep = cos >= TRANSVERSAL_COS
        counted = holes & ~rim
        out["rim"] += int(np.count_nonzero(holes & rim))
        out["holes"] += [np.count_nonzero(counted & steep), np.count_nonzero(counted & ~steep)]
        k = np.flatnonzero(counted)
        own = np.zeros(n, bool)
        own[k] = ~rounded_ray_pinholes(m, o[k], d[k], L[k])
        out["own"] += [np.count_nonzero(own & steep), np.count_nonzero(own & ~steep)]
        out["rays"] += n
    for a in range(0, rays // 4, CHUNK):
        o, d = near_miss_rays(m, min(CHUNK, rays // 4 - a), seed + 7 + a)
        o32, d32 = rounded_rays(o, d)
        _, t = native_holes(scene, o, d, np.full(len(o), np.inf), D)
        hit = np.isfinite(t)
        k = np.flatnonzero(hit)
        if len(k):
            exact = m.intersect(o32[k].astype(np.float64), d32[k].astype(np.float64))
            with np.errstate(invalid="ignore"):
                false = ~exact.mask | (exact.t > t[k] + PINHOLE_SLACK * D)
            out["false"] += int(np.count_nonzero(false))
        out["near"] += len(o)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--output", default=os.path.join(ROOT, "docs", "bench", "pinholes_native.txt"))
    ap.add_argument("meshes", nargs="*")
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    lines = [f"$ {' '.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])}", ""]

    def log(text):
        print(text, flush=True)
        lines.append(text)

    log(f"{'mesh':<22}{'faces':>7}{'closed':>7}{'rays':>9}{'pinholes tr/gr':>16}"
        f"{'own tr/gr':>12}{'rim':>6}{'false':>7}{'Mrays/s':>9}")
    total_own = np.zeros(2, np.int64)
    for path in corpus_files(args.meshes):
        r = probe(path, args.rays)
        total_own += r["own"]
        log(f"{os.path.basename(path):<22}{r['faces']:>7}{str(r['closed']):>7}{r['rays']:>9}"
            f"{r['holes'][0]:>9}/{r['holes'][1]:<6}{r['own'][0]:>6}/{r['own'][1]:<5}"
            f"{r['rim']:>6}{r['false']:>7}{r['rays'] / max(r['seconds'], 1e-9) / 1e6:>9.3f}")
    log("")
    log(f"own pinholes in all: {total_own[0]} transversal, {total_own[1]} grazing")
    with open(args.output, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
