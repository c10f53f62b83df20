"""Framework-free colouring of rendered images and PNG writing, shared by every renderer.

A renderer supplies only visibility (the visible face per pixel, ``-1`` for none) or depth;
everything here is numpy: Lambert shading with a head light, depth colour maps, the meshes of a
scene with one colour per part, a camera framing them, and PNG files.

```python
ren = cg.renderer("torch")
image = render_scene(ren, scene, positions)     # (H, W, 3) uint8
write_png("runs/reach/frame0.png", image)
```
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cablegrad.errors import InputError
from cablegrad.scene.cameras import Cameras, look_at

if TYPE_CHECKING:
    from cablegrad.scene.model import Scene

ROBOT_COLOR = (0.90, 0.45, 0.20)
ROLE_COLORS = {"target": (0.25, 0.55, 0.90), "obstacle": (0.55, 0.55, 0.55)}
BACKGROUND = (1.0, 1.0, 1.0)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(F, 3)`` unit normals (zero for degenerate faces) of a mesh in world coordinates."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def shade_faces(face_ids: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                cameras: Cameras, face_colors=None, *, ambient: float = 0.25,
                background=BACKGROUND) -> np.ndarray:
    """Lambert shading with a light at each camera (two-sided: no face renders black).

    **Arguments:**

    - `face_ids`: ``(V, H, W)`` integer visible face per pixel, ``-1`` for background.
    - `vertices`, `faces`: the mesh that was rendered (world coordinates).
    - `cameras`: the ``V`` views it was rendered with.
    - `face_colors`: ``(F, 3)`` RGB in [0, 1], or one RGB triple; default the robot colour.
    - `ambient`: brightness of a face seen edge-on.
    - `background`: RGB in [0, 1] of uncovered pixels.

    **Returns:** ``(V, H, W, 3)`` uint8.
    """
    ids = np.asarray(face_ids)
    if ids.ndim != 3 or ids.shape[0] != cameras.num_views:
        raise InputError(f"face_ids must be (V={cameras.num_views}, H, W), got {ids.shape}")
    nf = len(faces)
    colors = np.broadcast_to(np.asarray(ROBOT_COLOR if face_colors is None else face_colors,
                                        dtype=np.float64), (nf, 3))
    normals = face_normals(vertices, faces)
    rays = cameras.world_rays()  # (V, H, W, 3)
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    hit = ids >= 0
    safe = np.where(hit, ids, 0)
    cos = np.abs(np.einsum("vhwk,vhwk->vhw", normals[safe], rays)) if nf else np.zeros(ids.shape)
    light = ambient + (1 - ambient) * cos
    rgb = colors[safe] * light[..., None] if nf else np.zeros(ids.shape + (3,))
    rgb = np.where(hit[..., None], rgb, np.asarray(background, dtype=np.float64))
    return to_uint8(rgb)


def colorize_depth(depth: np.ndarray, mask: np.ndarray, *, cmap: str = "viridis",
                   vmin: float | None = None, vmax: float | None = None,
                   background=BACKGROUND) -> np.ndarray:
    """A depth image ``(..., H, W)`` as colours ``(..., H, W, 3)`` uint8 (near is dark)."""
    import matplotlib

    depth = np.asarray(depth, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    values = depth[mask]
    lo = float(values.min()) if vmin is None and values.size else (vmin or 0.0)
    hi = float(values.max()) if vmax is None and values.size else (vmax or 1.0)
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = matplotlib.colormaps[cmap](scaled)[..., :3]
    rgb = np.where(mask[..., None], rgb, np.asarray(background, dtype=np.float64))
    return to_uint8(rgb)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] as uint8 (rounded, clipped)."""
    return np.clip(np.round(np.asarray(rgb) * 255), 0, 255).astype(np.uint8)


def write_png(path, image: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` (or ``(H, W)``) uint8 image as a PNG, creating parent folders.

    **Returns:** the path written.
    """
    import imageio.v3 as iio

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and
                                                          img.shape[-1] not in (3, 4)):
        raise InputError(f"write_png takes an (H, W), (H, W, 3) or (H, W, 4) uint8 image, got "
                         f"{img.dtype} {img.shape}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(p, img, extension=".png")
    return p


def scene_meshes(scene: Scene, positions=None):
    """The robot's surface and every object's surface as one mesh with per-face colours.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `positions`: ``(N, 3)`` robot node positions (default: the rest shape).

    **Returns:** ``(vertices (Nv, 3), faces (F, 3), face_colors (F, 3))`` numpy arrays.
    """
    robot = scene.robot
    x = robot.nodes if positions is None else np.asarray(positions, dtype=np.float64)
    if x.shape != robot.nodes.shape:
        raise InputError(f"positions must be the robot's (N={robot.num_nodes}, 3) node "
                         f"positions, got {x.shape}")
    parts_v = [x[robot.surface_nodes]]
    parts_f = [robot.surface_triangles]
    parts_c = [np.tile(ROBOT_COLOR, (len(robot.surface_triangles), 1))]
    offset = len(parts_v[0])
    for obj in scene.objects:
        m = obj.mesh()
        parts_v.append(np.asarray(m.vertices, dtype=np.float64))
        parts_f.append(np.asarray(m.faces, dtype=np.int64) + offset)
        parts_c.append(np.tile(ROLE_COLORS.get(obj.role, (0.5, 0.5, 0.5)), (len(m.faces), 1)))
        offset += len(m.vertices)
    return np.concatenate(parts_v), np.concatenate(parts_f), np.concatenate(parts_c)


def framing_camera(vertices: np.ndarray, *, direction=(1.0, 0.8, 1.6), up=(0.0, 1.0, 0.0),
                   resolution: int = 512, fov: float = 35.0) -> Cameras:
    """A :func:`cablegrad.look_at` camera that sees all of `vertices` from `direction`."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    distance = 1.1 * radius / np.sin(np.radians(fov) / 2)
    return look_at(center + distance * d, center, up, resolution, fov=fov,
                   near=max(1e-4, 0.01 * distance), far=10 * distance)


def render_scene(renderer, scene: Scene, positions=None, cameras: Cameras | None = None,
                 **camera_options) -> np.ndarray:
    """A shaded exterior snapshot of a scene.

    **Arguments:**

    - `renderer`: a renderer with ``face_ids(vertices, faces, cameras)`` (the built-ins).
    - `scene`, `positions`: as in :func:`scene_meshes`.
    - `cameras`: one view; default :func:`framing_camera` of the scene (`camera_options` go to
      it).

    **Returns:** ``(H, W, 3)`` uint8 image.
    """
    from cablegrad.frameworks import to_numpy

    v, f, colors = scene_meshes(scene, positions)
    cams = framing_camera(v, **camera_options) if cameras is None else cameras
    ids = to_numpy(renderer.face_ids(v[None], f, cams))[0]
    return shade_faces(ids, v, f, cams, colors)[0]
