"""The prisms of the bounding shells (:mod:`sphere_patch.trace.hulls`): their table
(:class:`Hulls`), the constants of their construction, the offsets h sampled on each patch's
grid, and the pieces every kind of shell is built from (cap faces and walls, the deviation
bounds of the caps, mitred offsets, growth about the centre, chord sags).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..surface.geometry import barycentric_grid, grid_bary, grid_weights, triangle_normals, unit

#: Triangles of a prism, as indices into its 6 corners (0-2 bottom B_i, 3-5 top T_i), for the
#: two caps, wound outwards. Walls are added per edge with the outer diagonal.
_CAPS = np.array([[0, 2, 1], [3, 4, 5]])

#: Sub-prisms per patch edge (k: k^2 prisms per patch), chosen per patch among these ...
LEVELS = (1, 2, 3, 4, 6, 8, 12)
#: ... so that the shell is at most this thick relative to the sub-triangle's edge ...
THICKNESS = 0.002
#: ... unless that makes more prisms than this in all (then one per patch).
MAX_PRISMS = 1_000_000
#: Sampling steps of h per sub-triangle edge (the fine grid has k * SAMPLES steps per edge,
#: and at least MIN_STEPS).
SAMPLES = 4
MIN_STEPS = 8
#: Faces per evaluation launch when sampling the offsets.
CHUNK_FACES = 50000

#: Relative margin added on both sides of the sampled deviation range, and the absolute margin
#: as a fraction of the longest edge of the patch (so flat patches get a hull of non-zero
#: thickness).
MARGIN_REL = 0.25
MARGIN_ABS = 1e-4

#: Each prism is scaled by 1 + HULL_GROWTH about its centre, so neighbours overlap instead
#: of sharing faces and edges exactly. Embree (in Mitsuba's non-robust mode) can let a ray
#: slip between two triangles along a shared edge; a ray lying in the plane of a wall (radial
#: rays through the edges of a sphere mesh do) would otherwise slip through both caps.
HULL_GROWTH = 1e-3
#: Longest corner push of the mitred offset, in units of the offset.
MAX_MITRE = 64.0
#: ... and at a patch corner of a shell cut k x k, k > 1 (:func:`_acute_corners`): the full
#: mitre of corners of 60 degrees or more.
MAX_CORNER_MITRE = 2.0
#: The caps' offset along a guide is the gap over the cosine between guide and cap normal,
#: that cosine taken at least this large.
MIN_COS = 0.1
#: Patches with a corner normal this close to their plane (|cos| below it) get independent
#: prisms (:func:`_loose_prisms`) instead of a shared shell.
MIN_GUIDE_COS = 0.3
#: Patches with a corner normal this far from their face normal (cos below it) are hard for
#: Newton's prism starts: the walk gives a candidate on them that found nothing the seeded
#: start and the bracket (:func:`hard_patches`). thingi68254.stl's rays closed by those
#: starts were on patches at 0.49 and 0.577 (a CAD corner's averaged normal), drop.obj's on
#: its needle tip at 0.45.
LEANING_COS = 0.7
#: The hard patches' shells are checked against samples of their surface on each
#: sub-triangle's grid of this many steps (:func:`uncontained_patches`) ...
CHECK_SAMPLES = 8
#: ... and those that do not hold every sample get enclosing prisms instead
#: (:func:`_enclosing_prisms`), each bounding samples on its sub-triangle's own grid of this
#: many steps.
ENCLOSE_SAMPLES = 8
#: Point-triangle pairs per winding-number launch of :func:`uncontained_patches` (bounds
#: its memory).
CHECK_CHUNK = 2_000_000
#: An enclosing prism's chord triangle whose smallest height is below this fraction of its
#: longest edge (twice its area below this times the edge squared) is a sliver: its edges'
#: meeting points would lie far off (see :func:`_enclosing_prisms`).
MIN_CHORD_HEIGHT = 0.05


@dataclasses.dataclass(frozen=True)
class Hulls:
    """Prisms around the valid patches, ``k^2`` per patch, a patch's prisms consecutive.

    Attributes
    ----------
    vertices, faces : (V, 3) float64, (n, 3) int64
        What Embree traces: per patch the boundary of the union of its prisms (both cap
        sheets, and the walls over the patch's edges), wound outwards.
    face_prism, face_kind : (n,) int64, (n,) int8
        The prism of each of those triangles, and which of its faces it is (``prism_faces``).
    corners : (Q, 6, 3) float64
        Corners of Q prisms: bottom ``B_a`` (a = 0..2), then top ``T_a``; neighbours in a
        patch share theirs.
    prism_faces : (Q, 8, 3) int8
        Each prism as a closed polyhedron, triangles as indices into its corners, wound
        outwards: 0, 1 the caps, 2+2a and 3+2a the wall over sub-triangle edge (a, a+1).
    patch : (Q,) int64
        Face id (row of the mesh) of each prism.
    corner_bary : (Q, 3, 3) float64
        Barycentric coordinates (in the patch) of the sub-triangle's corners.
    surface_corners : (Q, 3, 3) float64
        The surface points r_s at those corners (where Newton's first guess is taken).
    wall_edge : (Q, 3) int8
        The patch edge (0..2, edge e joins corners e and e+1) under wall a, or -1 where the
        wall lies inside the patch.
    offsets : (Q, 2) float64
        ``(delta_minus, delta_plus)``: how far below and above the corners' linear
        interpolation the prism reaches, in units of s (enclosing prisms: how far below and
        above their plane their caps lie).
    diameter : (Q,) float64
        Diameter of each prism's corner set (bounds every chord through it).
    s_mean : (Q,) float64
        Mean sampled offset h of the prism's patch (Newton's start for a patch reached
        without crossing one of its prisms).
    subdivisions : (Q,) int8
        k of each prism's patch.
    loose : (Q,) bool
        The prism is a polyhedron of its own (its 8 faces traced; :func:`_loose_prisms`,
        :func:`_enclosing_prisms`), not a piece of its patch's shared shell.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_prism: np.ndarray
    face_kind: np.ndarray
    corners: np.ndarray
    prism_faces: np.ndarray
    patch: np.ndarray
    corner_bary: np.ndarray
    surface_corners: np.ndarray
    wall_edge: np.ndarray
    offsets: np.ndarray
    diameter: np.ndarray
    s_mean: np.ndarray
    subdivisions: np.ndarray
    loose: np.ndarray

    def translated(self, offset) -> "Hulls":
        """The same prisms moved by ``offset`` (3,) (every position field shifted)."""
        offset = np.asarray(offset, np.float64)
        return dataclasses.replace(self, vertices=self.vertices + offset,
                                   corners=self.corners + offset,
                                   surface_corners=self.surface_corners + offset)

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in dataclasses.fields(self))

    def prism_triangles(self, rows=slice(None)):
        """(q, 8, 3, 3): the prisms ``rows`` as closed polyhedra."""
        corners = self.corners[rows]
        return corners[np.arange(len(corners))[:, None, None], self.prism_faces[rows]]


