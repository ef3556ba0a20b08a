/*
    intersect.h -- a ray against one bounding prism of a patch: the nearest root of
    r_s(b) = o + t d by Newton iteration, started inside the prism.

    A pure function of (ray, prism record, patch record), generic over the value type: Embree
    calls it, in double packets, for every prism whose box a ray crosses (the native shape),
    and it is the per-primitive solve of sphere_patch/native/reference.py's NumPy twin.

    Why it cannot leak: the prisms of a patch hold its surface (sphere_patch/trace/hulls.py), so a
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
/// Where those find nothing, starts at the j / SweepStarts points of the crossing (j > 0).
constexpr int SweepStarts = 4;
/// A root is accepted when |r_s(b) - (o + t d)| is below this fraction of the prism's size.
constexpr double Converged = 1e-9;
/// ... and b lies in the patch grown by this, as the Dr.Jit kernel's EDGE_TOLERANCE: a float32
/// ray aimed at a shared edge meets both patches' surfaces about 1e-7 (its rounding) past
/// the edge, where a convex crease puts it outside both (avocado.obj: 38 of 20,000 probes
/// with 1e-7); the extension past the edge by 1e-5 lies within 1e-5 of the patch's size of
/// the surface.
constexpr double EdgeTolerance = 1e-5;
/// Largest Newton step in b (patch barycentrics), relative to the sub-triangle's size.
constexpr double TrustStep = 0.5;
/// A start is given up once its iterate leaves the sub-triangle by this many of its own
/// sizes, or the ray's crossing of the prism by one prism diameter: the root it heads for,
/// if any, lies in another prism, which Embree tests too.
constexpr double GiveUp = 1.5;
/// ... checked from this step on (the first steps of a start far from the root may wander).
constexpr int GiveUpAfter = 2;
/// Newton's start in b is the guess map's, held to the sub-triangle grown by this (in its
/// own barycentrics): on leaning patches (CAD corners, thingi68254.stl) the orthogonal
/// projection onto the corners' plane lands far off the sub-triangle that holds the root.
constexpr double StartMargin = 0.25;
/// Below this |cos| between the ray and the surface at the root found from the plane start,
/// the ray may meet the piece twice: the start from the entry looks for a nearer root.
constexpr double GrazingCos = 0.25;
/// The ray's crossing of the prism, found on its 8 triangles grown by this (barycentric).
constexpr double ClipTolerance = 1e-4;
/// ... and that interval widened by this fraction of the prism's diameter on both sides.
constexpr double ClipPad = 1e-3;

/**
 * The constants of one prism, unpacked from its row at load, in float32 relative to the
 * patch's corner 0: they only steer the solve (which prism a ray crosses, where Newton
 * starts, when it gives up), with margins far above float32 rounding; the surface itself is
 * the patch row's, in float64. Compact (four cache lines, the ones every call reads first),
 * because the random walk of Embree over 10^5 prisms makes their loads its largest cost.
 */
struct alignas(64) PrismGeometry {
    // read by every call (the slab test)
    float plane[4];       ///< unit normal and offset of the plane through the surface corners
    float slab[2];        ///< the corners' least and greatest distance from ``plane``
    float lo[3], hi[3];   ///< the corners' box
    float diameter;       ///< of the corners
    float sub_size;       ///< the sub-triangle's extent in patch barycentrics
    uint32_t patch;
    // read where the ray crosses the slab (the clip)
    float corner[6][3];   ///< bottom B_0..2, then top T_0..2
    uint8_t faces[8][3];  ///< the 8 triangles of the closed prism, as corner indices
    // read by Newton
    float map1[4], map2[4];  ///< x -> (b1, b2): coefficients, constant
    float local[2][3];    ///< (b1, b2) -> the sub-triangle's own barycentrics of corners 1, 2
    float bary[3][2];     ///< (b1, b2) of the sub-triangle's corners

