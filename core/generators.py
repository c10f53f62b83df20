"""Robot generators usable from scene files (``[robot] generator = "NAME"``).

A generator is a callable taking keyword parameters and returning a :class:`GeneratedRobot`.
Generators register through the ``cablegrad_generators`` hook like every other plugin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .cables import Cable
from .errors import SceneError
from .mesh import TetMesh, signed_volumes
from .scene import FixedRegion

# Six tetrahedra of a cube (Kuhn / Freudenthal split along the 0-7 diagonal): conforming across
# neighbouring cubes, so a grid of cubes gives a valid mesh.
_CUBE_TETS = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7],
                       [0, 5, 1, 7]])


@dataclass
class GeneratedRobot:
    """What a generator returns, in its own frame (the scene's [robot] transform is applied after).

    **Fields:**

    - `mesh`: the :class:`TetMesh`.
    - `cables`: default cables (used when the scene file lists none).
    - `fixed`: default fixed region (used when the scene file has no [fixed] table).
    - `info`: parameters and quality numbers worth reporting.
    """

    mesh: TetMesh
    cables: list[Cable] = field(default_factory=list)
    fixed: FixedRegion | None = None
    info: dict = field(default_factory=dict)


def box_tet_mesh(lo, hi, cells) -> TetMesh:
    """A structured tetrahedral mesh of the box [lo, hi] with ``cells`` = (nx, ny, nz) cubes,
    each split into six tetrahedra."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = np.asarray(cells, dtype=int)
    if n.shape != (3,) or np.any(n < 1):
        raise SceneError(f"box mesh cells must be three integers >= 1, got {cells!r}")
    axes = [np.linspace(lo[i], hi[i], n[i] + 1) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def nid(i, j, k):
        return (i * (n[1] + 1) + j) * (n[2] + 1) + k

    i, j, k = (a.ravel() for a in np.meshgrid(*[np.arange(m) for m in n], indexing="ij"))
    corners = np.stack([nid(i + (c >> 2 & 1), j + (c >> 1 & 1), k + (c & 1)) for c in range(8)], 1)
    tets = corners[:, _CUBE_TETS].reshape(-1, 4)
    # Orient here so a generated mesh carries no "re-ordered" note.
    flip = signed_volumes(nodes, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return TetMesh.from_arrays(nodes, tets, source="generator:box")


def beam(size=(0.02, 0.1, 0.02), cells=(4, 20, 4), cable_offset=0.006, cable_vias=6,
         fixed_length=0.005, cable_stiffness=100.0, cable_damping=0.01) -> GeneratedRobot:
    """A rectangular beam hanging down along -y from y = 0, with one cable on its +x side.

    **Arguments:**

    - `size`: (width x, length y, depth z) in metres.
    - `cells`: cubes along x, y, z (six tetrahedra each).
    - `cable_offset`: the cable's x position (m), inside the beam (|offset| < width / 2).
    - `cable_vias`: via points, evenly spaced from just below the fixed region to the tip.
    - `fixed_length`: nodes with y >= -fixed_length are fixed.
    - `cable_stiffness`, `cable_damping`: the cable's k (N/m) and b (kg/s).

    **Returns:** a :class:`GeneratedRobot` with one cable ``"cable0"``.
    """
    sx, sy, sz = (float(v) for v in size)
    mesh = box_tet_mesh([-sx / 2, -sy, -sz / 2], [sx / 2, 0.0, sz / 2], cells)
    if not abs(cable_offset) < sx / 2:
        raise SceneError(f"beam cable_offset {cable_offset} must lie inside the beam "
                         f"(|offset| < {sx / 2})")
    ys = np.linspace(-fixed_length - 0.05 * sy, -0.97 * sy, int(cable_vias))
    # Nudge via points off element faces so each has a unique containing tetrahedron.
    vias = np.stack([np.full_like(ys, cable_offset), ys, np.full_like(ys, 1e-4 * sz)], 1)
    cable = Cable("cable0", vias, cable_stiffness, cable_damping)
    fixed = FixedRegion(box_min=np.array([-sx, -fixed_length, -sz]),
                        box_max=np.array([sx, 1.0, sz]))
    return GeneratedRobot(mesh, [cable], fixed, {"size": [sx, sy, sz], "cells": list(cells)})
