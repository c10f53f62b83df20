"""Benchmarks of the Warp FEM simulator on a trunk-like mesh (issue 3).

Run: ``python -m pytest benchmarks/bench_warp_sim.py --benchmark-only`` (add ``-s`` to see the
per-step numbers printed). The mesh is a structured 4 x 90 x 5-cube beam (2730 nodes, 10,800
tetrahedra, 20 x 360 x 25 mm, the size of a trunk) with four cables of 12 via points, dt = 5e-5 s.

Targets (issue 3): on a 2-core CPU forward <= 1.0 ms per step, forward + backward (with
recomputation) <= 3x forward, peak memory of a 40,000-step gradient <= 1.5 GB; on an H100
forward <= 20 us per step. Kernel compilation is kept out of the timings (warm-up rollouts first).
Timings are per step: a whole rollout's time over its number of steps.

Batches (issue 16): ``test_batched_*`` time :meth:`forward_batch` and forward + :meth:`vjp_batch`
on the paper's short trunk (``benchmarks._common.trunk_scene``: 2716 nodes, 10,368 tetrahedra, three
cables) for B = 1 and 8 members on CPU and B = 1, 8 and 64 on CUDA (skipped without a CUDA device);
each reports the whole batch's time per step and its ratio to B = 1 measured in the same session,
which is where "B = 8 costs <= 4x B = 1 per step on CPU" is read off:

    python -m pytest benchmarks/bench_warp_sim.py --benchmark-only -k batched -s

Peak memory is measured in a fresh subprocess that runs one 40,000-step forward + vjp: on CPU the
process's peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, which sees Warp's
host allocations, unlike tracemalloc); on CUDA Warp's memory-pool high-water mark
(``wp.get_mempool_used_mem_high``) as well.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

wp = pytest.importorskip("warp")

STEPS = 400                      # steps per timed rollout
GRADIENT_STEPS = 40_000
DEVICES = ["cpu", pytest.param("cuda:0", marks=pytest.mark.skipif(
    not wp.is_cuda_available(), reason="no CUDA device"))]


def trunk_scene(steps: int, dt: float = 5e-5):
    """The benchmark scene: a 2730-node / 10,800-tet beam fixed at y = 0, four cables."""
    from cablegrad.scene.cables import Cable
    from cablegrad.scene.generators import box_tet_mesh
    from cablegrad.scene.model import FixedRegion, Scene, SimulationSettings

    sx, sy, sz = 0.02, 0.36, 0.025
    mesh = box_tet_mesh([-sx / 2, -sy, -sz / 2], [sx / 2, 0.0, sz / 2], (4, 90, 5))
    ys = np.linspace(-0.01, -0.97 * sy, 12)
    sides = [(1, 0.1), (-1, 0.1), (0.1, 1), (0.1, -1)]
    cables = [Cable(f"cable{i}", np.stack([np.full(12, 0.3 * sx * a), ys,
                                           np.full(12, 0.3 * sz * b + 1e-5)], 1))
              for i, (a, b) in enumerate(sides)]
    fixed = FixedRegion(box_min=np.array([-1.0, -1e-6, -1.0]), box_max=np.array([1.0, 1.0, 1.0]))
    return Scene(robot=mesh, fixed=fixed, cables=cables,
                 simulation=SimulationSettings(dt, steps * dt, np.array([steps * dt])))


P = np.array([1.0, 0.0, 0.5, 0.0])


def _sim(device, steps=STEPS):
    import cablegrad as cg

    scene = trunk_scene(steps)
    sim = cg.simulator("warp", scene, device=device)
    _, residuals = sim.forward(P)                   # compile, capture graphs, record tapes
    sim.vjp(residuals, np.ones((1, scene.robot.num_nodes, 3), np.float32))
    return scene, sim


def _sync(device):
    if device.startswith("cuda"):
        wp.synchronize_device(device)


@pytest.mark.parametrize("device", DEVICES)
def test_forward_time_per_step(benchmark, device):
    scene, sim = _sim(device)

    def run():
        sim.forward(P)
        _sync(device)

    benchmark.pedantic(run, rounds=5, warmup_rounds=1)
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    per_step = benchmark.stats.stats.median / STEPS
    benchmark.extra_info.update(ms_per_step=per_step * 1e3, nodes=scene.robot.num_nodes,
                                tets=scene.robot.num_tets, steps=STEPS)
    print(f"\n[{device}] forward: {per_step * 1e6:.1f} us/step (median of 5 rollouts of "
          f"{STEPS} steps)")


@pytest.mark.parametrize("device", DEVICES)
def test_forward_backward_time_per_step(benchmark, device):
    scene, sim = _sim(device)
    dX = np.ones((1, scene.robot.num_nodes, 3), np.float32)

    def forward():
        sim.forward(P)
        _sync(device)

    def run():
        _, residuals = sim.forward(P)
        sim.vjp(residuals, dX)
        _sync(device)

    import time

    forward()
    t0 = time.perf_counter()
    for _ in range(3):
        forward()
    forward_time = (time.perf_counter() - t0) / 3
    benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    per_step = benchmark.stats.stats.median / STEPS
    ratio = benchmark.stats.stats.median / forward_time
    benchmark.extra_info.update(ms_per_step=per_step * 1e3, ratio_to_forward=ratio,
                                forward_ms_per_step=forward_time / STEPS * 1e3)
    print(f"\n[{device}] forward + backward: {per_step * 1e6:.1f} us/step, {ratio:.2f}x the "
          f"forward ({forward_time / STEPS * 1e6:.1f} us/step measured alongside)")


BATCH_STEPS = {"cpu": 100, "cuda:0": 2000}      # steps per timed batched rollout
_CUDA = pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
BATCHES = [("cpu", 1), ("cpu", 8)] + [pytest.param("cuda:0", B, marks=_CUDA) for B in (1, 8, 64)]
_BATCH_ONE: dict = {}          # (measurement, device) -> B = 1's seconds per step


def _batched_sim(device, B):
    """A warm simulator of the paper's short trunk and its batch: the first forward_batch and
    vjp_batch of this B compile the kernels, capture the graphs and record the tapes."""
    import cablegrad as cg

    from ._common import PULL
    from ._common import trunk_scene as paper_trunk

    steps = BATCH_STEPS[device]
    sim = cg.simulator("warp", paper_trunk(steps), device=device)
    # Members differ (timing does not depend on p, but a batch of copies would hide a member
    # mix-up from anyone reading the outputs).
    P = PULL[None] * np.linspace(0.5, 1.5, B)[:, None]
    X, residuals = sim.forward_batch(P)
    dX = wp.ones(X.shape, dtype=X.dtype, device=X.device)
    sim.vjp_batch(residuals, dX)
    _sync(device)
    return sim, P, dX, steps


def _record_batch(benchmark, what, device, B, steps):
    if benchmark.stats is None:   # --benchmark-disable: the code ran once, untimed
        return
    per_step = benchmark.stats.stats.median / steps
    if B == 1:
        _BATCH_ONE[what, device] = per_step
    info = {"measurement": what, "device": device, "batch": B, "steps_per_round": steps,
            "median_s_per_step": per_step, "median_s_per_member_step": per_step / B,
            "min_s_per_step": benchmark.stats.stats.min / steps}
    ratio = ""
    if (what, device) in _BATCH_ONE:
        info["ratio_to_batch_of_one"] = per_step / _BATCH_ONE[what, device]
        ratio = f", {info['ratio_to_batch_of_one']:.2f}x B = 1"
    benchmark.extra_info.update(info)
    print(f"\n[{device}] B = {B} {what}: {per_step * 1e6:.0f} us/step for the batch "
          f"({per_step / B * 1e6:.1f} us per member-step{ratio}; median of "
          f"{len(benchmark.stats.stats.data)} rollouts of {steps} steps)")


@pytest.mark.parametrize("device, B", BATCHES)
def test_batched_forward_time_per_step(benchmark, device, B):
    sim, P, _, steps = _batched_sim(device, B)

    def run():
        sim.forward_batch(P)
        _sync(device)

    benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    _record_batch(benchmark, "forward", device, B, steps)


@pytest.mark.parametrize("device, B", BATCHES)
def test_batched_forward_backward_time_per_step(benchmark, device, B):
    sim, P, dX, steps = _batched_sim(device, B)

    def run():
        _, residuals = sim.forward_batch(P)
        sim.vjp_batch(residuals, dX)
        _sync(device)

    benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    _record_batch(benchmark, "forward+backward", device, B, steps)


_CHILD = r"""
import json, resource, sys, time
import numpy as np
sys.path.insert(0, {bench_dir!r})
import bench_warp_sim as b
import cablegrad as cg
import warp as wp
device = {device!r}
scene = b.trunk_scene({steps})
sim = cg.simulator("warp", scene, device=device)
t0 = time.perf_counter()
X, residuals = sim.forward(b.P)
t1 = time.perf_counter()
dp = sim.vjp(residuals, np.ones((1, scene.robot.num_nodes, 3), np.float32))
wp.synchronize()
t2 = time.perf_counter()
out = dict(rss_peak_bytes=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
           buffers_bytes=sim._engine.memory_bytes(), checkpoint_every=sim.checkpoint_every,
           forward_s=t1 - t0, backward_s=t2 - t1, dp=dp.numpy().tolist())
