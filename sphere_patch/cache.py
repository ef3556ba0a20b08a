"""A disk cache for what preprocessing builds (prisms, the kernel's per-prism arrays, the walk
analysis), so that a second process rendering the same shape does not build it again.

An entry is a set of NumPy arrays keyed by a SHA-256 of

- what was built (``kind``),
- every input that the result depends on (arrays by dtype, shape and bytes; other values by
  ``repr``),
- the source code of the package (every ``sphere_patch/*.py``), so that a change of the code
  never reads an entry the old code wrote.

Entries are ``.npz`` files in ``$SPHERE_PATCH_CACHE`` (default ``~/.cache/sphere-patch``),
written to a temporary name and renamed, so concurrent processes (Dask workers) never see a
half-written one. ``SPHERE_PATCH_CACHE=off`` disables the cache. The directory is held to
``SPHERE_PATCH_CACHE_MAX_MB`` megabytes (default 2048): after a write, the entries used least
recently (a hit refreshes an entry's time) are removed until it holds at most that. A cache that cannot be
written (read-only home, full disk) is skipped with one warning; the result is built as if
there were none. An entry that cannot be read is rebuilt.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import tempfile
import warnings

import numpy as np

__all__ = ["cache_dir", "cached", "cached_dataclass", "code_version"]

_OFF = ("off", "0", "no", "false", "")


def cache_dir():
    """The cache's directory, or None when ``SPHERE_PATCH_CACHE`` disables it."""
    value = os.environ.get("SPHERE_PATCH_CACHE")
    if value is None:
        return os.path.join(os.path.expanduser("~"), ".cache", "sphere-patch")
    return None if value.strip().lower() in _OFF else value


@functools.lru_cache(maxsize=None)
def code_version() -> str:
    """SHA-256 of the package's source files (names and contents)."""
    here = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for root, dirs, files in os.walk(here):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(root, name)
            h.update(os.path.relpath(path, here).encode())
            with open(path, "rb") as f:
                h.update(f.read())
    return h.hexdigest()


def _feed(h, value):
    """Hash ``value`` unambiguously (type tags and lengths before contents)."""
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"a{a.dtype.str}{a.shape}".encode())
        # the buffer itself, the bytes tobytes() would copy (a second process hashes the
        # prisms' arrays, some 100 MB, before it reads its first entry)
        h.update(a.reshape(-1).view(np.uint8) if a.size else b"")
    elif isinstance(value, (list, tuple)):
        h.update(f"l{len(value)}".encode())
        for v in value:
            _feed(h, v)
    elif isinstance(value, dict):
        h.update(f"d{len(value)}".encode())
        for k in sorted(value):
            _feed(h, str(k))
            _feed(h, value[k])
    else:
        r = repr(value).encode()
        h.update(f"v{len(r)}".encode())
        h.update(r)


def key(kind, inputs) -> str:
    h = hashlib.sha256()
    _feed(h, [kind, code_version(), inputs])
    return h.hexdigest()


_warned_unwritable = False


def cached(kind, inputs, build):
    """``build()`` (a dict of NumPy arrays), or the entry stored for ``kind`` and ``inputs``."""
    global _warned_unwritable
    root = cache_dir()
    if root is None:
        return build()
    path = os.path.join(root, f"{kind}-{key(kind, inputs)[:40]}.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
        os.utime(path)   # recently used: kept longest by _trim
        return out
    except FileNotFoundError:
        pass
    except Exception:   # a truncated or foreign file: build again, overwrite below
        pass
    result = build()
    for k, v in result.items():   # (object arrays would need pickle, which loading refuses)
        if np.asarray(v).dtype == object:
            raise TypeError(f"cache entry {kind!r}: field {k!r} is not a numeric array")
    try:
        os.makedirs(root, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=root, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **{k: np.asarray(v) for k, v in result.items()})
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        _trim(root, keep=path)
    except OSError as e:
        if not _warned_unwritable:
            _warned_unwritable = True
            warnings.warn(f"sphere_patch: cannot write the preprocessing cache in {root!r} ({e}); "
                          "set SPHERE_PATCH_CACHE to a writable directory, or to 'off'",
                          stacklevel=2)
    return result


def max_bytes() -> int:
    return int(float(os.environ.get("SPHERE_PATCH_CACHE_MAX_MB", "2048")) * 2 ** 20)


def _trim(root, keep):
    """Remove the least recently used entries of ``root`` (never ``keep``, just written)
    until the entries take at most :func:`max_bytes`."""
    entries = []
    for name in os.listdir(root):
        if name.endswith(".npz"):
            try:
                st = os.stat(os.path.join(root, name))
            except FileNotFoundError:   # removed by another process meanwhile
                continue
            entries.append((st.st_mtime, st.st_size, os.path.join(root, name)))
    total, limit = sum(e[1] for e in entries), max_bytes()
    for _, size, path in sorted(entries):
        if total <= limit:
            break
        if path != keep:
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
            total -= size


def cached_dataclass(cls, kind, inputs, build):
    """As :func:`cached`, for a dataclass whose fields are all arrays."""
    def fields():
        value = build()
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(cls)}

    return cls(**cached(kind, inputs, fields))
