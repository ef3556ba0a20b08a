"""The smooth-scene query layer: the one place where rays meet a Mitsuba scene whose
``spherepatch`` shapes are traced exactly.

:class:`SmoothScene` answers what ``mi.Scene`` answers for ordinary shapes --
:meth:`~SmoothScene.ray_intersect` (a full ``mi.SurfaceInteraction3f``) and
:meth:`~SmoothScene.ray_test` -- for the smooth patches and every other shape alike, so an
integrator written on it reads like its Mitsuba counterpart with ``scene.`` replaced by the
layer. On a patch the interaction is filled as Mitsuba fills a mesh's: ``p``, ``t``, the
true normal ``n``, ``sh_frame`` (the surface's own normal, or the blended vertex normals),
``uv`` from the mesh's corner uvs (Mitsuba's ``(b2, b3)`` convention without them),
``dp_du``/``dp_dv`` from the surface's tangents and the uv map, ``wi``, ``shape`` (the
``spherepatch`` shape, so ``si.bsdf()``, ``si.emitter(scene)``, ``si.target_medium(d)`` and
``si.is_medium_transition()`` work as on any mesh), ``prim_index`` (the face of the shape's
mesh), ``time`` and ``wavelengths``.

A ray that leaves a patch must say so, or the kernel may find its own origin again (the
walk skips the ball around the origin instead, :mod:`sphere_patch.trace.sheets`). That
bookkeeping is kept here: :meth:`~SmoothScene.ray_intersect` returns, with the interaction,
an opaque *departure* for the rays spawned from it, and both queries take one
(:meth:`~SmoothScene.nowhere` for rays that leave no patch: camera rays, rays from a medium
or an emitter). An integrator only passes it along with the ray.

Emitters: :meth:`~SmoothScene.sample_emitter_direction` and
:meth:`~SmoothScene.pdf_emitter_direction` are Mitsuba's ``scene.`` methods of those names on
the smooth scene: area emitters on exact-mode shapes are sampled on the smooth surface by
area (:mod:`sphere_patch.mitsuba.emission`), the others by Mitsuba; :meth:`~SmoothScene.spawn_ray_to`
is the shadow ray to such a sample and :meth:`~SmoothScene.skip_area_emitters` makes area
emitters transparent to camera rays (``hide_emitters``).

The geometry (one :class:`~sphere_patch.trace.patchset.PatchSet` of all exact-mode shapes, and the
tables of their emitters) is built once per scene and cached by the integrator
(:func:`smooth_scene`)."""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import SceneError
from ..surface.paper import pooled
from ..trace.intersect import Origin, trace
from ..trace.newton import ACCEPT_SQRT_EPS
from ..trace.patchset import PatchSet, build_patch_set, hull_scene, local_frame_origin, patch_arrays
from ..trace.records import INTERNAL, INVALID
from . import emission
from .registry import shape_class


@dataclasses.dataclass
class SceneGeometry:
    """The smooth surfaces of one scene, as the kernel sees them."""

    ps: PatchSet
    shapes: list            # the SpherePatchShape objects, in shape-index order
    patch_shape: object     # UInt32 per patch: its shape index
    patch_offset: object    # UInt32 per shape: its first row of the scene's table
    corner_uv: object       # Float per patch x 6
    emitting: list = dataclasses.field(default_factory=list)  # emission.EmittingShape each
    patch_pmf: object = None           # Float per patch: P(f) within its emitting shape, or 0
    shape_emitter_pmf: object = None   # Float per shape: Mitsuba's pmf of choosing its emitter
    emitter_slot: object = None        # UInt32 per scene emitter: its index in ``emitting``,
                                       # INVALID for emitters not on a smooth shape


