"""Hostile inputs against the run folder's guarantees (docs/running.md, "What a run folder
guarantees"): names that would write outside it, a second writer, kills at any moment, a
damaged log, failures of every kind, Ctrl-C and options --resume cannot honour. Each case
asserts the exact outcome: the error's class and message, the files left, and where a run is
finished after a kill or a failure, a result bitwise identical to an uninterrupted run's.

Everything runs on the fast test doubles (simulator "test-linear", renderer "test-raycast").
"""

from __future__ import annotations

import dataclasses
import errno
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
import tomllib

import cablegrad as cg
import cablegrad.run.folder as folder_mod
from cablegrad.cli.main import EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED, main
from cablegrad.run.folder import RunFailed, RunFolderError, acquire_lock, inside

HERE = Path(__file__).parent
import pipeline_doubles as doubles  # noqa: E402

SIM, REN = "test-linear", "test-raycast"
ITER, LR = 6, 0.05


@pytest.fixture(autouse=True, scope="module")
def _doubles():
    name = doubles.register_doubles()
    yield
    cg.unregister(name)


def pipeline(scene=None, **options):
    return cg.Pipeline(scene or cg.load_scene("gradcheck"), simulator=SIM, renderer=REN,
                       simulator_options=options or None)


def run(out, pipe=None, **kw):
    kw = {"iterations": ITER, "lr": LR, "progress": False, "artifacts": False, **kw}
    return cg.optimize(pipe or pipeline(), out=out, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run: what every killed, failed or damaged-then-finished run must equal."""
    return run(tmp_path_factory.mktemp("ref") / "run")


def numbers(out: Path) -> dict:
    """What must be bitwise identical: the log's losses, p and gradients and the final result."""
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    s = json.loads((out / "summary.json").read_text())
    return {"rows": [(r["iteration"], r["loss"], r["p"], r["grad"]) for r in rows],
            "final": s["final"], "status": s["status"]}


def assert_same_as_reference(out: Path, reference):
    assert numbers(out) == numbers(reference.out)


def outside_files(tmp_path: Path, out: Path) -> list[str]:
    """Files under tmp_path that are not in the run folder `out`."""
    return sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")
                  if p.is_file() and out not in p.parents)


# ---------------------------------------------------------------------------- names


def scene_with(**changes):
    """The gradcheck scene's TOML document with (dotted path -> value) changes."""
    data = tomllib.loads(cg.load_scene("gradcheck").source_text)
    for path, value in changes.items():
        target = data
        *head, last = path.split(".")
        for key in head:
            target = target[int(key)] if key.isdigit() else target[key]
        target[last] = value
    return data


@pytest.mark.parametrize("where, name, fragment", [
    ("objects.0.name", "../evil", "object name '../evil' cannot be used: it contains '/'"),
    ("objects.0.name", "/tmp/abs", "object name '/tmp/abs' cannot be used: it contains '/'"),
    ("objects.0.name", "a\\b", "cannot be used: it contains '\\\\'"),
    ("objects.0.name", "ball\x00", "contains the control character '\\x00' (U+0000)"),
    ("objects.0.name", "x" * 300, "it has 300 characters, more than 100"),
    ("objects.0.name", "", "[[objects]]: name must be a non-empty string, got ''"),
    ("objects.0.name", "..", "object name '..' cannot be used: it starts with '.'"),
    ("objects.0.name", "C:evil", "it contains ':'"),
    ("objects.0.name", "con", "'con' is a device name on Windows"),
    ("objects.0.name", "ball ", "it starts or ends with white space"),
    ("name", "../../escape", "scene name '../../escape' cannot be used: it contains '/'"),
    ("name", "two\nlines", "scene name 'two\\nlines' cannot be used: it contains the control"),
    ("cables.0.name", "a/b", "cable 0: cable name 'a/b' cannot be used: it contains '/'"),
])
def test_names_that_would_leave_the_folder_are_refused_when_read(where, name, fragment):
    with pytest.raises(cg.SceneError) as exc:
        cg.parse_scene(scene_with(**{where: name}))
    assert fragment in str(exc.value)
    if "cannot be used" in fragment:
        assert "becomes a file name in the run folder" in str(exc.value)
        assert str(exc.value).endswith("; rename it")


def test_names_differing_only_in_case_are_refused():
    data = scene_with(**{"objects.0.name": "Ball"})
    data["objects"].append({**data["objects"][0], "name": "ball"})
    with pytest.raises(cg.SceneError, match="'Ball' and 'ball' differ only in letter case"):
        cg.parse_scene(data)


def test_a_scene_file_whose_stem_is_not_a_name_says_so(tmp_path):
    path = tmp_path / ".hidden.toml"
    text = cg.load_scene("gradcheck").source_text.replace('name = "gradcheck"\n', "", 1)
    path.write_text(text)
    with pytest.raises(cg.SceneError, match=r"its name is the file's stem\): scene name "
                                             r"'.hidden' cannot be used: it starts with '.'"):
        cg.load_scene(path)


def test_unicode_names_are_kept():
    scene = cg.parse_scene(scene_with(**{"objects.0.name": "球 ball-1"}))
    assert [o.name for o in scene.objects][0] == "球 ball-1"


def test_a_python_built_scene_with_a_bad_object_name_is_refused_before_any_file(tmp_path):
    scene = cg.load_scene("gradcheck")
    scene.objects = [dataclasses.replace(scene.objects[0], name="../../outside", _cache={})]
    with pytest.raises(cg.SceneError, match="object 0: object name '../../outside' cannot"):
        run(tmp_path / "run", pipeline(scene), artifacts=True)
    assert list(tmp_path.iterdir()) == []


