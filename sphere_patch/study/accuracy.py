"""Accuracy study: the paper's Table 1 (eq 23), side by side with flat triangles, Phong
tessellation and PN triangles, on identical meshes and sample points.

Metrics, per method and reference surface, over a barycentric grid of ``steps`` steps per edge
on every face (and ``steps + 1`` points along every interior edge):

``delta_max``, ``delta_mean``
    the paper's error (eq 23): along the guide line through each sample (the line through the
    method's own surface point along ``vg = b1 n1 + b2 n2 + b3 n3``), the distance to the
    reference surface's point on that line (the one nearest the method's point), over M.
``dist_max``, ``dist_mean``
    distance from each surface point to the reference surface (closest point), over M: the
    same measure for every method, the headline comparison.
``normal_max``, ``normal_mean``
    angle (degrees) between the method's surface normal and the reference normal at the
    closest point.
``jump_max``, ``jump_mean``
    angle (degrees) between the normals of the two patches at the same point of an interior
    edge: zero for a tangent-continuous surface.
``crack_max``
    largest gap between the two patches along an interior edge, over M. Edges are matched by
    position, so the cone's slant edges, whose apex corners are split, count.

Means are plain means over the grid points (uniform in each face's barycentric coordinates).
The study runs every surface at ``levels`` resolutions (each halves the edge length); level 0
gives the table, all levels the convergence orders.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

from ..errors import SpherePatchError
from ..mesh.topology import interior_edges, position_ids
from ..surface.geometry import barycentric_grid, grid_bary
from ..trace.patchmesh import PatchMesh
from . import methods as _methods, references as _refs
from .methods import Flat, guide_vector
from .references import Torus

#: The paper's published Table 1 (section 4 of the paper; docs/method.md section 5 for eq 23):
#: patches, triangles, delta_max, delta_mean.
#: The paper gives no radii, heights or sampling.
PAPER_TABLE1 = {
    "cylinder": {"patches": 8, "triangles": 16, "delta_max": 0.0053, "delta_mean": 0.0014},
    "cone": {"patches": 8, "triangles": 8, "delta_max": 0.0085, "delta_mean": 0.0023},
    "torus": {"patches": 48, "triangles": 96, "delta_max": 0.015, "delta_mean": 0.0035},
}

METRICS = ("delta_max", "delta_mean", "dist_max", "dist_mean", "normal_max", "normal_mean",
           "jump_max", "jump_mean", "crack_max")

#: Points evaluated per batch (bounds memory; not a loop over triangles).
CHUNK = 250_000


def angle_deg(a, b):
    """Angle between (unit or not) vectors, degrees; atan2 keeps precision near 0."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1),
                                 np.einsum("...k,...k->...", a, b)))


def face_samples(face_count, steps):
    """``(face_ids, bary)`` of the barycentric grid with ``steps`` steps per edge on every face:
    (steps + 1)(steps + 2)/2 points per face."""
    b = grid_bary(steps)
    face_ids = np.repeat(np.arange(face_count), len(b))
    return face_ids, np.tile(b, (face_count, 1))


def edge_samples(prepared, steps):
    """Points along every interior edge, seen from both faces: ``(face_a, bary_a, face_b,
    bary_b)``, each (E * (steps + 1), ...). Edges are matched by vertex position, so corners
    split on purpose (different normals at one position) still pair up."""
    pos_faces = position_ids(prepared.vertices)[prepared.faces]
    key, owners, _ = interior_edges(pos_faces, prepared.valid)
    s = np.linspace(0.0, 1.0, steps + 1)
    out = []
    for side in range(2):
        f = owners[:, side]
        corners = pos_faces[f]                                       # (E, 3)
        w0 = (corners == key[:, 0:1]).astype(float)                  # (E, 3)
        w1 = (corners == key[:, 1:2]).astype(float)
        bary = w0[:, None, :] * (1 - s)[None, :, None] + w1[:, None, :] * s[None, :, None]
        out += [np.repeat(f, len(s)), bary.reshape(-1, 3)]
    return tuple(out)


def _chunks(n, size=CHUNK):
    return [slice(a, min(a + size, n)) for a in range(0, n, size)]


