"""The Warp FEM simulator against the physics contract (docs/physics.md), analytic cases, numpy
references and finite differences. Small meshes; the whole file runs in well under two minutes
on two cores (Warp's kernel compilation, once per dtype, is cached across runs)."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.scene.generators import box_tet_mesh
from cablegrad.scene.model import FixedRegion, Material, Scene, SimulationSettings
from cablegrad.scene.objects import ContactSettings, RigSettings, SceneObject, Shape, axis_rotation
from cablegrad.settings import options_dict
from cablegrad.testing import beam_scene

wp = pytest.importorskip("warp")

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def sim_of(scene, **options):
    return cg.simulator("warp", scene, **options)


def final(sim, p):
    return to_numpy(sim.simulate(p)).astype(np.float64)


# --------------------------------------------------------------------------- rest and fixed nodes
@pytest.mark.parametrize("device", DEVICES)
def test_rest_shape_is_force_free_for_1000_steps(device):
    scene = beam_scene(steps=1000, frames=1, gravity=(0.0, 0.0, 0.0))
    X = final(sim_of(scene, device=device), np.zeros(2))   # float32, the default
    assert np.abs(X[-1] - scene.robot.nodes).max() < 1e-7


def test_fixed_nodes_never_move_even_in_contact():
    scene = beam_scene(steps=200, frames=4, contact=True)
    X = to_numpy(sim_of(scene).simulate(np.array([[0.0, 0.0], [4.0, 1.0]])))
    fixed = scene.fixed_mask
    assert fixed.sum() > 0
    assert np.array_equal(X[:, fixed], np.broadcast_to(
        scene.robot.nodes[fixed].astype(np.float32), X[:, fixed].shape))


# --------------------------------------------------------------------------- forces vs references
def neo_hookean_forces(scene, x, v):
    """numpy reference of the elastic force (docs/physics.md, "Elasticity"; with the volumetric
    damping of "Damping models" under material.damping_model = "warp.sim")."""
    mesh, mat = scene.robot, scene.material
    X, t = mesh.nodes, mesh.tets
    Dm = np.stack([X[t[:, i]] - X[t[:, 0]] for i in (1, 2, 3)], axis=2)
    Ds = np.stack([x[t[:, i]] - x[t[:, 0]] for i in (1, 2, 3)], axis=2)
    dDs = np.stack([v[t[:, i]] - v[t[:, 0]] for i in (1, 2, 3)], axis=2)
    B = np.linalg.inv(Dm)
    F, dF = Ds @ B, dDs @ B
    ic = np.einsum("eij,eij->e", F, F)
    J = np.linalg.det(F)
    cof = np.stack([np.cross(F[:, :, 1], F[:, :, 2]), np.cross(F[:, :, 2], F[:, :, 0]),
                    np.cross(F[:, :, 0], F[:, :, 1])], axis=2)
    mu, lam = mat.mu, mat.lam
    alpha = 1 + mu / lam - mu / (4 * lam)
    b = lam * (J - alpha)
    if mat.damping_model == "warp.sim":
        # warp.sim / Newton: D = sum_{i=1..3} dJ/dx_i . v_i, absolute velocities, node 0 left out
        dJdx = cof @ np.transpose(B, (0, 2, 1))
        D = np.einsum("eki,eki->e", dJdx, np.stack([v[t[:, i]] for i in (1, 2, 3)], axis=2))
        b = b + mat.damping * D
    P = (mu * (1 - 1 / (ic + 1)))[:, None, None] * F + b[:, None, None] * cof \
        + mat.damping * dF
    H = -mesh.rest_volumes[:, None, None] * P @ np.transpose(B, (0, 2, 1))
    f = np.zeros_like(x)
    for i in range(3):
        np.add.at(f, t[:, i + 1], H[:, :, i])
    np.add.at(f, t[:, 0], -H.sum(2))
    return f


def random_state(scene, seed=0, amplitude=2e-3):
    rng = np.random.default_rng(seed)
    x = scene.robot.nodes + amplitude * rng.standard_normal(scene.robot.nodes.shape)
    v = 0.05 * rng.standard_normal(x.shape)
    return x, v


def test_elastic_forces_match_numpy_reference():
    scene = beam_scene()
    sim = sim_of(scene, dtype="float64")
    x, v = random_state(scene)
    got = sim.node_forces(x, v, np.zeros(2), terms=("elastic",))
    ref = neo_hookean_forces(scene, x, v)
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()
    # The rest shape at rest is force-free to rounding.
    rest = sim.node_forces(scene.robot.nodes, 0 * x, np.zeros(2), terms=("elastic",))
    assert np.abs(rest).max() < 1e-12 * np.abs(ref).max()


@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_cable_forces_match_numpy_reference(mapping):
    scene = beam_scene(mapping=mapping)
    sim = sim_of(scene, dtype="float64")
    x, v = random_state(scene, seed=1)
    p = np.array([1.3, 0.4])
    got = sim.node_forces(x, v, p, terms=("cables",))
    ref = scene.cable_model.node_forces(x, v, p)
    assert np.abs(ref).max() > 0
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()
    # Keyframes: at step n the pull ratio is the linear interpolation at t_n = n dt.
    keys = np.array([[0.0, 2.0], [1.0, 0.0], [3.0, 1.0]])
    sim_time = scene.simulation
    step = 70
    t = step * sim_time.dt
    pt = np.array([np.interp(t, np.linspace(0, sim_time.duration, 3), keys[:, c])
                   for c in range(2)])
    got = sim.node_forces(x, v, keys, step=step, terms=("cables",))
    ref = scene.cable_model.node_forces(x, v, pt)
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()


def test_zero_pull_gives_exactly_no_cable_force():
    scene = beam_scene()
    x, _ = random_state(scene, seed=2)
    for dtype in ("float32", "float64"):
        f = sim_of(scene, dtype=dtype).node_forces(x, 0 * x, np.zeros(2), terms=("cables",))
        assert np.all(f == 0.0)


def contact_reference(obj, x, v):
    """numpy reference of the penalty contact force of `obj` on points x (docs/physics.md)."""
    c = obj.contact
    eps = 1e-7
    phi = obj.sdf(x) - c.margin
    grad = np.stack([(obj.sdf(x + eps * e) - obj.sdf(x - eps * e)) / (2 * eps)
                     for e in np.eye(3)], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):   # no gradient where out of contact
        n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    vn = np.sum(v * n, axis=1)
    vt = v - vn[:, None] * n
    fn = c.stiffness * (-phi) - c.damping * np.minimum(vn, 0)
    ft = -c.friction * fn[:, None] * vt / np.maximum(np.linalg.norm(vt, axis=1),
                                                      c.friction_velocity)[:, None]
    return np.where((phi < 0)[:, None], fn[:, None] * n + ft, 0.0)


@pytest.mark.parametrize("shape", [
    Shape("sphere", center=np.array([0.004, -0.05, 0.001]), radius=0.012),
    Shape("box", center=np.array([0.01, -0.06, 0.0]), rotation=axis_rotation([1, 1, 0]),
          extents=np.array([0.02, 0.03, 0.015])),
    Shape("cylinder", center=np.array([0.0, -0.04, 0.0]), rotation=axis_rotation([1, 0, 1]),
          radius=0.008, length=0.03),
    Shape("capsule", center=np.array([0.005, -0.07, 0.0]), rotation=axis_rotation([0, 1, 1]),
          radius=0.007, length=0.02),
    Shape("ellipsoid", center=np.array([0.0, -0.05, 0.002]), radii=np.array([0.01, 0.02, 0.008])),
], ids=lambda s: s.kind)
def test_contact_forces_match_numpy_reference(shape):
    base = beam_scene()
    obj = SceneObject("o", shape, "obstacle",
                      ContactSettings(enabled=True, stiffness=800.0, damping=0.3, friction=0.4,
                                      friction_velocity=0.02, margin=5e-4),
                      RigSettings(enabled=False))
    scene = Scene(robot=base.robot, material=base.material, fixed=base.fixed,
                  cables=base.cables, objects=[obj], simulation=base.simulation)
    sim = sim_of(scene, dtype="float64")
    x, v = random_state(scene, seed=3)
    got = sim.node_forces(x, v, np.zeros(2), terms=("contact",))
    ref = contact_reference(obj, x, v)
    ref[scene.fixed_mask] = 0.0           # fixed nodes feel no contact
    inside = np.any(ref != 0, axis=1)
    assert inside.sum() >= 3
    assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()


# --------------------------------------------------------------------------- analytic cantilever
def test_cantilever_under_gravity_oscillates_about_its_static_deflection():
    """A clamped beam (length L = 0.1 m along -y, square section h = 15 mm) with gravity along -x
    is a horizontal cantilever under its own weight q = rho g A. Reference: Timoshenko's static
    tip deflection q L^4 / (8 E I) + q L^2 / (2 kappa G A) with kappa = 5/6 (Euler-Bernoulli plus
    2.3 % shear). The material damping gives a damping ratio of ~1e-4 in the first bending mode,
    so the beam does not come to rest within a test's run time; the undamped response to a
    suddenly applied load oscillates about the static deflection, so its mean over the first
    full period (start to the first return) is the static deflection. Tolerance 10 %: linear
    tetrahedra (3 across the section) and the fully clamped root."""
    h, L = 0.015, 0.1
    E, nu, rho, g = 7.06e6, 0.3, 1080.0, 9.8
    mesh = box_tet_mesh([-h / 2, -L, -h / 2], [h / 2, 0, h / 2], (3, 20, 3))
    material = Material(youngs_modulus=E, poisson_ratio=nu, density=rho, damping=0.4)
    fixed = FixedRegion(box_min=np.array([-1, -1e-6, -1]), box_max=np.array([1, 1, 1]))
    dt = 0.9 * Scene(robot=mesh, material=material, fixed=fixed).stable_dt()
    I, A, G = h ** 4 / 12, h * h, E / (2 * (1 + nu))
    q = rho * g * A
    reference = q * L ** 4 / (8 * E * I) + q * L ** 2 / (2 * (5 / 6) * G * A)
    period = 2 * np.pi / (1.875 ** 2 * np.sqrt(E * I / (rho * A * L ** 4)))
    every = 20
    steps = int(1.6 * period / dt) // every * every
    frames = np.arange(1, steps // every + 1) * every * dt
    scene = Scene(robot=mesh, material=material, fixed=fixed,
                  simulation=SimulationSettings(dt, steps * dt, frames, np.array([-g, 0, 0])))
    X = final(sim_of(scene), np.zeros(0))
    tip = np.isclose(mesh.nodes[:, 1], -L)
    deflection = -(X[:, tip, 0] - mesh.nodes[tip, 0]).mean(1)
    peak = int(np.argmax(deflection))
    back = peak + int(np.argmin(deflection[peak:]))
    assert back > peak + 5, "the first period must fit in the rollout"
    mean = deflection[:back + 1].mean()
    assert abs(mean - reference) < 0.10 * reference, (mean, reference)
    # And the swing is the undamped one: the peak is about twice the static deflection.
    assert 1.7 * reference < deflection[peak] < 2.3 * reference


# --------------------------------------------------------------------------- cables bend the beam
def test_pulled_cable_bends_toward_its_side_more_for_larger_p():
    scene = beam_scene(steps=400, frames=1, gravity=(0.0, 0.0, 0.0))
    sim = sim_of(scene)
    tip = np.isclose(scene.robot.nodes[:, 1], scene.robot.nodes[:, 1].min())
    xs = [final(sim, np.array([p, 0.0]))[-1, tip, 0].mean() for p in (0.0, 1.0, 3.0)]
    assert abs(xs[0]) < 1e-7 and xs[0] < xs[1] < xs[2]        # cable0 runs on +x
    xm = final(sim, np.array([0.0, 3.0]))[-1, tip, 0].mean()
    assert xm < -0.5 * xs[2]                                    # cable1 on -x bends it to -x


# --------------------------------------------------------------------------- gradients
def fd_check(scene, p, seed=0, h=1e-4, **options):
    sim = sim_of(scene, dtype="float64", **options)
    X, residuals = sim.forward(p)
    X = to_numpy(X).astype(np.float64)
    w = np.random.default_rng(seed).standard_normal(X.shape)
    g = to_numpy(sim.vjp(residuals, w)).astype(np.float64)
    assert g.shape == p.shape
    fd = np.zeros_like(p)
    for idx in np.ndindex(p.shape):
        e = np.zeros_like(p)
        e[idx] = h
        fd[idx] = (np.sum(w * final(sim, p + e)) - np.sum(w * final(sim, p - e))) / (2 * h)
    err = np.abs(g - fd).max() / np.abs(fd).max()
    return g, fd, err, X


@pytest.mark.parametrize("keyframed", [False, True], ids=["constant", "keyframed"])
@pytest.mark.parametrize("contact", [False, True], ids=["free", "contact"])
def test_gradient_matches_central_finite_differences(keyframed, contact):
    scene = beam_scene(steps=300, frames=3, contact=contact)
    p = np.array([[0.5, 0.2], [2.5, 0.6], [4.0, 0.3]]) if keyframed else np.array([3.0, 0.4])
    g, fd, err, X = fd_check(scene, p, checkpoint_every=40)
    if contact:
        wall = scene.objects[1]
        assert np.any(wall.sdf(X[-1]) < 0), "the test must exercise contact"
    assert err <= 1e-2, (g, fd)


def test_checkpointed_gradient_equals_full_tape_gradient():
    scene = beam_scene(steps=240, frames=3, contact=True)
    p = np.array([[1.0, 0.2], [3.5, 0.5]])
    w = np.random.default_rng(5).standard_normal((3, scene.robot.num_nodes, 3))
    grads = []
    for every in (240, 17, 1):          # one tape over all steps; uneven segments; every step
        sim = sim_of(scene, dtype="float64", checkpoint_every=every)
        _, residuals = sim.forward(p)
        grads.append(to_numpy(sim.vjp(residuals, w)))
    for g in grads[1:]:
        assert np.abs(g - grads[0]).max() <= 1e-5 * np.abs(grads[0]).max()


def test_vjp_accepts_warp_and_dlpack_arrays():
    scene = beam_scene(steps=60, frames=2)
    sim = sim_of(scene)
    X, residuals = sim.forward(np.array([1.0, 0.5]))
    w = np.random.default_rng(0).standard_normal(X.shape).astype(np.float32)
    g_np = to_numpy(sim.vjp(residuals, w))
    g_wp = to_numpy(sim.vjp(residuals, wp.array(w, dtype=wp.float32)))
    assert np.array_equal(g_np, g_wp)
    torch = pytest.importorskip("torch")
    g_t = to_numpy(sim.vjp(residuals, torch.from_numpy(w)))
    assert np.array_equal(g_np, g_t)


@pytest.mark.parametrize("device", DEVICES)
def test_forwards_in_flight_have_independent_vjps(device):
    """Two forwards share the engine's buffers, graphs and tapes; each one's residuals carry its
    boundary states and pull ratios, so VJPs in any order, and repeated, are those of a fresh
    single forward (bit for bit on CPU), and neither forward's X changes."""
    scene = beam_scene(steps=120, frames=3, contact=True)
    p1 = np.array([[1.0, 0.2], [3.5, 0.5]])
    p2 = np.array([[0.3, 1.5], [0.8, 2.5]])
    w = np.random.default_rng(9).standard_normal((3, scene.robot.num_nodes, 3)).astype(np.float32)

    sim = sim_of(scene, device=device, checkpoint_every=25)
    X1, r1 = sim.forward(p1)
    X1_then = to_numpy(X1).copy()
    X2, r2 = sim.forward(p2)
    X2_then = to_numpy(X2).copy()
    g2 = to_numpy(sim.vjp(r2, w))
    g1 = to_numpy(sim.vjp(r1, w))
    g1_again = to_numpy(sim.vjp(r1, w))
    for p, X, X_then, grads in ((p1, X1, X1_then, (g1, g1_again)), (p2, X2, X2_then, (g2,))):
        single = sim_of(scene, device=device, checkpoint_every=25)
        X_ref, r_ref = single.forward(p)
        g_ref = to_numpy(single.vjp(r_ref, w))
        assert np.array_equal(to_numpy(X), X_then)
        # CUDA's atomic adds may sum in another order from one rollout to the next.
        exact = device == "cpu"
        np.testing.assert_allclose(X_then, to_numpy(X_ref), rtol=0, atol=0 if exact else 1e-7)
        for g in grads:
            np.testing.assert_allclose(g, g_ref, rtol=0 if exact else 1e-5,
                                       atol=0 if exact else 1e-6 * np.abs(g_ref).max())
    assert not np.allclose(g1, g2)    # the two evaluations really differ


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("bad, match", [
    (np.zeros(3), "shape"), (np.zeros((1, 2)), "shape"), (np.zeros((2, 2, 2)), "shape"),
    (np.array([-0.1, 0.0]), ">= 0"), (np.array([[0.0, 0.0], [0.0, -1.0]]), ">= 0"),
    (np.array([np.nan, 0.0]), "finite"), (np.array([np.inf, 0.0]), "finite"),
])
def test_rejects_bad_pull_ratios(bad, match):
    sim = sim_of(beam_scene(steps=20, frames=1))
    with pytest.raises(cg.InputError, match=match):
        sim.forward(bad)


