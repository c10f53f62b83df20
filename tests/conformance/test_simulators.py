"""Conformance: the built-in simulators held to the Simulator contract by the kit plugin authors
use (:class:`cablegrad.testing.SimulatorContract`), one subclass per backend."""

from __future__ import annotations

import importlib.util
import os

import pytest

from cablegrad.errors import MissingFrameworkError
from cablegrad.plugin import registry
from cablegrad.testing import SimulatorContract

# The device the kit runs the built-ins on: the CPU here and in CI; a GPU machine sets
# CABLEGRAD_TEST_DEVICE=cuda:0 to run the same contract on CUDA.
TEST_DEVICE = os.environ.get("CABLEGRAD_TEST_DEVICE", "cpu")


class BuiltinSimulator(SimulatorContract):
    """The kit on the registered simulator `name`, on the CPU (skipped where the packages it
    needs are not installed)."""

    name: str
    needs: str = ""
    # On CUDA, forces are summed by atomics in whatever order threads arrive, so repeated runs
    # differ in float32's last bits (2.9e-6 relative seen for newton on an H100, 2026-12-21).
    repeat_rtol = 1e-6 if TEST_DEVICE == "cpu" else 1e-5

    @pytest.fixture
    def make_simulator(self):
        if self.needs and importlib.util.find_spec(self.needs) is None:
            pytest.skip(f"the {self.name!r} simulator needs {self.needs}")
        try:
            cls = registry.lookup("simulators", self.name)
        except MissingFrameworkError as err:
            pytest.skip(str(err))
        if TEST_DEVICE.split(":")[0] not in cls.devices:
            # A CPU-only backend (the static simulator) has no CUDA contract to hold.
            pytest.skip(f"the {self.name!r} simulator runs on {', '.join(cls.devices)} only")
        return lambda scene, **options: cls(scene, device=TEST_DEVICE, **options)

    def test_runs_on_the_cpu(self):
        assert "cpu" in registry.registered("simulators")[self.name].devices


class TestWarpSimulator(BuiltinSimulator):
    name = "warp"


class TestTorchSimulator(BuiltinSimulator):
    name = "torch"


class TestNewtonSimulator(BuiltinSimulator):
    # physics = "newton": its own damping model, so no agreement with the reference physics.
    name = "newton"
    needs = "newton"


def test_every_builtin_simulator_is_checked():
    checked = {cls.name for cls in BuiltinSimulator.__subclasses__()}
    builtin = {name for name, cls in registry.registered("simulators").items()
               if cls.__module__.startswith("cablegrad.")}
    assert builtin <= checked, f"built-in simulators without a conformance class: " \
                               f"{sorted(builtin - checked)}"


class TestStaticSimulator(BuiltinSimulator):
    # Equilibria, not rollouts: a loose tetrahedron has no resting pose, and damping acts on
    # velocities only, so the two mass-damping checks do not apply (tests/test_static_sim.py
    # checks that damping leaves the equilibrium alone).
    name = "static"
    test_mass_damping_matches_the_exact_damped_fall = None
    test_mass_damping_gradient_matches_finite_differences = None
