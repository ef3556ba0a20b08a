"""The ``spherepatch_path`` integrator: Mitsuba's unidirectional path tracer, with every ray
(camera, BSDF-sampled and shadow rays alike) intersected against the smooth surfaces of the
``spherepatch`` shapes instead of their proxy triangles.

.. pluginparameters::

 * - max_depth
   - |int|
   - Longest path depth (-1: unbounded, Russian roulette ends paths). (Default: -1)
 * - rr_depth
   - |int|
   - Depth from which Russian roulette starts. (Default: 5)
 * - hide_emitters
   - |bool|
   - Hide directly visible emitters. (Default: false)
 * - shading
   - |string|
   - Shading normal on spherepatch surfaces: ``"true"``, the normal of the smooth surface
     itself (default), or ``"vertex"``, the barycentric blend of the vertex normals (the
     paper's surface is not tangent-continuous across edges, so on coarse meshes the true
     normal shows the edges as creases).

Like Mitsuba's ``path``: emitter sampling and BSDF sampling combined by multiple importance
sampling (power heuristic), Russian roulette on the throughput, any BSDF, emitter, sensor,
film and sampler. Visibility is tested with the same kernel as the camera rays, so shadows
are cast by the smooth surface. Area emitters on ``spherepatch`` shapes are refused at load.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from . import sheets
from .intersect import (INTERNAL, INVALID, Origin, PatchSet, build_patch_set, hull_scene,
                        local_frame_origin, patch_arrays, trace)
from .surface import pooled


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (beta = 2), as in Mitsuba's integrators."""
    a2 = dr.square(pdf_a)
    return dr.detach(dr.select(pdf_a > 0, a2 / dr.fma(pdf_b, pdf_b, a2), 0))


@dataclasses.dataclass
class SceneGeometry:
    """The smooth surfaces of one scene, as the kernel sees them."""

    ps: PatchSet
    shapes: list            # the SpherePatchShape objects, in shape-index order
    patch_shape: object     # UInt32 per patch: its shape index
    corner_uv: object       # Float per patch x 6, or None


def scene_geometry(scene, shape_class):
    """Collect the exact-mode ``spherepatch`` shapes of ``scene`` into one :class:`PatchSet`
    (tessellated ones are ordinary meshes, traced by Embree like every other shape)."""
    every = list(scene.shapes())
    shapes = [s for s in every if isinstance(s, shape_class) and s.mode == "exact"]
    if not shapes:
        return None
    methods = {s.patch_mesh.method for s in shapes}
    if len(methods) > 1:
        from .shape import SceneError
        raise SceneError(f"all spherepatch shapes of a scene must use one method; got {sorted(methods)}")
    tables, hull_list, per_shape, prism_patch, shape_idx, uvs = [], [], [], [], [], []
    patch_off = prism_off = 0
    # The prisms and tables in a frame centred on the smooth shapes when they lie far from
    # the origin (PatchSet.frame_origin).
    frame = local_frame_origin(np.concatenate([s.patch_mesh.vertices for s in shapes]))
    for k, s in enumerate(shapes):
        pm, h = s.patch_mesh, s.hulls
        if frame.any():
            pm = pm.translated(-frame)
        if (s.hulls_origin != frame).any():
            h = h.translated(s.hulls_origin - frame)
        hull_list.append(h)
        per = patch_arrays(pm, h)
        # patch ids become rows of the scene's concatenated table
        for key in ("neighbor", "wall_patch"):
            per[key] = np.where(per[key] >= INTERNAL, per[key], per[key] + patch_off).astype(np.uint32)
        per["stars"] = sheets.star_keys(pm.faces, pm.valid, patch_off)
        per["patch_first"] = per["patch_first"] + prism_off
        per["face_prism"] = per["face_prism"] + prism_off
        per_shape.append(per)
        tables.append(pm.table)
        prism_patch.append(h.patch + patch_off)
        shape_idx.append(np.full(pm.face_count, k, np.uint32))
        uv = pm.prepared.corner_uv
        if uv is None:   # Mitsuba's convention without texture coordinates: uv = (b2, b3)
            uv = np.broadcast_to(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), (pm.face_count, 3, 2))
        uvs.append(np.asarray(uv, np.float64).reshape(-1, 6))
        patch_off += pm.face_count
        prism_off += len(h.patch)
    table = {key: np.concatenate([t[key] for t in tables]) for key in tables[0]}
    table_class = shapes[0].patch_mesh._table_class
    arrays = {key: np.concatenate([per[key] for per in per_shape]) for key in per_shape[0]}
    prism_patch = np.concatenate(prism_patch)
    # the walk's early stop: isolation among all spherepatch prisms and from the other shapes
    blockers = [(np.array(s.bbox().min) - frame, np.array(s.bbox().max) - frame)
                for s in every if not any(s is t for t in shapes)]
    ps = build_patch_set(table_class.from_numpy(table, mi.Float), arrays, prism_patch,
                         hull_scene(hull_list), max(s.hulls.diameter.max() for s in shapes),
                         mi.Float, blockers, frame, shape_count=len(shapes))
    return SceneGeometry(ps=ps, shapes=shapes,
                         patch_shape=pooled(mi.UInt32(np.concatenate(shape_idx))),
                         corner_uv=pooled(mi.Float(np.concatenate(uvs).ravel())))


