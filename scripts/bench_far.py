"""Far from the origin: do rays slip through the smooth surface?

An icosphere (exact normals) at increasing distances from the origin, traced two ways with
rays from a sphere of twice its diagonal, each aimed at a random point of the surface (a
quarter of them on edges):

- the NumPy API (``PatchMesh.intersect``, float64): a slip is a miss, or a hit beyond the
  target by more than (1e-9 of the diagonal + 64 float64 spacings of the position) / |cos|;
- the renderer's float32 kernel (``spherepatch`` shape in a Mitsuba scene, the walk of
  ``spherepatch_path``), against the exact float64 trace of the same float32 rays: a slip is
  a ray that meets the surface but is missed, or hit beyond its exact hit by more than 4
  float32 spacings of 3 diagonals over |cos|.

Counted apart: transversal (|cos| >= 0.05 between ray and surface normal) and grazing. Then
the mean of a small render of the icosphere on a floor, everything moved far away, against
Mitsuba's analytic sphere in the same scene.

    .venv/bin/python scripts/bench_far.py [--rays N] [--offsets 0,1e3,1e4,1e5] [--spp 64]

Prints two Markdown tables on stdout (docs/bench/bench_far.txt holds the default run's);
writes nothing else. A quick run: ``--rays 2000 --offsets 0,1e5 --spp 1``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import warnings

import numpy as np

import sphere_patch as sp
from sphere_patch.mitsuba.native_shape import drjit_route
from sphere_patch.tools.probes import kernel_slips, rays_at_surface

CASES = [(1.0, 0.0), (1.0, 1e3), (1.0, 1e4), (1.0, 1e5), (1e-4, 0.0), (1e-4, 1e5)]


def icosphere(radius):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    v = np.asarray(ico.vertices, np.float64)
    return v, np.asarray(ico.faces), v / np.linalg.norm(v, axis=1, keepdims=True)


def api_slips(v, f, n, offset, rays):
    m = sp.PatchMesh(v + offset, f, n)
    o, d, L, cos = rays_at_surface(m, rays, seed=11)         # |cos| at the target
    hit = m.intersect(o, d)
    tol = 1e-9 * m.prepared.bbox_diagonal + 64 * np.spacing(offset + m.prepared.bbox_diagonal)
    slip = ~hit.mask | (hit.t > L + tol / np.maximum(cos, 1e-12))
    return (slip & (cos >= 0.05)).sum(), (slip & (cos < 0.05)).sum()


def kernel(v, f, n, offset, rays, tmp):
    import mitsuba as mi
    import trimesh

    path = os.path.join(tmp, "ico.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path)
    with drjit_route():   # the walk's kernel, which kernel_slips traces
        scene = mi.load_dict({"type": "scene", "obj": {
            "type": "spherepatch", "filename": path, "bsdf": {"type": "diffuse"},
            "to_world": mi.ScalarTransform4f().translate([offset] * 3)}})
    o, d, _, _ = rays_at_surface(scene.shapes()[0].patch_mesh, rays, seed=11)
    slip, cos, meets = kernel_slips(scene, o, d)
    return (slip & (cos >= 0.05)).sum(), (slip & (cos < 0.05)).sum(), meets.sum()


def render_means(tmp, offsets=(0.0, 1e3, 1e4, 1e5), spp=64):
    """Mean of a 96x96 render of a unit icosphere (exact normals) on a floor under a point
    light, everything moved by ``offset``: the spherepatch shape under spherepatch_path and
    Mitsuba's analytic sphere under path, same seed."""
    import mitsuba as mi
    import trimesh

    v, f, n = icosphere(1.0)
    path = os.path.join(tmp, "ico_render.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path)
    T = mi.ScalarTransform4f()
    out = {}
    for offset in offsets:
        for kind, integrator in (("spherepatch", "spherepatch_path"), ("sphere", "path")):
            obj = {"type": kind, "to_world": T.translate([offset] * 3),
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.7}}}
            if kind == "spherepatch":
                obj["filename"] = path
            scene = mi.load_dict({
                "type": "scene", "integrator": {"type": integrator, "max_depth": 4},
                "sensor": {"type": "perspective", "fov": 40,
                           "to_world": T.look_at(origin=[offset + 0.5, offset + 1.0, offset + 4.0],
                                                 target=[offset] * 3, up=[0, 1, 0]),
                           "film": {"type": "hdrfilm", "width": 96, "height": 96,
                                    "rfilter": {"type": "box"}},
                           "sampler": {"type": "independent", "sample_count": spp}},
                "obj": obj,
                "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                          "to_world": T.translate([offset, offset - 1.0, offset])
                          .rotate([1, 0, 0], -90).scale(5)},
                "light": {"type": "point", "position": [offset + 2, offset + 3, offset + 2],
                          "intensity": {"type": "rgb", "value": 30}},
                "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.2}}})
            image = np.array(mi.render(scene, seed=1))[..., :3]
            out[kind, offset] = (float(image.mean()), int(np.isnan(image).sum()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=1_000_000, help="rays per case")
    ap.add_argument("--offsets", default="0,1e3,1e4,1e5",
                    help="comma-separated distances from the origin: the cases and renders "
                         "at these only")
    ap.add_argument("--spp", type=int, default=64, help="samples per pixel of the renders")
    args = ap.parse_args(argv)
    offsets = [float(x) for x in args.offsets.split(",")]
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    warnings.simplefilter("ignore", sp.MeshWarning)
    print(f"{args.rays} rays per case; slips transversal / grazing")
    print("| icosphere | at | NumPy API (float64) | render kernel (float32) | rays meeting it (float32) |")
    print("|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for radius, offset in [c for c in CASES if c[1] in offsets]:
            v, f, n = icosphere(radius)
            a = api_slips(v, f, n, offset, args.rays)
            k = kernel(v, f, n, offset, args.rays, tmp)
            print(f"| radius {radius:g} | {offset:g} | {a[0]} / {a[1]} | {k[0]} / {k[1]} | {k[2]} |",
                  flush=True)
        means = render_means(tmp, offsets, args.spp)
    print(f"\nRender means (96x96, {args.spp} spp, seed 1; NaN pixels):")
    print("| at | spherepatch under spherepatch_path | analytic sphere under path |")
    print("|---:|---:|---:|")
    for offset in sorted({o for _, o in means}):
        a, b = means["spherepatch", offset], means["sphere", offset]
        print(f"| {offset:g} | {a[0]:.4f} ({a[1]}) | {b[0]:.4f} ({b[1]}) |")


if __name__ == "__main__":
    sys.exit(main())
