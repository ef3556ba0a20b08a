/*
    shape.h -- the exact-mode ``spherepatch`` surface as a native Mitsuba shape.

    Spherepatch native (:monosp:`spherepatch_native`)
    -------------------------------------------------

    .. pluginparameters::

     * - patches
       - |tensor| (float64)
       - (F, 37): the constants of every patch, sharp-edge flags included
         (``sphere_patch/mitsuba/native_records.py``)
     * - prisms
       - |tensor| (float64)
       - (Q, 40): the bounding prisms, one Embree primitive each
     * - corner_uv
       - |tensor| (float64)
       - (F, 6): texture coordinates at the patch corners (Default: none, u v = the
         barycentrics of corners 1 and 2, as Mitsuba's meshes)
     * - shading
       - |string|
       - "true": the smooth surface's own normal; "vertex": the corner normals blended by
         the barycentrics (Default: "true")
     * - surface_area
       - |float|
       - the area of the smooth surface (Default: 0)

    Users do not write this plugin: the ``spherepatch`` shape (Python) prepares the mesh
    (normals, repairs, creases, the prisms) and hands these arrays to it. Embree traverses
    the prisms' boxes and calls ``ray_intersect_preliminary_impl`` for each candidate prism;
    the Newton solve is ``intersect.h``, the surface ``surface.h``. The patch constants are in
    world space, relative to each patch's corner 0, in float64.
*/

#pragma once

#include <mitsuba/core/fwd.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/core/warp.h>
#include <mitsuba/render/fwd.h>
#include <mitsuba/render/interaction.h>
#include <mitsuba/render/shape.h>

#include <drjit/tensor.h>
#include <vector>

#include "intersect.h"

NAMESPACE_BEGIN(mitsuba)

template <typename Float, typename Spectrum>
class SpherePatchNative final : public Shape<Float, Spectrum> {
public:
    MI_IMPORT_BASE(Shape, m_is_instance, m_shape_type, initialize, mark_dirty,
                   get_children_string)
    MI_IMPORT_TYPES()

    using typename Base::ScalarSize;
    using typename Base::ScalarIndex;
    using Float64Storage = DynamicBuffer<Float64>;
    using UInt32Storage = DynamicBuffer<UInt32>;
    using FloatStorage = DynamicBuffer<Float>;
    using Patch64 = spherepatch::Patch<Float64>;

    SpherePatchNative(const Properties &props) : Base(props) {
        m_patch_rows = host_rows(props, "patches", spherepatch::PatchWidth);
        m_prism_rows = host_rows(props, "prisms", spherepatch::PrismWidth);
        m_patch_count = m_patch_rows.size() / spherepatch::PatchWidth;
        m_prism_count = m_prism_rows.size() / spherepatch::PrismWidth;
        if (props.has_property("corner_uv")) {
            m_corner_uv = host_rows(props, "corner_uv", 6);
            if (m_corner_uv.size() != 6 * m_patch_count)
                Throw("spherepatch_native: corner_uv has %zu rows, patches %zu",
                      m_corner_uv.size() / 6, m_patch_count);
        }
        std::string shading = props.get<std::string_view>("shading", "true").data();
        if (shading != "true" && shading != "vertex")
            Throw("spherepatch_native: shading must be \"true\" or \"vertex\", got \"%s\"",
                  shading);
        m_vertex_shading = shading == "vertex";
        m_area = props.get<ScalarFloat>("surface_area", 0.f);

        m_prism_geometry.reserve(m_prism_count);
        std::vector<uint32_t> prism_patch(m_prism_count);
        m_bbox.reset();
        m_prism_bbox.resize(m_prism_count);
        for (size_t q = 0; q < m_prism_count; ++q) {
            const double *row = &m_prism_rows[q * spherepatch::PrismWidth];
            uint32_t f = (uint32_t) row[spherepatch::PrismPatch];
            if (f >= m_patch_count)
                Throw("spherepatch_native: prism %zu names patch %u of %zu", q, f,
                      m_patch_count);
            prism_patch[q] = f;
            m_prism_geometry.push_back(spherepatch::PrismGeometry::from(row));
            m_prism_bbox[q] = prism_box(q);
            m_bbox.expand(m_prism_bbox[q]);
        }
        m_prism_rows = std::vector<double>();   // unpacked into m_prism_geometry
        m_prism_patch = dr::load<UInt32Storage>(prism_patch.data(), prism_patch.size());
        m_patches = dr::load<Float64Storage>(m_patch_rows.data(), m_patch_rows.size());
        if (!m_corner_uv.empty()) {
            std::vector<float> uv(m_corner_uv.begin(), m_corner_uv.end());
            m_uv = dr::load<FloatStorage>(uv.data(), uv.size());
        }
        initialize();
    }

