"""The ``sphere-patch`` command line.

Each subcommand lives with the module that does its work: a module in :data:`COMMANDS`
exposes ``register(subparsers)``, which adds its parser and sets ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

import numpy as np

from .errors import SpherePatchError
from .mesh import prepare as _mesh, topology as _topology
from .trace.patchmesh import PatchMesh

#: Modules that contribute subcommands, in the order they appear in ``--help``.
COMMANDS = ("sphere_patch.cli", "sphere_patch.study.accuracy", "sphere_patch.tools.render",
            "sphere_patch.study.compare")


def _topology_text(topo):
    return (f"{topo['edges']} ({topo['interior']} interior, {topo['boundary']} boundary, "
            f"{topo['non_manifold']} non-manifold); {topo['components']} component"
            + ("s" if topo["components"] != 1 else ""))


def _info(args):
    import warnings

    # The input as the file has it, by position (UV seams and split normals are no
    # boundaries), before anything is repaired; then what the repairs made of it.
    v, f, _, _ = _mesh.read_mesh_file(args.mesh)
    given = _topology.position_topology(v, f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", _mesh.MeshWarning)   # listed below, once each
        prep = PatchMesh.load(args.mesh, normals=args.normals,
                              mend_tears=not args.keep_tears).prepared
    built = _topology.position_topology(prep.vertices, prep.faces, prep.valid)
    lo, hi = prep.vertices.min(axis=0), prep.vertices.max(axis=0)
    rows = [
        ("file", prep.source),
        ("faces", f"{len(f)} in the file; {int(prep.valid.sum())} patches"),
        ("vertices", f"{len(v)} in the file, {prep.corners_welded} welded (same position and "
                     f"normal), {prep.corners_split} split off by repairs: {len(prep.vertices)}"),
        ("input edges", _topology_text(given) + " (by position)"),
        ("input closed", "yes" if given["closed"] else "no"),
        ("patch edges", _topology_text(built) + " (by position, after repairs)"),
        ("normals", prep.normal_source),
        ("uv", "per corner" if prep.corner_uv is not None else "none"),
        ("bounding box", f"{lo.round(6).tolist()} .. {hi.round(6).tolist()}"),
        ("repairs", str(len(prep.repairs)) if prep.repairs else "none"),
    ]
    rows += [("", f"- {r}") for r in prep.repairs]
    width = max(len(k) for k, _ in rows)
    for k, val in rows:
        print(f"{k:<{width}}  {val}")


def _tessellate(args):
    t0 = time.perf_counter()
    m = PatchMesh.load(args.mesh, normals=args.normals, crease_angle=args.crease_angle,
                       mend_tears=not args.keep_tears)
    max_error = args.max_error
    if args.max_error_rel is not None:
        max_error = args.max_error_rel * float(np.linalg.norm(np.ptp(m.vertices, axis=0)))
    # Watertight unless asked otherwise: the two sides of a sharp edge share its vertices
    # (a closed input gives a closed file); --split-sharp keeps each side's own normals.
    watertight = not args.split_sharp
    if max_error is None:
        out = m.tessellate(args.segments or 4, watertight=watertight)
    else:
        out = m.tessellate(max_error=max_error, watertight=watertight)
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    out.export(args.output)
    dt = time.perf_counter() - t0
    levels = out.metadata["levels"][m.valid]
    bound = out.metadata["error_bound"]
    print(f"{args.mesh}: {m.face_count} patches -> {len(out.faces)} triangles, "
          f"{len(out.vertices)} vertices; segments per patch edge {levels.min()} to "
          f"{levels.max()}" + (f"; error at most {bound:.3g} (max_error {max_error:.3g})"
                               if bound is not None else "")
          + f"; wrote {args.output} in {dt:.2f} s")


def _positive(text):
    """argparse type: a positive finite number."""
    x = float(text)
    if not np.isfinite(x) or x <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return x


KEEP_TEARS = ("the paper's surface unchanged: do not mend the patches where it folds over "
              "itself or jumps (sphere_patch.trace.tears)")


def register(sub):
    p = sub.add_parser("info", help="summarise a mesh: counts, welding, edges, normal source")
    p.add_argument("mesh", help="mesh file (any format trimesh reads)")
    p.add_argument("--normals", choices=("file", "gouraud"), default="file")
    p.add_argument("--keep-tears", action="store_true", help=KEEP_TEARS)
    p.set_defaults(func=_info)

    p = sub.add_parser("tessellate", help="write the smooth surface as a fine triangle mesh")
    p.add_argument("mesh", help="mesh file (any format trimesh reads)")
    p.add_argument("-o", "--output", required=True,
                   help="output mesh; the format follows the extension (what trimesh writes)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--segments", type=int, choices=range(1, 1025), metavar="N",
                      help="uniform: segments per patch edge (the default, 4)")
    size.add_argument("--max-error", type=_positive, metavar="E",
                      help="error-bounded: every triangle within E (mesh units) of the surface, "
                           "as few segments per patch as that needs")
    size.add_argument("--max-error-rel", type=_positive, metavar="R",
                      help="error-bounded, E = R times the bounding-box diagonal")
    p.add_argument("--normals", choices=("file", "gouraud"), default="file")
    p.add_argument("--crease-angle", type=float, metavar="DEG",
                   help="sharp, crack-free edges where faces meet at more than DEG degrees")
    p.add_argument("--split-sharp", action="store_true",
                   help="keep the two sides of sharp edges as separate vertices with their own "
                        "normals (sharp shading; the file is then closed only by position)")
    p.add_argument("--keep-tears", action="store_true", help=KEEP_TEARS)
    p.set_defaults(func=_tessellate)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sphere-patch",
        description="Spherical-interpolation smooth surfaces for triangle meshes "
                    "(Gusyatin & Gusyatin 2013), traced directly in Mitsuba 3.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:   # that feature is not part of this build
                continue
            raise
        module.register(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except SpherePatchError as exc:
        print(f"sphere-patch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sphere-patch: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
