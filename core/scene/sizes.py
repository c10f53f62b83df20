"""Estimates of a scene's memory and time, checked before anything large is allocated.

A scene file's numbers -- camera resolutions, frames, steps, a generator's cells or resolution,
keyframes, via points -- decide how much memory a run needs long before the arrays exist: a
camera of 4096^2 pixels over 400 frames asks for tens of gigabytes, and a cable of 100,000 via
points for a dense 100,000^2 Gram matrix. :func:`estimate` turns the numbers into bytes (and
a rough time per evaluation), and :func:`check_budget` refuses a scene above the budget with
the numbers in the message. The budget is ``[simulation] memory_budget_gb``, else the
environment variable ``CABLEGRAD_MEMORY_BUDGET_GB``, else :data:`DEFAULT_BUDGET_GB`.

The estimates are upper-bound-minded approximations of the built-in backends (documented per
term below), meant to tell 1 GB from 100 GB, not to predict the peak to the megabyte.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

from cablegrad.errors import InputError, SceneError

DEFAULT_BUDGET_GB = 16.0
ENV_BUDGET = "CABLEGRAD_MEMORY_BUDGET_GB"
GB = 1e9

# Bytes per pixel, view and frame of a rendered rig: float32 depth and bool mask of the robot,
# the rasterizer's residuals (face index, barycentrics, depth: about 24 bytes) and the
# objective's float64 gap, with its cotangent.
BYTES_PER_PIXEL_FRAME = 48
# The PyTorch backend's tape: about 160 values of 8 bytes per element and step (measured, see
# backends/_torch_fem_impl.default_checkpoint_steps); checkpoints of 6 values per node.
TAPE_VALUES_PER_ELEMENT_STEP = 160
# Element updates per second of one explicit step on a CPU (forward and backward counted
# apart), for the rough time estimate: measured with the Warp simulator on two CPU cores (one
# value_and_grad of reach's quick variant, rendering included); PyTorch's CPU simulator is about
# 20 times slower, a GPU 10 to 100 times faster.
CPU_ELEMENT_STEPS_PER_SECOND = 8e6
# Elements of the built-in generators at resolution 1 (counts grow about as resolution^3).
GENERATOR_ELEMENTS_AT_1 = {"trunk": 10368, "starfish": 2160}


@dataclass
class SizeEstimate:
    """Bytes each part of a run needs, and a rough time per evaluation.

    **Fields:**

    - `parts`: ``{part: bytes}`` (``render``, ``simulation``, ``cables``, ``keyframes``).
    - `details`: ``{part: what the number is made of}``, for messages.
    - `advice`: ``{part: what to lower}``.
    - `seconds_per_evaluation`: 2 x steps x elements x batch (forward and backward) over
      :data:`CPU_ELEMENT_STEPS_PER_SECOND`.
    """

    parts: dict[str, float] = field(default_factory=dict)
    details: dict[str, str] = field(default_factory=dict)
    advice: dict[str, str] = field(default_factory=dict)
    seconds_per_evaluation: float = 0.0

    @property
    def total(self) -> float:
        return float(sum(self.parts.values()))

    def as_dict(self) -> dict:
        return {"total_gb": self.total / GB,
                "parts_gb": {k: v / GB for k, v in self.parts.items()},
                "details": dict(self.details),
                "seconds_per_evaluation_cpu": self.seconds_per_evaluation}


def budget_gb(setting: float | None = None) -> tuple[float, str]:
    """The memory budget (GB) and where it came from.

    **Arguments:**

    - `setting`: ``[simulation] memory_budget_gb`` (None: not given).

    **Raises:** :class:`SceneError` for an environment variable that is not a number > 0.
    """
    if setting is not None:
        return float(setting), "[simulation] memory_budget_gb"
    text = os.environ.get(ENV_BUDGET)
    if text:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and value > 0):
            raise SceneError(f"{ENV_BUDGET} must be a number of gigabytes > 0, got {text!r}")
        return value, ENV_BUDGET
    return DEFAULT_BUDGET_GB, "the default"


def generator_size(generator: str, params: Mapping) -> tuple[int, int] | None:
    """``(nodes, elements)`` a generator's parameters will make, where they tell (``cells``
    of any generator; ``resolution`` of the built-in trunk and starfish), else None."""
    cells = params.get("cells")
    if isinstance(cells, list | tuple) and len(cells) == 3 and \
            all(isinstance(c, int | float) and not isinstance(c, bool) and c >= 1 for c in cells):
        nx, ny, nz = (int(c) for c in cells)
        return (nx + 1) * (ny + 1) * (nz + 1), 6 * nx * ny * nz
    r = params.get("resolution", 1.0 if generator in GENERATOR_ELEMENTS_AT_1 else None)
    if generator in GENERATOR_ELEMENTS_AT_1 and isinstance(r, int | float) and r > 0:
        elements = GENERATOR_ELEMENTS_AT_1[generator] * max(float(r), 1.0) ** 3
        return int(elements / 4) + 1, int(elements)
    return None


def estimate(*, nodes: int, elements: int, steps: int, frames: int,
             rigs: list[tuple[int, int]], keyframes: int = 1, cables: int = 1,
             via_points: list[int] | None = None, iterations: int = 1,
             batch: int = 1) -> SizeEstimate:
    """Bytes of each part of a run.

    **Arguments:**

    - `nodes`, `elements`: the robot mesh's size.
    - `steps`, `frames`: the rollout's steps and returned frames.
    - `rigs`: ``[(views, resolution)]`` of every camera rig.
    - `keyframes`, `cables`: the pull ratios' shape.
    - `via_points`: via points per cable.
    - `iterations`: optimizer iterations (the log keeps p and dl/dp of each).
    - `batch`: members evaluated together (``[optimizer] starts``, or a batch given to
      :meth:`cablegrad.Pipeline.evaluate_batch`): every member has its own rollout, tape and
      images, so the rendering, simulation and keyframe parts scale with it.

    **Returns:** a :class:`SizeEstimate`.
    """
    out = SizeEstimate()
    batch = max(1, int(batch))
    members = f" x {batch} batch members" if batch > 1 else ""
    fewer = "; or use fewer [optimizer] starts (--starts) / a smaller batch" if batch > 1 else ""
    pixels = sum(v * r * r for v, r in rigs)
    if rigs:
        out.parts["render"] = batch * pixels * (frames * BYTES_PER_PIXEL_FRAME + 8)
        views = " + ".join(f"{v} views x {r}^2 px" for v, r in rigs)
        out.details["render"] = f"{views} x {frames} frame(s){members}"
        out.advice["render"] = "lower [render] resolution (or [objects.camera] resolution) or " \
                               "the number of frames" + fewer
    # Checkpointed rollout: boundary states plus one segment's tape, at the best segment length
    # (2 sqrt(steps 6 N 160 M) values), plus the frames and their cotangents.
    sim_values = 2 * math.sqrt(steps * 6 * nodes * TAPE_VALUES_PER_ELEMENT_STEP * elements) \
        + 3 * frames * nodes * 3
    out.parts["simulation"] = 8 * sim_values * batch
    out.details["simulation"] = (f"{nodes} nodes, {elements} tetrahedra, {steps} steps, "
                                 f"{frames} frame(s){members}")
    out.advice["simulation"] = "coarsen the mesh (a generator's cells or resolution), or lower " \
                               "duration / raise dt" + fewer
    vias = list(via_points or [])
    if vias:
        # Per cable the dense W (H x local nodes) and the Gram matrix W W^T (H x H), float64.
        out.parts["cables"] = 8 * sum(h * h + 4 * h * h for h in vias)
        out.details["cables"] = (f"{sum(vias)} via points, {max(vias)} in the largest cable "
                                 f"(a dense {max(vias)}^2 matrix)")
        out.advice["cables"] = "use fewer via points per cable (a few per block suffice)"
    if keyframes > 1:
        # p, dl/dp and Adam's two moments, in memory and once per iteration in log.jsonl.
        out.parts["keyframes"] = 8 * keyframes * cables * (4 + 2 * iterations) * batch
        out.details["keyframes"] = f"{keyframes} keyframes x {cables} cable(s) x {iterations} " \
                                   f"iteration(s){members}"
        out.advice["keyframes"] = "use fewer [optimizer] keyframes" + fewer
    out.seconds_per_evaluation = 2 * steps * elements * batch / CPU_ELEMENT_STEPS_PER_SECOND
    return out


def check_budget(est: SizeEstimate, setting: float | None, where: str) -> None:
    """Refuse an estimate above the memory budget, naming the largest part and its numbers.

    **Raises:** :class:`SceneError` such as ``"render: 6 views x 4096^2 px x 400 frame(s)
    needs ~322 GB; the budget is 16 GB (the default; raise it with [simulation]
    memory_budget_gb or CABLEGRAD_MEMORY_BUDGET_GB); lower [render] resolution ..."``.
    """
    budget, source = budget_gb(setting)
    if est.total <= budget * GB:
        return
    part = max(est.parts, key=est.parts.get)
    others = "".join(f", {k} ~{v / GB:.3g} GB" for k, v in est.parts.items() if k != part)
    raise SceneError(
        f"{where}: {part}: {est.details[part]} needs ~{est.parts[part] / GB:.3g} GB (in all "
        f"~{est.total / GB:.3g} GB{others}); the budget is {budget:g} GB ({source}; set "
        f"[simulation] memory_budget_gb or {ENV_BUDGET} to raise it); {est.advice[part]}")


def scene_estimate(scene, batch: int | None = None) -> SizeEstimate:
    """The :func:`estimate` of a built :class:`cablegrad.Scene` for `batch` members evaluated
    together (default: the scene's ``[optimizer] starts``)."""
    sim = scene.simulation
    rigs = [(6, o.rig.resolution) for o in scene.objects if o.rig.enabled]
    return estimate(nodes=scene.robot.num_nodes, elements=scene.robot.num_tets,
                    steps=sim.num_steps, frames=len(sim.frame_times), rigs=rigs,
                    keyframes=scene.optimizer.keyframes, cables=scene.num_cables,
                    via_points=[len(c.via_points) for c in scene.cables],
                    iterations=scene.optimizer.iterations,
                    batch=scene.optimizer.starts if batch is None else batch)


def check_batch(scene, members: int) -> None:
    """Refuse a batch of `members` members of `scene` (each with its own rollout, checkpoints
    and images) whose estimate is above the scene's memory budget: ``Pipeline.forward_batch``,
    ``optimize`` (before the run folder) and ``run --estimate`` call it.

    **Raises:** :class:`cablegrad.InputError` (the batch is the caller's input) with
    :func:`check_budget`'s message.
    """
    try:
        check_budget(scene_estimate(scene, batch=members), scene.simulation.memory_budget_gb,
                     f"a batch of {members} members")
    except SceneError as e:
        raise InputError(str(e)) from None
