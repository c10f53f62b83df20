"""Does the loss measure the task? Alignment of each shipped scene's quick-variant loss with its
task metric (issue 29; the table in docs/results.md, "Loss against task").

For each scene, a sample of pull ratios:

- ``start i``: the eight points ``cablegrad run NAME --quick --starts 8`` starts from
  (:func:`cablegrad.run.optimize.draw_starts` with the scene's ``upper`` and ``seed``; start 0 is
  p = 0);
- ``scan t``: ``t p_good`` for pull ratios ``p_good`` known to achieve (or nearly achieve) the
  task, from docs/results/*.md (``GOOD`` below), t in ``SCAN``;
- ``random i``: pull ratios drawn uniformly in ``[0, upper]`` (seeded, ``--random`` of them)
  and as many in ``[0, upper / 3]``, where the shipped runs' results lie.

Each sample is one forward rollout (the samples of a scene go through
:meth:`cablegrad.Pipeline.evaluate_batch` in chunks); its depth images are scored by each
objective of :func:`objectives`: ``before``, the scene file's objective before issue 29
(``BEFORE``), and ``shipped``, the scene file's objective as it is. A sample's
task metric (``deficit``, lower is better) and whether it achieves the task are those of the
slow tests' quick-variant checks (``TASKS`` below), computed with
:mod:`cablegrad.run.metrics` at the last frame; penetration is checked on the loss frames, and
for every sample that passes the other checks again on the frames ``summary.json`` checks (24
frames over the rollout, a frame every 1 ms and the loss frames, for targets and obstacles).

Per scene and objective the script prints the Spearman rank correlation of loss and deficit,
the task result of the lowest-loss sample, and how many samples achieve the task, as the
markdown rows of docs/results.md; ``--json`` keeps every sample's numbers.

    python docs/results/alignment.py [--scenes reach avoid cylinder egg] [--random 6]
        [--json PATH] [--progress PATH] [--cache DIR [--recheck] [--alternatives] [--samples]]

``--alternatives`` also scores the cached samples with the alternative target terms of
docs/experiments.md ("Objectives whose minimum is the task"): the paper's, the saturated gap
(the shipped ``unseen_gap``), a gap clipped at D, and the paper's plus D per pixel not in
contact, and the two-sided gap ``|I_r - I_s|`` (pressing into the target costs too); over all
loss frames and over the last one; and ``inside``, the clipped gap with every pixel where the
robot is seen more than 0.5 mm inside the target costing D as well (pressing in costs as much
as missing); and ``clipped+inside xK``, the clipped gap plus K times the depth the robot is
seen inside the target (the ``inside_weight`` option of ``grip``).

About 2 to 6 minutes per scene on an idle 2-core CPU (warp simulator, torch renderer).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

import cablegrad as cg
from cablegrad.run import metrics as M

#: Pull ratios from docs/results/*.md that achieve (or, Cylinder's second, nearly achieve) each
#: quick task.
GOOD = {
    # reach.md, quick variant: the run's final pull ratios (touches the ball).
    "reach": [[[0.0, 1.2053, 0.3532], [1.2832, 0.0, 0.1875], [0.6641, 0.0, 0.3588],
               [0.0, 1.1837, 0.2344], [0.0, 0.3411, 0.0]]],
    # avoid.md, quick variant: the run's final pull ratios (touches, never inside).
    "avoid": [[[0.3194, 0.0, 0.3742], [0.0677, 0.4788, 0.0281], [0.8962, 0.7468, 0.0],
               [0.92, 0.0, 0.1206], [1.7831, 0.0538, 1.3227], [0.2052, 0.1421, 1.0572],
               [0.0, 0.6901, 0.8076], [0.1581, 1.5307, 0.8696], [0.0, 0.2942, 0.0]]],
    # cylinder.md: the 201-degree wrap of 2026-12-16, and [0, 4, 0, 0, 4] (178 degrees).
    "cylinder": [[0.0, 3.134, 0.0, 0.189, 4.579], [0.0, 4.0, 0.0, 0.0, 4.0]],
    # egg.md, quick variant: the best iterate (every finger on the egg).
    "egg": [[1.13, 1.14, 1.13, 1.17, 1.18]],
}
SCAN = (0.5, 0.8, 0.9, 1.0, 1.1)
CHUNK = 6


def _target(scene):
    return next(o for o in scene.objects if o.role == "target")


def _deficit_reach(scene, m):
    d = m["ball"]["target_distance"]
    return d, d <= 3e-3


def _deficit_avoid(scene, m):
    d = m["ball"]["target_distance"]
    inside = sum(m[o.name]["obstacle_penetration"] for o in scene.objects
                 if o.role == "obstacle")
    return d + inside, d <= 5e-3 and inside == 0.0


def _deficit_cylinder(scene, m):
    c = m["cylinder"]
    # Distance while apart; once touching, minus the arc length wrapped round the shaft; plus
    # any penetration past the 1 mm the check allows.
    deficit = (c["target_distance"] - np.radians(c["wrap_angle"]) * _target(scene).shape.radius
               + max(0.0, c["target_penetration"] - 1e-3))
    ok = (c["wrap_angle"] >= 180.0 and c["contact_fraction"] > 0
          and c["target_penetration"] < 1e-3)
    return deficit, ok


def _deficit_egg_before(scene, m):
    """The Egg deficit of the tables before 2026-12-22's second one: the farthest finger's
    distance plus penetration past 1 mm (it ranks a grip pressing 1.5 mm in, which fails, ahead
    of one with a finger 1.4 mm away, which achieves)."""
    e = m["egg"]
    worst = max(e["part_distance"].values())
    return (worst + max(0.0, e["target_penetration"] - 1e-3),
            worst <= 2e-3 and e["target_penetration"] < 1e-3)


def _deficit_egg(scene, m):
    """The larger of the farthest finger's distance over the 2 mm the check allows and the
    penetration over its 1 mm: below 1 exactly where the task is achieved, and graded on both
    sides (a grip pressing less far in, or a finger nearer, is better)."""
    e = m["egg"]
    worst = max(e["part_distance"].values())
    return (max(worst / 2e-3, e["target_penetration"] / 1e-3),
            worst <= 2e-3 and e["target_penetration"] < 1e-3)


#: scene -> (task check as text, deficit as text, function (scene, metrics) -> (deficit, ok)),
#: the slow tests' checks (tests/test_experiment_*.py).
TASKS = {
    "reach": ("target_distance <= 3 mm", "target_distance", _deficit_reach),
    "avoid": ("target_distance <= 5 mm, no obstacle penetration",
              "target_distance + obstacle penetration", _deficit_avoid),
    "cylinder": ("wrap >= 180 deg, contact > 0, penetration < 1 mm",
                 "target_distance - radius x wrap (rad) + penetration past 1 mm",
                 _deficit_cylinder),
    "egg": ("every finger <= 2 mm, penetration < 1 mm",
            "max(farthest finger's distance / 2 mm, penetration / 1 mm), no unit", _deficit_egg),
}


def format_deficit(scene: str, deficit: float) -> str:
    """A deficit as the tables print it: millimetres, or Egg's ratio (no unit)."""
    return f"{deficit:.2f}" if scene == "egg" else f"{1e3 * deficit:.1f} mm"


