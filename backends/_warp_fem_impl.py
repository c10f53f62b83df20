"""The Warp FEM engine behind :class:`cablegrad.backends.warp_fem.WarpSimulator`.

Imported only when a WarpSimulator is constructed. Every rollout is a batch of B independent
members of one mesh (a single forward is the batch B = 1) that advance together: each kernel is
one launch over B x its threads per step. The rollout is split into checkpoint segments of
``S`` steps that all run on one set of device buffers per batch size (a :class:`Workspace`):
positions and velocities ``(S + 1, B, N)``, forces ``(S, B, N)``. The forward pass keeps only
the state at segment boundaries; the backward pass walks the segments in reverse, reloads each
one's start state, recomputes it and runs its adjoint through a ``wp.Tape`` recorded once per
segment length. The recompute leaves out the segment's last step (the adjoint needs the states
at the start of each step only) and, for the last segment, is skipped altogether where the
buffers still hold that segment from the same forward (a VJP right after its forward). Memory
is therefore boundaries + one segment, whatever the number of steps. On
CUDA every segment (forward, and recompute + adjoint) is one captured CUDA graph; on CPU the
forward segment is a captured Warp CPU graph and the adjoint replays the tape.

The graphs and tapes name fixed buffers, so every evaluation of one batch size runs on the same
ones. What the backward pass needs of one forward and a later forward overwrites -- the
boundary states and the pull ratios -- is copied into that forward's :class:`WarpResiduals`,
and :meth:`WarpEngine.vjp` loads it back into the buffers first; so any number of forwards
(single or batched) may be in flight, their VJPs called in any order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cablegrad.frameworks._warp import quiet_warp

wp = quiet_warp()  # before any kernel is defined: Warp's banner stays out of normal output

from cablegrad.backends import _warp_fem_kernels as K  # noqa: E402
from cablegrad.errors import InputError, SimulationError  # noqa: E402

SHAPE_CODES = {"sphere": K.SPHERE, "cylinder": K.CYLINDER, "box": K.BOX, "capsule": K.CAPSULE,
               "ellipsoid": K.ELLIPSOID, "mesh": K.GRID}
DTYPES = {"float32": wp.float32, "float64": wp.float64}


def default_segment_steps(num_steps: int) -> int:
    """Steps per checkpoint segment when none is given: about sqrt(steps), which balances the
    memory of the boundary states against that of one recomputed segment."""
    return max(1, min(num_steps, int(math.ceil(math.sqrt(num_steps)))))


@dataclass(frozen=True)
class WarpResiduals:
    """What :meth:`WarpEngine.vjp` needs of one forward pass (single or batched).

    **Fields:**

    - `p_shape`: the shape of the pull ratios, ``(C,)`` or ``(K, C)`` (single), ``(B, C)`` or
      ``(B, K, C)`` (batched).
    - `batched`: whether they come from :meth:`WarpEngine.forward_batch`.
    - `keys`: ``(B, K, C)`` pull ratios at the keyframes, in the engine's dtype (B = 1 for a
      single forward).
    - `bx`, `bv`: ``(segments + 1, B, N)`` positions and velocities at the segment boundaries
      (copies: the engine's buffers are reused by the next forward).
    - `token`: identifies this forward to the workspace that ran it (see
      :attr:`Workspace.holds`).
    """

    p_shape: tuple
    batched: bool
    keys: np.ndarray
    bx: wp.array
    bv: wp.array
    token: object = field(default_factory=object, compare=False, repr=False)

    @property
    def num_keys(self) -> int:
        return self.keys.shape[1]

    @property
    def batch_size(self) -> int:
        return self.keys.shape[0]


class Workspace:
    """The device buffers, pull-ratio buffers, graphs and tapes of batches of `B` members.

    **Arguments:**

    - `engine`: the :class:`WarpEngine`.
    - `B`: the number of batch members.
    """

    def __init__(self, engine, B: int):
        vec3, S, N, dev = engine.k["vec3"], engine.S, engine.N, engine.device
        segments, scalar = engine.num_segments, engine.scalar
        self.B = B
        self.xs = wp.zeros((S + 1, B, N), dtype=vec3, device=dev)
        self.vs = wp.zeros((S + 1, B, N), dtype=vec3, device=dev)
        self.fs = wp.zeros((S, B, N), dtype=vec3, device=dev)
        self.bx = wp.zeros((segments + 1, B, N), dtype=vec3, device=dev)
        self.bv = wp.zeros((segments + 1, B, N), dtype=vec3, device=dev)
        self.speed2 = wp.zeros((segments + 1, B), dtype=scalar, device=dev)
        self.bad = wp.zeros((segments + 1, B), dtype=int, device=dev)
        self.segment = wp.zeros(1, dtype=int, device=dev)
        # Every member's rest shape: the state at boundary 0.
        self.x0 = wp.array(np.broadcast_to(engine.X0.astype(engine.np_dtype), (1, B, N, 3)),
                           dtype=vec3, device=dev)
        self.frames = wp.zeros((B, engine.T, N), dtype=vec3, device=dev)
        self.d_frames = wp.zeros((B, engine.T, N), dtype=vec3, device=dev)
        # Adjoint state, carried backwards through every step and segment in place.
        self.adj_x = wp.zeros((B, N), dtype=vec3, device=dev)
        self.adj_v = wp.zeros((B, N), dtype=vec3, device=dev)
        self.adj_f = wp.zeros((B, N), dtype=vec3, device=dev)
        self.graphs: dict = {}
        self.tapes: dict = {}
        self.pulls: dict = {}
        # The token of the forward whose last segment's states the segment buffers still hold
        # (None: none does), so that its VJP need not recompute that segment.
        self.holds: object | None = None

    def arrays(self) -> list:
        return [self.xs, self.vs, self.fs, self.bx, self.bv, self.frames, self.d_frames,
                self.adj_x, self.adj_v, self.adj_f]


class WarpEngine:
    """Buffers, captured graphs and tapes of one scene on one device (see the module docstring).

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` or ``"float64"``.
    - `checkpoint_every`: steps per checkpoint segment (None: :func:`default_segment_steps`).
    - `max_speed`: the stability guard's speed limit (m/s).
    - `graphs`: capture segments as graphs (CUDA graphs on CUDA, Warp CPU graphs on CPU).
    """

    def __init__(self, scene, device: str, dtype: str = "float32", checkpoint_every=None,
                 max_speed: float = 50.0, graphs: bool = True):
        wp.init()
        self.scene = scene
        self.device = wp.get_device(device)
        self.scalar = DTYPES[dtype]
        self.np_dtype = np.float32 if dtype == "float32" else np.float64
        self.k = K.kernels(self.scalar)
        self.max_speed = float(max_speed)
        self.graphs_enabled = bool(graphs)
        sim = scene.simulation
        self.dt = float(sim.dt)
        self.num_steps = sim.num_steps
        self.S = (int(checkpoint_every) if checkpoint_every
                  else default_segment_steps(self.num_steps))
        self.S = min(self.S, self.num_steps)
        self.num_segments = -(-self.num_steps // self.S)
        self.tail = self.num_steps - (self.num_segments - 1) * self.S
        self._build_scene_arrays()
        # One workspace per batch size used, built on first use (B = 1 at once: forward's).
        self._workspaces: dict[int, Workspace] = {}
        self._workspace(1)
        with wp.ScopedDevice(self.device):
            wp.load_module(self.k["forces"].module, device=self.device)

    # ----------------------------------------------------------------------------- setup
    def _arr(self, data, dtype, **kw):
        return wp.array(data, dtype=dtype, device=self.device, **kw)

    def _build_scene_arrays(self):
        scene, sc, k = self.scene, self.np_dtype, self.k
        mesh = scene.robot
        X0 = np.asarray(mesh.nodes, dtype=np.float64)
        tets = np.asarray(mesh.tets, dtype=np.int64)
        self.N, self.M = len(X0), len(tets)
        Dm = np.stack([X0[tets[:, i]] - X0[tets[:, 0]] for i in (1, 2, 3)], axis=2)
        mat = scene.material
        mu, lam = mat.mu, mat.lam
        # The last constant is k_v, the factor of warp.sim's volumetric damping (docs/physics.md,
        # "Damping models"): k_d under damping_model "warp.sim", 0 (the term skipped) otherwise.
        k_v = mat.damping if mat.damping_model == "warp.sim" else 0.0
        self.material = (sc(mu), sc(lam), sc(1.0 + mu / lam - mu / (4.0 * lam)), sc(mat.damping),
                         sc(k_v))
        masses = scene.node_masses()
        inv_mass = np.where(scene.fixed_mask, 0.0, 1.0 / masses)
        self.X0 = X0
        self.tets = self._arr(tets.astype(np.int32), wp.vec4i)
        self.dm_inv = self._arr(np.linalg.inv(Dm).astype(sc), k["mat33"])
        self.volume = self._arr(np.asarray(mesh.rest_volumes, sc), self.scalar)
        self.inv_mass = self._arr(inv_mass.astype(sc), self.scalar)
        self.gravity = k["vec3"](*np.asarray(scene.simulation.gravity, dtype=np.float64))
        self.decay = self.scalar(1.0 / (1.0 + mat.mass_damping * self.dt))

        cm = scene.cable_model
        self.C = cm.num_cables
        H = cm.num_vias
        ends = np.zeros((max(H, 1), 2), np.int32)
        for c in range(self.C):
            lo, hi = cm.via_offsets[c], cm.via_offsets[c + 1]
            ends[lo, 0] = 1
            ends[hi - 1, 1] = 1

        def pad(a, shape, dtype):
            a = np.asarray(a, dtype=dtype)
            return a if len(a) else np.zeros(shape, dtype)

        self.num_map = len(cm.map_nodes)
        self.map_node = self._arr(pad(cm.map_nodes, (1,), np.int32), int)
        self.map_via = self._arr(pad(cm.map_vias, (1,), np.int32), int)
        self.map_w = self._arr(pad(cm.map_weights, (1,), sc), self.scalar)
        self.via_nodes = self._arr(pad(cm.via_nodes, (1, 4), np.int32), wp.vec4i)
        self.via_w = self._arr(pad(cm.via_weights, (1, 4), sc), k["vec4"])
        self.via_cable = self._arr(pad(cm.via_cable, (1,), np.int32), int)
        self.via_end = self._arr(ends, wp.vec2i)
        self.cable_k = self._arr(pad(cm.stiffness, (1,), sc), self.scalar)
        self.cable_b = self._arr(pad(cm.damping, (1,), sc), self.scalar)

        self._build_contact()
        frame_at = np.full(self.num_steps + 1, -1, np.int32)
        frame_at[scene.simulation.frame_steps] = np.arange(len(scene.simulation.frame_steps))
        self.T = len(scene.simulation.frame_steps)
        self.frame_at = self._arr(frame_at, int)

    def _build_contact(self):
        sc = self.np_dtype
        kinds, centers, rots, sizes, pars, grids, values = [], [], [], [], [], [], []
        offset = 0
        for obj in self.scene.objects:
            if not obj.contact.enabled:
                continue
            s, c = obj.shape, obj.contact
            # Shapes without a closed-form SDF (mesh, egg) go through the grid (physics.md).
            kind = SHAPE_CODES[s.kind] if s.analytic_sdf else K.GRID
            spacing = 0.0
            grid = (0, 0, 0, 0)
            center, rot = np.asarray(s.center, float), np.asarray(s.rotation, float)
            if kind == K.SPHERE:
                size = (s.radius, 0.0, 0.0)
            elif kind in (K.CYLINDER, K.CAPSULE):
                size = (s.radius, s.length, 0.0)
            elif kind == K.BOX:
                size = tuple(np.asarray(s.extents, float))
            elif kind == K.ELLIPSOID:
                size = tuple(np.asarray(s.radii, float))
            else:
                bounds = obj.mesh().bounds
                spacing = min(0.002, float(np.min(bounds[1] - bounds[0])) / 40.0)
                origin, spacing, vals = obj.sdf_grid(spacing, padding=0.01)
                size = tuple(np.asarray(origin, float))
                center, rot = np.zeros(3), np.eye(3)  # the grid lives in the world frame
                grid = (offset, *vals.shape)
                values.append(np.asarray(vals, float).ravel())
                offset += vals.size
            kinds.append(kind)
            centers.append(center)
            rots.append(rot)
            sizes.append(size)
            pars.append((c.stiffness, c.damping, c.friction, c.friction_velocity, c.margin,
                         spacing))
            grids.append(grid)
        self.num_contacts = len(kinds)
        k = self.k
        if not kinds:
            kinds, centers, rots, sizes = [0], [np.zeros(3)], [np.eye(3)], [(0.0, 0.0, 0.0)]
            pars, grids = [(0.0,) * 6], [(0, 0, 0, 0)]
        self.c_kind = self._arr(np.asarray(kinds, np.int32), int)
        self.c_center = self._arr(np.asarray(centers, sc), k["vec3"])
        self.c_rot = self._arr(np.asarray(rots, sc), k["mat33"])
        self.c_size = self._arr(np.asarray(sizes, sc), k["vec3"])
        self.c_par = self._arr(np.asarray(pars, sc), self.scalar)
        self.c_grid = self._arr(np.asarray(grids, np.int32), wp.vec4i)
        self.grid_values = self._arr(np.concatenate(values).astype(sc) if values
                                     else np.zeros(1, sc), self.scalar)

    def _workspace(self, B: int) -> Workspace:
        if B not in self._workspaces:
            self._workspaces[B] = Workspace(self, B)
        return self._workspaces[B]

    def memory_bytes(self) -> int:
        """Device bytes held by the rollout buffers (segment, boundaries, frames, adjoints) of
        every batch size used so far."""
        return int(sum(a.capacity for w in self._workspaces.values() for a in w.arrays()))

    # ----------------------------------------------------------------------------- kernels
    def _pull_buffer(self, w: Workspace, num_keys: int):
        if num_keys not in w.pulls:
            w.pulls[num_keys] = wp.zeros((w.B, num_keys, max(self.C, 1)), dtype=self.scalar,
                                         device=self.device, requires_grad=True)
        return w.pulls[num_keys]

    def _force_inputs(self, x, v, row, j, segment, segment_steps, p, num_keys, *, elastic=True,
                      cables=True, contact=True, f):
        duration = self.scene.simulation.duration
        key_rate = (num_keys - 1) / duration if num_keys > 1 else 0.0
        return [x, v, row, j, segment, segment_steps, self.scalar(self.dt),
                self.M if elastic else 0, self.tets, self.dm_inv, self.volume, *self.material,
                self.num_map if cables else 0, self.map_node, self.map_via, self.map_w,
                self.via_nodes, self.via_w, self.via_cable, self.via_end, self.cable_k,
                self.cable_b, p, num_keys, self.scalar(key_rate),
                self.N * self.num_contacts if contact else 0, self.inv_mass, self.c_kind,
                self.c_center, self.c_rot, self.c_size, self.c_par, self.c_grid,
                self.grid_values, f]

    def _launch_steps(self, w: Workspace, steps: int, num_keys: int):
        p = self._pull_buffer(w, num_keys)
        dim = w.B * (self.M + self.num_map + self.N * self.num_contacts)
        for j in range(steps):
            wp.launch(self.k["forces"], dim=dim, device=self.device,
                      inputs=self._force_inputs(w.xs, w.vs, j, j, w.segment, self.S, p,
                                                num_keys, f=w.fs))
            wp.launch(self.k["integrate"], dim=w.B * self.N, device=self.device,
                      inputs=[w.xs, w.vs, w.fs, j, w.segment, self.S, self.scalar(self.dt),
                              self.decay, self.inv_mass, self.gravity, self.frame_at,
                              w.frames])

    def _start_segment(self, w: Workspace):
        w.fs.zero_()
        wp.launch(self.k["load_state"], dim=w.B * self.N, device=self.device,
                  inputs=[w.bx, w.bv, w.segment, w.xs, w.vs])

    def _forward_segment(self, w: Workspace, steps: int, num_keys: int):
        self._start_segment(w)
        self._launch_steps(w, steps, num_keys)
        wp.launch(self.k["store_state"], dim=w.B * self.N, device=self.device,
                  inputs=[w.xs, w.vs, steps, w.segment, w.bx, w.bv, w.speed2, w.bad])
        wp.launch(self.k["shift_segment"], dim=1, device=self.device, inputs=[w.segment, 1])

    def _tape(self, w: Workspace, steps: int, num_keys: int):
        """The tape of one segment of `steps` steps: one recorded reverse function per step,
        built once per workspace; they name the workspace's fixed segment buffers, so the tape
        replays for every segment of that length."""
        key = (steps, num_keys)
        if key not in w.tapes:
            tape = wp.Tape()
            for j in range(steps):
                tape.record_func(backward=self._step_adjoint(w, j, num_keys), arrays=[])
            w.tapes[key] = tape
        return w.tapes[key]

    def _step_adjoint(self, w: Workspace, j: int, num_keys: int):
        """The reverse of step j of a segment: a function replaying three launches (prepared
        launch objects on CPU, where Python's launch overhead would matter; plain launches on
        CUDA, where they are captured into the segment's graph)."""
        k, N, B, dev = self.k, self.N, w.B, self.device
        record = not self.device.is_cuda
        aux_dim = self.num_map + N * self.num_contacts
        p = self._pull_buffer(w, num_keys)
        row = slice(j, j + 1)
        aux_inputs = self._force_inputs(w.xs[row], w.vs[row], 0, j, w.segment, self.S,
                                        p, num_keys, elastic=False, f=w.fs[row])
        adjoints = {0: w.adj_x.reshape((1, B, N)), 1: w.adj_v.reshape((1, B, N)),
                    len(aux_inputs) - 1: w.adj_f.reshape((1, B, N))}
        adjoints[next(i for i, a in enumerate(aux_inputs) if a is p)] = p.grad
        aux_adj = [adjoints.get(i, type(a)(0) if isinstance(a, self.scalar) else None)
                   for i, a in enumerate(aux_inputs)]

        def launches(record):
            out = [wp.launch(k["integrate_adjoint"], dim=B * N, device=dev, record_cmd=record,
                             inputs=[j, w.segment, self.S, self.scalar(self.dt),
                                     self.decay, self.inv_mass, self.frame_at, w.d_frames,
                                     w.adj_x, w.adj_v, w.adj_f]),
                   wp.launch(k["elastic_adjoint"], dim=B * self.M, device=dev,
                             record_cmd=record,
                             inputs=[w.xs, w.vs, j, self.tets, self.dm_inv, self.volume,
                                     *self.material, w.adj_f, w.adj_x, w.adj_v])]
            if aux_dim:
                # Warp's generated adjoint of the cable and contact threads of `forces`.
                out.append(wp.launch(k["forces"], dim=B * aux_dim, device=dev,
                                     inputs=aux_inputs, adj_inputs=aux_adj, adjoint=True,
                                     record_cmd=record))
            return out

        if record:
            prepared = []

            def replay():
                if not prepared:
                    prepared.extend(launches(True))   # recording a launch does not run it
                for launch in prepared:
                    launch.launch()
            return replay
        return lambda: launches(False)

    def _run(self, w: Workspace, key, ops):
        """Run `ops` through a graph of `w` captured on first use (or directly if graphs are
        off)."""
        if not self.graphs_enabled:
            ops()
            return
        graph = w.graphs.get(key)
        if graph is None:
            with wp.ScopedCapture(device=self.device) as capture:
                ops()
            graph = w.graphs[key] = capture.graph
        wp.capture_launch(graph)

    # ----------------------------------------------------------------------------- rollout
    def forward(self, p: np.ndarray):
        """Roll out with pull ratios `p` (checked, float64, ``(C,)`` or ``(K, C)``).

        **Returns:** ``(X, residuals)``: the frames as a ``(T, N, 3)`` warp array and the
        :class:`WarpResiduals` of this rollout.
        """
        keys = np.array(p[None] if p.ndim == 1 else p, dtype=self.np_dtype)
        w, residuals = self._rollout(keys[None], tuple(p.shape), batched=False)
        return wp.clone(w.frames[0]).view(self.scalar), residuals

    def forward_batch(self, P: np.ndarray):
        """Roll out B members at once with pull ratios `P` (checked, float64, ``(B, C)`` or
        ``(B, K, C)``).

        **Returns:** ``(X, residuals)``: the frames as a ``(B, T, N, 3)`` warp array and the
        :class:`WarpResiduals` of this rollout.
        """
        keys = np.array(P[:, None] if P.ndim == 2 else P, dtype=self.np_dtype)
        w, residuals = self._rollout(keys, tuple(P.shape), batched=True)
        return wp.clone(w.frames).view(self.scalar), residuals

    def _rollout(self, keys: np.ndarray, p_shape: tuple, batched: bool):
        """Run every segment of the batch with keyframe pull ratios `keys` ``(B, K, C)``.

        **Returns:** ``(workspace, residuals)``; the frames are in ``workspace.frames``.
        """
        B, num_keys = keys.shape[:2]
        w = self._workspace(B)
        w.holds = None
        self._load_pull_ratios(w, keys)
        w.bx[0:1].assign(w.x0)
        w.bv.zero_()
        w.speed2.zero_()
        w.bad.zero_()
        w.segment.zero_()
        w.frames.zero_()
        check_every = 1 if self.device.is_cpu else 32
        checked = 0
        for b in range(self.num_segments):
            steps = self.S if b < self.num_segments - 1 else self.tail
            self._run(w, ("fwd", steps, num_keys),
                      lambda steps=steps: self._forward_segment(w, steps, num_keys))
            if (b + 1) % check_every == 0:
                self._check_guard(w, checked + 1, b + 1, batched)
                checked = b + 1
        self._check_guard(w, checked + 1, self.num_segments, batched)
        residuals = WarpResiduals(p_shape, batched, keys, wp.clone(w.bx), wp.clone(w.bv))
        w.holds = residuals.token
        return w, residuals

    def _load_pull_ratios(self, w: Workspace, keys: np.ndarray):
        """Put the ``(B, K, C)`` keyframe pull ratios into the pull buffer the graphs read."""
        if self.C:
            self._pull_buffer(w, keys.shape[1]).assign(keys)

    def _check_guard(self, w: Workspace, first: int, last: int, batched: bool):
        """Raise :class:`SimulationError` if a member's state at a boundary in ``[first,
        last]`` is non-finite or faster than `max_speed`, naming the first such boundary (and,
        in a batch, the members unstable there)."""
        if last < first:
            return
        speed2 = w.speed2[first:last + 1].numpy()
        bad = w.bad[first:last + 1].numpy()
        hits = (bad != 0) | ~(speed2 <= self.max_speed ** 2)
        rows = np.nonzero(hits.any(axis=1))[0]
        if not len(rows):
            return
        row = int(rows[0])
        members = np.nonzero(hits[row])[0]
        member = int(members[0])
        b = first + row
        step = min(b * self.S, self.num_steps)
        what = ("NaN or inf in the state" if bad[row, member] else
                f"a node moving at {math.sqrt(float(speed2[row, member])):.3g} m/s "
                f"(max_speed = {self.max_speed:g} m/s)")
        who = ""
        if batched:
            who = f"batch member {member}: "
            if len(members) > 1:
                what += (f"; batch members {', '.join(str(int(m)) for m in members)} are "
                         f"unstable by then")
        raise SimulationError(
            f"{who}the rollout became unstable by step {step} (t = {step * self.dt:.6g} s): "
            f"{what}. The time step is {self.dt:g} s; the largest stable time step is estimated "
            f"at {self.scene.stable_dt():.3g} s (Scene.stable_dt, at rest). Reduce "
            f"[simulation] dt, lower the pull ratios or stiffnesses, or raise max_speed if the "
            f"motion is genuinely that fast", members=members if batched else None)

    def vjp(self, residuals: WarpResiduals, dX):
        """The gradient of ``sum(dX * X)`` with respect to the pull ratios of the forward that
        returned `residuals` (``dX`` ``(T, N, 3)``)."""
        self._check_residuals(residuals, batched=False)
        return self._adjoint(residuals, self._frames_cotangent(dX, batch=None))

    def vjp_batch(self, residuals: WarpResiduals, dX):
        """The gradient of ``sum(dX * X)`` with respect to the pull ratios ``(B, ...)`` of the
        forward_batch that returned `residuals` (``dX`` ``(B, T, N, 3)``)."""
        self._check_residuals(residuals, batched=True)
        return self._adjoint(residuals, self._frames_cotangent(dX, batch=residuals.batch_size))

    def _check_residuals(self, residuals, batched: bool):
        call = "forward_batch(P)" if batched else "forward(p)"
        if not isinstance(residuals, WarpResiduals):
            raise InputError(f"residuals must be what {call} returned beside X, got "
                             f"{type(residuals).__name__}")
        if residuals.batched != batched:
            raise InputError(f"residuals must be what {call} returned beside X; these come from "
                             f"{'forward_batch' if residuals.batched else 'forward'}: pass them "
                             f"to {'vjp_batch' if residuals.batched else 'vjp'}")
        bx = residuals.bx
        if (bx.shape[0], bx.shape[2]) != (self.num_segments + 1, self.N) or \
                bx.dtype != self.k["vec3"] or bx.device != self.device:
            raise InputError("these residuals come from a forward of another simulator (a "
                             "different mesh, checkpoint segment length, dtype or device)")

    def _adjoint(self, residuals: WarpResiduals, d_frames):
        """Load `residuals` and the ``(B, T, N)`` frame cotangent `d_frames` into the buffers,
        then recompute every segment and run its adjoint, last first. The last segment is not
        recomputed where the buffers still hold it from that forward (the VJP right after its
        forward: the recompute would give the very same states).

        **Returns:** ``dl/dp`` as a warp array of shape ``residuals.p_shape``.
        """
        num_keys = residuals.num_keys
        w = self._workspace(residuals.batch_size)
        w.d_frames.assign(d_frames)
        self._load_pull_ratios(w, residuals.keys)
        w.bx.assign(residuals.bx)
        w.bv.assign(residuals.bv)
        pbuf = self._pull_buffer(w, num_keys)
        pbuf.grad.zero_()
        w.adj_x.zero_()
        w.adj_v.zero_()
        resident = w.holds is residuals.token
        for b in reversed(range(self.num_segments)):
            steps = self.S if b < self.num_segments - 1 else self.tail
            w.segment.fill_(b)
            tape = self._tape(w, steps, num_keys)
            if resident and b == self.num_segments - 1:
                if self.device.is_cuda:
                    self._run(w, ("adj", steps, num_keys), tape.backward)
                else:
                    tape.backward()
                continue

            def recompute(steps=steps):
                # The adjoint of step j reads the state at j only: the segment's last step,
                # whose result is the next boundary, is not recomputed.
                self._start_segment(w)
                self._launch_steps(w, steps - 1, num_keys)

            if self.device.is_cuda:
                # Recompute and adjoint of the segment as one CUDA graph.
                def ops(recompute=recompute, tape=tape):
                    recompute()
                    tape.backward()

                self._run(w, ("bwd", steps, num_keys), ops)
            else:
                self._run(w, ("rec", steps, num_keys), recompute)
                tape.backward()
        # The buffers now hold segment 0 of this forward: its last one where that is the only one.
        w.holds = residuals.token if self.num_segments == 1 else None
        dp = pbuf.grad if self.C else wp.zeros((w.B, num_keys, 0), dtype=self.scalar,
                                               device=self.device)
        return wp.clone(dp).reshape(residuals.p_shape)

    def _frames_cotangent(self, dX, batch: int | None):
        """`dX` as a ``(B, T, N)`` vec3 warp array on this device (B = 1 where `batch` is None:
        a single forward's ``(T, N, 3)`` cotangent), checked."""
        from cablegrad.frameworks import framework_of, to_numpy

        B = 1 if batch is None else batch
        shape = (self.T, self.N, 3) if batch is None else (batch, self.T, self.N, 3)
        vec3 = self.k["vec3"]
        if framework_of(dX) == "warp" and dX.device == self.device and dX.is_contiguous:
            if dX.dtype == vec3 and dX.shape == shape[:-1]:
                return dX.reshape((B, self.T, self.N))
            if dX.dtype == self.scalar and dX.shape == shape:
                return dX.view(vec3).reshape((B, self.T, self.N))
        arr = np.asarray(to_numpy(dX))
        if arr.shape != shape:
            if batch is None:
                raise InputError(f"dX has shape {arr.shape}; expected {shape} (frames, nodes, "
                                 f"3), the shape of forward's output")
            raise InputError(f"dX has shape {arr.shape}; expected {shape} (members, frames, "
                             f"nodes, 3), the shape of forward_batch's output")
        finite = np.isfinite(arr).reshape(B, -1).all(axis=1)
        if not finite.all():
            where = "" if batch is None else f" (batch member {int(np.argmin(finite))})"
            raise InputError(f"dX contains NaN or inf{where}; pass a finite gradient")
        return wp.array(np.ascontiguousarray(arr, dtype=self.np_dtype).reshape(
            B, self.T, self.N, 3), dtype=vec3, device=self.device)

    # ----------------------------------------------------------------------------- diagnostics
    def node_forces(self, x, v, p: np.ndarray, step: int = 0,
                    terms=("elastic", "cables", "contact")) -> np.ndarray:
        """The force on every node ``(N, 3)`` (fixed nodes included) for positions and
        velocities `x`, `v` at step `step`, from the chosen `terms`, computed by the very kernel
        the rollout uses."""
        vec3 = self.k["vec3"]
        keys = p[None] if p.ndim == 1 else p
        pbuf = wp.array(np.asarray(keys if self.C else np.zeros((len(keys), 1)),
                                   self.np_dtype)[None], dtype=self.scalar, device=self.device)
        xa = wp.array(np.asarray(x, self.np_dtype)[None, None], dtype=vec3, device=self.device)
        va = wp.array(np.asarray(v, self.np_dtype)[None, None], dtype=vec3, device=self.device)
        f = wp.zeros((1, 1, self.N), dtype=vec3, device=self.device)
        seg = wp.array(np.array([step], np.int32), dtype=int, device=self.device)
        chosen = dict(elastic="elastic" in terms, cables="cables" in terms,
                      contact="contact" in terms)
        # Only the chosen terms' threads: `forces` splits its threads into batch members by
        # their count.
        dim = ((self.M if chosen["elastic"] else 0) + (self.num_map if chosen["cables"] else 0)
               + (self.N * self.num_contacts if chosen["contact"] else 0))
        if dim:
            wp.launch(self.k["forces"], dim=dim, device=self.device,
                      inputs=self._force_inputs(xa, va, 0, 0, seg, 1, pbuf, len(keys), **chosen,
                                                f=f))
        return f.numpy()[0, 0].astype(np.float64)


def check_stable_dt(scene) -> None:
    """Reject a scene whose time step exceeds the explicit stability estimate
    (:meth:`cablegrad.Scene.check_time_step`), unless ``[simulation] enforce_stable_dt`` is
    false; the guard of every rollout still stops one that diverges."""
    scene.check_time_step()
