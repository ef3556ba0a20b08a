"""The cost of a ``mi.render`` call that does not scale with the rays: Python tracing.

Each hot call of ``mi.render`` traces the integrator, the query layer and the walk again in
Python (Dr.Jit then finds the kernel in its cache). A symbolic loop whose state holds a
variable that the body leaves unchanged (a read-only table, the ray, a constant) is recorded
by Dr.Jit a second time without it (``JitFlag.OptimizeLoops``), and with it every loop nested
in its body: the walk inside the path loop, Newton inside the walk, so that Newton's body was
traced 8 times per call instead of once (``scripts/bench_overhead.py``: loop-body recordings).
These tests count, for every symbolic loop of a hot render, how often its body is recorded:
once, for each integrator and the code paths a scene switches on (``hide_emitters``'
transparent emitters, media, a refracting BSDF). They would fail if a loop's state took in a
read-only name again (one defined before the walk's loop and read in it, not in its
``exclude``), or if the integrator's loop ran under OptimizeLoops, with state that some scenes
leave unchanged (``si_prev``'s ``duv_dx``, zero on every surface; ``eta`` under a diffuse
BSDF). Both fail here: the tree before these changes (main at 302307a: every loop recorded
twice, 45 recordings of loops in one call) and OptimizeLoops left on around the integrator's
loop alone (its loop recorded twice)."""

import drjit as dr
import numpy as np
import pytest

import sphere_patch as sp

from helpers import studio_scene

#: Exact-mode shapes here take the Dr.Jit route (its walk, integrators and query layer);
#: the native shape has its own tests (test_native.py).
pytestmark = pytest.mark.usefixtures("drjit_module")

mi = pytest.importorskip("mitsuba")


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


def body_recordings(monkeypatch, render):
    """For every ``dr.while_loop`` that ``render()`` runs (what ``@dr.syntax`` loops call),
    how many times its body was called: once per recording in symbolic mode."""
    real = dr.while_loop
    counts = []

    def counting(state, cond, body, *args, **kwargs):
        calls = [0]

        def counted(*s):
            calls[0] += 1
            return body(*s)

        out = real(state, cond, counted, *args, **kwargs)
        counts.append(calls[0])
        return out

    monkeypatch.setattr(dr, "while_loop", counting)
    try:
        image = render()
    finally:
        monkeypatch.setattr(dr, "while_loop", real)
    return counts, image


GLASS = {"type": "dielectric", "int_ior": 1.5}
MEDIUM = {"type": "homogeneous", "albedo": 0.5, "sigma_t": 1.0}


@pytest.mark.parametrize("integrator, hide, bsdf, medium", [
    ("spherepatch_path", False, {"type": "diffuse"}, False),
    ("spherepatch_path", True, {"type": "diffuse"}, False),
    ("spherepatch_volpath", False, GLASS, True),
    ("spherepatch_volpath", True, {"type": "diffuse"}, False),
], ids=["path", "path-hide", "volpath-medium", "volpath-hide"])
def test_every_loop_is_recorded_once_per_render_call(monkeypatch, ico_file, integrator, hide,
                                                     bsdf, medium):
    assert dr.flag(dr.JitFlag.SymbolicLoops)   # (evaluated loops call the body per iteration)
    obj = {"type": "spherepatch", "filename": ico_file, "bsdf": bsdf}
    if medium:
        obj["interior"] = MEDIUM
    scene = studio_scene(obj, {"type": integrator, "max_depth": 6, "hide_emitters": hide})
    reference = np.array(mi.render(scene, spp=2, seed=3))       # (the first call builds)
    counts, image = body_recordings(
        monkeypatch, lambda: np.array(mi.render(scene, spp=2, seed=3)))
    # the path loop, the walk of each query in it, Newton in each walk (and volpath's
    # emitter loop, the transparent emitters' loop): at least those three levels
    assert len(counts) >= 3, counts
    assert all(c == 1 for c in counts), f"bodies recorded more than once: {counts}"
    # the counting changes nothing: the same kernel, the same image, bit for bit
    assert np.array_equal(image, reference)