#: Each scene file's [objective] before issue 29 (commit 3f33648): name and options.
BEFORE = {"reach": ("reach", {}), "cylinder": ("grip", {}), "egg": ("grip", {}),
          "avoid": ("combined", {"alpha": 0.025, "margin": 0.01, "push_out": True,
                                 "target_frames": 1})}


def objectives(name: str, scene) -> dict:
    """``{"before": objective, "shipped": objective}``: the scene file's objective before
    issue 29 and as it is now."""
    s = scene.objective
    options = dict(s.options)
    if s.name == "combined":
        options["alpha"] = s.alpha
    return {"before": cg.objective(BEFORE[name][0], **BEFORE[name][1]),
            "shipped": cg.objective(s.name, **options)}


def samples(name: str, scene, n_random: int) -> tuple[list[str], np.ndarray]:
    from cablegrad.run.optimize import draw_starts

    opt = scene.optimizer
    shape = (len(scene.cables),) if opt.keyframes == 1 else (opt.keyframes, len(scene.cables))
    upper = np.broadcast_to(np.asarray(opt.upper, float), shape)
    labels, P = [], []
    for i, p in enumerate(draw_starts(shape, 8, opt.upper, opt.seed)):
        labels.append(f"start {i}")
        P.append(p)
    for g, good in enumerate(GOOD[name]):
        for t in SCAN:
            labels.append(f"scan {g}: {t:g} p_good")
            P.append(np.minimum(t * np.asarray(good, float), upper))
    rng = np.random.default_rng(29)
    for box in (1.0, 1.0 / 3.0):
        for i in range(n_random):
            labels.append(f"random {i} in [0, {box:.2g} upper]")
            P.append(rng.uniform(0.0, box, shape) * upper)
    return labels, np.asarray(P, float)


