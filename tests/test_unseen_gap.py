"""The ``unseen_gap`` option of ``grip``, ``reach`` and ``combined`` (issue 29): target pixels
where the robot is not seen cost the gap D, and seen gaps saturate at D (``D gap / (D + gap)``),
so a robot cannot lower the loss by leaving the target's view.

- Finite differences of every new term: the depth VJP (hard and smooth coverage) and the
  coverage VJP (smooth), with ``target_frames``, several targets and the obstacle options.
- On small generated scenes (the test beam and a target sphere or cylinder, rendered by the
  real rasterizers in hard and smooth coverage) a robot moved away from the target in any
  direction, out to beyond the cameras' far clip, never scores lower than the robot touching
  it; the paper's equation 5 fails that check (the test can fail).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.plugin.registry import framework_available
from cablegrad.testing import beam_scene

GAP = 0.02


def _images(seed: int, fractional: bool, T: int = 3, targets: int = 1) -> dict:
    """Random images (float64): gaps 1 mm or more from the kinks, coverages in (0, 1) or 0."""
    rng = np.random.default_rng(seed)
    V, H, W = 2, 4, 3
    out = {}
    roles = [("target", f"t{i}") for i in range(targets)] + [("obstacle", "o")]
    for role, name in roles:
        od = rng.uniform(0.05, 0.1, (V, H, W))
        gap = rng.uniform(1e-3, 0.15, (T, V, H, W)) * rng.choice([-1, 1], (T, V, H, W))
        rd = od[None] + gap
        if fractional:
            rm = rng.uniform(0.05, 0.95, (T, V, H, W))
            rm[rng.random(rm.shape) < 0.25] = 0.0
            om = np.ones((V, H, W))
        else:
            rm = rng.random((T, V, H, W)) < 0.7
            om = rng.random((V, H, W)) < 0.9
        out[name] = cg.ObjectImages(name, role, rd * (np.asarray(rm) > 0), rm, od, om)
    return out


CASES = [("grip", {"unseen_gap": GAP}, 1),
         ("grip", {"unseen_gap": 0.1, "target_frames": 2}, 2),
         ("reach", {"unseen_gap": GAP}, 1),
         ("combined", {"unseen_gap": GAP, "alpha": 0.4}, 1),
         ("combined", {"unseen_gap": 0.05, "alpha": 0.3, "target_frames": 1, "margin": 0.05,
                       "push_out": True}, 2),
         ("grip", {"unseen_gap": GAP, "seen_gap": "clipped"}, 1),
         ("combined", {"unseen_gap": 0.05, "alpha": 0.3, "target_frames": 2, "margin": 0.05,
                       "seen_gap": "clipped"}, 2),
         # inside_weight: the depth the robot is seen inside the target costs (Egg).
         ("grip", {"inside_weight": 10.0}, 1),
         ("grip", {"unseen_gap": 0.005, "seen_gap": "clipped", "inside_weight": 10.0}, 2),
         ("grip", {"unseen_gap": GAP, "inside_weight": 3.0, "target_frames": 2}, 1),
         ("reach", {"unseen_gap": 10.0, "seen_gap": "clipped", "inside_weight": 100.0}, 1),
         ("combined", {"unseen_gap": 0.05, "alpha": 0.3, "target_frames": 1, "margin": 0.05,
                       "push_out": True, "inside_weight": 10.0}, 2),
         # obstacle_inside_weight (avoid: inside_weight): passing through an obstacle costs.
         ("combined", {"unseen_gap": 10.0, "seen_gap": "clipped", "alpha": 0.3,
                       "target_frames": 1, "margin": 0.05, "push_out": True,
                       "obstacle_inside_weight": 100.0}, 1),
         ("combined", {"alpha": 0.6, "obstacle_inside_weight": 30.0, "inside_weight": 3.0}, 2),
         ("avoid", {"margin": 0.05, "push_out": True, "inside_weight": 100.0}, 1),
         ("avoid", {"inside_weight": 10.0}, 1)]


@pytest.mark.parametrize("fractional", [False, True], ids=["hard", "smooth"])
@pytest.mark.parametrize(("name", "options", "targets"), CASES,
                         ids=[f"{n}-{i}" for i, (n, _, _) in enumerate(CASES)])
def test_vjps_match_central_differences(name, options, targets, fractional):
    images = _images(3, fractional, targets=targets)
    if name not in ("combined", "avoid"):
        images = {k: v for k, v in images.items() if v.role == "target"}
    obj = cg.objective(name, **options)
    _, residuals = obj.forward(images)
    d_depth = {k: to_numpy(v) for k, v in obj.vjp(residuals, 1.5).items()}
    d_cover = {k: to_numpy(v) for k, v in obj.coverage_vjp(residuals, 1.5).items()}
    assert bool(d_cover) == fractional
    h = 1e-7
    for key, im in images.items():
        for field, grads in (("robot_depth", d_depth), ("robot_mask", d_cover)):
            if field == "robot_mask" and not fractional:
                continue
            base = np.asarray(getattr(im, field), np.float64)
            numeric = np.zeros_like(base)
            for idx in np.ndindex(base.shape):
                if field == "robot_mask" and base[idx] == 0:
                    continue   # coverage 0: no depth there (the renderer's slope is 0)
                vals = []
                for sign in (1, -1):
                    moved = base.copy()
                    moved[idx] += sign * h
                    pert = dict(images)
                    pert[key] = dataclasses.replace(im, **{field: moved})
                    vals.append(float(obj.loss(pert)))
                numeric[idx] = 1.5 * (vals[0] - vals[1]) / (2 * h)
            analytic = grads.get(key, np.zeros_like(base))
            if field == "robot_mask":
                analytic = np.where(base > 0, analytic, 0.0)
            np.testing.assert_allclose(analytic, numeric, rtol=1e-5,
                                       atol=1e-7 * np.abs(numeric).max(), err_msg=f"{key} {field}")


@pytest.mark.parametrize("fractional", [False, True], ids=["hard", "smooth"])
def test_unseen_pixels_cost_the_gap_and_seen_gaps_saturate(fractional):
    images = _images(5, fractional)
    t = images["t0"]
    obj = cg.objective("grip", unseen_gap=GAP)
    c_r = np.asarray(t.robot_mask, float)
    c_s = np.asarray(t.object_mask, float)[None]
    gap = np.where(c_r * c_s > 0, np.maximum(t.robot_depth - t.object_depth[None], 0), 0)
    want = np.mean(c_s * (c_r * GAP * gap / (GAP + gap) + (1 - c_r) * GAP))
    assert float(obj.loss({"t0": t})) == pytest.approx(want, rel=1e-12)
    # Every pixel's cost is at most D, reached where the robot is not seen: no robot, loss D
    # times the share of pixels the target covers.
    empty = dataclasses.replace(t, robot_mask=np.zeros_like(t.robot_mask),
                                robot_depth=np.zeros_like(t.robot_depth))
    assert float(obj.loss({"t0": empty})) == pytest.approx(GAP * c_s.mean(), rel=1e-12)
    assert float(obj.loss({"t0": t})) < GAP * c_s.mean()
    # Without the option it is the paper's equation 5 (and `combined`'s grip term alike).
    assert float(cg.objective("grip").loss({"t0": t})) == pytest.approx(np.mean(c_r * c_s * gap))
    # seen_gap = "clipped": the paper's gap up to D, D from there on.
    clipped = cg.objective("grip", unseen_gap=GAP, seen_gap="clipped")
    want = np.mean(c_s * (c_r * np.minimum(gap, GAP) + (1 - c_r) * GAP))
    assert float(clipped.loss({"t0": t})) == pytest.approx(want, rel=1e-12)
    assert np.any(gap > GAP) and np.any((gap > 0) & (gap < GAP))   # both branches are tested


@pytest.mark.parametrize("fractional", [False, True], ids=["hard", "smooth"])
def test_inside_weight_costs_the_depth_inside(fractional):
    """``inside_weight = k``: each target pixel where the robot is seen inside the target
    (``I_r < I_s``) adds ``k c_r c_s (I_s - I_r)`` to the term it had; the obstacles' terms and
    the pixels outside are unchanged."""
    images = _images(9, fractional)
    t = images["t0"]
    c_r = np.asarray(t.robot_mask, float)
    c_s = np.asarray(t.object_mask, float)[None]
    signed = np.where(c_r * c_s > 0, t.robot_depth - t.object_depth[None], 0.0)
    inside = np.mean(c_r * c_s * np.maximum(-signed, 0.0))
    assert inside > 0   # the images have pixels seen inside
    for options in ({}, {"unseen_gap": GAP}, {"unseen_gap": 10.0, "seen_gap": "clipped"}):
        base = cg.objective("grip", **options)
        new = cg.objective("grip", inside_weight=7.0, **options)
        assert float(new.loss({"t0": t})) == pytest.approx(
            float(base.loss({"t0": t})) + 7.0 * inside, rel=1e-12)
    comb = cg.objective("combined", alpha=0.4, margin=0.05, push_out=True, inside_weight=7.0)
    _, r0 = cg.objective("combined", alpha=0.4, margin=0.05, push_out=True).forward(images)
    _, r1 = comb.forward(images)
    np.testing.assert_array_equal(to_numpy(cg.objective("combined", alpha=0.4, margin=0.05,
                                                        push_out=True).vjp(r0)["o"]),
                                  to_numpy(comb.vjp(r1)["o"]))
    with pytest.raises(cg.InputError, match="inside_weight"):
        cg.objective("grip", inside_weight=-1.0)


@pytest.mark.parametrize("fractional", [False, True], ids=["hard", "smooth"])
def test_obstacle_inside_weight_costs_the_depth_inside_each_obstacle(fractional):
    """``obstacle_inside_weight = k`` (``combined``; ``avoid``: ``inside_weight``): each
    obstacle pixel where the robot is seen inside adds ``(1 - alpha) / |Q| k c_r c_s (I_s -
    I_r)``, a cost (the obstacle's own term is a reward for distance); targets unchanged."""
    images = _images(11, fractional)
    o = images["o"]
    c = np.asarray(o.robot_mask, float) * np.asarray(o.object_mask, float)[None]
    inside = np.mean(c * np.maximum(np.where(c > 0, o.object_depth[None] - o.robot_depth, 0), 0))
    assert inside > 0
    for options in ({}, {"margin": 0.05, "push_out": True}):
        base = cg.objective("combined", alpha=0.3, unseen_gap=GAP, **options)
        new = cg.objective("combined", alpha=0.3, unseen_gap=GAP, obstacle_inside_weight=40.0,
                           **options)
        assert float(new.loss(images)) == pytest.approx(
            float(base.loss(images)) + 0.7 * 40.0 * inside, rel=1e-12)
        avoid = cg.objective("avoid", inside_weight=40.0, **options)
        assert float(avoid.loss({"o": o})) == pytest.approx(
            float(cg.objective("avoid", **options).loss({"o": o})) + 40.0 * inside, rel=1e-12)
        _, r0 = base.forward(images)
        _, r1 = new.forward(images)
        np.testing.assert_array_equal(to_numpy(base.vjp(r0)["t0"]), to_numpy(new.vjp(r1)["t0"]))


@pytest.mark.parametrize("name", ["grip", "combined"])
def test_clipped_past_every_gap_has_the_papers_hard_gradient(name):
    """seen_gap = "clipped" with D beyond every seen gap (10 m, the far clip; the gaps here are
    below 0.15 m): with hard coverage the depth VJP is the paper's exactly, and the loss is the
    paper's plus D times each target's share of unseen pixels (what Egg and Avoidance ship)."""
    for seed in (7, 8):
        images = _images(seed, False)
        if name == "grip":
            images = {k: v for k, v in images.items() if v.role == "target"}
        options = {"alpha": 0.3, "margin": 0.05, "push_out": True} if name == "combined" else {}
        paper = cg.objective(name, **options)
        clipped = cg.objective(name, unseen_gap=10.0, seen_gap="clipped", **options)
        (l0, r0), (l1, r1) = paper.forward(images), clipped.forward(images)
        g0, g1 = paper.vjp(r0, 1.0), clipped.vjp(r1, 1.0)
        assert set(g0) == set(g1)
        for key in g0:
            np.testing.assert_array_equal(to_numpy(g0[key]), to_numpy(g1[key]))
        t = images["t0"]
        unseen = np.mean(t.object_mask[None] & ~np.asarray(t.robot_mask))
        weight = 0.3 if name == "combined" else 1.0
        assert float(l1) == pytest.approx(float(l0) + weight * 10.0 * unseen, rel=1e-12)


def test_obstacles_are_unchanged_by_the_option():
    images = _images(6, False)
    base = cg.objective("combined", alpha=0.4, margin=0.05)
    new = cg.objective("combined", alpha=0.4, margin=0.05, unseen_gap=GAP)
    only = {k: v for k, v in images.items()}
    _, r0 = base.forward(only)
    _, r1 = new.forward(only)
    np.testing.assert_array_equal(to_numpy(base.vjp(r0)["o"]), to_numpy(new.vjp(r1)["o"]))


def test_bad_unseen_gap_is_a_clear_error():
    for bad in (0.0, -0.01, "far"):
        with pytest.raises(cg.InputError, match="unseen_gap"):
            cg.objective("grip", unseen_gap=bad)
    for bad in ("soft", "", 1):
        with pytest.raises(cg.InputError, match="seen_gap"):
            cg.objective("grip", unseen_gap=GAP, seen_gap=bad)
    # seen_gap limits seen gaps at unseen_gap: without it there is nothing to limit at.
    for name in ("grip", "reach", "combined"):
        with pytest.raises(cg.InputError, match="seen_gap.*unseen_gap"):
            cg.objective(name, seen_gap="clipped").loss(_images(1, False))


# -- generated scenes, real rasterizers --------------------------------------------------------

class Translated(cg.Simulator):
    """Every frame is the robot's rest mesh moved by ``p[0]`` metres along `direction` (a test
    double: which pixels see the robot is all these tests need of the motion)."""

    framework = "numpy"

    def __init__(self, scene, *, direction, device="cpu"):
        super().__init__(scene, device=device)
        self.direction = np.asarray(direction, float) / np.linalg.norm(direction)

    def forward(self, p):
        p = self.check_pull_ratios(p)
        x = self.scene.robot.nodes + float(np.ravel(p)[0]) * self.direction
        return np.repeat(x[None], len(self.frame_times), 0).astype(np.float32), p.shape

    def vjp(self, residuals, dX):
        grad = np.zeros(residuals)
        grad.flat[0] = float(np.sum(to_numpy(dX).sum(0) * self.direction))
        return grad


def _scene(target: str):
    scene = beam_scene(cells=(2, 6, 2), frames=2, resolution=16)
    ball = scene.objects[0]
    # The ball 0.5 mm into the beam's +x face (x = 0.01), so that most of the beam's pixels in
    # its views are beyond its surface (a positive gap) while it touches.
    ball = dataclasses.replace(ball, shape=dataclasses.replace(
        ball.shape, center=np.array([0.01 + ball.shape.radius - 5e-4, -0.072, 0.0])))
    scene = dataclasses.replace(scene, objects=[ball])
    if target == "cylinder":
        # A shaft along z beside the beam's lower half, 0.5 mm into its +x face.
        shaft = cg.SceneObject("shaft", cg.Shape("cylinder", center=np.array([0.0155, -0.06, 0.0]),
                                                 radius=0.006, length=0.05), "target",
                               rig=cg.RigSettings(resolution=16))
        scene = dataclasses.replace(scene, objects=[shaft])
    return scene


needs_torch = pytest.mark.skipif(not framework_available("torch"), reason="needs PyTorch")
# Away from the target: -x (the beam's far side), down, sideways, up-and-back, and diagonals.
DIRECTIONS = [(-1, 0, 0), (0, -1, 0), (-1, -1, 1), (0, 1, -1)]
DISTANCES = [0.003, 0.01, 0.03, 0.1, 1.0, 30.0]   # 30 m: past the far clip


def _box_surface(scene, step: float = 5e-4) -> np.ndarray:
    """Points every `step` metres over the faces of the beam (a box at rest)."""
    lo, hi = scene.robot.nodes.min(0), scene.robot.nodes.max(0)
    axes = [np.linspace(lo[i], hi[i], int(np.ceil((hi[i] - lo[i]) / step)) + 1) for i in range(3)]
    points = []
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        u, v = np.meshgrid(axes[j], axes[k], indexing="ij")
        for side in (lo[i], hi[i]):
            face = np.zeros(u.shape + (3,))
            face[..., i], face[..., j], face[..., k] = side, u, v
            points.append(face.reshape(-1, 3))
    return np.concatenate(points)


def _placements(scene, coverage, direction):
    """The target's images (numpy) with the robot touching it (p = 0) and moved by each of
    `DISTANCES` along `direction` to where it is more than 1 mm from it."""
    pipe = cg.Pipeline(scene, simulator=Translated(scene, direction=direction),
                       renderer=cg.renderer("torch", coverage=coverage), objective="grip")
    obj = next(o for o in scene.objects if o.role == "target")
    touching, apart = None, []
    for d in [0.0, *DISTANCES]:
        ev = pipe.evaluate(np.array([d, 0.0]), grad=False)
        images = ev.images_as("numpy")
        if d == 0.0:
            touching = images
        elif np.min(obj.sdf(_box_surface(scene) + d * pipe.simulator.direction)) > 1e-3:
            apart.append(images)
    return touching, apart


@needs_torch
@pytest.mark.parametrize("coverage", ["hard", "smooth"])
@pytest.mark.parametrize("target", ["sphere", "cylinder"])
def test_leaving_the_view_never_scores_lower_than_touching(target, coverage):
    scene = _scene(target)
    obj = next(o for o in scene.objects if o.role == "target")
    face = np.array([[0.01, obj.shape.center[1], 0.0]])   # on the beam's +x face
    assert float(obj.sdf(face)[0]) < 0.0, "the beam must touch the target at p = 0"
    objectives = [cg.objective("grip", unseen_gap=g) for g in (0.005, GAP, 0.1)] + [
        cg.objective("combined", alpha=1.0, unseen_gap=GAP), cg.objective("reach", unseen_gap=GAP),
        cg.objective("grip", unseen_gap=GAP, target_frames=1)] + [
        cg.objective("grip", unseen_gap=g, seen_gap="clipped") for g in (0.005, GAP)] + [
        cg.objective("combined", alpha=1.0, unseen_gap=GAP, seen_gap="clipped")] + [
        cg.objective("grip", unseen_gap=g, seen_gap="clipped", inside_weight=10.0)
        for g in (GAP, 0.1)] + [cg.objective("grip", unseen_gap=GAP, inside_weight=3.0)]
    paper = cg.objective("grip")
    paper_fails = False
    for direction in DIRECTIONS:
        touching, apart = _placements(scene, coverage, direction)
        assert len(apart) >= 3, direction   # most placements no longer touch
        for objective in objectives:
            at_contact = float(objective.loss(touching))
            losses = [float(objective.loss(images)) for images in apart]
            assert min(losses) >= at_contact, (direction, objective.options, at_contact, losses)
            # Past the far clip nothing is seen: every pixel costs D.
            assert losses[-1] == pytest.approx(objective.options.unseen_gap, rel=1e-4)   # float32
        paper_fails |= float(paper.loss(apart[-1])) < float(paper.loss(touching))
    # Hard coverage: the paper's equation 5 scores the robot beyond the far clip 0, below
    # touching. (Smooth coverage gives pixels beside a robot past the far clip coverage with
    # its depth, 30 m here, so there the paper's term happens to rise.)
    assert paper_fails or coverage == "smooth"


@needs_torch
def test_smooth_coverage_gradient_points_towards_covering_more():
    """Smooth coverage: moving the robot away from the target raises the loss, and the
    pipeline's gradient (depth and coverage VJPs) says so, matching central differences."""
    scene = _scene("sphere")
    direction = DIRECTIONS[0]
    pipe = cg.Pipeline(scene, simulator=Translated(scene, direction=direction),
                       renderer=cg.renderer("torch", coverage="smooth"),
                       objective=cg.objective("grip", unseen_gap=GAP))
    for d in (0.01, 0.03):
        p = np.array([d, 0.0])
        ev = pipe.evaluate(p, path="generic")
        h = 1e-4
        numeric = (pipe.loss(p + [h, 0]) - pipe.loss(p - [h, 0])) / (2 * h)
        assert ev.grad[0] > 0 and numeric > 0   # moving away raises the loss
        assert ev.grad[0] == pytest.approx(numeric, rel=0.05)


@needs_torch
@pytest.mark.parametrize(("seen_gap", "inside"), [("saturated", None), ("clipped", None),
                                                   ("clipped", 10.0)])
@pytest.mark.parametrize("coverage", ["hard", "smooth"])
def test_fused_path_agrees_with_the_explicit_vjps(coverage, seen_gap, inside):
    """The fused PyTorch path differentiates the new term by autograd; the generic path uses
    its explicit VJPs: they agree (torch simulator and renderer, the test beam)."""
    scene = beam_scene(cells=(2, 6, 2), steps=100, frames=2, resolution=16)
    pipe = cg.Pipeline(scene, simulator="torch", renderer=cg.renderer("torch", coverage=coverage),
                       objective=cg.objective("grip", unseen_gap=GAP, target_frames=1,
                                              seen_gap=seen_gap, inside_weight=inside))
    p = np.array([0.4, 0.1])
    fused, generic = pipe.evaluate(p, path="fused"), pipe.evaluate(p, path="generic")
    assert fused.path == "fused" and generic.path == "generic"
    assert fused.loss == pytest.approx(generic.loss, rel=1e-6)
    np.testing.assert_allclose(fused.grad, generic.grad, rtol=1e-4,
                               atol=1e-6 * np.abs(generic.grad).max())
    assert np.all(generic.grad != 0)
