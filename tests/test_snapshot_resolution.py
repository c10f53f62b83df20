"""The end-of-run pictures' resolution is a scene-file key (`[render] snapshot_resolution`,
default 256) and a flag (`cablegrad run --snapshot-resolution N`); the run's `run.json` records
it (issue 30: it was fixed at 256 px, set only from Python)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import imageio.v3 as iio
import pytest
import tomllib
from pipeline_doubles import register_doubles

import cablegrad as cg
from cablegrad.cli.main import main
from cablegrad.scene.file import parse_scene
from cablegrad.testing import beam_scene


@pytest.fixture(scope="module", autouse=True)
def doubles():
    name = register_doubles()
    yield
    cg.unregister(name)


def _snapshot_sides(run: Path) -> set[int]:
    return {iio.imread(p).shape[0] for p in (run / "snapshots").glob("*.png")}


def test_the_scene_key_sets_the_snapshots_and_an_argument_overrides_it(tmp_path):
    scene = beam_scene(steps=40, frames=2, resolution=8, cables=1)
    assert scene.render.snapshot_resolution == 256
    scene = dataclasses.replace(scene, render=dataclasses.replace(scene.render,
                                                                  snapshot_resolution=20))
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast", objective="grip")
    cg.optimize(pipe, iterations=1, out=tmp_path / "a", progress=False, trajectory_frames=2)
    assert json.loads((tmp_path / "a" / "run.json").read_text())["outputs"][
        "render_resolution"] == 20
    assert _snapshot_sides(tmp_path / "a") == {20}
    cg.optimize(pipe, iterations=1, out=tmp_path / "b", progress=False, trajectory_frames=2,
                render_resolution=16)
    assert _snapshot_sides(tmp_path / "b") == {16}


def test_the_scene_file_key_is_checked():
    from cablegrad.data import scenes

    path = Path(scenes.__file__).parent / "gradcheck.toml"
    data = tomllib.loads(path.read_text())
    data["render"]["snapshot_resolution"] = 64
    assert parse_scene(data, source=path).render.snapshot_resolution == 64
    data["render"]["snapshot_resolution"] = 0
    with pytest.raises(cg.CablegradError, match="snapshot_resolution.*integer > 0"):
        parse_scene(data, source=path)


def test_the_flag(tmp_path, capsys):
    from cablegrad.data import scenes

    text = (Path(scenes.__file__).parent / "gradcheck.toml").read_text()
    assert "[backends]" not in text
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(text + '\n[backends]\nsimulator = "test-linear"\n'
                                 'renderer = "test-raycast"\n')
    run = tmp_path / "run"
    assert main(["run", str(scene_file), "--iterations", "1", "--no-progress", "--out", str(run),
                 "--snapshot-resolution", "24"]) == 0
    assert json.loads((run / "run.json").read_text())["outputs"]["render_resolution"] == 24
    assert _snapshot_sides(run) == {24}
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(scene_file), "--snapshot-resolution", "0"])
    assert exit_info.value.code == 2
    assert "snapshot_resolution must be an integer > 0, got 0" in capsys.readouterr().err
    assert main(["run", "--resume", str(run), "--snapshot-resolution", "32"]) == 3
    assert "--snapshot-resolution" in capsys.readouterr().err


def test_cablegrad_simulate_follows_the_scene_key(tmp_path):
    from cablegrad.cli.simulate import simulate_to_folder

    scene = beam_scene(steps=40, frames=2, resolution=8, cables=1)
    scene = dataclasses.replace(scene, render=dataclasses.replace(scene.render,
                                                                  snapshot_resolution=18))
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="test-raycast", objective="grip")
    simulate_to_folder(pipe, [0.2], tmp_path / "a", frames=2)
    assert _snapshot_sides(tmp_path / "a") == {18}
    simulate_to_folder(pipe, [0.2], tmp_path / "b", frames=2, resolution=14)
    assert _snapshot_sides(tmp_path / "b") == {14}
