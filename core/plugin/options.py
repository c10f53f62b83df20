"""The option concepts several backends share, declared once each so that one concept has one
name, one accepted set of values and one meaning in every backend (``docs/scene-format.md``
lists each backend's options). A backend's ``Options`` dataclass uses these for the shared
concepts and :func:`cablegrad.settings.option` for its own."""

from __future__ import annotations

from typing import Any

from cablegrad.settings import option

DTYPES = ("float32", "float64")


def dtype_option(doc: str = "floating-point type of the computation") -> Any:
    """``dtype``: ``"float32"`` (the default) or ``"float64"``."""
    return option("float32", kind="str", choices=DTYPES, doc=doc)


def checkpoint_every_option(default: int | None = None, doc: str | None = None) -> Any:
    """``checkpoint_every``: steps per checkpoint segment of a rollout's gradient (memory grows
    with the segment length, not with the number of steps)."""
    return option(default, kind="posint", optional=default is None,
                  doc=doc or "steps per checkpoint segment")


def max_speed_option() -> Any:
    """``max_speed``: the blow-up guard's speed limit (m/s)."""
    return option(50.0, kind="positive", doc="the stability guard's speed limit (m/s)")


def graphs_option(doc: str = "capture work as graphs (CUDA graphs on CUDA)") -> Any:
    """``graphs``: capture repeated work as graphs."""
    return option(True, kind="bool", doc=doc)


def max_pairs_option(doc: str) -> Any:
    """``max_pairs``: how many (triangle, pixel) pairs a rasterizer tests at once (a bound on its
    working memory, never on the result)."""
    return option(None, kind="posint", optional=True, doc=doc)
