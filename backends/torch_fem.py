"""The PyTorch FEM simulator (``torch``): the physics of docs/physics.md as vectorised PyTorch.

This module imports no framework; PyTorch is imported when :class:`TorchSimulator` is constructed
(the framework code lives in :mod:`cablegrad.backends._torch_fem_impl`).
"""

from __future__ import annotations

from typing import Any

from cablegrad.errors import InputError, MissingFrameworkError
from cablegrad.plugin.interfaces import Simulator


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
    - `dtype`: ``"float32"`` (default) or ``"float64"`` (a ``torch.dtype`` works too).
    - `checkpoint_steps`: steps per checkpointed segment (default: about the square root of the
      number of steps, which minimises memory). ``checkpoint_steps >= steps`` keeps one tape for
      the whole rollout.
    - `max_speed`: the stability guard's speed limit (m/s, default 50).
    - `compile`: compile the element computation (gather, stress, scatter) and its autograd
      backward with ``torch.compile`` (default False; needs a C++ compiler on CPU and takes
      about half a minute once per simulator).

    The forward pass returns a ``torch.Tensor`` ``(T, N, 3)``. When `p` is a ``torch.Tensor``
    that requires grad, the result stays on PyTorch's autograd tape, so the rollout composes with
    other PyTorch code directly.
    """

    framework = "torch"
    extra = "torch"
    devices = ("cpu", "cuda")

    def __init__(self, scene, *, device: str = "cpu", **options: Any):
        super().__init__(scene, device=device, **options)
        try:
            from cablegrad.backends import _torch_fem_impl
        except ImportError as exc:  # torch missing, or broken
            raise MissingFrameworkError(
                f"the torch simulator needs PyTorch ({exc}); install it with "
                f"`pip install 'cablegrad[torch]'`") from exc
        known = {"dtype", "checkpoint_steps", "max_speed", "compile"}
        unknown = sorted(set(options) - known)
        if unknown:
            raise InputError(f"unknown option(s) {unknown} for the torch simulator; it accepts "
                             f"{sorted(known)}")
        self.model = _torch_fem_impl.TorchFEM(scene, self.device, **options)
        self._last = None

    @property
    def dtype(self):
        """The ``torch.dtype`` of the rollout."""
        return self.model.dtype

    def forward(self, p: Any) -> Any:
        """Simulate with pull ratios `p` ``(C,)`` or ``(K, C)``.

        **Returns:** node positions ``(T, N, 3)`` at the scene's frame times, a ``torch.Tensor``
        on this simulator's device.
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
        self._last = (p_leaf, X, p_checked.shape)
        return X if attached else X.detach()

    def vjp(self, dX: Any) -> Any:
        """``dl/dp`` for ``dl/dX`` = `dX` ``(T, N, 3)`` (numpy, torch or any DLPack array) after
        the last :meth:`forward`.

        **Returns:** a ``torch.Tensor`` shaped like that forward's `p`.
        """
        import torch

        from cablegrad.frameworks import to_framework

        if self._last is None:
            raise InputError("vjp was called before forward; call forward(p) first")
        p_leaf, X, p_shape = self._last
        try:
            g = to_framework(dX, "torch", self.device)
        except TypeError as exc:
            raise InputError(f"dX must be an array (numpy, torch or DLPack), got "
                             f"{type(dX).__name__}") from exc
        if tuple(g.shape) != tuple(X.shape):
            raise InputError(f"dX has shape {tuple(g.shape)}; expected {tuple(X.shape)} "
                             f"(frames, nodes, 3), the shape forward returned")
        g = g.to(dtype=X.dtype)
        (dp,) = torch.autograd.grad(X, p_leaf, g, retain_graph=True)
        return dp.reshape(p_shape)
