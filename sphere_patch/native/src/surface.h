/*
    surface.h -- the spherical-interpolation surface of one patch (Gusyatin & Gusyatin 2013,
    eqs 11-22), generic over the Dr.Jit value type: double packets inside Embree's traversal,
    JIT float64 arrays when Mitsuba fills a surface interaction.

    The C++ twin of sphere_patch/surface/paper.py (surface_jet): the same formulas in the same
    order, so that the native shape and the Dr.Jit kernel trace one surface. Vertex i of a
    patch has j = i+1 and k = i+2 (mod 3) as its other two vertices; b = (b1, b2, 1-b1-b2)
    are the weights of corners 0, 1, 2.
*/

#pragma once

#include <drjit/array.h>
#include <drjit/math.h>

namespace spherepatch {

namespace dr = drjit;

/// Values of one patch row (the ``patches`` tensor); see ``sphere_patch/mitsuba/native_records.py``.
enum PatchColumn : int {
    PatchOrigin = 0,     ///< corner 0 in world space (3): every other position is relative to it
    PatchP1 = 3,         ///< corner 1 - corner 0 (3)
    PatchP2 = 6,         ///< corner 2 - corner 0 (3)
    PatchN = 9,          ///< unit corner normals (3 x 3)
    PatchKij = 18,       ///< support curvatures at corner i towards j = i+1 (3)
    PatchKik = 21,       ///< ... towards k = i+2 (3)
    PatchTwiceArea = 24, ///< |(p_j - p_i) x (p_k - p_i)|
    PatchAc = 25,        ///< (p_k - p_i).(p_j - p_i) at corner i (3)
    PatchAa = 28,        ///< |p_k - p_i|^2 at corner i (3)
    PatchAlpha = 31,     ///< interior angle at corner i (3)
    PatchSharp = 34,     ///< 1 where edge e (corners e, e+1) is sharp, else 0 (3)
    PatchWidth = 37
};

/// The constants of one patch per lane, positions relative to corner 0.
template <typename Value> struct Patch {
    using Vector3 = dr::Array<Value, 3>;
    Vector3 p[3], n[3];
    Value k_ij[3], k_ik[3], twice_area, ac[3], aa[3], alpha[3], sharp[3];

    /// From the values of a row, ``get(c)`` giving column c (a load or a gather).
    template <typename Get> static Patch from(Get &&get) {
        Patch P;
        auto vec = [&](int c) { return Vector3(get(c), get(c + 1), get(c + 2)); };
        P.p[0] = Vector3(0.0);
        P.p[1] = vec(PatchP1);
        P.p[2] = vec(PatchP2);
        for (int i = 0; i < 3; ++i) {
            P.n[i] = vec(PatchN + 3 * i);
            P.k_ij[i] = get(PatchKij + i);
            P.k_ik[i] = get(PatchKik + i);
            P.ac[i] = get(PatchAc + i);
            P.aa[i] = get(PatchAa + i);
            P.alpha[i] = get(PatchAlpha + i);
            P.sharp[i] = get(PatchSharp + i);
        }
        P.twice_area = get(PatchTwiceArea);
        return P;
    }
};

/// The surface point r_s(b) and its tangents dr_s/db1, dr_s/db2.
template <typename Value> struct Jet {
    dr::Array<Value, 3> r, r1, r2;
};

template <typename Value> Value safe_div(const Value &a, const Value &b) {
    auto ok = b != Value(0.0);
    return dr::select(ok, a / dr::select(ok, b, Value(1.0)), Value(0.0));
}

/// The offset h(b) of the paper's surface along the guide and its derivatives along the
/// two parameter directions (d/db1 moves weight from corner 3 to corner 1, d/db2 from 3 to 2).
template <typename Value> struct Offset {
    Value h, h1, h2;
};

/**
 * h(b) = sum b_i t_i (eqs 16-22), and where ``derivatives`` its derivatives, by the chain rule
 * through eqs 12-22 (as sphere_patch/surface/paper.py).
 *
 * t_i is where the guide line p + t vg meets interpolating sphere i, the root of
 * A t^2 + B t + C = 0 nearest the triangle; where the guide misses the sphere (the clamp) it
 * is the point nearest it, and its derivative is that of t = C / q, q = -B/2 there.
 */
template <typename Value>
Offset<Value> paper_offset(const Patch<Value> &P, const Value &b1, const Value &b2,
                           bool derivatives) {
    using Vector3 = dr::Array<Value, 3>;
    const Value b[3] = { b1, b2, Value(1.0) - b1 - b2 };
    const double dirs[2][3] = { { 1.0, 0.0, -1.0 }, { 0.0, 1.0, -1.0 } };
    const Vector3 *N = P.n;

    Vector3 g = b[0] * N[0] + b[1] * N[1] + b[2] * N[2];   // guide vector vg(p)
    Value gg = dr::squared_norm(g);
    Vector3 dg[2];
    for (int m = 0; m < 2; ++m)
        dg[m] = dirs[m][0] * N[0] + dirs[m][1] * N[1] + dirs[m][2] * N[2];

    Value h(0.0), dh[2] = { Value(0.0), Value(0.0) };
    for (int i = 0; i < 3; ++i) {
        int j = (i + 1) % 3, k = (i + 2) % 3;
        Vector3 c = P.p[j] - P.p[i], a = P.p[k] - P.p[i];
        Vector3 d = b[j] * c + b[k] * a;                    // p - p_i, without cancellation
        Value dd2 = dr::squared_norm(d);
        // Angle of p seen from p_i, from edge ik towards edge ij (eq 12).
        Value x = b[j] * P.ac[i] + b[k] * P.aa[i];
        Value y = b[j] * P.twice_area;
        Value theta = dr::atan2(y, x);
        Value inv_alpha = safe_div(Value(1.0), P.alpha[i]);
        Value u = theta * inv_alpha;
        Value dk_du = P.k_ij[i] - P.k_ik[i];
        Value kap = P.k_ik[i] + dk_du * u;                  // interpolating sphere (13-15)

        // Guide line x = p + t vg against kap |x - p_i|^2 - 2 n_i.(x - p_i) = 0.
        Value ng = dr::dot(N[i], g), dg_ = dr::dot(d, g);
        Value A = kap * gg;
        Value B = 2.0 * (kap * dg_ - ng);
        Value C = kap * dd2 - 2.0 * dr::dot(N[i], d);
        Value raw_disc = B * B - 4.0 * A * C;
        Value disc = dr::maximum(raw_disc, Value(0.0));
        Value q = -0.5 * (B + dr::select(B >= 0.0, Value(1.0), Value(-1.0)) * dr::sqrt(disc));
        Value inv_q = safe_div(Value(1.0), q);
        Value t = C * inv_q;                                // root nearest the triangle
        h += b[i] * t;

        if (derivatives) {
            Value inv_den = safe_div(Value(1.0), 2.0 * A * t + B);
            Value inv_dd2 = safe_div(Value(1.0), dd2);
            for (int m = 0; m < 2; ++m) {
                const double *db = dirs[m];
                Vector3 ddm = db[j] * c + db[k] * a;
                Value dtheta = P.twice_area * (b[k] * db[j] - b[j] * db[k]) * inv_dd2;
                Value dkap = dk_du * dtheta * inv_alpha;
                Value dA = dkap * gg + 2.0 * kap * dr::dot(g, dg[m]);
                Value dB = 2.0 * (dkap * dg_ + kap * (dr::dot(ddm, g) + dr::dot(d, dg[m]))
                                  - dr::dot(N[i], dg[m]));
                Value dC = dkap * dd2 + 2.0 * kap * dr::dot(d, ddm) - 2.0 * dr::dot(N[i], ddm);
                Value dt = -(dA * t * t + dB * t + dC) * inv_den;
                Value dt_clamped = (dC + 0.5 * t * dB) * inv_q;
                dt = dr::select(raw_disc < 0.0, dt_clamped, dt);
                dh[m] += db[i] * t + b[i] * dt;
            }
        }
    }
    return { h, dh[0], dh[1] };
}

/// Whether ``m`` may have a set lane (always for JIT arrays, which evaluate every branch).
template <typename Mask> bool maybe(const Mask &m) {
    if constexpr (dr::is_jit_v<Mask>)
        return true;
    else if constexpr (!dr::is_array_v<Mask>)
        return (bool) m;
    else
        return dr::any(m);
}

/**
 * The offset with sharp edges straight (sphere_patch/mesh/creases.py): for each sharp edge e with
 * corners i, j, rho = b_i + b_j and b* the point of the edge below b seen from the opposite
 * corner, h' = h(b) - rho^2 h(b*). On a sharp edge h' = 0 (the straight edge); on the other
 * two edges b* is a corner, where h = 0, so the neighbours' curves are untouched.
 */
template <typename Value>
Offset<Value> offset(const Patch<Value> &P, const Value &b1, const Value &b2,
                     bool derivatives) {
    using Mask = dr::mask_t<Value>;
    Offset<Value> o = paper_offset(P, b1, b2, derivatives);
    const Value b[3] = { b1, b2, Value(1.0) - b1 - b2 };
    const double dirs[2][3] = { { 1.0, 0.0, -1.0 }, { 0.0, 1.0, -1.0 } };
    for (int e = 0; e < 3; ++e) {
        Mask on = P.sharp[e] > 0.0;
        if (!maybe(on))
            continue;
        int i = e, j = (e + 1) % 3;
        Value rho = b[i] + b[j];
        Value s = dr::clip(dr::select(rho > 1e-6, b[j] / dr::select(rho > 1e-6, rho, Value(1.0)),
                                      Value(0.5)),
                           -0.25, 1.25);
        Value bs[3] = { Value(0.0), Value(0.0), Value(0.0) };
        bs[i] = 1.0 - s;
        bs[j] = s;
        Offset<Value> H = paper_offset(P, bs[0], bs[1], derivatives);
        o.h -= dr::select(on, rho * rho * H.h, Value(0.0));
        if (derivatives) {
            Value *out[2] = { &o.h1, &o.h2 };
            for (int m = 0; m < 2; ++m) {
                const double *db = dirs[m];
                double drho = db[i] + db[j];
                // rho^2 d(b*_c) = db_c rho - b_c drho for c in {i, j}, 0 for the third
                Value q[3] = { Value(0.0), Value(0.0), Value(0.0) };
                q[i] = db[i] * rho - b[i] * drho;
                q[j] = db[j] * rho - b[j] * drho;
                Value dC = 2.0 * rho * drho * H.h + q[0] * H.h1 + q[1] * H.h2;
                *out[m] -= dr::select(on, dC, Value(0.0));
            }
        }
    }
    return o;
}

/// r_s(b) = p(b) + h(b) vg(b) and where ``derivatives`` its two tangents.
template <typename Value>
Jet<Value> surface_jet(const Patch<Value> &P, const Value &b1, const Value &b2,
                       bool derivatives = true) {
    using Vector3 = dr::Array<Value, 3>;
    const Value b[3] = { b1, b2, Value(1.0) - b1 - b2 };
    const Vector3 *N = P.n;
    Offset<Value> o = offset(P, b1, b2, derivatives);
    Vector3 g = b[0] * N[0] + b[1] * N[1] + b[2] * N[2];
    Jet<Value> J;
    J.r = P.p[0] + b[1] * (P.p[1] - P.p[0]) + b[2] * (P.p[2] - P.p[0]) + o.h * g;
    if (derivatives) {
        J.r1 = (P.p[0] - P.p[2]) + o.h1 * g + o.h * (N[0] - N[2]);
        J.r2 = (P.p[1] - P.p[2]) + o.h2 * g + o.h * (N[1] - N[2]);
    }
    return J;
}

} // namespace spherepatch
