"""The parameters of sphere_patch's Mitsuba plugins, declared once per plugin.

Each tuple of :class:`~sphere_patch.mitsuba.properties.Property` records is what the plugin's
constructor reads (through :func:`sphere_patch.mitsuba.properties.reader`, which takes each kind and
default from here) and what ``scripts/plugin_reference.py`` writes as the plugin reference,
``docs/plugins.md`` (``tests/test_plugin_reference.py`` checks that file is current and that
every property a plugin reads is declared here). A property added to a plugin is added here.
"""

from __future__ import annotations

from .properties import Property

#: the ``spherepatch`` shape (:func:`sphere_patch.mitsuba.shape_props.shape_props`)
SHAPE = (
    Property("filename", "string", "",
             "The mesh file: any format trimesh reads (OBJ, PLY, STL, OFF, GLB, ...), "
             "resolved as Mitsuba resolves file names.", "required"),
    Property("to_world", "transform", None,
             "Placement of the shape in the scene.", "identity"),
    Property("flip_normals", "boolean", False,
             "Flip the surface's orientation."),
    Property("flip_tex_coords", "boolean", None,
             "Texture coordinates v -> 1 - v, in both modes, as Mitsuba's loaders do.",
             "per file format, as Mitsuba's loaders: true for .obj (as its obj shape) and "
             ".gltf/.glb (undoing trimesh's flip), false otherwise (as its ply shape)"),
    Property("face_normals", "boolean", False,
             "Tessellated mode: flat shading, the mesh without vertex normals, as Mitsuba's "
             "obj/ply shapes. Refused in exact mode."),
    Property("normals", "string", "file",
             "Vertex normals: \"file\" (the file's, else Gouraud normals) or \"gouraud\" "
             "(angle-weighted, computed)."),
    Property("method", "string", "paper",
             "Surface construction: \"paper\" (the paper's spherical interpolation) or "
             "\"smooth\" (the tangent-continuous variant; always the Dr.Jit route)."),
    Property("crease_angle", "float", None,
             "Degrees: interior edges whose faces' normals differ by more become sharp, "
             "crack-free creases (in [0, 180]).", "none (no creases)"),
    Property("sharp_boundaries", "boolean", False,
             "Straight boundary curves, so that separate meshes touching along their "
             "boundaries meet."),
    Property("mend_tears", "boolean", True,
             "Mend the patches where the paper's surface folds over itself or jumps (corner "
             "normals far from their face): their corners are creased locally, their edges "
             "made sharp and crack-free, with a warning naming the file (docs/robustness.md). "
             "false keeps the paper's surface unchanged."),
    Property("mode", "string", "exact",
             "\"exact\" (the smooth surface itself) or \"tessellated\" (an ordinary Mitsuba "
             "mesh within max_error of it, for any integrator)."),
    Property("shading", "string", "true",
             "Exact mode on the native shape: shading normal \"true\" (the surface's own) or "
             "\"vertex\" (the corner normals blended). On the Dr.Jit route the integrator's "
             "shading property applies instead, and any other value here is refused."),
    Property("max_error", "float", None,
             "Tessellated mode: the largest distance between mesh and surface, in scene "
             "units (give this or max_error_rel, not both).", "none"),
    Property("max_error_rel", "float", None,
             "Tessellated mode: the same bound as a fraction of the bounding-box diagonal "
             "(below 1).", "none"),
    Property("bsdf", "bsdf", None,
             "The surface's BSDF, nested or referenced.",
             "Mitsuba's diffuse of reflectance 0.5 (black on an emitter)"),
    Property("emitter", "emitter", None,
             "An area light on the surface (exact mode: the Dr.Jit route, sampled on the "
             "smooth surface by area).", "none"),
    Property("interior", "medium", None,
             "Medium inside the surface.", "none"),
    Property("exterior", "medium", None,
             "Medium outside the surface.", "none"),
)

#: the ``spherepatch_path`` integrator (:mod:`sphere_patch.mitsuba.integrator`)
PATH = (
    Property("max_depth", "integer", -1,
             "Longest path depth (-1: unbounded, Russian roulette ends paths)."),
    Property("rr_depth", "integer", 5,
             "Depth from which Russian roulette starts."),
    Property("hide_emitters", "boolean", False,
             "Hide directly visible emitters (camera rays see through area emitters, as in "
             "Mitsuba's path)."),
    Property("shading", "string", "true",
             "Shading normal on Dr.Jit-route spherepatch surfaces: \"true\" (the smooth "
             "surface's own normal) or \"vertex\" (the vertex normals blended). Native "
             "shapes shade by their own shading property; any other value here is refused "
             "on a scene holding them."),
)

#: the ``spherepatch_volpath`` integrator (:mod:`sphere_patch.mitsuba.volpath`): its constructor is
#: ``spherepatch_path``'s
VOLPATH = PATH

#: the ``spherepatch_aov`` integrator (:mod:`sphere_patch.mitsuba.aov`)
AOV = (
    Property("aovs", "string", "",
             "Comma-separated name:type pairs, as in Mitsuba's aov. Types: albedo, depth, "
             "position, uv, geo_normal, sh_normal, dp_du, dp_dv, duv_dx, duv_dy, "
             "prim_index, shape_index.", "none"),
    Property("shading", "string", "true",
             "Shading normal on spherepatch surfaces, as in spherepatch_path."),
    Property("(any name)", "integrator", None,
             "Nested integrators (ours, or Mitsuba's in scenes without Dr.Jit-route "
             "spherepatch shapes), whose images become channels name.R, name.G, name.B, "
             "name.A and one channel per AOV of theirs; the first gives the film's own RGB(A).", "none"),
)

#: what Mitsuba's ``SamplingIntegrator`` base class reads itself, for every integrator of ours
#: (its constructor runs first; not ours to document beyond naming them)
SAMPLING_INTEGRATOR_BASE = ("block_size", "samples_per_pass", "timeout")

#: plugin name -> (kind of plugin, what it is, its declared properties), in the reference's
#: order
PLUGINS = {
    "spherepatch": ("shape", "A triangle mesh file rendered as its smooth spherical-"
                    "interpolation surface: traced exactly (mode \"exact\") or as a "
                    "tessellation within a given error (mode \"tessellated\").", SHAPE),
    "spherepatch_path": ("integrator", "Mitsuba's path tracer (path), tracing the smooth "
                         "surfaces of Dr.Jit-route spherepatch shapes.", PATH),
    "spherepatch_volpath": ("integrator", "Mitsuba's volumetric path tracer (volpath), "
                            "tracing the smooth surfaces of Dr.Jit-route spherepatch "
                            "shapes, with media inside and outside them.", VOLPATH),
    "spherepatch_aov": ("integrator", "Mitsuba's aov integrator, of the smooth surfaces of "
                        "Dr.Jit-route spherepatch shapes.", AOV),
}