def test_a_python_built_scene_name_is_checked_for_the_default_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = cg.load_scene("gradcheck")
    scene.name = "../escaped"
    with pytest.raises(cg.SceneError, match="scene name '../escaped' cannot be used"):
        cg.optimize(pipeline(scene), iterations=1, progress=False, artifacts=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("relative", ["/etc/passwd", "../x.png", "plots/../../x.png", ""])
def test_inside_refuses_paths_that_leave_the_folder(tmp_path, relative):
    with pytest.raises(RunFolderError, match="refusing to write"):
        inside(tmp_path, relative)


def test_a_symlink_in_the_folder_pointing_outside_is_refused(tmp_path):
    from cablegrad.run.artifacts import write_convergence_plots

    out, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "plots").symlink_to(elsewhere)
    rows = [{"iteration": 0, "loss": 1.0, "p": [0.0], "grad": [1.0]}]
    with pytest.raises(RunFolderError, match="resolves to .*elsewhere, outside the run folder"):
        write_convergence_plots(out, rows, ["c"])
    assert list(elsewhere.iterdir()) == []


def test_an_artifact_writer_given_a_bad_name_writes_nothing_outside(tmp_path):
    from cablegrad.run.artifacts import write_distance_maps

    out = tmp_path / "run"
    out.mkdir()
    with pytest.raises(RunFolderError, match="refusing to write 'distance_maps/../../x.png'"):
        write_distance_maps(out, {"../../x": _FakeImages()}, {"../../x": _FakeImages()})
    assert outside_files(tmp_path, out) == []


class _FakeImages:
    robot_depth = robot_mask = np.zeros((1, 6, 2, 2))
    object_depth = np.zeros((6, 2, 2))
    object_mask = np.ones((6, 2, 2), bool)

    def __init__(self):
        self.robot_mask = np.ones((1, 6, 2, 2), bool)


# ---------------------------------------------------------------------------- the lock


def test_a_folder_in_use_is_refused_naming_the_holder(tmp_path, reference):
    out = tmp_path / "run"
    run(out, iterations=2)
    lock = acquire_lock(out)
    try:
        with pytest.raises(RunFolderError) as exc:
            cg.resume(out, progress=False)
        assert f"is in use by PID {os.getpid()} on host" in str(exc.value)
        assert " since 20" in str(exc.value)
        assert len((out / "log.jsonl").read_text().splitlines()) == 2  # nothing changed
    finally:
        lock.release()
    assert not (out / "run.lock").exists()


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_note(tmp_path, reference):
    out = tmp_path / "run"
    run(out, iterations=ITER)
    state = json.loads((out / "state.json").read_text())
    (out / "run.lock").write_text(json.dumps({"pid": 999999, "host": "gone", "since": "then"}))
    with pytest.warns(folder_mod.RunFolderNote, match="left by PID 999999 on host gone since "
                                                      "then.*no longer running"):
        cg.resume(out, progress=False)
    assert json.loads((out / "state.json").read_text()) == state
    assert not (out / "run.lock").exists()
    assert_same_as_reference(out, reference)


def test_the_lock_is_released_on_error_and_on_ctrl_c(tmp_path, monkeypatch):
    bad = pipeline(nan_above=1.0)
    with pytest.raises(cg.SimulationError):
        run(tmp_path / "a", bad, lr=1000.0)
    assert not (tmp_path / "a" / "run.lock").exists()
    pipe = pipeline()
    calls = []

    def interrupted(p, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return type(pipe).evaluate(pipe, p, **kw)

    monkeypatch.setattr(pipe, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b", pipe)
    assert not (tmp_path / "b" / "run.lock").exists()
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert s["status"] == "interrupted" and "during iteration 2" in s["error"]
    assert s["error"].endswith(f"resume with cablegrad run --resume {tmp_path / 'b'}")


# ---------------------------------------------------------------------------- creation


def test_a_kill_before_the_first_state_leaves_nothing_and_a_rerun_works(tmp_path, monkeypatch,
                                                                      reference):
    out = tmp_path / "run"

    def killed(*args):
        raise KeyboardInterrupt  # stands for a kill between building the folder and renaming

    monkeypatch.setattr(folder_mod.os, "rename", killed)
    with pytest.raises(KeyboardInterrupt):
        run(out)
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []   # neither the folder nor its hidden sibling
    with pytest.raises(RunFolderError, match="no such folder \\(a run killed before its first "
                                             "state leaves none"):
        cg.resume(out)
    run(out)
    assert_same_as_reference(out, reference)


def test_an_abandoned_sibling_is_removed_and_a_live_one_kept(tmp_path, monkeypatch):
    monkeypatch.setattr(folder_mod, "ABANDONED_AFTER_S", 0.0)
    dead, live = tmp_path / ".cablegrad-new-dead", tmp_path / ".cablegrad-new-live"
    for p in (dead, live):
        p.mkdir()
        (p / "run.lock").write_text("{}")
    held = acquire_lock(live)
    try:
        run(tmp_path / "run", iterations=1)
        assert not dead.exists() and live.is_dir()
    finally:
        held.release()


def test_an_existing_empty_folder_is_accepted(tmp_path, reference):
    out = tmp_path / "run"
    out.mkdir()
    run(out)
    assert_same_as_reference(out, reference)


def test_the_same_out_twice_is_refused_pointing_at_resume(tmp_path):
    run(tmp_path / "run", iterations=1)
    with pytest.raises(RunFolderError, match="already holds files; pass --resume"):
        run(tmp_path / "run")


def test_read_only_location_is_a_clear_error(tmp_path, monkeypatch):
    def read_only(*args, **kw):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path))

    monkeypatch.setattr(folder_mod.tempfile, "mkdtemp", read_only)
    with pytest.raises(RunFolderError, match="cannot create the run folder .*run: Read-only "
                                             "file system"):
        run(tmp_path / "run")
    assert list(tmp_path.iterdir()) == []


