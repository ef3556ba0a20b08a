"""``scripts/bench_render.py`` with the smooth shape's prisms at k x k on every patch.

``--subdivisions K`` makes every ``spherepatch`` shape built in this process use
``build_hulls(m, subdivisions=K)`` instead of the per-patch choice of
:func:`sphere_patch.trace.hulls.choose_subdivisions` (the shape itself has no such property), then
runs ``bench_render.py`` with the other arguments: its hot renders measure what the shell's
coarseness costs a render. Its second process is started afresh and uses the per-patch
choice (its figures are not of the K shell).

    .venv/bin/python scripts/bench_render_shells.py --subdivisions 2 [bench_render.py options]
"""

from __future__ import annotations

import argparse
import functools
import os
import runpy
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subdivisions", type=int, required=True)
    args, rest = ap.parse_known_args()
    from sphere_patch.trace import hulls

    hulls.build_hulls = functools.partial(hulls.build_hulls, subdivisions=args.subdivisions)
    print(f"(k = {args.subdivisions} on every patch of the smooth shape's shell; the second "
          f"process below uses the per-patch choice)")
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_render.py")
    sys.argv = [script] + rest
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main()
