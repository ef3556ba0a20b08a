"""Tears: patches where the paper's surface folds over itself or jumps, and the default
repair that mends them.

Why. The paper's patch over face f is ``r(b) = p(b) + h(b) vg(b)``, the guide field vg the
blend of the corner normals, ``h = sum b_i t_i``, t_i the root nearest the triangle of the
guide line against interpolating sphere i. Where a corner normal leans far from the face
normal (a vertex normal averaged over a crease, a file normal at 50-90 degrees to some of
its faces: a monkey head's eyes and ears, a cow's hooves, CAD edges) the patch tears in one
of two ways:

*fold*
    the guide lines cross one another above the face and the surface folds back over
    itself: its orientation ``cross(dr/db1, dr/db2)`` turns against the face normal
    (:func:`sphere_patch.trace.sheets.folding_patches`);
*jump*
    the root nearest the triangle changes from one root of corner i's quadratic to the other
    inside the patch (where its B changes sign, :func:`switching_patches`): h, and the
    surface, jump along that curve.

A tear costs everything downstream: the adaptive tessellation's error does not fall with its
level (the tessellated mode refuses the mesh), and the bounding prisms of a torn patch,
built from guide lines that cross or from samples on both sides of a jump, reach far outside
the mesh, so that every ray through the scene tests them: the exact mode's per-ray cost grows
by orders of magnitude (``scripts/bench_real_meshes.py`` prints both, per mesh: its
columns ``tess``, ``cand paper`` and ``cand``).

The repair (on by default; ``mend_tears=False`` keeps the paper's surface unchanged). For the
torn patches, in rounds:

1. crease their corners: split each corner's fan of faces where neighbouring faces meet at
   more than :data:`MEND_ANGLES` degrees (a local ``crease_angle``: the edge between is made
   sharp, so the surface stays crack-free, and the corners on the torn patch's side get the
   angle-weighted normal of their own fan's faces, while the other fans keep the normal
   they had; :func:`sphere_patch.mesh.creases.split_creases`), the angle falling round by round;
2. what still tears after the last angle gets the corner that leans furthest split off with
   its face's normal (a sharp corner), up to three times, after which the patch is flat.

Only the corners of torn patches change; the rest of the mesh keeps the paper's surface.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ..cache import cached
from ..mesh.creases import split_creases
from ..mesh.prepare import MeshWarning, _prepared_arrays, _prepared_from_arrays
from ..mesh.tessellate import patch_errors
from ..mesh.topology import position_ids
from ..surface.geometry import grid_bary, unit_face_normals
from ..surface.paper import array_types, surface_jet
from .hulls import corner_cos
from .sheets import FOLD_STEPS, folding_patches

#: Sampling steps per patch edge of :func:`switching_patches` (as the fold check's).
SWITCH_STEPS = FOLD_STEPS
#: Patches with a corner normal whose cos to the face normal is below this are measured by
#: :func:`stalling_patches` (as :data:`sphere_patch.trace.hulls.LEANING_COS`) ...
LEANING_COS = 0.7
#: ... at these two levels (segments per patch edge) ...
STALL_LEVELS = (4, 16)
#: ... where an error below this fraction of the patch's longest edge counts as converged.
STALL_FLOOR = 1e-6
#: Patches per batch of :func:`switching_patches`.
BATCH = 20_000
#: The crease angles (degrees) of the rounds of step 1, in order.
MEND_ANGLES = (60.0, 40.0, 25.0)
#: Rounds of step 2 (one corner per folding patch each; three make any patch flat).
SPLIT_ROUNDS = 3


def mended(prep, make_patch_mesh, method):
    """:func:`mend_tears` of ``prep``, kept in :mod:`sphere_patch.cache` (keyed by the
    prepared mesh and the construction ``method``): a second process loading the mesh does
    not check its patches again. The repair's MeshWarning is issued on every call."""
    built = []

    def build():
        out, message = mend_tears(prep, make_patch_mesh)
        built.append(message)
        return _prepared_arrays(out, [] if message is None else [message])

    key = [_prepared_arrays(prep, []), method, MEND_ANGLES, SPLIT_ROUNDS]
    out = cached("mended-tears", [{k: v for k, v in key[0].items() if k != "warnings"}, *key[1:]],
                 build)
    for message in out["warnings"]:
        warnings.warn(f"{prep.source}: {message}", MeshWarning, stacklevel=3)
    return _prepared_from_arrays(out) if len(out["warnings"]) else prep


