"""The ``spherepatch`` Mitsuba shape: a mesh file turned into smooth patches.

On the CPU variants, exact mode is a native Mitsuba shape (:mod:`sphere_patch.native`): the
``spherepatch`` plugin prepares the mesh here and returns a ``spherepatch_native`` shape
(C++), which every Mitsuba integrator traces. This module reads and checks the properties
(:func:`shape_props`, :func:`read_control_mesh`) for both routes and holds the Python shape
of the other two:

*The Dr.Jit route* (CUDA variants, ``method="smooth"``, an area emitter on the surface,
``SPHERE_PATCH_NATIVE=0``). Mitsuba 3.9.1 cannot take a shape whose intersection is defined
in Python, but it can take a Python subclass of ``mi.Mesh``. So the shape *is* a mesh, of no
area: the eight corners of the box around its bounding prisms (:mod:`sphere_patch.hulls`),
which give Mitsuba the shape's bounds, and one degenerate triangle. The prisms themselves go
to a Mitsuba scene of their own (:func:`sphere_patch.patchset.hull_scene`, in a frame centred
on the shapes when they lie far from the origin), where Embree finds which patches a ray may
meet, and the ``spherepatch_path`` integrator (:mod:`sphere_patch.integrator`) intersects the
smooth surface itself with the Newton kernel (:mod:`sphere_patch.intersect`). Mitsuba's
integrators see nothing of such a shape (no surface, no shadow), so a render through one is
refused when it starts (:func:`check_integrator`). The stand-in mesh carries the user's BSDF
and media, which the query layer's interactions reach through ``si.shape``.

With ``mode="tessellated"`` the shape is instead an ordinary Mitsuba mesh of the smooth
surface (:func:`sphere_patch.tessellate.adaptive_levels`): within ``max_error`` of it
everywhere, exact surface normals as vertex normals, the file's UVs, the user's BSDF. Every
integrator, instancing and ``mi.traverse`` see it as any mesh, and ``spherepatch_path`` too.

Properties (XML or ``mi.load_dict``): :data:`sphere_patch.parameters.SHAPE`, whose records
:func:`shape_props` reads and ``docs/plugins.md`` lists (generated from them).

A PLY file's vertex and face attributes (``vertex_color``, ..., as Mitsuba's ``ply`` names
and reads them, :func:`sphere_patch.loaders.ply_attributes`) become the tessellated mesh's
attributes (``has_attribute``, ``mesh_attribute`` textures), vertex ones interpolated onto its
vertices by their barycentrics in their patch; an exact-mode shape of such a file is refused
by name (its interactions are on no mesh that could hold them).

Properties are typed (:mod:`sphere_patch.properties`) and unread ones are reported by
Mitsuba as unreferenced, as for its own plugins. ``mi.traverse`` sees a native exact shape's
BSDF and media only (its geometry is baked in at load: docs/native.md), and a Dr.Jit-route
shape as a native mesh: ``bsdf``, ``to_world`` and the control mesh's ``vertex_positions``,
``vertex_normals`` and ``faces``; ``params.update()`` rebuilds the surface and bumps
``version``, which the integrator's cache checks. A tessellated shape is traversed as the
mesh it holds. Dr.Jit-route shapes in a ``shapegroup`` are refused at load
(:func:`check_instancing`); native ones are instanced as Mitsuba's own shapes.
"""

from __future__ import annotations

import dataclasses
import os
import threading

import numpy as np

from . import loaders, parameters, properties
from .errors import SpherePatchError

#: Mitsuba's integrators by class (``class_name()`` of the C++ ones, the Python type's name of
#: the others) -> (plugin name, ours to use instead or None).
MITSUBA_INTEGRATORS = {
    "PathIntegrator": ("path", "spherepatch_path"),
    "VolumetricPathIntegrator": ("volpath", "spherepatch_volpath"),
    "VolumetricSimplePathIntegrator": ("volpath", "spherepatch_volpath"),
    "VolpathMisIntegratorImpl": ("volpathmis", "spherepatch_volpath"),
    "VolumetricMisPathIntegrator": ("volpathmis", "spherepatch_volpath"),
    "AOVIntegrator": ("aov", "spherepatch_aov"),
    "DepthIntegrator": ("depth", "spherepatch_aov"),
    "DirectIntegrator": ("direct", None),
    "ParticleTracerIntegrator": ("ptracer", None),
    "MomentIntegrator": ("moment", None),
    "StokesIntegrator": ("stokes", None),
    "PRBIntegrator": ("prb", None),
    "BasicPRBIntegrator": ("prb_basic", None),
    "PRBVolpathIntegrator": ("prbvolpath", None),
    "DirectProjectiveIntegrator": ("direct_projective", None),
    "PRBProjectiveIntegrator": ("prb_projective", None),
}

WRONG_INTEGRATOR = ("sphere_patch: this scene has 'spherepatch' shapes in exact mode ({shapes}), "
                    "which the {name!r} integrator cannot see: its rays would miss "
                    "them (no surface, no shadow, no medium). {instead}"
                    "Or give the shapes <string name=\"mode\" value=\"tessellated\"/> and a "
                    "max_error (or max_error_rel) to render them as meshes with any integrator.")

