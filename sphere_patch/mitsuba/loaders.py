"""What Mitsuba's own mesh loaders (``obj``, ``ply``; ``src/shapes/obj.cpp``, ``ply.cpp`` and
``src/render/mesh.cpp`` at v3.9.1) do to a file at load time, for the ``spherepatch`` shape.

=============== ============================================ ===============================
property        Mitsuba 3.9.1                                here
=============== ============================================ ===============================
flip_tex_coords ``obj``: default true (obj.cpp:151,            per file format, the same
                ``props.get<bool>("flip_tex_coords", true)``; defaults
                ``uv.y() = 1.f - uv.y()``, obj.cpp:266-267);    (:func:`flip_tex_coords_default`)
                ``ply``: default false (ply.cpp:157; the same
                flip, ply.cpp:299-300)
face_normals    no vertex normals are read or computed        tessellated mode only
                (mesh.cpp:31, ``props.get<bool>("face_normals",
                false)``; obj.cpp:243, ply.cpp:201)
vertex/face     PLY fields other than positions, normals and  read with Mitsuba's own ``ply``
attributes      texture coordinates, grouped by ply.h's        loader (:func:`ply_attributes`),
                ``find_other_fields`` into ``vertex_*`` and    so names, grouping and values
                ``face_*`` attributes (``vertex_color``, ...), are Mitsuba's
                ``add_attribute`` (ply.cpp:323-324, 408-409)
=============== ============================================ ===============================

Texture coordinates: trimesh reads an OBJ's and a PLY's ``v`` as the file stores it, and
flips a glTF's (``v -> 1 - v``, to the OBJ convention of an image origin at the lower left).
Mitsuba's ``bitmap`` texture has ``v = 0`` at the image's first (top) row, which is why its
``obj`` loader flips by default. So ``flip_tex_coords`` defaults to true for ``.obj`` (as
Mitsuba's ``obj``) and for ``.gltf`` / ``.glb`` (undoing trimesh's flip: the file's own ``v``,
whose convention is Mitsuba's), false for ``.ply`` (as Mitsuba's ``ply``) and every other
format (the file's ``v`` as trimesh reads it).
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import SceneError

#: File extensions whose ``flip_tex_coords`` defaults to true (see the module docstring).
FLIP_TEX_COORDS_BY_DEFAULT = (".obj", ".gltf", ".glb")

#: The keys of ``mi.traverse(mesh)`` that every Mitsuba mesh has; others starting with
#: ``vertex_`` or ``face_`` are its mesh attributes.
MESH_BUFFERS = ("faces", "vertex_positions", "vertex_normals", "vertex_texcoords")

#: PLY vertex and face fields that Mitsuba's ``ply`` loader does not turn into attributes
#: (ply.cpp: positions, normals, texture coordinates in its three spellings, the face list).
_PLY_RESERVED = {"vertex": {"x", "y", "z", "nx", "ny", "nz", "u", "v", "texture_u",
                            "texture_v", "s", "t"},
                 "face": {"vertex_index", "vertex_indices"}}


def flip_tex_coords_default(filename) -> bool:
    """The default of ``flip_tex_coords`` for ``filename``, by its extension: true for
    ``.obj`` (Mitsuba's ``obj``), ``.gltf`` and ``.glb``; false otherwise (Mitsuba's ``ply``)."""
    return os.path.splitext(os.fspath(filename))[1].lower() in FLIP_TEX_COORDS_BY_DEFAULT


def flip_v(uv):
    """``uv`` (N, 2) with ``v -> 1 - v``, as Mitsuba's loaders flip (``uv.y() = 1.f - uv.y()``);
    None stays None."""
    if uv is None:
        return None
    out = np.array(uv, np.float64)
    out[:, 1] = 1.0 - out[:, 1]
    return out


def ply_extra_fields(filename):
    """The names of the fields of a PLY file's ``vertex`` and ``face`` elements that Mitsuba's
    ``ply`` loader may turn into attributes (``["vertex:red", ...]``), from its header alone;
    empty for a file that is not a PLY or has none."""
    if os.path.splitext(os.fspath(filename))[1].lower() != ".ply":
        return []
    extra, element = [], None
    try:
        with open(filename, "rb") as f:
            if f.readline().strip() != b"ply":
                return []
            for _ in range(10_000):                 # a header has a few dozen lines
                words = f.readline().decode("ascii", "replace").split()
                if not words or words[0] == "end_header":
                    break
                if words[0] == "element":
                    element = words[1] if len(words) > 1 else None
                elif words[0] == "property" and element in _PLY_RESERVED and len(words) > 2:
                    name = words[-1]
                    if name not in _PLY_RESERVED[element]:
                        extra.append(f"{element}:{name}")
    except OSError:
        return []
    return extra


def ply_attributes(mi, filename, vertex_count, face_count, where):
    """The vertex and face attributes Mitsuba's ``ply`` loader gives ``filename``:
    ``{name: (N, dim) float64}`` (``vertex_*``: one row per vertex of the file, in its order;
    ``face_*``: one row per face), read by that loader itself (``mi.load_dict({'type': 'ply',
    ...})``), so that names, grouping, values (integer fields are not rescaled: a ``uchar``
    red of 255 is 255.0, with Mitsuba's warning) and, in spectral variants, the RGB -> model
    coefficients conversion of 3-channel ``*color*`` attributes are Mitsuba's. Empty (and no
    second read) when the header has no field beyond positions, normals and texture
    coordinates, or the file is not a PLY. ``vertex_count``, ``face_count``: the file's as
    sphere_patch read it; an attribute whose rows do not match them is refused
    (:class:`~sphere_patch.errors.SceneError`)."""
    if not ply_extra_fields(filename):
        return {}
    mesh = mi.load_dict({"type": "ply", "filename": os.fspath(filename), "face_normals": True})
    params = mi.traverse(mesh)
    out = {}
    for key in params.keys():
        if key in MESH_BUFFERS or not key.startswith(("vertex_", "face_")):
            continue
        values = np.array(params[key], np.float64)
        rows = vertex_count if key.startswith("vertex_") else face_count
        if rows == 0 or values.size % rows:
            raise SceneError(f"{where}: the PLY attribute {key!r} holds {values.size} values, "
                             f"not a multiple of the {rows} "
                             f"{'vertices' if key.startswith('vertex_') else 'faces'} read "
                             "from the file")
        out[key] = values.reshape(rows, -1)
    return out


def corner_sources(patch_corners, file_corners):
    """(F, 3) for each face and corner of the prepared, placed control mesh, which corner
    (0, 1, 2) of the same face in the file it is: preparation and placement keep the face
    rows but may swap corners 1 and 2 (winding repairs, ``flip_normals``, a mirroring
    ``to_world``); positions are kept, so each corner is the file corner nearest to it.
    ``patch_corners``, ``file_corners``: (F, 3, 3) positions, in the same (world) space."""
    d = np.linalg.norm(patch_corners[:, :, None, :] - file_corners[:, None, :, :], axis=3)
    return np.argmin(d, axis=2)


def corner_attributes(attributes, file_faces, sources):
    """The mesh attributes ``attributes`` ({name: (N, dim)}, :func:`ply_attributes`) on the
    control mesh's patches: ``vertex_*`` as (F, 3, dim) values at each patch corner (the file
    vertex there, ``sources`` from :func:`corner_sources`), ``face_*`` as (F, dim)."""
    out = {}
    rows = np.arange(len(file_faces))[:, None]
    for name, values in attributes.items():
        if name.startswith("vertex_"):
            out[name] = values[file_faces[rows, sources]]
        else:
            out[name] = values
    return out
