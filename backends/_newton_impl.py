"""Newton and Warp code of the ``newton`` simulator (imported only when it is constructed)."""

from __future__ import annotations

from dataclasses import dataclass

from cablegrad.frameworks._warp import quiet_warp

wp = quiet_warp()  # before newton defines its kernels: Warp's banner stays out of the output

import newton  # noqa: E402
import numpy as np  # noqa: E402

from cablegrad.errors import InputError, SceneError, SimulationError  # noqa: E402
from cablegrad.frameworks import framework_of, to_framework, to_numpy  # noqa: E402


@wp.func
def _embed(x: wp.array[wp.vec3], nodes: wp.array2d[wp.int32], weights: wp.array2d[wp.float32],
           i: int):
    """h_i = sum_j W_ij x_j over the four nodes of via point i's rest tetrahedron."""
    return (weights[i, 0] * x[nodes[i, 0]] + weights[i, 1] * x[nodes[i, 1]]
            + weights[i, 2] * x[nodes[i, 2]] + weights[i, 3] * x[nodes[i, 3]])


@wp.kernel
def cable_forces(
    x: wp.array[wp.vec3],
    v: wp.array[wp.vec3],
    pull: wp.array2d[wp.float32],
    step_base: wp.array[wp.int32],
    step_local: int,
    dt: wp.float64,
    key_interval: wp.float64,
    num_keys: int,
    via_nodes: wp.array2d[wp.int32],
    via_weights: wp.array2d[wp.float32],
    via_cable: wp.array[wp.int32],
    via_prev: wp.array[wp.int32],
    via_next: wp.array[wp.int32],
    stiffness: wp.array[wp.float32],
    damping: wp.array[wp.float32],
    map_nodes: wp.array[wp.int32],
    map_vias: wp.array[wp.int32],
    map_weights: wp.array[wp.float32],
    f: wp.array[wp.vec3],
):
    """One thread per entry of the force map M: the via-point force f_i of docs/physics.md
    "Cables", recomputed from the (at most two) intervals touching via point i, times M's
    weight, added to the node's force. One launch per step and no intermediate arrays: the map
    has a few hundred entries, so recomputing f_i per entry is cheaper than extra launches."""
    e = wp.tid()
    i = map_vias[e]
    c = via_cable[i]
    # Pull ratio at t_n = n dt, linear between keyframes t_k = k key_interval.
    p = pull[0, c]
    if num_keys > 1:
        u = wp.float64(step_base[0] + step_local) * dt / key_interval
        k = wp.min(int(wp.floor(u)), num_keys - 2)
        w = wp.float32(u - wp.float64(k))
        p = (1.0 - w) * pull[k, c] + w * pull[k + 1, c]
    pk = p * stiffness[c]
    h = _embed(x, via_nodes, via_weights, i)
    fi = -damping[c] * _embed(v, via_nodes, via_weights, i)
    b = via_next[i]
    if b >= 0:
        fi = fi + pk * (_embed(x, via_nodes, via_weights, b) - h)
    a = via_prev[i]
    if a >= 0:
        fi = fi - pk * (h - _embed(x, via_nodes, via_weights, a))
    wp.atomic_add(f, map_nodes[e], map_weights[e] * fi)


@wp.kernel
def segment_speed(v: wp.array[wp.vec3], seg: int, out: wp.array[wp.float32]):
    """out[seg] = the largest node speed, +inf if any velocity is NaN or inf."""
    i = wp.tid()
    s = wp.length(v[i])
    if not wp.isfinite(s):
        s = wp.inf
    wp.atomic_max(out, seg, s)


