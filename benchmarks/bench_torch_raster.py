"""Benchmarks of the torch depth rasterizer.

Six interior 256 x 256 views of a 5120-triangle icosphere seen from its centre (every pixel
covered: the worst case for coverage), forward and forward + vjp; then the scaling of
forward + vjp from 64 to 1024 pixels per side. Targets (issue 5): CPU (2 cores) <= 50 ms
forward + vjp at 256; H100 <= 2 ms.

```
python -m pytest benchmarks/bench_torch_raster.py --benchmark-only
```
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.testing import sphere_mesh

torch = pytest.importorskip("torch")

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))]


def _setup(device, resolution):
    v, f = sphere_mesh(0.05, subdivisions=4)  # 5120 triangles
    cams = cg.cube_rig(np.zeros(3), resolution=resolution)
    ren = cg.renderer("torch", device=device)
    verts = torch.tensor(v[None], dtype=torch.float32, device=device)
    faces = torch.tensor(f, device=device)
    d_depth = torch.ones((1, 6, resolution, resolution), device=device)
    return ren, verts, faces, cams, d_depth


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


@pytest.mark.parametrize("device", DEVICES)
def test_forward_256(benchmark, device):
    ren, verts, faces, cams, _ = _setup(device, 256)

    def run():
        out = ren.render(verts, faces, cams)
        _sync(device)
        return out

    depth, mask = benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    assert bool(mask.all())


@pytest.mark.parametrize("device", DEVICES)
def test_forward_vjp_256(benchmark, device):
    ren, verts, faces, cams, d_depth = _setup(device, 256)

    def run():
        _, residuals = ren.forward(verts, faces, cams)
        g = ren.vjp(residuals, d_depth)
        _sync(device)
        return g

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
        _sync(device)
        return g

    rounds = 10 if resolution <= 256 or device != "cpu" else 3
    benchmark.pedantic(run, rounds=rounds, warmup_rounds=1)
