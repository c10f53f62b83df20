"""The kit's smooth-coverage gradient check fails a renderer whose smooth VJP is wrong.

The walkthrough renderer the other mutants are made from renders hard coverage only, so these
mutants wrap the built-in PyTorch rasterizer, whose smooth coverage is correct, and break only
how its VJP uses the coverage cotangent.
"""

from __future__ import annotations

import pytest

from cablegrad.testing import RendererContract

pytest.importorskip("torch")


def _torch_renderer():
    from cablegrad.plugin import registry

    return registry.lookup("renderers", "torch")


def _mutant(kind: str):
    base = _torch_renderer()

    class Mutant(base):
        def vjp(self, residuals, d_depth, d_coverage=None):
            if kind == "coverage_dropped":
                d_coverage = None
            elif kind == "coverage_scaled":     # 10 % off: a mis-weighted term
                d_coverage = d_coverage * 0.9
            elif kind == "coverage_sign":
                d_coverage = -d_coverage
            return super().vjp(residuals, d_depth, d_coverage)

    Mutant.__name__ = f"Torch_{kind}"
    return Mutant


def _check(renderer_class):
    kit = RendererContract()
    kit.float64_options = {"dtype": "float64"}
    kit.test_smooth_gradient_matches_finite_differences(
        lambda **options: renderer_class(device="cpu", **options))


def test_the_correct_renderer_passes():
    _check(_torch_renderer())


@pytest.mark.parametrize("kind", ["coverage_dropped", "coverage_scaled", "coverage_sign"])
def test_a_wrong_coverage_vjp_fails(kind):
    with pytest.raises(AssertionError, match="smooth-coverage VJP"):
        _check(_mutant(kind))
