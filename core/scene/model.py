"""The scene model: robot mesh, material, fixed region, cables, objects, settings (numpy only)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from cablegrad.errors import SceneError, SceneWarning
from cablegrad.scene.cables import Cable, CableModel, build_cable_model
from cablegrad.scene.mesh import TetMesh
from cablegrad.scene.objects import SceneObject
from cablegrad.settings import option

#: Values of ``Material.damping_model`` (docs/physics.md, "Damping models").
DAMPING_MODELS = ("relative", "warp.sim")


@dataclass(frozen=True)
class Material:
    """A homogeneous hyperelastic material (SI units).

    **Fields:**

    - `youngs_modulus`: E (Pa).
    - `poisson_ratio`: nu, in [0, 0.5).
    - `density`: rho (kg/m^3).
    - `damping`: k_d, the factor of the damping stress k_d dF/dt (Pa s).
    - `mass_damping`: alpha, mass-proportional (Rayleigh) damping: a force -alpha m v on every
      free node (1/s). 0 (the default, as the paper) leaves only k_d, which damps the robot's
      slow bending modes hardly at all (docs/physics.md, "Damping").
    - `damping_model`: "relative" (docs/physics.md: only the deviatoric k_d dF/dt, from relative
      velocities) or "warp.sim" (adds the volumetric damping term of warp.sim and Newton, fed by
      absolute velocities; docs/physics.md, "Damping models").
    """

    youngs_modulus: float = 149e3
    poisson_ratio: float = 0.40
    density: float = 1080.0
    damping: float = 0.40
    mass_damping: float = 0.0
    damping_model: str = option("relative", kind="str", choices=DAMPING_MODELS,
                                doc="relative: k_d dF/dt only (docs/physics.md); warp.sim: plus "
                                    "the volumetric damping of warp.sim and Newton, fed by "
                                    "absolute velocities (the paper's simulator)")

    def __post_init__(self):
        if not (np.isfinite(self.youngs_modulus) and self.youngs_modulus > 0):
            raise SceneError(f"material youngs_modulus must be > 0 Pa, got {self.youngs_modulus}")
        if not 0 <= self.poisson_ratio < 0.5:
            raise SceneError(f"material poisson_ratio must be in [0, 0.5), got "
                             f"{self.poisson_ratio} (0.5 is incompressible: lambda is infinite)")
        if not (np.isfinite(self.density) and self.density > 0):
            raise SceneError(f"material density must be > 0 kg/m^3, got {self.density}")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise SceneError(f"material damping must be >= 0, got {self.damping}")
        if not (np.isfinite(self.mass_damping) and self.mass_damping >= 0):
            raise SceneError(f"material mass_damping must be >= 0 (1/s), got "
                             f"{self.mass_damping}")
        if self.damping_model not in DAMPING_MODELS:
            raise SceneError(f"material damping_model must be one of "
                             f"{', '.join(DAMPING_MODELS)}, got {self.damping_model!r}")

    @property
    def mu(self) -> float:
        """Lame's second parameter (shear modulus) E / (2 (1 + nu))."""
        return self.youngs_modulus / (2 * (1 + self.poisson_ratio))

    @property
    def lam(self) -> float:
        """Lame's first parameter E nu / ((1 + nu) (1 - 2 nu))."""
        nu = self.poisson_ratio
        return self.youngs_modulus * nu / ((1 + nu) * (1 - 2 * nu))

    def wave_speed(self) -> float:
        """The dilatational (P-wave) speed sqrt((lambda + 2 mu) / rho), in m/s."""
        return float(np.sqrt((self.lam + 2 * self.mu) / self.density))


@dataclass(frozen=True)
class FixedRegion:
    """The nodes held in place: those inside an axis-aligned box, or an explicit node list."""

    box_min: np.ndarray | None = None
    box_max: np.ndarray | None = None
    nodes: np.ndarray | None = None

    def mask(self, mesh: TetMesh, tol: float = 1e-9) -> np.ndarray:
        """``(N,)`` boolean mask of the fixed nodes of `mesh`."""
        m = np.zeros(mesh.num_nodes, dtype=bool)
        if self.nodes is not None:
            idx = np.asarray(self.nodes, dtype=np.int64)
            if idx.size and (idx.min() < 0 or idx.max() >= mesh.num_nodes):
                raise SceneError(f"fixed nodes must be in 0..{mesh.num_nodes - 1}, got "
                                 f"{idx.min()}..{idx.max()}")
            m[idx] = True
        if self.box_min is not None:
            lo, hi = np.asarray(self.box_min), np.asarray(self.box_max)
            m |= np.all((mesh.nodes >= lo - tol) & (mesh.nodes <= hi + tol), axis=1)
        return m