    // =============================================================
    //! @{ \name Bounds and sampling
    // =============================================================

    ScalarSize primitive_count() const override { return (ScalarSize) m_prism_count; }
    ScalarBoundingBox3f bbox() const override { return m_bbox; }
    ScalarBoundingBox3f bbox(ScalarIndex index) const override { return m_prism_bbox[index]; }
    Float surface_area() const override { return Float(m_area); }

    PositionSample3f sample_position(Float, const Point2f &, Mask) const override {
        Throw("spherepatch_native: sampling positions on the exact surface (an area emitter "
              "on it) is not implemented; use mode=\"tessellated\"");
    }
    Float pdf_position(const PositionSample3f &, Mask) const override {
        Throw("spherepatch_native: sampling positions on the exact surface (an area emitter "
              "on it) is not implemented; use mode=\"tessellated\"");
    }

    //! @}
    // =============================================================

    // =============================================================
    //! @{ \name Ray tracing routines
    // =============================================================

    template <typename FloatP, typename Ray3fP>
    std::tuple<dr::mask_t<FloatP>, FloatP, Point<FloatP, 2>, dr::uint32_array_t<FloatP>,
               dr::uint32_array_t<FloatP>>
    ray_intersect_preliminary_impl(const Ray3fP &ray, ScalarIndex prim_index,
                                   dr::mask_t<FloatP> active) const {
        MI_MASK_ARGUMENT(active);
        auto hit = prism_hit<FloatP>(ray, prim_index, active);
        FloatP t = dr::select(hit.valid, FloatP(hit.t), dr::Infinity<FloatP>);
        return { dr::mask_t<FloatP>(hit.valid), t,
                 Point<FloatP, 2>(FloatP(hit.b1), FloatP(hit.b2)), ((uint32_t) -1),
                 prim_index };
    }

    template <typename FloatP, typename Ray3fP>
    dr::mask_t<FloatP> ray_test_impl(const Ray3fP &ray, ScalarIndex prim_index,
                                     dr::mask_t<FloatP> active) const {
        MI_MASK_ARGUMENT(active);
        return dr::mask_t<FloatP>(prism_hit<FloatP>(ray, prim_index, active).valid);
    }

    MI_SHAPE_DEFINE_RAY_INTERSECT_METHODS()

    SurfaceInteraction3f compute_surface_interaction(const Ray3f &ray,
                                                     const PreliminaryIntersection3f &pi,
                                                     uint32_t ray_flags,
                                                     uint32_t recursion_depth,
                                                     Mask active) const override {
        MI_MASK_ARGUMENT(active);
        DRJIT_MARK_USED(ray);
        if (!m_is_instance && recursion_depth > 0)
            return dr::zeros<SurfaceInteraction3f>();

        bool need_dn_duv = has_flag(ray_flags, RayFlags::dNSdUV) ||
                           has_flag(ray_flags, RayFlags::dNGdUV);

        UInt32 prism = pi.prim_index;
        UInt32 face = dr::gather<UInt32>(m_prism_patch, prism, active);
        Patch64 P = patch_at(face, active);
        Float64 b1 = Float64(pi.prim_uv.x()), b2 = Float64(pi.prim_uv.y());
        auto J = spherepatch::surface_jet(P, b1, b2, true);
        using Vector3d = dr::Array<Float64, 3>;
        Vector3d origin(row_value(face, spherepatch::PatchOrigin + 0, active),
                        row_value(face, spherepatch::PatchOrigin + 1, active),
                        row_value(face, spherepatch::PatchOrigin + 2, active));

        SurfaceInteraction3f si = dr::zeros<SurfaceInteraction3f>();
        si.t = dr::select(active, pi.t, dr::Infinity<Float>);
        si.p = Point3f(origin + J.r);
        Vector3f r1 = Vector3f(J.r1), r2 = Vector3f(J.r2);
        si.n = geometric_normal(r1, r2, P, b1, b2);
        si.sh_frame.n = shading_normal(si.n, P, b1, b2);

        // Texture coordinates and dp/du, dp/dv as Mitsuba's meshes: u, v = the weights of
        // corners 1 and 2 where the file has none (b1 = 1 - u - v, b2 = u).
        auto [uv, M] = uv_map(face, Float(b1), Float(b2), active);
        si.uv = uv;
        auto [dp_du, dp_dv] = chain(M, r1, r2, si.n);
        si.dp_du = dp_du;
        si.dp_dv = dp_dv;
        if (need_dn_duv) {
            // d n_s / d b by central differences (the normal's own derivative needs second
            // derivatives of r_s); then through the same uv map.
            const double eps = 1e-4;
            auto ns = [&](const Float64 &c1, const Float64 &c2) {
                auto Jc = spherepatch::surface_jet(P, c1, c2, true);
                Normal3f n = geometric_normal(Vector3f(Jc.r1), Vector3f(Jc.r2), P, c1, c2);
                return Vector3f(shading_normal(n, P, c1, c2));
            };
            Vector3f n1 = (ns(b1 + eps, b2) - ns(b1 - eps, b2)) * Float(0.5 / eps);
            Vector3f n2 = (ns(b1, b2 + eps) - ns(b1, b2 - eps)) * Float(0.5 / eps);
            auto [dn_du, dn_dv] = chain(M, n1, n2, Normal3f(0.f));
            si.dn_du = dn_du;
            si.dn_dv = dn_dv;
        }
        si.prim_index = face;
        si.shape = this;
        si.instance = nullptr;
        return si;
    }

