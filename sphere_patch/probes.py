"""Ray probes of the smooth surface, for the tests and the benchmarks: rays aimed at points of
a :class:`~sphere_patch.patchmesh.PatchMesh`, and the slips of the renderer's float32 kernel
against the exact (float64) trace of the same rays."""

from __future__ import annotations

import numpy as np


def rays_at_surface(m, rays, seed, on_edges=0.25):
    """``rays`` rays from a sphere of twice the diagonal around ``m``, each aimed at a random
    point of a valid patch (a fraction ``on_edges`` of them exactly on an edge).

    Returns (origins (n, 3), unit directions (n, 3), distances to the target (n,), |cos|
    between ray and surface normal at the target (n,))."""
    rng = np.random.default_rng(seed)
    centre = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    D = m.prepared.bbox_diagonal
    faces = rng.choice(np.flatnonzero(m.valid), rays)
    bary = rng.dirichlet([1.0, 1.0, 1.0], rays)
    k = int(on_edges * rays)
    bary[np.arange(k), rng.integers(0, 3, k)] = 0.0
    bary[:k] /= bary[:k].sum(axis=1, keepdims=True)
    target = m.evaluate(faces, bary)
    o = rng.normal(size=(rays, 3))
    o = centre + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = target - o
    L = np.linalg.norm(d, axis=1)
    d /= L[:, None]
    return o, d, L, np.abs(np.einsum("ij,ij->i", m.normal(faces, bary), d))


def kernel_slips(scene, o, d):
    """Trace rays ``o``, ``d`` (float64 arrays, rounded to float32 here) with the kernel of
    ``spherepatch_path`` in the Mitsuba ``scene`` (whose one ``spherepatch`` shape is probed),
    and with the exact float64 API of that shape's surface on the same float32 rays.

    A slip: a ray the exact trace sees meet the surface, that the kernel misses or hits
    beyond that point by more than float32 rounding allows (4 float32 spacings of the largest
    local coordinate on the way, origins within 2 diagonals, across the surface: that over
    |cos| along the ray). Returns (slip (n,) bool, |cos| at the exact hit (n,), exact hit
    (n,) bool)."""
    from .query import scene_geometry
    from .records import INVALID
    from .plugins import shape_class

    geo = scene_geometry(scene, shape_class())
    m = geo.shapes[0].patch_mesh
    o32, d32 = np.asarray(o, np.float32), np.asarray(d, np.float32)
    exact = m.intersect(o32.astype(np.float64), d32.astype(np.float64))
    res = _traced(scene, geo.ps, o32, d32)
    hit, t = (res.patch != INVALID).numpy(), res.t.numpy().astype(np.float64)
    scale = np.linalg.norm(d32.astype(np.float64), axis=1)        # exact.t is in units of d32
    cos = np.abs(np.einsum("ij,ij->i", np.nan_to_num(exact.normal), d32 / scale[:, None]))
    delta = 4 * np.spacing(np.float32(3 * m.prepared.bbox_diagonal))
    with np.errstate(invalid="ignore"):                          # inf - inf where missed
        slip = exact.mask & (~hit | ((t - exact.t * scale) * cos > delta))
    return slip, cos, exact.mask


def _traced(scene, ps, o32, d32):
    """The renderer's kernel on float32 rays (n, 3), every output the probes read evaluated
    in one launch: read one by one (``.numpy()`` each), the lazily evaluated walk ran, and
    was compiled, once per output (most of the time of scripts/pinholes.py)."""
    import drjit as dr
    import mitsuba as mi

    from .intersect import trace

    res = trace(scene, ps, mi.Point3f(o32.T), mi.Vector3f(d32.T), 0.0, mi.Float(dr.inf), True)
    dr.eval(res.t, res.patch, res.b1, res.b2, res.point)
    return res


#: A pinhole: a ray aimed at a point of the surface (or just inside a closed one) that misses,
#: or hits beyond its target by more than this fraction of the bounding-box diagonal.
PINHOLE_SLACK = 1e-4

#: Rays crossing the surface at |cos| >= this (ray against surface normal at the target) are
#: transversal; below it, grazing.
TRANSVERSAL_COS = 0.05


