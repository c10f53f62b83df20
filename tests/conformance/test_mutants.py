"""Mutation tests of the conformance kit: deliberately broken copies of a correct backend, each of
which the kit must fail.

The mutants are made from the source of a correct backend by exact text replacements (each
replaced text must occur exactly once, so a mutant cannot go stale silently when the source
changes): the walkthrough renderer of docs/plugins.md (tests/thirdparty_renderer), and small
doubles of a simulator and an objective (tests/conformance/doubles). Each mutant names the
contract test that catches it. The unit test runs, per stage, the correct backend and every
mutant through the tests that are to catch them, in one pytest subprocess, and asserts that the
correct backend passes each of those tests and every mutant fails its own; the slow test runs
the whole kit on every renderer and objective mutant and asserts that each fails at least one
check, its own among them, and that the correct backend of every stage passes every check.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PLUGIN = "cablegrad.testing.pytest_plugin"


@dataclass(frozen=True)
class Mutant:
    """A broken copy of a correct backend.

    - `name`: a Python identifier, the mutant's module and test class name.
    - `bug`: what is wrong, as a plugin author could get it wrong.
    - `edits`: ``(old, new)`` text replacements applied to the correct source.
    - `caught_by`: the contract test (``test_name[params]``) that must fail on it.
    """

    name: str
    bug: str
    edits: tuple[tuple[str, str], ...]
    caught_by: str


def mutate(source: str, edits: tuple[tuple[str, str], ...], name: str) -> str:
    for old, new in edits:
        count = source.count(old)
        assert count == 1, f"mutant {name}: the text to replace occurs {count} times: {old!r}"
        source = source.replace(old, new)
    return source


_RETURN = "        return (depth.detach(), mask.reshape(shape)), (v, depth)\n"
_VJP_RESIDUALS = "        v, depth = residuals\n"
_HIT = ("            hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= cameras.near) \\\n"
        "                & (t <= cameras.far)\n")

RENDERER_MUTANTS = (
    Mutant("cull_negative", "back-face culling: triangles of negative screen winding dropped",
           (("ok = det.abs() > 1e-30", "ok = det > 1e-30"),),
           "test_depth_matches_a_ray_caster[interior-outward-as-built]"),
    Mutant("cull_positive", "back-face culling of the other winding",
           (("ok = det.abs() > 1e-30", "ok = det < -1e-30"),),
           "test_depth_matches_a_ray_caster[interior-outward-mirrored]"),
    Mutant("no_clip_planes", "no near-plane or far-plane test",
           ((_HIT, "            hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1)\n"),),
           "test_geometry_crossing_the_clip_planes[near]"),
    Mutant("no_near_plane", "no near-plane test",
           ((_HIT, "            hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) "
                   "& (t <= cameras.far)\n"),),
           "test_geometry_crossing_the_clip_planes[near]"),
    Mutant("no_far_plane", "no far-plane test",
           ((_HIT, "            hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) "
                   "& (t >= cameras.near)\n"),),
           "test_geometry_crossing_the_clip_planes[far]"),
    Mutant("numpy_vjp", "the VJP returns a numpy array from a torch renderer",
           (("        return grad\n", "        return grad.numpy()\n"),),
           "test_output_and_gradient_types[default]"),
    Mutant("float32_vjp", "the VJP is float32 where the renderer was asked for float64",
           (("        return grad\n", "        return grad.float()\n"),),
           "test_output_and_gradient_types[float64]"),
    Mutant("float32_depth", "the depth is float32 where the renderer was asked for float64",
           ((_RETURN, "        return (depth.detach().float(), mask.reshape(shape)), "
                      "(v, depth)\n"),),
           "test_output_and_gradient_types[float64]"),
    Mutant("float_mask", "the mask is a float array, not a boolean one",
           ((_RETURN, "        return (depth.detach(), mask.reshape(shape).to(dtype)), "
                      "(v, depth)\n"),),
           "test_shapes_dtypes_and_uncovered_pixels"),
    Mutant("state_on_instance", "the last forward's tape kept on the instance, read by the VJP",
           ((_RETURN, "        self._tape = (v, depth)\n"
                      "        return (depth.detach(), mask.reshape(shape)), None\n"),
            (_VJP_RESIDUALS, "        v, depth = self._tape\n")),
           "test_reentrant[different]"),
    Mutant("scratch_per_shape", "the vertices kept in a scratch buffer per image shape, shared "
                                "by forwards of one shape, and re-rendered from it by the VJP",
           (("    def forward(self, vertices, faces, cameras):\n",
             "    def forward(self, vertices, faces, cameras, _tape=False):\n"),
            (_RETURN, "        if _tape:\n"
                      "            return (depth.detach(), mask.reshape(shape)), (v, depth)\n"
                      "        buffers = self.__dict__.setdefault('_scratch', {})\n"
                      "        scratch = buffers.setdefault(shape, torch.empty_like(v))\n"
                      "        scratch.copy_(v.detach())\n"
                      "        return (depth.detach(), mask.reshape(shape)), "
                      "(scratch, faces, cameras)\n"),
            (_VJP_RESIDUALS, "        _, (v, depth) = self.forward(*residuals, _tape=True)\n")),
           "test_reentrant[same]"),
    Mutant("output_per_shape", "the depth written into an output buffer per shape, which the "
                               "next forward of that shape overwrites",
           ((_RETURN, "        buffers = self.__dict__.setdefault('_out', {})\n"
                      "        out = buffers.setdefault(tuple(depth.shape),\n"
                      "                                 torch.empty_like(depth))\n"
                      "        out.copy_(depth.detach())\n"
                      "        return (out, mask.reshape(shape)), (v, depth)\n"),),
           "test_reentrant[same]"),
    Mutant("transposed", "images transposed (rows and columns swapped)",
           (("depth = torch.where(mask, nearest, 0.0).reshape(shape)",
             "depth = torch.where(mask, nearest, 0.0).reshape(shape).transpose(-1, -2)"),),
           "test_depth_matches_a_ray_caster[exterior-outward-as-built]"),
    Mutant("first_member_only", "every batch member rendered as the first",
           (("v[:, None] - tensor(cameras.centers)", "v[:1, None] - tensor(cameras.centers)"),),
           "test_shapes_dtypes_and_uncovered_pixels"),
    Mutant("half_gradient", "a VJP term lost (half the gradient)",
           (("        return grad\n", "        return 0.5 * grad\n"),),
           "test_vertex_gradient_matches_finite_differences"),
    Mutant("no_face_check", "faces not checked against the vertices",
           (("f.min() < 0 or f.max() >= v.shape[1]", "f.min() < 0"),),
           "test_rejects_faces_past_the_vertices"),
)

_SIM_FORWARD_RETURN = "        X = to_numpy(X).copy()\n        return X, residuals\n"
_SIM_VJP_RETURN = "        return to_numpy(dp).copy()\n"

SIMULATOR_MUTANTS = (
    Mutant("state_on_instance", "the last forward's residuals kept on the instance",
           ((_SIM_FORWARD_RETURN, "        self._last = residuals\n"
                                  "        return to_numpy(X).copy(), None\n"),
            ("self._torch.vjp(residuals,", "self._torch.vjp(self._last,")),
           "test_reentrant[different]"),
    Mutant("residuals_per_shape", "the residuals kept in a slot per shape of p, shared by "
                                  "forwards of one shape",
           ((_SIM_FORWARD_RETURN, "        self.__dict__.setdefault('_slots', {})[p.shape] = "
                                  "residuals\n"
                                  "        return to_numpy(X).copy(), p.shape\n"),
            ("self._torch.vjp(residuals,", "self._torch.vjp(self._slots[residuals],")),
           "test_reentrant[same]"),
    Mutant("output_per_shape", "X written into an output buffer per shape, which the next "
                               "forward of that shape overwrites",
           ((_SIM_FORWARD_RETURN, "        out = self.__dict__.setdefault('_out', {})"
                                  ".setdefault(p.shape, np.empty(X.shape))\n"
                                  "        out[...] = to_numpy(X)\n"
                                  "        return out, residuals\n"),),
           "test_reentrant[same]"),
    Mutant("torch_vjp", "the VJP returns a torch tensor from a numpy simulator",
           ((_SIM_VJP_RETURN, "        return dp\n"),),
           "test_output_shape_framework_and_device"),
    Mutant("float32_vjp", "the VJP is float32 for a float64 rollout",
           ((_SIM_VJP_RETURN, "        return to_numpy(dp).astype(np.float32)\n"),),
           "test_output_shape_framework_and_device"),
    Mutant("keyframes_summed", "keyframe gradients summed into one (C,) gradient",
           ((_SIM_VJP_RETURN, "        dp = to_numpy(dp)\n"
                              "        return dp.sum(0) if dp.ndim == 2 else dp.copy()\n"),),
           "test_keyframed_pull_ratios"),
    Mutant("gradient_sign", "the VJP's sign flipped",
           ((_SIM_VJP_RETURN, "        return -to_numpy(dp)\n"),),
           "test_gradient_matches_finite_differences"),
    Mutant("frames_lagged", "X one frame late (the first frame repeated)",
           ((_SIM_FORWARD_RETURN, "        X = to_numpy(X).copy()\n"
                                  "        return np.concatenate([X[:1], X[:-1]]), residuals\n"),),
           "test_agrees_with_the_reference_physics[free]"),
    Mutant("batch_reversed", "a native batch returning its members in reverse order",
           (("    Options = DoubleOptions\n",
             "    Options = DoubleOptions\n    batched = True\n\n"
             "    def forward_batch(self, P):\n"
             "        X, residuals = super().forward_batch(P)\n"
             "        return X[::-1].copy(), residuals\n"),),
           "test_batch_equals_its_members[constant]"),
    Mutant("options_unchecked", "its own __init__ without the base class's option check",
           (("        super().__init__(scene, device=device, **options)\n",
             "        self.scene, self.device = scene, device\n"
             "        self.options = DoubleOptions(**{k: v for k, v in options.items() "
             "if k == 'dtype'})\n"),),
           "test_rejects_an_unknown_option"),
)

_OBJ_VJP = "        return {name: d * (g * self.options.scale) for name, d in residuals.items()}\n"
_OBJ_FORWARD_RETURN = "        return loss, depths\n"

OBJECTIVE_MUTANTS = (
    Mutant("state_on_instance", "the last images kept on the instance, read by the VJP",
           ((_OBJ_FORWARD_RETURN, "        self._last = depths\n        return loss, None\n"),
            ("for name, d in residuals.items()", "for name, d in self._last.items()")),
           "test_reentrant"),
    Mutant("residuals_per_shape", "the depths copied into a buffer per shape, shared by "
                                  "forwards of one shape",
           ((_OBJ_FORWARD_RETURN,
             "        slots = self.__dict__.setdefault('_slots', {})\n"
             "        shape = tuple(next(iter(depths.values())).shape)\n"
             "        slots[shape] = depths\n"
             "        return loss, shape\n"),
            ("for name, d in residuals.items()", "for name, d in self._slots[residuals].items()")),
           "test_reentrant"),
    Mutant("flat_loss", "the loss as a (1,) array, not a 0-d one",
           ((_OBJ_FORWARD_RETURN, "        return xp.reshape(loss, (1,)), depths\n"),),
           "test_loss_is_a_0d_array_and_gradients_match_the_images"),
    Mutant("cotangent_ignored", "the VJP ignores the cotangent g",
           (("d * (g * self.options.scale)", "d * self.options.scale"),),
           "test_vjp_scales_with_the_cotangent"),
    Mutant("numpy_gradients", "gradients handed back as numpy whatever the images' framework",
           ((_OBJ_VJP, "        import numpy as np\n\n"
                       "        return {name: np.asarray(d) * (g * self.options.scale)\n"
                       "                for name, d in residuals.items()}\n"),),
           "test_same_result_in_every_framework[torch]"),
    Mutant("float64_gradients", "gradients promoted to float64 for float32 images",
           ((_OBJ_VJP, "        from array_api_compat import array_namespace\n\n"
                       "        return {name: array_namespace(d).astype(d, "
                       "array_namespace(d).float64)\n"
                       "                * (g * self.options.scale) for name, d in "
                       "residuals.items()}\n"),),
           "test_same_result_in_every_framework[numpy]"),
    Mutant("gradient_doubled", "the 1/2 of the loss left out of the gradient",
           (("d * (g * self.options.scale)", "d * (2 * g * self.options.scale)"),),
           "test_vjp_matches_finite_differences"),
    Mutant("options_unchecked", "its own __init__ without the base class's option check",
           (("    Options = ScaleOptions\n",
             "    Options = ScaleOptions\n\n"
             "    def __init__(self, **options):\n"
             "        self.options = ScaleOptions(scale=options.get('scale', 1.0))\n"),),
           "test_rejects_an_unknown_option"),
)


@dataclass(frozen=True)
class Stage:
    """A contract, the correct backend's source and how a test class builds it."""

    contract: str
    source: Path
    fixture: str  # the factory fixture's body; {module} is the mutant's module
    attributes: str = ""


