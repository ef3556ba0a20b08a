"""Sharp edges: crease splitting, sharp-edge flags, and straight common boundaries.

Why: on edge (i, j) the paper's surface point depends only on p_i, p_j, n_i, n_j. Where the two
faces of an edge see *different* normals at one of its ends (a crease whose corners were given
their own normals, the apex of a cone, two meshes that touch), the two patches build two
different edge curves: a crack. Here such an edge is made *sharp*: both patches use the straight
edge itself as their common boundary curve, which needs nothing but the two end points, so they
meet exactly.

How (``SharpTable`` / ``SharpPatch``, a wrapper around any construction of
:data:`sphere_patch.surface.paper.CONSTRUCTIONS`): write the base patch as ``r = p(b) + h(b) vg(b)``.
For a sharp edge e with corners i, j and opposite corner k, let ``rho = b_i + b_j = 1 - b_k`` and
``b*_e = (b_i, b_j) / rho`` (the point of the edge "below" b, seen from corner k). Then

    h'(b) = h(b) - sum over sharp edges e of  rho_e^2 h(b*_e)

On a sharp edge, b* = b and rho = 1, so h' = 0: the straight edge. On either other edge of the
face, b* is a corner, where h = 0, so h' = h: the paper's curve is untouched there, and still
matches the neighbour. rho^2 makes the correction vanish with its gradient at corner k, so
corner k keeps its point and normal. The guide field vg is unchanged (the bounding prisms and
the intersection kernel work as before: they only call ``patch.jet`` and read ``p``/``n``). At
the two ends of a sharp edge the surface normal is no longer the vertex normal (a straight edge
can only be tangent to the surface where the normal is perpendicular to it). Faces with no
sharp edge are exactly the base construction. Cost: one extra base evaluation per sharp-edge
slot (a mesh with any sharp edge evaluates 4 base jets per point).

Everything here is NumPy (crease splitting, flags) or Dr.Jit generic over the array type.
"""

from __future__ import annotations

import dataclasses

import numpy as np


from ..surface.geometry import corner_angles, unit_face_normals
from ..surface.paper import PackedRows
from .topology import face_edges, position_ids, position_interior_edges


# --------------------------------------------------------------------------------------
# Sharp-edge flags (NumPy)


def sharp_edges(vertices, faces, valid=None, boundaries=False):
    """(F, 3) bool: edge e (corners e, e+1) of face f is *sharp*.

    An edge is sharp when the faces that meet at its two positions do not all use the same two
    vertices (so the same normals) there: split corners of a crease, a cone apex, meshes that
    touch. With ``boundaries``, edges used by one face only are sharp too."""
    sharp = np.zeros(faces.shape, bool)
    face, local, a, b = face_edges(faces, valid)
    if len(face) == 0:
        return sharp
    pos = position_ids(vertices)
    pa, pb = pos[a], pos[b]
    swap = pa > pb
    key = np.stack([np.where(swap, pb, pa), np.where(swap, pa, pb)], axis=1)
    va, vb = np.where(swap, b, a), np.where(swap, a, b)       # vertex at the lower position first
    _, group, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    group = group.ravel()
    G = len(count)
    lo_a = np.full(G, np.iinfo(np.int64).max); hi_a = np.full(G, -1)
    lo_b = lo_a.copy(); hi_b = hi_a.copy()
    np.minimum.at(lo_a, group, va); np.maximum.at(hi_a, group, va)
    np.minimum.at(lo_b, group, vb); np.maximum.at(hi_b, group, vb)
    split = (lo_a != hi_a) | (lo_b != hi_b)
    flag = split[group] & (count[group] >= 2)
    if boundaries:
        flag |= count[group] == 1
    sharp[face, local] = flag
    return sharp


# --------------------------------------------------------------------------------------
# Crease splitting (NumPy)




