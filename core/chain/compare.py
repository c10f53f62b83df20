"""Cross-simulator agreement: run several simulator plugins on one scene and compare them.

A plugin author checks a new simulator against the built-ins with
``cablegrad simcheck SCENE --simulators mine,torch`` or :func:`compare_simulators`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.errors import InputError
from cablegrad.frameworks import to_numpy


def compare_simulators(scene, names=None, p=None, *, device: str = "cpu", seed: int = 0,
                       options: dict[str, dict] | None = None) -> dict[str, Any]:
    """Run the same rollout and the same gradient on several simulators.

    **Arguments:**

    - `scene`: a :class:`cablegrad.Scene`.
    - `names`: simulator names (default: every registered simulator whose framework is
      installed); at least two.
    - `p`: pull ratios ``(C,)`` or ``(K, C)`` (default: 0.5 for every cable, constant).
    - `device`: where every simulator runs.
    - `seed`: seeds the random weights ``w`` of the test loss ``l = sum(w * X)``.
    - `options`: per-simulator construction options, ``{name: {option: value}}``.

    **Returns:** a JSON-ready dict: ``simulators``, ``p``, ``frame_times``,
    ``max_position_difference_per_frame`` (m, the largest node distance over all simulator pairs
    at each frame), ``max_position_difference``, ``gradients`` (``dl/dp`` per simulator),
    ``max_relative_gradient_difference`` (over pairs, relative to the largest gradient entry)
    and ``pairs`` (the same numbers for each pair).
    """
    from cablegrad.plugin.registry import framework_available, registered, simulator

    if names is None:
        names = [n for n, cls in registered("simulators").items()
                 if framework_available(getattr(cls, "framework", "numpy"))]
    names = list(names)
    if len(names) < 2:
        raise InputError(f"compare_simulators needs at least two simulators, got {names}; "
                         f"install or register another (see `cablegrad plugins`)")
    C = scene.num_cables
    p = np.full(C, 0.5) if p is None else np.asarray(to_numpy(p), dtype=np.float64)
    options = options or {}
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((len(scene.simulation.frame_times), scene.robot.num_nodes, 3))
    positions, grads = {}, {}
    for name in names:
        sim = simulator(name, scene, device=device, **options.get(name, {}))
        X, residuals = sim.forward(p)
        X = np.asarray(to_numpy(X), dtype=np.float64)
        positions[name] = X
        grads[name] = np.asarray(to_numpy(sim.vjp(residuals, w.astype(X.dtype))),
                                 dtype=np.float64)
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            dist = np.linalg.norm(positions[a] - positions[b], axis=-1).max(axis=1)
            scale = max(np.abs(grads[a]).max(), np.abs(grads[b]).max(), 1e-300)
            pairs.append({"simulators": [a, b],
                          "max_position_difference_per_frame": dist.tolist(),
                          "max_relative_gradient_difference":
                              float(np.abs(grads[a] - grads[b]).max() / scale)})
    per_frame = np.max([q["max_position_difference_per_frame"] for q in pairs], axis=0)
    return {
        "scene": scene.name,
        "simulators": names,
        "device": device,
        "p": p.tolist(),
        "frame_times": scene.simulation.frame_times.tolist(),
        "max_position_difference_per_frame": per_frame.tolist(),
        "max_position_difference": float(per_frame.max()),
        "gradients": {n: g.tolist() for n, g in grads.items()},
        "max_relative_gradient_difference": max(q["max_relative_gradient_difference"]
                                                for q in pairs),
        "pairs": pairs,
    }
