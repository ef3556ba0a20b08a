#!/usr/bin/env bash
# Make sure a C++ compiler (g++) is installed for the native exact-mode shape
# (sphere_patch/native); called by setup.sh, safe to run again.
#
# - Present already (g++, or $CXX): nothing to do.
# - Missing, on a system with apt: apt-get install g++, as root or through passwordless sudo,
#   refreshing apt's lists once if the first try fails.
# - Otherwise: exit 1 with the command to run as root.
#
# SPHERE_PATCH_REINSTALL_COMPILER=1 ignores what is present and always runs the apt branch, so
# CI exercises the install path on a machine that has everything (apt-get install of an
# installed package is a quick no-op). tests/test_setup.py drives this script against fake
# apt-get/id/sudo commands on PATH.
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;; esac   # this header

say() { printf '%s\n' "$*" >&2; }

have_compiler() {
  if [ -n "${CXX:-}" ] && command -v "$CXX" >/dev/null 2>&1; then return 0; fi
  command -v g++ >/dev/null 2>&1
}

if [ "$(uname -s)" != Linux ]; then exit 0; fi
if [ "${SPHERE_PATCH_REINSTALL_COMPILER:-0}" != 1 ] && have_compiler; then exit 0; fi

if [ "$(id -u)" = 0 ]; then
  as_root() { "$@"; }
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  as_root() { sudo -n "$@"; }
else
  say "sphere-patch: the native exact-mode shape needs a C++ compiler, and installing one needs root."
  say "Run as root (or with sudo), then run this command again:"
  say "    apt-get update && apt-get install -y g++"
  exit 1
fi

if ! command -v apt-get >/dev/null 2>&1; then
  say "sphere-patch: the native exact-mode shape needs a C++ compiler (g++ 12 or newer), and this"
  say "system has no apt. Install one with your package manager (or set CXX), then run this again."
  exit 1
fi

say "==> installing g++ (apt)"
install() { as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq g++ >/dev/null; }
if ! install 2>/dev/null; then
  as_root apt-get update -qq >/dev/null 2>&1 || true
  if ! install; then
    say "sphere-patch: apt-get install g++ failed (see apt's message above)."
    exit 1
  fi
fi
