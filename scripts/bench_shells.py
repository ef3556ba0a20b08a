"""Where the walk's time goes, per shell: camera, bounce and shadow rays over shells of
different subdivision, against Mitsuba's Embree on the 8-segment tessellation.

For each mesh and each shell (``auto``: the per-patch choice of
:func:`sphere_patch.trace.hulls.choose_subdivisions`; an integer k: ``build_hulls(m,
subdivisions=k)``, k x k prisms on every patch; ``tT`` or ``tT:K``: the per-patch choice
with THICKNESS = T, and the levels up to K only), the same rays, in one process:

- ``camera``: rays from a sphere of 1.5 diagonals around the mesh aimed at points of its
  bounding box (as ``scripts/bench_intersect.py``);
- ``bounce``: from the camera rays' hits, cosine-distributed directions about the true
  normal on the side the camera ray came from, spawned as Mitsuba's ``spawn_ray`` spawns them
  (the origin moved off along the normal by (1 + max|p|) RayEpsilon) and told their
  departure (:class:`sphere_patch.trace.intersect.Origin`), as the integrators do;
- ``shadow``: from the same hits towards a point light above the mesh (``any_hit``), spawned
  on the light's side likewise.

Per case: rays/s of the walk (``trace``) and of Embree over the tessellation for the same
rays (``ray_intersect_preliminary``; ``ray_test`` for shadow rays), their ratio, and per ray
the walk's steps, prism crossings and Newton iterations, and their mean over packets of 16
rays (in launch order) of the packet's largest: the LLVM backend runs a loop for a SIMD
packet while any of its lanes runs, so a walk costs about its packet maximum, not its mean.
Per shell also what one Embree query over the shell alone costs (camera rays), against the
tessellation. Times: best of
--repeat after a warm-up (with ``--repeat 1`` one call, which may still compile: use --rounds).
``--rounds N``: then every shell's walk and the tessellation's query timed one after another, N
rounds, the median over rounds of walk / tessellation (wall and CPU time; a change of the
machine's load falls on all alike). ``--groups``: then steps and Newton iterations with the rays
grouped by how curved their patch is (:func:`by_curvature`). Not a test: run it by hand; output in
``docs/bench/bench_shells.txt``.

    .venv/bin/python scripts/bench_shells.py [--meshes spot,avocado] [--shells auto,1,2,t0.01,t0.002:2]
                                              [--rays 524288] [--rounds 5] [--groups]

Prints Markdown tables on stdout and writes them to --output (default
docs/bench/bench_shells.txt). A quick run: ``--meshes cuboid --shells auto,1 --rays 1000
--repeat 1 --output /tmp/bench_shells.txt``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import warnings

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import sphere_patch as sp  # noqa: E402

#: Mitsuba's RayEpsilon for float32 (math::RayEpsilon = 1500 eps), spawn_ray's offset unit
RAY_EPSILON = 1500 * 2.0 ** -24
#: Lanes of one SIMD packet of Dr.Jit's LLVM backend on AVX-512 (8 on AVX2); the "packet
#: max" columns take the steps and Newton iterations over groups of this many rays in
#: launch order
PACKET = 16


def mesh_path(name):
    if name == "spot":
        return os.path.join(ROOT, "scenes", "meshes", "spot.obj")
    hits = [f for f in os.listdir(os.path.join(ROOT, "data", "corpus"))
            if os.path.splitext(f)[0] == name]
    if not hits:
        raise SystemExit(f"no mesh {name!r} in data/corpus")
    return os.path.join(ROOT, "data", "corpus", hits[0])


def spawn(p, n, d):
    """Mitsuba's spawn_ray origin: p moved off along n to d's side."""
    side = np.sign(np.einsum("ij,ij->i", n, d))[:, None]
    return p + side * n * ((1.0 + np.abs(p).max(axis=1)) * RAY_EPSILON)[:, None]


def set_shell_setting(spec):
    """Set the per-patch choice of the prisms (:func:`sphere_patch.trace.hulls.choose_subdivisions`)
    to ``spec``: ``"T"`` (THICKNESS = T) or ``"T:K"`` (and LEVELS up to K only); ``None``
    changes nothing. Returns the previous ``(LEVELS, THICKNESS)``. ``build_hulls`` keys its
    cache entry by these settings, so an entry of another setting is never reused."""
    from sphere_patch.trace import hulls

    saved = hulls.LEVELS, hulls.THICKNESS
    if spec:
        t, _, cap = str(spec).partition(":")
        hulls.THICKNESS = float(t)
        if cap:
            hulls.LEVELS = tuple(x for x in saved[0] if x <= int(cap))
    return saved


@contextlib.contextmanager
def shell_setting(spec):
    """:func:`set_shell_setting` for the ``with`` block only."""
    from sphere_patch.trace import hulls

    saved = set_shell_setting(spec)
    try:
        yield
    finally:
        hulls.LEVELS, hulls.THICKNESS = saved


def shell_of(m, shell):
    """The prisms of a --shells token: ``auto`` (the per-patch choice with the module's
    settings), ``tT`` or ``tT:K`` (the per-patch choice under :func:`shell_setting` ``T[:K]``),
    or an integer k (k x k prisms on every patch)."""
    from sphere_patch.trace import hulls

    if shell == "auto":
        return hulls.build_hulls(m)
    if not shell.startswith("t"):
        return hulls.build_hulls(m, subdivisions=int(shell))
    with shell_setting(shell[1:]):
        return hulls.build_hulls(m)


def packet_max(x, width=PACKET):
    """Mean over groups of ``width`` consecutive lanes of their largest value: what a SIMD
    packet of the LLVM backend runs (a loop goes on while any of its lanes does)."""
    x = x[:len(x) // width * width].reshape(-1, width)
    return float(x.max(axis=1).mean()) if len(x) else float("nan")


def rays_of(m, n, rng):
    """Camera rays, and the bounce and shadow rays from their hits (float64 NumPy), with
    the hits' patch and barycentrics."""
    import bench_intersect as bi

    lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
    o, d = bi.random_rays(rng, lo, hi, n)
    hit = m.intersect(o, d)
    ok = np.isfinite(hit.t)
    p, face, bary = hit.point[ok], hit.face[ok], hit.bary[ok]
    nrm = hit.normal[ok]
    nrm = np.where((np.einsum("ij,ij->i", nrm, d[ok]) > 0)[:, None], -nrm, nrm)   # ray's side
    u = rng.normal(size=nrm.shape)
    bounce = nrm + u / np.linalg.norm(u, axis=1, keepdims=True)   # cosine-distributed
    bounce /= np.linalg.norm(bounce, axis=1, keepdims=True)
    light = 0.5 * (lo + hi) + np.array([0.3, -0.4, 1.0]) * np.linalg.norm(hi - lo)
    to_light = light - p
    dist = np.linalg.norm(to_light, axis=1)
    to_light /= dist[:, None]
    return {"camera": (o, d, None, None),
            "bounce": (spawn(p, nrm, bounce), bounce, np.inf, (face, bary, nrm)),
            "shadow": (spawn(p, nrm, to_light), to_light, dist * (1 - 1e-4), (face, bary, nrm))}