def build_model(scene, device: str):
    """The Newton ``Model`` of the scene's robot: particles with the scene's lumped masses (0 for
    fixed nodes) and one soft tetrahedron per element, with k_mu = mu, k_lambda = lambda,
    k_damp = k_d."""
    mesh, mat = scene.robot, scene.material
    masses = scene.node_masses()
    masses[scene.fixed_mask] = 0.0
    builder = newton.ModelBuilder(gravity=tuple(float(g) for g in scene.simulation.gravity))
    n = mesh.num_nodes
    # Radius 0: no particle hash grid, so no particle-particle contact (not part of the physics).
    builder.add_particles([tuple(map(float, x)) for x in mesh.nodes], [(0.0, 0.0, 0.0)] * n,
                          masses.tolist(), radius=[0.0] * n)
    # add_tetrahedron rather than add_soft_mesh: add_soft_mesh also adds zero-stiffness surface
    # triangles and edges (for Newton's collision), which cost a kernel per step and do nothing.
    for tet in mesh.tets:
        builder.add_tetrahedron(int(tet[0]), int(tet[1]), int(tet[2]), int(tet[3]),
                                k_mu=mat.mu, k_lambda=mat.lam, k_damp=mat.damping)
    if builder.tet_count != mesh.num_tets:
        raise SceneError(f"Newton dropped {mesh.num_tets - builder.tet_count} of "
                         f"{mesh.num_tets} tetrahedra of the robot as inverted or degenerate; "
                         f"fix the mesh's orientation")
    model = builder.finalize(device=device, requires_grad=False)
    model.particle_grid = None
    return model


@dataclass(frozen=True)
class NewtonResiduals:
    """What :meth:`NewtonRollout.vjp` needs of one forward pass.

    **Fields:**

    - `p_shape`: the shape of the pull ratios, ``(C,)`` or ``(K, C)``.
    - `keys`: ``(K, C)`` float32 pull ratios at the keyframes (a copy: the pull buffer is
      shared by every forward).
    - `ckpt_q`, `ckpt_qd`: ``(segments * N,)`` positions and velocities at each segment's
      start (allocated by that forward).
    """

    p_shape: tuple
    keys: np.ndarray
    ckpt_q: wp.array
    ckpt_qd: wp.array


