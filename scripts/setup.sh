#!/usr/bin/env bash
# Idempotent setup: a libLLVM that Dr.Jit 1.5 can use, and .venv at the repository root with
# sphere-patch (editable) and its test dependencies. Safe to run again: it only does what is
# missing. Source of truth for the two Quickstart commands (scripts/main.sh, scripts/test.sh).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null 2>&1; then sudo "$@"; else return 1; fi; }

have_llvm() {
  # Any libLLVM of major version >= 16 in the places sphere_patch/_llvm.py searches.
  local f v
  for f in /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so* /usr/lib64/libLLVM*.so* /usr/lib/libLLVM*.so* /usr/local/lib/libLLVM*.so*; do
    [ -e "$f" ] || continue
    v=$(basename "$f" | sed -nE 's/^libLLVM[-.]?(so\.)?([0-9]+).*/\2/p')
    [ -n "$v" ] || v=$(echo "$f" | sed -nE 's#.*/llvm-([0-9]+)/.*#\1#p')
    if [ -n "$v" ] && [ "$v" -ge 16 ]; then return 0; fi
  done
  [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ]
}

apt_install() {  # apt_install PKG...: install as root (or via sudo), updating lists once if needed
  if ! as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null 2>&1; then
    as_root apt-get update -qq >/dev/null 2>&1 || true
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
  fi
}

if [ "$(uname -s)" = Linux ] && ! have_llvm; then
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "sphere-patch: Dr.Jit's CPU backend needs libLLVM 16 or newer; install it with your" >&2
    echo "package manager, or set DRJIT_LIBLLVM_PATH to its libLLVM.so." >&2
    exit 1
  fi
  if [ "$(id -u)" != 0 ] && ! sudo -n true 2>/dev/null; then
    echo "sphere-patch: Dr.Jit's CPU backend needs libLLVM 16 or newer. Run as root:" >&2
    echo "    apt-get update && apt-get install -y libllvm19" >&2
    exit 1
  fi
  echo "==> installing libLLVM (apt)"
  as_root apt-get update -qq >/dev/null 2>&1 || true
  pkg=""
  for v in 20 19 18 17 16; do
    if apt-cache policy "libllvm$v" 2>/dev/null | grep -q 'Candidate: [0-9]'; then pkg="libllvm$v"; break; fi
  done
  if [ -z "$pkg" ]; then
    echo "sphere-patch: no libllvm16..20 package in this distribution's apt sources." >&2
    echo "Install LLVM 16+ (e.g. from apt.llvm.org) and set DRJIT_LIBLLVM_PATH." >&2
    exit 1
  fi
  apt_install "$pkg"
fi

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
