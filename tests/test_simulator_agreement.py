"""Cross-simulator agreement: the Warp and PyTorch backends implement docs/physics.md to rounding.

The warp-vs-torch tests skip unless both simulators are registered and installed. The entry point
(:func:`cablegrad.chain.compare.compare_simulators`, ``cablegrad simcheck``) is tested with a
throw-away plugin registered from inside the test.
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.chain.compare import compare_simulators
from cablegrad.frameworks import to_numpy
from cablegrad.plugin.registry import framework_available, registered
from cablegrad.testing import beam_scene


def installed(name: str) -> bool:
    cls = registered("simulators").get(name)
    return cls is not None and framework_available(getattr(cls, "framework", "numpy"))


needs_both = pytest.mark.skipif(not (installed("warp") and installed("torch")),
                                reason="needs both the 'warp' and the 'torch' simulators")


@needs_both
@pytest.mark.parametrize("contact", [False, True], ids=["free", "contact"])
@pytest.mark.parametrize("keyframes", [False, True], ids=["constant", "keyframes"])
def test_warp_and_torch_agree(contact, keyframes):
    """A small beam with two cables, 2000 steps, float32: node positions at every frame within
    1e-5 m, dl/dp within 1e-3 relative."""
    scene = beam_scene(steps=2000, frames=10, contact=contact)
    p = np.array([[0.0, 0.0], [3.0, 0.5], [1.5, 1.0]]) if keyframes else np.array([2.0, 0.5])
    report = compare_simulators(scene, ["warp", "torch"], p)
    per_frame = np.array(report["max_position_difference_per_frame"])
    assert per_frame.shape == (10,)
    assert per_frame.max() <= 1e-5, per_frame
    assert report["max_relative_gradient_difference"] <= 1e-3, report["gradients"]


# --- the entry point, on a throw-away second simulator -------------------------------------

class _Torch64:
    """A throw-away simulator plugin: the torch backend in float64, by composition."""

    @staticmethod
    def make():
        from cablegrad.plugin.interfaces import Simulator

        class Torch64(Simulator):
            framework = "torch"
            devices = ("cpu", "cuda")

            def __init__(self, scene, *, device="cpu", **options):
                super().__init__(scene, device=device, **options)
                self.inner = cg.simulator("torch", scene, device=device, dtype="float64")

            def forward(self, p):
                return self.inner.forward(p)

            def vjp(self, residuals, dX):
                return self.inner.vjp(residuals, dX)

        return Torch64

    @cg.hookimpl
    def cablegrad_simulators(self):
        return {"torch64-test": self.make()}


@pytest.fixture
def torch64():
    pytest.importorskip("torch")
    name = cg.register(_Torch64(), name="torch64-test-plugin")
    yield "torch64-test"
    cg.unregister(name)


def test_compare_simulators_reports_float32_against_float64(torch64):
    scene = beam_scene(steps=300, frames=3)
    p = np.array([[0.0, 1.0], [2.0, 0.3]])
    report = compare_simulators(scene, ["torch", torch64], p)
    json.dumps(report)  # JSON-ready
    assert report["simulators"] == ["torch", torch64]
    per_frame = report["max_position_difference_per_frame"]
    assert len(per_frame) == 3 and 0 < max(per_frame) <= 1e-5
    g32, g64 = (np.array(report["gradients"][n]) for n in ("torch", torch64))
    assert g32.shape == p.shape
    assert 0 < report["max_relative_gradient_difference"] <= 1e-3
    np.testing.assert_allclose(g32, g64, rtol=1e-3, atol=1e-3 * np.abs(g64).max())


def test_compare_simulators_needs_two():
    with pytest.raises(cg.InputError, match="at least two"):
        compare_simulators(beam_scene(steps=10, frames=1), ["torch"])


def test_simcheck_cli(torch64, tmp_path, capsys):
    from cablegrad.cli.main import main

    text = resources.files("cablegrad.data.scenes").joinpath("example.toml").read_text()
    short = tmp_path / "short.toml"
    short.write_text(text.replace("duration = 0.25", "duration = 0.01"))
    assert main(["simcheck", str(short), "--simulators", f"torch,{torch64}", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["simulators"] == ["torch", torch64]
    assert report["max_position_difference"] <= 1e-5
    assert main(["simcheck", str(short), "--simulators", f"torch,{torch64}"]) == 0
    assert "max node distance" in capsys.readouterr().out
    assert main(["simcheck", str(short), "--simulators", "torch,nonexistent"]) == 3
    assert "unknown simulator" in capsys.readouterr().err


def test_frames_of_torch_match_a_longer_rollout():
    """Frame k of a rollout is the state after frame_steps[k] steps, whatever the frame count."""
    pytest.importorskip("torch")
    a = to_numpy(cg.simulator("torch", beam_scene(steps=100, frames=4)).simulate(np.ones(2)))
    b = to_numpy(cg.simulator("torch", beam_scene(steps=100, frames=2)).simulate(np.ones(2)))
    np.testing.assert_array_equal(a[[1, 3]], b)


def _warp_sim_damping(scene):
    import dataclasses

    return dataclasses.replace(scene, material=dataclasses.replace(scene.material,
                                                                   damping_model="warp.sim"))


@needs_both
@pytest.mark.parametrize("contact", [False, True], ids=["free", "contact"])
def test_warp_and_torch_agree_under_warp_sim_damping(contact):
    """damping_model = "warp.sim" (the volumetric damping of warp.sim and Newton) in both
    backends: positions within 1e-5 m, dl/dp within 1e-3 relative, and the term changes the
    rollout (so the comparison is not of two unchanged simulators)."""
    base = beam_scene(steps=2000, frames=10, contact=contact)
    scene = _warp_sim_damping(base)
    p = np.array([2.0, 0.5])
    report = compare_simulators(scene, ["warp", "torch"], p)
    assert max(report["max_position_difference_per_frame"]) <= 1e-5
    assert report["max_relative_gradient_difference"] <= 1e-3, report["gradients"]
    a = to_numpy(cg.simulator("warp", scene).simulate(p))
    b = to_numpy(cg.simulator("warp", base).simulate(p))
    assert np.abs(a - b).max() > 1e-6
