"""Jump-finding scans of the smooth loss (issue 25): along a line through p, every step's change
of the loss against the trapezoid of its two end gradients, on randomly generated scenes (the
ball placed at random so the robot is partly in its views, random resolution from 16 to 64
px); and ``gradcheck --fd`` at steps 1e-3, 5e-3 and 2e-2 on the same kind of scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.chain.gradcheck import with_coverage

pytest.importorskip("torch")
pytest.importorskip("jax")


def random_scene(seed: int, coverage: str = "smooth"):
    """A two-cable beam (``cablegrad.testing.beam_scene``) with its ball at a random place
    beside the beam (so the beam crosses the edges of the ball's views) and a random rig
    resolution from 16 to 64 px."""
    from cablegrad.testing import beam_scene

    rng = np.random.default_rng(seed)
    scene = beam_scene(cells=(2, 8, 2), cables=2, steps=100, frames=1,
                       resolution=int(rng.integers(16, 65)))
    ball = scene.objects[0]
    centre = np.array([rng.uniform(0.012, 0.03) * rng.choice([-1, 1]), rng.uniform(-0.085, -0.03),
                       rng.uniform(-0.012, 0.012)])
    shape = dataclasses.replace(ball.shape, center=centre, radius=float(rng.uniform(0.003, 0.008)))
    scene = dataclasses.replace(scene, objects=[dataclasses.replace(ball, shape=shape)])
    return with_coverage(scene, coverage), rng


def scan(pipe, p0, direction, steps: int, h: float):
    """Loss and directional derivative at ``p0 + k h direction``, ``k = 0..steps`` (batches
    of 50 points through ``forward_batch``)."""
    P = p0[None] + h * np.arange(steps + 1)[:, None] * direction[None]
    values, slopes = [], []
    for part in np.array_split(P, -(-len(P) // 50)):
        losses, residuals = pipe.forward_batch(part)
        grads = np.asarray(pipe.vjp_batch(residuals)).reshape(len(part), -1)
        values.extend(losses)
        slopes.extend(grads @ direction)
    return np.asarray(values), np.asarray(slopes)


def excess(values, slopes, h):
    """Per step ``|change - trapezoid| / (|trapezoid| + median |trapezoid|)``: about 0 where
    the loss is smooth, large at a jump (or where the gradient is not its derivative)."""
    steps = np.diff(values)
    trapezoid = 0.5 * (slopes[1:] + slopes[:-1]) * h
    return np.abs(steps - trapezoid) / (np.abs(trapezoid) + np.median(np.abs(trapezoid)) + 1e-30)


def _pipeline(scene, renderer):
    from pipeline_doubles import register_doubles

    register_doubles()
    return cg.Pipeline(scene, simulator="test-linear", renderer=renderer, objective="reach",
                       renderer_options={"dtype": "float64"})


@pytest.mark.parametrize("seed", range(3))
def test_scan_of_a_random_scene_has_no_jump(seed):
    import jax

    scene, rng = random_scene(seed)
    p0 = rng.uniform(0.0, 0.5, 2)
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    with jax.enable_x64(True):
        values, slopes = scan(_pipeline(scene, "torch"), p0, direction, 150, 2e-3)
    e = excess(values, slopes, 2e-3)
    # Measured at most 0.39, 0.11 and 0.26 (seeds 0, 1, 2; seed 2 0.044 with the clip
    # lines); the version before issue 25
    # 7.3, 38 and 0.26, hard coverage 365, 41 and 7.
    assert e.max() < 1.0, (seed, e.max(), int(np.argmax(e)))


def test_the_scan_finds_hard_coverage_jumps():
    """The detector can fail: with hard coverage the same scan sees the outline's jumps
    (measured: excess 365, 41 and 7 on seeds 0, 1, 2; the version before issue 25 in smooth
    mode 7.3, 38 and 0.26)."""
    import jax

    scene, rng = random_scene(1, "hard")
    p0 = rng.uniform(0.0, 0.5, 2)
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    with jax.enable_x64(True):
        values, slopes = scan(_pipeline(scene, "torch"), p0, direction, 150, 2e-3)
    assert excess(values, slopes, 2e-3).max() > 10


@pytest.mark.slow
@pytest.mark.parametrize("name", [
    "example",
    # Excess 1.04 at step 112 (issue 25), traced: a real jump of 1.34e-9 in the loss, one
    # pixel's depth stepping by 0.43 mm as the pixel centre leaves an outline edge whose inner
    # face is under 1 px high (weight 0.136 < 1): limit (1) of docs/rendering.md. Kept
    # strict, so that a fix of that limit shows here.
    pytest.param("reach", marks=pytest.mark.xfail(
        strict=True, reason="a real jump of limit (1), docs/rendering.md: excess 1.04")),
])
def test_scan_of_a_shipped_quick_scene_has_no_jump(name):
    """The scan on every shipped scene's quick variant (its robot, objects, rigs, resolution
    and objective, smooth coverage), along a random line of p, with the linear stand-in
    simulator of the pipeline tests moving the robot (the rendering and the objective are the
    scene's own; the real simulators are smooth in p and too slow for a few hundred points
    here). The other shipped scenes (avoid, cylinder, egg) took over ten minutes each on the
    2-core machine and are not scanned here."""
    import jax

    from cablegrad.scene.file import load_scene

    try:
        scene = load_scene(name, variant="quick")
    except Exception:  # noqa: BLE001 - a scene without a quick variant: the scene itself
        scene = load_scene(name)
    scene = with_coverage(scene, "smooth")
    rng = np.random.default_rng(7)
    C = len(scene.cables)
    p0 = rng.uniform(0.0, 0.4, C)
    direction = np.abs(rng.normal(size=C))  # pulling more: the line stays at p >= 0
    direction /= np.linalg.norm(direction)
    from pipeline_doubles import register_doubles

    register_doubles()
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer="torch",
                       renderer_options={"dtype": "float64"})
    with jax.enable_x64(True):
        values, slopes = scan(pipe, p0, direction, 200, 2e-3)
    e = excess(values, slopes, 2e-3)
    assert e.max() < 1.0, (name, e.max(), int(np.argmax(e)))


def mean_gradient(pipe, p, step: float, points: int = 17) -> np.ndarray:
    """Per component ``c``, the mean of the analytic ``dl/dp_c`` along ``p + t e_c`` over
    ``t`` in ``[-step, step]`` (the trapezoid rule on `points` points, each a batched forward
    and VJP). A central difference of step `step` is exactly this mean of the derivative, so
    the two agree wherever the analytic gradient is the loss's derivative, however much the
    derivative itself changes over the step."""
    ts = np.linspace(-step, step, points)
    out = np.zeros(len(p))
    for c in range(len(p)):
        P = p[None] + np.outer(ts, np.eye(len(p))[c])
        _, residuals = pipe.forward_batch(P)
        g = np.asarray(pipe.vjp_batch(residuals)).reshape(points, -1)[:, c]
        out[c] = np.sum(0.5 * (g[1:] + g[:-1]) * np.diff(ts)) / (2 * step)
    return out


@pytest.mark.parametrize("renderer", ["torch", pytest.param("jax", marks=pytest.mark.slow)])
@pytest.mark.parametrize("seed", range(4))
def test_gradcheck_fd_of_a_random_scene(seed, renderer):
    """``cablegrad.gradcheck(..., coverage smooth, fd=True)`` on generated scenes at the
    issue's three steps: within 1e-2 of the analytic gradient at 1e-3, and at every step
    within 1e-2 of the analytic gradient's mean over the step (what a central difference
    measures: it found the near-plane jump of seed 3, 1.6e-2 before the clip lines, 2.3e-5
    after). The plain 1e-2 at 5e-3 and 2e-2 is not asked: on these scenes the gradient itself
    changes by more than that over such steps (docs/rendering.md, "Finite differences at wide
    steps"; measured up to 2.2e-2 here). The JAX variants (slower: a compile per pipeline)
    run with the slow tests."""
    from pipeline_doubles import register_doubles

    from cablegrad.chain.gradcheck import relative_difference

    register_doubles()
    scene, rng = random_scene(seed)
    p = rng.uniform(0.05, 0.5, 2)
    pipe = cg.Pipeline(scene, simulator="test-linear", renderer=renderer, objective="reach")
    report = []
    for step in (1e-3, 5e-3, 2e-2):
        out = cg.gradcheck(scene, simulators=["test-linear"], renderers=[renderer], fd=True,
                           p=p, eps=step, objective="reach")
        fd = np.asarray(out["fd"])
        to_mean = relative_difference(fd, mean_gradient(pipe, p, step))
        report.append((step, out["fd_rel_diff"], to_mean))
        assert to_mean < 1e-2, (seed, renderer, report)
    assert report[0][1] < 1e-2, (seed, renderer, report)
    print(seed, renderer, scene.objects[0].rig.resolution, report)
