"""Analytic reference surfaces and generators of their meshes with exact vertex normals.

Each reference knows, for points ``x`` (n, 3), NumPy in and out:

``distance(x)``         unsigned distance to the surface (closest point), exact;
``closest(x)``          the closest point of the surface;
``normal(x, hint)``     the unit outward normal at the closest point (``hint`` (n, 3): points
                        that pick the azimuth where the closest point has no normal, the
                        cone's apex);
``line_hit(o, d)``      the parameter t of the point of the surface on the line ``o + t d``
                        nearest to ``o`` (NaN where the line misses);
``mesh(level)``         ``(vertices, faces, normals)`` of the mesh at refinement ``level``
                        (level 0 is the coarse mesh of the study; every level halves the edge
                        length), faces counter-clockwise seen from outside;
``sample(n, rng)``      ``(points, normals)`` of n random points on the surface (for tests).

``M`` is the largest diameter used to normalise errors (the paper's eq 23).

Surfaces: the open cylinder and the cone are the lateral surfaces only (no caps, no base).
For :meth:`line_hit` they are extended (the infinite cylinder, the whole lower nappe of the
cone), so that guide lines near their rims still meet them.
"""

from __future__ import annotations

import numpy as np

from ..surface.geometry import unit

__all__ = ["Reference", "Cylinder", "Cone", "Torus", "Sphere", "Ellipsoid", "REFERENCES",
           "quadratic_roots_nearest"]


def _dot(a, b):
    return np.einsum("...k,...k->...", a, b)


def quadratic_roots_nearest(A, B, C, valid=None):
    """The root of ``A t^2 + B t + C = 0`` nearest to 0 (NaN where none is real, or none
    passes ``valid(t)``). Stable: ``q = -(B + sign(B) sqrt(D)) / 2``, roots ``q / A`` and
    ``C / q``; a vanishing A leaves the linear root."""
    A, B, C = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (A, B, C)))
    D = B * B - 4 * A * C
    real = D >= 0
    sq = np.sqrt(np.where(real, D, 0.0))
    q = -0.5 * (B + np.where(B >= 0, 1.0, -1.0) * sq)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where(A != 0, q / np.where(A != 0, A, 1.0), np.nan)
        t2 = np.where(q != 0, C / np.where(q != 0, q, 1.0), np.where(C == 0, 0.0, np.nan))
    out = []
    for t in (t1, t2):
        t = np.where(real, t, np.nan)
        if valid is not None:
            with np.errstate(invalid="ignore"):
                t = np.where(valid(t), t, np.nan)
        out.append(t)
    t1, t2 = out
    pick2 = np.isnan(t1) | (np.abs(t2) < np.abs(t1))
    return np.where(pick2, t2, t1)


class Reference:
    name = "?"
    label = "?"
    M = 1.0

    def distance(self, x):
        return np.linalg.norm(np.asarray(x, dtype=np.float64) - self.closest(x), axis=-1)

    def closest(self, x):
        raise NotImplementedError

    def normal(self, x, hint=None):
        raise NotImplementedError

    def line_hit(self, o, d):
        raise NotImplementedError

    def distance_normal(self, x, hint=None):
        """``(distance(x), normal(x, hint))`` in one pass (overridden where that saves work)."""
        return self.distance(x), self.normal(x, hint)

    def mesh(self, level: int = 0):
        raise NotImplementedError

    def sample(self, n, rng):
        raise NotImplementedError

    def params(self) -> str:
        """The parameters, in words, for table headers."""
        raise NotImplementedError


def _quad_grid(n_around, n_along, closed_along):
    """Faces of an (n_along+1 or n_along) x n_around vertex grid, vertex id j * n_around + i,
    every quad (i, j) (i+1, j) (i+1, j+1) (i, j+1) split along (i, j)-(i+1, j+1)."""
    rows = n_along if closed_along else n_along - 1
    i, j = np.meshgrid(np.arange(n_around), np.arange(rows), indexing="ij")
    i, j = i.ravel(), j.ravel()
    i1 = (i + 1) % n_around
    j1 = (j + 1) % n_along if closed_along else j + 1
    v = lambda a, b: b * n_around + a
    t1 = np.stack([v(i, j), v(i1, j), v(i1, j1)], axis=1)
    t2 = np.stack([v(i, j), v(i1, j1), v(i, j1)], axis=1)
    return np.concatenate([t1, t2])


