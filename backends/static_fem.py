"""The quasi-static simulator (``static``): the equilibrium of docs/physics.md's forces at every
loss frame, by projected Newton, with its gradient by the implicit function theorem.

This module imports no framework; numpy and scipy (dependencies of cablegrad) do the work, and
PyTorch is imported only for scenes with contact (the SDFs are the torch simulator's). The
numerics live in :mod:`cablegrad.backends._static_fem_impl`; docs/physics.md "Static
equilibrium" is the formulation and its adjoint.
"""

from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from cablegrad.errors import InputError, SimulationError
from cablegrad.plugin.interfaces import Simulator
from cablegrad.settings import option

SOLVERS = ("superlu", "superlu-symmetric", "pardiso")


@dataclass(frozen=True)
class StaticOptions:
    """The options of the ``static`` simulator."""

    rtol: float = option(1e-8, kind="positive",
                         doc="converged when |residual force| <= rtol x |gravity load| (2-norms)")
    step_rtol: float = option(1e-4, kind="positive",
                              doc="the same test for the intermediate load steps")
    max_iterations: int = option(60, kind="posint",
                                 doc="Newton iterations under the whole load at once before "
                                     "load continuation takes over")
    max_total_iterations: int = option(1000, kind="posint",
                                       doc="Newton iterations of one equilibrium in all (the "
                                           "whole load and every load step) before it is "
                                           "given up with an error, so that continuation "
                                           "cannot creep on in ever smaller steps")
    step_iterations: int = option(15, kind="posint",
                                  doc="Newton iterations per load-continuation step before "
                                      "it is halved")
    projection: str = option("fallback", kind="str", choices=("fallback", "always"),
                             doc="PSD projection of the element Hessians: where the exact "
                                 "Newton direction fails (fallback) or in every iteration")
    load_steps: int = option(4, kind="posint",
                             doc="load-continuation steps tried first (halved on failure, "
                                 "doubled on quick success)")
    max_bisections: int = option(10, kind="count",
                                 doc="how many times a failing load step may be halved")
    contact_step: float = option(2e-3, kind="positive",
                                 doc="with contact: how far past its clearance to the objects a "
                                     "node may move in one Newton step (m), so that no step "
                                     "jumps through an object")
    warm_start: str = option("nearest", kind="str", choices=("nearest", "rest"),
                             doc="first frame's start: the kept equilibrium with the nearest "
                                 "pull ratios (nearest), or the rest shape (rest)")
    warm_start_cache: int = option(8, kind="posint",
                                   doc="equilibria kept for warm starts")
    solver: str = option("superlu-symmetric", kind="str", choices=SOLVERS,
                         doc="sparse factorisation of the Newton systems: SuperLU in "
                             "symmetric mode in a fill-reducing order fixed per scene, with "
                             "diagonal pivots and a residual check that falls back to partial "
                             "pivoting (superlu-symmetric), SuperLU with COLAMD and partial "
                             "pivoting every time (superlu), or MKL PARDISO analysed once per "
                             "scene (pardiso; needs pypardiso: pip install "
                             "'cablegrad[pardiso]')")


class StaticResiduals(NamedTuple):
    """What :meth:`StaticSimulator.vjp` needs of one forward pass.

    **Fields:**

    - `solutions`: the distinct equilibria (one per distinct frame pull ratio), each with a
      cache for its factorised Jacobian.
    - `frame_solution`: ``(T,)`` the solution of each frame.
    - `weights`: ``(T, K)`` each frame's keyframe weights (``(T, 1)`` of ones for constant p).
    - `p_shape`: the shape of the pull ratios given to forward.
    """

    solutions: list
    frame_solution: np.ndarray
    weights: np.ndarray
    p_shape: tuple