#: --groups: quantiles (over the patches) of the single prism's relative thickness that bound
#: the groups
GROUPS = (0.0, 0.5, 0.9, 0.99, 1.0)


def by_curvature(m, h, shell, kind, patch, steps, its):
    """Rows of the --groups table: the rays grouped by the single prism's relative
    thickness ``ptp(h) / longest edge`` of ``patch`` (what ``choose_subdivisions`` reads),
    in the quantile bands of :data:`GROUPS` over the patches; rays without a patch left out."""
    from sphere_patch.trace import hulls

    hs, fids = hulls.offset_samples(m, hulls.MIN_STEPS)
    P = m.vertices[m.faces[fids]]
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    rel = np.full(m.face_count, np.nan)
    rel[fids] = np.ptp(hs, axis=1) / np.maximum(edge, 1e-300)
    k = np.zeros(m.face_count)
    k[h.patch] = h.subdivisions
    ok = (patch >= 0) & (patch < m.face_count)
    r = np.where(ok, rel[np.where(ok, patch, 0)], np.nan)
    q = np.nanquantile(rel, GROUPS)
    rows = []
    for a, (lo, hi) in enumerate(zip(q[:-1], q[1:])):
        sel = ok & (r >= lo) & (r <= hi)
        if sel.any():
            rows.append(f"| {shell} | {kind} | {GROUPS[a]:.0%}-{GROUPS[a + 1]:.0%} "
                        f"({lo:.4f}-{hi:.4f}) | {sel.sum()} | {k[patch[sel]].mean():.2f} | "
                        f"{steps[sel].mean():.2f} | {its[sel].mean():.2f} | "
                        f"{np.mean(steps[sel] >= 4):.4f} |")
    return rows


