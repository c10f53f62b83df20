"""The ``torch`` and ``jax`` rasterizers agree: on the same scene, masks on at least 99.9 % of the
pixels, depths within 1e-5 m where both cover, and VJPs for the same upstream gradient within
1e-4 relative.

Skipped unless both renderers are registered and their frameworks installed.
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.plugin.registry import framework_available, registered
from cablegrad.testing import sphere_mesh


def _available(name: str) -> bool:
    cls = registered("renderers").get(name)
    return cls is not None and framework_available(getattr(cls, "framework", "numpy"))


pytestmark = pytest.mark.skipif(
    not (_available("torch") and _available("jax")),
    reason="needs both the 'torch' and the 'jax' renderer registered, with PyTorch and JAX")


def _sphere_from_centre():
    v, f = sphere_mesh(0.05, subdivisions=3)
    return v[None], f, cg.cube_rig(np.array([0.003, -0.002, 0.001]), resolution=32)


def _bumpy_sphere_look_at():
    rng = np.random.default_rng(0)
    v, f = sphere_mesh(0.05, center=(0.01, 0.005, 0.3), subdivisions=3)
    v = v * (1 + 0.05 * rng.random((len(v), 1)))
    return v[None], f, cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=48, fov=35)


def _batch_with_near_plane_crossings():
    rng = np.random.default_rng(1)
    centers = rng.normal(size=(80, 3)) * 0.3
    tris = (centers[:, None, :] + rng.normal(size=(80, 3, 3)) * 0.15).reshape(-1, 3)
    faces = np.arange(len(tris)).reshape(-1, 3)
    batch = np.stack([tris, tris * 1.1 + 0.02])
    return batch, faces, cg.cube_rig(np.zeros(3), resolution=32, near=0.05)


def _cuda_for_both() -> bool:
    try:
        import jax
        import torch

        return torch.cuda.is_available() and len(jax.devices("gpu")) > 0
    except (ImportError, RuntimeError):
        return False


DEVICES = ["cpu", pytest.param("cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(
    not _cuda_for_both(), reason="needs CUDA in both PyTorch and JAX")])]

SCENES = {"sphere-from-centre": _sphere_from_centre, "bumpy-sphere-look-at": _bumpy_sphere_look_at,
          "batch-near-plane": _batch_with_near_plane_crossings}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("scene", list(SCENES))
def test_torch_and_jax_renderers_agree(scene, device):
    vertices, faces, cams = SCENES[scene]()
    results = {}
    for name in ("torch", "jax"):
        ren = cg.renderer(name, device=device)
        (depth, mask), residuals = ren.forward(vertices.astype(np.float32), faces, cams)
        results[name] = (lambda g, ren=ren, res=residuals: ren.vjp(res, g), to_numpy(depth),
                         to_numpy(mask))
    (vjp_t, depth_t, mask_t), (vjp_j, depth_j, mask_j) = results["torch"], results["jax"]
    assert depth_t.shape == depth_j.shape == mask_t.shape == mask_j.shape
    assert mask_t.any()
    assert (mask_t == mask_j).mean() >= 0.999
    both = mask_t & mask_j
    assert np.max(np.abs(depth_t[both] - depth_j[both])) <= 1e-5
    # The same upstream gradient (on the pixels both cover, so that a silhouette pixel covered by
    # one renderer only does not count) gives the same vertex gradient.
    w = np.random.default_rng(2).normal(size=depth_t.shape).astype(np.float32) * both
    g_t = to_numpy(vjp_t(w))
    g_j = to_numpy(vjp_j(w))
    assert g_t.shape == g_j.shape == vertices.shape
    assert np.linalg.norm(g_t - g_j) <= 1e-4 * np.linalg.norm(g_j)
