"""The float32 kernel's pinholes on corpus meshes, split by cause (issue 22).

The rays of :func:`sphere_patch.tools.probes.pinhole_rays` (seeds as in scripts/pinholes.py,
chunks of 250,000), kernel pinholes not aimed at an open rim, counted by

- transversal (|cos| >= 0.05 at the target) / grazing;
- whether the exact float64 trace (``PatchMesh.intersect``) of the *same float32-rounded
  ray* also holes (``shared``: the float32 ray itself passes the target) or not
  (``kernel-only``: the kernel's own arithmetic or walk);
- the probe's kind: vertex, edge point, interior (or just inside).

With ``--list`` each kernel-only pinhole is printed: its global index (chunk start + index
in the chunk), kind, |cos|, target face and barycentrics, what the kernel returned (patch,
t) and what the exact trace did, and for a kernel hit how far it lies off the exact hit
*across* the ray, in float32 spacings of the hit's coordinates in the frame the kernel
traces in (:func:`sphere_patch.tools.probes.across_ray_ulps`).

    .venv/bin/python scripts/kernel_leaks.py [--rays N] [--list] mesh [mesh ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from pinholes import CHUNK, corpus_files, shape_scene  # noqa: E402


def classify(path, rays, listing=False, seed=22):
    import sphere_patch as sp
    from sphere_patch.mesh.prepare import read_mesh_file
    from sphere_patch.tools.probes import (PINHOLE_SLACK, TRANSVERSAL_COS, _probe_targets, _traced,
                                           across_ray_ulps, kernel_pinholes, pinhole_rays)
    from sphere_patch.mitsuba.query import scene_geometry
    from sphere_patch.trace.records import INVALID
    from sphere_patch.mesh.topology import position_topology

    v, f, _, _ = read_mesh_file(path)
    closed = position_topology(v, f)["closed"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        scene = shape_scene(path)
    m = scene.shapes()[0].patch_mesh
    ps = scene_geometry(scene, sp.mitsuba.registry.shape_class()).ps
    frame = ps.frame_origin
    D = m.prepared.bbox_diagonal
    counts = {}
    for a in range(0, rays, CHUNK):
        n = min(CHUNK, rays - a)
        o, d, L, cos, rim = pinhole_rays(m, n, seed + a, closed, return_boundary=True)
        idx = np.flatnonzero(kernel_pinholes(scene, o, d, L) & ~rim)
        o32, d32 = o[idx].astype(np.float32), d[idx].astype(np.float32)
        d32 /= np.linalg.norm(d32, axis=1, keepdims=True)
        ex = m.intersect(o32.astype(np.float64), d32.astype(np.float64))
        with np.errstate(invalid="ignore"):
            shared = ~ex.mask | (ex.t > L[idx] + PINHOLE_SLACK * D)
        kind = np.where(idx < 3 * n // 10, "vertex", np.where(idx < 6 * n // 10, "edge", "interior"))
        steep = cos[idx] >= TRANSVERSAL_COS
        for s, sh, k in zip(steep, shared, kind):
            key = ("transversal" if s else "grazing", "shared" if sh else "kernel-only", k)
            counts[key] = counts.get(key, 0) + 1
        if listing and len(idx):
            faces, bary = _probe_targets(np.random.default_rng(seed + a), m.valid, n)[:2]
            res = _traced(scene, ps, o32, d32)
            patch, t = res.patch.numpy(), res.t.numpy()
            with np.errstate(invalid="ignore"):
                across = across_ray_ulps(t, ex.t, np.nan_to_num(ex.point),
                                         np.nan_to_num(ex.normal), d32, frame)
            for j, i in enumerate(idx):
                if shared[j]:
                    continue
                got = "miss" if patch[j] == INVALID else f"patch {patch[j]} t {t[j]:.7g}"
                if patch[j] != INVALID:
                    got += f" ({across[j]:+.2f} ulp across)"
                print(f"  {a + i} {kind[j]} |cos| {cos[i]:.4f} face {faces[i]} b "
                      f"{np.array2string(bary[i], precision=4)}: kernel {got}; exact face "
                      f"{ex.face[j]} t {ex.t[j]:.7g} (target {L[i]:.7g}, slack {PINHOLE_SLACK * D:.3g})")
    return counts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--list", action="store_true", help="print each kernel-only pinhole")
    ap.add_argument("names", nargs="+", help="corpus meshes (file names without extension)")
    args = ap.parse_args(argv)
    import mitsuba as mi

    import sphere_patch as sp

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    print(f"{args.rays} rays per mesh; kernel pinholes off the open rim, by cause")
    print("| mesh | transversal kernel-only (vertex, edge, interior) | grazing kernel-only "
          "(vertex, edge, interior) | transversal shared | grazing shared |")
    print("|---|---:|---:|---:|---:|")
    for path in corpus_files(args.names):
        c = classify(path, args.rays, args.list)

        def row(a, b):
            parts = [c.get((a, b, k), 0) for k in ("vertex", "edge", "interior")]
            return f"{sum(parts)} ({', '.join(map(str, parts))})"

        print(f"| {os.path.basename(path)} | {row('transversal', 'kernel-only')} | "
              f"{row('grazing', 'kernel-only')} | {row('transversal', 'shared')} | "
              f"{row('grazing', 'shared')} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
