"""The spherical-interpolation surface of Gusyatin & Gusyatin (2013), eqs 1-22.

The construction, its conventions and the choices the paper leaves open are described in
``docs/method.md`` (equation numbers are the paper's, as there).

Vocabulary (the paper's, used everywhere in this package):

*support sphere* (eqs 2-10)
    For a directed edge i -> j, the sphere through p_i and p_j whose centre lies on the normal
    line p_i + t n_i. We store its signed curvature ``k_ij = 2 n_i.(p_j - p_i) / |p_j - p_i|^2``
    (centre ``p_i + n_i / k_ij``; 0 is a plane). A face uses six; the two on an edge depend on
    that edge only, so both faces of an edge share them.
*interpolating sphere* (eqs 11-15)
    At vertex i, for a point p of the face, the sphere tangent at p_i to the plane normal to
    n_i whose curvature blends the two support spheres of the edges at i by the angle of p
    seen from p_i: ``k_i(p) = k_ik (1 - u_i) + k_ij u_i``, ``u_i = angle(p_k - p_i, p - p_i) / alpha_i``.
*guide field* (eq 1, 17)
    The line along which the surface point of p is found: ``p + t vg(p)``,
    ``vg = b1 n1 + b2 n2 + b3 n3`` (not normalised). On an edge it depends on that edge alone,
    so neighbouring patches meet without cracks.
*surface point* (eqs 16-22)
    ``t_i`` is where the guide line meets interpolating sphere i (the root nearest the
    triangle), and ``r_s(p) = p + h vg`` with ``h = b1 t1 + b2 t2 + b3 t3``.

Layout: :func:`patch_table` (NumPy, once per mesh) computes the per-face constants;
:func:`surface_jet` (Dr.Jit, generic over the array type, so that float64 evaluation on the
CPU and float32 evaluation inside the intersection kernel on LLVM or CUDA share one code path)
evaluates a point and its two tangent vectors. Vertex i of a face has j = i+1 and k = i+2
(mod 3) as its other two vertices.
"""

from __future__ import annotations

import dataclasses
import sys

import drjit as dr
import numpy as np

# --------------------------------------------------------------------------------------
# Per-face constants (NumPy)


def support_curvature(p_i, n_i, p_j):
    """Signed curvature of the support sphere of edge i -> j (closed form of eqs 4-9).

    ``(..., 3)`` arrays in, ``(...)`` out. Negative where p_j lies below the tangent plane of
    p_i (convex surface, outward normals)."""
    e = p_j - p_i
    return 2.0 * np.einsum("...k,...k->...", n_i, e) / np.einsum("...k,...k->...", e, e)


#: Field names of the per-face table, in storage order. Vectors are (F, 3, 3): [face, corner, xyz].
TABLE_FIELDS = ("p", "n", "k_ij", "k_ik", "twice_area", "ac", "aa", "alpha")


def patch_table(vertices, faces, normals, valid=None):
    """Per-face constants of the surface, computed once per mesh.

    Returns a dict of float64 arrays:

    ======================  ===========  ===============================================
    ``p``, ``n``            (F, 3, 3)    corner positions and unit normals
    ``k_ij``, ``k_ik``      (F, 3)       support curvatures at corner i towards j=i+1, k=i+2
    ``twice_area``          (F,)         |(p_j - p_i) x (p_k - p_i)|
    ``ac``, ``aa``          (F, 3)       (p_k - p_i).(p_j - p_i) and |p_k - p_i|^2 at corner i
    ``alpha``               (F, 3)       interior angle at corner i (eq 11)
    ======================  ===========  ===============================================

    Faces with ``valid`` False (degenerate) get zero normals and curvatures, which makes
    their patch the flat triangle.
    """
    p = vertices[faces].astype(np.float64)
    n = normals[faces].astype(np.float64)
    pj, pk = np.roll(p, -1, axis=1), np.roll(p, -2, axis=1)
    c, a = pj - p, pk - p
    with np.errstate(divide="ignore", invalid="ignore"):
        k_ij = support_curvature(p, n, pj)
        k_ik = support_curvature(p, n, pk)
    twice_area = np.linalg.norm(np.cross(c[:, 0], a[:, 0]), axis=1)
    ac = np.einsum("fik,fik->fi", a, c)
    aa = np.einsum("fik,fik->fi", a, a)
    alpha = np.arctan2(twice_area[:, None], ac)
    if valid is not None:
        bad = ~np.asarray(valid, bool)
        n[bad] = 0.0
        k_ij[bad] = k_ik[bad] = 0.0
    k_ij = np.nan_to_num(k_ij, nan=0.0, posinf=0.0, neginf=0.0)
    k_ik = np.nan_to_num(k_ik, nan=0.0, posinf=0.0, neginf=0.0)
    return {"p": p, "n": n, "k_ij": k_ij, "k_ik": k_ik, "twice_area": twice_area,
            "ac": ac, "aa": aa, "alpha": alpha}


