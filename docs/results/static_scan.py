"""Resting poses of a scene over a grid of constant pull ratios, with the static simulator: how
close the robot's nodes come to each target object (and to each obstacle, negative inside) at
rest (docs/results.md "At rest").

    python docs/results/static_scan.py reach [--variant quick] [--values 0,1,2] [--out scan.json]
    python docs/results/static_scan.py cylinder --variant quick --cables 1,4 --values 0,1,2,3,4,5
    python docs/results/static_scan.py cylinder --variant quick --points 0,5,0.7,0,4.04 --limit 300

With --cables only those cables are scanned (the others held at 0). For a cylinder or capsule
target the row also has the resting pose's wrap angle (degrees, ``cablegrad.run.metrics.
wrap_angle``: surface nodes within 3 mm of the surface), and its contact-free distance in mm
is 0 or negative where nodes press into it (penalty contact).

For every p in VALUES^C (C cables) but p = 0: the equilibrium, the smallest distance from a node
to each target's surface (an upper bound on the surface's distance, the mesh's faces lying
between nodes), the Newton iterations and the seconds; a p without an equilibrium is recorded
with its error. Prints one row per p and the closest pose; writes the rows as JSON with --out.
"""

from __future__ import annotations

import argparse
import itertools
import json
import signal
import time

import numpy as np

import cablegrad as cg
from cablegrad.backends.static_fem import StaticSimulator
from cablegrad.errors import SimulationError


class SolveTimeout(Exception):
    """A solve ran past --limit."""


def _timeout(signum, frame):
    raise SolveTimeout


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--variant")
    ap.add_argument("--values", default="0,1,2")
    ap.add_argument("--out")
    ap.add_argument("--limit", type=float, default=0.0,
                    help="seconds allowed per equilibrium (0: no limit); a solve past it is "
                         "recorded as timed out, not as without equilibrium")
    ap.add_argument("--points", help="instead of a grid: these pull ratios, P1,P2,...;P1,...")
    ap.add_argument("--cables", help="scan only these cables (0-based, comma-separated); the "
                                     "others stay at 0")
    args = ap.parse_args()
    signal.signal(signal.SIGALRM, _timeout)
    scene = cg.load_scene(args.scene, variant=args.variant)
    sim = StaticSimulator(scene)
    values = [float(v) for v in args.values.split(",")]
    targets = [o for o in scene.objects if o.role == "target"]
    obstacles = [o for o in scene.objects if o.role == "obstacle"]
    from cablegrad.run.metrics import wrap_angle

    scanned = list(range(scene.num_cables)) if args.cables is None else \
        [int(c) for c in args.cables.split(",")]
    rows = []
    if args.points:
        grid = [np.array([float(v) for v in q.split(",")]) for q in args.points.split(";")]
    else:
        grid = []
        for sub in itertools.product(values, repeat=len(scanned)):
            grid.append(np.zeros(scene.num_cables))
            grid[-1][scanned] = sub
    for p in grid:
        if not p.any():
            continue
        t = time.perf_counter()
        if args.limit:
            signal.setitimer(signal.ITIMER_REAL, args.limit)
        try:
            X, res = sim.forward(p)
        except SimulationError as exc:
            rows.append({"p": p.tolist(), "error": str(exc), "seconds": time.perf_counter() - t})
            print(p.tolist(), "no equilibrium:", str(exc)[:120], flush=True)
            continue
        except SolveTimeout:
            rows.append({"p": p.tolist(), "timed_out": args.limit})
            print(p.tolist(), f"no answer within {args.limit:g} s", flush=True)
            continue
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        row = {"p": p.tolist(), "seconds": time.perf_counter() - t,
               "iterations": res.solutions[0].iterations}
        for obj in targets + obstacles:   # obstacles: negative where a node is inside
            row[f"{obj.name}_mm"] = 1e3 * float(np.min(obj.shape.sdf(X[-1])))
            if obj.role == "target" and obj.shape.kind in ("cylinder", "capsule"):
                row[f"{obj.name}_wrap_deg"] = float(wrap_angle(
                    X[-1][scene.robot.surface_nodes], obj))
        rows.append(row)
        print(json.dumps(row), flush=True)
    done = [r for r in rows if "error" not in r and "timed_out" not in r]
    if args.out:   # first: every row, those without an answer too
        with open(args.out, "w") as fh:
            json.dump(rows, fh, indent=1)
    if not done:
        print(f"none of the {len(rows)} pull ratios gave an equilibrium")
    for obj in targets if done else ():
        best = min(done, key=lambda r: r[f"{obj.name}_mm"])
        print(f"closest to {obj.name}: {best[f'{obj.name}_mm']:.1f} mm at p = {best['p']}")
        if f"{obj.name}_wrap_deg" in best:
            most = max(done, key=lambda r: r[f"{obj.name}_wrap_deg"])
            print(f"largest wrap round {obj.name}: {most[f'{obj.name}_wrap_deg']:.0f} degrees "
                  f"at p = {most['p']}")


if __name__ == "__main__":
    main()