def test_rejects_bad_cotangents_and_options():
    scene = beam_scene(steps=20, frames=1)
    sim = sim_of(scene)
    with pytest.raises(cg.InputError, match="residuals must be what forward"):
        sim.vjp(None, np.zeros((1, scene.robot.num_nodes, 3)))
    _, residuals = sim.forward(np.zeros(2))
    with pytest.raises(cg.InputError, match="shape"):
        sim.vjp(residuals, np.zeros((2, scene.robot.num_nodes, 3)))
    with pytest.raises(cg.InputError, match="finite"):
        sim.vjp(residuals, np.full((1, scene.robot.num_nodes, 3), np.nan))
    with pytest.raises(cg.InputError, match="another simulator"):
        sim_of(beam_scene(steps=20, frames=1, cells=(2, 6, 2))).vjp(
            residuals, np.zeros((1, scene.robot.num_nodes, 3)))
    for options, match in (({"dtype": "float16"}, "dtype.*float16"),
                           ({"checkpoint_every": 0}, "checkpoint_every"),
                           ({"max_speed": -1.0}, "max_speed"), ({"graphs": 1}, "graphs"),
                           ({"colour": 1}, "unknown setting 'colour'"),
                           ({"segment_steps": 10}, "'segment_steps' is now called "
                                                   "'checkpoint_every'")):
        with pytest.raises(cg.InputError, match=match):
            sim_of(scene, **options)
    with pytest.raises(cg.InputError, match="cpu"):
        sim_of(scene, device="tpu")


