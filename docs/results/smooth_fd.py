"""Why ``gradcheck --coverage smooth --fd`` misses 1e-2 at wide steps on generated scenes
(docs/rendering.md, "Finite differences at wide steps"): the derivative of the smooth loss
along a line of p, on the generated scenes of ``tests/test_smooth_scans.py`` (their linear
stand-in simulator in float64, float64 rendering).

    python docs/results/smooth_fd.py fd SEED [--scale M]
    python docs/results/smooth_fd.py scan SEED COMPONENT

``fd``: the analytic gradient at the scene's p and central differences at steps 1e-3, 5e-3
and 2e-2, relative differences as ``gradcheck`` reports them, with the rigs' resolution
times M. ``scan``: dl/dp_c at 501 points over ``p +- 0.025 e_c``; every step where it changes
by more than 0.5 % of its largest value is bisected and its change attributed to the robot's
depth at covered pixels (coverage 1), its depth at soft pixels, its coverage, and the
objective; then the gradient's depth part and coverage part at 17 points over ``+- 0.02``.
A minute or two per call on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

import cablegrad as cg  # noqa: E402
from cablegrad.chain.gradcheck import relative_difference  # noqa: E402


def pipeline(seed: int, scale: int = 1):
    from pipeline_doubles import LinearSimulator, register_doubles
    from test_smooth_scans import random_scene

    class Float64Linear(LinearSimulator):
        """The stand-in in float64 (its float32 positions would hide the differences of
        1e-7 in p by which the jumps below are taken apart)."""

        def forward(self, p):
            p = self.check_pull_ratios(p)
            return (self.scene.robot.nodes[None] + np.einsum(
                "tc,ctnk->tnk", self._weights(p), self.modes64), p.shape)

    register_doubles()
    scene, rng = random_scene(seed)
    p = rng.uniform(0.05, 0.5, 2)
    ball = scene.objects[0]
    rig = dataclasses.replace(ball.rig, resolution=ball.rig.resolution * scale)
    scene = dataclasses.replace(scene, objects=[dataclasses.replace(ball, rig=rig)])
    from pipeline_doubles import bending_modes

    sim = Float64Linear(scene)
    sim.modes64 = bending_modes(scene)
    pipe = cg.Pipeline(scene, simulator=sim, renderer="torch", objective="reach",
                       renderer_options={"dtype": "float64"})
    return pipe, p, rig.resolution


def fd(seed: int, scale: int) -> None:
    pipe, p, res = pipeline(seed, scale)
    loss, residuals = pipe.forward(p)
    g = pipe.vjp(residuals)
    out = [f"seed {seed}, {res} px: analytic {np.array2string(g, precision=5)}"]
    for h in (1e-3, 5e-3, 2e-2):
        c = np.array([(pipe.loss(p + h * e) - pipe.loss(p - h * e)) / (2 * h)
                      for e in np.eye(len(p))])
        out.append(f"step {h:g}: {relative_difference(g, c):.2e}")
    print("; ".join(out))


def _images(pipe, p):
    loss, r = pipe.forward(p)
    return {k: (np.asarray(v.robot_depth, float), np.asarray(v.robot_mask, float))
            for k, v in r.images.items()}, r


def scan(seed: int, comp: int) -> None:
    pipe, p, res = pipeline(seed)
    e = np.eye(len(p))[comp]
    ts = np.linspace(-0.025, 0.025, 501)
    gs = []
    for part in np.array_split(p[None] + ts[:, None] * e[None], 20):
        _, r = pipe.forward_batch(part)
        gs.extend(np.asarray(pipe.vjp_batch(r)).reshape(len(part), -1)[:, comp])
    gs = np.asarray(gs)
    print(f"seed {seed}, {res} px, dl/dp_{comp} over p +- 0.025: from {gs.min():.4e} to "
          f"{gs.max():.4e}, {gs[250]:.4e} at p; total variation {np.abs(np.diff(gs)).sum():.3e}")

    def grad(t):
        return pipe.vjp(pipe.forward(p + t * e)[1])[comp]

    big = np.nonzero(np.abs(np.diff(gs)) > 0.005 * np.abs(gs).max())[0]
    totals = dict.fromkeys(("covered depth", "soft depth", "coverage", "objective"), 0.0)
    for j in big:
        a, b, ga, gb = ts[j], ts[j + 1], gs[j], gs[j + 1]
        for _ in range(22):
            m = 0.5 * (a + b)
            gm = grad(m)
            a, ga, b, gb = (m, gm, b, gb) if abs(gm - ga) < abs(gm - gb) else (a, ga, m, gm)
        d = 1e-7
        L0, _ = _images(pipe, p + (a - d) * e)
        L1, rl = _images(pipe, p + a * e)
        R0, rr = _images(pipe, p + b * e)
        R1, _ = _images(pipe, p + (b + d) * e)
        dl, cl = pipe.objective.vjp(rl.objective), pipe.objective.coverage_vjp(rl.objective)
        dr, cr = pipe.objective.vjp(rr.objective), pipe.objective.coverage_vjp(rr.objective)
        parts = dict.fromkeys(totals, 0.0)
        for k in L0:
            sd = (R1[k][0] - R0[k][0]) / d - (L1[k][0] - L0[k][0]) / d
            sc = (R1[k][1] - R0[k][1]) / d - (L1[k][1] - L0[k][1]) / d
            gd, gc = np.asarray(dl.get(k, 0.0)), np.asarray(cl.get(k, 0.0))
            full = L1[k][1] >= 1
            parts["covered depth"] += float((gd * sd)[full].sum())
            parts["soft depth"] += float((gd * sd)[~full].sum())
            parts["coverage"] += float((gc * sc).sum())
            parts["objective"] += float(
                ((np.asarray(dr.get(k, 0.0)) - gd) * (R1[k][0] - R0[k][0]) / d).sum()
                + ((np.asarray(cr.get(k, 0.0)) - gc) * (R1[k][1] - R0[k][1]) / d).sum())
        for q in parts:
            totals[q] += abs(parts[q])
        print(f"  jump of dl/dp at p + {a:+.6f} e: {gb - ga:+.2e} = "
              + ", ".join(f"{q} {v:+.1e}" for q, v in parts.items()))
    print(f"  {len(big)} jumps over 0.5 %; sum of |parts|: "
          + ", ".join(f"{q} {v:.2e}" for q, v in totals.items()))
    print("  depth part and coverage part of dl/dp along the line:")
    for t in np.linspace(-0.02, 0.02, 17):
        _, r = pipe.forward(p + t * e)
        d_depth = pipe.objective.vjp(r.objective)
        d_cov = pipe.objective.coverage_vjp(r.objective)
        zero_d = {k: v * 0 for k, v in d_depth.items()}
        zero_c = {k: v * 0 for k, v in d_cov.items()}
        split = []
        for a, b in ((d_depth, zero_c), (zero_d, d_cov)):
            dX = pipe._render_vjp(r.renderer, r.images, a, b)
            split.append(float(pipe.simulator.vjp(r.simulator, np.asarray(dX))[comp]))
        print(f"    p + {t:+.4f} e: depth {split[0]:+.4e}, coverage {split[1]:+.4e}, "
              f"sum {sum(split):+.4e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["fd", "scan"])
    ap.add_argument("seed", type=int)
    ap.add_argument("component", type=int, nargs="?", default=0)
    ap.add_argument("--scale", type=int, default=1)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.what == "fd":
        fd(args.seed, args.scale)
    else:
        scan(args.seed, args.component)


if __name__ == "__main__":
    main()
