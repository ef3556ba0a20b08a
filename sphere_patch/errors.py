"""Exceptions of sphere_patch. Every problem with the user's input is a :class:`MeshError`
that names the file (or "<arrays>") and the problem, raised before any Dr.Jit kernel runs."""

from __future__ import annotations


class SpherePatchError(Exception):
    """Base class of every error raised by sphere_patch."""


class LLVMNotFoundError(SpherePatchError, ImportError):
    """No libLLVM recent enough for Dr.Jit's LLVM backend was found."""


class MeshError(SpherePatchError, ValueError):
    """The input mesh cannot be used: missing or unreadable file, empty mesh, NaN/Inf
    coordinates, out-of-range face indices, zero-length normals, ..."""

    def __init__(self, source: str, problem: str):
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: {problem}")


class SceneError(SpherePatchError, ValueError):
    """A ``spherepatch`` shape or the scene around it is misconfigured."""
