"""The plugin classes registered per Mitsuba variant: the one home of the registry that
:mod:`sphere_patch.mitsuba.plugins` fills (:func:`~sphere_patch.mitsuba.plugins.register`)
and the modules below it read (:func:`shape_class`), so that they need not import the
plugins module, which imports them."""

from __future__ import annotations

#: variant -> (shape class, path integrator class, volpath integrator class, aov integrator
#: class), or None for a scalar variant (no Python plugin classes: the native shape or a
#: refusal). Filled by ``plugins.register``.
REGISTERED = {}


def shape_class():
    """The ``spherepatch`` shape class of the current variant (None where it has none: a
    scalar variant, or no variant set)."""
    import mitsuba as mi

    entry = REGISTERED.get(mi.variant())
    return entry[0] if entry else None
