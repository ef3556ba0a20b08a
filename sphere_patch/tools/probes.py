"""Ray probes of the smooth surface, for the tests and the benchmarks: rays aimed at points of
a :class:`~sphere_patch.trace.patchmesh.PatchMesh`, and the slips of the renderer's float32 kernel
against the exact (float64) trace of the same rays."""

from __future__ import annotations

import numpy as np

from ..mesh.topology import position_components, position_ids, position_interior_edges
from ..mitsuba.query import scene_geometry
from ..mitsuba.registry import shape_class
from ..trace.intersect import trace
from ..trace.newton import EDGE_TOLERANCE_MAX
from ..trace.patchset import local_frame_origin
from ..trace.records import INVALID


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

    res = trace(scene, ps, mi.Point3f(o32.T), mi.Vector3f(d32.T), 0.0, mi.Float(dr.inf), True)
    dr.eval(res.t, res.patch, res.b1, res.b2, res.point)
    return res


def across_ray_ulps(t, t_exact, p_exact, n_exact, d, frame=0.0):
    """How far a float32 tracer's hit at ``t`` lies off the exact hit (``t_exact``, point
    ``p_exact``, unit normal ``n_exact``) of the same ray (direction ``d``, t in its units)
    *across* the ray: (t - t_exact) |cos|, in float32 spacings (ulps) of the exact hit's
    largest coordinate in the frame whose origin is ``frame`` (where the tracer holds the
    surface). That is the resolution at which float32 positions can place a crossing at
    all; over |cos| it is the resolution along the ray (at |cos| 1e-3 one ulp across is
    1000 along). Positive: beyond the exact hit. Arrays (n,) from (n,), (n, 3)."""
    d = np.asarray(d, np.float64)
    cos = np.abs(np.einsum("ij,ij->i", n_exact, d)) / np.linalg.norm(d, axis=1)
    big = np.abs(np.asarray(p_exact, np.float64) - frame).max(axis=1)
    return (t - t_exact) * cos / np.spacing(big.astype(np.float32)).astype(np.float64)


def unit_sphere_first_hit(o, d):
    """The exact first crossing at t > 0 of the rays (o, d) (float64; d need not be unit,
    t is in its units) with the unit sphere at the origin: (t, inf where they miss; the
    hit points). The quadratic in its stable form (no cancellation between its roots)."""
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - 1.0
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        q = -(b + np.copysign(np.sqrt(disc), b))
        t0, t1 = np.minimum(q / a, c / q), np.maximum(q / a, c / q)
        t = np.where(t0 > 0, t0, t1)
        t = np.where((disc >= 0) & (t > 0), t, np.inf)
    return t, o + np.where(np.isfinite(t), t, 0.0)[:, None] * d


def float32_and_exact_hits(scene, o32, d32):
    """The first hits of float32 rays (o32, d32) (n, 3) in ``scene`` and the exact (float64)
    first hits of the same rays: (t, hit, t_exact (inf for none), its point, its unit
    normal), t in units of d32. ``scene`` holds one ``spherepatch`` shape (traced by the
    render kernel, the exact trace its NumPy API) or one Mitsuba ``sphere`` of radius 1 at
    the origin (Mitsuba's own trace, the exact one the quadratic,
    :func:`unit_sphere_first_hit`)."""
    import mitsuba as mi

    o64, d64 = o32.astype(np.float64), d32.astype(np.float64)
    if isinstance(scene.shapes()[0], shape_class()):
        res = _traced(scene, scene_geometry(scene, shape_class()).ps, o32, d32)
        ex = scene.shapes()[0].patch_mesh.intersect(o64, d64)
        return (res.t.numpy().astype(np.float64), (res.patch != INVALID).numpy(),
                np.where(ex.mask, ex.t, np.inf), np.nan_to_num(ex.point),
                np.nan_to_num(ex.normal))
    pi = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(o32.T), mi.Vector3f(d32.T)))
    te, pe = unit_sphere_first_hit(o64, d64)
    ne = pe / np.maximum(np.linalg.norm(pe, axis=1, keepdims=True), 1e-300)
    return pi.t.numpy().astype(np.float64), pi.is_valid().numpy(), te, pe, ne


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
    faces, bary, nv, ne, corner, e = _probe_targets(rng, m.valid, rays)
    ni = rays - nv - ne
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
        depth *= _inward_sign(m.vertices, m.faces, m.valid, faces)
    target = m.evaluate(faces, bary) - depth[:, None] * normal
    o, d, L, cos = _rays_from_sphere(rng, m.vertices, D, target, normal)
    if not return_boundary:
        return o, d, L, cos
    return o, d, L, cos, boundary


