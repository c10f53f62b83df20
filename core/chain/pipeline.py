"""The chain rule across frameworks: simulator -> surface gather -> renderer -> objective, and back.

```
p --Simulator.forward--> X (T, N, 3) --gather surface nodes--> V (T, Ns, 3)
  --Renderer.forward (one per object rig)--> robot depth (T, 6, H, W) --Objective.forward--> l
dl/dp <--Simulator.vjp-- dX <--scatter-- dV <--sum of Renderer.vjp-- dI <--Objective.vjp-- 1
```

Each hand-over between stages goes through :func:`cablegrad.frameworks.to_framework` (DLPack:
no copy when both sides share a device), so any simulator works with any renderer and any objective.
The gather happens in the renderer's framework and the scatter of its transpose too; the
simulator only ever sees arrays of its own framework.

When simulator and renderer are both PyTorch and the objective is framework-agnostic, a fused
path builds one PyTorch autograd graph instead: the stages become ``torch.autograd.Function``
nodes calling their own VJPs, while gather, scatter and the objective are differentiated by
autograd (not by the explicit objective VJP). A test checks that both paths give the same
numbers.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cablegrad.errors import InputError, SceneError, SimulationError
from cablegrad.frameworks import scatter_rows, synchronize, take_rows, to_framework, to_numpy
from cablegrad.plugin.interfaces import ObjectImages, Objective, Renderer, Simulator

STAGES = ("simulate", "render", "objective", "backward")


@dataclass
class Evaluation:
    """What one forward (and backward) pass left behind.

    **Fields:**

    - `loss`: the loss as a Python float.
    - `grad`: ``dl/dp`` as a float64 numpy array shaped like ``p`` (None after a forward only).
    - `p`: the pull ratios evaluated (float64 numpy).
    - `timings`: seconds per stage: ``simulate``, ``render``, ``objective``, ``backward`` (and,
      on the generic path, its parts ``backward_objective``, ``backward_render``,
      ``backward_simulate``), plus ``total``.
    - `path`: ``"generic"`` or ``"fused"``.
    """

    loss: float
    grad: np.ndarray | None
    p: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    path: str = "generic"


class Pipeline:
    """A simulator, a renderer and an objective composed into ``p -> loss`` with ``dl/dp``.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `simulator`: a registered simulator's name (``"auto"`` picks the first installed
      built-in), or a constructed :class:`Simulator`. Default: the scene's ``[backends]``.
    - `renderer`: a registered renderer's name (or ``"auto"``); default: the scene's
      ``[backends]``. One renderer instance is made per object rig, since a renderer's VJP
      belongs to its last forward.
    - `objective`: a registered objective's name or a constructed :class:`Objective`. Default:
      the scene's ``[objective]`` (its ``alpha`` goes to objectives that take one).
    - `device`: ``"cpu"`` or ``"cuda:N"`` for every stage. Default: the scene's ``[backends]``.
    - `simulator_options`, `renderer_options`, `objective_options`: keyword options for the
      plugins (the scene's ``[objective] options`` are used when `objective_options` is None).
    - `fused`: ``"auto"`` (take the fused single-framework path where one exists), ``True``
      (require it) or ``False`` (always the generic path).

    Object depth images are rendered once, here, since objects do not move.
    """

    def __init__(self, scene, *, simulator: str | Simulator | None = None,
                 renderer: str | None = None, objective: str | Objective | None = None,
                 device: str | None = None, simulator_options: dict | None = None,
                 renderer_options: dict | None = None, objective_options: dict | None = None,
                 fused: bool | str = "auto"):
        from cablegrad.plugin.registry import lookup, resolve_name
        from cablegrad.plugin.registry import objective as make_objective
        from cablegrad.plugin.registry import renderer as make_renderer
        from cablegrad.plugin.registry import simulator as make_simulator

        self.scene = scene
        self.device = device or scene.backends.device
        # Simulator.
        if isinstance(simulator, Simulator):
            self.simulator = simulator
            self.simulator_name = type(simulator).__name__
        else:
            self.simulator_name = resolve_name("simulators", simulator or scene.backends.simulator)
            self.simulator = make_simulator(self.simulator_name, scene, device=self.device,
                                            **(simulator_options or {}))
        # Objective.
        if isinstance(objective, Objective):
            self.objective = objective
            self.objective_name = getattr(type(objective), "name", type(objective).__name__)
        else:
            self.objective_name = objective or scene.objective.name
            options = dict(scene.objective.options if objective_options is None
                           else objective_options)
            cls = lookup("objectives", self.objective_name)
            if "alpha" in inspect.signature(cls.__init__).parameters and "alpha" not in options:
                options["alpha"] = scene.objective.alpha
            self.objective = make_objective(self.objective_name, **options)
        # Renderers: one per rigged object.
        self.renderer_name = resolve_name("renderers", renderer or scene.backends.renderer)
        self._renderer_options = dict(renderer_options or {})
        self.rigs = [(obj, obj.cameras()) for obj in scene.objects if obj.rig.enabled]
        if not self.rigs:
            raise SceneError(
                f"scene {scene.name!r} has no object with a camera rig, so no objective can see "
                f"the robot; add an [[objects]] entry (role = \"target\") with its camera "
                f"enabled")
        self.renderers = {obj.name: make_renderer(self.renderer_name, device=self.device,
                                                  **self._renderer_options)
                          for obj, _ in self.rigs}
        self.render_framework = next(iter(self.renderers.values())).framework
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
        if fused not in (True, False, "auto"):
            raise InputError(f"fused must be True, False or 'auto', got {fused!r}")
        self.fused = fusable and fused is not False
        self.last: Evaluation | None = None
        self._X = None
        self._images: dict[str, ObjectImages] | None = None

    # ----------------------------------------------------------------------------------------
    def _render_objects(self) -> dict[str, tuple[Any, Any]]:
        """Each rigged object's own depth and mask ``(V, H, W)``, rendered once."""
        out = {}
        fw = self.render_framework
        ren = self.new_renderer()
        for obj, cams in self.rigs:
            m = obj.mesh()
            verts = to_framework(np.asarray(m.vertices, np.float32)[None], fw, self.device)
            faces = to_framework(np.asarray(m.faces, np.int64), fw, self.device)
            depth, mask = ren.forward(verts, faces, cams)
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

    def new_renderer(self) -> Renderer:
        """A fresh instance of this pipeline's renderer (for snapshots and other extra renders,
        which must not disturb the VJP state of the pipeline's own renderers)."""
        from cablegrad.plugin.registry import renderer as make_renderer

        return make_renderer(self.renderer_name, device=self.device, **self._renderer_options)

    @property
    def num_cables(self) -> int:
        return self.scene.num_cables

    @property
    def names(self) -> dict[str, str]:
        """``{"simulator", "renderer", "objective"}`` names."""
        return {"simulator": self.simulator_name, "renderer": self.renderer_name,
                "objective": self.objective_name}

    # ----------------------------------------------------------------------------------------
    def _check_p(self, p) -> np.ndarray:
        return self.simulator.check_pull_ratios(p)

    def forward(self, p) -> float:
        """Run the three stages forward at pull ratios `p`; remember what the VJPs need.

        **Returns:** the loss as a Python float (see :attr:`last` for the stage timings).
        """
        p = self._check_p(p)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        X = self.simulator.forward(p)
        synchronize(X)
        t1 = time.perf_counter()
        timings["simulate"] = t1 - t0
        self._check_finite(X, p)
        images = self._render(to_framework(X, self.render_framework, self.device))
        t2 = time.perf_counter()
        timings["render"] = t2 - t1
        loss = self.objective.forward(self._objective_images(images))
        loss_value = float(to_numpy(loss))
        timings["objective"] = time.perf_counter() - t2
        self._X, self._images = X, images
        self.last = Evaluation(loss_value, None, p, timings, "generic")
        return loss_value

    def _check_finite(self, X, p) -> None:
        from cablegrad.frameworks import framework_of

        kind = framework_of(X)
        if kind in ("numpy", "torch", "jax"):
            xp = _namespace(X)
            ok = bool(xp.all(xp.isfinite(X)))
        else:
            ok = bool(np.all(np.isfinite(to_numpy(X))))
        if not ok:
            raise SimulationError(
                f"simulator {self.simulator_name!r} returned non-finite node positions for "
                f"pull ratios {np.round(p, 6).tolist()}: the rollout blew up (pull ratios too "
                f"large for the time step {self.scene.simulation.dt:g} s); use smaller pull "
                f"ratios (a lower learning rate, or [optimizer] upper) or a smaller dt")

    def _render(self, X) -> dict[str, ObjectImages]:
        V = take_rows(X, self._gather_index, axis=1)
        images = {}
        for obj, cams in self.rigs:
            depth, mask = self.renderers[obj.name].forward(V, self._faces, cams)
            od, om = self.object_images[obj.name]
            images[obj.name] = ObjectImages(obj.name, obj.role, depth, mask, od, om)
        synchronize(depth)
        return images

    def _objective_images(self, images):
        fw = self.objective_framework
        if fw == self.render_framework:
            return images
        return {n: ObjectImages(im.name, im.role, *(to_framework(a, fw, self.device) for a in (
            im.robot_depth, im.robot_mask, im.object_depth, im.object_mask)))
            for n, im in images.items()}

    def backward(self) -> np.ndarray:
        """The VJPs of the last :meth:`forward`, in reverse order.

        **Returns:** ``dl/dp`` as a float64 numpy array shaped like that forward's ``p``.
        """
        if self._X is None:
            raise InputError("Pipeline.backward needs a forward first; call value_and_grad(p)")
        t0 = time.perf_counter()
        d_images = self.objective.vjp(1.0)
        t1 = time.perf_counter()
        rfw = self.render_framework
        dV = None
        for name, g in d_images.items():
            d = self.renderers[name].vjp(to_framework(g, rfw, self.device))
            dV = d if dV is None else dV + d
        n_nodes = self.scene.robot.num_nodes
        dX = scatter_rows(dV[None] if len(dV.shape) == 2 else dV, self._gather_index, n_nodes,
                          axis=1)
        synchronize(dX)
        t2 = time.perf_counter()
        dX = to_framework(dX, self.sim_framework, self.device)
        dX = _astype_like(dX, self._X)
        dp = to_numpy(self.simulator.vjp(dX)).astype(np.float64)
        t3 = time.perf_counter()
        tm = self.last.timings
        tm.update(backward_objective=t1 - t0, backward_render=t2 - t1, backward_simulate=t3 - t2,
                  backward=t3 - t0)
        tm["total"] = sum(tm[s] for s in STAGES)
        self.last.grad = dp.reshape(self.last.p.shape)
        return self.last.grad

    def value_and_grad(self, p, *, path: str = "auto") -> tuple[float, np.ndarray]:
        """The loss and ``dl/dp`` at pull ratios `p`.

        **Arguments:**

        - `p`: ``(C,)`` or ``(K, C)`` pull ratios (numpy or any DLPack-capable array).
        - `path`: ``"auto"`` (fused where this pipeline has a fused path), ``"generic"`` or
          ``"fused"``.

        **Returns:** ``(loss, grad)``: a Python float and a float64 numpy array shaped like `p`.
        Per-stage timings are in ``self.last.timings``.
        """
        if path not in ("auto", "generic", "fused"):
            raise InputError(f"path must be 'auto', 'generic' or 'fused', got {path!r}")
        if path == "fused" and not self.fused:
            raise InputError(f"this pipeline ({self.sim_framework} simulator, "
                             f"{self.render_framework} renderer) has no fused path; use "
                             f"path='generic'")
        if self.fused and path != "generic":
            return self._fused_value_and_grad(p)
        loss = self.forward(p)
        return loss, self.backward()

    def evaluate(self, p, *, grad: bool = True, path: str = "auto") -> Evaluation:
        """Like :meth:`value_and_grad` (or :meth:`forward` when `grad` is False), returning the
        whole :class:`Evaluation`."""
        if grad:
            self.value_and_grad(p, path=path)
        else:
            self.forward(p)
        return self.last

    # ----------------------------------------------------------------------------------------
    def _fused_value_and_grad(self, p) -> tuple[float, np.ndarray]:
        import torch

        from cablegrad.chain.fused_torch import render_fn, simulate_fn

        p_np = self._check_p(p)
        timings: dict[str, float] = {}
        p_t = torch.tensor(p_np, dtype=torch.float64, requires_grad=True)
        t0 = time.perf_counter()
        X = simulate_fn(self.simulator, p_t)
        synchronize(X)
        t1 = time.perf_counter()
        self._check_finite(X, p_np)
        V = X.index_select(1, self._gather_index)
        images = {}
        for obj, cams in self.rigs:
            depth, mask = render_fn(self.renderers[obj.name], V, self._faces, cams)
            od, om = self.object_images[obj.name]
            images[obj.name] = ObjectImages(obj.name, obj.role, depth, mask, od, om)
        synchronize(depth)
        t2 = time.perf_counter()
        loss = self.objective.forward(images)
        loss_value = float(loss.detach().cpu())
        t3 = time.perf_counter()
        loss.backward()
        grad = p_t.grad.detach().cpu().numpy().astype(np.float64)
        t4 = time.perf_counter()
        timings.update(simulate=t1 - t0, render=t2 - t1, objective=t3 - t2, backward=t4 - t3)
        timings["total"] = t4 - t0
        self._X = X.detach()
        self._images = {n: ObjectImages(im.name, im.role, im.robot_depth.detach(), im.robot_mask,
                                        im.object_depth, im.object_mask)
                        for n, im in images.items()}
        self.last = Evaluation(loss_value, grad.reshape(p_np.shape), p_np, timings, "fused")
        return loss_value, self.last.grad

    # ----------------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """Node positions ``(T, N, 3)`` of the last forward, as numpy."""
        if self._X is None:
            raise InputError("no forward has run yet")
        return to_numpy(self._X)

    def images(self, framework: str = "numpy") -> dict[str, ObjectImages]:
        """The depth images of the last forward, as numpy arrays unless `framework` is named."""
        if self._images is None:
            raise InputError("no forward has run yet")
        return {n: ObjectImages(im.name, im.role, *(to_framework(a, framework, self.device) for a
                                                    in (im.robot_depth, im.robot_mask,
                                                        im.object_depth, im.object_mask)))
                for n, im in self._images.items()}


def _namespace(x):
    import array_api_compat

    return array_api_compat.array_namespace(x)


def _astype_like(x, like):
    """`x` cast to the dtype of `like` (both of one framework; warp arrays pass unchanged)."""
    from cablegrad.frameworks import framework_of

    if getattr(x, "dtype", None) == getattr(like, "dtype", None):
        return x
    kind = framework_of(x)
    if kind == "torch":
        return x.to(like.dtype)
    if kind in ("numpy", "jax"):
        return x.astype(like.dtype)
    return x