NO_MEDIA = ("sphere_patch: the 'spherepatch' shape{s} {shapes} carr{ies} a medium, which "
            "{name!r} does not render (like Mitsuba's path, it would show clear glass). Use "
            "<integrator type=\"spherepatch_volpath\"/>.")


NATIVE_SHADING = ("sphere_patch: the {name!r} integrator's shading={shading!r} applies to "
                  "Dr.Jit-route shapes only; this scene's exact-mode 'spherepatch' shapes are "
                  "native and shade as their own property says: give them <string "
                  "name=\"shading\" value=\"{shading}\"/> (and render with any integrator)")


def is_exact(shape):
    """True for a ``spherepatch`` shape in exact mode (its surface traced by our integrators);
    tessellated ones are ordinary meshes."""
    from .plugins import shape_class

    cls = shape_class()
    return cls is not None and isinstance(shape, cls) and shape.mode == "exact"


def integrator_name(integrator):
    """The plugin name of an integrator (``'volpath'``, ``'prb'``, ours' own), else its class
    name."""
    plugin = getattr(integrator, "plugin_name", None)
    if plugin:
        return plugin
    cls = type(integrator)
    # Python integrators (prb, ...) are Python classes; C++ ones are bound as their base
    # class (MonteCarloIntegrator, ...) and say their own class through class_name()
    python = cls.__module__.split(".")[0] != "mitsuba" or cls.__name__ in MITSUBA_INTEGRATORS
    key = cls.__name__ if python else integrator.class_name()
    return MITSUBA_INTEGRATORS.get(key, (key, None))[0]


def check_integrator(scene, integrator=None):
    """Refuse (:class:`SceneError`) to render a scene with exact-mode ``spherepatch`` shapes
    through an integrator that cannot see them, naming it and ours to use instead; and a
    scene whose spherepatch shapes carry media through one of ours that renders no media.
    Called whenever a render starts (:func:`sphere_patch.plugins.install` wraps ``mi.render``
    and the integrators' ``render``), every time.

    Our integrators say what they see by class attributes: ``sees_spherepatch`` (True for
    all of ours) and ``renders_media``; those that nest others list them in ``nested``."""
    integrator = integrator or scene.integrator()
    if integrator is None:
        return
    shading = getattr(integrator, "shading", "true")
    native = [s for s in scene.shapes() if s.class_name() == "SpherePatchNative"]
    if shading != "true" and getattr(integrator, "sees_spherepatch", False) and native:
        # the native shape fills its own shading frame: the integrator's would be ignored
        raise SceneError(NATIVE_SHADING.format(name=integrator_name(integrator),
                                               shading=shading))
    exact = [s for s in scene.shapes() if is_exact(s)]
    if not exact:
        return
    names = ", ".join(repr(s.id() or s.filename) for s in exact[:3]) + \
        (", ..." if len(exact) > 3 else "")
    stack = [integrator]
    while stack:
        it = stack.pop()
        if not getattr(it, "sees_spherepatch", False):
            name = integrator_name(it)
            key = next((k for k, v in MITSUBA_INTEGRATORS.items() if v[0] == name), None)
            ours = MITSUBA_INTEGRATORS[key][1] if key else None
            instead = (f"Use <integrator type=\"{ours}\"/>, which does what {name!r} does on "
                       "the smooth surface. " if ours else
                       f"sphere_patch has no equivalent of {name!r} (see docs/mitsuba.md, "
                       "'Which integrator sees what'); spherepatch_path, spherepatch_volpath and "
                       "spherepatch_aov see the surface. ")
            raise SceneError(WRONG_INTEGRATOR.format(shapes=names, name=name, instead=instead))
        if not getattr(it, "renders_media", False):
            carrying = [s for s in exact if s.interior_medium() is not None
                        or s.exterior_medium() is not None]
            if carrying:
                many = len(carrying) > 1
                raise SceneError(NO_MEDIA.format(
                    s="s" if many else "", ies="y" if many else "ies", name=integrator_name(it),
                    shapes=", ".join(repr(s.id() or s.filename) for s in carrying)))
        stack.extend(getattr(it, "nested", ()))


INSTANCED = ("sphere_patch: {where} is an exact-mode 'spherepatch' shape inside a shapegroup "
             "'{group}'; instances of it cannot be traced as the smooth surface (Mitsuba "
             "3.9.1 hands our integrator only the Instance, not the shapes in its group, so "
             "it would see none of them). Give the shape <string name=\"mode\" "
             "value=\"tessellated\"/> and a max_error (or max_error_rel): a tessellated "
             "shape is a Mitsuba mesh, which shapegroups and instances take; or use one "
             "spherepatch shape per placement, each with its own to_world.")


