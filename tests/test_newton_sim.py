"""The ``newton`` simulator plugin: registration, cable forces against the numpy reference,
elasticity against a numpy implementation of docs/physics.md (with and without Newton's extra
volumetric damping), gradients against central finite differences, checkpointing, errors, and
agreement with the ``warp`` backend. The conformance kit checks it too
(tests/conformance/test_simulators.py)."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.plugin import registry
from cablegrad.settings import options_dict
from cablegrad.testing import beam_scene

newton = pytest.importorskip("newton")
wp = pytest.importorskip("warp")

DEVICES = ["cpu", pytest.param("cuda:0", marks=pytest.mark.skipif(
    not wp.is_cuda_available(), reason="no CUDA device"))]


def test_registered_through_its_own_entry_point():
    eps = {ep.name: ep.value for ep in importlib.metadata.entry_points(group="cablegrad")}
    assert eps.get("newton") == "cablegrad.backends.newton_plugin"
    assert "newton" in cg.plugins()["simulators"]
    cls = registry.lookup("simulators", "newton")
    assert (cls.framework, cls.extra) == ("warp", "newton")


def test_registering_imports_neither_warp_nor_newton():
    code = ("import sys, cablegrad as cg; from cablegrad.plugin import registry; "
            "cg.plugins(); registry.lookup('simulators', "
            "'newton'); print(sorted(m for m in ('warp', 'newton') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True).stdout.strip()
    assert out == "[]"


# -- cable forces --------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_cable_forces_match_numpy_reference(device, mapping):
    scene = beam_scene(steps=100, frames=1, mapping=mapping)
    sim = cg.simulator("newton", scene, device=device)
    rng = np.random.default_rng(1)
    x = scene.robot.nodes + 2e-3 * rng.standard_normal(scene.robot.nodes.shape)
    v = 0.05 * rng.standard_normal(x.shape)
    p = np.array([1.3, 0.4])
    ref = scene.cable_model.node_forces(x.astype(np.float32).astype(np.float64),
                                        v.astype(np.float32).astype(np.float64), p)
    got = sim._impl.cable_node_forces(x, v, p)
    assert np.abs(ref).max() > 1e-3
    np.testing.assert_allclose(got, ref, atol=2e-5 * np.abs(ref).max())
    # Zero pull ratios and zero velocity: exactly no force.
    assert np.all(sim._impl.cable_node_forces(x, 0 * v, 0 * p) == 0)


def test_keyframed_pull_ratios_interpolate_linearly_in_time():
    scene = beam_scene(steps=100, frames=1)  # duration 100 dt, keyframes at 0, 50 dt, 100 dt
    sim = cg.simulator("newton", scene)
    rng = np.random.default_rng(2)
    x = scene.robot.nodes + 2e-3 * rng.standard_normal(scene.robot.nodes.shape)
    v = np.zeros_like(x)
    keys = np.array([[0.0, 1.0], [2.0, 0.5], [1.0, 3.0]])
    for step, p_t in [(0, keys[0]), (25, 0.5 * (keys[0] + keys[1])), (50, keys[1]),
                      (90, 0.2 * keys[1] + 0.8 * keys[2]), (100, keys[2])]:
        ref = scene.cable_model.node_forces(x.astype(np.float32).astype(np.float64), v, p_t)
        got = sim._impl.cable_node_forces(x, v, keys, step=step)
        np.testing.assert_allclose(got, ref, atol=2e-5 * np.abs(ref).max(), err_msg=f"{step}")


# -- elasticity and integrator against a numpy implementation of docs/physics.md ---------------


def reference_rollout(scene, p, *, newton_volumetric_damping=False):
    """float64 numpy rollout of docs/physics.md (constant pull ratios); optionally with the
    extra volumetric damping term of Newton's tetrahedron kernel. Returns X at the frames."""
    mesh, mat, sim = scene.robot, scene.material, scene.simulation
    X0, tets = mesh.nodes, mesh.tets
    Dm = np.stack([X0[tets[:, i]] - X0[tets[:, 0]] for i in (1, 2, 3)], axis=2)
    Dm_inv = np.linalg.inv(Dm)
    V = mesh.rest_volumes
    mu, lam, kd = mat.mu, mat.lam, mat.damping
    alpha = 1 + mu / lam - mu / (4 * lam)
    free = ~scene.fixed_mask
    m = scene.node_masses()
    x, v = X0.copy(), np.zeros_like(X0)
    frames = []
    for n in range(1, sim.frame_steps[-1] + 1):
        Ds = np.stack([x[tets[:, i]] - x[tets[:, 0]] for i in (1, 2, 3)], axis=2)
        Vs = np.stack([v[tets[:, i]] - v[tets[:, 0]] for i in (1, 2, 3)], axis=2)
        F, dF = Ds @ Dm_inv, Vs @ Dm_inv
        c0, c1, c2 = F[:, :, 0], F[:, :, 1], F[:, :, 2]
        cof = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=2)
        Ic = np.einsum("mij,mij->m", F, F)
        J = np.linalg.det(F)
        P = (mu * (1 - 1 / (Ic + 1)))[:, None, None] * F + (lam * (J - alpha))[:, None, None] * \
            cof + kd * dF
        H = -V[:, None, None] * P @ np.transpose(Dm_inv, (0, 2, 1))
        if newton_volumetric_damping:
            dJdx = cof @ np.transpose(Dm_inv, (0, 2, 1))       # columns: dJ/dx_1..3
            rate = np.einsum("mki,mki->m", dJdx, np.stack([v[tets[:, i]] for i in (1, 2, 3)], 2))
            H = H - (V * kd * rate)[:, None, None] * dJdx
        f = np.zeros_like(x)
        for i in range(3):
            np.add.at(f, tets[:, i + 1], H[:, :, i])
        np.add.at(f, tets[:, 0], -H.sum(axis=2))
        f += scene.cable_model.node_forces(x, v, p)
        v[free] += sim.dt * (f[free] / m[free, None] + sim.gravity)
        x[free] += sim.dt * v[free]
        if n in sim.frame_steps:
            frames.append(x.copy())
    return np.stack(frames)


