"""The preprocessing cache (sphere_patch.cache): hits return what was built, and nothing
stale or broken is ever returned."""

import os
import warnings

import numpy as np
import pytest

from sphere_patch import cache


#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")

@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("SPHERE_PATCH_CACHE", str(tmp_path / "c"))
    return tmp_path / "c"


class Builder:
    def __init__(self, value):
        self.calls, self.value = 0, value

    def __call__(self):
        self.calls += 1
        return {"x": self.value.copy(), "n": np.arange(3, dtype=np.uint32)}


def test_hit_returns_what_was_built(store):
    b = Builder(np.linspace(0, 1, 7))
    first = cache.cached("t", {"a": np.ones(3), "k": 2}, b)
    again = cache.cached("t", {"a": np.ones(3), "k": 2}, b)
    assert b.calls == 1
    for k in first:
        assert again[k].dtype == first[k].dtype and np.array_equal(again[k], first[k])


@pytest.mark.parametrize("other", [{"a": np.ones(3), "k": 3},                   # a value
                                   {"a": np.ones(3, np.float32), "k": 2},       # a dtype
                                   {"a": np.ones((3, 1)), "k": 2},              # a shape
                                   {"a": np.r_[1.0, 1.0, np.nextafter(1.0, 2.0)], "k": 2}])
def test_any_change_of_the_inputs_builds_again(store, other):
    b = Builder(np.zeros(2))
    cache.cached("t", {"a": np.ones(3), "k": 2}, b)
    cache.cached("t", other, b)
    assert b.calls == 2


def test_a_change_of_the_code_builds_again(store, monkeypatch):
    b = Builder(np.zeros(2))
    cache.cached("t", {"k": 1}, b)
    monkeypatch.setattr(cache, "code_version", lambda: "another version of the package")
    cache.cached("t", {"k": 1}, b)
    assert b.calls == 2


def test_broken_entry_is_rebuilt(store):
    b = Builder(np.arange(4.0))
    cache.cached("t", {"k": 1}, b)
    (entry,) = list(store.iterdir())
    entry.write_bytes(entry.read_bytes()[:40])          # truncated, as by a killed writer
    out = cache.cached("t", {"k": 1}, b)
    assert b.calls == 2 and np.array_equal(out["x"], np.arange(4.0))
    assert np.array_equal(cache.cached("t", {"k": 1}, b)["x"], np.arange(4.0)) and b.calls == 2


def test_off_and_unwritable(tmp_path, monkeypatch):
    b = Builder(np.ones(2))
    monkeypatch.setenv("SPHERE_PATCH_CACHE", "off")
    cache.cached("t", {"k": 1}, b)
    cache.cached("t", {"k": 1}, b)
    assert b.calls == 2
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("SPHERE_PATCH_CACHE", str(blocker / "c"))
    monkeypatch.setattr(cache, "_warned_unwritable", False)
    with pytest.warns(UserWarning, match="cannot write the preprocessing cache"):
        out = cache.cached("t", {"k": 1}, b)
    assert np.array_equal(out["x"], np.ones(2)) and b.calls == 3


def test_object_fields_are_refused(store):
    with pytest.raises(TypeError, match="'o' is not a numeric array"):
        cache.cached("t", {"k": 1}, lambda: {"o": np.array([None, 1], dtype=object)})
    assert not list(store.glob("*.npz"))


def test_least_recently_used_entries_go_first(store, monkeypatch):
    monkeypatch.setenv("SPHERE_PATCH_CACHE_MAX_MB", "2.5")
    builds = []

    def big(k):   # 1 MiB each: three do not fit in 2.5 MiB
        builds.append(k)
        return {"x": np.full(2 ** 17, float(k))}

    def entry(k):
        return cache.cached("t", {"k": k}, lambda: big(k))

    entry(0)
    entry(1)
    (first,) = [p for p in store.glob("*.npz") if np.load(p)["x"][0] == 0]
    os.utime(first, (1000, 1000))          # k = 0 used longest ago
    entry(1)                               # a hit refreshes k = 1
    entry(2)                               # over the limit: k = 0 goes
    assert builds == [0, 1, 2] and len(list(store.glob("*.npz"))) == 2
    assert entry(1)["x"][0] == 1 and builds == [0, 1, 2]
    assert entry(0)["x"][0] == 0 and builds == [0, 1, 2, 0]


