"""The shells of bounding prisms contain their patches (winding numbers of dense surface
samples)."""

import numpy as np
import pytest

import sphere_patch as sp
from sphere_patch.trace.hulls import build_hulls
from sphere_patch.surface.geometry import barycentric_grid, winding_numbers

from conftest import icosphere


def torus(n_ring, n_tube, major=2.0, minor=1.0):
    u = 2 * np.pi * np.arange(n_ring) / n_ring
    v = 2 * np.pi * np.arange(n_tube) / n_tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    normal = np.stack([np.cos(vv) * np.cos(uu), np.cos(vv) * np.sin(uu), np.sin(vv)], -1)
    centre = np.stack([major * np.cos(uu), major * np.sin(uu), 0 * uu], -1)
    i, j = np.meshgrid(np.arange(n_ring), np.arange(n_tube), indexing="ij")
    a, b = i * n_tube + j, ((i + 1) % n_ring) * n_tube + j
    c, d = ((i + 1) % n_ring) * n_tube + (j + 1) % n_tube, i * n_tube + (j + 1) % n_tube
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return sp.PatchMesh((centre + minor * normal).reshape(-1, 3), faces, normal.reshape(-1, 3))


def shells(hulls, faces):
    """(len(faces), n, 3, 3): the shell of each of these patches, the triangles Embree traces
    for it (callers pass patches with the same number of them)."""
    tri = hulls.vertices[hulls.faces]
    patch = hulls.patch[hulls.face_prism]
    order = np.argsort(patch, kind="stable")
    start = np.searchsorted(patch[order], faces)
    count = np.searchsorted(patch[order], faces, side="right") - start
    assert np.all(count == count[0])
    return tri[order[start[:, None] + np.arange(count[0])]]


def containment(m, k, steps=12, enclose=True):
    """Winding number, for every sample of a dense grid on every patch, of the shell that
    holds it: its own patch's or, where that misses a point on the patch's boundary (the
    patches of an edge meet there, and the shells overlap), the largest of the shells of the
    faces that share a vertex with it."""
    import scipy.sparse

    hulls = build_hulls(m, subdivisions=k, enclose=enclose)
    ij, _ = barycentric_grid(steps)
    bary = np.stack([ij[:, 0], ij[:, 1], steps - ij.sum(axis=1)], axis=1) / steps
    rows = np.flatnonzero(m.valid)
    face = np.repeat(rows, len(bary))
    b = np.tile(bary, (len(rows), 1))
    points = m.evaluate(face, b)

    size = np.zeros(m.face_count, dtype=np.int64)   # triangles of each patch's shell
    np.add.at(size, hulls.patch[hulls.face_prism], 1)

    def winding(pts, fs):
        w = np.empty(len(pts))
        for n in np.unique(size[fs]):   # a few sizes (levels; shared or loose prisms)
            mine = size[fs] == n
            w[mine] = winding_numbers(pts[mine], shells(hulls, fs[mine]))
        return w

    w = winding(points, face)
    out = np.flatnonzero((w < 1.0 - 1e-6) & (b.min(axis=1) <= 0.0))
    if len(out):
        # faces sharing a vertex with the sample's face
        row_of = -np.ones(m.face_count, dtype=np.int64)
        row_of[rows] = np.arange(len(rows))
        inc = scipy.sparse.csr_matrix((np.ones(3 * len(rows)), (np.repeat(np.arange(len(rows)), 3),
                                       m.faces[rows].ravel())), shape=(len(rows), len(m.vertices)))
        adj = (inc @ inc.T).tocsr()[row_of[face[out]]].tocoo()
        wc = winding(points[out][adj.row], rows[adj.col])
        best = np.full(len(out), -np.inf)
        np.maximum.at(best, adj.row, wc)
        w[out] = np.maximum(w[out], best)
    return w


