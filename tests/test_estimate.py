"""``cablegrad run SCENE --estimate`` (:mod:`cablegrad.run.estimate`): the expected time of one
iteration from two short timed rollouts, for one start or a batch of starts."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.chain.pipeline import Pipeline
from cablegrad.run.estimate import estimate, format_estimate


@pytest.fixture(scope="module")
def scene():
    return cg.load_scene("example")


def test_estimate_extrapolates_the_two_timed_lengths_to_the_scene(scene):
    e = estimate(scene, simulator="torch", renderer="torch", steps=10, repeats=1)
    full = int(round(scene.simulation.duration / scene.simulation.dt))
    assert (e["steps"], e["frames"], e["timed_steps"], e["starts"]) == (
        full, len(scene.simulation.frame_times), [10, 30], 1)
    assert e["sim_per_step_s"] >= 0 and e["sim_fixed_s"] >= 0 and e["render_per_frame_s"] > 0
    assert e["simulate_s"] == pytest.approx(e["sim_fixed_s"] + e["sim_per_step_s"] * full)
    assert e["iteration_s"] == pytest.approx(e["simulate_s"] + e["render_per_frame_s"]
                                             * e["frames"])
    assert e["run_s"] == pytest.approx(e["iteration_s"] * scene.optimizer.iterations)
    assert (e["simulator"], e["renderer"]) == ("torch", "torch")
    text = format_estimate(e)
    assert "expected time per iteration" in text and "starts" not in text


def test_estimate_of_several_starts_times_one_batch_of_them(scene, monkeypatch):
    batches = []
    original = Pipeline.forward_batch

    def counting(self, P):
        batches.append(np.shape(P)[0])
        return original(self, P)

    monkeypatch.setattr(Pipeline, "forward_batch", counting)
    e = estimate(scene, simulator="torch", renderer="torch", steps=10, repeats=1, starts=3)
    # one warm-up and one timed batch at the shorter length, one timed at the longer
    assert batches == [3, 3, 3] and e["starts"] == 3
    assert "3 starts, timed as one batch of 3" in format_estimate(e)


@pytest.mark.parametrize("starts", [0, -2, 1.5, True, "3"])
def test_estimate_refuses_a_bad_number_of_starts(scene, starts):
    with pytest.raises(cg.InputError, match="starts must be a whole number >= 1"):
        estimate(scene, steps=10, repeats=1, starts=starts)


def test_estimate_refuses_a_batch_over_the_budget_before_timing(scene, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("a pipeline was built")

    monkeypatch.setattr("cablegrad.chain.pipeline.Pipeline.__init__", never)
    with pytest.raises(cg.InputError, match=r"a batch of 100000 members: .* x 100000 batch "
                                            r"members needs"):
        estimate(scene, starts=100000)


def test_cli_estimate_prints_and_writes_no_run_folder(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cablegrad", "run", "example", "--estimate",
                        "--simulator", "torch", "--starts", "2", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "estimate for example: torch simulator" in r.stdout
    assert "2 starts, timed as one batch of 2" in r.stdout
    assert "expected time per iteration" in r.stdout
    assert not out.exists()
