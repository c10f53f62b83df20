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
"""

from __future__ import annotations

import numpy as np

CONTACT_GAP = 2e-3


def contact_fraction(images, gap: float = CONTACT_GAP) -> float:
    """Share of pixels of one rig's last frame with the robot within `gap` of the object.

    **Arguments:**

    - `images`: a numpy :class:`cablegrad.ObjectImages`.
    - `gap`: the largest gap (m) that counts as contact.
    """
    rd, rm = np.asarray(images.robot_depth[-1]), np.asarray(images.robot_mask[-1])
    od, om = np.asarray(images.object_depth), np.asarray(images.object_mask)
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


def task_metrics(scene, last_positions: np.ndarray, trajectory: np.ndarray, images_before,
                 images_after) -> dict:
    """Every metric of every object, keyed by object name.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `last_positions`: ``(N, 3)`` node positions at the last frame.
    - `trajectory`: ``(F, N, 3)`` node positions at every frame to check for penetration.
    - `images_before`, `images_after`: ``{name: ObjectImages}`` (numpy) at the initial and the
      final pull ratios.
    """
    surface = np.asarray(last_positions)[scene.robot.surface_nodes]
    out: dict[str, dict] = {}
    for obj in scene.objects:
        m: dict = {}
        if obj.role == "target":
            m["target_distance"] = target_distance(scene, surface, obj)
            if obj.name in images_after:
                m["contact_fraction"] = {"before": contact_fraction(images_before[obj.name]),
                                         "after": contact_fraction(images_after[obj.name])}
        else:
            m["obstacle_penetration"] = obstacle_penetration(trajectory, obj)
        out[obj.name] = m
    return out
