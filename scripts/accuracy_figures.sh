#!/usr/bin/env bash
# The accuracy study: set up (idempotent), then print the Markdown table and write
# docs/accuracy/ (accuracy.json, convergence.png, torus_heatmap.png). About 4 minutes on 2
# cores. Extra arguments go to `sphere-patch accuracy` (e.g. --steps 60 --levels 5; --figures
# DIR --json PATH write elsewhere). A quick run: --steps 4 --levels 2 --methods paper.
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;; esac   # this header
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
exec .venv/bin/sphere-patch accuracy --figures docs/accuracy --json docs/accuracy/accuracy.json "$@"
