"""PyTorch code of the ``torch`` simulator (imported only when a TorchSimulator is constructed).

Layout of one step (docs/physics.md, every constant precomputed once):

- the state is the displacement ``u = x - X0`` and the velocity ``v`` (N, 3), so that the
  deformation gradient ``F = I + G`` is exact at rest and keeps float32 precision for small
  displacements;
- ``G`` of every element is one sparse product ``S u`` with S (3M x N) holding the shape-function
  gradients (rows of Dm^-1, and minus their sum for node 0);
- the element stress is one fused function of F (hand-derived VJP, so the tape keeps only F);
- node accelerations are ``Q P`` with ``Q = -diag(1/m) S^T diag(V)`` (rows of fixed nodes empty),
  plus one sparse matrix times ``v`` holding every linear velocity term (the Kelvin-Voigt damping
  ``k_d dF`` and the cables' via-point damping, both mapped through the same matrices as the
  forces), plus the cable springs (three tiny products), contact, and gravity on free nodes.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.sparse as sp
import torch

from cablegrad.errors import InputError, SceneError, SimulationError

_DTYPES = {"float32": torch.float32, "float64": torch.float64, torch.float32: torch.float32,
           torch.float64: torch.float64}


# ----------------------------------------------------------------------------------------------
# Sparse linear maps with a precomputed transpose (autograd of a constant sparse matrix)
# ----------------------------------------------------------------------------------------------

class _SparseMatmul(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, A, AT):
        ctx.AT = AT
        return A @ x

    @staticmethod
    def backward(ctx, g):
        return ctx.AT @ g.contiguous(), None, None


class SparseLinear:
    """A constant sparse matrix ``A`` (CSR) applied to dense ``(n, k)`` tensors, differentiable
    with respect to the dense argument through the precomputed transpose."""

    def __init__(self, A: sp.spmatrix, dtype, device):
        A = sp.csr_matrix(A)
        self.shape = A.shape
        self.nnz = A.nnz
        self.A = _to_csr(A, dtype, device)
        self.AT = _to_csr(sp.csr_matrix(A.T), dtype, device)

    def __call__(self, x):
        if x.requires_grad and torch.is_grad_enabled():
            return _SparseMatmul.apply(x, self.A, self.AT)
        return self.A @ x


def _to_csr(A: sp.csr_matrix, dtype, device):
    A.sort_indices()
    with warnings.catch_warnings():  # "CSR support is in beta": we use only CSR @ dense
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(A.indptr.astype(np.int64)),
            torch.from_numpy(A.indices.astype(np.int64)),
            torch.from_numpy(A.data.astype(np.float64)), size=A.shape, dtype=dtype,
            device=device, check_invariants=False)


# ----------------------------------------------------------------------------------------------
# Rest-stable Neo-Hookean stress of every element, in the "rows = columns of F" layout
# ----------------------------------------------------------------------------------------------
# Ft[m, l, :] is column l of F. The first Piola stress P(F) = a F + b cof(F) obeys
# P(F)^T = P(F^T), so the same formulas act on Ft and give Pt.

_NEXT = [1, 2, 0]
_AFTER = [2, 0, 1]


def stress_forward(Ft, mu: float, lam: float, alpha: float):
    """Pt = mu (1 - 1/(I_C + 1)) Ft + lam (J - alpha) cof(Ft), for Ft (M, 3, 3)."""
    cof = torch.linalg.cross(Ft[:, _NEXT], Ft[:, _AFTER], dim=2)
    J = (Ft[:, 0] * cof[:, 0]).sum(-1)
    Ic = (Ft * Ft).sum((1, 2))
    a = mu * (1.0 - 1.0 / (Ic + 1.0))
    b = lam * (J - alpha)
    return a[:, None, None] * Ft + b[:, None, None] * cof


def stress_backward(Ft, Gt, mu: float, lam: float, alpha: float):
    """The VJP of :func:`stress_forward`: dL/dFt for dL/dPt = Gt.

    With a(I) = mu (1 - 1/(I + 1)), b(J) = lam (J - alpha):
    dL/dF = a G + 2 a'(I) (G:F) F + lam (G:cof) cof + b dcof^T[G], and for rows r_j of Ft and
    g_j of Gt, dcof^T[G]_j = r_{j+1} x g_{j+2} - r_{j+2} x g_{j+1}.
    """
    R1, R2 = Ft[:, _NEXT], Ft[:, _AFTER]
    cof = torch.linalg.cross(R1, R2, dim=2)
    J = (Ft[:, 0] * cof[:, 0]).sum(-1)
    Ic = (Ft * Ft).sum((1, 2))
    inv = 1.0 / (Ic + 1.0)
    a = mu * (1.0 - inv)
    da = mu * inv * inv
    b = lam * (J - alpha)
    GF = (Gt * Ft).sum((1, 2))
    Gc = (Gt * cof).sum((1, 2))
    dcof = torch.linalg.cross(R1, Gt[:, _AFTER], dim=2) - torch.linalg.cross(R2, Gt[:, _NEXT],
                                                                             dim=2)
    return (a[:, None, None] * Gt + (2.0 * da * GF)[:, None, None] * Ft
            + (lam * Gc)[:, None, None] * cof + b[:, None, None] * dcof)


class _FusedStress(torch.autograd.Function):
    @staticmethod
    def forward(ctx, Ft, params, fns):
        ctx.save_for_backward(Ft)
        ctx.params, ctx.fns = params, fns
        return fns[0](Ft, *params)

    @staticmethod
    def backward(ctx, Gt):
        (Ft,) = ctx.saved_tensors
        return ctx.fns[1](Ft, Gt.contiguous(), *ctx.params), None, None


# ----------------------------------------------------------------------------------------------
# Signed distance functions (value and world-frame gradient) of contact objects
# ----------------------------------------------------------------------------------------------

def _safe_norm(q, dim=-1, keepdim=False):
    return torch.sqrt((q * q).sum(dim, keepdim=keepdim).clamp_min(1e-30))


def _sign(q):
    return torch.where(q >= 0, torch.ones_like(q), -torch.ones_like(q))


def _argmax_onehot(d):
    return torch.nn.functional.one_hot(d.argmax(-1), d.shape[-1]).to(d.dtype)


def _box_like(d, dirs):
    """SDF ``min(max(d), 0) + |max(d, 0)|`` and its gradient, for per-axis distances `d` (P, k)
    whose gradients with respect to the point are the unit vectors `dirs` (P, k, 3)."""
    outside = d.clamp_min(0.0)
    n_out = _safe_norm(outside)
    is_out = (d > 0).any(-1)
    phi = d.max(-1).values.clamp_max(0.0) + torch.where(is_out, n_out, torch.zeros_like(n_out))
    w = torch.where(is_out[:, None], outside / n_out[:, None], _argmax_onehot(d))
    return phi, (w[:, :, None] * dirs).sum(1)


class ContactObject:
    """One static object with contact enabled: its SDF in torch and its contact settings."""

    def __init__(self, obj, dtype, device):
        self.name = obj.name
        shape = obj.shape
        self.kind = shape.kind
        c = obj.contact
        self.stiffness, self.damping = float(c.stiffness), float(c.damping)
        self.friction, self.friction_velocity = float(c.friction), float(c.friction_velocity)
        self.margin = float(c.margin)
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype,  # noqa: E731
                                      device=device)
        self.center, self.R = t(shape.center), t(shape.rotation)
        self.radius, self.length = float(shape.radius), float(shape.length)
        self.half = t(np.asarray(shape.extents, dtype=np.float64) / 2)
        self.radii = t(shape.radii)
        if self.kind == "mesh":
            bounds = obj.mesh().bounds
            spacing = min(0.002, float((bounds[1] - bounds[0]).min()) / 40)
            key = ("sdf_grid", spacing)
            if key not in obj._cache:  # trimesh's exact SDF on the grid is slow: build it once
                obj._cache[key] = obj.sdf_grid(spacing, padding=0.01)
            origin, spacing, values = obj._cache[key]
            self.origin, self.spacing = t(origin), float(spacing)
            self.grid = t(values)
            self.grid_shape = values.shape

    def sdf(self, x):
        """``(phi (P,), grad (P, 3))`` at world points `x` (P, 3)."""
        if self.kind == "mesh":
            return self._grid_sdf(x)
        q = (x - self.center) @ self.R
        if self.kind == "sphere":
            nq = _safe_norm(q)
            phi, g = nq - self.radius, q / nq[:, None]
        elif self.kind == "box":
            eye = torch.eye(3, dtype=x.dtype, device=x.device)
            phi, g = _box_like(q.abs() - self.half, eye[None] * _sign(q)[:, :, None])
        elif self.kind == "cylinder":
            rxy = _safe_norm(q[:, :2])
            d = torch.stack([rxy - self.radius, q[:, 2].abs() - self.length / 2], 1)
            zero = torch.zeros_like(rxy)
            radial = torch.stack([q[:, 0] / rxy, q[:, 1] / rxy, zero], 1)
            axial = torch.stack([zero, zero, _sign(q[:, 2])], 1)
            phi, g = _box_like(d, torch.stack([radial, axial], 1))
        elif self.kind == "capsule":
            z = q[:, 2].clamp(-self.length / 2, self.length / 2)
            w = q - torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], 1)
            nw = _safe_norm(w)
            phi, g = nw - self.radius, w / nw[:, None]
        elif self.kind == "ellipsoid":
            r, r2 = self.radii, self.radii ** 2
            k0 = _safe_norm(q / r)
            k1 = _safe_norm(q / r2)
            dk0 = q / r2 / k0[:, None]
            dk1 = q / (r2 * r2) / k1[:, None]
            phi = k0 * (k0 - 1) / k1
            g = ((2 * k0 - 1)[:, None] * dk0 * k1[:, None] - (k0 * (k0 - 1))[:, None] * dk1) \
                / (k1 * k1)[:, None]
        else:  # pragma: no cover - Shape validates kinds
            raise SceneError(f"object {self.name!r}: no SDF for shape {self.kind!r}")
        return phi, g @ self.R.T

    def _grid_sdf(self, x):
        """Trilinear interpolation of the sampled SDF; its exact derivative as the gradient.
        Points outside the grid get phi = +inf (no contact)."""
        n = torch.as_tensor(self.grid_shape, device=x.device)
        s = (x - self.origin) / self.spacing
        inside = ((s >= 0) & (s <= (n - 1).to(x.dtype))).all(1)
        i0 = torch.minimum(s.detach().floor().long().clamp_min(0), n - 2)
        f = s - i0.to(x.dtype)
        flat = self.grid.reshape(-1)
        ny, nz = self.grid_shape[1], self.grid_shape[2]
        corner = []
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    idx = ((i0[:, 0] + a) * ny + (i0[:, 1] + b)) * nz + (i0[:, 2] + c)
                    corner.append(flat[idx])
        vals = torch.stack(corner, 1).reshape(-1, 2, 2, 2)
        w = torch.stack([1 - f, f], 2)                      # (P, 3, 2) weights per axis
        dw = torch.tensor([-1.0, 1.0], dtype=x.dtype, device=x.device) / self.spacing
        wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
        phi = torch.einsum("pabc,pa,pb,pc->p", vals, wx, wy, wz)
        gx = torch.einsum("pabc,a,pb,pc->p", vals, dw, wy, wz)
        gy = torch.einsum("pabc,pa,b,pc->p", vals, wx, dw, wz)
        gz = torch.einsum("pabc,pa,pb,c->p", vals, wx, wy, dw)
        phi = torch.where(inside, phi, torch.full_like(phi, math.inf))
        return phi, torch.stack([gx, gy, gz], 1)

    def force(self, x, v):
        """Penalty contact force ``(P, 3)`` on points `x` with velocities `v`."""
        sdf, g = self.sdf(x)
        phi = sdf - self.margin
        n = g / _safe_norm(g)[:, None]
        vn = (v * n).sum(1)
        vt = v - vn[:, None] * n
        pen = (-phi).clamp_min(0.0)     # 0 outside (also for phi = +inf)
        fn = self.stiffness * pen - self.damping * vn.clamp_max(0.0)
        ft = -self.friction * fn[:, None] * vt / _safe_norm(vt).clamp_min(
            self.friction_velocity)[:, None]
        f = fn[:, None] * n + ft
        return torch.where((phi < 0)[:, None], f, torch.zeros_like(f))


# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------

class TorchFEM:
    """Every constant of a scene's FEM rollout on one device, and the rollout itself."""

    def __init__(self, scene, device: str = "cpu", dtype="float32", checkpoint_steps=None,
                 max_speed: float = 50.0, fused: bool = True, compile: bool = False):
        if dtype not in _DTYPES:
            raise InputError(f"dtype {dtype!r} is not supported; pass 'float32' (default) or "
                             f"'float64'")
        self.dtype = _DTYPES[dtype]
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"device {device!r} was asked for, but this PyTorch build sees no "
                             f"CUDA device; pass device='cpu' or install a CUDA build of PyTorch")
        self.device = torch.device(device)
        if not (isinstance(max_speed, int | float) and max_speed > 0):
            raise InputError(f"max_speed must be a positive speed in m/s, got {max_speed!r}")
        self.max_speed = float(max_speed)
        self.scene = scene
        sim = scene.simulation
        self.dt = float(sim.dt)
        self.num_steps = sim.num_steps
        self.stable_dt = scene.stable_dt()
        if self.dt > self.stable_dt:
            raise SceneError(
                f"simulation dt = {self.dt:g} s is larger than the largest stable time step "
                f"estimated from the smallest element and the material's wave speed, "
                f"{self.stable_dt:.3g} s; set [simulation] dt <= {self.stable_dt:.3g} "
                f"(or coarsen the mesh / soften the material)")
        self.frame_steps = sim.frame_steps
        self._frame_index = {int(s): k for k, s in enumerate(self.frame_steps)}
        if checkpoint_steps is None:
            checkpoint_steps = max(1, int(math.ceil(math.sqrt(self.num_steps))))
        if not (isinstance(checkpoint_steps, int | np.integer) and checkpoint_steps >= 0):
            raise InputError(f"checkpoint_steps must be an integer >= 0 (0: one tape for the "
                             f"whole rollout), got {checkpoint_steps!r}")
        self.checkpoint_steps = int(checkpoint_steps)
        L = self.checkpoint_steps if self.checkpoint_steps > 0 else self.num_steps
        self.segments = [(n0, min(n0 + L, self.num_steps)) for n0 in range(0, self.num_steps, L)]
        self.fused = bool(fused)
        self._build(scene)
        fwd, bwd = stress_forward, stress_backward
        if compile:
            fwd, bwd = torch.compile(fwd, dynamic=False), torch.compile(bwd, dynamic=False)
        self._stress_fns = (fwd, bwd)

    # --- constants ------------------------------------------------------------------------
    def _build(self, scene):
        dtype, device = self.dtype, self.device
        mesh, mat = scene.robot, scene.material
        X0 = mesh.nodes
        tets = mesh.tets
        N, M = mesh.num_nodes, mesh.num_tets
        self.N, self.M = N, M
        Dm = np.transpose(X0[tets[:, 1:]] - X0[tets[:, :1]], (0, 2, 1))    # columns X_i - X_0
        Dminv = np.linalg.inv(Dm)
        B = np.concatenate([-Dminv.sum(1, keepdims=True), Dminv], 1)       # (M, 4, 3)
        V = mesh.rest_volumes
        masses = scene.node_masses()
        free = ~scene.fixed_mask
        invm = np.where(free, 1.0 / masses, 0.0)
        self.free_mask = torch.as_tensor(free, device=device)

        rows = (np.arange(M)[:, None, None] * 3 + np.arange(3)[None, None, :]).repeat(4, 1)
        cols = np.broadcast_to(tets[:, :, None], (M, 4, 3))
        S = sp.csr_matrix((B.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * M, N))
        Minv = sp.diags(invm)
        Q = sp.csr_matrix(-(Minv @ S.T @ sp.diags(np.repeat(V, 3))))
        Q.eliminate_zeros()
        # Every force linear in v, premultiplied by 1/m: Kelvin-Voigt k_d dF, and the cables'
        # via-point damping -b h' mapped to the nodes.
        Kv = mat.damping * (Q @ S)
        cm = scene.cable_model
        self.num_intervals = len(cm.interval_a)
        if cm.num_vias:
            W, Mmap = cm.W(), cm.force_map()
            Kv = Kv - Minv @ Mmap @ sp.diags(cm.damping[cm.via_cable]) @ W
            D = W[cm.interval_b] - W[cm.interval_a]                          # (I, N)
            # A^T (H x I) adds +s to via point a and -s to via point b of every interval.
            ii = np.arange(self.num_intervals)
            A_T = sp.csr_matrix((np.r_[np.ones(len(ii)), -np.ones(len(ii))],
                                 (np.r_[cm.interval_a, cm.interval_b], np.r_[ii, ii])),
                                shape=(cm.num_vias, self.num_intervals))
            E = Minv @ Mmap @ A_T                                                # (N, I)
            self.cable_D = SparseLinear(D, dtype, device)
            self.cable_E = SparseLinear(E, dtype, device)
            self.cable_d0 = torch.as_tensor(D @ X0, dtype=dtype, device=device)
            self.interval_cable = torch.as_tensor(cm.interval_cable, device=device)
            self.interval_k = torch.as_tensor(cm.stiffness[cm.interval_cable], dtype=dtype,
                                              device=device)
        Kv = sp.csr_matrix(Kv)
        Kv.eliminate_zeros()
        self.S = SparseLinear(S, dtype, device)
        self.Q = SparseLinear(Q, dtype, device)
        self.Kv = SparseLinear(Kv, dtype, device)
        self.X0 = torch.as_tensor(X0, dtype=dtype, device=device)
        self.eye = torch.eye(3, dtype=dtype, device=device)
        self.invm = torch.as_tensor(invm, dtype=dtype, device=device)
        g = np.asarray(scene.simulation.gravity, dtype=np.float64)
        self.gravity = torch.as_tensor(free[:, None] * g[None, :], dtype=dtype, device=device)
        mu, lam = mat.mu, mat.lam
        self.stress_params = (float(mu), float(lam), float(1.0 + mu / lam - mu / (4.0 * lam)))
        self.contacts = [ContactObject(o, dtype, device) for o in scene.objects
                         if o.contact.enabled]
        self.num_cables = scene.num_cables

    # --- pull ratios in time ----------------------------------------------------------------
    def time_weights(self, K: int, n0: int, n1: int):
        """``(n1 - n0, K)`` weights of the K keyframes at steps n0..n1-1 (time t_n = n dt)."""
        n = np.arange(n0, n1, dtype=np.float64)
        if K == 1:
            return torch.ones((n1 - n0, 1), dtype=self.dtype, device=self.device)
        duration = self.scene.simulation.duration
        pos = np.clip(n * self.dt / duration, 0.0, 1.0) * (K - 1)
        k = np.minimum(np.floor(pos).astype(np.int64), K - 2)
        frac = pos - k
        w = np.zeros((n1 - n0, K))
        w[np.arange(n1 - n0), k] = 1.0 - frac
        w[np.arange(n1 - n0), k + 1] += frac
        return torch.as_tensor(w, dtype=self.dtype, device=self.device)

    def spring_coefficients(self, p, n0: int, n1: int):
        """``(n1 - n0, I)`` spring stiffness p_c(t_n) k_c of every cable interval at each step."""
        p2 = p.reshape(-1, self.num_cables)
        pt = self.time_weights(p2.shape[0], n0, n1) @ p2
        return pt[:, self.interval_cable] * self.interval_k

    # --- forces -----------------------------------------------------------------------------
    def stress(self, Ft):
        if self.fused:
            return _FusedStress.apply(Ft, self.stress_params, self._stress_fns)
        return stress_forward(Ft, *self.stress_params)

    def accelerations(self, u, v, kp):
        """Node accelerations ``(N, 3)`` at displacement `u`, velocity `v` and spring
        coefficients `kp` ``(I,)``: total force over mass plus gravity (zero on fixed nodes)."""
        Ft = self.eye + self.S(u).view(self.M, 3, 3)
        a = self.Q(self.stress(Ft).reshape(3 * self.M, 3)) + self.Kv(v) + self.gravity
        if self.num_intervals:
            a = a + self.cable_E(kp[:, None] * (self.cable_d0 + self.cable_D(u)))
        if self.contacts:
            x = self.X0 + u
            fc = self.contacts[0].force(x, v)
            for obj in self.contacts[1:]:
                fc = fc + obj.force(x, v)
            a = a + self.invm[:, None] * fc
        return a

    def cable_accelerations(self, u, v, kp):
        """The cables' part of :meth:`accelerations` (springs and via-point damping)."""
        if not self.num_intervals:
            return torch.zeros_like(u)
        cm = self.scene.cable_model
        damp = -(sp.diags(self.invm.cpu().double().numpy()) @ cm.force_map()
                 @ sp.diags(cm.damping[cm.via_cable]) @ cm.W())
        return (SparseLinear(damp, self.dtype, self.device)(v)
                + self.cable_E(kp[:, None] * (self.cable_d0 + self.cable_D(u))))

    def step(self, u, v, kp):
        v = v + self.dt * self.accelerations(u, v, kp)
        return u + self.dt * v, v

    def run_segment(self, u, v, p, n0: int, n1: int):
        """Steps n0..n1-1 from state (u, v). **Returns:** ``(u, v, frames)`` with the
        displacements at every frame step in (n0, n1], in order."""
        kp = self.spring_coefficients(p, n0, n1) if self.num_intervals else None
        frames = []
        for i, n in enumerate(range(n0, n1)):
            u, v = self.step(u, v, kp[i] if kp is not None else None)
            if n + 1 in self._frame_index:
                frames.append(u)
        return u, v, frames

    def check_state(self, u, v, n: int):
        """The stability guard at step `n`."""
        speed = torch.sqrt((v * v).sum(1).max())
        finite = bool(torch.isfinite(u).all() & torch.isfinite(v).all())
        speed = float(speed)
        if finite and speed <= self.max_speed:
            return
        what = ("positions or velocities became NaN or inf" if not finite else
                f"a node moves at {speed:.3g} m/s, above max_speed = {self.max_speed:g} m/s")
        raise SimulationError(
            f"the rollout became unstable by step {n} (t = {n * self.dt:.6g} s): {what}. The "
            f"largest stable time step estimated from the smallest element and the material's "
            f"wave speed is {self.stable_dt:.3g} s (dt = {self.dt:g} s); reduce dt, lower the "
            f"pull ratios or the cable/contact stiffness, or raise max_speed if such speeds are "
            f"expected")

    def zeros_state(self):
        z = torch.zeros((self.N, 3), dtype=self.dtype, device=self.device)
        return z, z.clone()

    # --- rollouts ---------------------------------------------------------------------------
    def rollout(self, p):
        """Node positions ``(T, N, 3)`` at the frame steps, differentiable in `p`."""
        p = p.to(dtype=self.dtype, device=self.device)
        if self.checkpoint_steps == 0:
            return self._rollout_full_tape(p)
        return _CheckpointedRollout.apply(p, self)

    def _rollout_full_tape(self, p):
        u, v = self.zeros_state()
        frames = []
        L = max(1, int(math.ceil(math.sqrt(self.num_steps))))
        for n0 in range(0, self.num_steps, L):
            n1 = min(n0 + L, self.num_steps)
            u, v, fr = self.run_segment(u, v, p, n0, n1)
            frames += fr
            self.check_state(u.detach(), v.detach(), n1)
        return self.X0 + torch.stack(frames)


