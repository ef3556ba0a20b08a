"""``sphere-patch compare``: the smooth surface beside what users would use instead.

One object, one camera, one set of lights, rendered as

============== ===================================================================== ==========
panel          what                                                                  integrator
============== ===================================================================== ==========
flat           the control mesh with face normals (``mi.Mesh`` without normals)     path
vertex         the control mesh with Mitsuba's smooth shading (its vertex normals)  path
phong          Phong tessellation (a = 3/4), tessellated finely, its own normals    path
pn             PN triangles (cubic), tessellated finely, its own normals            path
paper_true     the spherical interpolation traced directly, true normal             spherepatch_path
paper_vertex   the same surface, shading normal = blend of the vertex normals       spherepatch_path
smooth_true    ``method="smooth"`` (tangent-continuous variant), true normal        spherepatch_path
reference      the exact surface, where one is known (see :func:`find_reference`)   path
============== ===================================================================== ==========

Everything else of the scene (sensor, floor, lights, the object's BSDF, the integrator's
``max_depth``) is shared: for an XML scene the loaded objects themselves are reused; for a
bare mesh file a default studio scene is built around it (:func:`mesh_case`).

Outputs in ``DIR``: ``<panel>.exr`` (mean of the passes, linear RGB), ``side_by_side.png``
(labelled), ``crop_silhouette.png`` and ``crop_shadow.png`` (zoomed windows, same place in
every panel), ``difference.png`` (signed luminance difference to the reference, shared colour
bar) and ``summary.json`` (the measured numbers, see :func:`measure`).

Each panel is rendered in ``passes`` independent passes (disjoint seeds per panel), so every
difference can be tested against its own noise (block t statistics, as in the render tests).
A panel, its passes and its coverage, is one task (:func:`panel_task`), run in this process or
on a Dask cluster (``--workers``, ``--scheduler``; :mod:`sphere_patch.tools.tasks`).
Silhouettes are measured without noise: object coverage from camera rays (``ss x ss`` per
pixel) against each panel's geometry (Embree for meshes and Mitsuba's shapes, the Newton
kernel for the smooth surfaces).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time

import numpy as np

from ..errors import SpherePatchError
from ..mesh import prepare as _mesh
from ..mesh.tessellate import grid_points
from ..mitsuba import plugins
from ..mitsuba.native_shape import drjit_route, fallback_reason
from ..mitsuba.shape_props import world_patch_mesh
from ..surface.geometry import mitsuba_mesh
from ..tools.render import load_scene, merge, parse_resolution, render_pass, srgb8, write_exr
from ..tools.tasks import (Progress, add_options, cached, check_count, open_runner,
                           runner_from_args, ship as ship_files, unpack)
from ..trace.patchmesh import PatchMesh
from . import methods, references as refs
from .figures import difference_figure, labelled_grid, measure, pick_windows

#: key -> (label, kind). Order is the order of the panels in every figure.
PANELS = {
    "flat": ("flat mesh (face normals)", "mesh"),
    "vertex": ("mesh + vertex normals", "mesh"),
    "phong": ("Phong tessellation", "tess"),
    "pn": ("PN triangles", "tess"),
    "paper_true": ("sph. interp. paper, true normal", "patch"),
    "paper_vertex": ("sph. interp. paper, vertex shading", "patch"),
    "smooth_true": ("sph. interp. smooth, true normal", "patch"),
    "reference": ("exact surface (reference)", "ref"),
}
DEFAULT_PANELS = tuple(PANELS)


# ----------------------------------------------------------------------------------------
# The case: what stays the same in every panel
# ----------------------------------------------------------------------------------------

@dataclasses.dataclass
class Case:
    name: str
    sensor: object                 # mi.Sensor (shared)
    background: dict               # name -> mi object or dict (floor, lights, ...)
    objects: list                  # [(PatchMesh in world space, bsdf)]
    max_depth: int
    reference: object = None       # a ReferenceSpec (see find_reference) or None
    source: str = ""


def _mi():
    import mitsuba as mi

    if mi.variant() is None or mi.variant().startswith("scalar"):
        mi.set_variant("llvm_ad_rgb")
    plugins.register()
    return mi


def scene_case(path, resolution=None, spp=None):
    """The case of an XML scene: its spherepatch shapes become the compared objects."""
    mi = _mi()
    with drjit_route():    # the shapes' patch meshes, which the native shapes do not carry
        scene = load_scene(path, mi.variant(), spp, resolution)
    objects, background = [], {}
    for k, s in enumerate(scene.shapes()):
        if type(s).__name__ == "SpherePatchShape":
            objects.append((s.patch_mesh, s.user_bsdf))
        else:
            background[f"shape_{k}"] = s
    for k, e in enumerate(scene.emitters()):
        if e.get_shape() is None:
            background[f"emitter_{k}"] = e
    if not objects:
        raise SpherePatchError(f"{path}: the scene has no spherepatch shape to compare")
    max_depth = int(getattr(scene.integrator(), "max_depth", 8))
    name = os.path.splitext(os.path.basename(path))[0]
    return Case(name, scene.sensors()[0], background, objects, max_depth,
                find_reference(objects), os.path.abspath(path))


def mesh_case(path, resolution=(320, 240), up="y", normals="file"):
    """A default studio scene around a bare mesh file: the mesh is centred, scaled to a
    bounding sphere of radius 1 (``up`` axis turned to +z) and set on a floor; one area light
    and a dim sky; a neutral rough-plastic BSDF."""
    mi = _mi()
    prep = _mesh.load(path, normals=normals)
    v = prep.vertices[np.unique(prep.faces[prep.valid])]
    T = mi.ScalarTransform4f
    rot = {"z": T(), "y": T().rotate([1, 0, 0], 90), "x": T().rotate([0, 1, 0], -90)}[up]
    M = np.array(rot.matrix, dtype=np.float64).reshape(4, 4)
    vr = v @ M[:3, :3].T
    lo, hi = vr.min(axis=0), vr.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(vr - centre, axis=1).max())
    s = 1.0 / radius
    lift = (centre[2] - lo[2]) * s
    to_world = T().translate([0, 0, lift]).scale(s).translate((-centre).tolist()) @ rot
    pm = world_patch_mesh(path, to_world, False, normals, "paper")
    bsdf = mi.load_dict({"type": "roughplastic", "alpha": 0.15,
                         "diffuse_reflectance": {"type": "rgb", "value": [0.75, 0.55, 0.35]}})
    target = [0, 0, lift]
    w, h = resolution
    sensor = mi.load_dict({
        "type": "perspective", "fov": 32,
        "to_world": T().look_at([2.7, -3.3, lift + 1.9], target, [0, 0, 1]),
        "film": {"type": "hdrfilm", "width": int(w), "height": int(h),
                 "rfilter": {"type": "gaussian"}},
        "sampler": {"type": "independent"}})
    background = {
        "floor": mi.load_dict({"type": "rectangle", "to_world": T().scale(8),
                               "bsdf": {"type": "diffuse", "reflectance":
                                        {"type": "rgb", "value": [0.55, 0.55, 0.52]}}}),
        "light": mi.load_dict({"type": "rectangle",
                               "to_world": T().look_at([2.0, -3.5, 5.0], target, [0, 0, 1]).scale(1.5),
                               "emitter": {"type": "area", "radiance":
                                           {"type": "rgb", "value": [11, 11, 10.4]}}}),
        "sky": mi.load_dict({"type": "constant", "radiance":
                             {"type": "rgb", "value": [0.25, 0.27, 0.32]}}),
    }
    name = os.path.splitext(os.path.basename(path))[0]
    objects = [(pm, bsdf)]
    return Case(name, sensor, background, objects, 8, find_reference(objects),
                os.path.abspath(path))


def add_shadow_light(case, azimuth=60.0, elevation=25.0, radiance=40.0):
    """Add a small area light beside the camera (``azimuth`` degrees around the object's
    vertical axis from the camera's direction, ``elevation`` above the horizon, 4 object radii
    away), so that the object casts a shadow the camera sees; the same light in every panel."""
    import mitsuba as mi

    V = np.concatenate([pm.prepared.vertices for pm, _ in case.objects])
    lo, hi = V.min(axis=0), V.max(axis=0)
    c = 0.5 * (lo + hi)
    r = float(np.linalg.norm(hi - lo)) / 2
    eye = np.array(case.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)[:3, 3]
    u = eye - c
    u[2] = 0
    u /= max(np.linalg.norm(u), 1e-12)
    a, e = np.radians(azimuth), np.radians(elevation)
    side = np.array([np.cos(a) * u[0] - np.sin(a) * u[1], np.sin(a) * u[0] + np.cos(a) * u[1], 0])
    pos = c + 4 * r * (np.cos(e) * side + np.array([0, 0, np.sin(e)]))
    case.background["shadow_light"] = mi.load_dict({
        "type": "rectangle",
        "to_world": mi.ScalarTransform4f().look_at(pos.tolist(), c.tolist(), [0, 0, 1]).scale(0.4 * r),
        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [radiance] * 3}}})
    return case


def load_case(path, resolution=None, spp=None, up="y"):
    if str(path).lower().endswith(".xml"):
        return scene_case(path, resolution, spp)
    return mesh_case(path, resolution or (320, 240), up)


@dataclasses.dataclass(frozen=True)
class CaseSpec:
    """How a case is loaded (:func:`load_case`, then :func:`add_shadow_light` if asked), so
    that every process builds the same one: picklable (it travels with each panel task) and
    hashable (the key of the per-process cache, :func:`sphere_patch.tools.tasks.cached`)."""

    source: str                     # absolute, as the workers must read it
    resolution: tuple | None = None
    spp: int | None = None
    up: str = "y"
    shadow_light: bool = False

    def load(self, shipped=None):
        """The case, once per process; from this process's copy of ``shipped``
        (:func:`sphere_patch.tools.tasks.ship`) when given."""
        if shipped is not None:
            return dataclasses.replace(self, source=unpack(shipped)).load()

        def build():
            case = load_case(self.source, self.resolution, self.spp, self.up)
            return add_shadow_light(case) if self.shadow_light else case
        return cached(("case", self), build)


# ----------------------------------------------------------------------------------------
# References
# ----------------------------------------------------------------------------------------

@dataclasses.dataclass
class ReferenceSpec:
    kind: str          # "sphere" | "cylinder" (Mitsuba shapes) | "mesh" (fine tessellation)
    label: str
    params: dict


def find_reference(objects, tol=1e-6, level=5):
    """The exact surface the (single) object's mesh samples, when it is one the project
    knows: a sphere (any centre and radius, normals radial), or one of the accuracy study's
    Table 1 surfaces in its own placement (``references.Cylinder()``, ``Cone()``,
    ``Torus()``): vertices on the surface within ``tol`` of its size and, except at the
    cone's apex, normals within 1e-4 of the exact ones. Sphere and cylinder become Mitsuba's
    analytic shapes; the torus and the cone a tessellation of the exact surface at refinement
    ``level`` (edge length / 2**level) with exact vertex normals. None otherwise."""
    if len(objects) != 1:
        return None
    prep = objects[0][0].prepared
    used = np.unique(prep.faces[prep.valid])
    V, N = prep.vertices[used], prep.normals[used]
    c = V.mean(axis=0)
    r = np.linalg.norm(V - c, axis=1)
    R = float(r.mean())
    if R > 0 and np.abs(r - R).max() < tol * R and \
            np.abs((V - c) / r[:, None] - N).max() < 1e-4:
        return ReferenceSpec("sphere", "analytic sphere (Mitsuba)",
                             {"center": c.tolist(), "radius": R})
    for ref in (refs.Cylinder(), refs.Cone(apex="faces"), refs.Torus()):
        if ref.distance(V).max() >= tol * ref.M:
            continue
        if ref.name != "cone" and np.abs(ref.normal(V) - N).max() >= 1e-4:
            continue
        if ref.name == "cylinder":
            return ReferenceSpec("cylinder", "analytic cylinder (Mitsuba)",
                                 {"p0": [0, 0, -ref.H / 2], "p1": [0, 0, ref.H / 2],
                                  "radius": ref.R})
        v, f, n = ref.mesh(level)
        return ReferenceSpec("mesh", f"exact {ref.name}, {len(f)} triangles",
                             {"vertices": v, "faces": f, "normals": n})
    return None


# ----------------------------------------------------------------------------------------
# Geometry of each panel
# ----------------------------------------------------------------------------------------

def native_mesh(mi, name, V, F, N, bsdf):
    """An ``mi.Mesh`` from arrays with ``bsdf``; without ``N`` Mitsuba shades it with face
    normals."""
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = bsdf
    return mitsuba_mesh(name, V, F, N, props)


def auto_segments(face_count, budget=160_000, lo=2, hi=32):
    """Segments per patch edge for a tessellation of about ``budget`` triangles."""
    return int(np.clip(np.ceil(np.sqrt(budget / max(face_count, 1))), lo, hi))


def tessellation(patch_mesh, method, segments):
    """``(V, F, N)``: the surface of ``method`` (a :mod:`sphere_patch.study.methods` evaluator) on
    a barycentric grid of ``segments`` per edge, points shared between faces evaluated once
    (crack-free grid keys), normals the surface's own."""
    ev = methods.build(method, patch_mesh)
    prep = patch_mesh.prepared
    face_of, bary, triangles = grid_points(prep.faces, prep.valid, segments)
    return ev.evaluate(face_of, bary), triangles, ev.normal(face_of, bary)


