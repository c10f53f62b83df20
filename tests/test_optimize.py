"""The optimizer and its run folder: a run lowers the loss and writes every file, a run killed by
a real signal resumes to the same result, bad settings fail clearly and keep the folder."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.cli.main import EXIT_INPUT, main
from cablegrad.plugin.registry import framework_available, registered
from cablegrad.run.optimize import _step

HERE = Path(__file__).parent
import pipeline_doubles as doubles  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _doubles():
    """The test doubles are registered only while this module's tests run."""
    name = doubles.register_doubles()
    yield
    cg.unregister(name)


def real(kind):
    return [n for n, c in registered(kind).items() if not n.startswith("test-")
            and framework_available(getattr(c, "framework", "numpy"))]


# The real backends once they are registered; the test doubles until then.
SIM = (real("simulators") or ["test-linear"])[0]
REN = (real("renderers") or ["test-raycast"])[0]
USING_DOUBLES = SIM.startswith("test-")


def example_scene():
    scene = cg.load_scene("example")
    if USING_DOUBLES:  # the brute-force double renderer wants small images
        scene.objects = [dataclasses.replace(o, rig=dataclasses.replace(o.rig, resolution=12),
                                             _cache={}) for o in scene.objects]
    return scene


EXPECTED_FILES = ["scene.toml", "run.json", "log.jsonl", "state.json", "summary.json",
                  "plots/loss.png", "plots/pull_ratios.png", "plots/gradients.png",
                  "distance_maps/ball.png", "trajectory.gif", "trajectory/trajectory.pvd"]


def test_example_run_lowers_the_loss_and_writes_every_file(tmp_path):
    pipe = cg.Pipeline(example_scene(), simulator=SIM, renderer=REN)
    lr = 5.0 if USING_DOUBLES else None
    result = cg.optimize(pipe, iterations=4, lr=lr, out=tmp_path / "run", progress=False,
                         render_resolution=32, trajectory_frames=3)
    out = tmp_path / "run"
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "complete"
    assert min(s["loss"][1:] + [s["final"]["loss"]]) < s["loss"][0]
    for name in EXPECTED_FILES:
        assert (out / name).is_file(), name
    assert len(list((out / "snapshots").glob("*.png"))) == 3
    assert len(list((out / "trajectory").glob("*.vtu"))) == 4  # rest state + 3 frames
    assert len((out / "log.jsonl").read_text().splitlines()) == 4
    for key in ("loss", "pull_ratios", "gradients", "metrics", "timings", "scene", "simulator",
                "renderer", "objective"):
        assert key in s, key
    assert len(s["pull_ratios"]) == 4 and len(s["pull_ratios"][0]) == 1
    assert set(s["timings"]) >= {"simulate", "render", "objective", "backward"}
    m = s["metrics"]["ball"]
    assert m["target_distance"] >= 0 and set(m["contact_fraction"]) == {"before", "after"}
    assert np.all(result.p >= 0)
    assert (out / "scene.toml").read_text() == pipe.scene.source_text
    import meshio

    series = meshio.read(out / "trajectory" / "frame_0003.vtu")
    assert series.points.shape == (pipe.scene.robot.num_nodes, 3)


def test_step_rules():
    p, _ = _step("gd", np.array([0.1, 0.5]), np.array([1.0, -1.0]), 0.2, None, None)
    np.testing.assert_allclose(p, [0.0, 0.7])  # clipped at 0
    p, _ = _step("gd", np.array([0.1, 0.5]), np.array([1.0, -1.0]), 0.2, None, 0.6)
    np.testing.assert_allclose(p, [0.0, 0.6])  # and at the upper bound
    adam = {"t": 0, "m": [0.0, 0.0], "v": [0.0, 0.0]}
    p, adam = _step("adam", np.array([0.5, 0.5]), np.array([2.0, -0.01]), 0.1, adam, None)
    np.testing.assert_allclose(p, [0.4, 0.6], rtol=1e-6)  # Adam's first step is lr * sign
    assert adam["t"] == 1


