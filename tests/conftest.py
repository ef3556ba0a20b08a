import os
import shutil
import tempfile

import numpy as np
import pytest

# The suite builds everything it traces itself: a preprocessing cache of its own, emptied at
# the end (sphere_patch.cache; tests/test_cache.py tests the cache).
_CACHE = None
if "SPHERE_PATCH_CACHE" not in os.environ:
    _CACHE = os.environ["SPHERE_PATCH_CACHE"] = tempfile.mkdtemp(prefix="sphere-patch-cache-")


def pytest_configure(config):
    # (here rather than in pyproject.toml, whose change would make scripts/setup.sh reinstall)
    config.addinivalue_line(
        "markers", "slow: the slow tier, which scripts/test.sh (the README's test command) "
        "skips unless SPHERE_PATCH_SLOW=1, as .ci/run sets it")


#: Modules whose tests build one scene per corpus mesh and keep it for the module's other
#: tests of that mesh (test_corpus.py's _scene, test_native.py's): their tests are grouped by
#: mesh, and scripts/test.sh runs the fast tier with ``--dist loadgroup``, so that one worker
#: builds a mesh's scene once instead of each worker building it.
_BY_MESH = ("tests/test_corpus.py::", "tests/test_native.py::")


def _corpus_names():
    corpus = os.path.join(ROOT, "data", "corpus")
    return [n for n in os.listdir(corpus) if not n.endswith(".md")]


def pytest_collection_modifyitems(config, items):
    from slow_tier import is_slow   # (tests/slow_tier.py: which tests, and why)

    names = _corpus_names()
    for item in items:
        if is_slow(item.nodeid):
            item.add_marker(pytest.mark.slow)
        if item.nodeid.startswith(_BY_MESH) and "[" in item.nodeid:
            params = item.nodeid.partition("[")[2]
            mesh = next((n for n in names if n in params), None)
            if mesh is not None:
                item.add_marker(pytest.mark.xdist_group(f"{item.nodeid.split('::')[0]}:{mesh}"))


def pytest_sessionfinish(session, exitstatus):
    if _CACHE:
        shutil.rmtree(_CACHE, ignore_errors=True)

import sphere_patch  # noqa: F401  (configures Dr.Jit's libLLVM before anything else)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESHES = os.path.join(ROOT, "scenes", "meshes")


def mesh_path(name):
    return os.path.join(MESHES, name)


def icosphere(subdivisions, radius=1.0):
    """Icosphere vertices, faces and exact radial normals."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(ico.vertices, dtype=np.float64)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    return v, np.asarray(ico.faces), n


@pytest.fixture(scope="session")
def spot():
    return sphere_patch.PatchMesh.load(mesh_path("spot.obj"))


@pytest.fixture(scope="session")
def teapot():
    return sphere_patch.PatchMesh.load(mesh_path("teapot.obj"))


def icosphere_ply(folder, subdivisions):
    """Write the icosphere of ``subdivisions`` with exact (radial) normals as a PLY in
    ``folder``; its path."""
    import trimesh

    v, f, n = icosphere(subdivisions)
    path = str(folder / f"ico{subdivisions}.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    return path


@pytest.fixture(scope="session")
def ico_file(tmp_path_factory):
    """A PLY of the 320-face icosphere with exact (radial) normals."""
    return icosphere_ply(tmp_path_factory.mktemp("ico"), 2)


@pytest.fixture
def drjit_route(monkeypatch):
    """Exact-mode shapes on the Dr.Jit route (the spherepatch_* integrators' own walk), which
    CUDA variants, method="smooth" and area emitters take: SPHERE_PATCH_NATIVE=0 makes CPU
    variants take it too, so that its tests run here."""
    monkeypatch.setenv("SPHERE_PATCH_NATIVE", "0")


@pytest.fixture(scope="module")
def drjit_module():
    """:func:`drjit_route` for a whole module (its ``pytestmark``), set up before the
    module's own module-scoped scenes that ask for it."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SPHERE_PATCH_NATIVE", "0")
        yield
