"""Conformance suite: every registered objective honours the Objective contract: its VJP matches
finite differences and its results do not depend on the array framework."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_framework, to_numpy
from cablegrad.plugin import registry

sys.path.insert(0, str(Path(__file__).parent.parent))
from objective_images import make_images  # noqa: E402

FRAMEWORKS = [f for f in ("numpy", "torch", "jax") if importlib.util.find_spec(f)]


def in_framework(images, fw):
    return {n: cg.ObjectImages(im.name, im.role, *(to_framework(a, fw) for a in (
        im.robot_depth, im.robot_mask, im.object_depth, im.object_mask)))
        for n, im in images.items()}


def test_declares_framework(objective_name):
    cls = registry.lookup("objectives", objective_name)
    assert issubclass(cls, cg.Objective)
    assert cls.framework in ("any", "numpy", "torch", "jax", "warp")


def test_vjp_matches_finite_differences(objective_name):
    images = make_images()
    obj = cg.objective(objective_name)
    loss = float(to_numpy(obj.forward(images)))
    grads = {n: to_numpy(g) for n, g in obj.vjp(1.0).items()}
    assert np.isfinite(loss)
    rng = np.random.default_rng(1)
    h = 1e-5
    for name, im in images.items():
        g = grads.get(name, np.zeros_like(im.robot_depth))
        assert g.shape == im.robot_depth.shape
        for _ in range(8):
            idx = tuple(rng.integers(0, s) for s in im.robot_depth.shape)
            vals = []
            for sign in (1, -1):
                pert = dict(images)
                rd = im.robot_depth.copy()
                rd[idx] += sign * h
                pert[name] = cg.ObjectImages(im.name, im.role, rd, im.robot_mask,
                                             im.object_depth, im.object_mask)
                vals.append(float(to_numpy(cg.objective(objective_name).forward(pert))))
            fd = (vals[0] - vals[1]) / (2 * h)
            assert fd == pytest.approx(g[idx], rel=1e-6, abs=1e-9)


def test_vjp_scales_with_cotangent(objective_name):
    images = make_images(2)
    obj = cg.objective(objective_name)
    obj.forward(images)
    g1 = {n: to_numpy(g) for n, g in obj.vjp(1.0).items()}
    g3 = {n: to_numpy(g) for n, g in obj.vjp(3.0).items()}
    for n in g1:
        np.testing.assert_allclose(g3[n], 3 * g1[n], rtol=1e-12)


@pytest.mark.parametrize("framework", FRAMEWORKS)
def test_same_result_in_every_framework(objective_name, framework):
    cls = registry.lookup("objectives", objective_name)
    if cls.framework not in ("any", framework):
        pytest.skip(f"{objective_name} is a {cls.framework} objective")
    images = make_images(3, dtype=np.float32)
    ref = cg.objective(objective_name)
    ref_loss = float(to_numpy(ref.forward(images)))
    ref_grads = {n: to_numpy(g) for n, g in ref.vjp(1.0).items()}
    obj = cg.objective(objective_name)
    loss = obj.forward(in_framework(images, framework))
    grads = obj.vjp(1.0)
    from cablegrad.frameworks import framework_of

    assert framework_of(loss) == framework
    assert float(to_numpy(loss)) == pytest.approx(ref_loss, rel=1e-6)
    assert set(grads) == set(ref_grads)
    for n, g in grads.items():
        assert framework_of(g) == framework
        np.testing.assert_allclose(to_numpy(g), ref_grads[n], rtol=1e-6)
