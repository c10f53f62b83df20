"""Conformance: the built-in renderers held to the Renderer contract by the kit plugin authors
use (:class:`cablegrad.testing.RendererContract`), one subclass per backend."""

from __future__ import annotations

import os

import pytest

from cablegrad.errors import MissingFrameworkError
from cablegrad.plugin import registry
from cablegrad.testing import RendererContract

# The device the kit runs the built-ins on: the CPU here and in CI; a GPU machine sets
# CABLEGRAD_TEST_DEVICE=cuda:0 to run the same contract on CUDA.
TEST_DEVICE = os.environ.get("CABLEGRAD_TEST_DEVICE", "cpu")


class BuiltinRenderer(RendererContract):
    """The kit on the registered renderer `name`, on the CPU (skipped where its framework is
    not installed)."""

    name: str
    float64_options = {"dtype": "float64"}

    @pytest.fixture
    def make_renderer(self):
        try:
            cls = registry.lookup("renderers", self.name)
        except MissingFrameworkError as err:
            pytest.skip(str(err))
        if TEST_DEVICE.split(":")[0] not in cls.devices:
            pytest.skip(f"the {self.name!r} renderer runs on {', '.join(cls.devices)} only")
        return lambda **options: cls(device=TEST_DEVICE, **options)

    def test_runs_on_the_cpu(self):
        assert "cpu" in registry.registered("renderers")[self.name].devices


class TestTorchRenderer(BuiltinRenderer):
    name = "torch"


class TestJaxRenderer(BuiltinRenderer):
    name = "jax"

    def float64(self):
        # JAX computes in float64 only inside its 64-bit mode.
        import jax

        return jax.enable_x64(True)


def test_every_builtin_renderer_is_checked():
    checked = {cls.name for cls in BuiltinRenderer.__subclasses__()}
    builtin = {name for name, cls in registry.registered("renderers").items()
               if cls.__module__.startswith("cablegrad.")}
    assert builtin <= checked, f"built-in renderers without a conformance class: " \
                               f"{sorted(builtin - checked)}"