def mend_tears(prep, make_patch_mesh):
    """``(prep, message)``: the :class:`~sphere_patch.mesh.prepare.PreparedMesh` ``prep`` with its
    torn patches mended (see the module docstring), and one sentence saying what was done
    (None when nothing tears: ``prep`` is returned as it is).

    ``make_patch_mesh(prep)`` builds the surface of a prepared mesh (a
    :class:`~sphere_patch.PatchMesh` without this repair), so that the check sees the
    construction and sharp edges the caller traces."""
    torn = torn_patches(make_patch_mesh(prep))
    if not torn.any():
        return prep, None
    first = int(torn.sum())
    V, F, N, valid = prep.vertices, prep.faces, prep.normals, prep.valid
    pos = position_ids(V)
    mended = dataclasses.replace(prep, sharp_mode=True)
    creased, split = 0, 0
    for angle in MEND_ANGLES:
        at = np.isin(pos, pos[F[torn].ravel()])
        V, F, N, _ = split_creases(V, F, N, valid, angle, at=at, renormal=torn)
        pos = position_ids(V)
        mended = dataclasses.replace(mended, vertices=V, faces=F, normals=N)
        torn = torn_patches(make_patch_mesh(mended), only=_near(pos, F, torn))
        creased += 1
        if not torn.any():
            break
    fn, _ = unit_face_normals(V, F)
    for _ in range(SPLIT_ROUNDS):
        if not torn.any():
            break
        f = np.flatnonzero(torn)
        cos = np.einsum("fik,fk->fi", N[F[f]], fn[f])
        lean = np.argmin(np.where(N[F[f]].any(axis=2), cos, np.inf), axis=1)
        new = len(V) + np.arange(len(f))
        V = np.concatenate([V, V[F[f, lean]]])
        N = np.concatenate([N, fn[f]])
        F = F.copy()
        F[f, lean] = new
        pos = position_ids(V)
        split += len(f)
        mended = dataclasses.replace(mended, vertices=V, faces=F, normals=N)
        torn = torn_patches(make_patch_mesh(mended), only=_near(pos, F, torn))
    if torn.any():   # three corners with the face normal make a flat patch, which neither folds nor jumps
        raise RuntimeError(f"{prep.source}: {int(torn.sum())} patches are still torn after "
                           "the repair (a bug: please report it with the mesh)")
    message = (f"mended {first} torn patches (the paper's surface folds over itself or jumps "
               f"there: corner normals far from the face) by creasing their corners at "
               f"{'/'.join(f'{a:g}' for a in MEND_ANGLES[:creased])} degrees"
               + (f" and splitting {split} corner{'s' * (split > 1)} off with the face's normal"
                  if split else "")
               + "; their edges are made sharp (mend_tears=False keeps the paper's surface)")
    return dataclasses.replace(mended, repairs=prep.repairs + (message,)), message


def torn_patches(patch_mesh, only=None):
    """(F,) bool: the patches that fold (:func:`sphere_patch.trace.sheets.folding_patches`),
    jump (:func:`switching_patches`) or, leaning, do not converge under refinement
    (:func:`stalling_patches`); ``only`` ((F,) bool): check those alone."""
    return (folding_patches(patch_mesh, only=only) | switching_patches(patch_mesh, only=only)
            | stalling_patches(patch_mesh, only=only))


def stalling_patches(patch_mesh, only=None):
    """(F,) bool: the patches with a corner normal further than :data:`LEANING_COS` from
    their face's whose flat tessellation's error does not halve from :data:`STALL_LEVELS`
    ``[0]`` to ``[1]`` segments per edge (a smooth patch's falls 16x, a kinked one's 4x): a
    tear neither check above sees, such as the clamp where a guide line misses its sphere
    (moebius.ply's seam, where the non-orientable band gives a corner a normal at 81 degrees
    to its face). The tessellated mode refuses such a patch; only leaning patches are
    measured, which keeps the check cheap."""
    lo, hi = STALL_LEVELS
    lean = corner_cos(patch_mesh).min(axis=1) < LEANING_COS
    lean &= patch_mesh.valid if only is None else patch_mesh.valid & only
    out = np.zeros(patch_mesh.face_count, bool)
    f = np.flatnonzero(lean)
    if len(f) == 0:
        return out
    coarse = patch_errors(patch_mesh, f, np.full((len(f), 4), lo))
    fine = patch_errors(patch_mesh, f, np.full((len(f), 4), hi))
    P = patch_mesh.vertices[patch_mesh.faces[f]]
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    out[f] = (fine > coarse / 2) & (fine > STALL_FLOOR * edge)
    return out


def switching_patches(patch_mesh, steps=SWITCH_STEPS, only=None):
    """(F,) bool: the patches of the paper's construction inside which the root of some
    corner's quadratic that the surface takes changes (the ``branches`` code of
    :func:`sphere_patch.surface.paper.surface_jet` is not the same at every point of a grid of
    ``steps`` per edge, its edges included, where a sharp edge's correction evaluates the
    patch). False everywhere for other constructions, which have no such roots."""
    import drjit as dr

    out = np.zeros(patch_mesh.face_count, bool)
    if patch_mesh.method != "paper":
        return out
    lam = grid_bary(steps)
    G = len(lam)
    ok = np.flatnonzero(patch_mesh.valid if only is None else patch_mesh.valid & only)
    Float = dr.llvm.Float64
    _, _, UInt32, _ = array_types(Float)
    table = patch_mesh.dr_table(Float)
    for a in range(0, len(ok), BATCH):   # batches of patches, not a loop over patches
        f = ok[a:a + BATCH]
        patch = table.fetch(UInt32(np.repeat(f, G).astype(np.uint32)))
        patch = getattr(patch, "base", patch)          # a sharp patch's own construction
        b = np.tile(lam, (len(f), 1))
        code = np.asarray(surface_jet(patch, Float(b[:, 0]), Float(b[:, 1]), False,
                                      branches=True)[-1]).reshape(len(f), G)
        out[f] = (code != code[:, :1]).any(axis=1)
    return out


def _near(pos, faces, fold):
    """(F,) bool: the faces with a corner at a position of a corner of a folding one: the
    patches that a change at the corners of ``fold`` can reach (``pos``: position ids of
    the vertices, :func:`sphere_patch.mesh.topology.position_ids`)."""
    return np.isin(pos[faces], pos[faces[fold]]).any(axis=1)
