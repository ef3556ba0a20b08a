#!/usr/bin/env bash
# The accuracy study (issue 3): prints the Markdown table and writes docs/accuracy/
# (accuracy.json, convergence.png, torus_heatmap.png). About 4 minutes on 2 cores.
# Extra arguments go to `sphere-patch accuracy` (e.g. --steps 60 --levels 5).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
exec .venv/bin/sphere-patch accuracy --figures docs/accuracy --json docs/accuracy/accuracy.json "$@"