def _probe_targets(rng, valid, rays):
    """Where the probes of :func:`pinhole_rays` aim, in (face, barycentrics): 30 % at a
    corner, 30 % on an edge, the rest inside, on faces drawn uniformly from ``valid``.
    Returns (faces (n,), bary (n, 3), nv, ne, the vertex probes' corners (nv,), the edge
    probes' edges (ne,): edge e runs from corner e to e + 1)."""
    nv, ne = 3 * rays // 10, 3 * rays // 10
    faces = rng.choice(np.flatnonzero(valid), rays)
    bary = rng.dirichlet([1.0, 1.0, 1.0], rays)
    bary[:nv] = np.eye(3)[rng.integers(0, 3, nv)]                 # vertices
    e = rng.integers(0, 3, ne)                                     # edge e: corners e, e+1
    t = rng.random(ne)
    be = np.zeros((ne, 3))
    be[np.arange(ne), e], be[np.arange(ne), (e + 1) % 3] = 1.0 - t, t
    bary[nv:nv + ne] = be
    return faces, bary, nv, ne, bary[:nv].argmax(axis=1), e


def _inward_sign(vertices, faces, valid, face_ids):
    """(n,) +1 where "inside" of face ``face_ids`` is against its winding's normal (its
    component, by position, encloses a positive signed volume), -1 where along it."""
    label = position_components(vertices, faces, valid)
    P = vertices[faces[valid]] - vertices.mean(axis=0)
    vol = np.bincount(label[valid], np.einsum("ij,ij->i", P[:, 0], np.cross(P[:, 1], P[:, 2])))
    return np.where(vol[label[face_ids]] < 0, -1.0, 1.0)


def _rays_from_sphere(rng, vertices, D, target, normal):
    """Rays from random points of the sphere of radius 2 ``D`` around the bounding-box
    centre of ``vertices`` to ``target`` (n, 3). Returns (origins, unit directions,
    distances, |cos| against ``normal`` (n, 3))."""
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    o = rng.normal(size=(len(target), 3))
    o = centre + 2 * D * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = target - o
    L = np.linalg.norm(d, axis=1)
    d /= L[:, None]
    return o, d, L, np.abs(np.einsum("ij,ij->i", normal, d))


def _on_open_boundary(m, faces, nv, ne, corner, e):
    """(n,) bool: probe targets on the open boundary by position (vertex probes ``:nv`` at
    corners ``corner``, edge probes ``nv:nv + ne`` on edges ``e``)."""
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
      when it sits far off, :func:`~sphere_patch.trace.patchset.local_frame_origin`), where its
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


def rounded_rays(o, d):
    """The float32 rays the probes give the renderer: origins rounded, directions rounded
    and normalised in float32 (as a Mitsuba ``Ray3f`` built from them holds them).
    Returns (o32 (n, 3), d32 (n, 3)) float32."""
    o32 = np.asarray(o, np.float32)
    d32 = np.asarray(d, np.float32)
    d32 /= np.linalg.norm(d32, axis=1, keepdims=True)
    return o32, d32


def rounded_ray_pinholes(m, o, d, L):
    """(n,) bool: the exact (float64) trace of the float32 rays of :func:`rounded_rays`
    is a pinhole (:func:`api_pinholes`, the target distance ``L`` of the float64 ray):
    the ray itself, once rounded to float32, no longer meets the surface within the slack
    of where it was aimed, whatever traces it. The rounding moves a ray aimed from 2
    diagonals off by ~3e-7 of the diagonal across; a line that close to tangent can truly
    pass the surface (or meet it only farther on). ``t`` is in units of the float32
    direction, of norm 1 within 2^-23: 3 diagonals x 2^-23, far below the slack."""
    o32, d32 = rounded_rays(o, d)
    return api_pinholes(m, o32.astype(np.float64), d32.astype(np.float64), L)


def kernel_pinholes(scene, o, d, L):
    """The same test through the renderer's float32 kernel (the walk of ``spherepatch_path``)
    in the Mitsuba ``scene`` whose one ``spherepatch`` shape is probed: the rays rounded to
    float32 (which moves them by ~1e-7 of the distance, far below the slack), the target
    distance that of the float64 ray. Returns (n,) bool."""
    geo = scene_geometry(scene, shape_class())
    D = geo.shapes[0].patch_mesh.prepared.bbox_diagonal
    o32, d32 = rounded_rays(o, d)
    res = _traced(scene, geo.ps, o32, d32)
    hit = (res.patch != INVALID).numpy()
    t = res.t.numpy().astype(np.float64)
    if not np.isfinite(t[hit]).all():
        raise FloatingPointError("non-finite t on a kernel hit")
    with np.errstate(invalid="ignore"):
        return ~hit | (t > L + PINHOLE_SLACK * D)


