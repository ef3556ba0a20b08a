"""Hits of rays leaving the surface, to compare two versions of the walk on the same rays.

Per mesh (spot, avocado) and shell (today's per-patch k; k = 2 on every patch), 200,000
rays spawned on the surface (random patch and barycentrics, random directions to both
sides, off the surface along the normal as Mitsuba's ``spawn_ray``, told their departure),
traced by the renderer's float32 walk for the nearest hit and as shadow rays (``any_hit``);
their t, patch and Newton iterations are written to an ``.npz``. ``--compare A B`` prints,
per case, how many rays end differently (another patch, or t apart by more than 1e-6) and
the Newton iterations per ray of both. To compare with another tree, run the first step
with that tree's package first on the path. Not a test: run it by hand.

    PYTHONPATH=/path/to/other/tree .venv/bin/python scripts/leaving_rays.py before.npz
    .venv/bin/python scripts/leaving_rays.py after.npz
    .venv/bin/python scripts/leaving_rays.py --compare before.npz after.npz
"""

from __future__ import annotations

import argparse
import os
import warnings

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESHES = ("scenes/meshes/spot.obj", "data/corpus/avocado.obj")


def trace_all(path, n=200_000):
    import drjit as dr
    import mitsuba as mi

    import sphere_patch as sp

    mi.set_variant("llvm_ad_rgb")
    from sphere_patch.trace.hulls import build_hulls
    from sphere_patch.trace.intersect import Origin, trace
    from sphere_patch.trace.tracer import Tracer

    out = {}
    for name in MESHES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = sp.PatchMesh.load(os.path.join(ROOT, name))
        for k in (None, 2):
            tracer = Tracer(m, hulls=build_hulls(m, subdivisions=k), double=False)
            rng = np.random.default_rng(8)
            fid = rng.integers(0, m.face_count, n)
            fid = fid[m.valid[fid]]
            b = rng.dirichlet(np.ones(3), len(fid))
            p, nrm = m.evaluate(fid, b), m.normal(fid, b)
            d = rng.normal(size=p.shape)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            side = np.sign(np.einsum("ij,ij->i", d, nrm))
            o = p + ((1 + np.abs(p).max(axis=1)) * 1500 * 2.0 ** -24 * side)[:, None] * nrm
            origin = Origin(mi.UInt32(fid.astype(np.uint32)), mi.Float(b[:, 0]),
                            mi.Float(b[:, 1]), mi.Vector3f(nrm.T.astype(np.float32)))
            for any_hit in (False, True):
                r = trace(tracer.scene, tracer.patchset, mi.Point3f(o.T.astype(np.float32)),
                          mi.Vector3f(d.T.astype(np.float32)), mi.Float(0.0),
                          mi.Float(dr.inf), True, any_hit=any_hit, origin=origin)
                key = f"{os.path.basename(name)} k={k or 'auto'} {'any' if any_hit else 'nearest'}"
                out[key + "|t"] = r.t.numpy()
                out[key + "|patch"] = r.patch.numpy()
                out[key + "|newton"] = r.newton_iterations.numpy()
    np.savez(path, **out)


def compare(a_path, b_path):
    a, b = np.load(a_path), np.load(b_path)
    print("| case | rays | end differently | Newton its per ray, first | second |")
    print("|---|---:|---:|---:|---:|")
    for case in sorted({k.split("|")[0] for k in a.files}):
        ta, tb = a[case + "|t"], b[case + "|t"]
        with np.errstate(invalid="ignore"):   # inf - inf where both miss: equal
            same = (a[case + "|patch"] == b[case + "|patch"]) & (
                (ta == tb) | (np.abs(np.nan_to_num(ta - tb, nan=np.inf)) <= 1e-6))
        print(f"| {case} | {len(ta)} | {np.count_nonzero(~same)} | "
              f"{a[case + '|newton'].mean():.3f} | {b[case + '|newton'].mean():.3f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("output", nargs="?")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    args = ap.parse_args()
    if args.compare:
        compare(*args.compare)
    elif args.output:
        trace_all(args.output)
    else:
        ap.error("give an output file or --compare A B")


if __name__ == "__main__":
    main()
