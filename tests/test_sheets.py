"""The walk stops early on what sphere_patch.trace.sheets claims; check its claims on dense samples.

Where the analysis lets a prism q end the walk on a hit of its own piece of surface (its
``stop`` spread is below pi/2), every surface point inside q, grown by the separation margin,
must belong to q's vertex star and have its true normal within ``stop_q`` of q's axis; where
it lets q's ball end it, the same must hold in the ball with ``spread_q``. Where it lets q
stop on its own cone alpha_q for segments clear of other patches, every point of q's patch
there must have its normal within alpha_q, and every point of another patch there must lie
where q's guess map gives it a barycentric below its clearance threshold. A wrong spread or
a missed neighbour would let the walk stop before a nearer hit.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import sphere_patch as sp
from sphere_patch.trace import sheets
from sphere_patch.trace.patchset import patch_arrays
from sphere_patch.surface.geometry import barycentric_grid

from test_hulls import torus


def analysed(m):
    from sphere_patch.trace.hulls import build_hulls

    h = build_hulls(m)
    a = patch_arrays(m, h)
    spread, stop, clear = sheets.sheet_spreads(a, h.patch)
    return h, a, spread, stop, clear


def samples(m, steps):
    ij, _ = barycentric_grid(steps)
    bary = np.stack([ij[:, 0], ij[:, 1], steps - ij.sum(axis=1)], axis=1) / steps
    rows = np.flatnonzero(m.valid)
    face = np.repeat(rows, len(bary))
    b = np.tile(bary, (len(rows), 1))
    return face, m.evaluate(face, b), m.normal(face, b)


@pytest.mark.parametrize("name", ["spot", "torus"])
def test_stop_spreads_bound_the_normals_they_claim(name, request):
    m = torus(12, 8) if name == "torus" else request.getfixturevalue(name)
    h, a, spread, stop, clear = analysed(m)
    assert np.mean(stop < np.pi / 2) > 0.5   # the analysis does let most prisms stop
    # and most prisms next to other patches have a clearance bound
    assert np.mean(np.isfinite(clear[:, :3]).any(axis=1)) > 0.3
    face, x, n = samples(m, 16)
    centre, radius = a["ball"][:, :3], a["ball"][:, 3]
    stars = np.sort(a["stars"])
    margin = sheets.SEPARATION_MARGIN * a["prism_diameter"]
    planes, _ = sheets.prism_planes(h)
    tree = cKDTree(x)
    checked = cleared = 0
    for q0 in range(0, len(radius), 20000):   # batches of prisms
        q = np.arange(q0, min(q0 + 20000, len(radius)))
        near = tree.query_ball_point(centre[q], radius[q])
        count = np.array([len(p) for p in near])
        qq = np.repeat(q, count)
        pts = np.concatenate([np.asarray(p, dtype=np.int64) for p in near])
        key = h.patch[qq].astype(np.int64) * 2 ** 32 + face[pts]
        pos = np.minimum(np.searchsorted(stars, key), len(stars) - 1)
        in_star = stars[pos] == key
        cos_axis = np.einsum("pk,pk->p", n[pts], a["cone_axis"][qq])
        angle = np.arccos(np.clip(cos_axis, -1.0, 1.0))
        # in the ball
        ball = spread[qq] < np.pi / 2
        assert np.all(in_star[ball]), name
        assert np.all(angle[ball] <= spread[qq][ball] + 1e-9), name
        # in the prism, grown by the margin
        side = np.einsum("pfk,pk->pf", planes[qq, :, :3], x[pts]) - planes[qq, :, 3]
        inside = np.all(side <= margin[qq, None], axis=1) & (stop[qq] < np.pi / 2)
        assert np.all(in_star[inside]), name
        assert np.all(angle[inside] <= stop[qq][inside] + 1e-9), name
        checked += inside.sum()
        # the clearance claims: own patch within alpha_q, other patches behind a threshold
        g = a["prism_guess"][qq]
        b1 = np.einsum("pk,pk->p", x[pts], g[:, 4:7]) + g[:, 7]
        b2 = np.einsum("pk,pk->p", x[pts], g[:, 8:11]) + g[:, 11]
        mapped = np.stack([b1, b2, 1.0 - b1 - b2], axis=1)
        near = np.all(side <= margin[qq, None], axis=1) & (clear[qq, 3] < np.pi / 2)
        mine = near & (face[pts] == h.patch[qq])
        assert np.all(angle[mine] <= clear[qq, 3][mine] + 1e-9), name
        theirs = near & (face[pts] != h.patch[qq])
        behind = np.any(mapped <= clear[qq, :3] - sheets.CLEAR_PAD, axis=1)
        assert np.all(behind[theirs]), name
        cleared += theirs.sum()
    assert checked > 0.5 * len(x)   # most samples lie in a prism that may stop the walk
    assert cleared > 0


def test_other_shapes_near_a_prism_forbid_its_stop():
    """A box of another shape over part of the mesh makes the prisms near it never stop the
    walk there; a box far away changes nothing."""
    m = torus(12, 8)
    h, a, spread, stop, clear = analysed(m)
    far = [(np.array([50.0, 50.0, 50.0]), np.array([51.0, 51.0, 51.0]))]
    s2, t2, c2 = sheets.sheet_spreads(a, h.patch, far)
    assert np.array_equal(s2, spread) and np.array_equal(t2, stop) and np.array_equal(c2, clear)
    box = [(np.array([1.5, -0.5, -2.0]), np.array([4.0, 0.5, 2.0]))]
    s3, t3, c3 = sheets.sheet_spreads(a, h.patch, box)
    centre, radius = a["ball"][:, :3], a["ball"][:, 3]
    near = np.linalg.norm(centre - np.clip(centre, *box[0]), axis=1) <= radius
    assert near.any() and (~near).any()
    assert np.all(s3[near] == np.pi / 2) and np.all(t3[near] == np.pi / 2)
    assert np.all(c3[near, 3] == np.pi / 2)
    assert np.array_equal(s3[~near], spread[~near]) and np.array_equal(t3[~near], stop[~near])