def write_ply(path, V, F, N):
    """ASCII PLY with float64 positions and normals (full precision, %.17g)."""
    V, F, N = np.asarray(V, np.float64), np.asarray(F, np.int64), np.asarray(N, np.float64)
    with open(path, "w") as f:
        f.write("ply\nformat ascii 1.0\n"
                f"element vertex {len(V)}\nproperty double x\nproperty double y\nproperty double z\n"
                "property double nx\nproperty double ny\nproperty double nz\n"
                f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
        np.savetxt(f, np.hstack([V, N]), fmt="%.17g")
        np.savetxt(f, np.hstack([np.full((len(F), 1), 3), F]), fmt="%d")


def _reference_object(mi, spec, bsdf):
    if spec.kind == "sphere":
        return {"type": "sphere", "center": spec.params["center"],
                "radius": spec.params["radius"], "bsdf": bsdf}
    if spec.kind == "cylinder":
        return {"type": "cylinder", "p0": spec.params["p0"], "p1": spec.params["p1"],
                "radius": spec.params["radius"], "bsdf": bsdf}
    p = spec.params
    return native_mesh(mi, "reference", p["vertices"], p["faces"], p["normals"], bsdf)


def _native_panel(mi, method):
    """Whether a patch panel of ``method`` is a native shape here (then its shading is the
    shape's property; on the Dr.Jit route it is the integrator's)."""
    import types

    opts = types.SimpleNamespace(mode="exact", method=method, emitter=None)
    return fallback_reason(opts, variant=mi.variant()) is None


def panel_objects(mi, case, panel, tmpdir, segments=None):
    """``(scene objects {name: obj}, integrator dict, info)`` of one panel."""
    label, kind = PANELS[panel]
    objs, info = {}, {}
    for k, (pm, bsdf) in enumerate(case.objects):
        prep = pm.prepared
        F = prep.faces[prep.valid]
        name = f"object_{k}"
        if panel == "flat":
            objs[name] = native_mesh(mi, name, prep.vertices, F, None, bsdf)
            info["triangles"] = int(len(F))
        elif panel == "vertex":
            objs[name] = native_mesh(mi, name, prep.vertices, F, prep.normals, bsdf)
            info["triangles"] = int(len(F))
        elif kind == "tess":
            seg = segments or auto_segments(len(F))
            V, TF, TN = tessellation(pm, panel, seg)
            objs[name] = native_mesh(mi, name, V, TF, TN, bsdf)
            info.update(segments=seg, triangles=int(len(TF)))
        elif kind == "patch":
            method, shading = panel.split("_")
            ply = os.path.join(tmpdir, f"{name}.ply")
            if not os.path.exists(ply):
                write_ply(ply, prep.vertices, F, prep.normals)
            objs[name] = {"type": "spherepatch", "filename": ply, "normals": "file",
                          "method": method, "bsdf": bsdf}
            if _native_panel(mi, method):
                objs[name]["shading"] = shading     # the native shape shades by its own
            info.update(patches=int(len(F)), method=method, shading=shading)
        elif kind == "ref":
            objs[name] = _reference_object(mi, case.reference, bsdf)
            info["reference"] = case.reference.label
    if kind == "patch":
        integrator = {"type": "spherepatch_path", "max_depth": case.max_depth}
        if not _native_panel(mi, panel.split("_")[0]):
            integrator["shading"] = panel.split("_")[1]   # the Dr.Jit route's shading
    else:
        integrator = {"type": "path", "max_depth": case.max_depth}
    return objs, integrator, info


def render_panel(mi, case, panel, spp, passes, seed0, tmpdir, segments=None):
    """``(pass stack (P, H, W, 3) float32, info)``."""
    objs, integrator, info = panel_objects(mi, case, panel, tmpdir, segments)
    d = {"type": "scene", "integrator": integrator, "sensor": case.sensor}
    d.update(case.background)
    d.update(objs)
    scene = mi.load_dict(d)
    spp_pass = max(1, int(spp) // int(passes))
    t0 = time.perf_counter()
    stack = []
    for k in range(int(passes)):
        stack.append(render_pass(scene, spp_pass, seed0 + k)[:, :, :3])
    info["seconds"] = round(time.perf_counter() - t0, 3)
    info["spp"] = spp_pass * int(passes)
    stack = np.stack(stack)
    if not np.all(np.isfinite(stack)):
        raise SpherePatchError(f"{case.name}/{panel}: the render has NaN or Inf pixels")
    return stack, info


def panel_task(spec, panel, spp, passes, seed0, segments, ss, shipped=None):
    """Task: one panel of the case ``spec`` (read from ``shipped`` when given), rendered
    (:func:`render_panel`) and its object coverage measured (:func:`coverage`, ``ss x ss``
    rays per pixel) -> (pass stack, info, coverage)."""
    mi = _mi()
    case = spec.load(shipped)
    with tempfile.TemporaryDirectory(prefix="sphere_patch_compare_") as tmp:
        stack, info = render_panel(mi, case, panel, spp, passes, seed0, tmp, segments)
        t0 = time.perf_counter()
        cov = coverage(mi, case, panel, camera_rays(mi, case.sensor, ss), tmp, segments)
    info["coverage_seconds"] = round(time.perf_counter() - t0, 3)
    return stack, info, cov


# ----------------------------------------------------------------------------------------
# Coverage (silhouettes without noise)
# ----------------------------------------------------------------------------------------

def camera_rays(mi, sensor, ss):
    """World-space camera rays, ``ss x ss`` stratified per pixel: (o, d) of shape
    (H, W, ss*ss, 3)."""
    w, h = (int(x) for x in sensor.film().size())
    u = (np.arange(ss) + 0.5) / ss
    px, py = np.meshgrid(np.arange(w), np.arange(h))
    sx = (px[..., None, None] + u[None, None, None, :]) / w          # (h, w, 1, ss)
    sy = (py[..., None, None] + u[None, None, :, None]) / h          # (h, w, ss, 1)
    sx, sy = np.broadcast_arrays(sx, sy)
    pos = mi.Point2f(mi.Float(sx.ravel().astype(np.float32)), mi.Float(sy.ravel().astype(np.float32)))
    n = sx.size
    ray, _ = sensor.sample_ray(mi.Float(np.zeros(n, np.float32)), mi.Float(np.full(n, 0.5, np.float32)),
                               pos, mi.Point2f(mi.Float(np.full(n, 0.5, np.float32)),
                                               mi.Float(np.full(n, 0.5, np.float32))))
    o = np.array(ray.o, dtype=np.float64).T.reshape(h, w, ss * ss, 3)
    dirs = np.array(ray.d, dtype=np.float64).T.reshape(h, w, ss * ss, 3)
    return o, dirs


def coverage(mi, case, panel, rays, tmpdir, segments=None):
    """Fraction of each pixel's camera rays that hit the object of ``panel``, (H, W)."""
    o, d = rays
    h, w, n, _ = o.shape
    kind = PANELS[panel][1]
    if kind == "patch":
        method = panel.split("_")[0]
        hit = np.zeros(h * w * n, bool)
        for pm, _ in case.objects:
            prep = pm.prepared
            m = PatchMesh(prep.vertices, prep.faces[prep.valid], prep.normals, method=method)
            res = m.intersect(o.reshape(-1, 3), d.reshape(-1, 3))
            hit |= np.isfinite(np.asarray(res.t))
        return hit.reshape(h, w, n).mean(axis=2)
    objs, _, _ = panel_objects(mi, case, panel, tmpdir, segments)
    scene = mi.load_dict({"type": "scene", **objs})
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[..., i].ravel().astype(np.float32)) for i in range(3))),
                   mi.Vector3f(*(mi.Float(d[..., i].ravel().astype(np.float32)) for i in range(3))))
    valid = np.array(scene.ray_test(ray), dtype=bool)
    return valid.reshape(h, w, n).mean(axis=2)


