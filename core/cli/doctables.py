"""Generate the option tables of ``docs/scene-format.md`` from the declarations, and the
``gradcheck`` synopsis and options of ``docs/running.md`` from the command line's parser.

The scene file's keys (:data:`cablegrad.scene.file.SCHEMA`, whose ``[render]``,
``[objective]``, ``[optimizer]`` and ``[backends]`` come from the settings dataclasses of
:mod:`cablegrad.scene.model`) and every built-in plugin's ``Options`` are written as Markdown
tables between marker lines (``<!-- generated: NAME-begin -->`` ... ``-end -->``) of the doc,
so the doc says what the code accepts. Run from the repository root::

    python -m cablegrad.cli.doctables          # rewrite docs/scene-format.md, docs/running.md
    python -m cablegrad.cli.doctables --check  # exit 1 if one is out of date

``tests/test_settings.py`` runs the check. Plugins are looked up in the registry, which imports
their modules but no framework (``Options`` is a class attribute).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cablegrad.settings import markdown_table, replace_generated, schema_of

#: The command that regenerates the tables (named by the drift test's message).
COMMAND = "python -m cablegrad.cli.doctables"
#: The doc holding the tables, relative to the repository root.
DOC = Path("docs") / "scene-format.md"
#: The doc holding the generated command-line synopses.
RUNNING_DOC = Path("docs") / "running.md"
#: The subcommands whose synopsis and options docs/running.md shows generated.
COMMANDS = ("gradcheck",)

# Plugin kinds in the doc's order, with the scene-file table that takes their options and the
# built-ins listed first (any other built-in follows, sorted by name).
_PLUGIN_KINDS = {
    "simulators": ("[backends] simulator_options", ("warp", "torch", "newton")),
    "renderers": ("[backends] renderer_options", ("torch", "jax")),
    "objectives": ("[objective] options", ("grip", "avoid", "reach", "combined")),
}
_BUILTIN_PACKAGES = ("cablegrad.backends.", "cablegrad.renderers.", "cablegrad.objectives.")


def scene_key_blocks() -> dict[str, str]:
    """``{"keys-SECTION": table}`` for every section of the scene file (``keys-top`` for the
    top level)."""
    from cablegrad.scene.file import SCHEMA

    return {f"keys-{section or 'top'}": markdown_table(keys, heading="key")
            for section, keys in SCHEMA.items()}


def builtin_plugins(kind: str) -> dict[str, type]:
    """The built-in plugins of `kind` (``"simulators"``, ...) registered here, in the doc's
    order: those shipped in cablegrad's backends, renderers and objectives packages (test
    doubles and third-party plugins are not documented here)."""
    from cablegrad.plugin.registry import registered

    found = {name: cls for name, cls in registered(kind).items()
             if getattr(cls, "__module__", "").startswith(_BUILTIN_PACKAGES)}
    first = [n for n in _PLUGIN_KINDS[kind][1] if n in found]
    return {n: found[n] for n in first + sorted(set(found) - set(first))}


def plugin_options_block() -> str:
    """The Markdown of every built-in plugin's options: a heading and a table per plugin."""
    parts = []
    for kind, (table, _) in _PLUGIN_KINDS.items():
        singular = kind[:-1]
        for name, cls in builtin_plugins(kind).items():
            framework = getattr(cls, "framework", "numpy")
            parts.append(f"### {singular} `{name}`\n\n`{cls.__module__}.{cls.__qualname__}` "
                         f"({framework}); set in `{table}`.")
            options_type = getattr(cls, "Options", None)
            try:
                schema = schema_of(options_type) if options_type is not None else {}
            except TypeError as exc:
                # A plugin whose Options are not declared with option(): say so, so the doc
                # still builds and the gap is visible.
                parts.append(f"Its options are not declared with `cablegrad.settings.option` "
                             f"({exc}).")
                continue
            parts.append(markdown_table(schema) if schema else "It takes no options.")
    return "\n\n".join(parts)