def alternate(calls, shells, kinds, rounds, say):
    """Time every shell's walk and the tessellation's query, per ray kind, in ``rounds``
    rounds one after another (so a change of the machine's load falls on all of them
    alike); per shell the median over rounds of its time / the tessellation's in the same
    round, wall and process CPU time (user + system of all threads: Dr.Jit's pool runs on
    every core, and a loaded machine stretches CPU time less than wall time)."""
    wall = {key: [] for key in calls}
    cpu = {key: [] for key in calls}
    for _ in range(rounds):
        for kind in kinds:
            for who in ["tess", *shells]:
                c0, t0 = time.process_time(), time.perf_counter()
                calls[who, kind]()
                wall[who, kind].append(time.perf_counter() - t0)
                cpu[who, kind].append(time.process_time() - c0)
    say(f"\nalternated: {rounds} rounds, per round every shell and the tessellation; "
        "median over rounds of walk / tessellation (same round)")
    say("| shell | " + " | ".join(f"{k}: wall | {k}: CPU" for k in kinds) + " |")
    say("|---|" + "---:|---:|" * len(kinds))
    for shell in shells:
        cells = []
        for kind in kinds:
            for t in (wall, cpu):
                cells.append(f"{np.median(np.divide(t[shell, kind], t['tess', kind])):.2f}")
        say(f"| {shell} | " + " | ".join(cells) + " |")


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", default="spot,avocado,blub")
    ap.add_argument("--shells", default="auto,1,2")
    ap.add_argument("--rays", type=int, default=2 ** 19)
    ap.add_argument("--levels", default=None,
                    help="the levels the auto shell chooses among (hulls.LEVELS), e.g. 1,2,3,4")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--groups", action="store_true",
                    help="then steps and Newton iterations by how curved the ray's patch is")
    ap.add_argument("--rounds", type=int, default=0,
                    help="then time the shells and the tessellation alternately, this many rounds")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--output", default=os.path.join(ROOT, "docs", "bench", "bench_shells.txt"))
    args = ap.parse_args()
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    import bench_intersect as bi
    from sphere_patch.trace import hulls

    if args.levels:
        hulls.LEVELS = tuple(int(x) for x in args.levels.split(","))
    from sphere_patch.trace.intersect import Origin, trace
    from sphere_patch.trace.records import INVALID
    from sphere_patch.trace.tracer import Tracer

    lines = [f"$ .venv/bin/python scripts/bench_shells.py {' '.join(sys.argv[1:])}".rstrip(),
             f"variant {args.variant}, {os.cpu_count()} cores, load average "
             f"{os.getloadavg()[0]:.1f} at the start; drjit {dr.__version__}, mitsuba {mi.__version__}"]

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    print(lines[-1], flush=True)
    for name in args.meshes.split(","):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = sp.PatchMesh.load(mesh_path(name))
        rng = np.random.default_rng(0)
        rays = rays_of(m, args.rays, rng)
        tess = m.tessellate(8)
        fine = bi.native_scene(mi, np.asarray(tess.vertices), np.asarray(tess.faces))
        say(f"\n## {name}: {m.face_count} patches; {args.rays} camera rays, "
            f"{len(rays['bounce'][0])} bounce and shadow rays")
        say("| shell | triangles / patch | rays | walk Mrays/s | tess Mrays/s | walk / tess time | "
            "steps | crossings | Newton its | steps, packet max | Newton its, packet max |")
        say("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        alternated = {}   # (shell or "tess", kind) -> the timed call, for --rounds
        groups = []       # the rows of --groups
        for shell in args.shells.split(","):
            h = shell_of(m, shell)
            tracer = Tracer(m, hulls=h, double=False)
            ps = tracer.patchset
            tri = len(h.faces) / m.face_count
            for kind, (o, d, tmax, origin) in rays.items():
                O = mi.Point3f(o.T.astype(np.float32))
                D = mi.Vector3f(d.T.astype(np.float32))
                T = mi.Float(np.full(len(o), np.inf if tmax is None else tmax, np.float32))
                dep = None
                if origin is not None:
                    face, bary, nrm = origin
                    dep = Origin(patch=mi.UInt32(face.astype(np.uint32)),
                                 b1=mi.Float(bary[:, 0].astype(np.float32)),
                                 b2=mi.Float(bary[:, 1].astype(np.float32)),
                                 normal=mi.Vector3f(nrm.T.astype(np.float32)))
                shadow = kind == "shadow"
                out = {}

                # (the loop's values bound now: --rounds calls these after the loop)
                def walk(tracer=tracer, ps=ps, O=O, D=D, T=T, shadow=shadow, dep=dep, out=out):
                    r = trace(tracer.scene, ps, O, D, mi.Float(0.0), T, True, any_hit=shadow,
                              origin=dep)
                    dr.eval(r.t, r.patch, r.b1, r.b2, r.steps, r.crossings, r.newton_iterations)
                    dr.sync_thread()
                    out["r"] = r

                def native(O=O, D=D, T=T, shadow=shadow):
                    ray = mi.Ray3f(O, D)
                    ray.maxt = T
                    if shadow:
                        dr.eval(fine.ray_test(ray))
                    else:
                        si = fine.ray_intersect_preliminary(ray, coherent=False)
                        dr.eval(si.t, si.prim_index)
                    dr.sync_thread()

                t_walk = bi.best_time(walk, args.repeat)
                t_nat = bi.best_time(native, args.repeat)
                alternated[shell, kind], alternated["tess", kind] = walk, native
                r = out["r"]
                steps, its = r.steps.numpy(), r.newton_iterations.numpy()
                say(f"| {shell} | {tri:.1f} | {kind} | {len(o) / t_walk / 1e6:.2f} | "
                    f"{len(o) / t_nat / 1e6:.2f} | {t_walk / t_nat:.2f} | "
                    f"{steps.mean():.2f} | {r.crossings.numpy().mean():.2f} | "
                    f"{its.mean():.2f} | {packet_max(steps):.2f} | {packet_max(its):.2f} |")
                if args.groups:   # camera rays by the patch they end on, the others by their own
                    patch = (r.patch.numpy().astype(np.int64) if origin is None
                             else origin[0].astype(np.int64))
                    groups.append(by_curvature(m, h, shell, kind, patch, steps, its))
            o, d = rays["camera"][:2]
            ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))

            def query(scene):
                def run():
                    si = scene.ray_intersect_preliminary(ray, coherent=False)
                    dr.eval(si.t, si.prim_index)
                    dr.sync_thread()
                return run

            t_shell, t_tess = bi.best_time(query(tracer.scene), args.repeat), \
                bi.best_time(query(fine), args.repeat)
            say(f"| {shell} | | Embree over the shell alone (camera rays) | "
                f"{len(o) / t_shell / 1e6:.2f} | {len(o) / t_tess / 1e6:.2f} | "
                f"{t_shell / t_tess:.2f} | | | | | |")
        if args.groups:
            say("\nby how curved the patch is (its single prism's thickness over its longest edge, "
                "quantiles over the patches): rays, the group's mean k, steps, Newton iterations, "
                "share of rays with 4 or more steps")
            say("| shell | ray kind | patches (quantile band of the thickness) | rays | k | steps | "
                "Newton its | >= 4 steps |")
            say("|---|---|---|---:|---:|---:|---:|---:|")
            for rows in groups:
                for row in rows:
                    say(row)
        if args.rounds:
            alternate(alternated, args.shells.split(","), list(rays), args.rounds, say)
    say(f"\nload average {os.getloadavg()[0]:.1f} at the end")
    if args.output:
        with open(args.output, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
