"""The ``smooth`` evaluation as first written (issue 8), from the 3D constants (vertex forms
II, edge vectors, rank-1 directions) of :func:`sphere_patch.surface.smooth.smooth_constants`. The package evaluates the
same surface with the corner's part of Q and |x|^2 / |x_t|^2 shared by the two edge ends
at a corner (one reciprocal per corner instead of three divisions per end); this copy exists only so that ``tests/test_smooth_evaluation.py`` can check that both give
the same points, tangents and normals, and ``scripts/bench_smooth.py`` can time it
("smooth-before"). Not used by the package."""

import drjit as dr

import sphere_patch.surface.smooth as _smooth
from sphere_patch.surface.smooth import CONSTANT_FIELDS, _J, _dot, _poly, _symv_j
from sphere_patch.surface.paper import PackedRows, array_types, split_values


class ReferenceTable:
    """The 3D constants (:data:`sphere_patch.surface.smooth.CONSTANT_FIELDS`) packed one row per face,
    as the package's table does; :meth:`fetch` gathers them."""

    def __init__(self, constants, Float):
        self.rows = PackedRows.from_blocks([constants[k] for k in CONSTANT_FIELDS], Float)

    def fetch(self, face, active=True):
        _, Array3, _, _ = array_types(type(self.rows.data))
        p, n, A, H, inv_ee, rho, v = split_values(self.rows.fetch(face, active),
                                                  9, 9, 18, 3, 3, 6, 18)
        vec = lambda x, k: Array3(x[3 * k], x[3 * k + 1], x[3 * k + 2])
        return ReferencePatch(p=[vec(p, i) for i in range(3)], n=[vec(n, i) for i in range(3)],
                              A=[A[6 * i:6 * i + 6] for i in range(3)], H=H, inv_ee=inv_ee,
                              rho=[rho[2 * i:2 * i + 2] for i in range(3)],
                              v=[[vec(v, 2 * i + e) for e in range(2)] for i in range(3)])


class ReferencePatch:
    """The 3D constants of one patch per lane, as Dr.Jit arrays."""

    def __init__(self, **fields):
        self.__dict__.update(fields)

    def jet(self, b1, b2, derivatives=True):
        return reference_jet(self, b1, b2, derivatives)


def _jdiv(a, b):
    """Jet quotient a / b."""
    q = a.v / b.v
    return _J(q, [(x - q * y) / b.v for x, y in zip(a.d, b.d)])