def scene_geometry(scene, shape_class):
    """Collect the exact-mode ``spherepatch`` shapes of ``scene`` into one :class:`PatchSet`
    (tessellated ones are ordinary meshes, traced by Embree like every other shape); None
    when there are none."""
    every = list(scene.shapes())
    shapes = [s for s in every if isinstance(s, shape_class) and s.mode == "exact"]
    if not shapes:
        return None
    methods = {s.patch_mesh.method for s in shapes}
    if len(methods) > 1:
        raise SceneError(f"all spherepatch shapes of a scene must use one method; got {sorted(methods)}")
    tables, hull_list, per_shape, prism_patch, shape_idx, uvs, offsets = [], [], [], [], [], [], []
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
        # the star keys p K + q (K = 2^32) of patch_arrays, its patch ids moved by patch_off:
        # sheets.star_keys(pm.faces, pm.valid, patch_off) without building them again (and
        # without importing SciPy, 1.4 s of a second process's start)
        per["stars"] = per["stars"] + np.int64(patch_off) * (2 ** 32 + 1)
        per["patch_first"] = per["patch_first"] + prism_off
        per["face_prism"] = per["face_prism"] + prism_off
        per_shape.append(per)
        tables.append(pm.table)
        prism_patch.append(h.patch + patch_off)
        shape_idx.append(np.full(pm.face_count, k, np.uint32))
        offsets.append(patch_off)
        uv = pm.prepared.corner_uv
        if uv is None:   # Mitsuba's convention without texture coordinates: uv = (b2, b3)
            uv = np.broadcast_to(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), (pm.face_count, 3, 2))
        uvs.append(np.asarray(uv, np.float64).reshape(-1, 6))
        patch_off += pm.face_count
        prism_off += len(h.patch)
    # (one shape, the usual case: its arrays as they are; a copy of them takes a second on
    # a 14k-patch mesh, in the second process whose start the disk cache is for)
    join = (lambda parts: parts[0]) if len(shapes) == 1 else np.concatenate
    table = {key: join([t[key] for t in tables]) for key in tables[0]}
    table_class = shapes[0].patch_mesh._table_class
    arrays = {key: join([per[key] for per in per_shape]) for key in per_shape[0]}
    prism_patch = join(prism_patch)
    # the walk's early stop: isolation among all spherepatch prisms and from the other shapes
    blockers = [(np.array(s.bbox().min) - frame, np.array(s.bbox().max) - frame)
                for s in every if not any(s is t for t in shapes)]
    # in a canonical order (the walk analysis treats them as a set): Mitsuba's parallel
    # loading lists the shapes in the order their constructors finish, which varies between
    # processes, and the analysis's cache entry is keyed by this list (a second process
    # would build it again)
    blockers.sort(key=lambda box: (tuple(box[0]), tuple(box[1])))
    ps = build_patch_set(table_class.from_numpy(table, mi.Float), arrays, prism_patch,
                         hull_scene(hull_list), max(s.hulls.diameter.max() for s in shapes),
                         mi.Float, blockers, frame, shape_count=len(shapes))
    geo = SceneGeometry(ps=ps, shapes=shapes,
                        patch_shape=pooled(mi.UInt32(np.concatenate(shape_idx))),
                        patch_offset=mi.UInt32(np.array(offsets, np.uint32)),
                        corner_uv=pooled(mi.Float(np.concatenate(uvs).ravel())))
    emitting, pmf = emission.emitting_shapes(scene, shapes, offsets, mi)
    if emitting:
        # Mitsuba's probability of choosing each emitter (uniform, or by sampling_weight)
        count = len(scene.emitters())
        # (uniform choice: a literal of width 1, hence the zeros of full width)
        choice = np.array(scene.pdf_emitter(mi.UInt32(np.arange(count, dtype=np.uint32)))
                          + dr.zeros(mi.Float, count))
        per_shape = np.zeros(len(shapes))
        slot = np.full(count, INVALID, np.uint32)
        diameter = np.array(ps.diameter, np.float64)
        for j, em in enumerate(emitting):
            per_shape[em.shape] = choice[em.index] if count > 1 else 1.0
            slot[em.index] = j
            rows = slice(em.first, em.first + shapes[em.shape].patch_mesh.face_count)
            em.diameter = float(diameter[rows].max())
        geo.emitting = emitting
        geo.patch_pmf = pooled(mi.Float(pmf))
        geo.shape_emitter_pmf = mi.Float(per_shape)
        geo.emitter_slot = mi.UInt32(slot)
    return geo