WALKTHROUGH = ROOT / "tests" / "thirdparty_renderer" / "cablegrad_bruteforce.py"
DOUBLES = ROOT / "tests" / "conformance" / "doubles"

STAGES = {
    "renderer": (Stage("RendererContract", WALKTHROUGH,
                       "def make_renderer(self):\n"
                       "        return lambda **options: {module}.BruteForceRenderer("
                       "device='cpu', **options)",
                       "    float64_options = {'dtype': 'float64'}\n"), RENDERER_MUTANTS),
    "simulator": (Stage("SimulatorContract", DOUBLES / "simulator_double.py",
                        "def make_simulator(self):\n"
                        "        return lambda scene, **options: {module}.NumpySimulator("
                        "scene, **options)"), SIMULATOR_MUTANTS),
    "objective": (Stage("ObjectiveContract", DOUBLES / "objective_double.py",
                        "def make_objective(self):\n"
                        "        return {module}.Squares"), OBJECTIVE_MUTANTS),
}


def write_suite(tmp_path: Path, stage: Stage, mutants) -> None:
    """The correct backend (module and class ``correct``) and every mutant, each as a module
    and a test class of the contract, in `tmp_path`."""
    source = stage.source.read_text()
    (tmp_path / "pytest.ini").write_text("[pytest]\npythonpath = .\n")
    lines = ["import pytest", "", f"from cablegrad.testing import {stage.contract}", ""]
    for name, text in [("correct", source)] + [(m.name, mutate(source, m.edits, m.name))
                                               for m in mutants]:
        (tmp_path / f"backend_{name}.py").write_text(text)
        lines += [f"import backend_{name}", "", "",
                  f"class Test_{name}({stage.contract}):", stage.attributes.rstrip("\n") or
                  "    pass", "", "    @pytest.fixture",
                  "    " + stage.fixture.format(module=f"backend_{name}"), ""]
    (tmp_path / "test_suite.py").write_text("\n".join(lines) + "\n")


