"""Where render tasks run: in this process, or on a Dask cluster (:mod:`sphere_patch.tools.cluster`).

A *task* is a module-level function of picklable arguments (a scene's path and options,
seeds, ...) that loads what it needs through :func:`cached` and returns NumPy arrays. The
same task functions run in both places, so a render on a cluster computes what the single
process computes, and the caller merges the results the same way (``render.PassSum``).

A runner has three methods: ``call(fn, *args)`` runs one task and returns its result,
``run(fn, calls)`` runs ``fn(*args)`` for every tuple in ``calls`` and yields
``(index into calls, result)`` as they finish, and ``share(obj)`` turns a large argument that
many tasks take (a :class:`Shipped` scene) into one that travels to each worker once.
:func:`open_runner` makes the runner that the command-line options ask for;
:func:`add_options` adds those options to a parser.

**Reproducibility.** Mitsuba's film adds each sample into the pixels its reconstruction
filter covers from whichever Dr.Jit thread traced it, so with more than one Dr.Jit thread
the order of the float32 additions, and with it the last bit of some pixels, changes from
run to run (Mitsuba's own ``path`` on the Cornell box with the default gaussian filter: 247
of 4096 pixels differ between two identical renders on 2 threads, none on 1 thread or with
the box filter). A pass is therefore bit-reproducible, in any process, when its process
renders with one Dr.Jit thread (``threads=1``); that is what the exactness tests use.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import time

from ..errors import SpherePatchError
from .threads import set_threads

#: Objects :func:`cached` keeps per process (the most recently used).
CACHE_SIZE = 4

_CACHE: collections.OrderedDict = collections.OrderedDict()


def cached(key, build):
    """The object ``build()`` made for ``key`` in this process, built on first use.

    A worker keeps the scenes it loaded, so that the tasks which follow on it skip the load
    (seconds, the prisms are built then) and reuse its compiled kernels; beyond
    :data:`CACHE_SIZE` entries the least recently used is dropped, which bounds the memory
    of a long sweep. ``key`` must be hashable and say everything ``build`` depends on."""
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    value = build()
    _CACHE[key] = value
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return value


def clear_cache():
    """Drop everything :func:`cached` holds in this process."""
    _CACHE.clear()


@dataclasses.dataclass(frozen=True)
class Shipped:
    """A source file (an XML scene or a mesh) and the files a scene names, as bytes, for
    workers that cannot read them by path: ``files`` holds (path relative to the common
    folder of them all, bytes), ``source`` the source's own relative path, ``digest`` a
    SHA-256 over everything (the key of the unpacked copy on each worker)."""

    source: str
    files: tuple
    digest: str


def _named_files(xml_path):
    """The files an XML scene names (``filename`` parameters, ``<include>``s, recursively),
    absolute; refuses names it cannot ship (parameters, absolute paths)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(xml_path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise SpherePatchError(f"--ship: cannot read {xml_path} ({exc})") from exc
    here = os.path.dirname(xml_path)
    found = []
    for el in root.iter():
        name = el.get("filename") if el.tag == "include" else (
            el.get("value") if el.get("name") == "filename" else None)
        if name is None:
            continue
        if "$" in name or os.path.isabs(name):
            raise SpherePatchError(f"--ship: {xml_path} names the file {name!r}; only literal "
                                   "paths relative to the scene can be shipped")
        path = os.path.normpath(os.path.join(here, name))
        found.append(path)
        if el.tag == "include":
            found += _named_files(path)
    return found


def ship(path):
    """:class:`Shipped` of ``path``: the file, and for an XML scene every file it names."""
    import hashlib

    path = os.path.abspath(path)
    paths = [path] + (_named_files(path) if path.lower().endswith(".xml") else [])
    base = os.path.commonpath([os.path.dirname(p) for p in paths])
    files, digest = [], hashlib.sha256()
    for p in dict.fromkeys(paths):
        try:
            with open(p, "rb") as f:
                data = f.read()
        except OSError as exc:
            raise SpherePatchError(f"--ship: cannot read {p} ({exc.strerror})") from exc
        rel = os.path.relpath(p, base)
        files.append((rel, data))
        digest.update(rel.encode() + b"\0" + hashlib.sha256(data).digest())
    return Shipped(os.path.relpath(path, base), tuple(files), digest.hexdigest())


def unpack(shipped):
    """The path of the shipped source in this process's copy of the files (written to a
    temporary folder on first use, removed when the process exits)."""
    def build():
        import atexit
        import shutil
        import tempfile

        folder = tempfile.mkdtemp(prefix="sphere_patch_shipped_")
        atexit.register(shutil.rmtree, folder, True)
        for rel, data in shipped.files:
            os.makedirs(os.path.dirname(os.path.join(folder, rel)), exist_ok=True)
            with open(os.path.join(folder, rel), "wb") as f:
                f.write(data)
        return os.path.join(folder, shipped.source)
    return cached(("shipped", shipped.digest), build)


def check_count(option, value, minimum=1):
    """Refuse a count below ``minimum`` with an error naming the option."""
    if value is not None and int(value) < minimum:
        raise SpherePatchError(f"{option} must be at least {minimum}, got {value}")


class LocalRunner:
    """Runs every task here, one after another (the single-process path)."""

    in_process = True

    def share(self, obj):
        """``obj`` as a task argument (a :class:`Shipped`)."""
        return obj

    def call(self, fn, *args):
        return fn(*args)

    def run(self, fn, calls):
        for i, args in enumerate(calls):
            yield i, fn(*args)


@contextlib.contextmanager
def open_runner(workers=None, scheduler=None, threads=None):
    """The runner that the options ask for, closed (cluster shut down, this process's cache
    dropped) on exit.

    - neither: :class:`LocalRunner` (``threads``: Dr.Jit threads of this process);
    - ``workers=K``: a Dask cluster of K worker processes on this machine
      (``distributed.LocalCluster``, nothing to start beforehand); each worker renders with
      ``threads`` Dr.Jit threads, by default this machine's cores // K;
    - ``scheduler=ADDRESS``: the running Dask cluster at that address; its workers keep
      Dr.Jit's default (all their cores) unless ``threads`` is given."""
    check_count("--workers", workers)
    check_count("--threads", threads)
    if workers is not None and scheduler:
        raise SpherePatchError("--workers and --scheduler exclude each other: --workers starts "
                               "a cluster on this machine, --scheduler uses a running one")
    try:
        if workers is None and not scheduler:
            previous = set_threads(threads)
            try:
                yield LocalRunner()
            finally:                 # an API caller's process gets its threads back
                set_threads(previous)
            return
        from . import cluster  # lazy: it imports distributed (heavy), needed for a cluster only
        if scheduler:
            with cluster.connect(scheduler, threads) as runner:
                yield runner
        else:
            with cluster.local(int(workers), threads) as runner:
                yield runner
    finally:
        clear_cache()


def add_options(parser):
    """The options of :func:`open_runner` (``--workers``, ``--scheduler``, ``--threads``)."""
    g = parser.add_argument_group("where the tasks run (default: in this process)")
    g.add_argument("--workers", type=int, metavar="K",
                   help="run the tasks on a Dask cluster of K worker processes on this machine")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the tasks on the running Dask cluster at ADDRESS "
                        "(e.g. tcp://10.0.0.5:8786); see docs/clusters.md for Slurm")
    g.add_argument("--ship", action="store_true",
                   help="send the scene (or mesh) file and the files it names to the workers "
                        "with the tasks, for workers that cannot read them by path")
    g.add_argument("--threads", type=int, metavar="N",
                   help="Dr.Jit CPU threads per process (default: all cores here, cores // K "
                        "per worker with --workers); 1 makes every pass bit-reproducible")


def runner_from_args(args):
    """:func:`open_runner` for the options of :func:`add_options`."""
    return open_runner(args.workers, args.scheduler, args.threads)


class Progress:
    """One progress bar over all the passes of a run: passes done out of all (those resumed
    from disk included) and the samples per second of the passes rendered in this run.
    ``enabled=False`` draws nothing; :meth:`write` then prints."""

    def __init__(self, total, done=0, desc="rendering", enabled=True):
        self.bar = None
        self.samples = 0
        self.t0 = time.perf_counter()
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, desc=desc, unit="pass")

    def advance(self, passes, samples):
        """``passes`` more passes done, of ``samples`` samples in all."""
        self.samples += samples
        if self.bar is not None:
            rate = self.samples / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix_str(f"{rate / 1e6:.3f} M samples/s", refresh=False)
            self.bar.update(passes)

    def write(self, message):
        if self.bar is not None:
            self.bar.write(message)
        else:
            print(message)

    def close(self):
        if self.bar is not None:
            self.bar.close()