def task_metrics(scene, X: np.ndarray, images: dict, X_obstacles: np.ndarray | None = None
                 ) -> dict:
    """The metrics the task checks read: distances, wrap and contact at the last frame of `X`,
    penetration over its frames (obstacles: over `X_obstacles` where given)."""
    surface = X[-1][scene.robot.surface_nodes]
    out = {}
    for obj in scene.objects:
        if obj.role == "obstacle":
            out[obj.name] = {"obstacle_penetration": M.obstacle_penetration(
                X if X_obstacles is None else X_obstacles, obj)}
            continue
        m = {"target_distance": M.target_distance(scene, surface, obj),
             "target_penetration": M.obstacle_penetration(X, obj),
             "contact_fraction": M.contact_fraction(images[obj.name])}
        if obj.shape.kind in ("cylinder", "capsule"):
            m["wrap_angle"] = M.wrap_angle(surface, obj)
        if scene.parts:
            m["part_distance"] = M.part_distance(scene, X[-1], obj)
        out[obj.name] = m
    return out


def summary_frames(pipe, p: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The frames on which ``summary.json`` checks penetration of targets and obstacles alike:
    24 over the rollout, one every 1 ms (:func:`cablegrad.run.artifacts.penetration_rollout`)
    and the loss frames `X`."""
    from cablegrad.run.artifacts import dense_rollout, penetration_rollout

    return np.concatenate([dense_rollout(pipe, p, 24)[1], penetration_rollout(pipe, p), X])


def evaluate_scene(name: str, n_random: int, log, cache: Path | None = None) -> dict:

    if cache is not None and (cache / f"{name}.json").exists():
        return rescore(name, cache)

    scene = cg.load_scene(name, "quick")
    pipe = cg.Pipeline(scene, simulator="warp", renderer="torch")
    objs = objectives(name, scene)
    labels, P = samples(name, scene, n_random)
    check = TASKS[name][2]
    rows, stored = [], {}
    t0 = time.perf_counter()
    for start in range(0, len(P), CHUNK):
        try:
            ev = pipe.evaluate_batch(P[start:start + CHUNK], grad=False)
            members = [ev.member(b) for b in range(len(ev.losses))]
        except cg.SimulationError:   # a member blew up: evaluate one by one, skip that one
            members = []
            for p in P[start:start + CHUNK]:
                try:
                    members.append(pipe.evaluate(p, grad=False))
                except cg.SimulationError:
                    members.append(None)
        for b, ev_b in enumerate(members):
            i = start + b
            if ev_b is None:
                rows.append({"label": labels[i], "p": P[i].tolist(), "unstable": True})
                continue
            images = ev_b.images_as("numpy")
            X = ev_b.positions().astype(np.float64)
            m = task_metrics(scene, X, images)
            deficit, ok = check(scene, m)
            if ok:   # confirm the penetration on the frames summary.json checks
                m = task_metrics(scene, summary_frames(pipe, P[i], X), images)
                deficit, ok = check(scene, m)
            rows.append({"label": labels[i], "p": P[i].tolist(), "metrics": m,
                         "deficit": float(deficit), "achieved": bool(ok),
                         "loss": {k: float(o.loss(images)) for k, o in objs.items()}})
            if cache is not None:
                for obj, im in images.items():
                    stored.setdefault(obj, []).append(np.stack(
                        [im.robot_depth, np.asarray(im.robot_mask, np.float32)]))
                    stored.setdefault(f"{obj}.object", [np.stack(
                        [im.object_depth, np.asarray(im.object_mask, np.float32)])])
        log(f"{name}: {min(start + CHUNK, len(P))}/{len(P)} samples, "
            f"{time.perf_counter() - t0:.0f} s")
    result = {"scene": name, "objective": dataclasses.asdict(scene.objective), "samples": rows,
            "objectives": list(objs)}
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cache / f"{name}.npz", **{k: np.stack(v) for k, v in stored.items()})
        (cache / f"{name}.json").write_text(json.dumps(result))
    return result


def recheck(name: str, cache: Path) -> None:
    """Redo the penetration check of every cached sample that passes the other checks (each
    one's penetration as summary.json checks it), keeping the cache's other numbers."""
    scene = cg.load_scene(name, "quick")
    pipe = cg.Pipeline(scene, simulator="warp", renderer="torch")
    check = TASKS[name][2]
    path = cache / f"{name}.json"
    result = json.loads(path.read_text())
    stable = [r for r in result["samples"] if not r.get("unstable")]
    for r, images in zip(stable, cached_images(name, cache), strict=True):
        m = json.loads(json.dumps(r["metrics"]))
        for obj in m.values():   # would it pass without penetration?
            for key in ("target_penetration", "obstacle_penetration"):
                if key in obj:
                    obj[key] = 0.0
        if not check(scene, m)[1]:
            continue
        p = np.asarray(r["p"])
        X = pipe.evaluate(p, grad=False).positions().astype(np.float64)
        r["metrics"] = task_metrics(scene, summary_frames(pipe, p, X), images)
        deficit, ok = check(scene, r["metrics"])
        r["deficit"], r["achieved"] = float(deficit), bool(ok)
    path.write_text(json.dumps(result))


def cached_images(name: str, cache: Path) -> list[dict]:
    """The stored images of each stable sample, as ``{object: ObjectImages}`` (numpy)."""
    scene = cg.load_scene(name, "quick")
    data = np.load(cache / f"{name}.npz")
    roles = {o.name: o.role for o in scene.objects}
    out = []
    for b in range(len(data[next(iter(roles))])):
        ims = {}
        for obj, role in roles.items():
            rd, rm = data[obj][b]
            od, om = data[f"{obj}.object"][0]
            ims[obj] = cg.ObjectImages(obj, role, rd, rm >= 0.5, od, om >= 0.5)
        out.append(ims)
    return out


def rescore(name: str, cache: Path) -> dict:
    """A cached scene's samples (same rollouts and metrics) scored by today's objectives."""
    scene = cg.load_scene(name, "quick")
    objs = objectives(name, scene)
    result = json.loads((cache / f"{name}.json").read_text())
    stable = [r for r in result["samples"] if not r.get("unstable")]
    check = TASKS[name][2]
    for r, images in zip(stable, cached_images(name, cache), strict=True):
        r["loss"] = {k: float(o.loss(images)) for k, o in objs.items()}
        # The deficit from the cached metrics with today's definition (TASKS).
        deficit, ok = check(scene, r["metrics"])
        r["deficit"], r["achieved"] = float(deficit), bool(ok)
    result["objective"] = dataclasses.asdict(scene.objective)
    result["objectives"] = list(objs)
    return result


def summarize(result: dict) -> dict:
    """Per objective: Spearman rho, the lowest-loss sample and whether it achieves the task."""
    from scipy.stats import spearmanr

    rows = [r for r in result["samples"] if not r.get("unstable")]
    deficit = np.array([r["deficit"] for r in rows])
    achieved = np.array([r["achieved"] for r in rows])
    out = {}
    for key in result["objectives"]:
        loss = np.array([r["loss"][key] for r in rows])
        best = int(np.argmin(loss))
        out[key] = {"rho": float(spearmanr(loss, deficit).statistic),
                    "best": rows[best]["label"], "best_loss": float(loss[best]),
                    "best_deficit": float(deficit[best]),
                    "best_achieved": bool(achieved[best]),
                    "any_achieved": int(achieved.sum()), "samples": len(rows),
                    "unstable": len(result["samples"]) - len(rows)}
    return out


def table(results: list[dict]) -> str:
    lines = ["| scene | task (deficit) | objective | samples (achieving) | Spearman rho, loss "
             "vs deficit | lowest-loss sample | its deficit | achieves the task? |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for res in results:
        task, deficit_text, _ = TASKS[res["scene"]]
        s = summarize(res)
        objective = res["objective"]
        for key, v in s.items():
            name, opts = ((objective["name"], objective["options"]) if key == "shipped" else
                          BEFORE[res["scene"]])
            if key == "shipped" and name == "combined":
                opts = {"alpha": objective["alpha"], **opts}
            opts = ", ".join(f"{k} = {x}" for k, x in opts.items())
            lines.append(
                f"| {res['scene']} | {task} ({deficit_text}) | {key}: `{name}` "
                f"{opts} | {v['samples']} ({v['any_achieved']}) | {v['rho']:.2f} | "
                f"{v['best']} | {format_deficit(res['scene'], v['best_deficit'])} | "
                f"{'yes' if v['best_achieved'] else 'no'} |")
    return "\n".join(lines)


#: The ``inside`` alternative: a pixel where the robot is seen more than this deep inside the
#: target (m) costs as much as an unseen one (pressing in is not gripping; the checks allow 1 mm
#: of penetration, and the penalty contact gives some wherever the robot touches).
INSIDE_TOLERANCE = 5e-4


def _target_term(im, form: str, D: float | None, frames: int | None) -> float:
    """One target's mean cost per pixel under an alternative form (hard coverage, numpy)."""
    both = im.robot_mask & im.object_mask[None]
    unseen = im.object_mask[None] & ~im.robot_mask
    gap = np.where(both, np.maximum(im.robot_depth - im.object_depth[None], 0.0), 0.0)
    if form == "paper":          # equation 4: unseen pixels cost 0
        cost = gap
    elif form == "saturated":    # the shipped option: D gap / (D + gap), unseen D
        cost = np.where(both, D * gap / (D + gap), 0.0) + unseen * D
    elif form == "clipped":      # min(gap, D), unseen D (D = 10 m: the far clip)
        cost = np.where(both, np.minimum(gap, D), 0.0) + unseen * D
    elif form == "contact":      # the paper's term plus D per pixel not within 2 mm
        cost = gap + D * ~(both & (gap <= M.CONTACT_GAP))
    elif form == "two-sided":    # |I_r - I_s| where both are seen: pressing in costs too
        cost = np.where(both, np.abs(im.robot_depth - im.object_depth[None]), 0.0)
    elif form.startswith("clipped+inside"):   # clipped, plus k x the depth seen inside
        k = float(form.split("x")[-1])
        depth_in = np.where(both, np.maximum(im.object_depth[None] - im.robot_depth, 0.0), 0.0)
        cost = np.where(both, np.minimum(gap, D), 0.0) + unseen * D + k * depth_in
    elif form == "inside":       # clipped, and a pixel seen over 0.5 mm inside costs D too
        inside = both & (im.robot_depth - im.object_depth[None] < -INSIDE_TOLERANCE)
        cost = np.where(both & ~inside, np.minimum(gap, D), 0.0) + (unseen | inside) * D
    return float(cost[-frames:].mean() if frames else cost.mean())


ALTERNATIVES = ([("paper", None), ("two-sided", None)]
                + [("saturated", D) for D in (0.002, 0.005, 0.02, 0.05, 0.1)]
                + [("clipped", D) for D in (0.005, 0.02, 0.05, 0.1, 10.0)]
                + [("contact", D) for D in (0.001, 0.01)]
                + [("inside", D) for D in (0.005, 0.02, 10.0)]
                # The shipped option inside_weight = k (k x the depth seen inside the target).
                + [(f"clipped+inside x{k:g}", D) for D in (0.005, 0.02, 10.0)
                   for k in (3.0, 10.0)])


def alternatives(name: str, cache: Path) -> list[str]:
    """Markdown rows: each alternative target term on the cached samples (all loss frames and
    the last one), its Spearman rho and whether its lowest-loss sample achieves the task. The
    obstacle terms of `combined` are the scene file's, as is alpha."""
    from scipy.stats import spearmanr

    scene = cg.load_scene(name, "quick")
    result = rescore(name, cache)
    rows = [r for r in result["samples"] if not r.get("unstable")]
    images = cached_images(name, cache)
    deficit = np.array([r["deficit"] for r in rows])
    s = scene.objective
    if s.name == "combined":
        obstacles = cg.objective("avoid", margin=s.options.get("margin"),
                                 push_out=s.options.get("push_out", False))
    lines = []
    for frames in (None, 1):
        for form, D in ALTERNATIVES:
            loss = []
            for ims in images:
                targets = [im for im in ims.values() if im.role == "target"]
                value = np.mean([_target_term(im, form, D, frames) for im in targets])
                if s.name == "combined":
                    value = s.alpha * value + (1 - s.alpha) * float(obstacles.loss(ims))
                loss.append(value)
            best = int(np.argmin(loss))
            lines.append(f"| {name} | {form} | {D if D is not None else ''} | "
                         f"{'last' if frames else 'all'} | "
                         f"{spearmanr(loss, deficit).statistic:.2f} | {rows[best]['label']} | "
                         f"{'yes' if rows[best]['achieved'] else 'no'} |")
    if s.name == "combined":
        # The shipped objective with obstacle_inside_weight = K (the depth seen inside an
        # obstacle costs K per metre).
        options = dict(s.options, alpha=s.alpha)
        for k in OBSTACLE_INSIDE:
            objective = cg.objective("combined", **options, obstacle_inside_weight=k)
            loss = [float(objective.loss(ims)) for ims in images]
            best = int(np.argmin(loss))
            lines.append(f"| {name} | shipped, obstacle_inside_weight = {k:g} | "
                         f"{options.get('unseen_gap', '')} | "
                         f"{'last' if options.get('target_frames') == 1 else 'all'} | "
                         f"{spearmanr(loss, deficit).statistic:.2f} | {rows[best]['label']} | "
                         f"{'yes' if rows[best]['achieved'] else 'no'} |")
    return lines


#: The obstacle_inside_weight values `alternatives` scores beside a combined scene's objective.
OBSTACLE_INSIDE = (10.0, 100.0, 1000.0)


def sample_rows(name: str, cache: Path) -> list[str]:
    """Markdown rows, one per cached sample: its losses, deficit, whether it achieves the task,
    and per target the share of its pixels the robot covers at the last loss frame and how many
    of those pixels show the robot inside the target (``I_r < I_s``), with the deepest."""
    result = rescore(name, cache)
    rows = [r for r in result["samples"] if not r.get("unstable")]
    lines = []
    for r, ims in zip(rows, cached_images(name, cache), strict=True):
        seen = []
        for obj, im in ims.items():
            if im.role != "target":
                continue
            both = im.robot_mask[-1] & im.object_mask
            signed = np.where(both, im.robot_depth[-1] - im.object_depth, 0.0)
            seen.append(f"{obj}: {100 * both.sum() / max(im.object_mask.sum(), 1):.1f} %, "
                        f"{int((signed < 0).sum())} inside (deepest {-1e3 * signed.min():.1f} mm)")
        losses = ", ".join(f"{k} {v:.6g}" for k, v in r["loss"].items())
        lines.append(f"| {name} | {r['label']} | {losses} | {format_deficit(name, r['deficit'])} | "
                     f"{'yes' if r['achieved'] else 'no'} | {'; '.join(seen)} |")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--random", type=int, default=6,
                    help="random samples per box (two boxes; default 6)")
    ap.add_argument("--json", type=Path, default=None, help="write every sample's numbers here")
    ap.add_argument("--progress", type=Path, default=None, help="append progress lines here")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep each scene's images and metrics here, and where they are already "
                         "kept, score those instead of simulating again (hard coverage)")
    ap.add_argument("--alternatives", action="store_true",
                    help="with --cache: also print the alternative target terms' rows")
    ap.add_argument("--samples", action="store_true",
                    help="with --cache: also print every sample's row (losses, deficit, the "
                         "share of each target's pixels the robot covers at the last frame)")
    ap.add_argument("--recheck", action="store_true",
                    help="with --cache: first redo the penetration check of the cached samples "
                         "that pass the other checks, on the frames summary.json checks")
    args = ap.parse_args(argv)

    def log(line):
        print(line, file=sys.stderr, flush=True)
        if args.progress:
            with open(args.progress, "a") as f:
                f.write(line + "\n")

    if args.recheck and args.cache:
        for name in args.scenes:
            if (args.cache / f"{name}.json").exists():
                recheck(name, args.cache)
    results = []
    for name in args.scenes:
        results.append(evaluate_scene(name, args.random, log, args.cache))
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
    print(table(results))
    if args.alternatives and args.cache:
        print("\n| scene | target term | D (m) | loss frames | Spearman rho | lowest-loss sample "
              "| achieves? |\n| --- | --- | --- | --- | --- | --- | --- |")
        for name in args.scenes:
            print("\n".join(alternatives(name, args.cache)))
    if args.samples and args.cache:
        print("\n| scene | sample | losses | deficit | achieves? | target pixels covered at "
              "the last frame, seen inside |\n| --- | --- | --- | --- | --- | --- |")
        for name in args.scenes:
            print("\n".join(sample_rows(name, args.cache)))


if __name__ == "__main__":
    main()
