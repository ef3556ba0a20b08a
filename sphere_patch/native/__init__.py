"""The native exact-mode shape: a C++ Mitsuba plugin (``spherepatch_native``) whose ray
intersection is the Newton solve of ``src/intersect.h``, called by Embree inside Mitsuba's own
traversal, so that every Mitsuba integrator sees the smooth surface.

Mitsuba 3.9.1 cannot trace a shape defined in Python, so on the CPU variants the per-ray work
runs natively, compiled against the installed wheels by :func:`build` (``scripts/setup.sh``
runs it; ``python -m sphere_patch.native`` does the same by hand). The library lands in
``sphere_patch/native/_build/plugins/spherepatch_native.so`` with a stamp of what it was built
from (:func:`expected_build_info`): the sources, the Mitsuba and Dr.Jit versions and the
variants. :func:`load` refuses a library whose stamp differs, naming both, rather than let a
mismatched class layout crash inside Mitsuba.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

from ..errors import SpherePatchError

HERE = Path(__file__).resolve().parent
#: Where the library is built (override with SPHERE_PATCH_NATIVE_DIR).
BUILD_DIR = Path(os.environ.get("SPHERE_PATCH_NATIVE_DIR", HERE / "_build"))
PLUGIN = "spherepatch_native"
#: The CPU variants compiled (each about 8 s on one core; they build in parallel);
#: SPHERE_PATCH_NATIVE_VARIANTS=llvm_ad_rgb,... builds fewer (a developer's quick rebuild).
_ALL_VARIANTS = ("llvm_ad_rgb", "llvm_ad_mono", "llvm_ad_spectral", "llvm_ad_mono_polarized",
                 "llvm_ad_spectral_polarized", "scalar_rgb", "scalar_spectral",
                 "scalar_spectral_polarized")
VARIANTS = tuple(v for v in os.environ.get("SPHERE_PATCH_NATIVE_VARIANTS", "").split(",") if v) \
    or _ALL_VARIANTS
#: What the wheel was compiled for (-march=haswell): a CPU without these cannot run the
#: library (Linux /proc/cpuinfo flag names).
CPU_FLAGS = ("avx2", "fma", "f16c", "bmi2")


class NativeError(SpherePatchError, RuntimeError):
    """The native shape cannot be built or loaded; the message says what to do."""


def library_path() -> Path:
    return BUILD_DIR / "plugins" / f"{PLUGIN}.so"


def _sources():
    return sorted([HERE / "CMakeLists.txt", *(HERE / "src").glob("*.h"),
                   *(HERE / "src").glob("*.cpp"), *(HERE / "src").glob("*.inl")])


def expected_build_info() -> str:
    """What a current library was built from: Mitsuba's and Dr.Jit's versions, the variants
    and a hash of the sources (rebuilt when any changes)."""
    import drjit
    import mitsuba

    digest = hashlib.sha256()
    for path in _sources():
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return (f"mitsuba {mitsuba.__version__} | drjit {drjit.__version__} | "
            f"variants {','.join(VARIANTS)} | sources {digest.hexdigest()[:16]}")


def library_build_info(path=None) -> str | None:
    """The build stamp compiled into the library at ``path``, or None where it cannot be
    read."""
    path = Path(path or library_path())
    if not path.is_file():
        return None
    try:
        lib = ctypes.CDLL(str(path), mode=os.RTLD_LOCAL)
        fn = lib.spherepatch_build_info
        fn.restype = ctypes.c_char_p
        return fn().decode()
    except (OSError, AttributeError):
        return None


def missing_cpu_flags() -> list[str]:
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return []
    for line in text.splitlines():
        if line.startswith("flags"):
            have = set(line.split(":", 1)[1].split())
            return [flag for flag in CPU_FLAGS if flag not in have]
    return []


def _tool(name):
    """A build tool: the virtual environment's (pip's cmake, ninja) first, then PATH."""
    local = Path(sys.executable).parent / name
    return str(local) if local.exists() else shutil.which(name)


def _compiler():
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def build(force=False, quiet=True) -> Path:
    """Compile the plugin unless a current one is there (or ``force``); its path."""
    info = expected_build_info()
    if not force and library_build_info() == info:
        return library_path()
    import drjit
    import mitsuba
    import nanobind

    cmake, ninja, cxx = _tool("cmake"), _tool("ninja"), _compiler()
    missing = [name for name, tool in (("cmake", cmake), ("ninja", ninja), ("a C++ compiler (g++)", cxx))
               if tool is None]
    if missing:
        raise NativeError(
            f"sphere_patch: building the native exact-mode shape needs {', '.join(missing)}. "
            "Run `bash scripts/setup.sh` as root (it installs g++ through apt and cmake, ninja "
            "and nanobind from PyPI), or `apt-get install -y g++` as root and then "
            "`python -m sphere_patch.native`.")
    build_dir = BUILD_DIR / "cmake"
    build_dir.mkdir(parents=True, exist_ok=True)
    root = lambda module: os.path.dirname(module.__file__)
    configure = [cmake, "-S", str(HERE), "-B", str(build_dir), "-G", "Ninja",
                 f"-DCMAKE_MAKE_PROGRAM={ninja}", f"-DCMAKE_CXX_COMPILER={cxx}",
                 "-DCMAKE_BUILD_TYPE=Release", f"-DMI_ROOT={root(mitsuba)}",
                 f"-DDRJIT_ROOT={root(drjit)}", f"-DNANOBIND_ROOT={root(nanobind)}",
                 f"-DSP_VARIANTS={';'.join(VARIANTS)}", f"-DSP_BUILD_INFO={info}",
                 f"-DSP_OUTPUT_DIR={BUILD_DIR / 'plugins'}"]
    for cmd in (configure, [cmake, "--build", str(build_dir), "--", f"-j{os.cpu_count() or 1}"]):
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise NativeError(f"sphere_patch: building the native shape failed "
                              f"({' '.join(cmd[:3])} ...):\n{result.stdout[-4000:]}\n"
                              f"{result.stderr[-4000:]}")
    if not quiet:
        print(f"built {library_path()}")
    return library_path()


@functools.lru_cache(maxsize=None)
def load() -> Path:
    """Make ``spherepatch_native`` loadable by Mitsuba's plugin manager (once per process):
    check the library against the installed wheels and this CPU, then put its folder on the
    file resolver. A clear :class:`NativeError` where it is missing or stale."""
    missing = missing_cpu_flags()
    if missing:
        raise NativeError(f"sphere_patch: this CPU lacks {', '.join(missing)}, which the "
                          "Mitsuba wheel and the native shape are compiled for (-march=haswell)")
    path = library_path()
    have, want = library_build_info(path), expected_build_info()
    if have is None:
        raise NativeError(f"sphere_patch: the native exact-mode shape is not built ({path} is "
                          "missing). Run `bash scripts/setup.sh` (or `python -m "
                          "sphere_patch.native`).")
    if have != want:
        raise NativeError(f"sphere_patch: the native shape at {path} was built for "
                          f"[{have}], but this environment has [{want}]. Rebuild it: "
                          "`python -m sphere_patch.native` (or `bash scripts/setup.sh`).")
    import mitsuba as mi

    mi.file_resolver().prepend(str(BUILD_DIR))
    return path


def available(variant: str | None) -> bool:
    """Whether ``variant`` is one the native shape was compiled for."""
    return variant in VARIANTS
