"""The shipped experiments' optimizer settings: multi-start works as typed (every scene bounds its
pull ratios, so ``cablegrad run cylinder --starts 8`` needs no ``--upper``), and each has the
paper's own method as a variant (constant p, plain gradient descent)."""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.run.optimize import draw_starts

EXPERIMENTS = ["reach", "avoid", "cylinder", "egg"]


@pytest.mark.parametrize("name", EXPERIMENTS)
@pytest.mark.parametrize("variant", [None, "quick", "gd"])
def test_every_variant_bounds_its_pull_ratios(name, variant):
    scene = cg.load_scene(name, variant=variant)
    upper = scene.optimizer.upper
    assert upper is not None and np.all(np.asarray(upper) > 0)
    shape = (len(scene.cables),) if scene.optimizer.keyframes == 1 else \
        (scene.optimizer.keyframes, len(scene.cables))
    starts = draw_starts(shape, 8, upper, seed=0)
    assert starts.shape == (8, *shape)
    assert np.all(starts[0] == 0) and np.all((starts >= 0) & (starts <= upper))
    assert len({tuple(s.ravel()) for s in starts}) == 8


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_the_papers_method_is_a_variant(name):
    opt = cg.load_scene(name, variant="gd").optimizer
    assert (opt.method, opt.keyframes) == ("gd", 1)
