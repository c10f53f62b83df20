"""Static scene objects: shapes (primitives or mesh files), roles, contact and camera rigs."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cameras import Cameras, cube_rig
from .errors import SceneError, SceneWarning
from .mesh import rotation_matrix

ROLES = ("target", "obstacle")
SHAPES = ("sphere", "cylinder", "box", "capsule", "ellipsoid", "mesh")


@dataclass(frozen=True)
class ContactSettings:
    """Penalty contact between robot nodes and one static object.

    **Fields:**

    - `enabled`: whether the object pushes the robot at all.
    - `stiffness`: normal penalty stiffness per node (N/m); force = stiffness x penetration.
    - `damping`: normal damping per node (N s/m), on the approaching normal velocity.
    - `friction`: Coulomb friction coefficient.
    - `friction_velocity`: slip speed (m/s) below which friction grows linearly (regularised).
    - `margin`: distance (m) outside the surface at which contact starts (0 = at the surface).
    """

    enabled: bool = False
    stiffness: float = 1000.0
    damping: float = 0.5
    friction: float = 0.5
    friction_velocity: float = 0.01
    margin: float = 0.0


@dataclass(frozen=True)
class Shape:
    """A solid's geometry in the world frame.

    **Fields:**

    - `kind`: one of ``sphere, cylinder, box, capsule, ellipsoid, mesh``.
    - `center`: ``(3,)`` translation (m); for meshes, added after `scale` and `rotation`.
    - `rotation`: ``(3, 3)`` local-to-world rotation (cylinders and capsules run along local z).
    - `radius`, `length`, `extents`, `radii`: primitive sizes (m).
    - `path`, `scale`: a mesh file (.stl, .obj, .ply) and its factor to metres.
    """

    kind: str
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    radius: float = 0.0
    length: float = 0.0
    extents: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(3))
    path: str | None = None
    scale: float = 1.0

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center) @ self.rotation

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, negative inside) of world points ``(P, 3)``.

        Exact for sphere, cylinder, box and capsule; for an ellipsoid the usual first-order
        approximation (exact on the surface, sign always right); for meshes trimesh's exact
        signed distance (slow: backends precompute a grid).
        """
        q = self.to_local(np.atleast_2d(points))
        if self.kind == "sphere":
            return np.linalg.norm(q, axis=1) - self.radius
        if self.kind == "cylinder":
            d = np.stack([np.linalg.norm(q[:, :2], axis=1) - self.radius,
                          np.abs(q[:, 2]) - self.length / 2], axis=1)
            return np.minimum(d.max(1), 0) + np.linalg.norm(np.maximum(d, 0), axis=1)
        if self.kind == "box":
            d = np.abs(q) - self.extents / 2
            return np.minimum(d.max(1), 0) + np.linalg.norm(np.maximum(d, 0), axis=1)
        if self.kind == "capsule":
            z = np.clip(q[:, 2], -self.length / 2, self.length / 2)
            return np.linalg.norm(q - np.stack([0 * z, 0 * z, z], 1), axis=1) - self.radius
        if self.kind == "ellipsoid":
            k0 = np.linalg.norm(q / self.radii, axis=1)
            k1 = np.linalg.norm(q / self.radii**2, axis=1)
            return np.where(k1 > 0, k0 * (k0 - 1) / np.maximum(k1, 1e-300), -self.radii.min())
        import trimesh

        return -trimesh.proximity.signed_distance(self.trimesh(), np.atleast_2d(points))

    def trimesh(self, sections: int = 48):
        """The shape's surface as a closed ``trimesh.Trimesh`` in the world frame."""
        import trimesh

        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.center
        if self.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=4, radius=self.radius)
        elif self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.radius, height=self.length,
                                          sections=sections)
        elif self.kind == "box":
            m = trimesh.creation.box(extents=self.extents)
        elif self.kind == "capsule":
            m = trimesh.creation.capsule(height=self.length, radius=self.radius,
                                         count=[sections, sections])
        elif self.kind == "ellipsoid":
            m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
            m.apply_scale(self.radii)
        else:
            return _load_object_mesh(self.path, self.scale, self.rotation, self.center)
        m.apply_transform(T)
        return m


