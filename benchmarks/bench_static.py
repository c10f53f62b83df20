"""The ``static`` simulator on the paper's short trunk (the full Reach scene: 2716 nodes, 10,368
tetrahedra, 7,812 free unknowns, pinv cable map), for each sparse solver: one equilibrium from
the rest shape (``warm_start = "rest"``), one warm-started from the equilibrium of pull ratios
one Adam step away (the scene's lr 0.15 on every cable), its VJP (factorising the exact
Jacobian at the equilibrium and one solve), and one whole optimisation iteration of the Reach
scene's static variant (equilibrium, six 256 x 256 views of one frame, the objective and the
backward pass, :meth:`cablegrad.Pipeline.evaluate`), both from rest and as in a run: each
round one Adam step from the last, warm-started from its equilibrium. Targets (issue 24):
equilibrium <= 0.5 s, VJP <= 0.2 s, iteration <= 2 s on the 2-core CPU.

``extra_info`` holds the Newton iterations, the load steps, the residual reached, the linear
solves (factorisations, GMRES solves and iterations) and ``cpu_s``: the process CPU time per
round (all threads), which on a shared machine is the better measure of the work. The
``pardiso`` rows need pypardiso (``pip install 'cablegrad[pardiso]'``) and are skipped
without it.

    python -m pytest benchmarks/bench_static.py --benchmark-only \\
        --benchmark-json=docs/benchmarks-data/cpu-static.json
"""

from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.backends.static_fem import SOLVERS, StaticSimulator

P = np.array([1.0, 0.3, 0.0])
STEP = np.full(3, 0.15)     # one early Adam step of the Reach static variant (lr 0.15)

SOLVER_PARAMS = [pytest.param(s, marks=pytest.mark.skipif(
    s == "pardiso" and importlib.util.find_spec("pypardiso") is None,
    reason="pypardiso not installed")) for s in SOLVERS]


@pytest.fixture(scope="module")
def reach():
    return cg.load_scene("reach")


def _timed(benchmark, fn, rounds, warmup_rounds=0):
    """`benchmark.pedantic` of `fn`, with the process CPU time of each round in
    ``extra_info["cpu_s"]``; returns the last round's result."""
    out, cpu = [], []

    def round_():
        c = time.process_time()
        out.append(fn())
        cpu.append(time.process_time() - c)

    benchmark.pedantic(round_, rounds=rounds, warmup_rounds=warmup_rounds)
    benchmark.extra_info["cpu_s"] = cpu[warmup_rounds:]
    return out[-1]


def _solution_info(benchmark, sol):
    benchmark.extra_info.update(iterations=sol.iterations, load_steps=sol.load_steps,
                                relative_residual=sol.residual, linear=sol.linear)


@pytest.mark.parametrize("solver", SOLVER_PARAMS)
def test_equilibrium(benchmark, reach, solver):
    sim = StaticSimulator(reach, solver=solver, warm_start="rest")
    _, res = _timed(benchmark, lambda: sim.forward(P), rounds=3, warmup_rounds=1)
    sol = res.solutions[0]
    _solution_info(benchmark, sol)
    benchmark.extra_info.update(unknowns=sim.model.nfree, target_s=0.5)
    assert sol.residual <= 1e-8


@pytest.mark.parametrize("solver", SOLVER_PARAMS)
def test_equilibrium_warm_started(benchmark, reach, solver):
    """The equilibrium at P + STEP from the kept equilibrium at P (the cache reset to it
    before every round), as the forward after a plain forward finds it (no VJP factorisation
    kept)."""
    sim = StaticSimulator(reach, solver=solver)
    sim.forward(P)
    kept = list(sim._equilibria)

    def warm():
        sim._equilibria = list(kept)
        return sim.forward(P + STEP)

    _, res = _timed(benchmark, warm, rounds=3, warmup_rounds=1)
    sol = res.solutions[0]
    _solution_info(benchmark, sol)
    benchmark.extra_info.update(target_s=0.5, warm_start=sol.warm_start.tolist())
    assert sol.residual <= 1e-8 and np.array_equal(sol.warm_start, P)


@pytest.mark.parametrize("solver", SOLVER_PARAMS)
def test_vjp(benchmark, reach, solver):
    sim = StaticSimulator(reach, solver=solver)
    X, residuals = sim.forward(P)
    w = np.random.default_rng(0).standard_normal(X.shape)

    def vjp():   # a fresh assembly and factorisation every round: a forward's first VJP
        residuals.solutions[0].cache.clear()
        return sim.vjp(residuals, w)

    g = _timed(benchmark, vjp, rounds=5, warmup_rounds=1)
    t = time.perf_counter()
    sim.vjp(residuals, w)
    benchmark.extra_info.update(reused_factorisation_s=time.perf_counter() - t, target_s=0.2)
    assert np.all(np.isfinite(g))


def test_factorisations(benchmark, reach):
    """The Newton matrix at the equilibrium assembled (timed) and factored by each solver
    (extra_info: the fastest of three, wall and CPU)."""
    sim = StaticSimulator(reach)
    model = sim.model
    x = sim.forward(P)[1].solutions[0].x
    _, Kn, _ = benchmark.pedantic(lambda: model.newton_matrix(x, P, project=False), rounds=3)
    for solver in SOLVERS:
        if solver == "pardiso" and importlib.util.find_spec("pypardiso") is None:
            continue
        model.factorize(Kn, solver)      # pardiso: the one analysis of the pattern
        wall, cpu = [], []
        for _ in range(3):
            t, c = time.perf_counter(), time.process_time()
            model.factorize(Kn, solver)
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        benchmark.extra_info[f"{solver}_s"] = min(wall)
        benchmark.extra_info[f"{solver}_cpu_s"] = min(cpu)
    benchmark.extra_info.update(matrix_nnz=int(Kn.nnz), unknowns=Kn.shape[0])


def _iteration_info(benchmark, ev):
    benchmark.extra_info.update(
        loss=float(ev.loss), target_s=2.0,
        timings={k: float(v) for k, v in getattr(ev, "timings", {}).items()
                 if isinstance(v, int | float)})
    assert np.all(np.isfinite(ev.grad))


@pytest.mark.parametrize("solver", SOLVER_PARAMS)
def test_reach_iteration(benchmark, reach, solver):
    """As in a run: round k evaluates P + k STEP, warm-started from round k-1's equilibrium
    (and its VJP's factorisation; the warm-up evaluates P)."""
    scene = cg.load_scene("reach", variant="static")
    pipe = cg.Pipeline(scene, simulator_options={"solver": solver})
    pipe.evaluate(P)  # warm-up: plugin construction, first calls, the first equilibrium
    points = iter(P + k * STEP for k in range(1, 10))
    ev = _timed(benchmark, lambda: pipe.evaluate(next(points)), rounds=3)
    _iteration_info(benchmark, ev)


@pytest.mark.parametrize("solver", SOLVER_PARAMS)
def test_reach_iteration_from_rest(benchmark, reach, solver):
    scene = cg.load_scene("reach", variant="static")
    pipe = cg.Pipeline(scene, simulator_options={"warm_start": "rest", "solver": solver})
    pipe.evaluate(P)  # warm-up: plugin construction, first calls
    ev = _timed(benchmark, lambda: pipe.evaluate(P), rounds=2)
    _iteration_info(benchmark, ev)
