"""The static simulator's equilibria on the full Reach trunk, timed for two implementations in
one process, alternating, so that both see the same machine load: the numerics module of an
older commit (written to a file) against the installed one. Three solves each: from the rest
shape at p = (1, 0.3, 0); warm-started from that equilibrium to p + 0.15 (one Adam step of the
Reach static variant) with nothing else kept; and the same warm start after a VJP at the first
equilibrium (what an optimisation iteration meets: the installed module reuses the VJP's
factorisation). Wall and process CPU time, Newton iterations and the residual reached.

    git show cf1226c:backends/_static_fem_impl.py > /tmp/old_impl.py
    python benchmarks/static_before_after.py /tmp/old_impl.py
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time

import numpy as np

import cablegrad as cg
from cablegrad.backends import _static_fem_impl as new_impl
from cablegrad.backends.static_fem import StaticOptions

P = np.array([1.0, 0.3, 0.0])
STEP = np.full(3, 0.15)


def _timed(label, fn, *args):
    t, c = time.perf_counter(), time.process_time()
    sol = fn(*args)
    print(f"  {label}: {time.perf_counter() - t:.2f} s wall, {time.process_time() - c:.2f} s "
          f"CPU, {sol.iterations} iterations, residual {sol.residual:.2g}", flush=True)
    return sol


def main() -> None:
    spec = importlib.util.spec_from_file_location("old_impl", sys.argv[1])
    old_impl = importlib.util.module_from_spec(spec)
    sys.modules["old_impl"] = old_impl      # dataclasses look their module up
    spec.loader.exec_module(old_impl)
    scene = cg.load_scene("reach")
    impls = {"before": old_impl, "after": new_impl}
    models = {name: impl.StaticFEM(scene, StaticOptions()) for name, impl in impls.items()}
    G = np.random.default_rng(0).standard_normal((1, scene.robot.num_nodes, 3))
    for rnd in range(2):
        for name, model in models.items():
            print(f"round {rnd} {name}", flush=True)
            rest = _timed("from rest", model.solve, P, None, 0, 0.0)
            start = impls[name].Solution(x=rest.x, p=P, iterations=0, load_steps=0,
                                         residual=0.0)
            _timed("warm start", model.solve, P + STEP, start, 0, 0.0)
            model.adjoint(rest, G)          # factorises K at the equilibrium into its cache
            start = impls[name].Solution(x=rest.x, p=P, iterations=0, load_steps=0,
                                         residual=0.0, cache=rest.cache)
            _timed("warm start after a VJP", model.solve, P + STEP, start, 0, 0.0)
    print("load average", os.getloadavg())


if __name__ == "__main__":
    main()