def test_elasticity_matches_physics_md_exactly_without_material_damping():
    # With k_d = 0, Newton's tetrahedron kernel is physics.md's rest-stable Neo-Hookean.
    scene = beam_scene(steps=200, frames=2, damping=0.0)
    p = np.array([3.0, 0.5])
    ref = reference_rollout(scene, p)
    got = to_numpy(cg.simulator("newton", scene).simulate(p))
    disp = np.abs(ref - scene.robot.nodes).max()
    assert disp > 1e-3
    assert np.abs(got - ref).max() < 1e-4 * disp


def test_newton_differs_from_physics_md_only_by_its_volumetric_damping():
    scene = beam_scene(steps=200, frames=2, damping=0.4)
    p = np.array([3.0, 0.5])
    got = to_numpy(cg.simulator("newton", scene).simulate(p))
    with_newton_term = reference_rollout(scene, p, newton_volumetric_damping=True)
    contract = reference_rollout(scene, p)
    disp = np.abs(contract - scene.robot.nodes).max()
    # The reference with Newton's extra term reproduces Newton to float32 rounding ...
    assert np.abs(got - with_newton_term).max() < 1e-4 * disp
    # ... while the contract differs by the volumetric damping's effect: measured 0.08 % of the
    # displacement on this 10 ms rollout at k_d = 0.4 Pa s (1000 times the rounding above).
    diff = np.abs(got - contract).max()
    assert 10 * np.abs(got - with_newton_term).max() < diff < 1e-2 * disp


# -- gradients -----------------------------------------------------------------------------


def _fd_check(sim, scene, p, h=0.05):
    rng = np.random.default_rng(0)
    w = rng.standard_normal((len(scene.simulation.frame_times), scene.robot.num_nodes, 3))

    def loss(q):
        return float(np.sum(w * to_numpy(sim.simulate(q)).astype(np.float64)))

    _, residuals = sim.forward(p)
    g = to_numpy(sim.vjp(residuals, w.astype(np.float32))).astype(np.float64)
    fd = np.zeros_like(p)
    for idx in np.ndindex(p.shape):
        e = np.zeros_like(p)
        e[idx] = h
        fd[idx] = (loss(p + e) - loss(p - e)) / (2 * h)
    assert g.shape == p.shape
    np.testing.assert_allclose(g, fd, rtol=1e-2, atol=1e-2 * np.abs(fd).max())
    return g


