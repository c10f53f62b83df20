"""Cables as hardware sees them: tension (N) and stroke (m) from node positions, and the limit
penalty on them.

Everything here is computed from node positions ``X`` and the scene's
:class:`cablegrad.scene.cables.CableModel` alone (numpy), the same way for every simulator, so
two simulators whose positions agree give readouts that agree. With via points
``h = W x`` (docs/physics.md, "Cables"), interval ``i = (a, b)`` of cable ``c`` is a spring of
zero rest length and stiffness ``p_c(t) k_c``:

    l_i(t) = |h_b - h_a|                      (interval length)
    T_i(t) = p_c(t) k_c l_i(t)                (interval tension, N)
    tension_c(t) = T_base(t)                  (the base interval: via points 0 and 1)
    stroke_c(t)  = L_c(0) - L_c(t),  L_c = sum over the cable's intervals of l_i

so stroke is the cable pulled in since the rest shape (positive when the cable shortens), the
length a motor at the base would wind in. The penalty on ``[[cables]] max_tension`` and
``max_stroke`` (see :func:`limit_penalty`) is a squared hinge on the relative excess, averaged
over the frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablegrad.errors import InputError

#: A result respects a limit when its peak is at most ``limit * (1 + LIMIT_TOLERANCE)``: the
#: penalty is soft (a squared hinge), so an optimum sits a little past a binding limit.
LIMIT_TOLERANCE = 0.05


@dataclass(frozen=True)
class CableReadout:
    """Tension and stroke of every cable over time.

    **Fields:**

    - `times`: ``(T,)`` seconds.
    - `names`: the cables' names.
    - `tension`: ``(T, C)`` base-interval tension (N).
    - `stroke`: ``(T, C)`` cable pulled in since the rest shape (m).
    - `length`: ``(T, C)`` cable length along its via points (m).
    """

    times: np.ndarray
    names: tuple[str, ...]
    tension: np.ndarray
    stroke: np.ndarray
    length: np.ndarray

    def peaks(self) -> dict[str, dict[str, float]]:
        """``{cable: {"tension": peak N, "stroke": peak |stroke| m, "time_tension": s,
        "time_stroke": s}}``."""
        out = {}
        for c, name in enumerate(self.names):
            it = int(np.argmax(self.tension[:, c]))
            js = int(np.argmax(np.abs(self.stroke[:, c])))
            out[name] = {"tension": float(self.tension[it, c]),
                         "stroke": float(abs(self.stroke[js, c])),
                         "time_tension": float(self.times[it]),
                         "time_stroke": float(self.times[js])}
        return out


def pull_ratio_weights(times, duration: float, keyframes: int) -> np.ndarray:
    """``(T, K)`` weights of the K keyframes at `times`, as every simulator interpolates them
    (``t_k = k duration / (K - 1)``, linear, clamped to [0, duration]); ``(T, 1)`` ones for K = 1.
    """
    times = np.asarray(times, dtype=np.float64)
    if keyframes == 1:
        return np.ones((len(times), 1))
    pos = np.clip(times / duration, 0.0, 1.0) * (keyframes - 1)
    k = np.minimum(np.floor(pos).astype(np.int64), keyframes - 2)
    frac = pos - k
    w = np.zeros((len(times), keyframes))
    w[np.arange(len(times)), k] = 1.0 - frac
    w[np.arange(len(times)), k + 1] += frac
    return w


def pull_ratios_at(p, times, duration: float) -> np.ndarray:
    """``(T, C)`` pull ratios at `times` for constant ``(C,)`` or keyframed ``(K, C)`` `p`."""
    p2 = np.atleast_2d(np.asarray(p, dtype=np.float64))
    return pull_ratio_weights(times, duration, len(p2)) @ p2


def _geometry(cable_model, X):
    """Via points ``(T, H, 3)``, interval vectors ``(T, I, 3)`` and lengths ``(T, I)``."""
    X = np.asarray(X, dtype=np.float64)
    h = np.einsum("hj,thjk->thk", cable_model.via_weights, X[:, cable_model.via_nodes])
    d = h[:, cable_model.interval_b] - h[:, cable_model.interval_a]
    return h, d, np.linalg.norm(d, axis=-1)


def _base_intervals(cable_model) -> np.ndarray:
    """``(C,)`` the index of each cable's first (base) interval."""
    ic = cable_model.interval_cable
    return np.array([int(np.flatnonzero(ic == c)[0]) for c in range(cable_model.num_cables)],
                    dtype=np.int64)


def rest_lengths(cable_model, rest_nodes) -> np.ndarray:
    """``(C,)`` each cable's length along its via points in the rest shape (m)."""
    _, _, ell = _geometry(cable_model, np.asarray(rest_nodes)[None])
    return np.bincount(cable_model.interval_cable, ell[0], minlength=cable_model.num_cables)


def cable_readout(scene, X, times, p) -> CableReadout:
    """Tension and stroke of every cable of `scene` at node positions `X`.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene` (its cable model, rest nodes and duration).
    - `X`: ``(T, N, 3)`` node positions (numpy) at `times`.
    - `times`: ``(T,)`` seconds (the state after ``round(t / dt)`` steps).
    - `p`: the pull ratios, ``(C,)`` or ``(K, C)``.

    **Returns:** a :class:`CableReadout`.
    """
    cm = scene.cable_model
    _, _, ell = _geometry(cm, X)
    P = pull_ratios_at(p, times, scene.simulation.duration)          # (T, C)
    base = _base_intervals(cm)
    tension = P * cm.stiffness[None] * ell[:, base]
    length = np.stack([np.bincount(cm.interval_cable, row, minlength=cm.num_cables)
                       for row in ell]) if len(ell) else np.zeros((0, cm.num_cables))
    stroke = rest_lengths(cm, scene.robot.nodes)[None] - length
    return CableReadout(np.asarray(times, np.float64), tuple(c.name for c in cm.cables),
                        tension, stroke, length)


