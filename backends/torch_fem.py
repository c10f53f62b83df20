"""The PyTorch FEM simulator (``torch``): the physics of docs/physics.md as vectorised PyTorch.

This module imports no framework; PyTorch is imported when :class:`TorchSimulator` is constructed
(the framework code lives in :mod:`cablegrad.backends._torch_fem_impl`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

from cablegrad.errors import InputError, MissingFrameworkError
from cablegrad.plugin.interfaces import Simulator
from cablegrad.plugin.options import (
    checkpoint_every_option,
    dtype_option,
    max_speed_option,
)
from cablegrad.settings import option


@dataclass(frozen=True)
class TorchOptions:
    """The options of the ``torch`` simulator."""

    dtype: str = dtype_option("floating-point type of the rollout")
    checkpoint_every: int | None = checkpoint_every_option(
        doc="steps per checkpoint segment (none: the length that minimises memory)")
    max_speed: float = max_speed_option()
    compile: bool = option(False, kind="bool",
                           doc="compile the whole time step (forward and backward) with "
                               "torch.compile; on CPU, batches pay only with it")


class TorchResiduals(NamedTuple):
    """What :meth:`TorchSimulator.vjp` needs of one forward pass.

    **Fields:**

    - `p`: the pull-ratio tensor the rollout was differentiated with respect to.
    - `X`: ``(T, N, 3)`` the rollout's output, attached to its autograd graph (which holds the
      segment boundary states).
    - `p_shape`: the shape of the pull ratios given to forward.
    """

    p: Any
    X: Any
    p_shape: tuple


class TorchBatchResiduals(NamedTuple):
    """What :meth:`TorchSimulator.vjp_batch` needs of one batched forward pass.

    **Fields:**

    - `P`: the batch's pull-ratio tensor ``(B, C)`` or ``(B, K, C)``.
    - `X`: ``(B, T, N, 3)`` the batch's rollout, attached to its autograd graph.
    - `p_shape`: the shape of the pull ratios given to forward_batch.
    """

    P: Any
    X: Any
    p_shape: tuple


class TorchSimulator(Simulator):
    """A differentiable tetrahedral FEM rollout in PyTorch, on CPU or CUDA.

    Rest-stable Neo-Hookean elasticity with Kelvin-Voigt damping, lumped mass, fixed nodes,
    gravity, cables and penalty contact, integrated with semi-implicit Euler exactly as
    docs/physics.md states. Gradients come from PyTorch's autograd over checkpointed segments:
    the forward pass keeps only the states at segment boundaries, and the backward pass
    recomputes one segment at a time, so memory grows with the segment length, not with the
    number of steps.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` (default) or ``"float64"`` (the names only, not ``torch.dtype``
      objects: options are plain values, as a scene file writes them).
    - `checkpoint_every`: steps per checkpointed segment (default: about the square root of the
      number of steps, which minimises memory). ``checkpoint_every >= steps`` makes the whole
      rollout one segment, recomputed once under one tape by the backward pass.
    - `max_speed`: the stability guard's speed limit (m/s, default 50).
    - `compile`: compile each step (elements, cables, contact, the update) into one graph with
      ``torch.compile``, and its adjoint into another (default False; needs a C++ compiler on
      CPU, and compiles once per simulator and batch size, forward and backward apart, each
      taking tens of seconds). It pays most for batches on the CPU, where the eager batch is
      bound by memory traffic (see benchmarks/bench_torch_sim.py).

    :meth:`forward` returns a ``torch.Tensor`` ``(T, N, 3)`` and residuals holding the rollout's
    autograd graph (so :meth:`vjp` may be called any number of times, in any order with other
    forwards). When `p` is a ``torch.Tensor`` that requires grad, the result stays on PyTorch's
    autograd tape, so the rollout composes with other PyTorch code directly.

    :meth:`forward_batch` advances B rollouts together: the state holds every member (``(3, B,
    N)``), and each step is the same tensor operations as one rollout's, on B times the
    elements (member b's element indices offset by ``b N``), so member b equals ``forward(P[b])``
    to rounding.
    """

    framework = "torch"
    extra = "torch"
    devices = ("cpu", "cuda")
    Options = TorchOptions
    batched = True

    def __init__(self, scene, *, device: str = "cpu", **options: Any):
        super().__init__(scene, device=device, **options)
        try:
            from cablegrad.backends import _torch_fem_impl
        except ImportError as exc:  # torch missing, or broken
            raise MissingFrameworkError(
                f"the torch simulator needs PyTorch ({exc}); install it with "
                f"`pip install 'cablegrad[torch]'`") from exc
        opts = self.options
        self.model = _torch_fem_impl.TorchFEM(scene, self.device, dtype=opts.dtype,
                                              checkpoint_every=opts.checkpoint_every,
                                              max_speed=opts.max_speed, compile=opts.compile)

    @property
    def dtype(self):
        """The ``torch.dtype`` of the rollout."""
        return self.model.dtype

    def forward(self, p: Any) -> tuple[Any, TorchResiduals]:
        """Simulate with pull ratios `p` ``(C,)`` or ``(K, C)``.

        **Returns:** ``(X, residuals)``: node positions ``(T, N, 3)`` at the scene's frame
        times, a ``torch.Tensor`` on this simulator's device (attached to the caller's graph
        when `p` is a tensor requiring grad, detached otherwise); `residuals` for :meth:`vjp`.
        """
        import torch

        p_checked = self.check_pull_ratios(p)
        if isinstance(p, torch.Tensor) and p.requires_grad:
            p_leaf = p
            attached = True
        else:
            p_leaf = torch.tensor(p_checked, dtype=self.model.dtype, device=self.model.device)
            p_leaf.requires_grad_(True)
            attached = False
        X = self.model.rollout(p_leaf)
        residuals = TorchResiduals(p_leaf, X, tuple(p_checked.shape))
        return (X if attached else X.detach()), residuals

    def forward_batch(self, P: Any) -> tuple[Any, TorchBatchResiduals]:
        """Simulate B rollouts together, pull ratios `P` ``(B, C)`` or ``(B, K, C)``.

        **Returns:** ``(X, residuals)``: node positions ``(B, T, N, 3)`` (member b equal to
        ``forward(P[b])[0]`` to rounding), a ``torch.Tensor`` on this simulator's device,
        attached to the caller's graph when `P` is a tensor requiring grad; `residuals` for
        :meth:`vjp_batch`.
        """
        import torch

        P_checked = self.check_pull_ratios_batch(P)
        if isinstance(P, torch.Tensor) and P.requires_grad:
            P_leaf = P
            attached = True
        else:
            P_leaf = torch.tensor(P_checked, dtype=self.model.dtype, device=self.model.device)
            P_leaf.requires_grad_(True)
            attached = False
        X = self.model.rollout_batch(P_leaf)
        residuals = TorchBatchResiduals(P_leaf, X, tuple(P_checked.shape))
        return (X if attached else X.detach()), residuals

    def vjp_batch(self, residuals: TorchBatchResiduals, dX: Any) -> Any:
        """``dl/dP`` for ``dl/dX`` = `dX` ``(B, T, N, 3)`` (numpy, torch or any DLPack array) of
        the forward_batch that returned `residuals`, the loss a sum of per-member losses.

        **Returns:** a ``torch.Tensor`` shaped like that forward's `P` (member b equal to
        :meth:`vjp` of member b to rounding).
        """
        if not isinstance(residuals, TorchBatchResiduals):
            raise InputError(f"residuals must be what forward_batch(P) returned beside X, got "
                             f"{type(residuals).__name__}")
        return self._grad(residuals.P, residuals.X, residuals.p_shape, dX,
                          "(members, frames, nodes, 3)")

    def vjp(self, residuals: TorchResiduals, dX: Any) -> Any:
        """``dl/dp`` for ``dl/dX`` = `dX` ``(T, N, 3)`` (numpy, torch or any DLPack array) of the
        forward that returned `residuals`.

        **Returns:** a ``torch.Tensor`` shaped like that forward's `p`.
        """
        if not isinstance(residuals, TorchResiduals):
            raise InputError(f"residuals must be what forward(p) returned beside X, got "
                             f"{type(residuals).__name__}")
        return self._grad(residuals.p, residuals.X, residuals.p_shape, dX,
                          "(frames, nodes, 3)")

    def _grad(self, p_leaf, X, p_shape: tuple, dX: Any, layout: str):
        """``dX``-weighted gradient of the rollout `X` with respect to `p_leaf`, shaped
        `p_shape`; `layout` names X's axes for the error message."""
        import torch

        from cablegrad.frameworks import to_framework

        try:
            g = to_framework(dX, "torch", self.device)
        except TypeError as exc:
            raise InputError(f"dX must be an array (numpy, torch or DLPack), got "
                             f"{type(dX).__name__}") from exc
        if tuple(g.shape) != tuple(X.shape):
            raise InputError(f"dX has shape {tuple(g.shape)}; expected {tuple(X.shape)} "
                             f"{layout}, the shape the forward returned")
        g = g.to(dtype=X.dtype)
        # retain_graph: the residuals serve any number of VJPs.
        (dp,) = torch.autograd.grad(X, p_leaf, g, retain_graph=True)
        return dp.reshape(p_shape)
