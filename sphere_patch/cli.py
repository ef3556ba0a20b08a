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

#: Modules that contribute subcommands, in the order they appear in ``--help``.
COMMANDS = ("sphere_patch.cli", "sphere_patch.accuracy", "sphere_patch.render",
            "sphere_patch.compare")


def _info(args):
    from . import mesh as _mesh

    prep = _mesh.load(args.mesh, normals=args.normals)
    topo = _mesh.edge_topology(prep.faces, prep.valid)
    lo, hi = prep.vertices.min(axis=0), prep.vertices.max(axis=0)
    rows = [
        ("file", prep.source),
        ("faces", f"{len(prep.faces)} ({int((~prep.valid).sum())} degenerate, dropped)"),
        ("vertices", f"{len(prep.vertices)} after welding ({prep.corners_in} in the file, "
                     f"{prep.corners_welded} corners welded)"),
        ("edges", f"{topo['edges']} ({topo['interior']} interior, {topo['boundary']} boundary, "
                  f"{topo['non_manifold']} non-manifold)"),
        ("closed", "yes" if topo["boundary"] == 0 and topo["non_manifold"] == 0 else "no"),
        ("normals", prep.normal_source),
        ("uv", "per corner" if prep.corner_uv is not None else "none"),
        ("bounding box", f"{lo.round(6).tolist()} .. {hi.round(6).tolist()}"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def _tessellate(args):
    from .patchmesh import PatchMesh

    t0 = time.perf_counter()
    m = PatchMesh.load(args.mesh, normals=args.normals)
    out = m.tessellate(args.segments, progress=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    out.export(args.output)
    dt = time.perf_counter() - t0
    print(f"{args.mesh}: {m.face_count} patches -> {len(out.faces)} triangles, "
          f"{len(out.vertices)} vertices; wrote {args.output} in {dt:.2f} s")


def register(sub):
    p = sub.add_parser("info", help="summarise a mesh: counts, welding, edges, normal source")
    p.add_argument("mesh", help="mesh file (any format trimesh reads)")
    p.add_argument("--normals", choices=("file", "gouraud"), default="file")
    p.set_defaults(func=_info)

    p = sub.add_parser("tessellate", help="write the smooth surface as a fine triangle mesh")
    p.add_argument("mesh", help="mesh file (any format trimesh reads)")
    p.add_argument("-o", "--output", required=True,
                   help="output mesh; the format follows the extension (what trimesh writes)")
    p.add_argument("--segments", type=int, default=4, help="segments per patch edge (default 4)")
    p.add_argument("--normals", choices=("file", "gouraud"), default="file")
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
    from .errors import SpherePatchError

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
