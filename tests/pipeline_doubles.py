"""Test doubles for the pipeline tests: a simulator whose X is linear in p with an exact VJP and a
brute-force ray-casting depth renderer with an analytic VJP, each in numpy and wrapped for PyTorch
and JAX. They check the chain rule and the cross-framework plumbing exactly; they never stand in
for the real backends, which the same tests use wherever they are registered.

Register them with ``register_doubles()`` (returns the plugin name to unregister).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.settings import option


def bending_modes(scene) -> np.ndarray:
    """``(C, T, N, 3)``: each cable's displacement per unit pull ratio at each frame.

    A smooth bend of the hanging beam towards the cable's side, growing with time and with the
    square of the distance from the clamp, plus a small lift; fixed nodes do not move.
    """
    x0 = scene.robot.nodes
    top = x0[:, 1].max()
    length = top - x0[:, 1].min()
    s = (top - x0[:, 1]) / length
    frac = scene.simulation.frame_times / scene.simulation.duration
    modes = []
    for cable in scene.cables:
        side = np.sign(cable.via_points[:, 0].mean()) or 1.0
        d = np.zeros_like(x0)
        d[:, 0] = side * 0.02 * s**2
        d[:, 1] = 0.004 * s**3
        d[:, 2] = 0.001 * s * np.sin(7 * x0[:, 0] / length)
        d[scene.fixed_mask] = 0
        modes.append(frac[:, None, None] * d[None])
    return np.stack(modes)


@dataclass(frozen=True)
class LinearOptions:
    delay: float = option(0.0, kind="nonneg", doc="seconds each forward sleeps (to kill a "
                          "subprocess mid-run)")
    nan_above: float | None = option(None, kind="number", optional=True,
                                     doc="forward returns NaN when any p exceeds this (a "
                                     "blow-up stand-in)")
    fail_above: float | None = option(None, kind="number", optional=True,
                                      doc="forward raises SimulationError when any p exceeds "
                                      "this (a stand-in for a pose with no equilibrium)")


class LinearSimulator(cg.Simulator):
    """X(p) = X0 + sum_c p_c B_c (keyframes interpolated at each frame time); exact VJP."""

    framework = "numpy"
    Options = LinearOptions
    delay = 0.0          # class-wide default delay (a subprocess test sets it)

    def __init__(self, scene, *, device="cpu", **options):
        super().__init__(scene, device=device, **options)
        self.delay = self.options.delay or type(self).delay
        self.nan_above = np.inf if self.options.nan_above is None else self.options.nan_above
        self.modes = bending_modes(scene).astype(np.float32)
        self.x0 = scene.robot.nodes.astype(np.float32)

    def _weights(self, p):
        """``(T, C)`` effective pull ratio per frame."""
        if p.ndim == 1:
            return np.broadcast_to(p, (len(self.frame_times), p.size))
        key_t = np.linspace(0, self.scene.simulation.duration, p.shape[0])
        return np.stack([np.interp(self.frame_times, key_t, p[:, c])
                         for c in range(p.shape[1])], 1)

    def forward(self, p):
        p = self.check_pull_ratios(p)
        if self.delay:
            time.sleep(self.delay)
        w = self._weights(p).astype(np.float32)
        X = self.x0[None] + np.einsum("tc,ctnk->tnk", w, self.modes)
        if np.any(p > self.nan_above):
            X = X * np.nan
        if self.options.fail_above is not None and np.any(p > self.options.fail_above):
            raise cg.SimulationError(f"no equilibrium (test double: a pull ratio above "
                                     f"{self.options.fail_above:g}; p = {p.tolist()})")
        return X, p.shape

    def vjp(self, residuals, dX):
        p_shape = residuals
        dX = to_numpy(dX).astype(np.float64)
        per_frame = np.einsum("tnk,ctnk->tc", dX, self.modes.astype(np.float64))  # dl/dw (T, C)
        if len(p_shape) == 1:
            return per_frame.sum(0)
        K = p_shape[0]
        key_t = np.linspace(0, self.scene.simulation.duration, K)
        eye = np.eye(K)
        # w_t = sum_k interp_k(t) p_k: the interpolation weights are the interp of the identity.
        basis = np.stack([np.interp(self.frame_times, key_t, eye[k]) for k in range(K)], 1)
        return basis.T @ per_frame


class TorchLinearSimulator(LinearSimulator):
    """The linear simulator with PyTorch arrays in and out."""

    framework = "torch"

    def __init__(self, scene, *, device="cpu", **options):
        import torch

        super().__init__(scene, device=device, **options)
        self._torch = torch

    def forward(self, p):
        X, res = super().forward(to_numpy(p))
        return self._torch.from_numpy(X), res

    def vjp(self, residuals, dX):
        assert isinstance(dX, self._torch.Tensor), "the pipeline must hand torch arrays"
        return self._torch.from_numpy(super().vjp(residuals, dX))


def raycast_depth(vertices, faces, cameras):
    """Brute-force depth of every pixel against every triangle (numpy, small meshes only).

    **Returns:** ``depth (B, V, H, W)``, ``mask``, ``winner`` (triangle index, -1 where none) and
    ``bary`` ``(B, V, H, W, 3)``.
    """
    vertices = np.asarray(vertices, np.float64)
    B = vertices.shape[0]
    n_views, res = cameras.num_views, cameras.resolution
    rays_all = cameras.pixel_rays().reshape(-1, 3)                      # (P, 3) view space
    depth = np.zeros((B, n_views, res * res))
    winner = -np.ones((B, n_views, res * res), np.int64)
    bary = np.zeros((B, n_views, res * res, 3))
    chunk = max(1, 1_000_000 // max(len(faces), 1))                       # bounded memory
    for b in range(B):
        view_pts = cameras.world_to_view(vertices[b])                   # (V, Nv, 3)
        for v in range(n_views):
            tri = view_pts[v][faces]                                    # (F, 3, 3)
            a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            for start in range(0, len(rays_all), chunk):
                rays = rays_all[start:start + chunk]
                sl = slice(start, start + len(rays))
                # Moller-Trumbore for all rays x triangles (origin at the camera).
                pvec = np.cross(rays[:, None], e2[None])                 # (P, F, 3)
                det = np.einsum("fk,pfk->pf", e1, pvec)
                ok = np.abs(det) > 1e-18
                inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
                u = np.einsum("fk,pfk->pf", -a, pvec) * inv
                qvec = np.cross(-a, e1)                                  # (F, 3): origin 0
                w = (rays @ qvec.T) * inv
                z = (e2 * qvec).sum(1)[None] * inv                       # ray param = view z
                hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (z > cameras.near) & \
                    (z < cameras.far)
                zz = np.where(hit, z, np.inf)
                best = np.argmin(zz, axis=1)
                pix = np.arange(len(rays))
                covered = np.isfinite(zz[pix, best])
                depth[b, v, sl] = np.where(covered, zz[pix, best], 0)
                winner[b, v, sl] = np.where(covered, best, -1)
                bu, bw = u[pix, best], w[pix, best]
                bary[b, v, sl] = np.stack([1 - bu - bw, bu, bw], 1) * covered[:, None]
    shape = (B, n_views, res, res)
    return (depth.reshape(shape), winner.reshape(shape) >= 0, winner.reshape(shape),
            bary.reshape(shape + (3,)))


_CACHE: dict = {}


class RaycastRenderer(cg.Renderer):
    """Brute-force ray-casting depth renderer with the analytic VJP of a ray-plane hit:
    d z / d v_k = b_k R^T n / (n . r) for the winning triangle's normal n (view space)."""

    framework = "numpy"

    def forward(self, vertices, faces, cameras):
        v = to_numpy(vertices)
        f = np.asarray(to_numpy(faces), np.int64)
        if f.max() >= v.shape[1]:
            raise cg.InputError("face index past the vertices")
        key = (v.tobytes(), f.tobytes(), cameras.rotations.tobytes(), cameras.centers.tobytes(),
               cameras.resolution, cameras.fov)
        if key not in _CACHE:  # static objects are rendered again by every new pipeline
            if len(_CACHE) > 64:
                _CACHE.clear()
            _CACHE[key] = raycast_depth(v, f, cameras)
        depth, mask, winner, bary = _CACHE[key]
        return (depth.astype(np.float32), mask), (v, f, cameras, winner, bary)

    def vjp(self, residuals, d_depth):
        v, f, cams, winner, bary = residuals
        g = to_numpy(d_depth).astype(np.float64)
        out = np.zeros_like(v, dtype=np.float64)
        rays = cams.pixel_rays()
        for b in range(v.shape[0]):
            view_pts = cams.world_to_view(v[b])
            for k in range(cams.num_views):
                sel = winner[b, k] >= 0
                tri_idx = winner[b, k][sel]
                tri = view_pts[k][f[tri_idx]]
                n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                r = rays[sel]
                scale = g[b, k][sel] / np.einsum("pk,pk->p", n, r)
                dz_view = bary[b, k][sel][:, :, None] * (scale[:, None] * n)[:, None, :]
                dz_world = dz_view @ cams.rotations[k]                  # R^T applied per row
                np.add.at(out[b], f[tri_idx].ravel(), dz_world.reshape(-1, 3))
        return out.astype(np.float32)


