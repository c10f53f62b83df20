"""Testing tools for cablegrad and its plugins: the conformance kit and small scenes.

- :class:`SimulatorContract`, :class:`RendererContract`, :class:`ObjectiveContract`
  (:mod:`cablegrad.testing.contracts`): test classes a plugin author subclasses, supplying a
  factory fixture, to check a backend against the stage contract (docs/plugins.md).
- :func:`beam_scene`, :func:`sphere_mesh`, :func:`synthetic_images`
  (:mod:`cablegrad.testing.scenes`): the tiny inputs the checks run on.
- :func:`ray_cast_depth` (:mod:`cablegrad.testing.reference`): a numpy ray caster.

The package is also a pytest plugin (:mod:`cablegrad.testing.pytest_plugin`, entry point
``pytest11``), inert unless a test subclasses a contract. Names are imported on first use, so
loading the plugin imports neither pytest's assertion-rewritten kit nor any framework.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SimulatorContract": "cablegrad.testing.contracts",
    "RendererContract": "cablegrad.testing.contracts",
    "ObjectiveContract": "cablegrad.testing.contracts",
    "beam_scene": "cablegrad.testing.scenes",
    "sphere_mesh": "cablegrad.testing.scenes",
    "synthetic_images": "cablegrad.testing.scenes",
    "ray_cast_depth": "cablegrad.testing.reference",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    # Lazy, so that the pytest plugin can mark the kit for assertion rewriting before it is
    # imported, and so that `import cablegrad.testing` does not need pytest.
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cablegrad.testing' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
