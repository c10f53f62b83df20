"""The fused PyTorch path of :class:`cablegrad.Pipeline`: simulator and renderer as
``torch.autograd.Function`` nodes calling their own VJPs, so that gather, scatter and the
objective are differentiated by PyTorch's autograd in one graph (imported only when used).

Each node keeps its stage's residuals on its autograd context, so the graph, not the stage,
holds what the backward needs."""

from __future__ import annotations

import torch


class _Simulate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, p, simulator):
        ctx.simulator = simulator
        ctx.p_dtype = p.dtype
        # Backends may build their own autograd graphs inside forward/vjp.
        with torch.enable_grad():
            X, ctx.residuals = simulator.forward(p.detach().cpu().numpy())
        return X.detach()

    @staticmethod
    def backward(ctx, dX):
        with torch.enable_grad():
            dp = ctx.simulator.vjp(ctx.residuals, dX.contiguous())
        dp = torch.as_tensor(dp) if not isinstance(dp, torch.Tensor) else dp
        return dp.detach().to(dtype=ctx.p_dtype, device="cpu"), None


class _Render(torch.autograd.Function):
    @staticmethod
    def forward(ctx, vertices, renderer, faces, cameras):
        ctx.renderer = renderer
        with torch.enable_grad():
            (depth, mask), ctx.residuals = renderer.forward(vertices.detach(), faces, cameras)
        # A boolean mask has no gradient; a fractional (smooth) coverage has one.
        ctx.smooth = mask.is_floating_point()
        if not ctx.smooth:
            ctx.mark_non_differentiable(mask)
        return depth.detach(), mask.detach()

    @staticmethod
    def backward(ctx, d_depth, d_mask):
        with torch.enable_grad():
            if ctx.smooth:
                d_mask = torch.zeros_like(d_depth) if d_mask is None else d_mask
                dv = ctx.renderer.vjp(ctx.residuals, d_depth.contiguous(), d_mask.contiguous())
            else:
                dv = ctx.renderer.vjp(ctx.residuals, d_depth.contiguous())
        return dv.detach(), None, None, None


def simulate_fn(simulator, p):
    """``X = simulator.forward(p)[0]`` as a differentiable PyTorch operation."""
    return _Simulate.apply(p, simulator)


def render_fn(renderer, vertices, faces, cameras):
    """``(depth, mask) = renderer.forward(vertices, faces, cameras)[0]``, differentiable in the
    vertices."""
    return _Render.apply(vertices, renderer, faces, cameras)