@pytest.mark.parametrize("k", [1, 2, 3, None])
@pytest.mark.parametrize("name", ["spot", "teapot", "torus", "ico"])
def test_prisms_contain_their_patches(name, k, request):
    m = {"torus": lambda: torus(12, 8), "ico": lambda: sp.PatchMesh(*icosphere(1))}.get(
        name, lambda: request.getfixturevalue(name))()
    w = containment(m, k)
    # 1 inside a shared shell; patches with loose prisms count every prism that holds it
    assert np.all(w > 1.0 - 1e-6), (name, k, np.sort(w)[:5])


def test_prisms_are_thin_and_wound_outwards(spot):
    """Finer shells are thinner, and every prism, and every patch's shell, is a closed
    polyhedron wound outwards (the centre of each prism has winding number 1 in both), which
    the containment test above relies on."""
    thick = []
    for k in (1, 2, 3):
        h = build_hulls(spot, subdivisions=k)
        centres = h.corners.mean(axis=1)
        assert np.allclose(winding_numbers(centres, h.prism_triangles()), 1.0)
        size = np.bincount(h.patch[h.face_prism], minlength=spot.face_count)
        for n in np.unique(size[h.patch]):
            mine = size[h.patch] == n
            assert np.allclose(winding_numbers(centres[mine], shells(h, h.patch[mine])), 1.0)
        thick.append(np.median(h.offsets.sum(axis=1)))
    assert thick[1] < 0.5 * thick[0] and thick[2] < 0.6 * thick[1]


def test_the_cache_sees_the_choice_s_settings(tmp_path, monkeypatch):
    """The prisms' cache entry is keyed by the settings of the per-patch choice of k too
    (benchmarks set them at run time, which the hash of the source does not see): built
    again with LEVELS = (1,), every patch gets one prism, not the entry of the default."""
    from sphere_patch.trace import hulls

    monkeypatch.setenv("SPHERE_PATCH_CACHE", str(tmp_path))
    v, f, n = icosphere(1)
    m = sp.PatchMesh(v, f, n)
    assert hulls.build_hulls(m).subdivisions.max() > 1
    monkeypatch.setattr(hulls, "LEVELS", (1,))
    assert np.all(hulls.build_hulls(m).subdivisions == 1)


