"""Typed property lookups for sphere_patch's Mitsuba plugins, as Mitsuba's own plugins do them.

Mitsuba's C++ plugins read their properties with typed lookups (``props.get<bool>(...)``):
``<string name="flip_normals" value="false"/>`` on an ``obj`` shape fails with
``The property "flip_normals" has the wrong type (expected boolean, got string)``, where
Python's ``bool("false")`` would silently be True. :func:`get` is that lookup for our Python
plugins; a property nobody looks up is left unqueried, so Mitsuba's parser reports it
("Found 1 unreferenced property in ... plugin") exactly as it does for its own plugins.

=========== ============================ =============================================
kind        accepted Mitsuba property    Python value
=========== ============================ =============================================
"boolean"   ``<boolean>``                bool
"integer"   ``<integer>``                int
"float"     ``<float>``, ``<integer>``   float (an integer widens, as in Mitsuba)
"string"    ``<string>``                 str
"transform" ``<transform>``              the Mitsuba transform
=========== ============================ =============================================

Each plugin declares its properties once, as a tuple of :class:`Property` records
(:mod:`sphere_patch.mitsuba.parameters`); its constructor reads them through :func:`reader`,
which takes the kind and the default from that declaration, and
``scripts/plugin_reference.py`` writes the same records as the plugin reference,
``docs/plugins.md``.
"""

from __future__ import annotations

import dataclasses

from ..errors import SpherePatchError


class PropertyError(SpherePatchError, ValueError):
    """A plugin property of the wrong type, or missing where it is required."""


#: kind -> the Mitsuba property types (names of ``mi.Properties.Type``) it accepts
ACCEPTS = {"boolean": ("Bool",), "integer": ("Integer",), "float": ("Float", "Integer"),
           "string": ("String",), "transform": ("Transform",)}

#: Mitsuba's own words for its property types, in the errors
_NAMES = {"Bool": "boolean", "Integer": "integer", "Float": "float", "String": "string",
          "Transform": "transform", "Vector": "vector", "Color": "color",
          "Spectrum": "spectrum", "Reference": "reference", "ResolvedReference": "reference",
          "Object": "object", "Any": "object"}

_REQUIRED = object()

#: the kinds of child objects (nested or referenced), which Mitsuba hands over as objects
OBJECT_KINDS = ("bsdf", "emitter", "medium", "integrator")


@dataclasses.dataclass(frozen=True)
class Property:
    """One property of a plugin, as its reference documents it: the ``name`` written in the
    scene, the ``kind`` (a key of :data:`ACCEPTS`, or one of :data:`OBJECT_KINDS` for a child
    object), the ``default`` the plugin takes when the property is absent, and what it
    means (``doc``). ``default_doc`` says the default in words where it is not a fixed
    value (computed, or none)."""

    name: str
    kind: str
    default: object
    doc: str
    default_doc: str | None = None

    def __post_init__(self):
        if self.kind not in ACCEPTS and self.kind not in OBJECT_KINDS:
            raise ValueError(f"property {self.name!r}: unknown kind {self.kind!r}")


def kinds(declared):
    """``{name: kind}`` of the declared value properties (child objects left out), for
    :func:`check`."""
    return {p.name: p.kind for p in declared if p.kind in ACCEPTS}


def reader(props, declared, where="plugin"):
    """``read(name[, default])``: :func:`get` of the property ``name`` of ``props`` with the
    kind and default that ``declared`` (a tuple of :class:`Property`) gives it; ``default``
    overrides a default computed from other properties. A name ``declared`` lacks is a
    ``KeyError``: every property a plugin reads is in its reference."""
    table = {p.name: p for p in declared}

    def read(name, default=_REQUIRED):
        try:
            p = table[name]
        except KeyError:
            raise KeyError(f"{where} reads the property {name!r}, which its declaration "
                           "(sphere_patch.mitsuba.parameters) lacks") from None
        return get(props, name, p.kind, p.default if default is _REQUIRED else default, where)

    return read


def type_name(props, name):
    """Mitsuba's word for the type of property ``name`` ("boolean", "string", ...)."""
    t = str(props.type(name)).rsplit(".", 1)[-1]
    return _NAMES.get(t, t.lower())


def get(props, name, kind, default=_REQUIRED, where="plugin"):
    """The property ``name`` of ``props`` as ``kind`` (see the module table), marked queried;
    ``default`` when it is absent (a :class:`PropertyError` when there is no default). A
    property of another type is a :class:`PropertyError` in Mitsuba's words, naming the
    plugin (``where``), the property and both types."""
    if not name in props:
        if default is _REQUIRED:
            raise PropertyError(f'{where}: the property "{name}" is required (a {kind})')
        return default
    props.mark_queried(name)   # a wrong type is reported here, not again as unreferenced
    _check_one(props, name, kind, where)
    value = props.get(name)
    if kind == "float":
        return float(value)
    if kind == "integer":
        return int(value)
    if kind == "boolean":
        return bool(value)
    if kind == "string":
        return str(value)
    return value


def _check_one(props, name, kind, where):
    t = str(props.type(name)).rsplit(".", 1)[-1]
    if t not in ACCEPTS[kind]:
        how = (f'<transform name="{name}"> ... </transform>' if kind == "transform"
               else f'<{kind} name="{name}" value="..."/>')
        raise PropertyError(f'{where}: the property "{name}" has the wrong type (expected '
                            f'{kind}, got {type_name(props, name)} {props.as_string(name)});'
                            f' write {how}')


def check(props, kinds, where):
    """Check the types of the properties named in ``kinds`` ({name: kind}) that ``props``
    holds, without marking them queried (for a plugin whose constructor then reads them)."""
    for name, kind in kinds.items():
        if name in props:
            _check_one(props, name, kind, where)
