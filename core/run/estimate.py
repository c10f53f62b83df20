"""``cablegrad run SCENE --estimate``: the expected time of one optimisation iteration (forward
and backward) from a few timed steps, without optimising.

The scene's rollout is shortened to `steps` and then `3 * steps` steps with one loss frame at
the end (same mesh, material, time step, cameras and plugins); one warm-up evaluation (kernel
compilation, first-call allocation) is timed on its own and left out. The simulator's cost per
step is the slope between the two lengths (forward plus backward), its fixed cost the intercept;
the renderer's and objective's cost per frame come from the one-frame evaluations. The estimate
of one iteration at the scene's own length is ``fixed + per_step * steps + per_frame * frames``.

A multi-start run (``starts > 1``) evaluates every start in one batched rollout per iteration,
so the timed evaluations are batches of that many members (:meth:`Pipeline.forward_batch` and
``vjp_batch``): what a batch costs depends on the simulator (a native batch on a GPU costs
little more than one member, Warp's on a CPU about one member each, a looped one exactly that).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np


def _shortened(scene, steps: int):
    sim = scene.simulation
    duration = steps * sim.dt
    return dataclasses.replace(scene, simulation=dataclasses.replace(
        sim, duration=duration, frame_times=np.array([duration])))


def _timed(pipe, p, starts: int) -> dict:
    t0 = time.perf_counter()
    if starts > 1:
        _, res = pipe.forward_batch(np.broadcast_to(p, (starts,) + p.shape).copy())
        pipe.vjp_batch(res)
    else:
        _, res = pipe.forward(p)
        pipe.vjp(res)
    tm = dict(res.timings)
    tm["wall"] = time.perf_counter() - t0
    return tm


def estimate(scene, *, simulator: str | None = None, renderer: str | None = None,
             objective: str | None = None, device: str | None = None, steps: int = 40,
             repeats: int = 2, starts: int | None = None) -> dict:
    """Time a few steps of `scene`'s pipeline and extrapolate to one full iteration.

    **Arguments:**

    - `scene`: the loaded scene (variant applied).
    - `simulator`, `renderer`, `objective`, `device`: as for :class:`cablegrad.Pipeline`.
    - `steps`: the shorter timed rollout (the longer one has ``3 * steps``).
    - `repeats`: timed evaluations per length (the fastest counts).
    - `starts`: starting points evaluated together each iteration (default: the scene's
      ``[optimizer] starts``); above 1 every timed evaluation is a batch of that many.

    **Returns:** a dict: ``warmup_s`` (the first evaluation, compilation included),
    ``sim_per_step_s``, ``sim_fixed_s``, ``render_per_frame_s`` (renderer and objective, forward
    and backward), ``steps``, ``frames``, ``simulate_s``, ``render_s``, ``iteration_s`` (the
    estimate), ``iterations`` and ``run_s`` (the scene's iteration count times the estimate),
    ``starts``, and the plugin names and device.

    **Raises:** :class:`cablegrad.InputError` for `starts` not a whole number >= 1, or a batch
    of `starts` members above the memory budget.
    """
    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.errors import InputError

    starts = scene.optimizer.starts if starts is None else starts
    if isinstance(starts, bool) or not isinstance(starts, int | np.integer) or starts < 1:
        raise InputError(f"starts must be a whole number >= 1, got {starts!r}")
    starts = int(starts)
    if starts > 1:
        from cablegrad.scene.sizes import check_batch

        check_batch(scene, starts)   # at the scene's own length, before any timing

    sim = scene.simulation
    full_steps = max(1, int(round(sim.duration / sim.dt)))
    frames = len(sim.frame_times)
    keys = scene.optimizer.keyframes
    timings = {}
    names = {}
    for n in (steps, 3 * steps):
        short = _shortened(scene, n)
        pipe = Pipeline(short, simulator=simulator, renderer=renderer, objective=objective,
                        device=device)
        names = dict(pipe.names)
        p = np.full((keys, pipe.num_cables), 0.1) if keys > 1 else np.full(pipe.num_cables, 0.1)
        if not timings:
            timings["warmup"] = _timed(pipe, p, starts)["wall"]
        runs = [_timed(pipe, p, starts) for _ in range(repeats)]
        timings[n] = min(runs, key=lambda t: t["wall"])
    a, b = timings[steps], timings[3 * steps]
    sim_a = a["simulate"] + a["backward_simulate"]
    sim_b = b["simulate"] + b["backward_simulate"]
    per_step = max(0.0, (sim_b - sim_a) / (2 * steps))
    fixed = max(0.0, sim_a - per_step * steps)
    per_frame = (a["render"] + a["objective"] + a["backward_render"] + a["backward_objective"])
    simulate = fixed + per_step * full_steps
    render = per_frame * frames
    iteration = simulate + render
    iterations = int(scene.optimizer.iterations)
    return {"scene": scene.name, "device": str(pipe.device), **names,
            "warmup_s": timings["warmup"], "sim_per_step_s": per_step, "sim_fixed_s": fixed,
            "render_per_frame_s": per_frame, "steps": full_steps, "frames": frames,
            "simulate_s": simulate, "render_s": render, "iteration_s": iteration,
            "iterations": iterations, "run_s": iteration * iterations,
            "timed_steps": [steps, 3 * steps], "starts": starts}


def format_estimate(e: dict) -> str:
    """The estimate as the lines ``cablegrad run --estimate`` prints."""
    def hms(s):
        return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"

    batch = (f"; {e['starts']} starts, timed as one batch of {e['starts']}"
             if e.get("starts", 1) > 1 else "")
    return "\n".join([
        f"estimate for {e['scene']}: {e.get('simulator', '?')} simulator, "
        f"{e.get('renderer', '?')} renderer, device {e['device']}{batch}",
        f"  warm-up (compilation, first call; not counted): {e['warmup_s']:.2f} s",
        f"  simulator, forward + backward: {e['sim_per_step_s'] * 1e3:.3f} ms per step x "
        f"{e['steps']} steps + {e['sim_fixed_s']:.3f} s = {hms(e['simulate_s'])} "
        f"(timed on {e['timed_steps'][0]} and {e['timed_steps'][1]} steps)",
        f"  rendering and objective, forward + backward: {e['render_per_frame_s']:.3f} s per "
        f"frame x {e['frames']} frames = {hms(e['render_s'])}",
        f"  expected time per iteration: {hms(e['iteration_s'])}; "
        f"{e['iterations']} iterations: {hms(e['run_s'])}",
    ])