def test_options_round_trip_through_options_dict():
    scene = beam_scene(steps=20, frames=1)
    sim = sim_of(scene, dtype="float64", checkpoint_every=7, max_speed=20.0, graphs=False)
    again = type(sim)(scene, device="cpu", **options_dict(sim.options))
    assert again.options == sim.options
    assert (again.options.dtype, again.checkpoint_every, again.options.graphs) == \
        ("float64", 7, False)
    default = sim_of(scene)
    assert type(default)(scene, **options_dict(default.options)).options == default.options


def test_rejects_dt_beyond_the_stability_estimate():
    scene = beam_scene(steps=20, frames=1)
    bad = beam_scene(steps=20, frames=1, dt=2 * scene.stable_dt())
    with pytest.raises(cg.SceneError, match="stable") as info:
        sim_of(bad)
    assert f"{scene.stable_dt():.3g}" in str(info.value)


def test_stability_guard_names_step_time_and_stable_dt():
    scene = beam_scene(steps=100, frames=1)
    sim = sim_of(scene, checkpoint_every=25, max_speed=1e-3)
    with pytest.raises(cg.SimulationError, match="step 25") as info:
        sim.forward(np.array([5.0, 0.0]))
    message = str(info.value)
    assert "t = 0.00125 s" in message and f"{scene.stable_dt():.3g}" in message
    # A rollout that blows up (dt at the edge plus a huge cable stiffness) reports NaN/inf or a
    # runaway speed rather than returning garbage.
    sim = sim_of(beam_scene(steps=400, frames=1, dt=0.99 * scene.stable_dt()), checkpoint_every=50)
    with pytest.raises(cg.SimulationError, match="unstable"):
        sim.forward(np.array([1e6, 1e6]))


