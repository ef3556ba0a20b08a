"""Shell size against the per-patch choice's settings, over the corpus: counts only (issue 19).

For each mesh and each setting of :func:`sphere_patch.trace.hulls.choose_subdivisions` (a
THICKNESS, optionally with the levels capped at some k), the k it picks per patch and what
that shell gives Embree: triangles per patch (``2k^2 + 6k`` for a shared shell, ``8k^2`` for
the independent prisms of twisted patches, :data:`~sphere_patch.trace.prisms.MIN_GUIDE_COS`) and
prisms per patch. Only the offsets h on the coarse grid are evaluated (what the choice reads),
not the prisms, so the whole corpus takes about a minute; ``--check`` builds the prisms of
the first mesh at the first setting and compares the count with ``len(h.faces)``.

These counts do not depend on the machine's load (what the walk costs on them is
``scripts/bench_shells.py``; the renders ``scripts/bench_corpus.py``). Not a test: run by hand.

    .venv/bin/python scripts/sweep_shells.py [--meshes avocado,drop] \
        [--settings 0.002,0.01,0.02:2] [--check] [--output docs/bench/...]

A setting is ``T`` (THICKNESS = T, today's levels) or ``T:K`` (levels up to K only).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))


def label(spec):
    t, _, cap = spec.partition(":")
    return f"{float(t):g}" + (f", k <= {cap}" if cap else "")


def shell_counts(pm, h, fids, ks):
    """(triangles, prisms) of the shell that the k per patch ``ks`` gives (the count rule of
    ``hulls._build_hulls``: shared shells unless the patch is twisted)."""
    from sphere_patch.trace import hulls
    from sphere_patch.surface.geometry import triangle_normals, unit

    P = pm.vertices[pm.faces[fids]]
    N = pm.normals[pm.faces[fids]]
    fn = unit(triangle_normals(P))
    twisted = np.abs(np.einsum("fik,fk->fi", unit(N), fn)).min(axis=1) < hulls.MIN_GUIDE_COS
    tri = np.where(twisted, 8 * ks ** 2, 2 * ks ** 2 + 6 * ks)
    return int(tri.sum()), int((ks ** 2).sum())


def choose(h, edge, spec):
    """k per patch under the setting ``spec`` (``T[:K]``, :func:`bench_shells.shell_setting`),
    by the library's own rule and build_hulls' fallback for dense meshes."""
    from bench_shells import shell_setting
    from sphere_patch.trace import hulls

    with shell_setting(spec):
        ks = hulls.choose_subdivisions(h, edge)
        if np.sum(ks ** 2) > hulls.MAX_PRISMS:
            ks = np.ones_like(ks)
    return ks


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", default="", help="corpus stems (default: all)")
    ap.add_argument("--settings", default="0.002,0.005,0.01,0.02,0.05,0.1,0.002:2,0.002:3")
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--output", default="")
    args = ap.parse_args()
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import sphere_patch as sp
    from bench_corpus import corpus_meshes
    from sphere_patch.trace import hulls

    settings = args.settings.split(",")
    paths = corpus_meshes()
    if args.meshes:
        want = args.meshes.split(",")
        paths = [p for p in paths if os.path.splitext(os.path.basename(p))[0] in want]
    lines = [f"$ .venv/bin/python scripts/sweep_shells.py {' '.join(sys.argv[1:])}".rstrip()]

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    say("triangles per patch of the shell Embree traces (8-segment tessellation: 64); "
        "in brackets prisms per patch")
    say("| mesh | patches | rel. thickness of one prism, median (p90) | " +
        " | ".join(label(x) for x in settings) + " | the most curved tenth under "
        f"{label(settings[0])}: share of its triangles; all others at k = 1 |")
    say("|---|---:|---|" + "---:|" * len(settings) + "---|")
    per_mesh = []
    for path in paths:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pm = sp.PatchMesh.load(path)
        h, fids = hulls.offset_samples(pm, hulls.MIN_STEPS)
        P = pm.vertices[pm.faces[fids]]
        edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
        rel = np.ptp(h, axis=1) / np.maximum(edge, 1e-300)
        F = pm.face_count
        cells, row = [], []
        for spec in settings:
            tri, prisms = shell_counts(pm, h, fids, choose(h, edge, spec))
            cells.append(f"{tri / F:.1f} ({prisms / F:.1f})")
            row.append(tri / F)
        # Where the first setting's triangles sit: the tenth of the patches with the largest
        # single-prism thickness (the most curved, which the walk needs finest), their share,
        # and the shell if only those kept their k: a floor for any rule that keeps them
        ks = choose(h, edge, settings[0])
        top = rel >= np.quantile(rel, 0.9)
        t_all = shell_counts(pm, h, fids, ks)[0]
        t_top = shell_counts(pm, h[top], fids[top], ks[top])[0]
        t_floor = t_top + shell_counts(pm, h[~top], fids[~top], np.ones(np.sum(~top), int))[0]
        cells.append(f"{t_top / max(t_all, 1):.0%}; {t_floor / F:.1f}")
        row.append(t_floor / F)
        per_mesh.append(row)
        say(f"| {os.path.basename(path)} | {F} | {np.median(rel):.4f} ({np.quantile(rel, 0.9):.4f}) | "
            + " | ".join(cells) + " |")
        if args.check and len(per_mesh) == 1:
            from bench_shells import shell_setting

            with shell_setting(settings[0]):
                built = hulls.build_hulls(pm)
            assert len(built.faces) / F == row[0], (len(built.faces) / F, row[0])
            say(f"(check: build_hulls gives {len(built.faces) / F:.1f} triangles per patch, as counted)")
    a = np.array(per_mesh)
    for what, v in (("mean over the meshes", a.mean(axis=0)), ("median", np.median(a, axis=0)),
                    ("max", a.max(axis=0))):
        say(f"| {what} | | | " + " | ".join(f"{x:.1f}" for x in v[:-1]) + f" | {v[-1]:.1f} |")
    if args.output:
        with open(args.output, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
