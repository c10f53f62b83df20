"""The conformance kit: test classes holding a backend to the stage contract.

A plugin author subclasses one class per backend in a test file and supplies a factory fixture;
pytest then runs every check of the class on that backend::

    import pytest
    from cablegrad.testing import RendererContract

    class TestMyRenderer(RendererContract):
        @pytest.fixture
        def make_renderer(self):
            return lambda **options: MyRenderer(device="cpu", **options)

The factories are ``make_simulator(scene, **options)``, ``make_renderer(**options)`` and
``make_objective(**options)``; each returns a new instance every call. The checks are the ones
the project's own backends are held to (tests/conformance runs them on every built-in): shapes,
frameworks, devices and dtypes of the outputs and of the VJPs, finite differences against the
VJP, agreement with independent references (for renderers: both windings, cameras of either
handedness, geometry across the near and far planes), rejection of bad input and unknown
options with :class:`cablegrad.InputError`, and re-entrancy (two forwards in flight, of
different shapes and of one shape, their VJPs in either order, each equal to a fresh one's).
Each class runs in seconds on one backend: tiny scenes and low resolutions. The kit is itself
tested by mutation (tests/conformance/test_mutants.py, docs/plugins.md).

Class attributes set the tolerances and precision options (see each class). A check that does
not apply to a backend is switched off by setting it to ``None`` in the subclass (``test_x =
None``); the project's own backends switch none off.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
from typing import Any, ClassVar

import numpy as np
import pytest

from cablegrad.errors import InputError
from cablegrad.frameworks import device_of, framework_of, to_framework, to_numpy
from cablegrad.plugin.interfaces import ObjectImages, Objective, Renderer, Simulator
from cablegrad.scene.cameras import Cameras, cube_rig, look_at
from cablegrad.scene.mesh import TetMesh
from cablegrad.scene.model import Scene
from cablegrad.settings import schema_of
from cablegrad.testing.reference import ray_cast_depth
from cablegrad.testing.scenes import beam_scene, sphere_mesh, synthetic_images

#: The frameworks a backend may declare (``"any"``: written against the Python array API).
FRAMEWORKS = ("numpy", "torch", "jax", "warp", "any")
#: An option name no backend declares, for the rejection checks.
UNKNOWN_OPTION = "no_such_option_xyz"


def _array_framework(cls: type) -> str:
    """The framework arrays are handed to a backend in: its own, numpy for ``"any"``."""
    return "numpy" if cls.framework == "any" else cls.framework


def _hand_over(x: np.ndarray, backend: Any) -> Any:
    """A numpy array as the backend would receive it from the stage before it."""
    return to_framework(x, _array_framework(type(backend)), getattr(backend, "device", "cpu"))


def _missing_factory(contract: str, fixture: str, signature: str):
    pytest.fail(f"{contract} needs a `{fixture}` fixture in the subclass returning a callable "
                f"{signature} that builds a new backend instance", pytrace=False)


def _check_declarations(backend: Any, base: type) -> None:
    cls = type(backend)
    assert isinstance(backend, base), f"{cls.__name__} is not a cablegrad.{base.__name__}"
    assert cls.framework in FRAMEWORKS, (
        f"{cls.__name__}.framework = {cls.framework!r}; expected one of {FRAMEWORKS}")
    assert isinstance(cls.devices, tuple) and cls.devices, "devices must be a non-empty tuple"
    # Every option is declared with cablegrad.settings.option (schema_of raises otherwise), and
    # the base __init__ stored the parsed dataclass.
    schema_of(cls.Options)
    assert isinstance(backend.options, cls.Options), (
        "self.options must be the parsed Options dataclass (call the base __init__)")


def _assert_same(actual: Any, expected: Any, rtol: float, what: str) -> None:
    a = np.asarray(to_numpy(actual), dtype=np.float64)
    e = np.asarray(to_numpy(expected), dtype=np.float64)
    assert a.shape == e.shape, f"{what}: shape {a.shape} != {e.shape}"
    scale = float(np.abs(e).max()) if e.size else 0.0
    np.testing.assert_allclose(a, e, rtol=rtol, atol=rtol * scale, err_msg=what)


def _check_gradient_type(g: Any, framework: str, device: str, dtype, of: str) -> None:
    """A VJP's result: an array of the stage's framework, on its device, of `dtype` (that of
    the output `of` it is the transpose for)."""
    found = framework_of(g)
    assert found == framework, (
        f"the VJP returned a {found} array ({type(g).__name__}); the stage's arrays are "
        f"{framework}")
    assert device_of(g) == device, f"the VJP is on {device_of(g)}, the stage on {device}"
    gn = to_numpy(g)
    assert gn.dtype == dtype, (
        f"the VJP is {gn.dtype}; the stage computes in {np.dtype(dtype)} ({of}'s dtype), and "
        f"its gradients keep that precision")


def mirrored(cameras: Cameras) -> Cameras:
    """`cameras` with each image mirrored left to right: the view's right axis negated, which
    flips the sign of det R (and the screen-space winding of every triangle)."""
    rotations = cameras.rotations * np.array([-1.0, 1.0, 1.0])[None, :, None]
    return dataclasses.replace(cameras, rotations=rotations)


# ============================================================================ simulators


class SimulatorContract:
    """Checks of the :class:`cablegrad.Simulator` contract.

    The subclass provides the fixture ``make_simulator`` returning ``(scene, **options) ->
    Simulator``. Runs on :func:`cablegrad.testing.beam_scene` beams of 100 to 1000 steps.

    Simulators whose class says ``physics = "cablegrad"`` must agree with the built-in PyTorch
    simulator in float64 (the reference implementation of docs/physics.md); that check skips
    where PyTorch is not installed.
    """

    #: Finite-difference step in the pull ratios and the accepted relative error.
    fd_step: ClassVar[float] = 0.05
    fd_rtol: ClassVar[float] = 2e-2
    #: How far the rest shape may drift with gravity off and p = 0 (metres).
    rest_atol: ClassVar[float] = 1e-7
    #: Agreement with the reference physics: node positions (metres), relative gradient.
    reference_atol: ClassVar[float] = 1e-5
    reference_gradient_rtol: ClassVar[float] = 1e-3
    #: Relative difference allowed between repeated evaluations (re-entrancy).
    repeat_rtol: ClassVar[float] = 1e-6

    @pytest.fixture
    def make_simulator(self):
        _missing_factory("SimulatorContract", "make_simulator", "(scene, **options)")

    @pytest.fixture
    def scene(self):
        return beam_scene(steps=100, frames=2)

    # -- helpers ----------------------------------------------------------------------------

    @staticmethod
    def cotangent(sim: Simulator, X: Any, w: np.ndarray) -> Any:
        """`w` as the ``dX`` a pipeline hands to `sim`: its framework, device and X's dtype."""
        return _hand_over(np.asarray(w, dtype=to_numpy(X).dtype), sim)

    def gradient(self, sim: Simulator, p: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``d(sum w X)/dp`` at `p` from the simulator's VJP (float64 numpy)."""
        X, residuals = sim.forward(p)
        return np.asarray(to_numpy(sim.vjp(residuals, self.cotangent(sim, X, w))), np.float64)

    @staticmethod
    def linear_loss(sim: Simulator, w: np.ndarray, p: np.ndarray) -> float:
        return float(np.sum(w * np.asarray(to_numpy(sim.simulate(p)), np.float64)))

    def finite_differences(self, sim, p, w, directions) -> np.ndarray:
        h = self.fd_step
        return np.array([(self.linear_loss(sim, w, p + h * u) - self.linear_loss(sim, w, p - h * u))
                         / (2 * h) for u in directions])

    def assert_gradient(self, g: np.ndarray, fd: np.ndarray) -> None:
        np.testing.assert_allclose(g, fd, rtol=self.fd_rtol,
                                   atol=self.fd_rtol * float(np.abs(fd).max()),
                                   err_msg="VJP differs from central differences")

    # -- declarations and outputs -----------------------------------------------------------

    def test_declares_its_contract(self, make_simulator, scene):
        sim = make_simulator(scene)
        _check_declarations(sim, Simulator)
        cls = type(sim)
        assert cls.framework != "any", "a simulator states its framework"
        assert isinstance(cls.physics, str) and cls.physics, "physics names the model followed"
        assert sim.device.split(":")[0] in cls.devices

    def test_output_shape_framework_and_device(self, make_simulator, scene):
        sim = make_simulator(scene)
        T, N, C = len(scene.simulation.frame_times), scene.robot.num_nodes, len(scene.cables)
        X, residuals = sim.forward(np.array([0.5, 0.0]))
        assert framework_of(X) == type(sim).framework, (
            f"X is a {framework_of(X)} array; the class says {type(sim).framework}")
        assert device_of(X) == sim.device
        Xn = to_numpy(X)
        assert Xn.shape == (T, N, 3)
        assert np.issubdtype(Xn.dtype, np.floating), f"X is {Xn.dtype}, not a float array"
        assert np.all(np.isfinite(Xn))
        dp = sim.vjp(residuals, self.cotangent(sim, X, np.ones(Xn.shape)))
        _check_gradient_type(dp, type(sim).framework, sim.device, Xn.dtype, "X")
        dp = to_numpy(dp)
        assert dp.shape == (C,) and np.all(np.isfinite(dp))
        # Equal to within repeat_rtol, not bit for bit: scatter-adds by atomics (CUDA) reorder
        # float sums from one run to the next.
        _assert_same(sim.simulate(np.array([0.5, 0.0])), Xn, self.repeat_rtol,
                     "simulate() repeating forward()")

    def test_keyframed_pull_ratios(self, make_simulator, scene):
        sim = make_simulator(scene)
        p = np.array([[0.0, 0.0], [0.5, 0.2], [1.0, 0.1]])
        X, residuals = sim.forward(p)
        Xn = to_numpy(X)
        assert Xn.shape == (len(scene.simulation.frame_times), scene.robot.num_nodes, 3)
        assert to_numpy(sim.vjp(residuals, self.cotangent(sim, X, np.ones(Xn.shape)))).shape \
            == p.shape
        # Two equal keyframes are constant pull ratios (to float32 rounding of the positions).
        np.testing.assert_allclose(to_numpy(sim.simulate(np.array([[0.4, 0.1], [0.4, 0.1]]))),
                                   to_numpy(sim.simulate(np.array([0.4, 0.1]))),
                                   rtol=1e-5, atol=1e-7)

    # -- physics every simulator shares -----------------------------------------------------

    def test_rest_state_without_gravity(self, make_simulator):
        scene = beam_scene(steps=100, frames=2, gravity=(0.0, 0.0, 0.0))
        X = to_numpy(make_simulator(scene).simulate(np.zeros(len(scene.cables))))
        drift = np.abs(X - scene.robot.nodes[None]).max()
        assert drift < self.rest_atol, f"the rest shape moved {drift:.3g} m with no load"

    def test_fixed_nodes_never_move(self, make_simulator, scene):
        X = to_numpy(make_simulator(scene).simulate(np.array([1.0, 0.3])))
        fixed = scene.fixed_mask
        assert fixed.any()
        np.testing.assert_array_equal(
            X[:, fixed], np.broadcast_to(scene.robot.nodes[fixed].astype(X.dtype),
                                         X[:, fixed].shape))

    def test_pulling_a_cable_bends_toward_its_side(self, make_simulator, scene):
        sim = make_simulator(scene)
        tip = scene.robot.nodes[:, 1].argmin()
        x = [to_numpy(sim.simulate(np.array([q, 0.0])))[-1, tip, 0] for q in (0.0, 2.0, 4.0)]
        assert x[0] < x[1] < x[2], f"tip x {x} does not grow with cable0 (on the +x side)"

    def test_gradient_matches_finite_differences(self, make_simulator, scene):
        sim = make_simulator(scene)
        w = np.random.default_rng(0).standard_normal((2, scene.robot.num_nodes, 3))
        p = np.array([1.0, 0.5])
        self.assert_gradient(self.gradient(sim, p, w), self.finite_differences(sim, p, w,
                                                                                np.eye(2)))

    def test_keyframe_gradient_matches_finite_differences(self, make_simulator, scene):
        sim = make_simulator(scene)
        rng = np.random.default_rng(2)
        w = rng.standard_normal((2, scene.robot.num_nodes, 3))
        p = np.array([[0.3, 0.6], [1.2, 0.4], [0.8, 0.9]])
        directions = [rng.uniform(-1, 1, p.shape) for _ in range(2)]
        g = self.gradient(sim, p, w)
        self.assert_gradient(np.array([np.sum(g * u) for u in directions]),
                             self.finite_differences(sim, p, w, directions))

    @pytest.mark.parametrize("case", ["free", "contact"])
    def test_agrees_with_the_reference_physics(self, make_simulator, scene, case):
        physics = type(make_simulator(scene)).physics
        if physics != "cablegrad":
            pytest.skip(f"physics {physics!r}: not the dynamic rollout of docs/physics.md "
                        f"(the class's `physics` label), so no rollout to compare")
        scene = beam_scene(steps=200, frames=4, contact=case == "contact")
        sim = make_simulator(scene)
        if importlib.util.find_spec("torch") is None:
            pytest.skip("the reference (the torch simulator in float64) needs PyTorch")
        from cablegrad.backends.torch_fem import TorchSimulator

        reference = TorchSimulator(scene, device="cpu", dtype="float64")
        p = np.array([2.0, 0.5]) if case == "free" else np.array([[0.0, 0.0], [3.0, 0.5],
                                                                  [1.5, 1.0]])
        X, X_ref = (to_numpy(s.simulate(p)) for s in (sim, reference))
        distance = np.abs(X - X_ref).max()
        assert distance <= self.reference_atol, f"nodes {distance:.3g} m from the reference"
        w = np.random.default_rng(3).standard_normal(X.shape)
        g, g_ref = (self.gradient(s, p, w) for s in (sim, reference))
        relative = np.abs(g - g_ref).max() / np.abs(g_ref).max()
        assert relative <= self.reference_gradient_rtol, (
            f"dl/dp {g.tolist()} vs the reference's {g_ref.tolist()}")

    @staticmethod
    def falling_tet_scene(mass_damping: float, steps: int, dt: float) -> Scene:
        """The test beam plus one loose tetrahedron below it: nothing but gravity and the
        mass-proportional damping acts on the loose one, so its motion is known exactly."""
        beam = beam_scene(steps=steps, dt=dt, frames=2, mass_damping=mass_damping)
        loose = np.array([[0.0, -0.2, 0.0], [0.01, -0.2, 0.0], [0.0, -0.19, 0.0],
                          [0.0, -0.2, 0.01]])
        mesh = TetMesh.from_arrays(np.vstack([beam.robot.nodes, loose]),
                                   np.vstack([beam.robot.tets,
                                              beam.robot.num_nodes + np.array([[0, 1, 2, 3]])]))
        return Scene(robot=mesh, material=beam.material, fixed=beam.fixed, cables=beam.cables,
                     simulation=beam.simulation, name="loose-tet")

    @pytest.mark.parametrize("alpha", [0.0, 40.0])
    def test_mass_damping_matches_the_exact_damped_fall(self, make_simulator, alpha):
        # Semi-implicit Euler: v_{n+1} = (v_n + dt g) / (1 + alpha dt), x_{n+1} = x_n + dt
        # v_{n+1}. The loose tetrahedron keeps its rest shape, so its elastic force is zero and
        # this recursion is its exact motion; with alpha > 0 the speed tends to g / alpha.
        steps, dt = 1000, 1e-4
        scene = self.falling_tet_scene(alpha, steps, dt)
        try:
            sim = make_simulator(scene)
        except InputError as err:
            # A backend without mass damping must say so when it is built.
            assert alpha > 0 and "mass_damping" in str(err), err
            return
        X = np.asarray(to_numpy(sim.simulate(np.zeros(2))), np.float64)
        r = 1.0 / (1.0 + alpha * dt)
        v, drop = 0.0, []
        for _ in range(steps):
            v = (v + dt * 9.8) * r
            drop.append(drop[-1] + dt * v if drop else dt * v)
        expected = np.array(drop)[scene.simulation.frame_steps - 1]
        fall = X[:, -4:, 1] - scene.robot.nodes[-4:, 1]
        np.testing.assert_allclose(fall, np.broadcast_to(-expected[:, None], fall.shape),
                                   rtol=2e-4, atol=1e-7)
        assert np.abs(X[:, -4:, [0, 2]] - scene.robot.nodes[-4:, [0, 2]]).max() < 1e-6
        if alpha:
            assert abs(v - 9.8 / alpha) / (9.8 / alpha) < 0.02  # near terminal after 4 tau

    def test_mass_damping_gradient_matches_finite_differences(self, make_simulator):
        scene = beam_scene(steps=100, frames=2, mass_damping=30.0)
        try:
            sim = make_simulator(scene)
        except InputError as err:
            assert "mass_damping" in str(err), err
            return
        w = np.random.default_rng(1).standard_normal((2, scene.robot.num_nodes, 3))
        p = np.array([1.0, 0.5])
        g = self.gradient(sim, p, w)
        self.assert_gradient(g, self.finite_differences(sim, p, w, np.eye(2)))
        undamped = beam_scene(steps=100, frames=2)
        g0 = self.gradient(make_simulator(undamped), p, w)
        # The damping is in the adjoint, not only in the forward pass.
        assert not np.allclose(g, g0, rtol=1e-3)

    # -- input checks -----------------------------------------------------------------------

    @pytest.mark.parametrize("bad, match", [
        (np.zeros(3), "shape"), (np.zeros((1, 2)), "shape"), (np.zeros((2, 2, 2)), "shape"),
        (np.array([-0.1, 0.0]), ">= 0"), (np.array([np.nan, 0.0]), "finite"),
    ], ids=["3-cables", "1-keyframe", "3-d", "negative", "nan"])
    def test_rejects_bad_pull_ratios(self, make_simulator, scene, bad, match):
        with pytest.raises(InputError, match=match):
            make_simulator(scene).forward(bad)

    def test_rejects_an_unknown_option(self, make_simulator, scene):
        with pytest.raises(InputError, match=UNKNOWN_OPTION):
            make_simulator(scene, **{UNKNOWN_OPTION: 1})

    # -- statelessness ----------------------------------------------------------------------

    @pytest.mark.parametrize("shapes", ["different", "same"])
    def test_reentrant(self, make_simulator, scene, shapes):
        """Two forwards in flight (p of different shapes, or of one shape, so that a buffer
        kept per shape and shared by both is seen), VJPs in either order and repeated: each
        equals a fresh instance's single forward and VJP."""
        rng = np.random.default_rng(4)
        shape = (2, scene.robot.num_nodes, 3)
        pa = np.array([1.0, 0.5])
        pb = np.array([[0.0, 0.3], [2.0, 0.0]]) if shapes == "different" else \
            np.array([2.0, 0.1])
        wa, wb = rng.standard_normal(shape), rng.standard_normal(shape)
        sim = make_simulator(scene)
        Xa, ra = sim.forward(pa)
        Xb, rb = sim.forward(pb)
        gb = to_numpy(sim.vjp(rb, self.cotangent(sim, Xb, wb)))
        ga = to_numpy(sim.vjp(ra, self.cotangent(sim, Xa, wa)))
        ga_again = to_numpy(sim.vjp(ra, self.cotangent(sim, Xa, wa)))
        gb_again = to_numpy(sim.vjp(rb, self.cotangent(sim, Xb, wb)))
        for p, w, X, gs, name in ((pa, wa, Xa, (ga, ga_again), "a"),
                                  (pb, wb, Xb, (gb, gb_again), "b")):
            fresh = make_simulator(scene)
            X0, r0 = fresh.forward(p)
            g0 = to_numpy(fresh.vjp(r0, self.cotangent(fresh, X0, w)))
            _assert_same(X, X0, self.repeat_rtol, f"X of forward {name} after the other forward")
            for g in gs:
                _assert_same(g, g0, self.repeat_rtol, f"VJP of forward {name}")

    # -- batches ----------------------------------------------------------------------------

    #: Relative difference allowed between a batch member and the member run alone (a native
    #: batch may sum in another order).
    batch_rtol: ClassVar[float] = 1e-5

    @pytest.mark.parametrize("keyframes", [1, 3], ids=["constant", "keyframed"])
    def test_batch_equals_its_members(self, make_simulator, scene, keyframes):
        """forward_batch / vjp_batch of B = 3 different members (one with slack cables) equal
        each member's forward / vjp; B = 1 too. Native or the base class's member loop."""
        rng = np.random.default_rng(keyframes)
        C, T, N = len(scene.cables), len(scene.simulation.frame_times), scene.robot.num_nodes
        P = rng.uniform(0.0, 1.0, (3, keyframes, C) if keyframes > 1 else (3, C))
        P[1] = 0.0
        W = rng.standard_normal((3, T, N, 3))
        sim = make_simulator(scene)
        X, residuals = sim.forward_batch(P)
        assert framework_of(X) == type(sim).framework and device_of(X) == sim.device
        Xn = to_numpy(X)
        assert Xn.shape == (3, T, N, 3)
        dP = to_numpy(sim.vjp_batch(residuals, self.cotangent(sim, X, W)))
        assert dP.shape == P.shape
        for b in range(3):
            Xb, rb = sim.forward(P[b])
            _assert_same(Xn[b], Xb, self.batch_rtol, f"batch member {b}'s X")
            gb = to_numpy(sim.vjp(rb, self.cotangent(sim, Xb, W[b])))
            _assert_same(dP[b], gb, self.batch_rtol, f"batch member {b}'s VJP")
        X1, r1 = sim.forward_batch(P[:1])
        _assert_same(to_numpy(X1)[0], Xn[0], self.batch_rtol, "a batch of one")
        _assert_same(to_numpy(sim.vjp_batch(r1, self.cotangent(sim, X1, W[:1])))[0], dP[0],
                     self.batch_rtol, "the VJP of a batch of one")

    @pytest.mark.parametrize("bad, match", [
        (np.array([0.1, 0.2]), "B, "), (np.array([[0.1, 0.2], [-0.1, 0.0]]), "member 1"),
    ], ids=["unbatched", "negative-member"])
    def test_rejects_bad_batches(self, make_simulator, scene, bad, match):
        with pytest.raises(InputError, match=match):
            make_simulator(scene).forward_batch(bad)


# ============================================================================ renderers


class RendererContract:
    """Checks of the :class:`cablegrad.Renderer` contract.

    The subclass provides the fixture ``make_renderer`` returning ``(**options) -> Renderer``.
    Runs on icospheres of 80 to 1280 triangles at 8 to 16 pixels a side.

    Finite differences run with :attr:`float64_options` inside :meth:`float64`; a renderer with
    one precision leaves both alone and raises :attr:`fd_step` and :attr:`fd_rtol`.
    """

    #: Options that make the renderer compute in float64 (for the finite differences).
    float64_options: ClassVar[dict[str, Any]] = {}
    #: Finite-difference step (metres) and accepted relative error.
    fd_step: ClassVar[float] = 1e-7
    fd_rtol: ClassVar[float] = 1e-5
    #: Relative depth error accepted against the float64 ray caster.
    depth_rtol: ClassVar[float] = 2e-5
    #: Relative difference allowed between repeated evaluations (re-entrancy).
    repeat_rtol: ClassVar[float] = 1e-6

    @pytest.fixture
    def make_renderer(self):
        _missing_factory("RendererContract", "make_renderer", "(**options)")

    def float64(self):
        """A context in which :attr:`float64_options` take effect (e.g. JAX's 64-bit mode)."""
        return contextlib.nullcontext()

    # -- helpers ----------------------------------------------------------------------------

    @staticmethod
    def render(renderer: Renderer, vertices: np.ndarray, faces: np.ndarray, cameras: Cameras):
        """``(depth, mask, residuals)``, depth and mask as numpy, the vertices handed over in
        the renderer's framework."""
        (depth, mask), residuals = renderer.forward(_hand_over(vertices, renderer), faces,
                                                    cameras)
        return to_numpy(depth), to_numpy(mask), residuals

    @staticmethod
    def vjp(renderer: Renderer, residuals: Any, d_depth: np.ndarray, dtype) -> np.ndarray:
        """The vertex gradient (float64 numpy) for `d_depth`, handed over as `dtype` (the
        depth's) in the renderer's framework."""
        d = _hand_over(np.asarray(d_depth, dtype=dtype), renderer)
        return np.asarray(to_numpy(renderer.vjp(residuals, d)), np.float64)

    def assert_matches_ray_caster(self, depth, mask, vertices, faces, cameras) -> None:
        ref, ref_mask, margin = ray_cast_depth(vertices, faces, cameras)
        disputed = margin < 1e-4   # pixels on an edge may go either way
        # So may pixels whose hit lies on a clip plane: those whose reference changes when the
        # planes move by a relative 1e-4.
        for sign in (-1, 1):
            moved = dataclasses.replace(cameras, near=cameras.near * (1 + sign * 1e-4),
                                        far=cameras.far * (1 - sign * 1e-4))
            ref_moved, mask_moved, _ = ray_cast_depth(vertices, faces, moved)
            disputed |= (mask_moved != ref_mask) | (np.abs(ref_moved - ref) > 1e-6)
        assert np.all((mask == ref_mask) | disputed), "coverage differs from the ray caster"
        both = mask & ref_mask & ~disputed
        assert both.any()
        np.testing.assert_allclose(depth[both], ref[both], rtol=self.depth_rtol, atol=1e-7)
        assert np.all(depth[~mask] == 0)

    # -- declarations and outputs -----------------------------------------------------------

    def test_declares_its_contract(self, make_renderer):
        ren = make_renderer()
        _check_declarations(ren, Renderer)
        assert ren.device.split(":")[0] in type(ren).devices
        cls = type(ren)
        assert cls.coverages in (("hard",), ("hard", "smooth")), (
            f"coverages = {cls.coverages!r}; expected ('hard',) or ('hard', 'smooth')")
        declared = schema_of(cls.Options).get("coverage")
        if "smooth" in cls.coverages:
            assert declared is not None and set(declared.choices) == set(cls.coverages) \
                and declared.default == "hard", (
                    "a renderer with smooth coverage chooses it by an option coverage with "
                    "choices ('hard', 'smooth') and default 'hard'")
        else:
            assert declared is None, (
                "an option coverage, but coverages = ('hard',): declare ('hard', 'smooth')")

    def test_smooth_coverage_is_a_fraction(self, make_renderer):
        """With ``coverage="smooth"``: coverage a float array in [0, 1] of the depth's dtype,
        1 wherever the hard mask covers, fractional along the outline; the VJP takes
        ``d_coverage``, which changes the gradient."""
        if "smooth" not in type(make_renderer()).coverages:
            pytest.skip("coverages = ('hard',)")
        v, f = sphere_mesh(0.05, center=(0.01, 0.0, 0.3), subdivisions=2)
        cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=40)
        hard = make_renderer()
        _, hard_mask, _ = self.render(hard, v[None], f, cams)
        ren = make_renderer(coverage="smooth")
        (depth, coverage), residuals = ren.forward(_hand_over(v[None], ren), f, cams)
        d, c = to_numpy(depth), to_numpy(coverage)
        assert framework_of(coverage) == _array_framework(type(ren))
        assert c.dtype == d.dtype, f"smooth coverage is {c.dtype}; the depth is {d.dtype}"
        assert np.all((c >= 0) & (c <= 1)), "coverage outside [0, 1]"
        assert np.all(c[hard_mask] == 1), "a pixel the hard mask covers has coverage < 1"
        assert np.any((c > 0) & (c < 1)), "no fractional coverage along the outline"
        w = _hand_over(np.ones(d.shape, d.dtype), ren)
        g_depth = ren.vjp(residuals, w)
        g_both = ren.vjp(residuals, w, w)
        _check_gradient_type(g_both, _array_framework(type(ren)), ren.device, d.dtype,
                             "the depth")
        assert not np.allclose(to_numpy(g_both), to_numpy(g_depth)), (
            "d_coverage does not change the VJP")

    def test_smooth_gradient_matches_finite_differences(self, make_renderer):
        """With ``coverage="smooth"``, a loss of depth *and* coverage over a sphere seen from
        outside (its outline crosses pixels) moved rigidly: the VJP with both cotangents
        equals central differences. Smooth coverage is there to make this loss differentiable
        across the outline, so a VJP that drops or mis-weights the coverage (or the outline
        pixels' depth) term fails here while the hard-coverage checks pass."""
        if "smooth" not in type(make_renderer()).coverages:
            pytest.skip("coverages = ('hard',)")
        v, f = sphere_mesh(0.05, center=(0.012, -0.004, 0.3), subdivisions=2)
        cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=40)
        rng = np.random.default_rng(3)
        u = np.broadcast_to(rng.normal(size=3) * 0.01, v.shape)  # m per unit step
        with self.float64():
            ren = make_renderer(coverage="smooth", **self.float64_options)

            def loss_parts(vertices):
                (depth, coverage), residuals = ren.forward(_hand_over(vertices[None], ren), f,
                                                           cams)
                return to_numpy(depth).astype(np.float64), \
                    to_numpy(coverage).astype(np.float64), residuals

            depth, coverage, residuals = loss_parts(v)
            w_depth = rng.normal(size=depth.shape)
            w_coverage = rng.normal(size=coverage.shape) * 0.05  # m, the depths' scale
            g = to_numpy(ren.vjp(residuals, _hand_over(w_depth.astype(depth.dtype), ren),
                                 _hand_over(w_coverage.astype(depth.dtype), ren)))
            h = 1e-4   # 1e-6 m: a thousandth of a pixel, far below the outline's width
            values = []
            for sign in (1.0, -1.0):
                d, c, _ = loss_parts(v + sign * h * u)
                values.append(float((w_depth * d).sum() + (w_coverage * c).sum()))
        fd = (values[0] - values[1]) / (2 * h)
        analytic = float((g[0].astype(np.float64) * u).sum())
        assert 0 < coverage.sum() < coverage.size and np.any((coverage > 0) & (coverage < 1))
        np.testing.assert_allclose(analytic, fd, rtol=1e-3, err_msg=(
            "the smooth-coverage VJP (d_depth and d_coverage) differs from central "
            "differences of the same loss"))

    def test_shapes_dtypes_and_uncovered_pixels(self, make_renderer):
        v, f = sphere_mesh(0.05, center=(0.01, 0.0, 0.3), subdivisions=1)
        batch = np.stack([v, v + np.array([0.02, 0.01, 0.05])])
        cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=12, fov=40)
        ren = make_renderer()
        (depth, mask), _ = ren.forward(_hand_over(batch, ren), f, cams)
        if type(ren).framework != "any":
            assert framework_of(depth) == type(ren).framework
            assert framework_of(mask) == type(ren).framework
        d, m = to_numpy(depth), to_numpy(mask)
        assert d.shape == (2, 1, 12, 12) and m.shape == d.shape
        assert np.issubdtype(d.dtype, np.floating), f"depth is {d.dtype}"
        assert m.dtype == bool, f"mask is {m.dtype}, not bool"
        assert m.any() and not m.all()
        assert np.all(d[~m] == 0), "uncovered pixels must hold depth 0"
        assert np.all(d[m] > 0)
        for b in range(2):  # each mesh of the batch is rendered on its own
            db, mb, _ = self.render(ren, batch[b:b + 1], f, cams)
            np.testing.assert_array_equal(mb[0], m[b])
            np.testing.assert_allclose(db[0], d[b], rtol=self.repeat_rtol)
        np.testing.assert_array_equal(to_numpy(ren.render(_hand_over(batch, ren), f, cams)[0]),
                                      d)

    def test_sphere_seen_from_its_centre(self, make_renderer):
        R = 0.05
        v, f = sphere_mesh(R, subdivisions=2)
        cams = cube_rig(np.zeros(3), resolution=16)
        depth, mask, _ = self.render(make_renderer(), v[None], f, cams)
        assert depth.shape == (1, 6, 16, 16)
        assert mask.all(), "a camera inside a closed mesh sees it in every pixel"
        # Each ray hits a face at a distance between the nearest face plane's and R; depth is
        # that distance over |ray| (rays have forward component 1).
        tri = v[f]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        inner = np.min(np.abs(np.einsum("fk,fk->f", normals, tri[:, 0]))
                       / np.linalg.norm(normals, axis=1))
        ray_length = np.linalg.norm(cams.pixel_rays(), axis=-1)
        assert np.all(depth[0] <= R / ray_length * (1 + 1e-5))
        assert np.all(depth[0] >= inner / ray_length * (1 - 1e-5))

    @pytest.mark.parametrize("handedness", ["as-built", "mirrored"])
    @pytest.mark.parametrize("winding", ["outward", "inward"])
    @pytest.mark.parametrize("view", ["interior", "exterior"])
    def test_depth_matches_a_ray_caster(self, make_renderer, view, winding, handedness):
        """From inside and outside a closed mesh, with its faces wound either way, through
        cameras of either handedness (the cube rig's rotations have det +1, a look_at camera's
        -1; mirrored flips each): every combination shows the renderer triangles of both
        screen-space windings, so a renderer that culls either winding fails."""
        v, f = sphere_mesh(0.05, subdivisions=2)
        if winding == "inward":
            f = np.ascontiguousarray(f[:, ::-1])
        if view == "interior":
            v = v * np.array([1.0, 0.8, 1.2])
            cams = cube_rig([0.01, -0.005, 0.008], resolution=12)
        else:   # silhouettes and uncovered pixels
            v = v + np.array([0.01, -0.005, 0.3])
            cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=30)
        if handedness == "mirrored":
            cams = mirrored(cams)
        depth, mask, _ = self.render(make_renderer(), v[None], f, cams)
        self.assert_matches_ray_caster(depth[0], mask[0], v, f, cams)

    @pytest.mark.parametrize("plane", ["near", "far", "both"])
    def test_geometry_crossing_the_clip_planes(self, make_renderer, plane):
        """A sphere (depths 0.25 to 0.35) cut by the near plane (its front cap is clipped, so
        pixels there see the inside of its back), by the far plane (its rim is beyond it, so
        pixels there are uncovered), or both: depth and coverage as the ray caster's, which
        keeps the nearest hit with near <= z <= far."""
        v, f = sphere_mesh(0.05, center=(0.01, -0.005, 0.3), subdivisions=2)
        near, far = {"near": (0.27, 10.0), "far": (1e-3, 0.27), "both": (0.27, 0.33)}[plane]
        cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=30, near=near,
                       far=far)
        depth, mask, _ = self.render(make_renderer(), v[None], f, cams)
        self.assert_matches_ray_caster(depth[0], mask[0], v, f, cams)

    @pytest.mark.parametrize("precision", ["default", "float64"])
    def test_output_and_gradient_types(self, make_renderer, precision):
        """Depth and its VJP are arrays of the renderer's framework on its device; the depth
        is float64 with :attr:`float64_options`; the VJP has the depth's dtype."""
        if precision == "float64" and not self.float64_options:
            pytest.skip("no float64_options: a renderer of one precision")
        v, f = sphere_mesh(0.05, center=(0.01, 0.0, 0.3), subdivisions=1)
        cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=12, fov=40)
        options = self.float64_options if precision == "float64" else {}
        with self.float64() if options else contextlib.nullcontext():
            ren = make_renderer(**options)
            (depth, mask), residuals = ren.forward(_hand_over(v[None], ren), f, cams)
            framework = _array_framework(type(ren))
            for name, a in (("depth", depth), ("mask", mask)):
                assert framework_of(a) == framework, (
                    f"{name} is a {framework_of(a)} array; the class says {framework}")
                assert device_of(a) == ren.device, f"{name} is on {device_of(a)}"
            d = to_numpy(depth)
            assert np.issubdtype(d.dtype, np.floating), f"depth is {d.dtype}"
            if options:
                assert d.dtype == np.float64, (
                    f"depth is {d.dtype} with float64_options {options}")
            g = ren.vjp(residuals, _hand_over(np.ones(d.shape, d.dtype), ren))
            _check_gradient_type(g, framework, ren.device, d.dtype, "the depth")

    # -- gradients --------------------------------------------------------------------------

    def test_vjp_shape_and_scaling_about_the_camera(self, make_renderer):
        v, f = sphere_mesh(0.05, center=(0.01, 0.0, 0.3), subdivisions=2)
        cams = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=40)
        ren = make_renderer()
        (depth, mask), residuals = ren.forward(_hand_over(v[None], ren), f, cams)
        d, m = to_numpy(depth), to_numpy(mask)
        g = self.vjp(ren, residuals, m, d.dtype)
        assert g.shape == (1, len(v), 3)
        # Scaling the mesh about the camera by s scales every depth by s: d(sum z)/ds = sum z.
        np.testing.assert_allclose(float((g[0] * v).sum()), float(d[m].sum()), rtol=1e-3)

    def test_vertex_gradient_matches_finite_differences(self, make_renderer):
        # A camera inside a closed sphere, vertices moved along their radii: every pixel stays
        # covered by the same surface, so depth is smooth in the vertices.
        v, f = sphere_mesh(0.05, subdivisions=2)
        v = v * np.array([1.0, 0.8, 1.2])
        cams = cube_rig([0.005, 0.01, -0.01], resolution=10)
        rng = np.random.default_rng(1)
        radial = v / np.linalg.norm(v, axis=1, keepdims=True)
        u = rng.normal(size=(len(v), 1)) * radial
        with self.float64():
            ren = make_renderer(**self.float64_options)
            depth, mask, residuals = self.render(ren, v[None], f, cams)
            assert mask.all()
            w = rng.normal(size=depth.shape)
            g = self.vjp(ren, residuals, w, depth.dtype)
            h = self.fd_step
            plus, _, _ = self.render(ren, (v + h * u)[None], f, cams)
            minus, _, _ = self.render(ren, (v - h * u)[None], f, cams)
        difference = plus.astype(np.float64) - minus.astype(np.float64)
        fd = float((w * difference).sum() / (2 * h))
        np.testing.assert_allclose(float((g[0] * u).sum()), fd, rtol=self.fd_rtol)

    # -- input checks -----------------------------------------------------------------------

    def test_rejects_faces_past_the_vertices(self, make_renderer):
        v, f = sphere_mesh(0.05, subdivisions=1)
        ren = make_renderer()
        with pytest.raises(InputError, match="face"):
            ren.forward(_hand_over(v[None], ren), f + len(v), cube_rig(np.zeros(3), resolution=8))

    @pytest.mark.parametrize("bad", ["unbatched", "2-d points"])
    def test_rejects_bad_vertices(self, make_renderer, bad):
        v, f = sphere_mesh(0.05, subdivisions=1)
        vb = v if bad == "unbatched" else v[None, :, :2]
        ren = make_renderer()
        with pytest.raises(InputError):
            ren.forward(_hand_over(np.ascontiguousarray(vb), ren), f,
                        cube_rig(np.zeros(3), resolution=8))

    def test_rejects_cameras_that_are_not_cameras(self, make_renderer):
        v, f = sphere_mesh(0.05, subdivisions=1)
        cams = cube_rig(np.zeros(3), resolution=8)
        ren = make_renderer()
        for bad in (cams.rotations, {"rotations": cams.rotations, "centers": cams.centers}):
            with pytest.raises(InputError):
                ren.forward(_hand_over(v[None], ren), f, bad)

    def test_rejects_an_unknown_option(self, make_renderer):
        with pytest.raises(InputError, match=UNKNOWN_OPTION):
            make_renderer(**{UNKNOWN_OPTION: 1})

    # -- statelessness ----------------------------------------------------------------------

    @pytest.mark.parametrize("shapes", ["different", "same"])
    def test_reentrant(self, make_renderer, shapes):
        """Two forwards in flight, VJPs in either order and repeated: each equals a fresh
        instance's single forward and VJP. "different": meshes of other vertex and face
        counts, other rigs and image sizes; "same": two meshes of one shape under two rigs of
        one shape, so that a buffer kept per shape and shared by both forwards (overwritten by
        the second, read by the first's VJP or returned as its output) is seen."""
        va, fa = sphere_mesh(0.05, subdivisions=1)
        rng = np.random.default_rng(5)
        cams_a = cube_rig([0.005, 0.0, 0.01], resolution=8)
        wa = rng.normal(size=(1, 6, 8, 8))
        if shapes == "different":
            vb, fb = sphere_mesh(0.05, subdivisions=2)
            vb = vb * np.array([1.0, 0.8, 1.2]) + np.array([0.0, 0.0, 0.25])
            cams_b = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=12, fov=40)
            wb = rng.normal(size=(1, 1, 12, 12))
        else:
            vb, fb = va * np.array([1.2, 0.9, 1.0]), fa
            cams_b = cube_rig([-0.01, 0.005, 0.0], resolution=8)
            wb = rng.normal(size=(1, 6, 8, 8))
        ren = make_renderer()
        (da, ma), ra = ren.forward(_hand_over(va[None], ren), fa, cams_a)
        (db, mb), rb = ren.forward(_hand_over(vb[None], ren), fb, cams_b)
        dtype = to_numpy(da).dtype
        gb = self.vjp(ren, rb, wb, dtype)
        ga = self.vjp(ren, ra, wa, dtype)
        ga_again = self.vjp(ren, ra, wa, dtype)
        gb_again = self.vjp(ren, rb, wb, dtype)
        for v, f, cams, w, depth, mask, gs, name in (
                (va, fa, cams_a, wa, da, ma, (ga, ga_again), "a"),
                (vb, fb, cams_b, wb, db, mb, (gb, gb_again), "b")):
            fresh = make_renderer()
            d0, m0, r0 = self.render(fresh, v[None], f, cams)
            g0 = self.vjp(fresh, r0, w, dtype)
            _assert_same(depth, d0, self.repeat_rtol, f"depth of forward {name} after the other")
            np.testing.assert_array_equal(to_numpy(mask), m0)
            for g in gs:
                _assert_same(g, g0, self.repeat_rtol, f"VJP of forward {name}")


