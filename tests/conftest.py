"""Shared fixtures. The conformance suites are parametrised over every registered plugin whose
framework is installed here, so a new backend joins them by being registered."""

from __future__ import annotations

from cablegrad.plugin.registry import framework_available, registered


def available(kind: str) -> list[str]:
    return [name for name, cls in registered(kind).items()
            if framework_available(getattr(cls, "framework", "numpy"))]


def pytest_generate_tests(metafunc):
    for fixture, kind in (("simulator_name", "simulators"), ("renderer_name", "renderers"),
                          ("objective_name", "objectives")):
        if fixture in metafunc.fixturenames:
            metafunc.parametrize(fixture, available(kind))