@pytest.mark.parametrize("device", DEVICES)
def test_gradient_matches_central_differences(device):
    scene = beam_scene(steps=100, frames=2)
    sim = cg.simulator("newton", scene, device=device, checkpoint_every=30)
    _fd_check(sim, scene, np.array([1.0, 0.5]))
    _fd_check(sim, scene, np.array([[0.3, 0.2], [1.0, 0.5], [2.0, 0.1]]))


def test_checkpointed_gradient_equals_single_tape_gradient():
    scene = beam_scene(steps=100, frames=3)
    w = np.random.default_rng(3).standard_normal((3, scene.robot.num_nodes, 3)).astype(np.float32)
    p = np.array([[0.3, 0.2], [1.5, 0.5]])
    grads = []
    for every in (1000, 17):
        sim = cg.simulator("newton", scene, checkpoint_every=every)
        X, residuals = sim.forward(p)
        grads.append(to_numpy(sim.vjp(residuals, w)))
        X = to_numpy(X)
    # Same steps in the same order: the checkpointed forward is bit-identical, the gradient
    # equal to float32 rounding of its per-segment accumulation.
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-5, atol=1e-7)
    assert X.shape == (3, scene.robot.num_nodes, 3)


@pytest.mark.parametrize("device", DEVICES)
def test_forwards_in_flight_have_independent_vjps(device):
    """The pull-ratio buffer, states and graphs are shared; each forward's residuals carry its
    checkpoints and pull ratios, so VJPs in any order, and repeated, equal those of a fresh
    single forward, and neither forward's X changes."""
    scene = beam_scene(steps=90, frames=3)
    p1 = np.array([[0.3, 0.2], [1.5, 0.5]])
    p2 = np.array([[1.2, 0.8], [0.2, 2.0]])
    w = np.random.default_rng(9).standard_normal((3, scene.robot.num_nodes, 3)).astype(np.float32)
    sim = cg.simulator("newton", scene, device=device, checkpoint_every=20)
    X1, r1 = sim.forward(p1)
    X1_then = to_numpy(X1).copy()
    X2, r2 = sim.forward(p2)
    X2_then = to_numpy(X2).copy()
    g2 = to_numpy(sim.vjp(r2, w))
    g1 = to_numpy(sim.vjp(r1, w))
    g1_again = to_numpy(sim.vjp(r1, w))
    for p, X, X_then, grads in ((p1, X1, X1_then, (g1, g1_again)), (p2, X2, X2_then, (g2,))):
        single = cg.simulator("newton", scene, device=device, checkpoint_every=20)
        X_ref, r_ref = single.forward(p)
        g_ref = to_numpy(single.vjp(r_ref, w))
        assert np.array_equal(to_numpy(X), X_then)
        # Bit for bit on CPU; CUDA's atomic adds may sum in another order.
        exact = device == "cpu"
        np.testing.assert_allclose(X_then, to_numpy(X_ref), rtol=0, atol=0 if exact else 1e-7)
        for g in grads:
            np.testing.assert_allclose(g, g_ref, rtol=0 if exact else 1e-5,
                                       atol=0 if exact else 1e-6 * np.abs(g_ref).max())
    assert not np.allclose(g1, g2)    # the two evaluations really differ


# -- errors --------------------------------------------------------------------------------


def test_rejects_a_scene_with_contact():
    with pytest.raises(cg.InputError, match="contact"):
        cg.simulator("newton", beam_scene(steps=10, contact=True))


def test_rejects_bad_options_and_a_too_large_time_step():
    scene = beam_scene(steps=10)
    with pytest.raises(cg.InputError, match="unknown setting 'substeps'"):
        cg.simulator("newton", scene, substeps=3)
    with pytest.raises(cg.InputError, match="'cuda_graph' is now called 'graphs'"):
        cg.simulator("newton", scene, cuda_graph=False)
    for options, name in (({"checkpoint_every": 0}, "checkpoint_every"),
                          ({"checkpoint_every": None}, "checkpoint_every"),
                          ({"max_speed": -1.0}, "max_speed"), ({"graphs": "no"}, "graphs"),
                          ({"dtype": "float64"}, "unknown setting 'dtype'")):
        with pytest.raises(cg.InputError, match=name):
            cg.simulator("newton", scene, **options)
    with pytest.raises(cg.SceneError, match="stable time step"):
        cg.simulator("newton", beam_scene(steps=10, dt=5e-3))