def test_mesh_object_contact_uses_the_trilinear_sdf_grid(tmp_path):
    import trimesh
    from scipy.interpolate import RegularGridInterpolator

    path = tmp_path / "block.stl"
    trimesh.creation.box(extents=[0.08, 0.08, 0.08]).export(path)
    obj = SceneObject("block", Shape("mesh", center=np.array([0.045, -0.06, 0.0]),
                                     path=str(path)), "obstacle",
                      ContactSettings(enabled=True, stiffness=900.0, damping=0.2, friction=0.3),
                      RigSettings(enabled=False))
    # The grid (docs/physics.md: spacing min(2 mm, side / 40), padding 1 cm), computed once
    # (trimesh's exact signed distance is the slow part) and shared with the simulator.
    side = float(np.min(np.ptp(obj.mesh().bounds, axis=0)))
    grid = obj.sdf_grid(min(0.002, side / 40), padding=0.01)
    obj.sdf_grid = lambda spacing, padding=0.01: grid if (
        np.isclose(spacing, grid[1], rtol=1e-12) and padding == 0.01) \
        else pytest.fail(f"unexpected grid spacing {spacing}, padding {padding}")
    base = beam_scene()
    scene = Scene(robot=base.robot, material=base.material, fixed=base.fixed,
                  cables=base.cables, objects=[obj], simulation=base.simulation)
    sim = sim_of(scene, dtype="float64")
    x, v = random_state(scene, seed=4)
    got = sim.node_forces(x, v, np.zeros(2), terms=("contact",))
    # Reference: the same grid, interpolated trilinearly by scipy.
    origin, spacing, values = grid
    axes = [origin[i] + spacing * np.arange(values.shape[i]) for i in range(3)]
    interp = RegularGridInterpolator(axes, values, bounds_error=False, fill_value=1.0)

    class GridObject:
        contact = obj.contact

        @staticmethod
        def sdf(points):
            return interp(points)

    ref = contact_reference(GridObject, x, v)
    ref[scene.fixed_mask] = 0.0
    assert np.any(ref != 0, axis=1).sum() >= 10
    assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()


