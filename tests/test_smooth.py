"""method="smooth": the tangent-continuous variant (sphere_patch/surface/smooth.py).

Exactness on spheres, interpolation, no cracks, tangent continuity, analytic tangents, ray
intersection through the unchanged kernel, and the accuracy requirements of issue 8 that it
meets, measured against paper / PN / Phong on identical samples (never hard-coded)."""

import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.study import accuracy as acc
from sphere_patch.study import methods as _methods
from sphere_patch.study import references as refs

from conftest import icosphere
from helpers import (central_difference_tolerance, SPHERE_COS, SPHERE_REL, acceptance,
                     sphere_errors, edge_pairs, random_bary, vertex_samples)


def smooth_of(m):
    return sp.PatchMesh(None, None, method="smooth", _prepared=m.prepared)


def angle_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.einsum("ij,ij->i", a, b)))


def test_registered():
    assert "smooth" in sp.surface.paper.CONSTRUCTIONS
    assert "smooth" in _methods.METHODS
    assert "paper" in sp.surface.paper.CONSTRUCTIONS and sp.PatchMesh(
        *icosphere(1)).method == "paper"


@pytest.mark.parametrize("subdivisions", [1, 2, 3])
@pytest.mark.parametrize("radius", [1e-3, 1.0, 1e3])
def test_exact_on_spheres(subdivisions, radius):
    v, f, n = icosphere(subdivisions, radius)
    rel, cos = sphere_errors(sp.PatchMesh(v, f, n, method="smooth"), radius, subdivisions)
    assert rel.max() <= SPHERE_REL
    assert np.all(cos >= 1 - SPHERE_COS)   # the normal of the surface is the radial direction


@pytest.mark.parametrize("name", ["spot", "teapot"])
def test_interpolates_vertices_and_normals(name, request):
    m = smooth_of(request.getfixturevalue(name))
    fv, bv = vertex_samples(m.face_count)
    corners = m.vertices[m.faces].reshape(-1, 3)
    np.testing.assert_allclose(m.evaluate(fv, bv), corners, rtol=0, atol=1e-12)
    nrm = m.normal(fv, bv)
    angle = angle_deg(nrm, m.normals[m.faces].reshape(-1, 3))
    # arccos of a dot product of unit float64 vectors within 3 eps of 1 resolves only
    # sqrt(6 eps) = 3.7e-8 rad (measured 2.6e-8); allowed 1e-7 rad
    assert angle.max() <= 1e-7


@pytest.mark.parametrize("name", ["spot", "teapot"])
def test_no_cracks_on_real_meshes(name, request):
    m = smooth_of(request.getfixturevalue(name))
    f0, b0, f1, b1 = edge_pairs(m)
    gap = np.linalg.norm(m.evaluate(f0, b0) - m.evaluate(f1, b1), axis=1)
    assert len(gap) > 10000
    # both patches evaluate the same edge curve from their own corners: rounding only
    # (measured 1.7e-16 of the diagonal on spot, 1.2e-16 on the teapot); allowed 1e-13 (450
    # eps) as for fandisk's sharp edges; a crack of split corners is 1e-3 or more
    assert gap.max() <= 1e-13 * m.prepared.bbox_diagonal


def test_tangent_continuous_on_spot(spot):
    """The normals of the two patches at the same edge point agree (the paper's jump)."""
    m = smooth_of(spot)
    f0, b0, f1, b1 = edge_pairs(m)
    jump = angle_deg(m.normal(f0, b0), m.normal(f1, b1))
    paper = angle_deg(spot.normal(f0, b0), spot.normal(f1, b1))
    assert paper.max() > 5.0
    # G1 holds at the exact root of smooth.py's blend; its NEWTON_STEPS (2) leave a residual
    # that is quadratically small off the cone-axis case (an apex normal no surface has,
    # 0.013 deg there): measured 1.1e-6 deg at most on spot. Allowed 1e-4 deg, 90x that, and
    # 5e4 times below the paper's jumps (> 5 deg) that a non-G1 blend would show.
    assert jump.max() <= 1e-4


def test_normal_is_the_true_surface_normal(spot):
    m = smooth_of(spot)
    rng = np.random.default_rng(3)
    fid = rng.integers(0, m.face_count, 2000)
    b = rng.dirichlet([3, 3, 3], len(fid))
    eps = 1e-6
    for d, tangent in zip(([1, 0, -1], [0, 1, -1]), m.tangents(fid, b)):
        d = np.asarray(d, float)
        fd = (m.evaluate(fid, b + eps * d) - m.evaluate(fid, b - eps * d)) / (2 * eps)
        np.testing.assert_allclose(fd, tangent, rtol=0, atol=central_difference_tolerance(m, eps))


def test_planar_mesh_gives_flat_triangles():
    rng = np.random.default_rng(5)
    v = np.concatenate([rng.random((60, 2)), np.zeros((60, 1))], axis=1)
    from scipy.spatial import Delaunay

    f = Delaunay(v[:, :2]).simplices
    m = sp.PatchMesh(v, f, np.tile([0.0, 0.0, 1.0], (60, 1)), method="smooth")
    fid = rng.integers(0, len(f), 5000)
    b = random_bary(rng, len(fid))
    # the flat triangle itself, point for point (not only in its plane): with every normal
    # the plane's, each sphere is the plane and r_s(b) is the barycentric point, to rounding
    # (1e-14 on coordinates of size 1, ~45 eps, as the paper's twin in test_surface)
    flat = np.einsum("ni,nik->nk", b, v[m.faces[fid]])
    np.testing.assert_allclose(m.evaluate(fid, b), flat, rtol=0, atol=1e-14)