def _prepared_fields(prep):
    import dataclasses

    return {f.name: getattr(prep, f.name) for f in dataclasses.fields(prep)}


def _same_prepared(a, b):
    fa, fb = _prepared_fields(a), _prepared_fields(b)
    for k in fa:
        if isinstance(fa[k], np.ndarray):
            assert fb[k].dtype == fa[k].dtype and np.array_equal(fa[k], fb[k]), k
        else:
            assert type(fb[k]) is type(fa[k]) and fb[k] == fa[k], k


def test_prepared_mesh_hit_is_the_miss_and_warns_the_same(store, monkeypatch):
    """A hit of ``mesh.prepare`` gives the PreparedMesh of the miss (every field: value,
    dtype, Python type) and issues the same MeshWarnings; the key a downstream entry takes
    from it (``PatchMesh.cache_key``) is the same, so a hit upstream never turns into a miss
    downstream. A mesh with a duplicate and a degenerate face (two repairs, two warnings)."""
    import sphere_patch as sp
    from sphere_patch.mesh import prepare as mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.2], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2], [2, 1, 0], [1, 4, 1]])
    calls = []
    real = mesh._prepare
    monkeypatch.setattr(mesh, "_prepare", lambda *a, **k: calls.append(1) or real(*a, **k))
    runs = []
    for _ in range(2):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            prep = mesh.prepare(v, f, None, source="m")
        runs.append((prep, [str(w.message) for w in caught if w.category is sp.MeshWarning]))
    assert len(calls) == 1                                   # the second was a hit
    (a, wa), (b, wb) = runs
    assert len(wa) >= 2 and wa == wb and len(a.repairs) >= 2
    _same_prepared(a, b)
    key = lambda p: cache.key("k", sp.PatchMesh(None, None, _prepared=p).cache_key())
    assert key(a) == key(b)


def test_a_second_process_reads_the_mesh_file_without_trimesh(store, tmp_path):
    """The file read (``mesh.read_mesh_file``) and its preparation come from the cache in a
    second process: it imports no trimesh, and prepares the arrays a process without the
    cache prepares (their digest)."""
    import subprocess
    import sys

    from conftest import ROOT

    path = os.path.join(ROOT, "data", "corpus", "noisy_sphere.obj")
    code = ("import sys, hashlib, numpy as np, sphere_patch as sp\n"
            f"m = sp.PatchMesh.load({path!r})\n"
            "h = hashlib.sha256()\n"
            "for a in (m.vertices, m.faces, m.normals, m.valid): h.update(np.ascontiguousarray(a).tobytes())\n"
            "print(h.hexdigest(), 'trimesh' in sys.modules)\n")

    def run(cache_dir):
        env = dict(os.environ, SPHERE_PATCH_CACHE=cache_dir)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True)
        digest, imported = out.stdout.split()
        return digest, imported == "True"

    first, second, uncached = run(str(store)), run(str(store)), run("off")
    assert first[1] and uncached[1]          # a miss (and no cache) reads with trimesh
    assert not second[1]                     # a hit does not import it
    assert first[0] == second[0] == uncached[0]


