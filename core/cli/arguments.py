"""Command-line argument types checked by the settings kinds (cablegrad.settings.KINDS), so a
number given on the command line is refused with the same words as in a scene file."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from cablegrad.settings import KINDS


def kind_type(kind: str, convert: Callable[[str], object]) -> Callable[[str], object]:
    """An argparse ``type`` converting with `convert` and accepting what settings kind `kind`
    accepts."""
    check, expected = KINDS[kind]

    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not check(value):
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
        return value

    parse.__name__ = kind  # argparse names the type in some of its messages
    return parse


positive_int = kind_type("posint", int)
positive_float = kind_type("positive", float)
