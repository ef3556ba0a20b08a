#!/usr/bin/env bash
# Quickstart, main job: set up (idempotent), then render the default scene (spot as its smooth
# spherical-interpolation surface) to out/default.exr and out/default.png. Extra arguments go
# to `sphere-patch render` (e.g. --spp 128 --resolution 960x720; -o PATH writes elsewhere).
# A quick run: --spp 1 --resolution 16x12 -o /tmp/default.exr.
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;; esac   # this header
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
.venv/bin/sphere-patch render scenes/default.xml -o out/default.exr "$@"
