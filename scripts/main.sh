#!/usr/bin/env bash
# Quickstart, main job: set up (idempotent), then turn spot.obj into its smooth surface.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
mkdir -p out
.venv/bin/sphere-patch tessellate scenes/meshes/spot.obj -o out/spot_smooth.ply --segments 4 "$@"
