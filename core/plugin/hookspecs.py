"""Hook specifications of cablegrad (pluggy, in the style of pytest and datasette).

A plugin is any module or object with functions marked by :data:`hookimpl`. Each hook returns a
dict mapping names to classes ("register by return value"). Plugins are found through the
entry-point group ``cablegrad``; the built-in backends are registered through that same group.

Hooks must not import Warp, PyTorch or JAX: a backend imports its framework when it is
constructed, so listing plugins stays cheap and works without any framework installed.
"""

from __future__ import annotations

import pluggy

PROJECT = "cablegrad"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def cablegrad_simulators() -> dict[str, type]:
    """Return ``{name: Simulator subclass}`` for the simulators this plugin provides."""


@hookspec
def cablegrad_renderers() -> dict[str, type]:
    """Return ``{name: Renderer subclass}`` for the renderers this plugin provides."""


@hookspec
def cablegrad_objectives() -> dict[str, type]:
    """Return ``{name: Objective subclass}`` for the objectives this plugin provides."""


@hookspec
def cablegrad_generators() -> dict[str, object]:
    """Return ``{name: callable(**params) -> TetMesh-building result}`` for robot generators.

    A generator is a callable taking keyword parameters (from a scene file's ``[robot]`` table)
    and returning a :class:`cablegrad.scene.generators.GeneratedRobot`.
    """