def pinhole_rays(m, rays, seed, closed, return_boundary=False, rim_inset=False):
    """``rays`` rays from a sphere of twice the diagonal around ``m`` aimed at points of the
    smooth surface: 30 % at vertices, 30 % at edge points, the rest at interior points, half
    of those (when ``closed``, the mesh being closed by position) 1e-3 of the diagonal just
    inside along the surface normal (inside: against the normal where the face's component
    encloses a positive signed volume with its winding, along it where negative, as in a
    mesh wound inward). Near a sharp edge "just inside" is at most 0.1 x the
    distance to the edge (a point 1e-3 of the diagonal below one face of a convex crease can
    lie above the other face).

    Returns (origins (n, 3), unit directions (n, 3), distance to the target (n,), |cos| between
    ray and surface normal at the target's surface point (n,)) and, with ``return_boundary``,
    (n,) bool: the target lies on the boundary of an open surface (a vertex or an edge
    point of an edge with one face, by position), where rounding alone decides on which side
    of the boundary the ray passes. Dropped (degenerate) faces get no rays.

    With ``rim_inset`` those boundary probes aim instead at points :func:`rim_inset_of` (in
    barycentrics) inside the rim, where float32 rounding no longer decides: the same rays
    otherwise (same seed, same origins)."""
    rng = np.random.default_rng(seed)
    ok = np.flatnonzero(m.valid)
    nv, ne = 3 * rays // 10, 3 * rays // 10
    ni = rays - nv - ne
    faces = rng.choice(ok, rays)
    bary = rng.dirichlet([1.0, 1.0, 1.0], rays)
    bary[:nv] = np.eye(3)[rng.integers(0, 3, nv)]                 # vertices
    e = rng.integers(0, 3, ne)                                     # edge e: corners e, e+1
    t = rng.random(ne)
    be = np.zeros((ne, 3))
    be[np.arange(ne), e], be[np.arange(ne), (e + 1) % 3] = 1.0 - t, t
    bary[nv:nv + ne] = be
    corner = bary[:nv].argmax(axis=1)
    D = m.prepared.bbox_diagonal
    boundary = _on_open_boundary(m, faces, nv, ne, corner, e)
    if rim_inset and boundary.any():
        beta = rim_inset_of(m)[faces]
        rim = np.flatnonzero(boundary)
        vert, edge = rim[rim < nv], rim[rim >= nv]
        bary[vert] = beta[vert, None]                  # beta inside both edges at the corner
        bary[vert, corner[vert]] = 1.0 - 2.0 * beta[vert]
        opp = (e[edge - nv] + 2) % 3                  # beta off the open edge, towards its corner
        bary[edge] *= (1.0 - beta[edge])[:, None]
        bary[edge, opp] = beta[edge]
    depth = np.zeros(rays)
    if closed:
        inside = np.arange(rays) >= nv + ne + ni // 2
        depth[inside] = 1e-3 * D
        if m.sharp is not None:
            P = m.vertices[m.faces[faces]]
            area2 = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
            for k in range(3):
                i, j, opp = k, (k + 1) % 3, (k + 2) % 3
                height = area2 / np.linalg.norm(P[:, j] - P[:, i], axis=1)
                depth = np.where(inside & m.sharp[faces, k],
                                 np.minimum(depth, 0.1 * bary[:, opp] * height), depth)
    normal = m.normal(faces, bary)
    if closed:
        from .topology import position_components

        label = position_components(m.vertices, m.faces, m.valid)
        P = m.vertices[m.faces[m.valid]] - m.vertices.mean(axis=0)
        vol = np.bincount(label[m.valid], np.einsum("ij,ij->i", P[:, 0], np.cross(P[:, 1], P[:, 2])))
        depth *= np.where(vol[label[faces]] < 0, -1.0, 1.0)
    target = m.evaluate(faces, bary) - depth[:, None] * normal
    centre = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    o = rng.normal(size=(rays, 3))
    o = centre + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = target - o
    L = np.linalg.norm(d, axis=1)
    d /= L[:, None]
    cos = np.abs(np.einsum("ij,ij->i", normal, d))
    if not return_boundary:
        return o, d, L, cos
    return o, d, L, cos, boundary