@pytest.fixture(scope="module")
def study_level0():
    """Level-0 metrics of paper, pn, phong and smooth on every reference surface."""
    out = {}
    for ref in refs.REFERENCES():
        v, f, n = ref.mesh(0)
        mesh = sp.PatchMesh(v, f, n)
        out[ref.name] = {name: acc.measure(_methods.build(name, mesh), ref, mesh, steps=20)
                         for name in ("paper", "pn", "phong", "smooth")}
    return out


def test_torus_normal_jump_at_most_one_degree(study_level0):
    res = study_level0["torus"]
    assert res["paper"]["jump_max"] > 20.0
    assert res["smooth"]["jump_max"] <= 1.0
    assert res["smooth"]["jump_max"] <= 1e-6          # tangent-continuous up to rounding


def test_tangent_continuous_on_every_reference_with_shared_normals(study_level0):
    for name, res in study_level0.items():
        if name == "cone":     # apex corners split per face: no shared data there
            continue
        assert res["smooth"]["crack_max"] <= 1e-12, name
        # G1 holds at the exact root; on cone-axis (an axis normal no surface has at the
        # apex) two Newton steps leave a residual jump of about 0.01 degrees.
        assert res["smooth"]["jump_max"] <= (0.1 if name == "cone-axis" else 1e-6), name


def test_cone_axis_jump_is_newton_residual(monkeypatch):
    import sphere_patch.surface.smooth as smooth

    monkeypatch.setattr(smooth, "NEWTON_STEPS", 5)
    ref = [r for r in refs.REFERENCES() if r.name == "cone-axis"][0]
    v, f, n = ref.mesh(0)
    mesh = sp.PatchMesh(v, f, n, method="smooth")
    fa, ba, fb, bb = acc.edge_samples(mesh.prepared, 20)
    assert angle_deg(mesh.normal(fa, ba), mesh.normal(fb, bb)).max() <= 1e-6


@pytest.mark.parametrize("name", ["cylinder", "cone"])
def test_delta_max_at_most_half_of_paper(study_level0, name):
    res = study_level0[name]
    assert res["smooth"]["delta_max"] <= 0.5 * res["paper"]["delta_max"]


@pytest.mark.parametrize("name", ["cylinder", "cone", "torus", "sphere", "ellipsoid"])
def test_closest_point_error_below_pn_and_phong(study_level0, name):
    res = study_level0[name]
    assert res["smooth"]["dist_max"] < res["pn"]["dist_max"]
    assert res["smooth"]["dist_max"] < res["phong"]["dist_max"]


def test_jump_stays_at_rounding_under_refinement():
    ref = refs.Torus()
    for level in (1, 2):
        v, f, n = ref.mesh(level)
        mesh = sp.PatchMesh(v, f, n, method="smooth")
        fa, ba, fb, bb = acc.edge_samples(mesh.prepared, 8)
        jump = angle_deg(mesh.normal(fa, ba), mesh.normal(fb, bb))
        assert jump.max() <= 1e-6


def test_intersect_hits_lie_on_the_surface():
    v, f, n = refs.Torus().mesh(0)
    m = sp.PatchMesh(v, f, n, method="smooth")
    rng = np.random.default_rng(7)
    targets = rng.uniform([-3, -3, -1], [3, 3, 1], (50000, 3))
    o = rng.normal(size=targets.shape)
    o *= 8.0 / np.linalg.norm(o, axis=1, keepdims=True)
    d = targets - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit = m.intersect(o, d)
    mask = hit.mask
    assert mask.mean() > 0.3
    # as in test_intersect.test_hits_lie_on_their_patch_and_on_the_ray: the point within
    # newton_patch's acceptance distance of its ray, and the surface at the (clamped)
    # barycentrics within the clamp's move of it (to the acceptance distance strictly inside)
    from sphere_patch.trace.newton import EDGE_TOLERANCE

    on_ray = o[mask] + hit.t[mask, None] * d[mask]
    assert np.all(np.linalg.norm(on_ray - hit.point[mask], axis=1) <=
                  acceptance(m, hit.face[mask], o[mask], hit.point[mask]))
    gap = np.linalg.norm(m.evaluate(hit.face[mask], hit.bary[mask]) - hit.point[mask], axis=1)
    t1, t2 = m.tangents(hit.face[mask], hit.bary[mask])
    assert np.all(gap <= 1.1 * 2 * EDGE_TOLERANCE * (np.linalg.norm(t1, axis=1) +
                                                    np.linalg.norm(t2, axis=1)))
    inner = hit.bary[mask].min(axis=1) > 1e-12
    assert np.all(gap[inner] <= acceptance(m, hit.face[mask][inner], o[mask][inner],
                                           hit.point[mask][inner]))
    # and the reported normal is the smooth surface's own at those barycentrics: the same
    # formula in another launch, rounding only (measured 5e-14 deg, 4 eps in radians);
    # allowed 1e-9 deg (1.7e-11 rad). The paper's normal there differs by degrees.
    assert angle_deg(hit.normal[mask], m.normal(hit.face[mask], hit.bary[mask])).max() <= 1e-9
