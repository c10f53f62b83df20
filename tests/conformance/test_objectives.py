"""Conformance: the built-in objectives held to the Objective contract by the kit plugin
authors use (:class:`cablegrad.testing.ObjectiveContract`), one subclass per objective. The kit
also checks that each gives the same loss and gradients whichever framework the images are in."""

from __future__ import annotations

import pytest

from cablegrad.plugin import registry
from cablegrad.testing import ObjectiveContract


class BuiltinObjective(ObjectiveContract):
    """The kit on the registered objective `name` with its default options."""

    name: str

    @pytest.fixture
    def make_objective(self):
        cls = registry.lookup("objectives", self.name)
        return lambda **options: cls(**options)


class TestGrip(BuiltinObjective):
    name = "grip"


class TestAvoid(BuiltinObjective):
    name = "avoid"


class TestReach(BuiltinObjective):
    name = "reach"


class TestCombined(BuiltinObjective):
    name = "combined"


class WithUnseenGap(ObjectiveContract):
    """The kit on the registered objective `name` with the ``unseen_gap`` option (issue 29)
    on, its other options as the kit sets them."""

    name: str

    @pytest.fixture
    def make_objective(self):
        cls = registry.lookup("objectives", self.name)
        return lambda **options: cls(**{"unseen_gap": 0.01, **options})


class TestGripUnseenGap(WithUnseenGap):
    name = "grip"


class TestReachUnseenGap(WithUnseenGap):
    name = "reach"


class TestCombinedUnseenGap(WithUnseenGap):
    name = "combined"


def test_every_builtin_objective_is_checked():
    checked = {cls.name for cls in BuiltinObjective.__subclasses__()}
    builtin = {name for name, cls in registry.registered("objectives").items()
               if cls.__module__.startswith("cablegrad.")}
    assert builtin <= checked, f"built-in objectives without a conformance class: " \
                               f"{sorted(builtin - checked)}"