def has_limits(scene) -> bool:
    """Whether any cable of `scene` sets ``max_tension`` or ``max_stroke``."""
    return any(c.max_tension is not None or c.max_stroke is not None for c in scene.cables)


def limit_penalty(scene, X, times, p) -> tuple[float, np.ndarray, np.ndarray]:
    """The cable-limit penalty and its gradients.

    For every cable with a limit, with weight ``w = limit_weight`` and the T frames at `times`:

        w / T * sum_t (max(0, tension_c(t) - max_tension) / max_tension)^2
      + w / T * sum_t (max(0, |stroke_c(t)| - max_stroke) / max_stroke)^2

    (zero while the limits hold, growing with the squared relative excess).

    **Returns:** ``(penalty, dX (T, N, 3), dp)``: the penalty as a float, its gradient with
    respect to the positions and its direct gradient with respect to `p` (shaped like `p`:
    tension scales with p itself).
    """
    cm = scene.cable_model
    X = np.asarray(X, dtype=np.float64)
    p_arr = np.asarray(p, dtype=np.float64)
    T = len(X)
    dX = np.zeros_like(X)
    A = pull_ratio_weights(times, scene.simulation.duration, len(np.atleast_2d(p_arr)))
    P = A @ np.atleast_2d(p_arr)
    dP = np.zeros_like(P)
    if not has_limits(scene) or T == 0:
        return 0.0, dX, np.zeros_like(p_arr)
    _, d, ell = _geometry(cm, X)
    unit = d / np.maximum(ell, 1e-300)[..., None]                       # (T, I, 3)
    d_ell = np.zeros_like(ell)                                          # dpenalty / dl_i
    base = _base_intervals(cm)
    rest = rest_lengths(cm, scene.robot.nodes)
    total = 0.0
    for c, cable in enumerate(cm.cables):
        w = float(cable.limit_weight) / T
        if cable.max_tension is not None:
            m = float(cable.max_tension)
            tension = P[:, c] * cm.stiffness[c] * ell[:, base[c]]
            excess = np.maximum(tension - m, 0.0) / m
            total += w * float(np.sum(excess ** 2))
            g = 2 * w * excess / m                                      # dpenalty / dtension
            d_ell[:, base[c]] += g * P[:, c] * cm.stiffness[c]
            dP[:, c] += g * cm.stiffness[c] * ell[:, base[c]]
        if cable.max_stroke is not None:
            m = float(cable.max_stroke)
            mine = cm.interval_cable == c
            stroke = rest[c] - ell[:, mine].sum(1)
            excess = np.maximum(np.abs(stroke) - m, 0.0) / m
            total += w * float(np.sum(excess ** 2))
            g = 2 * w * excess / m * np.sign(stroke)                    # dpenalty / dstroke
            d_ell[:, mine] -= g[:, None]
    # l_i = |h_b - h_a|, h = W x: back to the via points, then to the nodes by W^T.
    d_vec = d_ell[..., None] * unit
    dh = np.zeros((T, cm.num_vias, 3))
    np.add.at(dh, (slice(None), cm.interval_b), d_vec)
    np.add.at(dh, (slice(None), cm.interval_a), -d_vec)
    contrib = dh[:, :, None, :] * cm.via_weights[None, :, :, None]       # (T, H, 4, 3)
    np.add.at(dX, (slice(None), cm.via_nodes.ravel()), contrib.reshape(T, -1, 3))
    dp = A.T @ dP
    return total, dX, dp.reshape(p_arr.shape)


def limit_times(scene, interval: float) -> np.ndarray:
    """The times (s) at which the limit penalty looks at the cables: the scene's frame times
    and every `interval` seconds from the first step to the end, rounded to whole steps."""
    sim = scene.simulation
    if not (np.isfinite(interval) and interval > 0):
        raise InputError(f"limit_interval must be > 0 s, got {interval}")
    every = max(1, int(round(interval / sim.dt)))
    steps = np.arange(every, sim.num_steps + 1, every, dtype=np.int64)
    frames = np.round(np.asarray(sim.frame_times) / sim.dt).astype(np.int64)
    return np.unique(np.concatenate([steps, frames])) * sim.dt


def check_limits(scene, readout: CableReadout) -> dict[str, dict]:
    """Whether a readout respects each cable's limits within :data:`LIMIT_TOLERANCE`.

    **Returns:** ``{cable: {"max_tension", "max_stroke", "peak_tension", "peak_stroke",
    "respected"}}`` for the cables that set a limit (``respected``: both peaks at most
    ``limit * (1 + LIMIT_TOLERANCE)``).
    """
    peaks = readout.peaks()
    out = {}
    for cable in scene.cables:
        if cable.max_tension is None and cable.max_stroke is None:
            continue
        pk = peaks[cable.name]
        ok = True
        for key, limit in (("tension", cable.max_tension), ("stroke", cable.max_stroke)):
            if limit is not None and pk[key] > limit * (1 + LIMIT_TOLERANCE):
                ok = False
        out[cable.name] = {"max_tension": cable.max_tension, "max_stroke": cable.max_stroke,
                           "peak_tension": pk["tension"], "peak_stroke": pk["stroke"],
                           "respected": ok, "tolerance": LIMIT_TOLERANCE}
    return out