SECOND_PROCESS = r"""
import json, os, sys, time
import drjit as dr
import sphere_patch, mitsuba as mi

mi.set_variant("llvm_ad_rgb")
dr.set_flag(dr.JitFlag.KernelHistory, True)
T = mi.ScalarTransform4f
scene = mi.load_dict({
    "type": "scene", "integrator": {"type": "spherepatch_path", "max_depth": 3},
    "sensor": {"type": "perspective", "fov": 40, "to_world": T().look_at([0, -4, 1.5], [0, 0, 0], [0, 0, 1]),
               "film": {"type": "hdrfilm", "width": 24, "height": 16, "rfilter": {"type": "box"}}},
    "obj": {"type": "spherepatch", "filename": sys.argv[1]},
    "floor": {"type": "rectangle", "to_world": T().translate([0, 0, -1]).scale(5)},
    "sky": {"type": "constant"}})
seed0 = int(sys.argv[3]) if len(sys.argv) > 3 else 0
img = mi.render(scene, spp=2, seed=seed0)
dr.eval(img)
kernels = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
again = []       # renders after the first, the next seeds: argv[2] of them (default none)
for seed in range(seed0 + 1, seed0 + 1 + (int(sys.argv[2]) if len(sys.argv) > 2 else 0)):
    dr.eval(mi.render(scene, spp=2, seed=seed))
    again += [k["operation_count"] for k in dr.kernel_history()
              if k.get("type") == dr.KernelType.JIT and not k.get("cache_hit")]
print(json.dumps({"compiled": [k["operation_count"] for k in kernels if not k.get("cache_hit")],
                  "again": again,
                  "kernels": max(k["operation_count"] for k in kernels),
                  "entries": sorted(os.listdir(os.environ["SPHERE_PATCH_CACHE"])),
                  "modules": [m for m in ("trimesh", "scipy") if m in sys.modules]}))
"""


