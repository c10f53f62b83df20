"""Cable tension and stroke (cablegrad.scene.cable_readout), the limit penalty, its reporting in
the run folder and ``cablegrad export`` (issue 20)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cablegrad.chain.pipeline import Pipeline
from cablegrad.plugin.registry import framework_available, registered
from cablegrad.plugin.registry import simulator as make_simulator
from cablegrad.scene.cable_readout import (
    LIMIT_TOLERANCE,
    cable_readout,
    check_limits,
    limit_penalty,
    pull_ratio_weights,
)
from cablegrad.scene.cables import Cable
from cablegrad.testing import beam_scene


def installed(name: str) -> bool:
    cls = registered("simulators").get(name)
    return cls is not None and framework_available(getattr(cls, "framework", "numpy"))


needs_torch = pytest.mark.skipif(not installed("torch"), reason="needs the 'torch' simulator")


def with_cables(scene, cables):
    return dataclasses.replace(scene, cables=list(cables))


def limited(scene, **limits):
    """`scene` with every cable given the limits (max_tension, max_stroke, limit_weight)."""
    return with_cables(scene, [dataclasses.replace(c, **limits) for c in scene.cables])


def test_readout_follows_the_model_from_W():
    """Tension p(t) k |h_1 - h_0| and stroke L(0) - L(t), computed here from the sparse W of the
    cable model (another code path than the readout's), with keyframed p."""
    scene = beam_scene(steps=40, frames=3)
    rng = np.random.default_rng(0)
    X = scene.robot.nodes[None] + 1e-3 * rng.standard_normal((3, scene.robot.num_nodes, 3))
    p = np.array([[0.0, 1.0], [2.0, 0.5]])
    times = scene.simulation.frame_times
    r = cable_readout(scene, X, times, p)
    cm = scene.cable_model
    W = cm.W()
    for c in range(2):
        lo, hi = cm.via_offsets[c], cm.via_offsets[c + 1]
        rest = W @ scene.robot.nodes
        L0 = np.linalg.norm(np.diff(rest[lo:hi], axis=0), axis=1).sum()
        for t in range(3):
            h = W @ X[t]
            pc = np.interp(times[t], [0, scene.simulation.duration], p[:, c])
            expected = pc * cm.stiffness[c] * np.linalg.norm(h[lo + 1] - h[lo])
            L = np.linalg.norm(np.diff(h[lo:hi], axis=0), axis=1).sum()
            assert r.tension[t, c] == pytest.approx(expected, rel=1e-12)
            assert r.stroke[t, c] == pytest.approx(L0 - L, abs=1e-15)
            assert r.length[t, c] == pytest.approx(L, rel=1e-12)
    rest_r = cable_readout(scene, scene.robot.nodes[None], [0.0], p)
    assert np.all(rest_r.stroke == 0)
    peaks = r.peaks()
    assert peaks["cable0"]["tension"] == pytest.approx(r.tension[:, 0].max())


def test_pull_ratio_weights_match_the_simulator_interpolation():
    w = pull_ratio_weights([0.0, 0.25, 0.5, 1.0, 1.5], 1.0, 3)
    np.testing.assert_allclose(w, [[1, 0, 0], [0.5, 0.5, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]])
    assert np.all(pull_ratio_weights([0.3], 1.0, 1) == 1)


@needs_torch
def test_equilibrium_tension_of_a_pulled_straight_beam():
    """A straight beam (no gravity, mass damping to rest) compressed by one axial cable of one
    interval: at equilibrium (positions still), the tension is p k times the interval length sum
    (here one interval, the cable's length L), the stroke L0 - L, so T = p k (L0 - stroke); and
    L matches the bar's axial shortening T L0 / (E A), i.e. T = p k L0 / (1 + p k L0 / (E A)),
    within 10 % (local deformation at the via points and Poisson's ratio are what the bar
    formula leaves out)."""
    scene = beam_scene(cables=1, steps=4000, frames=4, gravity=(0.0, 0.0, 0.0),
                       mass_damping=100.0)
    L0 = 0.06
    axial = Cable("axial", np.array([[0.0, -0.01, 1e-4], [0.0, -0.01 - L0, 1e-4]]), 100.0, 0.01)
    scene = with_cables(scene, [axial])
    sim = make_simulator("torch", scene, dtype="float64")
    E, A = scene.material.youngs_modulus, 0.02 * 0.02
    for p in (0.5, 1.0):
        X = np.asarray(sim.simulate(np.array([p])))
        np.testing.assert_allclose(X[-1], X[-2], atol=1e-5)   # at rest (to 10 um)
        r = cable_readout(scene, X, scene.simulation.frame_times, np.array([p]))
        k = 100.0
        assert r.tension[-1, 0] == pytest.approx(p * k * r.length[-1, 0], rel=1e-12)
        assert r.tension[-1, 0] == pytest.approx(p * k * (L0 - r.stroke[-1, 0]), rel=1e-9)
        assert 0 < r.stroke[-1, 0] < L0
        bar = p * k * L0 / (1 + p * k * L0 / (E * A))
        assert r.tension[-1, 0] == pytest.approx(bar, rel=0.10)


@pytest.mark.skipif(not (installed("warp") and installed("torch")),
                    reason="needs both the 'warp' and the 'torch' simulators")
def test_warp_and_torch_readouts_agree():
    scene = beam_scene(steps=1000, frames=5)
    p = np.array([[0.0, 0.0], [3.0, 0.5], [1.5, 1.0]])
    readouts = []
    for name in ("warp", "torch"):
        X = np.asarray(make_simulator(name, scene).simulate(p), dtype=np.float64)
        readouts.append(cable_readout(scene, X, scene.simulation.frame_times, p))
    a, b = readouts
    assert np.abs(a.tension).max() > 0.1
    np.testing.assert_allclose(a.tension, b.tension, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a.stroke, b.stroke, atol=1e-6)


def test_penalty_gradient_matches_finite_differences():
    """dX and the direct dp of the penalty (tension and stroke limits both active) against
    central differences, keyframed p."""
    scene = beam_scene(steps=40, frames=3)
    scene = limited(scene, max_tension=0.5, max_stroke=2e-4, limit_weight=3.0)
    rng = np.random.default_rng(1)
    X = scene.robot.nodes[None] + 5e-4 * rng.standard_normal((3, scene.robot.num_nodes, 3))
    times = scene.simulation.frame_times
    p = np.array([[0.5, 1.0], [2.0, 1.5]])
    value, dX, dp = limit_penalty(scene, X, times, p)
    assert value > 0
    eps = 1e-7
    nodes = np.unique(scene.cable_model.via_nodes)[:12]
    for t in range(3):
        for n in nodes:
            for d in range(3):
                Xp, Xm = X.copy(), X.copy()
                Xp[t, n, d] += eps
                Xm[t, n, d] -= eps
                fd = (limit_penalty(scene, Xp, times, p)[0]
                      - limit_penalty(scene, Xm, times, p)[0]) / (2 * eps)
                assert dX[t, n, d] == pytest.approx(fd, rel=1e-5, abs=1e-6)
    for idx in np.ndindex(p.shape):
        pp, pm = p.copy(), p.copy()
        pp[idx] += eps
        pm[idx] -= eps
        fd = (limit_penalty(scene, X, times, pp)[0]
              - limit_penalty(scene, X, times, pm)[0]) / (2 * eps)
        assert dp[idx] == pytest.approx(fd, rel=1e-5, abs=1e-8)
    # No limits: no penalty.
    free_value, free_dX, _ = limit_penalty(beam_scene(steps=40, frames=3), X, times, p)
    assert free_value == 0 and not free_dX.any()


@needs_torch
def test_pipeline_penalty_gradient_through_the_simulator():
    """The pipeline with limits: loss = objective + penalty; the difference of gradients with
    and without limits is d penalty(X(p), p) / dp, checked against central differences of the
    penalty through the simulator (float64)."""
    free = beam_scene(steps=200, frames=2)
    scene = limited(free, max_tension=0.3, limit_weight=2.0)
    opts = {"dtype": "float64"}
    pipe = Pipeline(scene, simulator="torch", renderer="torch", simulator_options=opts)
    free_pipe = Pipeline(free, simulator="torch", renderer="torch", simulator_options=opts)
    assert not pipe.fused
    p = np.array([1.5, 0.8])
    ev, ev_free = pipe.evaluate(p), free_pipe.evaluate(p)
    assert ev.penalty > 0
    assert ev.loss == pytest.approx(ev_free.loss + ev.penalty, rel=1e-9)
    sim = pipe.simulator
    # The pipeline's limit times: the rest state, the frames and every 10 ms (this beam's
    # 0.01 s rollout adds none beyond its frames).
    times = np.concatenate([[0.0], pipe.limit_times])
    assert len(pipe.limit_times) >= len(scene.simulation.frame_times)
    rest = scene.robot.nodes[None]

    def penalty(q):
        X = np.concatenate([rest, np.asarray(sim.simulate(q), dtype=np.float64)])
        return limit_penalty(scene, X, times, q)[0]

    eps = 1e-5
    for c in range(2):
        e = np.zeros(2)
        e[c] = eps
        fd = (penalty(p + e) - penalty(p - e)) / (2 * eps)
        assert ev.grad[c] - ev_free.grad[c] == pytest.approx(fd, rel=1e-4, abs=1e-9)
    with pytest.raises(Exception, match="fused"):
        Pipeline(scene, simulator="torch", renderer="torch", fused=True)


@needs_torch
def test_binding_limit_changes_the_result_and_is_respected(tmp_path):
    """Adam on the beam: unlimited, then with max_tension at half the unlimited peak; the
    limited result differs and its peak tension at the frames is within the tolerance."""
    from cablegrad.run.optimize import optimize

    scene = beam_scene(steps=200, frames=2)
    kw = dict(iterations=12, lr=0.3, method="adam", progress=False, artifacts=False)
    free = optimize(Pipeline(scene, simulator="torch", renderer="torch"),
                    out=tmp_path / "free", **kw)
    peak = max(v["tension"] for v in free.summary["cable_readout"]["peaks"].values())
    assert peak > 0.1
    capped = limited(scene, max_tension=0.5 * peak, limit_weight=1.0)
    run = optimize(Pipeline(capped, simulator="torch", renderer="torch"),
                   out=tmp_path / "capped", **kw)
    report = run.summary["cable_readout"]
    assert not np.allclose(run.p, free.p, atol=1e-3)
    for entry in report["limits"].values():
        assert entry["peak_tension"] <= 0.5 * peak * (1 + LIMIT_TOLERANCE)
        assert entry["respected"]
    assert report["respected"]
    assert run.summary["final"]["penalty"] >= 0
    # The unlimited result breaks the cap: the check can fail.
    X = np.asarray(make_simulator("torch", capped).simulate(free.p))
    r = cable_readout(capped, X, capped.simulation.frame_times, free.p)
    assert not all(e["respected"] for e in check_limits(capped, r).values())


def test_scene_file_reads_limits(tmp_path):
    from cablegrad.errors import SceneError
    from cablegrad.scene.file import load_scene

    text = """
name = "lim"
[robot]
generator = "beam"
params = { size = [0.02, 0.08, 0.02], cells = [2, 8, 2] }
[[cables]]
via_points = [[0.003, -0.01, 0.0001], [0.003, -0.07, 0.0001]]
max_tension = 2.5
max_stroke = 0.004
limit_weight = 5.0
[[objects]]
shape = "sphere"
center = [0.01, -0.07, 0]
radius = 0.004
"""
    path = tmp_path / "lim.toml"
    path.write_text(text)
    scene = load_scene(path)
    c = scene.cables[0]
    assert (c.max_tension, c.max_stroke, c.limit_weight) == (2.5, 0.004, 5.0)
    path.write_text(text.replace("max_tension = 2.5", "max_tension = -1"))
    with pytest.raises(SceneError, match="max_tension"):
        load_scene(path)


@needs_torch
def test_export_writes_the_schedule(tmp_path, capsys):
    """A run of a scene file, exported at 2000 Hz (csv and json), equals the readout of a direct
    rollout of its result at those times."""
    from cablegrad.cli.export import control_schedule
    from cablegrad.cli.main import main
    from cablegrad.run.optimize import optimize
    from cablegrad.scene.file import load_scene

    path = tmp_path / "beam.toml"
    path.write_text(BEAM_TOML)
    scene = load_scene(path)
    run = optimize(Pipeline(scene, simulator="torch", renderer="torch"), out=tmp_path / "run",
                   iterations=2, lr=0.3, method="adam", progress=False, artifacts=False)
    out = tmp_path / "control.json"
    assert main(["export", str(run.out), "--format", "json", "--rate", "2000", "--out",
                 str(out)]) == 0
    data = json.loads(out.read_text())
    dt = scene.simulation.dt
    assert len(data["times"]) == 21 and data["times"][0] == 0.0
    assert data["times"][-1] == pytest.approx(200 * dt)
    times = np.array(data["times"][1:])
    dense = dataclasses.replace(scene, simulation=dataclasses.replace(scene.simulation,
                                                                      frame_times=times))
    X = np.asarray(make_simulator("torch", dense).simulate(run.p), dtype=np.float64)
    r = cable_readout(scene, X, times, run.p)
    np.testing.assert_allclose(data["cables"]["c0"]["tension_N"][1:], r.tension[:, 0],
                               rtol=1e-6)
    np.testing.assert_allclose(data["cables"]["c0"]["stroke_m"][1:], r.stroke[:, 0], atol=1e-9)
    csv = tmp_path / "control.csv"
    assert main(["export", str(run.out), "--rate", "2000", "--out", str(csv)]) == 0
    lines = csv.read_text().splitlines()
    assert lines[0] == "time_s,c0_stroke_m,c0_tension_N"
    assert len(lines) == 22
    with pytest.raises(Exception, match="rate"):
        control_schedule(run.out, -1.0)
    assert "peak tension" in capsys.readouterr().out


BEAM_TOML = """
name = "beam"
[robot]
generator = "beam"
params = { size = [0.02, 0.08, 0.02], cells = [2, 8, 2] }
[[cables]]
name = "c0"
via_points = [[0.006, -0.01, 0.0001], [0.006, -0.04, 0.0001], [0.006, -0.07, 0.0001]]
[simulation]
dt = 5e-5
duration = 0.01
frames = 2
[render]
resolution = 16
[[objects]]
name = "ball"
shape = "sphere"
center = [0.012, -0.072, 0]
radius = 0.004
[backends]
simulator = "torch"
renderer = "torch"
"""
