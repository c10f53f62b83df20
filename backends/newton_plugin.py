"""The ``newton`` simulator: Newton's SolverSemiImplicit for the elasticity, cable forces added
by a Warp kernel of this plugin.

This module is registered exactly as a third-party plugin would be: its own entry point in
pyproject's ``[project.entry-points.cablegrad]`` group (``newton =
"cablegrad.backends.newton_plugin"``), not through the built-ins. It imports neither Warp nor
Newton; :class:`NewtonSimulator` imports them (through the private ``_newton_impl`` module) when
it is constructed. See ``docs/newton.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cablegrad.errors import MissingFrameworkError
from cablegrad.plugin.hookspecs import hookimpl
from cablegrad.plugin.interfaces import Simulator
from cablegrad.plugin.options import (
    checkpoint_every_option,
    graphs_option,
    max_speed_option,
)


@dataclass(frozen=True)
class NewtonOptions:
    """The options of the ``newton`` simulator (float32 only: Newton's kernels are)."""

    checkpoint_every: int = checkpoint_every_option(200, doc="steps per checkpointed segment")
    max_speed: float = max_speed_option()
    graphs: bool = graphs_option("on CUDA, capture each forward segment as a CUDA graph")


class NewtonSimulator(Simulator):
    """The scene's robot simulated by `Newton <https://github.com/newton-physics/newton>`_'s
    ``SolverSemiImplicit`` (the successor of ``warp.sim``), differentiable through ``wp.Tape``.

    The robot's tetrahedra become Newton soft tetrahedra with ``k_mu = mu``, ``k_lambda =
    lambda`` and ``k_damp = k_d`` (the scene material's Lame parameters and damping factor);
    nodes become Newton particles with the scene's lumped masses, fixed nodes get mass 0 (so
    inverse mass 0: Newton neither moves them nor applies gravity to them). Newton evaluates the
    Neo-Hookean forces and integrates with semi-implicit Euler; this plugin zeroes the force
    buffer, adds the cable forces of ``docs/physics.md`` with its own Warp kernel, then calls
    ``solver.step``.

    Physics differences from ``docs/physics.md`` (Newton's tetrahedron kernel, not ours):

    - Newton adds a *volumetric damping* force ``-V k_d (dJ/dt)~ dJ/dx_i`` with ``(dJ/dt)~ =
      sum_{i=1..3} dJ/dx_i . v_i``: it omits node 0's velocity, so it is not the true ``dJ/dt``
      and it damps some rigid motions. physics.md has only the deviatoric damping ``k_d dF``.
      So ``newton`` matches the ``warp`` and ``torch`` backends to float32 rounding only when
      ``k_d = 0``; at the default k_d = 0.4 Pa s the term moved a 200-step beam by 0.08 % of its
      displacement (tests/test_newton_sim.py measures it against a numpy reference).
    - Newton clamps every particle speed at ``model.particle_max_velocity`` (1e5 m/s); the
      stability guard (``max_speed``, 50 m/s) stops the rollout long before that matters.
    - The activation term ``(J - alpha + a)`` is used with ``a = 0``, so it matches physics.md.

    The rollout stops at the last frame time: later steps cannot change ``X``.

    Contact is not supported: a scene with an object whose ``contact.enabled`` is true is
    rejected with :class:`cablegrad.InputError`.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `checkpoint_every`: steps per checkpointed segment (default 200). The forward pass keeps
      only the state at each segment start; the backward pass recomputes one segment at a time
      on a ``wp.Tape``, so gradient memory grows with this number, not with the rollout length.
    - `max_speed`: the stability guard's speed limit in m/s (default 50).
    - `graphs`: on CUDA, capture each forward segment as a CUDA graph (default True).

    The model, solver, pull-ratio buffer and states are shared by every evaluation; each
    forward's residuals hold its own checkpoints and a copy of its pull ratios, which
    :meth:`vjp` loads back before recomputing, so forwards may be in flight together.
    """

    framework = "warp"
    physics = "newton"  # Newton's volumetric damping differs from docs/physics.md
    extra = "newton"
    devices = ("cpu", "cuda")
    Options = NewtonOptions

    def __init__(self, scene, *, device: str = "cpu", **options: Any):
        super().__init__(scene, device=device, **options)
        try:
            from cablegrad.backends import _newton_impl
        except ImportError as err:
            raise MissingFrameworkError(
                f"simulator 'newton' needs the Newton physics engine and Warp ({err}); install "
                f"them with `pip install 'cablegrad[newton]'`") from err
        opts = self.options
        self._impl = _newton_impl.NewtonRollout(scene, self.device,
                                                checkpoint_every=opts.checkpoint_every,
                                                max_speed=opts.max_speed, graphs=opts.graphs)

    @property
    def model(self):
        """The Newton ``Model`` this simulator built from the scene."""
        return self._impl.model

    def forward(self, p: Any) -> tuple[Any, Any]:
        """Simulate with pull ratios `p` (``(C,)`` or ``(K, C)``).

        **Returns:** ``(X, residuals)``: ``(T, N, 3)`` float32 ``wp.array`` of node positions at
        the frame times, and the residuals for :meth:`vjp`.
        """
        p = self.check_pull_ratios(p)
        return self._impl.forward(p)

    def vjp(self, residuals: Any, dX: Any) -> Any:
        """``dl/dp`` for ``dl/dX`` of the forward that returned `residuals` (segments
        recomputed on a tape).

        **Returns:** a float32 ``wp.array`` shaped like that forward's `p`.
        """
        return self._impl.vjp(residuals, dX)


@hookimpl
def cablegrad_simulators():
    return {"newton": NewtonSimulator}
