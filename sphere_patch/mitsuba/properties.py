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
"""

from __future__ import annotations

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
