"""Shared set-up of the cross-backend benchmarks: the paper-sized trunk scene and device lists."""

from __future__ import annotations

import numpy as np
import pytest

from cablegrad.frameworks import cuda_available
from cablegrad.plugin.registry import framework_available, registered
from cablegrad.scene.generators import trunk
from cablegrad.scene.model import Scene, SimulationSettings

DT = 5e-5


DEVICES = ["cpu", pytest.param("cuda:0", marks=pytest.mark.skipif(
    not cuda_available(), reason="no CUDA device"))]


def available(kind: str) -> list[str]:
    """Installed plugins of `kind`; Newton first: the other simulators are timed against it.
    Simulators without time steps (``static``: resting poses) have their own benchmark,
    bench_static.py, and are left out of the per-step rows."""
    names = [n for n, c in registered(kind).items()
             if framework_available(getattr(c, "framework", "numpy"))
             and getattr(c, "physics", "") != "cablegrad-static"]
    return sorted(names, key=lambda n: (n != "newton", n))


def trunk_scene(steps: int) -> Scene:
    """The paper's short trunk at full resolution (2716 nodes, 10,368 tetrahedra: the Reach
    robot), three cables, gravity, dt 5e-5 s, one frame at the end of `steps` steps."""
    robot = trunk("short")
    return Scene(robot=robot.mesh, fixed=robot.fixed, cables=robot.cables,
                 simulation=SimulationSettings(DT, steps * DT, np.array([steps * DT])),
                 name="bench-trunk")


# Small pull ratios: the zero-rest-length cables at p ~ 1 bend the trunk far past what a short
# benchmark rollout needs, and timing does not depend on p.
PULL = np.array([0.05, 0.03, 0.02])