@dataclass(frozen=True)
class SimulationSettings:
    """Time stepping and output frames.

    **Fields:**

    - `dt`: time step (s).
    - `duration`: simulated time (s).
    - `frame_times`: ``(T,)`` times (s) at which node positions are returned, in (0, duration].
    - `gravity`: ``(3,)`` acceleration (m/s^2).
    - `cable_mapping`: ``"pinv"`` or ``"transpose"`` (see :mod:`cablegrad.scene.cables`).
    - `enforce_stable_dt`: refuse a `dt` above :meth:`Scene.stable_dt` when a simulator is built
      (False: run anyway; the blow-up guard still stops a rollout that diverges).
    - `memory_budget_gb`: the most memory (GB) a run's estimate may need
      (:mod:`cablegrad.scene.sizes`); None: ``CABLEGRAD_MEMORY_BUDGET_GB`` or the default.
    """

    dt: float = 5e-5
    duration: float = 1.0
    frame_times: np.ndarray = field(default_factory=lambda: np.array([1.0]))
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, -9.8, 0.0]))
    cable_mapping: str = "pinv"
    enforce_stable_dt: bool = True
    memory_budget_gb: float | None = None

    def __post_init__(self):
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise SceneError(f"simulation dt must be > 0 s, got {self.dt}")
        if not (np.isfinite(self.duration) and self.duration >= self.dt):
            raise SceneError(f"simulation duration must be >= dt ({self.dt} s), got "
                             f"{self.duration}")
        ft = np.atleast_1d(np.asarray(self.frame_times, dtype=np.float64))
        if ft.size == 0 or np.any(ft <= 0) or np.any(ft > self.duration * (1 + 1e-9)) or \
                np.any(np.diff(ft) <= 0):
            raise SceneError(f"frame times must be increasing, in (0, duration={self.duration}] "
                             f"s; got {ft.tolist()}")
        steps = ft / self.dt
        if np.any(np.abs(steps - np.round(steps)) > 1e-6 * np.maximum(steps, 1)):
            raise SceneError(f"frame times {ft.tolist()} must be whole multiples of dt={self.dt}")
        object.__setattr__(self, "frame_times", ft)
        object.__setattr__(self, "gravity", np.asarray(self.gravity, dtype=np.float64))

    @property
    def num_steps(self) -> int:
        """Steps in the whole rollout: round(duration / dt)."""
        return int(round(self.duration / self.dt))

    @property
    def frame_steps(self) -> np.ndarray:
        """``(T,)`` step counts at which frames are taken (frame t is the state after that many
        steps)."""
        return np.round(self.frame_times / self.dt).astype(np.int64)


#: The optimizer's methods: plain gradient descent (the paper's) and Adam.
OPTIMIZER_METHODS = ("gd", "adam", "lbfgs")
#: What an optimisation run returns: the pull ratios after the last step, or the best iterate.
OPTIMIZER_RESULTS = ("last", "best")


@dataclass(frozen=True)
class RenderSettings:
    """Default camera settings of the scene's interior rigs (the ``[render]`` table; each field is
    declared once, with :func:`cablegrad.settings.option`, for the scene file and its docs)."""

    resolution: int = option(64, kind="posint",
                             doc="default image side of every interior camera (pixels)")
    fov: float = option(90.0, kind="positive", doc="default field of view (degrees)")
    near: float = option(1e-3, kind="positive", doc="default near clip (m)")
    far: float = option(10.0, kind="positive", doc="default far clip (m)")
    coverage: str = option("hard", kind="str", choices=("hard", "smooth"),
                           doc="hard: a pixel is covered or not at its centre (the paper's); "
                               "smooth: fractional coverage across the robot's outline, so the "
                               "loss is continuous in p (docs/rendering.md)")
    snapshot_resolution: int = option(256, kind="posint",
                                      doc="image side (pixels) of a run's end-of-run snapshots "
                                          "and GIF frames, rendered by the run's renderer "
                                          "from an exterior camera (cablegrad run "
                                          "--snapshot-resolution)")


