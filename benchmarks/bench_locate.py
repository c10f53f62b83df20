"""Locating via points in the rest mesh: 5,000 points in the paper's short trunk (2716 nodes,
10,368 tetrahedra), and the whole embedding of 5,000 via points as cables.

Run: ``python -m pytest benchmarks/bench_locate.py --benchmark-only``. Target: under 2 s for
5,000 points (``TetMesh.locate`` queries a k-d tree of element centroids for the candidate
elements of every point at once; the search of every element per point that it replaced took
about 5 s for 5,000 points on this mesh). ``extra_info["located"]`` counts the points inside
the mesh. The k-d tree is built in the first round and reused, as one scene's cables share it.
"""

from __future__ import annotations

import numpy as np
import pytest

from cablegrad.scene.cables import Cable, build_cable_model
from cablegrad.scene.generators import trunk
from cablegrad.scene.mesh import TetMesh

POINTS = 5000


@pytest.fixture(scope="module")
def mesh() -> TetMesh:
    m = trunk("short", resolution=1.0).mesh
    return TetMesh(m.nodes, m.tets, m.source)


def test_locate_5000_points(benchmark, mesh):
    rng = np.random.default_rng(0)
    # Half at random in the bounding box (many outside), half at element centroids (inside).
    lo, hi = mesh.nodes.min(0), mesh.nodes.max(0)
    pts = np.concatenate([rng.uniform(lo, hi, (POINTS // 2, 3)),
                          mesh.nodes[mesh.tets[rng.integers(0, mesh.num_tets, POINTS // 2)]]
                          .mean(1)])
    index, _ = benchmark(mesh.locate, pts)
    benchmark.extra_info["located"] = int((index >= 0).sum())
    assert_under_two_seconds(benchmark)


def test_embed_5000_via_points(benchmark, mesh):
    # 100 cables of 50 via points each, at distinct element centroids.
    rng = np.random.default_rng(1)
    tets = rng.choice(mesh.num_tets, POINTS, replace=False)
    centres = mesh.nodes[mesh.tets[tets]].mean(1)
    cables = [Cable(f"c{i}", centres[50 * i:50 * (i + 1)]) for i in range(POINTS // 50)]
    model = benchmark(build_cable_model, mesh, cables, "transpose")
    assert model.num_vias == POINTS and (model.via_tets >= 0).all()
    assert_under_two_seconds(benchmark)


def assert_under_two_seconds(benchmark):
    """The target (5,000 via points in under 2 s), where timings exist: with
    --benchmark-disable the call runs once untimed and there are no stats."""
    if benchmark.stats is not None:
        assert benchmark.stats.stats.mean < 2.0
