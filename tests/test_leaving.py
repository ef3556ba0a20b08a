"""Rays leaving a patch: the walk does not test that patch again where the ray is steeper than
the patch's normal cone and has met it behind its start (:func:`sphere_patch.trace.sheets.patch_cones`,
``finished`` in :func:`sphere_patch.trace.intersect.trace`)."""

import numpy as np
import pytest

from conftest import icosphere


def test_patch_cones_hold_every_normal_of_their_patch(spot):
    """Each patch's cone holds the true normals sampled densely over the patch (a grid of 24
    steps, finer than the cones' own sampling of 3 steps per sub-triangle): a cone that
    forgot the prisms' half-angles, or whose axis were not their mean, would leave some out
    on curved patches."""
    from sphere_patch.surface.geometry import grid_bary
    from sphere_patch.trace.hulls import build_hulls
    from sphere_patch.trace.patchset import patch_arrays

    h = build_hulls(spot)
    cone = patch_arrays(spot, h)["patch_cone"]
    fids = np.flatnonzero(spot.valid & (cone[:, 3] < np.pi / 2))
    assert len(fids) > 0.9 * spot.face_count
    bary = grid_bary(24)
    n = spot.normal(np.repeat(fids, len(bary)), np.tile(bary, (len(fids), 1)))
    n = n.reshape(len(fids), len(bary), 3)
    angle = np.arccos(np.clip(np.einsum("fgk,fk->fg", n, cone[fids, :3]), -1.0, 1.0))
    # the cones are sampled normals widened by 25 % and 1 degree (sheets.CONE_WIDEN,
    # CONE_PAD); normals between samples turn by far less than that on these patches
    assert np.all(angle <= cone[fids, 3:4])


@pytest.mark.parametrize("subdivisions", [1, 2])
def test_rays_leaving_the_inside_of_a_sphere_meet_it_where_the_sphere_does(subdivisions):
    """Rays spawned on the inner side of an icosphere with exact normals (its surface is the
    sphere) meet it again at t = -2 o.d; on coarse meshes (0 and 1 subdivisions: patches of
    up to 1/20 of the sphere, normal cones of tens of degrees) many such chords end on the
    patch they left, which the walk must still test. Rays spawned on the outer side meet
    nothing. Each ray checked within the float32 bound of the kernel."""
    import drjit as dr
    import mitsuba as mi

    import sphere_patch as sp
    from sphere_patch.trace.intersect import Origin, trace
    from sphere_patch.trace.records import INVALID
    from sphere_patch.trace.tracer import Tracer

    v, f, normals = icosphere(subdivisions)
    m = sp.PatchMesh(v, f, normals)
    tracer = Tracer(m, double=False)
    rng = np.random.default_rng(19)
    n = 100000
    fid = rng.integers(0, m.face_count, n)
    w = rng.dirichlet(np.ones(3), n)
    p = m.evaluate(fid, w)
    nrm = p / np.linalg.norm(p, axis=1, keepdims=True)
    d = rng.normal(size=p.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    side = np.sign(np.einsum("ij,ij->i", d, nrm))
    # as Mitsuba's spawn_ray: off the surface along the normal, to the ray's side
    o = p + ((1 + np.abs(p).max(axis=1)) * 1500 * 2.0 ** -24 * side)[:, None] * nrm
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    origin = Origin(mi.UInt32(fid.astype(np.uint32)), mi.Float(w[:, 0]), mi.Float(w[:, 1]),
                    mi.Vector3f(nrm.T.astype(np.float32)))
    res = trace(tracer.scene, tracer.patchset, mi.Point3f(o32.T), mi.Vector3f(d32.T),
                mi.Float(0.0), mi.Float(dr.inf), True, origin=origin)
    dr.eval(res.t, res.patch)
    t, patch = res.t.numpy(), res.patch.numpy()
    O, D = o32.astype(np.float64), d32.astype(np.float64)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    inward = side < 0
    od = np.einsum("ij,ij->i", O, D)
    t_ref = -od + np.sqrt(np.maximum(od ** 2 - (np.einsum("ij,ij->i", O, O) - 1.0), 0.0))
    # (the far root of |O + t D| = 1, O just inside)
    same = inward & (patch == fid)
    assert same.mean() > 0.01, same.mean()       # chords that end on the patch they left
    assert np.all(patch[~inward] == INVALID)
    # t: float32 rays (o rounded to 6e-8, d to 6e-8 rad) through the unit sphere, a root
    # accepted within 0.01 sqrt(2^-23) of the patch diameter (< 1.3, so 4.4e-6) plus 16
    # float32 spacings at |r| = 1 (1.9e-6) of the ray, on a sphere that float32 r_s
    # reproduces to about 8 spacings (1e-6), over |cos| at the far hit, which equals |o.d|
    # for a chord; cos below 1e-3 (tangent chords) left out
    cos = np.abs(np.einsum("ij,ij->i", O, D))
    ok = inward & (cos > 1e-3)
    bound = (4.4e-6 + 1.9e-6 + 1e-6 + 4 * 6e-8) / cos[ok]
    assert np.all(patch[ok] != INVALID)
    assert np.all(np.abs(t[ok] - t_ref[ok]) <= bound)
