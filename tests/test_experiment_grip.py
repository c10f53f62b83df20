"""The Cylinder and Egg experiments' quick variants achieve their tasks (issue 8).

Each test runs ``cablegrad run NAME --quick`` end to end (a few minutes on 2 CPU cores), so they
are marked slow: ``pytest -m slow tests/test_experiment_grip.py``. The fast tests check the
metrics they rely on against hand-made geometry.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.run import metrics


def _cylinder():
    return cg.load_scene("cylinder", variant="quick").objects[0]


def test_wrap_angle_of_points_on_an_arc():
    cyl = _cylinder()
    # Points 1 mm off the surface over a known arc round the axis (z along the cylinder).
    for span in (40.0, 180.0, 300.0):
        a = np.radians(np.linspace(-span / 2, span / 2, 50))
        r = cyl.shape.radius + 1e-3
        local = np.stack([r * np.cos(a), r * np.sin(a), np.linspace(-0.05, 0.05, 50)], 1)
        world = local @ cyl.shape.rotation.T + cyl.shape.center
        assert metrics.wrap_angle(world, cyl) == pytest.approx(span, abs=1e-6)
    # Points 5 mm away do not count, nor do points beyond the cylinder's ends.
    far = np.array([[cyl.shape.radius + 5e-3, 0, 0], [-cyl.shape.radius - 5e-3, 0, 0]])
    assert metrics.wrap_angle(far @ cyl.shape.rotation.T + cyl.shape.center, cyl) == 0.0
    past = np.array([[cyl.shape.radius, 0, 0.3], [-cyl.shape.radius, 0, 0.3]])
    assert metrics.wrap_angle(past @ cyl.shape.rotation.T + cyl.shape.center, cyl) == 0.0


def test_starfish_fingers_are_parts_and_part_distance():
    scene = cg.load_scene("egg", variant="quick")
    assert sorted(scene.parts) == [f"finger{i}" for i in range(5)]
    x0 = scene.robot.nodes
    for i, nodes in enumerate(scene.parts[f"finger{i}"] for i in range(5)):
        ang = np.degrees(np.arctan2(x0[nodes, 2], x0[nodes, 0]))
        # Finger i points at i 72 degrees (design x, y = world x, z) and starts past the body.
        assert np.all(np.abs((ang - 72 * i + 180) % 360 - 180) < 36)
        assert np.hypot(x0[nodes, 0], x0[nodes, 2]).min() > 0.055
    egg = scene.objects[0]
    d = metrics.part_distance(scene, x0, egg)
    # At rest the fingers lie flat above the egg (top at y = -0.062, fingers' lowest y -0.04).
    assert all(0.0 < v for v in d.values())
    # Move finger 3 so one of its surface nodes sits at the egg's centre: only it touches.
    surface = np.intersect1d(scene.parts["finger3"], scene.robot.surface_nodes)
    moved = x0.copy()
    moved[scene.parts["finger3"]] += egg.shape.center - x0[surface[0]]
    d2 = metrics.part_distance(scene, moved, egg)
    assert d2["finger3"] == 0.0
    assert all(d2[f] == pytest.approx(d[f]) for f in d if f != "finger3")


@pytest.mark.parametrize("name", ["cylinder", "egg"])
@pytest.mark.parametrize("variant", [None, "quick"])
def test_contact_is_within_the_explicit_integration_bounds(name, variant):
    """The bounds the scene files quote (docs/physics.md) for the lightest free surface node:
    dt^2 k / m < 4, dt c / m < 2 and dt mu f_n / (m v_f) < 2 with f_n the force 1 mm deep (the
    quick Cylinder's stiffer contact of issue 29 relies on its smaller dt)."""
    scene = cg.load_scene(name, variant=variant)
    surface = np.zeros(scene.robot.num_nodes, bool)
    surface[scene.robot.surface_nodes] = True
    m = scene.node_masses()[surface & ~scene.fixed_mask].min()
    dt = scene.simulation.dt
    for obj in scene.objects:
        c = obj.contact
        if not c.enabled:
            continue
        assert dt ** 2 * c.stiffness / m < 4
        assert dt * c.damping / m < 2
        assert dt * c.friction * c.stiffness * 1e-3 / (m * c.friction_velocity) < 2


def _run_quick(name, tmp_path):
    from cablegrad.cli.main import main

    out = tmp_path / name
    assert main(["run", name, "--quick", "--no-progress", "--out", str(out)]) == 0
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_cylinder_quick_grips(tmp_path):
    s = _run_quick("cylinder", tmp_path)
    assert s["status"] == "complete"
    m = s["metrics"]["cylinder"]
    assert m["contact_fraction"]["after"] >= 3 * m["contact_fraction"]["before"]
    assert m["contact_fraction"]["after"] > 0
    assert m["wrap_angle"] >= 180.0
    assert m["target_penetration"] < 1e-3


@pytest.mark.slow
def test_egg_quick_grips(tmp_path):
    s = _run_quick("egg", tmp_path)
    assert s["status"] == "complete"
    m = s["metrics"]["egg"]
    assert sorted(m["part_distance"]) == [f"finger{i}" for i in range(5)]
    assert all(d <= 2e-3 for d in m["part_distance"].values()), m["part_distance"]
    assert m["target_penetration"] < 1e-3


def test_egg_sdf_grid_matches_pointwise_and_is_cached():
    egg = cg.SceneObject("egg", cg.Shape("egg", center=np.array([0.01, -0.02, 0.003]),
                                         length=0.03, radius=0.01, shift=0.003))
    origin, spacing, values = egg.sdf_grid(0.001, padding=0.004)
    n = values.shape
    axes = [origin[i] + spacing * np.arange(n[i]) for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # Equal up to the nanometre rounding of (rho, z) that pairs mirror-image points.
    np.testing.assert_allclose(values.ravel(), egg.sdf(points), rtol=0, atol=1e-8)
    assert egg.sdf_grid(0.001, padding=0.004)[2] is values


def test_egg_contact_runs_on_warp_and_torch_alike():
    from cablegrad.chain.compare import compare_simulators
    from cablegrad.testing import beam_scene

    def scene_with_egg(contact):
        scene = beam_scene(cells=(2, 6, 2), steps=300, frames=3)
        # An egg (axis z) reaching 1 mm into the beam's +x face near the tip.
        scene.objects.append(cg.SceneObject(
            "egg", cg.Shape("egg", center=np.array([0.01 + 0.008 - 1e-3, -0.068, 0.0]),
                            length=0.03, radius=0.008, shift=0.002),
            "obstacle", cg.ContactSettings(enabled=contact, stiffness=500.0, damping=0.2,
                                           friction=0.3, friction_velocity=0.1)))
        return scene

    scene = scene_with_egg(True)
    out = compare_simulators(scene, ["warp", "torch"], p=np.array([0.5, 0.0]))
    assert max(out["max_position_difference_per_frame"]) < 1e-5
    egg = scene.objects[-1]
    p = np.array([0.5, 0.0], np.float32)
    depth_at_rest = -egg.sdf(scene.robot.nodes).min()
    pushed = -egg.sdf(np.asarray(cg.simulator("warp", scene).simulate(p))[-1]).min()
    free = -egg.sdf(np.asarray(cg.simulator("warp", scene_with_egg(False)).simulate(p))[-1]).min()
    assert depth_at_rest > 0.5e-3
    # Pulling cable0 bends the beam into the egg: contact holds it near its starting depth,
    # without contact it goes about four times as deep (0.75 against 3.3 mm).
    assert pushed < depth_at_rest * 1.1 and pushed < 0.5 * free, (depth_at_rest, pushed, free)
