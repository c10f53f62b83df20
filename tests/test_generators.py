"""The trunk and starfish generators and the egg shape (the paper's robots and objects,
docs/experiments.md)."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad
from cablegrad.scene.generators import starfish, trunk
from cablegrad.scene.objects import SceneObject, Shape, axis_rotation

PAPER = {"short": (2830, 10748), "long": (2559, 9407), "starfish": (764, 1753)}


@pytest.fixture(scope="module")
def robots():
    return {"short": trunk("short"), "long": trunk("long"), "starfish": starfish()}


def _scene(robot_table, objects=()):
    return cablegrad.parse_scene({"robot": robot_table, "objects": list(objects),
                                  "simulation": {"dt": 5e-5, "duration": 1e-3}})


@pytest.mark.parametrize("name", list(PAPER))
def test_counts_within_30_percent_of_the_paper(robots, name):
    mesh = robots[name].mesh
    nv, nt = PAPER[name]
    assert abs(mesh.num_nodes / nv - 1) < 0.3, mesh.num_nodes
    assert abs(mesh.num_tets / nt - 1) < 0.3, mesh.num_tets


@pytest.mark.parametrize("name", list(PAPER))
def test_quality_volumes_and_stable_dt(robots, name):
    g = robots[name]
    assert np.all(g.mesh.rest_volumes > 0) and not g.mesh.notes
    assert g.mesh.min_dihedral_angle() > 10.0
    assert g.mesh.surface().is_watertight
    scene = cablegrad.Scene(robot=g.mesh, fixed=g.fixed, cables=g.cables)
    assert scene.stable_dt_bound() >= 5e-5
    assert np.isclose(scene.stable_dt_bound(), g.info["stable_dt_paper_material"])
    # The eigenvalue estimate is the tighter one: never below the element-height bound.
    assert scene.stable_dt() >= scene.stable_dt_bound()
    # Every via point inside an element and W of every cable full rank (pinv builds).
    assert np.all(scene.cable_model.via_tets >= 0)
    for c in range(scene.num_cables):
        lo, hi = scene.cable_model.via_offsets[c:c + 2]
        rows = scene.cable_model.W()[lo:hi].toarray()
        assert np.linalg.matrix_rank(rows) == hi - lo


def test_deterministic():
    for make in (lambda: trunk("short"), starfish):
        a, b = make(), make()
        assert np.array_equal(a.mesh.nodes, b.mesh.nodes)
        assert np.array_equal(a.mesh.tets, b.mesh.tets)
        for ca, cb in zip(a.cables, b.cables, strict=True):
            assert np.array_equal(ca.via_points, cb.via_points)


def test_trunk_cables_per_block_and_order(robots):
    short, long = robots["short"], robots["long"]
    assert [len(c.via_points) for c in short.cables] == [18, 14, 10]
    assert [len(c.via_points) for c in long.cables] == [30] * 5
    for g, n in ((short, 3), (long, 5)):
        assert len(g.cables) == n
        for j, c in enumerate(g.cables):
            y = c.via_points[:, 1]
            assert np.all(np.diff(y) < 0)                        # base (y = 0) to tip
            angle = np.degrees(np.arctan2(c.via_points[:, 2], c.via_points[:, 0])) % 360
            assert np.allclose(angle, (2 * j * 360 / n) % 360)
    # The three short-trunk cables end at different heights (blocks 5, 7 and 9).
    ends = [c.via_points[-1, 1] for c in short.cables]
    assert ends[0] < ends[1] < ends[2]
    # Two via points per block passed: block i spans [z_i, z_i + H_i + 15] mm.
    H = np.array([20, 20, 20, 20, 20, 20, 15, 15, 15])
    z0 = np.r_[0, np.cumsum(H + 15)]
    per_block = [[int(np.sum((-c.via_points[:, 1] * 1e3 > z0[i]) &
                             (-c.via_points[:, 1] * 1e3 < z0[i + 1]))) for c in short.cables]
                 for i in range(9)]
    assert [sum(v > 0 for v in b) for b in per_block] == [3, 3, 3, 3, 3, 2, 2, 1, 1]
    assert all(v in (0, 2) for b in per_block for v in b)
    # The paper's first via point of cable 0 (docs/experiments.md): z = h_cone - c_0 + 0.5,
    # c_0 = 7.5 * 5 / 25.
    assert np.allclose(short.cables[0].via_points[0], [0.015, -(7.5 - 1.5 + 0.5) * 1e-3, 0])


def test_trunk_fixed_region_and_design_frame(robots):
    g = robots["short"]
    mask = g.fixed.mask(g.mesh)
    assert np.array_equal(mask, g.mesh.nodes[:, 1] >= -0.01 - 1e-9) and mask.any()
    d = trunk("short", frame="design")
    assert np.array_equal(d.fixed.mask(d.mesh), mask)
    moved = d.mesh.transformed(scale=1e-3, rotation=(90, 0, 0))
    assert np.allclose(moved.nodes, g.mesh.nodes)
    assert np.isclose(d.mesh.nodes[:, 2].max(), 300.0)
    assert np.isclose(trunk("long", frame="design").mesh.nodes[:, 2].max(), 480.0)


def test_starfish_cables_and_fixed_region(robots):
    g = robots["starfish"]
    assert len(g.cables) == 5
    for i, c in enumerate(g.cables):
        assert len(c.via_points) == 13
        r = np.hypot(c.via_points[:, 0], c.via_points[:, 2])
        assert np.all(np.diff(r) > 0) and np.isclose(r[0], 0.0495)   # body outward
        assert np.allclose(c.via_points[:, 1], -0.036)
        angle = np.degrees(np.arctan2(c.via_points[:, 2], c.via_points[:, 0])) % 360
        assert np.allclose(angle, i * 72.0)
    mask = g.fixed.mask(g.mesh)
    x = g.mesh.nodes[mask]
    assert mask.sum() >= 4
    assert np.all(np.abs(x[:, 1]) < 1e-12)
    assert np.all((x[:, 0] >= -0.04 - 1e-9) & (x[:, 0] <= 0.0495 + 1e-9))
    assert np.all((x[:, 2] >= -0.0291 - 1e-9) & (x[:, 2] <= 0.0471 + 1e-9))
    lo, hi = g.mesh.nodes.min(0), g.mesh.nodes.max(0)
    assert np.isclose(hi[0], 0.45) and np.isclose(lo[1], -0.04) and np.isclose(hi[1], 0.0)


@pytest.mark.parametrize("make", [lambda r: trunk("short", resolution=r),
                                  lambda r: starfish(resolution=r)])
def test_resolution_knob_is_monotone(make):
    counts = [(g.mesh.num_nodes, g.mesh.num_tets) for g in map(make, (0.5, 1.0, 1.5))]
    assert counts[0][0] < counts[1][0] < counts[2][0]
    assert counts[0][1] < counts[1][1] < counts[2][1]


@pytest.fixture(scope="module")
def egg():
    return Shape("egg", center=np.array([0.0, -0.195, 0.0]), rotation=axis_rotation([0, 1, 0]),
                 radius=0.0965, length=0.266, shift=0.02)


def test_egg_extents_and_mesh(egg):
    m = egg.trimesh()
    assert m.is_watertight and m.volume > 0
    lo, hi = m.bounds
    assert np.allclose([lo[1], hi[1]], [-0.328, -0.062])
    assert np.allclose(hi[[0, 2]] - lo[[0, 2]], 0.193, atol=2e-4)
    # The widest section lies `shift` below the centre along the axis.
    assert np.isclose(egg.egg_radius(-0.02), 0.0965) and egg.egg_radius(0.0) < 0.0965
    obj = SceneObject("egg", egg)
    assert not egg.analytic_sdf
    assert egg.sdf(obj.cameras().centers[:1])[0] < -0.09        # the rig centre is inside


def test_egg_sdf_sign_and_zero_level_set(egg):
    import trimesh

    m = egg.trimesh()
    assert np.abs(egg.sdf(m.vertices)).max() < 1e-6
    p = np.random.default_rng(0).uniform(m.bounds[0] - 0.03, m.bounds[1] + 0.03, (2000, 3))
    d = egg.sdf(p)
    mesh_sd = -trimesh.proximity.signed_distance(m, p)          # trimesh: positive inside
    assert np.abs(d - mesh_sd).max() < 5e-4                     # faceting of the mesh only
    far = np.abs(d) > 1e-3
    assert np.array_equal(d[far] < 0, m.contains(p[far]))
    # Exact distance: against a brute-force search over a dense profile.
    q = egg.to_local(p[:200])
    theta = np.linspace(0, np.pi, 100001)
    cr, cz = egg._egg_curve(theta)
    rho = np.hypot(q[:, 0], q[:, 1])
    brute = np.sqrt(((rho[:, None] - cr) ** 2 + (q[:, 2:3] - cz) ** 2).min(1))
    assert np.allclose(np.abs(d[:200]), brute, atol=1e-7)


def test_scene_files_using_each_generator_load():
    s = _scene({"generator": "trunk", "params": {"variant": "short"}},
               [{"name": "ball", "shape": "sphere", "radius": 0.0127,
                 "center": [-0.1147, -0.2291, -0.1084]}])
    assert s.num_cables == 3 and s.fixed_mask.any()
    s = _scene({"generator": "trunk", "params": {"variant": "long", "resolution": 0.5}})
    assert s.num_cables == 5
    s = _scene({"generator": "starfish"},
               [{"name": "egg", "shape": "egg", "radius": 0.0965, "length": 0.266,
                 "shift": 0.02, "axis": [0, 1, 0], "center": [0, -0.195, 0],
                 "contact": {"enabled": True}}])
    assert s.num_cables == 5 and s.objects[0].shape.kind == "egg"
    assert s.summary()["robot"]["nodes"] == starfish().mesh.num_nodes
    # The design frame with the paper's transform gives the same robot.
    d = _scene({"generator": "trunk", "params": {"frame": "design"}, "scale": 0.001,
                "rotation": [90, 0, 0]})
    w = _scene({"generator": "trunk"})
    assert np.allclose(d.robot.nodes, w.robot.nodes)
    assert np.array_equal(d.fixed_mask, w.fixed_mask)
    assert np.allclose(d.cables[0].via_points, w.cables[0].via_points)


def test_bad_parameters_are_scene_errors():
    with pytest.raises(cablegrad.SceneError, match="variant"):
        trunk("medium")
    with pytest.raises(cablegrad.SceneError, match="neck"):
        trunk(diameters=[14] * 9)
    with pytest.raises(cablegrad.SceneError, match="frame"):
        trunk("long", frame="mm")
    # Ring counts are rounded to multiples of the cable count, so cables run under ring vertices.
    assert trunk("long", ring_vertices=[4, 12], resolution=0.5).info["ring_vertices"] == [5]
    with pytest.raises(cablegrad.SceneError, match="shift"):
        Shape("egg", radius=0.1, length=0.2, shift=0.2)