class SmoothScene:
    """Ray queries against ``scene`` with its exact-mode ``spherepatch`` shapes traced as
    smooth surfaces (see the module docstring).

    ============ ===============================================================
    scene        the Mitsuba scene (its other shapes, emitters, media, sensors)
    geometry     :class:`SceneGeometry` of its smooth shapes, or None (then every
                 query is ``scene``'s own)
    shading      ``"true"``: shading normal of the smooth surface itself;
                 ``"vertex"``: the barycentric blend of the vertex normals
    exact_jet    evaluate the tangents (n, dp_du, dp_dv) at the hit itself; else
                 those of Newton's last iterate are used, moved by at most
                 CONVERGED sqrt(eps) in each barycentric (the normal turned by up
                 to 2 CONVERGED sqrt(eps) D/R = 1.5e-3 D/R rad in float32, D the
                 patch diameter, R the radius of curvature: invisible in an image,
                 not float32 rounding, which the AOVs want)
    ============ ===============================================================
    """

    def __init__(self, scene, geometry, shading="true", exact_jet=False):
        self.scene = scene
        self.geometry = geometry
        self.shading = shading
        self.exact_jet = exact_jet

    def nowhere(self):
        """The departure of rays that leave no patch (camera rays, medium and emitter
        points); None in a scene without smooth shapes."""
        if self.geometry is None:
            return None
        return Origin(patch=mi.UInt32(INVALID), b1=mi.Float(0.0), b2=mi.Float(0.0),
                      normal=mi.Vector3f(0.0))

    def ray_intersect(self, ray, active=True, departure=None):
        """``(si, departure)``: the nearest surface interaction along ``ray`` (patches and
        other shapes alike; ``si.is_valid()`` false where nothing is met), and the departure
        of rays spawned from ``si``. ``departure``: where ``ray`` leaves a patch (from an
        earlier call), or None / :meth:`nowhere`."""
        active = mi.Bool(active)
        geo = self.geometry
        if geo is None:
            si = self.scene.ray_intersect(ray, mi.RayFlags.All, coherent=False, active=active)
            return si, None
        res = trace(self.scene, geo.ps, ray.o, ray.d, 0.0, ray.maxt, active, origin=departure)
        is_patch = active & (res.patch != INVALID)
        regular = active & ~is_patch & res.pi.is_valid()
        si = res.pi.compute_surface_interaction(ray, mi.RayFlags.All, regular)
        si = dr.select(is_patch, self._patch_interaction(ray, res, is_patch), si)
        here = Origin(patch=dr.select(is_patch, res.patch, INVALID), b1=res.b1, b2=res.b2,
                      normal=mi.Vector3f(si.n))
        return si, here

    def ray_test(self, ray, active=True, departure=None):
        """True where something (a smooth patch or another shape) blocks ``ray`` within
        its ``maxt``."""
        active = mi.Bool(active)
        geo = self.geometry
        if geo is None:
            return self.scene.ray_test(ray, active)
        res = trace(self.scene, geo.ps, ray.o, ray.d, 0.0, ray.maxt, active, any_hit=True,
                    origin=departure)
        return active & ((res.patch != INVALID) | res.pi.is_valid())

    def _patch_interaction(self, ray, res, active):
        """The surface interaction at kernel hits on patches (as Mitsuba fills a mesh's)."""
        t1, t2 = mi.Vector3f(res.dr1), mi.Vector3f(res.dr2)
        if self.exact_jet:
            _, t1, t2 = self.geometry.ps.table.fetch(res.patch, active).jet(res.b1, res.b2)
            t1, t2 = mi.Vector3f(t1), mi.Vector3f(t2)
        si = self._interaction(res.patch, res.b1, res.b2, mi.Point3f(res.point), t1, t2,
                               ray.d, ray.time, ray.wavelengths, active)
        si.t = dr.select(active, res.t, dr.inf)
        return si

    def _interaction(self, patch_id, b1, b2, p, t1, t2, d, time, wavelengths, active):
        """The surface interaction at the point ``p`` = r_s(b1, b2) of patch ``patch_id``
        (world coordinates) with tangents ``t1``, ``t2``, seen along direction ``d``; ``t``
        left unset."""
        geo = self.geometry
        b3 = 1.0 - b1 - b2
        n = dr.cross(t1, t2)
        length = dr.norm(n)
        # tangents parallel (a fold of the surface): face the ray
        n = dr.select(length > 0, n / dr.select(length > 0, length, 1.0), -d)
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.p = p
        si.n = n
        si.time = time
        si.wavelengths = wavelengths
        idx = dr.gather(mi.UInt32, geo.patch_shape, patch_id, active)
        # the face of the shape's own mesh, as Mitsuba numbers a mesh's triangles
        si.prim_index = patch_id - dr.gather(mi.UInt32, geo.patch_offset, idx, active)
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
        si.wi = si.to_local(-d)
        shape_ptr = dr.zeros(mi.ShapePtr)
        for k, shape in enumerate(geo.shapes):
            shape_ptr = dr.select(idx == k, mi.ShapePtr(shape), shape_ptr)
        si.shape = shape_ptr
        return si

    # ---- emitters ----------------------------------------------------------------------
    @dr.syntax
    def skip_area_emitters(self, ray, si, here, active=True):
        """``(si, here)`` with area emitters made transparent, as Mitsuba's path and volpath
        treat camera rays under ``hide_emitters`` (``Integrator::skip_area_emitters``):
        where ``active`` and ``si`` (the hit of ``ray``, ``here`` its departure) lies on a
        shape with an emitter, the first interaction beyond it, and beyond any further
        emitting shapes, along ``ray`` (``t`` measured from ``ray.o``); elsewhere ``si``."""
        skip = mi.Bool(active) & si.is_valid() & (si.emitter(self.scene) != None)  # noqa: E711
        t = mi.Float(si.t)                    # along ray, to the interaction being skipped
        while dr.hint(skip, exclude=[ray, self]):    # (read-only: outside the loop state)
            si_n, here_n = self.ray_intersect(si.spawn_ray(ray.d), skip, here)
            si_n.t = si_n.t + t
            si[skip] = si_n
            here = dr.select(skip, here_n, here)
            t = dr.select(skip, si_n.t, t)
            skip &= si.is_valid() & (si.emitter(self.scene) != None)  # noqa: E711
        return si, here

    def sample_emitter_direction(self, ref, sample, test_visibility=False, active=True,
                                 departure=None):
        """``(ds, weight)`` as Mitsuba's ``scene.sample_emitter_direction``: one of the
        scene's emitters chosen as Mitsuba chooses it (``scene.sample_emitter``: uniformly,
        or by ``sampling_weight``), then a direction towards it from ``ref``; ``weight`` is
        the emitted radiance over the pdf (solid angle, the choice included), zero where the
        emitter faces away. Emitters on exact-mode ``spherepatch`` shapes are sampled on the
        smooth surface by area (:mod:`sphere_patch.mitsuba.emission`), never by the stand-in mesh
        Mitsuba holds of them; the others by Mitsuba. ``test_visibility``: zero (weight and
        pdf) where the smooth scene blocks the segment (:meth:`spawn_ray_to`); ``departure``:
        where ``ref`` lies on a patch (from :meth:`ray_intersect`)."""
        active = mi.Bool(active)
        geo = self.geometry
        if geo is None or not geo.emitting:
            ds, weight = self.scene.sample_emitter_direction(ref, sample, False, active)
        else:
            ds, weight = self._sample_emitters(ref, sample, active)
        if test_visibility:
            visible = active & (ds.pdf != 0.0)
            occluded = self.ray_test(self.spawn_ray_to(ref, ds, visible), visible, departure)
            weight[occluded] = 0.0
            ds.pdf[occluded] = 0.0
        return ds, weight

    def pdf_emitter_direction(self, ref, ds, active=True, at=None):
        """The pdf (solid angle at ``ref``, the emitter's choice included) with which
        :meth:`sample_emitter_direction` draws ``ds``, a direction sample made from a
        surface interaction that :meth:`ray_intersect` returned; ``at``: the departure
        returned with it (where it lies on a patch: the smooth emitters' pdf needs the
        barycentrics), required in a scene with emitting smooth shapes."""
        active = mi.Bool(active)
        geo = self.geometry
        if geo is None or not geo.emitting:
            return self.scene.pdf_emitter_direction(ref, ds, active)
        if at is None:
            raise ValueError("pdf_emitter_direction: this scene has emitting spherepatch "
                             "shapes; pass at=, the departure of the interaction")
        on_patch = active & (at.patch != INVALID)
        on_patch &= dr.gather(mi.Float, geo.patch_pmf, at.patch, on_patch) > 0.0
        pdf = self.scene.pdf_emitter_direction(ref, ds, active & ~on_patch)
        # the area element and the normal at the hit from the surface's jet there, as the
        # sampler has them (si.n may come from Newton's last iterate, 1e-3 rad off)
        patch = geo.ps.table.fetch(at.patch, on_patch)
        _, t1, t2, J = emission.surface_element(patch, at.b1, at.b2)
        pdf_patch = self._patch_pdf(at.patch, mi.Vector3f(t1), mi.Vector3f(t2), J, ds.d,
                                    ds.dist, on_patch)
        return dr.select(on_patch, pdf_patch, pdf)

    def spawn_ray_to(self, ref, ds, active=True):
        """The shadow ray from ``ref`` to the emitter sample ``ds`` (``ref.spawn_ray_to``),
        stopping short of a sample on a smooth patch by :meth:`_shadow_margin`, so that the
        kernel's root at the sample (float32, on the ray only to within its acceptance
        tolerance) does not block it."""
        ray = ref.spawn_ray_to(ds.p)
        geo = self.geometry
        if geo is None or not geo.emitting:
            return ray
        on_patch = mi.Bool(False)
        diameter = mi.Float(0.0)
        for em in geo.emitting:
            mine = mi.Bool(active) & (ds.emitter == mi.EmitterPtr(em.emitter))
            on_patch |= mine
            diameter = dr.select(mine, em.diameter, diameter)
        margin = self._shadow_margin(ray.o, ds, diameter)
        ray.maxt = dr.select(on_patch, dr.maximum(ray.maxt - margin, 0.5 * ray.maxt), ray.maxt)
        return ray

    def _shadow_margin(self, o, ds, diameter):
        """How far before a sample ``ds`` on a patch (of diameter at most ``diameter``) a
        shadow ray from ``o`` must stop.

        The kernel accepts a root r within delta = 0.01 sqrt(eps) D + 16 eps s of the ray
        (``intersect.newton_patch``'s acceptance; eps the float32 epsilon, s the largest
        coordinate of the ray's origin and r in the prisms' frame) and reports t, the
        projection of r on the ray. The sample lies on the surface to within the rounding
        of r_s in float32 (a few eps s) and of its world position (eps |p| per coordinate,
        under 16 eps |p|). Two surface points within delta' of one ray, where the surface
        crosses the ray at |cos| = c, lie within delta' / c of each other along it (the
        surface locally a plane; curvature enters at second order). So the root at the
        sample lies within (delta + 16 eps |p|) / c of ds.dist: the margin is twice that.
        Where that exceeds half the distance (c below ~1e-5 for a unit scene), the ray stops
        at half way (the sample then counts as occluded by its own surface if the root
        there falls short: a sliver of grazing directions weighted by c, ~1e-5 of the
        light)."""
        geo = self.geometry
        eps = dr.epsilon(mi.Float)
        frame = mi.Vector3f(*map(float, geo.ps.frame_origin))
        s_local = dr.maximum(dr.max(dr.abs(ds.p - frame)), dr.max(dr.abs(o - frame)))
        delta = ACCEPT_SQRT_EPS * dr.sqrt(eps) * diameter + 16.0 * eps * (s_local + dr.max(dr.abs(ds.p)))
        c = dr.abs(dr.dot(ds.d, ds.n))
        return dr.select(c > 0, 2.0 * delta / dr.select(c > 0, c, 1.0), dr.inf)

    def _sample_emitters(self, ref, sample, active):
        """Mitsuba's emitter choice, then its own sampling or ours on the smooth ones."""
        scene, geo = self.scene, self.geometry
        many = len(scene.emitters()) > 1
        if many:
            index, choice_weight, x = scene.sample_emitter(sample.x, active)
        else:   # Mitsuba's single-emitter branch: the sample is used as it is
            index, choice_weight, x = mi.UInt32(0), mi.Float(1.0), mi.Float(sample.x)
        sample = mi.Point2f(x, sample.y)
        slot = dr.gather(mi.UInt32, geo.emitter_slot, index, active)
        on_patch = active & (slot != INVALID)
        other = active & ~on_patch
        emitter = dr.gather(mi.EmitterPtr, scene.emitters_dr(), index, other)
        ds, weight = emitter.sample_direction(ref, sample, other)
        if many:
            ds.pdf *= scene.pdf_emitter(index, other)
            weight *= choice_weight
        ds_p, weight_p = self._sample_patches(ref, slot, sample, on_patch)
        return dr.select(on_patch, ds_p, ds), dr.select(on_patch, weight_p, weight)

    def _sample_patches(self, ref, slot, sample, active):
        """A direction from ``ref`` to a point of the emitting smooth shape ``slot`` (an
        index into ``geometry.emitting``), drawn by area: the patch f by P(f) (``sample.y``,
        reused), the barycentrics uniformly (``square_to_uniform_triangle``), as Mitsuba's
        mesh draws a triangle and a point on it, but on r_s."""
        geo = self.geometry
        width = dr.width(sample.x)
        patch = dr.zeros(mi.UInt32, width)
        y = mi.Float(sample.y)
        emitter = dr.zeros(mi.EmitterPtr, width)
        for j, em in enumerate(geo.emitting):
            mine = active & (slot == j)
            f, y_j = em.distribution.sample_reuse(sample.y, mine)
            patch[mine] = f + em.first
            y[mine] = y_j
            emitter = dr.select(mine, mi.EmitterPtr(em.emitter), emitter)
        b = mi.warp.square_to_uniform_triangle(mi.Point2f(sample.x, y))
        b1, b2 = b.x, b.y
        r, t1, t2, J = emission.surface_element(geo.ps.table.fetch(patch, active), b1, b2)
        p = mi.Point3f(r) + mi.Vector3f(*map(float, geo.ps.frame_origin))
        d = p - ref.p
        dist = dr.norm(d)
        d = d / dr.select(dist > 0, dist, 1.0)
        t1, t2 = mi.Vector3f(t1), mi.Vector3f(t2)
        si = self._interaction(patch, b1, b2, p, t1, t2, d, ref.time, ref.wavelengths, active)
        ds = dr.zeros(mi.DirectionSample3f, width)
        ds.p, ds.n, ds.uv, ds.time = si.p, si.n, si.uv, ref.time
        ds.d, ds.dist = d, dist
        ds.delta = mi.Bool(False)
        ds.emitter = emitter
        ds.pdf = self._patch_pdf(patch, t1, t2, J, d, dist, active)
        ok = active & (ds.pdf > 0.0)
        value = emitter.eval(si, ok)      # zero where the emitter faces away (area: one-sided)
        weight = dr.select(ok, value / dr.select(ok, ds.pdf, 1.0), 0.0)
        return ds, weight

    def _patch_pdf(self, patch, t1, t2, J, d, dist, active):
        """Solid-angle pdf of a direction ``d`` to the point at distance ``dist`` of
        ``patch`` with tangents ``t1``, ``t2`` and area element ``J`` there: Mitsuba's pmf
        of the emitter times p_A = P(f) 2 / J (the position's density per unit area,
        :mod:`sphere_patch.mitsuba.emission`) times dist^2 / |cos|, cos against the unit normal
        along t1 x t2."""
        geo = self.geometry
        shape = dr.gather(mi.UInt32, geo.patch_shape, patch, active)
        choice = dr.gather(mi.Float, geo.shape_emitter_pmf, shape, active)
        ok = active & (J > 0)
        safe_J = dr.select(ok, J, 1.0)
        p_area = choice * dr.gather(mi.Float, geo.patch_pmf, patch, active) * 2.0 / safe_J
        c = dr.abs(dr.dot(d, dr.normalize(dr.cross(t1, t2))))
        ok &= c > 0
        return dr.select(ok, p_area * dr.square(dist) / dr.select(ok, c, 1.0), 0.0)


def smooth_scene(scene, cache, shading="true", exact_jet=False):
    """The :class:`SmoothScene` of ``scene``, its geometry built on the first call and kept
    in ``cache`` (a dict the integrator owns: id(scene) -> (scene, geometry, versions);
    scenes take no weak references, so the entry holds its scene, as long as the integrator
    lives). Rebuilt when a shape's surface changed (a shape's ``version``, where it has
    one)."""
    cls = shape_class()
    versions = tuple(getattr(s, "version", 0) for s in scene.shapes() if isinstance(s, cls))
    key = id(scene)
    entry = cache.get(key)
    if entry is None or entry[0] is not scene or entry[2] != versions:
        entry = cache[key] = (scene, scene_geometry(scene, cls), versions)
    return SmoothScene(scene, entry[1], shading, exact_jet)
