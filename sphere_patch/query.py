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
walk skips the ball around the origin instead, :mod:`sphere_patch.sheets`). That
bookkeeping is kept here: :meth:`~SmoothScene.ray_intersect` returns, with the interaction,
an opaque *departure* for the rays spawned from it, and both queries take one
(:meth:`~SmoothScene.nowhere` for rays that leave no patch: camera rays, rays from a medium
or an emitter). An integrator only passes it along with the ray.

The geometry (one :class:`~sphere_patch.patchset.PatchSet` of all exact-mode shapes) is
built once per scene and cached by the integrator (:func:`smooth_scene`)."""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from .intersect import Origin, trace
from .patchset import PatchSet, build_patch_set, hull_scene, local_frame_origin, patch_arrays
from .records import INTERNAL, INVALID
from .surface import pooled


@dataclasses.dataclass
class SceneGeometry:
    """The smooth surfaces of one scene, as the kernel sees them."""

    ps: PatchSet
    shapes: list            # the SpherePatchShape objects, in shape-index order
    patch_shape: object     # UInt32 per patch: its shape index
    patch_offset: object    # UInt32 per shape: its first row of the scene's table
    corner_uv: object       # Float per patch x 6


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
        from .shape import SceneError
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
    return SceneGeometry(ps=ps, shapes=shapes,
                         patch_shape=pooled(mi.UInt32(np.concatenate(shape_idx))),
                         patch_offset=mi.UInt32(np.array(offsets, np.uint32)),
                         corner_uv=pooled(mi.Float(np.concatenate(uvs).ravel())))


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
        geo = self.geometry
        patch_id = res.patch
        b1, b2 = res.b1, res.b2
        b3 = 1.0 - b1 - b2
        p, t1, t2 = mi.Point3f(res.point), mi.Vector3f(res.dr1), mi.Vector3f(res.dr2)
        if self.exact_jet:
            _, t1, t2 = geo.ps.table.fetch(patch_id, active).jet(b1, b2)
            t1, t2 = mi.Vector3f(t1), mi.Vector3f(t2)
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
        si.wi = si.to_local(-ray.d)
        shape_ptr = dr.zeros(mi.ShapePtr)
        for k, shape in enumerate(geo.shapes):
            shape_ptr = dr.select(idx == k, mi.ShapePtr(shape), shape_ptr)
        si.shape = shape_ptr
        return si


def smooth_scene(scene, cache, shading="true", exact_jet=False):
    """The :class:`SmoothScene` of ``scene``, its geometry built on the first call and kept
    in ``cache`` (a dict the integrator owns: id(scene) -> (scene, geometry, versions);
    scenes take no weak references, so the entry holds its scene, as long as the integrator
    lives). Rebuilt when a shape's surface changed (a shape's ``version``, where it has
    one)."""
    from .plugins import shape_class

    cls = shape_class()
    versions = tuple(getattr(s, "version", 0) for s in scene.shapes() if isinstance(s, cls))
    key = id(scene)
    entry = cache.get(key)
    if entry is None or entry[0] is not scene or entry[2] != versions:
        entry = cache[key] = (scene, scene_geometry(scene, cls), versions)
    return SmoothScene(scene, entry[1], shading, exact_jet)
