"""A failed forward at a trial p does not end an optimisation: the trial is rejected, the step
halved back toward the last good iterate (at most ``max_step_halvings`` times), the rejection
recorded in the run folder, the optimiser's memory left as the last good iterate made it; a run
interrupted mid-retry resumes to the uninterrupted result, and past the bound the run ends with
an error naming the iteration, p and the cause (docs/running.md "Failed steps")."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.run.folder import RunFolderError
from cablegrad.run.optimize import ADAM_BETAS, StepRejected

HERE = Path(__file__).parent
import pipeline_doubles as doubles  # noqa: E402

#: The linear double's p1 climbs 0, 0.046, 0.113, 0.208, 0.323, ... under GD at lr 50 (Adam at
#: lr 0.1: steps of 0.1) on the gradcheck scene: a pose "without equilibrium" above 0.25 is hit
#: by full steps from iteration 3 or 4 on.
FAIL_ABOVE = 0.25
SETTINGS = {"gd": 50.0, "adam": 0.1, "lbfgs": 50.0}
#: Iterations before the runs press so close to the boundary that 6 halvings are not enough
#: (that case: test_past_the_bound_...).
ITERATIONS = {"gd": 6, "adam": 5, "lbfgs": 6}


@pytest.fixture(autouse=True, scope="module")
def _doubles():
    name = doubles.register_doubles()
    yield
    cg.unregister(name)


def pipeline(fail_above=FAIL_ABOVE, **options):
    return cg.Pipeline(cg.load_scene("gradcheck"), simulator="test-linear",
                       renderer="test-raycast",
                       simulator_options={"fail_above": fail_above, **options})


def run(out, method="gd", pipe=None, **kw):
    kw = {"iterations": ITERATIONS[method], "lr": SETTINGS[method], "method": method,
          "progress": False, "artifacts": False, **kw}
    return cg.optimize(pipe or pipeline(), out=out, **kw)


def numbers(history):
    return [(r["loss"], r["p"], r["grad"], [t["p"] for t in r.get("rejected", [])])
            for r in history]


@pytest.mark.parametrize("method", ["gd", "adam", "lbfgs"])
def test_a_run_steps_around_a_failed_forward(tmp_path, method):
    with pytest.warns(StepRejected, match=r"iteration \d+: the forward at p = .* failed \(no "
                                          r"equilibrium \(test double.*step halved \(1 of at "
                                          r"most 6\)"):
        r = run(tmp_path / "run", method)
    assert r.summary["status"] == "complete" and len(r.history) == ITERATIONS[method]
    rows = [row for row in r.history if row.get("rejected")]
    assert rows, "the steps never crossed the failing region: the test tests nothing"
    # Every evaluated iterate is a good one; the run got closer to the boundary than a full
    # step from the last iterate before it.
    assert np.max([row["p"] for row in r.history]) <= FAIL_ABOVE
    assert np.max([row["p"] for row in r.history]) > 0.2
    for row in rows:
        k = row["iteration"]
        good = np.asarray(r.history[k - 1]["p"])
        for j, trial in enumerate(row["rejected"]):
            assert np.max(trial["p"]) > FAIL_ABOVE and "no equilibrium" in trial["error"]
            assert trial["seconds"] >= 0
            if j and method != "lbfgs":   # each trial halves the last one's step
                np.testing.assert_allclose(np.asarray(trial["p"]) - good,
                                           (np.asarray(row["rejected"][j - 1]["p"]) - good) / 2,
                                           rtol=1e-12, atol=1e-15)
        if method != "lbfgs":  # the accepted p: the last rejected trial's step halved
            np.testing.assert_allclose(np.asarray(row["p"]) - good,
                                       (np.asarray(row["rejected"][-1]["p"]) - good) / 2,
                                       rtol=1e-12, atol=1e-15)
    assert r.summary["rejected_steps"] == [[row["iteration"], len(row["rejected"])]
                                           for row in rows]
    logged = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text()
              .splitlines()]
    assert [row.get("rejected") for row in logged] == [row.get("rejected") for row in r.history]
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert "retry" not in state
    if method == "adam":
        # The moments hold the gradients of the evaluated iterates only: a rejected trial
        # added none (and did not advance t).
        b1, b2 = ADAM_BETAS
        m = v = np.zeros(2)
        for row in r.history:
            g = np.asarray(row["grad"])
            m, v = b1 * m + (1 - b1) * g, b2 * v + (1 - b2) * g**2
        assert state["adam"]["t"] == len(r.history)
        np.testing.assert_allclose(state["adam"]["m"], m, rtol=1e-12)
        np.testing.assert_allclose(state["adam"]["v"], v, rtol=1e-12)


@pytest.mark.parametrize("method", ["gd", "adam", "lbfgs"])
def test_a_run_interrupted_mid_retry_resumes_to_the_uninterrupted_result(tmp_path, method):
    reference = run(tmp_path / "ref", method)
    pipe = pipeline()
    seen = {"failures": 0}

    def evaluate(p, **kw):
        if seen["failures"] == 1:    # the first halved trial: interrupted before it ends
            raise KeyboardInterrupt
        try:
            return type(pipe).evaluate(pipe, p, **kw)
        except cg.SimulationError:
            seen["failures"] += 1
            raise

    pipe.evaluate = evaluate
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt), pytest.warns(StepRejected):
        run(out, method, pipe=pipe)
    state = json.loads((out / "state.json").read_text())
    assert state["retry"]["halvings"] == 1 and len(state["retry"]["rejected"]) == 1
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    with pytest.warns(StepRejected):
        resumed = cg.resume(out, progress=False)
    assert numbers(resumed.history) == numbers(reference.history)
    assert resumed.p.tolist() == reference.p.tolist() and resumed.loss == reference.loss


def test_past_the_bound_the_run_ends_clearly_and_resumes_with_a_lower_rate(tmp_path):
    out = tmp_path / "run"
    # lr 2000: GD's first step lands far above 0.25; two halvings are not enough.
    with pytest.raises(cg.SimulationError, match=(
            r"^no equilibrium \(test double: a pull ratio above 0.25; p = .*\) at iteration 1, "
            r"p = \[0\.0, [0-9.]+\], after the step from iteration 0's p = \[0\.0, 0\.0\] was "
            r"halved 2 times, every trial failing \(max_step_halvings = 2; .*learning rate "
            r"2000 is probably too large.*cablegrad run --resume .* --lr 200.*raise "
            r"\[optimizer\] max_step_halvings\. The run folder .* keeps the 1 iterations")):
        with pytest.warns(StepRejected):
            run(out, lr=2000.0, max_step_halvings=2)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "at iteration 1" in s["error"]
    state = json.loads((out / "state.json").read_text())
    assert state["iteration"] == 1 and state["retry"]["halvings"] == 2
    trials = [t["p"][1] for t in state["retry"]["rejected"]]
    assert trials[0] > 4 * FAIL_ABOVE and trials[1] == pytest.approx(trials[0] / 2)
    assert state["p"][1] == pytest.approx(trials[0] / 4)   # the last trial: failed too
    # The folder is resumable: a lower rate redoes iteration 0's step, nothing rejected yet.
    r = cg.resume(out, progress=False, lr=1.0)
    assert r.summary["status"] == "complete" and len(r.history) == 6
    assert "rejected" not in r.history[1]
    # 0: the first failure ends the run, as before this option.
    with pytest.raises(cg.SimulationError, match=r"at iteration 1, p = .*: the learning rate "):
        run(tmp_path / "zero", lr=2000.0, max_step_halvings=0)


def test_a_failed_starting_point_or_batch_ends_the_run_at_once(tmp_path):
    with pytest.raises(cg.SimulationError, match=r"at iteration 0, p = \[0\.0, 0\.0\] \(the "
                                                 r"starting point: there is no earlier iterate"):
        run(tmp_path / "a", pipe=pipeline(fail_above=-1.0))
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["status"] == "failed"


@pytest.mark.parametrize("value", [-1, 1.5, "3", True])
def test_max_step_halvings_is_checked_like_every_setting(tmp_path, value, capsys):
    with pytest.raises(cg.InputError, match="max_step_halvings"):
        run(tmp_path / "a", max_step_halvings=value)
    scene = tmp_path / "s.toml"
    scene.write_text(cg.load_scene("gradcheck").source_text.replace(
        "[objective]", f"[optimizer]\nmax_step_halvings = {json.dumps(value)}\n\n[objective]", 1))
    with pytest.raises(cg.SceneError, match=r"\[optimizer\]: max_step_halvings must be an "
                                            r"integer >= 0, got"):
        cg.load_scene(scene)


def test_a_damaged_retry_in_state_json_is_refused(tmp_path):
    out = tmp_path / "run"
    run(out, iterations=2, pipe=pipeline(fail_above=10.0))
    path = out / "state.json"
    state = json.loads(path.read_text())
    state["stopped"] = None
    for bad in ({"halvings": 2, "rejected": []}, {"halvings": 0, "rejected": []}, [1],
                {"halvings": True, "rejected": [{}]}):
        path.write_text(json.dumps({**state, "retry": bad}))
        before = path.read_bytes()
        with pytest.raises(RunFolderError, match="retry must hold halvings"):
            cg.resume(out, progress=False)
        assert path.read_bytes() == before


def test_a_blown_up_rollout_and_a_non_finite_loss_are_stepped_around_too(tmp_path):
    """Every simulator's failure: a rollout returning NaN (the pipeline's SimulationError, as a
    dynamic simulator that blows up) and a loss that overflows (no exception at all)."""
    r = run(tmp_path / "nan", pipe=pipeline(fail_above=None, nan_above=FAIL_ABOVE))
    rejected = [t for row in r.history for t in row.get("rejected", [])]
    assert rejected and all("non-finite node positions" in t["error"] for t in rejected)
    assert r.summary["status"] == "complete"
    pipe = pipeline(fail_above=None)
    calls = []

    def overflowing(p, **kw):
        calls.append(1)
        ev = type(pipe).evaluate(pipe, p, **kw)
        return dataclasses.replace(ev, loss=float("inf")) if len(calls) == 3 else ev

    pipe.evaluate = overflowing
    with pytest.warns(StepRejected, match="iteration 2: .*the loss became non-finite"):
        r = run(tmp_path / "inf", pipe=pipe)
    assert len(r.history[2]["rejected"]) == 1
    assert r.history[2]["rejected"][0]["error"].startswith("the loss became non-finite (loss inf")
    assert np.isfinite([row["loss"] for row in r.history]).all()
