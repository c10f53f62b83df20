"""Shared test configuration.

The built-in backends are checked against the stage contract by tests/conformance, which
subclasses the conformance kit's classes (cablegrad.testing) once per backend, as a plugin
author does. tests/test_torch_raster.py's renderer tests take `renderer_name` and run on every
built-in renderer whose framework is installed here (a third-party renderer installed alongside
is checked by its own tests with the kit, not by these).
"""

from __future__ import annotations

from cablegrad.frameworks import framework_available
from cablegrad.plugin.registry import registered

# The walkthrough plugin of docs/plugins.md is a package of its own, with its own pytest
# configuration: CI installs it and runs `python -m pytest tests/thirdparty_renderer/tests`
# after the project's tests, so the project's run leaves it alone.
collect_ignore = ["thirdparty_renderer"]


def builtins_available(kind: str) -> list[str]:
    """Names of cablegrad's own plugins of `kind` whose framework is installed here."""
    return [name for name, cls in registered(kind).items()
            if cls.__module__.startswith("cablegrad.")
            and framework_available(getattr(cls, "framework", "numpy"))]


def pytest_generate_tests(metafunc):
    if "renderer_name" in metafunc.fixturenames:
        metafunc.parametrize("renderer_name", builtins_available("renderers"))