def measure(method, reference, mesh, steps=40, keep=False):
    """All metrics of one method over one mesh of one reference (see the module docstring).

    Returns a dict of floats (plus ``samples``, ``edge_samples``, ``misses``; with ``keep``,
    also the per-point arrays ``points``, ``flat``, ``dist``, ``delta`` under ``arrays``)."""
    prep = mesh.prepared
    M = reference.M
    fid, bary = face_samples(len(prep.faces), steps)
    flat = Flat(mesh)
    centroid = flat.P.mean(axis=1)
    n = len(fid)
    delta = np.empty(n)
    dist = np.empty(n)
    nerr = np.empty(n)
    pts = np.empty((n, 3)) if keep else None
    flat_pts = np.empty((n, 3)) if keep else None
    for sl in _chunks(n):
        f, b = fid[sl], bary[sl]
        r = method.evaluate(f, b)
        nm = method.normal(f, b)
        vg = guide_vector(mesh, f, b)
        t = reference.line_hit(r, vg)
        delta[sl] = np.abs(t) * np.linalg.norm(vg, axis=1) / M
        d, nref = reference.distance_normal(r, hint=centroid[f])
        dist[sl] = d / M
        nerr[sl] = angle_deg(nm, nref)
        if keep:
            pts[sl] = r
            flat_pts[sl] = flat.evaluate(f, b)
    hit = np.isfinite(delta)
    fa, ba, fb, bb = edge_samples(prep, steps)
    jump = np.empty(len(fa))
    crack = np.empty(len(fa))
    for sl in _chunks(len(fa)):
        ra, rb = method.evaluate(fa[sl], ba[sl]), method.evaluate(fb[sl], bb[sl])
        na, nb = method.normal(fa[sl], ba[sl]), method.normal(fb[sl], bb[sl])
        jump[sl] = angle_deg(na, nb)
        crack[sl] = np.linalg.norm(ra - rb, axis=1) / M
    has_edges = len(fa) > 0
    out = {
        "delta_max": float(delta[hit].max()) if hit.any() else math.nan,
        "delta_mean": float(delta[hit].mean()) if hit.any() else math.nan,
        "dist_max": float(dist.max()), "dist_mean": float(dist.mean()),
        "normal_max": float(nerr.max()), "normal_mean": float(nerr.mean()),
        "jump_max": float(jump.max()) if has_edges else 0.0,
        "jump_mean": float(jump.mean()) if has_edges else 0.0,
        "crack_max": float(crack.max()) if has_edges else 0.0,
        "samples": int(n), "edge_samples": int(len(fa)), "misses": int((~hit).sum()),
    }
    if keep:
        out["arrays"] = {"points": pts, "flat": flat_pts, "dist": dist, "delta": delta,
                         "face_ids": fid, "bary": bary}
    return out


def observed_order(h, errors, floor=1e-12):
    """Order p of ``error ~ h^p`` over the levels' edge-length scales ``h`` (1, 1/2, 1/4, ...):
    least-squares over all levels (``fit``) and from the last two (``last``). None where
    fewer than two levels or the error is at float precision (``floor``) on the finest."""
    h = np.asarray(h, float)
    err = np.asarray(errors, float)
    if len(h) < 2 or not np.all(np.isfinite(err)) or err[-1] <= floor or np.any(err <= 0):
        return {"fit": None, "last": None, "exact": bool(len(err) and err[-1] <= floor)}
    slope = np.polyfit(np.log(h), np.log(err), 1)[0]
    last = math.log(err[-1] / err[-2]) / math.log(h[-1] / h[-2])
    return {"fit": float(slope), "last": float(last), "exact": False}


