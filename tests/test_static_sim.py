"""The ``static`` simulator: its derivatives, its equilibria, its gradient, and agreement with the
dynamic simulators brought to rest by heavy mass damping (docs/physics.md "Static
equilibrium")."""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings

import numpy as np
import pytest

from cablegrad.backends.static_fem import StaticSimulator
from cablegrad.errors import InputError, SimulationError
from cablegrad.testing import beam_scene


def _perturbed(scene, scale=1e-3, seed=0):
    rng = np.random.default_rng(seed)
    x = scene.robot.nodes + scale * rng.standard_normal(scene.robot.nodes.shape)
    x[scene.fixed_mask] = scene.robot.nodes[scene.fixed_mask]
    return x


@pytest.mark.parametrize("contact", [False, True], ids=["free", "contact"])
@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_jacobian_and_energy_match_finite_differences(contact, mapping):
    scene = beam_scene(contact=contact, mapping=mapping)
    model = StaticSimulator(scene).model
    x = _perturbed(scene)
    if contact:  # push the tip into the wall so contact forces act
        x[:, 0] += 2e-3 * (scene.robot.nodes[:, 1] < -0.06)
    p = np.array([1.0, 0.5])
    r, K, _ = model.stiffness(x, p, project=False)
    d = np.random.default_rng(1).standard_normal(model.nfree)
    h = 1e-7

    def moved(s):
        xf = x.reshape(-1).copy()
        xf[model.free_dofs] += s * d
        return xf.reshape(-1, 3)

    fd = -(model.residual(moved(h), p) - model.residual(moved(-h), p)) / (2 * h)
    assert np.abs(K @ d - fd).max() <= 1e-6 * np.abs(fd).max()
    # The conservative part (p = 0) is minus the energy's gradient.
    r0 = model.residual(x, np.zeros(2))
    dE = (model.conservative_energy(moved(h)) - model.conservative_energy(moved(-h))) / (2 * h)
    assert abs(dE + r0 @ d) <= 1e-6 * abs(r0 @ d)
    # The projected Hessian is the exact one wherever the exact one is already PSD.
    _, Kp, clipped = model.stiffness(x, p, project=True)
    assert clipped < model.M and np.isfinite(Kp.data).all()


# projection = "always" with the pinv map converges only linearly (the projection stays active
# at the equilibrium) and stalls on this beam: not a combination to offer as working.
@pytest.mark.parametrize("mapping, projection", [("pinv", "fallback"), ("transpose", "fallback"),
                                                 ("transpose", "always")])
def test_equilibrium_balances_the_forces(mapping, projection):
    scene = beam_scene(mapping=mapping)
    sim = StaticSimulator(scene, projection=projection)
    p = np.array([2.0, 0.5])
    X, res = sim.forward(p)
    sol = res.solutions[0]
    r = sim.model.residual(sol.x, p)
    gravity = np.linalg.norm(sim.model.f_gravity)
    assert np.linalg.norm(r) <= 1e-8 * gravity
    assert sol.residual <= 1e-8
    # Every frame is the one equilibrium of constant p; the stronger +x cable bends it to +x.
    assert np.array_equal(X[0], X[-1]) and len(res.solutions) == 1
    tip = scene.robot.nodes[:, 1].argmin()
    assert X[-1, tip, 0] > scene.robot.nodes[tip, 0] + 1e-3
    # With no cable pull it sags under gravity alone.
    hanging = sim.simulate(np.zeros(2))[-1]
    free = ~scene.fixed_mask
    assert (hanging[free, 1] < scene.robot.nodes[free, 1]).all()


def test_damping_and_friction_do_not_move_the_equilibrium():
    base = beam_scene(contact=True)
    p = np.array([3.0, 0.0])
    X0 = StaticSimulator(base).simulate(p)
    wall = base.objects[1]
    soft = dataclasses.replace(wall, contact=dataclasses.replace(wall.contact, friction=0.0,
                                                                  damping=0.0))
    other = dataclasses.replace(
        base, material=dataclasses.replace(base.material, damping=0.0, mass_damping=50.0),
        objects=[base.objects[0], soft])
    X1 = StaticSimulator(other).simulate(p)
    np.testing.assert_allclose(X1, X0, rtol=0, atol=1e-12)


