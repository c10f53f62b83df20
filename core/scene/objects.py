"""Static scene objects: shapes (primitives or mesh files), roles, contact and camera rigs."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablegrad.errors import SceneError, SceneWarning
from cablegrad.scene.cameras import Cameras, cube_rig
from cablegrad.scene.mesh import rotation_matrix

ROLES = ("target", "obstacle")
SHAPES = ("sphere", "cylinder", "box", "capsule", "ellipsoid", "egg", "mesh")
# Shapes whose SDF simulators evaluate in closed form; the others (a mesh file, the egg) go
# through SceneObject.sdf_grid (docs/physics.md).
ANALYTIC_SDF_SHAPES = ("sphere", "cylinder", "box", "capsule", "ellipsoid")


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
    friction_velocity: float = 0.1
    margin: float = 0.0


@dataclass(frozen=True)
class Shape:
    """A solid's geometry in the world frame.

    **Fields:**

    - `kind`: one of ``sphere, cylinder, box, capsule, ellipsoid, egg, mesh``.
    - `center`: ``(3,)`` translation (m); for meshes, added after `scale` and `rotation`.
    - `rotation`: ``(3, 3)`` local-to-world rotation (cylinders and capsules run along local z).
    - `radius`, `length`, `extents`, `radii`: primitive sizes (m). An egg runs along local z:
      `length` is its long axis, `radius` its largest cross-section's radius.
    - `shift`: the egg's Hugelschaffer parameter w (m): its widest section lies at local
      z = -shift, so the blunt end points to -z for shift > 0 (0 gives a spheroid).
    - `path`, `scale`: a mesh file (.stl, .obj, .ply) and its factor to metres (one number, or
      one per axis of the file ``[sx, sy, sz]``, applied before `rotation`).
    """

    kind: str
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    radius: float = 0.0
    length: float = 0.0
    extents: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(3))
    path: str | None = None
    scale: float | tuple = 1.0
    shift: float = 0.0

    def __post_init__(self):
        if self.kind == "egg" and not (self.length > 0 and self.radius > 0
                                       and abs(self.shift) < self.length / 2):
            raise SceneError(f"an egg needs length > 0, radius > 0 and |shift| < length / 2, got "
                             f"length {self.length}, radius {self.radius}, shift {self.shift}")

    @property
    def analytic_sdf(self) -> bool:
        """Whether simulators evaluate this shape's SDF in closed form (else: ``sdf_grid``)."""
        return self.kind in ANALYTIC_SDF_SHAPES

    def egg_radius(self, z: np.ndarray) -> np.ndarray:
        """The egg's profile: cross-section radius at local heights `z` (0 outside the egg).

        Hugelschaffer's egg as written by Narushin, Romanov and Griffin (2021):
        ``r(z) = (B / 2) sqrt((L^2 - 4 z^2) / (L^2 + 8 w z + 4 w^2))`` with length L, breadth
        B = 2 radius and shift w; its maximum B / 2 lies at z = -w.
        """
        L, R, w = self.length, self.radius, self.shift
        z = np.asarray(z, dtype=np.float64)
        num = np.maximum(L * L - 4 * z * z, 0.0)
        return R * np.sqrt(num / (L * L + 8 * w * z + 4 * w * w))

    def _egg_curve(self, theta: np.ndarray):
        z = -0.5 * self.length * np.cos(theta)
        return self.egg_radius(z), z

    def _egg_sdf(self, q: np.ndarray, samples: int = 96, iterations: int = 24) -> np.ndarray:
        # Axisymmetric: the distance from (rho, z) to the profile curve, parametrised by
        # theta in [0, pi] (z = -L cos(theta) / 2, smooth at both tips). The nearest of
        # `samples` curve points brackets the closest point; golden-section search refines it
        # to within ~1e-7 m of the exact distance (at worst on the surface itself).
        rho, z = np.hypot(q[:, 0], q[:, 1]), q[:, 2]
        grid = np.linspace(0.0, np.pi, samples)
        cr, cz = self._egg_curve(grid)
        k = np.concatenate([np.argmin((rho[i:i + 16384, None] - cr) ** 2 +
                                      (z[i:i + 16384, None] - cz) ** 2, axis=1)
                            for i in range(0, len(q), 16384)] or [np.zeros(0, np.int64)])
        a, b = grid[np.maximum(k - 1, 0)], grid[np.minimum(k + 1, samples - 1)]

        def d2(t):
            pr, pz = self._egg_curve(t)
            return (rho - pr) ** 2 + (z - pz) ** 2

        g = (np.sqrt(5.0) - 1) / 2
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = d2(c), d2(d)
        for _ in range(iterations):
            left = fc < fd            # the minimum lies in [a, d]: drop (d, b], else [a, c)
            a, b = np.where(left, a, c), np.where(left, d, b)
            c, d = np.where(left, b - g * (b - a), d), np.where(left, c, a + g * (b - a))
            fresh = d2(np.where(left, c, d))     # one new evaluation per point
            fc, fd = np.where(left, fresh, fd), np.where(left, fc, fresh)
        dist = np.sqrt(np.minimum(np.minimum(fc, fd), d2(grid[k])))
        inside = (np.abs(z) < self.length / 2) & (rho < self.egg_radius(z))
        return np.where(inside, -dist, dist)

    def _egg_trimesh(self, sections: int = 64, rings: int = 48):
        import trimesh

        theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
        r, z = self._egg_curve(theta)
        phi = 2 * np.pi * np.arange(sections) / sections
        ring_pts = np.stack([r[:, None] * np.cos(phi), r[:, None] * np.sin(phi),
                             np.repeat(z[:, None], sections, 1)], -1).reshape(-1, 3)
        L = self.length
        verts = np.concatenate([[[0.0, 0.0, -L / 2]], ring_pts, [[0.0, 0.0, L / 2]]])
        top = len(verts) - 1
        m = np.arange(sections)
        faces = [np.stack([np.zeros(sections, int), 1 + (m + 1) % sections, 1 + m], 1)]
        for k in range(rings - 2):
            a, b = 1 + k * sections + m, 1 + k * sections + (m + 1) % sections
            faces += [np.stack([a, b, b + sections], 1),
                      np.stack([a, b + sections, a + sections], 1)]
        last = 1 + (rings - 2) * sections
        faces.append(np.stack([last + m, last + (m + 1) % sections, np.full(sections, top)], 1))
        mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=False)
        if mesh.volume < 0:
            mesh.invert()
        return mesh

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center) @ self.rotation

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m, negative inside) of world points ``(P, 3)``.

        Exact for sphere, cylinder, box and capsule, and for the egg (its profile curve's nearest
        point, found numerically to ~1e-9 m); for an ellipsoid the usual first-order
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
        if self.kind == "egg":
            return self._egg_sdf(q)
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
        elif self.kind == "egg":
            m = self._egg_trimesh(sections=max(sections, 64))
        else:
            return _load_object_mesh(self.path, self.scale, self.rotation, self.center)
        m.apply_transform(T)
        return m


