"""One way to declare settings, checked in one place.

Every setting of cablegrad -- a scene file's keys, the optimizer's settings, each plugin's
options -- is declared as a :class:`Key`: a *kind* (what values are accepted, from
:data:`KINDS`), a default, optional ``choices`` and a one-line doc. A plugin declares its options
as a dataclass whose fields are made by :func:`option`; :func:`parse_options` turns the keyword
options a user gave into an instance of it, rejecting unknown names (listing the accepted ones)
and ill-typed values (naming the expected value). The scene-file reader, the optimizer and the
command line check through the same declarations, and ``docs/scene-format.md``'s option tables
are generated from them (:func:`markdown_table`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from cablegrad.errors import InputError

#: Marks a key without a default that must be given.
REQUIRED = object()


@dataclass(frozen=True)
class Key:
    """One declared setting.

    **Fields:**

    - `kind`: a name in :data:`KINDS` (what values are accepted).
    - `default`: the value when the setting is not given (:data:`REQUIRED`: it must be given).
    - `doc`: one line for the documentation and error messages.
    - `choices`: optional tuple of the only accepted values.
    - `optional`: whether ``None`` is accepted (it means "the default behaviour").
    """

    kind: str
    default: Any
    doc: str
    choices: tuple | None = None
    optional: bool = False

    def accepts(self, value: Any) -> bool:
        """Whether `value` is a valid value of this setting."""
        if value is None and (self.optional or self.default is None):
            return True
        if self.choices is not None:
            return value in self.choices
        return KINDS[self.kind][0](value)

    def expected(self) -> str:
        """What a valid value is, in words (for error messages)."""
        if self.choices is not None:
            return "one of " + ", ".join(c if isinstance(c, str) else repr(c)
                                         for c in self.choices)
        return KINDS[self.kind][1]


def _is_num(v):
    # numbers.Real: numpy scalars count too (an iteration count read back from numpy, say).
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v):
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _bound(v):
    # A box corner may be open: -inf and inf (TOML has them), never nan.
    return isinstance(v, int | float) and not isinstance(v, bool) and not math.isnan(v)


def _vec3(v):
    return isinstance(v, list) and len(v) == 3 and all(_is_num(x) for x in v)


#: kind -> (check, what it accepts in words).
KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "number": (_is_num, "a finite number"),
    "positive": (lambda v: _is_num(v) and v > 0, "a number > 0"),
    "nonneg": (lambda v: _is_num(v) and v >= 0, "a number >= 0"),
    "fraction": (lambda v: _is_num(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "posint": (lambda v: _is_int(v) and v > 0, "an integer > 0"),
    "count": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str) and v != "", "a non-empty string"),
    "vec3": (_vec3, "a list of three numbers [x, y, z]"),
    "bounds3": (lambda v: isinstance(v, list) and len(v) == 3 and all(_bound(x) for x in v),
                "a list of three numbers [x, y, z] (-inf and inf allowed)"),
    "points": (lambda v: isinstance(v, list) and all(_vec3(p) for p in v),
               "a list of [x, y, z] points"),
    "times": (lambda v: isinstance(v, list) and len(v) > 0 and all(_is_num(x) for x in v),
              "a non-empty list of numbers"),
    "nodes": (lambda v: isinstance(v, list) and all(_is_int(x) and x >= 0 for x in v),
              "a list of node indices >= 0"),
    "bound": (lambda v: (_is_num(v) and v > 0) or (isinstance(v, list) and len(v) > 0 and
                                                   all(_is_num(x) and x > 0 for x in v)),
              "a number > 0 or a list of numbers > 0, one per cable"),
    "scale": (lambda v: (_is_num(v) and v > 0) or (isinstance(v, list) and len(v) == 3 and
                                                   all(_is_num(x) and x > 0 for x in v)),
              "a number > 0 or three numbers > 0 [sx, sy, sz]"),
    "rotation": (lambda v: _vec3(v) or (isinstance(v, dict) and set(v) == {"axis", "angle"}
                                        and _vec3(v["axis"]) and any(v["axis"])
                                        and _is_num(v["angle"])),
                 "three Euler angles [x, y, z] in degrees, or { axis = [x, y, z], angle = "
                 "degrees }"),
    "table": (lambda v: isinstance(v, dict), "a table"),
    "tables": (lambda v: isinstance(v, list) and all(isinstance(x, dict) for x in v),
               "an array of tables"),
    "list[number]": (lambda v: isinstance(v, list) and all(_is_num(x) for x in v),
                     "a list of numbers"),
}

#: Option names that were renamed when every backend got one name per concept: old -> new.
RENAMED = {"checkpoint_steps": "checkpoint_every", "segment_steps": "checkpoint_every",
           "cuda_graph": "graphs", "fragment_budget": "max_pairs"}


def option(default: Any = REQUIRED, *, kind: str, doc: str, choices: tuple | None = None,
           optional: bool = False) -> Any:
    """A dataclass field declaring one plugin option.

    **Arguments:**

    - `default`: the value when the option is not given.
    - `kind`: what values are accepted (a name in :data:`KINDS`).
    - `doc`: one line for the documentation.
    - `choices`: optional tuple of the only accepted values.
    - `optional`: whether ``None`` is accepted.

    **Returns:** a ``dataclasses.field`` carrying the :class:`Key` in its metadata.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown setting kind {kind!r}; kinds: {', '.join(KINDS)}")
    key = Key(kind, default, doc, choices, optional)
    if default is REQUIRED:
        return dataclasses.field(metadata={"key": key})
    if isinstance(default, list | dict | set):
        # A dataclass may not share a mutable default: every instance gets its own copy.
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default),
                                 metadata={"key": key})
    return dataclasses.field(default=default, metadata={"key": key})


