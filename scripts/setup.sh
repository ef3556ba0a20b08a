#!/usr/bin/env bash
# Idempotent setup: a libLLVM that Dr.Jit 1.5 can use, and .venv at the repository root with
# sphere-patch (editable) and its test dependencies. Safe to run again: it only does what is
# missing. Source of truth for the two Quickstart commands (scripts/main.sh, scripts/test.sh).
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;; esac   # this header
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null 2>&1; then sudo -n "$@"; else return 1; fi; }

apt_install() {  # apt_install PKG...: install as root (or via sudo), updating lists once if needed
  if ! as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null 2>&1; then
    as_root apt-get update -qq >/dev/null 2>&1 || true
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
  fi
}

# A libLLVM >= 16 for Dr.Jit (apt, as root); see setup_llvm.sh.
bash "$root/scripts/setup_llvm.sh"
# A C++ compiler for the native exact-mode shape (apt, as root); see setup_compiler.sh.
bash "$root/scripts/setup_compiler.sh"

if [ ! -x .venv/bin/python ]; then
  echo "==> creating .venv"
  if ! python3 -m venv .venv 2>/dev/null; then
    rm -rf .venv
    pyver=$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    apt_install "python${pyver}-venv" || apt_install python3-venv
    python3 -m venv .venv
  fi
fi

# Reinstall only when pyproject.toml changed since the last successful install.
stamp=.venv/.sphere-patch-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || ! .venv/bin/python -c 'import sphere_patch' 2>/dev/null; then
  echo "==> installing sphere-patch and its dependencies into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi

# The native exact-mode shape, compiled against the installed Mitsuba and Dr.Jit wheels;
# rebuilt only when its sources or the wheels changed (sphere_patch/native), or when
# SPHERE_PATCH_REBUILD_NATIVE=1 asks for it (CI does, to exercise the build).
native_args=()
if [ "${SPHERE_PATCH_REBUILD_NATIVE:-0}" = 1 ]; then native_args+=(--force); fi
.venv/bin/python -m sphere_patch.native "${native_args[@]}"
