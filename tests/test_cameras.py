"""Camera conventions: the OpenGL cube-map table and pixel rays."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg


def test_cube_rig_faces_follow_the_opengl_table():
    rig = cg.cube_rig([1.0, 2.0, 3.0], resolution=8)
    assert rig.names == ("+x", "-x", "+y", "-y", "+z", "-z")
    # OpenGL: face (major axis, s = image right, t = image down).
    table = {"+x": ([1, 0, 0], [0, 0, -1], [0, -1, 0]), "-x": ([-1, 0, 0], [0, 0, 1], [0, -1, 0]),
             "+y": ([0, 1, 0], [1, 0, 0], [0, 0, 1]), "-y": ([0, -1, 0], [1, 0, 0], [0, 0, -1]),
             "+z": ([0, 0, 1], [1, 0, 0], [0, -1, 0]), "-z": ([0, 0, -1], [-1, 0, 0], [0, -1, 0])}
    for v, name in enumerate(rig.names):
        major, s, t = (np.array(a, float) for a in table[name])
        right, up, forward = rig.rotations[v]
        assert np.allclose(forward, major) and np.allclose(right, s) and np.allclose(up, -t)
        # A point ahead, to the right and down lands in the bottom-right quadrant.
        p = rig.centers[v] + major + 0.5 * s + 0.5 * t
        q = rig.world_to_view(p[None])[v, 0]
        assert q[0] > 0 and q[1] < 0 and q[2] == pytest.approx(1.0)


def test_six_views_cover_every_direction_once():
    rig = cg.cube_rig(np.zeros(3), resolution=4)
    dirs = np.random.default_rng(0).standard_normal((2000, 3))
    view = rig.world_to_view(dirs)  # (6, P, 3)
    t = rig.tan_half_fov
    inside = (view[..., 2] > 0) & (np.abs(view[..., 0]) <= t * view[..., 2]) & \
             (np.abs(view[..., 1]) <= t * view[..., 2])
    assert np.all(inside.sum(0) == 1)


def test_pixel_rays_row_zero_is_the_top():
    rig = cg.cube_rig(np.zeros(3), resolution=4)
    rays = rig.pixel_rays()
    assert rays.shape == (4, 4, 3) and np.all(rays[..., 2] == 1)
    assert rays[0, 0, 1] > 0 and rays[0, 0, 0] < 0 and rays[3, 3, 1] < 0
    assert rays[0, 0, 0] == pytest.approx(-0.75)  # pixel centre at (2 * 0.5 / 4 - 1) tan 45


def test_look_at_is_a_physical_camera():
    cam = cg.look_at([0, 0, -1], [0, 0, 0], up=[0, 1, 0])
    right, up, forward = cam.rotations[0]
    assert np.allclose(forward, [0, 0, 1]) and np.allclose(up, [0, 1, 0])
    assert np.allclose(right, np.cross(forward, up))  # looking along +z with y up, right is -x
    assert np.linalg.det(cam.rotations[0]) == pytest.approx(-1.0)


@pytest.mark.parametrize("kw, match", [({"resolution": 0}, "resolution"),
                                       ({"resolution": 8, "fov": 180}, "fov"),
                                       ({"resolution": 8, "near": 0.0}, "near")])
def test_bad_camera_settings(kw, match):
    with pytest.raises(cg.InputError, match=match):
        cg.cube_rig(np.zeros(3), **kw)


def test_bad_rig_centre():
    with pytest.raises(cg.InputError, match="centre"):
        cg.cube_rig([0.0, np.nan, 0.0])