# --------------------------------------------------------------------------------------
# Dr.Jit evaluation


def array_types(Float):
    """(Float, Array3, UInt32, Bool) of the Dr.Jit backend and precision of ``Float``."""
    mod = sys.modules[Float.__module__]
    is64 = dr.type_v(Float) == dr.VarType.Float64
    return Float, getattr(mod, "Array3f64" if is64 else "Array3f"), mod.UInt32, mod.Bool


def array4_type(Float):
    """The Array4 type of the Dr.Jit backend and precision of ``Float``."""
    mod = sys.modules[Float.__module__]
    return getattr(mod, "Array4f64" if dr.type_v(Float) == dr.VarType.Float64 else "Array4f")


def pooled(x):
    """A copy of the Dr.Jit array ``x`` written by a kernel, so that it lives in Dr.Jit's own
    memory pool. Arrays built from NumPy are copied into ordinary heap memory; on the LLVM
    backend the pool gives large blocks 2 MB aligned and backed by huge pages
    (``AnonHugePages`` in ``/proc/self/smaps``), and the kernel's random gathers into its
    tables are faster there and do not depend on where the heap put them (docs/performance.md; ``scripts/bench_intersect.py --heap`` measures it). The scatter copies the
    bits exactly."""
    UInt32 = sys.modules[type(x).__module__].UInt32
    out = dr.zeros(type(x), dr.width(x))
    dr.eval(out)
    dr.scatter(out, x, dr.arange(UInt32, dr.width(x)))
    dr.eval(out)
    return out