def split_creases(vertices, faces, normals, valid, crease_angle, at=None, renormal=None):
    """Split the corners of every vertex into the fans that crease edges separate.

    An interior edge (two faces, matched by position) is a crease when the angle between its
    faces' normals exceeds ``crease_angle`` (degrees); non-manifold edges separate fans too.
    Each vertex gets one copy per fan; at vertices with more than one fan the copies' normals
    are the angle-weighted mean of their own fan's face normals (Gouraud per side), elsewhere
    ``normals`` are kept. With ``at`` ((V,) bool), only the vertices it marks are split (a
    crease edge still joins its two faces at an end not marked), and with ``renormal`` ((F,)
    bool) only the fans with a face it marks get their own normal (the others keep the
    vertex's, which they were built with: the crease between is sharp either way), so a
    repair can crease the corners of a few patches and leave the rest of the mesh as it
    was. Returns ``(vertices,
    faces, normals, creases)``, creases the number of crease edges (at a marked end, with
    ``at``)."""
    import scipy.sparse as sps
    from scipy.sparse.csgraph import connected_components

    F = len(faces)
    fn, _ = unit_face_normals(vertices, faces)
    pf, pl, _ = position_interior_edges(vertices, faces, valid)
    cos = np.einsum("ek,ek->e", fn[pf[:, 0]], fn[pf[:, 1]])
    crease = cos < np.cos(np.radians(float(crease_angle)))
    # Corners joined across an edge: each end of the edge, as seen by both faces, unless the
    # edge is a crease (and, with ``at``, that end is marked). Face s sees the edge from its
    # corner l to l+1; match ends by position.
    pos = position_ids(vertices)
    f0, f1 = pf[:, 0], pf[:, 1]
    l0, l1 = pl[:, 0], pl[:, 1]
    a0, b0 = faces[f0, l0], faces[f0, (l0 + 1) % 3]
    a1 = faces[f1, l1]
    same = pos[a0] == pos[a1]
    # corner ids c = 3 f + l
    ca0, cb0 = 3 * f0 + l0, 3 * f0 + (l0 + 1) % 3
    ca1, cb1 = 3 * f1 + l1, 3 * f1 + (l1 + 1) % 3
    u = np.concatenate([ca0, cb0])
    w = np.concatenate([np.where(same, ca1, cb1), np.where(same, cb1, ca1)])
    cut = np.concatenate([crease, crease])
    if at is not None:
        cut &= np.asarray(at, bool)[np.concatenate([a0, b0])]
        crease = cut.reshape(2, -1).any(axis=0)
    u, w = u[~cut], w[~cut]
    # Corners must also share the vertex id (given split normals stay split).
    ok = faces.reshape(-1)[u] == faces.reshape(-1)[w]
    u, w = u[ok], w[ok]
    graph = sps.coo_matrix((np.ones(len(u)), (u, w)), shape=(3 * F, 3 * F))
    _, label = connected_components(graph, directed=False)
    vert = faces.reshape(-1)
    # A new vertex per (vertex, fan); keep vertex order stable.
    _, first, new_of_corner = np.unique(np.stack([vert, label], axis=1), axis=0,
                                        return_index=True, return_inverse=True)
    new_of_corner = new_of_corner.ravel()
    old = vert[first]
    fans = np.bincount(old, minlength=len(vertices))
    new_normals = normals[old].copy()
    multi = fans[old] > 1
    if multi.any():
        ang = corner_angles(vertices, faces).reshape(-1)
        ang = np.where(np.repeat(valid, 3), np.nan_to_num(ang), 0.0)
        acc = np.zeros((len(old), 3))
        np.add.at(acc, new_of_corner, ang[:, None] * np.repeat(fn, 3, axis=0))
        length = np.linalg.norm(acc, axis=1)
        use = multi & (length > 1e-12)
        if renormal is not None:
            marked = np.zeros(len(old), bool)
            np.logical_or.at(marked, new_of_corner, np.repeat(np.asarray(renormal, bool), 3))
            use &= marked
        new_normals[use] = acc[use] / length[use, None]
    return vertices[old], new_of_corner.reshape(F, 3), new_normals, int(crease.sum())