def warp_sim_damping(scene):
    import dataclasses

    return dataclasses.replace(scene, material=dataclasses.replace(scene.material,
                                                                   damping_model="warp.sim"))


def test_warp_sim_damping_forces_match_numpy_reference():
    """damping_model = "warp.sim" adds Newton's volumetric damping to the elastic force, exactly
    (float64); the default "relative" leaves it out (the existing reference)."""
    scene = warp_sim_damping(beam_scene())
    x, v = random_state(scene)
    got = sim_of(scene, dtype="float64").node_forces(x, v, np.zeros(2), terms=("elastic",))
    ref = neo_hookean_forces(scene, x, v)
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()
    relative = sim_of(beam_scene(), dtype="float64").node_forces(x, v, np.zeros(2),
                                                                 terms=("elastic",))
    assert np.abs(got - relative).max() > 1e-6 * np.abs(ref).max()


@pytest.mark.parametrize("keyframed", [False, True], ids=["constant", "keyframed"])
def test_warp_sim_damping_gradient_matches_central_finite_differences(keyframed):
    # k_d raised so that the volumetric term's share of the gradient is not lost in the others
    scene = warp_sim_damping(beam_scene(steps=300, frames=3, damping=5.0))
    p = np.array([[0.5, 0.2], [2.5, 0.6], [4.0, 0.3]]) if keyframed else np.array([3.0, 0.4])
    g, fd, err, _ = fd_check(scene, p, checkpoint_every=40)
    assert err <= 1e-2, (g, fd)