class Cylinder(Reference):
    """Open cylinder x^2 + y^2 = R^2, -h/2 <= z <= h/2 (no caps)."""

    name = "cylinder"
    label = "cylinder"

    def __init__(self, radius=1.0, height=2.0, sections=8, rings=1):
        self.R, self.H = float(radius), float(height)
        self.sections, self.rings = int(sections), int(rings)
        self.M = 2 * self.R

    def params(self):
        return f"R = {self.R:g}, height {self.H:g}, {self.sections} sections x {self.rings} ring, no caps, M = {self.M:g}"

    def closest(self, x):
        x = np.asarray(x, dtype=np.float64)
        rho = np.hypot(x[..., 0], x[..., 1])
        phi = np.arctan2(x[..., 1], x[..., 0])
        z = np.clip(x[..., 2], -self.H / 2, self.H / 2)
        return np.stack([self.R * np.cos(phi), self.R * np.sin(phi), z], axis=-1)

    def distance(self, x):
        x = np.asarray(x, dtype=np.float64)
        rho = np.hypot(x[..., 0], x[..., 1])
        dz = np.maximum(np.abs(x[..., 2]) - self.H / 2, 0.0)
        return np.hypot(rho - self.R, dz)

    def normal(self, x, hint=None):
        x = np.asarray(x, dtype=np.float64)
        phi = np.arctan2(x[..., 1], x[..., 0])
        return np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=-1)

    def line_hit(self, o, d):
        A = d[..., 0] ** 2 + d[..., 1] ** 2
        B = 2 * (o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1])
        C = o[..., 0] ** 2 + o[..., 1] ** 2 - self.R ** 2
        return quadratic_roots_nearest(A, B, C)

    def mesh(self, level=0):
        n, m = self.sections * 2 ** level, self.rings * 2 ** level
        phi = 2 * np.pi * np.arange(n) / n
        z = np.linspace(-self.H / 2, self.H / 2, m + 1)
        P, Z = np.meshgrid(phi, z)                   # row j = ring, column i = section
        P, Z = P.ravel(), Z.ravel()
        v = np.stack([self.R * np.cos(P), self.R * np.sin(P), Z], axis=1)
        nrm = np.stack([np.cos(P), np.sin(P), np.zeros_like(P)], axis=1)
        return v, _quad_grid(n, m + 1, closed_along=False), nrm

    def sample(self, n, rng):
        phi = rng.uniform(0, 2 * np.pi, n)
        z = rng.uniform(-self.H / 2, self.H / 2, n)
        x = np.stack([self.R * np.cos(phi), self.R * np.sin(phi), z], axis=1)
        return x, self.normal(x)