def _on_open_boundary(m, faces, nv, ne, corner, e):
    """(n,) bool: probe targets on the open boundary by position (vertex probes ``:nv`` at
    corners ``corner``, edge probes ``nv:nv + ne`` on edges ``e``)."""
    from .topology import position_ids, position_interior_edges

    pf, pl, _ = position_interior_edges(m.vertices, m.faces, m.valid)
    shared = np.zeros(m.faces.shape, bool)
    shared[pf[:, 0], pl[:, 0]] = shared[pf[:, 1], pl[:, 1]] = True
    open_edge = ~shared & m.valid[:, None]
    pos = position_ids(m.vertices)
    on_open = np.zeros(pos.max() + 1, bool)
    f, l = np.nonzero(open_edge)
    on_open[pos[m.faces[f, l]]] = on_open[pos[m.faces[f, (l + 1) % 3]]] = True
    boundary = np.zeros(len(faces), bool)
    boundary[:nv] = on_open[pos[m.faces[faces[:nv], corner]]]
    boundary[nv:nv + ne] = open_edge[faces[nv:nv + ne], e]
    return boundary


def rim_inset_of(m):
    """(F,) barycentric distance inside the rim of an open surface at which a transversal
    probe (|cos| >= TRANSVERSAL_COS) must hit, for the float32 kernel as for the float64 API:

    - the kernel rounds the ray to float32 in the frame of the prisms (centred on the mesh
      when it sits far off, :func:`~sphere_patch.patchset.local_frame_origin`), where its
      points have coordinates up to X = |centre| + 2 D (origins 2 D from the centre) and the
      target lies at most 3 D along it: origin and unit direction each move by
      sqrt(3) 2^-24 of their size, so the ray passes its target displaced by at most
      sqrt(3) 2^-24 (X + 3 D) across; 16 2^-24 (X + 3 D) is taken (a margin of 4.6 for the
      float32 arithmetic of the walk, o + t d and the Newton residual, a few ulps each);
    - across the surface at |cos| that moves the crossing by delta / |cos| along it, at
      most delta / TRANSVERSAL_COS; over the face's smallest height h that is
      delta / (TRANSVERSAL_COS h) in barycentrics;
    - the float32 root itself is uncertain by up to intersect.EDGE_TOLERANCE_MAX in
      barycentrics (its acceptance window past edges with a neighbour; past a boundary edge
      nothing is accepted): twice that is added.

    A ray aimed at the rim itself passes on the side its rounding picks, on a native
    Mitsuba mesh as here: such probes are counted apart, not required to hit."""
    from .intersect import EDGE_TOLERANCE_MAX
    from .patchset import local_frame_origin

    D = m.prepared.bbox_diagonal
    centre = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    X = np.abs(centre - local_frame_origin(m.vertices)).max() + 2.0 * D
    delta = 16.0 * 2.0 ** -24 * (X + 3.0 * D)
    P = m.vertices[m.faces]
    area2 = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    longest = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    h = area2 / np.maximum(longest, 1e-300)
    beta = 2.0 * EDGE_TOLERANCE_MAX + delta / (TRANSVERSAL_COS * np.maximum(h, 1e-300))
    return np.minimum(beta, 0.1)            # (needles: at most a tenth of the way in)


def api_pinholes(m, o, d, L):
    """(n,) bool: the float64 NumPy API (``PatchMesh.intersect``) misses the ray or hits it
    beyond its target ``L`` by more than ``PINHOLE_SLACK`` of the diagonal."""
    hit = m.intersect(o, d)
    bad_values = hit.mask & ~(np.isfinite(hit.point).all(axis=1) & np.isfinite(hit.normal).all(axis=1))
    if bad_values.any():
        raise FloatingPointError(f"{int(bad_values.sum())} hits with non-finite point or normal")
    with np.errstate(invalid="ignore"):
        return ~hit.mask | (hit.t > L + PINHOLE_SLACK * m.prepared.bbox_diagonal)