def _process_runner(store, tmp_path):
    """Runs SECOND_PROCESS on a mesh file in a fresh process, with the preprocessing cache
    ``store`` and a HOME (so a Dr.Jit kernel cache) of the test's own, shared by its calls;
    returns the process's JSON line."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, SPHERE_PATCH_CACHE=str(store), HOME=str(tmp_path / "home"))
    os.makedirs(env["HOME"])

    def run(path, renders_after=0, seed=0):
        out = subprocess.run([sys.executable, "-c", SECOND_PROCESS, path, str(renders_after),
                              str(seed)], env=env, capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    return run


def test_a_second_process_builds_nothing(store, tmp_path, ico_file):
    """What a second process rendering the same scene does (issue 19: its first pixel within
    2 s of Mitsuba's own load and render): every preprocessing step is a cache hit (no new
    entry), Dr.Jit's kernel cache (in a HOME of the test's own) is hit by every kernel of
    the walk and the render (no literal that changes between processes is baked into one),
    and neither trimesh nor SciPy is imported. The first process, with both caches empty,
    does all of these. (Left to compile: copy and scatter kernels of a few operations, whose
    code states the alignment of the NumPy buffer they read, 1 or 64 bytes, which differs
    between processes; each takes milliseconds. The render's kernel has thousands.)"""
    run = _process_runner(store, tmp_path)
    first, second = run(ico_file), run(ico_file)
    big = 100   # operations: more than any copy or scatter kernel, far fewer than the walk's
    assert second["kernels"] > 10 * big               # the render's kernel is in the history
    assert max(first["compiled"]) > 10 * big and first["entries"] and "trimesh" in first["modules"]
    assert second["entries"] == first["entries"]      # every entry hit, none written
    assert max(second["compiled"], default=0) < big, second["compiled"]
    assert second["modules"] == []


def test_another_mesh_compiles_no_walk_anew(store, tmp_path, ico_file):
    """A second process rendering the same scene with another mesh (the 80-face icosphere
    instead of the 320-face one: other prism count, prism sizes and extent) compiles no
    kernel of the walk or the render: the mesh's scalars enter the kernel as opaque values
    (PatchSet), not as literals of its source, by which Dr.Jit's kernel cache is keyed.
    (With the prism count a literal, the walk compiled anew for every mesh.) Left to
    compile: the copy kernels of the second test, and a few kernels of under a thousand
    operations that set up the mesh's arrays and state their sizes; the render's kernel
    has about a hundred times more."""
    from conftest import icosphere_ply

    other = icosphere_ply(tmp_path, 1)
    run = _process_runner(store, tmp_path)
    first, second = run(ico_file), run(other)
    big = 1000  # operations: more than the setup kernels, a hundredth of the render's
    assert max(first["compiled"]) > 10 * big and second["kernels"] > 10 * big
    assert max(second["compiled"], default=0) < big, second["compiled"]


def test_a_second_render_compiles_nothing(store, tmp_path, ico_file):
    """In one process with an empty kernel cache, the renders after the first (the next
    seeds) compile nothing: the first render's kernel is every later render's. (From seed
    1, and with a box filter: Mitsuba compiles seed 0 apart, and the Gaussian filter's
    constants in another order after the first render, for its own ``path`` on a mesh
    too.) With the walk and Newton inlined at each of their call sites they were not:
    Mitsuba's first render holds a literal that later renders hold as an opaque value, and
    with it Dr.Jit's value numbering merged a literal of the walk's (its hull mesh's
    pointer) differently, so every scene compiled its render kernel twice (here, on the
    tree before: again 63,085 operations).
    Inside a symbolic call (intersect.one_body) the walk's literals are its own."""
    run = _process_runner(store, tmp_path)
    out = run(ico_file, renders_after=2, seed=1)
    big = 1000  # operations: more than the setup kernels, a hundredth of the render's
    assert out["kernels"] > 10 * big and max(out["compiled"]) > 10 * big
    assert max(out["again"], default=0) < big, out["again"]


def test_the_walk_analysis_is_hit_whatever_order_the_scene_lists_its_shapes(store, ico_file):
    """Mitsuba's parallel loading lists a scene's shapes in the order their constructors
    finish, which varies between loads; the walk analysis (keyed by the boxes of the other
    shapes) must be a hit for the same scene listed in another order. Two scenes that list
    the same two rectangles in opposite orders (serial loads, so the order is the dict's):
    the second builds no entry."""
    import mitsuba as mi

    import sphere_patch  # noqa: F401

    mi.set_variant("llvm_ad_rgb")
    T = mi.ScalarTransform4f
    a = {"type": "rectangle", "to_world": T().translate([0, 0, -1.5]).scale(4)}
    b = {"type": "rectangle", "to_world": T().translate([0, 3, 0]).scale(0.5)}

    def load(first, second):
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "spherepatch_path"},
                              "first": first, "second": second,
                              "obj": {"type": "spherepatch", "filename": ico_file}},
                             parallel=False)
        scene.integrator().smooth(scene)
        return [s.bbox().min.z for s in scene.shapes()], sorted(p.name for p in store.iterdir())

    order_ab, entries_ab = load(a, b)
    order_ba, entries_ba = load(b, a)
    assert order_ab != order_ba                       # the lists differ ...
    assert entries_ba == entries_ab                   # ... the entries are the same, all hits
    assert any(e.startswith("sheet-spreads") for e in entries_ab)


def test_prepared_mesh_hit_warns_of_split_corners_as_the_miss(store):
    """The warning that is not a repair (split corners: given normals that differ at one
    position, which crack the paper's patches) is issued on a hit as on the miss. Two faces
    over one edge whose corners are split, each side with its own normal."""
    import sphere_patch as sp
    from sphere_patch.mesh import prepare as mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.3]], float)
    n = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0.6, 0.8], [0, 0.6, 0.8], [0, 0, 1]])
    f = np.array([[0, 1, 2], [3, 5, 4]])
    runs = []
    for _ in range(2):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mesh.prepare(v, f, n, source="split")
        runs.append([str(w.message) for w in caught if w.category is sp.MeshWarning])
    assert any("split corners" in m for m in runs[0]) and runs[1] == runs[0]