@dataclasses.dataclass
class PackedRows:
    """Per-row constants packed into one flat Dr.Jit array, gathered four values at a time.

    A kernel reads every constant of the patch (or prism) it tests, so one row each (padded
    to a multiple of four values) lets Dr.Jit fetch it with packet gathers of four consecutive
    values, faster than one gather per value from a separate array per field (docs/performance.md), and a row shares a few cache lines instead of touching one line in each
    of many arrays.

    Build with :meth:`from_blocks` from NumPy arrays with one row each (any trailing shape,
    flattened per row), or :meth:`from_rows`; :meth:`fetch` returns the values of the rows
    asked for as a list of Float arrays, in the order of the blocks' flattened columns, and
    :meth:`packet` one packet of four."""

    data: dr.ArrayBase  # flat Float array, ``packets * 4`` values a row
    width: int      # values per row
    packets: int    # packets of four per row (the stride)
    count: int

    @classmethod
    def from_blocks(cls, blocks, Float):
        cols = np.concatenate([np.asarray(b, np.float64).reshape(len(b), -1) for b in blocks],
                              axis=1)
        return cls.from_rows(cols, Float)

    @classmethod
    def from_rows(cls, rows, Float):
        """From a (count, m) NumPy array; a float32 one keeps its bits (integers stored in
        it with ``view`` survive)."""
        rows = np.asarray(rows)
        dtype = np.float64 if dr.type_v(Float) == dr.VarType.Float64 else np.float32
        packets = -(-rows.shape[1] // 4)
        padded = np.zeros((len(rows), 4 * packets), dtype)
        padded[:, :rows.shape[1]] = rows
        return cls(data=pooled(Float(padded.ravel())), width=rows.shape[1], packets=packets,
                   count=len(rows))

    def packet(self, row, j, active=True):
        """Values 4j .. 4j+3 of the rows ``row`` (an Array4 of the table's precision)."""
        return dr.gather(array4_type(type(self.data)), self.data, row * self.packets + j,
                         active)

    def fetch(self, row, active=True):
        values = []
        for j in range(self.packets):
            v = self.packet(row, j, active)
            values += [v.x, v.y, v.z, v.w]
        return values[:self.width]


def split_values(values, *sizes):
    """Split a flat list (a :meth:`PackedRows.fetch`) into consecutive pieces of the given
    sizes."""
    out, at = [], 0
    for n in sizes:
        out.append(values[at:at + n])
        at += n
    return out


@dataclasses.dataclass
class PatchTable:
    """The per-face table as one packed Dr.Jit array (:class:`PackedRows`), ready for gathers.

    Build it once per mesh and array type with :meth:`from_numpy`; kernels gather the rows
    they need with :meth:`fetch`."""

    rows: PackedRows
    count: int

    @classmethod
    def from_numpy(cls, table, Float):
        rows = PackedRows.from_blocks([table["p"], table["n"], table["k_ij"], table["k_ik"],
                                       table["twice_area"], table["ac"], table["aa"],
                                       table["alpha"]], Float)
        return cls(rows=rows, count=rows.count)

    def fetch(self, face, active=True):
        """Gather the constants of patch ``face`` (a UInt32 array) into a :class:`Patch`."""
        Float = type(self.rows.data)
        _, Array3, _, _ = array_types(Float)
        p, n, k_ij, k_ik, area, ac, aa, alpha = split_values(self.rows.fetch(face, active),
                                                      9, 9, 3, 3, 1, 3, 3, 3)
        vec = lambda v, i: Array3(v[3 * i], v[3 * i + 1], v[3 * i + 2])
        return Patch(p=[vec(p, i) for i in range(3)], n=[vec(n, i) for i in range(3)],
                     k_ij=k_ij, k_ik=k_ik, twice_area=area[0], ac=ac, aa=aa, alpha=alpha)


@dataclasses.dataclass
class Patch:
    """Constants of one patch per lane (see :func:`patch_table` for the fields).

    Every surface construction provides such a class with ``p`` and ``n`` (corner positions
    and normals, which bound the guide field) and a ``jet`` method; the intersection kernel
    only calls ``patch.jet``, so it serves any construction built on the guide field."""

    p: list[dr.ArrayBase]        # 3 Array3: corner positions
    n: list[dr.ArrayBase]        # 3 Array3: corner normals
    k_ij: list[dr.ArrayBase]     # 3 Float each
    k_ik: list[dr.ArrayBase]
    twice_area: dr.ArrayBase     # Float
    ac: list[dr.ArrayBase]
    aa: list[dr.ArrayBase]
    alpha: list[dr.ArrayBase]

    def jet(self, b1, b2, derivatives=True):
        """``(r, dr/db1, dr/db2)`` of this construction; see :func:`surface_jet`."""
        return surface_jet(self, b1, b2, derivatives)

    def point_and_branches(self, b1, b2):
        """``(r, branches)``: the surface point r_s(b) and which root of each corner's
        quadratic it takes (:func:`surface_jet`'s ``branches``). The intersection kernel
        uses it, where a construction provides it, to see where h jumps between two
        points of a ray (:func:`sphere_patch.trace.guide.bracket_root`)."""
        r, _, _, branches = surface_jet(self, b1, b2, False, branches=True)
        return r, branches


def surface_jet(patch: Patch, b1, b2, derivatives=True, branches=False):
    """The surface point r_s(b) and its tangents dr_s/db1, dr_s/db2 (b3 = 1 - b1 - b2).

    Generic over the Dr.Jit array type of ``patch`` (float32 or float64, LLVM or CUDA).
    Derivatives are analytic (chain rule through eqs 12-22), so the kernel that calls this
    inside a symbolic loop needs no AD. The normal of r_s is ``cross(dr1, dr2)``, oriented like
    the face normal (p2 - p1) x (p3 - p1).

    Returns ``(r, dr1, dr2)``; ``dr1`` and ``dr2`` are None when ``derivatives`` is False.
    With ``branches``, also a UInt32 whose bit i says which root of corner i's quadratic
    (guide line against interpolating sphere) is taken: set where its B >= 0. The root
    nearest the triangle switches between the two roots where B changes sign; where the
    other root is not far (a sphere nearly flat, kappa |vg|^2 small, and the guide line
    near tangent: both roots about sqrt(-C / A) from the triangle) h, and the surface,
    jump there: thingi68254.stl, patch 76, corner 1 at kappa 0.012, t from -2.48 to
    +2.45, the surface torn by 0.077 (1e-3 of the diagonal) along that curve.
    """
    b = [b1, b2, 1.0 - b1 - b2]
    # Parameter directions: d/db1 moves weight from corner 3 to corner 1, d/db2 from 3 to 2.
    dirs = [(1.0, 0.0, -1.0), (0.0, 1.0, -1.0)] if derivatives else []
    P, N = patch.p, patch.n

    g = b[0] * N[0] + b[1] * N[1] + b[2] * N[2]          # guide vector vg(p)
    gg = dr.squared_norm(g)
    dg = [db[0] * N[0] + db[1] * N[1] + db[2] * N[2] for db in dirs]

    h = 0.0
    dh = [0.0 for _ in dirs]
    UInt = dr.uint32_array_t(type(b1)) if branches else None
    code = UInt(0) if branches else None
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        c, a = P[j] - P[i], P[k] - P[i]
        d = b[j] * c + b[k] * a                          # p - p_i, without cancellation
        dd2 = dr.squared_norm(d)
        # Angle of p seen from p_i, measured from edge ik towards edge ij (eq 12).
        x = b[j] * patch.ac[i] + b[k] * patch.aa[i]
        y = b[j] * patch.twice_area
        theta = dr.atan2(y, x)
        alpha = patch.alpha[i]
        ok_alpha = alpha > 0
        u = dr.select(ok_alpha, theta / dr.select(ok_alpha, alpha, 1.0), 0.0)
        dk_du = patch.k_ij[i] - patch.k_ik[i]
        kap = patch.k_ik[i] + dk_du * u                   # interpolating sphere (eq 13-15)

        # Guide line x = p + t vg against sphere  kap |x - p_i|^2 - 2 n_i.(x - p_i) = 0.
        ng, dg_ = dr.dot(N[i], g), dr.dot(d, g)
        A = kap * gg
        B = 2.0 * (kap * dg_ - ng)
        C = kap * dd2 - 2.0 * dr.dot(N[i], d)
        raw_disc = B * B - 4.0 * A * C
        # Where the guide line misses the sphere (a corner normal far from the face's: the
        # guide field nearly folds) the clamp takes the point nearest it, t = -2C/B.
        disc = dr.maximum(raw_disc, 0.0)
        q = -0.5 * (B + dr.select(B >= 0, 1.0, -1.0) * dr.sqrt(disc))
        ok_q = q != 0
        t = dr.select(ok_q, C / dr.select(ok_q, q, 1.0), 0.0)   # root nearest the triangle
        h += b[i] * t
        if branches:
            code = code | dr.select(B >= 0, UInt(1 << i), UInt(0))

        if derivatives:
            denom = 2.0 * A * t + B                           # dF/dt of the quadratic
            ok_den = denom != 0
            inv_den = dr.select(ok_den, 1.0 / dr.select(ok_den, denom, 1.0), 0.0)
            ok_d = dd2 > 0
            inv_dd2 = dr.select(ok_d, 1.0 / dr.select(ok_d, dd2, 1.0), 0.0)
            for m, db in enumerate(dirs):
                ddm = db[j] * c + db[k] * a
                # d theta = S (b_k db_j - b_j db_k) / |d|^2  (from atan2(y, x), x^2+y^2 = aa |d|^2)
                dtheta = patch.twice_area * (b[k] * db[j] - b[j] * db[k]) * inv_dd2
                dkap = dk_du * dr.select(ok_alpha, dtheta / dr.select(ok_alpha, alpha, 1.0), 0.0)
                dA = dkap * gg + 2.0 * kap * dr.dot(g, dg[m])
                dB = 2.0 * (dkap * dg_ + kap * (dr.dot(ddm, g) + dr.dot(d, dg[m])) - dr.dot(N[i], dg[m]))
                dC = dkap * dd2 + 2.0 * kap * dr.dot(d, ddm) - 2.0 * dr.dot(N[i], ddm)
                dt = -(dA * t * t + dB * t + dC) * inv_den
                # The implicit derivative holds on the sphere only; where the clamp applies,
                # the derivative of t = C / q itself, q = -B/2: Newton with the implicit one
                # there steps the wrong way and loses roots next to the clamped region.
                dt_clamped = (dC + 0.5 * t * dB) * dr.select(ok_q, 1.0 / dr.select(ok_q, q, 1.0), 0.0)
                dt = dr.select(raw_disc < 0, dt_clamped, dt)
                dh[m] += db[i] * t + b[i] * dt

    p = P[0] + b[1] * (P[1] - P[0]) + b[2] * (P[2] - P[0])
    r = p + h * g
    if not derivatives:
        return (r, None, None, code) if branches else (r, None, None)
    tangents = []
    for m, db in enumerate(dirs):
        dp = db[0] * P[0] + db[1] * P[1] + db[2] * P[2]
        tangents.append(dp + dh[m] * g + h * dg[m])
    if branches:
        return r, tangents[0], tangents[1], code
    return r, tangents[0], tangents[1]


def surface_normal(patch: Patch, dr1, dr2):
    """Unit normal from the two tangents. Where they are parallel (a fold, or a dropped
    degenerate face) the mean vertex normal, or +z, stands in, so no NaN escapes."""
    Array3 = type(dr1)
    nrm = dr.cross(dr1, dr2)
    length = dr.norm(nrm)
    # Dropped (zero-area) faces have zero normals in the table and no tangent plane: +z.
    fallback = patch.n[0] + patch.n[1] + patch.n[2]
    fb_len = dr.norm(fallback)
    fallback = dr.select(fb_len > 0, fallback / dr.select(fb_len > 0, fb_len, 1.0),
                         Array3(0.0, 0.0, 1.0))
    ok = length > 0
    return dr.select(ok, nrm / dr.select(ok, length, 1.0), fallback)


#: Surface constructions by name: ``(table builder, Dr.Jit table class)``. The builder maps
#: ``(vertices, faces, normals, valid)`` to a dict of NumPy arrays; the class's
#: ``from_numpy(table, Float)`` makes the Dr.Jit table whose ``fetch`` returns patches with a
#: ``jet`` method. "paper" is exactly the paper's construction; other modules may add theirs.
CONSTRUCTIONS = {"paper": (patch_table, PatchTable)}