@dataclass(frozen=True)
class ObjectiveSettings:
    """Which objective to optimise and its options (the ``[objective]`` table).

    **Fields:**

    - `name`: a registered objective.
    - `alpha`: the target's weight in ``combined``; given to every objective that takes one.
    - `options`: further keyword options of the objective, checked against its ``Options``.
    """

    name: str = option("grip", kind="str",
                       doc="registered objective: grip, avoid, reach, combined, ...")
    alpha: float = option(0.7, kind="fraction",
                          doc="weight of grip against avoid in combined (paper's eq. 7)")
    options: dict = option({}, kind="table",
                           doc="further options of the objective (its table under "
                               "\"Plugin options\")")


@dataclass(frozen=True)
class OptimizerSettings:
    """Gradient descent settings (the paper: plain gradient descent from p = 0, clipped at 0).

    The ``[optimizer]`` table of a scene file, the keyword arguments of
    :func:`cablegrad.optimize` and the options of ``cablegrad run`` are all checked against these
    declarations (:func:`cablegrad.settings.schema_of`), so they accept the same values and
    give the same messages.

    **Fields:**

    - `method`: ``"gd"``, ``"adam"`` or ``"lbfgs"`` (bounded L-BFGS; wants smooth coverage).
    - `lr`: learning rate.
    - `iterations`: maximum number of iterations.
    - `tolerance`: stop when the loss changes by less than this between iterations (0: never).
    - `upper`: optional upper bound on every pull ratio (a number or one per cable).
    - `keyframes`: 1 for constant pull ratios, K >= 2 for K keyframes in time.
    - `result`: ``"last"`` (the pull ratios after the last step, the paper's) or ``"best"`` (the
      evaluated iterate of lowest loss: for landscapes so rough that the last step may leave a
      good basin).
    - `starts`: the number of starting points optimised together (multi-start): p = 0, the
      paper's start, and ``starts - 1`` points drawn inside ``[0, upper]`` (Latin hypercube,
      seeded by `seed`), evaluated in one batched rollout per iteration. The run's result is
      the best start's.
    - `seed`: the seed of those starting points.
    - `max_step_halvings`: how often a step whose forward fails (a :class:`SimulationError`,
      e.g. no equilibrium or a rollout that blows up, or a non-finite loss or gradient) is
      halved back toward the last good iterate before the run ends with an error (0: end at
      the first failure). A rejected trial updates no optimiser state and is recorded in the
      next logged iteration's ``rejected`` (docs/running.md "Failed steps").
    """

    method: str = option("gd", kind="str", choices=OPTIMIZER_METHODS,
                         doc="gd (plain gradient descent, as the paper), adam, or lbfgs "
                             "(bounded L-BFGS, one evaluation per iteration; wants [render] "
                             "coverage = \"smooth\")")
    lr: float = option(0.1, kind="positive", doc="learning rate")
    iterations: int = option(50, kind="posint", doc="maximum iterations")
    tolerance: float = option(0.0, kind="nonneg",
                              doc="stop when the loss changes by less (0: never)")
    upper: object = option(None, kind="bound", optional=True,
                           doc="upper bound on pull ratios (one number or one per cable)")
    keyframes: int = option(1, kind="posint",
                            doc="1: constant pull ratios; K >= 2: K keyframes in time")
    result: str = option("last", kind="str", choices=OPTIMIZER_RESULTS,
                         doc="the run's result: last (the pull ratios after the last step) or "
                             "best (the iterate of lowest loss)")
    starts: int = option(1, kind="posint",
                         doc="starting points optimised together in one batched rollout: p = 0 "
                             "and starts - 1 drawn inside [0, upper] (needs upper)")
    seed: int = option(0, kind="count", doc="seed of the drawn starting points")
    max_step_halvings: int = option(6, kind="count",
                                    doc="halvings of a step whose forward fails (no equilibrium, "
                                        "a blow-up, a non-finite loss) before the run ends with "
                                        "an error; 0: end at the first failure")