if device.startswith("cuda"):
    out["device_pool_high_bytes"] = wp.get_mempool_used_mem_high(device)
print("RESULT" + json.dumps(out))
"""


@pytest.mark.parametrize("device", DEVICES)
def test_peak_memory_of_40000_step_gradient(benchmark, device):
    code = _CHILD.format(bench_dir=os.path.dirname(os.path.abspath(__file__)), device=device,
                         steps=GRADIENT_STEPS)

    def run():
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              check=True)
        line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
        return json.loads(line[len("RESULT"):])

    result = benchmark.pedantic(run, rounds=1, iterations=1)
    benchmark.extra_info.update({k: v for k, v in result.items() if k != "dp"})
    peak = result["rss_peak_bytes"]
    print(f"\n[{device}] 40,000-step gradient: peak RSS {peak / 2**20:.0f} MiB "
          f"(rollout buffers {result['buffers_bytes'] / 2**20:.1f} MiB, segments of "
          f"{result['checkpoint_every']} steps), forward {result['forward_s']:.1f} s, "
          f"backward {result['backward_s']:.1f} s"
          + (f", device pool high-water {result['device_pool_high_bytes'] / 2**20:.0f} MiB"
             if "device_pool_high_bytes" in result else ""))
    assert np.all(np.isfinite(result["dp"]))
    assert peak <= 1.5e9
