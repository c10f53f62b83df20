"""Generate the option tables of ``docs/scene-format.md`` from the declarations.

The scene file's keys (:data:`cablegrad.scene.file.SCHEMA`, whose ``[render]``,
``[objective]``, ``[optimizer]`` and ``[backends]`` come from the settings dataclasses of
:mod:`cablegrad.scene.model`) and every built-in plugin's ``Options`` are written as Markdown
tables between marker lines (``<!-- generated: NAME-begin -->`` ... ``-end -->``) of the doc,
so the doc says what the code accepts. Run from the repository root::

    python -m cablegrad.cli.doctables          # rewrite docs/scene-format.md
    python -m cablegrad.cli.doctables --check  # exit 1 if it is out of date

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
    path = args.root / DOC
    if not path.is_file():
        print(f"{path} does not exist; run from the repository root or pass --root",
              file=sys.stderr)
        return 2
    text = path.read_text()
    new = generated(text)
    if args.check:
        if new != text:
            print(f"{DOC} is out of date; run `{COMMAND}`", file=sys.stderr)
            return 1
        print(f"{DOC} is up to date")
        return 0
    if new != text:
        path.write_text(new)
        print(f"rewrote the generated tables of {DOC}")
    else:
        print(f"{DOC} was up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
