#!/usr/bin/env bash
# Quickstart, tests: set up (idempotent), then run the test suite. Extra arguments go to pytest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
# Two worker processes (pytest-xdist): the suite is mostly single-threaded Python and NumPy
# (its user time equals its wall time run serially), and each worker peaks at several GB, so
# two by default; SPHERE_PATCH_TEST_WORKERS=0 runs it in this process.
exec .venv/bin/python -m pytest -n "${SPHERE_PATCH_TEST_WORKERS:-2}" "$@"
