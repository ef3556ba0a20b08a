#!/usr/bin/env bash
# Make sure a libLLVM that Dr.Jit 1.5's CPU backend can use (major version 16 or newer) is
# installed; called by setup.sh, safe to run again.
#
# - Present already (in the places sphere_patch/_llvm.py searches, or DRJIT_LIBLLVM_PATH):
#   nothing to do.
# - Missing, on a system with apt: install the newest libllvm16..20 that apt offers, as root
#   or through passwordless sudo. apt's lists are refreshed only when they offer none.
# - Otherwise: exit 1 with a message saying what to install and how.
#
# SPHERE_PATCH_REINSTALL_LLVM=1 ignores what is present and always runs the apt branch, so CI
# exercises the install path on a machine that has everything (apt-get install of an
# installed package is a quick no-op). tests/test_setup.py drives this script against fake
# apt-cache/apt-get/id commands on PATH.
#
# Every test of a command's output reads the output from a variable: no pipeline, whose status
# would depend on which side exits first (`apt-cache policy | grep -q` fails with SIGPIPE
# under pipefail whenever grep stops reading early).
set -euo pipefail
case "${1:-}" in -h|--help) sed -n '2,/^[^#]/s/^# \{0,1\}//p' "$0"; exit 0 ;; esac   # this header

LLVM_VERSIONS=(20 19 18 17 16)  # newest first; Dr.Jit 1.5 crashes with LLVM 14 and 15

say() { printf '%s\n' "$*" >&2; }

have_llvm() {  # any libLLVM >= 16 where sphere_patch/_llvm.py looks for one
  local f name v
  if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ]; then return 0; fi
  for f in /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so* \
           /usr/lib64/libLLVM*.so* /usr/lib/libLLVM*.so* /usr/local/lib/libLLVM*.so*; do
    [ -e "$f" ] || continue
    name=${f##*/}
    if [[ $name =~ ^libLLVM[-.]?(so\.)?([0-9]+) ]]; then v=${BASH_REMATCH[2]}
    elif [[ $f =~ /llvm-([0-9]+)/ ]]; then v=${BASH_REMATCH[1]}
    else continue; fi
    if [ "$v" -ge 16 ]; then return 0; fi
  done
  return 1
}

# How to run a command as root: directly, through passwordless sudo, or not at all.
if [ "$(id -u)" = 0 ]; then
  as_root() { "$@"; }
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  as_root() { sudo -n "$@"; }
else
  as_root() { return 1; }
  no_root=1
fi

newest_offered() {  # print the newest libllvmN that apt can install; status 1 if none
  local v out
  for v in "${LLVM_VERSIONS[@]}"; do
    out=$(apt-cache policy "libllvm$v" 2>/dev/null) || continue
    if [[ $out =~ Candidate:\ *[0-9] ]]; then printf 'libllvm%s\n' "$v"; return 0; fi
  done
  return 1
}

if [ "$(uname -s)" != Linux ]; then exit 0; fi  # macOS: Dr.Jit finds Homebrew's LLVM itself
if [ "${SPHERE_PATCH_REINSTALL_LLVM:-0}" != 1 ] && have_llvm; then exit 0; fi

if ! command -v apt-get >/dev/null 2>&1 || ! command -v apt-cache >/dev/null 2>&1; then
  say "sphere-patch: Dr.Jit's CPU backend needs libLLVM 16 or newer, and this system has no apt."
  say "Install LLVM 16+ with your package manager, or set DRJIT_LIBLLVM_PATH to its libLLVM.so."
  exit 1
fi

pkg=$(newest_offered) || pkg=""
if [ -z "$pkg" ] && [ -z "${no_root:-}" ]; then
  say "==> refreshing apt's package lists"
  as_root apt-get update -qq >/dev/null 2>&1 || say "sphere-patch: apt-get update failed; using the lists as they are"
  pkg=$(newest_offered) || pkg=""
fi

if [ -n "${no_root:-}" ]; then
  say "sphere-patch: Dr.Jit's CPU backend needs libLLVM 16 or newer, and installing it needs root."
  say "Run as root (or with sudo), then run this command again:"
  say "    apt-get update && apt-get install -y ${pkg:-libllvm19}"
  say "(${pkg:+$pkg is the newest libllvm16..20 your apt lists offer; }or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version 16 or newer)"
  exit 1
fi

if [ -z "$pkg" ]; then
  say "sphere-patch: none of libllvm20, 19, 18, 17, 16 is offered by this system's apt sources"
  say "(apt-cache policy libllvmN shows no candidate). Install LLVM 16+ from another source"
  say "(e.g. the LLVM project's apt repository) and set DRJIT_LIBLLVM_PATH to its libLLVM.so."
  exit 1
fi

say "==> installing $pkg (apt)"
apt_install_pkg() { as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$pkg" >/dev/null; }
if ! apt_install_pkg 2>/dev/null; then
  # Stale lists can name a version the mirror no longer has: refresh them and try once more.
  as_root apt-get update -qq >/dev/null 2>&1 || true
  if ! apt_install_pkg; then
    say "sphere-patch: apt-get install $pkg failed (see apt's message above)."
    exit 1
  fi
fi
