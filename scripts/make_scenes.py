"""Regenerate the analytic meshes of scenes/meshes (with exact normals, as PLY).

    .venv/bin/python scripts/make_scenes.py

The Table 1 surfaces come from sphere_patch.study.references (the accuracy study's generators), so
the scenes render exactly the meshes that the accuracy table measures. The XML scenes in
scenes/ are written by hand and refer to these files."""

import os

import numpy as np
import trimesh

import sphere_patch  # noqa: F401
from sphere_patch.study import references as refs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "scenes", "meshes")


def write(name, v, f, n):
    path = os.path.join(OUT, name)
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True,
                                                                  encoding="ascii")
    print(f"wrote {path}: {len(f)} triangles")


def main():
    os.makedirs(OUT, exist_ok=True)
    write("cylinder.ply", *refs.Cylinder().mesh(0))
    write("cone.ply", *refs.Cone(apex="faces").mesh(0))
    write("torus.ply", *refs.Torus().mesh(0))
    ico = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(ico.vertices)
    write("icosphere.ply", v, np.asarray(ico.faces), v / np.linalg.norm(v, axis=1, keepdims=True))


if __name__ == "__main__":
    main()