class _CheckpointedRollout(torch.autograd.Function):
    """Forward without a tape, keeping the states at segment boundaries; backward recomputes one
    segment at a time under a fresh tape and chains the adjoint state backwards."""

    @staticmethod
    def forward(ctx, p, model: TorchFEM):
        u, v = model.zeros_state()
        boundaries, frames = [], []
        with torch.no_grad():
            for n0, n1 in model.segments:
                boundaries.append((u, v))
                u, v, fr = model.run_segment(u, v, p, n0, n1)
                frames += fr
                model.check_state(u, v, n1)
        ctx.model, ctx.boundaries = model, boundaries
        ctx.save_for_backward(p)
        return model.X0 + torch.stack(frames)

    @staticmethod
    def backward(ctx, dX):
        (p,) = ctx.saved_tensors
        model = ctx.model
        gu = gv = None
        dp = torch.zeros_like(p)
        frame_of = model._frame_index
        for s in range(len(model.segments) - 1, -1, -1):
            n0, n1 = model.segments[s]
            u0, v0 = ctx.boundaries[s]
            with torch.enable_grad():
                u0 = u0.detach().requires_grad_(s > 0)
                v0 = v0.detach().requires_grad_(s > 0)
                pl = p.detach().requires_grad_(True)
                u1, v1, fr = model.run_segment(u0, v0, pl, n0, n1)
                steps = [n for n in range(n0 + 1, n1 + 1) if n in frame_of]
                outs = [(u1, gu), (v1, gv)] + [(f, dX[frame_of[n]]) for f, n in zip(fr, steps)]
                outs = [(o, g) for o, g in outs if g is not None and o.requires_grad]
                inputs = [pl] + ([u0, v0] if s > 0 else [])
                if outs:
                    grads = torch.autograd.grad([o for o, _ in outs], inputs,
                                                [g for _, g in outs], allow_unused=True)
                else:
                    grads = [None] * len(inputs)
            if grads[0] is not None:
                dp = dp + grads[0]
            if s > 0:
                gu, gv = grads[1], grads[2]
        return dp, None
