"""Cables: via points, barycentric embedding W, and the via-point-to-node force map.

A cable with via points h_1..h_H (ordered from the fixed base to the tip) is embedded in the rest
mesh by barycentric coordinates: W (H x N, rows sum to one) gives h = W x and h' = W v. The force
f_i computed at the via points is mapped to node forces F either by the pseudo-inverse
F = W^+ f = W^T (W W^T)^-1 f (the minimum-norm solution of W F = f, the paper's mapping) or by the
transpose F = W^T f (virtual work; conserves total force and momentum).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from cablegrad.errors import SceneError
from cablegrad.scene.mesh import TetMesh

MAPPINGS = ("pinv", "transpose")


@dataclass(frozen=True)
class Cable:
    """One cable through the robot.

    **Fields:**

    - `name`: a label for messages and plots.
    - `via_points`: ``(H, 3)`` positions (metres, world frame, rest shape), base to tip, H >= 2.
    - `stiffness`: k (N/m), the spring stiffness of each interval at pull ratio 1.
    - `damping`: b (kg/s), the damping of every via point's velocity.
    - `frame`: the frame the via points were written in, for messages: ``"world"``, or
      ``"mesh"`` (the mesh file's own, before the robot's scale, rotation and translation).
    - `written`: ``(H, 3)`` the via points as written in that frame (None: as `via_points`).
    - `max_tension`, `max_stroke`: optional hardware limits (N at the base interval; m of cable
      pulled in), enforced as a penalty in the loss (:mod:`cablegrad.scene.cable_readout`).
    - `limit_weight`: the penalty's weight.
    """

    name: str
    via_points: np.ndarray
    stiffness: float = 100.0
    damping: float = 0.01
    frame: str = "world"
    written: np.ndarray | None = field(default=None, repr=False, compare=False)
    max_tension: float | None = None
    max_stroke: float | None = None
    limit_weight: float = 10.0

    def __post_init__(self):
        pts = np.asarray(self.via_points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise SceneError(f"cable {self.name!r}: via_points must be a list of [x, y, z] "
                             f"points, got shape {pts.shape}")
        if len(pts) < 2:
            raise SceneError(f"cable {self.name!r} has {len(pts)} via point(s); a cable needs at "
                             f"least two (one interval) to pull")
        if not np.all(np.isfinite(pts)):
            raise SceneError(f"cable {self.name!r}: via points contain NaN or inf")
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise SceneError(f"cable {self.name!r}: stiffness must be > 0 N/m, got "
                             f"{self.stiffness}")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise SceneError(f"cable {self.name!r}: damping must be >= 0 kg/s, got {self.damping}")
        if self.frame not in ("world", "mesh"):
            raise SceneError(f"cable {self.name!r}: frame must be 'world' or 'mesh', got "
                             f"{self.frame!r}")
        for key in ("max_tension", "max_stroke"):
            value = getattr(self, key)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise SceneError(f"cable {self.name!r}: {key} must be > 0 (or left out), got "
                                 f"{value}")
        if not (np.isfinite(self.limit_weight) and self.limit_weight >= 0):
            raise SceneError(f"cable {self.name!r}: limit_weight must be >= 0, got "
                             f"{self.limit_weight}")
        object.__setattr__(self, "via_points", pts)


@dataclass(frozen=True)
class CableModel:
    """Every cable of a scene embedded in its rest mesh, as flat arrays backends can upload.

    Via points of all cables are numbered consecutively (cable 0's first, then cable 1's, ...).

    **Fields:**

    - `cables`: the :class:`Cable` list.
    - `mapping`: ``"pinv"`` or ``"transpose"``.
    - `via_offsets`: ``(C + 1,)`` cable c owns via points ``via_offsets[c]:via_offsets[c + 1]``.
    - `via_tets`: ``(H,)`` containing rest tetrahedron of each via point.
    - `via_nodes`, `via_weights`: ``(H, 4)`` the nodes and barycentric weights (rows of W).
    - `via_cable`: ``(H,)`` the cable of each via point.
    - `stiffness`, `damping`: ``(C,)`` per cable.
    - `interval_cable`, `interval_a`, `interval_b`: ``(I,)`` every spring interval's cable and its
      two global via-point indices (a before b).
    - `map_nodes`, `map_vias`, `map_weights`: COO entries of the force map ``M`` (N x H):
      node force ``F[map_nodes] += map_weights * f[map_vias]``.
    """

    cables: tuple[Cable, ...]
    mapping: str
    num_nodes: int
    via_offsets: np.ndarray
    via_tets: np.ndarray
    via_nodes: np.ndarray
    via_weights: np.ndarray
    via_cable: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    interval_cable: np.ndarray
    interval_a: np.ndarray
    interval_b: np.ndarray
    map_nodes: np.ndarray
    map_vias: np.ndarray
    map_weights: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_cables(self) -> int:
        return len(self.cables)

    @property
    def num_vias(self) -> int:
        return len(self.via_tets)

    def W(self) -> sp.csr_matrix:
        """The sparse barycentric matrix ``(H, N)`` of all via points."""
        if "W" not in self._cache:
            rows = np.repeat(np.arange(self.num_vias), 4)
            self._cache["W"] = sp.csr_matrix(
                (self.via_weights.ravel(), (rows, self.via_nodes.ravel())),
                shape=(self.num_vias, self.num_nodes))
        return self._cache["W"]

    def force_map(self) -> sp.csr_matrix:
        """The sparse map ``M`` ``(N, H)`` from via-point forces to node forces."""
        if "M" not in self._cache:
            self._cache["M"] = sp.csr_matrix(
                (self.map_weights, (self.map_nodes, self.map_vias)),
                shape=(self.num_nodes, self.num_vias))
        return self._cache["M"]

    def via_forces(self, x: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Reference (numpy) via-point forces ``(H, 3)`` for node positions/velocities ``(N, 3)``
        and constant pull ratios ``p`` ``(C,)``: the physics every backend must reproduce."""
        W = self.W()
        h, hv = W @ x, W @ v
        f = -self.damping[self.via_cable][:, None] * hv
        k = (np.asarray(p)[self.interval_cable] * self.stiffness[self.interval_cable])[:, None]
        spring = k * (h[self.interval_b] - h[self.interval_a])
        np.add.at(f, self.interval_a, spring)
        np.add.at(f, self.interval_b, -spring)
        return f

    def node_forces(self, x: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Reference (numpy) node forces ``(N, 3)`` of all cables: ``M f``."""
        return self.force_map() @ self.via_forces(x, v, p)


#: Most via points of one cable the pinv mapping takes (it eigen-decomposes and inverts their
#: dense Gram matrix, work cubic in the count; the shipped scenes' cables have at most dozens).
MAX_PINV_VIA_POINTS = 1000


def build_cable_model(mesh: TetMesh, cables, mapping: str = "pinv", *,
                      rank_tol: float = 1e-8) -> CableModel:
    """Embed cables in the rest mesh and build the force map.

    **Arguments:**

    - `mesh`: the robot's rest :class:`TetMesh`.
    - `cables`: a sequence of :class:`Cable`.
    - `mapping`: ``"pinv"`` (F = W^+ f, per cable) or ``"transpose"`` (F = W^T f).
    - `rank_tol`: W W^T of a cable is rank-deficient when its smallest eigenvalue is below
      `rank_tol` times its largest.

    **Raises:** :class:`SceneError` for a via point outside every tetrahedron (naming the cable,
    the point and its distance to the mesh) and for a rank-deficient W (coincident via points, or
    more than four in one tetrahedron).
    """
    if mapping not in MAPPINGS:
        raise SceneError(f"cable mapping {mapping!r} is not one of {', '.join(MAPPINGS)}")
    cables = tuple(cables)
    offsets = np.cumsum([0] + [len(c.via_points) for c in cables])
    all_pts = np.concatenate([c.via_points for c in cables]) if cables else np.zeros((0, 3))
    tets, bary = mesh.locate(all_pts) if len(all_pts) else (np.zeros(0, int), np.zeros((0, 4)))
    for c, cable in enumerate(cables):
        for i in range(len(cable.via_points)):
            g = offsets[c] + i
            if tets[g] < 0:
                dist = float(mesh.distance_to_surface(all_pts[g:g + 1])[0])
                if cable.frame == "mesh" and cable.written is not None:
                    read = (f"{np.asarray(cable.written[i]).round(6).tolist()} in the mesh "
                            f"file's own frame (read with frame = \"mesh\"; "
                            f"{all_pts[g].round(6).tolist()} m in world coordinates after the "
                            f"robot's scale, rotation and translation)")
                else:
                    read = (f"{all_pts[g].round(6).tolist()} m in world coordinates (read with "
                            f"frame = \"world\", the default; frame = \"mesh\" reads via "
                            f"points in the mesh file's own frame)")
                raise SceneError(
                    f"cable {cable.name!r}: via point {i} at {read} lies outside every "
                    f"tetrahedron of the robot ({dist * 1e3:.3g} mm from its surface); move it "
                    f"inside the mesh"
                )
    via_nodes = mesh.tets[tets] if len(tets) else np.zeros((0, 4), np.int64)
    bary = np.clip(bary, 0.0, None)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-300)

    map_nodes, map_vias, map_weights = [], [], []
    ia, ib, ic = [], [], []
    for c, cable in enumerate(cables):
        lo, hi = offsets[c], offsets[c + 1]
        nodes = np.unique(via_nodes[lo:hi])
        local = np.searchsorted(nodes, via_nodes[lo:hi])
        Wc = np.zeros((hi - lo, len(nodes)))
        np.add.at(Wc, (np.repeat(np.arange(hi - lo), 4), local.ravel()), bary[lo:hi].ravel())
        if mapping == "pinv":
            if hi - lo > len(nodes):
                # W (H x n) has rank <= n < H: W W^T is singular, found without forming it.
                raise SceneError(_rank_message(cable, Wc, f"its {hi - lo} via points lie in "
                                               f"elements of only {len(nodes)} nodes, so "
                                               f"their rows of W are dependent"))
            if hi - lo > MAX_PINV_VIA_POINTS:
                raise SceneError(f"cable {cable.name!r} has {hi - lo} via points: the pinv "
                                 f"mapping inverts a {hi - lo} x {hi - lo} matrix per cable, "
                                 f"refused above {MAX_PINV_VIA_POINTS} via points (minutes of "
                                 f"work); use fewer via points (a cable is straight between "
                                 f"them) or cable_mapping = \"transpose\"")
            gram = Wc @ Wc.T
            eig = np.linalg.eigvalsh(gram)
            if eig[0] <= rank_tol * eig[-1]:
                raise SceneError(_rank_message(cable, Wc))
            Mc = Wc.T @ np.linalg.inv(gram)       # (n_local, H_c), W^+ of this cable
        else:
            Mc = Wc.T
        r, col = np.nonzero(np.abs(Mc) > 0)
        map_nodes.append(nodes[r])
        map_vias.append(col + lo)
        map_weights.append(Mc[r, col])
        ia.append(np.arange(lo, hi - 1))
        ib.append(np.arange(lo + 1, hi))
        ic.append(np.full(hi - lo - 1, c))

    def cat(parts, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

    return CableModel(
        cables=cables, mapping=mapping, num_nodes=mesh.num_nodes,
        via_offsets=offsets.astype(np.int64), via_tets=tets.astype(np.int64),
        via_nodes=via_nodes.astype(np.int64), via_weights=bary,
        via_cable=np.repeat(np.arange(len(cables)), np.diff(offsets)).astype(np.int64),
        stiffness=np.array([c.stiffness for c in cables], dtype=np.float64),
        damping=np.array([c.damping for c in cables], dtype=np.float64),
        interval_cable=cat(ic, np.int64), interval_a=cat(ia, np.int64),
        interval_b=cat(ib, np.int64), map_nodes=cat(map_nodes, np.int64),
        map_vias=cat(map_vias, np.int64), map_weights=cat(map_weights, np.float64),
    )


def _first_repeat(rows: np.ndarray, decimals: int) -> tuple[int, int] | None:
    """The first pair ``(i, j)``, i < j, of rows of `rows` equal after rounding, else None
    (sorting, not a pairwise search: a cable may have thousands of via points)."""
    if len(rows) < 2:
        return None
    key = np.round(np.asarray(rows, np.float64), decimals) + 0.0   # -0.0 as 0.0
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = np.ravel(inverse)
    repeated = np.flatnonzero(first[inverse] != np.arange(len(rows)))
    if repeated.size == 0:
        return None
    j = int(repeated.min())
    return int(first[inverse[j]]), j


def _rank_message(cable: Cable, Wc: np.ndarray, why: str | None = None) -> str:
    pts = cable.via_points
    pair = _first_repeat(pts, 9) or _first_repeat(Wc, 9)
    if pair is not None:
        i, j = pair
        why = f"via points {i} and {j} coincide (at {pts[i].round(6).tolist()})"
    elif why is None:
        why = "more than four via points share one tetrahedron, so their rows of W are dependent"
    return (f"cable {cable.name!r}: the barycentric matrix W is rank-deficient ({why}), so W^+ "
            f"is undefined; remove or move the repeated via points, or use "
            f"cable_mapping = \"transpose\"")