def shadow_mask(mi, case, panel, tmpdir, segments=None):
    """Per pixel (centre ray): whether the visible point (floor or object, geometry of
    ``panel``) is in the object's shadow from the centre of some area light: cast shadows on
    the floor and attached shadows on the object alike. None when the scene has no area light."""
    import drjit as dr

    centres = [np.array(e.get_shape().bbox().center(), dtype=np.float64).ravel()
               for e in _background_emitters(case) if e.get_shape() is not None]
    if not centres:
        return None
    objs, _, _ = panel_objects(mi, case, panel, tmpdir, segments)
    full = mi.load_dict({"type": "scene", **{k: v for k, v in case.background.items()
                                              if isinstance(v, mi.Shape)}, **objs})
    obj_only = mi.load_dict({"type": "scene", **panel_objects(mi, case, panel, tmpdir, segments)[0]})
    o, d = camera_rays(mi, case.sensor, 1)
    h, w = o.shape[:2]
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[..., i].ravel().astype(np.float32)) for i in range(3))),
                   mi.Vector3f(*(mi.Float(d[..., i].ravel().astype(np.float32)) for i in range(3))))
    si = full.ray_intersect(ray)
    shadow = np.zeros(h * w, bool)
    for c in centres:
        sray = si.spawn_ray_to(mi.Point3f(*(float(x) for x in c)))
        blocked = obj_only.ray_test(sray) & si.is_valid()
        dr.eval(blocked)
        shadow |= np.array(blocked, dtype=bool)
    return shadow.reshape(h, w)