def check_instancing(scene):
    """Refuse (:class:`SceneError`) a scene holding an exact-mode ``spherepatch`` shape in a
    ``shapegroup``. Called when a scene is loaded (the loaders wrapped by
    :func:`sphere_patch.plugins.install`). The scene's ``shapes()`` lists only the instances
    of a group; the group's own shapes are found by traversing the scene graph."""
    import mitsuba as mi

    if not isinstance(scene, mi.Scene):
        return scene
    for node, (parent, _) in mi.traverse(scene).hierarchy.items():
        if is_exact(node) and parent is not None and parent.class_name().startswith("ShapeGroup"):
            raise SceneError(INSTANCED.format(where=repr(node.id() or node.filename),
                                              group=parent.id()))
    return scene


#: The Dr.Jit-route shapes built by the loads under way, innermost last (see
#: :func:`check_merged`); per thread, as Mitsuba's loaders are.
_LOADING = threading.local()


def begin_load():
    """Start recording the Dr.Jit-route exact shapes that a load builds; returns its list."""
    stack = getattr(_LOADING, "stack", None)
    if stack is None:
        stack = _LOADING.stack = []
    stack.append([])
    return stack[-1]


def end_load():
    _LOADING.stack.pop()


def _record_built(shape):
    for built in getattr(_LOADING, "stack", ()):
        built.append(shape)


MERGED = ("sphere_patch: Mitsuba's scene optimisation merged the exact-mode 'spherepatch' "
          "shape{s} {names} into a plain mesh (they share a BSDF), which would render without "
          "{them}: load the scene with optimize=False (mi.load_file(..., optimize=False)), "
          "give {them} different BSDFs, or render on a CPU variant, where exact mode is a "
          "native shape that is never merged")


def check_merged(scene, built):
    """Refuse (:class:`SceneError`) a loaded ``scene`` that lost Dr.Jit-route exact shapes
    (``built`` during its load) to the loaders' optimisation, which merges meshes sharing a
    BSDF, and the stand-in of such a shape is an ``mi.Mesh``."""
    import mitsuba as mi

    if not isinstance(scene, mi.Scene) or not built:
        return scene
    present = {id(s) for s in scene.shapes()}
    for node in mi.traverse(scene).hierarchy:
        present.add(id(node))
    lost = [s for s in built if id(s) not in present]
    if lost:
        names = ", ".join(repr(s.id() or s.filename) for s in lost)
        raise SceneError(MERGED.format(s="s" if len(lost) > 1 else "", names=names,
                                       them="them" if len(lost) > 1 else "it"))
    return scene


class SceneError(SpherePatchError, ValueError):
    """A ``spherepatch`` shape or the scene around it is misconfigured."""


def _transform_matrix(to_world):
    if to_world is None:
        return np.eye(4)
    m = np.array(to_world.matrix, dtype=np.float64)
    return m.reshape(4, 4)


def world_patch_mesh(filename, to_world=None, flip_normals=False, normals="file", method="paper",
                     crease_angle=None, sharp_boundaries=False, mend_tears=True):
    """Load ``filename`` and place it in world space: a :class:`~sphere_patch.PatchMesh` whose
    vertices and normals are transformed by ``to_world`` (so the patches are built on the
    placed mesh; the construction commutes with rigid motions and uniform scaling)."""
    from . import mesh as _mesh

    prep = _mesh.load(filename, normals=normals, crease_angle=crease_angle,
                      sharp_boundaries=sharp_boundaries)
    return placed_patch_mesh(prep, to_world, flip_normals, method, mend_tears)


def placed_patch_mesh(prep, to_world=None, flip_normals=False, method="paper", mend_tears=True):
    """The :class:`~sphere_patch.PatchMesh` of the prepared mesh ``prep`` (object space)
    placed by ``to_world`` (a Mitsuba transform, a (4, 4) matrix or None), its tears mended
    unless ``mend_tears`` is False (after placing: a non-uniform scale changes them)."""
    from .patchmesh import PatchMesh

    M = to_world if isinstance(to_world, np.ndarray) else _transform_matrix(to_world)
    v = prep.vertices @ M[:3, :3].T + M[:3, 3]
    n = prep.normals @ np.linalg.inv(M[:3, :3])          # inverse transpose, row vectors
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    faces = prep.faces
    if np.linalg.det(M[:3, :3]) < 0:                      # mirroring flips the winding
        flip_normals = not flip_normals
    corner_uv = prep.corner_uv
    if flip_normals:
        # Reversing the winding flips the orientation of the surface (its normal is
        # cross(dr/db1, dr/db2)) while the vertex normals, which build it, stay.
        faces = faces[:, [0, 2, 1]]
        corner_uv = None if corner_uv is None else corner_uv[:, [0, 2, 1]]
    prep2 = dataclasses.replace(prep, vertices=v, faces=faces, normals=n, corner_uv=corner_uv)
    return PatchMesh(None, None, method=method, mend_tears=mend_tears, _prepared=prep2)


class _Held:
    """A dict of Mitsuba values kept out of Dr.Jit's sight (see the shape's ``_control``)."""

    def __init__(self, values):
        self._values = values

    def __getitem__(self, key):
        return self._values[key]