def blocks() -> dict[str, str]:
    """Every generated block of the doc: ``{NAME: Markdown}``."""
    return {**scene_key_blocks(), "plugin-options": plugin_options_block()}


def generated(text: str) -> str:
    """The doc's `text` with every generated block brought up to date."""
    return replace_generated(text, blocks(), source=str(DOC))


def subcommand_parser(name: str) -> argparse.ArgumentParser:
    """The parser of ``cablegrad NAME``."""
    from cablegrad.cli.main import build_parser

    for action in build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[name]
    raise KeyError(name)


def _metavar(action: argparse.Action) -> str:
    if action.metavar is not None:
        return str(action.metavar)
    if action.choices is not None:
        return "|".join(str(c) for c in action.choices)
    return action.dest.upper()


def synopsis(name: str, width: int = 100) -> str:
    """``cablegrad NAME`` and every argument of its parser, wrapped at `width` (continuation
    lines indented by 14, as the hand-written synopses of docs/running.md)."""
    tokens = []
    for action in subcommand_parser(name)._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        if not action.option_strings:
            token = _metavar(action)
            tokens.append(f"[{token}]" if action.nargs == "?" else token)
            continue
        flag = max(action.option_strings, key=len)
        tokens.append(f"[{flag}]" if action.nargs == 0 else f"[{flag} {_metavar(action)}]")
    lines, line = [], f"cablegrad {name}"
    for token in tokens:
        if len(line) + 1 + len(token) > width:
            lines.append(line)
            line = " " * 14 + token
        else:
            line += " " + token
    return "\n".join(lines + [line])


def options_table(name: str) -> str:
    """A Markdown table of ``cablegrad NAME``'s arguments: the argument, what it does, and its
    default where argparse holds one."""
    rows = ["| argument | meaning |", "| --- | --- |"]
    for action in subcommand_parser(name)._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        shown = ", ".join(f"`{o}`" for o in action.option_strings) or f"`{_metavar(action)}`"
        if action.option_strings and action.nargs != 0:
            shown = shown[:-1] + f" {_metavar(action)}`"
        shown = shown.replace("|", "\\|")  # a table's cell, code span or not
        meaning = (action.help or "").replace("|", "\\|")
        if action.default not in (None, False, argparse.SUPPRESS):
            meaning += f" (default {action.default})"
        rows.append(f"| {shown} | {meaning} |")
    return "\n".join(rows)


def running_blocks() -> dict[str, str]:
    """Every generated block of docs/running.md: ``{NAME: Markdown}``."""
    out = {}
    for name in COMMANDS:
        out[f"{name}-synopsis"] = f"```\n{synopsis(name)}\n```"
        out[f"{name}-options"] = options_table(name)
    return out


#: Each generated doc and what generates its blocks.
DOCS = {DOC: blocks, RUNNING_DOC: running_blocks}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m cablegrad.cli.doctables",
        description=f"Regenerate the option tables of {DOC} from the declarations of the scene "
                    f"keys and the built-in plugins' Options.")
    parser.add_argument("--check", action="store_true",
                        help="only report whether the doc is up to date (exit 1 if not)")
    parser.add_argument("--root", type=Path, default=Path.cwd(),
                        help="the repository root (default: the current folder)")
    args = parser.parse_args(argv)
    if not (args.root / DOC).is_file():
        print(f"{args.root / DOC} does not exist; run from the repository root or pass --root",
              file=sys.stderr)
        return 2
    stale = 0
    for doc, make in DOCS.items():
        path = args.root / doc
        if not path.is_file():  # a partial tree (the docs checked one by one)
            print(f"{doc} does not exist here; skipped")
            continue
        text = path.read_text()
        new = replace_generated(text, make(), source=str(doc))
        if args.check:
            if new != text:
                print(f"{doc} is out of date; run `{COMMAND}`", file=sys.stderr)
                stale = 1
            else:
                print(f"{doc} is up to date")
        elif new != text:
            path.write_text(new)
            print(f"rewrote the generated tables of {doc}")
        else:
            print(f"{doc} was up to date")
    return stale


if __name__ == "__main__":
    sys.exit(main())
