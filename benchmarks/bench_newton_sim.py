"""Newton's SolverSemiImplicit (the ``newton`` plugin) per simulation step: the anchor every
other simulator's step time is compared to.

Mesh: ``cablegrad.scene.generators.box_tet_mesh`` with 4 x 112 x 4 cubes, 2825 nodes and 10,752
tetrahedra (the size of the experiments' robot), two cables, gravity on, dt = 5e-5 s. Kernel
compilation, model building and CUDA-graph capture happen in a warm-up rollout before timing.
Each round is one rollout of ``STEPS[device]`` steps; ``extra_info`` holds the time per step.

    python -m pytest benchmarks/bench_newton_sim.py --benchmark-only
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.testing import beam_scene

pytest.importorskip("newton")
wp = pytest.importorskip("warp")

CELLS, SIZE, DT = (4, 112, 4), (0.016, 0.448, 0.016), 5e-5
STEPS = {"cpu": 50, "cuda:0": 2000}
DEVICES = ["cpu", pytest.param("cuda:0", marks=pytest.mark.skipif(
    not wp.is_cuda_available(), reason="no CUDA device"))]


def _simulator(device):
    steps = STEPS[device]
    scene = beam_scene(cells=CELLS, size=SIZE, dt=DT, steps=steps, frames=1)
    # One segment per rollout: forward stores one checkpoint, backward records one tape.
    sim = cg.simulator("newton", scene, device=device, checkpoint_every=steps)
    p = np.array([1.0, 0.5])
    X, residuals = sim.forward(p)           # warm-up: compiles kernels, captures the graph
    dX = np.ones(X.shape, dtype=np.float32)
    sim.vjp(residuals, dX)
    return sim, scene, p, dX, steps


def _record(benchmark, scene, steps, device):
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    benchmark.extra_info.update({
        "device": device, "nodes": scene.robot.num_nodes, "tets": scene.robot.num_tets,
        "dt": DT, "steps_per_round": steps,
        "mean_s_per_step": benchmark.stats.stats.mean / steps,
        "min_s_per_step": benchmark.stats.stats.min / steps,
    })


@pytest.mark.parametrize("device", DEVICES)
def test_newton_forward_step(benchmark, device):
    sim, scene, p, _, steps = _simulator(device)
    # forward reads the stability guard back to the host, so it returns after the GPU is done.
    benchmark.pedantic(sim.simulate, args=(p,), rounds=5, iterations=1)
    _record(benchmark, scene, steps, device)


@pytest.mark.parametrize("device", DEVICES)
def test_newton_forward_backward_step(benchmark, device):
    sim, scene, p, dX, steps = _simulator(device)

    def forward_backward():
        _, residuals = sim.forward(p)
        return sim.vjp(residuals, dX).numpy()

    benchmark.pedantic(forward_backward, rounds=3, iterations=1)
    _record(benchmark, scene, steps, device)
