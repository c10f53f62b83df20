"""Benchmarks of the PyTorch FEM simulator on the paper's short trunk (2716 nodes, 10,368
tetrahedra, three cables; ``benchmarks/_common.py``).

Run: ``python -m pytest benchmarks/bench_torch_sim.py --benchmark-only``. Each benchmark times a
rollout of ``STEPS`` steps; ``extra_info["ms_per_step"]`` holds the per-step time (mean over
rounds divided by the steps). Targets on two CPU cores: forward <= 3 ms per step, forward and
backward <= 9 ms per step, and a batch of 8 at most 4 times a batch of 1 per step.

- ``test_forward_per_step`` / ``test_backward_per_step``: one rollout, ``forward`` and ``vjp``
  (the vjp recomputes every checkpointed segment under a tape, then back-propagates).
- ``test_batch_forward_per_step`` / ``test_batch_forward_backward_per_step``: ``forward_batch``
  and ``forward_batch`` + ``vjp_batch`` of B members advanced together (B = 1 and 8; on CUDA
  64 too); ``extra_info["ms_per_member_step"]`` divides by B as well.

Compiled variants (``compile=True``) compile in a warm-up call, timed as
``extra_info["compile_s"]`` (forward, and forward and backward: the backward's graphs compile
on first use).
"""

from __future__ import annotations

import resource
import time

import numpy as np
import pytest

import cablegrad as cg

from ._common import PULL, trunk_scene

torch = pytest.importorskip("torch")

STEPS = 40
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
DEVICES = ["cpu", pytest.param("cuda", marks=CUDA)]
BATCHES = [pytest.param(("cpu", 1), id="cpu-B1"), pytest.param(("cpu", 8), id="cpu-B8"),
           pytest.param(("cuda", 1), id="cuda-B1", marks=CUDA),
           pytest.param(("cuda", 8), id="cuda-B8", marks=CUDA),
           pytest.param(("cuda", 64), id="cuda-B64", marks=CUDA)]


@pytest.fixture(scope="module")
def scene():
    s = trunk_scene(STEPS)
    assert (s.robot.num_nodes, s.robot.num_tets) == (2716, 10368)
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


def _record(benchmark, steps: int, members: int = 1, **info):
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    benchmark.extra_info["ms_per_step"] = benchmark.stats.stats.mean / steps * 1e3
    benchmark.extra_info["min_ms_per_step"] = benchmark.stats.stats.min / steps * 1e3
    if members > 1:
        benchmark.extra_info["ms_per_member_step"] = (benchmark.stats.stats.mean / steps
                                                      / members * 1e3)
    benchmark.extra_info["threads"] = torch.get_num_threads()
    benchmark.extra_info.update(info)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("device", DEVICES)
def test_forward_per_step(benchmark, scene, device, compile, threads):
    sim = cg.simulator("torch", scene, device=device, compile=compile)
    _, warm_s = _timed(lambda: sim.forward(PULL))  # warm-up (and compilation)

    def run():
        sim.forward(PULL)
        _sync(device)

    benchmark.pedantic(run, rounds=5, iterations=1)
    _record(benchmark, STEPS, compile_s=warm_s if compile else 0.0)


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("device", DEVICES)
def test_backward_per_step(benchmark, scene, device, compile, threads):
    sim = cg.simulator("torch", scene, device=device, compile=compile)
    X, residuals = sim.forward(PULL)
    dX = torch.ones_like(X)
    _, warm_s = _timed(lambda: sim.vjp(residuals, dX))  # warm-up (and compilation)

    def run():
        sim.vjp(residuals, dX)
        _sync(device)

    benchmark.pedantic(run, rounds=5, iterations=1)
    _record(benchmark, STEPS, compile_s=warm_s if compile else 0.0)


def _batch(B: int) -> np.ndarray:
    """B members of different pull ratios (the same cost as equal ones; these are realistic)."""
    return PULL[None] * np.linspace(0.5, 1.5, B)[:, None]


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("case", BATCHES)
def test_batch_forward_per_step(benchmark, scene, case, compile, threads):
    device, B = case
    sim = cg.simulator("torch", scene, device=device, compile=compile)
    P = _batch(B)
    _, warm_s = _timed(lambda: sim.forward_batch(P))  # warm-up (and compilation)

    def run():
        sim.forward_batch(P)
        _sync(device)

    benchmark.pedantic(run, rounds=5, iterations=1)
    _record(benchmark, STEPS, B, B=B, compile_s=warm_s if compile else 0.0)


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
@pytest.mark.parametrize("case", BATCHES)
def test_batch_forward_backward_per_step(benchmark, scene, case, compile, threads):
    device, B = case
    sim = cg.simulator("torch", scene, device=device, compile=compile)
    P = _batch(B)
    dX = torch.ones((B, 1, scene.robot.num_nodes, 3), dtype=sim.dtype, device=sim.device)

    def run():
        _, residuals = sim.forward_batch(P)
        sim.vjp_batch(residuals, dX)
        _sync(device)

    _, warm_s = _timed(run)  # warm-up (and compilation of both passes)
    benchmark.pedantic(run, rounds=3, iterations=1)
    _record(benchmark, STEPS, B, B=B, compile_s=warm_s if compile else 0.0)


@pytest.mark.parametrize("device", DEVICES)
def test_peak_memory_of_long_gradient(benchmark, device):
    """Peak memory of a gradient with the checkpoint segment a 40,000-step rollout uses by
    default. On CUDA the full 40,000 steps run; on CPU 2,000 steps (40,000 would take minutes),
    whose peak lacks only the boundary states of the other 38,000 steps (6 N values each per
    segment, listed as extra_info["missing_boundary_mb"])."""
    from cablegrad.backends._torch_fem_impl import default_checkpoint_steps

    steps = 40_000 if device.startswith("cuda") else 2_000
    scene = trunk_scene(steps)
    N = scene.robot.num_nodes
    L = default_checkpoint_steps(40_000, N, scene.robot.num_tets)
    sim = cg.simulator("torch", scene, device=device, checkpoint_every=L)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def run():
        X, residuals = sim.forward(PULL)
        sim.vjp(residuals, torch.ones_like(X))
        _sync(device)

    benchmark.pedantic(run, rounds=1, iterations=1)
    if device.startswith("cuda"):
        peak_mb = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before
    benchmark.extra_info["steps"] = steps
    benchmark.extra_info["checkpoint_every"] = L
    benchmark.extra_info["missing_boundary_mb"] = (40_000 - steps) / L * 6 * N * 4 / 2**20
    benchmark.extra_info["peak_mb"] = peak_mb
    if benchmark.stats is not None:   # None under --benchmark-disable (untimed)
        benchmark.extra_info["ms_per_step"] = benchmark.stats.stats.mean / steps * 1e3
    assert peak_mb < 1536
