"""docs/running.md's `gradcheck` synopsis and options table are generated from the parser
(`python -m cablegrad.cli.doctables`), so they cannot drift from what the command accepts."""

from __future__ import annotations

import argparse
from pathlib import Path

from cablegrad.cli import doctables
from cablegrad.settings import replace_generated

ROOT = Path(__file__).resolve().parents[1]


def test_running_md_is_up_to_date():
    text = (ROOT / doctables.RUNNING_DOC).read_text()
    assert replace_generated(text, doctables.running_blocks()) == text, (
        f"the generated blocks of {doctables.RUNNING_DOC} are out of date; run "
        f"`{doctables.COMMAND}` from the repository root")


def test_the_synopsis_and_table_name_every_argument_of_the_parser():
    parser = doctables.subcommand_parser("gradcheck")
    synopsis, table = doctables.synopsis("gradcheck"), doctables.options_table("gradcheck")
    assert synopsis.startswith("cablegrad gradcheck SCENE ")
    assert all(len(line) <= 100 for line in synopsis.splitlines())
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        for flag in action.option_strings:
            assert f"[{flag}" in synopsis and f"`{flag}" in table, flag
    assert "[--coverage hard|smooth]" in synopsis and "[--fd]" in synopsis
    assert "`--eps EPS` | finite-difference step in p (a number > 0) (default 0.005)" in table


def test_the_check_reports_a_stale_synopsis(tmp_path, capsys):
    for doc in (doctables.DOC, doctables.RUNNING_DOC):
        (tmp_path / doc).parent.mkdir(exist_ok=True)
        (tmp_path / doc).write_text((ROOT / doc).read_text())
    assert doctables.main(["--check", "--root", str(tmp_path)]) == 0
    path = tmp_path / doctables.RUNNING_DOC
    good = path.read_text()
    path.write_text(good.replace(" [--json]\n```", "\n```", 1))
    assert doctables.main(["--check", "--root", str(tmp_path)]) == 1
    assert f"{doctables.RUNNING_DOC} is out of date" in capsys.readouterr().err
    assert doctables.main(["--root", str(tmp_path)]) == 0
    assert path.read_text() == good
