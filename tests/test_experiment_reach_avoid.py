"""The paper's Reach and Avoidance experiments on their quick variants: the task is achieved
(summary.json metrics), within the CPU budget. The runs are long, so they are marked slow
(CI runs them with ``pytest -m slow``); the cheap checks of the shipped scenes are not."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.plugin.registry import framework_available

HAVE_BACKENDS = framework_available("warp") and framework_available("torch")
needs_backends = pytest.mark.skipif(not HAVE_BACKENDS, reason="needs Warp and PyTorch")

BALL_CENTER = [-0.1147, -0.2291, -0.1084]
QUICK_SECONDS = 300.0


@pytest.mark.parametrize("name", ["reach", "avoid"])
@pytest.mark.parametrize("variant", [None, "quick"])
def test_shipped_scene_layout(name, variant):
    """Both variants load with Table 1 material, the paper's ball (docs/experiments.md) and a
    stable time step; the full variant keeps the paper's fidelity."""
    scene = cg.load_scene(name, variant=variant)
    m = scene.material
    assert (m.youngs_modulus, m.poisson_ratio, m.density, m.damping) == (149e3, 0.4, 1080.0, 0.4)
    assert len(scene.cables) == 3
    assert all(c.stiffness == 100.0 and c.damping == 0.01 for c in scene.cables)
    ball = next(o for o in scene.objects if o.role == "target")
    np.testing.assert_allclose(ball.centroid, BALL_CENTER, atol=1e-9)
    assert scene.simulation.dt <= scene.stable_dt()
    obstacles = [o for o in scene.objects if o.role == "obstacle"]
    assert len(obstacles) == (2 if name == "avoid" else 0)
    if variant is None:
        assert scene.simulation.dt == 5e-5 and scene.simulation.duration == 2.0
        assert scene.robot.num_nodes > 2000
        assert all(o.rig.resolution >= 128 for o in scene.objects)
    else:
        assert scene.robot.num_nodes < 1000


def test_avoid_paper_variant_keeps_the_papers_objective():
    """`--variant paper` is the full variant with equation 7 as the paper wrote it (alpha 0.7, no
    objective options, 11 loss frames); the shipped variants use the hinge/push-out options and
    the far-clip unseen gap (issue 29)."""
    paper = cg.load_scene("avoid", variant="paper")
    assert (paper.objective.name, paper.objective.alpha, paper.objective.options) == \
        ("combined", 0.7, {})
    assert len(paper.simulation.frame_times) == 11 and paper.simulation.dt == 5e-5
    for variant in (None, "quick"):
        options = cg.load_scene("avoid", variant=variant).objective.options
        assert options == {"margin": 0.01, "push_out": True, "target_frames": 1,
                           "unseen_gap": 10.0, "seen_gap": "clipped"}


def _run_quick(name, tmp_path):
    from cablegrad.cli.main import main

    out = tmp_path / name
    start = time.perf_counter()
    assert main(["run", name, "--quick", "--no-progress", "--out", str(out)]) == 0
    seconds = time.perf_counter() - start
    return json.loads((out / "summary.json").read_text()), seconds


@pytest.mark.slow
@needs_backends
def test_reach_quick_touches_the_ball(tmp_path):
    """`cablegrad run reach --quick`: the robot's surface ends within 3 mm of the ball's."""
    summary, seconds = _run_quick("reach", tmp_path)
    assert summary["status"] == "complete"
    assert summary["metrics"]["ball"]["target_distance"] <= 0.003
    # 5 minutes on 2 idle cores; a shared machine gets twice that before this fails.
    assert seconds <= 2 * QUICK_SECONDS


@pytest.mark.slow
@needs_backends
def test_avoid_quick_reaches_without_entering_obstacles(tmp_path):
    """`cablegrad run avoid --quick`: the robot ends within 5 mm of the ball and never enters
    either obstacle, checked by summary.json (every 1 ms) and again here at every time step."""
    summary, seconds = _run_quick("avoid", tmp_path)
    assert summary["status"] == "complete"
    metrics = summary["metrics"]
    assert metrics["ball"]["target_distance"] <= 0.005
    assert metrics["obstacle1"]["obstacle_penetration"] == 0.0
    assert metrics["obstacle2"]["obstacle_penetration"] == 0.0
    assert seconds <= 2 * QUICK_SECONDS

    scene = cg.load_scene("avoid", variant="quick")
    sim = scene.simulation
    every_step = dataclasses.replace(
        scene, simulation=dataclasses.replace(sim, frame_times=np.arange(1, sim.num_steps + 1)
                                              * sim.dt))
    x = np.asarray(cg.simulator(summary["simulator"], every_step, device="cpu")
                   .simulate(np.asarray(summary["final"]["p"])))
    for obj in scene.objects:
        if obj.role == "obstacle":
            assert float(np.min(obj.sdf(x.reshape(-1, 3)))) > 0.0, obj.name