class NewtonRollout:
    """Forward rollouts with checkpoints, and their VJP by segment recomputation on a tape.

    **Arguments:** the scene, the device, and the simulator's options as checked by
    :class:`cablegrad.backends.newton_plugin.NewtonOptions`.
    """

    def __init__(self, scene, device: str, *, checkpoint_every: int = 200,
                 max_speed: float = 50.0, graphs: bool = True):
        if any(o.contact.enabled for o in scene.objects):
            names = [o.name for o in scene.objects if o.contact.enabled]
            raise InputError(
                f"simulator 'newton' does not model contact, but scene {scene.name!r} enables "
                f"it for object(s) {names}; set contact.enabled = false for them or use the "
                f"'warp' or 'torch' simulator")
        if scene.material.mass_damping:
            raise InputError(
                f"simulator 'newton' has no mass-proportional damping, but scene {scene.name!r} "
                f"sets material.mass_damping = {scene.material.mass_damping:g} 1/s; set it to 0 or "
                f"use the 'warp' or 'torch' simulator")
        sim = scene.simulation
        scene.check_time_step()  # the same refusal (and opt-out) as every simulator
        self.scene, self.device = scene, device
        self.dt = float(sim.dt)
        self.max_speed = float(max_speed)
        self.num_nodes = scene.robot.num_nodes
        self.frame_steps = sim.frame_steps.astype(np.int64)
        self.last_step = int(self.frame_steps[-1])
        self.duration = float(sim.duration)
        self.use_graph = bool(graphs) and wp.get_device(device).is_cuda
        self._graphs = {}
        self._pull: dict[int, wp.array] = {}   # number of keyframes -> pull-ratio buffer
        with wp.ScopedDevice(device):
            self.model = build_model(scene, device)
            self.solver = newton.solvers.SolverSemiImplicit(self.model, enable_tri_contact=False)
            self.control = self.model.control()
            self._upload_cables(scene.cable_model)
            self.step_base = wp.zeros(1, dtype=wp.int32)
        # Segment boundaries: every checkpoint_every steps and every frame step.
        bounds = set(range(0, self.last_step, checkpoint_every)) | {0, self.last_step}
        bounds |= set(int(s) for s in self.frame_steps)
        self.bounds = np.array(sorted(bounds), dtype=np.int64)
        self.segment_len = int(np.diff(self.bounds).max())
        self._fwd_states = None
        self._tape_states = None

    # -- setup -----------------------------------------------------------------------------

    def _upload_cables(self, cm):
        H = cm.num_vias
        prev = np.full(H, -1, np.int32)
        nxt = np.full(H, -1, np.int32)
        for a, b in zip(cm.interval_a, cm.interval_b, strict=True):
            if nxt[a] >= 0 or prev[b] >= 0:
                raise SceneError("newton simulator: a via point belongs to more than one interval "
                                 "on one side; cables must be simple chains of via points")
            nxt[a], prev[b] = b, a
        i32, f32 = np.int32, np.float32
        self.num_cables = cm.num_cables
        self.num_map = len(cm.map_nodes)
        self.cable_arrays = [
            wp.array(cm.via_nodes.astype(i32), dtype=wp.int32),
            wp.array(cm.via_weights.astype(f32), dtype=wp.float32),
            wp.array(cm.via_cable.astype(i32), dtype=wp.int32),
            wp.array(prev, dtype=wp.int32), wp.array(nxt, dtype=wp.int32),
            wp.array(cm.stiffness.astype(f32), dtype=wp.float32),
            wp.array(cm.damping.astype(f32), dtype=wp.float32),
            wp.array(cm.map_nodes.astype(i32), dtype=wp.int32),
            wp.array(cm.map_vias.astype(i32), dtype=wp.int32),
            wp.array(cm.map_weights.astype(f32), dtype=wp.float32),
        ]

    def _states(self, count: int, requires_grad: bool):
        return [self.model.state(requires_grad=requires_grad) for _ in range(count)]

    # -- one step --------------------------------------------------------------------------

    def _key_interval(self, num_keys: int) -> float:
        return self.duration / (num_keys - 1) if num_keys > 1 else 1.0

    def _cable_inputs(self, x, v, pull, step_local: int):
        num_keys = pull.shape[0]
        return [x, v, pull, self.step_base, step_local, wp.float64(self.dt),
                wp.float64(self._key_interval(num_keys)), num_keys, *self.cable_arrays]

    def _step(self, s_in, s_out, pull, step_local: int):
        """Zero s_in's forces, add the cable forces at step base + step_local (pull ratios at
        the ``pull.shape[0]`` keyframes), then Newton's elastic forces and semi-implicit Euler
        into s_out."""
        s_in.particle_f.zero_()
        if self.num_map:
            wp.launch(cable_forces, dim=self.num_map,
                      inputs=self._cable_inputs(s_in.particle_q, s_in.particle_qd, pull,
                                                step_local),
                      outputs=[s_in.particle_f], device=self.device)
        self.solver.step(s_in, s_out, self.control, None, self.dt)

    def _advance(self, pull, steps: int):
        """`steps` steps from self._fwd_states[0] (no tape). Returns the state holding the end."""
        a, b = self._fwd_states
        for j in range(steps):
            self._step(a, b, pull, j)
            a, b = b, a
        return a

    def _advance_segment(self, pull, steps: int):
        if not self.use_graph:
            return self._advance(pull, steps)
        key = (steps, pull.ptr, pull.shape[0])
        if key not in self._graphs:
            if not self._graphs:
                # One uncaptured step on scratch states loads every module the step needs, so the
                # capture need not force-load all of Newton's modules.
                scratch = self._states(2, requires_grad=False)
                self._step(scratch[0], scratch[1], pull, 0)
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                end = self._advance(pull, steps)
            self._graphs[key] = (capture.graph, end)
        graph, end = self._graphs[key]
        wp.capture_launch(graph)
        return end

    def cable_node_forces(self, x: np.ndarray, v: np.ndarray, p: np.ndarray, step: int = 0):
        """The cable kernel alone: node forces ``(N, 3)`` at positions `x`, velocities `v` and
        pull ratios `p` (``(C,)`` or ``(K, C)``, evaluated at time ``step * dt``)."""
        with wp.ScopedDevice(self.device):
            pull = self._set_pull(self._keys(np.asarray(p, dtype=np.float64)))
            state = self.model.state()
            state.particle_q.assign(np.asarray(x, dtype=np.float32))
            state.particle_qd.assign(np.asarray(v, dtype=np.float32))
            state.particle_f.zero_()
            self.step_base.fill_(int(step))
            if self.num_map:
                wp.launch(cable_forces, dim=self.num_map,
                          inputs=self._cable_inputs(state.particle_q, state.particle_qd, pull, 0),
                          outputs=[state.particle_f])
            return state.particle_f.numpy()

    # -- forward ---------------------------------------------------------------------------

    @staticmethod
    def _keys(p: np.ndarray) -> np.ndarray:
        """``(K, C)`` float32 keyframe pull ratios (a copy) of `p` ``(C,)`` or ``(K, C)``."""
        return np.array(p[None, :] if p.ndim == 1 else p, dtype=np.float32)

    def _set_pull(self, keys: np.ndarray):
        """Load `keys` ``(K, C)`` into the pull buffer of K keyframes (one per K, so that the
        captured graphs that read it stay valid) and return the buffer."""
        pull = self._pull.get(len(keys))
        if pull is None:
            pull = self._pull[len(keys)] = wp.array(keys, dtype=wp.float32, device=self.device,
                                                    requires_grad=True)
        else:
            pull.assign(keys)
        return pull

    def forward(self, p: np.ndarray):
        """Roll out with pull ratios `p` (checked, ``(C,)`` or ``(K, C)``).

        **Returns:** ``(X, residuals)``: ``(T, N, 3)`` float32 frames and the
        :class:`NewtonResiduals` of this rollout.
        """
        N, dev = self.num_nodes, self.device
        keys = self._keys(p)
        with wp.ScopedDevice(dev):
            pull = self._set_pull(keys)
            if self._fwd_states is None:
                self._fwd_states = self._states(2, requires_grad=False)
            s0 = self._fwd_states[0]
            wp.copy(s0.particle_q, self.model.particle_q)
            wp.copy(s0.particle_qd, self.model.particle_qd)
            n_seg = len(self.bounds) - 1
            ckpt_q = wp.empty(n_seg * N, dtype=wp.vec3)
            ckpt_qd = wp.empty(n_seg * N, dtype=wp.vec3)
            T = len(self.frame_steps)
            frames = wp.empty(T * N, dtype=wp.vec3)
            speeds = wp.zeros(n_seg, dtype=wp.float32)
            frame_of = {int(s): k for k, s in enumerate(self.frame_steps)}
            for seg in range(n_seg):
                n0, n1 = int(self.bounds[seg]), int(self.bounds[seg + 1])
                wp.copy(ckpt_q, self._fwd_states[0].particle_q, dest_offset=seg * N, count=N)
                wp.copy(ckpt_qd, self._fwd_states[0].particle_qd, dest_offset=seg * N, count=N)
                self.step_base.fill_(n0)
                end = self._advance_segment(pull, n1 - n0)
                if end is not self._fwd_states[0]:
                    # Keep the segment's end in slot 0, where the next segment (and its graph)
                    # starts.
                    wp.copy(self._fwd_states[0].particle_q, end.particle_q)
                    wp.copy(self._fwd_states[0].particle_qd, end.particle_qd)
                s = self._fwd_states[0]
                wp.launch(segment_speed, dim=N, inputs=[s.particle_qd, seg, speeds])
                if n1 in frame_of:
                    wp.copy(frames, s.particle_q, dest_offset=frame_of[n1] * N, count=N)
            self._check_speeds(speeds.numpy())
        residuals = NewtonResiduals(tuple(p.shape), keys, ckpt_q, ckpt_qd)
        return frames.reshape((T, N)).view(wp.float32), residuals

    def _check_speeds(self, speeds: np.ndarray):
        bad = np.nonzero(~(speeds <= self.max_speed))[0]
        if len(bad):
            seg = int(bad[0])
            step = int(self.bounds[seg + 1])
            what = ("NaN or inf" if not np.isfinite(speeds[seg])
                    else f"a node speed of {speeds[seg]:.3g} m/s (max_speed {self.max_speed})")
            raise SimulationError(
                f"newton simulation of scene {self.scene.name!r} became unstable by step {step} "
                f"(t = {step * self.dt:.6g} s): {what}; the stable time step estimate is "
                f"{self.scene.stable_dt():.3g} s (dt = {self.dt:.3g} s): lower dt or the pull "
                f"ratios")

    # -- backward --------------------------------------------------------------------------

    def _as_dX(self, dX):
        T, N = len(self.frame_steps), self.num_nodes
        if framework_of(dX) == "warp" and dX.dtype == wp.float32 and \
                str(dX.device) == str(wp.get_device(self.device)) and dX.is_contiguous:
            arr = dX
        elif framework_of(dX) in ("numpy", "other"):
            arr = wp.array(np.ascontiguousarray(to_numpy(dX), dtype=np.float32),
                           device=self.device)
        else:
            arr = to_framework(dX, "warp", self.device)
            if arr.dtype != wp.float32 or not arr.is_contiguous:
                arr = wp.array(np.ascontiguousarray(arr.numpy(), dtype=np.float32),
                               device=self.device)
        if tuple(arr.shape) != (T, N, 3):
            raise InputError(f"dX has shape {tuple(arr.shape)}; expected ({T}, {N}, 3), the "
                             f"shape of forward's X")
        return arr.reshape((T * N, 3)).view(wp.vec3)

    def vjp(self, residuals: NewtonResiduals, dX):
        """The gradient of ``sum(dX * X)`` with respect to the pull ratios of the forward that
        returned `residuals` (its pull ratios loaded back into the shared buffer, each segment
        recomputed from its checkpoint on a tape, last first)."""
        if not isinstance(residuals, NewtonResiduals):
            raise InputError(f"residuals must be what forward(p) returned beside X, got "
                             f"{type(residuals).__name__}")
        N, dev = self.num_nodes, self.device
        n_seg = len(self.bounds) - 1
        if residuals.ckpt_q.shape != (n_seg * N,):
            raise InputError("these residuals come from a forward of another simulator (a "
                             "different mesh or segment layout)")
        with wp.ScopedDevice(dev):
            dframes = self._as_dX(dX)
            L = self.segment_len
            if self._tape_states is None:
                self._tape_states = self._states(L + 1, requires_grad=True)
            states = self._tape_states
            pull = self._set_pull(residuals.keys)
            # pull.grad accumulates over all segments: only the states' gradients are reset
            # between segments (no tape.zero(), which would reset pull.grad too).
            pull.grad.zero_()
            adj_q = wp.zeros(N, dtype=wp.vec3)
            adj_qd = wp.zeros(N, dtype=wp.vec3)
            frame_of = {int(s): k for k, s in enumerate(self.frame_steps)}
            for seg in range(len(self.bounds) - 2, -1, -1):
                n0, n1 = int(self.bounds[seg]), int(self.bounds[seg + 1])
                steps = n1 - n0
                if n1 in frame_of:
                    k = frame_of[n1]
                    wp.launch(_add_vec3, dim=N, inputs=[dframes, k * N, adj_q])
                wp.copy(states[0].particle_q, residuals.ckpt_q, src_offset=seg * N, count=N)
                wp.copy(states[0].particle_qd, residuals.ckpt_qd, src_offset=seg * N, count=N)
                self.step_base.fill_(n0)
                tape = wp.Tape()
                with tape:
                    for j in range(steps):
                        self._step(states[j], states[j + 1], pull, j)
                end = states[steps]
                tape.backward(grads={end.particle_q: adj_q, end.particle_qd: adj_qd})
                wp.copy(adj_q, states[0].particle_q.grad)
                wp.copy(adj_qd, states[0].particle_qd.grad)
                for s in states[:steps + 1]:
                    s.particle_q.grad.zero_()
                    s.particle_qd.grad.zero_()
                    s.particle_f.grad.zero_()
            shape = residuals.p_shape
            out = pull.grad if len(shape) == 2 else pull.grad.reshape(shape)
            return wp.clone(out)


@wp.kernel
def _add_vec3(src: wp.array[wp.vec3], offset: int, dst: wp.array[wp.vec3]):
    i = wp.tid()
    dst[i] = dst[i] + src[offset + i]