def test_loose_start_is_the_centroid_of_its_sub_triangle():
    """intersect._loose_start inverts intersect.sub_triangle: for every sub-triangle of a
    patch cut k x k (k 1 to 16, the levels hulls chooses), in float32 and float64, the
    centroid of its corners in geometry.barycentric_grid (the order the prisms are built
    in), to float32 rounding (1e-6: coordinates below 1, a few roundings); and
    sub_triangle maps that point back to the same index."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    from sphere_patch.surface.geometry import barycentric_grid
    from sphere_patch.trace.starts import _loose_start
    from sphere_patch.trace.intersect import sub_triangle

    for k in range(1, 17):
        ij, tris = barycentric_grid(k)
        centre = ij[tris].mean(axis=1) / k
        local, level = mi.UInt32(np.arange(k * k)), mi.UInt32(np.full(k * k, k))
        for Float in (mi.Float, dr.float64_array_t(mi.Float)):
            b1, b2 = _loose_start(local, level, Float)
            got = np.stack([b1.numpy(), b2.numpy()], axis=1)
            assert np.abs(got - centre).max() < 1e-6, k
            back = sub_triangle(mi.Float(b1), mi.Float(b2), level).numpy()
            assert np.array_equal(back, np.arange(k * k)), k


def test_guide_coordinates_invert_the_guide_field_on_host_and_in_the_kernel():
    """The guide field's two inversions, hulls.guide_coordinates (NumPy, which moves the
    shells' cap points) and intersect.guide_coordinates (Dr.Jit, the walk's root bracket),
    recover (b, s) of points X = p(b) + s vg(b) built from known (b, s), on random
    well-shaped patches whose corner normals lean up to 60 degrees off the face normal, b anywhere in the
    triangle and s within a fifth of the longest edge, Newton started a hundredth of the
    edge away (both are used from starts near the root: the previous point's s, the prism
    map's; from far away a folding field has other roots, X on another guide line).
    Float64: the cubic's root and the 2x2 solve lose a few digits to the normals' lean, so
    1e-9 of the patch size (rounding is 1e-16)."""
    import types
    import drjit as dr
    import mitsuba as mi

    from sphere_patch.trace.prisms import guide_coordinates as host
    from sphere_patch.trace.guide import guide_coordinates as kernel

    mi.set_variant("llvm_ad_rgb")
    rng = np.random.default_rng(5)
    F = 400
    # well-shaped triangles (jittered equilateral ones, rotated, scaled, moved): a needle's
    # guide field with 60-degree normals folds within a hundredth of its edge
    Q, _ = np.linalg.qr(rng.normal(size=(F, 3, 3)))
    tri = np.array([[1.0, 0.0, 0.0], [-0.5, 0.75 ** 0.5, 0.0], [-0.5, -0.75 ** 0.5, 0.0]])
    tri = tri + rng.normal(scale=0.1, size=(F, 3, 3))
    P = (np.einsum("fij,fkj->fki", Q, tri) * rng.uniform(0.01, 10.0, size=(F, 1, 1))
         + rng.normal(size=(F, 1, 3)))
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    tilt = rng.normal(size=(F, 3, 3))
    tilt -= np.einsum("fik,fk->fi", tilt, fn)[..., None] * fn[:, None]
    tilt /= np.linalg.norm(tilt, axis=2, keepdims=True)
    angle = rng.uniform(0.0, np.radians(60.0), size=(F, 3, 1))
    N = np.cos(angle) * fn[:, None] + np.sin(angle) * tilt
    b = rng.dirichlet(np.ones(3), size=F)
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    s = rng.uniform(-0.2, 0.2, size=F) * edge
    X = np.einsum("fi,fik->fk", b, P) + s[:, None] * np.einsum("fi,fik->fk", b, N)
    tol = 1e-9 * edge

    for start in (s - 0.01 * edge, s + 0.01 * edge):
        hb, hs, residual = host(P, N, X[:, None], start[:, None].copy(), iterations=12)
        assert np.all(np.abs(hs[:, 0] - s) <= tol)
        assert np.all(np.abs(hb[:, 0] - b).max(axis=1) <= 1e-9)
        assert np.all(residual[:, 0] <= tol)

    Array3 = dr.float64_array_t(mi.Vector3f)
    vec = lambda a: Array3(*(a[:, k] for k in range(3)))
    patch = types.SimpleNamespace(p=[vec(P[:, i]) for i in range(3)],
                                  n=[vec(N[:, i]) for i in range(3)])
    Float64 = dr.float64_array_t(mi.Float)
    b1, b2, ks = kernel(patch, vec(X), Float64(s + 0.01 * edge))
    assert np.all(np.abs(ks.numpy() - s) <= tol)
    assert np.all(np.abs(np.stack([b1.numpy(), b2.numpy()], 1) - b[:, :2]).max(axis=1) <= 1e-9)


def test_folding_patches_of_a_real_mesh_lie_inside_their_prisms():
    """thingi68254.stl (a CAD part's STL, corner normals at up to 55 degrees off their faces,
    folding guide fields): every sample of a 30-step grid on every patch lies inside its
    patch's prisms. Its guide-field prisms alone (``enclose=False``, the tree before
    hulls._enclosing_prisms) leave samples of folding patches outside, so the test has
    power; before the shells' chord-sag margin (hulls._deviations) a band of patch 41 lay
    outside too (at the 24-step grid: 401 of 37,050 samples outside on 7 patches, then 4
    on patch 41, now none). On the paper's surface (``mend_tears=False``: the defaults mend
    those folds, and then the guide-field prisms hold every sample)."""
    from test_corpus import corpus, quiet_load

    m = quiet_load(corpus("thingi68254.stl"), mend_tears=False)
    assert np.all(containment(m, None, steps=30) > 1.0 - 1e-6)
    assert np.count_nonzero(containment(m, None, steps=30, enclose=False) < 1.0 - 1e-6) > 100
