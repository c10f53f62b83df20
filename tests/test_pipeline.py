"""The chain rule across frameworks: pairs agree, finite differences agree, fused == generic.

Tests marked by the test doubles (tests/pipeline_doubles.py) check the plumbing exactly; the
``real`` tests run every registered simulator x renderer pair (they skip until backends exist).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools

import numpy as np
import pipeline_doubles as doubles  # noqa: E402
import pytest

import cablegrad as cg
from cablegrad.chain.gradcheck import gradcheck, relative_difference
from cablegrad.plugin.registry import framework_available, registered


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


def test_pairs_are_compared_within_their_physics(scene):
    """The static simulator (physics 'cablegrad-static': the resting pose) is another loss
    than a dynamic rollout: gradcheck compares each simulator's pairs with their own physics'
    first pair and finite differences, and reports the difference between physics apart."""
    pytest.importorskip("torch")
    p = np.array([0.4, 0.1])
    result = gradcheck(scene, simulators=["static", "torch"], renderers=["torch"], fd=True,
                       p=p, eps=2e-3)
    assert [g["physics"] for g in result["groups"]] == ["cablegrad", "cablegrad-static"]
    assert {q["simulator"]: q["physics"] for q in result["pairs"]} == {
        "static": "cablegrad-static", "torch": "cablegrad"}
    assert result["reference"] == {"simulator": "torch", "renderer": "torch"}
    for g in result["groups"]:   # each physics' gradient is its own loss's derivative
        assert g["fd_rel_diff"] < 1e-2, g
        own = next(q for q in result["pairs"] if q["physics"] == g["physics"])
        alone = gradcheck(scene, simulators=[own["simulator"]], renderers=["torch"],
                          fd=True, p=p, eps=2e-3)
        np.testing.assert_allclose(g["fd"], alone["fd"], rtol=1e-12)
    between = result["between_physics_rel_diff"]["cablegrad-static"]
    static, dynamic = (np.asarray(next(q["grad"] for q in result["pairs"]
                                       if q["simulator"] == s)) for s in ("static", "torch"))
    assert between == pytest.approx(np.abs(static - dynamic).max() / np.abs(dynamic).max())
    assert result["max_rel_diff"] == max(g["fd_rel_diff"] for g in result["groups"])


def test_keyframes_gradient_matches_finite_differences(scene):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    p = np.array([[0.1, 0.3], [0.5, 0.2], [0.2, 0.4]])
    loss, grad = pipe.value_and_grad(p)
    assert grad.shape == p.shape
    fd = np.zeros_like(p)
    for i in np.ndindex(p.shape):
        e = np.zeros_like(p)
        e[i] = 2e-3
        fd[i] = (pipe.loss(p + e) - pipe.loss(p - e)) / 4e-3
    assert relative_difference(grad, fd) < 1e-2


@pytest.mark.skipif(not HAVE["torch"], reason="needs PyTorch")
def test_fused_path_equals_generic_path_doubles(scene):
    pipe = cg.Pipeline(scene, simulator="test-linear-torch", renderer="test-raycast-torch")
    assert pipe.fused
    p = np.array([0.3, 0.2])
    fused = pipe.evaluate(p, path="fused")
    assert fused.path == "fused"
    generic = pipe.evaluate(p, path="generic")
    assert generic.path == "generic"
    lf, gf, lg, gg = fused.loss, fused.grad, generic.loss, generic.grad
    assert lf == pytest.approx(lg, rel=1e-6)
    np.testing.assert_allclose(gf, gg, rtol=1e-5)


def test_timings_and_object_images_once(scene, monkeypatch):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    calls = []
    monkeypatch.setattr(cg.Pipeline, "_render_objects", lambda self: calls.append(1))
    for p in ([0.1, 0.0], [0.2, 0.1]):
        ev = pipe.evaluate(np.array(p))
    assert calls == []  # rendered in __init__ only, never per evaluation
    t = ev.timings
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


def test_pipeline_is_reentrant(scene):
    """Two evaluations in flight: their VJPs, taken in either order and twice, equal fresh
    single evaluations (the pipeline and its stages keep no state of an evaluation)."""
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    p1, p2 = np.array([0.4, 0.1]), np.array([0.1, 0.35])
    fresh1, fresh2 = pipe.evaluate(p1), pipe.evaluate(p2)
    l1, r1 = pipe.forward(p1)
    l2, r2 = pipe.forward(p2)
    assert (l1, l2) == (fresh1.loss, fresh2.loss)
    np.testing.assert_array_equal(pipe.vjp(r2), fresh2.grad)
    np.testing.assert_array_equal(pipe.vjp(r1), fresh1.grad)
    np.testing.assert_array_equal(pipe.vjp(r1), fresh1.grad)
    np.testing.assert_array_equal(cg.frameworks.to_numpy(r1.X), fresh1.positions())
    with pytest.raises(cg.InputError, match="residuals Pipeline.forward returned"):
        pipe.vjp(None)


def test_one_renderer_call_per_camera_group(scene, monkeypatch):
    """Rigs of one resolution are rendered in one batched call, and the images it returns for
    each rig equal rendering that rig alone."""
    two = dataclasses.replace(scene, objects=[
        scene.objects[0],
        dataclasses.replace(scene.objects[0], name="ball2", _cache={})])
    pipe = cg.Pipeline(two, simulator="test-linear", renderer="test-raycast")
    assert len(pipe.camera_groups) == 1
    assert pipe.camera_groups[0].cameras.num_views == 12
    calls = []
    forward = type(pipe.renderer).forward
    monkeypatch.setattr(type(pipe.renderer), "forward",
                        lambda self, *a: calls.append(1) or forward(self, *a))
    ev = pipe.evaluate(np.array([0.3, 0.1]))
    assert len(calls) == 1
    single = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    ev1 = single.evaluate(np.array([0.3, 0.1]))
    for name in ("ball", "ball2"):
        np.testing.assert_array_equal(ev.images[name].robot_depth, ev1.images["ball"].robot_depth)
    # Two identical rigs: the loss is the same, the gradient too (each rig weighs 1/2).
    assert ev.loss == pytest.approx(ev1.loss, rel=1e-6)
    np.testing.assert_allclose(ev.grad, ev1.grad, rtol=1e-5)


def test_pull_ratios_as_lists_and_bad_values(scene):
    """p may be a list (of lists, for keyframes) as in the docs; what is not numbers is an
    InputError naming the value, never a TypeError from deep inside."""
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    assert pipe.loss([0.4, 0.1]) == pipe.loss(np.array([0.4, 0.1]))
    assert pipe.loss([[0.0, 0.1], [0.4, 0.1]]) == pipe.loss(np.array([[0.0, 0.1], [0.4, 0.1]]))
    for bad in ([[0.1], [0.2, 0.3]], ["a", "b"], {"a": 1}):
        with pytest.raises(cg.InputError, match="pull ratios must be numbers"):
            pipe.forward(bad)
    with pytest.raises(cg.InputError, match=r"pull ratios have shape \(\)"):
        pipe.forward(0.3)


@pytest.mark.skipif(not (HAVE["torch"] and framework_available("warp")),
                    reason="needs PyTorch and Warp")
def test_scene_backend_options_reach_only_the_scenes_own_plugin(scene):
    """[backends] simulator_options belong to the scene's simulator: a simulator chosen in its
    place gets its own defaults, not options it may not declare."""
    backends = dataclasses.replace(scene.backends, simulator="torch", renderer="torch",
                                   simulator_options={"dtype": "float64", "compile": False},
                                   renderer_options={"max_pairs": 4096})
    own = dataclasses.replace(scene, backends=backends)
    pipe = cg.Pipeline(own)
    assert (pipe.simulator.options.dtype, pipe.renderer.options.max_pairs) == ("float64", 4096)
    other = cg.Pipeline(own, simulator="warp", renderer="jax")
    assert other.simulator.options.dtype == "float32"  # warp's default; torch's compile not sent
    assert other.renderer.options.max_pairs is None
    given = cg.Pipeline(own, simulator_options={"dtype": "float32"})
    assert given.simulator.options.dtype == "float32"


@pytest.mark.parametrize("sim, ren", list(itertools.product(DOUBLE_SIMS, DOUBLE_RENS)))
@pytest.mark.parametrize("keyframes", [1, 3])
def test_batch_equals_its_members(scene, sim, ren, keyframes):
    """evaluate_batch: each member's loss and gradient equal evaluating it alone (the doubles
    do not batch natively, so the simulator's default member loop runs; the renderer gets every
    member's frames in one call)."""
    pipe = cg.Pipeline(scene, simulator=sim, renderer=ren, fused=False)
    rng = np.random.default_rng(keyframes)
    P = rng.uniform(0, 0.4, (3, keyframes, 2) if keyframes > 1 else (3, 2))
    P[1] = 0.0  # slack cables in one member
    batch = pipe.evaluate_batch(P)
    assert batch.losses.shape == (3,) and batch.grads.shape == P.shape
    assert cg.frameworks.to_numpy(batch.X).shape[:2] == (3, len(scene.simulation.frame_times))
    for b in range(3):
        alone = pipe.evaluate(P[b])
        assert batch.losses[b] == pytest.approx(alone.loss, rel=1e-6, abs=1e-12)
        np.testing.assert_allclose(batch.grads[b], alone.grad, rtol=1e-5,
                                   atol=1e-6 * np.abs(alone.grad).max())
        member = batch.member(b)
        np.testing.assert_allclose(cg.frameworks.to_numpy(
            member.images["ball"].robot_depth), cg.frameworks.to_numpy(
            alone.images["ball"].robot_depth), rtol=1e-6)