def study(steps=40, levels=4, methods=None, surfaces=None, keep_torus=False, progress=None):
    """Run the whole study. Returns a JSON-ready dict: ``parameters``, ``rows`` (level 0, one per
    (surface, method)), ``convergence`` (per (surface, method): every level and the orders),
    and, with ``keep_torus``, ``_torus`` (per-point arrays at level 0 for the heat map)."""
    names = list(methods or _methods.available())
    refs = [r for r in _refs.REFERENCES() if surfaces is None or r.name in surfaces]
    rows, conv, torus_arrays = [], [], {}
    for ref in refs:
        per_method = {name: [] for name in names}
        tri_counts = []
        for level in range(levels):
            v, f, nrm = ref.mesh(level)
            mesh = PatchMesh(v, f, nrm, mend_tears=False)   # the paper's construction as it is
            tri_counts.append(int(len(mesh.prepared.faces)))
            for name in names:
                t0 = time.perf_counter()
                keep = keep_torus and ref.name == "torus" and level == 0
                res = measure(_methods.build(name, mesh), ref, mesh, steps, keep=keep)
                if keep:
                    torus_arrays[name] = res.pop("arrays")
                    torus_arrays["_faces"] = mesh.prepared.faces
                res["seconds"] = round(time.perf_counter() - t0, 3)
                per_method[name].append(res)
                if progress:
                    progress(f"{ref.name:10s} level {level} ({len(f):5d} triangles) {name:6s} "
                             f"dist_max/M {res['dist_max']:.3g}  {res['seconds']:.1f} s")
                if level == 0:
                    row = {"surface": ref.name, "surface_label": ref.label,
                           "parameters": ref.params(), "triangles": tri_counts[0],
                           "M": ref.M, "method": name, "method_label": _methods.METHODS[name].label}
                    row.update(res)
                    paper = PAPER_TABLE1.get(ref.name) if name == "paper" else None
                    row["paper_delta_max"] = paper["delta_max"] if paper else None
                    row["paper_delta_mean"] = paper["delta_mean"] if paper else None
                    rows.append(row)
        h = [0.5 ** level for level in range(levels)]
        for name in names:
            lv = per_method[name]
            conv.append({
                "surface": ref.name, "method": name, "triangles": tri_counts, "h": h,
                "levels": [{k: r[k] for k in METRICS} for r in lv],
                "order_dist_max": observed_order(h, [r["dist_max"] for r in lv]),
                "order_delta_max": observed_order(h, [r["delta_max"] for r in lv]),
                "order_normal_max": observed_order(h, [r["normal_max"] for r in lv],
                                                   floor=1e-9),
                "order_jump_max": observed_order(h, [r["jump_max"] for r in lv],
                                                 floor=1e-9),
            })
    out = {"parameters": {
        "steps_per_edge": steps, "points_per_face": (steps + 1) * (steps + 2) // 2,
        "edge_points": steps + 1, "levels": levels, "methods": names,
        "phong_alpha": 0.75,
        "surfaces": {r.name: {"label": r.label, "parameters": r.params(), "M": r.M} for r in refs},
    }, "rows": rows, "convergence": conv}
    if keep_torus:
        out["_torus"] = torus_arrays
    return out


# --------------------------------------------------------------------------------------
# Output


