"""``method="smooth"``: a tangent-continuous variant of the spherical interpolation.

The paper's surface (:mod:`sphere_patch.surface`) finds the surface point of every point p of
the flat triangle on its guide line ``p + t vg``, ``vg = b1 n1 + b2 n2 + b3 n3``, by blending
three sphere intersections ``h = b1 t1 + b2 t2 + b3 t3``. Two things limit it: the blend's
cross-edge derivative depends on the third corner of each face, so the normal jumps across
edges; and the curvature of the interpolating sphere is linear in the angle between the two
support spheres of a face, not a function of direction shared by all faces at a vertex.

This construction keeps the guide field and changes what is found on the guide line:

*vertex function*
    At every vertex one second fundamental form ``II_i`` (shared by every face at the vertex),
    fitted by least squares over all edges at the vertex to the paper's support spheres
    (Euler's formula: ``II(w, w) / |w|^2 = k_ij``, w the edge projected on the tangent plane;
    see :func:`vertex_quadrics`). The vertex function is the paper's interpolating sphere
    with that curvature, ``Q_i(x) = kappa(w) |x - p_i|^2 - 2 n_i.(x - p_i)``,
    ``kappa(w) = II_i(w, w) / |w|^2``, w the tangential part of x - p_i (every normal section
    a circle, as Dupin's indicatrix of a sphere). Per edge end, a rank-1 term
    ``rho (v.x)^2`` added to the form makes the section towards the other end exactly the
    support circle. On a sphere every k_ij is -1/R, rho = 0 and Q_i is the sphere.
*edge function*
    ``F_e(x) = (1 - S(l)) Q_i(x) + S(l) Q_j(x)`` for edge i -> j, ``l = (x - p_i).e / |e|^2``
    (the 3D projection onto the edge). A
    function of 3D position built from the edge's data alone: both faces of the edge see the
    same function. It vanishes at p_i and p_j with gradient ``-2 n_i``, ``-2 n_j`` there.
*face function and surface point*
    ``F(b, x) = sum_e W_e(b) F_e(x)`` with the weights of Gregory's convex combination,
    ``W_e = (b_i b_j)^2 / ((b1 b2)^2 + (b2 b3)^2 + (b3 b1)^2)`` (1 on edge e, 0 on the other
    two, all first derivatives zero on every edge). The surface point is
    ``r(b) = p + t vg``, t the root of ``F(b, p + t vg) = 0`` nearest the triangle.

Why it is tangent-continuous: on edge e the weights are (1, 0, 0) with zero gradient, so there
``F = F_e`` and ``grad F = grad F_e`` (3D). The surface point of the edge is the point of the
shared guide line where ``F_e = 0`` (no cracks), and differentiating ``F(b, r(b)) = 0`` gives
``grad F_e . dr/db = 0``: the tangent plane is normal to ``grad F_e``, which both faces share.
At a vertex every ``F_e`` has gradient ``-2 n_i``, so the surface interpolates p_i with
normal n_i. On a sphere all Q_i are the sphere's own equation, so F is too: exact.

Derivatives are analytic: the root t is found by a quadratic first guess and Newton steps on
values; then ``dt/db = -(dF/db) / (dF/dt)`` at fixed t (implicit function theorem), with
``dF/db`` carried through by a small forward-mode jet (:class:`_J`), so the code stays generic
over Dr.Jit float32/float64 and every backend, and needs no AD inside symbolic loops.

The variants tried before this one (a quadric vertex function, no rank-1 term, a smoothstep
edge blend) and how they measured are in the README (*Smooth variant*); the script that
measured them, ``scripts/smooth_variants.py``, was removed once the choice was made (git
history keeps it).
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np

from . import surface as _surface

__all__ = ["smooth_table", "smooth_constants", "SmoothTable",
           "SmoothPatch", "smooth_jet", "vertex_quadrics", "NEWTON_STEPS", "METHOD_NAME"]

#: The name under which this construction is registered (``PatchMesh(..., method=...)``).
METHOD_NAME = "smooth"

#: Newton steps on the guide line after the quadratic first guess (exact on spheres at once).
NEWTON_STEPS = 2

#: Relative weight of the isotropy prior in the per-vertex fit: it only decides directions the
#: edges leave undetermined (two edges at a vertex) and is zero for isotropic data (spheres).
ISOTROPY_PRIOR = 1e-7

# Symmetric 3x3 storage order: xx, yy, zz, xy, xz, yz.
_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


# --------------------------------------------------------------------------------------
# Per-vertex quadrics and the per-face table (NumPy)


def _tangent_frames(n):
    """Orthonormal (u1, u2) completing unit normals n (V, 3); zero normals give any frame."""
    a = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u1 = np.cross(n, a)
    length = np.linalg.norm(u1, axis=1, keepdims=True)
    u1 = np.where(length > 1e-12, u1 / np.where(length > 1e-12, length, 1.0), [[1.0, 0.0, 0.0]])
    u2 = np.cross(n, u1)
    return u1, u2


def vertex_quadrics(vertices, faces, normals, valid=None):
    """Per-vertex second fundamental forms, fitted to the support spheres of all edges at the
    vertex: ``(II, H, abd, u1, u2)`` with ``II`` (V, 3, 3) the form embedded in 3D
    (``a u1u1^T + b (u1u2^T + u2u1^T) + d u2u2^T``, zero along n), ``H = (a + d)/2``.

    Least squares over the directed edges i -> j of the valid faces, of
    ``II(w, w) / |w|^2 = k_ij`` (w the chord's projection on the tangent plane: Euler's formula;
    the vertex function's normal section towards p_j is the support circle exactly when it
    holds); plus a tiny isotropy
    prior ``(a - d)^2 + 4 b^2`` that only decides what the edges leave open (two edges at a
    vertex). Isotropic data (a sphere: every k_ij = -1/R) give ``II = -(I - n n^T)/R``."""
    v = np.asarray(vertices, np.float64)
    n = np.asarray(normals, np.float64)
    f = np.asarray(faces)
    if valid is not None:
        f = f[np.asarray(valid, bool)]
    V = len(v)
    pairs = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    pairs = np.concatenate([pairs, pairs[:, ::-1]])
    pairs = np.unique(pairs, axis=0) if len(pairs) else pairs.reshape(0, 2)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    src, dst = pairs[:, 0], pairs[:, 1]
    e = v[dst] - v[src]
    ee = np.einsum("ek,ek->e", e, e)
    u1, u2 = _tangent_frames(n)
    c1 = np.einsum("ek,ek->e", e, u1[src])
    c2 = np.einsum("ek,ek->e", e, u2[src])
    cn = np.einsum("ek,ek->e", e, n[src])
    tt = c1 * c1 + c2 * c2
    ok = (ee > 0) & (tt > 1e-24 * ee)
    src, e, ee, c1, c2, cn, tt = src[ok], e[ok], ee[ok], c1[ok], c2[ok], cn[ok], tt[ok]
    k = 2.0 * cn / ee
    rows = np.stack([c1 * c1, 2.0 * c1 * c2, c2 * c2], axis=1) / tt[:, None]
    M = np.zeros((V, 3, 3))
    rhs = np.zeros((V, 3))
    np.add.at(M, src, rows[:, :, None] * rows[:, None, :])
    np.add.at(rhs, src, rows * k[:, None])
    scale = np.trace(M, axis1=1, axis2=2) / 3.0
    prior = np.array([[1.0, 0.0, -1.0], [0.0, 4.0, 0.0], [-1.0, 0.0, 1.0]])
    M = M + (ISOTROPY_PRIOR * scale)[:, None, None] * prior + 1e-300 * np.eye(3)
    # Vertices without edges (unused, or only on dropped faces): flat.
    lonely = scale <= 0
    M[lonely] = np.eye(3)
    rhs[lonely] = 0.0
    abd = np.linalg.solve(M, rhs[:, :, None])[:, :, 0]
    a, b, d = abd.T
    H = 0.5 * (a + d)
    outer = lambda x, y: x[:, :, None] * y[:, None, :]
    II = (a[:, None, None] * outer(u1, u1) + b[:, None, None] * (outer(u1, u2) + outer(u2, u1))
          + d[:, None, None] * outer(u2, u2))
    return II, H, abd, u1, u2


#: Field names of :func:`smooth_constants`, the construction's per-face constants: p, n: (F, 3, 3);
#: A: (F, 3, 6), the vertex forms II (symmetric, order xx yy zz xy xz yz); H: (F, 3) their
#: mean curvatures; inv_ee: (F, 3), 1 / |p_{k+2} - p_{k+1}|^2 of the edge opposite corner k;
#: rho: (F, 3, 2) and v: (F, 3, 2, 3), the rank-1 term of each end of edge k (its size and
#: unit direction).
CONSTANT_FIELDS = ("p", "n", "A", "H", "inv_ee", "rho", "v")

#: Field names of the per-face table (:class:`SmoothTable`), in storage order.
TABLE_FIELDS = CONSTANT_FIELDS

def smooth_constants(vertices, faces, normals, valid=None):
    """Per-face constants of the ``smooth`` construction (dict of float64 arrays, see
    :data:`CONSTANT_FIELDS`). Faces with ``valid`` False get zero normals and forms: their
    patch is the flat triangle."""
    II, H, _, _, _ = vertex_quadrics(vertices, faces, normals, valid)
    p = np.asarray(vertices, np.float64)[faces]
    n = np.asarray(normals, np.float64)[faces].copy()
    Af = np.stack([II[:, r, c] for r, c in _SYM], axis=-1)[faces]       # (F, 3, 6)
    Hf = H[faces]
    IIf = II[faces]                                                      # (F, 3, 3, 3)
    e = np.roll(p, -2, axis=1) - np.roll(p, -1, axis=1)                  # edge opposite corner k
    ee = np.einsum("fik,fik->fi", e, e)
    inv_ee = np.where(ee > 0, 1.0 / np.where(ee > 0, ee, 1.0), 0.0)
    # Rank-1 corrections per edge end, so that the corner's function passes through the
    # edge's other end (its normal section towards it is the support circle).
    rho = np.zeros(ee.shape + (2,))
    vdir = np.zeros(ee.shape + (2, 3))
    for kk in range(3):
        for end, (i, j) in enumerate((((kk + 1) % 3, (kk + 2) % 3), ((kk + 2) % 3, (kk + 1) % 3))):
            ed = p[:, j] - p[:, i]
            ni = n[:, i]
            L2 = np.einsum("fk,fk->f", ed, ed)
            en = np.einsum("fk,fk->f", ed, ni)
            with np.errstate(divide="ignore", invalid="ignore"):
                k = 2.0 * en / L2
                et = ed - en[:, None] * ni
                w = et / np.linalg.norm(et, axis=1, keepdims=True)
                form = np.einsum("fa,fab,fb->f", w, IIf[:, i], w)
                r = k - form
            good = np.isfinite(r) & np.all(np.isfinite(w), axis=1)
            rho[:, kk, end] = np.where(good, r, 0.0)
            vdir[:, kk, end] = np.where(good[:, None], w, 0.0)
    if valid is not None:
        bad = ~np.asarray(valid, bool)
        n[bad] = 0.0
        Af[bad] = 0.0
        Hf[bad] = 0.0
        rho[bad] = 0.0
    return {"p": p, "n": n, "A": Af, "H": Hf, "inv_ee": inv_ee, "rho": rho, "v": vdir}


def smooth_table(vertices, faces, normals, valid=None):
    """The per-face table of the ``smooth`` construction (:data:`TABLE_FIELDS`): its
    constants. (Expanding more of the evaluation per face made the row that every candidate
    patch gathers wider and the render slower: ``docs/bench/bench_smooth_19d.txt``.)"""
    return smooth_constants(vertices, faces, normals, valid)


# --------------------------------------------------------------------------------------
# A forward-mode jet in the two parameter directions (value + d/db1 + d/db2)


class _J:
    """Value and derivatives (a list, empty when derivatives are off). Components are Dr.Jit
    arrays (Float or Array3) or Python numbers; products of scalar and vector jets broadcast."""

    __slots__ = ("v", "d")

    def __init__(self, v, d):
        self.v, self.d = v, d

    def __add__(self, o):
        if isinstance(o, _J):
            return _J(self.v + o.v, [a + b for a, b in zip(self.d, o.d)])
        return _J(self.v + o, self.d)

    __radd__ = __add__

    def __sub__(self, o):
        if isinstance(o, _J):
            return _J(self.v - o.v, [a - b for a, b in zip(self.d, o.d)])
        return _J(self.v - o, self.d)

    def __rsub__(self, o):
        return _J(o - self.v, [-a for a in self.d])

    def __neg__(self):
        return _J(-self.v, [-a for a in self.d])

    def __mul__(self, o):
        if isinstance(o, _J):
            return _J(self.v * o.v, [a * o.v + self.v * b for a, b in zip(self.d, o.d)])
        return _J(self.v * o, [a * o for a in self.d])

    __rmul__ = __mul__


# --------------------------------------------------------------------------------------
# Dr.Jit evaluation


def _poly(c, t):
    """A polynomial with jet or value coefficients c (low order first) at a value t."""
    out = c[-1]
    for x in reversed(c[:-1]):
        out = out * t + x
    return out


def _dot(x, y):
    if isinstance(x, _J) and isinstance(y, _J):
        return _J(dr.dot(x.v, y.v), [dr.dot(a, y.v) + dr.dot(x.v, b) for a, b in zip(x.d, y.d)])
    if isinstance(x, _J):
        return _J(dr.dot(x.v, y), [dr.dot(a, y) for a in x.d])
    return _J(dr.dot(x, y.v), [dr.dot(x, b) for b in y.d])


def _symv(A, x):
    """Symmetric 3x3 (6 Floats, order xx yy zz xy xz yz) times an Array3."""
    Array3 = type(x)
    return Array3(A[0] * x.x + A[3] * x.y + A[4] * x.z,
                  A[3] * x.x + A[1] * x.y + A[5] * x.z,
                  A[4] * x.x + A[5] * x.y + A[2] * x.z)


def _symv_j(A, x):
    return _J(_symv(A, x.v), [_symv(A, a) for a in x.d])


def _signed(terms):
    """sum of s * x over (s, x) with s in {-1, 0, 1}, without multiplying by the signs."""
    out = None
    for sign, x in terms:
        if sign == 0:
            continue
        x = x if sign > 0 else -x
        out = x if out is None else out + x
    return out


def _gregory_weights(b, bv):
    """Gregory's convex-combination weights W_k = (b_i b_j)^2 / ((b1 b2)^2 + (b2 b3)^2 +
    (b3 b1)^2) of the three edges, as jets (``b``: the barycentric jets, ``bv`` their values),
    scaled by the largest product (no underflow)."""
    u = [b[(kk + 1) % 3] * b[(kk + 2) % 3] for kk in range(3)]
    m = dr.maximum(dr.maximum(dr.abs(u[0].v), dr.abs(u[1].v)), dr.abs(u[2].v))
    ok_m = m > 0
    inv_m = dr.select(ok_m, 1.0 / dr.select(ok_m, m, 1.0), 0.0)
    us = [x * inv_m for x in u]
    sq_u = [x * x for x in us]
    den = sq_u[0] + sq_u[1] + sq_u[2]
    inv_den_v = dr.select(ok_m, 1.0 / dr.select(ok_m, den.v, 1.0), 0.0)
    W = []
    for kk in range(3):
        # At a corner exactly all products vanish: the two edges at the corner share it
        # (both edge functions vanish there with gradient -2 n), the opposite edge gets 0.
        at_corner = (bv[kk] >= bv[(kk + 1) % 3]) & (bv[kk] >= bv[(kk + 2) % 3])
        w_v = dr.select(ok_m, sq_u[kk].v * inv_den_v, dr.select(at_corner, 0.0, 0.5))
        w_d = [dr.select(ok_m, (a - w_v * bb) * inv_den_v, 0.0)
               for a, bb in zip(sq_u[kk].d, den.d)]
        W.append(_J(w_v, w_d))
    return W


def smooth_jet(patch, b1, b2, derivatives=True, newton_steps=None):
    """The surface point r(b) and its tangents dr/db1, dr/db2 (b3 = 1 - b1 - b2; d/db1 moves
    weight from corner 3 to corner 1): same conventions as
    :func:`sphere_patch.surface.surface_jet`. Returns ``(r, dr1, dr2)`` (None, None without
    ``derivatives``).

    Along the guide line x = p - p_i + t vg every ingredient of the corner functions is a
    polynomial in t (the quadratic forms, |x|^2, |x_t|^2, n.x, v.x), so their coefficients are
    computed once, as jets in b; the root search then works on scalars only."""
    steps = NEWTON_STEPS if newton_steps is None else newton_steps
    P, N = patch.p, patch.n
    bv = [b1, b2, 1.0 - b1 - b2]
    if derivatives:
        dirs = [(1.0, 0.0, -1.0), (0.0, 1.0, -1.0)]
        g = _J(bv[0] * N[0] + bv[1] * N[1] + bv[2] * N[2], [N[0] - N[2], N[1] - N[2]])
    else:
        dirs = []
        g = _J(bv[0] * N[0] + bv[1] * N[1] + bv[2] * N[2], [])
    b = [_J(bv[m], [db[m] for db in dirs]) for m in range(3)]

    # Per corner: polynomial coefficients (jets) of ic = x.II x, nx = n.x,
    # s = |x|^2 and T = |x_t|^2 = s - nx^2, with x = d + t g, d = p - p_i.
    corner, dvec = [], []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        c, a = P[j] - P[i], P[k] - P[i]
        d = _J(bv[j] * c + bv[k] * a, [_signed([(db[j], c), (db[k], a)]) for db in dirs])
        dvec.append(d)
        Ig = _symv_j(patch.A[i], g)
        ic = [_dot(d, _symv_j(patch.A[i], d)), 2.0 * _dot(d, Ig), _dot(g, Ig)]
        nx = [_dot(d, N[i]), _dot(g, N[i])]
        sq = [_dot(d, d), 2.0 * _dot(d, g), _dot(g, g)]
        T = [sq[0] - nx[0] * nx[0], sq[1] - 2.0 * nx[0] * nx[1], sq[2] - nx[1] * nx[1]]
        corner.append((ic, nx, sq, T, patch.H[i]))

    # Edges: e opposite corner kk runs from corner i = kk+1 to j = kk+2; l(t) = l0 + l1 t;
    # per end the rank-1 term rho (v.x)^2, v.x = v0 + v1 t.
    edges = []
    for kk in range(3):
        i, j = (kk + 1) % 3, (kk + 2) % 3
        e = P[j] - P[i]
        inv = patch.inv_ee[kk]
        ends = []
        for end, m in ((0, i), (1, j)):
            v = patch.v[kk][end]
            ends.append((m, patch.rho[kk][end], [_dot(dvec[m], v), _dot(g, v)]))
        edges.append((_dot(dvec[i], e) * inv, _dot(g, e) * inv, ends))

    W = _gregory_weights(b, bv)       # Gregory weights of the three edges

    # Q of corner m with the rank-1 term of an edge end is Q_m + rho (v.x)^2 s / |x_t|^2
    # (kappa = (x.II x + rho (v.x)^2) / |x_t|^2): the corner's own part Q_m and the ratio
    # sigma = s / |x_t|^2 are shared by the two edges at the corner, only rho (v.x)^2 sigma is
    # the end's. Where |x_t| vanishes (x along the normal) kappa is the mean curvature H.
    def taylor(c, t, order):
        """[c, c', (c'')] of the quadratic with value coefficients c at t (None: t = 0)."""
        if t is None:
            return [c[0], c[1], 2.0 * c[2]][:order + 1]
        return [dr.fma(dr.fma(c[2], t, c[1]), t, c[0]), dr.fma(2.0 * c[2], t, c[1]),
                2.0 * c[2]][:order + 1]

    def corner_t(m, t, order):
        """[Q_m, Q_m', (Q_m'')] and [sigma, sigma', (sigma'')] of corner m at value t."""
        ic, nx, sq, T, H = corner[m]
        num = taylor([x.v for x in ic], t, order)
        s = taylor([x.v for x in sq], t, order)
        dn = taylor([x.v for x in T], t, order)
        n0 = nx[0].v if t is None else dr.fma(nx[1].v, t, nx[0].v)
        ok = dn[0] > 1e-30 * s[0]
        inv = dr.select(ok, 1.0 / dr.select(ok, dn[0], 1.0), 0.0)
        k0 = dr.select(ok, num[0] * inv, H)
        g0 = s[0] * inv
        k1 = (num[1] - k0 * dn[1]) * inv
        g1 = (s[1] - g0 * dn[1]) * inv
        Q = [k0 * s[0] - 2.0 * n0, k1 * s[0] + k0 * s[1] - 2.0 * nx[1].v]
        sig = [g0, g1]
        if order > 1:
            k2 = (num[2] - 2.0 * k1 * dn[1] - k0 * dn[2]) * inv
            Q.append(k2 * s[0] + 2.0 * k1 * s[1] + k0 * s[2])
            sig.append((s[2] - 2.0 * g1 * dn[1] - g0 * dn[2]) * inv)
        return Q, sig

    def q_end(Qs, rho, vx, t, order):
        """[Q, Q', (Q'')] of a corner (its ``corner_t``) with an edge end's rank-1 term."""
        Q, g = Qs
        v0, v1 = vx[0].v, vx[1].v
        vt = v0 if t is None else dr.fma(v1, t, v0)
        a = rho * vt
        out = [dr.fma(a * vt, g[0], Q[0]), dr.fma(a, dr.fma(2.0 * v1, g[0], vt * g[1]), Q[1])]
        if order > 1:
            out.append(Q[2] + rho * (2.0 * v1 * dr.fma(v1, g[0], 2.0 * vt * g[1])
                                     + vt * vt * g[2]))
        return out

    def F_val(t, order):
        """[F, F', (F'')] at value t (None: t = 0)."""
        Qs = [corner_t(m, t, order) for m in range(3)]
        F = [0.0] * (order + 1)
        for kk, (l0, l1, ends) in enumerate(edges):
            (mi, rho_i, vx_i), (mj, rho_j, vx_j) = ends
            qi = q_end(Qs[mi], rho_i, vx_i, t, order)
            qj = q_end(Qs[mj], rho_j, vx_j, t, order)
            # the linear blend S(l) = l, S' = 1, S'' = 0
            S = l0.v if t is None else dr.fma(l1.v, t, l0.v)
            L1 = l1.v
            D = [y - x for x, y in zip(qi, qj)]
            fe = [qi[0] + S * D[0], qi[1] + L1 * D[0] + S * D[1]]
            if order > 1:
                fe.append(qi[2] + 2.0 * L1 * D[1] + S * D[2])
            F = [f + W[kk].v * x for f, x in zip(F, fe)]
        return F

    # First guess: the root nearest 0 of F's quadratic Taylor polynomial at t = 0 (exact when
    # F is quadratic in t, as on a sphere), then Newton.
    qc, qb, F2 = F_val(None, 2)
    qa = 0.5 * F2
    disc = dr.maximum(qb * qb - 4.0 * qa * qc, 0.0)
    q = -0.5 * (qb + dr.select(qb >= 0, 1.0, -1.0) * dr.sqrt(disc))
    ok_q = q != 0
    t = dr.select(ok_q, qc / dr.select(ok_q, q, 1.0), 0.0)
    Ftv = qb
    for _ in range(steps):
        Fv, Ftv = F_val(t, 1)
        ok = Ftv != 0
        t = t - dr.select(ok, Fv / dr.select(ok, Ftv, 1.0), 0.0)

    p = P[0] + bv[1] * (P[1] - P[0]) + bv[2] * (P[2] - P[0])
    r = p + t * g.v
    if not derivatives:
        return r, None, None

    # dt/db = -(dF/db at fixed t) / (dF/dt). Q once more, as a jet in b at the root: the
    # Newton loop above carries derivatives in t only (scalars, per step), this one
    # derivatives in b only (once). One function for both would need jets of second order
    # in (t, b) in every Newton step, for nothing the loop uses.
    def corner_jet(m, t):
        """Q_m and sigma of corner m (see ``corner_t``) as jets in b at value t."""
        ic, nx, sq, T, H = corner[m]
        num, s, dn = _poly(ic, t), _poly(sq, t), _poly(T, t)
        ok = dn.v > 1e-30 * s.v
        inv = dr.select(ok, 1.0 / dr.select(ok, dn.v, 1.0), 0.0)
        q = num.v * inv
        kap = _J(dr.select(ok, q, H), [(x - q * y) * inv for x, y in zip(num.d, dn.d)])
        g0 = s.v * inv
        sig = _J(g0, [(x - g0 * y) * inv for x, y in zip(s.d, dn.d)])
        return kap * s - 2.0 * (nx[0] + nx[1] * t), sig

    Qj = [corner_jet(m, t) for m in range(3)]
    Fb = None
    for kk, (l0, l1, ends) in enumerate(edges):
        vt = [vx[0] + vx[1] * t for _, _, vx in ends]
        qi, qj = [Qj[m][0] + x * x * Qj[m][1] * rho for (m, rho, _), x in zip(ends, vt)]
        l = l0 + l1 * t
        term = W[kk] * (qi + l * (qj - qi))
        Fb = term if Fb is None else Fb + term
    # dF/dt from the last Newton step (t moved by less than the step's own size since).
    ok = Ftv != 0
    inv_ft = dr.select(ok, 1.0 / dr.select(ok, Ftv, 1.0), 0.0)
    tangents = []
    for mm, db in enumerate(dirs):
        dt = -Fb.d[mm] * inv_ft
        dp = db[0] * P[0] + db[1] * P[1] + db[2] * P[2]
        tangents.append(dp + dt * g.v + t * g.d[mm])
    return r, tangents[0], tangents[1]


@dataclasses.dataclass
class SmoothPatch:
    """Constants of one ``smooth`` patch per lane (:data:`TABLE_FIELDS`): ``p``, ``n`` (3
    Array3 each: corner positions and normals, which bound the guide field), ``A`` (3 lists
    of 6 Floats: the vertex forms), and the rest as in :data:`CONSTANT_FIELDS`."""

    p: list[dr.ArrayBase]          # 3 Array3
    n: list[dr.ArrayBase]          # 3 Array3
    A: list[list[dr.ArrayBase]]    # [corner][6] Float: the vertex forms
    H: list[dr.ArrayBase]          # 3 Float
    inv_ee: list[dr.ArrayBase]     # 3 Float
    rho: list[list[dr.ArrayBase]]  # [edge][end] Float
    v: list[list[dr.ArrayBase]]    # [edge][end] Array3

    def jet(self, b1, b2, derivatives=True):
        """``(r, dr/db1, dr/db2)``; see :func:`smooth_jet`."""
        return smooth_jet(self, b1, b2, derivatives)


@dataclasses.dataclass
class SmoothTable:
    """The ``smooth`` per-face table as one packed Dr.Jit array
    (:class:`~sphere_patch.surface.PackedRows`), ready for gathers."""

    rows: _surface.PackedRows
    count: int

    @classmethod
    def from_numpy(cls, table, Float):
        rows = _surface.PackedRows.from_blocks([table[k] for k in TABLE_FIELDS], Float)
        return cls(rows=rows, count=rows.count)

    def fetch(self, face, active=True):
        """Gather the constants of patch ``face`` (a UInt32 array) into a :class:`SmoothPatch`."""
        Float = type(self.rows.data)
        _, Array3, _, _ = _surface.array_types(Float)
        p, n, A, H, inv_ee, rho, v = _surface.split_values(self.rows.fetch(face, active),
                                                             9, 9, 18, 3, 3, 6, 18)
        vec = lambda x, k: Array3(x[3 * k], x[3 * k + 1], x[3 * k + 2])
        return SmoothPatch(p=[vec(p, i) for i in range(3)], n=[vec(n, i) for i in range(3)],
                           A=[A[6 * i:6 * i + 6] for i in range(3)], H=H, inv_ee=inv_ee,
                           rho=[rho[2 * i:2 * i + 2] for i in range(3)],
                           v=[[vec(v, 2 * i + e) for e in range(2)] for i in range(3)])


_surface.CONSTRUCTIONS[METHOD_NAME] = (smooth_table, SmoothTable)
