"""Cores and Dr.Jit threads of this process: shared by the single-process runner
(:mod:`sphere_patch.tools.tasks`) and the Dask workers (:mod:`sphere_patch.tools.cluster`)."""

from __future__ import annotations

import os

import drjit as dr


def cpu_count():
    """Cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:        # not Linux
        return os.cpu_count() or 1


def set_threads(threads):
    """Make Dr.Jit's CPU backend use ``threads`` threads in this process (None: leave it as
    it is) and return the count it had (None when ``threads`` is None). Dr.Jit is loaded
    after sphere_patch has pointed it at a usable libLLVM: this module is part of the package,
    whose ``__init__`` runs first."""
    if threads is None:
        return None
    previous = dr.thread_count()
    dr.set_thread_count(int(threads))
    return previous