def test_damping_model_is_declared_and_checked(tmp_path):
    from cablegrad.errors import SceneError

    assert Material().damping_model == "relative"
    with pytest.raises(SceneError, match="damping_model"):
        Material(damping_model="absolute")
    path = tmp_path / "s.toml"
    path.write_text('[robot]\ngenerator = "trunk"\nparams = { variant = "short", resolution = '
                    '0.5 }\n[material]\ndamping_model = "warp.sim"\n')
    assert cg.load_scene(path).material.damping_model == "warp.sim"
    path.write_text(path.read_text().replace("warp.sim", "newton"))
    with pytest.raises(SceneError, match="damping_model"):
        cg.load_scene(path)


# --------------------------------------------------------------------------- batches
# Three members per batch: one pulling both cables, one fully slack (p = 0), one with a slack
# cable; the keyframed members also change in time.
BATCH_P = {
    "constant": np.array([[3.0, 0.4], [0.0, 0.0], [2.0, 0.0]]),
    "keyframed": np.array([[[0.5, 0.2], [2.5, 0.6], [4.0, 0.3]],
                           [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
                           [[0.0, 1.5], [0.0, 0.8], [0.0, 2.5]]]),
}


def batch_scene():
    # 120 steps in segments of 25: four full segments and a tail of 20; pulling cable0 presses
    # the tip into the wall, so the contact threads take part.
    return beam_scene(steps=120, frames=3, contact=True)


def assert_same(got, want, device, what):
    """Equal bit for bit on CPU (a batch member runs the same threads in the same order as the
    member alone); to float32 rounding on CUDA, whose atomic adds may sum in another order."""
    got, want = to_numpy(got), to_numpy(want)
    assert got.shape == want.shape, what
    if device == "cpu":
        np.testing.assert_array_equal(got, want, err_msg=what)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max(),
                                   err_msg=what)