def test_adam_tolerance_and_bad_settings(tmp_path):
    scene = cg.load_scene("gradcheck")
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    r = cg.optimize(pipe, iterations=30, lr=0.05, method="adam", tolerance=1.0,
                    out=tmp_path / "a", progress=False, artifacts=False)
    assert r.stopped == "tolerance" and len(r.history) == 2
    with pytest.raises(cg.InputError, match="method must be one of gd, adam"):
        cg.optimize(pipe, method="sgd", out=tmp_path / "b")
    with pytest.raises(cg.InputError, match="learning rate"):
        cg.optimize(pipe, lr=-1.0, out=tmp_path / "b")
    with pytest.raises(cg.InputError, match="already holds files"):
        cg.optimize(pipe, out=tmp_path / "a")


def test_non_finite_loss_stops_clearly_and_keeps_the_folder(tmp_path):
    pipe = cg.Pipeline(cg.load_scene("gradcheck"), simulator="test-linear",
                       renderer="test-raycast", simulator_options={"nan_above": 1.0})
    out = tmp_path / "run"
    with pytest.raises(cg.SimulationError, match="non-finite.*learning rate 1000 is probably "
                                                   "too large.*keeps the"):
        cg.optimize(pipe, iterations=5, lr=1000.0, out=out, progress=False)
    assert (out / "scene.toml").is_file() and (out / "state.json").is_file()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "non-finite" in s["error"]
    assert len(s["loss"]) >= 1 and all(np.isfinite(s["loss"]))


SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {here!r})
    import pipeline_doubles
    pipeline_doubles.register_doubles()
    pipeline_doubles.LinearSimulator.delay = {delay}
    from cablegrad.cli.main import main
    sys.exit(main(sys.argv[1:]))
