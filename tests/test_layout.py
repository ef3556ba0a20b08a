"""The package layout (docs/layout.md): sphere_patch's modules in layers, imports running one
way, from the tools down to the mathematics; no import circles; no module over 700 lines.

Read from the source (``ast``), imports inside functions included, so that no circle hides in
a function; a function-local import of a sphere_patch module is allowed only where it defers
a heavy dependency and says so (a ``# lazy:`` comment on its line). Run alone:
``.venv/bin/python -m pytest -q tests/test_layout.py`` (it prints the graph on failure:
``python tests/test_layout.py`` prints it always)."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent / "sphere_patch"

#: Layers from the bottom up; a module may import its own layer's modules and lower layers'.
#: A module belongs to the first layer one of whose prefixes names it.
LAYERS = [
    ("base", ("sphere_patch.errors", "sphere_patch._llvm", "sphere_patch.cache")),
    ("surface", ("sphere_patch.surface",)),
    ("mesh", ("sphere_patch.mesh",)),
    ("trace", ("sphere_patch.trace",)),
    ("mitsuba", ("sphere_patch.mitsuba", "sphere_patch.native")),
    ("tools", ("sphere_patch.tools",)),
    ("study", ("sphere_patch.study",)),
    ("entry", ("sphere_patch.cli", "sphere_patch.__main__", "sphere_patch")),
]
MAX_LINES = 700


def modules():
    """{module name: path} of every module of the package."""
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def layer(name):
    """Index in LAYERS of module ``name``."""
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(name == p or name.startswith(p + ".") for p in prefixes if p != "sphere_patch"):
            return i
    if name == "sphere_patch":
        return len(LAYERS) - 1
    raise AssertionError(f"{name} is in no layer of tests/test_layout.py's LAYERS")


def _inside_function(node, parents):
    node = parents.get(node)
    while node is not None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            return True
        node = parents.get(node)
    return False


def imports(mods):
    """{module: {imported module: [(line, local, text of the line)]}} among sphere_patch's
    modules: ``from X import name`` counts as an import of ``X.name`` where that is a module,
    else of ``X``."""
    graph = {}
    for name, path in mods.items():
        source = path.read_text()
        lines = source.splitlines()
        tree = ast.parse(source)
        parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = graph.setdefault(name, {})
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(base + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base
                           for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for target in targets:
                if target in mods and target != name:
                    edges.setdefault(target, []).append(
                        (node.lineno, _inside_function(node, parents), lines[node.lineno - 1]))
    return graph


def cycles(graph):
    """The import circles of ``graph`` (each a list of modules), one per strongly connected
    component of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_layer():
    for name in modules():
        layer(name)


def test_no_import_circles():
    assert cycles(imports(modules())) == []


def test_imports_run_down_the_layers():
    upward = [f"{m} ({LAYERS[layer(m)][0]}) imports {t} ({LAYERS[layer(t)][0]}), line {line}"
              for m, edges in imports(modules()).items() for t, uses in edges.items()
              for line, _, _ in uses if layer(t) > layer(m)]
    assert upward == []


def test_function_local_imports_are_lazy_and_say_so():
    hidden = [f"{m}:{line}: {text.strip()}"
              for m, edges in imports(modules()).items() for t, uses in edges.items()
              for line, local, text in uses if local and "# lazy:" not in text]
    assert hidden == []


def test_no_module_over_700_lines():
    long = {name: n for name, path in modules().items()
            if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_the_checks_see_a_circle_and_an_upward_import():
    # the checks themselves: a made-up graph with a circle, and a mesh module importing trace
    assert cycles({"a": {"b": []}, "b": {"c": []}, "c": {"a": []}, "d": {"a": []}}) == [
        ["a", "b", "c"]]
    assert layer("sphere_patch.mesh.prepare") < layer("sphere_patch.trace.hulls")
    assert layer("sphere_patch.native") == layer("sphere_patch.mitsuba.shape")


if __name__ == "__main__":
    graph = imports(modules())
    for name in sorted(graph, key=lambda m: (layer(m), m)):
        print(f"{LAYERS[layer(name)][0]:8} {name} -> "
              + " ".join(sorted(t.removeprefix("sphere_patch.") for t in graph[name])))
    print("circles:", cycles(graph) or "none")
