/*
    intersect.h -- a ray against one bounding prism of a patch: the nearest root of
    r_s(b) = o + t d by Newton iteration, started inside the prism.

    A pure function of (ray, prism record, patch record), generic over the value type: Embree
    calls it, in double packets, for every prism whose box a ray crosses (the native shape),
    and it is the per-primitive solve of sphere_patch/native/reference.py's NumPy twin.

    Why it cannot leak: the prisms of a patch hold its surface (sphere_patch/hulls.py), so a
    ray that meets the surface crosses the prism that holds that point, and Embree tests that
    prism. Inside a thin prism the surface is nearly the plane of its corners and Newton,
    started where the ray enters, meets that plane, and leaves, converges to the crossing in a
    few steps. Any root it finds is a true point of the surface (b anywhere in the patch), so
    Embree's nearest-hit rule keeps the nearest over all prisms.
*/

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <tuple>

#include "surface.h"

namespace spherepatch {

/// Values of one prism row (the ``prisms`` tensor); positions relative to its patch's corner 0.
enum PrismColumn : int {
    PrismPatch = 0,    ///< the patch (row of ``patches``), an integer stored exactly
    PrismBary = 1,     ///< (b1, b2) of the sub-triangle's three corners in the patch (3 x 2)
    PrismCorners = 7,  ///< bottom B_0..2, then top T_0..2 (6 x 3)
    PrismPlane = 25,   ///< unit normal (3) and offset of the plane through the surface corners
    PrismMap1 = 29,    ///< x -> b1 of the projection onto that plane: coefficients (3), constant
    PrismMap2 = 33,    ///< likewise x -> b2
    PrismFaces = 37,   ///< the 8 triangles of the closed prism: 24 corner indices, 3 bits each,
                       ///< 8 to a value (3 values)
    PrismWidth = 40
};

/// Newton steps from the plane start, and from the entry and exit starts.
constexpr int NewtonSteps = 12;
constexpr int EdgeSteps = 8;
/// A root is accepted when |r_s(b) - (o + t d)| is below this fraction of the prism's size.
constexpr double Converged = 1e-9;
/// ... and b lies in the patch grown by this (so that roots on shared edges are closed from
/// both sides).
constexpr double EdgeTolerance = 1e-7;
/// Largest Newton step in b (patch barycentrics), relative to the sub-triangle's size.
constexpr double TrustStep = 0.5;
/// A start is given up once its iterate leaves the sub-triangle by this many of its own
/// sizes, or the ray's crossing of the prism by one prism diameter: the root it heads for,
/// if any, lies in another prism, which Embree tests too.
constexpr double GiveUp = 1.0;
/// Below this |cos| between the ray and the surface at the root found from the plane start,
/// the ray may meet the piece twice: the start from the entry looks for a nearer root.
constexpr double GrazingCos = 0.25;
/// The ray's crossing of the prism, found on its 8 triangles grown by this (barycentric).
constexpr double ClipTolerance = 1e-4;
/// ... and that interval widened by this fraction of the prism's diameter on both sides.
constexpr double ClipPad = 1e-3;

/// The unpacked constant of a prism row (scalars: Embree tests one prism per call).
struct PrismGeometry {
    double bary[3][2];
    double corner[6][3];
    double plane[4], map1[4], map2[4];
    int faces[8][3];
    double diameter, sub_size;
    double local[2][3];   ///< (b1, b2) -> the sub-triangle's own barycentrics of corners 1, 2
    double slab[2];       ///< the corners' least and greatest distance from ``plane``
    double lo[3], hi[3];  ///< the corners' box
    uint32_t patch;

