"""Plugin discovery: registration from a test, a faked entry point, errors for unknown names and
missing frameworks."""

from __future__ import annotations

import importlib.metadata
import sys
import types

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.plugin import registry


class _EchoSimulator(cg.Simulator):
    """A throw-away simulator: every node moves by p[0] along x (exact vjp)."""

    framework = "numpy"

    def forward(self, p):
        p = self.check_pull_ratios(p)
        X = np.repeat(self.scene.robot.nodes[None], len(self.frame_times), 0).copy()
        X[..., 0] += p.reshape(-1, self.scene.num_cables)[-1, 0]
        return X, p.shape

    def vjp(self, residuals, dX):
        g = np.zeros(residuals)
        g.reshape(-1, g.shape[-1])[-1, 0] = np.asarray(dX)[..., 0].sum()
        return g


class _NeedsMissingFramework(cg.Renderer):
    framework = "no_such_framework_xyz"
    extra = "xyz"

    def forward(self, vertices, faces, cameras):  # pragma: no cover - never constructed
        raise AssertionError

    def vjp(self, d_depth):  # pragma: no cover
        raise AssertionError


class _Plugin:
    @cg.hookimpl
    def cablegrad_simulators(self):
        return {"echo": _EchoSimulator}

    @cg.hookimpl
    def cablegrad_renderers(self):
        return {"needs-xyz": _NeedsMissingFramework}


@pytest.fixture
def plugin():
    name = cg.register(_Plugin(), name="test-plugin")
    yield
    cg.unregister(name)


def test_plugin_registered_from_a_test(plugin):
    assert "echo" in cg.plugins()["simulators"]
    from cablegrad.testing import beam_scene

    scene = beam_scene(steps=10, frames=1)
    sim = cg.simulator("echo", scene)
    X, residuals = sim.forward(np.array([0.25, 0.0]))
    assert np.allclose(X[0, :, 0], scene.robot.nodes[:, 0] + 0.25)
    assert np.allclose(sim.vjp(residuals, np.ones_like(X)), [scene.robot.num_nodes, 0.0])
    rows = {r["name"]: r for r in registry.describe()["simulators"]}
    assert rows["echo"]["framework"] == "numpy" and rows["echo"]["available"]


def test_plugin_found_through_a_faked_entry_point(monkeypatch):
    module = types.ModuleType("fake_cablegrad_plugin")
    module.cablegrad_simulators = cg.hookimpl(lambda: {"from-entry-point": _EchoSimulator})
    monkeypatch.setitem(sys.modules, "fake_cablegrad_plugin", module)
    fake = importlib.metadata.EntryPoint(name="fake", value="fake_cablegrad_plugin",
                                         group="cablegrad")

    class FakeDistribution:
        """An installed third-party package as pluggy sees it: metadata and entry points."""

        entry_points = [fake]
        metadata = {"name": "fake-cablegrad-plugin", "version": "1.0"}
        name = "fake-cablegrad-plugin"
        version = "1.0"

    real = importlib.metadata.distributions
    monkeypatch.setattr(importlib.metadata, "distributions",
                        lambda: [*real(), FakeDistribution()])
    registry._reset()
    try:
        assert "from-entry-point" in cg.plugins()["simulators"]
    finally:
        monkeypatch.undo()
        registry._reset()
    assert "from-entry-point" not in cg.plugins()["simulators"]


def test_builtins_come_from_the_entry_point_group():
    eps = importlib.metadata.entry_points(group="cablegrad")
    assert any(ep.value == "cablegrad.plugin.builtins" for ep in eps)
    assert "beam" in registry.registered("generators")


def test_unknown_name_lists_the_known_ones(plugin):
    with pytest.raises(cg.PluginError, match=r"unknown simulator 'nope'.*echo"):
        cg.simulator("nope", None)
    with pytest.raises(cg.PluginError, match="unknown objective"):
        cg.objective("nope")


def test_missing_framework_names_the_extra(plugin):
    with pytest.raises(cg.MissingFrameworkError, match=r"pip install 'cablegrad\[xyz\]'"):
        cg.renderer("needs-xyz")
    row = next(r for r in registry.describe()["renderers"] if r["name"] == "needs-xyz")
    assert row["available"] is False


def test_bad_plugin_kind():
    with pytest.raises(cg.PluginError, match="expected one of"):
        registry.registered("shaders")


def test_register_refuses_a_hook_with_arguments_the_hook_does_not_have():
    class Bad:
        @cg.hookimpl
        def cablegrad_simulators(self, extra):  # pragma: no cover - never called
            return {}

    with pytest.raises(cg.PluginError, match="plugin 'bad-args' could not be registered: "
                                             "PluginValidationError"):
        cg.register(Bad(), name="bad-args")
    assert "bad-args" not in [p["name"] for p in registry.describe()["plugins"]]
    assert registry.plugin_manager().get_plugin("bad-args") is None


def test_every_entry_has_a_qualified_name(plugin):
    qualified = registry.registered("simulators", qualified=True)
    assert qualified["builtins:warp"] is qualified["warp"]
    assert qualified["test-plugin:echo"] is qualified["echo"]
    assert "builtins:warp" not in registry.registered("simulators")  # listed only on clashes
    assert cg.simulator("test-plugin:echo", beam_scene_for_echo()).scene.num_cables == 2


def beam_scene_for_echo():
    from cablegrad.testing import beam_scene

    return beam_scene(steps=10, frames=1)