    //! @}
    // =============================================================

    std::string to_string() const override {
        std::ostringstream oss;
        oss << "SpherePatchNative[" << std::endl
            << "  patches = " << m_patch_count << "," << std::endl
            << "  prisms = " << m_prism_count << "," << std::endl
            << "  shading = " << (m_vertex_shading ? "vertex" : "true") << "," << std::endl
            << "  " << string::indent(get_children_string()) << std::endl
            << "]";
        return oss.str();
    }

    MI_DECLARE_CLASS(SpherePatchNative)

private:
    /// A float64 tensor property as a host copy, checked to hold rows of ``width`` values.
    static std::vector<double> host_rows(const Properties &props, const char *name,
                                         size_t width) {
        if (!props.has_property(name))
            Throw("spherepatch_native: the tensor property \"%s\" is required", name);
        const TensorXf64 &tensor = props.get_any<TensorXf64>(name);
        size_t n = tensor.size();
        if (n % width != 0)
            Throw("spherepatch_native: \"%s\" holds %zu values, not rows of %zu", name, n,
                  width);
        std::vector<double> out(n);
        if constexpr (dr::is_jit_v<Float>) {
            auto array = tensor.array();
            dr::eval(array);
            dr::sync_thread();
            jit_memcpy(JitBackend::LLVM, out.data(), array.data(), n * sizeof(double));
        } else {
            for (size_t i = 0; i < n; ++i)
                out[i] = tensor.array()[i];
        }
        return out;
    }

    /// Prism ``q``'s corners in world space, rounded out to float32.
    ScalarBoundingBox3f prism_box(size_t q) const {
        const auto &g = m_prism_geometry[q];
        const double *origin = &m_patch_rows[g.patch * spherepatch::PatchWidth];
        double lo[3], hi[3];
        for (int c = 0; c < 3; ++c) {
            lo[c] = dr::Infinity<double>;
            hi[c] = -dr::Infinity<double>;
            for (int a = 0; a < 6; ++a) {
                lo[c] = std::min(lo[c], origin[c] + (double) g.corner[a][c]);
                hi[c] = std::max(hi[c], origin[c] + (double) g.corner[a][c]);
            }
        }
        // Grown by what the Newton solve accepts past the prism (ClipPad), and by float32
        // rounding of the box itself.
        double pad = 2.0 * spherepatch::ClipPad * (double) g.diameter;
        ScalarBoundingBox3f box;
        for (int c = 0; c < 3; ++c) {
            double m = std::max(std::abs(lo[c]), std::abs(hi[c]));
            double ulp = 4.0 * m * std::numeric_limits<float>::epsilon();
            box.min[c] = std::nextafter((float) (lo[c] - pad - ulp), -dr::Infinity<float>);
            box.max[c] = std::nextafter((float) (hi[c] + pad + ulp), dr::Infinity<float>);
        }
        return box;
    }