def _f(x, digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if x == 0:
        return "0"
    if abs(x) < 1e-12:
        return f"{x:.0e}"
    return f"{x:.{digits}g}"


def _order(o):
    if o["exact"]:
        return "exact"
    return "-" if o["fit"] is None else f"{o['fit']:.2f} ({o['last']:.2f})"


def markdown(result) -> str:
    par = result["parameters"]
    lines = [
        "### Accuracy at the coarse meshes (the paper's Table 1 and more)",
        "",
        f"Sampling: barycentric grid of {par['steps_per_edge']} steps per edge on every face "
        f"({par['points_per_face']} points per face), {par['edge_points']} points along every "
        "interior edge. Errors are over M (the largest diameter, eq 23), angles in degrees, "
        "means over the grid points. Phong tessellation with a = 3/4. "
        "The paper's columns are its published Table 1 (no radii, heights or sampling given there).",
        "",
        "Surfaces (exact vertex normals):",
        "",
    ]
    for name, s in par["surfaces"].items():
        lines.append(f"- `{name}`: {s['parameters']}")
    lines += ["", "| surface | triangles | method | δ_max | δ_mean | paper δ_max | paper δ_mean "
              "| dist max/M | dist mean/M | normal err max ° | normal err mean ° "
              "| normal jump max ° | crack max/M |",
              "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        lines.append(
            f"| {r['surface']} | {r['triangles']} | {r['method']} | {_f(r['delta_max'])} "
            f"| {_f(r['delta_mean'])} | {_f(r['paper_delta_max'])} | {_f(r['paper_delta_mean'])} "
            f"| {_f(r['dist_max'])} | {_f(r['dist_mean'])} | {_f(r['normal_max'])} "
            f"| {_f(r['normal_mean'])} | {_f(r['jump_max'])} | {_f(r['crack_max'])} |")
    misses = [r for r in result["rows"] if r["misses"]]
    if misses:
        lines += ["", "Guide lines that miss the reference surface (left out of δ): " +
                  ", ".join(f"{r['surface']}/{r['method']}: {r['misses']}" for r in misses)]
    conv = result["convergence"]
    if par["levels"] >= 2:
        tri = {c["surface"]: c["triangles"] for c in conv}
        lines += ["", "### Convergence (dist max/M against triangle count)", "",
                  f"{par['levels']} resolutions per surface, halving the edge length each time. "
                  "Observed order p of error ~ h^p (h the edge-length scale, halved per level): "
                  "least-squares fit over "
                  "all levels, last pair in brackets; \"exact\" where the error is at float "
                  "precision.", "",
                  "| surface | method | " + " | ".join(f"level {i}" for i in range(par["levels"]))
                  + " | order dist max | order δ_max | order normal max | order jump max |",
                  "|---|---|" + "---:|" * par["levels"] + "---:|---:|---:|---:|"]
        for c in conv:
            cells = [f"{_f(l['dist_max'])} ({t})" for l, t in zip(c["levels"], tri[c["surface"]])]
            lines.append(f"| {c['surface']} | {c['method']} | " + " | ".join(cells) +
                         f" | {_order(c['order_dist_max'])} | {_order(c['order_delta_max'])} "
                         f"| {_order(c['order_normal_max'])} | {_order(c['order_jump_max'])} |")
    return "\n".join(lines) + "\n"


def to_json(result) -> dict:
    return {k: v for k, v in result.items() if not k.startswith("_")}


def _save_png(fig, path, dpi):
    """Save a figure as a small PNG: rendered by matplotlib, then reduced to a 256-colour
    palette by Pillow (the plots have few colours; the heat map keeps its gradient)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    buf.seek(0)
    img = Image.open(buf).convert("RGB")
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def write_figures(result, directory):
    """``convergence.png`` (error against triangle count, log-log, one panel per surface) and
    ``torus_heatmap.png`` (dist/M over the torus, one panel per method). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.tri import Triangulation

    os.makedirs(directory, exist_ok=True)
    paths = []
    conv = result["convergence"]
    surfaces = list(result["parameters"]["surfaces"])
    methods = result["parameters"]["methods"]
    colors = dict(zip(methods, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    cols = 3
    rows_n = math.ceil(len(surfaces) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.4 * rows_n), squeeze=False)
    for ax, s in zip(axes.ravel(), surfaces):
        for c in (c for c in conv if c["surface"] == s):
            err = np.array([l["dist_max"] for l in c["levels"]])
            err = np.maximum(err, 1e-17)
            o = c["order_dist_max"]
            tag = "exact" if o["exact"] else ("" if o["fit"] is None else f"p = {o['fit']:.2f}")
            ax.loglog(c["triangles"], err, "o-", color=colors.get(c["method"]),
                      label=f"{c['method']} ({tag})" if tag else c["method"])
        ax.set_title(result["parameters"]["surfaces"][s]["label"], fontsize=10)
        ax.set_xlabel("triangles")
        ax.set_ylabel("max distance / M")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(surfaces):]:
        ax.axis("off")
    fig.suptitle("Largest distance to the reference surface under refinement", fontsize=11)
    fig.tight_layout()
    p = os.path.join(directory, "convergence.png")
    _save_png(fig, p, dpi=100)
    plt.close(fig)
    paths.append(p)

    arrays = result.get("_torus")
    if arrays:
        torus = Torus()
        steps = result["parameters"]["steps_per_edge"]
        _, tris = barycentric_grid(steps)
        G = (steps + 1) * (steps + 2) // 2
        faces = arrays["_faces"]
        F = len(faces)
        shown = [m for m in methods if m in arrays]
        vmax = max(arrays[m]["dist"].max() for m in shown)
        vmin = max(vmax * 1e-4, 1e-12)
        cols = 2
        rows_n = math.ceil(len(shown) / cols)
        fig, axes = plt.subplots(rows_n, cols, figsize=(5.2 * cols, 4.6 * rows_n), squeeze=False,
                                 layout="constrained")
        for ax, m in zip(axes.ravel(), shown):
            a = arrays[m]
            # Angles of the flat point, unwrapped per face around its centroid's angles, so
            # that faces next to the seam do not wrap across the plot.
            phi, theta = torus.angles(a["flat"])
            cphi, ctheta = (x.reshape(F, G).mean(axis=1, keepdims=True) for x in (phi, theta))
            wrap = lambda x, c: (c + (x.reshape(F, G) - c + np.pi) % (2 * np.pi) - np.pi).ravel()
            phi, theta = wrap(phi, cphi), wrap(theta, ctheta)
            tri_all = (tris[None, :, :] + G * np.arange(F)[:, None, None]).reshape(-1, 3)
            tr = Triangulation(np.degrees(phi), np.degrees(theta), tri_all)
            val = np.clip(a["dist"], vmin, None)
            im = ax.tripcolor(tr, val, shading="gouraud", norm=LogNorm(vmin=vmin, vmax=vmax),
                              cmap="magma")
            ax.set_xlim(0, 360)
            ax.set_ylim(0, 360)
            ax.set_title(f"{m}: max {a['dist'].max():.2g}, mean {a['dist'].mean():.2g}", fontsize=10)
            ax.set_xlabel("angle around the ring (deg)")
            ax.set_ylabel("angle around the tube (deg)")
            ax.set_aspect("equal")
            ax.set_xticks(range(0, 361, 90))
            ax.set_yticks(range(0, 361, 90))
        for ax in axes.ravel()[len(shown):]:
            ax.axis("off")
        fig.colorbar(im, ax=axes.ravel().tolist(), label="distance to the torus / M", shrink=0.8)
        fig.suptitle(f"Torus R = {torus.R:g}, r = {torus.r:g}, {F} triangles: distance of each "
                     "surface point to the torus, over M\n(tube angle 0 = outer equator)",
                     fontsize=10)
        p = os.path.join(directory, "torus_heatmap.png")
        _save_png(fig, p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


# --------------------------------------------------------------------------------------
# Command line


def _run(args):
    names = args.methods.split(",") if args.methods else None
    if names:
        unknown = [n for n in names if n not in _methods.METHODS]
        if unknown:
            raise SpherePatchError(f"unknown method(s) {', '.join(unknown)}; known: "
                                   f"{', '.join(_methods.METHODS)}")
    if args.steps < 1 or args.levels < 1:
        raise SpherePatchError("--steps and --levels must be at least 1")
    progress = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    result = study(steps=args.steps, levels=args.levels, methods=names,
                   keep_torus=bool(args.figures), progress=progress)
    print(markdown(result), end="")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(to_json(result), fh, indent=1)
        print(f"\nwrote {args.json}", file=sys.stderr)
    if args.figures:
        for p in write_figures(result, args.figures):
            print(f"wrote {p}", file=sys.stderr)
    if progress:
        progress(f"accuracy study: {time.perf_counter() - t0:.1f} s")


def register(sub):
    p = sub.add_parser("accuracy",
                       help="the paper's Table 1 beside flat, Phong tessellation and PN triangles")
    p.add_argument("--steps", type=int, default=40,
                   help="barycentric grid steps per face edge (default 40)")
    p.add_argument("--levels", type=int, default=4,
                   help="resolutions per surface for the convergence study (default 4)")
    p.add_argument("--methods", default=None,
                   help="comma-separated methods (default: all registered)")
    p.add_argument("--json", metavar="PATH", default=None, help="write the numbers as JSON")
    p.add_argument("--figures", metavar="DIR", default=None,
                   help="write convergence.png and torus_heatmap.png (matplotlib)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_run)