def kernel_pinholes(scene, o, d, L):
    """The same test through the renderer's float32 kernel (the walk of ``spherepatch_path``)
    in the Mitsuba ``scene`` whose one ``spherepatch`` shape is probed: the rays rounded to
    float32 (which moves them by ~1e-7 of the distance, far below the slack), the target
    distance that of the float64 ray. Returns (n,) bool."""
    from .query import scene_geometry
    from .records import INVALID
    from .plugins import shape_class

    geo = scene_geometry(scene, shape_class())
    D = geo.shapes[0].patch_mesh.prepared.bbox_diagonal
    o32 = np.asarray(o, np.float32)
    d32 = np.asarray(d, np.float32)
    d32 /= np.linalg.norm(d32, axis=1, keepdims=True)
    res = _traced(scene, geo.ps, o32, d32)
    hit = (res.patch != INVALID).numpy()
    t = res.t.numpy().astype(np.float64)
    if not np.isfinite(t[hit]).all():
        raise FloatingPointError("non-finite t on a kernel hit")
    with np.errstate(invalid="ignore"):
        return ~hit | (t > L + PINHOLE_SLACK * D)


def near_miss_rays(m, rays, seed, offset=1e-4):
    """Rays from a sphere of twice the diagonal aimed at points ``offset`` of the diagonal off
    the smooth surface (along or against its normal, at random): rays that just pass it or
    cross it nearly tangentially there, where an overly tolerant solver would see surface
    that is not there. Returns (origins (n, 3), unit directions (n, 3))."""
    rng = np.random.default_rng(seed)
    faces = rng.choice(np.flatnonzero(m.valid), rays)
    bary = rng.dirichlet([1.0, 1.0, 1.0], rays)
    side = rng.choice([-1.0, 1.0], rays) * offset * m.prepared.bbox_diagonal
    target = m.evaluate(faces, bary) + side[:, None] * m.normal(faces, bary)
    centre = 0.5 * (m.vertices.min(axis=0) + m.vertices.max(axis=0))
    o = rng.normal(size=(rays, 3))
    o = centre + 2 * m.prepared.bbox_diagonal * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = target - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def kernel_false_hits(scene, o, d):
    """(n,) bool: the renderer's float32 kernel sees surface where there is none: a kernel
    hit that the exact (float64) trace of the same float32 rays does not confirm (it misses,
    or hits farther by more than ``PINHOLE_SLACK`` of the diagonal) *and* whose point lies
    farther than that slack from the surface point it names (its patch at its clamped
    barycentrics). The second condition keeps grazing rays that touch the surface, which
    the float64 trace can miss, out of the count: the check is that no leak was closed by
    making the surface opaque where it is not."""
    from .query import scene_geometry
    from .records import INVALID
    from .plugins import shape_class

    geo = scene_geometry(scene, shape_class())
    m = geo.shapes[0].patch_mesh
    o32 = np.asarray(o, np.float32)
    d32 = np.asarray(d, np.float32)
    d32 /= np.linalg.norm(d32, axis=1, keepdims=True)
    exact = m.intersect(o32.astype(np.float64), d32.astype(np.float64))
    res = _traced(scene, geo.ps, o32, d32)
    hit = (res.patch != INVALID).numpy()
    t = res.t.numpy().astype(np.float64)
    scale = np.linalg.norm(d32.astype(np.float64), axis=1)     # exact.t is in units of d32
    slack = PINHOLE_SLACK * m.prepared.bbox_diagonal
    with np.errstate(invalid="ignore"):
        unconfirmed = hit & (~exact.mask | (t < exact.t * scale - slack))
    k = np.flatnonzero(unconfirmed)
    if len(k):
        b1, b2 = res.b1.numpy()[k].astype(np.float64), res.b2.numpy()[k].astype(np.float64)
        named = m.evaluate(res.patch.numpy()[k].astype(np.int64),
                           np.stack([b1, b2, 1.0 - b1 - b2], axis=1))
        point = np.asarray(res.point.numpy(), np.float64).T[k]
        unconfirmed[k] = np.linalg.norm(point - named, axis=1) > slack
    return unconfirmed