def _float32_out(x, towards):
    """``x`` (float64 array) rounded to float32 away from the box it bounds (towards
    ``towards``), so the float32 box still holds what the float64 one did."""
    x32 = x.astype(np.float32)
    inside = (x32 > x) if towards < 0 else (x32 < x)
    return np.where(inside, np.nextafter(x32, np.float32(towards)), x32)


#: Values of the shape's ``mode`` property.
MODES = ("exact", "tessellated")


def _positive(read, name, where):
    """The float property ``name`` (``read`` by :func:`sphere_patch.properties.reader`), or
    None where it is not given; a clear error unless it is a positive finite number."""
    x = read(name)
    if x is None:
        return None
    if not np.isfinite(x) or x <= 0:
        raise SceneError(f"{where}: {name} must be a positive number, got {x!r}")
    return x


def tessellation_options(props, where):
    """``(mode, (max_error, max_error_rel))`` of a shape's properties (the pair only for
    ``mode="tessellated"``, exactly one of them given), with a clear error for a bad mode,
    a missing, bad or conflicting bound, or a bound given in exact mode."""
    read = properties.reader(props, parameters.SHAPE, where)
    mode = read("mode")
    if mode not in MODES:
        raise SceneError(f"{where}: mode must be 'exact' or 'tessellated', got {mode!r}")
    absolute = _positive(read, "max_error", where)
    relative = _positive(read, "max_error_rel", where)
    if mode == "exact":
        if absolute is not None or relative is not None:
            raise SceneError(f"{where}: max_error and max_error_rel apply only with "
                             "<string name=\"mode\" value=\"tessellated\"/>; the mode is "
                             "'exact' (the surface itself, no error)")
        return mode, None
    if (absolute is None) == (relative is None):
        raise SceneError(f"{where}: mode='tessellated' needs exactly one of max_error (the "
                         "largest distance between mesh and surface, in scene units) and "
                         "max_error_rel (the same as a fraction of the bounding-box diagonal)"
                         f"; got {'both' if absolute is not None else 'neither'}")
    if relative is not None and relative >= 1:
        raise SceneError(f"{where}: max_error_rel is a fraction of the bounding-box diagonal "
                         f"and must be below 1, got {relative!r}")
    return mode, (absolute, relative)


FACE_NORMALS_EXACT = ("{where}: face_normals=true cannot apply to the smooth surface of mode "
                      "'exact' (its normals are the surface's own, continuous by "
                      "construction); give <string name=\"mode\" value=\"tessellated\"/> "
                      "and a max_error (or max_error_rel) for a faceted mesh of it, as "
                      "Mitsuba's obj and ply shapes do with face_normals")

ATTRIBUTES_EXACT = ("{where}: the PLY file has mesh attributes ({names}), which Mitsuba's "
                    "ply shape exposes (attribute textures, has_attribute) but mode 'exact' "
                    "cannot carry: its interactions are not on a Mitsuba mesh that holds "
                    "them. Give <string name=\"mode\" value=\"tessellated\"/> and a "
                    "max_error (or max_error_rel), which carries them onto the tessellation, "
                    "or remove those fields from the file")


def float32_slack(vertices, diag):
    """How far rounding to float32 can move a vertex of a surface near the mesh
    ``vertices``: half a float32 spacing per coordinate, at the largest coordinate of the
    mesh's box grown by its diagonal ``diag`` (the surface stays well within that)."""
    extent = np.abs(vertices).max() + diag
    return float(np.sqrt(3.0) * 2.0 ** -24 * extent)