def reference_jet(patch, b1, b2, derivatives=True, newton_steps=None):
    """The surface point r(b) and its tangents dr/db1, dr/db2 (b3 = 1 - b1 - b2; d/db1 moves
    weight from corner 3 to corner 1): same conventions as
    :func:`sphere_patch.surface.paper.surface_jet`. Returns ``(r, dr1, dr2)`` (None, None without
    ``derivatives``).

    Along the guide line x = p - p_i + t vg every ingredient of the corner functions is a
    polynomial in t (the quadratic forms, |x|^2, |x_t|^2, n.x, v.x), so their coefficients are
    computed once, as jets in b; the root search then works on scalars only."""
    steps = _smooth.NEWTON_STEPS if newton_steps is None else newton_steps
    dirs = [(1.0, 0.0, -1.0), (0.0, 1.0, -1.0)] if derivatives else []
    P, N = patch.p, patch.n
    bv = [b1, b2, 1.0 - b1 - b2]
    b = [_J(bv[m], [db[m] for db in dirs]) for m in range(3)]
    g = _J(bv[0] * N[0] + bv[1] * N[1] + bv[2] * N[2],
           [db[0] * N[0] + db[1] * N[1] + db[2] * N[2] for db in dirs])

    # Per corner: polynomial coefficients (jets) of ic = x.II x, nx = n.x, s = |x|^2 and
    # T = |x_t|^2 = s - nx^2, with x = d + t g, d = p - p_i.
    corner = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        c, a = P[j] - P[i], P[k] - P[i]
        d = _J(bv[j] * c + bv[k] * a, [db[j] * c + db[k] * a for db in dirs])
        Ig = _symv_j(patch.A[i], g)
        ic = [_dot(d, _symv_j(patch.A[i], d)), 2.0 * _dot(d, Ig), _dot(g, Ig)]
        nx = [_dot(d, N[i]), _dot(g, N[i])]
        sq = [_dot(d, d), 2.0 * _dot(d, g), _dot(g, g)]
        T = [sq[0] - nx[0] * nx[0], sq[1] - 2.0 * nx[0] * nx[1], sq[2] - nx[1] * nx[1]]
        corner.append((d, ic, nx, sq, T, patch.H[i]))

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
            ends.append((m, patch.rho[kk][end], [_dot(corner[m][0], v), _dot(g, v)]))
        edges.append((_dot(corner[i][0], e) * inv, _dot(g, e) * inv, ends))

    W = _smooth._gregory_weights(b, bv)

    def q_end(m, rho, vx, t, order):
        """Q of corner m with an edge's rank-1 term at value t: [Q, Q', (Q'')]."""
        _, ic, nx, sq, T, H = corner[m]
        v0, v1 = vx[0].v, vx[1].v
        vt = v0 + v1 * t
        num = [_poly([x.v for x in ic], t) + rho * vt * vt,
               ic[1].v + 2.0 * ic[2].v * t + 2.0 * rho * v1 * vt,
               2.0 * ic[2].v + 2.0 * rho * v1 * v1]
        n0 = nx[0].v + nx[1].v * t
        s = [_poly([x.v for x in sq], t), sq[1].v + 2.0 * sq[2].v * t, 2.0 * sq[2].v]
        dn = [_poly([x.v for x in T], t), T[1].v + 2.0 * T[2].v * t, 2.0 * T[2].v]
        ok = dn[0] > 1e-30 * s[0]
        inv = dr.select(ok, 1.0 / dr.select(ok, dn[0], 1.0), 0.0)
        k0 = dr.select(ok, num[0] * inv, H)
        k1 = dr.select(ok, (num[1] - k0 * dn[1]) * inv, 0.0)
        out = [k0 * s[0] - 2.0 * n0, k1 * s[0] + k0 * s[1] - 2.0 * nx[1].v]
        if order > 1:
            k2 = dr.select(ok, (num[2] - 2.0 * k1 * dn[1] - k0 * dn[2]) * inv, 0.0)
            out.append(k2 * s[0] + 2.0 * k1 * s[1] + k0 * s[2])
        return out

    def F_val(t, order):
        """[F, F', (F'')] at value t."""
        F = [0.0] * (order + 1)
        for kk, (l0, l1, ends) in enumerate(edges):
            qi = q_end(*ends[0], t, order)
            qj = q_end(*ends[1], t, order)
            # the linear blend S(l) = l, S' = 1, S'' = 0
            S, S1 = l0.v + l1.v * t, 1.0
            L1 = l1.v
            D = [y - x for x, y in zip(qi, qj)]
            fe = [qi[0] + S * D[0], qi[1] + S1 * L1 * D[0] + S * D[1]]
            if order > 1:
                fe.append(qi[2] + 2.0 * S1 * L1 * D[1] + S * D[2])
            F = [f + W[kk].v * x for f, x in zip(F, fe)]
        return F

    # First guess: the root nearest 0 of F's quadratic Taylor polynomial at t = 0 (exact when
    # F is quadratic in t, as on a sphere), then Newton.
    qc, qb, F2 = F_val(0.0, 2)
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
    def q_jet(m, rho, vx, t):
        _, ic, nx, sq, T, H = corner[m]
        vt = vx[0] + vx[1] * t
        num = _poly(ic, t) + vt * vt * rho
        n0 = nx[0] + nx[1] * t
        dn = _poly(T, t)
        s = _poly(sq, t)
        ok = dn.v > 1e-30 * s.v
        kap = _jdiv(num, _J(dr.select(ok, dn.v, 1.0), dn.d))
        kap = _J(dr.select(ok, kap.v, H), [dr.select(ok, x, 0.0) for x in kap.d])
        return kap * s - 2.0 * n0

    Fb = None
    for kk, (l0, l1, ends) in enumerate(edges):
        qi = q_jet(*ends[0], t)
        qj = q_jet(*ends[1], t)
        l = l0 + l1 * t
        S, S1 = l.v, 1.0
        term = W[kk] * (qi + _J(S, [S1 * x for x in l.d]) * (qj - qi))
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