# ============================================================================ objectives


def _images_in(images: dict[str, ObjectImages], framework: str) -> dict[str, ObjectImages]:
    return {n: ObjectImages(im.name, im.role, *(to_framework(a, framework) for a in (
        im.robot_depth, im.robot_mask, im.object_depth, im.object_mask)))
        for n, im in images.items()}


class ObjectiveContract:
    """Checks of the :class:`cablegrad.Objective` contract.

    The subclass provides the fixture ``make_objective`` returning ``(**options) ->
    Objective``. Runs on :func:`cablegrad.testing.synthetic_images` (a target and an obstacle,
    2 frames of 6 views of 5 x 5 pixels); an objective that needs other objects overrides
    :meth:`make_images`.
    """

    #: Finite-difference step in the robot depth, and the accepted errors.
    fd_step: ClassVar[float] = 1e-5
    fd_rtol: ClassVar[float] = 1e-6
    fd_atol: ClassVar[float] = 1e-9
    #: Relative difference allowed between frameworks (float32 images).
    framework_rtol: ClassVar[float] = 1e-6

    @pytest.fixture
    def make_objective(self):
        _missing_factory("ObjectiveContract", "make_objective", "(**options)")

    def make_images(self, seed: int = 0, dtype=np.float64) -> dict[str, ObjectImages]:
        """Numpy images the objective is evaluated on."""
        return synthetic_images(seed, dtype=dtype)

    # -- helpers ----------------------------------------------------------------------------

    @staticmethod
    def handed_over(objective: Objective, images: dict[str, ObjectImages]):
        """The images in the objective's framework (numpy for ``"any"``)."""
        return _images_in(images, _array_framework(type(objective)))

    def loss_value(self, objective: Objective, images) -> float:
        return float(to_numpy(objective.loss(self.handed_over(objective, images))))

    @staticmethod
    def gradients(objective: Objective, residuals: Any, g: float = 1.0) -> dict[str, np.ndarray]:
        return {n: np.asarray(to_numpy(d), np.float64)
                for n, d in objective.vjp(residuals, g).items()}

    # -- declarations and outputs -----------------------------------------------------------

    def test_declares_its_contract(self, make_objective):
        _check_declarations(make_objective(), Objective)

    def test_loss_is_a_0d_array_and_gradients_match_the_images(self, make_objective):
        obj = make_objective()
        images = self.handed_over(obj, self.make_images())
        loss, residuals = obj.forward(images)
        framework = _array_framework(type(obj))
        assert framework_of(loss) == framework, (
            f"the loss is a {type(loss).__name__}; expected a 0-d {framework} array")
        assert np.shape(to_numpy(loss)) == (), f"the loss has shape {np.shape(to_numpy(loss))}"
        assert np.isfinite(float(to_numpy(loss)))
        grads = obj.vjp(residuals, 1.0)
        assert set(grads) <= set(images), f"gradients for unknown objects {set(grads)}"
        assert grads, "the objective's loss depends on no object"
        for name, g in grads.items():
            assert framework_of(g) == framework
            assert to_numpy(g).shape == to_numpy(images[name].robot_depth).shape
        self.assert_types(obj, images, loss, grads)

    @staticmethod
    def assert_types(objective: Objective, images, loss: Any, grads: dict[str, Any]) -> None:
        """The loss and each gradient: arrays of the images' framework, on their device, of
        the robot depth's dtype."""
        depth = next(iter(images.values())).robot_depth
        framework, device, dtype = framework_of(depth), device_of(depth), to_numpy(depth).dtype
        assert to_numpy(loss).dtype == dtype, (
            f"the loss is {to_numpy(loss).dtype} for {dtype} images; it keeps their precision")
        for name, g in grads.items():
            _check_gradient_type(g, framework, device, dtype, f"{name}.robot_depth")

    def test_vjp_matches_finite_differences(self, make_objective):
        images = self.make_images()
        obj = make_objective()
        _, residuals = obj.forward(self.handed_over(obj, images))
        grads = self.gradients(obj, residuals)
        rng = np.random.default_rng(1)
        h = self.fd_step
        for name, im in images.items():
            g = grads.get(name, np.zeros(im.robot_depth.shape))
            for _ in range(8):
                idx = tuple(int(rng.integers(0, s)) for s in im.robot_depth.shape)
                values = []
                for sign in (1, -1):
                    moved = im.robot_depth.copy()
                    moved[idx] += sign * h
                    values.append(self.loss_value(obj, {**images, name: dataclasses.replace(
                        im, robot_depth=moved)}))
                fd = (values[0] - values[1]) / (2 * h)
                assert fd == pytest.approx(g[idx], rel=self.fd_rtol, abs=self.fd_atol), (
                    f"d loss / d {name}.robot_depth{idx}")

    def test_vjp_scales_with_the_cotangent(self, make_objective):
        obj = make_objective()
        _, residuals = obj.forward(self.handed_over(obj, self.make_images(2)))
        g1, g3 = self.gradients(obj, residuals, 1.0), self.gradients(obj, residuals, 3.0)
        assert set(g1) == set(g3)
        for n in g1:
            np.testing.assert_allclose(g3[n], 3 * g1[n], rtol=1e-12)

    @pytest.mark.parametrize("framework", ["numpy", "torch", "jax"])
    def test_same_result_in_every_framework(self, make_objective, framework):
        if importlib.util.find_spec(framework) is None:
            pytest.skip(f"{framework} is not installed")
        obj = make_objective()
        if type(obj).framework not in ("any", framework):
            pytest.skip(f"a {type(obj).framework} objective")
        images = self.make_images(3, dtype=np.float32)
        ref_loss, ref_res = obj.forward(self.handed_over(obj, images))
        ref_grads = self.gradients(obj, ref_res)
        loss, residuals = obj.forward(_images_in(images, framework))
        grads = obj.vjp(residuals, 1.0)
        assert framework_of(loss) == framework
        assert float(to_numpy(loss)) == pytest.approx(float(to_numpy(ref_loss)),
                                                      rel=self.framework_rtol)
        assert set(grads) == set(ref_grads)
        self.assert_types(obj, _images_in(images, framework), loss, grads)
        for n, g in grads.items():
            np.testing.assert_allclose(to_numpy(g), ref_grads[n], rtol=self.framework_rtol)

    # -- input checks -----------------------------------------------------------------------

    def test_rejects_an_unknown_option(self, make_objective):
        with pytest.raises(InputError, match=UNKNOWN_OPTION):
            make_objective(**{UNKNOWN_OPTION: 1})

    # -- statelessness ----------------------------------------------------------------------

    def test_reentrant(self, make_objective):
        """Two forwards in flight on images of one shape (so that a buffer kept per shape and
        shared by both is seen), VJPs in either order and repeated: each equals a fresh
        instance's single forward and VJP."""
        images_a, images_b = self.make_images(0), self.make_images(1)
        obj = make_objective()
        la, ra = obj.forward(self.handed_over(obj, images_a))
        lb, rb = obj.forward(self.handed_over(obj, images_b))
        gb = self.gradients(obj, rb, 2.0)
        ga = self.gradients(obj, ra, 1.0)
        ga_again = self.gradients(obj, ra, 1.0)
        gb_again = self.gradients(obj, rb, 2.0)
        for images, loss, g_scale, gs, name in ((images_a, la, 1.0, (ga, ga_again), "a"),
                                                (images_b, lb, 2.0, (gb, gb_again), "b")):
            fresh = make_objective()
            l0, r0 = fresh.forward(self.handed_over(fresh, images))
            g0 = self.gradients(fresh, r0, g_scale)
            assert float(to_numpy(loss)) == pytest.approx(float(to_numpy(l0)), rel=1e-12)
            for g in gs:
                assert set(g) == set(g0), f"VJP of forward {name} names other objects"
                for n in g0:
                    np.testing.assert_allclose(g[n], g0[n], rtol=1e-12,
                                               err_msg=f"VJP of forward {name}, object {n}")
