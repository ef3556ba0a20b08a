"""`PatchMesh`: the public, NumPy-in NumPy-out face of the surface construction."""

from __future__ import annotations

import numpy as np

from ..errors import MeshError
from ..mesh import creases as _creases, prepare as _mesh
from ..mesh.tessellate import tessellate, weld_points
from ..surface import paper as _surface
from .tracer import Tracer
from . import tears as _tears


class PatchMesh:
    """A triangle mesh turned into spherical-interpolation patches, one per face.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
        Face order is kept: ``face_ids`` of :meth:`evaluate` and :meth:`normal` index these rows.
    normals : (V, 3) float or None
        Vertex normals; None computes them by the Gouraud method (angle-weighted mean of the
        face normals). Normalised either way.
    method : str
        The surface construction (a key of :data:`sphere_patch.surface.paper.CONSTRUCTIONS`);
        "paper" (default) is exactly the paper's.
    crease_angle : float or None
        Degrees; edges whose faces' normals differ by more are sharp creases (straight and
        crack-free, corners on either side with their own normals). See
        :func:`sphere_patch.mesh.prepare.prepare`, which also takes ``sharp_boundaries`` and ``repair``.
    mend_tears : bool
        Mend the patches where the construction folds over itself or jumps (default True; a
        MeshWarning and :attr:`prepared`'s ``repairs`` say what changed,
        :mod:`sphere_patch.trace.tears`). False keeps the paper's surface unchanged.

    Corners that share a position are welded when their normals agree (or are computed);
    see :mod:`sphere_patch.mesh.prepare`. The per-face constants of the construction are computed
    once, here, and kept in :attr:`table`.
    """

    def __init__(self, vertices, faces, normals=None, *, method="paper", mend_tears=True,
                 _prepared=None, **prepare_kwargs):
        if method not in _surface.CONSTRUCTIONS:
            raise ValueError(f"unknown method {method!r}; choose from "
                             f"{sorted(_surface.CONSTRUCTIONS)}")
        prep = _prepared or _mesh.prepare(vertices, faces, normals, **prepare_kwargs)
        if mend_tears:
            prep = _tears.mended(prep, lambda p: PatchMesh(None, None, method=method,
                                                           mend_tears=False, _prepared=p),
                                 method)
        self.prepared: _mesh.PreparedMesh = prep
        self.method = method
        build, self._table_class = _surface.CONSTRUCTIONS[method]
        #: (F, 3) bool, edge e (corners e, e+1) kept straight (see :mod:`sphere_patch.mesh.creases`)
        self.sharp = None
        if prep.sharp_mode:
            sharp = _creases.sharp_edges(prep.vertices, prep.faces, prep.valid,
                                         prep.sharp_boundaries)
            if sharp.any():
                self.sharp = sharp
                build, self._table_class = _creases.wrap(_surface.CONSTRUCTIONS[method])
        if self.sharp is None:
            self.table = build(prep.vertices, prep.faces, prep.normals, prep.valid)
        else:
            self.table = build(prep.vertices, prep.faces, prep.normals, prep.valid, self.sharp)
        self._dr_tables = {}

    @classmethod
    def load(cls, path, normals="file", method="paper", mend_tears=True,
             **prepare_kwargs) -> "PatchMesh":
        """Read any mesh format trimesh reads. ``normals="file"`` takes the file's normals when
        it has them and computes Gouraud normals otherwise; ``"gouraud"`` always computes."""
        prep = _mesh.load(path, normals=normals, **prepare_kwargs)
        return cls(None, None, method=method, mend_tears=mend_tears, _prepared=prep)

    # -- properties ----------------------------------------------------------------------
    vertices = property(lambda self: self.prepared.vertices, doc="(V, 3) welded vertices")
    faces = property(lambda self: self.prepared.faces, doc="(F, 3) faces, in input order")
    normals = property(lambda self: self.prepared.normals, doc="(V, 3) unit vertex normals")
    valid = property(lambda self: self.prepared.valid, doc="(F,) False for dropped faces")

    def cache_key(self) -> dict:
        """What the surface of this mesh depends on, for :mod:`sphere_patch.cache`: the
        prepared arrays, the construction and the sharp edges (the code is keyed apart)."""
        return {"vertices": self.vertices, "faces": self.faces, "normals": self.normals,
                "valid": self.valid, "method": self.method,
                "sharp": self.sharp if self.sharp is not None else "none"}

    @property
    def face_count(self) -> int:
        return len(self.prepared.faces)

    def __repr__(self):
        p = self.prepared
        return (f"PatchMesh({p.source!r}, {len(p.vertices)} vertices, {len(p.faces)} faces, "
                f"normals={p.normal_source})")

    def translated(self, offset) -> "PatchMesh":
        """The same surface moved by ``offset`` (3,): the mesh is not prepared or repaired
        again, only its vertices move (the construction commutes with translation)."""
        import dataclasses

        prep = dataclasses.replace(self.prepared,
                                   vertices=self.prepared.vertices + np.asarray(offset, np.float64))
        return PatchMesh(None, None, method=self.method, mend_tears=False, _prepared=prep)

    # -- Dr.Jit tables -------------------------------------------------------------------
    def dr_table(self, Float):
        """The per-face table as Dr.Jit arrays of type ``Float`` (cached per type)."""
        key = Float
        if key not in self._dr_tables:
            self._dr_tables[key] = self._table_class.from_numpy(self.table, Float)
        return self._dr_tables[key]

    def _inputs(self, face_ids, bary):
        face_ids = np.asarray(face_ids)
        bary = np.asarray(bary, dtype=np.float64)
        if face_ids.ndim != 1 or bary.shape != (len(face_ids), 3):
            raise ValueError(f"face_ids must be (n,) and bary (n, 3); got {face_ids.shape} "
                             f"and {bary.shape}")
        if len(face_ids) and (face_ids.min() < 0 or face_ids.max() >= self.face_count):
            raise IndexError(f"face_ids out of range [0, {self.face_count})")
        if not np.all(np.isfinite(bary)):
            raise ValueError("bary contains NaN or Inf")
        return face_ids.astype(np.uint32), bary

    def _jet(self, face_ids, bary, derivatives):
        import drjit as dr

        Float = dr.llvm.Float64
        _, Array3, UInt32, _ = _surface.array_types(Float)
        face, bary = self._inputs(face_ids, bary)
        # Renormalise so that b1 + b2 + b3 = 1 exactly; b3 is implied.
        s = bary.sum(axis=1, keepdims=True)
        bary = bary / np.where(s != 0, s, 1.0)
        patch = self.dr_table(Float).fetch(UInt32(face))
        return patch, patch.jet(Float(bary[:, 0]), Float(bary[:, 1]), derivatives=derivatives)

    # -- evaluation ----------------------------------------------------------------------
    def evaluate(self, face_ids, bary) -> np.ndarray:
        """Points r_s of the smooth surface, ``(n, 3)``, at barycentric coordinates ``bary``
        ``(n, 3)`` of faces ``face_ids`` ``(n,)``. Evaluated in float64."""
        if len(np.asarray(face_ids)) == 0:
            return np.zeros((0, 3))
        _, (r, _, _) = self._jet(face_ids, bary, derivatives=False)
        return r.numpy().T.copy()

    def normal(self, face_ids, bary) -> np.ndarray:
        """Unit normals of the smooth surface itself (cross product of its analytic tangents,
        not an interpolated vertex normal), ``(n, 3)``, oriented like the vertex normals."""
        if len(np.asarray(face_ids)) == 0:
            return np.zeros((0, 3))
        patch, (_, dr1, dr2) = self._jet(face_ids, bary, derivatives=True)
        return _surface.surface_normal(patch, dr1, dr2).numpy().T.copy()

    def tangents(self, face_ids, bary):
        """``(dr_s/db1, dr_s/db2)``, each ``(n, 3)``, with b3 = 1 - b1 - b2."""
        _, (_, dr1, dr2) = self._jet(face_ids, bary, derivatives=True)
        return dr1.numpy().T.copy(), dr2.numpy().T.copy()

    # -- tessellation --------------------------------------------------------------------
    def tessellate(self, segments=None, *, max_error=None, watertight=False):
        """The smooth surface as a triangle mesh (a ``trimesh.Trimesh``, the surface normals
        as vertex normals), crack-free: points shared by patches are shared vertices, so a
        closed input gives a closed output. Exactly one of:

        ``segments``
            every patch cut into ``segments**2`` triangles on a regular barycentric grid;
        ``max_error``
            per patch as few segments as keep every triangle within ``max_error`` (mesh
            units) of the surface, edges shared by patches of different levels matched
            (:func:`sphere_patch.mesh.tessellate.adaptive_levels`; the sampled bound is in
            ``metadata["error_bound"]``, the level of each patch in ``metadata["levels"]``).

        The two sides of a sharp edge (creases, split corners, folds the repairs split) are
        separate vertices at bit-identical positions, each with its own side's normal, so a
        renderer shades the edge sharp. ``watertight=True`` makes them one vertex (normal:
        the normalised mean of the sides'), so a closed input gives an output that is closed
        by vertex index too (what ``sphere-patch tessellate`` writes).
        """
        import trimesh

        if segments is None and max_error is None:
            raise ValueError("give segments or max_error")
        t = tessellate(self, segments=segments, max_error=max_error)
        meta = {"levels": t.plan.levels, "max_error": t.max_error, "error_bound": t.error_bound}
        vertices, faces, normals = t.vertices, t.faces, t.normals
        if watertight:
            vertices, faces, normals = weld_points(t)
        return trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False,
                               metadata=meta)

    def torn_patches(self, only=None) -> np.ndarray:
        """(F,) bool: the patches whose surface folds over itself or jumps
        (:func:`sphere_patch.trace.tears.torn_patches`; none at the defaults, which mend them);
        ``only`` ((F,) bool): check those alone."""
        return _tears.torn_patches(self, only=only)

    # -- ray intersection ----------------------------------------------------------------
    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf):
        """Nearest hits of rays with the smooth surface, traced directly (no tessellation).

        ``origins`` and ``directions`` are ``(n, 3)``; ``t`` is in units of ``directions``
        (which need not be unit). Returns a :class:`~sphere_patch.trace.tracer.Hit` with ``t``
        (inf where missed), ``face`` (-1 where missed), ``bary``, ``point`` and ``normal``
        (NaN where missed). Uses the Mitsuba variant that is set (``llvm_ad_rgb`` if none)."""
        return self.tracer().intersect(origins, directions, tmin, tmax)

    def tracer(self):
        """The cached :class:`~sphere_patch.trace.tracer.Tracer` (bounding prisms in an Embree
        scene) of this mesh, built on first use."""
        import mitsuba as mi

        key = mi.variant()
        if getattr(self, "_tracer", None) is None or self._tracer.variant != (key or "llvm_ad_rgb"):
            self._tracer = Tracer(self)
        return self._tracer