""")


def _cli(args, delay=0.0):
    code = SCRIPT.format(here=str(HERE), delay=delay)
    return [sys.executable, "-c", code, *map(str, args)]


def _kill_after_two_iterations(proc, folder):
    """SIGKILL the run `proc` once its folder's log has two lines (or after two minutes)."""
    deadline = time.time() + 120
    while time.time() < deadline:
        log = folder / "log.jsonl"
        if log.is_file() and len(log.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def test_killed_run_resumes_to_the_same_result(tmp_path):
    args = ["run", "gradcheck", "--simulator", SIM if not USING_DOUBLES else "test-linear",
            "--renderer", REN if not USING_DOUBLES else "test-raycast", "--iterations", 6,
            "--lr", 0.05, "--no-progress", "--no-artifacts"]
    full, part = tmp_path / "full", tmp_path / "part"
    subprocess.run(_cli(args + ["--out", full]), check=True, capture_output=True, timeout=300)
    proc = subprocess.Popen(_cli(args + ["--out", part], delay=0.3 if USING_DOUBLES else 0.0),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_after_two_iterations(proc, part)
    assert proc.returncode == -signal.SIGKILL
    state = json.loads((part / "state.json").read_text())
    assert 1 <= state["iteration"] < 6  # a kill between log line and state is fine too
    assert not (part / "summary.json").is_file() or \
        json.loads((part / "summary.json").read_text())["status"] == "running"
    done = subprocess.run(_cli(["run", "--resume", part, "--no-progress"]), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    a = json.loads((full / "summary.json").read_text())
    b = json.loads((part / "summary.json").read_text())
    assert b["status"] == "complete" and b["iterations"] == 6
    np.testing.assert_allclose(b["final"]["p"], a["final"]["p"], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(b["loss"], a["loss"], rtol=1e-6)
    assert len((part / "log.jsonl").read_text().splitlines()) == 6


def test_cli_gradcheck_json_and_errors(capsys):
    rc = main(["gradcheck", "gradcheck", "--simulators", "test-linear,test-linear-torch",
               "--renderers", "test-raycast", "--fd", "--eps", "2e-3", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert {"pairs", "fd", "max_rel_diff"} <= set(out)
    assert [q["simulator"] for q in out["pairs"]] == ["test-linear", "test-linear-torch"]
    assert len(out["fd"]) == 2 and out["max_rel_diff"] < 1e-2
    rc = main(["run", "gradcheck", "--simulator", "nope", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT and "unknown simulator 'nope'" in err and "test-linear" in err
    rc = main(["run", "--no-progress"])
    assert rc == EXIT_INPUT and "needs a SCENE" in capsys.readouterr().err


def test_result_best_keeps_the_lowest_loss_iterate(tmp_path):
    # Plain GD with a learning rate far too large overshoots: the loss after the first steps is
    # above the start's, so "best" must return an evaluated iterate, "last" the last step's p.
    scene = cg.load_scene("gradcheck")
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    kw = dict(iterations=4, lr=0.5, method="adam", progress=False, artifacts=False)
    last = cg.optimize(pipe, out=tmp_path / "last", **kw)
    best = cg.optimize(pipe, out=tmp_path / "best", result="best", **kw)
    losses = [r["loss"] for r in best.history]
    assert [r["loss"] for r in last.history] == losses
    k = int(np.argmin(losses))
    assert np.array_equal(best.p, np.asarray(best.history[k]["p"]))
    assert best.loss == pytest.approx(losses[k], rel=1e-6)
    assert best.summary["final"]["result"] == "best"
    assert np.array_equal(last.p, np.asarray(json.loads(
        (tmp_path / "last" / "state.json").read_text())["p"]))
    with pytest.raises(cg.InputError, match="result must be one of last, best, got 'first'"):
        cg.optimize(pipe, result="first", out=tmp_path / "c")
    import tomllib

    data = tomllib.loads(scene.source_text)
    data["optimizer"] = {**data.get("optimizer", {}), "result": "first"}
    with pytest.raises(cg.SceneError, match="result must be one of last, best, got 'first'"):
        cg.parse_scene(data)


# -- multi-start ---------------------------------------------------------------------------

def test_draw_starts_is_seeded_and_inside_the_bounds():
    from cablegrad.run.optimize import draw_starts

    P = draw_starts((3, 2), 6, [0.5, 2.0], seed=3)
    assert P.shape == (6, 3, 2)
    np.testing.assert_array_equal(P[0], 0.0)  # the paper's start comes first
    assert np.all(P[1:] >= 0) and np.all(P[1:, :, 0] <= 0.5) and np.all(P[1:, :, 1] <= 2.0)
    np.testing.assert_array_equal(P, draw_starts((3, 2), 6, [0.5, 2.0], seed=3))
    assert not np.array_equal(P, draw_starts((3, 2), 6, [0.5, 2.0], seed=4))
    # Latin hypercube: each of the 5 strata of every pull ratio holds one start.
    for j in range(6):
        strata = np.floor(P[1:].reshape(5, 6)[:, j] / np.array([0.5, 2.0] * 3)[j] * 5)
        assert sorted(strata) == list(range(5))


@pytest.mark.parametrize("method", ["gd", "adam", "lbfgs"])
def test_multi_start_runs_every_start_and_keeps_the_best(tmp_path, method):
    """Four starts in lockstep: each start's log equals a single-start run from that start, and
    the result is the start of lowest final loss."""
    from cablegrad.run.optimize import draw_starts

    scene = cg.load_scene("gradcheck")
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast")
    kw = dict(iterations=3, lr=0.05, method=method, upper=0.8, progress=False,
              artifacts=False)
    r = cg.optimize(pipe, starts=4, seed=1, out=tmp_path / "multi", **kw)
    s = r.summary
    assert s["optimizer"]["starts"] == 4 and s["starts"]["count"] == 4
    rows = r.history
    assert all(len(row["starts"]["loss"]) == 4 for row in rows)
    P0 = draw_starts((2,), 4, 0.8, 1)
    np.testing.assert_allclose(rows[0]["starts"]["p"], P0)
    # Start i alone, from its own starting point, follows the same path (same losses).
    for i in range(4):
        single = [pipe.evaluate(np.asarray(row["starts"]["p"][i])) for row in rows]
        np.testing.assert_allclose([e.loss for e in single],
                                   [row["starts"]["loss"][i] for row in rows], rtol=1e-6)
        np.testing.assert_allclose(single[0].grad, rows[0]["starts"]["grad"][i], rtol=1e-6)
    # Lockstep steps: the next p of each start is its own step from its own gradient.
    if method == "gd":
        nxt = np.clip(np.asarray(rows[0]["starts"]["p"]) - 0.05 *
                      np.asarray(rows[0]["starts"]["grad"]), 0, 0.8)
        np.testing.assert_allclose(rows[1]["starts"]["p"], nxt, rtol=1e-12)
    chosen = s["starts"]["chosen"]
    assert s["starts"]["final_loss"][chosen] == min(s["starts"]["final_loss"])
    assert r.loss == pytest.approx(min(s["starts"]["final_loss"]), rel=1e-9)
    # Top-level rows follow the lowest start at each iteration.
    for row in rows:
        assert row["loss"] == min(row["starts"]["loss"])
        assert row["p"] == row["starts"]["p"][row["start"]]


def test_multi_start_result_best_and_artifacts(tmp_path):
    pipe = cg.Pipeline(example_scene(), simulator="test-linear", renderer="test-raycast")
    r = cg.optimize(pipe, starts=3, iterations=2, lr=2.0, upper=0.6, result="best",
                    out=tmp_path / "run", progress=False, render_resolution=16,
                    trajectory_frames=2)
    s = r.summary
    out = tmp_path / "run"
    assert (out / "plots" / "starts.png").is_file() and "plots/starts.png" in s["files"]
    best_of_all = min(min(row["starts"]["loss"]) for row in r.history)
    assert s["final"]["loss"] == pytest.approx(best_of_all, rel=1e-9)
    assert s["starts"]["best_loss"][s["starts"]["chosen"]] == pytest.approx(best_of_all)


def test_multi_start_needs_upper_and_checks_its_settings(tmp_path):
    pipe = cg.Pipeline(cg.load_scene("gradcheck"), simulator="test-linear",
                       renderer="test-raycast")
    with pytest.raises(cg.InputError, match=r"starts = 3 draws starting points inside \[0, "
                                            r"upper\].*set \[optimizer\] upper"):
        cg.optimize(pipe, starts=3, out=tmp_path / "a", progress=False)
    for bad, match in ((0, "starts must be an integer > 0"), (2.5, "starts must be an integer"),
                       (True, "starts must be an integer")):
        with pytest.raises(cg.InputError, match=match):
            cg.optimize(pipe, starts=bad, upper=1.0, out=tmp_path / "b", progress=False)
    with pytest.raises(cg.InputError, match="seed must be an integer >= 0"):
        cg.optimize(pipe, starts=2, seed=-1, upper=1.0, out=tmp_path / "b", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_multi_start_killed_run_resumes_to_the_same_result(tmp_path):
    args = ["run", "gradcheck", "--simulator", "test-linear", "--renderer", "test-raycast",
            "--iterations", 5, "--lr", 0.05, "--method", "adam", "--starts", 3, "--seed", 2,
            "--no-progress", "--no-artifacts"]
    full, part = tmp_path / "full", tmp_path / "part"
    # The starts are drawn inside [0, upper]: the shipped scene with an upper bound.
    text = cg.load_scene("gradcheck").source_text
    assert "[optimizer]" not in text
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(text + "\n[optimizer]\nupper = 0.7\n")
    args[1] = scene_file
    done = subprocess.run(_cli(args + ["--out", full]), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "3 starts; the result is start" in done.stdout
    proc = subprocess.Popen(_cli(args + ["--out", part], delay=0.3),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_after_two_iterations(proc, part)
    state = json.loads((part / "state.json").read_text())
    assert 1 <= state["iteration"] < 5 and np.shape(state["p"]) == (3, 2)
    rc = subprocess.run(_cli(["run", "--resume", part, "--no-progress"]), capture_output=True,
                        text=True, timeout=300)
    assert rc.returncode == 0, rc.stderr
    a = json.loads((full / "summary.json").read_text())
    b = json.loads((part / "summary.json").read_text())
    assert b["status"] == "complete" and b["iterations"] == 5
    np.testing.assert_allclose(b["final"]["p"], a["final"]["p"], rtol=1e-6, atol=1e-12)
    assert b["starts"]["chosen"] == a["starts"]["chosen"]
    np.testing.assert_allclose(b["starts"]["final_loss"], a["starts"]["final_loss"], rtol=1e-6)
    refused = subprocess.run(_cli(["run", "--resume", part, "--starts", 4]),
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode != 0 and "--starts" in refused.stderr


@pytest.mark.parametrize("args, match", [
    (["--upper", "-1"], "upper must be a number > 0"),
    (["--upper", "1,,2"], "upper must be"),
    (["--upper", "0.5,0.5,0.5"], "upper must be one number > 0 or one per cable"),
    (["--starts", "0"], "starts must be an integer > 0"),
    (["--starts", "3"], r"inside \[0, upper\].*set \[optimizer\] upper"),
    (["--starts", "2", "--upper", "1", "--seed", "-2"], "seed must be an integer >= 0"),
])
def test_cli_upper_starts_and_seed_are_checked(tmp_path, capsys, args, match):
    try:
        rc = main(["run", "gradcheck", "--simulator", "test-linear", "--renderer",
                   "test-raycast", "--iterations", "1", "--no-progress", "--no-artifacts",
                   "--out", str(tmp_path / "run"), *args])
    except SystemExit as exc:  # argparse's usage error
        rc = exc.code
    assert rc in (2, EXIT_INPUT)
    import re
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "run").exists()


def test_cli_upper_bounds_the_run(tmp_path, capsys):
    rc = main(["run", "gradcheck", "--simulator", "test-linear", "--renderer", "test-raycast",
               "--iterations", "3", "--lr", "50", "--upper", "0.05,0.02", "--no-progress",
               "--no-artifacts", "--out", str(tmp_path / "run")])
    assert rc == 0
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["optimizer"]["upper"] == [0.05, 0.02]
    assert np.all(np.asarray(s["pull_ratios"]) <= [0.05, 0.02])


def test_a_start_that_blows_up_is_dropped_and_the_others_go_on(tmp_path):
    """Starts whose rollout blows up (here: any p above 0.5) are dropped, logged and named in
    summary.json; the run finishes with the others. When every start fails, the run fails
    with each start's reason."""
    from cablegrad.run.optimize import draw_starts

    scene = cg.load_scene("gradcheck")
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast",
                       simulator_options={"nan_above": 0.5})
    P0 = draw_starts((2,), 5, 1.0, 0)
    doomed = {str(i) for i in range(5) if np.any(P0[i] > 0.5)}
    assert doomed and len(doomed) < 5
    with pytest.warns(UserWarning, match="dropped at iteration 0"):
        r = cg.optimize(pipe, starts=5, seed=0, upper=1.0, iterations=3, lr=0.01,
                        method="adam", out=tmp_path / "run", progress=False, artifacts=False)
    s = r.summary
    assert s["status"] == "complete"
    assert set(s["starts"]["failed"]) == doomed
    assert str(s["starts"]["chosen"]) not in doomed
    first = r.history[0]
    assert set(first["failed_starts"]) == doomed
    for i in range(5):
        assert (first["starts"]["loss"][i] is None) == (str(i) in doomed)
        assert (s["starts"]["final_loss"][i] is None) == (str(i) in doomed)
    # A dropped start keeps its p; the live ones move.
    np.testing.assert_array_equal([r.history[-1]["starts"]["p"][int(i)] for i in doomed],
                                  [P0[int(i)] for i in doomed])
    all_fail = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast",
                           simulator_options={"nan_above": -1.0})
    with pytest.raises(cg.SimulationError, match="every start failed: start 0: .*start 2"):
        cg.optimize(all_fail, starts=3, upper=1.0, iterations=2, out=tmp_path / "all",
                    progress=False, artifacts=False)
    assert json.loads((tmp_path / "all" / "summary.json").read_text())["status"] == "failed"


def test_result_best_keeps_a_later_failed_starts_best_iterate(tmp_path):
    """With result = "best", a start that blows up late still offers its evaluated iterates:
    start 1 (seed 5: p0 = [0.195, 0.192]) descends fastest, then its steps cross the blow-up
    threshold p > 0.5 at iteration 4; its iterate 3 stays the lowest of the run."""
    pipe = cg.Pipeline(cg.load_scene("gradcheck"), simulator="test-linear",
                       renderer="test-raycast", simulator_options={"nan_above": 0.5})
    with pytest.warns(UserWarning, match="start 1 dropped at iteration 4"):
        r = cg.optimize(pipe, starts=2, seed=5, upper=1.0, iterations=5, lr=0.1,
                        method="adam", result="best", out=tmp_path / "run", progress=False,
                        artifacts=False)
    s = r.summary
    losses = np.array([row["starts"]["loss"] for row in r.history], dtype=float)
    assert np.isnan(losses[4, 1]) and not np.isnan(losses[:4, 1]).any()
    assert s["starts"]["failed"].keys() == {"1"} and s["starts"]["chosen"] == 1
    assert np.nanargmin(losses) == 3 * 2 + 1  # iteration 3, start 1
    assert r.loss == pytest.approx(np.nanmin(losses), rel=1e-9)
    np.testing.assert_allclose(r.p, r.history[3]["starts"]["p"][1])
