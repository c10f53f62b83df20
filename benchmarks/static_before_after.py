"""The static simulator's equilibrium from rest on the full Reach trunk (p = (1, 0.3, 0)), timed
for two implementations in one process, alternating, so that both see the same machine load:
the numerics module of an older commit (written to a file) against the installed one.

    git show e3900f8:backends/_static_fem_impl.py > /tmp/old_impl.py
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


def main() -> None:
    spec = importlib.util.spec_from_file_location("old_impl", sys.argv[1])
    old_impl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old_impl)
    scene = cg.load_scene("reach")
    p = np.array([1.0, 0.3, 0.0])
    models = {"before": old_impl.StaticFEM(scene, StaticOptions(solver="superlu")),
              "after": new_impl.StaticFEM(scene, StaticOptions())}
    for rnd in range(2):
        for name, model in models.items():
            t = time.perf_counter()
            sol = model.solve(p, None, 0, 0.0)
            print(f"round {rnd} {name}: {time.perf_counter() - t:.2f} s, {sol.iterations} "
                  f"iterations, residual {sol.residual:.2g}", flush=True)
    print("load average", os.getloadavg())


if __name__ == "__main__":
    main()
