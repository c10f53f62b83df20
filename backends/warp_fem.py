"""The Warp FEM simulator, registered as ``"warp"``.

This module imports no framework: Warp is imported when a :class:`WarpSimulator` is built (the
kernels live in ``_warp_fem_kernels``, the engine in ``_warp_fem_impl``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cablegrad.errors import InputError, MissingFrameworkError
from cablegrad.plugin.interfaces import Simulator
from cablegrad.plugin.options import (
    checkpoint_every_option,
    dtype_option,
    graphs_option,
    max_speed_option,
)


@dataclass(frozen=True)
class WarpOptions:
    """The options of the ``warp`` simulator."""

    dtype: str = dtype_option("floating-point type of the rollout")
    checkpoint_every: int | None = checkpoint_every_option(
        doc="steps per checkpoint segment (none: about the square root of the number of steps)")
    max_speed: float = max_speed_option()
    graphs: bool = graphs_option("capture every segment as a graph (a CUDA graph on CUDA)")


class WarpSimulator(Simulator):
    """Tetrahedral FEM of the scene's robot in NVIDIA Warp, differentiable through ``wp.Tape``.

    Physics as ``docs/physics.md`` states it: rest-stable Neo-Hookean elasticity with damping,
    lumped mass, fixed nodes, gravity, semi-implicit Euler, cables (either force map), penalty
    contact with static objects (analytic SDFs for primitives, a sampled SDF grid for meshes),
    constant or keyframed pull ratios.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` (default) or ``"float64"``.
    - `checkpoint_every`: steps per checkpoint segment (default about sqrt(steps)). Only the
      state at segment boundaries is kept; :meth:`vjp` recomputes each segment, so memory is
      (steps / checkpoint_every) boundary states plus one segment.
    - `max_speed`: the stability guard's speed limit in m/s (default 50).
    - `graphs`: capture every segment as a graph (CUDA graph on CUDA; default True).

    **Raises:** :class:`cablegrad.SceneError` if the scene's dt exceeds ``scene.stable_dt()``;
    :class:`cablegrad.SimulationError` from :meth:`forward` when the rollout becomes unstable.

    :meth:`forward` returns a ``(T, N, 3)`` ``warp.array`` on the simulator's device and the
    residuals (a copy of the segment boundary states and the pull ratios: the rollout's scratch
    buffers, graphs and tapes are shared by every evaluation); :meth:`vjp` accepts numpy, warp
    or any DLPack array and returns a ``warp.array`` shaped like that forward's `p`.

    Batches are native (``batched = True``): :meth:`forward_batch` advances all B members in
    one launch per kernel and step, member b equal to ``forward(P[b])`` (bit for bit on CPU).
    Each batch size gets its own buffers, graphs and tapes on first use (kept for later
    batches of that size).
    """

    framework = "warp"
    extra = "warp"
    devices = ("cpu", "cuda")
    Options = WarpOptions
    batched = True

    def __init__(self, scene, *, device: str = "cpu", **options: Any):
        super().__init__(scene, device=device, **options)
        try:
            from cablegrad.frameworks._warp import quiet_warp

            quiet_warp()
        except ImportError as exc:
            raise MissingFrameworkError(
                "the warp simulator needs NVIDIA Warp; install it with "
                "`pip install 'cablegrad[warp]'`") from exc
        from cablegrad.backends import _warp_fem_impl

        _warp_fem_impl.check_stable_dt(scene)
        if self.device.startswith("cuda"):
            import warp as wp

            wp.init()
            if not wp.is_cuda_available() or int(self.device.split(":")[1]) >= \
                    wp.get_cuda_device_count():
                raise InputError(f"device {self.device!r} is not available here (CUDA devices: "
                                 f"{wp.get_cuda_device_count()}); pass device='cpu'")
        opts = self.options
        self._engine = _warp_fem_impl.WarpEngine(scene, self.device, opts.dtype,
                                                 opts.checkpoint_every, opts.max_speed,
                                                 opts.graphs)

    @property
    def checkpoint_every(self) -> int:
        """Steps per checkpoint segment (the option, or the default it resolved to)."""
        return self._engine.S

    def forward(self, p: Any) -> tuple[Any, Any]:
        """Simulate with pull ratios `p` ``(C,)`` or ``(K, C)``.

        **Returns:** ``(X, residuals)``: ``X`` ``(T, N, 3)`` node positions at the scene's frame
        times (``warp.array`` of this simulator's dtype and device); `residuals` for
        :meth:`vjp`.
        """
        return self._engine.forward(self.check_pull_ratios(p))

    def vjp(self, residuals: Any, dX: Any) -> Any:
        """``dl/dp`` for the cotangent ``dX = dl/dX`` ``(T, N, 3)`` of the forward that returned
        `residuals`.

        **Returns:** a ``warp.array`` with the shape of that forward's `p`.
        """
        return self._engine.vjp(residuals, dX)

    def forward_batch(self, P: Any) -> tuple[Any, Any]:
        """Simulate B members at once with pull ratios `P` ``(B, C)`` or ``(B, K, C)``.

        **Returns:** ``(X, residuals)``: ``X`` ``(B, T, N, 3)`` node positions at the scene's
        frame times (``warp.array`` of this simulator's dtype and device), member b that of
        ``forward(P[b])``; `residuals` for :meth:`vjp_batch`.

        **Raises:** :class:`cablegrad.InputError` naming the first bad member;
        :class:`cablegrad.SimulationError` naming the member(s) whose rollout became unstable.
        """
        return self._engine.forward_batch(self.check_pull_ratios_batch(P))

    def vjp_batch(self, residuals: Any, dX: Any) -> Any:
        """``dl/dP`` for the cotangent ``dX = dl/dX`` ``(B, T, N, 3)`` of the
        :meth:`forward_batch` that returned `residuals`.

        **Returns:** a ``warp.array`` with the shape of that forward's `P`, member b equal to
        ``vjp`` of member b.
        """
        return self._engine.vjp_batch(residuals, dX)

    def node_forces(self, x, v, p, *, step: int = 0,
                    terms=("elastic", "cables", "contact")) -> np.ndarray:
        """Diagnostics: the force ``(N, 3)`` the rollout's kernel applies at positions `x` and
        velocities `v` ``(N, 3)`` at step `step`, from the chosen `terms` (any of
        ``"elastic"``, ``"cables"``, ``"contact"``); fixed nodes are included."""
        unknown = set(terms) - {"elastic", "cables", "contact"}
        if unknown:
            raise InputError(f"unknown force terms {sorted(unknown)}; use elastic, cables, "
                             f"contact")
        shape = (self.scene.robot.num_nodes, 3)
        for name, a in (("x", x), ("v", v)):
            if np.shape(a) != shape:
                raise InputError(f"{name} has shape {np.shape(a)}; expected {shape}")
        return self._engine.node_forces(x, v, self.check_pull_ratios(p), step, tuple(terms))
