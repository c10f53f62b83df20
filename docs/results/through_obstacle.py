"""Does the quick Avoidance loss see a robot that passes through an obstacle? (docs/results.md,
"Avoidance through an obstacle").

Three pull ratios of the quick Avoidance: p = 0, the hard-coverage run's result (touches the
ball, never inside an obstacle; docs/results.md, "Loss against task") and the smooth-coverage
run's result (touches the ball through obstacle 2; "Smooth coverage with the objectives of issue
29"). For each, in hard and smooth coverage: the loss under the shipped objective and with
``obstacle_inside_weight = k``, and per obstacle and loss frame what its cameras see of the
robot (pixels covered, pixels seen inside, the deepest) beside the penetration of the robot's
nodes (:func:`cablegrad.run.metrics.obstacle_penetration`).

    python docs/results/through_obstacle.py [--weights 100 1000 10000] [--frames]

About 2 minutes on an idle 2-core CPU (warp simulator, torch renderer).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import cablegrad as cg
from cablegrad.run import metrics as M

#: (label, pull ratios): the runs' results, as docs/results.md prints them.
SAMPLES = {
    "p = 0": None,
    "hard run's result (achieves)": [
        [0.015, 0.005, 0.405], [0, 0.477, 0], [0.984, 0.634, 0], [0.885, 0.043, 0.007],
        [1.739, 0.018, 1.088], [0.097, 0.166, 1.039], [0, 0.655, 0.747], [0.224, 1.438, 0.842],
        [0, 0.345, 0]],
    "smooth run's result (through obstacle 2)": [
        [0, 0.946, 0.041], [0.008, 0.936, 0.434], [0.783, 0, 0.147], [0.904, 0, 0.216],
        [0.924, 0, 0.349], [0, 0.719, 0.339], [0, 0.959, 0], [0, 0.962, 0], [0, 0, 0]],
}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=float, nargs="+", default=[100.0, 1000.0, 10000.0],
                    help="obstacle_inside_weight values to score beside the shipped objective")
    ap.add_argument("--frames", action="store_true",
                    help="also print, per obstacle and loss frame, what its cameras see")
    args = ap.parse_args(argv)
    scene = cg.load_scene("avoid", "quick")
    shipped = dict(scene.objective.options, alpha=scene.objective.alpha)
    objectives = {"shipped": cg.objective("combined", **shipped)}
    for k in args.weights:
        objectives[f"obstacle_inside_weight = {k:g}"] = cg.objective(
            "combined", **shipped, obstacle_inside_weight=k)
    shape = (scene.optimizer.keyframes, len(scene.cables))
    print("| coverage | pull ratios | " + " | ".join(objectives) + " | deepest node inside an "
          "obstacle over the loss frames (mm) |")
    print("| --- " * (len(objectives) + 3) + "|")
    for coverage in ("hard", "smooth"):
        s = dataclasses.replace(scene, render=dataclasses.replace(scene.render,
                                                                  coverage=coverage))
        pipe = cg.Pipeline(s, simulator="warp", renderer="torch")
        for label, p in SAMPLES.items():
            p = np.zeros(shape) if p is None else np.asarray(p, float)
            ev = pipe.evaluate(p, grad=False)
            images = ev.images_as("numpy")
            X = ev.positions().astype(np.float64)
            inside = {o.name: 1e3 * M.obstacle_penetration(X, o) for o in s.objects
                      if o.role == "obstacle"}
            losses = " | ".join(f"{float(o.loss(images)):.6f}" for o in objectives.values())
            deepest = ", ".join(f"{k} {v:.1f}" for k, v in inside.items())
            print(f"| {coverage} | {label} | {losses} | {deepest} |")
            if not args.frames:
                continue
            for o in s.objects:
                if o.role != "obstacle":
                    continue
                im = images[o.name]
                both = np.asarray(im.robot_mask, float) * np.asarray(im.object_mask, float)[None]
                signed = np.where(both > 0, im.robot_depth - im.object_depth[None], 0.0)
                for t in range(both.shape[0]):
                    node = 1e3 * M.obstacle_penetration(X[t:t + 1], o)
                    print(f"    {o.name} frame {t}: covered {both[t].sum():.0f} px, seen inside "
                          f"{int((signed[t] < 0).sum())} px (deepest {-1e3 * signed[t].min():.2f}"
                          f" mm), deepest node {node:.2f} mm")


if __name__ == "__main__":
    main()