def test_batch_is_one_renderer_call_and_reentrant(scene, monkeypatch):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    calls = []
    forward = type(pipe.renderer).forward
    monkeypatch.setattr(type(pipe.renderer), "forward",
                        lambda self, v, *a: calls.append(v.shape[0]) or forward(self, v, *a))
    P1, P2 = np.array([[0.4, 0.1], [0.0, 0.2]]), np.array([[0.1, 0.35]])
    l1, r1 = pipe.forward_batch(P1)
    l2, r2 = pipe.forward_batch(P2)
    assert calls == [2 * len(scene.simulation.frame_times), len(scene.simulation.frame_times)]
    g2, g1 = pipe.vjp_batch(r2), pipe.vjp_batch(r1)
    np.testing.assert_array_equal(g1, pipe.evaluate_batch(P1).grads)
    np.testing.assert_array_equal(g2, pipe.evaluate_batch(P2).grads)
    with pytest.raises(cg.InputError, match="residuals Pipeline.forward_batch returned"):
        pipe.vjp_batch(r1.objective)


@pytest.mark.parametrize("bad, match", [
    (np.array([0.1, 0.2]), r"expected \(B, 2\) or \(B, K, 2\)"),
    (np.zeros((0, 2)), "B >= 1"),
    (np.array([[0.1, 0.2], [-0.1, 0.0]]), "batch member 1: pull ratios must be >= 0"),
    (np.array([[0.1, 0.2], [np.nan, 0.0]]), "batch member 1: pull ratios must be finite"),
    ([["a", "b"]], "must be numbers"),
])
def test_bad_batches_name_the_member(scene, bad, match):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    with pytest.raises(cg.InputError, match=match):
        pipe.evaluate_batch(bad)


def test_a_blown_up_member_is_named(scene):
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast",
                       simulator_options={"nan_above": 0.5})
    with pytest.raises(cg.SimulationError, match="batch member 2: .*non-finite"):
        pipe.evaluate_batch(np.array([[0.1, 0.1], [0.2, 0.0], [0.9, 0.0]]))
