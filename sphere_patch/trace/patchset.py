"""The scene's patches as the kernel sees them: :class:`PatchSet`, built once per scene.

Host-side (NumPy) preparation of everything :func:`sphere_patch.trace.intersect.trace` gathers:
per-patch arrays (:func:`patch_arrays`), the prism records (:mod:`sphere_patch.trace.records`,
with the early-stop fields of :mod:`sphere_patch.trace.sheets`), and the Mitsuba scene of the
prisms' triangles that Embree walks (:func:`hull_scene`), all in a frame centred on the
mesh when it lies far from the origin (:func:`local_frame_origin`).
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from ..cache import cached
from ..mesh.topology import position_interior_edges
from ..surface.geometry import mitsuba_mesh
from ..surface.paper import PackedRows, PatchTable, pooled
from . import sheets
from .hulls import hard_patches
from .records import INTERNAL, INVALID, PrismRecords, guess_maps, pack_prisms


@dataclasses.dataclass
class PatchSet:
    """What the kernel needs to know about the patches in a scene.

    Per patch: ``table`` (every patch's constants), ``diameter`` (its size, for the
    acceptance tolerance) and ``neighbor[3f + e]`` (the patch across edge e, corners e and
    e+1, of patch f; INVALID on boundaries); ``patch_first[f]`` and ``patch_level[f]``: the
    first prism of patch f and its k.

    Per prism q (:mod:`sphere_patch.trace.hulls`, k^2 per patch), one record of ``prisms``, read
    through :attr:`records` (layout and meaning: :mod:`sphere_patch.trace.records`); rows Q + f
    hold patch f's guess map on its level set T(s_mid) instead.
    Per triangle of the hull meshes: ``face_code``, its prism << 3 | which face of that
    prism it is. ``hulls`` lists ``(mi.ShapePtr, first triangle)`` for each hull mesh in the
    scene; ``reach`` is the largest prism diameter, ``extent`` the largest coordinate of the
    prisms (the scale of the walk's steps).

    ``scene`` is a Mitsuba scene of its own holding only the hull meshes: its Embree queries
    find the prism crossings. The ``spherepatch`` shapes of the world scene hold no
    triangles that a ray can meet (:mod:`sphere_patch.mitsuba.shape`), so a query of the world
    scene meets its other shapes only; ``shape_count`` is how many of the world scene's
    shapes are smooth ones (a world scene with more holds other shapes).

    ``frame_origin`` (3,) float64: the world position of the origin of the frame in which
    the hull meshes and the tables are given (:func:`local_frame_origin`; zero for a scene
    near the origin). Rays are moved into that frame before anything else, so the float32
    walk and solve have the spacing of the patches' own size wherever they sit."""

    table: PatchTable             # or another construction's table class; one row per patch
    diameter: dr.ArrayBase        # Float (the table's precision) per patch
    neighbor: mi.UInt32           # 3 per patch
    prisms: PackedRows            # one record per prism, then one per patch
    face_code: mi.UInt32          # per hull triangle
    patch_first: mi.UInt32        # per patch
    patch_level: mi.UInt32        # per patch
    patch_folds: mi.UInt32        # per patch: 1 where it folds (sheets.folding_patches)
    patch_loose: mi.UInt32        # per patch: 1 where its prisms are independent
                                  # (Hulls.loose)
    patch_hard: mi.UInt32         # per patch: 1 where a candidate that found nothing gets
                                  # the seeded start and the bracket (hulls.hard_patches)
    hulls: list
    # The three scalars the kernel reads are opaque (dr.opaque, one evaluated element), not
    # literals: a literal is part of the kernel's source, and Dr.Jit's kernel cache is keyed
    # by the source, so each mesh (each prism count) compiled the walk anew.
    reach: dr.ArrayBase           # Float (the table's precision): largest prism diameter
    prism_count: mi.UInt32        # prisms (the patch rows of `prisms` follow them)
    scene: mi.Scene = None
    shape_count: int = 1
    extent: dr.ArrayBase = 1.0    # Float: largest coordinate of the prisms
    frame_origin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    @property
    def records(self) -> PrismRecords:
        """Named access to ``prisms`` (one packet gather per accessor call)."""
        return PrismRecords(self.prisms)

    def classify(self, pi):
        """(is_hull, prism, face kind) of a preliminary intersection (see
        :class:`~sphere_patch.trace.prisms.Hulls`: 0, 1 the caps, 2 + 2a and 3 + 2a wall a)."""
        is_hull = mi.Bool(False)
        face = mi.UInt32(0)
        for ptr, first in self.hulls:
            mine = pi.is_valid() & (pi.shape == ptr)
            is_hull |= mine
            face = dr.select(mine, first + pi.prim_index, face)
        code = dr.gather(mi.UInt32, self.face_code, face, is_hull)
        return is_hull, code >> 3, code & 7


def hull_scene(hull_list):
    """A Mitsuba scene of its own holding the triangles of all ``hull_list`` (a list of
    :class:`~sphere_patch.trace.prisms.Hulls`, in one frame) as one mesh, triangles numbered in
    list order: where the walk's Embree queries go. Apart from the world scene, so the
    prisms can sit in a frame of their own (:func:`local_frame_origin`)."""
    starts = np.cumsum([0] + [len(h.vertices) for h in hull_list])
    vertices = np.concatenate([h.vertices for h in hull_list])
    faces = np.concatenate([h.faces + start for h, start in zip(hull_list, starts)])
    return mi.load_dict({"type": "scene",
                         "hulls": mitsuba_mesh("spherepatch_hulls", vertices, faces)})


def patch_arrays(patch_mesh, hulls):
    """Host-side (NumPy) arrays of the kernel for one PatchMesh and its prisms: per patch
    ``diameter`` (of the union of its prisms), ``neighbor`` (F, 3) (INVALID on boundaries)
    and ``patch_guess`` (F, 12) (:func:`~sphere_patch.trace.records.guess_maps` of its level set
    at its mean offset); per prism ``wall_patch`` (Q, 3), ``prism_guess`` (Q, 12),
    ``prism_diameter`` (Q,), ``ball`` (Q, 4), the normal cones ``cone_axis`` (Q, 3) and
    ``cone_half`` (Q,), the patches' normal cones ``patch_cone`` (F, 4: axis, half-angle;
    :func:`~sphere_patch.trace.sheets.patch_cones`), the ``corners`` (Q, 6, 3) and triangles
    ``prism_faces`` (Q, 8, 3) of the prisms, and the vertex ``stars``
    (:mod:`sphere_patch.trace.sheets`); per patch ``patch_folds`` (sheets.folding_patches),
    ``patch_loose`` (Hulls.loose: its prisms are independent) and ``patch_hard``
    (hulls.hard_patches). Kept in
    :mod:`sphere_patch.cache`."""
    import dataclasses

    hull_arrays = {f.name: getattr(hulls, f.name) for f in dataclasses.fields(hulls)}

    def build():   # what the prisms hold already is not stored a second time
        a = _patch_arrays(patch_mesh, hulls)
        return {key: value for key, value in a.items() if key not in FROM_HULLS}

    a = cached("patch-arrays", [patch_mesh.cache_key(), hull_arrays], build)
    return {**a, **{key: getattr(hulls, field) for key, field in FROM_HULLS.items()}}


#: Arrays of :func:`patch_arrays` that are fields of the prisms (key -> Hulls field): taken
#: from them, not kept in the cache entry (a copy read back from it would hold them twice)
FROM_HULLS = {"corners": "corners", "face_prism": "face_prism", "face_kind": "face_kind",
              "prism_diameter": "diameter", "prism_level": "subdivisions",
              "prism_faces": "prism_faces"}


def _patch_arrays(patch_mesh, hulls):
    F = patch_mesh.face_count
    corners = hulls.corners
    lo = np.full((F, 3), np.inf)
    hi = np.full((F, 3), -np.inf)
    np.minimum.at(lo, hulls.patch, corners.min(axis=1))       # the union of a patch's prisms
    np.maximum.at(hi, hulls.patch, corners.max(axis=1))
    diameter = np.where(np.isfinite(lo[:, 0]), np.linalg.norm(hi - lo, axis=1), 0.0)
    s_mid = np.zeros(F)
    s_mid[hulls.patch] = hulls.s_mean
    fv = patch_mesh.faces
    level_set = patch_mesh.vertices[fv] + s_mid[:, None, None] * patch_mesh.normals[fv]
    # neighbour[f, e]: the face across edge (e, e+1) of face f
    # matched by position: across a sharp edge (split vertices) the surface goes on, too
    neighbor = np.full((F, 3), INVALID, dtype=np.uint32)
    faces, local, _ = position_interior_edges(patch_mesh.vertices, patch_mesh.faces,
                                              patch_mesh.valid)
    neighbor[faces[:, 0], local[:, 0]] = faces[:, 1]
    neighbor[faces[:, 1], local[:, 1]] = faces[:, 0]
    edge = hulls.wall_edge.astype(np.int64)
    wall_patch = np.where(edge >= 0, neighbor[hulls.patch[:, None], np.maximum(edge, 0)], INTERNAL)
    first = np.zeros(F, dtype=np.uint32)
    level = np.ones(F, dtype=np.uint32)
    ids, start = np.unique(hulls.patch, return_index=True)   # a patch's prisms are consecutive
    first[ids] = start
    level[hulls.patch] = hulls.subdivisions
    prism_local = np.arange(len(hulls.patch)) - first[hulls.patch]
    centre, radius = sheets.prism_balls(hulls)
    Q = len(hulls.patch)
    if Q <= sheets.MAX_PRISMS:
        axis, half = sheets.normal_cones(patch_mesh, hulls)
    else:   # too many prisms for the walk analysis (sheets.sheet_spreads skips it)
        axis, half = np.zeros((Q, 3)), np.full(Q, np.pi / 2)
    patch_axis, patch_half = sheets.patch_cones(axis, half, hulls.patch, F)
    folds = sheets.folding_patches(patch_mesh)
    loose = np.zeros(F, dtype=bool)
    loose[hulls.patch[hulls.loose]] = True
    return {"diameter": diameter, "neighbor": neighbor,
            "wall_patch": wall_patch.astype(np.uint32),
            "prism_guess": guess_maps(hulls.surface_corners, hulls.corner_bary),
            "patch_guess": guess_maps(level_set, np.broadcast_to(np.eye(3), (F, 3, 3))),
            "prism_diameter": hulls.diameter,
            "ball": np.concatenate([centre, radius[:, None]], axis=1),
            "cone_axis": axis, "cone_half": half, "prism_faces": hulls.prism_faces,
            "patch_cone": np.concatenate([patch_axis, patch_half[:, None]], axis=1),
            "corners": hulls.corners,
            "face_prism": hulls.face_prism, "face_kind": hulls.face_kind,
            "stars": sheets.star_keys(patch_mesh.faces, patch_mesh.valid),
            "patch_first": first, "patch_level": level, "prism_local": prism_local,
            "patch_folds": folds.astype(np.uint32),
            "patch_loose": loose.astype(np.uint32),
            "patch_hard": hard_patches(patch_mesh, folds).astype(np.uint32),
            "prism_level": hulls.subdivisions}


def build_patch_set(table, a, prism_patch, hull_scene, reach, Float, blockers=(),
                    frame_origin=None, shape_count=1) -> PatchSet:
    """A :class:`PatchSet` from the Dr.Jit ``table``, the arrays ``a`` of
    :func:`patch_arrays` (of one mesh, or of a scene's meshes concatenated), the prisms'
    patches (unique ids across the scene), the scene holding the one hull mesh of all of
    them (:func:`hull_scene`) and ``reach``; ``Float`` is the precision of the table,
    ``blockers`` the (lo, hi) boxes of the world scene's other shapes (for
    :func:`sphere_patch.trace.sheets.sheet_spreads`), all in the frame whose origin lies at
    ``frame_origin`` (default: the world origin), and ``shape_count`` the number of smooth
    shapes in the world scene (see :class:`PatchSet`)."""
    flat = lambda key, T: T(np.asarray(a[key]).ravel())
    Q = len(prism_patch)
    fields = {"guess": np.concatenate([a["prism_guess"], a["patch_guess"]]),
              "diameter": a["prism_diameter"],
              "code": (a["prism_level"].astype(np.uint32) << 16) | a["prism_local"].astype(np.uint32),
              "patch": np.asarray(prism_patch, dtype=np.uint32),
              "walls": np.asarray(a["wall_patch"], np.uint32).reshape(Q, 3),
              **sheets.stop_fields(a, prism_patch, blockers)}
    # the patch rows' cone packet: each patch's own normal cone (sheets.patch_cones)
    fields["cone_axis"] = np.concatenate([fields["cone_axis"], a["patch_cone"][:, :3]])
    fields["sin_stop"] = np.concatenate([fields["sin_stop"], sheets.sin_of(a["patch_cone"][:, 3])])
    prisms = PackedRows.from_rows(pack_prisms(Q + len(a["diameter"]), fields), mi.Float)
    face_prism = np.asarray(a["face_prism"], np.uint64)
    if len(face_prism) and face_prism.max() >= 2 ** 29:
        raise ValueError(f"{face_prism.max() + 1} prisms: more than the kernel's 2^29")
    face_code = (face_prism << 3) | np.asarray(a["face_kind"], np.uint64)
    return PatchSet(table=table,
                    diameter=pooled(flat("diameter", Float)),
                    neighbor=pooled(flat("neighbor", mi.UInt32)),
                    prisms=prisms, face_code=pooled(mi.UInt32(face_code.astype(np.uint32))),
                    prism_count=dr.opaque(mi.UInt32, Q),
                    patch_first=pooled(flat("patch_first", mi.UInt32)),
                    patch_level=pooled(flat("patch_level", mi.UInt32)),
                    patch_folds=pooled(flat("patch_folds", mi.UInt32)),
                    patch_loose=pooled(flat("patch_loose", mi.UInt32)),
                    patch_hard=pooled(flat("patch_hard", mi.UInt32)),
                    hulls=[(mi.ShapePtr(hull_scene.shapes()[0]), 0)],
                    reach=dr.opaque(Float, float(reach)),
                    scene=hull_scene, shape_count=shape_count,
                    extent=dr.opaque(Float, _extent(hull_scene)),
                    frame_origin=np.zeros(3) if frame_origin is None
                    else np.asarray(frame_origin, np.float64))


def _extent(scene):
    """Largest coordinate (absolute) of the bounding box of ``scene``: the scale of the
    walk's steps (:data:`sphere_patch.trace.intersect.STEP_EPS`)."""
    box = scene.bbox()
    return float(max(max(abs(box.min[i]), abs(box.max[i])) for i in range(3)))


def local_frame_origin(vertices) -> np.ndarray:
    """Where the prisms and tables of a mesh (or of a scene's smooth shapes) are put: the
    centre of the bounding box when the mesh lies farther from the world origin than its own
    size (its largest coordinate above its bounding-box diagonal), else the world origin
    itself.

    Embree's float32 traversal and the kernel's float32 records (guess planes, balls) round
    positions to the float32 spacing of their magnitude: a unit sphere at 1e5 sees steps of
    0.008, so its prisms and early stops are off by about 1 % of its size. In a frame centred
    on the mesh the spacing is that of the mesh's own size, wherever the mesh sits. Meshes
    near the origin gain nothing from the shift and are traced where they are, bit for bit as
    before."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    if np.abs(v).max() > np.linalg.norm(hi - lo):
        return centre
    return np.zeros(3)