    static PrismGeometry from(const double *row) {
        PrismGeometry g;
        for (int a = 0; a < 3; ++a)
            for (int c = 0; c < 2; ++c)
                g.bary[a][c] = row[PrismBary + 2 * a + c];
        for (int a = 0; a < 6; ++a)
            for (int c = 0; c < 3; ++c)
                g.corner[a][c] = row[PrismCorners + 3 * a + c];
        for (int c = 0; c < 4; ++c) {
            g.plane[c] = row[PrismPlane + c];
            g.map1[c] = row[PrismMap1 + c];
            g.map2[c] = row[PrismMap2 + c];
        }
        // 24 indices of 3 bits, 8 indices (24 bits) to a value
        for (int idx = 0; idx < 24; ++idx) {
            uint32_t word = (uint32_t) row[PrismFaces + idx / 8];
            g.faces[idx / 3][idx % 3] = (int) ((word >> (3 * (idx % 8))) & 7u);
        }
        double dmax = 0.0;
        for (int a = 0; a < 6; ++a)
            for (int b = a + 1; b < 6; ++b) {
                double s = 0.0;
                for (int c = 0; c < 3; ++c)
                    s += (g.corner[a][c] - g.corner[b][c]) * (g.corner[a][c] - g.corner[b][c]);
                dmax = std::max(dmax, s);
            }
        g.diameter = std::sqrt(dmax);
        double s = 0.0;
        for (int a = 0; a < 3; ++a) {
            int b = (a + 1) % 3;
            s = std::max(s, std::max(std::abs(g.bary[a][0] - g.bary[b][0]),
                                     std::abs(g.bary[a][1] - g.bary[b][1])));
        }
        g.sub_size = s;
        g.patch = (uint32_t) row[PrismPatch];
        g.slab[0] = dr::Infinity<double>; g.slab[1] = -dr::Infinity<double>;
        for (int c = 0; c < 3; ++c) { g.lo[c] = dr::Infinity<double>; g.hi[c] = -dr::Infinity<double>; }
        for (int a = 0; a < 6; ++a) {
            double dist = g.plane[0] * g.corner[a][0] + g.plane[1] * g.corner[a][1] +
                          g.plane[2] * g.corner[a][2] - g.plane[3];
            g.slab[0] = std::min(g.slab[0], dist);
            g.slab[1] = std::max(g.slab[1], dist);
            for (int c = 0; c < 3; ++c) {
                g.lo[c] = std::min(g.lo[c], g.corner[a][c]);
                g.hi[c] = std::max(g.hi[c], g.corner[a][c]);
            }
        }
        // lambda = A^-1 (b - bary[0]), A = [bary[1] - bary[0], bary[2] - bary[0]]
        double a11 = g.bary[1][0] - g.bary[0][0], a12 = g.bary[2][0] - g.bary[0][0],
               a21 = g.bary[1][1] - g.bary[0][1], a22 = g.bary[2][1] - g.bary[0][1];
        double det = a11 * a22 - a12 * a21, inv = det != 0.0 ? 1.0 / det : 0.0;
        g.local[0][0] = a22 * inv;  g.local[0][1] = -a12 * inv;
        g.local[1][0] = -a21 * inv; g.local[1][1] = a11 * inv;
        for (int r = 0; r < 2; ++r)
            g.local[r][2] = -(g.local[r][0] * g.bary[0][0] + g.local[r][1] * g.bary[0][1]);
        return g;
    }
};

/// Whether any lane of ``m`` is set; always true for JIT arrays, which run every branch.
template <typename Mask> bool any_lane(const Mask &m) {
    if constexpr (dr::is_jit_v<Mask>)
        return true;
    else
        return dr::any_nested(m);
}

template <typename Value> struct PrismHit {
    dr::mask_t<Value> valid;
    Value t, b1, b2;
};

/// Where the line o + t d crosses the closed prism: the smallest and largest t over its 8
/// (slightly grown) triangles, and whether it crosses at all.
template <typename Value>
std::tuple<dr::mask_t<Value>, Value, Value>
clip_prism(const PrismGeometry &g, const dr::Array<Value, 3> &o, const dr::Array<Value, 3> &d) {
    using Vector3 = dr::Array<Value, 3>;
    using Mask = dr::mask_t<Value>;
    Value t_lo(dr::Infinity<double>), t_hi(-dr::Infinity<double>);
    Mask any(false);
    for (int f = 0; f < 8; ++f) {
        const double *c0 = g.corner[g.faces[f][0]], *c1 = g.corner[g.faces[f][1]],
                     *c2 = g.corner[g.faces[f][2]];
        Vector3 p0(c0[0], c0[1], c0[2]);
        Vector3 e1(c1[0] - c0[0], c1[1] - c0[1], c1[2] - c0[2]);
        Vector3 e2(c2[0] - c0[0], c2[1] - c0[1], c2[2] - c0[2]);
        Vector3 pv = dr::cross(d, e2);
        Value det = dr::dot(e1, pv);
        Value inv = safe_div(Value(1.0), det);
        Vector3 tv = o - p0;
        Value u = dr::dot(tv, pv) * inv;
        Vector3 qv = dr::cross(tv, e1);
        Value v = dr::dot(d, qv) * inv;
        Value t = dr::dot(e2, qv) * inv;
        Mask hit = (det != 0.0) && (u >= -ClipTolerance) && (v >= -ClipTolerance) &&
                   (u + v <= 1.0 + ClipTolerance);
        t_lo = dr::select(hit, dr::minimum(t_lo, t), t_lo);
        t_hi = dr::select(hit, dr::maximum(t_hi, t), t_hi);
        any |= hit;
    }
    return { any, t_lo, t_hi };
}

/// Newton iteration on F(b1, b2, t) = r_s(b) - (o + t d) from (b1, b2, t); ``done`` marks the
/// lanes that converged, with the root in (b1, b2, t).
template <typename Value>
dr::mask_t<Value> newton(const Patch<Value> &P, const PrismGeometry &g,
                         const dr::Array<Value, 3> &o, const dr::Array<Value, 3> &d,
                         Value &b1, Value &b2, Value &t, const Value &tol2,
                         const Value &t_lo, const Value &t_hi, dr::mask_t<Value> active,
                         dr::Array<Value, 3> *normal = nullptr, int steps = NewtonSteps) {
    double max_db = TrustStep * dr::maximum(g.sub_size, 1e-6);
    using Vector3 = dr::Array<Value, 3>;
    using Mask = dr::mask_t<Value>;
    Mask done(false);
    for (int it = 0; it < steps; ++it) {
        if constexpr (!dr::is_jit_v<Value>) {
            if (dr::none(active))
                break;
        }
        Jet<Value> J = surface_jet(P, b1, b2, true);
        Vector3 F = J.r - dr::fmadd(d, Vector3(t), o);
        Mask conv = active && (dr::squared_norm(F) <= tol2);
        done |= conv;
        if (normal)   // the tangent plane at the root, from the jet that accepted it
            *normal = dr::select(conv, dr::cross(J.r1, J.r2), *normal);
        active &= !conv;
        // Solve [r1 r2 -d] (db1 db2 dt) = -F by Cramer's rule.
        Vector3 nd = -d;
        Vector3 c23 = dr::cross(J.r2, nd);
        Value det = dr::dot(J.r1, c23);
        Value inv = safe_div(Value(1.0), det);
        Value x1 = -dr::dot(F, c23) * inv;
        Value x2 = -dr::dot(J.r1, dr::cross(F, nd)) * inv;
        Value x3 = -dr::dot(J.r1, dr::cross(J.r2, F)) * inv;
        // A trust region in b: the step is scaled down, direction kept.
        Value big = dr::maximum(dr::maximum(dr::abs(x1), dr::abs(x2)), dr::abs(x1 + x2));
        Value scale = dr::select(big > max_db, max_db / big, Value(1.0));
        active &= det != 0.0;
        b1 = dr::select(active, b1 + scale * x1, b1);
        b2 = dr::select(active, b2 + scale * x2, b2);
        t = dr::select(active, t + scale * x3, t);
        Value l1 = g.local[0][0] * b1 + g.local[0][1] * b2 + g.local[0][2];
        Value l2 = g.local[1][0] * b1 + g.local[1][1] * b2 + g.local[1][2];
        active &= (l1 >= -GiveUp) && (l2 >= -GiveUp) && (1.0 - l1 - l2 >= -GiveUp) &&
                  (t >= t_lo) && (t <= t_hi);
    }
    return done;
}

/**
 * The nearest root in [0, maxt] that a ray (o relative to the patch's corner 0) has with the
 * patch, found from starts inside prism ``g``: where the ray enters the prism, where it meets
 * the plane of the prism's surface corners, and where it leaves.
 */
template <typename Value>
PrismHit<Value> intersect_prism(const Patch<Value> &P, const PrismGeometry &g,
                                const dr::Array<Value, 3> &o, const dr::Array<Value, 3> &d,
                                const Value &maxt, dr::mask_t<Value> active) {
    using Vector3 = dr::Array<Value, 3>;
    using Mask = dr::mask_t<Value>;
    PrismHit<Value> hit{ Mask(false), Value(dr::Infinity<double>), Value(0.0), Value(0.0) };

    // A cheap test first: the ray's stretch inside the slab between the planes parallel to
    // the guess plane through the corners, and inside the corners' box. Most candidates that
    // Embree's float32 boxes pass miss the prism there.
    Vector3 pn(g.plane[0], g.plane[1], g.plane[2]);
    Value dn = dr::dot(pn, d), on = dr::dot(pn, o) - g.plane[3];
    Value pad0 = ClipPad * g.diameter;
    Value inv_dn = safe_div(Value(1.0), dn);
    Value s0 = (g.slab[0] - pad0 - on) * inv_dn, s1 = (g.slab[1] + pad0 - on) * inv_dn;
    Value lo_t = dr::select(dn != 0.0, dr::minimum(s0, s1), Value(-dr::Infinity<double>));
    Value hi_t = dr::select(dn != 0.0, dr::maximum(s0, s1), Value(dr::Infinity<double>));
    Mask inside_slab = (dn != 0.0) || ((on >= g.slab[0] - pad0) && (on <= g.slab[1] + pad0));
    for (int c = 0; c < 3; ++c) {
        Value inv = safe_div(Value(1.0), d[c]);
        Value a0 = (g.lo[c] - pad0 - o[c]) * inv, a1 = (g.hi[c] + pad0 - o[c]) * inv;
        Mask par = d[c] == 0.0;
        inside_slab &= !par || ((o[c] >= g.lo[c] - pad0) && (o[c] <= g.hi[c] + pad0));
        lo_t = dr::select(par, lo_t, dr::maximum(lo_t, dr::minimum(a0, a1)));
        hi_t = dr::select(par, hi_t, dr::minimum(hi_t, dr::maximum(a0, a1)));
    }
    active &= inside_slab && (lo_t <= hi_t) && (hi_t >= 0.0) && (lo_t <= maxt);
    if constexpr (!dr::is_jit_v<Value>) {
        if (dr::none(active))
            return hit;
    }

    auto [crosses, t_in, t_out] = clip_prism(g, o, d);
    Value inv_len = dr::rsqrt(dr::squared_norm(d));
    Value pad = ClipPad * g.diameter * inv_len;
    t_in = dr::maximum(t_in - pad, Value(0.0));
    t_out = dr::minimum(t_out + pad, maxt);
    active &= crosses && (t_in <= t_out);
    if constexpr (!dr::is_jit_v<Value>) {
        if (dr::none(active))
            return hit;
    }

    Value t_plane = -on * inv_dn;
    t_plane = dr::select(dn != 0.0, dr::clip(t_plane, t_in, t_out), 0.5 * (t_in + t_out));

    double size = dr::maximum(g.diameter, 1e-300);
    Value tol2(Converged * Converged * size * size);
    Value reach = GiveUp * g.diameter * inv_len;
    Value t_lo = t_in - reach, t_hi = t_out + reach;
    Vector3 normal(0.0);
    auto attempt = [&](const Value &t_start, Mask lanes, int steps) {
        Value t = t_start;
        Vector3 x = dr::fmadd(d, Vector3(t), o);
        Value b1 = dr::dot(Vector3(g.map1[0], g.map1[1], g.map1[2]), x) + g.map1[3];
        Value b2 = dr::dot(Vector3(g.map2[0], g.map2[1], g.map2[2]), x) + g.map2[3];
        Mask found = newton(P, g, o, d, b1, b2, t, tol2, t_lo, t_hi, lanes, &normal, steps);
        Value b3 = 1.0 - b1 - b2;
        found &= (b1 >= -EdgeTolerance) && (b2 >= -EdgeTolerance) && (b3 >= -EdgeTolerance) &&
                 (t >= 0.0) && (t <= maxt) && (t < hit.t);
        hit.valid |= found;
        hit.t = dr::select(found, t, hit.t);
        hit.b1 = dr::select(found, b1, hit.b1);
        hit.b2 = dr::select(found, b2, hit.b2);
        return found;
    };
    // The plane start is next to the root on a thin prism (2-3 steps); where it finds none,
    // or the ray grazes the surface there (two roots may lie in the prism), the entry; where
    // there is still none, the exit.
    Mask found = attempt(t_plane, active, NewtonSteps);
    Value c = dr::dot(normal, d) * dr::rsqrt(dr::squared_norm(normal)) * inv_len;
    Mask again = (active && !found) || (found && (dr::abs(c) < GrazingCos) && (hit.t > t_in));
    if (any_lane(again))
        attempt(t_in, again, EdgeSteps);
    Mask last = active && !hit.valid;
    if (any_lane(last))
        attempt(t_out, last, EdgeSteps);
    return hit;
}

} // namespace spherepatch
