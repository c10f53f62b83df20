"""The conformance kit run on the brute-force renderer, and its registration."""

import pytest
from cablegrad_bruteforce import BruteForceRenderer

import cablegrad as cg
from cablegrad.testing import RendererContract


class TestBruteForceRenderer(RendererContract):
    float64_options = {"dtype": "float64"}  # for the finite differences

    @pytest.fixture
    def make_renderer(self):
        return lambda **options: BruteForceRenderer(device="cpu", **options)


def test_found_through_the_entry_point():
    assert "bruteforce" in cg.plugins()["renderers"]
    assert isinstance(cg.renderer("bruteforce"), BruteForceRenderer)