def schema_of(options_type: type) -> dict[str, Key]:
    """``{name: Key}`` of a dataclass whose fields were declared with :func:`option`."""
    if not dataclasses.is_dataclass(options_type):
        raise TypeError(f"{options_type!r} is not a dataclass of options")
    out = {}
    for f in dataclasses.fields(options_type):
        if "key" not in f.metadata:
            raise TypeError(f"{options_type.__qualname__}.{f.name} is not declared with "
                            f"cablegrad.settings.option(...)")
        out[f.name] = f.metadata["key"]
    return out


def check_value(name: str, key: Key, value: Any, where: str = "", *,
                error: type[Exception] = InputError) -> None:
    """Reject an invalid value of one declared setting.

    **Arguments:**

    - `name`: the setting's name.
    - `key`: its declaration.
    - `value`: the value a user gave.
    - `where`: what the setting belongs to, for the message (empty: the name alone).
    - `error`: the exception class raised.

    **Raises:** `error` with ``"<where>: <name> must be <expected>, got <value> (<doc>)"``: the
    one message every reader of settings (scene file, optimizer, command line, plugins) gives.
    """
    if (key.default is REQUIRED and value is None) or not key.accepts(value):
        expected = key.expected() + (" or none" if key.optional else "")
        prefix = f"{where}: " if where else ""
        raise error(f"{prefix}{name} must be {expected}, got {value!r} ({key.doc})")


def check_table(schema: Mapping[str, Key], given: Mapping[str, Any], where: str, *,
                error: type[Exception] = InputError, see: str | None = None) -> None:
    """Reject unknown names and invalid values of `given` against `schema`.

    **Arguments:**

    - `schema`: ``{name: Key}``.
    - `given`: the settings a user wrote.
    - `where`: what the settings belong to, for the messages (``"[optimizer]"``,
      ``"the torch simulator's options"``).
    - `error`: the exception class raised.
    - `see`: where the settings are documented, appended to the message of an unknown name
      (``"docs/scene-format.md"``).
    """
    if not isinstance(given, Mapping):
        raise error(f"{where} must be a table of settings, got {type(given).__name__}")
    for name, value in given.items():
        if name not in schema:
            hint = ""
            if name in RENAMED and RENAMED[name] in schema:
                hint = f" ({name!r} is now called {RENAMED[name]!r})"
            accepted = ", ".join(schema) or "none"
            tail = f" (see {see})" if see else ""
            raise error(f"{where}: unknown setting {name!r}{hint}; accepted: {accepted}{tail}")
        check_value(name, schema[name], value, where, error=error)
    missing = [n for n, k in schema.items() if k.default is REQUIRED and n not in given]
    if missing:
        raise error(f"{where}: missing required setting(s) "
                    + "; ".join(f"{n} ({schema[n].doc})" for n in missing))