class Cone(Reference):
    """Cone: base circle radius R at z = 0, apex at z = H; the lateral surface only.

    ``apex="faces"``: every face's apex corner is its own vertex, with the cone's normal along
    the face's middle generator (the cone has no normal at its apex; the slant edges crack).
    ``apex="axis"``: one apex vertex with the normal along the axis, +z."""

    name = "cone"
    label = "cone"

    def __init__(self, radius=1.0, height=2.0, sections=8, apex="faces"):
        if apex not in ("faces", "axis"):
            raise ValueError("apex must be 'faces' or 'axis'")
        self.R, self.H, self.sections, self.apex = float(radius), float(height), int(sections), apex
        self.M = 2 * self.R
        self.k = self.R / self.H
        if apex == "axis":
            self.name, self.label = "cone-axis", "cone, apex normal on the axis"
        else:
            self.label = "cone, apex normal per face"

    def params(self):
        how = "one apex normal along the axis" if self.apex == "axis" else \
            "apex split per face, normal along the face's middle generator"
        return f"R = {self.R:g}, height {self.H:g}, {self.sections} base vertices + apex ({how}), no base, M = {self.M:g}"

    def _generator_normal(self, phi):
        s = np.hypot(self.H, self.R)
        return np.stack([self.H * np.cos(phi) / s, self.H * np.sin(phi) / s,
                         np.full_like(phi, self.R / s)], axis=-1)

    def _project(self, x):
        """Closest point in the (rho, z) half-plane on the generator from (R, 0) to (0, H):
        the segment parameter s in [0, 1] (0 at the base, 1 at the apex)."""
        rho = np.hypot(x[..., 0], x[..., 1])
        e = np.array([-self.R, self.H])
        s = ((rho - self.R) * e[0] + x[..., 2] * e[1]) / (e @ e)
        return np.clip(s, 0.0, 1.0)

    def closest(self, x):
        x = np.asarray(x, dtype=np.float64)
        s = self._project(x)
        phi = np.arctan2(x[..., 1], x[..., 0])
        rho_c = self.R * (1 - s)
        return np.stack([rho_c * np.cos(phi), rho_c * np.sin(phi), self.H * s], axis=-1)

    def distance(self, x):
        x = np.asarray(x, dtype=np.float64)
        rho = np.hypot(x[..., 0], x[..., 1])
        s = self._project(x)
        return np.hypot(rho - self.R * (1 - s), x[..., 2] - self.H * s)

    def normal(self, x, hint=None):
        x = np.asarray(x, dtype=np.float64)
        rho = np.hypot(x[..., 0], x[..., 1])
        phi = np.arctan2(x[..., 1], x[..., 0])
        if hint is not None:
            hint = np.asarray(hint, dtype=np.float64)
            phi = np.where(rho > 1e-9 * self.R, phi, np.arctan2(hint[..., 1], hint[..., 0]))
        return self._generator_normal(phi)

    def line_hit(self, o, d):
        k2 = self.k ** 2
        A = d[..., 0] ** 2 + d[..., 1] ** 2 - k2 * d[..., 2] ** 2
        B = 2 * (o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1] + k2 * (self.H - o[..., 2]) * d[..., 2])
        C = o[..., 0] ** 2 + o[..., 1] ** 2 - k2 * (self.H - o[..., 2]) ** 2
        tol = 1e-12 * self.H
        return quadratic_roots_nearest(A, B, C, valid=lambda t: o[..., 2] + t * d[..., 2] <= self.H + tol)

    def mesh(self, level=0):
        n, m = self.sections * 2 ** level, 2 ** level
        phi = 2 * np.pi * np.arange(n) / n
        frac = np.arange(m) / m                            # rings 0..m-1 (the apex is ring m)
        P, Fr = np.meshgrid(phi, frac)
        P, Fr = P.ravel(), Fr.ravel()
        rho = self.R * (1 - Fr)
        v = np.stack([rho * np.cos(P), rho * np.sin(P), self.H * Fr], axis=1)
        nrm = self._generator_normal(P)
        faces = [_quad_grid(n, m, closed_along=False)] if m > 1 else []
        top = (m - 1) * n + np.arange(n)
        top1 = (m - 1) * n + (np.arange(n) + 1) % n
        base_count = len(v)
        if self.apex == "faces":
            mid = 2 * np.pi * (np.arange(n) + 0.5) / n
            v = np.concatenate([v, np.tile([0.0, 0.0, self.H], (n, 1))])
            nrm = np.concatenate([nrm, self._generator_normal(mid)])
            apex = base_count + np.arange(n)
        else:
            v = np.concatenate([v, [[0.0, 0.0, self.H]]])
            nrm = np.concatenate([nrm, [[0.0, 0.0, 1.0]]])
            apex = np.full(n, base_count)
        faces.append(np.stack([top, top1, apex], axis=1))
        return v, np.concatenate(faces), nrm

    def sample(self, n, rng):
        phi = rng.uniform(0, 2 * np.pi, n)
        s = rng.uniform(0, 1, n)
        x = np.stack([self.R * (1 - s) * np.cos(phi), self.R * (1 - s) * np.sin(phi), self.H * s], 1)
        return x, self._generator_normal(phi)