def offset_samples(patch_mesh, steps, fids=None, chunk=CHUNK_FACES):
    """Offsets h of the patches ``fids`` (default: every valid patch) on the barycentric grid
    of ``steps`` steps: (P, G) array (grid points in :func:`barycentric_grid` order), and the
    face ids.

    Evaluated ``chunk`` faces at a time, which bounds the memory of one Dr.Jit launch (a
    million-triangle mesh would otherwise need tens of GiB at once)."""
    fids = np.flatnonzero(patch_mesh.valid) if fids is None else np.asarray(fids)
    bary = grid_bary(steps)
    G = len(bary)
    h = np.empty((len(fids), G))
    for a in range(0, len(fids), chunk):   # chunks of faces, not a loop over faces
        f = fids[a:a + chunk]
        face = np.repeat(f, G)
        b = np.tile(bary, (len(f), 1))
        r = patch_mesh.evaluate(face, b).reshape(len(f), G, 3)
        P = patch_mesh.vertices[patch_mesh.faces[f]]                 # (f, 3, 3) corners
        N = patch_mesh.normals[patch_mesh.faces[f]]
        p = np.einsum("gi,fik->fgk", bary, P)
        vg = np.einsum("gi,fik->fgk", bary, N)
        h[a:a + chunk] = (np.einsum("fgk,fgk->fg", r - p, vg) /
                          np.maximum(np.einsum("fgk,fgk->fg", vg, vg), 1e-300))
    return h, fids


