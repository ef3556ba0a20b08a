"""Pinholes in the smooth surfaces of the real-mesh corpus (``data/corpus``, SOURCES.md).

Per mesh, rays from a sphere of twice the diagonal aimed at vertices, edge points, interior
points and (closed meshes) points 1e-3 of the diagonal just inside
(:func:`sphere_patch.tools.probes.pinhole_rays`), traced two ways on the surface the
``spherepatch`` shape builds from the file (file normals, the automatic repairs):

- the NumPy API, ``PatchMesh.intersect`` (float64);
- the renderer's float32 kernel, the walk of ``spherepatch_path``.

A pinhole is a miss, or a hit beyond the target by more than 1e-4 of the diagonal; counted
apart: transversal (|cos| >= 0.05 between ray and surface normal at the target) / grazing.

On open meshes the probes aimed at a vertex or edge point of the open boundary (the rim)
are counted apart too: a ray aimed exactly at the rim of an open surface passes on the side
its float32 rounding picks, on a native Mitsuba mesh as on ours, so a miss there says
nothing. The same probes are traced once more aimed a float32-derived distance inside the
rim (:func:`sphere_patch.tools.probes.rim_inset_of`: the ray's rounding displacement over
|cos| >= 0.05 and the face's smallest height, plus twice the float32 root's barycentric
uncertainty), where they must hit: column "moved inside the rim" (transversal / grazing
pinholes, API then kernel, of the rim probes). No probe is dropped.
Then the other way round, N/4 rays aimed 1e-4 of the diagonal off the surface
(:func:`sphere_patch.tools.probes.near_miss_rays`): false hits of the kernel, where the exact
float64 trace of the same float32 rays sees no surface or sees it farther by more than 1e-4
of the diagonal (a leak must not be closed by seeing surface that is not there).

The kernel's pinholes are split by what the exact (float64) trace of the *same float32
ray* does (:func:`sphere_patch.tools.probes.rounded_ray_pinholes`): "the float32 ray holes in
float64 too" (the rounding moved the ray ~3e-7 of the diagonal, and a line that close to
tangent truly passes the surface, or meets it only farther on: no tracer of that ray can
do better) and "kernel-only" (the kernel's fault); the two add up to the kernel's count.
Of the kernel-only ones, those whose hit lies off the exact hit of the same float32 ray by
more than float32 rounding allows (:func:`sphere_patch.tools.probes.kernel_slips`: 4 float32
spacings of 3 diagonals across the ray) are counted once more: the rest are depth errors
at the float32 resolution of a grazing crossing (~1e-7 across the ray over |cos|).

``--native SEGMENTS``: the reference the rule "behave like Mitsuba" asks for, instead of
the table above. Mitsuba's own trace (``scene.ray_intersect_preliminary``, float32,
Embree) of a native mesh, the file's triangles (0) or the smooth surface tessellated
(``PatchMesh.tessellate(SEGMENTS)``), under the same probe aimed at points of those
triangles (:func:`sphere_patch.tools.probes.flat_pinhole_rays`; at a vertex or edge point
|cos| is taken against all the faces meeting there, 0 where the ray enters through one
and leaves through another), its pinholes split likewise by a float64 Moller-Trumbore
trace of the same float32 rays (:func:`sphere_patch.tools.probes.flat_rounded_ray_pinholes`).
By default Mitsuba 3.9.1 builds its Embree scene without ``RTC_SCENE_FLAG_ROBUST`` (the
scene property ``embree_use_robust_intersections``, false unless set; ``--robust`` sets
it), a traversal that is not watertight: rays aimed exactly at vertices and edge points
slip through.

    .venv/bin/python scripts/pinholes.py [--rays N] [--crease-angle DEG] [--list] [mesh names]
    .venv/bin/python scripts/pinholes.py --native SEGMENTS [--rays N] [mesh names]

Prints one Markdown table on stdout (docs/bench/pinholes.txt holds the default runs', with the command at the top); writes nothing else. A quick run:
``--rays 2000 cuboid``.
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
from sphere_patch.mesh.prepare import read_mesh_file
from sphere_patch.mesh.topology import position_topology
from sphere_patch.mitsuba.native_shape import drjit_route
from sphere_patch.tools.probes import (PINHOLE_SLACK, TRANSVERSAL_COS, api_pinholes,
                                       flat_pinhole_rays, flat_rounded_ray_pinholes,
                                       kernel_false_hits, kernel_pinholes, kernel_slips,
                                       mitsuba_mesh_scene, mitsuba_pinholes, near_miss_rays,
                                       pinhole_rays, rounded_ray_pinholes)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "data", "corpus")
CHUNK = 250_000          # rays per trace call (bounds one Dr.Jit launch's memory)


def corpus_files(names=()):
    files = sorted(f for f in glob.glob(os.path.join(CORPUS, "*")) if not f.endswith(".md"))
    if names:   # in the order given
        by_name = {os.path.splitext(os.path.basename(f))[0]: f for f in files}
        files = [by_name[n] for n in names if n in by_name]
    return files


def shape_scene(path, crease_angle=None, method="paper"):
    import mitsuba as mi

    shape = {"type": "spherepatch", "filename": path, "bsdf": {"type": "diffuse"},
             "method": method}
    if crease_angle is not None:
        shape["crease_angle"] = float(crease_angle)
    return mi.load_dict({"type": "scene", "obj": shape})


def _loaded(path, crease_angle=None):
    """(scene, its PatchMesh, the file's faces, closed by position) for one corpus mesh."""
    v, f, _, _ = read_mesh_file(path)
    closed = position_topology(v, f)["closed"]
    with warnings.catch_warnings(), drjit_route():   # the walk's kernel and the PatchMesh
        warnings.simplefilter("ignore", sp.MeshWarning)
        scene = shape_scene(path, crease_angle)
    return scene, scene.shapes()[0].patch_mesh, f, closed


def probe(path, rays, seed=22, crease_angle=None):
    """Counts for one mesh: dict with faces, closed, repairs, and per API (transversal,
    grazing) pinholes and the rays traced."""
    scene, m, f, closed = _loaded(path, crease_angle)
    out = {"faces": len(f), "closed": closed, "repairs": len(m.prepared.repairs),
           "api": np.zeros(2, np.int64), "kernel": np.zeros(2, np.int64), "rays": 0,
           "boundary": np.zeros(2, np.int64), "inset": np.zeros((2, 2), np.int64),
           "rim_rays": 0, "rounded": np.zeros(2, np.int64), "kernel_only": np.zeros(2, np.int64),
           "slips": np.zeros(2, np.int64)}
    for a in range(0, rays, CHUNK):
        n = min(CHUNK, rays - a)
        o, d, L, cos, on_boundary = pinhole_rays(m, n, seed + a, closed, return_boundary=True)
        steep = cos >= TRANSVERSAL_COS
        for i, (key, holes) in enumerate((("api", api_pinholes(m, o, d, L)),
                                          ("kernel", kernel_pinholes(scene, o, d, L)))):
            out[key] += [np.count_nonzero(holes & steep), np.count_nonzero(holes & ~steep)]
            out["boundary"][i] += np.count_nonzero(holes & on_boundary)
        k = np.flatnonzero(holes)      # the kernel's: does the float32 ray itself still meet?
        rounded = np.zeros(n, bool)
        rounded[k] = rounded_ray_pinholes(m, o[k], d[k], L[k])
        for key, sel in (("rounded", holes & rounded), ("kernel_only", holes & ~rounded)):
            out[key] += [np.count_nonzero(sel & steep), np.count_nonzero(sel & ~steep)]
        k = np.flatnonzero(holes & ~rounded)   # ... and of the kernel's own: beyond rounding?
        if len(k):
            slips = np.zeros(n, bool)
            slips[k] = kernel_slips(scene, o[k], d[k])[0]
            out["slips"] += [np.count_nonzero(slips & steep), np.count_nonzero(slips & ~steep)]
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


def list_api_pinholes(path, rays, seed=22, crease_angle=None):
    """``--list``: one line per pinhole of the NumPy API (the rays of :func:`probe`, the same
    seeds): the ray's chunk seed and index (``pinhole_rays(m, CHUNK, seed, ...)[index]``),
    |cos| at the target, whether it aims at the open boundary, and what the API found
    instead: the patch hit and how far beyond the target (in diagonals), and whether that
    patch is hard (hulls.hard_patches) or folds (sheets.folding_patches); -1 for a miss."""
    from sphere_patch.trace import hulls, sheets

    _, m, _, closed = _loaded(path, crease_angle)
    folds = sheets.folding_patches(m)
    hard = hulls.hard_patches(m, folds)
    diag = m.prepared.bbox_diagonal
    print(f"# {os.path.basename(path)}: NumPy API pinholes in {rays} rays")
    print("| chunk seed | index | cos | rim | patch hit | beyond / diagonal | hard | folds |")
    print("|---:|---:|---:|---|---:|---:|---|---|")
    for a in range(0, rays, CHUNK):
        n = min(CHUNK, rays - a)
        o, d, L, cos, on_boundary = pinhole_rays(m, n, seed + a, closed, return_boundary=True)
        k = np.flatnonzero(api_pinholes(m, o, d, L))
        hit = m.intersect(o[k], d[k])
        for j, i in enumerate(k):
            face = int(hit.face[j]) if hit.mask[j] else -1
            beyond = f"{(hit.t[j] - L[i]) / diag:.2e}" if hit.mask[j] else "miss"
            flags = (str(bool(hard[face])), str(bool(folds[face]))) if face >= 0 else ("-", "-")
            print(f"| {seed + a} | {i} | {cos[i]:.3f} | {'yes' if on_boundary[i] else 'no'} | "
                  f"{face} | {beyond} | {flags[0]} | {flags[1]} |", flush=True)


def native_probe(path, rays, segments, seed=22, robust=False):
    """The reference: Mitsuba's own float32 trace of a native mesh under the same probe,
    the mesh the file's triangles (``segments`` 0) or the smooth surface tessellated
    (``PatchMesh.tessellate(segments)``), the rays aimed at points of those triangles
    (:func:`sphere_patch.tools.probes.flat_pinhole_rays`). Embree's traversal is watertight:
    a miss there is the ray's float32 rounding or Embree's float32 arithmetic, which the
    float64 trace of the same float32 rays (probes.flat_rounded_ray_pinholes) tells apart."""
    v, f, _, _ = read_mesh_file(path)
    closed = position_topology(v, f)["closed"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sp.MeshWarning)
        m = sp.PatchMesh.load(path)
        if segments:
            t = m.tessellate(segments)
            V, F = np.asarray(t.vertices), np.asarray(t.faces)
        else:
            V, F = m.vertices, m.faces[m.valid]
    V = V.astype(np.float32).astype(np.float64)        # the positions Mitsuba holds
    scene = mitsuba_mesh_scene(V, F, robust)
    D = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    out = {"triangles": len(F), "closed": closed, "rays": 0, "boundary": 0,
           "at": np.zeros(3, np.int64),
           **{k: np.zeros(2, np.int64) for k in ("mitsuba", "rounded", "tracer_only")}}
    for a in range(0, rays, CHUNK):
        n = min(CHUNK, rays - a)
        o, d, L, cos, on_boundary = flat_pinhole_rays(V, F, n, seed + a, closed,
                                                      return_boundary=True)
        steep = cos >= TRANSVERSAL_COS
        holes = mitsuba_pinholes(scene, o, d, L, D)
        k = np.flatnonzero(holes)
        rounded = np.zeros(n, bool)
        rounded[k] = flat_rounded_ray_pinholes(V, F, o[k], d[k], L[k], D)
        for key, sel in (("mitsuba", holes), ("rounded", holes & rounded),
                         ("tracer_only", holes & ~rounded)):
            out[key] += [np.count_nonzero(sel & steep), np.count_nonzero(sel & ~steep)]
        out["boundary"] += np.count_nonzero(holes & on_boundary)
        at = np.searchsorted([3 * n // 10, 6 * n // 10], np.arange(n), side="right")
        out["at"] += np.bincount(at[holes & steep], minlength=3)  # vertex, edge, other probes
        out["rays"] += n
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--crease-angle", type=float, default=None)
    ap.add_argument("--native", type=int, default=None, metavar="SEGMENTS",
                    help="instead: the reference, native Mitsuba meshes (0: the file's "
                         "triangles; N: PatchMesh.tessellate(N)) under the same probe")
    ap.add_argument("--robust", action="store_true",
                    help="with --native: the scene's embree_use_robust_intersections on "
                         "(Mitsuba's default is off)")
    ap.add_argument("--shells", default=None, metavar="T[:K]",
                    help="the prisms' per-patch choice with THICKNESS = T (and LEVELS up to K "
                         "only) instead of the module's (scripts/bench_shells.set_shell_setting)")
    ap.add_argument("--list", action="store_true",
                    help="instead: list each pinhole of the NumPy API (list_api_pinholes)")
    ap.add_argument("names", nargs="*", help="corpus meshes (file names without extension)")
    args = ap.parse_args(argv)
    if args.shells:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from bench_shells import set_shell_setting

        set_shell_setting(args.shells)   # for the rest of the process
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    sp.mitsuba.plugins.register()
    if args.native is not None:
        return native_table(args)
    if args.list:
        for path in corpus_files(args.names):
            list_api_pinholes(path, args.rays, crease_angle=args.crease_angle)
        return
    print(f"{args.rays} rays per mesh, crease_angle {args.crease_angle}"
          f"{'' if not args.shells else f', prisms chosen with --shells {args.shells}'}; "
          "pinholes transversal / grazing")
    print("| mesh | faces | closed | repairs | NumPy API (float64) | render kernel (float32) "
          "| of the kernel's: the float32 ray holes in float64 too | kernel-only "
          "| of those: off the exact hit beyond float32 rounding | of them aimed at the open boundary (API, kernel) | those moved inside the rim: "
          "API, kernel | kernel false hits | s |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for path in corpus_files(args.names):
        t0 = time.perf_counter()
        r = probe(path, args.rays, crease_angle=args.crease_angle)
        name = os.path.basename(path)
        (a1, a2), (k1, k2) = r["inset"]
        inset = (f"{a1} / {a2}, {k1} / {k2} of {r['rim_rays']}" if r["rim_rays"] else "-")
        print(f"| {name} | {r['faces']} | {'yes' if r['closed'] else 'no'} | {r['repairs']} | "
              f"{r['api'][0]} / {r['api'][1]} | {r['kernel'][0]} / {r['kernel'][1]} | "
              f"{r['rounded'][0]} / {r['rounded'][1]} | "
              f"{r['kernel_only'][0]} / {r['kernel_only'][1]} | "
              f"{r['slips'][0]} / {r['slips'][1]} | "
              f"{r['boundary'][0]}, {r['boundary'][1]} | {inset} | {r['false']} of {r['near']} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)


def native_table(args):
    what = ("the file's triangles" if args.native == 0
            else f"PatchMesh.tessellate({args.native})")
    what += (", embree_use_robust_intersections true" if args.robust
             else ", Mitsuba's default scene (embree_use_robust_intersections false)")
    print(f"{args.rays} rays per mesh; native Mitsuba meshes ({what}), rays aimed at their "
          f"triangles, pinholes transversal / grazing (|cos| against the face normal, "
          f"{TRANSVERSAL_COS}; slack {PINHOLE_SLACK} of the diagonal)")
    print("| mesh | triangles | closed | Mitsuba (float32, Embree) | of them: the float32 ray "
          "holes in float64 too | Mitsuba-only | Mitsuba's transversal: aimed at vertices, "
          "edge points, elsewhere | of them aimed at the open boundary | s |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for path in corpus_files(args.names):
        t0 = time.perf_counter()
        r = native_probe(path, args.rays, args.native, robust=args.robust)
        (m1, m2), (r1, r2), (o1, o2) = r["mitsuba"], r["rounded"], r["tracer_only"]
        print(f"| {os.path.basename(path)} | {r['triangles']} | "
              f"{'yes' if r['closed'] else 'no'} | {m1} / {m2} | {r1} / {r2} | {o1} / {o2} | "
              f"{', '.join(map(str, r['at']))} | {r['boundary']} | {time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