class Torus(Reference):
    """Torus around the z axis: ring radius R, tube radius r."""

    name = "torus"
    label = "torus"

    def __init__(self, R=2.0, r=1.0, around=8, tube=6):
        self.R, self.r, self.around, self.tube = float(R), float(r), int(around), int(tube)
        self.M = 2 * (self.R + self.r)

    def params(self):
        return f"R = {self.R:g}, r = {self.r:g}, {self.around} sections around the ring x {self.tube} around the tube, M = {self.M:g}"

    def _core(self, x):
        rho = np.hypot(x[..., 0], x[..., 1])
        safe = np.where(rho > 0, rho, 1.0)
        cx = np.where(rho > 0, self.R * x[..., 0] / safe, self.R)
        cy = np.where(rho > 0, self.R * x[..., 1] / safe, 0.0)
        return np.stack([cx, cy, np.zeros_like(rho)], axis=-1)

    def sdf(self, x):
        rho = np.hypot(x[..., 0], x[..., 1])
        return np.hypot(rho - self.R, x[..., 2]) - self.r

    def closest(self, x):
        x = np.asarray(x, dtype=np.float64)
        c = self._core(x)
        return c + self.r * unit(x - c)

    def distance(self, x):
        return np.abs(self.sdf(np.asarray(x, dtype=np.float64)))

    def normal(self, x, hint=None):
        x = np.asarray(x, dtype=np.float64)
        return unit(x - self._core(x))

    def line_hit(self, o, d, iterations=40):
        """Safeguarded Newton on the signed distance along the line, from t = 0 (the method's
        own point): the signed distance is smooth with unit gradient away from the core
        circle, so this finds the nearby root. NaN where it does not converge."""
        t = np.zeros(o.shape[:-1])
        dn = np.linalg.norm(d, axis=-1)
        step_cap = 0.25 * self.r / np.where(dn > 0, dn, 1.0)
        for _ in range(iterations):
            x = o + t[..., None] * d
            f = self.sdf(x)
            if not np.any(np.abs(f) > 1e-14 * self.M):   # every line has converged
                break
            slope = _dot(self.normal(x), d)
            ok = np.abs(slope) > 1e-12
            step = np.where(ok, f / np.where(ok, slope, 1.0), 0.0)
            t = t - np.clip(step, -step_cap, step_cap)
        x = o + t[..., None] * d
        converged = np.abs(self.sdf(x)) <= 1e-12 * self.M
        return np.where(converged, t, np.nan)

    def mesh(self, level=0):
        n, m = self.around * 2 ** level, self.tube * 2 ** level
        phi = 2 * np.pi * np.arange(n) / n
        theta = 2 * np.pi * np.arange(m) / m
        TH, PH = np.meshgrid(theta, phi, indexing="ij")   # vertex id = j * n + i
        PH, TH = PH.ravel(), TH.ravel()
        nrm = np.stack([np.cos(TH) * np.cos(PH), np.cos(TH) * np.sin(PH), np.sin(TH)], axis=1)
        v = np.stack([self.R * np.cos(PH), self.R * np.sin(PH), np.zeros_like(PH)], axis=1) + self.r * nrm
        return v, _quad_grid(n, m, closed_along=True), nrm

    def angles(self, x):
        """(phi around the ring, theta around the tube) of points, in [0, 2 pi)."""
        phi = np.mod(np.arctan2(x[..., 1], x[..., 0]), 2 * np.pi)
        rho = np.hypot(x[..., 0], x[..., 1])
        theta = np.mod(np.arctan2(x[..., 2], rho - self.R), 2 * np.pi)
        return phi, theta

    def sample(self, n, rng):
        phi = rng.uniform(0, 2 * np.pi, n)
        theta = rng.uniform(0, 2 * np.pi, n)
        nrm = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], 1)
        x = np.stack([self.R * np.cos(phi), self.R * np.sin(phi), np.zeros(n)], 1) + self.r * nrm
        return x, nrm


