"""The pytest plugin of cablegrad (entry point ``pytest11``: ``cablegrad``).

Inert unless used: loading it imports no framework and adds no tests. It only

- marks the conformance kit (:mod:`cablegrad.testing.contracts`) for pytest's assertion
  rewriting, so a failed check shows the values compared (pytest rewrites test files, not the
  libraries they import, unless told);
- marks every test a contract class contributes with ``cablegrad_contract``, so ``pytest -m
  cablegrad_contract`` runs the conformance checks alone.

A test runs the kit by subclassing a contract class (see docs/plugins.md).
"""

from __future__ import annotations

import sys

import pytest

KIT = "cablegrad.testing.contracts"
MARKER = "cablegrad_contract"

if KIT not in sys.modules:  # already imported (the plugin loaded late): nothing to rewrite
    pytest.register_assert_rewrite(KIT)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", f"{MARKER}: a check of the cablegrad conformance kit (cablegrad.testing)")


def pytest_collection_modifyitems(items):
    kit = sys.modules.get(KIT)
    if kit is None:  # no test module imported the kit: no contract tests
        return
    contracts = (kit.SimulatorContract, kit.RendererContract, kit.ObjectiveContract)
    for item in items:
        cls = getattr(item, "cls", None)
        if cls is not None and issubclass(cls, contracts):
            item.add_marker(MARKER)
