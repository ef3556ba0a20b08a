"""Bounding prisms of the patches: the candidates that Embree traces (NumPy, once per mesh).

In guide-field coordinates a point is ``X(b, s) = p(b) + s vg(b)`` (``docs/method.md``,
section 4), and a patch is the graph ``s = h(b)`` over its triangle. Each patch is cut into ``k x k``
sub-triangles (the barycentric grid of :func:`~sphere_patch.surface.geometry.barycentric_grid`),
and each sub-triangle gets a thin prism around its piece of the surface:

* its corners lie on the guide lines of the grid points, at ``s = h(b_v) - delta_minus_v``
  (bottom) and ``s = h(b_v) + delta_plus_v`` (top), where delta bounds how far h leaves its
  linear interpolation over every sub-triangle at that grid point (sampled on a finer grid,
  plus a margin): the caps are tilted like the surface and the shell is thin, second order
  in the sub-triangle's size. Neighbouring prisms of a patch share their corners, so the cap
  sheets meet without gaps;
* what the flat caps and bilinear walls miss of the curved level sets is second order, at
  most ``|dh| |d vg| / 3`` over a sub-triangle (dh and d vg the spreads of h and vg over its
  corners): the caps move out by that much along the guides, and the grid points on the
  patch's edges move out of the patch (a mitre at its corners); then each patch's shell
  grows by :data:`HULL_GROWTH`, so that the shells of neighbouring patches overlap instead
  of sharing faces.

Embree traces, per patch, the boundary of the union of its prisms: the two cap sheets and the
walls over the patch's edges (each a skew quad on two guide lines, split along its outer
diagonal). A crossing of that shell names the prism whose face it is; walls between prisms of
one patch are inside the shell and are never crossed. Each prism on its own is the closed
polyhedron of its caps and three walls (:meth:`Hulls.prism_triangles`), for the walk analysis
(:mod:`sphere_patch.trace.sheets`). The containment of the surface is checked by tests (winding
numbers of dense surface samples).

The bounds above assume that the guide lines do not cross over the patch. Where they can
(folding and twisted patches) the prisms are checked against samples of the surface
(:func:`uncontained_patches`), and a patch whose prisms miss one gets *enclosing prisms*
instead (:func:`_enclosing_prisms`): per sub-triangle a right prism over the plane of its
piece, bounding the piece's samples plus the largest chord sag between them.

``k = 1`` is one prism per patch; finer shells cost Embree more triangles (2k^2 + 6k per
patch) but make rays that cross a shell without meeting its patch rare, and give Newton a
start next to the root.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..cache import cached_dataclass
from ..surface.geometry import (barycentric_grid, grid_bary, grid_weights, triangle_normals, unit,
                                winding_numbers)
from .prisms import (CHECK_CHUNK, CHECK_SAMPLES, ENCLOSE_SAMPLES, HULL_GROWTH, Hulls, LEANING_COS,
                     LEVELS, MARGIN_ABS, MAX_MITRE, MAX_PRISMS, MIN_CHORD_HEIGHT, MIN_COS,
                     MIN_GUIDE_COS, MIN_STEPS, SAMPLES, THICKNESS, _acute_corners, _chord_sag,
                     _deviations, _grown, _keep_caps_outside, _mitred_offset, _on_edges,
                     _prism_faces, _wall_edges, offset_samples, sub_triangles)
from .sheets import folding_patches

def choose_subdivisions(h, edge):
    """k per patch: the least of :data:`LEVELS` whose shell is thinner than
    :data:`THICKNESS` times the sub-triangle's edge. The shell's thickness falls like 1/k^2
    (second order), its triangle count grows like k^2; the relative thickness of the single
    prism, ``range(h) / edge``, tells how curved the patch is."""
    rel = np.ptp(h, axis=1) / np.maximum(edge, 1e-300)
    levels = np.asarray(LEVELS)
    ok = rel[:, None] / levels[None, :] ** 2 <= THICKNESS
    return np.where(ok.any(axis=1), levels[np.argmax(ok, axis=1)], levels[-1])


def build_hulls(patch_mesh, subdivisions=None, samples=SAMPLES, enclose=True) -> Hulls:
    """Bounding prisms of all valid patches of a :class:`~sphere_patch.PatchMesh`:
    ``k^2`` per patch, k chosen per patch by :func:`choose_subdivisions` or, if
    ``subdivisions`` is given, that k for all. With ``enclose`` (the default) the folding
    and twisted patches whose guide-field prisms miss a sample of their surface get
    enclosing prisms instead (:func:`_enclosing_prisms`); without, they keep them (for
    comparisons). Kept in :mod:`sphere_patch.cache`."""
    # (the choice's module settings too: a benchmark may set them at run time, which the
    # cache's hash of the source would not see)
    choice = [LEVELS, THICKNESS, MAX_PRISMS] if subdivisions is None else []
    return cached_dataclass(Hulls, "hulls", [patch_mesh.cache_key(), subdivisions, samples,
                                             bool(enclose), *choice],
                            lambda: _build_hulls(patch_mesh, subdivisions, samples, enclose))


def corner_cos(patch_mesh):
    """(F, 3): cos of the angle between each corner normal and its face's normal."""
    P = patch_mesh.vertices[patch_mesh.faces]
    N = patch_mesh.normals[patch_mesh.faces]
    return np.einsum("fik,fk->fi", unit(N), unit(triangle_normals(P)))


