"""Grazing pinholes on a sphere: Mitsuba's own analytic ``sphere`` against ours (issue 22).

The pinhole probe of ``scripts/pinholes.py`` on the one smooth surface both Mitsuba and
sphere-patch trace natively: the unit sphere. Rays from random points of a sphere of
twice the diagonal (of the bounding box [-1, 1]^3) aimed at random points of the smooth
surface (the same rays aimed at the radial projection of those points for Mitsuba's
sphere), rounded to float32 as a Mitsuba ``Ray3f`` holds them (``probes.rounded_rays``),
traced three ways:

- Mitsuba 3's analytic ``sphere`` shape (``scene.ray_intersect_preliminary``, the variant's
  float32);
- the ``spherepatch`` shape of an icosphere with exact (radial) normals, whose smooth
  surface is that sphere (the paper's construction reproduces it), through the renderer's
  float32 kernel (the walk of ``spherepatch_path``);
- the same shape through the float64 NumPy API (``PatchMesh.intersect``), on the float64 rays.

A pinhole, as in ``scripts/pinholes.py``: a miss, or a hit beyond the target by more than
1e-4 of the diagonal; transversal (|cos| >= 0.05 at the target) / grazing. The float32
tracers' pinholes are split by the exact answer for the *same float32 ray*: "the float32 ray holes in float64 too" (once rounded, the ray meets
the sphere farther than the slack, or not at all: no tracer of that ray can do better) and
the tracer's own (the exact answer: for Mitsuba's sphere the quadratic solved in float64,
for ours the float64 NumPy API, as in ``scripts/pinholes.py``). Of a tracer's own hits, the error across the ray, (t - t_exact) |cos|,
is given in float32 spacings (ulps) of the hit's largest coordinate: where a float32
tracer can place a crossing at all. At |cos| 1e-3 one ulp across is 1000 ulps along the
ray; at a unit sphere seen from 7 units, 1e-4 of the diagonal is 2.9 ulps across at
|cos| 1e-3 and 0.29 at 1e-4.

The s column: seconds of each float32 trace together with its exact (float64) twin.

    .venv/bin/python scripts/grazing_reference.py [--rays N] [--subdivisions S]

Prints one Markdown table on stdout (docs/bench/grazing_reference.txt holds the default run's,
with the command at the top); writes nothing else. A quick run: ``--rays 2000``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

from sphere_patch.tools.probes import across_ray_ulps

CHUNK = 250_000             # rays per trace call (as scripts/pinholes.py)
DIAGONAL = 2.0 * np.sqrt(3.0)


def sphere_rays(m, rays, seed):
    """Rays from random points of the sphere of radius 2 x DIAGONAL aimed at random points
    of the smooth surface of ``m`` (random faces, uniform barycentrics), and the same rays
    aimed at the radial projection of those points onto the exact unit sphere (they differ
    by the float64 surface's own error, a few 1e-8: a grazing ray aimed at one can truly
    miss the other). Returns (o, then per target (unit d, L, |cos| at the target): on
    ``m``, on the sphere)."""
    rng = np.random.default_rng(seed)
    faces = rng.integers(0, len(m.faces), rays)
    bary = rng.dirichlet([1.0, 1.0, 1.0], rays)
    o = rng.normal(size=(rays, 3))
    o *= 2.0 * DIAGONAL / np.linalg.norm(o, axis=1, keepdims=True)
    target = m.evaluate(faces, bary)
    radial = target / np.linalg.norm(target, axis=1, keepdims=True)
    out = [o]
    for p, n in ((target, m.normal(faces, bary)), (radial, radial)):
        d = p - o
        L = np.linalg.norm(d, axis=1)
        d /= L[:, None]
        out.append((d, L, np.abs(np.einsum("ij,ij->i", n, d))))
    return tuple(out)


def counts(t, hit, te, pe, ne, d32, L, cos, slack):
    """A float32 tracer's pinholes (its ``t``, ``hit``) on the float32 rays of direction
    ``d32``, split as the module says by the exact first hit of those rays (``te``, inf
    for none, in units of d32; its point ``pe`` and unit normal ``ne``): dict of
    (transversal, grazing) pairs, the across-ray errors (ulps) of the tracer's own hits and
    those of all its grazing hits on rays the exact trace meets."""
    steep = cos >= 0.05
    with np.errstate(invalid="ignore"):
        holes = ~hit | (t > L + slack)
        rounded = ~(te <= L + slack)              # the float32 ray itself holes
        both = hit & np.isfinite(te)
        across = np.where(both, across_ray_ulps(t, te, pe, ne, d32), np.nan)
    own = holes & ~rounded
    pair = lambda sel: np.array([np.count_nonzero(sel & steep), np.count_nonzero(sel & ~steep)])
    return {"holes": pair(holes), "rounded": pair(holes & rounded), "own": pair(own),
            "own_miss": pair(own & ~hit), "across": across[own & hit],
            "grazing_across": across[both & ~steep]}


def icosphere_scene(subdivisions, folder):
    import mitsuba as mi
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(ico.vertices, np.float64)
    path = os.path.join(folder, "ico.ply")
    trimesh.Trimesh(v, ico.faces, vertex_normals=v / np.linalg.norm(v, axis=1, keepdims=True),
                    process=False).export(path, vertex_normal=True)
    from sphere_patch.mitsuba.native_shape import drjit_route

    with drjit_route():   # the walk's float32 kernel (and the shape's PatchMesh) on any variant
        scene = mi.load_dict({"type": "scene", "obj": {"type": "spherepatch", "filename": path,
                                                       "bsdf": {"type": "diffuse"}}})
    return scene, len(ico.faces)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--subdivisions", type=int, default=2, help="of the icosphere")
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import sphere_patch as sp
    from sphere_patch.tools.probes import float32_and_exact_hits, rounded_rays

    sp.mitsuba.plugins.register()
    native = mi.load_dict({"type": "scene", "s": {"type": "sphere", "radius": 1.0}})
    with tempfile.TemporaryDirectory() as tmp:
        ours, faces = icosphere_scene(args.subdivisions, tmp)
    m = ours.shapes()[0].patch_mesh
    slack = 1e-4 * DIAGONAL
    total = {}
    seconds = {"mitsuba": 0.0, "kernel": 0.0, "api": 0.0}   # (a float32 trace with its exact twin)
    api = np.zeros(2, np.int64)
    grazing = 0
    for a in range(0, args.rays, CHUNK):
        n = min(CHUNK, args.rays - a)
        o, on_ours, on_sphere = sphere_rays(m, n, 22 + a)
        for key, scene, (d, L, cos) in (("mitsuba", native, on_sphere), ("kernel", ours, on_ours)):
            o32, d32 = rounded_rays(o, d)
            t0 = time.perf_counter()
            # (the exact answer: for Mitsuba's sphere the quadratic, for ours the NumPy API)
            t, hit, te, pe, ne = float32_and_exact_hits(scene, o32, d32)
            seconds[key] += time.perf_counter() - t0
            for k, v in counts(t, hit, te, pe, ne, d32, L, cos, slack).items():
                total.setdefault(key, {}).setdefault(k, []).append(v)
        d, L, cos = on_ours
        grazing += np.count_nonzero(cos < 0.05)
        t0 = time.perf_counter()
        hit = m.intersect(o, d)
        seconds["api"] += time.perf_counter() - t0
        with np.errstate(invalid="ignore"):
            holes = ~hit.mask | (hit.t > L + slack)
        api += [np.count_nonzero(holes & (cos >= 0.05)), np.count_nonzero(holes & (cos < 0.05))]
    print(f"{args.rays} rays aimed at the unit sphere from 2 diagonals ({grazing} grazing, "
          f"|cos| < 0.05); pinhole: a miss or a hit beyond the target by > 1e-4 of the "
          f"diagonal ({slack:.2e}); transversal / grazing")
    print("| tracer | pinholes | of them: the float32 ray holes in float64 too | the tracer's own "
          "| of those: misses | own hits off the exact hit across the ray, ulps: median, max "
          "| of them over 1 ulp, over 4 | every grazing hit of a ray the exact trace meets: "
          "across-ray error, ulps: median, 99 %, max | s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    names = {"mitsuba": "Mitsuba `sphere` (float32)",
             "kernel": f"spherepatch kernel (float32), icosphere {args.subdivisions} ({faces} faces)"}
    for key, label in names.items():
        c = {k: (np.concatenate(v) if "across" in k else np.sum(v, axis=0))
             for k, v in total[key].items()}
        pr = lambda p: f"{p[0]} / {p[1]}"
        x = np.abs(c["across"])
        stats = f"{np.median(x):.2f}, {x.max():.2f}" if len(x) else "-"
        g = np.abs(c["grazing_across"])
        every = f"{np.median(g):.2f}, {np.quantile(g, 0.99):.2f}, {g.max():.2f}"
        print(f"| {label} | {pr(c['holes'])} | {pr(c['rounded'])} | {pr(c['own'])} | "
              f"{pr(c['own_miss'])} | {stats} | {np.count_nonzero(x > 1)}, "
              f"{np.count_nonzero(x > 4)} | {every} | {seconds[key]:.1f} |")
    print(f"| spherepatch NumPy API (float64, the float64 rays) | {api[0]} / {api[1]} | - | - | - "
          f"| - | - | - | {seconds['api']:.1f} |")


if __name__ == "__main__":
    sys.exit(main())
