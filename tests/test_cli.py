"""The command line: plugins, scene check, --help everywhere, errors as messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import tomllib

import cablegrad as cg
from cablegrad.cli.main import build_parser, main


def run(*args):
    return subprocess.run([sys.executable, "-m", "cablegrad", *args], capture_output=True,
                          text=True)


def test_plugins_json_has_the_three_groups():
    out = run("plugins", "--json")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert set(info) == {"simulators", "renderers", "objectives", "generators", "plugins"}
    for kind in ("simulators", "renderers", "objectives"):
        for row in info[kind]:
            assert {"name", "framework", "available", "error"} <= set(row)
    builtins = next(p for p in info["plugins"] if p["name"] == "builtins")
    assert builtins["available"] and builtins["builtin"] and builtins["problems"] == []


def test_plugins_table(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "simulators:" in out and "renderers:" in out and "objectives:" in out


def test_scene_check_summarises_the_example(capsys):
    assert main(["scene", "check", "example"]) == 0
    out = capsys.readouterr().out
    for word in ("nodes", "tetrahedra", "surface triangles", "cable0: 6 via points",
                 "ball: sphere, target", "6 cameras", "5000 steps", "1 frame"):
        assert word in out


def test_scene_check_json(capsys):
    assert main(["scene", "check", "example", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["robot"]["tetrahedra"] > 0 and summary["simulation"]["steps"] == 5000
    assert summary["cables"][0]["via_points"] == 6


def test_scene_check_checks_every_variant_and_reports_both_time_step_estimates(capsys):
    assert main(["scene", "check", "reach"]) == 0
    out = capsys.readouterr().out
    assert "variant quick: ok" in out
    # With the cables at the scene's pull-ratio bound ([optimizer] upper = 6) in the estimate.
    assert "eigenvalue of M^-1 K: 8.34e-05 s; element-height bound: 5.14e-05 s" in out
    assert "with the cables at p <= 6" in out
    assert "the elastic model at rest alone: 9.17e-05 s" in out
    assert main(["scene", "check", "reach", "--quick", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["checked"] == ["variant quick"] and report["variants"] == {}
    assert report["simulation"]["stable_dt"]["method"] == "eigenvalue"


def test_json_output_is_alone_on_stdout_even_if_something_prints(capsys, monkeypatch):
    import cablegrad.cli.main as cli_main

    real = cli_main._cmd_plugins

    def noisy(args):
        print("Warp 1.20.1 initialized:")   # as a framework's banner would
        return real(args)

    monkeypatch.setattr(cli_main, "_cmd_plugins", noisy)
    parser = build_parser()
    monkeypatch.setattr(cli_main, "build_parser", lambda: parser)
    parser._subparsers._group_actions[0].choices["plugins"].set_defaults(func=noisy)
    assert main(["plugins", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["plugins"]
    assert "Warp 1.20.1 initialized:" in captured.err


def test_scene_check_rejects_bad_input_with_a_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[robot]\ngenerator = "beam"\nspeed = 3\n')
    out = run("scene", "check", str(bad))
    assert out.returncode == 3  # an input error (docs/cli.md)
    assert "[robot]: unknown setting 'speed'; accepted: mesh, generator" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("flag, value, setting", [
    ("--method", "sgd", {"method": "sgd"}),
    ("--result", "first", {"result": "first"}),
    ("--lr", "-1", {"lr": -1.0}),
    ("--iterations", "0", {"iterations": 0}),
])
def test_run_checks_optimizer_options_as_the_scene_file_does(flag, value, setting, capsys):
    # One declaration (OptimizerSettings), one message: the command line's equals the scene
    # file's [optimizer] message after the part saying where the setting was written.
    with pytest.raises(SystemExit) as exc:
        main(["run", "example", flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    (name, v), = setting.items()
    data = tomllib.loads(cg.load_scene("example").source_text)
    data["optimizer"][name] = v
    with pytest.raises(cg.SceneError) as from_file:
        cg.parse_scene(data)
    message = str(from_file.value).split("[optimizer]: ", 1)[1]
    assert f"argument {flag}: {message}" in err
    assert f"{name} must be" in message


def test_run_help_lists_the_declared_choices(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "--method {gd,adam,lbfgs}" in out and "--result {last,best}" in out


def _commands(parser, prefix=()):
    yield prefix
    for action in parser._actions:
        if action.__class__.__name__ == "_SubParsersAction":
            for name, sub in action.choices.items():
                yield from _commands(sub, (*prefix, name))


@pytest.mark.parametrize("command", list(_commands(build_parser())))
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    assert exc.value.code == 0
    assert "usage: cablegrad" in capsys.readouterr().out


def test_plugins_shows_batching_and_survives_a_closed_pipe():
    """Each simulator says whether it batches natively; a reader that stops early (`| head`)
    ends the command quietly with exit 0, no BrokenPipeError traceback."""
    import subprocess
    import sys

    proc = subprocess.run(f"{sys.executable} -m cablegrad plugins | head -2", shell=True,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    full = subprocess.run([sys.executable, "-m", "cablegrad", "plugins"], capture_output=True,
                          text=True, timeout=120).stdout
    sims = full.split("renderers:")[0]
    assert "batch looped" in sims or "batch native" in sims
