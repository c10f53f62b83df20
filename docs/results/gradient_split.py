"""Where does the gradient at p = 0 point, and why? The gradient of a shipped scene's
quick-variant loss split by object, by term and by frame (docs/rendering.md, "Why smooth
coverage did not solve the tasks").

One forward rollout at p = 0 (or ``--p``), then one backward per part: the loss's cotangent in
the robot's depth images (the depth term) and, with smooth coverage, in its coverage (the
coverage term), each object's alone, over all loss frames and the last one; the parts add up to
the pipeline's gradient (the VJPs are linear in the cotangent). With smooth coverage it also
reports, per object, how the robot's coverage of the object's views (``sum c_r c_s`` over every
view and frame) changes along the descent direction ``-grad / |grad|``: a negative number means
that descent covers less of that object, that is, leaves its views.

    python docs/results/gradient_split.py NAME {hard,smooth} [--options JSON] [--p P]

``--options`` replaces the scene's ``[objective] options`` (a JSON object, for example
``'{"unseen_gap": 0.02}'``; ``{}`` for the paper's equations). About a minute per call on a
2-core CPU (warp simulator, torch renderer).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

import cablegrad as cg
from cablegrad.chain.pipeline import astype_like, to_framework, to_numpy


def _gradient(pipe, res, p, d_images, d_coverages):
    """``dl/dp`` for the depth and coverage cotangents given (the pipeline's own backward)."""
    dX = pipe._render_vjp(res.renderer, res.images, d_images, d_coverages)
    dX = astype_like(to_framework(dX, pipe.sim_framework, pipe.device), res.X)
    return to_numpy(pipe.simulator.vjp(res.simulator, dX)).astype(np.float64).reshape(p.shape)


def _per_cable(g):
    return (g if g.ndim == 1 else g.sum(0)).tolist()


def _last_frame(d: dict) -> dict:
    """The cotangents `d` with every frame but the last set to 0."""
    import array_api_compat

    out = {}
    for k, v in d.items():
        xp = array_api_compat.array_namespace(v)
        keep = np.zeros((v.shape[0],) + (1,) * (len(v.shape) - 1))
        keep[-1] = 1.0
        out[k] = v * xp.asarray(keep, dtype=v.dtype, device=array_api_compat.device(v))
    return out


def split(name: str, coverage: str, options: dict | None, p_value: float = 0.0) -> dict:
    """The split gradient of scene `name`'s quick variant (see the module docstring)."""
    scene = cg.load_scene(name, "quick")
    scene = dataclasses.replace(scene, render=dataclasses.replace(scene.render,
                                                                  coverage=coverage))
    pipe = cg.Pipeline(scene, simulator="warp", renderer="torch", objective_options=options)
    opt = scene.optimizer
    shape = (len(scene.cables),) if opt.keyframes == 1 else (opt.keyframes, len(scene.cables))
    p = np.full(shape, float(p_value))
    loss, res = pipe.forward(p)
    obj = pipe.objective
    d_depth = obj.vjp(res.objective, 1.0)
    d_cover = obj.coverage_vjp(res.objective, 1.0)
    total = pipe.vjp(res)
    out = {"scene": name, "coverage": coverage, "objective": pipe.objective_name,
           "options": dataclasses.asdict(obj.options), "loss": float(loss),
           "grad": _per_cable(total), "objects": {}}
    zero_d = {k: v * 0 for k, v in d_depth.items()}
    zero_c = {k: v * 0 for k, v in d_cover.items()}
    descent = -total / (np.linalg.norm(total) + 1e-300)
    for o in d_depth:
        im = res.images[o]
        rm = np.asarray(to_numpy(im.robot_mask), np.float64)
        om = np.asarray(to_numpy(im.object_mask), np.float64)
        entry = {"role": im.role,
                 "coverage_last_frame": float((rm[-1] * om).sum() / max(om.sum(), 1.0))}
        parts = {"depth": (zero_d | {o: d_depth[o]}, zero_c)}
        if d_cover:
            parts["coverage"] = (zero_d, zero_c | {o: d_cover[o]})
        for term, (di, dc) in parts.items():
            entry[term] = _per_cable(_gradient(pipe, res, p, di, dc))
            if rm.shape[0] > 1:
                entry[term + " (last frame)"] = _per_cable(
                    _gradient(pipe, res, p, _last_frame(di), _last_frame(dc)))
        if coverage == "smooth":
            ones = zero_c | {o: im.robot_depth * 0 + im.object_mask[None] * 1.0}
            g_cov = _gradient(pipe, res, p, zero_d, ones)
            covered = float((rm * om[None]).sum())
            rate = float((g_cov * descent).sum())
            entry["covered_pixels"] = covered
            entry["coverage_change_along_descent_percent"] = 100 * rate / max(covered, 1e-12)
        out["objects"][o] = entry
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("coverage", choices=("hard", "smooth"))
    ap.add_argument("--options", type=json.loads, default=None,
                    help="the objective's options as a JSON object (default: the scene's)")
    ap.add_argument("--p", type=float, default=0.0, help="every pull ratio's value (default 0)")
    args = ap.parse_args(argv)
    r = split(args.scene, args.coverage, args.options, args.p)

    def fmt(v):
        return "[" + ", ".join(f"{x:.2e}" for x in v) + "]"

    print(f"{r['scene']} ({r['coverage']} coverage), {r['objective']} {r['options']}: "
          f"loss {r['loss']:.6g}, grad {fmt(r['grad'])}")
    for o, e in r["objects"].items():
        print(f"  {o} ({e['role']}): robot covers {100 * e['coverage_last_frame']:.2f} % of its "
              f"views at the last frame")
        for key, v in e.items():
            if isinstance(v, list):
                print(f"    {key:24s} {fmt(v)}")
        if "covered_pixels" in e:
            print(f"    along -grad: coverage of its views changes by "
                  f"{e['coverage_change_along_descent_percent']:+.2f} % per unit step in p")


if __name__ == "__main__":
    main()
