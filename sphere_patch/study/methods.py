"""Surface evaluators with one interface, built from the same prepared mesh.

Every method turns a triangle mesh with vertex normals into a surface, one patch per face, and
answers two questions at barycentric coordinates ``bary`` (n, 3) of faces ``face_ids`` (n,):

``evaluate(face_ids, bary)``
    the surface points, (n, 3);
``normal(face_ids, bary)``
    the unit normals of that surface itself (cross product of its two parameter derivatives,
    oriented like the face ``(p2 - p1) x (p3 - p1)``), (n, 3).

All of them are built from one :class:`sphere_patch.PatchMesh` (its welded
:attr:`~sphere_patch.PatchMesh.prepared` vertices, faces and normals), so that a comparison
runs on identical input. Registered methods (:data:`METHODS`):

``flat``   the triangle itself, ``b1 p1 + b2 p2 + b3 p3``.
``phong``  Phong tessellation (Boubekeur & Alexa 2008), shape factor ``a = 3/4``.
``pn``     curved PN triangles (Vlachos et al. 2001), cubic geometry.
``paper``  the spherical interpolation of Gusyatin & Gusyatin (2013): the PatchMesh itself.
``smooth`` its tangent-continuous variant (:mod:`sphere_patch.surface.smooth`).

More can be added with :func:`register_method` (a class taking the PatchMesh).
"""

from __future__ import annotations

import numpy as np

from ..surface.geometry import unit
from ..surface.smooth import METHOD_NAME
from ..trace.patchmesh import PatchMesh

__all__ = ["Method", "Flat", "Phong", "PN", "Paper", "Smooth", "METHODS", "register_method", "build",
           "available", "guide_vector"]


def _normalise_bary(bary):
    bary = np.asarray(bary, dtype=np.float64)
    s = bary.sum(axis=1, keepdims=True)
    return bary / np.where(s != 0, s, 1.0)


#: Parameter directions of the two tangents: d/db1 moves weight from corner 3 to corner 1,
#: d/db2 from corner 3 to corner 2 (the convention of :func:`sphere_patch.surface.paper.surface_jet`).
PARAM_DIRS = np.array([[1.0, 0.0, -1.0], [0.0, 1.0, -1.0]])


class Method:
    """Base class: the per-face corner positions ``P`` and normals ``N`` (F, 3, 3) of the
    prepared mesh, and the NumPy plumbing. Subclasses implement :meth:`_jet`."""

    name = "?"
    label = "?"

    def __init__(self, mesh):
        prep = mesh.prepared
        self.mesh = mesh
        self.P = prep.vertices[prep.faces].astype(np.float64)
        self.N = prep.normals[prep.faces].astype(np.float64)
        self.face_count = len(prep.faces)

    def _gather(self, face_ids, bary):
        face_ids = np.asarray(face_ids, dtype=np.int64)
        return self.P[face_ids], self.N[face_ids], _normalise_bary(bary)

    def _jet(self, P, N, b):
        """``(r, [dr/db1, dr/db2])`` for corner arrays P, N (n, 3, 3) and bary b (n, 3)."""
        raise NotImplementedError

    def evaluate(self, face_ids, bary) -> np.ndarray:
        P, N, b = self._gather(face_ids, bary)
        return self._jet(P, N, b)[0]

    def normal(self, face_ids, bary) -> np.ndarray:
        P, N, b = self._gather(face_ids, bary)
        _, (t1, t2) = self._jet(P, N, b)
        fallback = unit(np.einsum("ni,nik->nk", b, N), np.array([0.0, 0.0, 1.0]))
        return unit(np.cross(t1, t2), fallback)

    def __repr__(self):
        return f"{type(self).__name__}({self.face_count} faces)"


class Flat(Method):
    """The flat triangle: what a mesh renderer traces (smooth shading changes only normals)."""

    name = "flat"
    label = "flat triangles"

    def _jet(self, P, N, b):
        r = np.einsum("ni,nik->nk", b, P)
        tangents = [np.einsum("i,nik->nk", db, P) for db in PARAM_DIRS]
        return r, tangents


class Phong(Method):
    """Phong tessellation (Boubekeur & Alexa, SIGGRAPH Asia 2008).

    ``p*(b) = (1 - a) p(b) + a sum_i b_i pi_i(p(b))`` with ``pi_i(q) = q - ((q - p_i).n_i) n_i``
    the projection onto the tangent plane of corner i."""

    name = "phong"
    label = "Phong tessellation (a = 3/4)"

    def __init__(self, mesh, alpha: float = 0.75):
        super().__init__(mesh)
        self.alpha = float(alpha)

    def _jet(self, P, N, b):
        a = self.alpha
        p = np.einsum("ni,nik->nk", b, P)
        off = np.einsum("nik,nik->ni", p[:, None, :] - P, N)          # (p - p_i).n_i
        proj = p[:, None, :] - off[..., None] * N                       # pi_i(p), (n, 3, 3)
        r = (1.0 - a) * p + a * np.einsum("ni,nik->nk", b, proj)
        tangents = []
        for db in PARAM_DIRS:
            dp = np.einsum("i,nik->nk", db, P)
            dproj = dp[:, None, :] - np.einsum("nk,nik->ni", dp, N)[..., None] * N
            tangents.append((1.0 - a) * dp + a * (np.einsum("i,nik->nk", db, proj) +
                                                  np.einsum("ni,nik->nk", b, dproj)))
        return r, tangents


