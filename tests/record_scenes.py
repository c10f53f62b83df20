"""Scenes for the smooth-coverage record finders' tests (the PyTorch and the JAX port, each
checked against the numpy reference of cablegrad.renderers._coverage)."""

from __future__ import annotations

import numpy as np

import cablegrad as cg
from cablegrad.testing import sphere_mesh


def record_scenes():
    """Yield ``(vertices (B, V, 3), faces, cameras)`` with silhouettes: an outside view of a
    sphere, a batch of two bumpy spheres in two views, and loose triangles that cross the
    near plane."""
    rng = np.random.default_rng(5)
    v, f = sphere_mesh(0.05, subdivisions=3)
    yield v[None], f, cg.look_at((0.03, 0.1, 0.2), (0.0, 0.0, 0.0), resolution=48, fov=45)
    bumpy = v * (1 + 0.05 * rng.random((len(v), 1)))
    cams = cg.Cameras.concat([cg.look_at(e, (0.0, 0.0, 0.0), resolution=32, fov=40)
                              for e in [(0.2, 0.0, 0.0), (0.0, -0.15, 0.15)]])
    yield np.stack([bumpy, bumpy * 0.8 + 0.01]), f, cams
    tris = rng.normal(size=(40, 3)) * 0.2
    yield tris[None], np.arange(40)[:39].reshape(13, 3), cg.cube_rig(np.zeros(3),
                                                                       resolution=24, near=0.05)
