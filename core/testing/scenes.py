"""Small programmatic scenes and inputs for tests, the conformance kit and plugin authors.

The contract classes of :mod:`cablegrad.testing.contracts` run on these (the project's tests
use them too): a tiny beam for simulators, an icosphere for renderers and random depth images
for objectives.
"""

from __future__ import annotations

import numpy as np

from cablegrad.plugin.interfaces import ObjectImages
from cablegrad.scene.cables import Cable
from cablegrad.scene.generators import box_tet_mesh
from cablegrad.scene.model import FixedRegion, Material, Scene, SimulationSettings
from cablegrad.scene.objects import ContactSettings, RigSettings, SceneObject, Shape


def beam_scene(*, cells=(2, 8, 2), size=(0.02, 0.08, 0.02), cables: int = 2, steps: int = 200,
               dt: float = 5e-5, frames: int = 2, gravity=(0.0, -9.8, 0.0),
               contact: bool = False, mapping: str = "pinv", resolution: int = 16,
               youngs_modulus: float = 149e3, damping: float = 0.4,
               mass_damping: float = 0.0) -> Scene:
    """A beam hanging along -y from y = 0 with one or two cables (on its +x and -x sides).

    **Arguments:**

    - `cells`, `size`: the structured mesh (cubes along x, y, z; metres).
    - `cables`: 1 (on +x) or 2 (+x and -x).
    - `steps`, `dt`, `frames`: the rollout; frames are evenly spaced, the last at the end.
    - `gravity`: acceleration (m/s^2).
    - `contact`: if True, a box the beam's tip rests against on its +x side, with contact on.
    - `mapping`: ``"pinv"`` or ``"transpose"``.
    - `resolution`: the interior cameras' image side.
    - `youngs_modulus`, `damping`, `mass_damping`: the material's E, k_d and alpha.
    """
    sx, sy, sz = size
    mesh = box_tet_mesh([-sx / 2, -sy, -sz / 2], [sx / 2, 0.0, sz / 2], cells)
    ys = np.linspace(-0.1 * sy, -0.95 * sy, 5)
    sides = [1.0, -1.0][:cables]
    cable_list = [Cable(f"cable{i}", np.stack([np.full(5, s * 0.3 * sx), ys,
                                               np.full(5, 1e-4 * (i + 1))], 1), 100.0, 0.01)
                  for i, s in enumerate(sides)]
    fixed = FixedRegion(box_min=np.array([-sx, -1e-6, -sz]), box_max=np.array([sx, 1.0, sz]))
    duration = steps * dt
    frame_times = np.round(np.linspace(0, steps, frames + 1)[1:]) * dt
    sim = SimulationSettings(dt, duration, frame_times, np.asarray(gravity, float), mapping)
    objects = [SceneObject("ball", Shape("sphere", center=np.array([0.6 * sx, -0.9 * sy, 0.0]),
                                         radius=0.2 * sx), "target",
                           rig=RigSettings(resolution=resolution))]
    if contact:
        # A box touching the beam's +x face near the tip, so pulling cable0 presses into it.
        objects.append(SceneObject(
            "wall", Shape("box", center=np.array([sx / 2 + 0.25 * sx + 1e-4, -0.85 * sy, 0.0]),
                          extents=np.array([0.5 * sx, 0.3 * sy, 2 * sz])), "obstacle",
            ContactSettings(enabled=True, stiffness=500.0, damping=0.2, friction=0.3,
                            friction_velocity=0.1),
            RigSettings(resolution=resolution)))
    return Scene(robot=mesh, material=Material(youngs_modulus=youngs_modulus, damping=damping,
                                                    mass_damping=mass_damping),
                 fixed=fixed, cables=cable_list, objects=objects, simulation=sim, name="beam-test")


def sphere_mesh(radius: float = 0.05, center=(0.0, 0.0, 0.0), subdivisions: int = 3):
    """A closed icosphere ``(vertices (Nv, 3), faces (F, 3))`` for renderer tests."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces, dtype=np.int64)


def synthetic_images(seed: int = 0, T: int = 2, V: int = 6, H: int = 5,
                     dtype=np.float64) -> dict[str, ObjectImages]:
    """Random depth images of a target ``"ball"`` and an obstacle ``"wall"`` for objective tests.

    Every robot-to-object depth gap is at least 1e-3 away from 0 (the kink of ``max(., 0)``),
    so finite differences with steps below that see a smooth loss; about a fifth of the robot
    pixels and a tenth of the object pixels are uncovered.

    **Arguments:**

    - `seed`: the random seed.
    - `T`, `V`, `H`: frames, views and image side.
    - `dtype`: the depth's numpy dtype (masks are bool).

    **Returns:** ``{name: ObjectImages}`` of numpy arrays.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for name, role in (("ball", "target"), ("wall", "obstacle")):
        object_depth = rng.uniform(0.01, 0.02, (V, H, H))
        gap = rng.choice([-1, 1], (T, V, H, H)) * rng.uniform(1e-3, 1e-2, (T, V, H, H))
        robot_mask = rng.random((T, V, H, H)) > 0.2
        object_mask = rng.random((V, H, H)) > 0.1
        out[name] = ObjectImages(name, role,
                                 ((object_depth[None] + gap) * robot_mask).astype(dtype),
                                 robot_mask, object_depth.astype(dtype), object_mask)
    return out
