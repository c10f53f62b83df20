"""Physics, gradient and input checks of the PyTorch FEM simulator (``torch``)."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.scene.objects import ContactSettings, SceneObject, Shape, axis_rotation
from cablegrad.settings import options_dict
from cablegrad.testing import beam_scene

torch = pytest.importorskip("torch")
from cablegrad.backends import _torch_fem_impl as impl  # noqa: E402

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def make(scene, **options):
    return cg.simulator("torch", scene, **options)


# --- numpy references (independent of the backend) -----------------------------------------

def elastic_forces_ref(scene, x, v):
    """Node forces of the rest-stable Neo-Hookean elements with damping, as docs/physics.md
    writes them (columns of H are f1..f3)."""
    X0, T = scene.robot.nodes, scene.robot.tets
    mat = scene.material
    mu, lam, kd = mat.mu, mat.lam, mat.damping
    alpha = 1 + mu / lam - mu / (4 * lam)
    Dm = np.transpose(X0[T[:, 1:]] - X0[T[:, :1]], (0, 2, 1))
    Dminv = np.linalg.inv(Dm)
    F = np.transpose(x[T[:, 1:]] - x[T[:, :1]], (0, 2, 1)) @ Dminv
    dF = np.transpose(v[T[:, 1:]] - v[T[:, :1]], (0, 2, 1)) @ Dminv
    Ic = (F ** 2).sum((1, 2))
    J = np.linalg.det(F)
    c = [F[:, :, i] for i in range(3)]
    cof = np.stack([np.cross(c[1], c[2]), np.cross(c[2], c[0]), np.cross(c[0], c[1])], axis=2)
    b = lam * (J - alpha)
    if mat.damping_model == "warp.sim":
        # warp.sim / Newton: D = sum_{i=1..3} dJ/dx_i . v_i, absolute velocities, node 0 left out
        dJdx = cof @ np.transpose(Dminv, (0, 2, 1))
        D = np.einsum("eki,eki->e", dJdx, np.stack([v[T[:, i]] for i in (1, 2, 3)], axis=2))
        b = b + kd * D
    P = (mu * (1 - 1 / (Ic + 1)))[:, None, None] * F + b[:, None, None] * cof + kd * dF
    H = -scene.robot.rest_volumes[:, None, None] * P @ np.transpose(Dminv, (0, 2, 1))
    f = np.zeros_like(x)
    for i in range(3):
        np.add.at(f, T[:, i + 1], H[:, :, i])
        np.add.at(f, T[:, 0], -H[:, :, i])
    return f


def contact_forces_ref(obj, x, v, h=1e-7):
    c = obj.contact
    phi = obj.sdf(x) - c.margin
    grad = np.stack([(obj.sdf(x + h * e) - obj.sdf(x - h * e)) / (2 * h) for e in np.eye(3)], 1)
    n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    vn = (v * n).sum(1)
    vt = v - vn[:, None] * n
    fn = c.stiffness * (-phi) - c.damping * np.minimum(vn, 0)
    ft = -c.friction * fn[:, None] * vt / np.maximum(np.linalg.norm(vt, axis=1),
                                                     c.friction_velocity)[:, None]
    return np.where((phi < 0)[:, None], fn[:, None] * n + ft, 0.0), phi


def model_accelerations(sim, x, v, p):
    m = sim.model
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a.T), dtype=m.dtype)  # noqa: E731
    kp = m.spring_coefficients(torch.as_tensor(p, dtype=m.dtype), 0, 1)[0]
    with torch.no_grad():
        return m.accelerations(t(x - scene_nodes(sim)), t(v), kp).numpy().T


def scene_nodes(sim):
    return sim.scene.robot.nodes


# --- rest state, fixed nodes, exact zeros --------------------------------------------------

def test_rest_shape_is_force_free_for_1000_steps():
    scene = beam_scene(steps=1000, frames=4, gravity=(0.0, 0.0, 0.0))
    X = to_numpy(make(scene).simulate(np.zeros(2)))
    assert np.abs(X - scene.robot.nodes).max() < 1e-7


@pytest.mark.parametrize("contact", [False, True])
def test_fixed_nodes_never_move(contact):
    scene = beam_scene(steps=150, frames=3, contact=contact)
    X = to_numpy(make(scene).simulate(np.array([[0.0, 0.0], [3.0, 1.0]])))
    fixed = scene.fixed_mask
    assert fixed.sum() > 0
    assert np.array_equal(X[:, fixed], np.broadcast_to(scene.robot.nodes[fixed].astype(np.float32),
                                                       X[:, fixed].shape))


def test_zero_pull_ratio_gives_exactly_zero_cable_force():
    scene = beam_scene()
    m = make(scene).model
    rng = np.random.default_rng(1)
    u = torch.as_tensor(1e-3 * rng.standard_normal((3, scene.robot.num_nodes)), dtype=m.dtype)
    kp = m.spring_coefficients(torch.zeros(2), 0, 1)[0]
    a = m.cable_accelerations(u, torch.zeros_like(u), kp)
    assert torch.count_nonzero(a) == 0


# --- per-step forces against the numpy references ------------------------------------------

@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_cable_forces_match_numpy_reference(mapping):
    scene = beam_scene(mapping=mapping)
    sim = make(scene, dtype="float64")
    m = sim.model
    rng = np.random.default_rng(2)
    X0 = scene.robot.nodes
    x = X0 + 1e-3 * rng.standard_normal(X0.shape)
    v = 0.1 * rng.standard_normal(X0.shape)
    p = np.array([0.7, 1.9])
    kp = m.spring_coefficients(torch.as_tensor(p), 0, 1)[0]
    a = m.cable_accelerations(torch.as_tensor((x - X0).T), torch.as_tensor(v.T), kp).numpy().T
    ref = scene.cable_model.node_forces(x, v, p)
    free = ~scene.fixed_mask
    masses = scene.node_masses()
    assert np.abs(ref).max() > 0
    np.testing.assert_allclose(a[free] * masses[free, None], ref[free], rtol=1e-9,
                               atol=1e-12 * np.abs(ref).max())
    assert np.all(a[~free] == 0)


@pytest.mark.parametrize("contact", [False, True])
def test_total_accelerations_match_numpy_reference(contact):
    scene = beam_scene(contact=contact)
    sim = make(scene, dtype="float64")
    rng = np.random.default_rng(3)
    X0 = scene.robot.nodes
    x = X0 + 2e-4 * rng.standard_normal(X0.shape) + np.array([3e-4, 0.0, 0.0])
    v = 0.05 * rng.standard_normal(X0.shape)
    p = np.array([1.5, 0.4])
    f = elastic_forces_ref(scene, x, v) + scene.cable_model.node_forces(x, v, p)
    if contact:
        wall = scene.objects[1]
        fc, phi = contact_forces_ref(wall, x, v)
        assert (phi[~scene.fixed_mask] < 0).sum() >= 4  # the check touches contact for real
        f += fc
    free = ~scene.fixed_mask
    ref = f[free] / scene.node_masses()[free, None] + scene.simulation.gravity
    a = model_accelerations(sim, x, v, p)
    np.testing.assert_allclose(a[free], ref, rtol=1e-6, atol=1e-8 * np.abs(ref).max())
    assert np.all(a[~free] == 0)


# --- contact SDFs ----------------------------------------------------------------------------

SHAPES = [
    Shape("sphere", center=np.array([0.01, -0.02, 0.0]), radius=0.015),
    Shape("box", center=np.array([0.0, 0.01, 0.0]), rotation=axis_rotation([1.0, 1.0, 0.3]),
          extents=np.array([0.02, 0.03, 0.015])),
    Shape("cylinder", center=np.array([0.0, 0.0, 0.01]), rotation=axis_rotation([0.2, 1.0, 0.0]),
          radius=0.01, length=0.03),
    Shape("capsule", center=np.array([0.005, 0.0, 0.0]), rotation=axis_rotation([1.0, 0.0, 1.0]),
          radius=0.008, length=0.02),
    Shape("ellipsoid", center=np.array([0.0, 0.0, 0.0]), radii=np.array([0.02, 0.01, 0.015])),
]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: s.kind)
def test_primitive_sdf_and_gradient_match_shape_sdf(shape):
    obj = SceneObject("o", shape, "obstacle", ContactSettings(enabled=True))
    co = impl.ContactObject(obj, torch.float64, torch.device("cpu"))
    pts = np.random.default_rng(4).uniform(-0.03, 0.03, (400, 3))
    phi, g = (t.numpy() for t in co.sdf(torch.as_tensor(pts)))
    np.testing.assert_allclose(phi, shape.sdf(pts), rtol=1e-10, atol=1e-12)
    h = 1e-7
    fd = np.stack([(shape.sdf(pts + h * e) - shape.sdf(pts - h * e)) / (2 * h)
                   for e in np.eye(3)], 1)
    close = np.linalg.norm(g - fd, axis=1) < 1e-5
    assert close.mean() > 0.97  # all but points within h of a kink (box edges, medial planes)


def _block(tmp_path, extents=(0.04, 0.05, 0.06)):
    import trimesh

    path = tmp_path / "block.stl"
    trimesh.creation.box(extents=list(extents)).export(path)
    center = np.array([0.01, 0.0, 0.0])
    obj = SceneObject("block", Shape("mesh", center=center, path=str(path)), "obstacle",
                      ContactSettings(enabled=True))
    return obj, Shape("box", center=center, extents=np.asarray(extents))


def test_mesh_sdf_grid_is_trilinear_with_exact_derivative(tmp_path):
    obj, box = _block(tmp_path)
    # trimesh's exact SDF on the grid takes long on two cores; the grid of the same box's analytic
    # SDF (same origin and spacing, as SceneObject.sdf_grid lays it out) checks the lookup.
    spacing = min(0.002, float(np.ptp(obj.mesh().bounds, axis=0).min()) / 40)
    lo, hi = obj.mesh().bounds[0] - 0.01, obj.mesh().bounds[1] + 0.01
    n = np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 2)
    axes = [lo[i] + spacing * np.arange(n[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    obj._cache[("sdf_grid", spacing)] = (lo, spacing, box.sdf(grid).reshape(n))
    co = impl.ContactObject(obj, torch.float64, torch.device("cpu"))
    assert co.spacing == pytest.approx(spacing)
    check_block_sdf(co, box)


def check_block_sdf(co, box):
    rng = np.random.default_rng(5)
    # Points inside the box near a face: the SDF is linear there, so trilinear lookup is exact.
    pts = np.c_[rng.uniform(0.027, 0.029, 50), rng.uniform(-0.01, 0.01, 50),
                rng.uniform(-0.01, 0.01, 50)]
    phi, g = (t.numpy() for t in co.sdf(torch.as_tensor(pts)))
    np.testing.assert_allclose(phi, box.sdf(pts), atol=1e-6)
    np.testing.assert_allclose(g, np.tile([1.0, 0.0, 0.0], (50, 1)), atol=1e-4)
    # The gradient is the interpolant's derivative: compare with finite differences of phi.
    q = torch.as_tensor(rng.uniform(-0.015, 0.03, (50, 3)))
    h = 1e-8
    fd = torch.stack([(co.sdf(q + h * e)[0] - co.sdf(q - h * e)[0]) / (2 * h)
                      for e in torch.eye(3, dtype=q.dtype)], 1)
    np.testing.assert_allclose(co.sdf(q)[1].numpy(), fd.numpy(), atol=1e-5)
    far = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.isinf(co.sdf(far)[0]).all()  # outside the grid: no contact


def test_mesh_sdf_grid_from_trimesh(tmp_path):
    obj, box = _block(tmp_path, extents=(0.08, 0.08, 0.08))
    co = impl.ContactObject(obj, torch.float64, torch.device("cpu"))
    assert co.spacing == pytest.approx(0.002)
    pts = np.random.default_rng(8).uniform(-0.02, 0.04, (200, 3))
    np.testing.assert_allclose(co.sdf(torch.as_tensor(pts))[0].numpy(), box.sdf(pts),
                               atol=2e-3 ** 2 * 100)


# --- dynamics --------------------------------------------------------------------------------

def test_cantilever_settles_at_its_static_deflection():
    """A beam clamped at y = 0 under gravity along -x. References: (1) the static deflection of
    the same mesh, K u = f_gravity, with K the stiffness of docs/physics.md's elements (central
    differences of the numpy reference forces at rest); (2) Timoshenko beam theory,
    q L^4 / (8 E I) + q L^2 / (2 kappa G A), which linear tetrahedra three elements across
    underestimate (they are too stiff), so only a range is asked of it."""
    L, h = 0.03, 0.01
    steps = 1500
    scene = beam_scene(cells=(3, 9, 3), size=(h, L, h), cables=1, steps=steps, frames=steps // 10,
                       gravity=(-9.8, 0.0, 0.0), dt=1e-4)
    X = to_numpy(make(scene).simulate(np.zeros(1))).astype(np.float64)
    X0 = scene.robot.nodes
    tip = np.abs(X0[:, 1] + L) < 1e-9
    ux = (X[:, tip, 0] - X0[tip, 0]).mean(1)
    settled = ux[-20:].mean()          # the last 200 steps, after the cable damping's decay
    assert np.ptp(ux[-20:]) < 0.03 * abs(settled)

    free = np.flatnonzero(~scene.fixed_mask)
    n = len(X0)
    K = np.zeros((3 * len(free), 3 * len(free)))
    eps = 1e-7
    zero = np.zeros_like(X0)
    for j, (node, k) in enumerate((a, b) for a in free for b in range(3)):
        d = np.zeros_like(X0)
        d[node, k] = eps
        col = (elastic_forces_ref(scene, X0 + d, zero) - elastic_forces_ref(scene, X0 - d, zero))
        K[:, j] = -(col[free] / (2 * eps)).ravel()
    fg = (scene.node_masses()[:, None] * scene.simulation.gravity)[free].ravel()
    u = np.linalg.solve(K, fg).reshape(-1, 3)
    u_full = np.zeros((n, 3))
    u_full[free] = u
    static = u_full[tip, 0].mean()
    assert settled == pytest.approx(static, rel=0.03)

    mat = scene.material
    q = mat.density * 9.8 * h * h
    G = mat.youngs_modulus / (2 * (1 + mat.poisson_ratio))
    timoshenko = q * L ** 4 / (8 * mat.youngs_modulus * h ** 4 / 12) + q * L ** 2 / (
        2 * 5 / 6 * G * h * h)
    assert 0.5 * timoshenko < -settled < 1.02 * timoshenko


def test_each_cable_bends_toward_its_side_more_for_larger_p():
    scene = beam_scene(steps=200, frames=1)
    sim = make(scene)
    tip = scene.robot.nodes[:, 1].argmin()

    def tip_x(p):
        return float(to_numpy(sim.simulate(np.asarray(p)))[-1, tip, 0])

    x0 = tip_x([0.0, 0.0])
    assert x0 < tip_x([2.0, 0.0]) < tip_x([4.0, 0.0])
    assert x0 > tip_x([0.0, 2.0]) > tip_x([0.0, 4.0])


def test_contact_wall_pushes_back():
    free_scene, wall_scene = beam_scene(steps=300, frames=1), beam_scene(steps=300, frames=1,
                                                                         contact=True)
    X0 = free_scene.robot.nodes
    tip = np.lexsort((-X0[:, 0], X0[:, 1]))[0]    # lowest node on the +x face
    p = np.array([6.0, 0.0])
    free_x = to_numpy(make(free_scene).simulate(p))[-1, tip, 0]
    wall_x = to_numpy(make(wall_scene).simulate(p))[-1, tip, 0]
    wall = wall_scene.objects[1]
    assert wall.sdf(np.array([[free_x, *X0[tip, 1:]]]))[0] < 0  # would enter the wall
    assert wall_x < free_x


# --- gradients -------------------------------------------------------------------------------

def fd_check(scene, p, h=1e-4, **options):
    sim = make(scene, dtype="float64", **options)
    w = np.random.default_rng(6).standard_normal((len(scene.simulation.frame_times),
                                                  scene.robot.num_nodes, 3))

    def loss(q):
        return float(np.sum(w * to_numpy(sim.simulate(q))))

    X, residuals = sim.forward(p)
    g = to_numpy(sim.vjp(residuals, w))
    if len(scene.objects) > 1:   # the contact scene: the gradient must see the wall for real
        X = to_numpy(X)
        assert (scene.objects[1].sdf(X.reshape(-1, 3)) < 0).any()
    fd = np.zeros_like(p)
    for i in np.ndindex(p.shape):
        e = np.zeros_like(p)
        e[i] = h
        fd[i] = (loss(p + e) - loss(p - e)) / (2 * h)
    assert g.shape == p.shape
    assert np.abs(g - fd).max() <= 1e-2 * np.abs(fd).max()
    return g


@pytest.mark.parametrize("contact", [False, True])
@pytest.mark.parametrize("keyframes", [False, True])
def test_gradient_matches_central_differences(contact, keyframes):
    scene = beam_scene(steps=150, frames=2, contact=contact)
    p = np.array([[2.0, 0.2], [8.0, 0.6]]) if keyframes else np.array([6.0, 0.5])
    fd_check(scene, p, checkpoint_every=30)


@pytest.mark.parametrize("contact", [False, True])
def test_checkpointed_gradient_equals_one_segment_gradient(contact):
    scene = beam_scene(steps=100, frames=3, contact=contact)
    p = np.array([[1.0, 0.2], [8.0, 0.7]])
    w = np.random.default_rng(7).standard_normal((3, scene.robot.num_nodes, 3))
    grads = []
    for steps in (7, 100):   # segments of 7 steps (a partial one at the end), one tape
        sim = make(scene, checkpoint_every=steps)
        _, residuals = sim.forward(p)
        grads.append(to_numpy(sim.vjp(residuals, w)).astype(np.float64))
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-5, atol=1e-5 * np.abs(grads[1]).max())


def test_torch_autograd_through_forward_equals_vjp():
    scene = beam_scene(steps=60, frames=2)
    sim = make(scene, dtype="float64")
    p = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    X, residuals = sim.forward(p)
    assert X.requires_grad and X.dtype == torch.float64
    dp = sim.vjp(residuals, 2 * X.detach())
    (X ** 2).sum().backward()
    torch.testing.assert_close(p.grad, dp)
    # A detached input gives a detached output; the residuals still hold the graph.
    X2, residuals2 = sim.forward(p.detach())
    assert not X2.requires_grad
    torch.testing.assert_close(sim.vjp(residuals2, 2 * X2), dp)


def test_forwards_in_flight_have_independent_vjps():
    """Each forward's residuals hold its own autograd graph (and boundary states): VJPs in any
    order, and repeated, equal those of a fresh single forward, and neither X changes."""
    scene = beam_scene(steps=80, frames=3, contact=True)
    p1 = np.array([[1.0, 0.2], [6.0, 0.5]])
    p2 = np.array([[0.3, 1.5], [0.8, 4.0]])
    w = np.random.default_rng(9).standard_normal((3, scene.robot.num_nodes, 3)).astype(np.float32)
    sim = make(scene, checkpoint_every=15)
    X1, r1 = sim.forward(p1)
    X1_then = to_numpy(X1).copy()
    X2, r2 = sim.forward(p2)
    X2_then = to_numpy(X2).copy()
    g2 = to_numpy(sim.vjp(r2, w))
    g1 = to_numpy(sim.vjp(r1, w))
    g1_again = to_numpy(sim.vjp(r1, w))
    for p, X, X_then, grads in ((p1, X1, X1_then, (g1, g1_again)), (p2, X2, X2_then, (g2,))):
        single = make(scene, checkpoint_every=15)
        X_ref, r_ref = single.forward(p)
        g_ref = to_numpy(single.vjp(r_ref, w))
        assert np.array_equal(to_numpy(X), X_then)
        assert np.array_equal(X_then, to_numpy(X_ref))
        for g in grads:
            assert np.array_equal(g, g_ref)
    assert not np.allclose(g1, g2)    # the two evaluations really differ


# --- options, devices, inputs ----------------------------------------------------------------

@pytest.mark.parametrize("device", DEVICES)
def test_dtypes_and_devices(device):
    scene = beam_scene(steps=50, frames=1)
    X32 = make(scene, device=device).simulate(np.array([1.0, 0.0]))
    X64 = make(scene, device=device, dtype="float64").simulate(np.array([1.0, 0.0]))
    assert X32.dtype == torch.float32 and X64.dtype == torch.float64
    assert X32.device.type == device
    np.testing.assert_allclose(to_numpy(X32), to_numpy(X64), atol=1e-7)
    if device != "cpu":
        Xc = make(scene).simulate(np.array([1.0, 0.0]))
        np.testing.assert_allclose(to_numpy(X32), to_numpy(Xc), atol=1e-6)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(3), "shape"), (np.zeros((1, 2)), "shape"), (np.zeros((2, 3)), "shape"),
    (np.array([-0.1, 0.0]), ">= 0"), (np.array([np.inf, 0.0]), "finite"),
])
def test_rejects_bad_pull_ratios(bad, match):
    with pytest.raises(cg.InputError, match=match):
        make(beam_scene(steps=10, frames=1)).forward(bad)


def test_rejects_bad_dx_and_residuals():
    sim = make(beam_scene(steps=10, frames=1))
    with pytest.raises(cg.InputError, match="residuals must be what forward"):
        sim.vjp(None, np.zeros((1, 10, 3)))
    X, residuals = sim.forward(np.zeros(2))
    with pytest.raises(cg.InputError, match="shape"):
        sim.vjp(residuals, np.zeros((X.shape[0], X.shape[1], 2)))


def test_rejects_dt_past_stability_estimate():
    scene = beam_scene(dt=1e-3, steps=10, frames=1)
    with pytest.raises(cg.SceneError, match=f"{scene.stable_dt():.3g}"):
        make(scene)


@pytest.mark.parametrize("options, match", [
    ({"dtype": "float16"}, "dtype.*float16"), ({"dtype": torch.float64}, "dtype"),
    ({"checkpoint_every": 0}, "checkpoint_every"), ({"checkpoint_every": 2.5}, "checkpoint_every"),
    ({"max_speed": 0}, "max_speed"), ({"compile": "yes"}, "compile"),
    ({"nonsense": 1}, "unknown setting 'nonsense'"),
    ({"checkpoint_steps": 10}, "'checkpoint_steps' is now called 'checkpoint_every'"),
])
def test_rejects_bad_options(options, match):
    with pytest.raises(cg.InputError, match=match):
        make(beam_scene(steps=10, frames=1), **options)


def test_options_round_trip_through_options_dict():
    scene = beam_scene(steps=20, frames=1)
    sim = make(scene, dtype="float64", checkpoint_every=7, max_speed=20.0)
    again = type(sim)(scene, device="cpu", **options_dict(sim.options))
    assert again.options == sim.options
    assert (again.dtype, again.model.checkpoint_every) == (torch.float64, 7)
    default = make(scene)
    assert type(default)(scene, **options_dict(default.options)).options == default.options


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_an_input_error():
    with pytest.raises(cg.InputError, match="CUDA"):
        make(beam_scene(steps=10, frames=1), device="cuda")


def test_runaway_rollout_raises_simulation_error_naming_step_and_stable_dt():
    scene = beam_scene(steps=100, frames=1)
    sim = make(scene, max_speed=1e-3, checkpoint_every=25)
    with pytest.raises(cg.SimulationError, match=r"step 25 \(t = 0.00125 s\).*"
                                                 f"{scene.stable_dt():.3g} s"):
        sim.forward(np.array([5.0, 0.0]))


def warp_sim_damping(scene):
    import dataclasses

    return dataclasses.replace(scene, material=dataclasses.replace(scene.material,
                                                                   damping_model="warp.sim"))


def test_warp_sim_damping_accelerations_match_numpy_reference():
    """damping_model = "warp.sim": the elastic accelerations include Newton's volumetric damping
    exactly (float64), and differ from the default "relative"."""
    scene = warp_sim_damping(beam_scene())
    sim = make(scene, dtype="float64")
    rng = np.random.default_rng(4)
    X0 = scene.robot.nodes
    x = X0 + 2e-4 * rng.standard_normal(X0.shape)
    v = 0.05 * rng.standard_normal(X0.shape)
    p = np.zeros(2)
    free = ~scene.fixed_mask
    f = elastic_forces_ref(scene, x, v) + scene.cable_model.node_forces(x, v, p)  # via damping
    ref = f / scene.node_masses()[:, None] + scene.simulation.gravity
    got = model_accelerations(sim, x, v, p)
    np.testing.assert_allclose(got[free], ref[free], rtol=1e-6, atol=1e-8 * np.abs(ref).max())
    relative = model_accelerations(make(beam_scene(), dtype="float64"), x, v, p)
    assert np.abs(got - relative).max() > 1e-6 * np.abs(ref[free]).max()


def test_warp_sim_damping_gradient_matches_central_differences():
    scene = warp_sim_damping(beam_scene(steps=150, frames=2, damping=5.0))
    fd_check(scene, np.array([6.0, 0.5]), checkpoint_every=30)


# --- batches -----------------------------------------------------------------------------------

def batch_members(C: int, keyframes: int):
    """Three members differing in p: one pulling both cables, one slack (p = 0), one pulling
    mostly the other cable; keyframed ``(3, K, C)`` when `keyframes` > 1."""
    P = np.array([[2.0, 0.4], [0.0, 0.0], [0.3, 3.0]])[:, :C]
    if keyframes > 1:
        ramp = np.linspace(0.5, 1.5, keyframes)[:, None]
        P = P[:, None, :] * ramp
        P[2, 0] = 0.0      # member 2 starts slack, then pulls
    return P


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["plain", "contact", "transpose"])
@pytest.mark.parametrize("keyframes", [1, 3], ids=["constant", "keyframed"])
def test_batch_equals_members(case, keyframes, device):
    """forward_batch / vjp_batch of B = 3 different members (one slack) equal each member's
    forward / vjp over checkpointed segments, with contact and either cable force map; B = 1 is
    the member's own rollout, bit for bit on the CPU."""
    scene = beam_scene(steps=60, frames=3, contact=case == "contact",
                       mapping="transpose" if case == "transpose" else "pinv")
    sim = make(scene, device=device, checkpoint_every=25)
    assert type(sim).batched
    P = batch_members(2, keyframes)
    W = np.random.default_rng(10).standard_normal((3, 3, scene.robot.num_nodes, 3))
    X, residuals = sim.forward_batch(P)
    assert X.shape == (3, 3, scene.robot.num_nodes, 3) and X.device.type == device
    assert not X.requires_grad
    dP = sim.vjp_batch(residuals, W)
    assert isinstance(dP, torch.Tensor) and dP.shape == P.shape
    X, dP = to_numpy(X), to_numpy(dP)
    for b in range(3):
        Xb, rb = sim.forward(P[b])
        gb = to_numpy(sim.vjp(rb, W[b]))
        np.testing.assert_allclose(X[b], to_numpy(Xb), rtol=0, atol=1e-7)
        np.testing.assert_allclose(dP[b], gb, rtol=1e-5, atol=1e-5 * np.abs(gb).max())
    assert np.abs(X[0] - X[1]).max() > 1e-4       # the members really differ
    X1, r1 = sim.forward_batch(P[:1])
    Xm, rm = sim.forward(P[0])
    if device == "cpu":
        assert torch.equal(X1[0], Xm)
        assert torch.equal(sim.vjp_batch(r1, W[:1])[0], sim.vjp(rm, W[0]))
    else:  # CUDA's index_add_ sums by atomics, in no fixed order: equal to rounding only
        torch.testing.assert_close(X1[0], Xm, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(sim.vjp_batch(r1, W[:1])[0], sim.vjp(rm, W[0]),
                                   rtol=1e-5, atol=1e-7)


def test_batch_gradient_matches_central_differences():
    """The batch's VJP is the gradient of a sum of per-member losses (float64)."""
    scene = beam_scene(steps=100, frames=2, contact=True)
    sim = make(scene, dtype="float64", checkpoint_every=30)
    P = batch_members(2, 2)
    W = np.random.default_rng(11).standard_normal((3, 2, scene.robot.num_nodes, 3))
    _, residuals = sim.forward_batch(P)
    dP = to_numpy(sim.vjp_batch(residuals, W))
    h = 1e-4

    def loss(Q):
        return np.sum(W * to_numpy(sim.forward_batch(Q)[0]))

    for b, i in ((0, (1, 0)), (1, (0, 1)), (2, (1, 1))):
        e = np.zeros_like(P)
        e[(b, *i)] = h
        # Central differences; forward ones at a slack cable (p = 0 cannot go lower).
        fd = ((loss(P + e) - loss(P - e)) / (2 * h) if P[(b, *i)] > 0 else
              (loss(P + e) - loss(P)) / h)
        assert dP[(b, *i)] == pytest.approx(fd, rel=1e-2, abs=1e-2 * np.abs(dP).max())


def test_batch_warp_sim_damping_and_mass_damping_equal_members():
    scene = warp_sim_damping(beam_scene(steps=60, frames=2, damping=5.0, mass_damping=3.0))
    sim = make(scene, dtype="float64", checkpoint_every=20)
    P = batch_members(2, 1)
    W = np.random.default_rng(12).standard_normal((3, 2, scene.robot.num_nodes, 3))
    X, residuals = sim.forward_batch(P)
    dP = to_numpy(sim.vjp_batch(residuals, W))
    for b in range(3):
        Xb, rb = sim.forward(P[b])
        np.testing.assert_allclose(to_numpy(X[b]), to_numpy(Xb), rtol=0, atol=1e-14)
        np.testing.assert_allclose(dP[b], to_numpy(sim.vjp(rb, W[b])), rtol=1e-10)


def test_batches_in_flight_have_independent_vjps():
    """Two batched forwards, their VJPs in reverse order and repeated: each equals a fresh
    simulator's, and neither X changes."""
    scene = beam_scene(steps=60, frames=2, contact=True)
    PA, PB = batch_members(2, 1), batch_members(2, 3)[:2]
    rng = np.random.default_rng(13)
    WA = rng.standard_normal((3, 2, scene.robot.num_nodes, 3))
    WB = rng.standard_normal((2, 2, scene.robot.num_nodes, 3))
    sim = make(scene, checkpoint_every=15)
    XA, rA = sim.forward_batch(PA)
    XA_then = XA.clone()
    XB, rB = sim.forward_batch(PB)
    gB = sim.vjp_batch(rB, WB)
    gA = sim.vjp_batch(rA, WA)
    gA_again = sim.vjp_batch(rA, WA)
    for P, W, X, grads in ((PA, WA, XA, (gA, gA_again)), (PB, WB, XB, (gB,))):
        fresh = make(scene, checkpoint_every=15)
        X0, r0 = fresh.forward_batch(P)
        g0 = fresh.vjp_batch(r0, W)
        assert torch.equal(X, X0)
        for g in grads:
            assert torch.equal(g, g0)
    assert torch.equal(XA, XA_then)


def test_torch_autograd_through_forward_batch_equals_vjp_batch():
    scene = beam_scene(steps=40, frames=2)
    sim = make(scene, dtype="float64")
    P = torch.tensor(batch_members(2, 1), requires_grad=True)
    X, residuals = sim.forward_batch(P)
    assert X.requires_grad
    dP = sim.vjp_batch(residuals, 2 * X.detach())
    (X ** 2).sum().backward()
    torch.testing.assert_close(P.grad, dP)


@pytest.mark.parametrize("bad, match", [
    (np.array([1.0, 0.0]), r"batched pull ratios have shape \(2,\)"),
    (np.zeros((2, 3)), "batch member 0: pull ratios have shape"),
    (np.zeros((0, 2)), "B >= 1"),
    (np.array([[0.5, 0.0], [0.2, -0.1]]), r"batch member 1: pull ratios must be >= 0"),
    (np.array([[[0.5, 0.0], [0.5, 0.0]], [[0.5, np.nan], [0.2, 0.0]]]),
     "batch member 1: pull ratios must be finite"),
])
def test_rejects_bad_batches(bad, match):
    with pytest.raises(cg.InputError, match=match):
        make(beam_scene(steps=10, frames=1)).forward_batch(bad)


def test_rejects_bad_batch_dx_and_residuals():
    sim = make(beam_scene(steps=10, frames=1))
    X, residuals = sim.forward_batch(np.zeros((2, 2)))
    with pytest.raises(cg.InputError, match="residuals must be what forward_batch"):
        sim.vjp_batch(sim.forward(np.zeros(2))[1], np.zeros(X.shape))
    with pytest.raises(cg.InputError, match=r"dX has shape \(1, 1, \d+, 3\); expected \(2, "):
        sim.vjp_batch(residuals, np.zeros((1, *X.shape[1:])))


def test_unstable_batch_member_is_named():
    """The guard checks each member: only member 1 (pulling) moves faster than max_speed, and
    the error names it, the step and the stable time step."""
    scene = beam_scene(steps=100, frames=1, gravity=(0.0, 0.0, 0.0))
    sim = make(scene, max_speed=1e-3, checkpoint_every=25)
    sim.forward_batch(np.zeros((2, 2)))    # at rest: no member trips the guard
    with pytest.raises(cg.SimulationError, match=r"^batch member 1: the rollout became unstable "
                                                 r"by step 25 .*" f"{scene.stable_dt():.3g} s"):
        sim.forward_batch(np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(cg.SimulationError, match=r"^batch members 0, 2 \(of 3\); member 0: "):
        sim.forward_batch(np.array([[5.0, 0.0], [0.0, 0.0], [0.0, 5.0]]))


def test_guard_limits_each_node_speed():
    """max_speed bounds the fastest node's speed (not a norm over all nodes): a limit just above
    the fastest node's speed passes, one just below trips."""
    scene = beam_scene(steps=40, frames=1)
    sim = make(scene, checkpoint_every=40, dtype="float64")
    m = sim.model
    with torch.no_grad():
        u, v = m.zeros_state()
        u, v, _ = m.run_segment(u, v, torch.tensor([3.0, 0.0], dtype=m.dtype), 0, 40)
    fastest = float(torch.linalg.vector_norm(v, dim=0).max())
    make(scene, checkpoint_every=40, max_speed=1.001 * fastest).forward(np.array([3.0, 0.0]))
    with pytest.raises(cg.SimulationError, match=f"a node moves at {fastest:.3g} m/s"):
        make(scene, checkpoint_every=40, max_speed=0.999 * fastest).forward(np.array([3.0, 0.0]))


def test_unrolled_element_forces_equal_grouped():
    """The element computation written one component at a time (what compile and CPU batches
    use) gives the grouped form's numbers bit for bit, for one rollout and a batch."""
    scene = warp_sim_damping(beam_scene())
    m = make(scene).model
    rng = np.random.default_rng(14)
    for shape, consts in (((3, m.N), m._consts[0]), ((3, m.N, 4), m._consts[1])):
        u = torch.as_tensor(1e-3 * rng.standard_normal(shape), dtype=m.dtype)
        v = torch.as_tensor(0.1 * rng.standard_normal(shape), dtype=m.dtype)
        args = (u, v, m.idx, consts["B"], consts["BV"], consts["invm"], *m.material_constants)
        assert torch.equal(impl.element_accelerations_unrolled(*args),
                           impl.element_accelerations(*args))


def test_grouped_batch_rollout_equals_members():
    """The grouped element computation with a member axis (what eager CUDA batches run) gives
    each member's rollout bit for bit, on the CPU too."""
    scene = beam_scene(steps=40, frames=2, contact=True)
    sim = make(scene, checkpoint_every=15)
    m = sim.model
    m.step = m.step_eager          # the grouped form for batches as well (CUDA's choice)
    P = batch_members(2, 2)
    X = sim.forward_batch(P)[0]
    for b in range(3):
        assert torch.equal(X[b], sim.forward(P[b])[0])


@pytest.mark.slow
def test_compiled_batch_equals_eager_members():
    """compile = True (the whole step through torch.compile, and its adjoint) for a batch with
    contact and keyframes: equal to the eager members to rounding. Slow: four graphs to
    compile (batch and single, forward and backward)."""
    scene = beam_scene(steps=30, frames=2, contact=True)
    P = batch_members(2, 2)
    W = np.random.default_rng(15).standard_normal((3, 2, scene.robot.num_nodes, 3))
    compiled, eager = make(scene, compile=True), make(scene)
    X, residuals = compiled.forward_batch(P)
    dP = to_numpy(compiled.vjp_batch(residuals, W))
    for b in range(3):
        Xb, rb = eager.forward(P[b])
        gb = to_numpy(eager.vjp(rb, W[b]))
        np.testing.assert_allclose(to_numpy(X[b]), to_numpy(Xb), rtol=0, atol=1e-6)
        np.testing.assert_allclose(dP[b], gb, rtol=1e-4, atol=1e-4 * np.abs(gb).max())
    X1, r1 = compiled.forward_batch(P[:1])
    np.testing.assert_allclose(to_numpy(X1[0]), to_numpy(X[0]), rtol=0, atol=1e-6)