def sub_triangles(k, samples):
    """The k x k sub-triangles of a patch and where the fine sampling grid meets them.

    Returns ``(corners, fine, lam)``: ``corners`` (T, 3, 3) barycentric coordinates of each
    sub-triangle's corners (counter-clockwise like the face); ``fine`` (T, M) indices, into
    the grid of ``k * samples`` steps, of the M fine points in each sub-triangle (its own
    grid of ``samples`` steps); ``lam`` (M, 3) their weights on the sub-triangle's corners."""
    S = k * samples
    ij_fine, _ = barycentric_grid(S)
    lookup = -np.ones((S + 1, S + 1), dtype=np.int64)
    lookup[ij_fine[:, 0], ij_fine[:, 1]] = np.arange(len(ij_fine))
    ij_k, tris = barycentric_grid(k)
    lam = grid_weights(samples)                                    # (M, 3) ints
    C = ij_k[tris]                                                  # (T, 3, 2) k-grid steps
    fine_ij = np.einsum("ma,tac->tmc", lam, C)                      # steps on the fine grid
    fine = lookup[fine_ij[..., 0], fine_ij[..., 1]]
    corners = np.concatenate([C, (k - C.sum(axis=2))[..., None]], axis=2) / k
    return corners, fine, lam / samples


def _mitred_offset(corners, amount):
    """Move the 6 corners of each prism so that each of its faces moves outwards by
    ``amount`` (P,) (the three face planes meeting at a corner each move by that much)."""
    B, T = corners[:, :3], corners[:, 3:]
    centre = corners.mean(axis=1)
    cap_t = unit(triangle_normals(T))
    cap_b = -unit(triangle_normals(B))
    wall = []
    for a in range(3):                          # wall over edge (a, a+1): diagonals' cross
        b = (a + 1) % 3
        w = unit(np.cross(T[:, b] - B[:, a], T[:, a] - B[:, b]))
        mid = 0.25 * (B[:, a] + B[:, b] + T[:, a] + T[:, b])
        w *= np.where(np.einsum("pk,pk->p", w, mid - centre) < 0, -1.0, 1.0)[:, None]
        wall.append(w)
    out = corners.copy()
    for c in range(6):
        a = c % 3
        # u . n_f = 1 for the three faces f at the corner (Cramer's rule)
        na, nb, nc = cap_b if c < 3 else cap_t, wall[a], wall[(a + 2) % 3]
        det = np.einsum("pk,pk->p", na, np.cross(nb, nc))
        ok = np.abs(det) > 1e-6
        u = (np.cross(nb, nc) + np.cross(nc, na) + np.cross(na, nb)) / \
            np.where(ok, det, 1.0)[:, None]
        # The mitre of an acute corner (a sliver sub-triangle) is long, 1 / sin(angle / 2):
        # allow that up to MAX_MITRE; a degenerate corner is pushed away from the centre.
        length = np.linalg.norm(u, axis=1, keepdims=True)
        u = np.where(length > MAX_MITRE, MAX_MITRE * u / np.maximum(length, 1e-300), u)
        u[~ok] = MAX_MITRE * unit(corners[~ok, c] - centre[~ok])
        out[:, c] += amount[:, None] * u
    return out


def _on_edges(bary):
    """(G, 3) bool: grid point g lies on patch edge e (corners e, e+1: no weight on e+2)."""
    return np.stack([bary[:, (e + 2) % 3] <= 0.0 for e in range(3)], axis=1)


def _prism_faces(corners, flat, face_normal):
    """(Q, 8, 3) triangles of each prism as indices into its 6 ``corners`` (Q, 6, 3), wound
    outwards: the two caps, then per sub-triangle edge (i, j) the quad B_i B_j T_j T_i split
    along its outer diagonal, the one whose midpoint lies further out across the edge (away
    from the opposite corner of the flat sub-triangle ``flat`` (Q, 3, 3), within the plane of
    ``face_normal`` (Q, 3)), so that the two triangles hold the bilinear wall."""
    walls = []
    for i in range(3):   # the three edges of every prism at once
        j, kk = (i + 1) % 3, (i + 2) % 3
        out = np.cross(flat[:, j] - flat[:, i], face_normal)
        out *= np.sign(np.einsum("pk,pk->p", out, flat[:, i] - flat[:, kk]))[:, None]
        m1 = 0.5 * (corners[:, i] + corners[:, 3 + j])         # diagonal B_i - T_j
        m2 = 0.5 * (corners[:, 3 + i] + corners[:, j])         # diagonal T_i - B_j
        use1 = np.einsum("pk,pk->p", m1 - m2, out) >= 0
        Bi, Bj, Ti, Tj = i, j, 3 + i, 3 + j
        walls += [np.where(use1[:, None], [Bi, Bj, Tj], [Bi, Bj, Ti]),
                  np.where(use1[:, None], [Bi, Tj, Ti], [Bj, Tj, Ti])]
    Q = len(corners)
    return np.concatenate([np.broadcast_to(_CAPS, (Q, 2, 3)), np.stack(walls, axis=1)],
                          axis=1).astype(np.int8)


