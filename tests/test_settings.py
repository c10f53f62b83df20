"""One declaration of settings: the checks and messages of cablegrad.settings, the generated
tables of docs/scene-format.md, and no references to documents outside the repository."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

import cablegrad as cg
from cablegrad.cli import doctables
from cablegrad.cli.main import build_parser
from cablegrad.scene.file import SCHEMA
from cablegrad.scene.model import OptimizerSettings
from cablegrad.settings import (
    REQUIRED,
    Key,
    check_table,
    markdown_table,
    option,
    parse_options,
    replace_generated,
    resolve_table,
    schema_of,
)

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class _Options:
    size: int = option(3, kind="posint", doc="how many")
    mode: str = option("fast", kind="str", choices=("fast", "exact"), doc="how")
    limit: float = option(None, kind="positive", optional=True, doc="at most this")
    names: list = option([], kind="times", doc="a list default")


def test_unknown_and_renamed_options_list_the_accepted_ones():
    with pytest.raises(cg.InputError, match=r"the test options: unknown setting 'colour'; "
                                            r"accepted: size, mode, limit, names$"):
        parse_options(_Options, {"colour": 1}, "the test options")
    schema = {"checkpoint_every": Key("posint", None, "steps", optional=True)}
    with pytest.raises(cg.InputError, match=r"'checkpoint_steps' is now called "
                                            r"'checkpoint_every'\); accepted: checkpoint_every"):
        check_table(schema, {"checkpoint_steps": 4}, "x")


@pytest.mark.parametrize("given, match", [
    ({"size": 0}, r"opts: size must be an integer > 0, got 0 \(how many\)"),
    ({"size": True}, r"size must be an integer > 0, got True"),
    ({"mode": "slow"}, r"mode must be one of fast, exact, got 'slow' \(how\)"),
    ({"limit": -1.0}, r"limit must be a number > 0 or none, got -1.0"),
    ({"names": [1, "a"]}, r"names must be a non-empty list of numbers"),
])
def test_ill_typed_options_name_what_is_expected(given, match):
    with pytest.raises(cg.InputError, match=match):
        parse_options(_Options, given, "opts")


def test_parse_options_fills_defaults_and_copies_mutable_ones():
    a, b = parse_options(_Options, {}, "o"), parse_options(_Options, {"limit": 2.5}, "o")
    assert (a.size, a.mode, a.limit, b.limit) == (3, "fast", None, 2.5)
    a.names.append(1.0)
    assert b.names == [] and _Options().names == []


def test_required_settings_and_resolve_table():
    schema = {"path": Key("str", REQUIRED, "where"), "n": Key("posint", 2, "count"),
              "at": Key("vec3", [0.0, 0.0, 0.0], "a point")}
    with pytest.raises(ValueError, match=r"t: missing required setting\(s\) path \(where\)"):
        check_table(schema, {}, "t", error=ValueError)
    out = resolve_table(schema, {"path": "a.msh"}, "t", see="docs/x.md")
    assert out == {"path": "a.msh", "n": 2, "at": [0.0, 0.0, 0.0]}
    out["at"][0] = 5.0
    assert schema["at"].default == [0.0, 0.0, 0.0]
    with pytest.raises(cg.InputError, match=r"accepted: path, n, at \(see docs/x.md\)"):
        resolve_table(schema, {"path": "a", "m": 1}, "t", see="docs/x.md")


def test_option_rejects_an_unknown_kind():
    with pytest.raises(ValueError, match="unknown setting kind 'colour'"):
        option(1, kind="colour", doc="x")


def test_markdown_table_writes_toml_values():
    table = markdown_table(schema_of(_Options), heading="key")
    assert table.splitlines()[0] == "| key | accepts | default | meaning |"
    assert '| `mode` | one of fast, exact | `"fast"` | how |' in table
    assert "| `limit` | a number > 0 or none | none | at most this |" in table


def test_the_optimizer_scene_file_and_cli_share_one_declaration():
    from cablegrad.run.optimize import _check_settings

    schema = schema_of(OptimizerSettings)
    assert SCHEMA["optimizer"] == schema
    with pytest.raises(cg.InputError) as from_optimizer:
        _check_settings("sgd", 0.1, 5, 0.0, None, 1, 1, "last")
    data = {"robot": {"generator": "beam"}, "optimizer": {"method": "sgd"}}
    with pytest.raises(cg.SceneError) as from_file:
        cg.parse_scene(data)
    message = str(from_optimizer.value).split(": ", 1)[1]
    assert message.startswith("method must be one of gd, adam, lbfgs, got 'sgd'")
    assert str(from_file.value).endswith("[optimizer]: " + message)
    parser = build_parser()
    run = parser._subparsers._group_actions[0].choices["run"]
    choices = {a.dest: a.choices for a in run._actions if a.dest in ("method", "result")}
    assert choices == {"method": schema["method"].choices, "result": schema["result"].choices}


def test_every_builtin_plugin_declares_its_options():
    for kind in ("simulators", "renderers", "objectives"):
        plugins = doctables.builtin_plugins(kind)
        assert plugins, kind
        for cls in plugins.values():
            schema_of(cls.Options)  # raises for a field not declared with option()


# ------------------------------------------------------------------------- generated doc tables
def test_scene_format_tables_are_up_to_date():
    path = ROOT / doctables.DOC
    text = path.read_text()
    assert doctables.generated(text) == text, (
        f"the generated tables of {doctables.DOC} are out of date; run `{doctables.COMMAND}` "
        f"from the repository root")


def test_the_doc_has_a_table_of_every_plugins_options():
    text = (ROOT / doctables.DOC).read_text()
    for kind in ("simulators", "renderers", "objectives"):
        for name in doctables.builtin_plugins(kind):
            assert f"### {kind[:-1]} `{name}`" in text, (kind, name)


def test_doctables_check_reports_drift(tmp_path, capsys):
    doc = tmp_path / doctables.DOC
    doc.parent.mkdir()
    text = (ROOT / doctables.DOC).read_text()
    doc.write_text(text)
    assert doctables.main(["--check", "--root", str(tmp_path)]) == 0
    doc.write_text(text.replace("| `dt` |", "| `dt_old` |"))
    assert doctables.main(["--check", "--root", str(tmp_path)]) == 1
    assert doctables.COMMAND in capsys.readouterr().err
    assert doctables.main(["--root", str(tmp_path)]) == 0
    assert doc.read_text() == text


def test_replace_generated_needs_its_markers():
    text = "a\n<!-- generated: t-begin -->\nold\n<!-- generated: t-end -->\nb\n"
    assert replace_generated(text, {"t": "new"}) == (
        "a\n<!-- generated: t-begin -->\nnew\n<!-- generated: t-end -->\nb\n")
    with pytest.raises(ValueError, match="needs the lines <!-- generated: u-begin -->"):
        replace_generated(text, {"t": "x", "u": "y"})
    with pytest.raises(ValueError, match="generated block\\(s\\) t that nothing generates"):
        replace_generated(text, {})


# ------------------------------------------------------------ references outside the repository
# Spelled in pieces so that this file does not match itself.
# The file names in capitals (docs/experiments.md is this repository's own).
_OUTSIDE = [re.escape(p) for p in ("DESIGN" + ".md", "EXPERIMENTS" + ".md", "../" + "shared")]
_OUTSIDE.append("(?i:design" + r"\s+" + "document)")
_SEARCHED = ["core", "backends", "renderers", "objectives", "tests", "docs", "benchmarks",
             "README.md"]
_TEXT = {".py", ".md", ".toml", ".txt", ".json", ".cfg", ".yml", ".yaml", ".rst", ".csv", ""}


def _files():
    for name in _SEARCHED:
        top = ROOT / name
        paths = [top] if top.is_file() else sorted(top.rglob("*"))
        for path in paths:
            if path.is_file() and path.suffix in _TEXT and "__pycache__" not in path.parts:
                yield path


def test_nothing_refers_to_documents_outside_the_repository():
    pattern = re.compile("|".join(_OUTSIDE))
    found = []
    for path in _files():
        text = path.read_text(errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            if pattern.search(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:80]}")
    assert not found, ("modules and docs must not refer to documents outside the repository; "
                       "point at the doc in docs/ that holds the content instead:\n"
                       + "\n".join(found))