@dataclass(frozen=True)
class BackendSettings:
    """Which plugins a run uses and their options (the ``[backends]`` table).

    **Fields:**

    - `simulator`, `renderer`: names as listed by ``cablegrad plugins`` (``auto`` picks the
      first installed built-in).
    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `simulator_options`, `renderer_options`: keyword options of those plugins, checked
      against their ``Options`` when the scene is read (for a named plugin) and again when the
      plugin is built.
    """

    simulator: str = option("auto", kind="str",
                            doc="simulator plugin name (auto: first installed built-in)")
    renderer: str = option("auto", kind="str",
                           doc="renderer plugin name (auto: first installed built-in)")
    device: str = option("cpu", kind="str", doc="cpu or cuda:N")
    simulator_options: dict = option({}, kind="table",
                                     doc="options of the simulator (its table under \"Plugin "
                                         "options\")")
    renderer_options: dict = option({}, kind="table",
                                    doc="options of the renderer (its table under \"Plugin "
                                        "options\")")


@dataclass
class Scene:
    """A whole task: the robot, its cables and fixed region, the objects and every setting.

    Build it from a scene file with :func:`cablegrad.load_scene`, or directly; ``__post_init__``
    derives the fixed mask and embeds the cables. `parts` names groups of node indices that a
    generator marked (the starfish's ``finger0..``); :mod:`cablegrad.run.metrics` reports per part.
    """

    robot: TetMesh
    material: Material = field(default_factory=Material)
    fixed: FixedRegion = field(default_factory=FixedRegion)
    cables: list[Cable] = field(default_factory=list)
    objects: list[SceneObject] = field(default_factory=list)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    render: RenderSettings = field(default_factory=RenderSettings)
    objective: ObjectiveSettings = field(default_factory=ObjectiveSettings)
    optimizer: OptimizerSettings = field(default_factory=OptimizerSettings)
    backends: BackendSettings = field(default_factory=BackendSettings)
    name: str = "scene"
    source: Path | None = None
    source_text: str | None = None
    variant: str | None = None
    parts: dict = field(default_factory=dict, repr=False)
    fixed_mask: np.ndarray = field(init=False, repr=False)
    cable_model: CableModel = field(init=False, repr=False)

    def __post_init__(self):
        self.fixed_mask = self.fixed.mask(self.robot)
        if not self.fixed_mask.any():
            raise SceneError(
                f"scene {self.name!r}: the fixed region holds no node of the robot, so it would "
                f"fall freely; widen [fixed] box_min/box_max (robot spans "
                f"{self.robot.nodes.min(0).round(4).tolist()} to "
                f"{self.robot.nodes.max(0).round(4).tolist()} m)")
        names = [c.name for c in self.cables]
        if len(set(names)) != len(names):
            raise SceneError(f"scene {self.name!r}: cable names must be unique, got {names}")
        onames = [o.name for o in self.objects]
        if len(set(onames)) != len(onames):
            raise SceneError(f"scene {self.name!r}: object names must be unique, got {onames}")
        self.cable_model = build_cable_model(self.robot, self.cables,
                                             self.simulation.cable_mapping)
        orphans = self.robot.unused_nodes()
        if orphans.size:
            # A node of no element has no mass and feels no force: the simulators divide by
            # its mass, so it is held at rest (fixed) instead of blowing the rollout up.
            self.fixed_mask = self.fixed_mask.copy()
            self.fixed_mask[orphans] = True
            warnings.warn(f"scene {self.name!r}: {_orphan_message(self.robot, orphans)}",
                          SceneWarning, stacklevel=2)

    @property
    def num_cables(self) -> int:
        return len(self.cables)

    def node_masses(self) -> np.ndarray:
        """``(N,)`` lumped masses: rho V / 4 from every element to each of its nodes."""
        m = np.zeros(self.robot.num_nodes)
        np.add.at(m, self.robot.tets, np.repeat(
            (self.material.density * self.robot.rest_volumes / 4)[:, None], 4, axis=1))
        return m

    def stable_dt(self) -> float:
        """The largest stable explicit time step (s), from the largest eigenvalue of ``M^-1 K``
        at rest and the damping (:mod:`cablegrad.scene.stability`); for meshes of more than
        ``MAX_TETS_FOR_EIGENVALUES`` elements, the element-height bound
        (:meth:`stable_dt_bound`)."""
        return self.stable_dt_estimates()["dt"]

    def stable_dt_bound(self) -> float:
        """The quick, cautious estimate of the largest stable time step (s): the smallest
        element height (:meth:`TetMesh.min_height`) over the dilatational wave speed."""
        return self.robot.min_height() / self.material.wave_speed()

    def pull_ratio_bound(self) -> np.ndarray:
        """``(C,)`` the largest pull ratio of each cable the stable time step is estimated for:
        ``[optimizer] upper`` where it is set, else 1 (the pull ratio at which a cable's
        intervals have their declared stiffness k)."""
        upper = self.optimizer.upper
        return np.broadcast_to(np.asarray(1.0 if upper is None else upper, np.float64),
                               (len(self.cables),)).copy()

    def stable_dt_estimates(self) -> dict:
        """Both estimates of the largest stable time step, under load.

        The elastic stiffness at rest, plus the cables' interval springs at the pull-ratio
        bound (:meth:`pull_ratio_bound`) and their via-point damping, plus the contact
        objects' penalty stiffness and damping on every surface node
        (:func:`cablegrad.scene.stability.load_terms`, :func:`~cablegrad.scene.stability.
        eigenvalue_dt`). The stiffening of the shape the cables deform is not in it: a time
        step above :data:`~cablegrad.scene.stability.LOAD_WARNING` times it gets a warning
        (:meth:`model_warnings`).

        **Returns:** ``{"dt": the one enforced, "method": "eigenvalue" or "element height",
        "eigenvalue": dt from M^-1 K under load (None for too large a mesh), "element_height":
        the quick bound under load, "elastic": the eigenvalue estimate of the elastic model at
        rest alone (no cables, contact or margin), "lambda_K", "lambda_C": the largest
        eigenvalues (1/s^2, 1/s), "load": the cables' and contact's terms, "pull_bound"}``.
        """
        from cablegrad.scene.stability import (
            MAX_TETS_FOR_EIGENVALUES,
            eigenvalue_dt,
            explicit_dt_limit,
            load_terms,
        )

        mat, mesh = self.material, self.robot
        contact = [o.contact for o in self.objects if o.contact.enabled]
        k_contact = max((c.stiffness for c in contact), default=0.0)
        b_contact = max((c.damping for c in contact), default=0.0)
        bound = self.pull_ratio_bound()
        # Kept on the mesh (shared by the copies dataclasses.replace makes of a scene).
        key = ("stable_dt", mat.youngs_modulus, mat.poisson_ratio, mat.density, mat.damping,
               self.fixed_mask.tobytes(), k_contact, b_contact, bound.tobytes(),
               self.simulation.cable_mapping,
               tuple((c.stiffness, c.damping, c.via_points.tobytes()) for c in self.cables))
        if key not in mesh._cache:
            masses = self.node_masses()
            load = load_terms(self.cable_model, masses, self.fixed_mask, bound, k_contact,
                              b_contact)
            with np.errstate(over="ignore", divide="ignore"):
                h = np.float64(self.stable_dt_bound())
                lam_h = float((2.0 / h) ** 2) if h > 0 else float("inf")
            loaded_h = explicit_dt_limit(
                lam_h + load["cables_K"] + load["contact_K"],
                load["cables_C"] + load["contact_C"])
            out = {"dt": loaded_h, "method": "element height", "eigenvalue": None,
                   "element_height": loaded_h, "elastic": None, "lambda_K": None,
                   "lambda_C": None, "load": load, "pull_bound": bound.tolist()}
            if mesh.num_tets <= MAX_TETS_FOR_EIGENVALUES:
                elastic = eigenvalue_dt(mesh.nodes, mesh.tets, masses, self.fixed_mask,
                                        mat.mu, mat.lam, mat.damping)
                touched = eigenvalue_dt(mesh.nodes, mesh.tets, masses, self.fixed_mask,
                                        mat.mu, mat.lam, mat.damping,
                                        contact_nodes=mesh.surface_nodes,
                                        contact_stiffness=k_contact) if contact else elastic
                lam_K = touched["lambda_K"] + load["cables_K"]
                lam_C = touched["lambda_C"] + load["cables_C"]
                dt = explicit_dt_limit(lam_K, lam_C)
                out.update(dt=dt, method="eigenvalue", eigenvalue=dt, elastic=elastic["dt"],
                           lambda_K=lam_K, lambda_C=lam_C)
            mesh._cache[key] = out
        return dict(mesh._cache[key])

    def check_time_step(self) -> None:
        """Refuse a time step above :meth:`stable_dt` unless ``[simulation] enforce_stable_dt``
        is false (what every simulator calls when it is built).

        **Raises:** :class:`SceneError` with both estimates and what to do.
        """
        est = self.stable_dt_estimates()
        dt = self.simulation.dt
        if dt > est["dt"] and self.simulation.enforce_stable_dt:
            raise SceneError(time_step_message(self.name, dt, est))

    def model_warnings(self) -> list[str]:
        """What in this scene runs but is probably not what was meant.

        **Returns:** one message per finding: every node fixed (nothing can move); a body (a
        connected component of the tetrahedra) holding no fixed node (it falls freely); a cable
        lying wholly in the fixed region (pulling it moves nothing); a time step above the
        stable estimate with ``enforce_stable_dt = false``; nodes of no tetrahedron.
        """
        from scipy.sparse.csgraph import connected_components

        out = []
        mesh, fixed = self.robot, self.fixed_mask
        orphans = mesh.unused_nodes()
        used = np.ones(mesh.num_nodes, dtype=bool)
        used[orphans] = False
        if orphans.size:
            out.append(_orphan_message(mesh, orphans))
        if fixed[used].all():
            out.append(f"every node of the robot ({int(used.sum())}) is fixed, so nothing can "
                       f"move; shrink [fixed] box_min/box_max or the fixed node list")
        else:
            t = mesh.tets
            rows = np.concatenate([t[:, 0], t[:, 0], t[:, 0], t[:, 1], t[:, 1], t[:, 2]])
            cols = np.concatenate([t[:, 1], t[:, 2], t[:, 3], t[:, 2], t[:, 3], t[:, 3]])
            graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)),
                                  shape=(mesh.num_nodes, mesh.num_nodes))
            count, label = connected_components(graph, directed=False)
            held = np.zeros(count, dtype=bool)
            held[label[fixed & used]] = True
            for c in np.flatnonzero(~held):
                members = np.flatnonzero((label == c) & used)
                if members.size == 0:
                    continue
                lo = mesh.nodes[members].min(0).round(4).tolist()
                hi = mesh.nodes[members].max(0).round(4).tolist()
                out.append(f"a body of {members.size} node(s) (spanning {lo} to {hi} m; first "
                           f"node {int(members[0])}) shares no element with the fixed region, "
                           f"so it falls freely; connect it to the rest of the mesh or fix "
                           f"some of its nodes")
        cm = self.cable_model
        for c, cable in enumerate(self.cables):
            lo, hi = cm.via_offsets[c], cm.via_offsets[c + 1]
            nodes = np.unique(cm.via_nodes[lo:hi])
            if nodes.size and fixed[nodes].all():
                out.append(f"cable {cable.name!r} lies wholly in the fixed region (every node "
                           f"around its via points is fixed), so pulling it moves nothing; "
                           f"move its via points out of the fixed region")
        est = self.stable_dt_estimates()
        from cablegrad.scene.stability import LOAD_WARNING

        if LOAD_WARNING * est["dt"] < self.simulation.dt <= est["dt"]:
            out.append(f"[simulation] dt = {self.simulation.dt:g} s is "
                       f"{self.simulation.dt / est['dt']:.0%} of the largest stable time step "
                       f"estimated under load ({est['dt']:.3g} s, with the cables at pull ratios "
                       f"up to {max(est['pull_bound'], default=1):g}): the estimate is linear "
                       f"at rest and a robot deformed by its cables is stiffer, so a rollout "
                       f"this close to it can diverge; use dt <= "
                       f"{LOAD_WARNING * est['dt']:.3g} s for a margin")
        if self.simulation.dt > est["dt"] and not self.simulation.enforce_stable_dt:
            out.append(time_step_message(self.name, self.simulation.dt, est).split("; use")[0]
                       + "; enforce_stable_dt = false lets it run, and the blow-up guard "
                         "stops it if it diverges")
        return out

    def targets(self) -> list[SceneObject]:
        return [o for o in self.objects if o.role == "target"]

    def obstacles(self) -> list[SceneObject]:
        return [o for o in self.objects if o.role == "obstacle"]

    def summary(self) -> dict:
        """A JSON-ready summary (what ``cablegrad scene check`` prints)."""
        sim = self.simulation
        mesh = self.robot
        return {
            "name": self.name,
            "source": str(self.source) if self.source else None,
            "robot": {
                "source": mesh.source,
                "nodes": mesh.num_nodes,
                "tetrahedra": mesh.num_tets,
                "surface_triangles": len(mesh.boundary_faces),
                "surface_nodes": len(mesh.surface_nodes),
                "fixed_nodes": int(self.fixed_mask.sum()),
                "bounds": [mesh.nodes.min(0).round(6).tolist(),
                           mesh.nodes.max(0).round(6).tolist()],
                "volume_m3": float(mesh.rest_volumes.sum()),
                "mass_kg": float(self.node_masses().sum()),
                "min_dihedral_deg": round(mesh.min_dihedral_angle(), 3),
                "notes": list(mesh.notes),
            },
            "material": {"youngs_modulus": self.material.youngs_modulus,
                         "poisson_ratio": self.material.poisson_ratio,
                         "density": self.material.density, "damping": self.material.damping,
                         "mass_damping": self.material.mass_damping,
                         "mu": self.material.mu, "lambda": self.material.lam},
            "cables": [{"name": c.name, "via_points": len(c.via_points), "stiffness": c.stiffness,
                        "damping": c.damping} for c in self.cables],
            "cable_mapping": sim.cable_mapping,
            "objects": [{"name": o.name, "shape": o.shape.kind, "role": o.role,
                         "contact": o.contact.enabled,
                         "cameras": 6 if o.rig.enabled else 0,
                         "resolution": o.rig.resolution if o.rig.enabled else None}
                        for o in self.objects],
            "simulation": {"dt": sim.dt, "duration": sim.duration, "steps": sim.num_steps,
                           "frames": len(sim.frame_times),
                           "frame_times": sim.frame_times.round(9).tolist(),
                           "stable_dt_estimate": _json_ready({"dt": self.stable_dt()})["dt"],
                           "stable_dt": _json_ready(self.stable_dt_estimates()),
                           "enforce_stable_dt": sim.enforce_stable_dt},
            "objective": {"name": self.objective.name, "alpha": self.objective.alpha},
            "optimizer": {"method": self.optimizer.method, "lr": self.optimizer.lr,
                          "iterations": self.optimizer.iterations},
            "backends": {"simulator": self.backends.simulator, "renderer": self.backends.renderer,
                         "device": self.backends.device},
        }