def _background_emitters(case):
    import mitsuba as mi
    out = []
    for v in case.background.values():
        if isinstance(v, mi.Shape) and v.emitter() is not None:
            out.append(v.emitter())
    return out


def silhouette_displacement(cov, cov_base):
    """Mean distance in pixels between two silhouettes: the area (pixels) where the two
    coverages disagree over the length (pixels) of the base silhouette, estimated as the sum
    of the coverage gradient's magnitude."""
    gy, gx = np.gradient(cov_base)
    length = float(np.hypot(gx, gy).sum())
    return float(np.abs(cov - cov_base).sum() / max(length, 1e-9))


def compare(source, out_dir, panels=DEFAULT_PANELS, resolution=None, spp=32, passes=4,
            ss=3, segments=None, up="y", crop=None, zoom=3, shadow_light=False, progress=True,
            runner=None, ship=False):
    """Render every panel of ``source`` (XML scene or mesh file) into ``out_dir`` and write
    the figures and ``summary.json``. The panels are tasks (:func:`panel_task`) on
    ``runner`` (:mod:`sphere_patch.tools.tasks`; default: this process), followed by one progress
    bar over all their passes and a line per finished panel (``progress=None``: neither);
    ``ship``: send the source's files with the tasks (:func:`sphere_patch.tools.tasks.ship`).
    Returns the summary dict."""
    check_count("--spp", spp)
    check_count("--passes", passes, 2)      # the noise estimates need two passes

    if runner is None:
        with open_runner() as runner:
            return compare(source, out_dir, panels, resolution, spp, passes, ss, segments, up,
                           crop, zoom, shadow_light, progress, runner, ship)
    mi = _mi()
    os.makedirs(out_dir, exist_ok=True)
    spec = CaseSpec(os.path.abspath(source), None if resolution is None else tuple(resolution),
                    spp, up, bool(shadow_light))
    case = spec.load()
    panels = [p for p in panels if p in PANELS]
    unknown = sorted(set(panels) - set(PANELS))
    if unknown:
        raise SpherePatchError(f"unknown panels {unknown}; choose from {list(PANELS)}")
    if case.reference is None:
        panels = [p for p in panels if p != "reference"]
    if not panels:
        raise SpherePatchError("no panels to render")

    stacks, infos, covs, means = {}, {}, {}, {}
    t_all = time.perf_counter()
    bar = Progress(len(panels) * int(passes), desc=case.name, enabled=bool(progress))
    shipped = runner.share(ship_files(spec.source)) if ship else None
    calls = [(spec, p, spp, passes, 100_000 * (i + 1), segments, ss, shipped)
             for i, p in enumerate(panels)]
    try:
        for i, (stack, info, cov) in runner.run(panel_task, calls):
            panel = panels[i]
            stacks[panel], infos[panel], covs[panel] = stack, info, cov
            means[panel] = merge(stack)
            write_exr(os.path.join(out_dir, f"{panel}.exr"), means[panel],
                      {"panel": panel, "label": PANELS[panel][0], "source": case.source,
                       "spp": info["spp"], "passes": passes})
            h, w = stack.shape[1:3]
            bar.advance(len(stack), h * w * info["spp"])
            if progress:
                bar.write(f"{case.name}: {panel:<13} {info['seconds']:7.2f} s render "
                          f"({info['spp']} spp), {info['coverage_seconds']:.2f} s coverage")
    finally:
        bar.close()

    labels = {p: PANELS[p][0] for p in panels}
    if "reference" in panels:
        labels["reference"] = case.reference.label
    H, W = means[panels[0]].shape[:2]
    base = "reference" if "reference" in panels else None
    diff_base = base or ("smooth_true" if "smooth_true" in panels else panels[-1])
    sil_base = base or ("flat" if "flat" in panels else panels[0])

    # numbers
    summary = {"case": case.name, "source": case.source, "resolution": [W, H], "spp": spp,
               "shadow_light": bool(shadow_light),
               "passes": passes, "coverage_rays_per_pixel": ss * ss,
               "reference": case.reference.label if case.reference else None,
               "image_base": diff_base, "silhouette_base": sil_base, "panels": {}}
    for p in panels:
        row = dict(label=labels[p], **infos[p])
        row["silhouette_px"] = silhouette_displacement(covs[p], covs[sil_base])
        if p != diff_base:
            row.update(measure(stacks[p], stacks[diff_base]))
        summary["panels"][p] = row

    # figures
    tiles = [srgb8(means[p]) for p in panels]
    cols = 4 if len(panels) > 4 else len(panels)
    labelled_grid(tiles, [labels[p] for p in panels], cols,
                  title=f"{case.name}: {W}x{H}, {spp} spp").save(os.path.join(out_dir, "side_by_side.png"))
    union = np.max(np.stack([covs[p] for p in panels]), axis=0)
    size = crop or max(8, min(H, W) // 4)
    with tempfile.TemporaryDirectory(prefix="sphere_patch_compare_") as tmp:
        shadow = shadow_mask(mi, case, "reference" if base else "flat", tmp, segments)
    windows = pick_windows([means[p] for p in panels if p != diff_base] + [means[diff_base]],
                           union, covs[sil_base], size, shadow)
    summary["crops"] = {}
    for name, (y, x, s) in zip(("silhouette", "shadow"), windows):
        crops = [srgb8(means[p][y:y + s, x:x + s]) for p in panels]
        labelled_grid(crops, [labels[p] for p in panels], cols, scale=zoom,
                      title=f"{case.name}: {name} crop, pixels ({x}, {y}) - ({x + s}, {y + s}), x{zoom}"
                      ).save(os.path.join(out_dir, f"crop_{name}.png"))
        summary["crops"][name] = {"x": x, "y": y, "size": s}
    what = "the reference" if base else f"'{diff_base}' (no exact surface is known for this case)"
    difference_figure(os.path.join(out_dir, "difference.png"), panels, means, diff_base, labels,
                      f"{case.name}: luminance of each panel minus {what}")
    summary["seconds"] = round(time.perf_counter() - t_all, 2)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def summary_lines(summary):
    """Human-readable table of one case's numbers."""
    base = summary["image_base"]
    lines = [f"{summary['case']}: {summary['resolution'][0]}x{summary['resolution'][1]}, "
             f"{summary['spp']} spp in {summary['passes']} passes; images vs {base}, "
             f"silhouettes vs {summary['silhouette_base']}",
             f"  {'panel':<13} {'silhouette px':>13} {'mean |diff|':>11} {'noise':>7} "
             f"{'blocks |t|>6':>12} {'render s':>8}"]
    for p, r in summary["panels"].items():
        if "mean_abs_diff" in r:
            img = f"{100 * r['mean_abs_diff']:10.2f}% {100 * r['noise_floor']:6.2f}% " \
                  f"{100 * r['blocks_differ']:11.1f}%"
        else:
            img = f"{'(base)':>11} {'':>7} {'':>12}"
        lines.append(f"  {p:<13} {r['silhouette_px']:13.3f} {img} {r['seconds']:8.1f}")
    return lines


def _cmd(args):
    res = parse_resolution(args.resolution)
    panels = tuple(args.panels.split(",")) if args.panels else DEFAULT_PANELS
    bad = sorted(set(panels) - set(PANELS))
    if bad:
        raise SpherePatchError(f"unknown panels {bad}; choose from {','.join(PANELS)}")
    with runner_from_args(args) as runner:
        s = compare(args.source, args.output, panels, res, args.spp, args.passes, args.ss,
                    args.segments, args.up, shadow_light=args.shadow_light, runner=runner,
                    ship=args.ship)
    print("\n".join(summary_lines(s)))
    print(f"wrote {args.output}/: " + ", ".join(f"{p}.exr" for p in s["panels"]) +
          ", side_by_side.png, crop_silhouette.png, crop_shadow.png, difference.png, summary.json")


def register(sub):
    p = sub.add_parser("compare", help="render the smooth surface beside flat, vertex-normal, "
                                       "Phong, PN and the exact surface")
    p.add_argument("source", metavar="MESH_OR_SCENE",
                   help="Mitsuba XML scene with spherepatch shapes, or a mesh file")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--resolution", help="WxH (default: the scene's, 320x240 for meshes)")
    p.add_argument("--spp", type=int, default=32, help="samples per pixel per panel (default 32)")
    p.add_argument("--passes", type=int, default=4,
                   help="independent passes per panel, for the noise estimate (default 4)")
    p.add_argument("--ss", type=int, default=3, help="coverage rays per pixel side (default 3)")
    p.add_argument("--segments", type=int, help="segments per patch edge of the Phong and PN "
                                                "tessellations (default: about 160k triangles)")
    p.add_argument("--panels", help=f"comma-separated subset of {','.join(PANELS)}")
    p.add_argument("--up", choices=("x", "y", "z"), default="y",
                   help="up axis of a bare mesh file (default y)")
    p.add_argument("--shadow-light", action="store_true",
                   help="add a small area light beside the camera so that a cast shadow is "
                        "visible (the same in every panel)")
    add_options(p)
    p.set_defaults(func=_cmd)
