"""The chain rule across frameworks: pairs agree, finite differences agree, fused == generic.

Tests marked by the test doubles (tests/pipeline_doubles.py) check the plumbing exactly; the
``real`` tests run every registered simulator x renderer pair (they skip until backends exist).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.chain.gradcheck import gradcheck, relative_difference
from cablegrad.plugin.registry import framework_available, registered

sys.path.insert(0, str(Path(__file__).parent))
import pipeline_doubles as doubles  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _doubles():
    """The test doubles are registered only while this module's tests run."""
    name = doubles.register_doubles()
    yield
    cg.unregister(name)

HAVE = {f: importlib.util.find_spec(f) is not None for f in ("torch", "jax")}
DOUBLE_SIMS = [n for n, c in doubles.DOUBLE_SIMULATORS.items()
               if c.framework == "numpy" or HAVE[c.framework]]
DOUBLE_RENS = [n for n, c in doubles.DOUBLE_RENDERERS.items()
               if c.framework == "numpy" or HAVE[c.framework]]


def real(kind):
    # Pairs must agree to 1e-3, so only simulators of the reference physics take part.
    return [n for n, c in registered(kind).items() if not n.startswith("test-")
            and framework_available(getattr(c, "framework", "numpy"))
            and getattr(c, "physics", "cablegrad") == "cablegrad"]


REAL_PAIRS = list(itertools.product(real("simulators"), real("renderers")))


@pytest.fixture(scope="module")
def scene():
    return cg.load_scene("gradcheck")


def test_double_pairs_agree_and_match_finite_differences(scene):
    result = gradcheck(scene, simulators=DOUBLE_SIMS, renderers=DOUBLE_RENS, fd=True,
                       p=np.array([0.4, 0.1]), eps=2e-3)
    assert len(result["pairs"]) == len(DOUBLE_SIMS) * len(DOUBLE_RENS)
    assert np.abs(result["pairs"][0]["grad"]).max() > 0
    assert result["pair_rel_diff"] < 1e-3
    assert result["fd_rel_diff"] < 1e-2


def test_keyframes_gradient_matches_finite_differences(scene):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    p = np.array([[0.1, 0.3], [0.5, 0.2], [0.2, 0.4]])
    loss, grad = pipe.value_and_grad(p)
    assert grad.shape == p.shape
    fd = np.zeros_like(p)
    for i in np.ndindex(p.shape):
        e = np.zeros_like(p)
        e[i] = 2e-3
        fd[i] = (pipe.forward(p + e) - pipe.forward(p - e)) / 4e-3
    assert relative_difference(grad, fd) < 1e-2


@pytest.mark.skipif(not HAVE["torch"], reason="needs PyTorch")
def test_fused_path_equals_generic_path_doubles(scene):
    pipe = cg.Pipeline(scene, simulator="test-linear-torch", renderer="test-raycast-torch")
    assert pipe.fused
    p = np.array([0.3, 0.2])
    lf, gf = pipe.value_and_grad(p, path="fused")
    assert pipe.last.path == "fused"
    lg, gg = pipe.value_and_grad(p, path="generic")
    assert pipe.last.path == "generic"
    assert lf == pytest.approx(lg, rel=1e-6)
    np.testing.assert_allclose(gf, gg, rtol=1e-5)


def test_timings_and_object_images_once(scene, monkeypatch):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    calls = []
    monkeypatch.setattr(cg.Pipeline, "_render_objects", lambda self: calls.append(1))
    for p in ([0.1, 0.0], [0.2, 0.1]):
        pipe.value_and_grad(np.array(p))
    assert calls == []  # rendered in __init__ only, never per evaluation
    t = pipe.last.timings
    for key in ("simulate", "render", "objective", "backward", "total"):
        assert t[key] >= 0
    assert t["total"] == pytest.approx(sum(t[k] for k in ("simulate", "render", "objective",
                                                          "backward")))


@pytest.mark.skipif(not REAL_PAIRS, reason="no simulator and renderer registered yet")
def test_real_pairs_agree_and_match_finite_differences(scene):
    result = gradcheck(scene, simulators=sorted({s for s, _ in REAL_PAIRS}),
                       renderers=sorted({r for _, r in REAL_PAIRS}), fd=True)
    grads = np.array([q["grad"] for q in result["pairs"]])
    assert np.abs(grads).max() > 0
    assert result["pair_rel_diff"] < 1e-3, result
    assert result["fd_rel_diff"] < 1e-2, result


@pytest.mark.parametrize("pair", REAL_PAIRS or [pytest.param(None, marks=pytest.mark.skip(
    reason="no simulator and renderer registered yet"))])
def test_real_fused_equals_generic(scene, pair):
    pipe = cg.Pipeline(scene, simulator=pair[0], renderer=pair[1])
    if not pipe.fused:
        pytest.skip(f"{pair} has no fused path")
    p = np.array([0.3, 0.2])
    lf, gf = pipe.value_and_grad(p, path="fused")
    lg, gg = pipe.value_and_grad(p, path="generic")
    assert lf == pytest.approx(lg, rel=1e-6)
    np.testing.assert_allclose(gf, gg, rtol=1e-5, atol=1e-12)


def test_unknown_backends_list_the_known_ones(scene):
    with pytest.raises(cg.PluginError, match="unknown simulator 'nope'.*test-linear"):
        cg.Pipeline(scene, simulator="nope", renderer="test-raycast")
    with pytest.raises(cg.PluginError, match="unknown renderer 'nope'.*test-raycast"):
        cg.Pipeline(scene, simulator="test-linear", renderer="nope")
    with pytest.raises(cg.PluginError, match="unknown objective 'nope'.*grip"):
        cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast", objective="nope")


def test_scene_without_target_is_refused(scene):
    wall = dataclasses.replace(scene.objects[0], role="obstacle", _cache={})
    no_target = dataclasses.replace(scene, objects=[wall])
    with pytest.raises(cg.InputError, match="needs at least one object with role = 'target'"):
        cg.Pipeline(no_target, simulator="test-linear", renderer="test-raycast", objective="grip")
    no_rig = dataclasses.replace(scene, objects=[dataclasses.replace(
        scene.objects[0], rig=cg.RigSettings(enabled=False), _cache={})])
    with pytest.raises(cg.SceneError, match="no object with a camera rig"):
        cg.Pipeline(no_rig, simulator="test-linear", renderer="test-raycast")


def test_alpha_from_the_scene_is_validated(scene):
    bad = dataclasses.replace(scene, objective=cg.ObjectiveSettings("combined", alpha=1.5))
    with pytest.raises(cg.InputError, match="alpha"):
        cg.Pipeline(bad, simulator="test-linear", renderer="test-raycast")


def test_fused_required_but_unavailable(scene):
    with pytest.raises(cg.InputError, match="no fused path"):
        cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast", fused=True)
