"""Area lights on the smooth surface: the area of every patch, and the tables by which the
query layer (:meth:`sphere_patch.mitsuba.query.SmoothScene.sample_emitter_direction`) samples an
emitting ``spherepatch`` shape by area.

A point of patch f is drawn by choosing f with probability P(f) = A_f / A (A_f the area of
the curved patch, A the shape's), then barycentrics b uniformly on the parameter triangle
(density 2 in (b1, b2)), and mapping them to r_s(b). The density of the point per unit area
of the smooth surface is then

    p_A(r_s(b)) = P(f) * 2 / J(b),    J(b) = |dr_s/db1 x dr_s/db2|

(the area element of the curved patch: a barycentric cell of size db1 db2 covers J db1 db2
of surface). It is exact whatever the areas A_f are (they only steer the samples to where
the area is, for low variance), so long as sampling and evaluation use the same P(f) and J:
:func:`surface_element` is their one definition. The flat triangle's area element (twice its
area, constant over the patch) would be wrong wherever the patch bulges: on the 20-face
icosphere by 24% on average.

The areas A_f are integrated here once per geometry build, in float64, by a 7-point
degree-5 rule on a regular grid of sub-triangles of the parameter triangle; the same rule on
a grid half as fine gives the error estimate (:func:`patch_areas`)."""

from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np

from ..errors import SceneError

#: Radon's 7-point rule, exact for polynomials of degree 5 on a triangle: barycentric
#: points and weights (summing to 1; the integral is the area times the weighted sum).
_S15 = np.sqrt(15.0)
_A1, _B1 = (6.0 - _S15) / 21.0, (9.0 + 2.0 * _S15) / 21.0
_A2, _B2 = (6.0 + _S15) / 21.0, (9.0 - 2.0 * _S15) / 21.0
RULE_POINTS = np.array([[1 / 3, 1 / 3, 1 / 3],
                        [_A1, _A1, _B1], [_A1, _B1, _A1], [_B1, _A1, _A1],
                        [_A2, _A2, _B2], [_A2, _B2, _A2], [_B2, _A2, _A2]])
RULE_WEIGHTS = np.array([9 / 40] + [(155 - _S15) / 1200] * 3 + [(155 + _S15) / 1200] * 3)

#: Sub-triangles per edge of the parameter triangle in the area quadrature (and half as
#: many for the error estimate). The area element is analytic inside a patch; the rule's
#: error falls as the seventh power of the cell size on smooth integrands (2^-6 per halving
#: of the cell, relative to the cell's area), so the estimate |fine - coarse| overstates the
#: fine result's error about 64 times.
AREA_GRID = 4


def surface_element(patch, b1, b2):
    """``(r_s, dr_s/db1, dr_s/db2, J)`` of ``patch`` (a fetched table row per lane) at
    barycentrics (b1, b2), J = |dr_s/db1 x dr_s/db2| the area of surface per unit (b1, b2)
    of the parameter triangle: the one definition that the sampler (for its pdf) and the
    pdf of a hit share."""
    r, t1, t2 = patch.jet(b1, b2)
    return r, t1, t2, dr.norm(dr.cross(t1, t2))


def grid_points(n):
    """Barycentric quadrature points (M, 3) and weights (M,) of the rule on the n x n grid of
    sub-triangles of the parameter triangle; the weights sum to 1/2, the area of the
    parameter triangle in (b1, b2)."""
    cells = []
    for i in range(n):
        for j in range(n - i):
            a, b, c = (i, j), (i + 1, j), (i, j + 1)
            cells.append((a, b, c))
            if i + j < n - 1:
                cells.append((b, (i + 1, j + 1), c))
    corners = np.array(cells, np.float64) / n                  # (n^2, 3 corners, (b1, b2))
    corners = np.concatenate([corners, 1.0 - corners.sum(axis=2, keepdims=True)], axis=2)
    points = np.einsum("qk,ckd->cqd", RULE_POINTS, corners).reshape(-1, 3)
    weights = np.tile(RULE_WEIGHTS, len(cells)) * (0.5 / len(cells))
    return points, weights


def patch_areas(patch_mesh, grid=AREA_GRID, with_error=True):
    """``(areas, errors)``, (F,) float64: the area of every patch of ``patch_mesh`` (zero for
    dropped faces), integrated by the rule on a grid of ``grid`` sub-triangles per edge, and
    |that - the same on a grid of grid/2| (an upper estimate of its error, see
    :data:`AREA_GRID`; None without ``with_error``, which skips that second grid)."""
    F = patch_mesh.face_count
    result = []
    for n in (grid, max(grid // 2, 1))[:2 if with_error else 1]:
        points, weights = grid_points(n)
        face = np.repeat(np.arange(F), len(points))
        t1, t2 = patch_mesh.tangents(face, np.tile(points, (F, 1)))
        J = np.linalg.norm(np.cross(t1, t2), axis=1).reshape(F, len(points))
        result.append(J @ weights)
    areas = np.where(patch_mesh.valid, result[0], 0.0)
    if not with_error:
        return areas, None
    return areas, np.where(patch_mesh.valid, np.abs(result[0] - result[1]), 0.0)


@dataclasses.dataclass
class EmittingShape:
    """One emitting exact-mode ``spherepatch`` shape of a scene, as its sampler sees it."""

    shape: int            # index among the scene's smooth shapes (SceneGeometry.shapes)
    emitter: object       # its mi.Emitter (an ``area`` emitter, usually)
    index: int            # the emitter's index in scene.emitters()
    first: int            # its first row of the scene's patch table
    distribution: object  # mi.DiscreteDistribution over its patches, by area
    area: float           # its total area (float64 sum)
    area_error: float     # the quadrature's error estimate of it
    diameter: float = 0.0  # its largest patch diameter (the kernel's, for shadow rays)


def emitting_shapes(scene, shapes, offsets, mi):
    """The :class:`EmittingShape` of every shape of ``shapes`` (the scene's exact-mode
    spherepatch shapes; ``offsets``: their first patch rows) that carries an emitter, and the
    per-patch probabilities P(f) (float64, (total patches,), zero on shapes that emit
    nothing)."""
    emitters = list(scene.emitters())
    count = sum(s.patch_mesh.face_count for s in shapes)
    pmf = np.zeros(count)
    out = []
    for k, (s, first) in enumerate(zip(shapes, offsets)):
        emitter = s.emitter()
        if emitter is None:
            continue
        # (Python wrappers of one Mitsuba object are not one object: compare the objects)
        index = next(i for i, e in enumerate(emitters) if e.ptr == emitter.ptr)
        areas, errors = patch_areas(s.patch_mesh)
        total = float(areas.sum())
        if not total > 0:
            raise SceneError(f"{s.where}: an emitting spherepatch shape of zero area")
        pmf[first:first + len(areas)] = areas / total
        out.append(EmittingShape(shape=k, emitter=emitter, index=index, first=first,
                                 distribution=mi.DiscreteDistribution(mi.Float(areas)),
                                 area=total, area_error=float(errors.sum())))
    return out, pmf
