"""Task metrics of a run, reported in ``summary.json`` under ``metrics`` (keyed by object name).

- ``target_distance`` (targets): the smallest distance (m) between the robot's surface and the
  target's surface at the last frame; 0 when they touch or overlap. It is the smaller of the
  target's signed distance at the robot's surface vertices (exact for primitives) and the
  distance from the target's surface vertices to the robot's surface triangles (trimesh), so a
  target facing the inside of a robot triangle is measured too.
- ``obstacle_penetration`` (obstacles): the largest depth (m) by which any robot node enters the
  obstacle over all frames given; 0 when it never does.
- ``contact_fraction`` (targets): ``{"before", "after"}``: the share of the target's
  interior-camera pixels (all views, last frame) where the robot covers the pixel and the gap
  ``I_r - I_s`` is at most 2 mm (penetration counts as contact).
- ``target_penetration`` (targets with contact): the largest depth (m) by which any robot node
  enters the target over all frames given (as ``obstacle_penetration``): how well the penalty
  contact holds the robot out.
- ``wrap_angle`` (cylinder and capsule targets): how far round the target's axis the robot
  reaches at the last frame, in degrees: the angular span, about the axis, of the robot's
  surface nodes within 3 mm of the target's surface (inside included) and within its length,
  i.e. 360 minus the largest angular gap between them (0 with fewer than two such nodes).
- ``closest_approach``, ``closest_approach_time`` (every object, when the run's end gives a
  dense rollout: a frame every millisecond, or every step if steps are longer): the smallest
  robot-to-object surface distance (m) over the whole rollout, measured as
  ``target_distance`` is (0 when touching or overlapping), and the time (s) it happens. A pass
  close by the object that the last frame no longer shows is seen here.
- ``part_distance`` (targets, when the robot has named parts, e.g. the starfish's fingers):
  ``{part: distance}``, the smallest distance (m) from each part's surface nodes to the
  target's surface at the last frame (0 when touching or inside).
"""

from __future__ import annotations

import numpy as np

CONTACT_GAP = 2e-3
WRAP_GAP = 3e-3


def covered(mask) -> np.ndarray:
    """Which pixels count as covered, as a boolean array: the mask itself under hard coverage;
    under smooth coverage (a fraction in [0, 1], docs/rendering.md) a pixel at least half
    covered, so task metrics mean the same in both modes."""
    mask = np.asarray(mask)
    return mask if mask.dtype == bool else mask >= 0.5


def contact_fraction(images, gap: float = CONTACT_GAP) -> float:
    """Share of pixels of one rig's last frame with the robot within `gap` of the object.

    **Arguments:**

    - `images`: a numpy :class:`cablegrad.ObjectImages`.
    - `gap`: the largest gap (m) that counts as contact.
    """
    rd, rm = np.asarray(images.robot_depth[-1]), covered(images.robot_mask[-1])
    od, om = np.asarray(images.object_depth), covered(images.object_mask)
    contact = rm & om & (rd - od <= gap)
    return float(contact.mean())


def target_distance(scene, surface_vertices: np.ndarray, obj) -> float:
    """Smallest robot-surface to target-surface distance (m) for robot surface vertices
    ``(Ns, 3)`` (see the module docstring)."""
    import trimesh

    d_vertices = float(np.min(obj.sdf(surface_vertices)))
    if d_vertices <= 0:
        return 0.0
    robot = trimesh.Trimesh(surface_vertices, scene.robot.surface_triangles, process=False)
    target_pts = np.asarray(obj.mesh().vertices)
    _, d_faces, _ = trimesh.proximity.closest_point(robot, target_pts)
    return float(max(0.0, min(d_vertices, float(np.min(d_faces)))))


def obstacle_penetration(positions: np.ndarray, obj) -> float:
    """Largest depth (m) by which any node of ``positions (F, N, 3)`` is inside `obj`."""
    sd = obj.sdf(np.asarray(positions).reshape(-1, 3))
    return float(max(0.0, -float(np.min(sd))))


