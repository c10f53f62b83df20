"""Is the quick Avoidance task feasible at all? A check that does not use the renderer.

    python docs/results/avoid_oracle.py [KEYFRAMES] [PENALTY] [LR] [ITERATIONS]

Adam on keyframed pull ratios of the quick `avoid` variant, with the Warp simulator's exact
gradient, minimising a loss written directly on node positions instead of depth images: the
soft-min distance of the robot's surface nodes to the ball at the last frame, plus PENALTY x
the sum over 100 frames (every 10 ms) and surface nodes of ``max(3 mm - sdf_obstacle, 0)^2``.
Each iteration prints the true smallest surface-node distance to the ball (``d``) and the
deepest node inside an obstacle at those frames (``in``), and the script ends by re-simulating
its last iterate at every time step (as the slow test does). It is a diagnostic for
docs/results/avoid.md (which keyframed motions exist), not the paper's method: the shipped scene
is optimised through the depth images.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import torch

import cablegrad as cg

CLEARANCE = 3e-3     # the penalty acts within this distance of an obstacle (m)
SOFTMIN = 2e-3       # temperature of the soft-min distance to the ball (m)


def sdf(obj, x: torch.Tensor) -> torch.Tensor:
    """Signed distance of points ``(..., 3)`` to a sphere or finite cylinder (as Shape.sdf)."""
    q = (x - torch.as_tensor(obj.shape.center)) @ torch.as_tensor(obj.shape.rotation)
    if obj.shape.kind == "sphere":
        return q.norm(dim=-1) - obj.shape.radius
    d = torch.stack([q[..., :2].norm(dim=-1) - obj.shape.radius,
                     q[..., 2].abs() - obj.shape.length / 2], -1)
    return torch.clamp(d.max(-1).values, max=0) + torch.clamp(d, min=0).norm(dim=-1)


def main(keyframes: int = 5, penalty: float = 30.0, lr: float = 0.05, iterations: int = 80):
    scene = cg.load_scene("avoid", variant="quick")
    sim_settings = scene.simulation
    frames = dataclasses.replace(sim_settings, frame_times=np.round(np.arange(1, 101) * 0.01, 6))
    sim = cg.simulator("warp", dataclasses.replace(scene, simulation=frames), device="cpu")
    surface = torch.as_tensor(np.asarray(scene.robot.surface_nodes))
    ball = next(o for o in scene.objects if o.role == "target")
    obstacles = [o for o in scene.objects if o.role == "obstacle"]

    def loss_and_grad(X):
        X = torch.as_tensor(np.asarray(X), dtype=torch.float64).requires_grad_(True)
        xs = X[:, surface]
        to_ball = sdf(ball, xs[-1])
        reach = torch.clamp(-SOFTMIN * torch.logsumexp(-to_ball / SOFTMIN, 0), min=0)
        near = sum((torch.clamp(CLEARANCE - sdf(o, xs), min=0) ** 2).sum() for o in obstacles)
        loss = reach + penalty * near
        loss.backward()
        inside = max(float(torch.clamp(-sdf(o, X.detach()).min(), min=0)) for o in obstacles)
        d = float(torch.clamp(to_ball.detach().min(), min=0))
        return float(loss.detach()), X.grad.numpy(), d, inside

    p = np.zeros((keyframes, len(scene.cables)))
    m, v = np.zeros_like(p), np.zeros_like(p)
    for it in range(iterations):
        X, residuals = sim.forward(p)
        loss, gX, d, inside = loss_and_grad(X)
        g = np.asarray(sim.vjp(residuals, gX))
        print(f"{it:3d} loss {loss:.5f}  d {d * 1e3:5.1f} mm  in {inside * 1e3:4.1f} mm  "
              f"p {np.round(p, 2).tolist()}", flush=True)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        step = lr * (m / (1 - 0.9 ** (it + 1))) / (np.sqrt(v / (1 - 0.999 ** (it + 1))) + 1e-12)
        p = np.maximum(p - step, 0)

    every_step = dataclasses.replace(sim_settings, frame_times=np.arange(
        1, sim_settings.num_steps + 1) * sim_settings.dt)
    X = np.asarray(cg.simulator("warp", dataclasses.replace(scene, simulation=every_step),
                                device="cpu").simulate(p))
    d = max(0.0, float(ball.sdf(X[-1][scene.robot.surface_nodes]).min()))
    inside = max(0.0, max(-float(o.sdf(X.reshape(-1, 3)).min()) for o in obstacles))
    print(f"last iterate, every time step: {d * 1e3:.1f} mm from the ball, "
          f"{inside * 1e3:.1f} mm into an obstacle; p = {np.round(p, 3).tolist()}")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(*(t(a) for t, a in zip((int, float, float, int), args, strict=False)))