def near_miss_rays(m, rays, seed, offset=1e-4, on_edges=False):
    """Rays from a sphere of twice the diagonal aimed at points ``offset`` of the diagonal off
    the smooth surface (along or against its normal, at random): rays that just pass it or
    cross it nearly tangentially there, where an overly tolerant solver would see surface
    that is not there. The points are random points of random patches, or with ``on_edges``
    random points of their edges. Returns (origins (n, 3), unit directions (n, 3))."""
    rng = np.random.default_rng(seed)
    faces = rng.choice(np.flatnonzero(m.valid), rays)
    if on_edges:
        e, t = rng.integers(0, 3, rays), rng.random(rays)
        bary = np.zeros((rays, 3))
        bary[np.arange(rays), e], bary[np.arange(rays), (e + 1) % 3] = 1.0 - t, t
    else:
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
    geo = scene_geometry(scene, shape_class())
    m = geo.shapes[0].patch_mesh
    o32, d32 = rounded_rays(o, d)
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


# -- the reference: Mitsuba's own triangle meshes under the same probe ------------------------

def flat_pinhole_rays(vertices, faces, rays, seed, closed, return_boundary=False):
    """The probes of :func:`pinhole_rays` on the triangles themselves, the geometry of a
    native Mitsuba mesh: aimed at vertices, edge points and interior points of the flat
    faces (the same draw of faces and barycentrics), half of the interior ones (``closed``)
    1e-3 of the diagonal inside against the face normal, at most 0.1 x the distance to the
    face's nearest edge (every edge of a triangle mesh is a crease; see pinhole_rays).
    ``vertices`` as the renderer holds them (float32 values). Returns (origins, unit
    directions, distances to the target, |cos| against the face normal) and, with
    ``return_boundary``, the probes aimed at the open boundary, as pinhole_rays."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    P = V[F]
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    valid = area2 > 0
    rng = np.random.default_rng(seed)
    fid, bary, nv, ne, corner, e = _probe_targets(rng, valid, rays)
    D = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    normal = n[fid] / area2[fid, None]
    depth = np.zeros(rays)
    if closed:
        ni = rays - nv - ne
        inside = np.arange(rays) >= nv + ne + ni // 2
        depth[inside] = 1e-3 * D
        Q = P[fid]
        for k in range(3):
            i, j, opp = k, (k + 1) % 3, (k + 2) % 3
            height = area2[fid] / np.linalg.norm(Q[:, j] - Q[:, i], axis=1)
            depth = np.where(inside, np.minimum(depth, 0.1 * bary[:, opp] * height), depth)
        depth *= _inward_sign(V, F, valid, fid)
    target = np.einsum("ij,ijk->ik", bary, P[fid]) - depth[:, None] * normal
    o, d, L, cos = _rays_from_sphere(rng, V, D, target, normal)
    unit = np.zeros_like(n)
    unit[valid] = n[valid] / area2[valid, None]
    cos[:nv + ne] = _cone_cos(V, F, valid, unit, fid[:nv + ne], nv, corner, e, d[:nv + ne])
    if not return_boundary:
        return o, d, L, cos
    from types import SimpleNamespace

    mesh = SimpleNamespace(vertices=V, faces=F, valid=valid)
    return o, d, L, cos, _on_open_boundary(mesh, fid, nv, ne, corner, e)


def _cone_cos(V, F, valid, unit, fid, nv, corner, e, d):
    """|cos| of rays ``d`` aimed at a vertex (the first ``nv``, at corner ``corner`` of face
    ``fid``) or an edge point (the rest, edge ``e``) of a triangle mesh, against the normal
    cone there: the smallest |n . d| over the faces meeting at that vertex (by position) or
    edge, and 0 where their signs differ. A ray aimed at a convex crease that enters through
    one face and leaves through the other only touches the surface there (its rounding
    decides whether it meets it), however steep it is against either face alone."""
    pos = position_ids(V)
    c_lo = np.abs(np.einsum("ij,ij->i", unit[fid], d))
    sign = np.sign(np.einsum("ij,ij->i", unit[fid], d))
    # vertices: every valid face with a corner at the position (pairs probe x fan face)
    vf = np.repeat(np.flatnonzero(valid), 3)
    vp = pos[F[valid].ravel()]
    order = np.argsort(vp, kind="stable")
    vf, vp = vf[order], vp[order]
    start = np.searchsorted(vp, np.arange(pos.max() + 1))
    count = np.bincount(vp, minlength=pos.max() + 1)
    pv = pos[F[fid[:nv], corner]]
    cnt = count[pv]
    first = np.repeat(start[pv] - np.cumsum(cnt) + cnt, cnt) + np.arange(cnt.sum())
    probe = np.repeat(np.arange(nv), cnt)
    c = np.einsum("ij,ij->i", unit[vf[first]], d[probe]) * sign[probe]
    lo = np.full(nv, np.inf)
    np.minimum.at(lo, probe, c)
    c_lo[:nv] = lo
    # edges: the face across the edge by position, where it has one
    pf, pl, _ = position_interior_edges(V, F, valid)
    other = np.full(F.shape, -1)
    other[pf[:, 0], pl[:, 0]], other[pf[:, 1], pl[:, 1]] = pf[:, 1], pf[:, 0]
    k = np.arange(nv, len(fid))
    across = other[fid[k], e]
    has = across >= 0
    c = np.einsum("ij,ij->i", unit[across[has]], d[k[has]]) * sign[k[has]]
    c_lo[k[has]] = np.minimum(c_lo[k[has]], c)
    # c is n . d with the aimed face's sign (its own: |n . d|): all of one sign iff the
    # smallest is positive
    return np.maximum(c_lo, 0.0)


def mitsuba_mesh_scene(vertices, faces, robust=False):
    """A Mitsuba scene of one native ``Mesh`` of these triangles (positions rounded to
    float32, as any Mitsuba mesh holds them), traced by Embree; ``robust``: the scene's
    ``embree_use_robust_intersections`` (Mitsuba's default, False, builds the Embree scene
    without RTC_SCENE_FLAG_ROBUST: a traversal that is not watertight)."""
    import mitsuba as mi

    mesh = mi.Mesh("native", len(vertices), len(faces), has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    params.update()
    return mi.load_dict({"type": "scene", "embree_use_robust_intersections": bool(robust),
                         "mesh": mesh})


def mitsuba_pinholes(scene, o, d, L, D):
    """(n,) bool: Mitsuba's own float32 trace (``scene.ray_intersect_preliminary``, Embree's
    watertight traversal) of the rays of :func:`rounded_rays` misses, or hits beyond ``L``
    by more than ``PINHOLE_SLACK`` of the diagonal ``D``."""
    import mitsuba as mi

    o32, d32 = rounded_rays(o, d)
    pi = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(o32.T), mi.Vector3f(d32.T)))
    hit = pi.is_valid().numpy()
    t = pi.t.numpy().astype(np.float64)
    with np.errstate(invalid="ignore"):
        return ~hit | (t > L + PINHOLE_SLACK * D)


def flat_rounded_ray_pinholes(vertices, faces, o, d, L, D, reach=0.01):
    """(n,) bool: the exact (float64) trace of the float32 rays of :func:`rounded_rays`
    against the triangles (``vertices`` as float32 values) near the target is a pinhole:
    no crossing at 0 < t <= L + slack within ``reach`` of the diagonal of the ray's target
    (``L`` along the float64 ray). Moller-Trumbore in float64:
    it rounds at 1e-16 of the coordinates, 10^9 below the ray's float32 displacement, so the
    answer is the rounded ray's own (on an edge to 1e-16, where either face may answer).
    Crossings farther than ``reach`` before the target are not looked for: a ray Mitsuba
    saw pass there too would have to slip past a second edge. Candidates from a KD-tree of
    the centroids (no loop over rays)."""
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, np.float32).astype(np.float64)
    P = V[np.asarray(faces, np.int64)]
    c = P.mean(axis=1)
    r = np.linalg.norm(P - c[:, None], axis=2).max(axis=1)       # bounding sphere radius
    o32, d32 = rounded_rays(o, d)
    o64, d64 = o32.astype(np.float64), d32.astype(np.float64)
    L = np.asarray(L, np.float64)
    target = np.asarray(o, np.float64) + L[:, None] * np.asarray(d, np.float64)
    near = cKDTree(c).query_ball_point(target, reach * D + r.max())
    cnt = np.array([len(x) for x in near], np.int64)
    ti = np.concatenate([np.asarray(x, np.int64) for x in near]) if cnt.sum() else np.zeros(0, np.int64)
    ri = np.repeat(np.arange(len(o64)), cnt)
    keep = np.linalg.norm(c[ti] - target[ri], axis=1) <= reach * D + r[ti]
    ti, ri = ti[keep], ri[keep]
    Q, ro, rd = P[ti], o64[ri], d64[ri]
    e1, e2 = Q[:, 1] - Q[:, 0], Q[:, 2] - Q[:, 0]
    pv = np.cross(rd, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = ro - Q[:, 0]
        u = np.einsum("ij,ij->i", tv, pv) * inv
        qv = np.cross(tv, e1)
        v = np.einsum("ij,ij->i", rd, qv) * inv
        t = np.einsum("ij,ij->i", e2, qv) * inv
        ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    ok[ok] = np.linalg.norm(ro[ok] + t[ok, None] * rd[ok] - target[ri[ok]], axis=1) <= reach * D
    best = np.full(len(o64), np.inf)
    np.minimum.at(best, ri[ok], t[ok])
    return ~(best <= L + PINHOLE_SLACK * D)
