"""The ``spherepatch`` shape's properties, read and checked for both routes (:func:`shape_props`,
:class:`ShapeProps`; declared in :data:`sphere_patch.mitsuba.parameters.SHAPE`, listed in
``docs/plugins.md``), and what they make:
the control mesh placed in the world (:func:`read_control_mesh`, :func:`world_patch_mesh`)
and, in tessellated mode, the mesh's arrays (:func:`tessellated_arrays`).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..errors import MeshError, SceneError
from ..mesh import prepare as _mesh
from ..mesh.tessellate import split_by_corners, tessellate
from ..surface.paper import CONSTRUCTIONS
from ..trace.patchmesh import PatchMesh
from . import loaders, parameters, properties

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
    prep = _mesh.load(filename, normals=normals, crease_angle=crease_angle,
                      sharp_boundaries=sharp_boundaries)
    return placed_patch_mesh(prep, to_world, flip_normals, method, mend_tears)


def placed_patch_mesh(prep, to_world=None, flip_normals=False, method="paper", mend_tears=True):
    """The :class:`~sphere_patch.PatchMesh` of the prepared mesh ``prep`` (object space)
    placed by ``to_world`` (a Mitsuba transform, a (4, 4) matrix or None), its tears mended
    unless ``mend_tears`` is False (after placing: a non-uniform scale changes them)."""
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
    """The float property ``name`` (``read`` by :func:`sphere_patch.mitsuba.properties.reader`), or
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
    (:func:`sphere_patch.mitsuba.loaders.corner_attributes`): ``vertex_*`` as (F, 3, dim) values at
    the patch corners, interpolated onto the tessellation's vertices by their barycentrics
    in their patch as the uv are (:func:`sphere_patch.mesh.tessellate.split_by_corners`: vertices
    split where patches see different values); ``face_*`` as (F, dim), each triangle its
    patch's row. Returned as {name: float32 (V, dim) or (T, dim)}."""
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
    mend_tears: bool      # mend torn patches (sphere_patch.trace.tears)
    flip_normals: bool
    prepare: dict         # normals, crease_angle, sharp_boundaries (mesh.prepare)
    to_world: np.ndarray  # (4, 4)
    shading: str          # "true" or "vertex"
    face_normals: bool    # tessellated: flat shading, as Mitsuba's loaders
    flip_tex_coords: bool # v -> 1 - v (default per format, as Mitsuba's loaders)


def read_control_mesh(mi, opts):
    """``(vertices, faces, normals, uv, attributes)`` of the shape's file as read, in the
    file's space: uv flipped as ``flip_tex_coords`` says, and the PLY attributes as
    Mitsuba's ``ply`` reads them (:mod:`sphere_patch.mitsuba.loaders`), refused by name in exact
    mode."""
    v, f, n, uv = _mesh.read_mesh_file(opts.filename)
    if opts.flip_tex_coords:
        uv = loaders.flip_v(uv)
    attributes = loaders.ply_attributes(mi, opts.filename, len(v), len(f), opts.where)
    if attributes and opts.mode == "exact":
        raise SceneError(ATTRIBUTES_EXACT.format(where=opts.where, names=", ".join(attributes)))
    return v, f, n, uv, attributes


def shape_props(mi, props) -> ShapeProps:
    """Read and check the properties of a ``spherepatch`` shape (declared in
    :data:`sphere_patch.mitsuba.parameters.SHAPE`); child objects are marked queried, anything
    else is left for Mitsuba to report as unreferenced."""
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
    if method not in CONSTRUCTIONS:
        raise SceneError(f"{where}: unknown method {method!r}; choose from "
                         f"{sorted(CONSTRUCTIONS)}")
    crease_angle = get("crease_angle")
    if crease_angle is not None and not 0.0 <= crease_angle <= 180.0:
        raise SceneError(f"{where}: crease_angle must be a number of degrees in "
                         f"[0, 180], got {crease_angle!r}")
    mode, error = tessellation_options(props, where)
    # as Mitsuba's obj and ply shapes (sphere_patch.mitsuba.loaders)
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