    /// The nearest root of a ray (packet or scalar) with the patch of prism ``q``.
    template <typename FloatP, typename Ray3fP>
    spherepatch::PrismHit<dr::float64_array_t<FloatP>>
    prism_hit(const Ray3fP &ray, ScalarIndex q, dr::mask_t<FloatP> active) const {
        using Value = dr::float64_array_t<FloatP>;
        using Vector3 = dr::Array<Value, 3>;
        const auto &g = m_prism_geometry[q];
        const double *patch = &m_patch_rows[g.patch * spherepatch::PatchWidth];
        Vector3 origin(patch[0], patch[1], patch[2]);
        if constexpr (dr::is_array_v<FloatP> && !dr::is_jit_v<FloatP> &&
                      (dr::size_v<FloatP> > Group)) {
            // Embree's packets reach a prism with few live rays (incoherent rays split at
            // the leaves): the live lanes are solved in groups of four doubles (one AVX2
            // register), skipping the empty groups, not as one packet of 8 or 16.
            using Value4 = dr::Packet<double, Group>;
            using Vector4 = dr::Array<Value4, 3>;
            constexpr size_t N = dr::size_v<FloatP>;
            spherepatch::PrismHit<Value> hit{ dr::mask_t<Value>(false),
                                              Value(dr::Infinity<double>), Value(0.0),
                                              Value(0.0) };
            uint32_t bits = 0;
            for (size_t i = 0; i < N; ++i)
                bits |= (uint32_t) active.entry(i) << i;
            if ((bits & (bits - 1)) == 0) {
                // One live ray (the usual case: Embree's single-ray traversal calls with a
                // packet of one valid lane): scalar float64.
                size_t i = (size_t) __builtin_ctz(bits);
                auto P = spherepatch::Patch<double>::from([&](int c) { return patch[c]; });
                dr::Array<double, 3> o((double) ray.o.x().entry(i) - patch[0],
                                       (double) ray.o.y().entry(i) - patch[1],
                                       (double) ray.o.z().entry(i) - patch[2]);
                dr::Array<double, 3> d(ray.d.x().entry(i), ray.d.y().entry(i),
                                       ray.d.z().entry(i));
                auto h = spherepatch::intersect_prism<double>(P, g, o, d,
                                                              (double) ray.maxt.entry(i), true);
                hit.valid.set_entry(i, h.valid);
                hit.t.set_entry(i, h.t);
                hit.b1.set_entry(i, h.b1);
                hit.b2.set_entry(i, h.b2);
                return hit;
            }
            // Several: the packet in float64, solved four lanes (one AVX2 register) at a
            // time, skipping groups with no live lane.
            alignas(64) double buf[7][N];
            for (int c = 0; c < 3; ++c) {
                dr::store_aligned(buf[c], Value(ray.o[c]) - patch[c]);
                dr::store_aligned(buf[3 + c], Value(ray.d[c]));
            }
            dr::store_aligned(buf[6], Value(ray.maxt));
            auto P = spherepatch::Patch<Value4>::from([&](int c) { return Value4(patch[c]); });
            alignas(64) double out_t[N], out_b1[N], out_b2[N];
            alignas(64) int64_t out_valid[N];
            for (size_t k = 0; k < N; k += Group) {
                uint32_t group = (bits >> k) & ((1u << Group) - 1);
                if (group == 0) {
                    for (size_t i = 0; i < Group; ++i)
                        out_valid[k + i] = 0;
                    continue;
                }
                dr::mask_t<Value4> live;
                for (size_t i = 0; i < Group; ++i)
                    live.set_entry(i, (group >> i) & 1);
                Vector4 o(dr::load_aligned<Value4>(buf[0] + k), dr::load_aligned<Value4>(buf[1] + k),
                          dr::load_aligned<Value4>(buf[2] + k));
                Vector4 d(dr::load_aligned<Value4>(buf[3] + k), dr::load_aligned<Value4>(buf[4] + k),
                          dr::load_aligned<Value4>(buf[5] + k));
                auto h = spherepatch::intersect_prism(P, g, o, d,
                                                      dr::load_aligned<Value4>(buf[6] + k), live);
                dr::store_aligned(out_t + k, h.t);
                dr::store_aligned(out_b1 + k, h.b1);
                dr::store_aligned(out_b2 + k, h.b2);
                for (size_t i = 0; i < Group; ++i)
                    out_valid[k + i] = h.valid.entry(i) ? 1 : 0;
            }
            hit.t = dr::load_aligned<Value>(out_t);
            hit.b1 = dr::load_aligned<Value>(out_b1);
            hit.b2 = dr::load_aligned<Value>(out_b2);
            for (size_t i = 0; i < N; ++i)
                hit.valid.set_entry(i, out_valid[i] != 0);
            return hit;
        }
        auto P = spherepatch::Patch<Value>::from([&](int c) { return Value(patch[c]); });
        Vector3 o = Vector3(ray.o) - origin;
        Vector3 d = Vector3(ray.d);
        return spherepatch::intersect_prism(P, g, o, d, Value(ray.maxt),
                                            dr::mask_t<Value>(active));
    }

    /// Embree's packets are solved in groups of this many lanes.
    static constexpr size_t Group = 4;

