"""The paper's construction: exactness on spheres, interpolation, crack-freeness, planarity."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

import sphere_patch as sp
from sphere_patch.surface.paper import support_curvature

from conftest import icosphere
from helpers import (central_difference_tolerance, SPHERE_COS, SPHERE_REL, sphere_errors,
                     edge_pairs, random_bary, vertex_samples)


@pytest.mark.parametrize("subdivisions", [1, 2, 3])
@pytest.mark.parametrize("radius", [1e-3, 1.0, 1e3])
def test_exact_on_spheres(subdivisions, radius):
    v, f, n = icosphere(subdivisions, radius)
    rel, cos = sphere_errors(sp.PatchMesh(v, f, n), radius, subdivisions)
    assert rel.max() <= SPHERE_REL
    assert np.all(cos >= 1 - SPHERE_COS)   # the normal of the surface is the radial direction


def test_support_curvature_of_a_sphere_is_minus_inverse_radius():
    v, f, n = icosphere(1, 2.5)
    k = support_curvature(v[f[:, 0]], n[f[:, 0]], v[f[:, 1]])
    np.testing.assert_allclose(k, -1 / 2.5, rtol=1e-12)


@pytest.mark.parametrize("name", ["spot", "teapot"])
def test_no_cracks_on_real_meshes(name, request):
    m = request.getfixturevalue(name)
    assert m.prepared.normal_source == "gouraud"
    f0, b0, f1, b1 = edge_pairs(m)
    gap = np.linalg.norm(m.evaluate(f0, b0) - m.evaluate(f1, b1), axis=1)
    assert len(gap) > 10000
    # both patches evaluate the same edge curve from their own corners: rounding only
    # (measured 1.7e-16 of the diagonal on spot, 1.2e-16 on the teapot); allowed 1e-13 (450
    # eps) as for fandisk's sharp edges; a crack of split corners is 1e-3 or more
    assert gap.max() <= 1e-13 * m.prepared.bbox_diagonal


@pytest.mark.parametrize("name", ["spot", "teapot"])
def test_interpolates_vertices_and_normals(name, request):
    m = request.getfixturevalue(name)
    fv, bv = vertex_samples(m.face_count)
    corners = m.vertices[m.faces].reshape(-1, 3)
    np.testing.assert_allclose(m.evaluate(fv, bv), corners, rtol=0, atol=1e-12)
    nrm = m.normal(fv, bv)
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", nrm, m.normals[m.faces].reshape(-1, 3)), -1, 1))
    # arccos of a dot product of unit float64 vectors within 3 eps of 1 resolves only
    # sqrt(6 eps) = 3.7e-8 rad (measured 2.6e-8); allowed 1e-7 rad
    assert angle.max() <= 1e-7


def test_normal_is_the_true_surface_normal(spot):
    """Finite differences of evaluate() agree with the analytic tangents, and the normal is
    perpendicular to them: it is the normal of r_s, not an interpolated vertex normal."""
    rng = np.random.default_rng(3)
    fid = rng.integers(0, spot.face_count, 2000)
    b = rng.dirichlet([3, 3, 3], len(fid))
    eps = 1e-6
    for d, tangent in zip(([1, 0, -1], [0, 1, -1]), spot.tangents(fid, b)):
        d = np.asarray(d, float)
        fd = (spot.evaluate(fid, b + eps * d) - spot.evaluate(fid, b - eps * d)) / (2 * eps)
        np.testing.assert_allclose(fd, tangent, rtol=0, atol=central_difference_tolerance(spot, eps))
        assert np.abs(np.einsum("ij,ij->i", spot.normal(fid, b), tangent)).max() < 1e-9
    # and it differs from the interpolated vertex normal inside patches
    interp = np.einsum("ni,nik->nk", b, spot.normals[spot.faces[fid]])
    interp /= np.linalg.norm(interp, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", interp, spot.normal(fid, b)), -1, 1))).max() > 1


def test_planar_mesh_gives_flat_triangles():
    rng = np.random.default_rng(5)
    v = np.concatenate([rng.random((60, 2)), np.zeros((60, 1))], axis=1)
    from scipy.spatial import Delaunay

    f = Delaunay(v[:, :2]).simplices
    m = sp.PatchMesh(v, f, np.tile([0.0, 0.0, 1.0], (len(v), 1)))
    fid = rng.integers(0, len(f), 5000)
    b = random_bary(rng, len(fid))
    flat = np.einsum("ni,nik->nk", b, v[m.faces[fid]])
    np.testing.assert_allclose(m.evaluate(fid, b), flat, atol=1e-14)


def test_face_order_is_kept_and_seams_are_welded():
    # two triangles sharing an edge, with the shared vertices duplicated (a UV seam)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.3]], float)
    f = np.array([[3, 5, 4], [0, 1, 2]])
    m = sp.PatchMesh(v, f)
    assert len(m.vertices) == 4 and m.prepared.corners_welded == 2
    np.testing.assert_allclose(m.evaluate([0, 1], [[1, 0, 0], [1, 0, 0]]), [[1, 0, 0], [0, 0, 0]])


def test_different_given_normals_stay_split():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    n = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0.5, 1], [0, 0, 1], [0, 0, 1]], float)
    m = sp.PatchMesh(v, [[0, 1, 2], [3, 5, 4]], n)
    assert len(m.vertices) == 5   # vertex 1 and 3 differ in normal, 2 and 4 agree


# ---- property tests -------------------------------------------------------------------

def _tilted(normal, rng_vals, max_deg=60.0):
    """A unit vector within max_deg of `normal`, from three numbers in [0, 1)."""
    a = np.radians(max_deg) * rng_vals[0]
    phi = 2 * np.pi * rng_vals[1]
    t1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    return np.cos(a) * normal + np.sin(a) * (np.cos(phi) * t1 + np.sin(phi) * t2)


coords = st.floats(-10, 10, allow_nan=False, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pts=st.lists(st.tuples(coords, coords, coords), min_size=3, max_size=3),
       tilt=st.lists(st.floats(0, 0.999), min_size=6, max_size=6),
       seed=st.integers(0, 2**31))
def test_random_triangles(pts, tilt, seed):
    p = np.asarray(pts, float)
    e1, e2 = p[1] - p[0], p[2] - p[0]
    cross = np.cross(e1, e2)
    area2 = np.linalg.norm(cross)
    lengths = np.linalg.norm([e1, e2, p[2] - p[1]], axis=1)
    # well-shaped: no angle below ~10 degrees, not tiny
    if lengths.min() < 1e-2 or area2 < 0.15 * lengths.max() ** 2:
        return
    fn = cross / area2
    n = np.array([_tilted(fn, tilt[2 * i:2 * i + 2]) for i in range(3)])
    m = sp.PatchMesh(p, [[0, 1, 2]], n, mend_tears=False)   # the paper's construction
    rng = np.random.default_rng(seed)
    b = random_bary(rng, 400)
    fid = np.zeros(len(b), int)
    r, nr = m.evaluate(fid, b), m.normal(fid, b)
    assert np.all(np.isfinite(r)) and np.all(np.isfinite(nr))
    # vertices interpolated with their normals
    fv, bv = vertex_samples(1)
    np.testing.assert_allclose(m.evaluate(fv, bv), p, atol=1e-9 * lengths.max())
    cos = np.einsum("ij,ij->i", m.normal(fv, bv), n)
    assert np.all(cos > np.cos(1e-3))
    # edge points depend only on the edge: a neighbour with a different third vertex agrees
    q = p[0] + p[1] - p[2]          # mirror of p2 across edge 01's midpoint
    m2 = sp.PatchMesh(np.vstack([p, q]), [[0, 1, 2], [1, 0, 3]], np.vstack([n, fn]), mend_tears=False)
    t = np.linspace(0, 1, 17)
    b0 = np.stack([1 - t, t, 0 * t], 1)
    b1 = np.stack([t, 1 - t, 0 * t], 1)
    gap = m2.evaluate(np.zeros(17, int), b0) - m2.evaluate(np.ones(17, int), b1)
    assert np.abs(gap).max() <= 1e-9 * lengths.max()