    static PrismGeometry from(const double *row) {
        PrismGeometry g;
        double bary[3][2], corner[6][3];
        for (int a = 0; a < 3; ++a)
            for (int c = 0; c < 2; ++c)
                g.bary[a][c] = (float) (bary[a][c] = row[PrismBary + 2 * a + c]);
        for (int a = 0; a < 6; ++a)
            for (int c = 0; c < 3; ++c)
                g.corner[a][c] = (float) (corner[a][c] = row[PrismCorners + 3 * a + c]);
        for (int c = 0; c < 4; ++c) {
            g.plane[c] = (float) row[PrismPlane + c];
            g.map1[c] = (float) row[PrismMap1 + c];
            g.map2[c] = (float) row[PrismMap2 + c];
        }
        // 24 indices of 3 bits, 8 indices (24 bits) to a value
        for (int idx = 0; idx < 24; ++idx) {
            uint32_t word = (uint32_t) row[PrismFaces + idx / 8];
            g.faces[idx / 3][idx % 3] = (uint8_t) ((word >> (3 * (idx % 8))) & 7u);
        }
        double dmax = 0.0;
        for (int a = 0; a < 6; ++a)
            for (int b = a + 1; b < 6; ++b) {
                double s = 0.0;
                for (int c = 0; c < 3; ++c)
                    s += (corner[a][c] - corner[b][c]) * (corner[a][c] - corner[b][c]);
                dmax = std::max(dmax, s);
            }
        g.diameter = (float) std::sqrt(dmax);
        double s = 0.0;
        for (int a = 0; a < 3; ++a) {
            int b = (a + 1) % 3;
            s = std::max(s, std::max(std::abs(bary[a][0] - bary[b][0]),
                                     std::abs(bary[a][1] - bary[b][1])));
        }
        g.sub_size = (float) s;
        g.patch = (uint32_t) row[PrismPatch];
        double slab[2] = { dr::Infinity<double>, -dr::Infinity<double> }, lo[3], hi[3];
        for (int c = 0; c < 3; ++c) { lo[c] = dr::Infinity<double>; hi[c] = -dr::Infinity<double>; }
        for (int a = 0; a < 6; ++a) {
            double dist = row[PrismPlane] * corner[a][0] + row[PrismPlane + 1] * corner[a][1] +
                          row[PrismPlane + 2] * corner[a][2] - row[PrismPlane + 3];
            slab[0] = std::min(slab[0], dist);
            slab[1] = std::max(slab[1], dist);
            for (int c = 0; c < 3; ++c) {
                lo[c] = std::min(lo[c], corner[a][c]);
                hi[c] = std::max(hi[c], corner[a][c]);
            }
        }
        // rounded outwards (the slab and the box are padded far more in the tests)
        g.slab[0] = (float) slab[0]; g.slab[1] = (float) slab[1];
        for (int c = 0; c < 3; ++c) { g.lo[c] = (float) lo[c]; g.hi[c] = (float) hi[c]; }
        // lambda = A^-1 (b - bary[0]), A = [bary[1] - bary[0], bary[2] - bary[0]]
        double a11 = bary[1][0] - bary[0][0], a12 = bary[2][0] - bary[0][0],
               a21 = bary[1][1] - bary[0][1], a22 = bary[2][1] - bary[0][1];
        double det = a11 * a22 - a12 * a21, inv = det != 0.0 ? 1.0 / det : 0.0;
        double L[2][2] = { { a22 * inv, -a12 * inv }, { -a21 * inv, a11 * inv } };
        for (int r = 0; r < 2; ++r) {
            g.local[r][0] = (float) L[r][0];
            g.local[r][1] = (float) L[r][1];
            g.local[r][2] = (float) -(L[r][0] * bary[0][0] + L[r][1] * bary[0][1]);
        }
        return g;
    }
};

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
        const float *c0 = g.corner[g.faces[f][0]], *c1 = g.corner[g.faces[f][1]],
                    *c2 = g.corner[g.faces[f][2]];
        Vector3 p0((double) c0[0], (double) c0[1], (double) c0[2]);
        Vector3 e1((double) c1[0] - c0[0], (double) c1[1] - c0[1], (double) c1[2] - c0[2]);
        Vector3 e2((double) c2[0] - c0[0], (double) c2[1] - c0[1], (double) c2[2] - c0[2]);
        Vector3 pv = dr::cross(d, e2);
        Value det = dr::dot(e1, pv);
        Vector3 tv = o - p0;
        Vector3 qv = dr::cross(tv, e1);
        // u, v and t times det: the tests scaled by |det|, one division for the hits only
        Value sd = dr::select(det < 0.0, Value(-1.0), Value(1.0)), ad = dr::abs(det);
        Value u = dr::dot(tv, pv) * sd, v = dr::dot(d, qv) * sd;
        Value tol = ClipTolerance * ad;
        Mask hit = (ad > 0.0) && (u >= -tol) && (v >= -tol) && (u + v <= ad + tol);
        if (!maybe(hit))
            continue;
        Value t = dr::dot(e2, qv) / dr::select(hit, det, Value(1.0));
        t_lo = dr::select(hit, dr::minimum(t_lo, t), t_lo);
        t_hi = dr::select(hit, dr::maximum(t_hi, t), t_hi);
        any |= hit;
    }
    return { any, t_lo, t_hi };
}

