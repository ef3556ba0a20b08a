"""Regenerate every comparison figure of the gallery (docs/gallery.md) from scratch.

    .venv/bin/python scripts/figures.py                 # all cases (several minutes on 2 cores)
    .venv/bin/python scripts/figures.py --cases torus,spot --resolution 160x120 --spp 16
    .venv/bin/python scripts/figures.py --workers 2          # panels as tasks on a local Dask cluster

For each case it runs the pipeline of ``sphere-patch compare`` (sphere_patch/study/compare.py) into
``out/compare/<case>/`` (EXRs, full-size PNGs, summary.json), then copies its figures into
``docs/gallery/`` as palette PNGs (small enough to commit, under ~300 KB each) and writes
``docs/gallery/summary.json`` (every number) and ``docs/gallery/summary.md`` (the per-case
lines that docs/gallery.md quotes). With ``--workers K`` or ``--scheduler ADDRESS`` the panels of
each case run as tasks on a Dask cluster (one cluster for the whole run); the cases follow one
another. ``--out`` and ``--gallery`` move both outputs; a quick run: ``--cases torus
--resolution 32x24 --spp 1 --passes 1 --out /tmp/compare --gallery /tmp/gallery``."""

import argparse
import json
import os
import sys
import time

import sphere_patch  # noqa: F401  (before mitsuba)
from sphere_patch.study.compare import compare, summary_lines
from sphere_patch.errors import SpherePatchError
from sphere_patch.tools.tasks import add_options, runner_from_args

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = {            # name -> (source, extra arguments)
    "cylinder": ("scenes/cylinder.xml", {}),
    "cone": ("scenes/cone.xml", {}),
    "torus": ("scenes/torus.xml", {}),
    "icosphere": ("scenes/icosphere.xml", {}),
    "spot": ("scenes/spot.xml", {}),
    "teapot": ("scenes/teapot.xml", {}),
    "fandisk": ("scenes/meshes/fandisk.obj", {"up": "y"}),
}
FIGURES = ("side_by_side", "crop_silhouette", "crop_shadow", "difference")
MAX_BYTES = 300_000


def small_png(src, dst, max_bytes=MAX_BYTES):
    """Palette PNG (256 colours, no dithering); halves the size until under max_bytes."""
    from PIL import Image

    im = Image.open(src).convert("RGB")
    while True:
        q = im.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        q.save(dst, optimize=True)
        if os.path.getsize(dst) <= max_bytes or im.width < 200:
            return os.path.getsize(dst)
        im = im.resize((im.width * 3 // 4, im.height * 3 // 4), Image.LANCZOS)


def pct(x):
    return f"{100 * x:.1f}%"


def case_line(s):
    """One line per case with its measured numbers, for docs/gallery.md."""
    p = s["panels"]
    if s["reference"]:
        parts = [f"{k} {p[k]['silhouette_px']:.2f} px / {pct(p[k]['mean_abs_diff'])}"
                 for k in ("flat", "phong", "pn", "paper_true", "smooth_true") if k in p]
        noise = p.get("flat", next(iter(p.values()))).get("noise_floor", float("nan"))
        return (f"**{s['case']}** (vs {s['reference']}): silhouette error / mean |Δ luminance| "
                f"— " + ", ".join(parts) + f" (noise alone: {pct(noise)})")
    parts = [f"{k} {p[k]['silhouette_px']:.2f} px" for k in ("phong", "pn", "paper_true",
                                                              "smooth_true") if k in p]
    diffs = [f"{k} {pct(p[k]['mean_abs_diff'])}" for k in ("flat", "vertex", "pn", "paper_true")
             if k in p and "mean_abs_diff" in p[k]]
    return (f"**{s['case']}** (no exact surface): silhouette moved off the control mesh by "
            + ", ".join(parts) + "; mean |Δ luminance| to smooth: " + ", ".join(diffs)
            + f" (noise alone: {pct(p['flat']['noise_floor'])})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--resolution", default="256x192")
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--passes", type=int, default=4)
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "compare"))
    ap.add_argument("--gallery", default=os.path.join(ROOT, "docs", "gallery"))
    add_options(ap)
    args = ap.parse_args(argv)
    try:
        with runner_from_args(args) as runner:
            run(args, argv, runner)
    except SpherePatchError as exc:
        sys.exit(f"figures.py: error: {exc}")


def run(args, argv, runner):
    """Every case of ``args.cases`` through the compare pipeline on ``runner``, then the
    gallery files."""
    w, h = (int(x) for x in args.resolution.split("x"))
    os.makedirs(args.gallery, exist_ok=True)
    summary_path = os.path.join(args.gallery, "summary.json")
    summaries = {}
    if os.path.exists(summary_path):          # a subset run keeps the other cases' numbers
        summaries = json.load(open(summary_path))["cases"]
    t0 = time.perf_counter()
    for name in args.cases.split(","):
        source, extra = CASES[name]
        out = os.path.join(args.out, name)
        s = compare(os.path.join(ROOT, source), out, resolution=(w, h), spp=args.spp,
                    passes=args.passes, shadow_light=True, runner=runner, ship=args.ship,
                    **extra)
        s["source"] = source
        print("\n".join(summary_lines(s)), flush=True)
        for fig in FIGURES:
            n = small_png(os.path.join(out, f"{fig}.png"), os.path.join(args.gallery, f"{name}_{fig}.png"))
            print(f"  docs/gallery/{name}_{fig}.png: {n // 1000} KB")
        summaries[name] = s
    order = [c for c in CASES if c in summaries]
    with open(summary_path, "w") as f:
        json.dump({"command": "python scripts/figures.py " + " ".join(argv or sys.argv[1:]),
                   "cases": {c: summaries[c] for c in order}}, f, indent=1)
    with open(os.path.join(args.gallery, "summary.md"), "w") as f:
        f.write("<!-- written by scripts/figures.py -->\n")
        for c in order:
            f.write(f"- {case_line(summaries[c])}\n")
    print(f"all done in {time.perf_counter() - t0:.0f} s; wrote {summary_path}")


if __name__ == "__main__":
    main()