class Ellipsoid(Reference):
    """Ellipsoid x^2/a^2 + y^2/b^2 + z^2/c^2 = 1 (a >= b >= c), meshed as a scaled icosphere.
    With a = b = c it is the sphere."""

    name = "ellipsoid"
    label = "ellipsoid"

    def __init__(self, axes=(1.0, 0.7, 0.5), subdivisions=1):
        e = np.asarray(axes, dtype=np.float64)
        if not (e[0] >= e[1] >= e[2] > 0):
            raise ValueError("semi-axes must be ordered a >= b >= c > 0")
        self.e = e
        self.subdivisions = int(subdivisions)
        self.M = 2 * float(e[0])

    def params(self):
        a, b, c = self.e
        return (f"semi-axes ({a:g}, {b:g}, {c:g}), icosphere of {20 * 4 ** self.subdivisions} "
                f"triangles scaled, M = {self.M:g}")

    def _lambda(self, y):
        """The Lagrange parameter of the closest point: the root lam > -c^2 of
        F(lam) = sum (e_i y_i / (e_i^2 + lam))^2 = 1 (F decreasing), by Newton safeguarded
        with bisection in the bracket [e_c |y_c| - c^2, |e * y| - c^2] (Eberly's bounds)."""
        e2 = self.e ** 2
        ay = np.abs(y)
        c2 = e2[2]
        lo = self.e[2] * ay[..., 2] - c2
        hi = np.linalg.norm(self.e * ay, axis=-1) - c2
        hi = np.maximum(hi, lo)
        # First-order start: the algebraic distance over the gradient.
        g = np.sum(y * y / e2, axis=-1) - 1
        grad2 = np.sum((y / e2) ** 2, axis=-1)
        lam = np.clip(g / (2 * np.where(grad2 > 0, grad2, 1.0)), lo, hi)
        for _ in range(60):
            den = e2 + lam[..., None]
            den = np.where(den > 0, den, 1e-300)
            term = self.e * ay / den
            F = np.sum(term * term, axis=-1) - 1
            dF = -2 * np.sum(term * term / den, axis=-1)
            lo = np.where(F > 0, lam, lo)
            hi = np.where(F <= 0, lam, hi)
            new = lam - np.where(dF < 0, F / np.where(dF < 0, dF, -1.0), 0.0)
            bad = ~((new >= lo) & (new <= hi))
            new = np.where(bad, 0.5 * (lo + hi), new)
            done = not np.any(np.abs(new - lam) > 1e-15 * (1 + np.abs(lam)))
            lam = new
            if done:
                break
        return lam

    def closest(self, x):
        x = np.asarray(x, dtype=np.float64)
        lam = self._lambda(x)
        e2 = self.e ** 2
        return e2 * x / (e2 + lam[..., None])

    def normal(self, x, hint=None):
        return unit(self.closest(x) / self.e ** 2)

    def distance_normal(self, x, hint=None):
        x = np.asarray(x, dtype=np.float64)
        c = self.closest(x)
        return np.linalg.norm(x - c, axis=-1), unit(c / self.e ** 2)

    def line_hit(self, o, d):
        A = np.sum(d * d / self.e ** 2, axis=-1)
        B = 2 * np.sum(o * d / self.e ** 2, axis=-1)
        C = np.sum(o * o / self.e ** 2, axis=-1) - 1
        return quadratic_roots_nearest(A, B, C)

    def mesh(self, level=0):
        import trimesh

        ico = trimesh.creation.icosphere(subdivisions=self.subdivisions + level)
        u = unit(np.asarray(ico.vertices, dtype=np.float64))
        v = u * self.e
        return v, np.asarray(ico.faces, dtype=np.int64), unit(v / self.e ** 2)

    def sample(self, n, rng):
        u = unit(rng.normal(size=(n, 3)))
        x = u * self.e
        return x, unit(x / self.e ** 2)


class Sphere(Ellipsoid):
    """Unit sphere, meshed as an icosphere (80 triangles at level 0) with radial normals."""

    name = "sphere"
    label = "sphere"

    def __init__(self, radius=1.0, subdivisions=1):
        super().__init__((radius,) * 3, subdivisions)
        self.radius = float(radius)

    def params(self):
        return f"radius {self.radius:g}, icosphere of {20 * 4 ** self.subdivisions} triangles, M = {self.M:g}"

    def closest(self, x):
        x = np.asarray(x, dtype=np.float64)
        return self.radius * unit(x)

    def distance(self, x):
        return np.abs(np.linalg.norm(np.asarray(x, dtype=np.float64), axis=-1) - self.radius)

    def normal(self, x, hint=None):
        return unit(np.asarray(x, dtype=np.float64))

    distance_normal = Reference.distance_normal


def REFERENCES():
    """The study's surfaces, in table order (fresh objects)."""
    return [Cylinder(), Cone(apex="faces"), Cone(apex="axis"), Torus(), Sphere(), Ellipsoid()]