def _wall_edges(corners_b):
    """(T, 3) int8: the patch edge (e joins corners e and e+1) under wall a (sub-edge a ->
    a+1) of each sub-triangle, where both its ends have no weight on corner e+2; else -1."""
    zero = corners_b <= 0.0                                    # (T, 3 corners, 3 weights)
    wall_edge = -np.ones((len(corners_b), 3), dtype=np.int8)
    for a in range(3):
        both = zero[:, a] & zero[:, (a + 1) % 3]
        for e in range(3):
            wall_edge[both[:, (e + 2) % 3], a] = e
    return wall_edge


def _deviations(patch_mesh, fids, h, k, samples, hard):
    """Per sub-triangle of the patches ``fids`` (offsets h on the grid of ``k * samples``
    steps): its corners' barycentrics (T, 3, 3), the patches' corners P and normals N
    (F, 3, 3), h at the sub-triangle's corners H (F, T, 3), how far h rises above and falls
    below their linear interpolation (F, T), and the margin added to both (F, T)."""
    corners_b, fine, lam = sub_triangles(k, samples)          # (T,3,3), (T,M), (M,3)
    P = patch_mesh.vertices[patch_mesh.faces[fids]]            # (F, 3, 3)
    N = patch_mesh.normals[patch_mesh.faces[fids]]
    edge = np.linalg.norm(P - np.roll(P, -1, axis=1), axis=2).max(axis=1)
    hs = h[:, fine]                                            # (F, T, M)
    corner_idx = np.argmax(lam, axis=0)                        # fine points at the corners
    H = hs[:, :, corner_idx]                                   # (F, T, 3) h at the corners
    dev = hs - np.einsum("ma,fta->ftm", lam, H)
    d_plus, d_minus = dev.max(axis=2), -dev.min(axis=2)
    # On a hard patch (``hard`` (F,) bool, :func:`hard_patches`: corner normals leaning far
    # off the face) h can leave the samples' piecewise-linear interpolant between them by
    # more than the relative margin: by less than the sag of a chord two steps long
    # (:func:`_chord_sag`) (thingi68254.stl, patch 41: a band of its surface between two
    # rows of samples lay above its shell's cap). Elsewhere the relative margin holds (the
    # containment tests), and a thicker shell only changes which starts Newton gets.
    sag = np.where(hard[:, None], _chord_sag(hs[..., None], samples), 0.0)   # (F, T)
    pad = MARGIN_REL * (d_plus + d_minus) + sag + MARGIN_ABS * edge[:, None]
    return corners_b, P, N, H, d_plus, d_minus, pad


def _acute_corners(u, weights, k):
    """The in-plane pushes ``u`` (F, G, 3) of a patch's grid points (``weights`` (G, 3), the
    integer barycentrics of :func:`grid_weights`, k > 1) with the mitre at an acute patch
    corner cut to :data:`MAX_CORNER_MITRE`, and the pushes of the corner's two neighbours on
    its edges lengthened to make up for it.

    Why: the mitre at a corner of angle alpha is 1 / sin(alpha / 2) long; at a needle's tip
    (drop.obj: 2 degrees) it moved the corner of the shell more than a sub-triangle away
    from the patch, tilting the caps of its prism off the surface (pinholes at the tip).
    The cut is safe because the curved wall over a patch edge is ruled by the edge's guide
    lines, ``W(t, s) = p(t) + s vg(t)`` with p and vg linear in t: along a sub-edge, the
    level curves of the prism (s linear in t) are parabolas in t, off their chords by
    ``4 g t (1 - t)`` at most (g the sub-triangle's gap, t in [0, 1] along the sub-edge).
    A wall pushed out by ``c g`` at the corner end (c = |cut| / |mitre| <= 1, how far the
    cut mitre still moves each wall) and ``f g`` at the other stays outside that parabola
    when the line from c g to f g lies above it: ``4 g t^2 + (f g - c g - 4 g) t + c g >= 0``
    for all t, i.e. a discriminant ``(f - c - 4)^2 <= 16 c``, ``f >= (2 - sqrt c)^2`` (1 for
    a full mitre, 4 where the corner does not move). k = 1 patches (both ends of a sub-edge
    patch corners) keep the full mitre."""
    length = np.linalg.norm(u, axis=2)                         # (F, G)
    corner = weights.max(axis=1) == k                          # (G,) the patch corners
    cut = corner[None, :] & (length > MAX_CORNER_MITRE)
    c = np.where(cut, MAX_CORNER_MITRE / np.maximum(length, 1e-300), 1.0)
    f_corner = (2.0 - np.sqrt(c)) ** 2                         # (F, G), 1 where not cut
    u = np.where(cut[..., None], u * c[..., None], u)
    factor = np.ones_like(length)
    on_edge = (weights == 0).any(axis=1)
    for a in range(3):   # corner a's neighbours on its two edges: weight k - 1 on a
        g = np.flatnonzero(corner & (weights[:, a] == k))[0]
        nb = on_edge & (weights[:, a] == k - 1)
        factor[:, nb] = np.maximum(factor[:, nb], f_corner[:, [g]])
    return u * factor[..., None]


