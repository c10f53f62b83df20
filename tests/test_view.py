"""`cablegrad view` without a browser: its data, its bad-input errors, its sliders driven from
Python with a dynamic and with a static simulator, and Ctrl-C. tests/test_view_browser.py checks
the page itself in Chromium."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.cli.main import main
from cablegrad.errors import InputError

pytest.importorskip("viser")

from cablegrad.view import data  # noqa: E402

EXAMPLE = Path(cg.__file__).parent / "data" / "scenes" / "example.toml"


def tiny_scene(folder: Path, duration: float = 0.02) -> Path:
    """The example scene cut to `duration` seconds (a few hundred steps)."""
    path = folder / "tiny.toml"
    path.write_text(EXAMPLE.read_text().replace("duration = 0.25", f"duration = {duration}"))
    return path


def wait_for(condition, timeout=60.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


# ----------------------------------------------------------------------------------- data
def test_paraview_series_round_trip_and_a_foreign_series_is_refused(tmp_path):
    from cablegrad.run.artifacts import write_paraview_series

    scene = cg.load_scene(tiny_scene(tmp_path))
    rng = np.random.default_rng(0)
    X = scene.robot.nodes[None] + 1e-3 * rng.standard_normal((3, scene.robot.num_nodes, 3))
    times = np.array([0.0, 0.01, 0.02])
    write_paraview_series(tmp_path, scene, times, X)
    t, Y = data.read_paraview_series(tmp_path / "trajectory" / "trajectory.pvd",
                                     scene.robot.num_nodes)
    np.testing.assert_allclose(t, times)
    np.testing.assert_allclose(Y, X)
    with pytest.raises(InputError, match="nodes, but the run's scene has"):
        data.read_paraview_series(tmp_path / "trajectory" / "trajectory.pvd", 7)
    (tmp_path / "trajectory" / "frame_0001.vtu").write_text("not a mesh")
    with pytest.raises(InputError, match="frame_0001.vtu: cannot be read"):
        data.read_paraview_series(tmp_path / "trajectory" / "trajectory.pvd",
                                  scene.robot.num_nodes)


@pytest.mark.parametrize("name", ["example", "reach"])
def test_cable_polylines_at_rest_are_the_via_points(name):
    scene = cg.load_scene(name, variant="quick" if name != "example" else None)
    lines = data.cable_polylines(scene, scene.robot.nodes)
    assert len(lines) == len(scene.cables)
    for cable, pts in zip(scene.cables, lines, strict=True):
        np.testing.assert_allclose(pts, cable.via_points, atol=1e-9)


def test_tension_colours_run_from_slack_to_taut():
    c = data.tension_colors(np.array([0.0, 0.5, 1.0, 3.0, -1.0]), 1.0)
    assert c.dtype == np.uint8 and c.shape == (5, 3)
    assert c[0, 2] > c[0, 0] and c[2, 0] > c[2, 2]          # blue slack, red taut
    np.testing.assert_array_equal(c[3], c[2])               # clipped at the peak
    np.testing.assert_array_equal(c[4], c[0])


def test_curves_of_a_multi_start_log_with_keyframes():
    rows = [{"iteration": i, "loss": 1.0 / (i + 1), "p": [[i, 0], [0, i]],
             "starts": {"loss": [2.0, None if i == 1 else 1.0 / (i + 1)],
                        "p": [[[0, 0], [0, 0]], [[i, 1], [1, i]]]}} for i in range(3)]
    it, curves = data.pull_ratio_curves(rows, ["a", "b"], start=1)
    assert list(curves) == ["a key 0", "b key 0", "a key 1", "b key 1"]
    np.testing.assert_array_equal(curves["a key 0"], [0, 1, 2])
    np.testing.assert_array_equal(curves["b key 0"], [1, 1, 1])
    it, loss = data.loss_curve(rows, start=1)
    assert np.isnan(loss[1]) and loss[2] == pytest.approx(1 / 3)
    np.testing.assert_array_equal(data.loss_curve(rows)[1], [1.0, 0.5, 1 / 3])


def test_depth_mosaic_shows_robot_object_and_background():
    from cablegrad.plugin.interfaces import ObjectImages

    depth = np.full((1, 6, 4, 4), 0.5)
    robot = np.zeros((1, 6, 4, 4), bool)
    robot[0, 0, :2] = True
    obj = np.zeros((6, 4, 4), bool)
    obj[:, 2:] = True
    img = data.depth_mosaic(ObjectImages("ball", "target", depth, robot, depth[0], obj))
    assert img.shape == (2 * 6, 3 * 6, 3) and img.dtype == np.uint8
    assert tuple(img[0, 0]) != (255, 255, 255)              # the robot
    assert tuple(img[3, 0]) == (170, 170, 170)              # the object alone
    assert tuple(img[0, 7]) == (255, 255, 255)              # a view where nothing is


def test_load_run_refuses_a_folder_that_is_not_a_run(tmp_path):
    with pytest.raises(InputError, match="is not a run folder"):
        data.load_run(tmp_path)
    (tmp_path / "run.json").write_text("[1, 2")
    with pytest.raises(InputError, match="run.json .* cannot be read"):
        data.load_run(tmp_path)


# ----------------------------------------------------------------------------- command line
@pytest.mark.parametrize("make, expected", [
    (lambda p: p, "is not a run folder"),                               # an empty folder
    (lambda p: p / "missing", "neither a file nor a shipped scene"),    # nothing there
    (lambda p: (p / "run.json").write_text("{") and p, "run.json .* cannot be read"),
    (lambda p: (p / "bad.toml").write_text("name = ") and p / "bad.toml", "bad.toml"),
    (lambda p: (p / "x.toml").write_text("name = 'x'\n[robot]\ngenerator = 'nope'\n")
     and p / "x.toml", "nope"),
])
def test_bad_input_is_one_line_and_exit_3(tmp_path, capsys, make, expected):
    import re

    target = make(tmp_path)
    assert main(["view", str(target), "--port", "0"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cablegrad: error: "), err
    assert re.search(expected, err[0], re.IGNORECASE), err[0]


def test_a_run_whose_pull_ratios_do_not_fit_its_scene_is_refused(tmp_path, capsys):
    scene_path = tiny_scene(tmp_path)
    (tmp_path / "scene.toml").write_text(scene_path.read_text())
    (tmp_path / "run.json").write_text(json.dumps({"scene_file": "scene.toml"}))
    (tmp_path / "summary.json").write_text(json.dumps({"final": {"p": [0.1, 0.2, 0.3]}}))
    assert main(["view", str(tmp_path), "--port", "0"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "shape (3,)" in err[0] and "1 cable(s)" in err[0], err


def test_an_address_not_of_this_machine_is_one_line_and_exit_3(capsys):
    # 192.0.2.1 is TEST-NET-1 (RFC 5737): never a local address.
    assert main(["view", "example", "--host", "192.0.2.1", "--port", "0"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--host 192.0.2.1" in err[0] and "cannot listen" in err[0], err


def test_without_viser_the_command_says_which_extra_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)        # `import viser` raises ImportError
    assert main(["view", "example", "--port", "0"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cablegrad: error: cablegrad view needs viser, which is not installed; "
                   "pip install 'cablegrad[view]'"]


def test_a_port_in_use_is_refused_with_exit_3(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["view", "example", "--port", str(port)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--port {port}" in err[0] and "in use" in err[0], err


@pytest.mark.parametrize("port", ["-1", "65536", "http"])
def test_a_bad_port_is_a_usage_error(port, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["view", "example", "--port", port])
    assert exc.value.code == 2
    assert "--port" in capsys.readouterr().err


def test_other_commands_never_import_viser():
    code = ("import sys; from cablegrad.cli.main import main; main(['plugins']); "
            "main(['scene', 'check', 'example']); "
            "assert 'viser' not in sys.modules, 'viser imported'")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]


def test_ctrl_c_ends_it_with_one_line_and_another_host_warns(tmp_path):
    scene = tiny_scene(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "cablegrad", "view", str(scene), "--port",
                             "0", "--host", "0.0.0.0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            # a shell without job control starts background jobs with SIGINT
                            # ignored; restore it so Ctrl-C reaches Python
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        before = []
        line = proc.stdout.readline()
        while line and not line.startswith("cablegrad view: "):  # a framework's banner first
            before.append(line)
            line = proc.stdout.readline()
        assert line.startswith("cablegrad view: http://0.0.0.0:"), before
        port = int(line.split(":")[3].split(" ")[0])
        with socket.create_connection(("127.0.0.1", port), timeout=10):
            pass                                           # not HTTP: must not spill a trace
        import urllib.request

        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read()
        assert b"<html" in page.lower()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    lines = err.strip().splitlines()
    assert lines[-1] == "cablegrad view: stopped"
    assert sum("warning: --host 0.0.0.0" in x for x in lines) == 1
    # Nothing else of ours or viser's: no traceback, no banner, no "Server stopped".
    assert "Traceback" not in err and "viser" not in err + out, err + out
    assert out == ""


# ------------------------------------------------------------------------ served, from Python
@pytest.fixture
def served_scene(tmp_path):
    from cablegrad.view.server import open_viewer

    made = []

    def serve(path, **kw):
        s = open_viewer(path, port=0, **kw)
        made.append(s)
        return s

    yield serve
    for s in made:
        s.stop()


def test_a_dynamic_scene_slider_resimulates_and_plays_the_rollout(tmp_path, served_scene):
    # The scene's own dynamic simulator, named: the default is "static" where it is registered.
    s = served_scene(tiny_scene(tmp_path), simulator="warp")
    c, v = s.controls, s.viewer
    assert s.mode == "scene" and not c.static and s.url.startswith("http://127.0.0.1:")
    wait_for(lambda: c.evaluations >= 1, what="the first rollout")
    rest = c.state
    (slider,) = c.sliders
    slider.value = 1.0                                     # as a drag in the page sends it
    wait_for(lambda: c.evaluations >= 2, what="the rollout at p = 1")
    moved = c.state
    assert moved.playback.p.tolist() == [1.0]
    shift = np.abs(moved.playback.positions[-1] - rest.playback.positions[-1]).max()
    assert shift > 5e-3                                    # the beam bent (m)
    assert moved.loss != rest.loss and "ball" in moved.metrics
    assert "loss" in c.status.content
    # The dynamic rollout is played from its start to its last frame.
    wait_for(lambda: v.frame == len(moved.playback.times) - 1 and not v._playing.is_set(),
             what="playback to end")
    shown = v.robot.vertices
    np.testing.assert_allclose(shown, moved.playback.positions[-1][v.surface_nodes], atol=1e-6)
    # The cable is coloured by its tension at the frame on screen (red: the trajectory's peak).
    end = v.cables[0].colors[0, 0].astype(int)
    np.testing.assert_array_equal(end, data.tension_colors(v.tension[-1, 0], v.peak_tension))
    # The depth images follow the pose on screen.
    before = v.depth_image.image.copy()
    v.time_slider.value = 0
    assert not np.array_equal(before, v.depth_image.image)
    start = v.cables[0].colors[0, 0].astype(int)
    np.testing.assert_array_equal(start, data.tension_colors(v.tension[0, 0], v.peak_tension))
    assert v.tension[0, 0] != v.tension[-1, 0] and not np.array_equal(start, end)
    # The camera rigs: six frustums at the ball's rig, hidden until asked for, each looking
    # along its camera's forward axis.
    cams = c.pipe.scene.objects[0].cameras()
    assert len(v.rig_frustums) == 6 and not any(f.visible for f in v.rig_frustums)
    v.show_rigs.value = True
    assert all(f.visible for f in v.rig_frustums)
    from scipy.spatial.transform import Rotation

    for f, forward in zip(v.rig_frustums, cams.rotations[:, 2], strict=True):
        w, x, y, z = f.wxyz
        np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix()[:, 2], forward,
                                   atol=1e-9)


def test_a_static_simulator_is_the_default_and_shows_the_pose_at_once(tmp_path, served_scene):
    """The registered `static` simulator (resting poses) drives the sliders by default."""
    from cablegrad.view.server import default_simulator

    scene_path = tiny_scene(tmp_path)
    # Three keyframes and an upper bound: one slider per cable and keyframe, up to it.
    scene_path.write_text(scene_path.read_text().replace(
        'method = "gd"', 'method = "gd"\nkeyframes = 3\nupper = 1.5'))
    assert default_simulator(cg.load_scene(scene_path), None) == "static"
    assert default_simulator(cg.load_scene(scene_path), "warp") == "warp"
    s = served_scene(scene_path)
    c, v = s.controls, s.viewer
    assert c.pipe.simulator_name == "static" and c.static
    assert [x.label for x in c.sliders] == ["cable0 key 0", "cable0 key 1", "cable0 key 2"]
    assert all(x.max == 1.5 for x in c.sliders)
    wait_for(lambda: c.evaluations >= 1, what="the first pose")
    c.sliders[2].value = 0.5
    wait_for(lambda: c.evaluations >= 2, what="the pose at the last keyframe's 0.5")
    assert c.state.playback.p.tolist() == [[0.0], [0.0], [0.5]]
    last = len(c.state.playback.times) - 1
    assert v.frame == last and not v._playing.is_set()  # shown at once, not played
    np.testing.assert_allclose(v.robot.vertices,
                               c.state.playback.positions[last][v.surface_nodes], atol=1e-6)


def test_a_run_folder_plays_its_trajectory(tmp_path, served_scene):
    from cablegrad.run.artifacts import write_paraview_series

    scene_path = tiny_scene(tmp_path)
    scene = cg.load_scene(scene_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "scene.toml").write_text(scene_path.read_text())
    (run / "run.json").write_text(json.dumps({"scene": "example", "scene_file": "scene.toml",
                                              "simulator": "warp", "renderer": "torch",
                                              "objective": "reach", "device": "cpu"}))
    X = scene.robot.nodes[None] + np.linspace(0, 0.01, 5)[:, None, None] * np.array([1, 0, 0])
    write_paraview_series(run, scene, np.linspace(0, 0.02, 5), X)
    (run / "summary.json").write_text(json.dumps({"status": "complete",
                                                  "final": {"p": [0.3], "loss": 1e-3}}))
    s = served_scene(run)
    v = s.viewer
    assert s.mode == "run" and v.time_slider.max == 4 and v.frame == 4
    np.testing.assert_allclose(v.robot.vertices, X[4][v.surface_nodes], atol=1e-6)
    v.time_slider.value = 1
    np.testing.assert_allclose(v.robot.vertices, X[1][v.surface_nodes], atol=1e-6)
    v.toggle_play(True)
    wait_for(lambda: v.frame == 4 and not v._playing.is_set(), what="play to the end")
    from cablegrad.view.server import open_viewer

    with pytest.raises(InputError, match="--quick and --variant are for a scene"):
        open_viewer(run, variant="quick", port=0)
    # A run without its series yet (still going, or --no-artifacts): its result is rolled out
    # with the run's simulator.
    import shutil

    shutil.rmtree(run / "trajectory")
    s = served_scene(run)
    v = s.viewer
    assert v.playback.p.tolist() == [0.3] and len(v.playback.times) == 25
    np.testing.assert_allclose(v.playback.positions[0], scene.robot.nodes)
    assert np.abs(v.playback.positions[-1] - scene.robot.nodes).max() > 1e-3


def _tiny_run(tmp_path, trajectory=False, **info) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    scene_path = tiny_scene(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    if trajectory:
        from cablegrad.run.artifacts import write_paraview_series

        scene = cg.load_scene(scene_path)
        write_paraview_series(run, scene, np.linspace(0, 0.02, 3),
                              np.repeat(scene.robot.nodes[None], 3, axis=0))
    (run / "scene.toml").write_text(scene_path.read_text())
    (run / "run.json").write_text(json.dumps({"scene": "example", "scene_file": "scene.toml",
                                              "simulator": "warp", "renderer": "torch",
                                              "objective": "reach", "device": "cpu", **info}))
    (run / "summary.json").write_text(json.dumps({"status": "complete",
                                                  "final": {"p": [0.2], "loss": 1e-3}}))
    return run


@pytest.mark.parametrize("summary, state, shown", [
    ({"status": "complete", "final": {"p": [0.3]}, "best": {"p": [0.1]}}, {"p": [0.5]}, [0.3]),
    ({"status": "failed", "best": {"p": [0.2], "iteration": 3}}, {"p": [0.9]}, [0.2]),
    ({"status": "running"}, {"p": [0.4]}, [0.4]),
    ({}, {}, [0.0]),
])
def test_a_run_without_a_result_shows_its_best_iterate(tmp_path, capsys, served_scene, summary,
                                                       state, shown):
    """A failed run (its failing iterate may not even simulate) shows its best iterate; a run
    still going shows its latest state; the rollout says it is running before the address."""
    run = _tiny_run(tmp_path)
    (run / "summary.json").write_text(json.dumps(summary))
    (run / "state.json").write_text(json.dumps(state))
    s = served_scene(run)
    assert s.viewer.playback.p.tolist() == shown
    err = capsys.readouterr().err
    assert "kept no trajectory; rolling out its result with the warp simulator" in err


def test_a_gpu_run_on_a_machine_without_one_is_shown_on_the_cpu(tmp_path, capsys, monkeypatch,
                                                                 served_scene):
    import cablegrad.frameworks as frameworks

    monkeypatch.setattr(frameworks, "cuda_available", lambda: False)
    s = served_scene(_tiny_run(tmp_path, device="cuda:0"))
    assert s.viewer.device == "cpu" and s.viewer.playback.p.tolist() == [0.2]
    assert "ran on cuda:0, which this machine lacks; showing it on the CPU" in \
        capsys.readouterr().err
    # --device given: the user's choice stands, and is refused if it cannot be had
    from cablegrad.view.server import open_viewer

    with pytest.raises(cg.CablegradError, match="cuda"):
        open_viewer(_tiny_run(tmp_path / "again", device="cpu"), device="cuda:0", port=0)


def test_a_run_whose_renderer_is_missing_opens_without_depth_images(tmp_path, capsys,
                                                                    monkeypatch, served_scene):
    import cablegrad.plugin.registry as registry
    from cablegrad.errors import MissingFrameworkError

    def missing(name, **options):
        raise MissingFrameworkError(f"renderer {name!r} needs JAX, which is not installed")

    monkeypatch.setattr(registry, "renderer", missing)
    run = _tiny_run(tmp_path, trajectory=True)
    s = served_scene(run)
    assert s.viewer.renderer is None and s.viewer.depth_image is None
    assert s.viewer.playback is not None
    assert "warning: no depth images: renderer 'torch' needs JAX" in capsys.readouterr().err
    from cablegrad.view.server import open_viewer

    with pytest.raises(MissingFrameworkError):   # asked for by name: refused
        open_viewer(run, renderer="torch", port=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["example", "gradcheck", "reach", "avoid", "cylinder", "egg"])
def test_every_shipped_scene_opens_with_one_slider_per_cable_and_keyframe(name, served_scene):
    """The shipped scenes (their quick variants where they have one: a full rollout of reach,
    avoid or cylinder takes minutes here) open, with the sliders their cables and keyframes
    ask for, and the first rollout at p = 0 scores and plays."""
    from cablegrad.scene.file import load_scene

    try:
        scene = load_scene(name, variant="quick")
        variant = "quick"
    except cg.SceneError:
        scene, variant = load_scene(name), None
    s = served_scene(name, variant=variant)
    c = s.controls
    assert len(c.sliders) == scene.num_cables * scene.optimizer.keyframes
    wait_for(lambda: c.evaluations >= 1, timeout=300, what=f"{name}'s first rollout")
    assert np.isfinite(c.state.loss) and set(c.state.metrics) == {o.name for o in scene.objects}
    assert len(s.viewer.cables) == scene.num_cables
