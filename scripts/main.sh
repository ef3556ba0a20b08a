#!/usr/bin/env bash
# Quickstart, main job: set up (idempotent), then render the default scene (spot as its smooth
# spherical-interpolation surface) to out/default.exr and out/default.png. Extra arguments go
# to `sphere-patch render` (e.g. --spp 128 --resolution 960x720).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
.venv/bin/sphere-patch render scenes/default.xml -o out/default.exr "$@"
