"""Benchmarks of the torch depth rasterizer, in both coverage modes.

Six interior 256 x 256 views of a 5120-triangle icosphere seen from its centre (every pixel
covered: the worst case for stage two; no silhouette, so smooth mode adds only its search),
forward and forward + vjp; three outside views of the same sphere (its outline in every view:
smooth mode's soft pixels); then the scaling of forward + vjp from 64 to 1024 pixels per side.
Targets (issue 15): CPU (2 cores) <= 50 ms forward + vjp at 256, H100 <= 2 ms, in hard and
smooth mode alike.

```
python -m pytest benchmarks/bench_torch_raster.py --benchmark-only
```

Issue 25's smooth/hard ratios (same process, CPU): ``-k "cpu and 256 and not forward_256"``.
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.testing import sphere_mesh

torch = pytest.importorskip("torch")

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))]
COVERAGES = ["hard", "smooth"]


def _inside(resolution):
    return cg.cube_rig(np.zeros(3), resolution=resolution)


def _outside(resolution):
    eyes = [(0.2, 0.0, 0.0), (0.0, 0.0, 0.2), (-0.14, 0.1, 0.1)]
    return cg.Cameras.concat([cg.look_at(eye, (0.0, 0.0, 0.0), resolution=resolution, fov=40)
                              for eye in eyes])


def _setup(device, cams, coverage="hard"):
    v, f = sphere_mesh(0.05, subdivisions=4)  # 5120 triangles
    ren = cg.renderer("torch", device=device, coverage=coverage)
    verts = torch.tensor(v[None], dtype=torch.float32, device=device)
    faces = torch.tensor(f, device=device)
    n = cams.resolution
    d_image = torch.ones((1, cams.num_views, n, n), device=device)
    return ren, verts, faces, d_image


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _forward_vjp(ren, verts, faces, cams, d_image, coverage, device):
    def run():
        _, residuals = ren.forward(verts, faces, cams)
        g = ren.vjp(residuals, d_image, d_image if coverage == "smooth" else None)
        _sync(device)
        return g

    return run


@pytest.mark.parametrize("coverage", COVERAGES)
@pytest.mark.parametrize("device", DEVICES)
def test_forward_256(benchmark, device, coverage):
    cams = _inside(256)
    ren, verts, faces, _ = _setup(device, cams, coverage)

    def run():
        out = ren.render(verts, faces, cams)
        _sync(device)
        return out

    depth, mask = benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    assert bool((mask > 0).all())


@pytest.mark.parametrize("coverage", COVERAGES)
@pytest.mark.parametrize("device", DEVICES)
def test_forward_vjp_256(benchmark, device, coverage):
    cams = _inside(256)
    ren, verts, faces, d_image = _setup(device, cams, coverage)
    run = _forward_vjp(ren, verts, faces, cams, d_image, coverage, device)
    g = benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    assert g.shape == verts.shape


@pytest.mark.parametrize("coverage", COVERAGES)
@pytest.mark.parametrize("device", DEVICES)
def test_forward_vjp_outside_256(benchmark, device, coverage):
    cams = _outside(256)
    ren, verts, faces, d_image = _setup(device, cams, coverage)
    run = _forward_vjp(ren, verts, faces, cams, d_image, coverage, device)
    g = benchmark.pedantic(run, rounds=20, warmup_rounds=2)
    assert g.shape == verts.shape
    if coverage == "smooth":  # the outline is soft: some pixels are partly covered
        (_, mask), _ = ren.forward(verts, faces, cams)
        assert bool(((mask > 0) & (mask < 1)).any())


@pytest.mark.parametrize("resolution", [64, 128, 256, 512, 1024])
@pytest.mark.parametrize("coverage", COVERAGES)
@pytest.mark.parametrize("device", DEVICES)
def test_forward_vjp_scaling(benchmark, device, coverage, resolution):
    cams = _inside(resolution)
    ren, verts, faces, d_image = _setup(device, cams, coverage)
    benchmark.group = f"scaling-{device}-{coverage}"
    run = _forward_vjp(ren, verts, faces, cams, d_image, coverage, device)
    rounds = 10 if resolution <= 256 or device != "cpu" else 3
    benchmark.pedantic(run, rounds=rounds, warmup_rounds=1)
