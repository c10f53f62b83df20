"""Conformance suite: every registered simulator honours the Simulator contract."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.plugin import registry
from cablegrad.testing import beam_scene


@pytest.fixture(scope="module")
def scene():
    return beam_scene(steps=100, frames=2)


def test_declares_framework_and_devices(simulator_name):
    cls = registry.lookup("simulators", simulator_name)
    assert issubclass(cls, cg.Simulator)
    assert cls.framework in ("warp", "torch", "jax", "numpy")
    assert "cpu" in cls.devices


def test_forward_shape_and_vjp_shape(simulator_name, scene):
    sim = cg.simulator(simulator_name, scene)
    X = to_numpy(sim.forward(np.array([0.5, 0.0])))
    assert X.shape == (2, scene.robot.num_nodes, 3)
    assert np.all(np.isfinite(X))
    dp = to_numpy(sim.vjp(np.ones_like(X)))
    assert dp.shape == (2,)
    Xk = to_numpy(sim.forward(np.array([[0.0, 0.0], [0.5, 0.2]])))
    assert Xk.shape == X.shape
    assert to_numpy(sim.vjp(np.ones_like(Xk))).shape == (2, 2)


def test_rest_shape_is_force_free(simulator_name):
    scene = beam_scene(steps=100, frames=1, gravity=(0.0, 0.0, 0.0))
    sim = cg.simulator(simulator_name, scene)
    X = to_numpy(sim.forward(np.zeros(2)))
    assert np.abs(X[-1] - scene.robot.nodes).max() < 1e-7


def test_fixed_nodes_never_move(simulator_name, scene):
    sim = cg.simulator(simulator_name, scene)
    X = to_numpy(sim.forward(np.array([1.0, 0.3])))
    fixed = scene.fixed_mask
    assert np.array_equal(X[:, fixed], np.broadcast_to(scene.robot.nodes[fixed].astype(X.dtype),
                                                       X[:, fixed].shape))


def test_pulling_cable_bends_toward_its_side(simulator_name, scene):
    sim = cg.simulator(simulator_name, scene)
    tip = scene.robot.nodes[:, 1].argmin()
    x0 = to_numpy(sim.forward(np.zeros(2)))[-1, tip, 0]
    x1 = to_numpy(sim.forward(np.array([2.0, 0.0])))[-1, tip, 0]
    x2 = to_numpy(sim.forward(np.array([4.0, 0.0])))[-1, tip, 0]
    assert x0 < x1 < x2  # cable0 runs on the +x side


def _vjp_and_fd(sim, scene, seed, p=(1.0, 0.5), h=0.05):
    """The VJP of the random linear loss sum(w X) at `p`, and its central differences."""
    w = np.random.default_rng(seed).standard_normal((2, scene.robot.num_nodes, 3))
    p = np.asarray(p)

    def loss(q):
        return float(np.sum(w * to_numpy(sim.forward(q)).astype(np.float64)))

    loss(p)
    g = to_numpy(sim.vjp(w.astype(np.float32))).astype(np.float64)
    fd = np.array([(loss(p + h * e) - loss(p - h * e)) / (2 * h) for e in np.eye(2)])
    return g, fd


def test_gradient_matches_finite_differences(simulator_name, scene):
    g, fd = _vjp_and_fd(cg.simulator(simulator_name, scene), scene, seed=0)
    assert np.allclose(g, fd, rtol=2e-2, atol=2e-2 * np.abs(fd).max())


@pytest.mark.parametrize("bad, match", [
    (np.zeros(3), "shape"), (np.zeros((1, 2)), "shape"), (np.array([-0.1, 0.0]), ">= 0"),
    (np.array([np.nan, 0.0]), "finite"),
])
def test_rejects_bad_pull_ratios(simulator_name, scene, bad, match):
    sim = cg.simulator(simulator_name, scene)
    with pytest.raises(cg.InputError, match=match):
        sim.forward(bad)


def _falling_tet_scene(mass_damping: float, steps: int, dt: float = 1e-4):
    """The test beam plus one loose tetrahedron below it: nothing but gravity and the
    mass-proportional damping acts on the loose one, so its motion is known exactly."""
    beam = beam_scene(steps=steps, dt=dt, frames=2, mass_damping=mass_damping)
    loose = np.array([[0.0, -0.2, 0.0], [0.01, -0.2, 0.0], [0.0, -0.19, 0.0], [0.0, -0.2, 0.01]])
    nodes = np.vstack([beam.robot.nodes, loose])
    tets = np.vstack([beam.robot.tets, beam.robot.num_nodes + np.array([[0, 1, 2, 3]])])
    mesh = cg.TetMesh.from_arrays(nodes, tets)
    scene = cg.Scene(robot=mesh, material=beam.material, fixed=beam.fixed, cables=beam.cables,
                     simulation=beam.simulation, name="loose-tet")
    return scene


@pytest.mark.parametrize("alpha", [0.0, 40.0])
def test_mass_damping_matches_the_exact_damped_fall(simulator_name, alpha):
    # v_{n+1} = (v_n + dt g) / (1 + alpha dt), x_{n+1} = x_n + dt v_{n+1}: the loose tetrahedron
    # keeps its rest shape, so its elastic force is zero and this recursion is its exact motion.
    # With alpha > 0 the speed tends to the terminal g / alpha.
    steps, dt = 1000, 1e-4
    scene = _falling_tet_scene(alpha, steps, dt)
    try:
        sim = cg.simulator(simulator_name, scene)
    except cg.InputError as err:
        assert alpha > 0 and "mass_damping" in str(err)   # a backend without it says so
        return
    X = to_numpy(sim.forward(np.zeros(2))).astype(np.float64)
    r = 1.0 / (1.0 + alpha * dt)
    v, drop = 0.0, []
    for _ in range(steps):
        v = (v + dt * 9.8) * r
        drop.append(drop[-1] + dt * v if drop else dt * v)
    expected = np.array(drop)[scene.simulation.frame_steps - 1]
    loose = X[:, -4:, 1] - scene.robot.nodes[-4:, 1]
    assert np.allclose(loose, -expected[:, None], rtol=2e-4, atol=1e-7)
    assert np.abs(X[:, -4:, [0, 2]] - scene.robot.nodes[-4:, [0, 2]]).max() < 1e-6
    if alpha:
        assert abs(v - 9.8 / alpha) / (9.8 / alpha) < 0.02   # near terminal after 4 time constants


def test_mass_damping_gradient_matches_finite_differences(simulator_name):
    scene = beam_scene(steps=100, frames=2, mass_damping=30.0)
    try:
        sim = cg.simulator(simulator_name, scene)
    except cg.InputError as err:
        assert "mass_damping" in str(err)
        return
    g, fd = _vjp_and_fd(sim, scene, seed=1)
    assert np.allclose(g, fd, rtol=2e-2, atol=2e-2 * np.abs(fd).max())
    undamped = beam_scene(steps=100, frames=2)
    g0, _ = _vjp_and_fd(cg.simulator(simulator_name, undamped), undamped, seed=1)
    assert not np.allclose(g, g0, rtol=1e-3)   # the damping is in the adjoint, not only forward
