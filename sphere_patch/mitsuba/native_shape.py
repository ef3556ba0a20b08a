"""The ``spherepatch`` shape in exact mode on the CPU variants: the mesh prepared in Python
(normals, repairs, the bounding prisms), the surface traced by the native plugin.

:func:`native_exact_shape` is what the ``spherepatch`` plugin returns there: a
``spherepatch_native`` shape (``src/shape.h``), an ordinary Mitsuba shape that Embree traces
inside Mitsuba's own traversal, so every integrator, instancing and scene optimisation treat
it as they treat Mitsuba's own shapes. Where the native shape cannot yet serve a shape it
returns None and says why in :func:`fallback_reason`; the plugin then builds the shape of
the Dr.Jit route (:mod:`sphere_patch.mitsuba.shape`), which only ``spherepatch_*`` integrators trace.
"""

from __future__ import annotations

import contextlib
import os

import numpy as np

from ..cache import cached
from ..mesh import prepare as _mesh
from ..native import available, load
from ..trace.hulls import build_hulls
from ..trace.patchset import local_frame_origin
from .emission import patch_areas
from .native_records import patch_rows, prism_rows
from .shape_props import placed_patch_mesh, read_control_mesh


@contextlib.contextmanager
def drjit_route():
    """Within it, ``spherepatch`` shapes in exact mode take the Dr.Jit route (as with
    ``SPHERE_PATCH_NATIVE=0``): for tools that need the shapes' Python side, their
    :class:`~sphere_patch.PatchMesh` (``sphere-patch compare``)."""
    old = os.environ.get("SPHERE_PATCH_NATIVE")
    os.environ["SPHERE_PATCH_NATIVE"] = "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("SPHERE_PATCH_NATIVE", None)
        else:
            os.environ["SPHERE_PATCH_NATIVE"] = old


def fallback_reason(opts, variant=None):
    """Why the shape with properties ``opts`` is not a native shape in ``variant``, or None
    where it is."""
    if os.environ.get("SPHERE_PATCH_NATIVE", "1") == "0":
        return "SPHERE_PATCH_NATIVE=0 asks for the Dr.Jit route"
    if not available(variant):
        return f"the variant {variant!r} has no native shape (CUDA variants: OptiX cannot trace it)"
    if opts.mode != "exact":
        return "tessellated mode is an ordinary mesh"
    if opts.method != "paper":
        return f"method={opts.method!r} is traced by the Dr.Jit kernel only"
    if opts.emitter is not None:
        return "an area emitter on the exact surface is sampled by the spherepatch_* integrators"
    return None


def native_exact_shape(mi, props, opts):
    """The ``spherepatch_native`` shape for ``props`` (read into ``opts`` by
    :func:`sphere_patch.mitsuba.shape_props.shape_props`), or None where :func:`fallback_reason` gives one."""
    if fallback_reason(opts, variant=mi.variant()) is not None:
        return None
    v, f, n, uv, _ = read_control_mesh(mi, opts)
    if opts.prepare["normals"] == "gouraud":
        n = None
    prep = _mesh.prepare(v, f, n, uv, source=opts.filename,
                         normal_source="file" if n is not None else None,
                         crease_angle=opts.prepare["crease_angle"],
                         sharp_boundaries=opts.prepare["sharp_boundaries"])
    pm = placed_patch_mesh(prep, opts.to_world, opts.flip_normals, opts.method,
                           opts.mend_tears)
    load()
    rows = records(pm)
    d = {"type": "spherepatch_native", "patches": mi.TensorXf64(rows["patches"]),
         "prisms": mi.TensorXf64(rows["prisms"]), "shading": opts.shading, "bsdf": opts.bsdf,
         "surface_area": float(rows["area"])}
    corner_uv = pm.prepared.corner_uv
    if corner_uv is not None:
        d["corner_uv"] = mi.TensorXf64(np.asarray(corner_uv, np.float64).reshape(-1, 6))
    d.update(opts.media)
    # (the loader names the objects it is handed after their keys: keep a referenced BSDF's
    # or medium's own id, which other shapes share and mi.traverse keys by)
    ids = {key: d[key].id() for key in ("bsdf", *opts.media)}
    shape = mi.load_dict(d, parallel=False)
    for key, old_id in ids.items():
        d[key].set_id(old_id)
    if props.id():
        shape.set_id(props.id())
    return shape


def records(pm):
    """The plugin's inputs for the placed surface ``pm``: ``patches`` and ``prisms`` rows
    (:mod:`sphere_patch.mitsuba.native_records`) and the surface's ``area``, kept in
    :mod:`sphere_patch.cache` with the prepared mesh and its prisms, so that a second process
    loading the shape packs nothing again (homer.obj's 277,000 prisms took 3 s to pack and its
    area 5 s to integrate)."""
    origin = local_frame_origin(pm.vertices)

    def build():
        hulls = build_hulls(pm.translated(-origin) if origin.any() else pm)
        patches = patch_rows(pm.table)
        return {"patches": patches, "prisms": prism_rows(hulls, origin, patches[:, :3]),
                "area": np.array(patch_areas(pm, with_error=False)[0].sum())}

    return cached("native-records", [pm.cache_key(), origin], build)