def _load_object_mesh(path, scale, rotation, center):
    import trimesh

    p = Path(path)
    if not p.is_file():
        from cablegrad.scene.mesh import path_problem

        raise SceneError(f"object mesh file {p} {path_problem(p)}; check the path in the scene "
                         f"file")
    try:
        m = trimesh.load(p, force="mesh")
    except Exception as exc:
        raise SceneError(f"object mesh file {p} could not be read by trimesh "
                         f"({type(exc).__name__}: {exc}); expected .stl, .obj or .ply") from exc
    if len(m.faces) == 0:
        raise SceneError(f"object mesh file {p} holds no triangles")
    from cablegrad.scene.mesh import scale_vector

    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation) @ np.diag(scale_vector(scale))  # per-axis scale first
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


# Objects and meshes share one Euler convention (X, then Y, then Z, degrees).
euler_rotation = rotation_matrix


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

        Built once per ``(spacing, padding)`` and cached on the object (every simulator built
        for the scene reuses it). An egg's SDF depends only on the distance from its axis and
        the height along it, so it is evaluated once per distinct ``(rho, z)`` pair of the grid
        (rounded to 1 nm, so values agree with point-by-point evaluation to a few nm; about 8
        times fewer evaluations when the axis is a grid axis
        through a symmetric grid, as for the shipped egg).
        """
        key = ("sdf_grid", float(spacing), float(padding))
        if key in self._cache:
            return self._cache[key]
        m = self.mesh()
        lo, hi = m.bounds[0] - padding, m.bounds[1] + padding
        n = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 2)
        if self.shape.kind == "egg":
            # Centre the grid on the box so it is mirror-symmetric about the egg's axis.
            lo = (lo + hi) / 2 - spacing * (n - 1) / 2
        axes = [lo[i] + spacing * np.arange(n[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        if self.shape.kind == "egg":
            q = self.shape.to_local(grid)
            # Mirror-image points share one evaluation: (rho, z) in whole nanometres (far below
            # the SDF's own accuracy) packed into one integer key.
            rho_nm = np.rint(np.hypot(q[:, 0], q[:, 1]) * 1e9).astype(np.int64)
            z_nm = np.rint(q[:, 2] * 1e9).astype(np.int64)
            z_nm -= z_nm.min()
            span = int(z_nm.max()) + 1
            if int(rho_nm.max()) < 2**62 // span:
                _, first, inverse = np.unique(rho_nm * span + z_nm, return_index=True,
                                              return_inverse=True)
                planar = np.stack([np.hypot(q[first, 0], q[first, 1]), np.zeros(len(first)),
                                   q[first, 2]], 1)
                values = self.shape._egg_sdf(planar)[inverse.ravel()]
            else:  # a grid too large for the key: evaluate every point
                values = self.shape._egg_sdf(q)
        else:
            values = self.sdf(grid)
        out = (lo, spacing, values.reshape(n))
        self._cache[key] = out
        return out