def test_contact_holds_the_tip_out_of_the_wall():
    scene = beam_scene(contact=True)
    p = np.array([4.0, 0.0])
    X_contact = StaticSimulator(scene).simulate(p)[-1]
    X_free = StaticSimulator(beam_scene()).simulate(p)[-1]
    wall_face = scene.objects[1].shape.center[0] - scene.objects[1].shape.extents[0] / 2
    tip = scene.robot.nodes[:, 1] < -0.07
    assert X_free[tip, 0].max() > wall_face + 1e-3, "the free beam would pass the wall"
    # Penalty contact: the tip stops within the penetration its stiffness allows.
    assert X_contact[tip, 0].max() < wall_face + 1e-3
    assert X_contact[tip, 0].max() < X_free[tip, 0].max() - 1e-3


def _fd_gradient(sim, p, w, directions, h):
    def loss(q):
        return float(np.sum(w * sim.simulate(q)))

    return np.array([(loss(p + h * u) - loss(p - h * u)) / (2 * h) for u in directions])


@pytest.mark.parametrize("case", ["constant", "keyframed", "contact"])
def test_gradient_matches_central_differences_to_1e_5(case):
    scene = beam_scene(contact=case == "contact", frames=3)
    sim = StaticSimulator(scene, rtol=1e-12)
    rng = np.random.default_rng(5)
    p = {"constant": np.array([1.0, 0.5]), "contact": np.array([3.0, 0.2]),
         "keyframed": np.array([[0.3, 0.6], [1.2, 0.4], [0.8, 0.9]])}[case]
    w = rng.standard_normal((3, scene.robot.num_nodes, 3))
    X, res = sim.forward(p)
    g = sim.vjp(res, w)
    assert g.shape == p.shape
    directions = [rng.uniform(-1, 1, p.shape) for _ in range(2)]
    fd = _fd_gradient(sim, p, w, directions, 1e-3)
    analytic = np.array([np.sum(g * u) for u in directions])
    np.testing.assert_allclose(analytic, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_keyframed_path_frames_are_the_equilibria_of_their_pull_ratios():
    # Each frame of a quasi-static path is warm-started from the last, yet equals the
    # equilibrium solved from rest: the equilibrium is unique here, so neither X nor the
    # gradient depends on the warm-start chain.
    scene = beam_scene(frames=3)
    sim = StaticSimulator(scene, rtol=1e-12)
    p = np.array([[0.0, 0.0], [2.0, 0.5], [1.0, 1.5]])
    X, res = sim.forward(p)
    P, weights = sim.frame_pull_ratios(p)
    w = np.random.default_rng(0).standard_normal(X.shape)
    g = sim.vjp(res, w)
    g_frames = []
    for k, pk in enumerate(P):
        Xk, rk = sim.forward(pk)
        np.testing.assert_allclose(X[k], Xk[0], rtol=0, atol=1e-11)
        only_k = np.zeros_like(w)
        only_k[0] = w[k]          # the loss of frame k alone, on this constant-p forward
        g_frames.append(sim.vjp(rk, only_k))
    np.testing.assert_allclose(g, weights.T @ np.array(g_frames), rtol=1e-9, atol=1e-12)


def test_no_equilibrium_is_a_clear_error():
    # One Newton iteration per solve and no halving cannot reach 1e-8 from the rest shape.
    sim = StaticSimulator(beam_scene(), max_iterations=1, step_iterations=1, max_bisections=0)
    with pytest.raises(SimulationError, match=r"no equilibrium for frame 0 .* p = \[2\.0, "
                                              r"0\.0\].*residual"):
        sim.forward(np.array([2.0, 0.0]))


@pytest.mark.parametrize("options, match", [({"rtol": 0.0}, "rtol"),
                                            ({"solver": "cholmod"}, "solver"),
                                            ({"projection": "never"}, "projection")])
def test_rejects_bad_options(options, match):
    with pytest.raises(InputError, match=match):
        StaticSimulator(beam_scene(), **options)


def test_scene_check_names_the_unused_settings():
    scene = beam_scene(contact=True, mass_damping=5.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        StaticSimulator.check_scene(scene)
    text = " ".join(str(w.message) for w in caught)
    for word in ("dt = ", "material damping", "mass_damping", "contact friction",
                 "duration", "not used"):
        assert word in text, (word, text)


def _settled(scene, p, backend, seconds, alpha):
    """The dynamic simulator's last frame after `seconds` with mass damping `alpha` (1/s),
    chosen near twice the slowest mode's angular frequency: every mode then decays at a rate
    of about alpha / 2 or more."""
    from cablegrad.plugin import registry

    sim = scene.simulation
    steps = int(round(seconds / sim.dt))
    settled = dataclasses.replace(
        scene, material=dataclasses.replace(scene.material, mass_damping=alpha),
        simulation=dataclasses.replace(sim, duration=steps * sim.dt,
                                       frame_times=np.array([steps * sim.dt])))
    cls = registry.lookup("simulators", backend)
    X = cls(settled, device="cpu", dtype="float64").simulate(p)
    from cablegrad.frameworks import to_numpy

    return np.asarray(to_numpy(X), np.float64)[-1], settled


# The torch beam against the wall took 10 to 80 s (eager float64 contact, 12,000 steps): slow.
@pytest.mark.parametrize("backend, contact", [
    ("torch", False), ("warp", False), ("warp", True),
    pytest.param("torch", True, marks=pytest.mark.slow)],
    ids=["torch-free", "warp-free", "warp-contact", "torch-contact"])
def test_dynamic_simulators_settle_on_the_static_beam(backend, contact):
    pytest.importorskip(backend)
    scene = beam_scene(contact=contact)       # contact with friction 0.3: none at rest
    p = np.array([3.0, 0.5])
    # The beam's first bending mode: about 37 rad/s (Euler-Bernoulli, 8 cm, E = 149 kPa), so
    # alpha = 60 1/s decays every mode at 30 1/s or faster: e^-18 in 0.6 s.
    X_dyn, settled = _settled(scene, p, backend, 0.6, 60.0)
    X_static = StaticSimulator(settled).simulate(p)[-1]
    gap = np.abs(X_dyn - X_static).max()
    assert gap <= 1e-4, f"{backend} at rest is {gap * 1e3:.3g} mm from the static equilibrium"


@pytest.mark.slow
@pytest.mark.parametrize("name, p", [("reach", [1.0, 0.3, 0.0]), ("egg", [0.5, 1.0, 0.0, 0.3,
                                                                         0.8])],
                         ids=["short-trunk", "starfish-egg-contact"])
def test_dynamic_warp_settles_on_the_static_robot(name, p):
    pytest.importorskip("warp")
    from cablegrad.scene.file import load_scene

    scene = load_scene(name, variant="quick")
    p = np.asarray(p)
    # The trunk's swing: about 7 rad/s (docs/physics.md "Damping models").
    X_dyn, settled = _settled(scene, p, "warp", 3.0, 14.0)
    X_static = StaticSimulator(settled).simulate(p)[-1]
    gap = np.abs(X_dyn - X_static).max()
    assert gap <= 1e-4, f"warp at rest is {gap * 1e3:.3g} mm from the static equilibrium"


def test_simulate_cli_prints_and_writes_the_resting_pose(tmp_path, capsys):
    import json

    from cablegrad.cli.main import main

    out = tmp_path / "sim"
    assert main(["simulate", "example", "--simulator", "static", "--p", "1.5", "--out",
                 str(out)]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["simulator"] == "static" and summary["p"] == [1.5]
    distance = summary["metrics"]["ball"]["target_distance"]
    assert f"target_distance {distance}" in printed
    assert list((out / "snapshots").glob("*.png"))


def test_contact_step_is_held_to_each_nodes_clearance():
    """Only nodes near an object are held back: each moves at most its clearance plus
    contact_step in one Newton step, while nodes far from the wall move further."""
    scene = beam_scene(contact=True)
    model = StaticSimulator(scene).model
    p = np.array([0.0, 4.0])           # bends the beam away from the wall
    x = model.X0.copy()
    r = model.residual(x, p)
    step = model._line_search(x, r, float(np.linalg.norm(r)), model.conservative_energy(x), p,
                              1.0, False)
    assert step is not None
    moved = np.linalg.norm(step[0] - x, axis=1)
    allowed = model.clearance(x) + model.options.contact_step
    assert np.all(moved <= allowed + 1e-12)
    assert moved.max() > 1.5 * model.options.contact_step, "the whole-mesh cap would bind"


@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_residual_merit_reaches_the_same_equilibrium(mapping):
    """The stall fallback (load continuation on the merit |r|^2, here from the first
    iteration) converges to the equilibrium the line merit finds under the whole load."""
    scene = beam_scene(mapping=mapping)
    p = np.array([1.0, 0.5])
    ref = StaticSimulator(scene).simulate(p)[-1]
    sim = StaticSimulator(scene)
    sim.model.stall_window = 0
    X = sim.simulate(p)[-1]
    np.testing.assert_allclose(X, ref, rtol=0, atol=1e-9)
    r = sim.model.residual(X, p)
    assert np.linalg.norm(r) <= 1e-8 * np.linalg.norm(sim.model.f_gravity)


@pytest.mark.parametrize("solver", ["superlu", "superlu-symmetric", pytest.param(
    "pardiso", marks=pytest.mark.skipif(importlib.util.find_spec("pypardiso") is None,
                                        reason="pypardiso not installed"))])
def test_solvers_give_the_newton_direction(solver):
    scene = beam_scene(contact=True)
    model = StaticSimulator(scene, solver=solver).model
    p = np.array([1.0, 0.5])
    x = _perturbed(scene)
    r, K, _ = model.stiffness(x, p)
    d = model.factor_and_solve(model.newton_matrix(x, p)[1], r)[1]
    np.testing.assert_allclose(K @ d, r, rtol=0, atol=1e-9 * np.linalg.norm(r))


def test_continuation_solves_where_the_whole_load_newton_stalls():
    """The stall class (docs/physics.md "Static equilibrium", stalls): on the beam at p = (20,
    20) under the pinv map, Newton on the energy merit under the whole load gives up, and load
    continuation on the residual merit reaches the equilibrium, the same one that a
    quasi-static path of warm starts reaches."""
    scene = beam_scene()
    p = np.array([20.0, 20.0])
    sim = StaticSimulator(scene, warm_start="rest")
    model = sim.model
    ref = model.reference_force(p)
    _, ok, _, rn = model.newton(model.X0, p, 1.0, 1e-8 * ref)
    assert not ok and rn > 1e-3 * ref, "the case no longer stalls: pick another"
    X, res = sim.forward(p)
    sol = res.solutions[0]
    assert sol.load_steps > 1 and sol.residual <= 1e-8
    assert np.linalg.norm(model.residual(X[-1], p)) <= 1e-8 * ref
    path = StaticSimulator(scene)          # warm starts along p = (5, 5), (10, 10), ...
    for q in (5.0, 10.0, 15.0, 20.0):
        Xq = path.simulate(np.array([q, q]))
    np.testing.assert_allclose(Xq, X, rtol=0, atol=1e-9)


def _two_forwards(scene, p_first, p, **options):
    sim = StaticSimulator(scene, rtol=1e-11, **options)
    sim.forward(p_first)
    return sim, *sim.forward(p)


@pytest.mark.parametrize("contact", [False, True], ids=["free", "contact"])
def test_warm_start_changes_neither_the_equilibrium_nor_its_gradient(contact):
    """A forward warm-started from another equilibrium returns the equilibrium solved from
    rest, to the solver tolerance, and the same gradient; it takes fewer iterations."""
    scene = beam_scene(contact=contact, frames=2)
    p_first, p = (np.array([3.0, 0.2]), np.array([2.6, 0.5])) if contact else \
        (np.array([1.0, 0.5]), np.array([1.3, 0.3]))
    warm, X, res = _two_forwards(scene, p_first, p)
    cold, Xc, resc = _two_forwards(scene, p_first, p, warm_start="rest")
    sol, solc = res.solutions[0], resc.solutions[0]
    np.testing.assert_array_equal(sol.warm_start, p_first)
    assert solc.warm_start is None and sol.iterations < solc.iterations
    np.testing.assert_allclose(X, Xc, rtol=0, atol=1e-10)
    w = np.random.default_rng(3).standard_normal(X.shape)
    np.testing.assert_allclose(warm.vjp(res, w), cold.vjp(resc, w), rtol=1e-7, atol=0)


def test_warm_start_of_the_same_pull_ratios_returns_the_same_equilibrium():
    scene = beam_scene()
    sim = StaticSimulator(scene, warm_start_cache=2)
    p = np.array([1.0, 0.5])
    X1 = sim.simulate(p)
    X2, res = sim.forward(p)
    assert res.solutions[0].iterations == 0
    np.testing.assert_array_equal(X1, X2)
    for q in ([0.5, 0.5], [0.2, 0.1], [0.3, 0.1]):
        sim.simulate(np.array(q))
    assert [e[0].tolist() for e in sim._equilibria] == [[0.2, 0.1], [0.3, 0.1]]


def test_a_failing_warm_start_falls_back_to_the_rest_shape(monkeypatch):
    scene = beam_scene()
    sim = StaticSimulator(scene)
    sim.simulate(np.array([1.0, 0.5]))
    solve = sim.model.solve

    def fail_from_a_start(p, start, frame, time):
        if start is not None:
            raise SimulationError("no equilibrium from this start")
        return solve(p, start, frame, time)

    monkeypatch.setattr(sim.model, "solve", fail_from_a_start)
    X, res = sim.forward(np.array([1.2, 0.4]))
    assert res.solutions[0].warm_start is None
    ref = StaticSimulator(scene, warm_start="rest").simulate(np.array([1.2, 0.4]))
    np.testing.assert_allclose(X, ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_a_reused_factorisation_gives_the_newton_direction(mapping):
    """LinearSolves: GMRES preconditioned by a neighbouring iterate's factorisation meets the
    same residual test as a fresh factorisation; far from it, it factorises afresh."""
    from cablegrad.backends._static_fem_impl import LinearSolves

    scene = beam_scene(mapping=mapping)
    model = StaticSimulator(scene).model
    p = np.array([1.0, 0.5])
    x = StaticSimulator(scene).simulate(p)[-1]
    factor = model.factorize(model.newton_matrix(x, p)[1])
    near = x + _perturbed(scene, scale=1e-6) - scene.robot.nodes
    r, K, _ = model.stiffness(near, p)
    linear = LinearSolves(model, factor)
    d = linear.solve(model.newton_matrix(near, p)[1], r)
    np.testing.assert_allclose(K @ d, r, rtol=0, atol=1e-8 * np.linalg.norm(r))
    assert linear.krylov_solves == 1 and linear.factorisations == 0
    far = _perturbed(scene, scale=3e-3, seed=1)
    r, K, _ = model.stiffness(far, 5 * p)
    linear = LinearSolves(model, factor)
    d = linear.solve(model.newton_matrix(far, 5 * p)[1], r)
    np.testing.assert_allclose(K @ d, r, rtol=0, atol=1e-8 * np.linalg.norm(r))
    assert linear.factorisations == 1


def test_tangent_prediction_is_first_order():
    """The warm start's predictor ``x0 + dx/dp (p - p0)`` leaves a residual quadratic in the
    change of pull ratios."""
    from cablegrad.backends._static_fem_impl import LinearSolves

    scene = beam_scene()
    sim = StaticSimulator(scene)
    p0, dp = np.array([1.0, 0.5]), np.array([0.4, -0.3])
    x0 = sim.simulate(p0)[-1]
    model = sim.model
    res = []
    for eps in (1e-2, 1e-3):
        x1 = model.tangent_prediction(x0, p0, p0 + eps * dp, LinearSolves(model))
        assert not np.array_equal(x1, x0)
        res.append(np.linalg.norm(model.residual(x1, p0 + eps * dp)))
    assert 60 < res[0] / res[1] < 140


def test_a_warm_start_reuses_the_vjps_factorisation():
    """After forward and VJP, the next forward's first linear system (the tangent prediction)
    is solved by GMRES on the VJP's factorisation, and its equilibrium is the one from rest."""
    scene = beam_scene()
    sim = StaticSimulator(scene)
    X, res = sim.forward(np.array([1.0, 0.5]))
    sim.vjp(res, np.ones_like(X))
    assert "factor" in res.solutions[0].cache
    X2, res2 = sim.forward(np.array([1.2, 0.4]))
    assert res2.solutions[0].linear["krylov_solves"] >= 1
    ref = StaticSimulator(scene, warm_start="rest").simulate(np.array([1.2, 0.4]))
    np.testing.assert_allclose(X2, ref, rtol=0, atol=1e-10)


def test_smallest_singular_value_matches_a_dense_svd():
    scene = beam_scene()
    model = StaticSimulator(scene).model
    p = np.array([3.0, 1.0])
    x = _perturbed(scene)
    K = model.stiffness(x, p)[1].toarray()
    sigma = np.linalg.svd(K, compute_uv=False)[-1]
    assert model.smallest_singular_value(x, p, 1.0) == pytest.approx(sigma, rel=1e-5)


def test_a_failure_without_a_limit_point_says_so():
    scene = beam_scene()
    model = StaticSimulator(scene).model
    p = np.array([1.0, 0.5])
    x = StaticSimulator(scene).simulate(p)[-1]
    text = model._limit_point_diagnosis(model.X0, x, 1.0, None, None, 1.0,
                                        lambda s: (p, s))
    assert "no sign of a limit point" in text and "raise step_iterations" in text


@pytest.mark.slow
def test_the_beams_limit_point_is_diagnosed():
    """The beam at p = (16, 4) from rest (gravity and pull ratios scaled together) meets a
    limit point at about 95.4 % of the load, where the Jacobian's smallest singular value
    falls to 0 while its eigenvalue nearest 0 does not (docs/physics.md "Static equilibrium",
    where it still fails): the error says so and where."""
    import re

    sim = StaticSimulator(beam_scene(), warm_start="rest")
    with pytest.raises(SimulationError, match="falling as at a limit point") as info:
        sim.forward(np.array([16.0, 4.0]))
    fold = float(re.search(r"extrapolates to 0 at load ([0-9.]+)", str(info.value)).group(1))
    assert 0.95 < fold < 0.96


def test_continuation_is_bounded_by_max_total_iterations():
    """Load continuation halves a failing step and doubles a quick one, so without a budget it
    can creep on for minutes in ever smaller steps (seen on the full Cylinder); past
    `max_total_iterations` it raises a SimulationError, which the optimiser's step rejection
    can act on. The beam at p = (20, 20) needs continuation (40 iterations measured)."""
    p = np.array([20.0, 20.0])
    budgeted = StaticSimulator(beam_scene(), warm_start="rest", max_total_iterations=30)
    with pytest.raises(SimulationError, match=r"gave up after \d+ Newton iterations in all "
                                              r"\(max_total_iterations = 30"):
        budgeted.forward(p)
    X, res = StaticSimulator(beam_scene(), warm_start="rest").forward(p)
    assert res.solutions[0].iterations > 30 and res.solutions[0].residual <= 1e-8


def test_max_total_iterations_must_be_positive():
    with pytest.raises(InputError, match="max_total_iterations"):
        StaticSimulator(beam_scene(), max_total_iterations=0)


def test_smallest_singular_value_of_a_slender_trunk_is_not_rounded_to_zero():
    """The full Cylinder trunk at rest is regular but ill-conditioned (sigma about 4e-5 N/m
    against diagonal entries up to 1.2e4): K^-T K^-1 then misses the factor's 1e-8 residual
    test, which once made the error's diagnosis report sigma = 0 at every equilibrium. K is
    symmetric there (no load), so sigma is its eigenvalue nearest 0 (shift-invert, an
    independent route)."""
    import scipy.sparse.linalg as spla

    from cablegrad.scene.file import load_scene

    scene = load_scene("cylinder", variant="static")
    model = StaticSimulator(scene).model
    p = np.zeros(len(scene.cables))
    sigma = model.smallest_singular_value(model.X0, p, 0.0)
    Kn = model.newton_matrix(model.X0, p, 0.0, project=False, forces=False)[1]
    nearest = abs(float(spla.eigsh(Kn.tocsc(), k=1, sigma=0.0, return_eigenvectors=False)[0]))
    assert 1e-6 < nearest < 1e-3, "the case is no longer ill-conditioned: pick another"
    assert sigma == pytest.approx(nearest, rel=1e-3)