def time_step_message(name: str, dt: float, est: dict) -> str:
    """The message of a time step above the stable estimate `est` (``stable_dt_estimates``)."""
    how = ("largest eigenvalue of M^-1 K at rest" if est["method"] == "eigenvalue"
           else "smallest element height over the wave speed")
    if not (np.isfinite(est["dt"]) and est["dt"] >= 1e-12):
        # No time step would do: say what makes the stiffness over the mass unbounded.
        return (f"scene {name!r}: the largest stable time step is estimated at {est['dt']:.3g} "
                f"s ({how}): the stiffness over the mass of some node is unbounded; check "
                f"[material] youngs_modulus and density (E / rho sets the wave speed) and the "
                f"mesh for degenerate (flat) tetrahedra")
    return (f"scene {name!r}: [simulation] dt = {dt:g} s exceeds the largest stable time step, "
            f"estimated at {est['dt']:.3g} s ({how}; the element-height bound is "
            f"{est['element_height']:.3g} s); use dt <= {est['dt']:.3g} s, or set "
            f"[simulation] enforce_stable_dt = false to run anyway (the blow-up guard still "
            f"stops a rollout that diverges)")


def _orphan_message(mesh: TetMesh, orphans: np.ndarray) -> str:
    return (f"{orphans.size} node(s) of the mesh {mesh.source} belong to no tetrahedron "
            f"(first: {orphans[:5].tolist()}); they have no mass, so they are held at rest and "
            f"take no part in the simulation. Remove them from the mesh")


def _json_ready(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}