def twisted_patches(patch_mesh):
    """(F,) bool: the patches with a corner normal within :data:`MIN_GUIDE_COS` of their
    plane, which get independent prisms (:func:`_loose_prisms`); the walk starts Newton in
    each of their prisms from that prism's own piece too (:func:`sphere_patch.trace.intersect.trace`)."""
    return (np.abs(corner_cos(patch_mesh)).min(axis=1) < MIN_GUIDE_COS) & patch_mesh.valid


def hard_patches(patch_mesh, folds):
    """(F,) bool: the patches on which the walk looks for a root beyond Newton's starts from
    the prism (:func:`sphere_patch.trace.intersect.trace`: the seeded start and the bracket, where
    those found nothing): the folding ones (``folds``, :func:`sphere_patch.trace.sheets.folding_patches`),
    the twisted ones, and those with a corner normal further than :data:`LEANING_COS` from
    the face normal. There the surface packs much of the parameter triangle into little
    space near that corner, or its guide line through the root is tangent to its sphere, and
    the prism's affine map can send Newton far from a root whose basin is small; elsewhere
    those two starts cost every candidate that found nothing and closed no steep ray (the
    seeded start still runs for rays oblique to the prism there)."""
    return (folds | twisted_patches(patch_mesh) |
            (corner_cos(patch_mesh).min(axis=1) < LEANING_COS)) & patch_mesh.valid


