"""``cablegrad simulate SCENE --simulator static --p ...`` shows the pose that p holds: it prints
the resting pose's task metrics and writes its snapshots (and p = 0's beside it); bad pull ratios
are refused with one line naming ``--p`` before any folder is made (issue 24, item 5)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.cli.main import main
from cablegrad.run.artifacts import dense_rollout, penetration_rollout, resting
from cablegrad.run.metrics import target_distance

EXIT_INPUT = 3
P = [0.5, 0.2]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "out"
    return out, main(["simulate", "gradcheck", "--simulator", "static", "--p", "0.5,0.2",
                      "--out", str(out), "--resolution", "64", "--frames", "4"])


def test_simulate_prints_the_resting_pose_metrics_and_writes_its_snapshots(simulated, capsys):
    import imageio.v3 as iio

    out, rc = simulated
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resting"] is True and summary["simulator"] == "static"
    # The metric is the equilibrium's: recomputed here from a fresh static solve.
    scene = cg.load_scene("gradcheck")
    pipe = cg.Pipeline(scene, simulator="static", renderer=summary["renderer"])
    X = pipe.evaluate(np.array(P), grad=False).positions()[-1]
    ball = next(o for o in scene.objects if o.role == "target")
    expected = target_distance(scene, X[scene.robot.surface_nodes], ball)
    assert summary["metrics"][ball.name]["target_distance"] == pytest.approx(expected, abs=1e-9)
    assert "closest_approach_time" not in summary["metrics"][ball.name]
    shots = sorted(f for f in summary["files"] if f.startswith("snapshots/"))
    assert shots == ["snapshots/resting.png", "snapshots/resting_p0.png"]
    held, unloaded = (iio.imread(out / f) for f in shots)
    assert held.shape == (64, 64, 3) and held.std() > 0
    assert np.any(held != unloaded)     # p = 0.5 bends the beam away from p = 0's pose


def test_simulate_output_names_the_resting_pose(tmp_path, capsys):
    rc = main(["simulate", "gradcheck", "--simulator", "static", "--p", "0.5,0.2", "--out",
               str(tmp_path / "o"), "--resolution", "32", "--frames", "2"])
    text = capsys.readouterr().out
    assert rc == 0
    assert text.startswith("resting pose of gradcheck at p = [0.5, 0.2] (static simulator: the "
                           "equilibrium, the same at every frame): loss ")
    assert "target_distance " in text and "snapshots/resting.png" in text


def test_a_resting_rollout_is_the_one_equilibrium_at_every_time():
    pipe = cg.Pipeline(cg.load_scene("gradcheck"), simulator="static")
    p = np.array(P)
    assert resting(pipe, p) and not resting(pipe, np.array([P, P]))
    X = pipe.evaluate(p, grad=False).positions()[-1]
    times, traj = dense_rollout(pipe, p, 5)
    assert len(times) == 6 and times[0] == 0.0
    np.testing.assert_array_equal(traj[0], pipe.scene.robot.nodes)
    for frame in traj[1:]:
        np.testing.assert_allclose(frame, X, atol=1e-9)
    times, traj = penetration_rollout(pipe, p, with_times=True)
    assert len(times) == 2      # the rest shape and the one resting pose, not 1 ms frames


@pytest.mark.parametrize("p, fragment", [
    ("0.5", r"pull ratios have shape \(1,\); expected \(2,\)"),
    ("0.5,0.2,0.1", r"pull ratios have shape \(3,\)"),
    ("0.5,-0.1", r"must be >= 0"),
    ("nan,0.2", r"must be finite"),
    ("0.5,inf", r"must be finite"),
    ("0.5,x", r"'x' is not a number"),
    ("0.5,0.2;0.1", r"every keyframe needs the same number"),
])
def test_bad_pull_ratios_are_one_line_naming_the_option(tmp_path, capsys, p, fragment):
    out = tmp_path / "o"
    rc = main(["simulate", "gradcheck", "--simulator", "static", "--p", p, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_INPUT and len(err.splitlines()) == 1, err
    assert f"--p {p!r}: " in err
    assert re.search(fragment, err), err
    assert not out.exists()
