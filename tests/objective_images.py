"""Random depth images for the objective tests (the conformance suite and test_objectives)."""

from __future__ import annotations

import numpy as np

import cablegrad as cg


def make_images(seed=0, T=2, V=6, H=5, dtype=np.float64):
    """A target and an obstacle; random depths with every gap at least 1e-3 away from 0 (the
    kink of max(., 0)), some pixels uncovered."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, role in (("ball", "target"), ("wall", "obstacle")):
        od = rng.uniform(0.01, 0.02, (V, H, H))
        gap = rng.choice([-1, 1], (T, V, H, H)) * rng.uniform(1e-3, 1e-2, (T, V, H, H))
        rm = rng.random((T, V, H, H)) > 0.2
        om = rng.random((V, H, H)) > 0.1
        out[name] = cg.ObjectImages(name, role, ((od[None] + gap) * rm).astype(dtype), rm,
                                    od.astype(dtype), om)
    return out
