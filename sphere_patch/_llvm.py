"""Find a libLLVM that Dr.Jit's LLVM (CPU) backend can use, before Dr.Jit first needs it.

Dr.Jit loads libLLVM lazily, the first time an LLVM array is used, from
``DRJIT_LIBLLVM_PATH`` or the system's default ``libLLVM.so``. On Debian 12 that default is
LLVM 14 or 15, with which Dr.Jit 1.5 crashes inside the JIT ("Cannot select: fminimum"). So
``import sphere_patch`` points ``DRJIT_LIBLLVM_PATH`` at the newest libLLVM >= 16 it can find,
unless the user set the variable already.
"""

from __future__ import annotations

import glob
import os
import re
import sys

from .errors import LLVMNotFoundError

#: Oldest LLVM major version that Dr.Jit 1.5 runs with (14 and 15 crash in instruction
#: selection).
MIN_LLVM_MAJOR = 16

#: Debian/Ubuntu package that provides a suitable libLLVM on the distributions we support.
APT_PACKAGE = "libllvm19"

_PATTERNS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib64/llvm*/lib*/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
    "/usr/local/opt/llvm/lib/libLLVM*.dylib",
)


def llvm_major(path: str) -> int | None:
    """Major LLVM version encoded in a library path, e.g. 19 for ``libLLVM-19.so`` or
    ``/usr/lib/llvm-19/lib/libLLVM.so.19.1``; None when the name carries none."""
    name = os.path.basename(path)
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", name)
    if m is None:
        m = re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def candidates() -> list[tuple[int, str]]:
    """(major, path) of every libLLVM found in the usual places, newest first."""
    found = {}
    for pattern in _PATTERNS:
        for path in glob.glob(pattern):
            major = llvm_major(path)
            if major is not None and os.path.isfile(path):
                found.setdefault(os.path.realpath(path), (major, path))
    return sorted(found.values(), key=lambda mp: (-mp[0], len(mp[1])))


def configure() -> str | None:
    """Make ``DRJIT_LIBLLVM_PATH`` name a usable libLLVM and return it.

    Respects a value the user set. Raises :class:`LLVMNotFoundError`, naming the package to
    install, when no libLLVM >= 16 is present. Returns None on macOS/Windows without a found
    library (Dr.Jit's own search is left to work there)."""
    user = os.environ.get("DRJIT_LIBLLVM_PATH")
    if user:
        if not os.path.exists(user):
            raise LLVMNotFoundError(
                f"DRJIT_LIBLLVM_PATH={user!r} does not exist; unset it to let sphere_patch "
                f"find libLLVM, or install one (Debian/Ubuntu: apt-get install {APT_PACKAGE})")
        return user
    good = [(major, path) for major, path in candidates() if major >= MIN_LLVM_MAJOR]
    if good:
        os.environ["DRJIT_LIBLLVM_PATH"] = good[0][1]
        return good[0][1]
    if not sys.platform.startswith("linux"):
        return None
    old = ", ".join(sorted({f"LLVM {m}" for m, _ in candidates()})) or "none"
    raise LLVMNotFoundError(
        f"Dr.Jit's LLVM backend needs libLLVM {MIN_LLVM_MAJOR} or newer (found: {old}; "
        f"LLVM 14/15 crash in Dr.Jit 1.5). Install it with: sudo apt-get install {APT_PACKAGE} "
        "(or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version 16 or newer)")