    Float64 row_value(const UInt32 &face, int column, const Mask &active) const {
        return dr::gather<Float64>(m_patches, face * (uint32_t) spherepatch::PatchWidth + (uint32_t) column, active);
    }

    Patch64 patch_at(const UInt32 &face, const Mask &active) const {
        return Patch64::from([&](int c) { return row_value(face, c, active); });
    }

    /// The smooth surface's unit normal (the mean corner normal where the tangents are
    /// parallel, so that no NaN escapes).
    Normal3f geometric_normal(const Vector3f &r1, const Vector3f &r2, const Patch64 &P,
                              const Float64 &, const Float64 &) const {
        Vector3f n = dr::cross(r1, r2);
        Float len = dr::norm(n);
        Vector3f fb = Vector3f(P.n[0] + P.n[1] + P.n[2]);
        Float fb_len = dr::norm(fb);
        fb = dr::select(fb_len > 0.f, fb / dr::select(fb_len > 0.f, fb_len, 1.f),
                        Vector3f(0.f, 0.f, 1.f));
        return Normal3f(dr::select(len > 0.f, n / dr::select(len > 0.f, len, 1.f), fb));
    }

    Normal3f shading_normal(const Normal3f &n, const Patch64 &P, const Float64 &b1,
                            const Float64 &b2) const {
        if (!m_vertex_shading)
            return n;
        Vector3f v = Vector3f(b1 * P.n[0] + b2 * P.n[1] + (1.0 - b1 - b2) * P.n[2]);
        Float len = dr::norm(v);
        return Normal3f(dr::select(len > 0.f, v / dr::select(len > 0.f, len, 1.f), n));
    }

    /// (uv, M): the texture coordinates at (b1, b2) and M = d(u, v)/d(b1, b2) (columns).
    std::pair<Point2f, dr::Matrix<Float, 2>> uv_map(const UInt32 &face, const Float &b1,
                                                   const Float &b2, const Mask &active) const {
        dr::Matrix<Float, 2> M;
        if (m_corner_uv.empty()) {
            // u = b2, v = 1 - b1 - b2
            M = dr::Matrix<Float, 2>(0.f, 1.f, -1.f, -1.f);
            return { Point2f(b2, 1.f - b1 - b2), M };
        }
        Point2f c[3];
        for (int a = 0; a < 3; ++a)
            c[a] = Point2f(dr::gather<Float>(m_uv, face * 6 + 2 * a, active),
                           dr::gather<Float>(m_uv, face * 6 + 2 * a + 1, active));
        Point2f uv = b1 * c[0] + b2 * c[1] + (1.f - b1 - b2) * c[2];
        Vector2f d1 = c[0] - c[2], d2 = c[1] - c[2];
        M = dr::Matrix<Float, 2>(d1.x(), d2.x(), d1.y(), d2.y());
        return { uv, M };
    }

    /// (dx/du, dx/dv) from (dx/db1, dx/db2) and M = d(u, v)/d(b1, b2): [x1 x2] M^-1. Where
    /// the uv map is degenerate, a frame of ``n`` (as Mitsuba's meshes do).
    std::pair<Vector3f, Vector3f> chain(const dr::Matrix<Float, 2> &M, const Vector3f &x1,
                                        const Vector3f &x2, const Normal3f &n) const {
        Float det = M(0, 0) * M(1, 1) - M(0, 1) * M(1, 0);
        Mask ok = dr::abs(det) > 1e-12f;
        Float inv = dr::select(ok, dr::rcp(dr::select(ok, det, 1.f)), 0.f);
        Vector3f du = (x1 * M(1, 1) - x2 * M(1, 0)) * inv;
        Vector3f dv = (x2 * M(0, 0) - x1 * M(0, 1)) * inv;
        if (dr::any_or<true>(!ok)) {
            auto [s, t] = coordinate_system(n);
            du = dr::select(ok, du, s);
            dv = dr::select(ok, dv, t);
        }
        return { du, dv };
    }

    std::vector<double> m_patch_rows, m_prism_rows, m_corner_uv;
    std::vector<spherepatch::PrismGeometry> m_prism_geometry;
    std::vector<ScalarBoundingBox3f> m_prism_bbox;
    size_t m_patch_count = 0, m_prism_count = 0;
    ScalarBoundingBox3f m_bbox;
    Float64Storage m_patches;
    UInt32Storage m_prism_patch;
    FloatStorage m_uv;
    ScalarFloat m_area = 0.f;
    bool m_vertex_shading = false;
};

NAMESPACE_END(mitsuba)