/// (b1, b2) moved into the sub-triangle of ``g`` grown by StartMargin, where it lies outside.
template <typename Value> void hold_to_sub_triangle(const PrismGeometry &g, Value &b1, Value &b2) {
    Value l1 = (double) g.local[0][0] * b1 + (double) g.local[0][1] * b2 + (double) g.local[0][2];
    Value l2 = (double) g.local[1][0] * b1 + (double) g.local[1][1] * b2 + (double) g.local[1][2];
    const double lo = -StartMargin, hi = 1.0 + 2.0 * StartMargin;
    l1 = dr::maximum(l1, lo);
    l2 = dr::maximum(l2, lo);
    Value over = l1 + l2 - (1.0 + StartMargin);
    Value excess = dr::maximum(over, 0.0);
    l1 -= 0.5 * excess;
    l2 -= 0.5 * excess;
    l1 = dr::clip(l1, lo, hi);
    l2 = dr::clip(l2, lo, hi);
    Value e1 = (double) g.bary[1][0] - (double) g.bary[0][0], e2 = (double) g.bary[2][0] - (double) g.bary[0][0];
    Value f1 = (double) g.bary[1][1] - (double) g.bary[0][1], f2 = (double) g.bary[2][1] - (double) g.bary[0][1];
    b1 = (double) g.bary[0][0] + l1 * e1 + l2 * e2;
    b2 = (double) g.bary[0][1] + l1 * f1 + l2 * f2;
}

