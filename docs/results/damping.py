"""The damping comparison of docs/physics.md ("Damping models"): the short trunk's first swing
mode under ``material.damping_model = "relative"`` and ``"warp.sim"``, and a scan of constant pull
ratios for the closest resting shape to the Reach ball under each.

Decay: the Reach scene's trunk (quick mesh: generator resolution 0.5, 610 nodes, dt 1.25e-4 s)
starts at rest, cable 0 is pulled to p = 1 over 0.05 s, held to 0.3 s and released over 0.05 s;
the tip's horizontal displacement from its mean over the free part is recorded every 2 ms. The
damping ratio comes from the logarithmic decrement of successive positive peaks (one per cycle,
between upward zero crossings),
``delta = ln(A_n / A_{n+1})`` fitted over all free peaks, ``zeta = delta / sqrt(4 pi^2 +
delta^2)``.

Scan: constant p on a grid over the three cables, each rollout ``--scan-seconds`` long; the
distance is the smallest node-to-ball-surface distance averaged over the last 0.2 s (the
resting shape where the motion has settled; the spread over those frames is reported too).

Run ``python docs/results/damping.py`` (writes docs/images/damping-decay.png and prints the
numbers; about 10 minutes on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from pathlib import Path

import numpy as np

import cablegrad as cg
from cablegrad.frameworks import to_numpy

ROOT = Path(__file__).resolve().parents[2]


def with_settings(scene, model: str, duration: float, frame_dt: float):
    """`scene` with ``material.damping_model = model`` and frames every `frame_dt` s over
    `duration` s."""
    sim = scene.simulation
    frames = np.round(np.arange(1, int(round(duration / frame_dt)) + 1) * frame_dt, 9)
    return dataclasses.replace(
        scene, material=dataclasses.replace(scene.material, damping_model=model),
        simulation=dataclasses.replace(sim, duration=duration, frame_times=frames))


def decay(scene, model: str, duration: float):
    """Tip trajectory ``(t, horizontal displacement)`` after a step pull and release, and the
    fitted logarithmic decrement and damping ratio."""
    frame_dt = 2e-3
    sc = with_settings(scene, model, duration, frame_dt)
    keys_t = np.arange(0.0, duration + 1e-9, 0.05)
    p = np.zeros((len(keys_t), sc.num_cables))
    p[(keys_t > 0.01) & (keys_t < 0.31), 0] = 1.0
    X = to_numpy(cg.simulator("warp", sc).simulate(p))
    tip = int(np.argmin(sc.robot.nodes[:, 1]))
    t = sc.simulation.frame_times
    free = t >= 0.4
    h = X[free, tip][:, [0, 2]]
    h = h - h.mean(0)
    axis = np.linalg.svd(h, full_matrices=False)[2][0]     # the swing's plane
    s = h @ axis
    # One peak per cycle of the swing: the largest value between successive upward zero
    # crossings (so ripples of faster modes do not count as peaks).
    up = np.flatnonzero((s[:-1] < 0) & (s[1:] >= 0))
    peaks = [a + int(np.argmax(s[a:b])) for a, b in zip(up[:-1], up[1:], strict=True)]
    amps = s[peaks]
    keep = amps > 0
    peaks, amps = list(np.asarray(peaks)[keep]), amps[keep]
    if len(amps) >= 2:
        slope = np.polyfit(np.arange(len(amps)), np.log(amps), 1)[0]
        delta = -slope
        period = float(np.mean(np.diff(t[free][peaks])))
    else:
        delta, period = float("nan"), float("nan")
    zeta = delta / np.sqrt(4 * np.pi ** 2 + delta ** 2)
    return t[free], s, {"peaks": len(amps), "period_s": period, "log_decrement": float(delta),
                        "damping_ratio": float(zeta),
                        "first_amplitude_mm": float(amps[0] * 1e3) if len(amps) else None,
                        "last_amplitude_mm": float(amps[-1] * 1e3) if len(amps) else None}


def scan(scene, model: str, seconds: float, values):
    """Smallest node-to-ball distance of the settled shape over a grid of constant p."""
    ball = next(o for o in scene.objects if o.role == "target")
    sc = with_settings(scene, model, seconds, 0.02)
    sim = cg.simulator("warp", sc)
    tail = sc.simulation.frame_times >= seconds - 0.2 - 1e-9
    best = None
    rows = []
    for p in itertools.product(values, repeat=sc.num_cables):
        if not any(p):
            continue
        try:
            X = to_numpy(sim.simulate(np.array(p, float)))
        except cg.errors.SimulationError:
            continue
        d = np.array([np.min(ball.sdf(x)) for x in X[tail]])
        rows.append((p, float(d.mean()), float(d.max() - d.min())))
        if best is None or d.mean() < best[1]:
            best = rows[-1]
    return best, rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="decay horizon (s)")
    ap.add_argument("--scan-seconds", type=float, default=2.0)
    ap.add_argument("--scan-values", type=float, nargs="*", default=[0.0, 0.5, 1.0, 1.5, 2.0])
    ap.add_argument("--no-scan", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "docs/images/damping-decay.png"))
    args = ap.parse_args()
    scene = cg.load_scene("reach", variant="quick")
    # The cables' via-point damping b (0.01 kg/s, Table 1) also acts on absolute velocities; the
    # b = 0 runs isolate the material's damping, which is what the two models differ in.
    no_b = dataclasses.replace(scene, cables=[dataclasses.replace(c, damping=0.0)
                                              for c in scene.cables])
    out = {}
    curves = {}
    for label, sc, model in (("relative", scene, "relative"), ("warp.sim", scene, "warp.sim"),
                             ("relative, b = 0", no_b, "relative"),
                             ("warp.sim, b = 0", no_b, "warp.sim")):
        t0 = time.perf_counter()
        t, s, stats = decay(sc, model, args.seconds)
        stats["seconds"] = round(time.perf_counter() - t0, 1)
        curves[label] = (t, s)
        out[label] = {"decay": stats}
        print(label, json.dumps(stats), flush=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
    for ax, labels, title in ((axes[0], ("relative", "warp.sim"), "Table 1 cables (b = 0.01 kg/s)"),
                              (axes[1], ("relative, b = 0", "warp.sim, b = 0"),
                               "cables without via-point damping (b = 0)")):
        for label, style in zip(labels, ("-", "--"), strict=True):
            t, s = curves[label]
            z = out[label]["decay"]["damping_ratio"]
            ax.plot(t, s * 1e3, style, lw=0.9, label=f"{label.split(',')[0]} (zeta = {z:.3g})")
        ax.set_ylabel("tip swing (mm)")
        ax.set_title(f"short trunk (quick mesh), free swing after a 0.3 s pull; {title}",
                     fontsize=9)
        ax.legend(fontsize=8)
    axes[1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print("wrote", args.out)
    if not args.no_scan:
        for model in ("relative", "warp.sim"):
            out.setdefault(model, {})
            t0 = time.perf_counter()
            best, rows = scan(scene, model, args.scan_seconds, args.scan_values)
            out[model]["scan"] = {"best_p": best[0], "distance_mm": round(best[1] * 1e3, 2),
                                  "spread_mm": round(best[2] * 1e3, 2), "rollouts": len(rows),
                                  "seconds": round(time.perf_counter() - t0, 1)}
            print(model, json.dumps(out[model]["scan"]), flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