@pytest.mark.parametrize("keyframed, dtype, graphs", [
    (False, "float32", True), (True, "float32", True), (True, "float64", True),
    (True, "float32", False),
], ids=["constant", "keyframed", "keyframed-float64", "keyframed-no-graphs"])
@pytest.mark.parametrize("device", DEVICES)
def test_batch_members_equal_single_rollouts(device, keyframed, dtype, graphs):
    """forward_batch / vjp_batch of B = 3 different members and of B = 1 return, member by
    member, what forward / vjp of that member alone return; X is a (B, T, N, 3) warp array of
    the simulator's dtype and device, dP a warp array shaped like P."""
    scene = batch_scene()
    P = BATCH_P["keyframed" if keyframed else "constant"]
    sim = sim_of(scene, device=device, dtype=dtype, checkpoint_every=25, graphs=graphs)
    assert type(sim).batched
    X, residuals = sim.forward_batch(P)
    scalar = wp.float32 if dtype == "float32" else wp.float64
    T, N = len(scene.simulation.frame_times), scene.robot.num_nodes
    assert isinstance(X, wp.array) and X.dtype == scalar and X.shape == (3, T, N, 3)
    assert str(X.device) == device
    W = np.random.default_rng(3).standard_normal(X.shape)
    dP = sim.vjp_batch(residuals, W)
    assert isinstance(dP, wp.array) and dP.dtype == scalar and dP.shape == P.shape
    Xn, dPn = to_numpy(X), to_numpy(dP)
    # A warp cotangent on the device is taken as it is (no host copy): the same dP.
    W_device = wp.array(W.astype(Xn.dtype), dtype=scalar, device=device)
    assert_same(sim.vjp_batch(residuals, W_device), dPn, device, "dP of a warp cotangent")
    for b in range(3):
        Xb, rb = sim.forward(P[b])
        assert_same(Xn[b], Xb, device, f"member {b}'s X")
        assert_same(dPn[b], sim.vjp(rb, W[b]), device, f"member {b}'s dP")
    X1, r1 = sim.forward_batch(P[2:])
    assert_same(to_numpy(X1)[0], Xn[2], device, "a batch of one: X")
    assert_same(to_numpy(sim.vjp_batch(r1, W[2:]))[0], dPn[2], device, "a batch of one: dP")
    # The members really differ: the slack member does not bend towards the wall.
    assert np.abs(Xn[0] - Xn[1]).max() > 1e-4 and np.abs(dPn[0] - dPn[2]).max() > 0


@pytest.mark.parametrize("device", DEVICES)
def test_batched_forwards_in_flight_have_independent_vjps(device):
    """Two batches of one size share that size's buffers, graphs and tapes; a batch of another
    size and a single forward run in between. Their VJPs, taken in reverse order and one
    repeated, equal those of fresh simulators, and no forward's X changes. (The VJPs of the
    last forward of each size skip recomputing the last segment, the others recompute it.)"""
    scene = batch_scene()
    K = BATCH_P["keyframed"]
    runs = {"P1": ("batch", K[:2]), "P2": ("batch", K[1:] + 0.25), "P3": ("batch", 0.5 * K),
            "p": ("single", K[0])}
    rng = np.random.default_rng(11)
    sim = sim_of(scene, device=device, checkpoint_every=25)
    out = {}
    for name, (kind, P) in runs.items():
        X, r = sim.forward_batch(P) if kind == "batch" else sim.forward(P)
        out[name] = (X, to_numpy(X).copy(), r, rng.standard_normal(X.shape))
    grads = {}
    for name in ["p", "P3", "P2", "P1", "P2"]:
        kind = runs[name][0]
        X, _, r, W = out[name]
        g = to_numpy(sim.vjp_batch(r, W) if kind == "batch" else sim.vjp(r, W))
        grads.setdefault(name, []).append(g)
    for name, (kind, P) in runs.items():
        X, X_then, _, W = out[name]
        fresh = sim_of(scene, device=device, checkpoint_every=25)
        X_ref, r_ref = fresh.forward_batch(P) if kind == "batch" else fresh.forward(P)
        g_ref = fresh.vjp_batch(r_ref, W) if kind == "batch" else fresh.vjp(r_ref, W)
        assert np.array_equal(to_numpy(X), X_then), f"{name}'s X changed"
        assert_same(X_then, X_ref, device, f"{name}'s X")
        for g in grads[name]:
            assert_same(g, g_ref, device, f"{name}'s VJP")
    assert not np.allclose(grads["P1"][0], grads["P2"][0])   # the evaluations really differ


@pytest.mark.parametrize("bad, match", [
    (np.array([1.0, 0.5]), r"\(B, 2\)"),
    (np.zeros((0, 2)), "B >= 1"),
    (np.zeros((2, 3)), r"batch member 0: pull ratios have shape \(3,\)"),
    (np.zeros((2, 1, 2)), "batch member 0: .*K >= 2"),
    (np.array([[0.1, 0.2], [0.3, 0.0], [0.0, -0.5]]), "batch member 2: .*>= 0"),
    (np.array([[0.1, 0.2], [np.inf, 0.0]]), "batch member 1: .*finite"),
], ids=["unbatched", "empty", "cables", "one-keyframe", "negative-member", "inf-member"])
def test_rejects_bad_batches(bad, match):
    sim = sim_of(beam_scene(steps=20, frames=1))
    with pytest.raises(cg.InputError, match=match):
        sim.forward_batch(bad)