class StaticSimulator(Simulator):
    """The scene's robot at rest: for every loss frame, the node positions where the elastic,
    gravity, cable and contact forces of docs/physics.md sum to zero.

    Constant pull ratios give one equilibrium, returned for every frame. Keyframed pull ratios
    give a quasi-static path: frame k is the equilibrium under ``p(t_k)`` (the keyframe rule of
    docs/physics.md at the frame time), solved from frame k-1's equilibrium. Velocities are zero
    at rest, so every damping term (``material.damping``, ``mass_damping``, cable and contact
    damping) and the regularised friction, which is viscous below ``friction_velocity``, exert
    no force: the equilibrium is the state in which the dynamic simulators come to rest. The time
    step is not used; the duration only places keyframes.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `device`: ``"cpu"``.
    - `rtol`: convergence: ``|r| <= rtol |f_gravity|`` (2-norms over the free nodes; with
      gravity off, relative to the residual at the rest shape; default 1e-8).
    - `step_rtol`: the same test for intermediate load steps (default 1e-4).
    - `max_iterations`: Newton iterations under the whole load at once (default 60), before
      load continuation takes over.
    - `max_total_iterations`: Newton iterations of one equilibrium in all, the whole load and
      every load step (default 1000; about 2 minutes on the full Reach trunk): past it the
      solve raises :class:`cablegrad.SimulationError` instead of creeping on in ever smaller
      load steps, so an optimiser can reject the trial p and halve its step
      (``[optimizer] max_step_halvings``).
    - `step_iterations`: Newton iterations per load-continuation step before it is halved
      (default 15).
    - `projection`: ``"fallback"`` (default: the exact Hessian, projected to PSD element by
      element in an iteration where the exact direction fails) or ``"always"`` (projected
      Newton throughout).
    - `load_steps`: first number of load-continuation steps (default 4).
    - `max_bisections`: halvings of a failing load step before giving up (default 10).
    - `warm_start`: ``"nearest"`` (default): the first frame's solve starts from the
      equilibrium, among the last `warm_start_cache` this instance found, whose pull ratios are
      nearest; ``"rest"``: every forward starts from the rest shape (docs/physics.md "Static
      equilibrium", warm start).
    - `warm_start_cache`: how many equilibria are kept for warm starts (default 8).
    - `contact_step`: in scenes with contact, how far past its clearance to the nearest object
      (a lower bound of its distance) a node may move in one Newton step (m, default 2e-3): a
      longer step could carry nodes through an object thinner than it to an equilibrium on its
      far side that no motion reaches. Nodes far from every object are not held back.
    - `solver`: ``"superlu-symmetric"`` (default), ``"superlu"`` or ``"pardiso"`` (needs
      pypardiso; docs/physics.md "Static equilibrium", linear algebra).

    **Raises:** :class:`cablegrad.SimulationError` from :meth:`forward` naming the frame, its
    pull ratios and the residual when no equilibrium is found.

    :meth:`forward` returns float64 numpy ``(T, N, 3)``; :meth:`vjp` solves ``K^T lambda =
    dl/dX`` with the exact Jacobian at each equilibrium (docs/physics.md). A frame's gradient
    depends only on its own equilibrium, not on the warm start that found it.
    """

    framework = "numpy"
    extra = None
    devices = ("cpu",)
    #: The forces of docs/physics.md, but equilibria instead of rollouts: no agreement with the
    #: dynamic simulators frame by frame (tests/test_static_sim.py checks them at rest).
    physics = "cablegrad-static"
    Options = StaticOptions
    batched = False

    def __init__(self, scene, *, device: str = "cpu", **options: Any):
        super().__init__(scene, device=device, **options)
        from cablegrad.backends._static_fem_impl import StaticFEM

        self.model = StaticFEM(scene, self.options)
        # Warm starts: (p, x, cache) of the last equilibria found, newest last; the cache is
        # the solution's (its factorisations, which precondition the next solve; kept for the
        # newest two only, for memory). Only ever a starting point of Newton, so a forward's
        # result is its equilibrium to the solver tolerance wherever that equilibrium is
        # unique; the lock keeps concurrent forwards re-entrant.
        self._equilibria: list[tuple[np.ndarray, np.ndarray, dict]] = []
        self._lock = threading.Lock()

    @classmethod
    def check_scene(cls, scene) -> None:
        """What ``cablegrad scene check`` reports for a scene run with ``static``: a warning
        naming the scene's settings this simulator does not use."""
        unused = [f"[simulation] dt = {scene.simulation.dt:g} s"]
        mat = scene.material
        if mat.damping:
            unused.append(f"material damping = {mat.damping:g} Pa s")
        if mat.mass_damping:
            unused.append(f"mass_damping = {mat.mass_damping:g} 1/s")
        if any(c.damping for c in scene.cables):
            unused.append("the cables' damping")
        contact = [o for o in scene.objects if o.contact.enabled]
        if any(o.contact.damping for o in contact):
            unused.append("contact damping")
        if any(o.contact.friction for o in contact):
            unused.append("contact friction (zero at rest: it is viscous below "
                          "friction_velocity)")
        warnings.warn(
            f"the static simulator computes resting poses: {', '.join(unused)} are not used "
            f"(they act on velocities, which are zero at rest), and [simulation] duration = "
            f"{scene.simulation.duration:g} s only places keyframes of keyframed pull ratios",
            stacklevel=2)

    def frame_pull_ratios(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(P_frames (T, C), weights (T, K))``: the pull ratios at each frame time by the
        keyframe rule of docs/physics.md (K keyframes at ``k duration / (K - 1)``)."""
        times = np.asarray(self.scene.simulation.frame_times, dtype=np.float64)
        if p.ndim == 1:
            return np.broadcast_to(p, (len(times), len(p))).copy(), np.ones((len(times), 1))
        K = p.shape[0]
        pos = np.clip(times / self.scene.simulation.duration, 0.0, 1.0) * (K - 1)
        k = np.minimum(np.floor(pos).astype(np.int64), K - 2)
        frac = pos - k
        w = np.zeros((len(times), K))
        w[np.arange(len(times)), k] = 1.0 - frac
        w[np.arange(len(times)), k + 1] += frac
        return w @ p, w

    def forward(self, p: Any) -> tuple[np.ndarray, StaticResiduals]:
        """The equilibria under pull ratios `p` ``(C,)`` or ``(K, C)`` at the frame times.

        **Returns:** ``(X, residuals)``: float64 numpy ``(T, N, 3)`` and the residuals for
        :meth:`vjp`.
        """
        p = self.check_pull_ratios(p)
        P, w = self.frame_pull_ratios(p)
        times = self.scene.simulation.frame_times
        solutions, frame_solution, last = [], [], None
        for k, pk in enumerate(P):
            if last is None:
                last = self._solve_first(pk, float(times[k]))
                solutions.append(last)
            elif not np.array_equal(pk, last.p):
                last = self.model.solve(pk, last, k, float(times[k]))
                solutions.append(last)
            frame_solution.append(len(solutions) - 1)
        frame_solution = np.asarray(frame_solution)
        X = np.stack([solutions[j].x for j in frame_solution])
        return X, StaticResiduals(solutions, frame_solution, w, tuple(p.shape))

    def _solve_first(self, p: np.ndarray, time: float):
        """The first frame's equilibrium: from the kept equilibrium with the nearest pull
        ratios (option ``warm_start = "nearest"``; from the rest shape where that solve fails,
        or none is kept), then kept for later warm starts."""
        from cablegrad.backends._static_fem_impl import Solution

        start = None
        if self.options.warm_start == "nearest":
            with self._lock:
                kept = list(self._equilibria)
            if kept:
                pk, xk, cache = min(kept, key=lambda e: float(np.linalg.norm(e[0] - p)))
                start = Solution(x=xk, p=pk, iterations=0, load_steps=0, residual=0.0,
                                 cache=cache)
        sol = None
        if start is not None:
            try:
                sol = self.model.solve(p, start, 0, time)
                sol.warm_start = start.p
            except SimulationError:
                sol = None
        if sol is None:
            sol = self.model.solve(p, None, 0, time)
        with self._lock:
            self._equilibria = [e for e in self._equilibria if not np.array_equal(e[0], p)]
            self._equilibria.append((p.copy(), sol.x.copy(), sol.cache))
            del self._equilibria[:-self.options.warm_start_cache]
            self._equilibria[:-2] = [(q, x, {}) for q, x, _ in self._equilibria[:-2]]
        return sol

    def vjp(self, residuals: StaticResiduals, dX: Any) -> np.ndarray:
        """``dl/dp`` for ``dl/dX`` = `dX` ``(T, N, 3)`` of the forward that returned
        `residuals`.

        **Returns:** float64 numpy shaped like that forward's `p`.
        """
        from cablegrad.frameworks import to_numpy

        if not isinstance(residuals, StaticResiduals):
            raise InputError(f"residuals must be what forward(p) returned beside X, got "
                             f"{type(residuals).__name__}")
        try:
            G = np.asarray(to_numpy(dX), dtype=np.float64)
        except TypeError as exc:
            raise InputError(f"dX must be an array (numpy, torch or DLPack), got "
                             f"{type(dX).__name__}") from exc
        T, N = len(residuals.frame_solution), self.scene.robot.num_nodes
        if G.shape != (T, N, 3):
            raise InputError(f"dX has shape {G.shape}; expected {(T, N, 3)} (frames, nodes, "
                             f"3), the shape the forward returned")
        dp_frames = np.zeros((T, self.scene.num_cables))
        for j, sol in enumerate(residuals.solutions):
            frames = np.flatnonzero(residuals.frame_solution == j)
            dp_frames[frames] = self.model.adjoint(sol, G[frames])
        return (residuals.weights.T @ dp_frames).reshape(residuals.p_shape)
