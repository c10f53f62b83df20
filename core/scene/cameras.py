"""Pinhole cameras: look-at views and the interior cube-map rig (OpenGL face orientations).

View space is right-handed with x to the right of the image, y up and z forward (the depth axis,
positive in front of the camera), as PyTorch3D's zbuf measures depth. Pixel (row i, column j) of
an H x W image looks along the view-space ray

    r = ((2 (j + 0.5) / W - 1) tan(fov/2),  (1 - 2 (i + 0.5) / H) tan(fov/2),  1),

so row 0 is the top of the image. A world point x has view coordinates ``R (x - c)`` where the
rows of ``R`` are the camera's right, up and forward axes and ``c`` its centre.

The cube rig follows the OpenGL cube-map table, whose faces are mirror images of what a physical
camera sees (right x up = forward, det R = +1); a :func:`look_at` camera is a physical camera
(right x up = -forward, det R = -1), so snapshots are not mirrored. Renderers use ``R`` as a
linear map and must not assume det R = +1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablegrad.errors import InputError

# OpenGL cube-map faces: (name, forward, right, up). Right and up follow the OpenGL table
# (s axis = right, t axis = down), so each face's image is what a cube-map texture stores.
CUBE_FACES: tuple[tuple[str, tuple, tuple, tuple], ...] = (
    ("+x", (1, 0, 0), (0, 0, -1), (0, 1, 0)),
    ("-x", (-1, 0, 0), (0, 0, 1), (0, 1, 0)),
    ("+y", (0, 1, 0), (1, 0, 0), (0, 0, -1)),
    ("-y", (0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ("+z", (0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ("-z", (0, 0, -1), (-1, 0, 0), (0, 1, 0)),
)


@dataclass(frozen=True)
class Cameras:
    """A set of ``V`` pinhole cameras sharing one square resolution, field of view and clip range.

    **Fields:**

    - `rotations`: ``(V, 3, 3)`` world-to-view rotations (rows: right, up, forward).
    - `centers`: ``(V, 3)`` camera centres in world coordinates (metres).
    - `resolution`: image side in pixels (images are square).
    - `fov`: full field of view in degrees (same horizontally and vertically).
    - `near`, `far`: clip distances along the view axis (metres).
    - `names`: one label per view.
    """

    rotations: np.ndarray
    centers: np.ndarray
    resolution: int
    fov: float = 90.0
    near: float = 1e-3
    far: float = 10.0
    names: tuple[str, ...] = ()

    def __post_init__(self):
        rot = np.asarray(self.rotations, dtype=np.float64)
        cen = np.asarray(self.centers, dtype=np.float64)
        if rot.ndim != 3 or rot.shape[1:] != (3, 3) or cen.shape != (rot.shape[0], 3):
            raise InputError(
                f"cameras need rotations (V, 3, 3) and centers (V, 3); got {rot.shape} and "
                f"{cen.shape}"
            )
        if not isinstance(self.resolution, int | np.integer) or self.resolution <= 0:
            raise InputError(
                f"camera resolution must be a positive integer (square images), got "
                f"{self.resolution!r}"
            )
        if not 0 < self.fov < 180:
            raise InputError(f"camera fov must be in (0, 180) degrees, got {self.fov}")
        if not 0 < self.near < self.far:
            raise InputError(f"camera clip range needs 0 < near < far, got {self.near}, {self.far}")
        object.__setattr__(self, "rotations", rot)
        object.__setattr__(self, "centers", cen)
        object.__setattr__(self, "resolution", int(self.resolution))
        if not self.names:
            object.__setattr__(self, "names", tuple(f"view{i}" for i in range(len(rot))))

    @property
    def num_views(self) -> int:
        return self.rotations.shape[0]

    @property
    def tan_half_fov(self) -> float:
        return float(np.tan(np.radians(self.fov) / 2))

    def world_to_view(self, points: np.ndarray) -> np.ndarray:
        """View coordinates ``(V, ..., 3)`` of world points ``(..., 3)``."""
        pts = np.asarray(points, dtype=np.float64)
        rel = pts[None] - self.centers.reshape((-1,) + (1,) * (pts.ndim - 1) + (3,))
        return np.einsum("vij,v...j->v...i", self.rotations, rel)

    def pixel_rays(self) -> np.ndarray:
        """View-space rays ``(H, W, 3)`` with forward component 1, as in the module docstring."""
        n = self.resolution
        t = self.tan_half_fov
        c = (2 * (np.arange(n) + 0.5) / n - 1) * t
        x = np.broadcast_to(c[None, :], (n, n))
        y = np.broadcast_to(-c[:, None], (n, n))
        return np.stack([x, y, np.ones((n, n))], axis=-1)

    def world_rays(self) -> np.ndarray:
        """World-space ray directions ``(V, H, W, 3)`` (forward component 1 in view space)."""
        return np.einsum("vji,hwj->vhwi", self.rotations, self.pixel_rays())

    @classmethod
    def concat(cls, cameras: list[Cameras]) -> Cameras:
        """The views of several camera sets in one (they must share resolution, field of view
        and clip range), so one renderer call renders them all."""
        if not cameras:
            raise InputError("Cameras.concat needs at least one set of cameras")
        first = cameras[0]
        for c in cameras[1:]:
            if (c.resolution, c.fov, c.near, c.far) != (first.resolution, first.fov, first.near,
                                                        first.far):
                raise InputError(
                    f"cameras of resolution {c.resolution}, fov {c.fov}, clip {c.near}-{c.far} "
                    f"cannot join cameras of resolution {first.resolution}, fov {first.fov}, "
                    f"clip {first.near}-{first.far} in one call; render them separately")
        if len(cameras) == 1:
            return first
        return cls(np.concatenate([c.rotations for c in cameras]),
                   np.concatenate([c.centers for c in cameras]), first.resolution, first.fov,
                   first.near, first.far, tuple(n for c in cameras for n in c.names))

    def select(self, views) -> Cameras:
        """A subset of the views (an index, slice or list of indices)."""
        idx = np.atleast_1d(np.arange(self.num_views)[views])
        return Cameras(self.rotations[idx], self.centers[idx], self.resolution, self.fov,
                       self.near, self.far, tuple(self.names[i] for i in idx))


def cube_rig(center, resolution: int = 64, *, fov: float = 90.0, near: float = 1e-3,
             far: float = 10.0) -> Cameras:
    """The six interior views of a cube map centred at `center`.

    **Arguments:**

    - `center`: ``(3,)`` camera centre (metres), usually an object's centroid.
    - `resolution`: image side in pixels.
    - `fov`, `near`, `far`: as in :class:`Cameras`; 90 degrees makes the six views tile the sphere.

    **Returns:** :class:`Cameras` with views ``+x, -x, +y, -y, +z, -z`` in OpenGL orientation.
    """
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"cube rig centre must be 3 finite numbers, got {center!r}")
    rotations = np.array([[right, up, fwd] for _, fwd, right, up in CUBE_FACES], dtype=np.float64)
    return Cameras(rotations, np.repeat(c[None], 6, axis=0), resolution, fov, near, far,
                   tuple(name for name, *_ in CUBE_FACES))


def look_at(eye, target, up=(0.0, 1.0, 0.0), resolution: int = 256, *, fov: float = 45.0,
            near: float = 1e-3, far: float = 10.0) -> Cameras:
    """One camera at `eye` looking at `target`, with `up` as the image's up direction.

    **Returns:** :class:`Cameras` with a single view.
    """
    eye = np.asarray(eye, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - eye
    if np.linalg.norm(fwd) == 0:
        raise InputError("look_at needs eye and target at different points")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise InputError(f"look_at's up {up!r} is parallel to the viewing direction; pick another")
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    return Cameras(np.array([[right, true_up, fwd]]), eye[None], resolution, fov, near, far,
                   ("look_at",))