def make_integrator_class(shape_class):
    """The integrator class for the current Mitsuba variant."""
    class SpherePatchPathIntegrator(mi.SamplingIntegrator):
        __doc__ = __doc__

        def __init__(self, props):
            super().__init__(props)
            self.max_depth = int(props.get("max_depth", -1))
            self.rr_depth = int(props.get("rr_depth", 5))
            # (not self.hide_emitters: that is the C++ base class's property)
            self.hide = bool(props.get("hide_emitters", False))
            self.shading = str(props.get("shading", "true"))
            if self.max_depth < -1:
                raise ValueError("spherepatch_path: max_depth must be -1 or >= 0")
            if self.rr_depth <= 0:
                raise ValueError("spherepatch_path: rr_depth must be > 0")
            if self.shading not in ("true", "vertex"):
                from .shape import SceneError
                raise SceneError(f"spherepatch_path: shading must be 'true' or 'vertex', got "
                                 f"{self.shading!r}")
            self._geometry = {}

        def geometry(self, scene):
            key = id(scene)
            if key not in self._geometry:
                self._geometry[key] = (scene, scene_geometry(scene, shape_class))
            return self._geometry[key][1]

        def aov_names(self):
            return []

        def to_string(self):
            return (f"SpherePatchPathIntegrator[max_depth={self.max_depth}, "
                    f"rr_depth={self.rr_depth}, shading={self.shading!r}]")

        # ---- ray queries against the scene and its smooth surfaces --------------------
        def interaction(self, geo, scene, ray, active, origin=None):
            """Nearest surface interaction along ``ray``, its BSDF, and where it is on a
            patch (an :class:`~sphere_patch.intersect.Origin` for the rays leaving it);
            ``origin``: where ``ray`` leaves a patch."""
            if geo is None:
                si = scene.ray_intersect(ray, mi.RayFlags.All, coherent=False, active=active)
                return si, si.bsdf(ray), None
            res = trace(scene, geo.ps, ray.o, ray.d, 0.0, ray.maxt, active, origin=origin)
            is_patch = active & (res.patch != INVALID)
            regular = active & ~is_patch & res.pi.is_valid()
            si = res.pi.compute_surface_interaction(ray, mi.RayFlags.All, regular)
            bsdf = si.bsdf(ray)
            sp_si = self.patch_interaction(geo, ray, res, is_patch)
            si = dr.select(is_patch, sp_si, si)
            for k, shape in enumerate(geo.shapes):
                mine = is_patch & (dr.gather(mi.UInt32, geo.patch_shape, res.patch, is_patch) == k)
                bsdf = dr.select(mine, mi.BSDFPtr(shape.user_bsdf), bsdf)
            return si, bsdf, Origin(patch=dr.select(is_patch, res.patch, INVALID), b1=res.b1,
                                    b2=res.b2, normal=mi.Vector3f(si.n))

        def patch_interaction(self, geo, ray, res, active):
            patch_id = res.patch
            b1, b2 = res.b1, res.b2
            b3 = 1.0 - b1 - b2
            p, t1, t2 = mi.Point3f(res.point), mi.Vector3f(res.dr1), mi.Vector3f(res.dr2)
            n = dr.cross(t1, t2)
            length = dr.norm(n)
            # tangents parallel (a fold of the surface): face the ray
            n = dr.select(length > 0, n / dr.select(length > 0, length, 1.0), -ray.d)
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.t = dr.select(active, res.t, dr.inf)
            si.p = p
            si.n = n
            si.time = ray.time
            si.wavelengths = ray.wavelengths
            si.prim_index = patch_id
            uv = [dr.gather(mi.Float, geo.corner_uv, patch_id * 6 + j, active) for j in range(6)]
            u0, v0, u1, v1, u2, v2 = uv
            si.uv = mi.Point2f(b1 * u0 + b2 * u1 + b3 * u2, b1 * v0 + b2 * v1 + b3 * v2)
            # dp/du, dp/dv from the tangents dr/db1, dr/db2 and the uv map's Jacobian
            du1, du2, dv1, dv2 = u0 - u2, u1 - u2, v0 - v2, v1 - v2
            det = du1 * dv2 - du2 * dv1
            ok = dr.abs(det) > 1e-12
            inv = dr.select(ok, dr.rcp(det), 0.0)
            s_fallback, t_fallback = mi.coordinate_system(n)
            si.dp_du = dr.select(ok, (t1 * dv2 - t2 * dv1) * inv, s_fallback)
            si.dp_dv = dr.select(ok, (t2 * du1 - t1 * du2) * inv, t_fallback)
            if self.shading == "vertex":
                patch = geo.ps.table.fetch(patch_id, active)
                sh = dr.normalize(b1 * patch.n[0] + b2 * patch.n[1] + b3 * patch.n[2])
                sh = dr.select(dr.dot(sh, n) < 0, -sh, sh)
            else:
                sh = n
            si.sh_frame = mi.Frame3f(sh)
            si.initialize_sh_frame()
            si.wi = si.to_local(-ray.d)
            shape_ptr = dr.zeros(mi.ShapePtr)
            idx = dr.gather(mi.UInt32, geo.patch_shape, patch_id, active)
            for k, shape in enumerate(geo.shapes):
                shape_ptr = dr.select(idx == k, mi.ShapePtr(shape), shape_ptr)
            si.shape = shape_ptr
            return si

        def occluded(self, geo, scene, ray, active, origin=None):
            """True where something (a smooth patch or another shape) blocks ``ray``."""
            if geo is None:
                return scene.ray_test(ray, active)
            res = trace(scene, geo.ps, ray.o, ray.d, 0.0, ray.maxt, active, any_hit=True,
                        origin=origin)
            return active & ((res.patch != INVALID) | res.pi.is_valid())

        # ---- the path tracer ----------------------------------------------------------
        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            geo = self.geometry(scene)
            bsdf_ctx = mi.BSDFContext()
            max_depth = self.max_depth if self.max_depth >= 0 else 2 ** 31 - 1

            ray = mi.Ray3f(ray)
            L = mi.Spectrum(0.0)
            beta = mi.Spectrum(1.0)
            eta = mi.Float(1.0)
            depth = mi.UInt32(0)
            active = mi.Bool(active)
            si_prev = dr.zeros(mi.SurfaceInteraction3f)
            bsdf_pdf_prev = mi.Float(1.0)
            bsdf_delta_prev = mi.Bool(True)
            # where the ray leaves a patch, if it does (camera rays do not)
            origin = None if geo is None else Origin(mi.UInt32(INVALID), mi.Float(0.0),
                                                     mi.Float(0.0), mi.Vector3f(0.0))

            while dr.hint(active, label="spherepatch_path"):
                si, bsdf, here = self.interaction(geo, scene, ray, active, origin)

                # ------------------------ direct emission -------------------------
                ds = mi.DirectionSample3f(scene, si=si, ref=si_prev)
                em_pdf = scene.pdf_emitter_direction(si_prev, ds, ~bsdf_delta_prev)
                mis = mis_weight(bsdf_pdf_prev, em_pdf)
                # (not `visible = active; visible &= ...`: &= would change `active` in place)
                visible = active & (depth > 0) if self.hide else active
                L += dr.select(visible, beta * mis * ds.emitter.eval(si, visible), 0.0)

                active_next = active & si.is_valid() & (depth + 1 < max_depth)

                # ------------------------ emitter sampling ------------------------
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, active_em)
                active_em &= ds.pdf != 0.0
                shadow = si.spawn_ray_to(ds.p)
                active_em &= ~self.occluded(geo, scene, shadow, active_em, here)
                wo = si.to_local(ds.d)
                bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
                mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf))
                L += dr.select(active_em, beta * mis_em * bsdf_val * em_weight, 0.0)

                # ------------------------- BSDF sampling --------------------------
                bs, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(), sampler.next_2d(),
                                              active_next)
                ray = si.spawn_ray(si.to_world(bs.wo))
                origin = here
                eta *= bs.eta
                beta *= bsdf_weight
                si_prev = si
                bsdf_pdf_prev = bs.pdf
                bsdf_delta_prev = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)

                # ------------------------ Russian roulette ------------------------
                # depth counts this vertex before the roulette, as in Mitsuba's path
                # (src/integrators/path.cpp), so roulette starts at the same rr_depth
                depth[si.is_valid()] += 1
                beta_max = dr.max(mi.unpolarized_spectrum(beta))
                active_next &= beta_max != 0
                rr_prob = dr.minimum(beta_max * dr.square(eta), 0.95)
                rr_active = depth >= self.rr_depth
                beta[rr_active] *= dr.rcp(rr_prob)
                active_next &= ~rr_active | (sampler.next_1d() < rr_prob)

                active = active_next

            # Valid (alpha 1) where the path met something, and everywhere when a visible
            # environment emitter stands behind, as in Mitsuba's path.
            valid = depth != 0
            if scene.environment() is not None and not self.hide:
                valid = mi.Bool(True)
            return L, valid, []

    return SpherePatchPathIntegrator
