"""A brute-force depth renderer for cablegrad: every pixel's ray against every triangle."""

from __future__ import annotations

from dataclasses import dataclass

import cablegrad as cg
from cablegrad.frameworks import to_framework
from cablegrad.settings import option


@dataclass(frozen=True)
class BruteForceOptions:
    dtype: str = option("float32", kind="str", choices=("float32", "float64"),
                        doc="floating-point type of the depth and its gradient")


class BruteForceRenderer(cg.Renderer):
    """Depth of the nearest ray-triangle hit per pixel (Moller-Trumbore), in PyTorch; the
    vertex gradient comes from torch.autograd. Memory grows like pixels x triangles."""

    framework = "torch"
    extra = "torch"
    devices = ("cpu", "cuda")
    Options = BruteForceOptions

    def forward(self, vertices, faces, cameras):
        import torch

        if not isinstance(cameras, cg.Cameras):
            raise cg.InputError(f"cameras must be a cablegrad.Cameras, not "
                                f"{type(cameras).__name__}")
        dtype = getattr(torch, self.options.dtype)
        v = to_framework(vertices, "torch", self.device).detach().to(dtype).requires_grad_()
        f = to_framework(faces, "torch", self.device).long()
        if v.ndim != 3 or v.shape[2] != 3:
            raise cg.InputError(f"vertices must be (B, Nv, 3), got {tuple(v.shape)}")
        if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= v.shape[1]:
            raise cg.InputError(f"faces must be (F, 3) indices of the {v.shape[1]} vertices")

        def tensor(a):
            return torch.as_tensor(a, dtype=dtype, device=self.device)

        rays = tensor(cameras.pixel_rays()).reshape(1, 1, -1, 1, 3)  # z = 1: t is depth
        with torch.enable_grad():
            # View space (B, V, Nv, 3): camera at the origin, z the depth axis.
            view = torch.einsum("vij,bvnj->bvni", tensor(cameras.rotations),
                                v[:, None] - tensor(cameras.centers)[None, :, None])
            tri = view[:, :, f][:, :, None]  # (B, V, 1, F, 3 corners, 3)
            a = tri[..., 0, :]
            e1, e2 = tri[..., 1, :] - a, tri[..., 2, :] - a
            p = torch.linalg.cross(rays, e2)
            det = (e1 * p).sum(-1)
            ok = det.abs() > 1e-30
            inv = 1 / torch.where(ok, det, torch.ones_like(det))  # no inf on the tape
            q = torch.linalg.cross(-a, e1)
            u, w = (-a * p).sum(-1) * inv, (rays * q).sum(-1) * inv
            t = (e2 * q).sum(-1) * inv
            hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= cameras.near) \
                & (t <= cameras.far)
            nearest = torch.where(hit, t, torch.inf).min(-1).values  # (B, V, R)
            mask = hit.any(-1)
            shape = (*mask.shape[:2], cameras.resolution, cameras.resolution)
            depth = torch.where(mask, nearest, 0.0).reshape(shape)
        # The residuals: this evaluation's vertices and tape, nothing kept on self.
        return (depth.detach(), mask.reshape(shape)), (v, depth)

    def vjp(self, residuals, d_depth):
        import torch

        v, depth = residuals
        g = to_framework(d_depth, "torch", self.device).to(depth.dtype)
        (grad,) = torch.autograd.grad(depth, v, g, retain_graph=True)
        return grad


@cg.hookimpl
def cablegrad_renderers():
    return {"bruteforce": BruteForceRenderer}