/// Newton iteration on F(b1, b2, t) = r_s(b) - (o + t d) from (b1, b2, t); ``done`` marks the
/// lanes that converged, with the root in (b1, b2, t).
template <typename Value>
dr::mask_t<Value> newton(const Patch<Value> &P, const PrismGeometry &g,
                         const dr::Array<Value, 3> &o, const dr::Array<Value, 3> &d,
                         Value &b1, Value &b2, Value &t, const Value &tol2,
                         const Value &t_lo, const Value &t_hi, dr::mask_t<Value> active,
                         dr::Array<Value, 3> *normal = nullptr, int steps = NewtonSteps) {
    double max_db = TrustStep * std::max((double) g.sub_size, 1e-6);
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
        Value l1 = (double) g.local[0][0] * b1 + (double) g.local[0][1] * b2 + (double) g.local[0][2];
        Value l2 = (double) g.local[1][0] * b1 + (double) g.local[1][1] * b2 + (double) g.local[1][2];
        if (it + 1 >= GiveUpAfter)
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
    Vector3 pn((double) g.plane[0], (double) g.plane[1], (double) g.plane[2]);
    Value dn = dr::dot(pn, d), on = dr::dot(pn, o) - (double) g.plane[3];
    Value pad0 = ClipPad * (double) g.diameter;
    Value inv_dn = safe_div(Value(1.0), dn);
    Value s0 = ((double) g.slab[0] - pad0 - on) * inv_dn,
          s1 = ((double) g.slab[1] + pad0 - on) * inv_dn;
    Value lo_t = dr::select(dn != 0.0, dr::minimum(s0, s1), Value(-dr::Infinity<double>));
    Value hi_t = dr::select(dn != 0.0, dr::maximum(s0, s1), Value(dr::Infinity<double>));
    Mask inside_slab = (dn != 0.0) ||
                       ((on >= (double) g.slab[0] - pad0) && (on <= (double) g.slab[1] + pad0));
    for (int c = 0; c < 3; ++c) {
        Value inv = safe_div(Value(1.0), d[c]);
        Value lo = (double) g.lo[c] - pad0, hi = (double) g.hi[c] + pad0;
        Value a0 = (lo - o[c]) * inv, a1 = (hi - o[c]) * inv;
        Mask par = d[c] == 0.0;
        inside_slab &= !par || ((o[c] >= lo) && (o[c] <= hi));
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
    Value pad = ClipPad * (double) g.diameter * inv_len;
    t_in = dr::maximum(t_in - pad, Value(0.0));
    t_out = dr::minimum(t_out + pad, maxt);
    active &= crosses && (t_in <= t_out);
    if constexpr (!dr::is_jit_v<Value>) {
        if (dr::none(active))
            return hit;
    }

    Value t_plane = -on * inv_dn;
    t_plane = dr::select(dn != 0.0, dr::clip(t_plane, t_in, t_out), 0.5 * (t_in + t_out));

    double size = std::max((double) g.diameter, 1e-300);
    Value tol2(Converged * Converged * size * size);
    Value reach = GiveUp * (double) g.diameter * inv_len;
    Value t_lo = t_in - reach, t_hi = t_out + reach;
    Vector3 normal(0.0);
    Mask off_patch(false);   // a start converged to a root of the extension past an edge
    auto attempt = [&](const Value &t_start, Mask lanes, int steps) {
        Value t = t_start;
        Vector3 x = dr::fmadd(d, Vector3(t), o);
        Value b1 = dr::dot(Vector3((double) g.map1[0], (double) g.map1[1], (double) g.map1[2]), x) +
                   (double) g.map1[3];
        Value b2 = dr::dot(Vector3((double) g.map2[0], (double) g.map2[1], (double) g.map2[2]), x) +
                   (double) g.map2[3];
        hold_to_sub_triangle(g, b1, b2);
        Mask found = newton(P, g, o, d, b1, b2, t, tol2, t_lo, t_hi, lanes, &normal, steps);
        Value b3 = 1.0 - b1 - b2;
        Mask inside = (b1 >= -EdgeTolerance) && (b2 >= -EdgeTolerance) && (b3 >= -EdgeTolerance);
        off_patch |= found && !inside && (t >= t_lo) && (t <= t_hi);
        found &= inside && (t >= 0.0) && (t <= maxt) && (t < hit.t);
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
    if (maybe(again))
        attempt(t_in, again, EdgeSteps);
    Mask last = active && !hit.valid;
    if (maybe(last))
        attempt(t_out, last, EdgeSteps);
    // Where a start converged to a root off the patch and none found one on it (a grazing
    // ray meets the surface's extension past an edge, and the piece itself behind it:
    // blub.obj): starts spread over the crossing.
    for (int j = 1; j < SweepStarts; ++j) {
        last = active && !hit.valid && off_patch;
        if (!maybe(last))
            break;
        attempt(t_in + (t_out - t_in) * (double) j / SweepStarts, last, EdgeSteps);
    }
    return hit;
}

} // namespace spherepatch