def test_resume_of_a_folder_that_is_not_a_run_writes_nothing_there(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunFolderError, match="is not a run folder \\(no run.json\\)"):
        cg.resume(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


# ---------------------------------------------------------------------------- the log


@pytest.fixture
def stopped_run(tmp_path):
    """A run folder stopped after 3 of 6 iterations."""
    out = tmp_path / "run"
    run(out, iterations=3)
    info = json.loads((out / "run.json").read_text())
    info["optimizer"]["iterations"] = ITER
    (out / "run.json").write_text(json.dumps(info))
    return out


def lines(out):
    return (out / "log.jsonl").read_text().splitlines(keepends=True)


def test_a_corrupt_line_in_the_middle_is_refused_naming_it(stopped_run):
    text = lines(stopped_run)
    text[1] = text[1].replace(",", ";", 1)
    (stopped_run / "log.jsonl").write_text("".join(text))
    before = (stopped_run / "log.jsonl").read_bytes()
    with pytest.raises(RunFolderError, match="log.jsonl: line 2 of 3 is not valid JSON"):
        cg.resume(stopped_run, progress=False)
    assert (stopped_run / "log.jsonl").read_bytes() == before


def test_a_line_without_its_numbers_is_refused_naming_it(stopped_run):
    text = lines(stopped_run)
    text[1] = text[1].replace('"loss"', '"lost"', 1)
    (stopped_run / "log.jsonl").write_text("".join(text))
    with pytest.raises(RunFolderError, match="log.jsonl: line 2 lacks 'loss'"):
        cg.resume(stopped_run, progress=False)


def test_a_torn_last_line_the_state_does_not_count_is_dropped(stopped_run, reference):
    state = json.loads((stopped_run / "state.json").read_text())
    row = json.loads(lines(reference.out)[3])
    with open(stopped_run / "log.jsonl", "a") as fh:
        fh.write(json.dumps(row)[:37])  # a kill in the middle of iteration 3's line
    with pytest.warns(folder_mod.RunFolderNote, match="dropped a torn last line \\(iteration "
                                                      "3\\)"):
        cg.resume(stopped_run, progress=False)
    assert state["iteration"] == 3
    assert_same_as_reference(stopped_run, reference)


def test_a_torn_line_the_state_counts_is_refused(stopped_run):
    text = lines(stopped_run)
    (stopped_run / "log.jsonl").write_text("".join(text[:2]) + text[2][:30])
    with pytest.raises(RunFolderError, match="line 3 is cut short, but state.json counts 3"):
        cg.resume(stopped_run, progress=False)


def test_a_log_line_written_after_the_last_state_is_dropped(stopped_run, reference):
    (stopped_run / "log.jsonl").write_text("".join(lines(stopped_run) +
                                                   [lines(reference.out)[3]]))
    with pytest.warns(folder_mod.RunFolderNote, match="the line of iteration 3, written after"):
        cg.resume(stopped_run, progress=False)
    assert_same_as_reference(stopped_run, reference)


def test_a_log_two_lines_ahead_of_the_state_is_refused(stopped_run, reference):
    (stopped_run / "log.jsonl").write_text("".join(lines(reference.out)[:5]))
    with pytest.raises(RunFolderError, match="holds 5 iterations but state.json counts 3: more "
                                             "than the one line"):
        cg.resume(stopped_run, progress=False)


def test_a_state_ahead_of_the_log_is_refused(stopped_run):
    (stopped_run / "log.jsonl").write_text("".join(lines(stopped_run)[:2]))
    with pytest.raises(RunFolderError, match="state.json counts 3 iterations but .* holds only "
                                             "2: the log lost lines"):
        cg.resume(stopped_run, progress=False)


def test_a_duplicated_line_is_refused_naming_it(stopped_run):
    text = lines(stopped_run)
    (stopped_run / "log.jsonl").write_text("".join([text[0], text[1], text[1]]))
    with pytest.raises(RunFolderError, match="line 3 should hold iteration 2, found 1"):
        cg.resume(stopped_run, progress=False)


def test_a_log_of_another_run_is_refused(stopped_run):
    text = [json.loads(t) for t in lines(stopped_run)]
    text[-1]["loss"] += 1.0
    (stopped_run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in text))
    with pytest.raises(RunFolderError, match="line 3 .* does not match state.json .* not from "
                                             "the same run"):
        cg.resume(stopped_run, progress=False)


def test_a_corrupt_state_is_refused(stopped_run):
    (stopped_run / "state.json").write_text('{"iteration": 3, "p": [0.1,')
    with pytest.raises(RunFolderError, match="state.json \\(where to resume\\) is not valid "
                                             "JSON"):
        cg.resume(stopped_run, progress=False)


def test_a_missing_log_with_iterations_done_is_refused(stopped_run):
    (stopped_run / "log.jsonl").unlink()
    with pytest.raises(RunFolderError, match="log.jsonl is missing but state.json counts 3"):
        cg.resume(stopped_run, progress=False)


# ---------------------------------------------------------------------------- failures


def failing_at(pipe, monkeypatch, exc, *, call=None, final=False):
    """Make `pipe.evaluate` raise `exc` at its `call`-th call, or at the final evaluation."""
    calls = []

    def evaluate(p, grad=True, **kw):
        calls.append(grad)
        if (final and not grad) or (call is not None and len(calls) == call):
            raise exc
        return type(pipe).evaluate(pipe, p, grad=grad, **kw)

    monkeypatch.setattr(pipe, "evaluate", evaluate)


def test_a_failing_final_evaluation_is_recorded_and_resumes(tmp_path, monkeypatch, reference):
    out, pipe = tmp_path / "run", pipeline()
    failing_at(pipe, monkeypatch, RuntimeError("device lost"), final=True)
    with pytest.raises(RunFailed, match="the final evaluation failed: RuntimeError: device lost."
                                        f" The run folder {out} keeps the 6 iterations done"):
        run(out, pipe)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "device lost" in s["error"]
    assert "Traceback" in s["traceback"] and s["iterations"] == ITER
    cg.resume(out, progress=False)
    assert_same_as_reference(out, reference)


def test_a_plugin_bug_mid_run_is_recorded_and_resumes(tmp_path, monkeypatch, reference):
    out, pipe = tmp_path / "run", pipeline()
    failing_at(pipe, monkeypatch, ZeroDivisionError("oops\nsecond line"), call=3)
    with pytest.raises(RunFailed, match="iteration 2 failed: ZeroDivisionError: oops second "
                                        "line\\."):
        run(out, pipe)
    assert json.loads((out / "state.json").read_text())["iteration"] == 2
    cg.resume(out, progress=False)
    assert_same_as_reference(out, reference)