def run_suite(tmp_path: Path, *args: str) -> dict[str, dict[str, str]]:
    """``{class: {test id: outcome}}`` of a pytest run of the suite (only the kit's plugin)."""
    env = {**os.environ, "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    command = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-p", PLUGIN, "-rA",
               "-q", *(args or ["test_suite.py"])]
    result = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True)
    outcomes: dict[str, dict[str, str]] = {}
    for outcome, cls, test in re.findall(
            r"^(PASSED|FAILED|ERROR) test_suite\.py::Test_(\w+)::(\S+)", result.stdout, re.M):
        outcomes.setdefault(cls, {})[test] = outcome
    assert outcomes, result.stdout + result.stderr
    return outcomes


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_every_mutant_fails_the_check_meant_to_catch_it(tmp_path, stage):
    spec, mutants = STAGES[stage]
    write_suite(tmp_path, spec, mutants)
    # Each mutant through its own check, and the correct backend through each of those checks.
    checks = sorted({m.caught_by for m in mutants})
    outcomes = run_suite(tmp_path, *[f"test_suite.py::Test_correct::{c}" for c in checks],
                         *[f"test_suite.py::Test_{m.name}::{m.caught_by}" for m in mutants])
    for m in mutants:
        assert outcomes["correct"].get(m.caught_by) == "PASSED", (
            f"the correct {stage} does not pass {m.caught_by}: {outcomes['correct']}")
        assert outcomes.get(m.name, {}).get(m.caught_by) == "FAILED", (
            f"{stage} mutant {m.name!r} ({m.bug}) is not caught by {m.caught_by}: "
            f"{outcomes.get(m.name)}")


