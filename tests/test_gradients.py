"""Gradients through ``spherepatch_path``: forward and reverse mode with respect to the BSDF
of a spherepatch shape, the BSDF of an ordinary shape (the floor) and an emitter's radiance,
against central finite differences.

Both sides are Monte Carlo estimates of the same derivative of the image's sum: the AD
gradient over ``SEEDS`` independent seeds, the finite difference (the two renders of a pair
with one seed, common random numbers, a pair per seed) over ``SEEDS`` other seeds. Their
means must agree within the noise that their own spread shows: Welch's t below ``T_LIMIT``
(6; with 6 samples a side, about 10 degrees of freedom, |t| > 6 has probability ~1e-4).
The finite difference has no step bias here: with max_depth 3 (< rr_depth, so no Russian
roulette) a path meets at most two surfaces before it reaches a light, so the image is a
polynomial of degree at most 2 in one reflectance and linear in the radiance, and central
differences of such are exact up to float32 rounding (~1e-7 relative per pixel, far below
the noise). Each finite difference is also required to be resolved (|mean| > T_LIMIT
standard errors), so a gradient that were missing (zero) or of the wrong sign would fail.
"""

import numpy as np
import pytest

import sphere_patch as sp

from conftest import icosphere
from helpers import studio_scene

mi = pytest.importorskip("mitsuba")
dr = pytest.importorskip("drjit")

SEEDS = 6
T_LIMIT = 6.0
SPP = 2
#: the parameters, the step of their finite difference (reflectance 0.5 +- 0.1 keeps
#: within [0, 1]; the radiance 9 +- 1)
KEYS = {"obj.bsdf.reflectance.value": 0.1, "floor.bsdf.reflectance.value": 0.1,
        "light.emitter.radiance.value": 1.0}


@pytest.fixture(autouse=True, scope="module")
def variant():
    mi.set_variant("llvm_ad_rgb")
    sp.register()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    import trimesh

    v, f, n = icosphere(1)
    path = str(tmp_path_factory.mktemp("grad") / "ico.ply")
    trimesh.Trimesh(v, f, vertex_normals=n, process=False).export(path, vertex_normal=True)
    s = studio_scene({"type": "spherepatch", "filename": path,
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                  "value": [0.6, 0.5, 0.4]}}},
                     {"type": "spherepatch_path", "max_depth": 3})
    params = mi.traverse(s)
    params["floor.bsdf.reflectance.value"] = mi.Float(0.5)
    params["sensor.film.size"] = [24, 16]
    params["sensor.film.crop_size"] = [24, 16]
    params.update()
    return s, params


def scalar(x):
    """A Dr.Jit value (any shape) summed into a Python float, in float64."""
    return float(np.sum(np.array(x, np.float64)))


def render_sum(s, seed, params=None):
    """As a Mitsuba user differentiates a render: mi.render with the scene's parameters
    (Mitsuba's naive-AD render_forward/render_backward, here of spherepatch_path)."""
    img = mi.render(s, params, seed=seed, spp=SPP)
    return img, dr.sum(img, axis=None)


def shifted(params, key, delta):
    """Add ``delta`` to every channel of ``params[key]``; returns the old value."""
    old = type(params[key])(params[key])
    params[key] = params[key] + delta
    params.update()
    return old


def finite_differences(s, params, seed):
    out = {}
    for key, h in KEYS.items():
        old = shifted(params, key, h)
        plus = scalar(render_sum(s, seed)[0])
        params[key] = type(old)(old)
        shifted(params, key, -h)
        minus = scalar(render_sum(s, seed)[0])
        params[key] = old
        params.update()
        out[key] = (plus - minus) / (2 * h)     # the derivative along all channels at once
    return out


def welch_t(a, b):
    a, b = np.asarray(a), np.asarray(b)
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    return (a.mean() - b.mean()) / se


def test_forward_and_reverse_gradients_match_finite_differences(scene):
    s, params = scene
    reverse = {k: [] for k in KEYS}
    forward, fd = [], {k: [] for k in KEYS}
    for seed in range(SEEDS):
        # reverse mode: one pass gives the three
        for key in KEYS:
            dr.enable_grad(params[key])
        params.update()
        _, loss = render_sum(s, seed, params)
        dr.backward(loss)
        for key in KEYS:
            reverse[key].append(scalar(dr.grad(params[key])))
            dr.disable_grad(params[key])
        params.update()
        # forward mode: the derivative along all three parameters (every channel) at once
        for key in KEYS:
            dr.enable_grad(params[key])
        params.update()
        _, loss = render_sum(s, seed, params)
        for key in KEYS:
            dr.set_grad(params[key], 1.0)
        dr.enqueue(dr.ADMode.Forward, *[params[k] for k in KEYS])
        dr.traverse(dr.ADMode.Forward)
        forward.append(scalar(dr.grad(loss)))
        for key in KEYS:
            dr.disable_grad(params[key])
        params.update()
        for key, value in finite_differences(s, params, 1000 + seed).items():
            fd[key].append(value)
    for key in KEYS:
        se = np.std(fd[key], ddof=1) / np.sqrt(SEEDS)
        assert abs(np.mean(fd[key])) > T_LIMIT * se, (key, fd[key])   # the signal is resolved
        t = welch_t(reverse[key], fd[key])
        assert abs(t) < T_LIMIT, (key, reverse[key], fd[key])
    total = np.sum([fd[k] for k in KEYS], axis=0)
    assert abs(welch_t(forward, total)) < T_LIMIT, (forward, total)