def _load_object_mesh(path, scale, rotation, center):
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise SceneError(f"object mesh file {p} does not exist; check the path in the scene file")
    try:
        m = trimesh.load(p, force="mesh")
    except Exception as exc:
        raise SceneError(f"object mesh file {p} could not be read by trimesh "
                         f"({type(exc).__name__}: {exc}); expected .stl, .obj or .ply") from exc
    if len(m.faces) == 0:
        raise SceneError(f"object mesh file {p} holds no triangles")
    m.apply_scale(scale)
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = center
    m.apply_transform(T)
    return m


def axis_rotation(axis) -> np.ndarray:
    """A rotation taking local +z to the unit vector along `axis`."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if a.shape != (3,) or n == 0:
        raise SceneError(f"axis must be a non-zero [x, y, z], got {axis!r}")
    a = a / n
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, a), float(z @ a)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def euler_rotation(degrees_xyz) -> np.ndarray:
    return rotation_matrix(degrees_xyz)


@dataclass(frozen=True)
class RigSettings:
    """An object's interior cube-map camera rig.

    **Fields:**

    - `enabled`: whether the object carries cameras (objectives need them).
    - `center`: ``(3,)`` camera centre, or None for the object's volume centroid.
    - `resolution`, `fov`, `near`, `far`: as in :class:`cablegrad.Cameras`.
    """

    enabled: bool = True
    center: np.ndarray | None = None
    resolution: int = 64
    fov: float = 90.0
    near: float = 1e-3
    far: float = 10.0


@dataclass
class SceneObject:
    """A static object of the scene.

    **Fields:**

    - `name`: unique within the scene.
    - `shape`: its :class:`Shape`.
    - `role`: ``"target"`` (reach or grip it) or ``"obstacle"`` (stay away from it).
    - `contact`: :class:`ContactSettings` (off unless the scene enables it).
    - `rig`: :class:`RigSettings` of its interior cameras.
    """

    name: str
    shape: Shape
    role: str = "target"
    contact: ContactSettings = field(default_factory=ContactSettings)
    rig: RigSettings = field(default_factory=RigSettings)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        if self.role not in ROLES:
            raise SceneError(f"object {self.name!r}: role {self.role!r} is not one of "
                             f"{', '.join(ROLES)}")
        if self.shape.kind not in SHAPES:
            raise SceneError(f"object {self.name!r}: shape {self.shape.kind!r} is not one of "
                             f"{', '.join(SHAPES)}")

    def mesh(self):
        """The object's closed surface (``trimesh.Trimesh``, world frame), built once.

        Warns (:class:`SceneWarning`) when a mesh is not watertight: interior cameras would see
        through its holes.
        """
        if "mesh" not in self._cache:
            m = self.shape.trimesh()
            if not m.is_watertight:
                warnings.warn(
                    f"object {self.name!r}: mesh {self.shape.path} is not watertight; its interior "
                    f"cameras would see through the holes. Close the mesh (e.g. "
                    f"trimesh.repair.fill_holes) before using it as a target or obstacle",
                    SceneWarning, stacklevel=2)
            self._cache["mesh"] = m
        return self._cache["mesh"]

    @property
    def centroid(self) -> np.ndarray:
        if self.shape.kind != "mesh":
            return np.array(self.shape.center, dtype=np.float64)
        m = self.mesh()
        return np.asarray(m.center_mass if m.is_watertight else m.centroid, dtype=np.float64)

    def cameras(self) -> Cameras:
        """The interior cube rig at the rig centre (default: the centroid)."""
        center = self.centroid if self.rig.center is None else self.rig.center
        if self.sdf(np.asarray(center)[None])[0] >= 0:
            raise SceneError(f"object {self.name!r}: camera centre {np.round(center, 6).tolist()} "
                             f"is not inside the object; set [objects.camera] center inside it")
        return cube_rig(center, self.rig.resolution, fov=self.rig.fov, near=self.rig.near,
                        far=self.rig.far)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, negative inside) of world points ``(P, 3)``."""
        return self.shape.sdf(points)

    def sdf_grid(self, spacing: float, padding: float = 0.01):
        """The SDF sampled on a regular grid covering the object plus `padding` on every side.

        **Returns:** ``(origin (3,), spacing, values (nx, ny, nz))`` for trilinear lookup.
        """
        m = self.mesh()
        lo, hi = m.bounds[0] - padding, m.bounds[1] + padding
        n = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 2)
        axes = [lo[i] + spacing * np.arange(n[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        return lo, spacing, self.sdf(grid).reshape(n)
