"""The ``static`` simulator on the paper's short trunk (the full Reach scene: 2716 nodes, 10,368
tetrahedra, 7,812 free unknowns, pinv cable map): one equilibrium from the rest shape
(``warm_start = "rest"``), one warm-started from the equilibrium of pull ratios one Adam step
away (the scene's lr 0.15 on every cable), its VJP (factorising the exact Jacobian at the
equilibrium and one solve), and one whole optimisation iteration of the Reach scene's static
variant (equilibrium, six 256 x 256 views of one frame, the objective and the backward pass,
:meth:`cablegrad.Pipeline.evaluate`), both from rest and as in a run: each round one Adam step
from the last, warm-started from its equilibrium. Targets (issue 24): equilibrium <= 0.5 s,
VJP <= 0.2 s, iteration <= 2 s on the 2-core CPU. ``extra_info`` holds the Newton
iterations, the load steps, the residual reached and, for the solver comparison, each
factorisation's time.

    python -m pytest benchmarks/bench_static.py --benchmark-only \
        --benchmark-json=docs/benchmarks-data/cpu-static.json
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.backends.static_fem import SOLVERS, StaticSimulator

P = np.array([1.0, 0.3, 0.0])
STEP = np.full(3, 0.15)     # one early Adam step of the Reach static variant (lr 0.15)


@pytest.fixture(scope="module")
def reach():
    return cg.load_scene("reach")


@pytest.mark.parametrize("solver", SOLVERS)
def test_equilibrium(benchmark, reach, solver):
    sim = StaticSimulator(reach, solver=solver, warm_start="rest")
    out = []
    benchmark.pedantic(lambda: out.append(sim.forward(P)), rounds=3, warmup_rounds=1)
    sol = out[-1][1].solutions[0]
    benchmark.extra_info.update(iterations=sol.iterations, load_steps=sol.load_steps,
                                relative_residual=sol.residual, unknowns=sim.model.nfree,
                                target_s=0.5)
    assert sol.residual <= 1e-8


def test_equilibrium_warm_started(benchmark, reach):
    """The equilibrium at P + STEP from the kept equilibrium at P (the cache reset to it
    before every round)."""
    sim = StaticSimulator(reach)
    sim.forward(P)
    kept = list(sim._equilibria)
    out = []

    def warm():
        sim._equilibria = list(kept)
        out.append(sim.forward(P + STEP))

    benchmark.pedantic(warm, rounds=3, warmup_rounds=1)
    sol = out[-1][1].solutions[0]
    benchmark.extra_info.update(iterations=sol.iterations, load_steps=sol.load_steps,
                                relative_residual=sol.residual, target_s=0.5,
                                warm_start=sol.warm_start.tolist())
    assert sol.residual <= 1e-8 and np.array_equal(sol.warm_start, P)


def test_vjp(benchmark, reach):
    sim = StaticSimulator(reach)
    X, residuals = sim.forward(P)
    w = np.random.default_rng(0).standard_normal(X.shape)

    def vjp():   # a fresh factorisation every round: a forward's first VJP
        residuals.solutions[0].cache.clear()
        return sim.vjp(residuals, w)

    g = benchmark.pedantic(vjp, rounds=5, warmup_rounds=1)
    t = time.perf_counter()
    sim.vjp(residuals, w)
    benchmark.extra_info.update(reused_factorisation_s=time.perf_counter() - t, target_s=0.2)
    assert np.all(np.isfinite(g))


def test_factorisations(benchmark, reach):
    """The Newton matrix at the equilibrium factored by each solver (extra_info), and the
    exact assembly timed."""
    import scipy.sparse.linalg as spla

    sim = StaticSimulator(reach)
    x = sim.forward(P)[1].solutions[0].x
    _, K, _ = benchmark.pedantic(lambda: sim.model.stiffness(x, P, project=False), rounds=3)
    for name, kwargs in (("superlu_colamd", {"permc_spec": "COLAMD"}),
                         ("superlu_symmetric", {"permc_spec": "MMD_AT_PLUS_A",
                                                "diag_pivot_thresh": 0.0,
                                                "options": {"SymmetricMode": True}})):
        times = []
        for _ in range(3):
            t = time.perf_counter()
            lu = spla.splu(K, **kwargs)
            times.append(time.perf_counter() - t)
        benchmark.extra_info[f"{name}_s"] = min(times)
        benchmark.extra_info[f"{name}_factor_nnz"] = int(lu.L.nnz + lu.U.nnz)
    benchmark.extra_info.update(matrix_nnz=int(K.nnz), unknowns=K.shape[0])


def _iteration_info(benchmark, ev):
    benchmark.extra_info.update(
        loss=float(ev.loss), target_s=2.0,
        timings={k: float(v) for k, v in getattr(ev, "timings", {}).items()
                 if isinstance(v, int | float)})
    assert np.all(np.isfinite(ev.grad))


def test_reach_iteration(benchmark, reach):
    """As in a run: round k evaluates P + k STEP, warm-started from round k-1's equilibrium
    (the warm-up evaluates P)."""
    scene = cg.load_scene("reach", variant="static")
    pipe = cg.Pipeline(scene)
    pipe.evaluate(P)  # warm-up: plugin construction, first calls, the first equilibrium
    points = iter(P + k * STEP for k in range(1, 10))
    evs = []
    benchmark.pedantic(lambda: evs.append(pipe.evaluate(next(points))), rounds=3)
    _iteration_info(benchmark, evs[-1])


def test_reach_iteration_from_rest(benchmark, reach):
    scene = cg.load_scene("reach", variant="static")
    pipe = cg.Pipeline(scene, simulator_options={"warm_start": "rest"})
    pipe.evaluate(P)  # warm-up: plugin construction, first calls
    ev = benchmark.pedantic(lambda: pipe.evaluate(P), rounds=2)
    _iteration_info(benchmark, ev)
