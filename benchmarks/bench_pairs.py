"""One whole optimisation iteration (simulate, render, objective, backward) for every installed
simulator x renderer pair, on the quick and the full Reach scenes, with peak memory.

The quick scene runs everywhere; the full one (2 s at dt 5e-5 s: 40,000 steps, six views per
frame) only on CUDA, or on CPU with ``CABLEGRAD_BENCH_FULL=1`` (minutes per pair). Each pair is
warmed up by one iteration (compilation, graph capture), then timed. ``extra_info`` holds the
per-stage split of the timed iteration, and peak memory: on CPU the peak resident set of a fresh
process running one iteration (``ru_maxrss``), on CUDA PyTorch's and Warp's allocator
high-water marks in that process.

    python -m pytest benchmarks/bench_pairs.py --benchmark-only --benchmark-json=pairs.json
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.plugin import registry

from ._common import DEVICES, available

SCENES = [("reach", "quick"), pytest.param(("reach", None), id="reach-full")]
PAIRS = [(s, r) for s, r in itertools.product(available("simulators"), available("renderers"))
         if getattr(registry.lookup("simulators", s), "physics", "cablegrad") == "cablegrad"]

_MEMORY = r"""
import json, resource, sys
import numpy as np
import cablegrad as cg
name, variant, sim, ren, device = sys.argv[1:]
scene = cg.load_scene(name, variant=None if variant == "full" else variant)
pipe = cg.Pipeline(scene, simulator=sim, renderer=ren, device=device)
pipe.value_and_grad(np.full(scene.num_cables, 0.1))
out = {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
if device.startswith("cuda"):
    try:
        import torch
        out["torch_cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    except ImportError:
        pass
    try:
        import warp as wp
        out["warp_cuda_peak_mb"] = wp.get_mempool_used_mem_high(device) / 2**20
    except (ImportError, AttributeError):
        pass
print(json.dumps(out))
"""


def _scene(name, variant):
    if name not in cg.shipped_scenes():
        pytest.skip(f"scene {name!r} is not shipped yet")
    return cg.load_scene(name, variant=variant)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("scene_variant", SCENES, ids=lambda sv: "-".join(str(x) for x in sv))
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_iteration(benchmark, pair, scene_variant, device):
    name, variant = scene_variant
    if variant is None and device == "cpu" and not os.environ.get("CABLEGRAD_BENCH_FULL"):
        pytest.skip("the full scene on CPU takes minutes per pair; set CABLEGRAD_BENCH_FULL=1")
    scene = _scene(name, variant)
    pipe = cg.Pipeline(scene, simulator=pair[0], renderer=pair[1], device=device)
    p = np.full(scene.num_cables, 0.1)
    pipe.value_and_grad(p)                                    # warm-up
    # One round where an iteration takes minutes (the full scene; the eager PyTorch simulator's
    # 8000 steps on CPU), three otherwise.
    slow = variant is None or (pair[0] == "torch" and device == "cpu")
    evaluations = []
    benchmark.pedantic(lambda: evaluations.append(pipe.evaluate(p)), rounds=1 if slow else 3,
                       iterations=1)
    memory = subprocess.run([sys.executable, "-c", _MEMORY, name, variant or "full", *pair,
                             device], capture_output=True, text=True, check=True)
    benchmark.extra_info.update({
        "simulator": pair[0], "renderer": pair[1], "scene": name, "variant": variant or "full",
        "device": device, "steps": scene.simulation.num_steps,
        "frames": len(scene.simulation.frame_times), "path": "fused" if pipe.fused else "generic",
        "timings": evaluations[-1].timings, **json.loads(memory.stdout.strip().splitlines()[-1])})
