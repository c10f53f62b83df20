"""PyTorch code of the ``torch`` simulator (imported only when a TorchSimulator is constructed).

Layout (docs/physics.md, every constant precomputed once):

- the state is the displacement ``u = x - X0`` and the velocity ``v``, stored as ``(3, N)``
  (one contiguous row per coordinate), so that the deformation gradient ``F = I + G`` is exact at
  rest, keeps float32 precision for small displacements, and every element quantity is a
  contiguous ``(M,)`` vector: the element computation is a chain of elementwise operations
  between one gather (``index_select``) and one scatter (``index_add``);
- a batch of nb rollouts advancing together stores ``(3, N, nb)``, the member axis innermost:
  the same operations with a trailing member axis (constants broadcast along it), so each
  member's numbers are its own rollout's, and a compiled step loads one node's values of all
  members as one vector;
- ``G = sum_a u_a B_a^T`` with ``B_a`` the shape-function gradients (rows of Dm^-1, and minus their
  sum for node 0), so ``G = Ds Dm^-1 - I``; likewise ``dF`` from ``v``;
- node accelerations are the element forces ``-V P B_a`` scattered to the nodes and divided by the
  lumped masses (zero on fixed nodes), plus cables, contact and gravity on free nodes.

Gradients are PyTorch autograd through these operations, over checkpointed segments; with the
``compile`` option the whole step is one ``torch.compile`` graph, and its adjoint (from
AOTAutograd) another, so the backward's tape holds one node per step.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cablegrad.errors import InputError, SceneError, SimulationError

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def element_accelerations(u, v, idx, B, BV, invm, mu: float, lam: float, alpha: float,
                          kd: float, kv: float = 0.0):
    """Elastic and damping accelerations of every node, shaped like `u`.

    **Arguments:**

    - `u`, `v`: ``(3, N)`` displacements and velocities, or ``(3, N, nb)`` for a batch of nb
      rollouts (the member axis innermost).
    - `idx`: ``(4 M,)`` node of corner a of element m at ``a M + m``.
    - `B`: ``(4, 3, M)`` shape-function gradients; `BV`: ``-V_e B`` (force weights); both with a
      trailing axis of length 1 for a batch (``(4, 3, M, 1)``).
    - `invm`: ``(N,)`` inverse lumped masses, zero on fixed nodes (``(N, 1)`` for a batch).
    - `mu`, `lam`, `alpha`, `kd`: material constants (docs/physics.md).
    - `kv`: factor of warp.sim's volumetric damping (`kd` under damping_model "warp.sim"); 0
      leaves the term out.

    A batch runs the same operations as one rollout with a member axis after the element axis,
    so each member's numbers are those of a rollout of its own.
    """
    M = B.shape[2]
    S = u.shape[2:]              # () for one rollout, (nb,) for a batch
    # One gather for u and v; unbind (not indexing) so that autograd's backward of each piece is
    # one stack rather than a zero-filled copy of the whole tensor per component.
    uve = torch.cat([u, v]).index_select(1, idx).view(6, 4, M, *S)
    e0, e1, e2, e3 = uve.unbind(1)
    b0, b1, b2, b3 = B.unbind(0)
    # G[k, l] = sum_a u_a[k] B_a[l] = (Ds Dm^-1 - I)[k, l] in rows 0-2; dF from v in rows 3-5.
    GdF = e0[:, None] * b0 + e1[:, None] * b1 + e2[:, None] * b2 + e3[:, None] * b3
    G, dF = GdF[:3], GdF[3:]
    g00, g01, g02, g10, g11, g12, g20, g21, g22 = G.reshape(9, -1).unbind(0)
    f00, f01, f02 = g00 + 1.0, g01, g02
    f10, f11, f12 = g10, g11 + 1.0, g12
    f20, f21, f22 = g20, g21, g22 + 1.0
    # cof(F) = dJ/dF: columns F_1 x F_2, F_2 x F_0, F_0 x F_1.
    c00, c01, c02 = f11 * f22 - f12 * f21, f12 * f20 - f10 * f22, f10 * f21 - f11 * f20
    c10, c11, c12 = f02 * f21 - f01 * f22, f00 * f22 - f02 * f20, f01 * f20 - f00 * f21
    c20, c21, c22 = f01 * f12 - f02 * f11, f02 * f10 - f00 * f12, f00 * f11 - f01 * f10
    J = f00 * c00 + f01 * c01 + f02 * c02
    Ic = (f00 * f00 + f01 * f01 + f02 * f02 + f10 * f10 + f11 * f11 + f12 * f12
          + f20 * f20 + f21 * f21 + f22 * f22)
    a = mu * (1.0 - 1.0 / (Ic + 1.0))
    b = lam * (J - alpha)
    if kv:
        # warp.sim's D = sum_{a=1..3} dJ/dx_a . v_a from absolute velocities (node 0 left out):
        # D = sum_kl cof_kl U_kl with U = sum_{a=1..3} v_a B_a^T = dF - v_0 B_0^T.
        U = dF - e0[3:, None] * b0
        u00, u01, u02, u10, u11, u12, u20, u21, u22 = U.reshape(9, -1).unbind(0)
        b = b + kv * (c00 * u00 + c01 * u01 + c02 * u02 + c10 * u10 + c11 * u11 + c12 * u12
                      + c20 * u20 + c21 * u21 + c22 * u22)
    P = torch.stack([a * f00 + b * c00, a * f01 + b * c01, a * f02 + b * c02,
                     a * f10 + b * c10, a * f11 + b * c11, a * f12 + b * c12,
                     a * f20 + b * c20, a * f21 + b * c21, a * f22 + b * c22]).view(3, 3, M, *S)
    p0, p1, p2 = (P + kd * dF).unbind(1)
    w0, w1, w2 = BV.unbind(1)
    # Force on corner a: H = -V P Dm^-T gives f_a = -V P B_a.
    fe = p0[:, None] * w0 + p1[:, None] * w1 + p2[:, None] * w2
    f = torch.zeros_like(u)
    return f.index_add(1, idx, fe.reshape(3, 4 * M, *S)) * invm


def element_accelerations_unrolled(u, v, idx, B, BV, invm, mu: float, lam: float,
                                   alpha: float, kd: float, kv: float = 0.0):
    """:func:`element_accelerations` written one tensor per component (24 gathered
    ``(M, *S)`` tensors in, one ``index_add`` per force component out), the same arithmetic in
    the same order, so the same numbers.

    This is the form ``torch.compile`` turns into one loop over the elements that keeps every
    intermediate in registers (the grouped form makes it store the 18-component ``(G, dF)`` and
    the forces between loops); with the member axis innermost, the loop loads each corner's
    values of all members as one vector. Eager it costs more operations than the grouped form.
    """
    M = B.shape[2]
    e = [[w.index_select(0, idx[a * M:(a + 1) * M]) for w in (*u, *v)] for a in range(4)]
    b = [[B[a, col] for col in range(3)] for a in range(4)]

    def comp(c, col):    # sum_a e_a[c] B_a[col], in the grouped form's order
        return (e[0][c] * b[0][col] + e[1][c] * b[1][col] + e[2][c] * b[2][col]
                + e[3][c] * b[3][col])

    f00, f01, f02 = comp(0, 0) + 1.0, comp(0, 1), comp(0, 2)
    f10, f11, f12 = comp(1, 0), comp(1, 1) + 1.0, comp(1, 2)
    f20, f21, f22 = comp(2, 0), comp(2, 1), comp(2, 2) + 1.0
    dF = [[comp(3 + k, col) for col in range(3)] for k in range(3)]
    c00, c01, c02 = f11 * f22 - f12 * f21, f12 * f20 - f10 * f22, f10 * f21 - f11 * f20
    c10, c11, c12 = f02 * f21 - f01 * f22, f00 * f22 - f02 * f20, f01 * f20 - f00 * f21
    c20, c21, c22 = f01 * f12 - f02 * f11, f02 * f10 - f00 * f12, f00 * f11 - f01 * f10
    J = f00 * c00 + f01 * c01 + f02 * c02
    Ic = (f00 * f00 + f01 * f01 + f02 * f02 + f10 * f10 + f11 * f11 + f12 * f12
          + f20 * f20 + f21 * f21 + f22 * f22)
    a = mu * (1.0 - 1.0 / (Ic + 1.0))
    bb = lam * (J - alpha)
    F = ((f00, f01, f02), (f10, f11, f12), (f20, f21, f22))
    C = ((c00, c01, c02), (c10, c11, c12), (c20, c21, c22))
    if kv:
        U = [[dF[k][col] - e[0][3 + k] * b[0][col] for col in range(3)] for k in range(3)]
        bb = bb + kv * (C[0][0] * U[0][0] + C[0][1] * U[0][1] + C[0][2] * U[0][2]
                        + C[1][0] * U[1][0] + C[1][1] * U[1][1] + C[1][2] * U[1][2]
                        + C[2][0] * U[2][0] + C[2][1] * U[2][1] + C[2][2] * U[2][2])
    P = [[a * F[k][col] + bb * C[k][col] + kd * dF[k][col] for col in range(3)]
         for k in range(3)]
    w = [[BV[a_, col] for col in range(3)] for a_ in range(4)]
    out = []
    for k in range(3):
        fk = torch.zeros_like(u[k])
        for a_ in range(4):
            fe = P[k][0] * w[a_][0] + P[k][1] * w[a_][1] + P[k][2] * w[a_][2]
            fk = fk.index_add(0, idx[a_ * M:(a_ + 1) * M], fe)
        out.append(fk)
    return torch.stack(out) * invm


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
        if not shape.analytic_sdf:
            # Mesh and egg go through the grid (physics.md); sdf_grid caches it on the object.
            self.kind = "grid"
            bounds = obj.mesh().bounds
            spacing = min(0.002, float((bounds[1] - bounds[0]).min()) / 40)
            origin, spacing, values = obj.sdf_grid(spacing, padding=0.01)
            self.origin, self.spacing = t(origin), float(spacing)
            self.grid = t(values)
            self.grid_shape = values.shape

    def sdf(self, x):
        """``(phi (P,), grad (P, 3))`` at world points `x` (P, 3)."""
        if self.kind == "grid":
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

def default_checkpoint_steps(num_steps: int, num_nodes: int, num_tets: int) -> int:
    """The segment length minimising peak memory: boundary states (6 N values each, num_steps / L
    of them) plus one segment's tape (about 160 M values per step, measured) is smallest at
    L = sqrt(num_steps 6 N / (160 M))."""
    return max(1, min(num_steps, max(10, int(math.ceil(math.sqrt(num_steps * 6 * num_nodes
                                                               / (160 * num_tets)))))))


class TorchFEM:
    """Every constant of a scene's FEM rollout on one device, and the rollout itself.

    **Arguments:** the scene, the device, and the simulator's options as checked by
    :class:`cablegrad.backends.torch_fem.TorchOptions` (`dtype` a name in ``_DTYPES``,
    `checkpoint_every` None or an integer >= 1, `max_speed` > 0, `compile`).

    Holds nothing about an evaluation: each rollout's boundary states live in its autograd
    graph. :meth:`rollout` runs one rollout, :meth:`rollout_batch` a batch.
    """

    def __init__(self, scene, device: str = "cpu", dtype: str = "float32",
                 checkpoint_every: int | None = None, max_speed: float = 50.0,
                 compile: bool = False):
        self.dtype = _DTYPES[dtype]
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"device {device!r} was asked for, but this PyTorch build sees no "
                             f"CUDA device; pass device='cpu' or install a CUDA build of PyTorch")
        self.device = torch.device(device)
        self.max_speed = float(max_speed)
        self.scene = scene
        sim = scene.simulation
        self.dt = float(sim.dt)
        self.decay = 1.0 / (1.0 + scene.material.mass_damping * self.dt)
        self.num_steps = sim.num_steps
        self.stable_dt = scene.stable_dt()
        # Refused above the estimate unless [simulation] enforce_stable_dt = false; the
        # guard (check_state) still stops a rollout that diverges.
        scene.check_time_step()
        self.frame_steps = sim.frame_steps
        self._frame_index = {int(s): k for k, s in enumerate(self.frame_steps)}
        if checkpoint_every is None:
            checkpoint_every = default_checkpoint_steps(self.num_steps, scene.robot.num_nodes,
                                                        scene.robot.num_tets)
        self.checkpoint_every = int(checkpoint_every)
        L = self.checkpoint_every
        self.segments = [(n0, min(n0 + L, self.num_steps)) for n0 in range(0, self.num_steps, L)]
        self._build(scene)
        self._compiled_step = None
        if compile:
            # The whole step in one graph (and, under the backward's tape, its adjoint in
            # another): one compiled call per step instead of about 150 tensor operations.
            self._compiled_step = torch.compile(self._step_unrolled, dynamic=False)

    # --- constants ------------------------------------------------------------------------
    def _build(self, scene):
        dtype, device = self.dtype, self.device

        def t(a, dt=dtype):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)

        mesh, mat = scene.robot, scene.material
        X0, tets = mesh.nodes, mesh.tets
        self.N, self.M = mesh.num_nodes, mesh.num_tets
        Dm = np.transpose(X0[tets[:, 1:]] - X0[tets[:, :1]], (0, 2, 1))    # columns X_i - X_0
        Dminv = np.linalg.inv(Dm)
        B = np.concatenate([-Dminv.sum(1, keepdims=True), Dminv], 1)       # (M, 4, 3) [m, a, l]
        V = mesh.rest_volumes
        free = ~scene.fixed_mask
        invm = np.where(free, 1.0 / scene.node_masses(), 0.0)
        self.B = t(np.transpose(B, (1, 2, 0)))                               # (4, 3, M)
        self.BV = t(np.transpose(-V[:, None, None] * B, (1, 2, 0)))
        self.idx = t(tets.T.reshape(-1), torch.int64)                        # a M + m
        self.invm = t(invm)
        self.free_mask = t(free, torch.bool)
        mu, lam = float(mat.mu), float(mat.lam)
        # The last constant is warp.sim's volumetric damping factor (0 under "relative").
        self.material_constants = (mu, lam, 1.0 + mu / lam - mu / (4.0 * lam),
                                   float(mat.damping),
                                   float(mat.damping) if mat.damping_model == "warp.sim" else 0.0)
        self.X0 = t(X0)                                                      # (N, 3)
        self.X0T = t(X0.T)                                                   # (3, N)
        g = np.asarray(scene.simulation.gravity, dtype=np.float64)
        self.gravity = t(g[:, None] * free[None, :])                        # (3, N)

        cm = scene.cable_model
        self.num_cables = scene.num_cables
        self.num_intervals = len(cm.interval_a)
        if self.num_intervals:
            self.via_nodes = t(cm.via_nodes.reshape(-1), torch.int64)      # (4 H,)
            self.via_weights = t(cm.via_weights.reshape(1, -1, 4))         # (1, H, 4)
            self.via_damping = t(cm.damping[cm.via_cable])                 # (H,)
            self.ia = t(cm.interval_a, torch.int64)
            self.ib = t(cm.interval_b, torch.int64)
            h0 = np.einsum("hj,hjk->hk", cm.via_weights, X0[cm.via_nodes])
            self.rest_spans = t((h0[cm.interval_b] - h0[cm.interval_a]).T)  # (3, I)
            self.interval_cable = t(cm.interval_cable, torch.int64)
            self.interval_k = t(cm.stiffness[cm.interval_cable])
            self.map_nodes = t(cm.map_nodes, torch.int64)
            self.map_vias = t(cm.map_vias, torch.int64)
            self.map_weights = t(cm.map_weights)
        self.contacts = [ContactObject(o, dtype, device) for o in scene.objects
                         if o.contact.enabled]
        # The constants a state meets, for one rollout ([0]) and, with a trailing member axis of
        # length 1, for a batch ([1]).
        names = ["B", "BV", "invm", "gravity", "X0T"]
        if self.num_intervals:
            names += ["via_weights", "rest_spans", "via_damping", "map_weights"]
        one = {k: getattr(self, k) for k in names}
        self._consts = (one, {k: c[..., None] for k, c in one.items()})
        self._expanded: dict[int, dict] = {}

    # --- pull ratios in time ----------------------------------------------------------------
    def time_weights(self, K: int, n0: int, n1: int):
        """``(n1 - n0, K)`` weights of the K keyframes at steps n0..n1-1 (time t_n = n dt)."""
        if K == 1:
            return torch.ones((n1 - n0, 1), dtype=self.dtype, device=self.device)
        n = np.arange(n0, n1, dtype=np.float64)
        duration = self.scene.simulation.duration
        pos = np.clip(n * self.dt / duration, 0.0, 1.0) * (K - 1)
        k = np.minimum(np.floor(pos).astype(np.int64), K - 2)
        frac = pos - k
        w = np.zeros((n1 - n0, K))
        w[np.arange(n1 - n0), k] = 1.0 - frac
        w[np.arange(n1 - n0), k + 1] += frac
        return torch.as_tensor(w, dtype=self.dtype, device=self.device)

    def spring_coefficients(self, p, n0: int, n1: int, batched: bool = False):
        """``(n1 - n0, I)`` spring stiffness p_c(t_n) k_c of every cable interval at each step;
        ``(n1 - n0, I, nb)`` for a batch `p` ``(nb, C)`` or ``(nb, K, C)`` (`batched` True)."""
        if batched:
            # One product per member, the same as a rollout of its own computes.
            p3 = p.reshape(p.shape[0], -1, self.num_cables)
            w = self.time_weights(p3.shape[1], n0, n1)
            pt = torch.stack([w @ pb for pb in p3], 2)                     # (n, C, nb)
            return pt[:, self.interval_cable] * self.interval_k[:, None]
        p2 = p.reshape(-1, self.num_cables)
        pt = self.time_weights(p2.shape[0], n0, n1) @ p2
        return pt[:, self.interval_cable] * self.interval_k

    # --- forces -----------------------------------------------------------------------------
    # States are (3, N) for one rollout and (3, N, nb) for a batch (member axis innermost); a
    # batch's constants carry a trailing axis of length 1 (self._for(S)).
    def _for(self, S: tuple) -> dict:
        """The constants that meet a state with trailing batch shape `S` (() or (nb,))."""
        if not S:
            return self._consts[0]
        if self.device.type == "cpu" and self._compiled_step is None:
            # Eager on the CPU, the element constants expanded to (M, nb) once per batch size:
            # a product of two (M, nb) tensors runs at memory speed, one broadcasting a length-1
            # member axis about 1.3 times slower per step, measured on the trunk at nb = 8.
            c = self._expanded.get(S[0])
            if c is None:
                c = dict(self._consts[1])
                c["B"], c["BV"] = (c[k].expand(*c[k].shape[:-1], S[0]).contiguous()
                                   for k in ("B", "BV"))
                self._expanded = {S[0]: c}       # the last batch size only
            return c
        return self._consts[1]

    def cable_accelerations(self, u, v, kp):
        """Cable accelerations shaped like `u`: via-point damping and interval springs of
        stiffness `kp` ``(I,)`` (``(I, nb)`` for a batch), mapped to the nodes by the cable
        model's force map, over the masses."""
        H4 = self.via_nodes
        S = u.shape[2:]
        c = self._for(S)
        hu = (u.index_select(1, H4).view(3, -1, 4, *S) * c["via_weights"]).sum(2)  # (3, H, *S)
        hv = (v.index_select(1, H4).view(3, -1, 4, *S) * c["via_weights"]).sum(2)
        spring = kp * (c["rest_spans"] + hu[:, self.ib] - hu[:, self.ia])        # (3, I, *S)
        f = (-c["via_damping"] * hv).index_add(1, self.ia, spring).index_add(1, self.ib, -spring)
        F = torch.zeros_like(u).index_add(1, self.map_nodes,
                                          c["map_weights"] * f[:, self.map_vias])
        return F * c["invm"]

    def contact_accelerations(self, u, v):
        """Contact accelerations shaped like `u`, from every object with contact enabled."""
        c = self._for(u.shape[2:])
        # Points (N, 3) or, for a batch, (N nb, 3) node by node, member by member.
        x, vt = (c["X0T"] + u).reshape(3, -1).T, v.reshape(3, -1).T
        fc = self.contacts[0].force(x, vt)
        for obj in self.contacts[1:]:
            fc = fc + obj.force(x, vt)
        return fc.T.reshape(u.shape) * c["invm"]

    def accelerations(self, u, v, kp, element_fn=None):
        """Node accelerations at displacement `u`, velocity `v` (both ``(3, N)``, or
        ``(3, N, nb)`` for a batch) and spring coefficients `kp` ``(I,)`` (``(I, nb)``): total
        force over mass, plus gravity on free nodes. `element_fn`: the element computation
        (default :func:`element_accelerations`)."""
        c = self._for(u.shape[2:])
        a = (element_fn or element_accelerations)(u, v, self.idx, c["B"], c["BV"], c["invm"],
                                                  *self.material_constants) + c["gravity"]
        if self.num_intervals:
            a = a + self.cable_accelerations(u, v, kp)
        if self.contacts:
            a = a + self.contact_accelerations(u, v)
        return a

    def step_eager(self, u, v, kp, element_fn=None):
        """One semi-implicit Euler step (`element_fn` as :meth:`accelerations` takes it)."""
        v = v + self.dt * self.accelerations(u, v, kp, element_fn)
        if self.decay != 1.0:
            v = v * self.decay     # mass-proportional damping, implicit: v / (1 + alpha dt)
        return u + self.dt * v, v

    def _step_unrolled(self, u, v, kp):
        return self.step_eager(u, v, kp, element_accelerations_unrolled)

    def step(self, u, v, kp):
        """One semi-implicit Euler step: the whole step compiled (option `compile`), or eager.

        Eager, one rollout and CUDA batches take the grouped element computation (the fewest
        operations); CPU batches the unrolled one, whose ``(M, nb)`` operands cost less memory
        traffic than the grouped form's 18-component ones (the same forces either way)."""
        if self._compiled_step is not None:
            return self._compiled_step(u, v, kp)
        if u.dim() == 3 and self.device.type == "cpu":
            return self._step_unrolled(u, v, kp)
        return self.step_eager(u, v, kp)

    def run_segment(self, u, v, p, n0: int, n1: int):
        """Steps n0..n1-1 from state (u, v) (a batch's when `u` is ``(3, N, nb)``).

        **Returns:** ``(u, v, frames)`` with the displacements at every frame step in
        (n0, n1], in order."""
        kp = (self.spring_coefficients(p, n0, n1, batched=u.dim() == 3) if self.num_intervals
              else None)
        frames = []
        for i, n in enumerate(range(n0, n1)):
            u, v = self.step(u, v, kp[i] if kp is not None else None)
            if n + 1 in self._frame_index:
                frames.append(u)
        return u, v, frames

    def check_state(self, u, v, n: int):
        """The stability guard at step `n`: every node's speed at most ``max_speed``, the state
        finite; for a batch, each member's (the error names the members that failed)."""
        # Per-node speed, its maximum over the nodes: () or (nb,).
        speed = torch.sqrt((v * v).sum(0).amax(0))
        finite = (torch.isfinite(u).all(0) & torch.isfinite(v).all(0)).all(0)
        good = finite & (speed <= self.max_speed)
        if bool(good.all()):
            return
        good, finite, speed = good.cpu().numpy(), finite.cpu().numpy(), speed.cpu().numpy()
        bad = None
        if u.dim() == 3:
            bad = np.flatnonzero(~good)
            first = int(bad[0])
            finite, speed = bool(finite[first]), float(speed[first])
            members = ", ".join(str(b) for b in bad)
            who = (f"batch member {first}: " if len(bad) == 1 else
                   f"batch members {members} (of {u.shape[2]}); member {first}: ")
        else:
            finite, speed, who = bool(finite), float(speed), ""
        what = ("positions or velocities became NaN or inf" if not finite else
                f"a node moves at {speed:.3g} m/s, above max_speed = {self.max_speed:g} m/s")
        raise SimulationError(
            f"{who}the rollout became unstable by step {n} (t = {n * self.dt:.6g} s): {what}. "
            f"The largest stable time step estimated at rest (Scene.stable_dt) is "
            f"{self.stable_dt:.3g} s (dt = {self.dt:g} s); reduce dt, lower the "
            f"pull ratios or the cable/contact stiffness, or raise max_speed if such speeds are "
            f"expected", members=bad)

    def zeros_state(self, nb: int | None = None):
        """The rest state: zero displacement and velocity, ``(3, N)`` or ``(3, N, nb)``."""
        shape = (3, self.N) if nb is None else (3, self.N, nb)
        z = torch.zeros(shape, dtype=self.dtype, device=self.device)
        return z, z.clone()

    # --- rollouts ---------------------------------------------------------------------------
    def rollout(self, p):
        """Node positions ``(T, N, 3)`` at the frame steps, differentiable in `p` ``(C,)`` or
        ``(K, C)``."""
        p = p.to(dtype=self.dtype, device=self.device)
        return _CheckpointedRollout.apply(p, self, False)

    def rollout_batch(self, P):
        """Node positions ``(nb, T, N, 3)`` of nb rollouts advanced together, differentiable in
        `P` ``(nb, C)`` or ``(nb, K, C)``. A batch of one is the rollout of its member."""
        P = P.to(dtype=self.dtype, device=self.device)
        if P.shape[0] == 1:
            return self.rollout(P[0])[None]
        return _CheckpointedRollout.apply(P, self, True)