def test_rejects_bad_batch_cotangents_and_residuals():
    scene = beam_scene(steps=20, frames=1)
    sim = sim_of(scene)
    N = scene.robot.num_nodes
    _, batch = sim.forward_batch(np.zeros((3, 2)))
    _, single = sim.forward(np.zeros(2))
    with pytest.raises(cg.InputError, match="residuals must be what forward_batch"):
        sim.vjp_batch(None, np.zeros((3, 1, N, 3)))
    with pytest.raises(cg.InputError, match="come from forward: pass them to vjp"):
        sim.vjp_batch(single, np.zeros((3, 1, N, 3)))
    with pytest.raises(cg.InputError, match="come from forward_batch: pass them to vjp_batch"):
        sim.vjp(batch, np.zeros((1, N, 3)))
    for shape in ((2, 1, N, 3), (1, N, 3), (3, 2, N, 3)):
        with pytest.raises(cg.InputError, match=rf"expected \(3, 1, {N}, 3\) \(members"):
            sim.vjp_batch(batch, np.zeros(shape))
    dX = np.zeros((3, 1, N, 3))
    dX[1, 0, 5, 2] = np.nan
    with pytest.raises(cg.InputError, match=r"NaN or inf \(batch member 1\)"):
        sim.vjp_batch(batch, dX)
    with pytest.raises(cg.InputError, match="another simulator"):
        sim_of(beam_scene(steps=20, frames=1, cells=(2, 6, 2))).vjp_batch(batch, dX)


def test_stability_guard_names_the_unstable_batch_member():
    """Without gravity a slack member stays at rest, so only the pulled members trip a tiny
    max_speed at the first boundary (step 25); the message names the first and lists all. A
    member that blows up to NaN is named likewise, and the simulator works on afterwards."""
    scene = beam_scene(steps=100, frames=1, gravity=(0.0, 0.0, 0.0))
    sim = sim_of(scene, checkpoint_every=25, max_speed=1e-3)
    with pytest.raises(cg.SimulationError, match="^batch member 1: the rollout became unstable "
                                                 "by step 25 ") as info:
        sim.forward_batch(np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 0.0]]))
    assert "batch members" not in str(info.value)
    with pytest.raises(cg.SimulationError, match="^batch member 0: .*step 25 .*; batch members "
                                                 "0, 2 are unstable by then"):
        sim.forward_batch(np.array([[5.0, 0.0], [0.0, 0.0], [0.0, 5.0]]))
    edge = beam_scene(steps=400, frames=1, dt=0.99 * scene.stable_dt())
    sim = sim_of(edge, checkpoint_every=50)
    P = np.array([[1.0, 0.5], [0.0, 0.0], [1e6, 1e6]])
    with pytest.raises(cg.SimulationError, match="^batch member 2: the rollout became unstable"):
        sim.forward_batch(P)
    X, _ = sim.forward_batch(P[:2])
    assert_same(to_numpy(X)[0], sim.forward(P[0])[0], "cpu", "member 0 after the failure")


# --------------------------------------------------------------------------- float32 vs float64
def test_float32_gradient_agrees_with_float64():
    """The float32 rollout's gradient (batched, keyframed, with contact) is the float64 one to
    1e-4 of the largest gradient component of each member.

    Why 1e-4: float32 keeps 24 bits (unit roundoff 6e-8), and node positions are absolute
    coordinates of up to ~0.1 m whose motion here is ~1e-3 m, so every stored position carries a
    relative error of ~1e-5 of the displacement. Through 300 forward and 300 adjoint steps of
    such rounding this test's members differed by 1e-6 to 8e-6 of their largest component
    (cotangent seeds 0 to 2); over 1000 steps by up to 1.3e-4, so the tolerance holds for short
    rollouts only. 1e-4 leaves a margin of ten for other summation orders (CUDA); anything
    larger is an error beyond float32 rounding."""
    scene = beam_scene(steps=300, frames=3, contact=True)
    P = BATCH_P["keyframed"]
    W = np.random.default_rng(0).standard_normal((3, 3, scene.robot.num_nodes, 3))
    grads = {}
    for dtype in ("float32", "float64"):
        sim = sim_of(scene, dtype=dtype, checkpoint_every=40)
        _, residuals = sim.forward_batch(P)
        grads[dtype] = to_numpy(sim.vjp_batch(residuals, W)).astype(np.float64)
    for b in range(len(P)):
        g32, g64 = grads["float32"][b], grads["float64"][b]
        scale = np.abs(g64).max()
        assert scale > 0
        assert np.abs(g32 - g64).max() <= 1e-4 * scale, (b, g32, g64)
