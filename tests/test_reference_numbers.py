"""Losses and gradients equal, to rounding, what the code gave before the stateless-stage
redesign. ``tests/data/reference_numbers.json`` was written by the pre-redesign code (one
evaluation per entry: shipped scenes, every simulator x renderer pair, the fused path, and one
keyframed case); these tests recompute each entry with today's code.

A reference point must not sit on a coverage edge: under hard coverage the loss jumps where a
pixel centre crosses a triangle edge, and a point on such an edge gives one side on one machine
and the other side on another (float rounding decides). The four quick-variant entries were
first recorded at equal pull ratios on every cable, where the robots' symmetry put pixel centres
exactly on edges: the Egg entry's loss moved by 7.57e-5 relative under a 1e-6 relative change of
p, and a CI machine gave that other side. They were re-recorded on 2026-12-21 with the
pre-redesign code (commit 991c469, run from a ``git archive`` copy) at asymmetric pull ratios
``0.05 (1 + 0.4 sin(1.7 i + 0.3))`` (i the flat index), where today's code gives the same losses
bit for bit and the gradients to 4e-6. ``test_reference_point_is_off_coverage_edges`` keeps every
entry off edges.

The quick entries of scenes whose shipped objective changed on purpose (issue 29: the
``unseen_gap`` option, docs/experiments.md) were re-recorded with today's code at the same pull
ratios, deliberately, since their loss is a different function: ``cylinder-quick`` and
``reach-quick``; then ``egg-quick`` and ``avoid-quick`` (``unseen_gap = 10`` with ``seen_gap =
"clipped"``), whose loss changed (0.0046654 -> 7.5867, 5.849e-5 -> 0.24471) but whose gradient
did not, as that form predicts under hard coverage: the re-recorded gradients differ from the
old ones by at most 1.2e-6 of their largest component (float rounding of the sums).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import framework_available
from cablegrad.plugin.registry import registered

REFERENCE = json.loads((Path(__file__).parent / "data" / "reference_numbers.json").read_text())


def _installed(entry) -> bool:
    for kind, name in (("simulators", entry["simulator"]), ("renderers", entry["renderer"])):
        cls = registered(kind).get(name)
        if cls is None or not framework_available(cls.framework):
            return False
    return True


def _params():
    out = []
    for key, entry in REFERENCE.items():
        marks = [pytest.mark.slow] if entry["variant"] else []
        if not _installed(entry):
            marks.append(pytest.mark.skip(reason=f"{entry['simulator']} or "
                                                 f"{entry['renderer']} not installed"))
        out.append(pytest.param(key, marks=marks, id=key))
    return out


_SCENES: dict = {}


def _pipeline(entry):
    scene_key = (entry["scene"].removesuffix(f"-{entry['variant']}"), entry["variant"])
    if scene_key not in _SCENES:
        _SCENES[scene_key] = cg.load_scene(*scene_key)
    return cg.Pipeline(_SCENES[scene_key], simulator=entry["simulator"],
                       renderer=entry["renderer"], fused=entry["path"] == "fused")


def _gradient_tolerance(entry) -> float:
    """Relative to the gradient's largest component. float32 rollouts: 1e-5. The quick
    variants' rollouts are thousands of steps with hard coverage: there a 1e-6 relative change
    of p moves the gradient by up to 1.9e-4 of its largest component (measured on all four,
    2026-12-21) while the loss moves by at most 4e-7, so rounding that differs between
    machines can move the gradient by about that much."""
    return 1e-3 if entry["variant"] else 1e-5


@pytest.mark.parametrize("key", _params())
def test_loss_and_gradient_unchanged(key):
    entry = REFERENCE[key]
    ev = _pipeline(entry).evaluate(np.array(entry["p"]), path=entry["path"])
    assert ev.path == entry["path"]
    assert ev.loss == pytest.approx(entry["loss"], rel=1e-6, abs=1e-12)
    want = np.array(entry["grad"])
    tol = _gradient_tolerance(entry)
    np.testing.assert_allclose(ev.grad, want, rtol=tol, atol=tol * np.abs(want).max())


@pytest.mark.parametrize("key", [k for k in _params() if REFERENCE[k.values[0]]["path"] != "fused"])
def test_reference_point_is_off_coverage_edges(key):
    """Rounding-sized changes of p leave the loss within the comparison's tolerance: the
    entry is not on a coverage edge (module docstring), so every machine sees the same side. The
    fused entries share their forward with a generic twin and are left out."""
    entry = REFERENCE[key]
    pipe = _pipeline(entry)
    p = np.array(entry["p"])
    for step in (1e-6, -1e-6):
        loss = pipe.evaluate(p * (1 + step), grad=False, path="generic").loss
        assert loss == pytest.approx(entry["loss"], rel=1e-6, abs=1e-12), (key, step)
