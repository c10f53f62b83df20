"""How rough the quick Cylinder's landscape is where the wraps are (issue 29; docs/results.md,
"Cylinder: why the run from p = 0 missed the wrap").

A grid of constant pull ratios on the shaft-side cables 1 and 4 (the others slack), each
evaluated by one forward rollout of the scene's quick variant (batched, no gradient): the
scene's loss, and the task check of ``tests/test_experiment_grip.py`` at the last frame
(wrap >= 180 degrees, contact, penetration < 1 mm), penetration measured as ``summary.json``
measures it (24 frames over the rollout, one every 1 ms, and the loss frames). Prints one row
per point, then how many points achieve the task, the Spearman rank correlation of loss and
last-frame wrap, and the task result of the lowest-loss point.

    python docs/results/cylinder_capture.py [--scene FILE] [--low 2.5] [--high 5] [--step 0.25]

About 4 s per point on an idle 2-core CPU (warp simulator, torch renderer).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.run import metrics as M
from cablegrad.run.artifacts import PENETRATION_CHECK_INTERVAL

CHUNK = 6


def evaluate(scene, P: np.ndarray) -> list[dict]:
    """Per row of ``P`` ``(B, 5)``: loss, last-frame wrap (degrees), each loss frame's wrap,
    distance (mm), contact fraction, penetration (mm); None for a rollout that blew up."""
    pipe = cg.Pipeline(scene, simulator="warp", renderer="torch")
    sim = scene.simulation
    # summary.json's penetration frames: 24 evenly spaced over the rollout, one every 1 ms and
    # the loss frames.
    every = int(np.ceil(sim.duration / PENETRATION_CHECK_INTERVAL))
    steps = np.concatenate([np.linspace(0, sim.num_steps, 25)[1:],
                            np.linspace(0, sim.num_steps, min(sim.num_steps, every) + 1)[1:]])
    times = np.unique(np.round(steps).astype(np.int64)) * sim.dt
    dense = dataclasses.replace(scene, simulation=dataclasses.replace(sim, frame_times=times))
    dense_sim = type(pipe.simulator)(dense, device=pipe.device, **pipe.simulator_options)
    target = next(o for o in scene.objects if o.role == "target")
    rows = []
    for start in range(0, len(P), CHUNK):
        chunk = P[start:start + CHUNK]
        try:
            ev = pipe.evaluate_batch(chunk, grad=False)
            X_dense = to_numpy(dense_sim.forward_batch(chunk)[0]).astype(np.float64)
        except cg.SimulationError:
            rows.extend([None] * len(chunk))
            continue
        for b in range(len(chunk)):
            member = ev.member(b)
            X = member.positions().astype(np.float64)
            surface = X[-1][scene.robot.surface_nodes]
            rows.append({
                "p": chunk[b].tolist(), "loss": float(member.loss),
                "wrap": M.wrap_angle(surface, target),
                "wraps": [M.wrap_angle(x[scene.robot.surface_nodes], target) for x in X],
                "distance": 1e3 * M.target_distance(scene, surface, target),
                "contact": M.contact_fraction(member.images_as("numpy")[target.name]),
                "penetration": 1e3 * M.obstacle_penetration(np.concatenate([X_dense[b], X]),
                                                            target)})
    return rows


def achieved(row: dict) -> bool:
    """The slow test's check (tests/test_experiment_grip.py), at constant pull ratios."""
    return row["wrap"] >= 180.0 and row["contact"] > 0 and row["penetration"] < 1.0


def main(argv=None) -> None:
    from scipy.stats import spearmanr

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="cylinder", help="scene file or name (its quick variant)")
    ap.add_argument("--low", type=float, default=2.5)
    ap.add_argument("--high", type=float, default=5.0)
    ap.add_argument("--step", type=float, default=0.25)
    args = ap.parse_args(argv)
    scene = cg.load_scene(args.scene, "quick")
    values = np.arange(args.low, args.high + 1e-9, args.step)
    P = np.array([[0.0, a, 0.0, 0.0, b] for a in values for b in values])
    rows = evaluate(scene, P)
    print("| p1 | p4 | loss | wrap, last frame (each loss frame) | distance (mm) | "
          "penetration (mm) | achieved? |\n| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        if r is None:
            continue
        wraps = ", ".join(f"{w:.0f}" for w in r["wraps"])
        print(f"| {r['p'][1]:g} | {r['p'][4]:g} | {r['loss']:.6f} | {r['wrap']:.0f} ({wraps}) | "
              f"{r['distance']:.1f} | {r['penetration']:.2f} | "
              f"{'yes' if achieved(r) else 'no'} |")
    stable = [r for r in rows if r is not None]
    best = min(stable, key=lambda r: r["loss"])
    rho = spearmanr([r["loss"] for r in stable], [-r["wrap"] for r in stable]).statistic
    print(f"\n{len(stable)} of {len(rows)} points stable; {sum(map(achieved, stable))} achieve "
          f"the task; {sum(r['wrap'] >= 180 for r in stable)} wrap >= 180 degrees at the last "
          f"frame; Spearman rho of loss and minus the wrap {rho:.2f}; lowest loss "
          f"{best['loss']:.6f} at p1 = {best['p'][1]:g}, p4 = {best['p'][4]:g}: wrap "
          f"{best['wrap']:.0f} degrees, penetration {best['penetration']:.2f} mm, "
          f"{'achieved' if achieved(best) else 'not achieved'}; largest penetration "
          f"{max(r['penetration'] for r in stable):.2f} mm")


if __name__ == "__main__":
    main()