def wrap_angle(surface_vertices: np.ndarray, obj, gap: float = WRAP_GAP) -> float:
    """Degrees round a cylinder's (or capsule's) axis covered by robot surface vertices
    ``(Ns, 3)`` within `gap` of its surface (see the module docstring)."""
    q = obj.shape.to_local(surface_vertices)
    near = (obj.sdf(surface_vertices) <= gap) & (np.abs(q[:, 2]) <= obj.shape.length / 2)
    if near.sum() < 2:
        return 0.0
    angles = np.sort(np.arctan2(q[near, 1], q[near, 0]))
    gaps = np.diff(np.r_[angles, angles[0] + 2 * np.pi])
    return float(np.degrees(2 * np.pi - gaps.max()))


def closest_approach(scene, times: np.ndarray, positions: np.ndarray, obj,
                     refine: int = 3) -> tuple[float, float]:
    """``(distance (m), time (s))`` of the closest approach of the robot's surface to `obj`'s
    over ``positions (F, N, 3)`` at ``times (F,)``.

    The frames are ranked by the object's signed distance at the robot's surface vertices
    (exact for primitives, cheap for every frame); the `refine` closest are measured as
    :func:`target_distance` measures (object vertices to robot triangles too), and the
    smallest is returned.
    """
    surf = np.asarray(positions)[:, scene.robot.surface_nodes]
    F = surf.shape[0]
    sd = np.asarray(obj.sdf(surf.reshape(-1, 3))).reshape(F, -1).min(axis=1)
    best = (float("inf"), 0.0)
    for k in np.argsort(sd, kind="stable")[:max(1, refine)]:
        d = target_distance(scene, surf[k], obj)
        if d < best[0]:
            best = (d, float(times[k]))
    return best


def part_distance(scene, last_positions: np.ndarray, obj) -> dict[str, float]:
    """``{part: smallest distance (m)}`` from each of ``scene.parts``' surface nodes to `obj`'s
    surface at ``last_positions (N, 3)``; 0 when touching or inside."""
    surface = np.zeros(scene.robot.num_nodes, bool)
    surface[scene.robot.surface_nodes] = True
    out = {}
    for name, nodes in scene.parts.items():
        nodes = np.asarray(nodes, dtype=np.int64)
        nodes = nodes[surface[nodes]]
        if nodes.size:
            out[name] = float(max(0.0, float(np.min(obj.sdf(last_positions[nodes])))))
    return out


def task_metrics(scene, last_positions: np.ndarray, trajectory: np.ndarray, images_before,
                 images_after, approach: tuple | None = None) -> dict:
    """Every metric of every object, keyed by object name.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `last_positions`: ``(N, 3)`` node positions at the last frame.
    - `trajectory`: ``(F, N, 3)`` node positions at every frame to check for penetration.
    - `images_before`, `images_after`: ``{name: ObjectImages}`` (numpy) at the initial and the
      final pull ratios.
    - `approach`: ``(times (F,), positions (F, N, 3))`` of a dense rollout, for each object's
      closest approach over the whole rollout (None: not reported).
    """
    surface = np.asarray(last_positions)[scene.robot.surface_nodes]
    out: dict[str, dict] = {}
    for obj in scene.objects:
        m: dict = {}
        if obj.role == "target":
            m["target_distance"] = target_distance(scene, surface, obj)
            if obj.contact.enabled:
                m["target_penetration"] = obstacle_penetration(trajectory, obj)
            if obj.shape.kind in ("cylinder", "capsule"):
                m["wrap_angle"] = wrap_angle(surface, obj)
            if getattr(scene, "parts", None):
                m["part_distance"] = part_distance(scene, np.asarray(last_positions), obj)
            if obj.name in images_after:
                m["contact_fraction"] = {"before": contact_fraction(images_before[obj.name]),
                                         "after": contact_fraction(images_after[obj.name])}
        else:
            m["obstacle_penetration"] = obstacle_penetration(trajectory, obj)
        if approach is not None:
            d, t = closest_approach(scene, *approach, obj)
            if obj.role == "target" and m["target_distance"] <= d:
                # The last frame itself (it may lie between the dense rollout's frames).
                d, t = m["target_distance"], float(scene.simulation.frame_times[-1])
            m["closest_approach"], m["closest_approach_time"] = d, t
        out[obj.name] = m
    return out
