"""The scan of docs/results/cylinder.md ("Why the quick run depends on one path"): the quick
Cylinder variant's grip loss and wrap angle over constant pull ratios, with the scene's
damping (``material.mass_damping`` 10 1/s) and with heavier damping.

Two sets of constant pull ratios, each evaluated in one batched forward rollout (no gradient):

- the ray ``t p_w``, t = 0.5, 0.55, ..., 1.3, through the pull ratios
  ``p_w = (0, 3.134, 0, 0.189, 4.579)`` at which the run of 2026-12-16 wrapped 201 degrees;
- the grid of cables 1 and 4 (the -x side, where the gradient at p = 0 points) over
  {0, 1, ..., 5}^2, the other cables slack.

For each: the loss, and ``cablegrad.run.metrics.wrap_angle`` at each of the four loss frames
(0.7, 0.8, 0.9, 1.0 s; the task check reads the last). Run ``python docs/results/cylinder_scan.py``
(writes docs/images/cylinder-quick-scan.png and prints the numbers; about 3 minutes on a 2-core
CPU, ``--alpha 30`` for heavier damping).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

import cablegrad as cg
from cablegrad.run.metrics import wrap_angle

ROOT = Path(__file__).resolve().parents[2]
P_WRAPPED = np.array([0.0, 3.134, 0.0, 0.189, 4.579])
RAY = np.round(np.arange(0.5, 1.301, 0.05), 2)
GRID = np.arange(6.0)


def scan(pipe, scene, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Losses ``(B,)`` and wrap angles ``(B, frames)`` (degrees) of the pull ratios ``P``."""
    target = next(o for o in scene.objects if o.role == "target")
    ev = pipe.evaluate_batch(P, grad=False)
    wraps = []
    for b in range(len(P)):
        X = ev.member(b).positions()
        wraps.append([wrap_angle(x[scene.robot.surface_nodes], target) for x in X])
    return np.asarray(ev.losses, float), np.asarray(wraps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--alpha", type=float, default=None,
                    help="material.mass_damping in 1/s (default: the scene's)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs/images/cylinder-quick-scan.png")
    args = ap.parse_args()
    scene = cg.load_scene("cylinder", "quick")
    if args.alpha is not None:
        scene = dataclasses.replace(scene, material=dataclasses.replace(
            scene.material, mass_damping=args.alpha))
    pipe = cg.Pipeline(scene, simulator="warp", renderer="torch")
    alpha = scene.material.mass_damping

    ray_loss, ray_wrap = scan(pipe, scene, RAY[:, None] * P_WRAPPED)
    print(f"mass_damping {alpha} 1/s; ray t p_w, p_w = {P_WRAPPED.tolist()}")
    for t, l, w in zip(RAY, ray_loss, ray_wrap, strict=True):
        print(f"  t {t:.2f}  loss {l:.6f}  wrap per loss frame {np.round(w).astype(int).tolist()}")
    grid = np.array([[0, a, 0, 0, b] for a in GRID for b in GRID])
    grid_loss, grid_wrap = scan(pipe, scene, grid)
    print("grid over cables 1 and 4 (others 0)")
    for p, l, w in zip(grid, grid_loss, grid_wrap, strict=True):
        print(f"  p1 {p[1]:.0f} p4 {p[4]:.0f}  loss {l:.6f}  wrap per loss frame "
              f"{np.round(w).astype(int).tolist()}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].plot(RAY, ray_loss, "o-", color="k")
    ax[0].set(xlabel="t  (p = t p_w)", ylabel="loss", title="grip loss along the ray")
    for f in range(ray_wrap.shape[1]):
        ax[1].plot(RAY, ray_wrap[:, f], "o-", label=f"loss frame {f + 1}")
    ax[1].axhline(180, color="r", ls="--", lw=1, label="task: 180")
    ax[1].set(xlabel="t  (p = t p_w)", ylabel="wrap angle (degrees)",
              title="wrap along the ray")
    ax[1].legend(fontsize=7)
    n = len(GRID)
    im = ax[2].imshow(grid_wrap[:, -1].reshape(n, n), origin="lower", cmap="viridis",
                      vmin=0, vmax=270, extent=(-0.5, n - 0.5, -0.5, n - 0.5))
    for (a, b), l in zip(np.ndindex(n, n), grid_loss, strict=True):
        ax[2].text(b, a, f"{l * 1e3:.2f}", ha="center", va="center", fontsize=6, color="w")
    ax[2].set(xlabel="p4", ylabel="p1",
              title="last-frame wrap (colour), loss x 1e3 (text)")
    fig.colorbar(im, ax=ax[2], label="degrees")
    fig.suptitle(f"Cylinder quick, constant pull ratios, mass_damping {alpha:g} 1/s")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