def guide_coordinates(P, N, X, s, iterations=8):
    """Guide-field coordinates ``(b, s)`` of points X (F, G, 3) of the patches with corners
    P and normals N (F, 3, 3): ``X = p(b) + s vg(b)``, p and vg the barycentric interpolants
    of P and N, starting from ``s`` (F, G). X lies on the guide line of b exactly where it
    lies in the plane of the triangle ``P_i + s N_i``: Newton on that cubic,
    ``det(P_i + s N_i - X) = 0``, then b is X's barycentrics in that triangle. Returns b
    (F, G, 3), s (F, G) and the residual ``|p(b) + s vg(b) - X|`` (F, G). The same inversion
    in Dr.Jit, for the walk, is :func:`sphere_patch.trace.guide.guide_coordinates` (host
    arrays of whole shells here, one patch per lane there; ``tests/test_hulls.py`` checks
    both against the same points)."""
    P, N = P[:, None], N[:, None]                              # (F, 1, 3, 3)
    triple = lambda a, b, c: np.einsum("...k,...k->...", a, np.cross(b, c))
    for _ in range(iterations):
        A = P + s[..., None, None] * N - X[:, :, None]         # (F, G, 3 corners, 3)
        f = triple(A[..., 0, :], A[..., 1, :], A[..., 2, :])
        df = (triple(N[..., 0, :], A[..., 1, :], A[..., 2, :]) +
              triple(A[..., 0, :], N[..., 1, :], A[..., 2, :]) +
              triple(A[..., 0, :], A[..., 1, :], N[..., 2, :]))
        s = s - np.where(df != 0.0, f / np.where(df != 0.0, df, 1.0), 0.0)
    Q = P + s[..., None, None] * N                             # the triangle at height s
    e1, e2, w = Q[..., 0, :] - Q[..., 2, :], Q[..., 1, :] - Q[..., 2, :], X - Q[..., 2, :]
    dot = lambda a, b: np.einsum("...k,...k->...", a, b)
    a11, a12, a22, r1, r2 = dot(e1, e1), dot(e1, e2), dot(e2, e2), dot(e1, w), dot(e2, w)
    det = a11 * a22 - a12 * a12
    det = np.where(det != 0.0, det, 1.0)
    b0, b1 = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
    b = np.stack([b0, b1, 1.0 - b0 - b1], axis=-1)
    residual = np.linalg.norm(np.einsum("fgi,fgik->fgk", b, Q) - X, axis=-1)
    return b, s, residual