# --------------------------------------------------------------------------------------
# The sharp-edge construction (Dr.Jit)


def sharp_table(base_build):
    """Table builder: the base construction's table plus the (F, 3) ``sharp`` flags."""

    def build(vertices, faces, normals, valid=None, sharp=None):
        table = dict(base_build(vertices, faces, normals, valid))
        s = np.zeros(faces.shape, bool) if sharp is None else np.asarray(sharp, bool)
        if valid is not None:
            s = s & np.asarray(valid, bool)[:, None]
        table["_sharp"] = s.astype(np.float64)
        table["_p"] = vertices[faces].astype(np.float64)
        table["_n"] = normals[faces].astype(np.float64)
        return table
    return build


@dataclasses.dataclass
class SharpTable:
    """Dr.Jit table of a construction with sharp edges: the base table and per-face flags."""

    base: object         # the base construction's table (surface.CONSTRUCTIONS)
    sharp: PackedRows    # per face 1.0 where edge e is sharp (e = 0, 1, 2)
    count: int

    @classmethod
    def make(cls, base_class, table, Float):
        base_np = {k: v for k, v in table.items() if not k.startswith("_")}

        return cls(base=base_class.from_numpy(base_np, Float),
                   sharp=PackedRows.from_blocks([table["_sharp"]], Float),
                   count=len(table["_sharp"]))

    def fetch(self, face, active=True):
        return SharpPatch(self.base.fetch(face, active), self.sharp.fetch(face, active))


