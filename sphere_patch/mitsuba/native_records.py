"""The arrays the native shape takes (``sphere_patch/native/src``): one float64 row per patch
and per bounding prism, every position relative to its patch's corner 0.

The column layouts are defined once, here and in the C++ headers' ``PatchColumn`` and
``PrismColumn`` enums (``surface.h``, ``intersect.h``); ``tests/test_native.py`` checks that
the two agree by tracing through the plugin.

======================  ======  ======================================================
``patches`` (F, 37)     column  value
======================  ======  ======================================================
origin                  0       corner 0 in world space (3)
p1, p2                  3, 6    corners 1, 2 minus corner 0 (3 each)
n                       9       unit corner normals (3 x 3)
k_ij, k_ik              18, 21  support curvatures (3 each)
twice_area              24
ac, aa, alpha           25..33  per corner (3 each), as :func:`sphere_patch.surface.paper.patch_table`
sharp                   34      1 where edge e (corners e, e+1) is straight
                                (:mod:`sphere_patch.mesh.creases`), else 0 (3)
======================  ======  ======================================================

======================  ======  ======================================================
``prisms`` (Q, 40)      column  value
======================  ======  ======================================================
patch                   0       the prism's patch (an integer, stored exactly)
bary                    1       (b1, b2) of the sub-triangle's corners in the patch (3 x 2)
corners                 7       bottom B_0..2, then top T_0..2 (6 x 3)
guess                   25      Newton's starting map (:func:`sphere_patch.trace.records.guess_maps`)
faces                   37      the prism's 8 triangles: 24 corner indices of 3 bits, 8 a value
======================  ======  ======================================================
"""

from __future__ import annotations

import numpy as np

from ..trace.records import guess_maps

PATCH_WIDTH = 37
PRISM_WIDTH = 40


def patch_rows(table):
    """(F, 37) float64 rows of a "paper" table (:func:`sphere_patch.surface.paper.patch_table`),
    with sharp edges where it has them (:func:`sphere_patch.mesh.creases.sharp_table`)."""
    p = table["p"]
    sharp = table.get("_sharp", np.zeros((len(p), 3)))
    return np.concatenate([
        p[:, 0], p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], table["n"].reshape(-1, 9),
        table["k_ij"], table["k_ik"], table["twice_area"][:, None], table["ac"], table["aa"],
        table["alpha"], sharp], axis=1).astype(np.float64)


def pack_faces(prism_faces):
    """(Q, 3) float64: the corner indices (0..5) of ``prism_faces`` (Q, 8, 3), 3 bits each."""
    idx = np.asarray(prism_faces, np.uint32).reshape(len(prism_faces), 3, 8)
    shifts = (3 * np.arange(8, dtype=np.uint32))[None, None, :]
    return (idx << shifts).sum(axis=2).astype(np.float64)


def prism_rows(hulls, origin, patch_origin):
    """(Q, 40) float64 rows of the prisms ``hulls`` (built in the frame centred on ``origin``,
    (3,)), each relative to its patch's corner 0 (``patch_origin``, (F, 3), world space)."""
    shift = (np.asarray(origin, np.float64) - patch_origin[hulls.patch])[:, None, :]
    corners = hulls.corners + shift
    surface = hulls.surface_corners + shift
    return np.concatenate([
        hulls.patch[:, None].astype(np.float64),
        hulls.corner_bary[:, :, :2].reshape(-1, 6),
        corners.reshape(-1, 18),
        guess_maps(surface, hulls.corner_bary),
        pack_faces(hulls.prism_faces)], axis=1)
