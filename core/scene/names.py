"""Names that become file names: the scene's (the default run folder ``runs/<scene>-...``), each
object's (``distance_maps/<object>.png``) and each cable's (kept to the same rule so that any
later output keyed by cable is safe too).

A name is refused, not rewritten: a rewritten name would make two objects share a file
(``a/b`` and ``a_b``) or make ``summary.json``'s metrics, keyed by name, disagree with the scene
file. The rule is the intersection of what Linux, macOS and Windows accept as one path
component, so a run folder can be copied anywhere:

- not empty, at most :data:`MAX_CHARS` characters and :data:`MAX_BYTES` bytes in UTF-8 (a file
  name is limited to 255 bytes, and the run folder's name adds a date to the scene's);
- no path separator (``/``, ``\\``) and none of ``: * ? " < > |`` (a drive, or characters
  Windows refuses), so a name is always one component inside its folder and never an
  absolute path;
- no control, format, surrogate or unassigned character (NUL, newline, U+202E, ...): they
  cannot be written or they hide what the name says;
- not starting with ``.`` (no ``.``, ``..`` or hidden files), not starting or ending with a
  space, not ending with ``.`` (Windows drops both);
- not a name Windows reserves for a device (``CON``, ``NUL``, ``COM1``, ...), in any case.

Object names must also differ in more than letter case: ``Ball.png`` and ``ball.png`` are one
file on macOS and Windows.
"""

from __future__ import annotations

import unicodedata

from cablegrad.errors import SceneError

MAX_CHARS = 100
MAX_BYTES = 200
FORBIDDEN = '/\\:*?"<>|'
WINDOWS_DEVICES = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(1, 10)),
                   *(f"LPT{i}" for i in range(1, 10))}

#: What a valid name looks like, for messages.
RULE = (f"1 to {MAX_CHARS} characters, no / \\ : * ? \" < > | or control characters, not "
        f"starting with '.' or a space")


def name_problem(name) -> str | None:
    """Why `name` cannot be a file name (see the module docstring), or None when it can."""
    if not isinstance(name, str):
        return f"it is a {type(name).__name__}, not a string"
    if not name:
        return "it is empty"
    if len(name) > MAX_CHARS:
        return f"it has {len(name)} characters, more than {MAX_CHARS}"
    for ch in name:
        if ch in FORBIDDEN:
            return f"it contains {ch!r}"
        category = unicodedata.category(ch)
        if category[0] == "C" or category in ("Zl", "Zp"):
            return f"it contains the control character {ch!r} (U+{ord(ch):04X})"
    if len(name.encode("utf-8")) > MAX_BYTES:
        return f"it takes {len(name.encode('utf-8'))} bytes in UTF-8, more than {MAX_BYTES}"
    if name.startswith("."):
        return "it starts with '.'"
    if name != name.strip():
        return "it starts or ends with white space"
    if name.endswith("."):
        return "it ends with '.'"
    if name.split(".")[0].upper() in WINDOWS_DEVICES:
        return f"{name.split('.')[0]!r} is a device name on Windows"
    return None


def check_name(name, what: str, where: str) -> str:
    """Return `name` if it can be a file name, else raise.

    **Arguments:**

    - `name`: the name to check.
    - `what`: what it names, e.g. ``"object name"``.
    - `where`: where it was given, e.g. ``"scene file a.toml: object 0"``.

    **Raises:** :class:`SceneError` saying why, what a name may be and what to do.
    """
    problem = name_problem(name)
    if problem is not None:
        raise SceneError(f"{where}: {what} {name!r} cannot be used: {problem}. A name becomes a "
                         f"file name in the run folder, so it must be {RULE}; rename it")
    return name


def check_distinct(names, what: str, where: str) -> None:
    """Refuse names that differ only in letter case (one file on macOS and Windows).

    **Raises:** :class:`SceneError` naming the two.
    """
    seen: dict[str, str] = {}
    for name in names:
        key = name.casefold()
        if key in seen and seen[key] != name:
            raise SceneError(f"{where}: {what}s {seen[key]!r} and {name!r} differ only in "
                             f"letter case, so they would share a file on macOS and Windows; "
                             f"rename one")
        seen[key] = name