def test_stability_guard_names_the_step():
    sim = cg.simulator("newton", beam_scene(steps=100, frames=1), checkpoint_every=25,
                       max_speed=1e-4)
    with pytest.raises(cg.SimulationError, match="step 25 "):
        sim.forward(np.zeros(2))


def test_options_round_trip_through_options_dict():
    scene = beam_scene(steps=20, frames=1)
    sim = cg.simulator("newton", scene, checkpoint_every=7, max_speed=20.0, graphs=False)
    again = type(sim)(scene, device="cpu", **options_dict(sim.options))
    assert again.options == sim.options
    assert options_dict(again.options) == {"checkpoint_every": 7, "max_speed": 20.0,
                                           "graphs": False}


def test_bad_residuals_and_bad_dX():
    sim = cg.simulator("newton", beam_scene(steps=20, frames=1))
    with pytest.raises(cg.InputError, match="residuals must be what forward"):
        sim.vjp(None, np.zeros((1, sim.scene.robot.num_nodes, 3)))
    _, residuals = sim.forward(np.zeros(2))
    with pytest.raises(cg.InputError, match="shape"):
        sim.vjp(residuals, np.zeros((2, 5, 3)))
    other = cg.simulator("newton", beam_scene(steps=20, frames=1), checkpoint_every=5)
    with pytest.raises(cg.InputError, match="another simulator"):
        other.vjp(residuals, np.zeros((1, sim.scene.robot.num_nodes, 3)))


# -- agreement with the warp backend -------------------------------------------------------


def test_agrees_with_the_warp_backend():
    """Newton's kernel adds a volumetric damping term the warp backend (docs/physics.md) lacks.
    At k_d = 0.4 Pa s it changes this beam's displacement by 0.08 % over 200 steps (measured
    against a numpy reference of physics.md in
    test_newton_differs_from_physics_md_only_by_its_volumetric_damping), so the backends must
    agree to 1 % of the displacement; with k_d = 0 the physics is identical and they must agree
    to float32 rounding (1e-4 of the displacement; measured 1.5e-6 against numpy)."""
    if "warp" not in cg.plugins()["simulators"]:
        pytest.skip("the 'warp' simulator is not registered here")
    p = np.array([3.0, 0.5])
    for damping, tol in ((0.4, 1e-2), (0.0, 1e-4)):
        scene = beam_scene(steps=200, frames=2, damping=damping)
        a = to_numpy(cg.simulator("newton", scene).simulate(p))
        b = to_numpy(cg.simulator("warp", scene).simulate(p))
        disp = np.abs(b - scene.robot.nodes).max()
        assert np.abs(a - b).max() < tol * disp, damping


def _warp_sim_damping(scene):
    import dataclasses

    return dataclasses.replace(scene, material=dataclasses.replace(scene.material,
                                                                   damping_model="warp.sim"))


@pytest.mark.parametrize("robot", ["beam", "trunk"])
def test_agrees_with_both_simulators_under_warp_sim_damping(robot):
    """With material.damping_model = "warp.sim" the warp and torch backends compute Newton's
    volumetric damping too, so all three agree to float32 rounding (1e-5 of the displacement;
    measured 8e-7 on the beam) on the beam and on the Reach scene's short trunk (quick mesh,
    a 400-step rollout)."""
    names = cg.plugins()["simulators"]
    if "warp" not in names or "torch" not in names:
        pytest.skip("needs the 'warp' and 'torch' simulators")
    if robot == "beam":
        scene, p = beam_scene(steps=200, frames=2), np.array([3.0, 0.5])
    else:
        import dataclasses

        scene = cg.load_scene("reach", variant="quick")
        dt = scene.simulation.dt
        scene = dataclasses.replace(scene, simulation=dataclasses.replace(
            scene.simulation, duration=400 * dt, frame_times=np.array([200 * dt, 400 * dt])))
        p = np.array([1.0, 0.3, 0.0])
    scene = _warp_sim_damping(scene)
    a = to_numpy(cg.simulator("newton", scene).simulate(p))
    disp = np.abs(a - scene.robot.nodes).max()
    for other in ("warp", "torch"):
        b = to_numpy(cg.simulator(other, scene).simulate(p))
        assert np.abs(a - b).max() < 1e-5 * disp, (other, np.abs(a - b).max() / disp)