def test_failing_artifacts_are_recorded_and_resume_can_skip_them(tmp_path, monkeypatch):
    import cablegrad.run.artifacts as artifacts

    out = tmp_path / "run"

    def broken(*args, **kw):
        raise ValueError("no font")

    monkeypatch.setattr(artifacts, "write_artifacts", broken)
    with pytest.raises(RunFailed, match="writing the artifacts .* failed: ValueError: no font"):
        run(out, artifacts=True)
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"
    r = cg.resume(out, progress=False, artifacts=False)
    info = json.loads((out / "run.json").read_text())
    assert r.summary["status"] == "complete" and info["outputs"]["artifacts"] is False
    assert info["settings_history"][-1]["changed"] == {"artifacts": {"from": True, "to": False}}


def enospc_on(monkeypatch, path_part, *, after=0, partial=False):
    """Make writes of files whose name contains `path_part` fail with ENOSPC (after `after`
    successful ones; with `partial`, half the bytes are written first)."""
    real_write, real_open = os.write, os.open
    fds, count = {}, [0]

    def opening(path, flags, *a, **kw):
        fd = real_open(path, flags, *a, **kw)
        fds[fd] = str(path)
        return fd

    def writing(fd, data):
        if path_part in fds.get(fd, ""):
            count[0] += 1
            if count[0] > after:
                if partial:
                    real_write(fd, bytes(data[: len(data) // 2]))
                raise OSError(errno.ENOSPC, "No space left on device", fds[fd])
        return real_write(fd, data)

    monkeypatch.setattr(folder_mod.os, "open", opening)
    monkeypatch.setattr(folder_mod.os, "write", writing)


def test_disk_full_writing_the_log_is_recorded_and_resumes(tmp_path, monkeypatch, reference):
    out = tmp_path / "run"
    enospc_on(monkeypatch, "log.jsonl", after=2)
    with pytest.raises(RunFailed, match="could not write the run folder during iteration 2: No "
                                        "space left on device .*log.jsonl.* keeps the 2 iterations"
                                        " done; free space"):
        run(out)
    monkeypatch.undo()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["iterations"] == 2 and "No space" in s["error"]
    cg.resume(out, progress=False)
    assert_same_as_reference(out, reference)


def test_disk_full_mid_line_leaves_a_torn_line_that_resume_drops(tmp_path, monkeypatch,
                                                                 reference):
    out = tmp_path / "run"
    enospc_on(monkeypatch, "log.jsonl", after=4, partial=True)
    with pytest.raises(RunFailed, match="during iteration 4"):
        run(out)
    monkeypatch.undo()
    assert not (out / "log.jsonl").read_text().endswith("\n")
    with pytest.warns(folder_mod.RunFolderNote, match="torn last line"):
        cg.resume(out, progress=False)
    assert_same_as_reference(out, reference)


def test_disk_full_everywhere_says_the_summary_could_not_record_it(tmp_path, monkeypatch,
                                                                  reference):
    out = tmp_path / "run"
    real_fsync = os.fsync
    state = {"full": False}

    def fsync(fd):
        if state["full"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    def full_after_two(p, grad=True, **kw):
        if len(pipe_calls) == 2:
            state["full"] = True
        pipe_calls.append(1)
        return type(pipe).evaluate(pipe, p, grad=grad, **kw)

    pipe, pipe_calls = pipeline(), []
    monkeypatch.setattr(pipe, "evaluate", full_after_two)
    monkeypatch.setattr(folder_mod.os, "fsync", fsync)
    with pytest.raises(RunFailed, match="No space left on device.*\\(summary.json could not "
                                        "record the failure: No space left on device\\)"):
        run(out, pipe)
    monkeypatch.undo()
    assert not list(out.glob("*.tmp"))
    # fsync failed after the log line was written, before the state: that line is dropped.
    with pytest.warns(folder_mod.RunFolderNote, match="dropped the line of iteration 2"):
        cg.resume(out, progress=False)
    assert_same_as_reference(out, reference)


def test_a_blow_up_resumes_with_a_lower_learning_rate_recorded(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(cg.SimulationError, match="non-finite .*at iteration 1, p = .*learning "
                                                 "rate 5000 is probably too large.*cablegrad "
                                                 "run --resume .* --lr 500"):
        # max_step_halvings = 0: the first failure ends the run (the halvings have their own
        # tests in test_optimize.py).
        run(out, pipeline(nan_above=1.0), lr=5000.0, max_step_halvings=0)
    r = cg.resume(out, progress=False, lr=0.05)
    assert r.summary["status"] == "complete" and len(r.history) == ITER
    info = json.loads((out / "run.json").read_text())
    assert info["optimizer"]["lr"] == 0.05
    assert info["settings_history"][-1] == {"iteration": 1, "at": info["settings_history"][-1][
        "at"], "changed": {"lr": {"from": 5000.0, "to": 0.05}}}
    # The step that blew up was redone with the new rate, from iteration 0's p and gradient.
    first = r.history[0]
    assert r.history[1]["p"] == np.maximum(np.asarray(first["p"]) - 0.05 *
                                           np.asarray(first["grad"]), 0).tolist()


def test_resume_cannot_shrink_the_iterations(stopped_run):
    with pytest.raises(cg.InputError, match="has already run 3 iterations; --iterations must be "
                                            "at least that"):
        cg.resume(stopped_run, iterations=2)


# ---------------------------------------------------------------------------- the command line


SCRIPT = textwrap.dedent("""
    import signal, sys
    # A shell without job control starts background commands with SIGINT ignored, and Python
    # then keeps it ignored: restore Ctrl-C, which the tests send.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.path.insert(0, {here!r})
    import pipeline_doubles
    pipeline_doubles.register_doubles()
    pipeline_doubles.LinearSimulator.delay = {delay}
    from cablegrad.cli.main import main
    sys.exit(main(sys.argv[1:]))
""")
RUN = ["run", "gradcheck", "--simulator", SIM, "--renderer", REN, "--iterations", ITER,
       "--lr", LR, "--no-progress", "--no-artifacts"]


def cli(args, delay=0.0):
    return [sys.executable, "-c", SCRIPT.format(here=str(HERE), delay=delay), *map(str, args)]


def start(out, delay=0.25, lines_done=2):
    """Start a run in a subprocess and wait until its log has `lines_done` lines."""
    proc = subprocess.Popen(cli(RUN + ["--out", out], delay=delay), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        log = out / "log.jsonl"
        if log.is_file() and len(log.read_text().splitlines()) >= lines_done:
            return proc
        time.sleep(0.02)
    proc.kill()
    raise AssertionError("the run did not start")


def test_cli_ctrl_c_prints_one_line_and_resumes_identically(tmp_path, reference):
    out = tmp_path / "run"
    proc = start(out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == EXIT_INTERRUPTED
    done = json.loads((out / "state.json").read_text())["iteration"]
    assert err.strip().splitlines() == [
        f"cablegrad: interrupted after {done} iterations; resume with: cablegrad run --resume "
        f"{out}"]
    assert not (out / "run.lock").exists()
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    finish = subprocess.run(cli(["run", "--resume", out, "--no-progress"]), capture_output=True,
                            text=True, timeout=60)
    assert finish.returncode == 0, finish.stderr
    assert_same_as_reference(out, reference)


def test_cli_second_writer_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "run"
    proc = start(out, delay=0.5, lines_done=1)
    try:
        second = subprocess.run(cli(["run", "--resume", out, "--no-progress"]),
                                capture_output=True, text=True, timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert second.returncode == EXIT_INPUT
    assert f"is in use by PID {proc.pid} on host" in second.stderr
    assert "Traceback" not in second.stderr


def test_cli_sigkill_at_many_moments_resumes_bitwise_identically(tmp_path, reference):
    out = tmp_path / "run"
    for lines_done in (1, 3, 5):
        if lines_done == 1:
            proc = start(out, delay=0.15, lines_done=1)
        else:
            proc = subprocess.Popen(cli(["run", "--resume", out, "--no-progress"], delay=0.15),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            while len((out / "log.jsonl").read_text().splitlines()) < lines_done:
                time.sleep(0.01)
        time.sleep(0.07 * lines_done)  # somewhere inside the next iteration or its writes
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finish = subprocess.run(cli(["run", "--resume", out, "--no-progress"]), capture_output=True,
                            text=True, timeout=60)
    assert finish.returncode == 0, finish.stderr
    assert_same_as_reference(out, reference)


def test_cli_failed_run_is_one_line_exit_1_and_resumes_with_lower_lr(tmp_path):
    # The doubles' blow-up stand-in is a simulator option: given in the scene's [backends], it
    # is recorded in run.json and kept by the resumed run.
    scene = tmp_path / "blowup.toml"
    scene.write_text(cg.load_scene("gradcheck").source_text.replace(
        "[objective]", f'[backends]\nsimulator = "{SIM}"\nsimulator_options = {{nan_above = 1.0}}'
                       f'\n\n[optimizer]\nmax_step_halvings = 0\n\n[objective]', 1))
    out = tmp_path / "run"
    proc = subprocess.run(cli(["run", scene, "--renderer", REN,
                               "--iterations", 4, "--lr", 5000, "--no-progress",
                               "--no-artifacts", "--out", out]),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == EXIT_FAILED
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert "non-finite" in proc.stderr and "at iteration 1" in proc.stderr
    assert f"cablegrad run --resume {out} --lr 500" in proc.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"
    again = subprocess.run(cli(["run", "--resume", out, "--lr", "0.05", "--no-progress"]),
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"


@pytest.mark.parametrize("extra, named", [
    (["--simulator", "test-linear-torch"], "--simulator"),
    (["--renderer", "test-raycast"], "--renderer"),
    (["--device", "cpu"], "--device"),
    (["--method", "adam"], "--method"),
    (["--objective", "grip"], "--objective"),
    (["--variant", "quick"], "--variant"),
    (["--quick"], "--quick"),
    (["--result", "best"], "--result"),
    (["--out", "elsewhere"], "--out"),
    (["gradcheck"], "SCENE (gradcheck)"),
])
def test_resume_refuses_options_it_cannot_honour(stopped_run, extra, named, capsys):
    before = {p.name: p.read_bytes() for p in stopped_run.iterdir()}
    rc = main(["run", "--resume", str(stopped_run), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT
    assert f"so it cannot honour {named}; drop them" in err
    assert {p.name: p.read_bytes() for p in stopped_run.iterdir()} == before


@pytest.mark.parametrize("make, fragment", [
    (lambda p: p.write_text("a file"), "is a file, not a folder"),
    (lambda p: (p.parent / "f").write_text("x"), "cannot create the run folder"),
])
def test_cli_out_that_cannot_be_a_folder_is_one_line(tmp_path, make, fragment, capsys):
    out = tmp_path / "out"
    make(out)
    target = out if out.exists() else tmp_path / "f" / "run"
    rc = main([*map(str, RUN), "--out", str(target)])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT and fragment in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------- issue 28: links planted in a run folder


def folder_bytes(out: Path) -> dict:
    """Every entry of the folder: a file's bytes, a link's target, a folder's name."""
    found = {}
    for p in sorted(out.rglob("*")):
        key = str(p.relative_to(out))
        found[key] = ("link", os.readlink(p)) if p.is_symlink() else \
            p.read_bytes() if p.is_file() else "folder"
    return found


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory):
    """A complete run folder of 3 iterations, with artifacts off (copied by each test)."""
    return run(tmp_path_factory.mktemp("complete") / "run", iterations=3).out


@pytest.fixture
def complete_copy(complete_run, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(complete_run, out)
    return out


@pytest.mark.parametrize("name, kind", [
    ("run.lock", "file"), ("summary.json", "file"), ("state.json.tmp", "file"),
    ("summary.json.tmp", "file"), ("run.json.tmp", "file"), ("log.jsonl", "file"),
    ("plots", "folder"), ("trajectory", "folder"), ("snapshots/t0.png", "file"),
])
@pytest.mark.parametrize("points", ["outside", "inside"])
def test_a_link_planted_in_a_run_folder_is_refused_and_never_written_through(
        complete_copy, tmp_path, name, kind, points, capsys):
    out = complete_copy
    victim = tmp_path / "victim"
    if points == "outside":
        target = victim
        if kind == "folder":
            victim.mkdir()
        else:
            victim.write_text("precious")
    else:
        target = out / ("plots-real" if kind == "folder" else "notes.txt")
        target.mkdir() if kind == "folder" else target.write_text("mine")
    link = out / name
    link.parent.mkdir(exist_ok=True)
    if link.exists() or link.is_symlink():
        link.unlink()
    link.symlink_to(target)
    before = folder_bytes(out)
    outside_before = folder_bytes(tmp_path / "victim") if victim.is_dir() else \
        (victim.read_bytes() if victim.exists() else None)
    rc = main(["run", "--resume", str(out), "--iterations", "4", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT
    assert f"{link} is a symbolic link" in err and "remove it (nothing was changed)" in err
    assert len(err.strip().splitlines()) == 1
    assert folder_bytes(out) == before
    assert (folder_bytes(victim) if victim.is_dir() else
            (victim.read_bytes() if victim.exists() else None)) == outside_before


def test_export_refuses_a_link_in_the_run_folder_and_writes_nothing_through_it(
        complete_copy, tmp_path, capsys):
    victim = tmp_path / "victim.csv"
    victim.write_text("precious")
    (complete_copy / "control_100hz.csv").symlink_to(victim)
    rc = main(["export", str(complete_copy)])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT and "control_100hz.csv is a symbolic link" in err
    assert victim.read_text() == "precious"


def test_export_writes_its_file_inside_the_run_folder_atomically(complete_copy, capsys):
    rc = main(["export", str(complete_copy), "--rate", "200"])
    assert rc == 0, capsys.readouterr().err
    text = (complete_copy / "control_200hz.csv").read_text()
    assert text.startswith("time_s,right_stroke_m,right_tension_N,left_stroke_m")
    assert not list(complete_copy.glob("*.tmp"))


def test_export_of_a_running_run_is_refused_naming_the_holder(complete_copy, capsys):
    lock = acquire_lock(complete_copy)
    try:
        rc = main(["export", str(complete_copy)])
    finally:
        lock.release()
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT and "is still running (locked by PID" in err
    assert not list(complete_copy.glob("control_*"))


@pytest.mark.parametrize("relative", ["a", "plots/a.png"])
def test_inside_refuses_a_link_that_stays_inside_the_folder(tmp_path, relative):
    (tmp_path / "real").mkdir()
    first = Path(relative).parts[0]
    (tmp_path / first).symlink_to(tmp_path / "real")
    with pytest.raises(RunFolderError, match=f"{tmp_path / first} is a symbolic link .*inside "
                                             f"the run folder"):
        inside(tmp_path, relative)


@pytest.mark.parametrize("writer", ["write_json", "append_line", "acquire_lock"])
def test_no_writer_follows_a_link_at_its_own_path(tmp_path, writer):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    target = {"write_json": "s.json.tmp", "append_line": "log.jsonl", "acquire_lock": "run.lock"}
    (tmp_path / target[writer]).symlink_to(victim)
    with pytest.raises(RunFolderError, match="is a symbolic link"):
        if writer == "write_json":
            folder_mod.write_json(tmp_path / "s.json", {"a": 1})
        elif writer == "append_line":
            folder_mod.append_line(tmp_path / "log.jsonl", {"a": 1})
        else:
            acquire_lock(tmp_path)
    assert victim.read_text() == "precious"


# ----------------------------------- issue 28: a refused resume leaves the folder as it was


def _edit_json(name, change):
    def edit(out):
        data = json.loads((out / name).read_text())
        (out / name).write_text(json.dumps(change(data)))
    return edit


def _edit_log_line(number, key, value):
    def edit(out):
        rows = (out / "log.jsonl").read_text().splitlines()
        row = json.loads(rows[number])
        row[key] = value
        rows[number] = json.dumps(row)
        (out / "log.jsonl").write_text("\n".join(rows) + "\n")
    return edit


def _scene_text(change):
    def edit(out):
        (out / "scene.toml").write_text(change((out / "scene.toml").read_text()))
    return edit


@pytest.mark.parametrize("damage, named", [
    (_edit_json("state.json", lambda s: {**s, "p": [float("nan"), 0.0]}),
     "state.json: p holds a value that is not finite"),
    (_edit_json("state.json", lambda s: {**s, "p": [-1.0, 0.0]}),
     "state.json: p holds a negative pull ratio"),
    (_edit_json("state.json", lambda s: {**s, "p": [0.1, 0.1, 0.1]}),
     "state.json: p has shape (3,), but this run's settings give (2,)"),
    (_edit_json("state.json", lambda s: {**s, "p": "abc"}), "state.json: p must be an array"),
    (_edit_json("state.json", lambda s: {**s, "p0": [[0.0]]}), "state.json: p0 has shape"),
    (_edit_json("state.json", lambda s: {k: v for k, v in s.items() if k != "p"}),
     "state.json lacks 'p'"),
    (_edit_json("state.json", lambda s: {k: v for k, v in s.items() if k != "iteration"}),
     "state.json lacks 'iteration'"),
    (_edit_json("state.json", lambda s: [1, 2]), "state.json must hold a JSON object"),
    (_edit_json("state.json", lambda s: "text"), "state.json must hold a JSON object"),
    (_edit_json("state.json", lambda s: {**s, "iteration": -1}),
     "state.json: iteration must be an integer >= 0, got -1"),
    (_edit_json("state.json", lambda s: {**s, "iteration": "3"}),
     "state.json: iteration must be an integer >= 0, got '3'"),
    (_edit_json("state.json", lambda s: {**s, "stopped": "bored"}),
     "state.json: stopped must be null"),
    (_edit_json("state.json", lambda s: {**s, "prev_loss": "low"}),
     "state.json: prev_loss must be a finite number"),
    (_edit_json("state.json", lambda s: {**s, "adam": {"t": 1}}),
     "state.json: adam must hold t"),
    (_edit_json("run.json", lambda s: [s]), "run.json must hold a JSON object"),
    (_edit_json("run.json", lambda s: {k: v for k, v in s.items() if k != "optimizer"}),
     "run.json: 'optimizer' must be a dict, found nothing"),
    (_edit_json("run.json", lambda s: {**s, "outputs": {**s["outputs"],
                                                        "render_resolution": 0}}),
     "run.json: outputs.render_resolution must be an integer > 0, got 0"),
    (_edit_json("run.json", lambda s: {**s, "optimizer": {**s["optimizer"], "lr": -1}}),
     "run.json: optimizer settings: lr must be a number > 0"),
    (_edit_json("run.json", lambda s: {**s, "cables": ["a", "b"]}),
     "the scene has cables ['right', 'left'], run.json records ['a', 'b']"),
    (lambda out: (out / "scene.toml").unlink(), "scene.toml is missing"),
    (lambda out: (out / "scene.toml").write_bytes(b"\xff\xfe\x00binary"),
     "scene.toml (the run's copy of its scene) is not UTF-8 text"),
    (_scene_text(lambda t: t + "\n[[[broken"), "scene.toml (the run's copy of its scene) is "
                                               "not valid TOML"),
    (_scene_text(lambda t: t.replace("[simulation]", "[material]\nyoungs_modulus = 5e5\n\n"
                                     "[simulation]", 1)),
     "scene.toml (the run's copy of its scene) was changed since the run started"),
    (_edit_log_line(1, "loss", 0.123),
     "log.jsonl: line 2 (iteration 1) has loss 0.123 but summary.json records"),
    (_edit_log_line(0, "p", [0.5, 0.5]),
     "log.jsonl: line 1 (iteration 0) has p [0.5, 0.5] but summary.json records"),
    (_edit_log_line(2, "grad", [1.0, 1.0]),
     "log.jsonl: line 3 (iteration 2) has gradient [1.0, 1.0] but summary.json records"),
])
@pytest.mark.parametrize("extra", [[], ["--iterations", "5"]])
def test_a_refused_resume_leaves_the_folder_byte_for_byte(complete_copy, damage, named, extra,
                                                          capsys):
    out = complete_copy
    damage(out)
    before = folder_bytes(out)
    rc = main(["run", "--resume", str(out), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT, err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert folder_bytes(out) == before
    assert json.loads((out / "summary.json").read_text())["final"]["p"] is not None


def test_a_resume_that_fails_later_keeps_the_result_it_replaced(complete_copy, monkeypatch):
    final = json.loads((complete_copy / "summary.json").read_text())["final"]
    pipe_evaluate = cg.Pipeline.evaluate

    def fail_final(self, p, grad=True, **kw):
        if not grad:
            raise cg.SimulationError("the final evaluation broke")
        return pipe_evaluate(self, p, grad=grad, **kw)

    monkeypatch.setattr(cg.Pipeline, "evaluate", fail_final)
    with pytest.raises(cg.SimulationError, match="the final evaluation broke"):
        cg.resume(complete_copy, progress=False, iterations=4)
    summary = json.loads((complete_copy / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["previous_result"] == final


@pytest.mark.parametrize("extra, fragment", [
    (["--rate", "1e300"], "--rate 1e+300 Hz is above one sample per time step (20000 Hz"),
    (["--rate", "20001"], "--rate 20001 Hz is above one sample per time step"),
    (["--rate", "0.001"], "gives no sample within the 0.05 s rollout"),
    (["--out", "{tmp}/missing/x.csv"], "the folder {tmp}/missing does not exist"),
    (["--out", "{tmp}"], "--out {tmp} is a folder; give a file name"),
])
def test_export_refuses_what_it_cannot_do_in_one_line(complete_copy, tmp_path, extra,
                                                      fragment, capsys):
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    before = folder_bytes(complete_copy)
    rc = main(["export", str(complete_copy), *extra])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT, err
    assert fragment.replace("{tmp}", str(tmp_path)) in err
    assert len(err.strip().splitlines()) == 1
    assert folder_bytes(complete_copy) == before


@pytest.mark.parametrize("damage, fragment", [
    (lambda out: (out / "scene.toml").write_bytes(b"\xff\x00"), "is not UTF-8 text"),
    (lambda out: (out / "run.json").write_text("[1]"), "run.json must hold a JSON object"),
    (lambda out: (out / "summary.json").write_text('{"final": {"p": "x"}}'),
     "summary.json: final p must be"),
])
def test_export_of_a_damaged_run_folder_is_one_line(complete_copy, damage, fragment, capsys):
    damage(complete_copy)
    rc = main(["export", str(complete_copy)])
    err = capsys.readouterr().err
    assert rc == EXIT_INPUT and fragment in err and len(err.strip().splitlines()) == 1, err


# ------------------------------------------- issue 28, item 4: nothing silently wrong in a run


def overflowing(pipe, monkeypatch, *, final, penalty=False):
    """Make `pipe.evaluate` return an infinite loss (or penalty) at the final evaluation, or
    at the second evaluation of the loop."""
    calls = []

    def evaluate(p, grad=True, **kw):
        calls.append(grad)
        ev = type(pipe).evaluate(pipe, p, grad=grad, **kw)
        if (final and not grad) or (not final and len(calls) == 2):
            ev = dataclasses.replace(ev, loss=float("inf"),
                                     penalty=float("inf") if penalty else ev.penalty)
        return ev

    monkeypatch.setattr(pipe, "evaluate", evaluate)


@pytest.mark.parametrize("final, penalty", [(True, False), (True, True), (False, False),
                                            (False, True)])
def test_a_loss_that_overflows_ends_the_run_failed_never_complete(tmp_path, monkeypatch,
                                                                  final, penalty):
    out, pipe = tmp_path / "run", pipeline()
    overflowing(pipe, monkeypatch, final=final, penalty=penalty)
    with pytest.raises(cg.SimulationError, match="not finite|non-finite"):
        # max_step_halvings = 0: an overflow in the loop is not stepped around (see
        # test_optimize.py for the halvings).
        run(out, pipe, max_step_halvings=0)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and ("not finite" in s["error"] or
                                        "non-finite" in s["error"])
    assert "final" not in s


def _run_warnings(tmp_path, capsys, scene_text, *extra):
    path = tmp_path / "scene.toml"
    path.write_text(scene_text)
    rc = main(["run", str(path), "--simulator", SIM, "--renderer", REN, "--iterations", "1",
               "--no-progress", "--no-artifacts", "--out", str(tmp_path / "run"), *extra])
    err = capsys.readouterr().err
    assert rc == 0, err
    return [line for line in err.splitlines() if line.startswith("cablegrad: warning: ")]


def _gradcheck_text(old="", new=""):
    text = cg.load_scene("gradcheck").source_text
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("change, extra, fragment", [
    (("[objective]", "[optimizer]\nkeyframes = 5000\n\n[objective]"), [],
     "keyframes = 5000 is more than the 1000 time steps"),
    (("box_min = [-0.02, -0.005, -0.02]", "box_min = [-0.02, -1, -0.02]"), [],
     "every node of the robot"),
    (("[objective]", "[optimizer]\nkeyframes = 1001\n\n[objective]"), [],
     "keyframes = 1001 is more than the 1000 time steps"),
    (("", ""), ["--method", "lbfgs"], "method = \"lbfgs\" with hard coverage"),
    (("[objective]", "[optimizer]\nmethod = \"lbfgs\"\n\n[objective]"), [],
     "method = \"lbfgs\" with hard coverage"),
])
def test_a_run_warns_what_scene_check_warns(tmp_path, capsys, change, extra, fragment):
    from cablegrad.cli.check import check_scene_file

    text = _gradcheck_text(*change)
    found = _run_warnings(tmp_path, capsys, text, *extra)
    assert any(fragment in line for line in found), found
    if not extra:
        report = check_scene_file(tmp_path / "scene.toml")
        assert any(fragment in w for w in report["warnings"]), report["warnings"]


def test_lbfgs_with_smooth_coverage_does_not_warn(tmp_path, capsys):
    # A renderer that renders smooth coverage (the test double renders hard only, which is
    # refused for a smooth scene).
    found = _run_warnings(tmp_path, capsys, _gradcheck_text(), "--method", "lbfgs",
                          "--coverage", "smooth", "--renderer", "torch")
    assert found == []


@pytest.mark.parametrize("args", [["--quick", "--variant", "nope"],
                                  ["--variant", "quick", "--quick"]])
def test_quick_and_variant_together_are_a_usage_error_for_run_as_for_check(args, capsys,
                                                                           tmp_path):
    rc = main(["run", "reach", *args, "--out", str(tmp_path / "run")])
    assert rc == 2 and "--quick and --variant exclude each other" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    assert main(["scene", "check", "reach", *args]) == 2


# ------------------------------------------------ issue 28, item 6: quiet, tidy output


@pytest.mark.parametrize("optimizer, shown", [
    ("keyframes = 8", "p=8x2 in ["),
    ("keyframes = 40\nstarts = 3\nupper = 0.5", "p=40x2 in ["),
    ("", "p=["),
])
def test_the_progress_bar_stays_one_short_line(tmp_path, capsys, optimizer, shown):
    text = _gradcheck_text("[objective]", f"[optimizer]\n{optimizer}\n\n[objective]")
    (tmp_path / "s.toml").write_text(text)
    rc = main(["run", str(tmp_path / "s.toml"), "--simulator", SIM, "--renderer", REN,
               "--iterations", "3", "--no-artifacts", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 0, err
    refreshes = [part for part in err.split("\r") if "optimising" in part]
    assert refreshes and any(shown in r for r in refreshes), refreshes
    for refresh in refreshes:
        line = refresh.rstrip("\n")
        assert "\n" not in line and len(line) < 160, line


# ------------------------------------- issue 28, item 7: a failed simulate leaves no folder


@pytest.mark.parametrize("existing", [False, True])
def test_a_failed_simulate_leaves_no_folder_behind(tmp_path, existing):
    from cablegrad.cli.simulate import simulate_to_folder

    out = tmp_path / "sim"
    if existing:
        out.mkdir()  # an empty folder given as --out stays as it was: empty
    pipe = pipeline(nan_above=0.5)
    with pytest.raises(cg.SimulationError):
        simulate_to_folder(pipe, np.array([1.0, 1.0]), out, frames=2, resolution=8)
    assert sorted(p.name for p in tmp_path.iterdir()) == (["sim"] if existing else [])
    if existing:
        assert list(out.iterdir()) == []


@pytest.mark.parametrize("depth", [1, 3])
def test_a_failed_simulate_removes_the_parent_folders_it_made(tmp_path, depth):
    from cablegrad.cli.simulate import simulate_to_folder

    (tmp_path / "kept").mkdir()    # an existing parent stays, with what it holds
    (tmp_path / "kept" / "note.txt").write_text("x")
    out = tmp_path / "kept" / Path(*[f"new{i}" for i in range(depth)]) / "sim"
    with pytest.raises(cg.SimulationError):
        simulate_to_folder(pipeline(nan_above=0.5), np.array([1.0, 1.0]), out, frames=2,
                           resolution=8)
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == ["note.txt"]
    # and a successful one keeps the folders it made
    summary = simulate_to_folder(pipeline(), np.array([0.1, 0.1]), out, frames=2, resolution=8)
    assert summary["status"] == "simulated" and (out / "summary.json").is_file()


def test_a_simulate_whose_writer_fails_leaves_no_folder_behind(tmp_path, monkeypatch):
    import cablegrad.run.artifacts as artifacts
    from cablegrad.cli.simulate import simulate_to_folder

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(artifacts, "write_paraview_series", full_disk)
    with pytest.raises(OSError, match="No space left"):
        simulate_to_folder(pipeline(), np.array([0.1, 0.1]), tmp_path / "sim", frames=2,
                           resolution=8)
    assert list(tmp_path.iterdir()) == []


def test_simulate_reports_the_closest_approach_of_every_object(tmp_path):
    from cablegrad.cli.simulate import simulate_to_folder

    pipe = pipeline()
    summary = simulate_to_folder(pipe, np.array([0.5, 0.0]), tmp_path / "sim", frames=2,
                                 resolution=8)
    for m in (summary["metrics"]["ball"],):
        assert 0 <= m["closest_approach"] <= m["target_distance"]
        assert 0 <= m["closest_approach_time"] <= pipe.scene.simulation.duration
