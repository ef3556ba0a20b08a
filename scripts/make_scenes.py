"""Regenerate the analytic meshes of scenes/meshes (with exact normals, as PLY).

    .venv/bin/python scripts/make_scenes.py [--out DIR]

Writes cylinder.ply, cone.ply, torus.ply and icosphere.ply (ASCII PLY) into --out (default
scenes/meshes) and prints one line per file. The Table 1 surfaces come from
sphere_patch.study.references (the accuracy study's generators), so the scenes render exactly
the meshes that the accuracy table measures. The XML scenes in scenes/ are written by hand and
refer to these files."""

import argparse
import os

import numpy as np
import trimesh

import sphere_patch  # noqa: F401
from sphere_patch.study import references as refs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "scenes", "meshes")


def write(folder, name, v, f, n):
    path = os.path.join(folder, name)
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True,
                                                                  encoding="ascii")
    print(f"wrote {path}: {len(f)} triangles")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=OUT, help="folder of the PLY files (default: %(default)s)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    write(args.out, "cylinder.ply", *refs.Cylinder().mesh(0))
    write(args.out, "cone.ply", *refs.Cone(apex="faces").mesh(0))
    write(args.out, "torus.ply", *refs.Torus().mesh(0))
    ico = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(ico.vertices)
    write(args.out, "icosphere.ply", v, np.asarray(ico.faces),
          v / np.linalg.norm(v, axis=1, keepdims=True))


if __name__ == "__main__":
    main()
