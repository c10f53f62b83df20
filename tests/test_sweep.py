"""``cablegrad sweep`` on Ray Tune (docs/sweeps.md): a small sweep of the example scene on a
local Ray with two CPUs, a sweep killed with SIGKILL after its first finished trial and resumed,
and the input refused before Ray starts (unknown keys, metrics, distributions, Ray missing, an
unreachable cluster). Trials are short: 2 iterations of a 0.1 s rollout at 12 px."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cablegrad.cli.main import main
from cablegrad.run import sweep as sw
from cablegrad.scene.file import shipped_scenes, tomllib

ROOT = Path(__file__).resolve().parents[1]

# A short, coarse version of the example task for every trial.
LIGHT = """
[set]
"optimizer.iterations" = 2
"simulation.duration" = 0.1
"render.resolution" = 12

[run]
cpus_per_trial = 1
render_resolution = 16
trajectory_frames = 2
"""


def _sweep_file(tmp_path: Path, search: str, *, name="t", metric="ball.target_distance",
                extra: str = LIGHT) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\n[scene]\nfile = "example"\n[tune]\nmetric = "{metric}"\n'
                    f"{extra}\n[search]\n{search}\n")
    return path


def _no_ray(monkeypatch):
    """Make starting Ray fail the test: what is refused must be refused before it."""
    def refuse(*args, **kwargs):
        raise AssertionError("Ray was started for input that should have been refused")

    monkeypatch.setattr(sw, "connect", refuse)


# ----------------------------------------------------------------------------- without Ray


def test_unknown_key_is_refused_before_ray_starts_with_the_valid_keys(tmp_path, monkeypatch,
                                                                       capsys):
    _no_ray(monkeypatch)
    path = _sweep_file(tmp_path, '"optimizer.lrr" = { grid = [1.0, 2.0] }')
    with pytest.raises(sw.SweepError) as err:
        sw.run_sweep(path, out=tmp_path / "out")
    msg = str(err.value)
    assert "'optimizer.lrr' is not a key of scene 'example'" in msg
    assert "did you mean optimizer.lr?" in msg
    for valid in ("optimizer.{", "objective.{", "objects.ball.{", "center",
                  "robot.params.{", "cable_stiffness", "material.{", "mass_damping"):
        assert valid in msg
    assert not (tmp_path / "out").exists()
    # The command line: one line, exit code 3, no folder.
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 3
    assert "is not a key of scene" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("search, metric, expected", [
    ('"cables.*.stiffness" = { grid = [50.0, 100.0] }', "loss",
     "cables come from its robot generator"),
    ('"objects.cup.center" = { choice = [[0.0, 0.0, 0.0]] }', "loss", "not a key of scene"),
    ('"optimizer.lr" = { uniform = [2.0, 1.0] }', "loss", "low < high"),
    ('"optimizer.lr" = { loguniform = [0.0, 1.0] }', "loss", "loguniform needs low > 0"),
    ('"optimizer.lr" = [1.0, 2.0]', "loss", "give one distribution"),
    ('"optimizer.lr" = { grid = [] }', "loss", "non-empty list"),
    ('"optimizer.lr" = { grid = [1.0] }', "ball.distance", "its metrics: loss, "
                                                          "ball.target_distance"),
    ('"optimizer.lr" = { grid = [1.0] }', "cup.target_distance", "is not a metric"),
])
def test_bad_sweep_files_are_refused_before_ray_starts(tmp_path, monkeypatch, search, metric,
                                                       expected):
    _no_ray(monkeypatch)
    path = _sweep_file(tmp_path, search, metric=metric)
    with pytest.raises(sw.SweepError) as err:
        sw.run_sweep(path, out=tmp_path / "out")
    assert expected in str(err.value)
    assert not (tmp_path / "out").exists()


def test_keys_cover_the_scene_settings_and_overrides_land_where_they_name(tmp_path):
    data = tomllib.loads((ROOT / "core/data/scenes/example.toml").read_text())
    data["cables"] = [{"via_points": [[0, -0.01, 0], [0, -0.09, 0]]},
                      {"name": "back", "via_points": [[0, -0.01, 0.005], [0, -0.09, 0.005]]}]
    keys = sw.scene_keys(data)
    for key in ("objective.alpha", "optimizer.keyframes", "material.mass_damping",
                "render.resolution", "cables.0.stiffness", "cables.*.stiffness",
                "objects.ball.center", "objects.ball.contact.stiffness", "robot.params.cells"):
        assert key in keys
    sw.check_key("objects.0.radius", data, keys)  # an object by index, as by name
    out = sw.apply_overrides(data, {"cables.*.stiffness": 50.0, "cables.1.damping": 0.5,
                                    "objects.0.center": [0.0, -0.08, 0.0],
                                    "objective.options.margin": 0.01})
    assert [c["stiffness"] for c in out["cables"]] == [50.0, 50.0]
    assert out["cables"][1]["damping"] == 0.5 and "damping" not in out["cables"][0]
    assert out["objects"][0]["center"] == [0.0, -0.08, 0.0]
    assert out["objective"]["options"] == {"margin": 0.01}
    assert "stiffness" not in data["cables"][0]  # the base document is left alone


def test_trial_scene_files_read_back_equal_to_their_documents():
    """A trial's run folder keeps its scene as written by dump_toml; --resume parses it."""
    for name in shipped_scenes():
        doc = tomllib.loads((ROOT / f"core/data/scenes/{name}.toml").read_text())
        assert tomllib.loads(sw.dump_toml(doc, "a header\nof two lines")) == doc


