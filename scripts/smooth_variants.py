"""The variants of ``method="smooth"`` tried before the chosen one, measured as in the README
table (*Smooth variant*, "What was tried"): dist_max / M at level 0 on the cylinder and torus.

``sphere_patch/surface/smooth.py`` holds the chosen construction only (Dupin vertex functions, the
rank-1 edge term, a linear edge blend). The variants lived in it as switches up to commit
e58c2dd (``VERTEX_MODEL``, ``EDGE_BLEND``, ``RANK1_CORRECTION``); this script loads that
version of the module from the repository's own history (``git show``), registers it under
another method name, and measures each setting of the switches next to the current
module, so the table can be reproduced without the switches living on in the renderer.
Needs the git history (a clone, not an export). Not a test: run it by hand.

    .venv/bin/python scripts/smooth_variants.py [--steps 40]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import types

import sphere_patch as sp
from sphere_patch.surface import paper as _surface
from sphere_patch.study import accuracy as acc
from sphere_patch.study import references as refs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the last commit whose smooth.py had the variant switches
COMMIT = "e58c2dd"
NAME = "smooth_variants"
#: (label, VERTEX_MODEL, RANK1_CORRECTION, EDGE_BLEND), the README's rows in order
VARIANTS = (
    ("quadric vertex functions, no rank-1 term", "quadric", False, "linear"),
    ("Dupin vertex functions, no rank-1 term", "dupin", False, "linear"),
    ("Dupin + rank-1 edge term, smoothstep edge blend", "dupin", True, "smoothstep"),
    ("Dupin + rank-1 edge term, linear edge blend (chosen)", "dupin", True, "linear"),
    ("quadric + rank-1 edge term", "quadric", True, "linear"),
)


def load_variant_module():
    """smooth.py at :data:`COMMIT`, as module ``sphere_patch.surface.smooth_variants``, registered
    as construction :data:`NAME` (its own study evaluator, which that version registered at
    import, is cut off: the study lives in sphere_patch.study now)."""
    source = subprocess.run(["git", "-C", ROOT, "show", f"{COMMIT}:sphere_patch/smooth.py"],
                            check=True, capture_output=True, text=True).stdout
    source = source.split("# Accuracy-study evaluator")[0]
    source = source.replace('METHOD_NAME = "smooth"', f'METHOD_NAME = "{NAME}"')
    # that version lived in the flat package, beside surface.py (now surface/paper.py)
    source = source.replace("from . import surface as _surface", "from . import paper as _surface")
    module = types.ModuleType(f"sphere_patch.surface.{NAME}")
    module.__package__ = "sphere_patch.surface"
    sys.modules[module.__name__] = module
    exec(compile(source, f"{COMMIT}:sphere_patch/smooth.py", "exec"), module.__dict__)
    assert NAME in _surface.CONSTRUCTIONS
    return module


class _Evaluator:
    """The study's evaluator interface over a PatchMesh of one construction."""

    def __init__(self, mesh, method):
        self.surface = sp.PatchMesh(None, None, method=method, _prepared=mesh.prepared)

    def evaluate(self, face_ids, bary):
        return self.surface.evaluate(face_ids, bary)

    def normal(self, face_ids, bary):
        return self.surface.normal(face_ids, bary)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40, help="grid steps per face edge")
    args = ap.parse_args()
    old = load_variant_module()
    surfaces = {r.name: r for r in refs.REFERENCES() if r.name in ("cylinder", "torus")}
    meshes = {}
    for name, ref in surfaces.items():
        v, f, n = ref.mesh(0)
        meshes[name] = sp.PatchMesh(v, f, n)
    print(f"| variant | {' | '.join(surfaces)} |")
    print("|---|" + "---:|" * len(surfaces))
    rows = [(label, NAME, (model, rank1, blend)) for label, model, rank1, blend in VARIANTS]
    rows.append(("current sphere_patch/surface/smooth.py", "smooth", None))
    for label, method, switches in rows:
        if switches is not None:
            old.VERTEX_MODEL, old.RANK1_CORRECTION, old.EDGE_BLEND = switches
        cells = [acc.measure(_Evaluator(meshes[s], method), ref, meshes[s], steps=args.steps)
                 ["dist_max"] for s, ref in surfaces.items()]
        print(f"| {label} | " + " | ".join(f"{c:.4f}" for c in cells) + " |")


if __name__ == "__main__":
    main()