#: The stages whose mutants the slow test runs through the whole kit. A simulator's whole kit
#: takes about a minute of CPU (rollouts of 100 to 1000 steps), so its mutants run only their own
#: checks (above) and the whole kit runs on the correct double alone.
WHOLE_KIT_MUTANTS = ("renderer", "objective")


@pytest.mark.slow
@pytest.mark.parametrize("stage", sorted(STAGES))
def test_the_whole_kit_passes_the_correct_backend_and_fails_every_mutant(tmp_path, stage):
    spec, mutants = STAGES[stage]
    write_suite(tmp_path, spec, mutants)
    whole = stage in WHOLE_KIT_MUTANTS
    outcomes = run_suite(tmp_path, *([] if whole else ["test_suite.py::Test_correct"]))
    correct = outcomes["correct"]
    assert set(correct.values()) == {"PASSED"}, correct
    if not whole:
        return
    missed = []
    for m in mutants:
        failed = sorted(t for t, o in outcomes.get(m.name, {}).items() if o != "PASSED")
        print(f"{stage} mutant {m.name}: fails {', '.join(failed)}")
        if m.caught_by not in failed:
            missed.append(f"{m.name} ({m.bug}) is not caught by {m.caught_by}; fails {failed}")
    assert not missed, "\n".join(missed)


def test_mutant_names_are_unique_identifiers():
    for _, mutants in STAGES.values():
        names = [m.name for m in mutants]
        assert len(set(names)) == len(names) and all(n.isidentifier() for n in names)


def mutant_table() -> str:
    """The Markdown table of every mutant that docs/plugins.md holds."""
    rows = ["| stage | mutant | the bug | caught by |", "| --- | --- | --- | --- |"]
    for stage in ("renderer", "simulator", "objective"):
        rows += [f"| {stage} | `{m.name}` | {m.bug} | `{m.caught_by}` |"
                 for m in STAGES[stage][1]]
    return "\n".join(rows)


def test_docs_list_every_mutant():
    doc = (ROOT / "docs" / "plugins.md").read_text()
    assert mutant_table() in doc, (
        "docs/plugins.md's table of mutants differs from tests/conformance/test_mutants.py; "
        "the table is:\n" + mutant_table())
