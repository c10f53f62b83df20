"""Tetrahedral meshes of the robot: orientation, rest volumes, outward boundary, surface map."""

from __future__ import annotations

import contextlib
import io
import itertools
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablegrad.errors import SceneError, SceneWarning

# Faces of a positively oriented tetrahedron (a, b, c, d), each wound so its normal points out.
_TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def axis_angle_matrix(axis, degrees) -> np.ndarray:
    """The rotation by `degrees` about `axis` (right-handed; Rodrigues' formula).

    **Raises:** :class:`SceneError` for a zero or non-finite axis.
    """
    a = np.asarray(axis, dtype=np.float64)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if not (np.isfinite(n) and n > 0):
        raise SceneError(f"rotation axis must be a non-zero [x, y, z], got {axis!r}")
    x, y, z = a / n
    t = np.radians(float(degrees))
    c, s_ = np.cos(t), np.sin(t)
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    R = np.eye(3) + s_ * K + (1 - c) * K @ K
    R[np.abs(R) < 1e-15] = 0.0
    return R


def scale_vector(scale) -> np.ndarray:
    """``(3,)`` per-axis factors of a scale given as one number or ``[sx, sy, sz]``.

    **Raises:** :class:`SceneError` unless every factor is finite and > 0.
    """
    s = np.asarray(scale, dtype=np.float64)
    if s.shape not in ((), (3,)) or not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise SceneError(f"mesh scale must be a number > 0 or three numbers > 0 [sx, sy, sz], "
                         f"got {scale!r}")
    return np.broadcast_to(s, (3,)).copy()


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes ``((b - a) x (c - a)) . (d - a) / 6`` of tetrahedra ``(M, 4)``."""
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def rotation_matrix(degrees_xyz) -> np.ndarray:
    """The rotation by X, then Y, then Z Euler angles in degrees (extrinsic axes); also a
    rotation written as ``{"axis": [x, y, z], "angle": degrees}`` (right-handed about the
    axis), or a 3 x 3 matrix, returned as it is."""
    if isinstance(degrees_xyz, dict):
        return axis_angle_matrix(degrees_xyz["axis"], degrees_xyz["angle"])
    if np.shape(degrees_xyz) == (3, 3):
        return np.asarray(degrees_xyz, dtype=np.float64)
    rx, ry, rz = np.radians(np.asarray(degrees_xyz, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    # Snap rounding noise so that 90-degree rotations map grid points exactly.
    R = Rz @ Ry @ Rx
    R[np.abs(R) < 1e-15] = 0.0
    return R


def path_problem(path: Path) -> str:
    """Why `path`, which is not a regular file, cannot be read as one (for a message)."""
    import stat

    try:
        mode = Path(path).stat().st_mode
    except FileNotFoundError:
        return "does not exist"
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if stat.S_ISDIR(mode):
        return "is a folder, not a file"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "is a device, not a file"
    if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
        return "is a pipe or socket, not a file"
    return "is not a regular file"


@dataclass(frozen=True)
class TetMesh:
    """A linear tetrahedral mesh with positively oriented elements (SI units, metres).

    Build it with :meth:`from_arrays` or :meth:`load`, which enforce orientation and reject
    degenerate elements.

    **Fields:**

    - `nodes`: ``(N, 3)`` float64 rest positions.
    - `tets`: ``(M, 4)`` int64 node indices, every element of positive volume.
    - `source`: where the mesh came from (for messages).
    - `notes`: what was changed on load (re-ordered elements, unit scaling).
    """

    nodes: np.ndarray
    tets: np.ndarray
    source: str = "<arrays>"
    notes: tuple[str, ...] = ()
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_arrays(cls, nodes, tets, source: str = "<arrays>", *,
                    degenerate_tol: float = 1e-12) -> TetMesh:
        """Validate and orient a mesh.

        **Arguments:**

        - `nodes`: ``(N, 3)`` positions in metres.
        - `tets`: ``(M, 4)`` node indices.
        - `source`: a label for messages (a file name).
        - `degenerate_tol`: an element whose volume is below `degenerate_tol` times the cube of
          the mesh's mean edge length is degenerate.

        **Returns:** a :class:`TetMesh`; inverted elements are re-ordered (noted in ``notes``),
        degenerate ones raise :class:`SceneError` naming the first one.
        """
        nodes = np.asarray(nodes, dtype=np.float64)
        tets = np.asarray(tets)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < 4:
            raise SceneError(f"mesh {source}: nodes must be (N >= 4, 3), got {nodes.shape}")
        if not np.all(np.isfinite(nodes)):
            raise SceneError(f"mesh {source}: node positions contain NaN or inf")
        if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
            raise SceneError(
                f"mesh {source}: tetrahedra must be (M >= 1, 4) node indices, got {tets.shape}; "
                f"is this a tetrahedral mesh?"
            )
        if not np.issubdtype(tets.dtype, np.integer):
            raise SceneError(f"mesh {source}: tetrahedra must hold integer node indices")
        tets = tets.astype(np.int64)
        if tets.min() < 0 or tets.max() >= len(nodes):
            bad = int(np.argmax((tets < 0).any(1) | (tets >= len(nodes)).any(1)))
            raise SceneError(
                f"mesh {source}: tetrahedron {bad} indexes node {tets[bad].tolist()} but the mesh "
                f"has {len(nodes)} nodes (0..{len(nodes) - 1})"
            )
        vol = signed_volumes(nodes, tets)
        edges = nodes[tets[:, [1, 2, 3, 2, 3, 3]]] - nodes[tets[:, [0, 0, 0, 1, 1, 2]]]
        mean_edge = float(np.linalg.norm(edges, axis=-1).mean())
        small = np.abs(vol) <= degenerate_tol * mean_edge**3
        if small.any():
            i = int(np.argmax(small))
            raise SceneError(
                f"tetrahedron {i} is degenerate (volume {vol[i]:.3g} m^3, nodes "
                f"{tets[i].tolist()}) in {source}; {int(small.sum())} such element(s). "
                f"Remesh, or remove zero-volume elements."
            )
        notes = []
        inverted = vol < 0
        if inverted.any():
            tets = tets.copy()
            tets[inverted] = tets[inverted][:, [0, 2, 1, 3]]
            notes.append(
                f"{int(inverted.sum())} inverted tetrahedra re-ordered to positive orientation "
                f"(first: {int(np.argmax(inverted))})"
            )
        return cls(nodes, tets, source, tuple(notes))

    @classmethod
    def load(cls, path, *, scale: float = 1.0, rotation=(0.0, 0.0, 0.0),
             translation=(0.0, 0.0, 0.0)) -> TetMesh:
        """Read a tetrahedral mesh file with meshio (.msh, .vtk, .vtu, ...).

        **Arguments:**

        - `path`: the file.
        - `scale`: factor to metres (0.001 for a mesh in millimetres).
        - `rotation`: X, Y, Z Euler angles in degrees, applied after scaling.
        - `translation`: metres, applied last.

        **Returns:** the oriented :class:`TetMesh`.
        """
        import meshio

        path = Path(path)
        if not path.is_file():
            raise SceneError(f"mesh file {path} {path_problem(path)}; check the path in the "
                             f"scene file (relative paths are taken from the scene file's "
                             f"folder)")
        try:
            # meshio prints and calls sys.exit on some unreadable files; keep both in here.
            with contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):
                m = meshio.read(path)
        except (Exception, SystemExit) as exc:
            raise SceneError(
                f"mesh file {path} could not be read by meshio ({type(exc).__name__}: {exc}); "
                f"expected a tetrahedral mesh in .msh, .vtk or .vtu"
            ) from exc
        blocks = [c.data for c in m.cells if c.type == "tetra"]
        if not blocks:
            kinds = ", ".join(sorted({c.type for c in m.cells})) or "none"
            raise SceneError(f"mesh file {path} holds no tetrahedra (cell types: {kinds}); "
                             f"tetrahedralize it first (e.g. with gmsh or TetGen)")
        mesh = cls.from_arrays(m.points[:, :3], np.concatenate(blocks), str(path))
        return mesh.transformed(scale=scale, rotation=rotation, translation=translation)

    def transformed(self, *, scale=1.0, rotation=(0.0, 0.0, 0.0),
                    translation=(0.0, 0.0, 0.0)) -> TetMesh:
        """The mesh scaled (one factor, or one per axis), then rotated (degrees XYZ, or an
        axis and angle: :func:`rotation_matrix`), then translated."""
        factors = scale_vector(scale)
        R = rotation_matrix(rotation)
        nodes = (self.nodes * factors) @ R.T + np.asarray(translation, dtype=np.float64)
        notes = list(self.notes)
        if np.any(factors != 1.0):
            shown = f"{factors[0]:g}" if np.all(factors == factors[0]) else \
                "[" + ", ".join(f"{f:g}" for f in factors) + "]"
            notes.append(f"scaled by {shown} to metres")
        return TetMesh(nodes, self.tets, self.source, tuple(notes))

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)

    @property
    def num_tets(self) -> int:
        return len(self.tets)

    @property
    def rest_volumes(self) -> np.ndarray:
        """``(M,)`` positive rest volumes (m^3)."""
        if "vol" not in self._cache:
            self._cache["vol"] = signed_volumes(self.nodes, self.tets)
        return self._cache["vol"]

    @property
    def boundary_faces(self) -> np.ndarray:
        """``(S, 3)`` node indices of the boundary triangles, wound with outward normals."""
        if "faces" not in self._cache:
            faces = self.tets[:, _TET_FACES].reshape(-1, 3)
            key = np.sort(faces, axis=1)
            _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
            self._cache["faces"] = faces[counts[inverse.ravel()] == 1]
        return self._cache["faces"]

    @property
    def surface_nodes(self) -> np.ndarray:
        """``(Ns,)`` sorted indices of the nodes on the boundary (the surface-to-node map)."""
        if "snodes" not in self._cache:
            self._cache["snodes"] = np.unique(self.boundary_faces)
        return self._cache["snodes"]

    @property
    def surface_triangles(self) -> np.ndarray:
        """``(S, 3)`` boundary triangles indexing ``surface_nodes`` (render these vertices)."""
        if "stris" not in self._cache:
            self._cache["stris"] = np.searchsorted(self.surface_nodes, self.boundary_faces)
        return self._cache["stris"]

    def surface(self, positions: np.ndarray | None = None):
        """The boundary as a ``trimesh.Trimesh`` (at `positions` ``(N, 3)`` if given)."""
        import trimesh

        x = self.nodes if positions is None else np.asarray(positions)
        return trimesh.Trimesh(x[self.surface_nodes], self.surface_triangles, process=False)

    def edge_lengths(self) -> np.ndarray:
        """``(M, 6)`` lengths of every element's edges."""
        x = self.nodes
        e = x[self.tets[:, [1, 2, 3, 2, 3, 3]]] - x[self.tets[:, [0, 0, 0, 1, 1, 2]]]
        return np.linalg.norm(e, axis=-1)

    def min_height(self) -> float:
        """The smallest element height (m): 3 V / A over each element's largest face, the length
        that bounds its explicit time step (see :meth:`cablegrad.Scene.stable_dt`)."""
        x = self.nodes[self.tets]
        areas = np.stack([np.linalg.norm(np.cross(x[:, f[1]] - x[:, f[0]], x[:, f[2]] - x[:, f[0]]),
                                         axis=1) / 2 for f in _TET_FACES], 1)
        return float((3 * self.rest_volumes / areas.max(1)).min())

    def min_dihedral_angle(self) -> float:
        """Smallest dihedral angle over all elements (degrees), a standard quality measure."""
        x = self.nodes[self.tets]
        normals = []
        for f in _TET_FACES:
            n = np.cross(x[:, f[1]] - x[:, f[0]], x[:, f[2]] - x[:, f[0]])
            normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
        best = np.inf
        for i in range(4):
            for j in range(i + 1, 4):
                cos = -np.einsum("ij,ij->i", normals[i], normals[j])
                best = min(best, float(np.degrees(np.arccos(np.clip(cos, -1, 1))).min()))
        return best

    def unused_nodes(self) -> np.ndarray:
        """Sorted indices of the nodes that belong to no tetrahedron (no mass, no force)."""
        if "unused" not in self._cache:
            used = np.zeros(self.num_nodes, dtype=bool)
            used[self.tets.ravel()] = True
            self._cache["unused"] = np.flatnonzero(~used)
        return self._cache["unused"]

    def _locator(self):
        """A k-d tree of element centroids, the largest centroid-to-vertex distance, and every
        element's inverse edge matrix (built once per mesh)."""
        if "locator" not in self._cache:
            from scipy.spatial import cKDTree

            x = self.nodes[self.tets]                           # (M, 4, 3)
            T = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))    # columns b-a, c-a, d-a
            centroids = x.mean(axis=1)
            reach = float(np.linalg.norm(x - centroids[:, None], axis=2).max())
            self._cache["locator"] = (cKDTree(centroids), reach, np.linalg.inv(T), x[:, 0])
        return self._cache["locator"]

    def locate(self, points: np.ndarray, tol: float = 1e-9):
        """Find the rest tetrahedron containing each point, and its barycentric coordinates.

        A point inside an element lies within the largest centroid-to-vertex distance of its
        centroid, so a k-d tree of centroids gives every candidate element at once (thousands
        of points take milliseconds, not a search of every element per point). Among the
        candidates the element whose smallest barycentric coordinate is largest wins (the first
        such on a shared face), as a search of every element would choose.

        **Returns:** ``(tet_index (P,), barycentric (P, 4))``; a point outside every element gets
        index -1.
        """
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        index = np.full(len(pts), -1, dtype=np.int64)
        bary = np.zeros((len(pts), 4))
        if len(pts) == 0:
            return index, bary
        tree, reach, Tinv, origin = self._locator()
        # Slack so that points within `tol` outside an element (accepted below) are candidates.
        candidates = tree.query_ball_point(pts, reach * (1 + 1e-6) + 1e-12)
        counts = np.fromiter((len(c) for c in candidates), dtype=np.int64, count=len(pts))
        if counts.sum() == 0:
            return index, bary
        which = np.repeat(np.arange(len(pts)), counts)
        tets = np.fromiter(itertools.chain.from_iterable(candidates), dtype=np.int64,
                           count=int(counts.sum()))
        lam = np.einsum("mij,mj->mi", Tinv[tets], pts[which] - origin[tets])
        full = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
        worst = full.min(axis=1)
        # Per point: the candidate of largest `worst`, the lowest element index among ties.
        order = np.lexsort((tets, -worst, which))
        first = order[np.r_[0, np.flatnonzero(np.diff(which[order])) + 1]]
        hit = worst[first] >= -tol
        index[which[first[hit]]] = tets[first[hit]]
        bary[which[first[hit]]] = full[first[hit]]
        return index, bary

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from points to the mesh boundary."""
        import trimesh

        _, dist, _ = trimesh.proximity.closest_point(self.surface(), np.atleast_2d(points))
        return dist

    def warn_notes(self) -> None:
        for note in self.notes:
            if "inverted" in note:
                warnings.warn(f"{self.source}: {note}", SceneWarning, stacklevel=3)
