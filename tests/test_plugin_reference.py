"""The plugin reference, ``docs/plugins.md``: current (regenerated in memory from
``sphere_patch/mitsuba/parameters.py`` and compared), and true to the code: every property the
plugins read is declared there, and every declared property is read."""

import importlib.util
import os
import re

import pytest

import sphere_patch as sp
from sphere_patch.mitsuba import parameters
from sphere_patch.mitsuba import properties

from conftest import ROOT, icosphere_ply

mi = pytest.importorskip("mitsuba")


def _script():
    spec = importlib.util.spec_from_file_location(
        "plugin_reference", os.path.join(ROOT, "scripts", "plugin_reference.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_reference_is_current():
    with open(os.path.join(ROOT, "docs", "plugins.md"), encoding="utf-8") as f:
        written = f.read()
    assert written == _script().reference(), \
        "docs/plugins.md is stale: run .venv/bin/python scripts/plugin_reference.py"


def test_the_reference_has_a_row_per_declared_property():
    text = _script().reference()
    for plugin, (_, _, declared) in parameters.PLUGINS.items():
        section = text.split(f"## `{plugin}`", 1)[1].split("\n## ", 1)[0]
        rows = re.findall(r"^\| `([^`]+)` \|", section, re.M)
        assert rows == [p.name for p in declared], plugin


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


@pytest.fixture
def reads(monkeypatch):
    """``{plugin: set of property names}`` read through :func:`sphere_patch.mitsuba.properties.get`
    (the only typed lookup; :func:`~sphere_patch.mitsuba.properties.reader` calls it) while the test
    runs."""
    seen = {}
    get = properties.get

    def spy(props, name, kind, default=None, where="plugin"):
        seen.setdefault(where.split(" ")[0], set()).add(name)
        return get(props, name, kind, default, where)

    monkeypatch.setattr(properties, "get", spy)
    return seen


@pytest.fixture(scope="module")
def ico(tmp_path_factory):
    return icosphere_ply(tmp_path_factory.mktemp("ico80"), 1)


def _shape_loads(ico):
    """Shape dictionaries that between them give every declared value property."""
    T = mi.ScalarTransform4f
    exact = {"type": "spherepatch", "filename": ico, "to_world": T().translate([0, 0, 1]),
             "flip_normals": False, "flip_tex_coords": False, "normals": "file",
             "method": "paper", "crease_angle": 30.0, "sharp_boundaries": False,
             "mode": "exact", "shading": "true",
             "bsdf": {"type": "diffuse"}, "interior": {"type": "homogeneous"},
             "exterior": {"type": "homogeneous"}}
    emitting = {"type": "spherepatch", "filename": ico, "emitter": {"type": "area"}}
    tessellated = {"type": "spherepatch", "filename": ico, "mode": "tessellated",
                   "face_normals": True, "max_error_rel": 1e-2}
    absolute = {"type": "spherepatch", "filename": ico, "mode": "tessellated",
                "max_error": 1e-2}
    return [exact, emitting, tessellated, absolute]


def _value_names(declared):
    return {p.name for p in declared if p.kind in properties.ACCEPTS}


def test_every_shape_property_read_is_declared_and_every_declared_one_is_read(reads, ico,
                                                                               monkeypatch):
    for route in ("1", "0"):          # the native shape, then the Dr.Jit route
        monkeypatch.setenv("SPHERE_PATCH_NATIVE", route)
        for d in _shape_loads(ico):
            mi.load_dict(d)           # Mitsuba refuses a property nothing reads
    assert reads["spherepatch"] == _value_names(parameters.SHAPE)


def test_the_shapes_child_objects_are_the_declared_ones(ico):
    objects = {p.name: p.kind for p in parameters.SHAPE if p.kind in properties.OBJECT_KINDS}
    assert {k for k, v in objects.items() if v == "medium"} == {"interior", "exterior"}
    with pytest.raises(Exception, match="must be named 'interior' or 'exterior'"):
        mi.load_dict({"type": "spherepatch", "filename": ico,
                      "inside": {"type": "homogeneous"}})


@pytest.mark.parametrize("plugin", ["spherepatch_path", "spherepatch_volpath",
                                    "spherepatch_aov"])
def test_every_integrator_property_read_is_declared_and_every_declared_one_is_read(
        reads, plugin):
    _, _, declared = parameters.PLUGINS[plugin]
    values = {"max_depth": 4, "rr_depth": 3, "hide_emitters": True, "shading": "vertex",
              "aovs": "dd:depth"}
    d = {"type": plugin, **{p.name: values[p.name] for p in declared
                            if p.kind in properties.ACCEPTS}}
    if plugin == "spherepatch_aov":
        d["img"] = {"type": "spherepatch_path"}
    mi.load_dict(d)
    assert reads[plugin] == _value_names(declared)


@pytest.mark.parametrize("name, value", [("block_size", 8), ("timeout", 10.0)])
def test_the_base_class_reads_its_own_properties(reads, name, value):
    """The reference names what Mitsuba's SamplingIntegrator reads itself: each loads (no
    unreferenced property) without our code reading it."""
    assert name in parameters.SAMPLING_INTEGRATOR_BASE
    mi.load_dict({"type": "spherepatch_path", name: value})
    assert name not in reads.get("spherepatch_path", set())


def test_the_aov_types_documented_are_the_integrators():
    from sphere_patch.mitsuba.aov import AOV_TYPES

    doc = next(p.doc for p in parameters.AOV if p.name == "aovs")
    listed = doc.split("Types:", 1)[1].rstrip(".").replace(" ", "").split(",")
    assert listed == list(AOV_TYPES)


def test_an_undeclared_property_cannot_be_read():
    read = properties.reader(mi.Properties(), parameters.PATH, "spherepatch_path")
    with pytest.raises(KeyError, match="declaration"):
        read("max_dpeth")


def test_no_plugin_reads_a_property_around_its_declaration():
    """Typed lookups go through :func:`sphere_patch.mitsuba.properties.reader`: no ``props.get`` or
    direct ``properties.get`` in the package (which the reads above would not see either)."""
    offenders = []
    for folder, _, files in os.walk(os.path.join(ROOT, "sphere_patch")):
        for name in files:
            if not name.endswith(".py") or name == "properties.py":
                continue
            path = os.path.join(folder, name)
            with open(path, encoding="utf-8") as f:
                for i, line in enumerate(f, 1):
                    if re.search(r"\bprops\.get\(|\bproperties\.get\(", line):
                        offenders.append(f"{os.path.relpath(path, ROOT)}:{i}")
    assert not offenders
