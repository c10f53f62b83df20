"""The chain rule across frameworks: simulator -> surface gather -> renderer -> objective, and back.

```
p --Simulator.forward--> X (T, N, 3) --gather surface nodes--> V (T, Ns, 3)
  --Renderer.forward (one call per camera group)--> robot depth (T, V, H, W)
  --Objective.forward--> l
dl/dp <--Simulator.vjp-- dX <--scatter-- dV <--Renderer.vjp-- dI <--Objective.vjp-- 1
```

Every stage is stateless (``forward -> (out, residuals)``, ``vjp(residuals, cotangent)``), and
so is the pipeline: :meth:`Pipeline.forward` returns the loss and a :class:`PipelineResiduals`
holding every stage's residuals, and :meth:`Pipeline.vjp` takes them back. Two evaluations can
be in flight at once. One renderer instance serves every camera rig and the snapshots; the rigs
that share a resolution, field of view and clip range are rendered in one batched call.

Each hand-over between stages goes through :func:`cablegrad.frameworks.to_framework` (DLPack:
no copy when both sides share a device), so any simulator works with any renderer and any
objective. The gather happens in the renderer's framework and the scatter of its transpose too;
the simulator only ever sees arrays of its own framework.

When simulator and renderer are both PyTorch and the objective is framework-agnostic, a fused
path builds one PyTorch autograd graph instead: the stages become ``torch.autograd.Function``
nodes calling their own VJPs, while gather, scatter and the objective are differentiated by
autograd (not by the explicit objective VJP). A test checks that both paths give the same
numbers.

When a cable sets ``max_tension`` or ``max_stroke``, the loss is the objective's plus the limit
penalty of :func:`cablegrad.scene.cable_readout.limit_penalty`, computed from the positions at the
limit times: the rest state, the frame times and every `limit_interval` seconds (the simulator this
pipeline builds returns frames at all of them, and only the scene's frames are rendered; a
simulator passed in constructed checks the limits at the frame times alone). The penalty's
``dX`` joins the renderer's in the simulator's cotangent and its direct ``dp`` is added to the
gradient. Such a pipeline always takes the generic path (the fused path falls back to it).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cablegrad.errors import InputError, SceneError, SimulationError
from cablegrad.frameworks import (
    adapter_of,
    all_finite,
    astype_like,
    scatter_rows,
    synchronize,
    take_rows,
    to_framework,
    to_numpy,
)
from cablegrad.plugin.interfaces import ObjectImages, Objective, Renderer, Simulator
from cablegrad.scene.cable_readout import has_limits, limit_penalty, limit_times
from cablegrad.scene.cameras import Cameras
from cablegrad.scene.sizes import check_batch
from cablegrad.settings import options_dict, schema_of

STAGES = ("simulate", "render", "objective", "backward")


@dataclass
class Evaluation:
    """One evaluation of the pipeline: the loss, its gradient and what the stages produced.

    **Fields:**

    - `loss`: the loss as a Python float.
    - `grad`: ``dl/dp`` as a float64 numpy array shaped like ``p`` (None for a forward only).
    - `p`: the pull ratios evaluated (float64 numpy).
    - `timings`: seconds per stage: ``simulate``, ``render``, ``objective``, ``backward`` (and,
      on the generic path, its parts ``backward_objective``, ``backward_render``,
      ``backward_simulate``), plus ``total``.
    - `path`: ``"generic"`` or ``"fused"``.
    - `X`: node positions ``(T, N, 3)`` in the simulator's framework.
    - `images`: ``{object name: ObjectImages}`` in the renderer's framework.
    - `penalty`: the cable-limit penalty included in `loss` (0 without limits).
    """

    loss: float
    grad: np.ndarray | None
    p: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    path: str = "generic"
    X: Any = field(default=None, repr=False)
    images: dict[str, ObjectImages] | None = field(default=None, repr=False)
    penalty: float = 0.0

    def positions(self) -> np.ndarray:
        """Node positions ``(T, N, 3)`` as numpy."""
        return to_numpy(self.X)

    def images_as(self, framework: str = "numpy", device: str = "cpu") -> dict[str, ObjectImages]:
        """The depth images with every array handed to `framework` (numpy by default)."""
        return {n: ObjectImages(im.name, im.role, *(to_framework(a, framework, device) for a in (
            im.robot_depth, im.robot_mask, im.object_depth, im.object_mask)))
            for n, im in self.images.items()}


@dataclass
class PipelineResiduals:
    """What :meth:`Pipeline.vjp` needs from one :meth:`Pipeline.forward`: every stage's
    residuals, the images and positions, and the forward's timings; `penalty` the cable-limit
    penalty in the loss and `penalty_grads` its ``(dX numpy, dp)`` (None without limits)."""

    p: np.ndarray
    X: Any
    simulator: Any
    renderer: list[Any]
    objective: Any
    images: dict[str, ObjectImages]
    timings: dict[str, float]
    penalty: float = 0.0
    penalty_grads: tuple | None = None


@dataclass
class BatchResiduals:
    """What :meth:`Pipeline.vjp_batch` needs from one :meth:`Pipeline.forward_batch`: the
    simulator's and renderer's residuals of the whole batch, and each member's objective
    residuals, images, penalty and penalty gradients (lists of B)."""

    P: np.ndarray
    X: Any
    simulator: Any
    renderer: list[Any]
    objective: list[Any]
    images: list[dict[str, ObjectImages]]
    timings: dict[str, float]
    penalties: np.ndarray
    penalty_grads: list
    X_simulated: Any = None
    flat_images: dict[str, ObjectImages] | None = None


@dataclass
class BatchEvaluation:
    """One evaluation of a batch of pull ratios (:meth:`Pipeline.evaluate_batch`).

    **Fields:**

    - `losses`: ``(B,)`` float64, each member's loss (penalty included).
    - `grads`: ``dl_b/dP_b`` float64 shaped like `P` (None for a forward only).
    - `P`: the batch evaluated, ``(B, C)`` or ``(B, K, C)`` float64.
    - `timings`: seconds per stage for the whole batch, as :class:`Evaluation`'s.
    - `X`: ``(B, T, N, 3)`` in the simulator's framework.
    - `images`: one ``{object name: ObjectImages}`` per member, in the renderer's framework.
    - `penalties`: ``(B,)`` the cable-limit penalty in each loss.
    """

    losses: np.ndarray
    grads: np.ndarray | None
    P: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    X: Any = field(default=None, repr=False)
    images: list[dict[str, ObjectImages]] | None = field(default=None, repr=False)
    penalties: np.ndarray | None = None

    def member(self, b: int) -> Evaluation:
        """Member `b` as an :class:`Evaluation` (its timings are the batch's)."""
        return Evaluation(float(self.losses[b]), None if self.grads is None else self.grads[b],
                          self.P[b], dict(self.timings), "generic", self.X[b], self.images[b],
                          float(self.penalties[b]))


@dataclass(frozen=True)
class CameraGroup:
    """Rigs rendered in one call: their views concatenated, with each rig's slice of them."""

    cameras: Cameras
    slices: dict[str, slice]


def _plugin_options(kind: str, chosen: str, scene_name: str, scene_options: dict,
                    given: dict | None) -> dict:
    """The options a pipeline passes to its plugin: those given, else the scene's ``[backends]``
    options when the chosen plugin is the scene's own (they belong to that plugin, not to
    another one chosen in its place)."""
    from cablegrad.plugin.registry import resolve_name

    if given is not None:
        return dict(given)
    return dict(scene_options) if resolve_name(kind, scene_name) == chosen else {}


def check_coverage(cls: type, name: str, coverage: str, options: dict) -> str:
    """The coverage renderer `cls` will render for a scene asking for `coverage` (its
    ``[render] coverage``), given the renderer `options`; an :class:`InputError` where the
    renderer cannot render it (docs/plugins.md: a renderer declares ``coverages``).

    **Returns:** ``"hard"`` or ``"smooth"``.
    """
    from cablegrad.plugin.registry import registered

    declared = tuple(getattr(cls, "coverages", ("hard",)))
    wanted = options.get("coverage", coverage)
    if wanted in declared:
        if wanted != coverage:
            import warnings

            warnings.warn(f"renderer {name!r} renders {wanted} coverage (its option coverage = "
                          f"{wanted!r}), though the scene's [render] coverage is {coverage!r}",
                          stacklevel=3)
        return wanted
    capable = sorted(n for n, c in registered("renderers").items()
                     if wanted in getattr(c, "coverages", ("hard",)))
    raise InputError(
        f"the scene asks for {wanted} coverage, but renderer {name!r} renders "
        f"{' and '.join(declared)} coverage only (its class declares coverages = {declared}); "
        f"choose a renderer that renders it ({', '.join(capable) or 'none is registered'}) "
        f"in [backends] renderer or on the command line, or set [render] coverage = "
        f"\"{declared[0]}\" (--coverage {declared[0]})")


def group_rigs(rigs: list[tuple[Any, Cameras]]) -> list[CameraGroup]:
    """Group camera rigs that share a resolution, field of view and clip range, so each group is
    one batched renderer call (rigs keep the scene's order within a group)."""
    groups: dict[tuple, list[tuple[str, Cameras]]] = {}
    for obj, cams in rigs:
        groups.setdefault((cams.resolution, cams.fov, cams.near, cams.far), []).append(
            (obj.name, cams))
    out = []
    for members in groups.values():
        start, slices = 0, {}
        for name, cams in members:
            slices[name] = slice(start, start + cams.num_views)
            start += cams.num_views
        out.append(CameraGroup(Cameras.concat([c for _, c in members]), slices))
    return out


class Pipeline:
    """A simulator, a renderer and an objective composed into ``p -> loss`` with ``dl/dp``.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `simulator`: a registered simulator's name (``"auto"`` picks the first installed
      built-in), or a constructed :class:`Simulator`. Default: the scene's ``[backends]``.
    - `renderer`: a registered renderer's name (or ``"auto"``) or a constructed
      :class:`Renderer`; default: the scene's ``[backends]``. One instance serves every rig.
    - `objective`: a registered objective's name or a constructed :class:`Objective`. Default:
      the scene's ``[objective]`` (its ``alpha`` goes to objectives that declare one).
    - `device`: ``"cpu"`` or ``"cuda:N"`` for every stage. Default: the scene's ``[backends]``.
    - `simulator_options`, `renderer_options`, `objective_options`: keyword options for the
      plugins (default: the scene's ``[backends] simulator_options`` and ``renderer_options``
      when the plugin is the scene's own, and ``[objective] options``).
    - `fused`: ``"auto"`` (take the fused single-framework path where one exists), ``True``
      (require it) or ``False`` (always the generic path).
    - `limit_interval`: seconds between the times at which cable limits (``[[cables]]
      max_tension``, ``max_stroke``) are checked by the penalty, besides the frame times.

    Object depth images are rendered once, here, since objects do not move. The pipeline keeps
    no state of any evaluation: :meth:`forward` and :meth:`vjp` pass residuals, and
    :meth:`evaluate` returns an :class:`Evaluation`.
    """

    def __init__(self, scene, *, simulator: str | Simulator | None = None,
                 renderer: str | Renderer | None = None, objective: str | Objective | None = None,
                 device: str | None = None, simulator_options: dict | None = None,
                 renderer_options: dict | None = None, objective_options: dict | None = None,
                 fused: bool | str = "auto", limit_interval: float = 0.01):
        from cablegrad.plugin.registry import lookup, resolve_name
        from cablegrad.plugin.registry import objective as make_objective
        from cablegrad.plugin.registry import renderer as make_renderer
        from cablegrad.plugin.registry import simulator as make_simulator

        if fused not in (True, False, "auto"):
            raise InputError(f"fused must be True, False or 'auto', got {fused!r}")
        self.scene = scene
        backends = scene.backends
        self.limits = has_limits(scene)
        frame_times = np.asarray(scene.simulation.frame_times, dtype=np.float64)
        self.limit_times, self._frame_index = frame_times, None
        sim_scene = scene
        if self.limits and not isinstance(simulator, Simulator):
            self.limit_times = limit_times(scene, limit_interval)
            dt = scene.simulation.dt
            self._frame_index = np.searchsorted(np.round(self.limit_times / dt),
                                                np.round(frame_times / dt))
            self.limit_times[self._frame_index] = frame_times  # the frames exactly as given
            sim_scene = dataclasses.replace(scene, simulation=dataclasses.replace(
                scene.simulation, frame_times=self.limit_times))
        self.device = device or backends.device
        # Simulator.
        if isinstance(simulator, Simulator):
            self.simulator = simulator
            self.simulator_name = type(simulator).__name__
        else:
            self.simulator_name = resolve_name("simulators", simulator or backends.simulator)
            options = _plugin_options("simulators", self.simulator_name, backends.simulator,
                                      backends.simulator_options, simulator_options)
            self.simulator = make_simulator(self.simulator_name, sim_scene,
                                            device=self.device, **options)
        # Objective.
        if isinstance(objective, Objective):
            self.objective = objective
            self.objective_name = getattr(type(objective), "name", type(objective).__name__)
        else:
            self.objective_name = objective or scene.objective.name
            options = dict(scene.objective.options if objective_options is None
                           else objective_options)
            cls = lookup("objectives", self.objective_name)
            if "alpha" in schema_of(cls.Options) and "alpha" not in options:
                options["alpha"] = scene.objective.alpha
            self.objective = make_objective(self.objective_name, **options)
        # One renderer for every rig, the object images and the snapshots.
        if isinstance(renderer, Renderer):
            self.renderer = renderer
            self.renderer_name = type(renderer).__name__
            self.coverage = check_coverage(type(renderer), self.renderer_name,
                                           scene.render.coverage, options_dict(renderer.options))
        else:
            self.renderer_name = resolve_name("renderers", renderer or backends.renderer)
            options = _plugin_options("renderers", self.renderer_name, backends.renderer,
                                      backends.renderer_options, renderer_options)
            cls = lookup("renderers", self.renderer_name)
            # A renderer without the scene's coverage is refused, not run in another mode; the
            # scene's [render] coverage reaches every renderer that declares the option.
            self.coverage = check_coverage(cls, self.renderer_name, scene.render.coverage,
                                           options)
            if "coverage" in schema_of(cls.Options) and "coverage" not in options:
                options["coverage"] = scene.render.coverage
            self.renderer = make_renderer(self.renderer_name, device=self.device, **options)
        self.rigs = [(obj, obj.cameras()) for obj in scene.objects if obj.rig.enabled]
        if not self.rigs:
            raise SceneError(
                f"scene {scene.name!r} has no object with a camera rig, so no objective can see "
                f"the robot; add an [[objects]] entry (role = \"target\") with its camera "
                f"enabled")
        self.camera_groups = group_rigs(self.rigs)
        self.render_framework = self.renderer.framework
        self.sim_framework = self.simulator.framework
        obj_fw = self.objective.framework
        self.objective_framework = self.render_framework if obj_fw == "any" else obj_fw

        mesh = scene.robot
        self.surface_nodes = np.asarray(mesh.surface_nodes, dtype=np.int64)
        self.surface_triangles = np.asarray(mesh.surface_triangles, dtype=np.int64)
        fw = self.render_framework
        self._faces = to_framework(self.surface_triangles, fw, self.device)
        self._gather_index = to_framework(self.surface_nodes, fw, self.device)
        self.object_images = self._render_objects()
        self._check_objective()

        fusable = (self.sim_framework == "torch" and self.render_framework == "torch"
                   and obj_fw in ("any", "torch"))
        if fused is True and not fusable:
            raise InputError(
                f"no fused path for simulator {self.simulator_name!r} ({self.sim_framework}), "
                f"renderer {self.renderer_name!r} ({self.render_framework}) and objective "
                f"{self.objective_name!r} ({obj_fw}): it needs all stages in PyTorch; pass "
                f"fused='auto' or False")
        if fused is True and self.limits:
            raise InputError("no fused path for a scene whose cables set max_tension or "
                             "max_stroke (the limit penalty is on the generic path); pass "
                             "fused='auto' or False")
        self.fused = fusable and fused is not False and not self.limits

    # ----------------------------------------------------------------------------------------
    def _render_objects(self) -> dict[str, tuple[Any, Any]]:
        """Each rigged object's own depth and mask ``(V, H, W)``, rendered once."""
        out = {}
        fw = self.render_framework
        for obj, cams in self.rigs:
            m = obj.mesh()
            verts = to_framework(np.asarray(m.vertices, np.float32)[None], fw, self.device)
            faces = to_framework(np.asarray(m.faces, np.int64), fw, self.device)
            depth, mask = self.renderer.render(verts, faces, cams)
            if not bool(to_numpy(mask).all()):
                raise SceneError(
                    f"object {obj.name!r}: its interior cameras do not see its surface in every "
                    f"pixel ({int((~to_numpy(mask)).sum())} uncovered); the mesh has holes or "
                    f"the camera centre is outside it")
            out[obj.name] = (depth[0], mask[0])
        return out

    def _check_objective(self) -> None:
        """Run the objective once on empty robot images, so a scene it cannot score (no target,
        say) fails here with the objective's message, before any simulation."""
        from cablegrad.frameworks import device_of

        images = {}
        for obj, _ in self.rigs:
            od, om = self.object_images[obj.name]
            fw, dev = self.render_framework, device_of(od)
            shape = (len(self.scene.simulation.frame_times),) + tuple(od.shape)
            zeros = to_framework(np.zeros(shape, np.float32), fw, dev)
            empty = to_framework(np.zeros(shape, bool), fw, dev)
            images[obj.name] = ObjectImages(obj.name, obj.role, zeros, empty, od, om)
        self.objective.forward(self._objective_images(images))

    @property
    def num_cables(self) -> int:
        return self.scene.num_cables

    @property
    def names(self) -> dict[str, str]:
        """``{"simulator", "renderer", "objective"}`` names."""
        return {"simulator": self.simulator_name, "renderer": self.renderer_name,
                "objective": self.objective_name}

    @property
    def simulator_options(self) -> dict:
        """The simulator's options as a plain dict (what :func:`cablegrad.resume` restores)."""
        return options_dict(self.simulator.options)

    # ----------------------------------------------------------------------------------------
    def forward(self, p) -> tuple[float, PipelineResiduals]:
        """Run the three stages forward at pull ratios `p`.

        **Arguments:**

        - `p`: ``(C,)`` or ``(K, C)`` pull ratios (numpy or any DLPack-capable array).

        **Returns:** ``(loss, residuals)``: the loss as a Python float and what :meth:`vjp`
        needs (also the positions ``residuals.X`` and images ``residuals.images``).
        """
        p = self.simulator.check_pull_ratios(p)
        timings: dict[str, float] = {}
        X, sim_res = self._timed_rollout(self.simulator.forward, p, timings)
        self._check_finite(X, p)
        X_sim = X
        (loss,), X, ren_res, _, (obj_res,), (images,), (penalty,), (grads,) = \
            self._downstream(X, p[None], timings, batched=False)
        return loss, PipelineResiduals(p, X, sim_res, ren_res, obj_res, images, timings,
                                       penalty, None if grads is None else (*grads, X_sim))

    def forward_batch(self, P) -> tuple[np.ndarray, BatchResiduals]:
        """Run the stages forward for a batch of pull ratios: one batched rollout (native where
        the simulator batches, ``Simulator.batched``; member by member otherwise), the frames of
        every member rendered in one call per camera group, the objective per member.

        **Arguments:**

        - `P`: ``(B, C)`` or ``(B, K, C)`` pull ratios.

        **Returns:** ``(losses, residuals)``: ``(B,)`` float64 losses and what
        :meth:`vjp_batch` needs.
        """
        P = self.simulator.check_pull_ratios_batch(P)
        if len(P) > 1:   # every member has its own rollout and images: refuse before any
            check_batch(self.scene, len(P))
        timings: dict[str, float] = {}
        X, sim_res = self._timed_rollout(self.simulator.forward_batch, P, timings)
        self._check_finite_batch(X, P)
        X_sim = X
        losses, X, ren_res, flat_images, obj_res, images, penalties, grads = \
            self._downstream(X, P, timings, batched=True)
        return np.asarray(losses, np.float64), BatchResiduals(
            P, X, sim_res, ren_res, obj_res, images, timings, np.asarray(penalties), grads,
            X_sim, flat_images)

    @staticmethod
    def _timed_rollout(rollout, p, timings: dict):
        """``rollout(p)`` (a forward or batched forward), its seconds in ``timings``."""
        t0 = time.perf_counter()
        X, residuals = rollout(p)
        synchronize(X)
        timings["simulate"] = time.perf_counter() - t0
        return X, residuals

    def _downstream(self, X, P: np.ndarray, timings: dict, *, batched: bool):
        """Render, score and penalise the rollouts `X` (``(T, N, 3)``, or ``(B, T, N, 3)`` when
        `batched`) of the pull ratios `P` ``(B, ...)``. Returns the per-member losses, the
        rendered positions (the scene's frames), the renderer's residuals and images of the
        whole batch, and per member the objective's residuals, images, penalty and penalty
        gradients."""
        t1 = time.perf_counter()
        B = len(P)
        X_limits = X
        if self._frame_index is not None:
            # The simulator returned the limit times too: the scene's frames are rendered.
            X = to_numpy(X)[..., self._frame_index, :, :]
        Xr = to_framework(X, self.render_framework, self.device)
        T = int(Xr.shape[-3])
        # Every member's frames in one renderer call per camera group.
        flat = Xr.reshape((B * T,) + tuple(Xr.shape[-2:])) if batched else Xr
        images, ren_res = self._render(flat)
        t2 = time.perf_counter()
        timings["render"] = t2 - t1
        losses, obj_res, member_images, penalties, grads = [], [], [], [], []
        X_lim = to_numpy(X_limits) if self.limits else None
        for b in range(B):
            rows = slice(b * T, (b + 1) * T)
            imgs = images if not batched else {n: ObjectImages(
                im.name, im.role, im.robot_depth[rows], im.robot_mask[rows], im.object_depth,
                im.object_mask) for n, im in images.items()}
            loss, res = self.objective.forward(self._objective_images(imgs))
            loss_value, penalty, penalty_grads = float(to_numpy(loss)), 0.0, None
            if self.limits:
                # The rest state (t = 0) counts too: a cable with p(0) > 0 is already under
                # tension p k l there; its positions are constant, so only dp sees it.
                rest = np.asarray(self.scene.robot.nodes, dtype=np.float64)[None]
                member_X = X_lim[b] if batched else X_lim
                penalty, dX_pen, dp_pen = limit_penalty(
                    self.scene, np.concatenate([rest, member_X.astype(np.float64)]),
                    np.concatenate([[0.0], self.limit_times]), P[b])
                penalty_grads = (dX_pen[1:], dp_pen)
                loss_value += penalty
            losses.append(loss_value)
            obj_res.append(res)
            member_images.append(imgs)
            penalties.append(penalty)
            grads.append(penalty_grads)
        timings["objective"] = time.perf_counter() - t2
        return losses, X, ren_res, images, obj_res, member_images, penalties, grads

    def loss(self, p) -> float:
        """The loss alone at pull ratios `p` (a forward pass)."""
        return self.forward(p)[0]

    def _check_finite(self, X, p) -> None:
        if not all_finite(X):
            raise SimulationError(self._blowup(p))

    def _check_finite_batch(self, X, P) -> None:
        if not all_finite(X):
            Xn = to_numpy(X)
            bad = [b for b in range(len(P)) if not np.all(np.isfinite(Xn[b]))]
            raise SimulationError(f"batch member {bad[0]}: {self._blowup(P[bad[0]])}",
                                  members=bad)

    def _blowup(self, p) -> str:
        return (f"simulator {self.simulator_name!r} returned non-finite node positions for "
                f"pull ratios {np.round(p, 6).tolist()}: the rollout blew up (pull ratios too "
                f"large for the time step {self.scene.simulation.dt:g} s); use smaller pull "
                f"ratios (a lower learning rate, or [optimizer] upper) or a smaller dt")

    def _render(self, X, render=None) -> tuple[dict[str, ObjectImages], list[Any]]:
        """Robot images of every rig, one renderer call per camera group."""
        render = render or self.renderer.forward
        V = take_rows(X, self._gather_index, axis=1)
        images, residuals, depth = {}, [], None
        for group in self.camera_groups:
            (depth, mask), res = render(V, self._faces, group.cameras)
            residuals.append(res)
            for obj, _ in self.rigs:
                if obj.name in group.slices:
                    views = group.slices[obj.name]
                    od, om = self.object_images[obj.name]
                    images[obj.name] = ObjectImages(obj.name, obj.role, depth[:, views],
                                                    mask[:, views], od, om)
        synchronize(depth)
        return images, residuals

    def _objective_images(self, images):
        fw = self.objective_framework
        if fw == self.render_framework:
            return images
        return {n: ObjectImages(im.name, im.role, *(to_framework(a, fw, self.device) for a in (
            im.robot_depth, im.robot_mask, im.object_depth, im.object_mask)))
            for n, im in images.items()}

    def vjp(self, residuals: PipelineResiduals, g: float = 1.0) -> np.ndarray:
        """``g * dl/dp`` for the forward that returned `residuals`.

        **Returns:** a float64 numpy array shaped like that forward's ``p``; the backward's
        timings are added to ``residuals.timings``.
        """
        if not isinstance(residuals, PipelineResiduals):
            raise InputError(f"Pipeline.vjp takes the residuals Pipeline.forward returned, got "
                             f"{type(residuals).__name__}")
        t0 = time.perf_counter()
        d_images = self.objective.vjp(residuals.objective, g)
        # Fractional (smooth) coverage has a gradient too; objectives without it give none.
        d_coverages = self.objective.coverage_vjp(residuals.objective, g)
        t1 = time.perf_counter()
        dX = self._render_vjp(residuals.renderer, residuals.images, d_images, d_coverages)
        t2 = time.perf_counter()
        dp_penalty, like = 0.0, residuals.X
        if residuals.penalty_grads is not None:
            dX_pen, dp_penalty, like = residuals.penalty_grads
            dX = self._add_penalty(dX, g * dX_pen)
            dp_penalty = g * np.asarray(dp_penalty, np.float64).ravel()
        dX = astype_like(to_framework(dX, self.sim_framework, self.device), like)
        dp = to_numpy(self.simulator.vjp(residuals.simulator, dX)).astype(np.float64)
        dp = dp.ravel() + dp_penalty
        self._backward_timings(residuals.timings, t0, t1, t2)
        return dp.reshape(residuals.p.shape)

    def vjp_batch(self, residuals: BatchResiduals, g: float = 1.0) -> np.ndarray:
        """``g * dl_b/dP_b`` of every member, for the :meth:`forward_batch` that returned
        `residuals` (member b's gradient is that of its own loss only).

        **Returns:** a float64 numpy array shaped like that forward's ``P``.
        """
        if not isinstance(residuals, BatchResiduals):
            raise InputError(f"Pipeline.vjp_batch takes the residuals Pipeline.forward_batch "
                             f"returned, got {type(residuals).__name__}")
        t0 = time.perf_counter()
        members = [(self.objective.vjp(r, g), self.objective.coverage_vjp(r, g))
                   for r in residuals.objective]
        d_images = self._batch_cotangent(residuals, [d for d, _ in members])
        d_coverages = self._batch_cotangent(residuals, [c for _, c in members])
        t1 = time.perf_counter()
        dX = self._render_vjp(residuals.renderer, residuals.flat_images, d_images, d_coverages)
        B = len(residuals.P)
        dX = dX.reshape((B, -1) + tuple(dX.shape[1:]))
        t2 = time.perf_counter()
        dp_penalty = np.zeros(residuals.P.shape)
        if self.limits:
            dX = self._add_penalty(dX, g * np.stack([d[0] for d in residuals.penalty_grads]))
            dp_penalty = g * np.stack([np.asarray(d[1], np.float64).reshape(
                residuals.P.shape[1:]) for d in residuals.penalty_grads])
        dX = astype_like(to_framework(dX, self.sim_framework, self.device),
                         residuals.X_simulated)
        dP = to_numpy(self.simulator.vjp_batch(residuals.simulator, dX)).astype(np.float64)
        dP = dP.reshape(residuals.P.shape) + dp_penalty
        self._backward_timings(residuals.timings, t0, t1, t2)
        return dP

    def _batch_cotangent(self, residuals: BatchResiduals, per_member: list[dict]) -> dict:
        """Members' ``{object: (T, V, H, W)}`` cotangents joined into the batch's
        ``(B T, V, H, W)`` per object (zero for members that left an object out)."""
        rfw, out = self.render_framework, {}
        for name in {n for d in per_member for n in d}:
            parts = []
            for d, images in zip(per_member, residuals.images, strict=True):
                like = images[name].robot_depth
                g = d.get(name)
                parts.append(like * 0 if g is None else
                             astype_like(to_framework(g, rfw, self.device), like))
            out[name] = adapter_of(parts[0]).concat(parts, axis=0)
        return out

    def _render_vjp(self, renderer_residuals, images, d_images, d_coverages):
        """``dl/dX`` at the rendered frames (leading axis the renderer's batch) from the depth
        and coverage cotangents of every rig, one renderer VJP per camera group."""
        dV = None
        for group, res in zip(self.camera_groups, renderer_residuals, strict=True):
            d_depth = self._group_cotangent(group, images, d_images)
            if d_coverages:
                d_cov = self._group_cotangent(group, images, d_coverages)
                d = self.renderer.vjp(res, d_depth, d_cov)
            else:
                d = self.renderer.vjp(res, d_depth)
            dV = d if dV is None else dV + d
        dX = scatter_rows(dV, self._gather_index, self.scene.robot.num_nodes, axis=1)
        synchronize(dX)
        return dX

    def _add_penalty(self, dX, dX_penalty: np.ndarray) -> np.ndarray:
        """The penalty's cotangent (at every limit time) plus the renderer's (at the scene's
        frames among them), summed in float64; frames are the second-last-but-one axis."""
        rows = slice(None) if self._frame_index is None else self._frame_index
        full = np.array(dX_penalty, dtype=np.float64)
        full[..., rows, :, :] += to_numpy(dX).astype(np.float64)
        return full

    @staticmethod
    def _backward_timings(tm: dict, t0: float, t1: float, t2: float) -> None:
        t3 = time.perf_counter()
        tm.update(backward_objective=t1 - t0, backward_render=t2 - t1, backward_simulate=t3 - t2,
                  backward=t3 - t0)
        tm["total"] = sum(tm[s] for s in STAGES)

    def _group_cotangent(self, group: CameraGroup, images, d_images):
        """``(T, V, H, W)`` depth cotangent of one camera group: each rig's objective gradient
        in its slice of the views, zero for rigs the objective left out."""
        rfw = self.render_framework
        parts = []
        for name in group.slices:
            g = d_images.get(name)
            like = images[name].robot_depth
            if g is None:
                g = like * 0
            else:
                g = astype_like(to_framework(g, rfw, self.device), like)
            parts.append(g)
        return parts[0] if len(parts) == 1 else adapter_of(parts[0]).concat(parts, axis=1)

    def value_and_grad(self, p, *, path: str = "auto") -> tuple[float, np.ndarray]:
        """The loss and ``dl/dp`` at pull ratios `p`.

        **Arguments:**

        - `p`: ``(C,)`` or ``(K, C)`` pull ratios (numpy or any DLPack-capable array).
        - `path`: ``"auto"`` (fused where this pipeline has a fused path), ``"generic"`` or
          ``"fused"``.

        **Returns:** ``(loss, grad)``: a Python float and a float64 numpy array shaped like `p`.
        """
        ev = self.evaluate(p, path=path)
        return ev.loss, ev.grad

    def evaluate(self, p, *, grad: bool = True, path: str = "auto") -> Evaluation:
        """The loss (and with `grad`, ``dl/dp``) at `p`, with the positions, images and stage
        timings, as an :class:`Evaluation`."""
        if path not in ("auto", "generic", "fused"):
            raise InputError(f"path must be 'auto', 'generic' or 'fused', got {path!r}")
        if path == "fused" and not self.fused:
            raise InputError(f"this pipeline ({self.sim_framework} simulator, "
                             f"{self.render_framework} renderer) has no fused path; use "
                             f"path='generic'")
        if grad and self.fused and path != "generic":
            return self._fused_evaluate(p)
        loss, res = self.forward(p)
        dp = self.vjp(res) if grad else None
        if not grad:
            res.timings["total"] = sum(res.timings.get(s, 0.0) for s in STAGES)
        return Evaluation(loss, dp, res.p, res.timings, "generic", res.X, res.images,
                          res.penalty)

    def evaluate_batch(self, P, *, grad: bool = True) -> BatchEvaluation:
        """Losses (and with `grad`, each member's gradient) of a batch of pull ratios `P`
        ``(B, C)`` or ``(B, K, C)``, as a :class:`BatchEvaluation` (always the generic path)."""
        losses, res = self.forward_batch(P)
        dP = self.vjp_batch(res) if grad else None
        if not grad:
            res.timings["total"] = sum(res.timings.get(s, 0.0) for s in STAGES)
        return BatchEvaluation(losses, dP, res.P, res.timings, res.X, res.images,
                               res.penalties)

    # ----------------------------------------------------------------------------------------
    def _fused_evaluate(self, p) -> Evaluation:
        import torch

        from cablegrad.chain.fused_torch import render_fn, simulate_fn

        p_np = self.simulator.check_pull_ratios(p)
        timings: dict[str, float] = {}
        p_t = torch.tensor(p_np, dtype=torch.float64, requires_grad=True)
        t0 = time.perf_counter()
        X = simulate_fn(self.simulator, p_t)
        synchronize(X)
        t1 = time.perf_counter()
        self._check_finite(X, p_np)
        images, _ = self._render(X, render=lambda v, f, c: (
            render_fn(self.renderer, v, f, c), None))
        t2 = time.perf_counter()
        loss = self.objective.loss(images)
        loss_value = float(loss.detach().cpu())
        t3 = time.perf_counter()
        loss.backward()
        grad = p_t.grad.detach().cpu().numpy().astype(np.float64)
        t4 = time.perf_counter()
        timings.update(simulate=t1 - t0, render=t2 - t1, objective=t3 - t2, backward=t4 - t3)
        timings["total"] = t4 - t0
        images = {n: ObjectImages(im.name, im.role, im.robot_depth.detach(), im.robot_mask,
                                  im.object_depth, im.object_mask) for n, im in images.items()}
        return Evaluation(loss_value, grad.reshape(p_np.shape), p_np, timings, "fused",
                          X.detach(), images)