class _CheckpointedRollout(torch.autograd.Function):
    """Forward without a tape, keeping the states at segment boundaries; backward recomputes one
    segment at a time under a fresh tape and chains the adjoint state backwards. `batched`: `p`
    holds one rollout's pull ratios per leading index, and all advance together."""

    @staticmethod
    def forward(ctx, p, model: TorchFEM, batched: bool):
        u, v = model.zeros_state(p.shape[0] if batched else None)
        boundaries, frames = [], []
        with torch.no_grad():
            for n0, n1 in model.segments:
                boundaries.append((u, v))
                u, v, fr = model.run_segment(u, v, p, n0, n1)
                frames += fr
                model.check_state(u, v, n1)
        ctx.model, ctx.boundaries, ctx.batched = model, boundaries, batched
        ctx.save_for_backward(p)
        if batched:    # (T, 3, N, nb) -> (nb, T, N, 3)
            return model.X0 + torch.stack(frames).permute(3, 0, 2, 1)
        return model.X0 + torch.stack(frames).transpose(1, 2)

    @staticmethod
    def backward(ctx, dX):
        (p,) = ctx.saved_tensors
        model = ctx.model
        gu = gv = None
        dp = torch.zeros_like(p)
        frame_of = model._frame_index

        def frame_grad(k):     # the cotangent of frame k in the state's layout
            return dX[:, k].permute(2, 1, 0) if ctx.batched else dX[k].T

        for s in range(len(model.segments) - 1, -1, -1):
            n0, n1 = model.segments[s]
            u0, v0 = ctx.boundaries[s]
            with torch.enable_grad():
                u0 = u0.detach().requires_grad_(s > 0)
                v0 = v0.detach().requires_grad_(s > 0)
                pl = p.detach().requires_grad_(True)
                u1, v1, fr = model.run_segment(u0, v0, pl, n0, n1)
                steps = [n for n in range(n0 + 1, n1 + 1) if n in frame_of]
                outs = [(u1, gu), (v1, gv)] + [(f, frame_grad(frame_of[n]))
                                               for f, n in zip(fr, steps, strict=True)]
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
        return dp, None, None
