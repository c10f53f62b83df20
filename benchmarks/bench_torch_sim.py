"""Benchmarks of the PyTorch FEM simulator on a trunk-like mesh (2825 nodes, 10,752 tetrahedra).

Run: ``python -m pytest benchmarks/bench_torch_sim.py --benchmark-only``. Each benchmark times a
rollout of ``STEPS`` steps; ``extra_info["ms_per_step"]`` holds the per-step time (mean over
rounds divided by the steps). Targets on two CPU cores: forward <= 3 ms per step, backward
(the vjp: recomputing every checkpointed segment under a tape, then back-propagating) <= 9 ms
per step.
"""

from __future__ import annotations

import resource

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.scene.cables import Cable
from cablegrad.scene.generators import box_tet_mesh
from cablegrad.scene.model import FixedRegion, Material, Scene, SimulationSettings

torch = pytest.importorskip("torch")

STEPS = 40
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def trunk_scene(steps: int = STEPS, dt: float = 5e-5) -> Scene:
    """A 28 cm x 1.6 cm x 1.6 cm trunk of 4 x 112 x 4 cubes (six tetrahedra each), clamped at
    the top, with two cables on opposite sides."""
    sx, sy, sz = 0.016, 0.28, 0.016
    mesh = box_tet_mesh([-sx / 2, -sy, -sz / 2], [sx / 2, 0.0, sz / 2], (4, 112, 4))
    ys = np.linspace(-0.01, -0.27, 8)
    cables = [Cable(f"cable{i}", np.stack([np.full(8, s * 0.005), ys, np.full(8, 1e-4 * (i + 1))],
                                          1)) for i, s in enumerate((1.0, -1.0))]
    fixed = FixedRegion(np.array([-1.0, -0.004, -1.0]), np.array([1.0, 1.0, 1.0]))
    sim = SimulationSettings(dt, steps * dt, np.array([steps * dt]))
    return Scene(robot=mesh, material=Material(), fixed=fixed, cables=cables, objects=[],
                 simulation=sim, name="trunk-bench")


@pytest.fixture(scope="module")
def scene():
    s = trunk_scene()
    assert (s.robot.num_nodes, s.robot.num_tets) == (2825, 10752)
    return s


@pytest.fixture(params=[1, 2], ids=["1thread", "2threads"])
def threads(request):
    """CPU threads for PyTorch's intra-op pool (under contention one thread is often faster)."""
    old = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(old)


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("device", DEVICES)
def test_forward_per_step(benchmark, scene, device, compile, threads):
    sim = cg.simulator("torch", scene, device=device, compile=compile)
    p = np.array([0.05, 0.02])
    sim.forward(p)  # warm-up (and compilation)

    def run():
        sim.forward(p)
        _sync(device)

    benchmark.pedantic(run, rounds=5, iterations=1)
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    benchmark.extra_info["ms_per_step"] = benchmark.stats.stats.mean / STEPS * 1e3
    benchmark.extra_info["threads"] = torch.get_num_threads()


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("device", DEVICES)
def test_backward_per_step(benchmark, scene, device, compile, threads):
    sim = cg.simulator("torch", scene, device=device, compile=compile)
    p = np.array([0.05, 0.02])
    X, residuals = sim.forward(p)
    dX = torch.ones_like(X)
    sim.vjp(residuals, dX)  # warm-up (and compilation)

    def run():
        sim.vjp(residuals, dX)
        _sync(device)

    benchmark.pedantic(run, rounds=5, iterations=1)
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    benchmark.extra_info["ms_per_step"] = benchmark.stats.stats.mean / STEPS * 1e3
    benchmark.extra_info["threads"] = torch.get_num_threads()


@pytest.mark.parametrize("device", DEVICES)
def test_peak_memory_of_long_gradient(benchmark, device):
    """Peak memory of a gradient with the checkpoint segment a 40,000-step rollout uses by
    default. On CUDA the full 40,000 steps run; on CPU 2,000 steps (40,000 would take minutes),
    whose peak lacks only the boundary states of the other 38,000 steps (68 kB each per segment,
    listed as extra_info["missing_boundary_mb"])."""
    from cablegrad.backends._torch_fem_impl import default_checkpoint_steps

    steps = 40_000 if device.startswith("cuda") else 2_000
    scene = trunk_scene(steps=steps)
    L = default_checkpoint_steps(40_000, scene.robot.num_nodes, scene.robot.num_tets)
    sim = cg.simulator("torch", scene, device=device, checkpoint_every=L)
    p = np.array([0.05, 0.02])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def run():
        X, residuals = sim.forward(p)
        sim.vjp(residuals, torch.ones_like(X))
        _sync(device)

    benchmark.pedantic(run, rounds=1, iterations=1)
    if device.startswith("cuda"):
        peak_mb = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before
    benchmark.extra_info["steps"] = steps
    benchmark.extra_info["checkpoint_every"] = L
    benchmark.extra_info["missing_boundary_mb"] = (40_000 - steps) / L * 6 * 2825 * 4 / 2**20
    benchmark.extra_info["peak_mb"] = peak_mb
    if benchmark.stats is not None:   # None under --benchmark-disable (untimed)
        benchmark.extra_info["ms_per_step"] = benchmark.stats.stats.mean / steps * 1e3
    assert peak_mb < 1536
