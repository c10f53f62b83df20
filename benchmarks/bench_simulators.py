"""Every installed simulator, per step, on one mesh and time step, relative to Newton.

The mesh is the paper's short trunk (2716 nodes, 10,368 tetrahedra), dt 5e-5 s, three cables,
gravity on. Newton's SolverSemiImplicit (the ``newton`` plugin) runs first; every other row's
``extra_info["relative_to_newton"]`` is its mean time per step over Newton's, measured in the same
session on the same device. Kernel compilation and graph capture happen in a warm-up rollout.

    python -m pytest benchmarks/bench_simulators.py --benchmark-only --benchmark-json=sim.json
    python benchmarks/report.py sim.json
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import synchronize, to_numpy

from ._common import DEVICES, PULL, available, trunk_scene

STEPS = {"cpu": 200, "cuda:0": 4000}
NEWTON: dict[tuple[str, str], float] = {}   # (measurement, device) -> Newton's s per step


def _warm(name, device):
    steps = STEPS[device]
    scene = trunk_scene(steps)
    sim = cg.simulator(name, scene, device=device)
    X, residuals = sim.forward(PULL)
    dX = np.ones(to_numpy(X).shape, np.float32)
    sim.vjp(residuals, dX)
    return sim, dX, steps


def _record(benchmark, name, device, what, steps):
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    per_step = benchmark.stats.stats.mean / steps
    benchmark.extra_info.update({"simulator": name, "device": device, "measurement": what,
                                 "steps_per_round": steps, "mean_s_per_step": per_step,
                                 "min_s_per_step": benchmark.stats.stats.min / steps})
    if name == "newton":
        NEWTON[what, device] = per_step
    elif (what, device) in NEWTON:
        benchmark.extra_info["relative_to_newton"] = per_step / NEWTON[what, device]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", available("simulators"))
def test_forward(benchmark, name, device):
    sim, _, steps = _warm(name, device)

    def forward():
        X = sim.simulate(PULL)
        synchronize(X)

    benchmark.pedantic(forward, rounds=5, iterations=1)
    _record(benchmark, name, device, "forward", steps)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", available("simulators"))
def test_forward_backward(benchmark, name, device):
    sim, dX, steps = _warm(name, device)

    def forward_backward():
        _, residuals = sim.forward(PULL)
        to_numpy(sim.vjp(residuals, dX))

    benchmark.pedantic(forward_backward, rounds=3, iterations=1)
    _record(benchmark, name, device, "forward+backward", steps)
