"""One whole batched optimisation iteration (simulate, render, objective, backward) of B members,
:meth:`cablegrad.Pipeline.evaluate_batch`, against B = 1 in the same session.

On CUDA: the full Reach scene (the paper's short trunk, 40,000 steps of 5e-5 s, six 256 x 256
views on each of three loss frames, ``keyframes = 9`` pull ratios) for B = 1, 8 and 64 with the
``warp`` simulator and ``jax`` renderer (the faster renderer on an H100 when this was written);
the targets are B = 1 <= 1.0 s, B = 64 <= 4 s (16x the throughput of B = 1) and a B = 64
gradient in <= 8 GB of GPU memory. On CPU: the quick Reach scene (8000 steps), B = 1 and 8.
``extra_info`` holds the batch's seconds, seconds per member, the ratio to B = 1, the stage
split and, on CUDA, PyTorch's and Warp's allocator high-water marks (reset before the timed
iteration).

    python -m pytest benchmarks/bench_batched_iteration.py --benchmark-only \
        --benchmark-json=batched.json
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg

from ._common import cuda_available

_CUDA = pytest.mark.skipif(not cuda_available(), reason="no CUDA device")
CASES = [("cpu", "quick", 1), ("cpu", "quick", 8)] + [
    pytest.param("cuda:0", None, B, marks=_CUDA) for B in (1, 8, 64)]
PAIR = ("warp", "jax")
_ONE: dict = {}      # (device, variant) -> B = 1's seconds per iteration


def _peaks(device: str) -> dict:
    out = {}
    if not device.startswith("cuda"):
        return out
    import torch
    import warp as wp

    out["torch_cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    try:
        out["warp_cuda_peak_mb"] = wp.get_mempool_used_mem_high(device) / 2**20
    except AttributeError:  # older Warp
        pass
    return out


def _reset_peaks(device: str) -> None:
    if not device.startswith("cuda"):
        return
    import torch
    import warp as wp

    torch.cuda.reset_peak_memory_stats()
    try:
        wp.reset_mempool_used_mem_high(device)
    except AttributeError:
        pass


@pytest.mark.parametrize("device, variant, B", CASES)
def test_batched_iteration(benchmark, device, variant, B, monkeypatch):
    pytest.importorskip("warp")
    pytest.importorskip("torch")
    if device.startswith("cuda"):
        # The memory estimate (cablegrad.scene.sizes) is PyTorch-tape-minded, about 0.6 GB per
        # full-Reach member, so B = 64 is over the default 16 GB budget; the Warp rollout needs
        # far less, and measuring how much is this benchmark's point.
        monkeypatch.setenv("CABLEGRAD_MEMORY_BUDGET_GB", "80")
    scene = cg.load_scene("reach", variant=variant)
    pipe = cg.Pipeline(scene, simulator=PAIR[0], renderer=PAIR[1], device=device)
    K, C = scene.optimizer.keyframes, scene.num_cables
    shape = (K, C) if K > 1 else (C,)
    rng = np.random.default_rng(0)
    P = rng.uniform(0.0, 0.3, (B,) + shape)
    pipe.evaluate_batch(P)                          # warm-up: compilation, graph capture
    _reset_peaks(device)
    evaluations = []
    benchmark.pedantic(lambda: evaluations.append(pipe.evaluate_batch(P)), rounds=1,
                       iterations=1, warmup_rounds=0)
    ev = evaluations[-1]
    assert ev.grads.shape == P.shape and np.all(np.isfinite(ev.grads))
    seconds = benchmark.stats.stats.mean
    if B == 1:
        _ONE[(device, variant)] = seconds
    one = _ONE.get((device, variant))
    benchmark.extra_info.update(
        scene=f"reach-{variant or 'full'}", pair="-".join(PAIR), batch=B,
        steps=scene.simulation.num_steps, seconds=seconds, seconds_per_member=seconds / B,
        stages={k: float(v) for k, v in ev.timings.items()}, **_peaks(device))
    if one is not None:
        benchmark.extra_info["ratio_to_batch_of_one"] = seconds / one
        benchmark.extra_info["throughput_vs_batch_of_one"] = B * one / seconds
