"""The device check of the CUDA variants: does the same code give the same surface and the
same images on a GPU as on the CPU?

Run on a machine with an NVIDIA GPU (the tests never need one; the suite runs on LLVM):

    .venv/bin/python scripts/check_cuda.py [--variant cuda_ad_rgb] [--rays N]
                                            (output: docs/bench/check_cuda.txt)

In the chosen variant, for an icosphere with exact normals (its smooth surface is the sphere):

1. the float64 NumPy API (``PatchMesh.intersect``): every ray aimed at the surface hits it,
   at the analytic sphere's distance within 1e-9 of the diagonal over |cos|;
2. the renderer's float32 kernel (``spherepatch_path``'s walk): no ray that the exact trace
   sees meet the surface slips through (``probes.kernel_slips``), on the icosphere and spot;
3. images, by the block statistics of the render tests (``tests/helpers.py``: 16 passes per
   image, |t| < 6 per 8x8 block): the exact shape under ``spherepatch_path`` and the
   tessellated shape under ``path`` and under ``volpath`` (glass around an absorbing medium)
   against Mitsuba's analytic ``sphere`` in the same variant, and a 2% larger sphere told
   apart by the same statistic (the check's power).

Prints one line per check (ok or FAIL) and writes them to --out (default
docs/bench/check_cuda.txt). Exit status 1 when any check fails. ``--variant llvm_ad_rgb``
runs the same checks on the CPU; a quick run: ``--variant llvm_ad_rgb --rays 2000
--out /tmp/check_cuda.txt`` (the image checks keep their statistics' sizes).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def icosphere_file(directory):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(ico.vertices, dtype=np.float64)
    path = os.path.join(directory, "ico.ply")
    trimesh.Trimesh(v, ico.faces, vertex_normals=v / np.linalg.norm(v, axis=1, keepdims=True),
                    process=False).export(path, vertex_normal=True)
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", default="cuda_ad_rgb")
    p.add_argument("--rays", type=int, default=200_000)
    p.add_argument("--out", default=os.path.join(ROOT, "docs", "bench", "check_cuda.txt"))
    a = p.parse_args(argv)

    import mitsuba as mi
    import sphere_patch as sp

    mi.set_variant(a.variant)
    sp.register()
    from sphere_patch.tools.probes import kernel_slips, rays_at_surface
    from tests.helpers import PASSES, T_LIMIT, block_t, passes, studio_scene

    lines, failed = [f"# scripts/check_cuda.py --variant {a.variant} --rays {a.rays}",
                     f"# {time.strftime('%Y-%m-%d %H:%M')}, mitsuba {mi.__version__}"], []

    def report(name, ok, detail):
        lines.append(f"{'ok  ' if ok else 'FAIL'} {name}: {detail}")
        print(lines[-1], flush=True)
        if not ok:
            failed.append(name)

    tmp = tempfile.mkdtemp()
    ico = icosphere_file(tmp)
    spot = os.path.join(ROOT, "scenes", "meshes", "spot.obj")

    # 1. the float64 API against the analytic sphere (from float64 arrays: the PLY's float32
    # rounding would move the surface off the unit sphere by ~6e-8)
    import trimesh
    v = np.asarray(trimesh.creation.icosphere(subdivisions=2).vertices, dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    m = sp.PatchMesh(v, trimesh.creation.icosphere(subdivisions=2).faces, v)
    o, d, L, cos = rays_at_surface(m, a.rays, seed=1)
    hit = m.intersect(o, d)
    b = np.einsum("ij,ij->i", o, d)                     # |o + t d| = 1, nearest root
    # (the discriminant, >= 0 for a ray aimed at the sphere, can round below 0 when tangent)
    t_exact = -b - np.sqrt(np.maximum(b * b - (np.einsum("ij,ij->i", o, o) - 1.0), 0.0))
    D = m.prepared.bbox_diagonal
    err = np.abs(hit.t - t_exact) * np.maximum(cos, 1e-3) / D
    missed = int((~hit.mask).sum())
    report("float64 API, icosphere", missed == 0 and err.max() <= 1e-9,
           f"{missed} of {a.rays} missed, largest |t - t_sphere| |cos| / diagonal {err.max():.2e}")

    # 2. the float32 render kernel, no slips
    from sphere_patch.mitsuba.native_shape import drjit_route

    for name, path in (("icosphere", ico), ("spot", spot)):
        with drjit_route():   # (the CUDA variants' route; on the CPU the native shape's else)
            scene = mi.load_dict({"type": "scene", "integrator": {"type": "spherepatch_path"},
                                  "obj": {"type": "spherepatch", "filename": path,
                                          "bsdf": {"type": "diffuse"}}})
        mm = sp.PatchMesh.load(path)
        o, d, L, cos = rays_at_surface(mm, a.rays, seed=2)
        slip, c, seen = kernel_slips(scene, o, d)
        report(f"float32 kernel, {name}", not (slip & (c >= 0.05)).any(),
               f"{int((slip & (c >= 0.05)).sum())} transversal and {int((slip & (c < 0.05)).sum())}"
               f" grazing slips in {int(seen.sum())} rays that meet the surface")

    # 3. images against Mitsuba's analytic sphere, in this variant
    diffuse = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}}
    glass = {"type": "dielectric", "int_ior": 1.5}
    absorbing = {"type": "homogeneous", "albedo": 0.0, "scale": 2.0,
                 "sigma_t": {"type": "rgb", "value": [0.1, 0.45, 0.8]}}
    cases = [("exact, spherepatch_path vs path", {"type": "spherepatch", "filename": ico, "bsdf": diffuse},
              {"type": "spherepatch_path", "max_depth": 6}, {"type": "path", "max_depth": 6}, diffuse, {}),
             ("tessellated, path", {"type": "spherepatch", "filename": ico, "mode": "tessellated",
                                    "max_error_rel": 1e-4, "bsdf": diffuse},
              {"type": "path", "max_depth": 6}, {"type": "path", "max_depth": 6}, diffuse, {}),
             ("tessellated, volpath glass + medium",
              {"type": "spherepatch", "filename": ico, "mode": "tessellated", "max_error_rel": 1e-4,
               "bsdf": glass, "interior": absorbing},
              {"type": "volpath", "max_depth": 8}, {"type": "volpath", "max_depth": 8}, glass,
              {"interior": absorbing})]
    for name, obj, ours_int, ref_int, bsdf, extra in cases:
        t0 = time.perf_counter()
        ref = passes(studio_scene({"type": "sphere", "bsdf": bsdf, **extra}, ref_int), 4, 0)
        ours = passes(studio_scene(obj, ours_int), 4, 1000)
        bigger = passes(studio_scene({"type": "sphere", "radius": 1.02, "bsdf": bsdf, **extra},
                                     ref_int), 4, 2000)
        t_ours, t_big = np.abs(block_t(ours, ref)).max(), np.abs(block_t(bigger, ref)).max()
        ok = bool(np.isfinite(ours).all() and t_ours < T_LIMIT and t_big > T_LIMIT)
        report(f"image, {name}", ok, f"max block |t| {t_ours:.2f} (limit {T_LIMIT}), 2% larger "
               f"sphere {t_big:.1f}; {PASSES} passes x 4 spp, {time.perf_counter() - t0:.0f} s")

    lines.append(f"# {len(failed)} failed" + (": " + ", ".join(failed) if failed else ""))
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
