"""A correct objective double that mutation tests of the ObjectiveContract break on purpose
(tests/conformance/test_mutants.py): half the scaled sum of squared robot depths."""

from __future__ import annotations

from dataclasses import dataclass

import cablegrad as cg
from cablegrad.settings import option


@dataclass(frozen=True)
class ScaleOptions:
    scale: float = option(1.0, kind="positive", doc="factor on the loss")


class Squares(cg.Objective):
    """``0.5 scale sum(d^2)`` over every object's robot depth, in the images' framework."""

    framework = "any"
    Options = ScaleOptions

    def forward(self, images):
        from array_api_compat import array_namespace

        depths = {name: im.robot_depth for name, im in images.items()}
        xp = array_namespace(*depths.values())
        loss = sum(xp.sum(d * d) for d in depths.values()) * (0.5 * self.options.scale)
        return loss, depths

    def vjp(self, residuals, g=1.0):
        return {name: d * (g * self.options.scale) for name, d in residuals.items()}
