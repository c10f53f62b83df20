"""The real backends on a CUDA device: every simulator x renderer pair of the reference physics
agrees with itself on the CPU, with finite differences, and batched with its members alone.

Skipped on machines without CUDA (CI has none): run these on a GPU machine with
``python -m pytest tests/test_cuda.py`` (docs/benchmarks.md says how they were run). The
conformance kit runs on CUDA too with ``CABLEGRAD_TEST_DEVICE=cuda:0 python -m pytest
tests/conformance``.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.chain.gradcheck import gradcheck, relative_difference
from cablegrad.frameworks import cuda_available
from cablegrad.plugin.registry import framework_available, registered

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not cuda_available(), reason="needs a CUDA device")]


def real(kind):
    return sorted(n for n, c in registered(kind).items() if not n.startswith("test-")
                  and framework_available(getattr(c, "framework", "numpy"))
                  and getattr(c, "physics", "cablegrad") == "cablegrad")


PAIRS = list(itertools.product(real("simulators"), real("renderers")))


@pytest.fixture(scope="module")
def scene():
    return cg.load_scene("gradcheck")


@pytest.mark.parametrize("pair", PAIRS)
def test_pair_on_cuda_equals_the_cpu(scene, pair):
    p = np.array([0.3, 0.2])
    on = {dev: cg.Pipeline(scene, simulator=pair[0], renderer=pair[1], device=dev).evaluate(p)
          for dev in ("cpu", "cuda:0")}
    assert on["cuda:0"].loss == pytest.approx(on["cpu"].loss, rel=1e-4)
    assert relative_difference(on["cuda:0"].grad, on["cpu"].grad) < 1e-3


def test_pairs_on_cuda_agree_and_match_finite_differences(scene):
    result = gradcheck(scene, simulators=sorted({s for s, _ in PAIRS}),
                       renderers=sorted({r for _, r in PAIRS}), fd=True, device="cuda:0")
    assert np.abs(np.array([q["grad"] for q in result["pairs"]])).max() > 0
    assert result["pair_rel_diff"] < 1e-3, result
    assert result["fd_rel_diff"] < 1e-2, result


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("keyframes", [1, 3])
def test_batch_on_cuda_equals_its_members(scene, pair, keyframes):
    pipe = cg.Pipeline(scene, simulator=pair[0], renderer=pair[1], device="cuda:0",
                       fused=False)
    rng = np.random.default_rng(keyframes)
    P = rng.uniform(0, 0.4, (3, keyframes, 2) if keyframes > 1 else (3, 2))
    P[1] = 0.0
    batch = pipe.evaluate_batch(P)
    for b in range(3):
        alone = pipe.evaluate(P[b])
        assert batch.losses[b] == pytest.approx(alone.loss, rel=1e-5, abs=1e-12)
        np.testing.assert_allclose(batch.grads[b], alone.grad, rtol=1e-4,
                                   atol=1e-5 * np.abs(alone.grad).max())
