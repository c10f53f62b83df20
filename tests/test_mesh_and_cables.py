"""Scene model: mesh orientation and boundary, material, fixed region, cable embedding."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.scene.cables import build_cable_model
from cablegrad.scene.generators import box_tet_mesh
from cablegrad.scene.mesh import signed_volumes

UNIT_TET = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float), np.array([[0, 1, 2, 3]]))


def test_inverted_tetrahedra_are_reordered_with_a_note():
    nodes, tets = UNIT_TET
    mesh = cg.TetMesh.from_arrays(nodes, tets[:, [1, 0, 2, 3]])
    assert mesh.rest_volumes[0] == pytest.approx(1 / 6)
    assert "inverted" in mesh.notes[0]


def test_degenerate_tetrahedron_is_an_error_with_index_and_volume():
    nodes, _ = UNIT_TET
    nodes = np.vstack([nodes, [0.5, 0.5, 0.0]])
    with pytest.raises(cg.SceneError, match=r"tetrahedron 1 is degenerate \(volume 0"):
        cg.TetMesh.from_arrays(nodes, [[0, 1, 2, 3], [0, 1, 2, 4]], source="robot.msh")


def test_node_index_out_of_range():
    nodes, _ = UNIT_TET
    with pytest.raises(cg.SceneError, match="indexes node"):
        cg.TetMesh.from_arrays(nodes, [[0, 1, 2, 7]])


def test_box_mesh_volume_boundary_and_outward_normals():
    mesh = box_tet_mesh([0, 0, 0], [0.02, 0.03, 0.01], (2, 3, 1))
    assert mesh.num_tets == 6 * 6
    assert np.all(signed_volumes(mesh.nodes, mesh.tets) > 0)
    assert mesh.rest_volumes.sum() == pytest.approx(0.02 * 0.03 * 0.01)
    surf = mesh.surface()
    assert surf.is_watertight
    assert surf.volume == pytest.approx(0.02 * 0.03 * 0.01)  # positive: normals point out
    # Every face's normal points away from the box centre.
    x = mesh.nodes[mesh.boundary_faces]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    assert np.all(np.einsum("ij,ij->i", n, x.mean(1) - [0.01, 0.015, 0.005]) > 0)
    # 2 triangles per boundary cube face: 2 (2*3 + 2*1 + 3*1) = 22 squares.
    assert len(mesh.boundary_faces) == 2 * 22
    assert np.array_equal(mesh.surface_nodes[mesh.surface_triangles], mesh.boundary_faces)


def test_material_lame_parameters_and_validation():
    m = cg.Material(youngs_modulus=149e3, poisson_ratio=0.4)
    assert m.mu == pytest.approx(149e3 / 2.8)
    assert m.lam == pytest.approx(149e3 * 0.4 / (1.4 * 0.2))
    with pytest.raises(cg.SceneError, match="poisson_ratio"):
        cg.Material(poisson_ratio=0.5)
    with pytest.raises(cg.SceneError, match="youngs_modulus"):
        cg.Material(youngs_modulus=-1)


def test_fixed_region_box_and_nodes():
    mesh = box_tet_mesh([0, -0.1, 0], [0.01, 0, 0.01], (1, 10, 1))
    box = cg.FixedRegion(box_min=np.array([-1, -0.01, -1]), box_max=np.array([1, 1, 1]))
    assert box.mask(mesh).sum() == 8  # the top two layers of four nodes
    assert cg.FixedRegion(nodes=np.array([0, 5])).mask(mesh).sum() == 2
    with pytest.raises(cg.SceneError, match="fixed nodes"):
        cg.FixedRegion(nodes=np.array([10_000])).mask(mesh)


def _beam():
    return box_tet_mesh([-0.01, -0.1, -0.01], [0.01, 0, 0.01], (2, 10, 2))


def test_barycentric_W_reproduces_via_points_and_rows_sum_to_one():
    mesh = _beam()
    pts = np.array([[0.003, -0.012, 0.0011], [0.004, -0.05, -0.002], [0.002, -0.09, 0.0031]])
    model = build_cable_model(mesh, [cg.Cable("c", pts)])
    W = model.W()
    assert np.allclose(W.sum(1), 1.0)
    assert np.allclose(W @ mesh.nodes, pts, atol=1e-12)
    # W displaced with the mesh: an affine map of the nodes moves the via points alike.
    A = np.array([[1.1, 0.1, 0], [0, 0.9, 0.2], [0.05, 0, 1.0]])
    assert np.allclose(W @ (mesh.nodes @ A.T), pts @ A.T, atol=1e-12)


@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
def test_force_map(mapping):
    mesh = _beam()
    pts = np.array([[0.003, -0.012, 0.0011], [0.004, -0.05, -0.002], [0.002, -0.09, 0.0031]])
    model = build_cable_model(mesh, [cg.Cable("c", pts)], mapping)
    W, M = model.W().toarray(), model.force_map().toarray()
    f = np.random.default_rng(1).standard_normal((3, 3))
    F = M @ f
    if mapping == "pinv":
        assert np.allclose(W @ F, f)                           # W F = f exactly
        assert np.allclose(M, np.linalg.pinv(W), atol=1e-10)   # and the minimum-norm solution
    else:
        assert np.allclose(F.sum(0), f.sum(0))                  # conserves total force
        assert np.allclose(M, W.T)


def test_no_pull_no_force_and_equal_opposite_intervals():
    mesh = _beam()
    pts = np.array([[0.003, -0.012, 0.0011], [0.004, -0.05, -0.002], [0.002, -0.09, 0.0031]])
    model = build_cable_model(mesh, [cg.Cable("c", pts, stiffness=100.0, damping=0.0)])
    x, v = mesh.nodes, np.zeros_like(mesh.nodes)
    assert np.array_equal(model.via_forces(x, v, np.zeros(1)), np.zeros((3, 3)))
    f = model.via_forces(x, v, np.array([0.5]))
    assert np.allclose(f.sum(0), 0)  # internal springs: equal and opposite
    assert np.allclose(f[0], 0.5 * 100 * (pts[1] - pts[0]))
    assert np.allclose(f[2], -0.5 * 100 * (pts[2] - pts[1]))


def test_via_point_outside_the_mesh_names_cable_point_and_distance():
    mesh = _beam()
    pts = np.array([[0.003, -0.012, 0.001], [0.02, -0.05, 0.0]])
    with pytest.raises(cg.SceneError, match=r"cable 'left': via point 1 .* outside every "
                                            r"tetrahedron .*10 mm from its surface"):
        build_cable_model(mesh, [cg.Cable("left", pts)])


def test_cable_needs_two_via_points():
    with pytest.raises(cg.SceneError, match="at least two"):
        cg.Cable("c", np.array([[0.0, -0.05, 0.0]]))


def test_coincident_via_points_make_W_rank_deficient():
    mesh = _beam()
    pts = np.array([[0.003, -0.012, 0.0011], [0.003, -0.012, 0.0011], [0.002, -0.09, 0.003]])
    with pytest.raises(cg.SceneError, match="via points 0 and 1 coincide.*transpose"):
        build_cable_model(mesh, [cg.Cable("c", pts)])
    build_cable_model(mesh, [cg.Cable("c", pts)], "transpose")  # the transpose is defined


def test_bad_cable_parameters():
    pts = np.array([[0.0, -0.01, 0.0], [0.0, -0.05, 0.0]])
    with pytest.raises(cg.SceneError, match="stiffness"):
        cg.Cable("c", pts, stiffness=0)
    with pytest.raises(cg.SceneError, match="damping"):
        cg.Cable("c", pts, damping=-1)


def test_scene_masses_and_stable_dt():
    from cablegrad.testing import beam_scene

    scene = beam_scene()
    assert scene.node_masses().sum() == pytest.approx(1080 * 0.02 * 0.08 * 0.02)
    # Both estimates scale with element size: halve the cells, halve the stable dt (exactly
    # for the element-height bound, nearly for the eigenvalue, which sees the boundary too).
    fine = beam_scene(cells=(4, 16, 4), size=(0.02, 0.08, 0.02))
    assert fine.stable_dt_bound() == pytest.approx(scene.stable_dt_bound() / 2)
    assert fine.stable_dt() == pytest.approx(scene.stable_dt() / 2, rel=0.1)


def test_eigenvalue_estimate_matches_a_dense_eigensolve():
    # lambda_max(M^-1 K) of the free nodes by Lanczos equals numpy's dense answer, and
    # dt = (sqrt(lambda_C^2 + 4 lambda_K) - lambda_C) / lambda_K.
    from cablegrad.scene.stability import laplacian, linear_stiffness
    from cablegrad.testing import beam_scene

    scene = beam_scene(cells=(1, 3, 1), size=(0.01, 0.03, 0.01))
    mat, mesh = scene.material, scene.robot
    free = ~scene.fixed_mask
    m = scene.node_masses()
    K = linear_stiffness(mesh.nodes, mesh.tets, 0.75 * mat.mu, mat.lam - 0.625 * mat.mu)
    f3 = np.repeat(free, 3)
    Kf = K.toarray()[np.ix_(f3, f3)] / np.sqrt(np.outer(np.repeat(m, 3)[f3],
                                                         np.repeat(m, 3)[f3]))
    L = laplacian(mesh.nodes, mesh.tets).toarray()[np.ix_(free, free)] / np.sqrt(
        np.outer(m[free], m[free]))
    lam_K, lam_C = np.linalg.eigvalsh(Kf).max(), mat.damping * np.linalg.eigvalsh(L).max()
    est = scene.stable_dt_estimates()
    assert est["method"] == "eigenvalue"
    # The elastic model at rest alone, and with the cables' terms added (issue 28).
    assert est["elastic"] == pytest.approx((np.sqrt(lam_C**2 + 4 * lam_K) - lam_C) / lam_K,
                                           rel=1e-4)
    load = est["load"]
    assert est["lambda_K"] == pytest.approx(lam_K + load["cables_K"], rel=1e-4)
    assert est["lambda_C"] == pytest.approx(lam_C + load["cables_C"], rel=1e-4)
    lk, lc = est["lambda_K"], est["lambda_C"]
    assert est["dt"] == pytest.approx((np.sqrt(lc**2 + 4 * lk) - lc) / lk, rel=1e-4)


def test_stiffness_is_the_neo_hookean_linearised_at_rest():
    # K u equals minus the change of the rest-stable Neo-Hookean forces (docs/physics.md) under
    # a small displacement u, by central differences.
    from cablegrad.scene.generators import box_tet_mesh
    from cablegrad.scene.stability import linear_stiffness

    mesh = box_tet_mesh([0, 0, 0], [0.02, 0.03, 0.01], (2, 3, 1))
    mat = cg.Material()
    mu, lam = mat.mu, mat.lam
    X0, T = mesh.nodes, mesh.tets
    Dm_inv = np.linalg.inv(np.transpose(X0[T][:, 1:] - X0[T][:, :1], (0, 2, 1)))
    V = mesh.rest_volumes

    def forces(x):
        F = np.transpose(x[T][:, 1:] - x[T][:, :1], (0, 2, 1)) @ Dm_inv
        f = np.zeros_like(x)
        alpha = 1 + mu / lam - mu / (4 * lam)
        for e, Fe in enumerate(F):
            IC, J = np.trace(Fe.T @ Fe), np.linalg.det(Fe)
            cof = np.stack([np.cross(Fe[:, 1], Fe[:, 2]), np.cross(Fe[:, 2], Fe[:, 0]),
                            np.cross(Fe[:, 0], Fe[:, 1])], 1)
            H = -V[e] * (mu * (1 - 1 / (IC + 1)) * Fe + lam * (J - alpha) * cof) @ Dm_inv[e].T
            f[T[e, 1:]] += H.T
            f[T[e, 0]] -= H.sum(1)
        return f

    u = np.random.default_rng(0).normal(size=X0.shape) * 1e-7
    K = linear_stiffness(X0, T, 0.75 * mu, lam - 0.625 * mu)
    Ku = K @ u.ravel()
    assert np.allclose(-(forces(X0 + u) - forces(X0 - u)).ravel() / 2, Ku,
                       atol=1e-8 * np.abs(Ku).max())


def test_scene_without_fixed_nodes_is_an_error():
    from cablegrad.testing import beam_scene

    scene = beam_scene()
    with pytest.raises(cg.SceneError, match="fixed region holds no node"):
        cg.Scene(robot=scene.robot, fixed=cg.FixedRegion(nodes=np.zeros(0, int)),
                 cables=scene.cables)


# ------------------------------------------ issue 28, item 7: the stable time step under load


def _dense_system(scene, p_bound, contact_stiffness=0.0):
    """``M^-1 (K + K_cables + K_contact)`` over the free degrees of freedom, dense."""
    import scipy.sparse as sp

    from cablegrad.scene.stability import linear_stiffness

    mat, mesh, m = scene.material, scene.robot, scene.cable_model
    masses = scene.node_masses()
    free = np.flatnonzero(~scene.fixed_mask & (masses > 0))
    K = linear_stiffness(mesh.nodes, mesh.tets, 0.75 * mat.mu, mat.lam - 0.625 * mat.mu)
    rows = np.repeat(np.arange(len(m.interval_a)), 2)
    D = sp.csr_matrix((np.tile([1.0, -1.0], len(m.interval_a)),
                       (rows, np.stack([m.interval_b, m.interval_a], 1).ravel())),
                      shape=(len(m.interval_a), m.num_vias))
    k = np.asarray(p_bound)[m.interval_cable] * m.stiffness[m.interval_cable]
    Kc = sp.kron(m.force_map() @ (D.T @ sp.diags(k) @ D) @ m.W(), sp.eye(3))
    touch = np.zeros(mesh.num_nodes)
    touch[mesh.surface_nodes] = contact_stiffness
    dof = (3 * free[:, None] + np.arange(3)).ravel()
    A = (K + Kc + sp.diags(np.repeat(touch, 3))).tocsr()[dof][:, dof].toarray()
    return A / np.repeat(masses, 3)[dof][:, None]


@pytest.mark.parametrize("mapping", ["pinv", "transpose"])
@pytest.mark.parametrize("upper", [None, 0.4, 3.0])
def test_the_estimate_bounds_the_eigenvalues_with_the_cables_at_their_bound(mapping, upper):
    import dataclasses

    from cablegrad.testing import beam_scene

    scene = beam_scene(cells=(1, 3, 1), size=(0.01, 0.03, 0.01))
    scene = dataclasses.replace(
        scene, simulation=dataclasses.replace(scene.simulation, cable_mapping=mapping),
        optimizer=dataclasses.replace(scene.optimizer, upper=upper))
    # Stiff cables, so that their term matters: 50 times the shipped 100 N/m.
    scene = dataclasses.replace(scene, cables=[dataclasses.replace(c, stiffness=5e3)
                                               for c in scene.cables])
    est = scene.stable_dt_estimates()
    bound = scene.pull_ratio_bound()
    assert bound.tolist() == [1.0 if upper is None else upper] * len(scene.cables)
    true = np.abs(np.linalg.eigvals(_dense_system(scene, bound))).max()
    elastic = np.abs(np.linalg.eigvals(_dense_system(scene, 0 * bound))).max()
    assert true > 1.05 * elastic                       # the cables matter here
    assert true <= est["lambda_K"] * (1 + 1e-6)        # and the estimate covers them
    if mapping == "transpose":                         # symmetric: the bound is nearly tight
        assert est["lambda_K"] <= 1.3 * true


def test_contact_stiffness_on_every_surface_node_is_in_the_estimate():
    import dataclasses

    from cablegrad.testing import beam_scene

    scene = beam_scene(cells=(1, 3, 1), size=(0.01, 0.03, 0.01), contact=True)
    k = max(o.contact.stiffness for o in scene.objects if o.contact.enabled)
    est = scene.stable_dt_estimates()
    dense = np.abs(np.linalg.eigvals(_dense_system(scene, scene.pull_ratio_bound() * 0, k))).max()
    assert est["lambda_K"] - est["load"]["cables_K"] == pytest.approx(dense, rel=1e-4)
    no_contact = dataclasses.replace(scene, objects=[
        dataclasses.replace(o, contact=dataclasses.replace(o.contact, enabled=False))
        for o in scene.objects])
    assert no_contact.stable_dt() > est["dt"]


def _stiff_cable_scene():
    """The gradcheck beam with one cable of 64 via points 1 mm apart along its axis, each
    interval 30 kN/m at p = 1 (the bound): springs as stiff as the elastic model's stiffest
    mode, with little tension (30 N at rest), so the robot is hardly deformed."""
    import tomllib

    data = tomllib.loads(cg.load_scene("gradcheck").source_text)
    data["cables"] = [{"name": "stiff", "stiffness": 3e4, "damping": 0.0, "via_points": [
        [0.0005, float(y), 0.0002] for y in np.arange(-0.012, -0.076, -0.001)]}]
    data["simulation"] = {"dt": 1e-5, "duration": 0.02, "frames": 1,
                          "cable_mapping": "transpose", "enforce_stable_dt": False}
    data["optimizer"] = {"upper": 1.0}
    return cg.parse_scene(data)


def _rollout(scene, dt, p):
    import dataclasses

    steps = int(round(scene.simulation.duration / dt))
    sim = dataclasses.replace(scene.simulation, dt=scene.simulation.duration / steps,
                              frame_times=np.array([scene.simulation.duration]))
    return np.asarray(cg.simulator("torch", dataclasses.replace(scene, simulation=sim),
                                   dtype="float64").simulate(np.array([p])))


@pytest.mark.parametrize("factor", [0.9, 0.97])
def test_a_rollout_near_the_loaded_estimate_with_the_cables_at_their_bound_runs(factor):
    pytest.importorskip("torch")
    scene = _stiff_cable_scene()
    est = scene.stable_dt_estimates()
    X = _rollout(scene, factor * est["dt"], 1.0)
    assert np.isfinite(X).all() and np.abs(X[-1] - scene.robot.nodes).max() < 0.02


def test_the_elastic_estimate_alone_lets_that_rollout_diverge():
    # What today's estimate (the elastic model at rest) allowed: 0.9 times it blows up.
    pytest.importorskip("torch")
    scene = _stiff_cable_scene()
    est = scene.stable_dt_estimates()
    assert est["dt"] < 0.9 * est["elastic"]
    with pytest.raises(cg.SimulationError, match="the rollout became unstable"):
        _rollout(scene, 0.9 * est["elastic"], 1.0)


def test_a_time_step_close_to_the_loaded_estimate_is_warned_about():
    import dataclasses

    scene = _stiff_cable_scene()
    dt = 0.9 * scene.stable_dt_estimates()["dt"]
    near = dataclasses.replace(scene, simulation=dataclasses.replace(
        scene.simulation, dt=dt, duration=100 * dt, frame_times=np.array([100 * dt])))
    found = [w for w in near.model_warnings() if "of the largest stable time step estimated "
                                                  "under load" in w]
    assert len(found) == 1 and "is 90% of" in found[0] and "use dt <= " in found[0]
    far = dataclasses.replace(near, simulation=dataclasses.replace(
        near.simulation, dt=dt / 2, duration=100 * dt, frame_times=np.array([100 * dt])))
    assert not [w for w in far.model_warnings() if "under load" in w]


@pytest.mark.slow
@pytest.mark.parametrize("factor, diverges", [(0.75, False), (0.8, True)])
def test_the_reach_trunk_at_full_pull_needs_the_warned_margin(factor, diverges):
    """The measurement behind stability.LOAD_WARNING (docs/scene-format.md): the shipped Reach
    trunk (2,716 nodes), every cable at p = 1, on the warp simulator, runs 0.5 s at 0.75 times
    the elastic estimate and diverges at 0.8 times it (the loaded estimate is 0.976 times it)."""
    import dataclasses

    pytest.importorskip("warp")
    scene = cg.load_scene("reach")
    elastic = scene.stable_dt_estimates()["elastic"]
    dur = 0.5   # of the scene's 2 s: the diverging rollout blows up by 0.22 s
    steps = int(round(dur / (factor * elastic)))
    sim = dataclasses.replace(scene.simulation, dt=dur / steps, frame_times=np.array([dur]),
                              enforce_stable_dt=False)
    simulator = cg.simulator("warp", dataclasses.replace(scene, simulation=sim))
    p = np.ones(len(scene.cables))
    if diverges:
        with pytest.raises(cg.SimulationError, match="the rollout became unstable"):
            simulator.simulate(p)
    else:
        assert np.isfinite(np.asarray(simulator.simulate(p))).all()