def resolve_table(schema: Mapping[str, Key], given: Mapping[str, Any], where: str, *,
                  error: type[Exception] = InputError, see: str | None = None) -> dict[str, Any]:
    """Check `given` against `schema` (:func:`check_table`) and fill in the defaults.

    **Returns:** ``{name: value}`` for every name of `schema`, in its order; defaults are copies,
    so changing a returned list leaves the declaration alone.
    """
    check_table(schema, given, where, error=error, see=see)
    return {name: given[name] if name in given else copy.deepcopy(key.default)
            for name, key in schema.items()}


def parse_options(options_type: type, given: Mapping[str, Any], where: str) -> Any:
    """Check `given` against the options dataclass `options_type` and build it.

    **Returns:** an instance of `options_type` (defaults filled in).

    **Raises:** :class:`cablegrad.InputError` naming the unknown or invalid option and the
    accepted ones.
    """
    if isinstance(given, options_type):
        return given
    check_table(schema_of(options_type), given, where)
    return options_type(**dict(given))


def options_dict(options: Any) -> dict[str, Any]:
    """A plain ``{name: value}`` of an options instance (JSON-ready where the values are)."""
    return {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}


def toml_value(value: Any) -> str:
    """`value` written as in a TOML file (``true``, ``"gd"``, ``[0.0, 1.0]``, ``{}``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    return repr(value)


def markdown_table(schema: Mapping[str, Key], *, heading: str = "option") -> str:
    """A Markdown table of `schema`: name, accepted values, default, meaning.

    **Arguments:**

    - `schema`: ``{name: Key}``.
    - `heading`: the first column's heading (``"key"`` for a scene file's table).
    """
    rows = [f"| {heading} | accepts | default | meaning |", "| --- | --- | --- | --- |"]
    for name, key in schema.items():
        accepts = key.expected() + (" or none" if key.optional else "")
        default = "**required**" if key.default is REQUIRED else (
            "none" if key.default is None else f"`{toml_value(key.default)}`")
        doc = key.doc.replace("|", "\\|")
        rows.append(f"| `{name}` | {accepts} | {default} | {doc} |")
    return "\n".join(rows)


def _marker(name: str, end: str) -> str:
    return f"<!-- generated: {name}-{end} -->"


def replace_generated(text: str, blocks: Mapping[str, str], *, source: str = "the text") -> str:
    """`text` with every generated block replaced by its new contents.

    A block is the text between ``<!-- generated: NAME-begin -->`` and
    ``<!-- generated: NAME-end -->`` (each on its own line); the markers stay.

    **Arguments:**

    - `text`: a Markdown document.
    - `blocks`: ``{NAME: contents}``; every NAME must have its markers in `text`, and every
      block of `text` must be in `blocks`.
    - `source`: what `text` is, for the messages.

    **Raises:** ``ValueError`` naming a block without its markers, or a block of `text` that
    `blocks` lacks (a stale one).
    """
    found = re.findall(r"<!-- generated: (.+?)-begin -->", text)
    stale = [n for n in found if n not in blocks]
    if stale:
        raise ValueError(f"{source} has generated block(s) {', '.join(stale)} that nothing "
                         f"generates; remove their markers")
    for name, contents in blocks.items():
        begin, end = _marker(name, "begin"), _marker(name, "end")
        if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
            raise ValueError(f"{source} needs the lines {begin} and {end}, once each and in "
                             f"that order, around the generated {name!r} block")
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = f"{head}{begin}\n{contents.strip()}\n{end}{tail}"
    return text


@dataclass(frozen=True)
class NoOptions:
    """The options of a plugin that takes none."""