class PN(Method):
    """Curved PN triangles (Vlachos, Peters, Boyd & Mitchell, I3D 2001): the cubic Bezier
    triangle of the corner positions and normals (geometry only; the paper's separate
    quadratic shading normal is not used, the normal here is that of the cubic)."""

    name = "pn"
    label = "PN triangles (cubic)"

    @staticmethod
    def control_points(P, N):
        """The ten control points ``{(i, j, k): (n, 3)}`` (weights of corners 1, 2, 3)."""
        P1, P2, P3 = P[:, 0], P[:, 1], P[:, 2]
        N1, N2, N3 = N[:, 0], N[:, 1], N[:, 2]
        w = lambda Pi, Pj, Ni: np.einsum("nk,nk->n", Pj - Pi, Ni)[:, None]
        cp = {(3, 0, 0): P1, (0, 3, 0): P2, (0, 0, 3): P3,
              (2, 1, 0): (2 * P1 + P2 - w(P1, P2, N1) * N1) / 3,
              (1, 2, 0): (2 * P2 + P1 - w(P2, P1, N2) * N2) / 3,
              (0, 2, 1): (2 * P2 + P3 - w(P2, P3, N2) * N2) / 3,
              (0, 1, 2): (2 * P3 + P2 - w(P3, P2, N3) * N3) / 3,
              (1, 0, 2): (2 * P3 + P1 - w(P3, P1, N3) * N3) / 3,
              (2, 0, 1): (2 * P1 + P3 - w(P1, P3, N1) * N1) / 3}
        E = sum(cp[key] for key in [(2, 1, 0), (1, 2, 0), (0, 2, 1), (0, 1, 2), (1, 0, 2),
                                    (2, 0, 1)]) / 6
        V = (P1 + P2 + P3) / 3
        cp[(1, 1, 1)] = E + (E - V) / 2
        return cp

    def _jet(self, P, N, b):
        from math import factorial

        cp = self.control_points(P, N)
        u, v, w = b[:, 0:1], b[:, 1:2], b[:, 2:3]
        r = 0.0
        for (i, j, k), c in cp.items():
            r = r + c * (6 / (factorial(i) * factorial(j) * factorial(k))) * u**i * v**j * w**k
        # Partial derivatives in u, v, w: 3 x the quadratic Bezier of the differences' parts.
        partial = [0.0, 0.0, 0.0]
        for i in range(3):
            for j in range(3 - i):
                k = 2 - i - j
                basis = (2 / (factorial(i) * factorial(j) * factorial(k))) * u**i * v**j * w**k
                partial[0] = partial[0] + 3 * cp[(i + 1, j, k)] * basis
                partial[1] = partial[1] + 3 * cp[(i, j + 1, k)] * basis
                partial[2] = partial[2] + 3 * cp[(i, j, k + 1)] * basis
        tangents = [db[0] * partial[0] + db[1] * partial[1] + db[2] * partial[2]
                    for db in PARAM_DIRS]
        return r, tangents


class Paper(Method):
    """The spherical interpolation (Gusyatin & Gusyatin 2013): delegates to the PatchMesh
    (Dr.Jit, float64, analytic normal)."""

    name = "paper"
    label = "spherical interpolation (paper)"

    def evaluate(self, face_ids, bary):
        return self.mesh.evaluate(np.asarray(face_ids), np.asarray(bary, dtype=np.float64))

    def normal(self, face_ids, bary):
        return self.mesh.normal(np.asarray(face_ids), np.asarray(bary, dtype=np.float64))


class Smooth(Method):
    """The tangent-continuous variant (:mod:`sphere_patch.surface.smooth`), evaluated by a
    PatchMesh with ``method="smooth"`` over the same prepared mesh."""

    name = "smooth"
    label = "tangent-continuous spherical interpolation (smooth)"

    def __init__(self, mesh):
        super().__init__(mesh)

        self.smooth = (mesh if getattr(mesh, "method", None) == METHOD_NAME else
                       PatchMesh(None, None, method=METHOD_NAME, mend_tears=False,
                                 _prepared=mesh.prepared))

    def evaluate(self, face_ids, bary):
        return self.smooth.evaluate(np.asarray(face_ids), np.asarray(bary, np.float64))

    def normal(self, face_ids, bary):
        return self.smooth.normal(np.asarray(face_ids), np.asarray(bary, np.float64))


#: name -> class taking a PatchMesh. Order is the order of rows in the accuracy table.
METHODS: dict = {}


def register_method(cls, name: str | None = None):
    """Add a method (a class whose constructor takes a :class:`sphere_patch.PatchMesh`)."""
    METHODS[name or cls.name] = cls
    return cls


for _cls in (Paper, Flat, Phong, PN, Smooth):
    register_method(_cls)


def available() -> list:
    return list(METHODS)


def build(name: str, mesh) -> Method:
    """The evaluator ``name`` over ``mesh`` (a :class:`sphere_patch.PatchMesh`)."""
    try:
        cls = METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None
    return cls(mesh)


def guide_vector(mesh, face_ids, bary) -> np.ndarray:
    """The paper's guide direction ``vg = b1 n1 + b2 n2 + b3 n3`` (not normalised), (n, 3)."""
    prep = mesh.prepared
    N = prep.normals[prep.faces[np.asarray(face_ids, dtype=np.int64)]]
    return np.einsum("ni,nik->nk", _normalise_bary(bary), N)