def tessellated_arrays(patch_mesh, max_error, max_error_rel, where, attributes=None):
    """The Mitsuba mesh of a tessellated shape: ``(positions, normals, uv or None, faces,
    info, mesh attributes)``, float32/uint32 arrays of shape (V, 3), (V, 3), (V, 2), (T, 3).

    The surface is tessellated to ``max_error`` (or ``max_error_rel`` of the bounding-box
    diagonal) less the float32 rounding of the vertices (:func:`float32_slack`), so that the
    mesh Mitsuba stores keeps the bound; ``info`` records it: ``max_error``, ``error_bound``
    (the tessellation's bound plus the largest rounding actually made), ``triangles``,
    ``levels`` (the fewest and most segments per patch edge).

    ``attributes``: Mitsuba mesh attributes on the control mesh's patches
    (:func:`sphere_patch.loaders.corner_attributes`): ``vertex_*`` as (F, 3, dim) values at
    the patch corners, interpolated onto the tessellation's vertices by their barycentrics
    in their patch as the uv are (:func:`sphere_patch.tessellate.split_by_corners`: vertices
    split where patches see different values); ``face_*`` as (F, dim), each triangle its
    patch's row. Returned as {name: float32 (V, dim) or (T, dim)}."""
    from .errors import MeshError
    from .tessellate import split_by_corners, tessellate

    pm = patch_mesh
    diag = float(np.linalg.norm(np.ptp(pm.vertices, axis=0)))
    bound = max_error if max_error is not None else max_error_rel * diag
    name = "max_error" if max_error is not None else "max_error_rel"
    slack = float32_slack(pm.vertices, diag)
    if slack > 0.5 * bound:
        raise SceneError(f"{where}: {name} asks for {bound:.3g} (scene units), below what "
                         f"float32 vertex positions hold this far from the origin (rounding "
                         f"moves them by up to {slack:.3g}): give at least {2 * slack:.3g}")
    try:
        tess = tessellate(pm, max_error=bound - slack)
    except MeshError as exc:
        raise SceneError(f"{where}: {name}: {exc.problem}") from exc
    attributes = attributes or {}
    per_vertex = {k: a for k, a in attributes.items() if k.startswith("vertex_")}
    corner_values = (np.concatenate(list(per_vertex.values()), axis=2) if per_vertex
                     else None)
    v, n, uv, values, faces = split_by_corners(tess, pm.prepared.corner_uv, corner_values)
    out, column = {}, 0
    for key, a in per_vertex.items():
        out[key] = values[:, column:column + a.shape[2]].astype(np.float32)
        column += a.shape[2]
    for key, a in attributes.items():
        if key.startswith("face_"):
            out[key] = np.asarray(a, np.float32)[tess.plan.tri_face]
    v32 = v.astype(np.float32)
    rounding = float(np.linalg.norm(v32 - v, axis=1).max(initial=0.0))
    info = {"max_error": bound, "error_bound": tess.error_bound + rounding,
            "triangles": len(faces), "levels": (int(tess.plan.levels[pm.valid].min()),
                                                int(tess.plan.levels.max()))}
    return (v32, n.astype(np.float32), None if uv is None else uv.astype(np.float32),
            faces.astype(np.uint32), info, out)


@dataclasses.dataclass
class ShapeProps:
    """A ``spherepatch`` shape's properties, read and checked (:func:`shape_props`)."""

    where: str            # "spherepatch 'id'", for messages
    filename: str         # resolved
    mode: str             # "exact" or "tessellated"
    error: tuple | None   # (max_error, max_error_rel) in tessellated mode
    bsdf: object
    emitter: object
    media: dict           # "interior" / "exterior" -> mi.Medium
    method: str
    mend_tears: bool      # mend torn patches (sphere_patch.tears)
    flip_normals: bool
    prepare: dict         # normals, crease_angle, sharp_boundaries (mesh.prepare)
    to_world: np.ndarray  # (4, 4)
    shading: str          # "true" or "vertex"
    face_normals: bool    # tessellated: flat shading, as Mitsuba's loaders
    flip_tex_coords: bool # v -> 1 - v (default per format, as Mitsuba's loaders)


def read_control_mesh(mi, opts):
    """``(vertices, faces, normals, uv, attributes)`` of the shape's file as read, in the
    file's space: uv flipped as ``flip_tex_coords`` says, and the PLY attributes as
    Mitsuba's ``ply`` reads them (:mod:`sphere_patch.loaders`), refused by name in exact
    mode."""
    from . import mesh as _mesh

    v, f, n, uv = _mesh.read_mesh_file(opts.filename)
    if opts.flip_tex_coords:
        uv = loaders.flip_v(uv)
    attributes = loaders.ply_attributes(mi, opts.filename, len(v), len(f), opts.where)
    if attributes and opts.mode == "exact":
        raise SceneError(ATTRIBUTES_EXACT.format(where=opts.where, names=", ".join(attributes)))
    return v, f, n, uv, attributes


