"""A renderer declares the coverage it renders (``coverages``); a scene asking for smooth
coverage from a hard-only renderer is refused by the pipeline, ``scene check`` and
``gradcheck`` (issue 30: it was rendered hard, and gradcheck printed "(smooth coverage)")."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import tomllib
from pipeline_doubles import RaycastRenderer, register_doubles

import cablegrad as cg
from cablegrad.chain.gradcheck import gradcheck, with_coverage
from cablegrad.chain.pipeline import check_coverage
from cablegrad.cli.check import check_scene
from cablegrad.cli.main import main
from cablegrad.plugin.registry import lookup, registered
from cablegrad.testing import beam_scene


@pytest.fixture(scope="module", autouse=True)
def doubles():
    name = register_doubles()
    yield
    cg.unregister(name)


def smooth_beam(renderer: str = "test-raycast"):
    import dataclasses

    scene = with_coverage(beam_scene(steps=40, frames=2, resolution=12, cables=1), "smooth")
    return dataclasses.replace(scene, backends=dataclasses.replace(
        scene.backends, simulator="test-linear", renderer=renderer))


def test_the_builtin_renderers_declare_smooth_and_the_default_is_hard_only():
    for name in ("torch", "jax"):
        assert registered("renderers")[name].coverages == ("hard", "smooth")
    assert cg.Renderer.coverages == ("hard",)
    assert RaycastRenderer.coverages == ("hard",)


@pytest.mark.parametrize("given", ["by name", "as an instance"])
def test_the_pipeline_refuses_smooth_coverage_from_a_hard_only_renderer(given):
    renderer = "test-raycast" if given == "by name" else RaycastRenderer()
    with pytest.raises(cg.InputError, match=r"smooth coverage.*'(test-raycast|RaycastRenderer)'"
                                            r".*hard coverage only.*jax, torch"):
        cg.Pipeline(smooth_beam(), simulator="test-linear", renderer=renderer)


def test_a_hard_scene_runs_on_a_hard_only_renderer():
    pipe = cg.Pipeline(with_coverage(smooth_beam(), "hard"), simulator="test-linear",
                       renderer="test-raycast")
    assert pipe.coverage == "hard"
    loss, grad = pipe.value_and_grad(np.array([0.3]))
    assert np.isfinite(loss) and grad.shape == (1,)


def test_a_renderer_option_that_overrides_the_scene_warns():
    with pytest.warns(UserWarning, match="renders hard coverage .* \\[render\\] coverage is "
                                         "'smooth'"):
        assert check_coverage(lookup("renderers", "torch"), "torch", "smooth",
                              {"coverage": "hard"}) == "hard"
    with pytest.raises(cg.InputError, match="smooth coverage"):
        check_coverage(RaycastRenderer, "test-raycast", "hard", {"coverage": "smooth"})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_coverage(lookup("renderers", "jax"), "jax", "smooth", {}) == "smooth"


def test_scene_check_reports_it():
    errors, _ = check_scene(smooth_beam())
    assert any("smooth coverage" in e and "test-raycast" in e for e in errors), errors
    errors, _ = check_scene(with_coverage(smooth_beam(), "hard"))
    assert not errors, errors


def test_gradcheck_refuses_a_named_hard_only_renderer_and_skips_an_unnamed_one(monkeypatch):
    scene = smooth_beam()
    with pytest.raises(cg.InputError, match="smooth coverage.*test-raycast"):
        gradcheck(scene, simulators=["test-linear"], renderers=["test-raycast"])
    # The installed renderers, cut to two for time: one hard-only, one with smooth coverage.
    from cablegrad.plugin import registry

    everything = registry.registered

    def two_renderers(kind, **keywords):
        found = everything(kind, **keywords)
        return {n: found[n] for n in ("test-raycast", "torch")} if kind == "renderers" else found

    monkeypatch.setattr(registry, "registered", two_renderers)
    out = gradcheck(scene, simulators=["test-linear"])
    assert [q["renderer"] for q in out["skipped"]] == ["test-raycast"]
    assert "hard coverage only" in out["skipped"][0]["why"]
    assert [(q["renderer"], q["coverage"]) for q in out["pairs"]] == [("torch", "smooth")]
    with pytest.raises(cg.InputError, match="smooth coverage"):  # none left
        monkeypatch.setattr(registry, "registered", lambda kind, **keywords: {
            n: c for n, c in everything(kind, **keywords).items() if n.startswith("test-")})
        gradcheck(scene, simulators=["test-linear"])


def _scene_file(tmp_path: Path, renderer: str, coverage: str) -> Path:
    """The shipped gradcheck scene with `renderer` and `coverage`."""
    from cablegrad.data import scenes

    text = (Path(scenes.__file__).parent / "gradcheck.toml").read_text()
    assert "[backends]" not in text and text.count("[render]\n") == 1
    text = text.replace("[render]\n", f'[render]\ncoverage = "{coverage}"\n')
    path = tmp_path / "scene.toml"
    path.write_text(text + f'\n[backends]\nsimulator = "test-linear"\nrenderer = "{renderer}"\n')
    assert tomllib.loads(path.read_text())["render"]["coverage"] == coverage
    return path


def test_the_cli_refuses_with_exit_3(tmp_path, capsys):
    path = _scene_file(tmp_path, "test-raycast", "smooth")
    assert main(["gradcheck", str(path), "--simulators", "test-linear", "--renderers",
                 "test-raycast"]) == 3
    err = capsys.readouterr().err
    assert "smooth coverage" in err and "test-raycast" in err and "(smooth coverage)" not in err
    assert main(["gradcheck", str(path), "--simulators", "test-linear", "--renderers",
                 "test-raycast", "--coverage", "hard"]) == 0
    assert "(hard coverage)" in capsys.readouterr().out
    assert main(["run", str(path), "--iterations", "1", "--no-progress", "--out",
                 str(tmp_path / "run")]) == 3
    assert "smooth coverage" in capsys.readouterr().err and not (tmp_path / "run").exists()
    assert main(["scene", "check", str(path)]) != 0
    captured = capsys.readouterr()
    assert "smooth coverage" in captured.out + captured.err
