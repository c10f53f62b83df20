"""The conformance kit itself: its pytest plugin is inert until used, a contract fails a backend
that breaks it, and docs/plugins.md quotes the walkthrough package exactly."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
WALKTHROUGH = ROOT / "tests" / "thirdparty_renderer"
PLUGIN = "cablegrad.testing.pytest_plugin"


def _pytest(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """pytest in `tmp_path` with its own (empty) configuration and only the kit's plugin, named
    with ``-p`` (entry points are not loaded, so the result does not depend on whether this
    checkout's metadata is installed)."""
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    env = {**os.environ, "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-p", PLUGIN,
                           *args], cwd=tmp_path, env=env, capture_output=True, text=True)


def test_pyproject_registers_the_pytest_plugin():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["entry-points"]["pytest11"] == {"cablegrad": PLUGIN}


def test_loading_the_plugin_imports_no_framework_and_not_the_kit():
    code = (f"import sys, {PLUGIN}; "
            "print(sorted(m for m in ('torch', 'jax', 'warp', 'newton') if m in sys.modules), "
            "'cablegrad.testing.contracts' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True).stdout.strip()
    assert out == "[] False"


def test_importing_the_contracts_adds_no_tests(tmp_path):
    (tmp_path / "test_imports.py").write_text(
        "from cablegrad.testing import ObjectiveContract, RendererContract, SimulatorContract\n")
    result = _pytest(tmp_path, "-q")
    assert result.returncode == 5, result.stdout + result.stderr  # 5: no tests collected


OBJECTIVES = '''
from dataclasses import dataclass

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.settings import option
from cablegrad.testing import ObjectiveContract


@dataclass(frozen=True)
class ScaleOptions:
    scale: float = option(1.0, kind="positive", doc="factor on the loss")


class Squares(cg.Objective):
    """0.5 scale sum(d^2) over the target's robot depth: a correct objective."""

    framework = "numpy"
    Options = ScaleOptions

    def forward(self, images):
        d = np.asarray(images["ball"].robot_depth)
        return np.asarray(0.5 * self.options.scale * np.sum(d * d)), d

    def vjp(self, residuals, g=1.0):
        return {"ball": g * self.options.scale * residuals}


class Remembers(Squares):
    """Keeps the last evaluation on the instance: breaks re-entrancy."""

    def forward(self, images):
        loss, self._last = super().forward(images)
        return loss, None

    def vjp(self, residuals, g=1.0):
        return super().vjp(self._last, g)


class Flat(Squares):
    """Returns the loss as a (1,) array, not a 0-d one."""

    def forward(self, images):
        loss, residuals = super().forward(images)
        return loss.reshape(1), residuals


class TestSquares(ObjectiveContract):
    @pytest.fixture
    def make_objective(self):
        return Squares


class TestRemembers(ObjectiveContract):
    @pytest.fixture
    def make_objective(self):
        return Remembers


class TestFlat(ObjectiveContract):
    @pytest.fixture
    def make_objective(self):
        return Flat
'''


def test_the_kit_passes_a_correct_backend_and_fails_broken_ones(tmp_path):
    (tmp_path / "test_objectives.py").write_text(textwrap.dedent(OBJECTIVES))
    result = _pytest(tmp_path, "-rA", "-m", "cablegrad_contract")
    out = result.stdout
    outcomes = dict((test, outcome) for outcome, test in re.findall(
        r"^(PASSED|FAILED|SKIPPED|ERROR) test_objectives.py::(\S+)", out, re.M))
    correct = {t: o for t, o in outcomes.items() if t.startswith("TestSquares::")}
    assert len(correct) >= 7 and set(correct.values()) == {"PASSED"}, out
    failed = {t for t, o in outcomes.items() if o == "FAILED"}
    assert {t for t in failed if t.startswith("TestRemembers::")} == {
        "TestRemembers::test_reentrant"}, out
    assert "TestFlat::test_loss_is_a_0d_array_and_gradients_match_the_images" in failed, out
    # The plugin has pytest rewrite the kit's assertions: the failure shows the values compared.
    assert "assert (1,) == ()" in out, out


def _quoted_files(doc: str) -> dict[str, str]:
    blocks = re.findall(r"<!-- file: (\S+) -->\n```[a-z]*\n(.*?)```", doc, re.S)
    return dict(blocks)


def test_docs_quote_the_walkthrough_package_exactly():
    quoted = _quoted_files((ROOT / "docs" / "plugins.md").read_text())
    files = {p.relative_to(ROOT).as_posix() for p in WALKTHROUGH.rglob("*")
             if p.is_file() and p.suffix in (".py", ".toml")
             and not any(part.endswith(".egg-info") or part in ("__pycache__", "build")
                         for part in p.parts)}
    assert set(quoted) == files, "docs/plugins.md must quote every file of the walkthrough"
    for path, text in quoted.items():
        assert text == (ROOT / path).read_text(), f"docs/plugins.md's copy of {path} differs"


def test_the_walkthrough_renderer_is_under_80_lines():
    assert len((WALKTHROUGH / "cablegrad_bruteforce.py").read_text().splitlines()) < 80
