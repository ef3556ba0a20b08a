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

    .venv/bin/python scripts/bench_far.py [--rays N]      (output: docs/bench/bench_far.txt)
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import warnings

import numpy as np

import sphere_patch as sp

CASES = [(1.0, 0.0), (1.0, 1e3), (1.0, 1e4), (1.0, 1e5), (1e-4, 0.0), (1e-4, 1e5)]


def icosphere(radius):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    v = np.asarray(ico.vertices, np.float64)
    return v, np.asarray(ico.faces), v / np.linalg.norm(v, axis=1, keepdims=True)


def rays_at_surface(m, rays, seed):
    rng = np.random.default_rng(seed)
    c = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    D = m.prepared.bbox_diagonal
    b = rng.dirichlet([1.0, 1.0, 1.0], rays)
    k = rays // 4                               # a quarter of the targets on edges
    b[np.arange(k), rng.integers(0, 3, k)] = 0.0
    b[:k] /= b[:k].sum(axis=1, keepdims=True)
    faces = rng.integers(0, m.face_count, rays)
    target = m.evaluate(faces, b)
    o = rng.normal(size=(rays, 3))
    o = c + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = target - o
    L = np.linalg.norm(d, axis=1)
    d /= L[:, None]
    return o, d, L, np.abs(np.einsum("ij,ij->i", m.normal(faces, b), d))


def api_slips(v, f, n, offset, rays):
    m = sp.PatchMesh(v + offset, f, n)
    o, d, L, cos = rays_at_surface(m, rays, seed=11)         # |cos| at the target
    hit = m.intersect(o, d)
    tol = 1e-9 * m.prepared.bbox_diagonal + 64 * np.spacing(offset + m.prepared.bbox_diagonal)
    slip = ~hit.mask | (hit.t > L + tol / np.maximum(cos, 1e-12))
    return (slip & (cos >= 0.05)).sum(), (slip & (cos < 0.05)).sum()


def kernel_slips(v, f, n, offset, rays, tmp):
    import drjit as dr
    import mitsuba as mi
    import trimesh

    from sphere_patch.integrator import scene_geometry
    from sphere_patch.intersect import INVALID, trace
    from sphere_patch.plugins import shape_class

    path = os.path.join(tmp, "ico.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path)
    scene = mi.load_dict({"type": "scene", "obj": {
        "type": "spherepatch", "filename": path, "bsdf": {"type": "diffuse"},
        "to_world": mi.ScalarTransform4f().translate([offset] * 3)}})
    geo = scene_geometry(scene, shape_class())
    m = scene.shapes()[0].patch_mesh
    o, d, _, _ = rays_at_surface(m, rays, seed=11)
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    exact = m.intersect(o32.astype(np.float64), d32.astype(np.float64))
    res = trace(scene, geo.ps, mi.Point3f(o32.T), mi.Vector3f(d32.T), 0.0, mi.Float(dr.inf), True)
    hit, t = (res.patch != INVALID).numpy(), res.t.numpy().astype(np.float64)
    scale = np.linalg.norm(d32.astype(np.float64), axis=1)
    cos = np.abs(np.einsum("ij,ij->i", np.nan_to_num(exact.normal), d32 / scale[:, None]))
    delta = 4 * np.spacing(np.float32(3 * m.prepared.bbox_diagonal))
    with np.errstate(invalid="ignore"):                          # inf - inf where missed
        slip = exact.mask & (~hit | ((t - exact.t * scale) * cos > delta))
    return (slip & (cos >= 0.05)).sum(), (slip & (cos < 0.05)).sum(), exact.mask.sum()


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
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.plugins.register()
    warnings.simplefilter("ignore", sp.MeshWarning)
    print(f"{args.rays} rays per case; slips transversal / grazing")
    print("| icosphere | at | NumPy API (float64) | render kernel (float32) | rays meeting it (float32) |")
    print("|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for radius, offset in CASES:
            v, f, n = icosphere(radius)
            a = api_slips(v, f, n, offset, args.rays)
            k = kernel_slips(v, f, n, offset, args.rays, tmp)
            print(f"| radius {radius:g} | {offset:g} | {a[0]} / {a[1]} | {k[0]} / {k[1]} | {k[2]} |",
                  flush=True)
        means = render_means(tmp)
    print("\nRender means (96x96, 64 spp, seed 1; NaN pixels):")
    print("| at | spherepatch under spherepatch_path | analytic sphere under path |")
    print("|---:|---:|---:|")
    for offset in sorted({o for _, o in means}):
        a, b = means["spherepatch", offset], means["sphere", offset]
        print(f"| {offset:g} | {a[0]:.4f} ({a[1]}) | {b[0]:.4f} ({b[1]}) |")


if __name__ == "__main__":
    sys.exit(main())
