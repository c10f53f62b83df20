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

import dataclasses
import math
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
            return "one of " + ", ".join(repr(c) for c in self.choices)
        return KINDS[self.kind][1]


def _is_num(v):
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _vec3(v):
    return isinstance(v, list) and len(v) == 3 and all(_is_num(x) for x in v)


#: kind -> (check, what it accepts in words).
KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "number": (_is_num, "a finite number"),
    "positive": (lambda v: _is_num(v) and v > 0, "a number > 0"),
    "nonneg": (lambda v: _is_num(v) and v >= 0, "a number >= 0"),
    "fraction": (lambda v: _is_num(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "posint": (lambda v: _is_int(v) and v > 0, "an integer > 0"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str) and v != "", "a non-empty string"),
    "vec3": (_vec3, "a list of three numbers [x, y, z]"),
    "points": (lambda v: isinstance(v, list) and all(_vec3(p) for p in v),
               "a list of [x, y, z] points"),
    "times": (lambda v: isinstance(v, list) and len(v) > 0 and all(_is_num(x) for x in v),
              "a non-empty list of numbers"),
    "nodes": (lambda v: isinstance(v, list) and all(_is_int(x) and x >= 0 for x in v),
              "a list of node indices >= 0"),
    "bound": (lambda v: (_is_num(v) and v > 0) or (isinstance(v, list) and len(v) > 0 and
                                                   all(_is_num(x) and x > 0 for x in v)),
              "a number > 0 or a list of numbers > 0, one per cable"),
    "table": (lambda v: isinstance(v, dict), "a table"),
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


def check_table(schema: Mapping[str, Key], given: Mapping[str, Any], where: str, *,
                error: type[Exception] = InputError) -> None:
    """Reject unknown names and invalid values of `given` against `schema`.

    **Arguments:**

    - `schema`: ``{name: Key}``.
    - `given`: the settings a user wrote.
    - `where`: what the settings belong to, for the messages (``"[optimizer]"``,
      ``"the torch simulator's options"``).
    - `error`: the exception class raised.
    """
    if not isinstance(given, Mapping):
        raise error(f"{where} must be a table of settings, got {type(given).__name__}")
    for name, value in given.items():
        if name not in schema:
            hint = ""
            if name in RENAMED and RENAMED[name] in schema:
                hint = f" ({name!r} is now called {RENAMED[name]!r})"
            accepted = ", ".join(schema) or "none"
            raise error(f"{where}: unknown setting {name!r}{hint}; accepted: {accepted}")
        key = schema[name]
        if key.default is REQUIRED and value is None or not key.accepts(value):
            raise error(f"{where}: {name} = {value!r} is not valid; expected {key.expected()} "
                        f"({key.doc})")
    missing = [n for n, k in schema.items() if k.default is REQUIRED and n not in given]
    if missing:
        raise error(f"{where}: missing required setting(s) {', '.join(missing)}")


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


def markdown_table(schema: Mapping[str, Key]) -> str:
    """A Markdown table of `schema`: name, accepted values, default, meaning."""
    rows = ["| option | accepts | default | meaning |", "| --- | --- | --- | --- |"]
    for name, key in schema.items():
        accepts = key.expected() + (" or none" if key.optional else "")
        default = "required" if key.default is REQUIRED else (
            "none" if key.default is None else repr(key.default).replace("'", '"'))
        rows.append(f"| `{name}` | {accepts} | {default} | {key.doc} |")
    return "\n".join(rows)


@dataclass(frozen=True)
class NoOptions:
    """The options of a plugin that takes none."""
