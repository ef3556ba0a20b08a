"""The scenes that exact-mode ``spherepatch`` shapes of the Dr.Jit route cannot be rendered
in, refused loudly: an integrator that cannot see them (:func:`check_integrator`, at
``mi.render`` and at an integrator's ``render``), such shapes in a ``shapegroup``
(:func:`check_instancing`) and shapes that Mitsuba's scene optimisation merged away
(:func:`check_merged`), both at load (:mod:`sphere_patch.mitsuba.plugins` wraps the loaders).
"""

from __future__ import annotations

import threading

from ..errors import SceneError
from .registry import shape_class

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
    Called whenever a render starts (:func:`sphere_patch.mitsuba.plugins.install` wraps ``mi.render``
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
    :func:`sphere_patch.mitsuba.plugins.install`). The scene's ``shapes()`` lists only the instances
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