def shape_props(mi, props) -> ShapeProps:
    """Read and check the properties of a ``spherepatch`` shape (declared in
    :data:`sphere_patch.parameters.SHAPE`); child objects are marked queried, anything else
    is left for Mitsuba to report as unreferenced."""
    where = f"spherepatch{' ' + repr(props.id()) if props.id() else ''}"
    get = properties.reader(props, parameters.SHAPE, where)
    filename = get("filename")
    if not filename:
        raise SceneError(f"{where}: the 'filename' property is required")
    if not os.path.isabs(filename):
        filename = str(mi.file_resolver().resolve(filename))
    normals = get("normals")
    if normals not in ("file", "gouraud"):
        raise SceneError(f"{where}: normals must be 'file' or 'gouraud', got {normals!r}")
    method = get("method")
    from .surface import CONSTRUCTIONS
    if method not in CONSTRUCTIONS:
        raise SceneError(f"{where}: unknown method {method!r}; choose from "
                         f"{sorted(CONSTRUCTIONS)}")
    crease_angle = get("crease_angle")
    if crease_angle is not None and not 0.0 <= crease_angle <= 180.0:
        raise SceneError(f"{where}: crease_angle must be a number of degrees in "
                         f"[0, 180], got {crease_angle!r}")
    mode, error = tessellation_options(props, where)
    # as Mitsuba's obj and ply shapes (sphere_patch.loaders)
    face_normals = get("face_normals")
    if face_normals and mode == "exact":
        raise SceneError(FACE_NORMALS_EXACT.format(where=where))
    flip_tex_coords = get("flip_tex_coords", loaders.flip_tex_coords_default(filename))
    bsdf = emitter = None
    media = {}
    for name, obj in props.objects():
        if isinstance(obj, mi.Medium):
            if name not in ("interior", "exterior"):
                raise SceneError(f"{where}: a medium must be named 'interior' or "
                                 f"'exterior', got {name!r}")
            media[name] = obj
        elif isinstance(obj, mi.Emitter):
            emitter = obj
        elif isinstance(obj, mi.BSDF):
            bsdf = obj
        elif isinstance(obj, mi.Sensor):
            # Mitsuba would give it to the scene, sampling rays from the shape's
            # (here: the stand-in's flat) surface; ours is never handed over
            raise SceneError(f"{where}: a sensor nested in a spherepatch shape "
                             f"({name!r}) is not supported; nest it in a mesh, "
                             "rectangle or sphere of the same placement")
        else:
            continue   # left unqueried: Mitsuba reports it as unreferenced
        props.mark_queried(name)
    if bsdf is None:
        # as every Mitsuba shape: a diffuse BSDF of reflectance 0.5, or 0 (black)
        # on an emitter (src/render/shape.cpp)
        bsdf = mi.load_dict({"type": "diffuse", "reflectance": 0.0}
                            if emitter is not None
                            else {"type": "diffuse"})
    shading = get("shading")
    if shading not in ("true", "vertex"):
        raise SceneError(f"{where}: shading must be 'true' (the smooth surface's own normal) "
                         f"or 'vertex' (the corner normals blended), got {shading!r}")
    return ShapeProps(
        where=where, filename=filename, mode=mode, error=error, bsdf=bsdf, emitter=emitter,
        media=media, method=method, mend_tears=get("mend_tears"),
        flip_normals=get("flip_normals"),
        prepare=dict(normals=normals, crease_angle=crease_angle,
                     sharp_boundaries=get("sharp_boundaries")),
        to_world=_transform_matrix(get("to_world")), shading=shading,
        face_normals=face_normals, flip_tex_coords=flip_tex_coords)


