"""Benchmarks of the jax depth rasterizer, on the scene of the torch rasterizer's benchmark.

Six interior 256 x 256 views of a 5120-triangle icosphere seen from its centre (every pixel
covered), forward and forward + vjp; then the scaling of forward + vjp from 64 to 1024 pixels per
side. Target (issue 6): within 2x of the torch rasterizer after compilation (whose own target is
CPU <= 50 ms forward + vjp at 256). Each benchmark compiles first, outside the timed rounds, and
records that first call (compilation included) in ``extra_info["first_call_s"]`` and the time
spent tracing, lowering and compiling in ``extra_info["compile_s"]`` (``--benchmark-json``
shows them). Compiled programs are shared by every renderer in a process, so a test counts only
what it compiled first: forward + vjp from cold is the 64 and 128 scaling cases. When the torch
renderer is registered, the ``side-by-side`` group times both on the same scene in one process
(PyTorch's spinning worker threads slow down whatever runs next on a busy machine: compare with
the separate runs too).

```
python -m pytest benchmarks/bench_jax_raster.py --benchmark-only
```
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.plugin.registry import framework_available, registered
from cablegrad.testing import sphere_mesh

jax = pytest.importorskip("jax")


def _has_gpu() -> bool:
    try:
        return len(jax.devices("gpu")) > 0
    except RuntimeError:
        return False


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not _has_gpu(),
                                                                reason="JAX sees no GPU"))]


def _setup(device, resolution):
    v, f = sphere_mesh(0.05, subdivisions=4)  # 5120 triangles
    cams = cg.cube_rig(np.zeros(3), resolution=resolution)
    ren = cg.renderer("jax", device=device)
    target = jax.devices("cpu" if device == "cpu" else "gpu")[0]
    verts = jax.device_put(np.asarray(v[None], np.float32), target)
    faces = jax.device_put(np.asarray(f, np.int32), target)
    d_depth = jax.device_put(np.ones((1, 6, resolution, resolution), np.float32), target)
    return ren, verts, faces, cams, d_depth


def _compile_stats(benchmark, run):
    """Run once (compiling), record the first call and the compile time, return the result."""
    from jax import monitoring

    compile_s = []

    def listener(event, duration, **_):
        if event.startswith("/jax/core/compile/"):  # tracing, lowering and XLA compilation
            compile_s.append(duration)

    monitoring.register_event_duration_secs_listener(listener)
    try:
        t = time.perf_counter()
        out = run()
        first = time.perf_counter() - t
    finally:
        monitoring.unregister_event_duration_listener(listener)
    benchmark.extra_info["first_call_s"] = round(first, 3)
    benchmark.extra_info["compile_s"] = round(float(sum(compile_s)), 3)
    return out


@pytest.mark.parametrize("device", DEVICES)
def test_forward_256(benchmark, device):
    ren, verts, faces, cams, _ = _setup(device, 256)

    def run():
        depth, mask = ren.render(verts, faces, cams)
        depth.block_until_ready()
        return depth, mask

    _compile_stats(benchmark, run)
    depth, mask = benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    assert bool(mask.all())


@pytest.mark.parametrize("device", DEVICES)
def test_forward_vjp_256(benchmark, device):
    ren, verts, faces, cams, d_depth = _setup(device, 256)

    def run():
        _, residuals = ren.forward(verts, faces, cams)
        g = ren.vjp(residuals, d_depth)
        g.block_until_ready()
        return g

    _compile_stats(benchmark, run)
    g = benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    assert g.shape == verts.shape


@pytest.mark.parametrize("resolution", [64, 128, 256, 512, 1024])
@pytest.mark.parametrize("device", DEVICES)
def test_forward_vjp_scaling(benchmark, device, resolution):
    ren, verts, faces, cams, d_depth = _setup(device, resolution)
    benchmark.group = f"scaling-{device}"

    def run():
        _, residuals = ren.forward(verts, faces, cams)
        g = ren.vjp(residuals, d_depth)
        g.block_until_ready()
        return g

    _compile_stats(benchmark, run)
    rounds = 10 if resolution <= 256 or device != "cpu" else 3
    benchmark.pedantic(run, rounds=rounds, warmup_rounds=1)


def _torch_available() -> bool:
    cls = registered("renderers").get("torch")
    return cls is not None and framework_available("torch")


@pytest.mark.skipif(not _torch_available(), reason="the torch renderer is not registered here")
@pytest.mark.parametrize("name", ["torch", "jax"])
def test_side_by_side_forward_vjp_256_cpu(benchmark, name):
    """The two renderers on the same scene and machine, forward + vjp, CPU, 256 x 256 x 6."""
    v, f = sphere_mesh(0.05, subdivisions=4)
    cams = cg.cube_rig(np.zeros(3), resolution=256)
    ren = cg.renderer(name)
    d_depth = np.ones((1, 6, 256, 256), np.float32)
    if name == "torch":
        import torch

        verts, faces, d_depth = torch.tensor(v[None], dtype=torch.float32), torch.tensor(f), \
            torch.from_numpy(d_depth)
    else:
        verts, faces = jax.numpy.asarray(v[None], np.float32), jax.numpy.asarray(f, np.int32)
        d_depth = jax.numpy.asarray(d_depth)
    benchmark.group = "side-by-side-cpu-256"

    def run():
        _, residuals = ren.forward(verts, faces, cams)
        g = ren.vjp(residuals, d_depth)
        if name == "jax":
            g.block_until_ready()
        return g

    _compile_stats(benchmark, run)
    benchmark.pedantic(run, rounds=20, warmup_rounds=2)


def _outside(resolution):
    eyes = [(0.2, 0.0, 0.0), (0.0, 0.0, 0.2), (-0.14, 0.1, 0.1)]
    return cg.Cameras.concat([cg.look_at(eye, (0.0, 0.0, 0.0), resolution=resolution, fov=40)
                              for eye in eyes])


@pytest.mark.parametrize("coverage", ["hard", "smooth"])
@pytest.mark.parametrize("scene", ["inside", "outside"])
def test_coverage_forward_vjp_256_cpu(benchmark, scene, coverage):
    """Hard and smooth coverage on the scenes of the torch benchmark (six views from the
    sphere's centre; three from outside, with its outline in every view), forward + vjp with
    cotangents for depth and (smooth) coverage, CPU, 256 x 256."""
    v, f = sphere_mesh(0.05, subdivisions=4)
    cams = cg.cube_rig(np.zeros(3), resolution=256) if scene == "inside" else _outside(256)
    ren = cg.renderer("jax", coverage=coverage)
    cpu = jax.devices("cpu")[0]
    verts = jax.device_put(np.asarray(v[None], np.float32), cpu)
    ones = jax.device_put(np.ones((1, cams.num_views, 256, 256), np.float32), cpu)
    benchmark.group = f"coverage-jax-{scene}"

    def run():
        _, residuals = ren.forward(verts, f, cams)
        g = ren.vjp(residuals, ones, ones if coverage == "smooth" else None)
        g.block_until_ready()
        return g

    _compile_stats(benchmark, run)
    benchmark.pedantic(run, rounds=10, warmup_rounds=1)
