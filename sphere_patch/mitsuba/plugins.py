"""Registration of the Mitsuba plugins (the ``spherepatch`` shape; the ``spherepatch_path``,
``spherepatch_volpath`` and ``spherepatch_aov`` integrators) with every Mitsuba variant that
gets set.

``import sphere_patch`` registers them for the variant that is set, if any, and hooks
``mi.set_variant`` so that later variants get them too."""

from __future__ import annotations

from .aov import make_aov_class
from .checks import begin_load, check_instancing, check_integrator, check_merged, end_load
from .integrator import make_integrator_class
from .native_shape import fallback_reason, native_exact_shape
from .parameters import PLUGINS
from .properties import check, kinds
from .registry import REGISTERED as _REGISTERED
from .shape import make_classes, make_scalar_refusal
from .shape_props import shape_props
from .volpath import make_volpath_class


def register(variant=None):
    """Register the plugins with the current (or given) Mitsuba variant. Idempotent."""
    import mitsuba as mi

    if variant is not None and mi.variant() != variant:
        mi.set_variant(variant)
    variant = mi.variant()
    if variant is None or variant in _REGISTERED:
        return _REGISTERED.get(variant)

    if variant.startswith("scalar"):
        # the native exact shape, else (and for the integrators) what to do instead
        mi.register_shape("spherepatch", shape_factory(mi, None,
                                                       make_scalar_refusal(mi, "spherepatch")))
        for name in ("spherepatch_path", "spherepatch_volpath", "spherepatch_aov"):
            mi.register_integrator(name, make_scalar_refusal(mi, name))
        _REGISTERED[variant] = None
        return None

    _wrap_render_methods(mi)
    shape_cls = make_classes(mi)
    integrator_cls = make_integrator_class(shape_cls)
    volpath_cls = make_volpath_class(integrator_cls)
    aov_cls = make_aov_class()
    mi.register_shape("spherepatch", shape_factory(mi, shape_cls))
    mi.register_integrator("spherepatch_path", lambda props: integrator_cls(checked(props)))
    mi.register_integrator("spherepatch_volpath",
                           lambda props: volpath_cls(checked(props, "spherepatch_volpath")))
    mi.register_integrator("spherepatch_aov",
                           lambda props: aov_cls(checked(props, "spherepatch_aov")))
    _REGISTERED[variant] = (shape_cls, integrator_cls, volpath_cls, aov_cls)
    return _REGISTERED[variant]


def shape_factory(mi, shape_cls, refuse=None):
    """The ``spherepatch`` plugin's constructor: the native shape where it serves
    (:mod:`sphere_patch.mitsuba.native_shape`), else the Dr.Jit route's ``shape_cls`` (or ``refuse``,
    which raises, in a scalar variant)."""
    def make(props):
        opts = shape_props(mi, props)
        shape = native_exact_shape(mi, props, opts)
        if shape is not None:
            return shape
        if shape_cls is None:
            refuse(props, fallback_reason(opts, variant=mi.variant()))
        return shape_cls(props, opts)

    return make

def checked(props, plugin="spherepatch_path"):
    """The integrator's ``props``, once the types of the properties it declares
    (:data:`sphere_patch.mitsuba.parameters.PLUGINS`) are checked as Mitsuba's ``path`` checks
    its own (``max_depth="six"``: the property, the expected type and what was given)."""
    check(props, kinds(PLUGINS[plugin][-1]), plugin)
    return props


def _on_variant_change(old, new):
    if new is not None:
        register()
        import mitsuba as mi

        if not new.startswith("scalar"):
            _wrap_render_methods(mi)


def _checked(render):
    """``mi.render`` refusing a scene its integrator cannot render (the integrator given, or
    the scene's)."""
    def render_checked(scene, *args, **kwargs):
        integrator = kwargs.get("integrator")
        if integrator is None and len(args) >= 3:     # mi.render(scene, params, sensor, integrator)
            integrator = args[2]
        check_integrator(scene, integrator)
        return render(scene, *args, **kwargs)

    render_checked.__doc__ = render.__doc__
    render_checked.__wrapped__ = render
    return render_checked


def _checked_method(render):
    """An integrator's ``render`` method refusing, when called directly, a scene it cannot
    render (:func:`sphere_patch.mitsuba.checks.check_integrator`)."""
    def render_checked(self, scene, *args, **kwargs):
        check_integrator(scene, self)
        return render(self, scene, *args, **kwargs)

    render_checked.__doc__ = render.__doc__
    render_checked.__wrapped__ = render
    return render_checked


def _wrap_render_methods(mi):
    """Make ``Integrator.render`` (every C++ integrator's) and the Python AD integrators'
    ``render`` check the scene, so that ``integrator.render(scene, ...)`` refuses as
    ``mi.render`` does."""
    # Mitsuba re-imports its Python integrators (prb, ...) as new classes when the variant
    # changes, so every subclass is looked at, at every variant change (_on_variant_change).
    classes, stack = [], [mi.Integrator]
    while stack:
        cls = stack.pop()
        classes.append(cls)
        stack.extend(cls.__subclasses__())
    for cls in classes:
        method = cls.__dict__.get("render")
        if method is not None and not hasattr(method, "__wrapped__"):
            try:
                setattr(cls, "render", _checked_method(method))
            except (AttributeError, TypeError):
                pass         # a type that takes no attributes: mi.render still checks


def _checked_load(load):
    def load_checked(*args, **kwargs):
        # Serial unless asked otherwise: Mitsuba's parallel loading constructs Python shapes
        # on its worker threads, and a spherepatch shape's construction evaluates Dr.Jit
        # kernels there, which crashed (a segfault in Dr.Jit, seen twice under load on the
        # corpus meshes). The scene is the same either way.
        kwargs.setdefault("parallel", False)
        built = begin_load()
        try:
            scene = load(*args, **kwargs)
        finally:
            end_load()
        return check_merged(check_instancing(scene), built)

    load_checked.__doc__ = load.__doc__
    load_checked.__wrapped__ = load
    return load_checked


#: The scene loaders whose scenes are checked for instanced exact-mode shapes
LOADERS = ("load_file", "load_dict", "load_string")


def install():
    """Register for the current variant and for every variant set later, make
    ``mi.render`` refuse a scene with exact-mode spherepatch shapes under another integrator
    (:func:`sphere_patch.mitsuba.checks.check_integrator`), and make Mitsuba's loaders refuse one
    with such a shape in a shapegroup (:func:`sphere_patch.mitsuba.checks.check_instancing`)."""
    import mitsuba as mi

    mi.detail.add_variant_callback(_on_variant_change)
    if not hasattr(mi.render, "__wrapped__"):
        mi.render = _checked(mi.render)
    for name in LOADERS:   # exact-mode spherepatch shapes in shapegroups: refused at load
        if not hasattr(getattr(mi, name), "__wrapped__"):
            setattr(mi, name, _checked_load(getattr(mi, name)))
    if mi.variant() is not None:
        register()
