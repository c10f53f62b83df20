"""A correct simulator double that mutation tests of the SimulatorContract break on purpose
(tests/conformance/test_mutants.py): the built-in PyTorch simulator behind a numpy interface."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.settings import option


@dataclass(frozen=True)
class DoubleOptions:
    dtype: str = option("float64", kind="str", choices=("float32", "float64"),
                        doc="floating-point type of the rollout")


class NumpySimulator(cg.Simulator):
    """The PyTorch simulator's rollout and VJP, handed over as numpy arrays."""

    framework = "numpy"
    devices = ("cpu",)
    Options = DoubleOptions

    def __init__(self, scene, *, device="cpu", **options):
        super().__init__(scene, device=device, **options)
        from cablegrad.backends.torch_fem import TorchSimulator

        self._torch = TorchSimulator(scene, device="cpu", dtype=self.options.dtype)

    def forward(self, p):
        p = self.check_pull_ratios(p)
        X, residuals = self._torch.forward(p)
        X = to_numpy(X).copy()
        return X, residuals

    def vjp(self, residuals, dX):
        import torch

        dp = self._torch.vjp(residuals, torch.as_tensor(np.asarray(dX)))
        return to_numpy(dp).copy()
