"""Resting poses of a scene over a grid of constant pull ratios, with the static simulator: how
close the robot's nodes come to each target object (and to each obstacle, negative inside) at
rest (docs/results.md "At rest").

    python docs/results/static_scan.py reach [--variant quick] [--values 0,1,2] [--out scan.json]

For every p in VALUES^C (C cables) but p = 0: the equilibrium, the smallest distance from a node
to each target's surface (an upper bound on the surface's distance, the mesh's faces lying
between nodes), the Newton iterations and the seconds; a p without an equilibrium is recorded
with its error. Prints one row per p and the closest pose; writes the rows as JSON with --out.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np

import cablegrad as cg
from cablegrad.backends.static_fem import StaticSimulator
from cablegrad.errors import SimulationError


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--variant")
    ap.add_argument("--values", default="0,1,2")
    ap.add_argument("--out")
    args = ap.parse_args()
    scene = cg.load_scene(args.scene, variant=args.variant)
    sim = StaticSimulator(scene)
    values = [float(v) for v in args.values.split(",")]
    targets = [o for o in scene.objects if o.role == "target"]
    obstacles = [o for o in scene.objects if o.role == "obstacle"]
    rows = []
    for p in itertools.product(values, repeat=scene.num_cables):
        p = np.array(p)
        if not p.any():
            continue
        t = time.perf_counter()
        try:
            X, res = sim.forward(p)
        except SimulationError as exc:
            rows.append({"p": p.tolist(), "error": str(exc)})
            print(p.tolist(), "no equilibrium:", str(exc)[:120], flush=True)
            continue
        row = {"p": p.tolist(), "seconds": time.perf_counter() - t,
               "iterations": res.solutions[0].iterations}
        for obj in targets + obstacles:   # obstacles: negative where a node is inside
            row[f"{obj.name}_mm"] = 1e3 * float(np.min(obj.shape.sdf(X[-1])))
        rows.append(row)
        print(json.dumps(row), flush=True)
    done = [r for r in rows if "error" not in r]
    for obj in targets:
        best = min(done, key=lambda r: r[f"{obj.name}_mm"])
        print(f"closest to {obj.name}: {best[f'{obj.name}_mm']:.1f} mm at p = {best['p']}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