def make_classes(mi):
    """The shape class for the current Mitsuba variant (Python subclasses bind to one
    variant's base classes)."""
    from . import mesh as _mesh
    from .hulls import build_hulls
    from .patchset import local_frame_origin

    class SpherePatchShape(mi.Mesh):
        """See the module docstring."""

        def __init__(self, props, opts=None):
            opts = opts or shape_props(mi, props)
            where, filename, self.mode, error = opts.where, opts.filename, opts.mode, opts.error
            emitter, media = opts.emitter, opts.media
            self.user_bsdf = opts.bsdf
            self.filename = filename
            self.where = where
            # What a rebuild needs (parameters_changed): the file's arrays as read, before
            # welding, in the file's space (the control mesh mi.traverse exposes), and how
            # they were prepared and placed.
            if self.mode == "exact" and opts.shading != "true":
                raise SceneError(f"{where}: shading={opts.shading!r} on the shape applies to the "
                                 "native exact shape; this one takes the Dr.Jit route (the "
                                 "spherepatch_* integrators), whose shading is the "
                                 "integrator's own 'shading' property")
            self._prepare = opts.prepare
            self._flip = opts.flip_normals
            self._method = opts.method
            self._mend_tears = opts.mend_tears
            v, f, n, uv, attributes = read_control_mesh(mi, opts)
            # the control mesh in float64 as read (traverse shows it in float32): a rebuild
            # takes from the parameters only what was changed, so that a change of to_world
            # alone places the file's own vertices, as a fresh load does
            self._file_v, self._file_n, self._file_faces, self._file_uv = v, n, f, uv
            # (in a holder Dr.Jit does not look into: Dr.Jit traverses the attributes of
            # Python plugins for the JIT arrays a loop or call captures, and these arrays of
            # the control mesh's size would then be taken for loop state)
            self._control = _Held({
                "vertex_positions": mi.Float(np.asarray(v, np.float32).ravel()),
                "vertex_normals": mi.Float(np.asarray(n, np.float32).ravel()
                                           if n is not None else np.zeros(0, np.float32)),
                "to_world": mi.Transform4f(opts.to_world.tolist()),
                "faces": mi.UInt32(np.asarray(f, np.uint32).ravel())})
            #: bumped whenever the smooth surface is rebuilt, so that the integrator's cache
            #: of the scene's patches (keyed on it) is rebuilt too
            self.version = 0
            # traverse/parameters_changed act on the Mesh's own buffers: always for a
            # tessellated shape (it is the mesh it holds), else only while we write them
            self._native = self.mode == "tessellated"
            self.patch_mesh = self._placed(v, n)
            name = f"spherepatch:{os.path.basename(filename)}"
            if self.mode == "tessellated":
                self._init_tessellated(name, error, emitter, media, where, opts.face_normals,
                                       attributes)
            else:
                self._init_exact(name, emitter, media)
            if props.id():   # the scene's name for it (mi.traverse keys, references)
                self.set_id(props.id())

        def _placed(self, v, n):
            """The world-space :class:`PatchMesh` of the control mesh ``(v, n)`` (float64
            arrays in the file's space; ``n`` None: Gouraud normals), prepared as a fresh
            load of a file with those arrays would be."""
            if self._prepare["normals"] == "gouraud":
                n = None
            prep = _mesh.prepare(v, self._file_faces, n, self._file_uv, source=self.filename,
                                 normal_source="file" if n is not None else None,
                                 crease_angle=self._prepare["crease_angle"],
                                 sharp_boundaries=self._prepare["sharp_boundaries"])
            M = np.array(self._control["to_world"].matrix, np.float64).reshape(4, 4)
            return placed_patch_mesh(prep, M, self._flip, self._method, self._mend_tears)

        def _corners(self):
            """The corners of the box around the prisms, as float32 that still bound them."""
            lo = self.hulls.vertices.min(axis=0) + self.hulls_origin
            hi = self.hulls.vertices.max(axis=0) + self.hulls_origin
            lo, hi = _float32_out(lo, -np.inf), _float32_out(hi, np.inf)
            return np.array([[(lo, hi)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])

        def _build_hulls(self):
            # The prisms are built and traced in a frame centred on the shape when it lies
            # far from the origin (float32 spacing of its own size; patchset.PatchSet).
            self.hulls_origin = local_frame_origin(self.patch_mesh.vertices)
            self.hulls = build_hulls(self.patch_mesh.translated(-self.hulls_origin)
                                     if self.hulls_origin.any() else self.patch_mesh)

        def _init_exact(self, name, emitter, media):
            """The exact mode's world mesh: bounds only; the prisms in a scene of their own.
            It carries the user's BSDF, emitter and media, which the query layer's
            interactions (:mod:`sphere_patch.query`) reach through ``si.shape`` as on any
            mesh. The emitter is sampled on the smooth surface by the query layer; Mitsuba's
            own sampling of it would draw points of the degenerate triangle (NaN), which no
            integrator of ours calls and Mitsuba's are refused (:func:`check_integrator`)."""
            self._build_hulls()
            _record_built(self)
            inner = mi.Properties()
            inner["bsdf"] = self.user_bsdf
            if emitter is not None:
                inner["emitter"] = emitter
            for key, medium in media.items():
                inner[key] = medium
            # What the world scene holds of the shape: the corners of its prisms' bounding
            # box, and one degenerate triangle that no ray meets. Mitsuba takes the shape's
            # bounds from them (emitters that cover the scene use those); our integrators
            # find the prisms in a scene of their own (patchset.hull_scene).
            super().__init__(name, 8, 1, inner)
            self._set_buffers(vertex_positions=self._corners().astype(np.float32).ravel(),
                              faces=np.zeros(3, np.uint32))

        def _set_buffers(self, **arrays):
            """Write the Mesh's own buffers (Mitsuba's traverse of the mesh, not ours)."""
            self._native = True
            try:
                params = mi.traverse(self)
                for key, value in arrays.items():
                    params[key] = (mi.UInt32 if key == "faces" else mi.Float)(value)
                params.update()
            finally:
                self._native = self.mode == "tessellated"

        def _init_tessellated(self, name, error, emitter, media, where, face_normals=False,
                              attributes=None):
            """The tessellated mode's world mesh: the surface itself, with the user's BSDF
            (and emitter, and interior/exterior media). ``face_normals``: no vertex normals
            (flat shading, as Mitsuba's loaders). ``attributes``: the file's mesh attributes
            ({name: rows of the file's vertices or faces}, :func:`loaders.ply_attributes`),
            carried onto the tessellation (:func:`tessellated_arrays`)."""
            self.hulls = self.hulls_origin = None
            if attributes:
                pm = self.patch_mesh
                M = np.array(self._control["to_world"].matrix, np.float64).reshape(4, 4)
                file_world = self._file_v @ M[:3, :3].T + M[:3, 3]
                sources = loaders.corner_sources(pm.vertices[pm.faces],
                                                 file_world[self._file_faces])
                attributes = loaders.corner_attributes(attributes, self._file_faces, sources)
            v, n, uv, faces, self.tessellation, extra = tessellated_arrays(
                self.patch_mesh, *error, where, attributes=attributes)
            inner = mi.Properties()
            if face_normals:
                inner["face_normals"] = True
            inner["bsdf"] = self.user_bsdf
            if emitter is not None:
                inner["emitter"] = emitter
            for key, medium in media.items():
                inner[key] = medium
            super().__init__(name, len(v), len(faces), inner,
                             has_vertex_normals=not face_normals,
                             has_vertex_texcoords=uv is not None)
            arrays = {"vertex_positions": v.ravel(), "faces": faces.ravel()}
            if not face_normals:
                arrays["vertex_normals"] = n.ravel()
            if uv is not None:
                arrays["vertex_texcoords"] = uv.ravel()
            for key, values in extra.items():
                # (a list: nanobind takes one far faster than an array; the values follow)
                self.add_attribute(key, values.shape[1], [0.0] * values.size)
                arrays[key] = values.ravel()
            self._set_buffers(**arrays)

        def write_ply(self, filename):
            """Tessellated mode: the mesh, as Mitsuba writes any mesh. Exact mode: the control
            mesh as prepared and placed (welded, repaired, its normals), not the stand-in's
            placeholder buffers."""
            if self._native:
                return super().write_ply(filename)
            pm = self.patch_mesh
            faces = pm.faces[pm.valid]
            control = mi.Mesh(f"{self.id() or 'spherepatch'}:control", len(pm.vertices),
                              len(faces), has_vertex_normals=True)
            params = mi.traverse(control)
            params["vertex_positions"] = mi.Float(pm.vertices.astype(np.float32).ravel())
            params["vertex_normals"] = mi.Float(pm.normals.astype(np.float32).ravel())
            params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
            params.update()
            control.write_ply(filename)

        # ---- mi.traverse: the shape as a Mitsuba user sees it --------------------------
        def traverse(self, callback):
            """Exact mode, like a native mesh: ``bsdf`` and ``emitter`` (their parameters),
            ``to_world``, the control mesh's ``vertex_positions`` and ``vertex_normals``
            (float32, x y z per vertex as the file stores them, before welding and
            ``to_world``; normals empty
            where the file has none and the surface uses Gouraud normals) and ``faces``
            (read-only). Not the prisms. Tessellated mode: the tessellation's own mesh
            buffers and BSDF, as Mitsuba traverses any mesh."""
            if self._native:
                return super().traverse(callback)
            flags = mi.ParamFlags
            callback.put("bsdf", self.user_bsdf, flags.Differentiable)
            if self.emitter() is not None:   # as Mitsuba's shapes list theirs
                callback.put("emitter", self.emitter(), flags.Differentiable)
            callback.put("to_world", self._control["to_world"], flags.NonDifferentiable)
            for key in ("vertex_positions", "vertex_normals"):
                callback.put(key, self._control[key], flags.NonDifferentiable)
            callback.put("faces", self._control["faces"], flags.ReadOnly)

        def parameters_changed(self, keys=()):
            """Exact mode: rebuild the smooth surface (patches, prisms, bounds; the
            integrator rebuilds its tables on the new ``version``) after ``to_world``,
            ``vertex_positions`` or ``vertex_normals`` changed; a BSDF change needs nothing
            here (the BSDF updates itself)."""
            if self._native:
                return super().parameters_changed(keys)
            keys = set(keys)
            if keys and not keys & {"to_world", "vertex_positions", "vertex_normals"}:
                return
            v, n = self._file_v, self._file_n
            if not keys or "vertex_positions" in keys:
                v = np.array(self._control["vertex_positions"], np.float64)
                count = len(self._file_faces) and int(self._file_faces.max()) + 1
                if v.size % 3 or v.size // 3 < count:
                    raise SceneError(f"{self.where}: vertex_positions holds {v.size} values; "
                                     f"the control mesh's faces need {count} vertices x 3")
                v = v.reshape(-1, 3)
            if not keys or "vertex_normals" in keys:
                n = np.array(self._control["vertex_normals"], np.float64)
                n = n.reshape(-1, 3) if n.size else None
            if n is not None and n.shape != v.shape:
                raise SceneError(f"{self.where}: vertex_normals holds {n.size} values; give "
                                 f"one normal per vertex ({v.size}) or none (Gouraud)")
            self.patch_mesh = self._placed(v, n)
            self._file_v, self._file_n = v, n
            self._build_hulls()
            self._set_buffers(vertex_positions=self._corners().astype(np.float32).ravel())
            self.version += 1

        def to_string(self):
            extra = ""
            if self.mode == "tessellated":
                t = self.tessellation
                extra = (f", triangles={t['triangles']}, max_error={t['max_error']:.3g}, "
                         f"error_bound={t['error_bound']:.3g}")
            return (f"SpherePatchShape[filename={self.filename!r}, mode={self.mode}, "
                    f"patches={self.patch_mesh.face_count}, method={self.patch_mesh.method}"
                    f"{extra}]")

    return SpherePatchShape


def make_scalar_refusal(mi, plugin):
    """For scalar variants: a ``plugin`` (shape or integrator) that explains which variants
    work; ``reason``, where given, says what of the shape needs one."""

    def refuse(props, reason=None):
        why = (f" ({reason}; the native exact-mode shape alone runs on the scalar variants)"
               if reason else "")
        raise SceneError(f"{plugin}: the Mitsuba variant {mi.variant()!r} is scalar; "
                         f"sphere_patch needs a vectorized variant (llvm_ad_rgb, cuda_ad_rgb, ...)"
                         f"{why}: call mi.set_variant('llvm_ad_rgb') before loading the scene")
    return refuse
