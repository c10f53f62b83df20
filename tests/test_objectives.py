"""The built-in objectives against hand-computable cases of equations 4 to 7."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.settings import options_dict
from cablegrad.testing import synthetic_images as make_images  # noqa: E402


def flat(name, role, robot, obj, T=2, V=6, H=4, robot_mask=True):
    rd = np.full((T, V, H, H), robot, np.float64)
    rm = np.full((T, V, H, H), robot_mask)
    return cg.ObjectImages(name, role, rd * rm, rm, np.full((V, H, H), obj, np.float64),
                           np.ones((V, H, H), bool))


def test_grip_is_the_mean_gap():
    images = {"ball": flat("ball", "target", 0.05, 0.01)}
    assert float(cg.objective("grip").loss(images)) == pytest.approx(0.04)
    assert float(cg.objective("reach").loss(images)) == pytest.approx(0.04)


def test_gap_is_zero_when_penetrating_or_uncovered():
    inside = {"ball": flat("ball", "target", 0.005, 0.01)}
    assert float(cg.objective("grip").loss(inside)) == 0.0
    half = flat("ball", "target", 0.05, 0.01)
    half.robot_mask[:, :3] = False   # half of the views see no robot
    half.robot_depth[:, :3] = 0
    obj = cg.objective("grip")
    loss, residuals = obj.forward({"ball": half})
    assert float(loss) == pytest.approx(0.02)
    g = to_numpy(obj.vjp(residuals)["ball"])
    assert np.all(g[:, :3] == 0) and np.allclose(g[:, 3:], 1 / g.size)


def test_avoid_and_combined_weights():
    images = {"ball": flat("ball", "target", 0.05, 0.01), "w1": flat("w1", "obstacle", 0.03, 0.02),
              "w2": flat("w2", "obstacle", 0.05, 0.02)}
    assert float(cg.objective("avoid").loss(images)) == pytest.approx(-(0.01 + 0.03) / 2)
    alpha = 0.25
    comb = cg.objective("combined", alpha=alpha)
    expected = alpha * 0.04 + (1 - alpha) * -(0.01 + 0.03) / 2
    loss, residuals = comb.forward(images)
    assert float(loss) == pytest.approx(expected)
    g = {n: to_numpy(v) for n, v in comb.vjp(residuals).items()}
    n_pix = g["ball"].size
    assert np.allclose(g["ball"], alpha / n_pix)
    assert np.allclose(g["w1"], -(1 - alpha) / 2 / n_pix)


def test_combined_without_obstacles_is_alpha_grip():
    images = {"ball": flat("ball", "target", 0.05, 0.01)}
    assert float(cg.objective("combined", alpha=0.6).loss(images)) == pytest.approx(0.024)


@pytest.mark.parametrize("alpha", [-0.1, 1.5, float("nan"), "x", True])
def test_alpha_outside_unit_interval(alpha):
    # The message names the option, what it accepts and what it means.
    with pytest.raises(cg.InputError, match=r"alpha.*\[0, 1\].*weight of grip against avoid"):
        cg.objective("combined", alpha=alpha)


@pytest.mark.parametrize("name", ["grip", "reach", "combined"])
def test_no_target_is_a_clear_error(name):
    images = {"wall": flat("wall", "obstacle", 0.05, 0.01)}
    with pytest.raises(cg.InputError, match="role = 'target'"):
        cg.objective(name).loss(images)


def test_avoid_needs_an_obstacle():
    with pytest.raises(cg.InputError, match="role = 'obstacle'"):
        cg.objective("avoid").loss({"ball": flat("ball", "target", 0.05, 0.01)})


def test_unknown_option_and_bad_shapes():
    with pytest.raises(cg.InputError, match="'grip'.*unknown setting 'alpha'; accepted: "
                                            "unseen_gap, target_frames, seen_gap, "
                                            "inside_weight"):
        cg.objective("grip", alpha=0.5)
    with pytest.raises(cg.InputError, match="unknown setting 'alpha'; accepted: margin, push_out, "
                                            "inside_weight"):
        cg.objective("avoid", alpha=0.5)
    with pytest.raises(cg.InputError, match="unknown setting 'margins'; accepted: alpha, margin, "
                                            "push_out, target_frames, unseen_gap, seen_gap, "
                                            "inside_weight, obstacle_inside_weight"):
        cg.objective("combined", margins=0.01)
    bad = flat("ball", "target", 0.05, 0.01)
    bad.object_depth = bad.object_depth[:, :2]
    with pytest.raises(cg.InputError, match="expected robot depth"):
        cg.objective("grip").loss({"ball": bad})


def test_options_are_the_declared_dataclass():
    comb = cg.objective("combined", alpha=0.25, target_frames=2)
    assert (comb.options.alpha, comb.options.margin, comb.options.push_out,
            comb.options.target_frames) == (0.25, None, False, 2)
    assert options_dict(cg.objective("avoid", push_out=True).options) == {
        "margin": None, "push_out": True, "inside_weight": None}
    assert options_dict(cg.objective("grip").options) == {"unseen_gap": None,
                                                          "target_frames": None,
                                                          "seen_gap": "saturated",
                                                          "inside_weight": None}
    assert cg.objective("combined").options.alpha == 0.7


def test_vjp_needs_the_residuals_of_a_forward():
    obj = cg.objective("grip")
    images = {"ball": flat("ball", "target", 0.05, 0.01)}
    for not_residuals in (None, 1.0, images):
        with pytest.raises(cg.InputError, match="residuals that forward returned"):
            obj.vjp(not_residuals)


def test_margin_makes_the_obstacle_term_a_hinge_penalty():
    # Obstacle gaps 0.01 (within a 0.02 margin: penalty 0.02 - 0.01) and 0.03 (beyond it: 0);
    # the target's 0.04 is untouched. Gradient: only pixels within the margin move the loss.
    images = {"ball": flat("ball", "target", 0.05, 0.01), "w1": flat("w1", "obstacle", 0.03, 0.02),
              "w2": flat("w2", "obstacle", 0.05, 0.02)}
    avoid = cg.objective("avoid", margin=0.02)
    loss, residuals = avoid.forward(images)
    assert float(loss) == pytest.approx((0.01 + 0.0) / 2)
    g = {n: to_numpy(v) for n, v in avoid.vjp(residuals).items()}
    n_pix = g["w1"].size
    assert np.allclose(g["w1"], -0.5 / n_pix) and np.all(g["w2"] == 0)
    comb = cg.objective("combined", alpha=0.25, margin=0.02)
    loss, residuals = comb.forward(images)
    assert float(loss) == pytest.approx(0.25 * 0.04 + 0.75 * 0.01 / 2)
    assert (comb.options.alpha, comb.options.margin) == (0.25, 0.02)
    assert np.allclose(to_numpy(comb.vjp(residuals)["ball"]), 0.25 / n_pix)
    # Without a margin both are the paper's terms.
    assert float(cg.objective("avoid").loss(images)) == pytest.approx(-(0.01 + 0.03) / 2)
    # Pixels the robot does not cover cost nothing, however many: the penalty does not reward
    # filling the obstacle's views.
    half = flat("w1", "obstacle", 0.03, 0.02)
    half.robot_mask[:, :3] = False
    assert float(avoid.loss({"w1": half, "w2": images["w2"]})) == pytest.approx(0.01 / 4)


@pytest.mark.parametrize("name", ["avoid", "combined"])
@pytest.mark.parametrize("margin", [0.0, -0.01, float("inf"), "x", True])
def test_bad_margin_is_a_clear_error(name, margin):
    with pytest.raises(cg.InputError, match=r"margin.*> 0.*distance in metres.*leave it out"):
        cg.objective(name, margin=margin)


def test_push_out_signs_the_obstacle_gap():
    # The robot seen 0.005 inside w1 (depth 0.015 against the surface at 0.02) and 0.03 outside
    # w2: with push_out the obstacle terms are the signed gaps, so being inside costs and the
    # gradient (minus the weight) pushes the robot's depth outward there.
    images = {"ball": flat("ball", "target", 0.05, 0.01), "w1": flat("w1", "obstacle", 0.015, 0.02),
              "w2": flat("w2", "obstacle", 0.05, 0.02)}
    plain = cg.objective("avoid")
    loss, residuals = plain.forward(images)
    assert float(loss) == pytest.approx(-(0.0 + 0.03) / 2)
    assert np.all(to_numpy(plain.vjp(residuals)["w1"]) == 0)  # equation 4: no gradient inside
    push = cg.objective("avoid", push_out=True, margin=0.02)
    loss, residuals = push.forward(images)
    assert float(loss) == pytest.approx((0.02 + 0.005) / 2)
    g = {n: to_numpy(v) for n, v in push.vjp(residuals).items()}
    assert np.allclose(g["w1"], -0.5 / g["w1"].size) and np.all(g["w2"] == 0)
    comb = cg.objective("combined", alpha=0.5, push_out=True)
    assert (comb.options.alpha, comb.options.push_out) == (0.5, True)
    assert float(comb.loss(images)) == pytest.approx(0.5 * 0.04 - 0.5 * (-0.005 + 0.03) / 2)
    with pytest.raises(cg.InputError, match="push_out.*true or false.*pushed out"):
        cg.objective("avoid", push_out="yes")


def test_target_frames_limits_the_grip_term_to_the_last_frames():
    # Frame 0 far (gap 0.09), frame 1 close (0.01): target_frames = 1 grips on frame 1 only;
    # the obstacle term still averages both frames.
    ball = flat("ball", "target", 0.05, 0.01)
    ball.robot_depth[0] = 0.10
    images = {"ball": ball, "w1": flat("w1", "obstacle", 0.03, 0.02)}
    comb = cg.objective("combined", alpha=0.5, target_frames=1)
    loss, residuals = comb.forward(images)
    assert float(loss) == pytest.approx(0.5 * 0.04 - 0.5 * 0.01)
    g = to_numpy(comb.vjp(residuals)["ball"])
    assert np.all(g[0] == 0) and np.allclose(g[1], 0.5 / g[1].size)
    assert np.allclose(to_numpy(comb.vjp(residuals)["w1"]), -0.5 / g.size)
    every = cg.objective("combined", alpha=0.5, target_frames=2)   # all frames: as without
    assert float(every.loss(images)) == pytest.approx(
        float(cg.objective("combined", alpha=0.5).loss(images)))
    for bad in (0, 1.5, True, "1"):
        with pytest.raises(cg.InputError, match="target_frames.*integer > 0.*last loss frames"):
            cg.objective("combined", target_frames=bad)


def test_shipped_avoidance_options_vjp_matches_finite_differences():
    # The options avoid.toml ships (margin, push_out, target_frames) change which pixels carry
    # gradient; central differences of the loss must still match the VJP at random pixels.
    images = make_images(T=3)
    options = {"alpha": 0.025, "margin": 0.0045, "push_out": True, "target_frames": 1}
    wall = images["wall"]
    gaps = (wall.robot_depth - wall.object_depth[None])[wall.robot_mask & wall.object_mask[None]]
    assert np.min(np.abs(gaps - options["margin"])) > 1e-5   # no pixel at the hinge's kink
    obj = cg.objective("combined", **options)
    _, residuals = obj.forward(images)
    grads = {n: to_numpy(g) for n, g in obj.vjp(residuals, 1.0).items()}
    assert np.any(grads["wall"] != 0) and np.all(grads["ball"][:2] == 0)
    rng = np.random.default_rng(4)
    h = 1e-6
    for name, im in images.items():
        for _ in range(12):
            idx = tuple(rng.integers(0, s) for s in im.robot_depth.shape)
            vals = []
            for sign in (1, -1):
                rd = im.robot_depth.copy()
                rd[idx] += sign * h
                pert = dict(images)
                pert[name] = cg.ObjectImages(im.name, im.role, rd, im.robot_mask,
                                             im.object_depth, im.object_mask)
                vals.append(float(to_numpy(cg.objective("combined", **options).loss(pert))))
            assert (vals[0] - vals[1]) / (2 * h) == pytest.approx(grads[name][idx], rel=1e-6,
                                                                  abs=1e-9)


REENTRANT_CASES = [("grip", {}), ("reach", {}), ("avoid", {"margin": 0.004, "push_out": True}),
                   ("combined", {"alpha": 0.4, "margin": 0.004, "push_out": True,
                                 "target_frames": 1})]


@pytest.mark.parametrize(("name", "options"), REENTRANT_CASES,
                         ids=[name for name, _ in REENTRANT_CASES])
def test_two_forwards_in_flight_give_their_own_vjps(name, options):
    # Two image sets of different sizes through one instance; their VJPs, in reverse order and
    # repeated, equal those of fresh single forwards.
    images1 = make_images(seed=1, T=2, V=6, H=5)
    images2 = make_images(seed=2, T=3, V=2, H=7)
    obj = cg.objective(name, **options)
    loss1, r1 = obj.forward(images1)
    loss2, r2 = obj.forward(images2)
    grads2 = obj.vjp(r2, 0.5)
    grads1 = obj.vjp(r1, 2.0)
    grads1_again = obj.vjp(r1, 2.0)
    for loss, grads, images, g in ((loss1, grads1, images1, 2.0), (loss2, grads2, images2, 0.5)):
        fresh = cg.objective(name, **options)
        ref_loss, ref_r = fresh.forward(images)
        ref = fresh.vjp(ref_r, g)
        assert float(loss) == float(ref_loss)
        assert set(grads) == set(ref) and any(np.any(to_numpy(x) != 0) for x in ref.values())
        for key in ref:
            np.testing.assert_array_equal(to_numpy(grads[key]), to_numpy(ref[key]))
    for key in grads1:
        np.testing.assert_array_equal(to_numpy(grads1_again[key]), to_numpy(grads1[key]))
