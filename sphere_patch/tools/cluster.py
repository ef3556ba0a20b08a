"""Runners on a Dask cluster (``distributed``); see :mod:`sphere_patch.tools.tasks` for the protocol.

Dask does the scheduling and the fault tolerance: a task whose worker dies (killed, out of
memory, its node lost) is run again on another worker, so a run loses nothing but the time
of the passes in flight; only a task that takes down several workers in a row
(``distributed.scheduler.allowed-failures``, 3 by default) fails the run.

Every worker needs what a single process needs: the same Python environment (sphere_patch
and its pinned Mitsuba and Dr.Jit), a libLLVM >= 16 (found by ``import sphere_patch``, which
:class:`DrJitSetup` runs on every worker before its first task), and the scene's files at the
path the client names.
"""

from __future__ import annotations

import contextlib
import logging

from distributed import Client, LocalCluster, as_completed
from distributed.diagnostics.plugin import WorkerPlugin

from ..errors import SpherePatchError
from .threads import cpu_count, set_threads


class DrJitSetup(WorkerPlugin):
    """Prepares every worker, those that join later or restart after a crash included,
    before its first task: imports sphere_patch (which points Dr.Jit at a usable libLLVM
    before Dr.Jit is loaded) and sets Dr.Jit's thread count (None: its default). With
    ``ignore_sigint`` the worker ignores SIGINT: a Ctrl-C in the terminal reaches the whole
    process group, and the workers of a local cluster should stop when the client shuts
    the cluster down, not print their own tracebacks."""

    name = "sphere-patch-drjit-setup"

    def __init__(self, threads=None, ignore_sigint=False):
        self.threads = threads
        self.ignore_sigint = ignore_sigint

    def setup(self, worker):
        set_threads(self.threads)
        if self.ignore_sigint:
            import signal
            import threading
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)


def _result(future):
    """A finished task's result; a task that killed its workers becomes a clear error."""
    from distributed.scheduler import KilledWorker

    try:
        return future.result()
    except KilledWorker as exc:
        raise SpherePatchError(f"a task was running on every worker that died while running it "
                               f"(Dask gave up on it: {exc}); a crash in the task itself, or "
                               "workers short of memory") from exc


class DaskRunner:
    """Runs tasks on the cluster of a ``distributed.Client``; ``threads``: Dr.Jit threads
    per worker (None: each worker's default); ``ignore_sigint``: see :class:`DrJitSetup`."""

    in_process = False

    def __init__(self, client, threads=None, ignore_sigint=False):
        self.client = client
        try:
            client.register_plugin(DrJitSetup(threads, ignore_sigint))
        except Exception as exc:       # a worker that cannot import sphere_patch, ...
            raise SpherePatchError(f"cannot prepare the Dask workers ({type(exc).__name__}: "
                                   f"{exc}); every worker needs sphere_patch installed in its "
                                   "Python environment") from exc

    def share(self, obj):
        """``obj`` scattered to every worker once; tasks that take the returned future get
        ``obj`` itself (a worker that joins later fetches it from the others)."""
        return self.client.scatter(obj, broadcast=True)

    def call(self, fn, *args):
        return _result(self.client.submit(fn, *args, pure=False))

    def run(self, fn, calls):
        futures = [self.client.submit(fn, *args, pure=False) for args in calls]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for future in as_completed(futures):
                i = index[future.key]
                result = _result(future)
                futures[i] = None          # the worker may drop the result now
                future.release()
                yield i, result
        finally:                           # an error or an interrupt: stop what is left
            rest = [f for f in futures if f is not None]
            if rest:
                self.client.cancel(rest)


@contextlib.contextmanager
def local(workers, threads=None):
    """A :class:`DaskRunner` on a new cluster of ``workers`` processes on this machine, one
    task at a time each; Dr.Jit threads per worker: ``threads``, by default cores // workers
    (at least 1), so that the workers together use the cores once."""
    threads = threads or max(1, cpu_count() // workers)
    # dashboard off: several clusters (test runs, other users) on one machine would fight
    # over its fixed port; the scheduler takes a free port by itself.
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield DaskRunner(client, threads, ignore_sigint=True)


@contextlib.contextmanager
def connect(address, threads=None, timeout="20s"):
    """A :class:`DaskRunner` on the running cluster whose scheduler is at ``address``."""
    try:
        client = Client(address, timeout=timeout)
    except (OSError, ValueError, TimeoutError) as exc:
        raise SpherePatchError(f"--scheduler {address}: cannot connect ({exc})") from exc
    with client:
        yield DaskRunner(client, threads)
