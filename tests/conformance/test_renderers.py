"""Conformance suite: every registered renderer honours the Renderer contract."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.plugin import registry
from cablegrad.testing import sphere_mesh


def test_declares_framework_and_devices(renderer_name):
    cls = registry.lookup("renderers", renderer_name)
    assert issubclass(cls, cg.Renderer)
    assert "cpu" in cls.devices


def test_sphere_seen_from_its_centre(renderer_name):
    R = 0.05
    v, f = sphere_mesh(R, subdivisions=4)
    cams = cg.cube_rig(np.zeros(3), resolution=24)
    ren = cg.renderer(renderer_name)
    depth, mask = ren.forward(v[None], f, cams)
    depth, mask = to_numpy(depth), to_numpy(mask)
    assert depth.shape == (1, 6, 24, 24) and mask.shape == depth.shape
    assert mask.dtype == bool and mask.all()
    rays = cams.pixel_rays()
    analytic = R / np.linalg.norm(rays, axis=-1)  # depth = R cos(angle to axis)
    # An icosphere of level 4 lies inside the sphere by at most R (1 - cos(edge angle / 2)).
    assert np.all(depth[0] <= analytic[None] * (1 + 1e-5))
    assert np.all(depth[0] >= analytic[None] * (1 - 2e-3))


def test_vjp_shape_and_scaling_about_camera(renderer_name):
    v, f = sphere_mesh(0.05, center=(0.01, 0.0, 0.3), subdivisions=2)
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=40)
    ren = cg.renderer(renderer_name)
    depth, mask = ren.forward(v[None], f, cams)
    d, m = to_numpy(depth), to_numpy(mask)
    assert m.any() and not m.all()
    assert np.all(d[~m] == 0)
    g = to_numpy(ren.vjp(m.astype(np.float32)))
    assert g.shape == (1, len(v), 3)
    # Scaling the mesh about the camera by s scales every depth by s: d(sum z)/ds = sum z.
    assert np.isclose(float((g[0] * v).sum()), float(d[m].sum()), rtol=1e-3)


def test_rejects_faces_past_vertices(renderer_name):
    v, f = sphere_mesh(0.05)
    ren = cg.renderer(renderer_name)
    with pytest.raises(cg.InputError, match="face"):
        ren.forward(v[None], f + len(v), cg.cube_rig(np.zeros(3), resolution=8))