class SharpPatch:
    """A base patch whose sharp edges are straight (see the module docstring)."""

    def __init__(self, base, sharp):
        self.base = base
        self.sharp = sharp
        self.p = base.p
        self.n = base.n

    def __getattr__(self, name):          # the base patch's own fields (k_ij, ...)
        return getattr(self.__dict__["base"], name)

    def _offset(self, b1, b2, derivatives):
        """h and its derivatives along the jet's two directions, from the base jet."""
        import drjit as dr

        r, r1, r2 = self.base.jet(b1, b2, derivatives)
        b = [b1, b2, 1.0 - b1 - b2]
        P, N = self.p, self.n
        p = b[0] * P[0] + b[1] * P[1] + b[2] * P[2]
        g = b[0] * N[0] + b[1] * N[1] + b[2] * N[2]
        gg = dr.squared_norm(g)
        inv = dr.select(gg > 0, 1.0 / dr.select(gg > 0, gg, 1.0), 0.0)
        h = dr.dot(r - p, g) * inv
        if not derivatives:
            return h, None, None
        dg1, dg2 = N[0] - N[2], N[1] - N[2]
        dp1, dp2 = P[0] - P[2], P[1] - P[2]
        h1 = dr.dot(r1 - dp1 - h * dg1, g) * inv
        h2 = dr.dot(r2 - dp2 - h * dg2, g) * inv
        return h, h1, h2

    def _edge_foot(self, b, e):
        """For barycentrics ``b`` (list of 3) and edge e (corners e, e+1): whether it is
        sharp, rho = b_e + b_(e+1), and the barycentrics b* of the point of the edge that b
        projects to from the opposite corner (clamped a quarter past the corners)."""
        import drjit as dr

        i, j = e, (e + 1) % 3
        on = self.sharp[e] > 0
        rho = b[i] + b[j]
        ok = rho > 1e-6
        s = dr.clip(dr.select(ok, b[j] / dr.select(ok, rho, 1.0), 0.5), -0.25, 1.25)
        bs = [0.0, 0.0, 0.0]
        bs[i], bs[j] = 1.0 - s, s
        return on, rho, bs

    def point_and_branches(self, b1, b2):
        """``(r, branches)``: :meth:`jet`'s surface point and which roots of the base
        patch's corner quadratics it takes (surface.Patch.point_and_branches): bits 0-2 at b,
        bits 3 + 3e to 5 + 3e at sharp edge e's point b*, whose offset h' subtracts; 0
        where the base construction does not say. Defined here, not left to the base
        patch (``__getattr__``), whose point is not this surface's (the sharp edges'
        offsets subtracted: thingi68254.stl, whose guide residual it made wrong)."""
        import drjit as dr

        UInt = dr.uint32_array_t(type(b1))

        def offset(c1, c2):
            if getattr(type(self.base), "point_and_branches", None) is None:
                (r, _, _), code = self.base.jet(c1, c2, False), UInt(0)
            else:
                r, code = self.base.point_and_branches(c1, c2)
            c = [c1, c2, 1.0 - c1 - c2]
            p = c[0] * P[0] + c[1] * P[1] + c[2] * P[2]
            g = c[0] * N[0] + c[1] * N[1] + c[2] * N[2]
            gg = dr.squared_norm(g)
            return dr.dot(r - p, g) * dr.select(gg > 0, 1.0 / dr.select(gg > 0, gg, 1.0), 0.0), code

        P, N = self.p, self.n
        h, code = offset(b1, b2)
        b = [b1, b2, 1.0 - b1 - b2]
        for e in range(3):
            on, rho, bs = self._edge_foot(b, e)
            H, c_e = offset(b1 * 0.0 + bs[0], b1 * 0.0 + bs[1])
            h = h - dr.select(on, rho * rho, 0.0) * H
            code = code | dr.select(on, c_e << (3 * (e + 1)), UInt(0))
        p = P[0] + b[1] * (P[1] - P[0]) + b[2] * (P[2] - P[0])
        g = b[0] * N[0] + b[1] * N[1] + b[2] * N[2]
        return p + h * g, code

    def jet(self, b1, b2, derivatives=True):
        import drjit as dr

        h, h1, h2 = self._offset(b1, b2, derivatives)
        b = [b1, b2, 1.0 - b1 - b2]
        dirs = [(1.0, 0.0, -1.0), (0.0, 1.0, -1.0)]
        for e in range(3):
            i, j = e, (e + 1) % 3
            on, rho, bs = self._edge_foot(b, e)
            # the base jet wants (b1*, b2*): corners 0 and 1
            H, H1, H2 = self._offset(b1 * 0.0 + bs[0], b1 * 0.0 + bs[1], derivatives)
            w = dr.select(on, rho * rho, 0.0)
            h = h - w * H
            if derivatives:
                for m, db in enumerate(dirs):
                    drho = db[i] + db[j]
                    # rho^2 d(b*_c) = db_c rho - b_c drho for c in {i, j}, 0 for k
                    q = [0.0, 0.0, 0.0]
                    q[i] = db[i] * rho - b[i] * drho
                    q[j] = db[j] * rho - b[j] * drho
                    dC = 2.0 * rho * drho * H + q[0] * H1 + q[1] * H2
                    if m == 0:
                        h1 = h1 - dr.select(on, dC, 0.0)
                    else:
                        h2 = h2 - dr.select(on, dC, 0.0)
        P, N = self.p, self.n
        p = P[0] + b[1] * (P[1] - P[0]) + b[2] * (P[2] - P[0])
        g = b[0] * N[0] + b[1] * N[1] + b[2] * N[2]
        r = p + h * g
        if not derivatives:
            return r, None, None
        t1 = (P[0] - P[2]) + h1 * g + h * (N[0] - N[2])
        t2 = (P[1] - P[2]) + h2 * g + h * (N[1] - N[2])
        return r, t1, t2


def wrap(construction):
    """``(builder, table class)`` of a construction with sharp edges, from the base pair."""
    base_build, base_class = construction

    class _Table(SharpTable):
        @classmethod
        def from_numpy(cls, table, Float):
            return SharpTable.make(base_class, table, Float)

    return sharp_table(base_build), _Table