def _keep_caps_outside(P, N, cap, s_cap, grid_b, corners_b, tris, side):
    """The grid points ``cap`` (F, G, 3) of one cap sheet (``side`` +1 top, -1 bottom),
    each moved along its guide line until it lies on the outer side of the intended cap
    ``s = s_cap`` (F, G) of every sub-triangle at it, extended linearly over the patch.

    Why: the pushes out of the patch (the walls' mitre) and the growth about the patch's
    centre move the grid points sideways, onto the guide lines of other barycentrics b',
    keeping their height s, while the cap is meant to be at ``s_cap`` over the grid point's
    own b. Where h is steep (a guide far from the face normal: drop.obj's needle tip, its
    normal at n . N = 0.45, h rising 10 per barycentric unit) the flat cap through the moved
    points then lies inside the surface by slope x push (0.01 at the tip, where 93 % of
    the surface within 0.01 of the tip lay outside its own shell). A grid point at (b', s')
    on the right side of each adjacent sub-triangle's intended plane (in (b, s), linear
    over the sub-triangle) keeps the cap through it on the right side of that plane
    wherever b lies within the moved sub-triangle (the cap's s is the moved corners'
    affine combination, the plane's too)."""
    b, s, residual = guide_coordinates(P, N, cap, s_cap)
    F, G = s.shape
    inv = np.linalg.inv(corners_b)                             # (T, 3, 3): b = lam @ C_t
    lam = np.einsum("ftai,tij->ftaj", b[:, tris], inv)         # (F, T, 3 corners, 3)
    plane = np.einsum("ftaj,ftj->fta", lam, s_cap[:, tris])    # the plane at each corner's b'
    short = side * (plane - s[:, tris])                        # > 0: inside the plane
    need = np.zeros((G, F))
    np.maximum.at(need, tris.ravel(), short.reshape(F, -1).T)
    need = need.T
    # Only where the guide coordinates are those of the grid point moved (Newton converged,
    # and b' off the grid point's b by no more in the plane than the point moved, twice over):
    # where the guide lines nearly cross (folding guide fields, thingi68254.stl) a small
    # move maps to a far b', another root of the cubic, and the planes say nothing there.
    intended = np.einsum("gi,fik->fgk", grid_b, P) + s_cap[..., None] * \
        np.einsum("gi,fik->fgk", grid_b, N)
    moved = np.linalg.norm(cap - intended, axis=-1)
    slide = np.linalg.norm(np.einsum("fgi,fik->fgk", b - grid_b, P), axis=-1)
    scale = np.abs(cap).max(axis=(1, 2))[:, None]
    ok = (residual <= 1e-9 * scale) & (slide <= 2.0 * moved + 1e-12 * scale)
    vg = np.einsum("fgi,fik->fgk", b, N)
    return cap + np.where(ok, side * need, 0.0)[..., None] * vg


def _grown(corners):
    """Independent prisms' ``corners`` (Q, 6, 3) scaled about their centres by 1 +
    :data:`HULL_GROWTH`, and by at least a few float32 ulps of the position: Embree traces
    the prisms in float32, which far from the origin is coarser than HULL_GROWTH."""
    centre = corners.mean(axis=1, keepdims=True)
    radius = np.linalg.norm(corners - centre, axis=2).max(axis=1, keepdims=True)
    ulps = 4.0 * 2.0 ** -24 * np.abs(centre).max(axis=2)
    growth = np.maximum(HULL_GROWTH, ulps / np.maximum(radius, 1e-300))
    return centre + (1.0 + growth[:, :, None]) * (corners - centre)


def _chord_sag(pieces, samples):
    """(...,): per piece, the largest distance between a sample of ``pieces`` (..., M, c),
    each on its sub-triangle's grid of ``samples`` steps (the order of
    :func:`sub_triangles`' fine points), and the midpoint of the chord between its two
    neighbours one step away along a grid line (each of the grid's three directions).

    What it bounds: how far a smooth function leaves its piecewise-linear interpolant on
    that grid's triangles. To second order (the function quadratic over a few steps) the
    sag of a chord two steps long is four times the interpolant's error at a one-step
    edge's midpoint, and the error inside a grid triangle is at most 4/3 of the largest at
    its edges' midpoints: the sag covers it three times over. Per piece, so that a piece
    where the surface tears (a jump: the sag does not shrink with the step) widens only
    its own prism."""
    a, mid, c = _chord_triples(samples).T
    d = np.linalg.norm(pieces[..., mid, :] - 0.5 * (pieces[..., a, :] + pieces[..., c, :]), axis=-1)
    return d.max(axis=-1) if d.shape[-1] else np.zeros(d.shape[:-1])


def _chord_triples(samples):
    """(n, 3): the (end, midpoint, end) index triples of a sub-triangle's grid of ``samples``
    steps (:func:`~sphere_patch.surface.geometry.barycentric_grid` order), two steps along a grid
    line in each of the three directions."""
    ij, _ = barycentric_grid(samples)
    index = -np.ones((samples + 3, samples + 3), dtype=np.int64)
    index[ij[:, 0], ij[:, 1]] = np.arange(len(ij))
    out = []
    for di, dj in ((1, 0), (0, 1), (1, -1)):
        i, j = ij[:, 0], ij[:, 1]
        ok = (j + 2 * dj >= 0)
        mid = np.where(ok, index[i + di, np.maximum(j + dj, 0)], -1)
        far = np.where(ok, index[i + 2 * di, np.maximum(j + 2 * dj, 0)], -1)
        keep = (mid >= 0) & (far >= 0)
        out.append(np.stack([np.arange(len(ij))[keep], mid[keep], far[keep]], axis=1))
    return np.concatenate(out)