def _build_hulls(patch_mesh, subdivisions, samples, enclose=True) -> Hulls:
    h, fids = offset_samples(patch_mesh, MIN_STEPS)
    P = patch_mesh.vertices[patch_mesh.faces[fids]]
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    ks = (np.full(len(fids), int(subdivisions)) if subdivisions is not None
          else choose_subdivisions(h, edge))
    if subdivisions is None and np.sum(ks ** 2) > MAX_PRISMS:
        ks[:] = 1   # a dense mesh: its patches are small, one prism each is a thin shell
    twisted_all = twisted_patches(patch_mesh)                  # (F,) bool
    twisted = twisted_all[fids]

    folds = folding_patches(patch_mesh)
    hard = hard_patches(patch_mesh, folds)
    parts = []
    for k in np.unique(ks):   # a few levels, each vectorized over its patches
        for build, sel in ((_shell, (ks == k) & ~twisted), (_loose_prisms, (ks == k) & twisted)):
            if not sel.any():
                continue
            m = max(int(samples), -(-MIN_STEPS // k))
            hk = h[sel] if k * m == MIN_STEPS else offset_samples(patch_mesh, k * m, fids[sel])[0]
            parts.append(build(patch_mesh, fids[sel], hk, int(k), m, hard[fids[sel]]))
    if not parts:   # no valid patch: an empty set of prisms
        parts.append(_shell(patch_mesh, fids, h, 1, MIN_STEPS, hard[fids]))
    hulls = _joined(parts)
    # The guide-field shells' bounds (flat faces against curved level sets, second order)
    # assume that the guide lines do not cross over the patch; on a folding or twisted patch
    # they can, and the shell can miss pieces of it (thingi68254.stl's folding patches:
    # pinholes through the pieces missed). Those patches are checked, and the ones
    # whose shell misses a sample get prisms built from their surface samples instead.
    at_risk = (folds | twisted_all) & patch_mesh.valid
    leaky = uncontained_patches(patch_mesh, hulls, np.flatnonzero(at_risk & enclose))
    if len(leaky):
        k_of = _levels(hulls, patch_mesh.face_count)
        parts = [_subset(hulls, ~np.isin(hulls.patch, leaky))]
        parts += [_enclosing_prisms(patch_mesh, leaky[k_of[leaky] == k], int(k))
                  for k in np.unique(k_of[leaky])]
        hulls = _joined(parts)
    return hulls


def _levels(hulls, face_count):
    """(face_count,) int64: k of each patch's prisms (0 for patches without)."""
    k_of = np.zeros(face_count, dtype=np.int64)
    k_of[hulls.patch] = hulls.subdivisions
    return k_of


def _joined(parts) -> Hulls:
    """One :class:`Hulls` of the prisms of ``parts`` (each holding whole patches)."""
    offset = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    first = np.cumsum([0] + [len(p.patch) for p in parts[:-1]])
    cat = lambda name: np.concatenate([getattr(p, name) for p in parts])
    return Hulls(vertices=cat("vertices"),
                 faces=np.concatenate([p.faces + o for p, o in zip(parts, offset)]),
                 face_prism=np.concatenate([p.face_prism + q for p, q in zip(parts, first)]),
                 face_kind=cat("face_kind"), corners=cat("corners"),
                 prism_faces=cat("prism_faces"),
                 patch=cat("patch"), corner_bary=cat("corner_bary"),
                 surface_corners=cat("surface_corners"), wall_edge=cat("wall_edge"),
                 offsets=cat("offsets"), diameter=cat("diameter"), s_mean=cat("s_mean"),
                 subdivisions=cat("subdivisions"), loose=cat("loose"))


def _subset(hulls, keep) -> Hulls:
    """The prisms ``keep`` (Q,) bool of ``hulls`` (whole patches), their triangles and the
    vertices those use."""
    new_prism = np.cumsum(keep) - 1
    tri = keep[hulls.face_prism]
    used, faces = np.unique(hulls.faces[tri], return_inverse=True)
    per_prism = {f.name: getattr(hulls, f.name)[keep] for f in dataclasses.fields(hulls)
                 if f.name not in ("vertices", "faces", "face_prism", "face_kind")}
    return Hulls(vertices=hulls.vertices[used], faces=faces.reshape(-1, 3).astype(np.int64),
                 face_prism=new_prism[hulls.face_prism[tri]], face_kind=hulls.face_kind[tri],
                 **per_prism)


def uncontained_patches(patch_mesh, hulls, fids):
    """The patches among ``fids`` whose traced triangles in ``hulls`` (their shell, or their
    own prisms) do not hold every sample of their surface: per sub-triangle its own grid of
    :data:`CHECK_SAMPLES` steps, drawn in by 1e-4 of it towards its centre (so that each
    sample has one sub-triangle). A sample is held when its winding number, first in the
    prism over its own sub-triangle (8 triangles), else in the patch's whole traced set, is
    at least 1 - 1e-6 (far above the rounding of a sum of a few hundred solid angles,
    ~1e-13, and far below the 1/2 of a point on a face). Vectorized over patches of the
    same level, then over the few samples left."""
    fids = np.asarray(fids, dtype=np.int64)
    if not len(fids):
        return fids
    first = np.zeros(patch_mesh.face_count, dtype=np.int64)
    ids, start = np.unique(hulls.patch, return_index=True)    # a patch's prisms are consecutive
    first[ids] = start
    k_of = _levels(hulls, patch_mesh.face_count)
    left_face, left_point = [], []
    for k in np.unique(k_of[fids]):
        sel = fids[k_of[fids] == k]
        corners_b, _, lam = sub_triangles(int(k), CHECK_SAMPLES)
        lam = (1.0 - 1e-4) * lam + 1e-4 / 3.0
        b = np.einsum("ma,tai->tmi", lam, corners_b).reshape(-1, 3)     # (T M, 3)
        t = np.repeat(np.arange(len(corners_b)), len(lam))
        per = max(1, CHECK_CHUNK // (8 * len(b)))
        for a in range(0, len(sel), per):      # chunks of patches: bounded memory
            rows = sel[a:a + per]
            face = np.repeat(rows, len(b))
            pts = patch_mesh.evaluate(face, np.tile(b, (len(rows), 1)))
            own = (first[rows][:, None] + t[None, :]).ravel()
            w = winding_numbers(pts, hulls.prism_triangles(own))
            out = w < 1.0 - 1e-6
            left_face.append(face[out])
            left_point.append(pts[out])
    face = np.concatenate(left_face)
    pts = np.concatenate(left_point)
    if not len(face):
        return face
    # the samples outside their own prism, in the patch's whole traced set
    tri_patch = hulls.patch[hulls.face_prism]
    order = np.argsort(tri_patch, kind="stable")
    start = np.searchsorted(tri_patch[order], face)
    count = np.searchsorted(tri_patch[order], face, side="right") - start
    tri = hulls.vertices[hulls.faces]
    bad = np.zeros(len(face), dtype=bool)
    for n in np.unique(count):
        rows = np.flatnonzero(count == n)
        for a in range(0, len(rows), max(1, CHECK_CHUNK // n)):
            r = rows[a:a + max(1, CHECK_CHUNK // n)]
            shell = tri[order[start[r, None] + np.arange(n)]]                # (r, n, 3, 3)
            bad[r] = winding_numbers(pts[r], shell) < 1.0 - 1e-6
    return np.unique(face[bad])


def _shell(patch_mesh, fids, h, k, samples, hard) -> Hulls:
    """The k^2 prisms of each patch ``fids``, from its offsets h on the grid of
    ``k * samples`` steps."""
    corners_b, P, N, H, d_plus, d_minus, pad = _deviations(patch_mesh, fids, h, k, samples, hard)
    ij, tris = barycentric_grid(k)                             # (G, 2), (T, 3): the same grid
    grid_b = grid_bary(k)                                      # (G, 3)
    G, T, F = len(ij), len(tris), len(fids)

    def at_vertices(per_triangle):
        """(F, T, 3) or (F, T) values -> (F, G): the largest over the sub-triangles at each
        grid point (a corner value taken at least that far out holds every sub-triangle)."""
        v = np.broadcast_to(per_triangle[..., None] if per_triangle.ndim == 2 else per_triangle,
                            (F, T, 3)).reshape(F, 3 * T)
        out = np.full((G, F), -np.inf)
        np.maximum.at(out, tris.ravel(), v.T)
        return out.T

    h_v = np.empty((F, G))
    h_v[:, tris] = H
    up, down = at_vertices(d_plus + pad), at_vertices(d_minus + pad)
    p_v = np.einsum("gi,fik->fgk", grid_b, P)
    vg_v = np.einsum("gi,fik->fgk", grid_b, N)
    surf_v = p_v + h_v[..., None] * vg_v

    # Second-order gap between the flat faces and the curved level sets and walls, per
    # sub-triangle; taken as extra offset along the guides (the caps' normal component of
    # each guide), and as a push out of the patch for the points on its edges (the walls).
    vg_t = vg_v[:, tris]                                       # (F, T, 3, 3)
    spread = np.linalg.norm(vg_t[:, :, :, None] - vg_t[:, :, None, :], axis=-1).max(axis=(2, 3))
    gap = np.ptp(H, axis=2) * spread / 3.0                     # (F, T)
    length = np.maximum(np.linalg.norm(vg_t, axis=-1), 1e-300)  # (F, T, 3)

    def cap_offset(points):
        c = points[:, tris]
        n = unit(triangle_normals(c))
        cos = np.abs(np.einsum("ftk,ftak->fta", n, vg_t)) / length
        return at_vertices(gap[..., None] / (length * np.maximum(cos, MIN_COS)))

    s_top = h_v + up + cap_offset(surf_v + up[..., None] * vg_v)     # (F, G) the caps' s
    s_bottom = h_v - down - cap_offset(surf_v - down[..., None] * vg_v)
    top = p_v + s_top[..., None] * vg_v
    bottom = p_v + s_bottom[..., None] * vg_v
    fn = unit(triangle_normals(P))
    out = []
    for e in range(3):   # in-plane unit normal of edge e, pointing out of the patch
        o = unit(np.cross(P[:, (e + 1) % 3] - P[:, e], fn))
        o *= np.sign(np.einsum("fk,fk->f", o, P[:, e] - P[:, (e + 2) % 3]))[:, None]
        out.append(o)
    on = _on_edges(grid_b)                                     # (G, 3)
    S = np.einsum("ge,efk->fgk", on.astype(float), np.stack(out))
    # at a patch corner (two edges) the mitre: u . out_e = 1 for both, u = 2 S / |S|^2
    S2 = np.einsum("fgk,fgk->fg", S, S)
    two = on.sum(axis=1) == 2
    u = np.where(two[None, :, None], 2.0 * S / np.maximum(S2, 1e-300)[..., None], S)
    ulen = np.linalg.norm(u, axis=2, keepdims=True)
    u = np.where(ulen > MAX_MITRE, MAX_MITRE * u / np.maximum(ulen, 1e-300), u)
    push = at_vertices(gap)[..., None] * (u if k == 1 else _acute_corners(u, grid_weights(k), k))
    top, bottom = top + push, bottom + push

    # Grow about each patch's centre by HULL_GROWTH, and by at least a few float32 ulps of
    # the position: Embree traces the shell in float32, which far from the origin is
    # coarser than HULL_GROWTH.
    both = np.concatenate([bottom, top], axis=1)               # (F, 2G, 3)
    centre = both.mean(axis=1, keepdims=True)
    radius = np.linalg.norm(both - centre, axis=2).max(axis=1)[:, None, None]
    ulps = 4.0 * 2.0 ** -24 * np.abs(centre).max(axis=2, keepdims=True)
    growth = np.maximum(HULL_GROWTH, ulps / np.maximum(radius, 1e-300))
    both = centre + (1.0 + growth) * (both - centre)
    bottom, top = both[:, :G], both[:, G:]
    bottom = _keep_caps_outside(P, N, bottom, s_bottom, grid_b, corners_b, tris, -1.0)
    top = _keep_caps_outside(P, N, top, s_top, grid_b, corners_b, tris, 1.0)
    both = np.concatenate([bottom, top], axis=1)
    corners = np.concatenate([bottom[:, tris], top[:, tris]], axis=2)   # (F, T, 6, 3)

    # each prism as a closed polyhedron (convex where its wall quads are nearly planar)
    pf = np.einsum("tai,fik->ftak", corners_b, P).reshape(-1, 3, 3)   # flat sub-corners
    cq = corners.reshape(-1, 6, 3)
    Q = F * T
    prism_faces = _prism_faces(cq, pf, np.repeat(fn, T, axis=0))       # (Q, 8, 3)
    diameter = np.max(np.linalg.norm(cq[:, :, None] - cq[:, None, :], axis=-1), axis=(1, 2))
    wall_edge = _wall_edges(corners_b)

    # What Embree traces: per patch the boundary of the union of its prisms, the two cap
    # sheets (sub-triangles sharing grid points, so they meet without gaps) and the walls
    # over the patch's edges; walls between prisms of a patch are inside it.
    fr = np.arange(F)
    local_to_grid = np.concatenate([tris, tris + G], axis=1)           # (T, 6)
    tri_local, tri_prism, tri_kind = [], [], []
    for kind in range(8):
        rows = np.arange(T) if kind < 2 else np.flatnonzero(wall_edge[:, (kind - 2) // 2] >= 0)
        loc = prism_faces.reshape(F, T, 8, 3)[:, rows, kind]           # (F, R, 3) local corners
        tri_local.append(np.take_along_axis(np.broadcast_to(local_to_grid[rows], (F, len(rows), 6)),
                                            loc.astype(np.int64), axis=2) + (2 * G * fr)[:, None, None])
        tri_prism.append(fr[:, None] * T + rows[None, :])
        tri_kind.append(np.full((F, len(rows)), kind, dtype=np.int8))
    faces = np.concatenate([t.reshape(-1, 3) for t in tri_local])
    return Hulls(vertices=both.reshape(-1, 3), faces=faces.astype(np.int64),
                 face_prism=np.concatenate([t.ravel() for t in tri_prism]).astype(np.int64),
                 face_kind=np.concatenate([t.ravel() for t in tri_kind]),
                 corners=cq, prism_faces=prism_faces,
                 patch=np.repeat(fids, T),
                 corner_bary=np.broadcast_to(corners_b, (F, T, 3, 3)).reshape(-1, 3, 3).copy(),
                 surface_corners=surf_v[:, tris].reshape(-1, 3, 3),
                 wall_edge=np.tile(wall_edge, (F, 1)),
                 offsets=np.stack([down[:, tris].mean(axis=2).reshape(-1),
                                   up[:, tris].mean(axis=2).reshape(-1)], axis=1),
                 diameter=diameter, s_mean=np.repeat(h.mean(axis=1), T),
                 subdivisions=np.full(Q, k, dtype=np.int8), loose=np.zeros(Q, dtype=bool))


def _loose_prisms(patch_mesh, fids, h, k, samples, hard) -> Hulls:
    """Independent prisms (each with its own corners and all 8 faces traced) for the patches
    ``fids`` whose guides lie nearly in their plane (see :data:`MIN_GUIDE_COS`): each prism
    is offset on its own (a mitre at each corner), which holds such twisted pieces where the
    shared cap sheets of :func:`_shell` may not."""
    corners_b, P, N, H, d_plus, d_minus, pad = _deviations(patch_mesh, fids, h, k, samples, hard)
    T = len(corners_b)
    lo, hi = -(d_minus + pad), d_plus + pad                    # (F, T)

    pf = np.einsum("tai,fik->ftak", corners_b, P)              # flat sub-corners (F,T,3,3)
    vg = np.einsum("tai,fik->ftak", corners_b, N)              # guide vectors there
    surf = pf + H[..., None] * vg                              # surface at the sub-corners
    bottom = surf + lo[..., None, None] * vg
    top = surf + hi[..., None, None] * vg
    corners = np.concatenate([bottom, top], axis=2).reshape(-1, 6, 3)   # (Q, 6, 3)

    # second-order gap between flat faces and the curved level sets / walls
    spread = lambda x: np.linalg.norm(x[:, :, :, None] - x[:, :, None, :], axis=-1).max(axis=(2, 3))
    dh = np.abs(H[:, :, :, None] - H[:, :, None, :]).max(axis=(2, 3))
    gap = (dh * spread(vg) / 3.0).reshape(-1)
    corners = _grown(_mitred_offset(corners, gap))

    Q = len(corners)
    local = _prism_faces(corners, pf.reshape(-1, 3, 3),
                         np.repeat(triangle_normals(P), T, axis=0))
    faces = (local + 6 * np.arange(Q)[:, None, None]).reshape(-1, 3)
    diameter = np.max(np.linalg.norm(corners[:, :, None] - corners[:, None, :], axis=-1), axis=(1, 2))
    wall_edge = _wall_edges(corners_b)
    return Hulls(vertices=corners.reshape(-1, 3), faces=faces.astype(np.int64),
                 face_prism=np.repeat(np.arange(Q), 8), face_kind=np.tile(np.arange(8, dtype=np.int8), Q),
                 corners=corners, prism_faces=local,
                 patch=np.repeat(fids, T),
                 corner_bary=np.broadcast_to(corners_b, (len(fids), T, 3, 3)).reshape(-1, 3, 3).copy(),
                 surface_corners=surf.reshape(-1, 3, 3),
                 wall_edge=np.tile(wall_edge, (len(fids), 1)),
                 offsets=np.stack([-lo.reshape(-1), hi.reshape(-1)], axis=1),
                 diameter=diameter, s_mean=np.repeat(h.mean(axis=1), T),
                 subdivisions=np.full(Q, k, dtype=np.int8), loose=np.ones(Q, dtype=bool))


def _enclosing_prisms(patch_mesh, fids, k) -> Hulls:
    """Independent prisms for the patches ``fids`` cut k x k, built from samples of the
    surface rather than from the guide field (for patches whose guide-field shell misses
    pieces of them, :func:`uncontained_patches`).

    Over each sub-triangle, a right prism on the plane of its piece's chord triangle (the
    surface points at its corners): its cross-section that triangle with each edge moved
    out past every sample of the piece (projected onto the plane), its caps below the
    lowest and above the highest sample, all moved out by a margin. Where the chord
    triangle is a sliver (smallest height below :data:`MIN_CHORD_HEIGHT` of its longest
    edge: a needle patch, or a piece folded onto a line) the plane is the patch's and the
    cross-section an equilateral triangle around the projected samples. The samples lie on
    the sub-triangle's grid of :data:`ENCLOSE_SAMPLES` steps; between them the surface
    leaves their piecewise-linear interpolant (which the convex prism holds) by less than
    the largest chord sag of the piece (:func:`_chord_sag`), the margin, plus
    :data:`MARGIN_ABS` of its edge."""
    S = k * ENCLOSE_SAMPLES
    corners_b, fine, lam = sub_triangles(k, ENCLOSE_SAMPLES)  # (T, 3, 3), (T, M), (M, 3)
    bary = grid_bary(S)
    F, T, G = len(fids), len(corners_b), len(bary)
    P = patch_mesh.vertices[patch_mesh.faces[fids]]            # (F, 3, 3)
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    pts = patch_mesh.evaluate(np.repeat(fids, G), np.tile(bary, (F, 1))).reshape(F, G, 3)
    margin = _chord_sag(pts[:, fine], ENCLOSE_SAMPLES) + MARGIN_ABS * edge[:, None]   # (F, T)
    chord = pts[:, fine[:, np.argmax(lam, axis=0)]]           # (F, T, 3, 3) at the sub-corners
    piece = pts[:, fine]                                       # (F, T, M, 3)

    # the plane: the chord triangle's, or the patch's where that is a sliver
    area2 = np.linalg.norm(triangle_normals(chord), axis=-1)
    longest = np.linalg.norm(chord - np.roll(chord, -1, axis=2), axis=-1).max(axis=-1)
    fat = area2 >= MIN_CHORD_HEIGHT * np.maximum(longest, 1e-300) ** 2
    fn = np.broadcast_to(unit(triangle_normals(P))[:, None], (F, T, 3))
    nrm = np.where(fat[..., None], unit(triangle_normals(chord)), fn)
    eu = unit(np.cross(nrm, np.where(np.abs(nrm[..., :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])))
    frame = np.stack([eu, np.cross(nrm, eu)], axis=-2)         # (F, T, 2, 3), right-handed with nrm
    origin = chord[:, :, 0]
    xy = np.einsum("ftmk,ftck->ftmc", piece - origin[:, :, None], frame)
    z = np.einsum("ftmk,ftk->ftm", piece - origin[:, :, None], nrm)
    tri2 = np.einsum("ftak,ftck->ftac", chord - origin[:, :, None], frame)   # (F, T, 3, 2)

    # fat: the chord triangle's edges moved out past the samples, corners where they meet
    normal2, push = [], []
    for a in range(3):   # edge a -> a+1: outward unit normal (counter-clockwise triangle)
        e = tri2[:, :, (a + 1) % 3] - tri2[:, :, a]
        n = unit(np.stack([e[..., 1], -e[..., 0], np.zeros_like(e[..., 0])], axis=-1))[..., :2]
        beyond = np.einsum("ftmc,ftc->ftm", xy - tri2[:, :, a, None], n).max(axis=2)
        normal2.append(n)
        push.append(np.maximum(beyond, 0.0) + margin)
    corner2 = []
    for a in range(3):   # corner a: where the moved edges a - 1 and a meet
        n1, n2 = normal2[(a + 2) % 3], normal2[a]
        r1 = np.einsum("ftc,ftc->ft", n1, tri2[:, :, a]) + push[(a + 2) % 3]
        r2 = np.einsum("ftc,ftc->ft", n2, tri2[:, :, a]) + push[a]
        det = n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]
        det = np.where(fat, det, 1.0)
        corner2.append(np.stack([(r1 * n2[..., 1] - r2 * n1[..., 1]) / det,
                                 (n1[..., 0] * r2 - n2[..., 0] * r1) / det], axis=-1))
    corner2 = np.stack(corner2, axis=2)                        # (F, T, 3, 2)
    # sliver: an equilateral triangle (counter-clockwise) around the samples' bounding circle
    centre = 0.5 * (xy.min(axis=2) + xy.max(axis=2))           # (F, T, 2)
    radius = np.linalg.norm(xy - centre[:, :, None], axis=-1).max(axis=2) + margin
    angle = 2.0 * np.pi * np.arange(3) / 3.0
    around = centre[:, :, None] + 2.0 * radius[..., None, None] * np.stack(
        [np.cos(angle), np.sin(angle)], axis=-1)
    corner2 = np.where(fat[..., None, None], corner2, around)

    lo = z.min(axis=2) - margin                                # (F, T)
    hi = z.max(axis=2) + margin
    base = origin[:, :, None] + np.einsum("ftac,ftck->ftak", corner2, frame)
    corners = np.concatenate([base + lo[..., None, None] * nrm[:, :, None],
                              base + hi[..., None, None] * nrm[:, :, None]], axis=2)
    corners = _grown(corners.reshape(-1, 6, 3))                # (Q, 6, 3)

    Q = len(corners)
    # the walls' diagonals as for a cross-section over the chord triangle (any split of
    # these planar walls holds the prism)
    local = _prism_faces(corners, base.reshape(-1, 3, 3), nrm.reshape(-1, 3))
    faces = (local + 6 * np.arange(Q)[:, None, None]).reshape(-1, 3)
    diameter = np.max(np.linalg.norm(corners[:, :, None] - corners[:, None, :], axis=-1), axis=(1, 2))
    h, _ = offset_samples(patch_mesh, MIN_STEPS, fids)
    return Hulls(vertices=corners.reshape(-1, 3), faces=faces.astype(np.int64),
                 face_prism=np.repeat(np.arange(Q), 8), face_kind=np.tile(np.arange(8, dtype=np.int8), Q),
                 corners=corners, prism_faces=local,
                 patch=np.repeat(fids, T),
                 corner_bary=np.broadcast_to(corners_b, (F, T, 3, 3)).reshape(-1, 3, 3).copy(),
                 surface_corners=chord.reshape(-1, 3, 3),
                 wall_edge=np.tile(_wall_edges(corners_b), (F, 1)),
                 offsets=np.stack([-lo.reshape(-1), hi.reshape(-1)], axis=1),
                 diameter=diameter, s_mean=np.repeat(h.mean(axis=1), T),
                 subdivisions=np.full(Q, k, dtype=np.int8), loose=np.ones(Q, dtype=bool))