def test_trial_pictures_follow_the_scene_unless_the_sweep_sets_their_size(tmp_path):
    """[run] render_resolution: by default None, so each trial's optimize() takes the scene's
    [render] snapshot_resolution (as `cablegrad run` does); set, it wins."""
    bare = _sweep_file(tmp_path, '"optimizer.lr" = { grid = [1.0, 2.0] }', name="bare", extra="")
    assert sw.load_sweep(bare).run["render_resolution"] is None
    sized = _sweep_file(tmp_path, '"optimizer.lr" = { grid = [1.0, 2.0] }', name="sized")
    assert sw.load_sweep(sized).run["render_resolution"] == 16


def test_ray_missing_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    path = _sweep_file(tmp_path, '"optimizer.lr" = { grid = [50.0, 100.0] }')
    with pytest.raises(sw.SweepError, match=r'pip install "cablegrad\[sweep\]"'):
        sw.run_sweep(path, out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_import_cablegrad_and_plugins_do_not_import_ray():
    # main builds every subcommand's parser, sweep's included.
    code = ("import sys, cablegrad; from cablegrad.cli.main import main; main(['plugins']); "
            "import cablegrad.cli.sweep, cablegrad.run.sweep; "
            "assert 'ray' not in sys.modules, 'ray was imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr


def test_unreachable_address_is_one_clear_error(tmp_path, capsys):
    pytest.importorskip("ray.tune")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = _sweep_file(tmp_path, '"optimizer.lr" = { grid = [50.0] }')
    code = main(["sweep", str(path), "--out", str(tmp_path / "out"), "--address",
                 f"127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert code == 3
    assert f"cannot join the Ray cluster at --address 127.0.0.1:{port}: nothing answers" in err
    assert "ray start --head" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- on a local Ray


def _rows(folder: Path) -> list[dict]:
    with open(folder / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_four_trial_sweep_on_a_local_ray_writes_its_table(tmp_path):
    pytest.importorskip("ray.tune")
    import ray

    # A negative radius is refused by the scene: those two trials fail with its message and
    # the sweep goes on.
    path = _sweep_file(tmp_path, '"optimizer.lr" = { grid = [60.0, 150.0] }\n'
                                 '"objects.ball.radius" = { grid = [0.008, -0.01] }')
    out = tmp_path / "sweep"
    done = sw.run_sweep(path, out=out, num_cpus=2, max_concurrent=2, say=lambda s: None)
    assert not ray.is_initialized()  # the local Ray is shut down at the end
    rows = _rows(out)
    assert len(rows) == 4
    assert {r["status"] for r in rows if json.loads(r["objects.ball.radius"]) > 0} == \
        {"complete"}
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 2 and all("radius must be a number > 0" in r["error"] for r in failed)
    assert all(r["run_folder"] == "" for r in failed)
    for r in rows:
        if r["status"] == "complete":
            folder = out / r["run_folder"]
            summary = json.loads((folder / "summary.json").read_text())
            assert summary["status"] == "complete" and summary["iterations"] == 2
            assert float(r["loss"]) == summary["final"]["loss"]
            assert float(r["ball.target_distance"]) == \
                summary["metrics"]["ball"]["target_distance"]
            run = json.loads((folder / "run.json").read_text())
            assert run["optimizer"]["lr"] == json.loads(r["optimizer.lr"])
            assert "optimizer.lr" in (folder / "scene.toml").read_text()
    md = (out / "results.md").read_text()
    assert md.count("| complete |") == 2 and md.count("| failed |") == 2
    assert "radius must be a number > 0" in md
    best = json.loads((out / "best.json").read_text())
    assert best["trial"] == done["best"]["trial"]
    assert (out / best["run_folder"] / "summary.json").is_file()
    assert f"Best (min ball.target_distance): trial {best['trial']}" in md
    assert (out / "plots/metric.png").stat().st_size > 1000
    assert (out / "sweep.toml").read_text() == path.read_text()


def _wait_for_first_trial(folder: Path, proc, timeout=150.0) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for record in sorted((folder / "trials").glob("*.json")):
            try:
                if json.loads(record.read_text())["status"] == "complete":
                    return record
            except (OSError, ValueError, KeyError):
                pass
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.3)
    raise AssertionError("no trial finished in time")


def test_sweep_killed_after_its_first_trial_resumes_without_repeating_it(tmp_path):
    pytest.importorskip("ray.tune")
    path = _sweep_file(tmp_path, '"optimizer.lr" = { grid = [60.0, 150.0] }\n'
                                 '"objects.ball.center" = { grid = [[0.035, -0.085, 0.0], '
                                 '[0.03, -0.09, 0.0]] }', name="killed")
    out = tmp_path / "sweep"
    # Its own session, so that what Ray leaves of the killed sweep (its agents) goes too.
    proc = subprocess.Popen([sys.executable, "-m", "cablegrad", "sweep", str(path), "--out",
                             str(out), "--cpus", "2", "--max-concurrent", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        first = _wait_for_first_trial(out, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        time.sleep(1.0)
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # Ray's agents of that session, if any
        except ProcessLookupError:
            pass
    assert not (out / "results.csv").exists()
    record_text, record_mtime = first.read_text(), first.stat().st_mtime_ns
    run_folder = out / json.loads(record_text)["run_folder"]
    summary_mtime = (run_folder / "summary.json").stat().st_mtime_ns

    done = sw.run_sweep(resume=out, num_cpus=2, say=lambda s: None)
    rows = _rows(out)
    assert len(rows) == 4 and {r["status"] for r in rows} == {"complete"}
    assert len({(r["optimizer.lr"], r["objects.ball.center"]) for r in rows}) == 4
    assert len(list((out / "runs").iterdir())) == 4
    # The finished trial was not run again: its record and run folder are untouched.
    assert first.read_text() == record_text and first.stat().st_mtime_ns == record_mtime
    assert (run_folder / "summary.json").stat().st_mtime_ns == summary_mtime
    for r in rows:
        log = (out / r["run_folder"] / "log.jsonl").read_text().splitlines()
        assert [json.loads(line)["iteration"] for line in log] == [0, 1]
    assert done["best"]["trial"] in {r["trial"] for r in rows}
