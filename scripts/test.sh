#!/usr/bin/env bash
# Quickstart, tests: set up (idempotent), then run the test suite. Extra arguments go to pytest.
#
# Two tiers. By default the fast tier: every test not marked `slow`; it covers every module
# and every property the suite checks, and is sized for at most 10 minutes on the 2-core
# development machine with a cold kernel cache (about half the whole suite's time). The slow tier (tests/slow_tier.py says which tests and why; the
# marker is registered in tests/conftest.py) repeats on more corpus meshes, inputs or
# variants what the fast tier checks, and holds the longer smoke runs of scripts/
# (tests/test_scripts.py). SPHERE_PATCH_SLOW=1 runs both tiers (as .ci/run does); with it,
# `-m slow` runs the slow tier alone. Plain `.venv/bin/python -m pytest` runs both.
#
# Two worker processes (pytest-xdist): the suite is mostly single-threaded Python and NumPy
# (its user time equals its wall time run serially), and each worker peaks at several GB, so
# two by default; SPHERE_PATCH_TEST_WORKERS=0 runs it in this process. The fast tier runs with
# `--dist loadgroup`: the corpus tests of one mesh in one worker, which builds its scene once
# (conftest.py).
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;; esac   # this header
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
tier=(-m "not slow")
if [ "${SPHERE_PATCH_SLOW:-0}" = 1 ]; then tier=(); fi
workers=(-n "${SPHERE_PATCH_TEST_WORKERS:-2}")
# (the fast tier only: on both tiers the largest meshes' groups end the run on one worker)
if [ "${SPHERE_PATCH_TEST_WORKERS:-2}" != 0 ] && [ "${SPHERE_PATCH_SLOW:-0}" != 1 ]; then
  workers+=(--dist loadgroup)
fi
exec .venv/bin/python -m pytest "${workers[@]}" "${tier[@]}" "$@"