class TorchRaycastRenderer(RaycastRenderer):
    framework = "torch"

    def forward(self, vertices, faces, cameras):
        import torch

        assert isinstance(vertices, torch.Tensor), "the pipeline must hand torch arrays"
        (d, m), res = super().forward(vertices, faces, cameras)
        return (torch.from_numpy(d), torch.from_numpy(m)), res

    def vjp(self, residuals, d_depth):
        import torch

        assert isinstance(d_depth, torch.Tensor)
        return torch.from_numpy(super().vjp(residuals, d_depth))


class JaxRaycastRenderer(RaycastRenderer):
    framework = "jax"

    def forward(self, vertices, faces, cameras):
        import jax
        import jax.numpy as jnp

        assert isinstance(vertices, jax.Array), "the pipeline must hand jax arrays"
        (d, m), res = super().forward(vertices, faces, cameras)
        return (jnp.asarray(d), jnp.asarray(m)), res

    def vjp(self, residuals, d_depth):
        import jax
        import jax.numpy as jnp

        assert isinstance(d_depth, jax.Array)
        return jnp.asarray(super().vjp(residuals, d_depth))


DOUBLE_SIMULATORS = {"test-linear": LinearSimulator, "test-linear-torch": TorchLinearSimulator}
DOUBLE_RENDERERS = {"test-raycast": RaycastRenderer, "test-raycast-torch": TorchRaycastRenderer,
                    "test-raycast-jax": JaxRaycastRenderer}


class _Plugin:
    @cg.hookimpl
    def cablegrad_simulators(self):
        return dict(DOUBLE_SIMULATORS)

    @cg.hookimpl
    def cablegrad_renderers(self):
        return dict(DOUBLE_RENDERERS)


def register_doubles() -> str:
    """Register the doubles; returns the plugin name for ``cablegrad.unregister``."""
    from cablegrad.plugin.registry import plugin_manager

    if plugin_manager().get_plugin("pipeline-doubles") is None:
        cg.register(_Plugin(), name="pipeline-doubles")
    return "pipeline-doubles"
