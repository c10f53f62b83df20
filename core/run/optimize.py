"""Gradient-based optimisation of the pull ratios, writing a run folder complete after every
iteration (see docs/running.md for its layout).

The paper's method is plain gradient descent from p = 0 with p clipped at 0 after every step;
Adam and bounded L-BFGS (``lbfgs``, for smooth coverage, :func:`_lbfgs_step`) are options.
Each iteration appends one line to ``log.jsonl`` and then atomically replaces
``state.json``, so a run killed at any moment resumes (:func:`resume`, ``cablegrad run --resume
DIR``) from its last whole iteration and ends with the same result as an uninterrupted run.
"""

from __future__ import annotations

import json
import shlex
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablegrad.errors import CablegradError, InputError, SimulationError
from cablegrad.run.folder import (
    FolderExists,
    RunFailed,
    RunFolderError,
    acquire_lock,
    append_line,
    check_no_links,
    create_folder,
    inside,
    reconcile,
    write_json,
    write_text,
)
from cablegrad.run.resumable import scene_digest
from cablegrad.scene.model import OPTIMIZER_METHODS, OptimizerSettings
from cablegrad.scene.names import check_distinct, check_name
from cablegrad.scene.sizes import check_batch
from cablegrad.settings import check_table, options_dict, schema_of

METHODS = OPTIMIZER_METHODS
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
#: L-BFGS: curvature pairs kept, and the Armijo constant of its step acceptance.
LBFGS_MEMORY = 10
LBFGS_ARMIJO = 1e-4


@dataclass
class OptimizeResult:
    """The outcome of :func:`optimize`.

    **Fields:**

    - `p`: the final pull ratios (float64 numpy, ``(C,)`` or ``(K, C)``).
    - `loss`: the loss at the final `p`.
    - `history`: one dict per iteration (the lines of ``log.jsonl``).
    - `out`: the run folder.
    - `stopped`: why the loop ended: ``"iterations"`` or ``"tolerance"``.
    - `summary`: the contents of ``summary.json``.
    """

    p: np.ndarray
    loss: float
    history: list[dict] = field(default_factory=list)
    out: Path | None = None
    stopped: str = "iterations"
    summary: dict = field(default_factory=dict)


def _check_settings(method, lr, iterations, tolerance, upper, keyframes, n_cables,
                    result="last", starts=1, seed=0, max_step_halvings=None):
    # The declarations of OptimizerSettings are the ones the scene file and the command line
    # check against: one set of checks, one set of messages.
    given = {"method": method, "lr": lr, "iterations": iterations, "tolerance": tolerance,
             # A Python caller may bound p with a tuple or an array: check it as a list.
             "upper": upper if upper is None or np.ndim(upper) == 0
             else np.asarray(upper).tolist(),
             "keyframes": keyframes, "result": result, "starts": starts, "seed": seed}
    if max_step_halvings is not None:
        given["max_step_halvings"] = max_step_halvings
    check_table(schema_of(OptimizerSettings), given, "optimizer settings", error=InputError)
    if upper is not None:
        u = np.asarray(upper, dtype=np.float64)
        if u.ndim > 1 or (u.ndim == 1 and u.size != n_cables):
            raise InputError(f"optimizer settings: upper must be one number > 0 or one per "
                             f"cable ({n_cables}), got {upper!r}")
    if starts > 1 and upper is None:
        raise InputError(f"optimizer settings: starts = {starts} draws starting points inside "
                         f"[0, upper], but upper is not set; set [optimizer] upper (one number "
                         f"or one per cable: the largest pull ratio worth trying), or starts = 1")


def setting_warnings(scene, *, keyframes: int, method: str) -> list[str]:
    """What in a run's settings works but is probably not what was meant (``cablegrad run``
    warns, ``cablegrad scene check`` lists them with the scene's own warnings).

    **Returns:** one message per finding: more keyframes than time steps (keyframes closer
    than a step apart cannot act); L-BFGS on the hard-coverage loss, which jumps where a
    silhouette pixel flips, so its line search stalls (smooth coverage is continuous).
    """
    out = []
    steps = scene.simulation.num_steps
    if keyframes > steps:
        out.append(f"keyframes = {keyframes} is more than the {steps} time steps of the rollout: "
                   f"keyframes closer than one step apart cannot act; use keyframes <= {steps}")
    if method == "lbfgs" and scene.render.coverage == "hard":
        out.append("method = \"lbfgs\" with hard coverage: the loss jumps where a silhouette "
                   "pixel flips, and L-BFGS's line search needs a continuous loss; use "
                   "--coverage smooth ([render] coverage = \"smooth\") or method gd/adam")
    return out


def draw_starts(shape: tuple, starts: int, upper, seed: int) -> np.ndarray:
    """The starting points of a multi-start run: p = 0 (the paper's start) and ``starts - 1``
    points of a seeded Latin hypercube in ``[0, upper]`` (every pull ratio's range cut into
    ``starts - 1`` strata, each used once).

    **Returns:** ``(starts,) + shape`` float64.
    """
    from scipy.stats import qmc

    P = np.zeros((starts,) + tuple(shape))
    if starts > 1:
        unit = qmc.LatinHypercube(d=int(np.prod(shape)), seed=seed).random(starts - 1)
        high = np.broadcast_to(np.asarray(upper, np.float64), shape).ravel()
        P[1:] = (unit * high).reshape((starts - 1,) + tuple(shape))
    return P


def _step(method, p, grad, lr, adam, upper, loss=None):
    """One clipped step; returns the new p and the method's updated memory (the Adam moments,
    or the L-BFGS state of :func:`_lbfgs_step`, which also needs the `loss` at `p`)."""
    if method == "lbfgs":
        return _lbfgs_step(p, grad, loss, lr, adam, upper)
    if method == "gd":
        p = p - lr * grad
    else:
        b1, b2 = ADAM_BETAS
        t = adam["t"] + 1
        m = b1 * np.asarray(adam["m"]) + (1 - b1) * grad
        v = b2 * np.asarray(adam["v"]) + (1 - b2) * grad**2
        m_hat, v_hat = m / (1 - b1**t), v / (1 - b2**t)
        p = p - lr * m_hat / (np.sqrt(v_hat) + ADAM_EPS)
        adam = {"t": t, "m": m.tolist(), "v": v.tolist()}
    # The paper clips at 0 after every step: a cable can only pull.
    p = np.maximum(p, 0.0)
    if upper is not None:
        p = np.minimum(p, np.asarray(upper, dtype=np.float64))
    return p, adam


def _step_starts(method, P, grads, lr, memory, upper, losses, live: list[int]):
    """One step of every live start of a multi-start run (:func:`_step` on each one's p,
    gradient and memory); failed starts keep their p and memory."""
    P = np.array(P, np.float64)
    if method == "lbfgs":
        memory = list(memory)
        for i in live:
            P[i], memory[i] = _lbfgs_step(P[i], grads[i], losses[i], lr, memory[i], upper)
        return P, memory
    sub = {"t": memory["t"], "m": np.asarray(memory["m"])[live],
           "v": np.asarray(memory["v"])[live]}
    P[live], sub = _step(method, P[live], grads[live], lr, sub, upper)
    if method == "gd":
        return P, memory
    m, v = np.asarray(memory["m"], np.float64), np.asarray(memory["v"], np.float64)
    m[live], v[live] = sub["m"], sub["v"]
    return P, {"t": sub["t"], "m": m.tolist(), "v": v.tolist()}


def _lbfgs_step(p, grad, loss, lr, memory, upper):
    """One iteration of bounded L-BFGS with one loss evaluation per iteration.

    scipy's ``minimize(method="L-BFGS-B")`` runs its own loop, with several evaluations per
    iteration inside a line search, and cannot be stopped and resumed mid-run; a run folder
    must be complete after every evaluation. So the loop is ours and every number it needs is
    in `memory` (JSON, saved in ``state.json``): the last accepted point, its loss and
    gradient, the search direction and step, and the last ``LBFGS_MEMORY`` curvature pairs
    ``(s, y)``, whose inverse-Hessian product is scipy's :class:`scipy.optimize.
    LbfgsInvHessProduct` (the two-loop recursion). Each iteration evaluates one point: if it
    satisfies the Armijo condition it is accepted (a pair is added where ``s . y > 0``) and a
    new direction ``-H g`` is taken, projected on the bounds (components at 0 or at `upper`
    that would leave them are held; without pairs yet, ``-lr g``); otherwise the step along the
    same direction is halved from the accepted point. p stays in ``[0, upper]``.

    **Returns:** the next p to evaluate and the updated memory.
    """
    from scipy.optimize import LbfgsInvHessProduct

    p, grad = np.asarray(p, np.float64), np.asarray(grad, np.float64)
    shape = p.shape
    m = dict(memory or {})
    lower = np.zeros(shape)
    high = np.full(shape, np.inf) if upper is None else \
        np.broadcast_to(np.asarray(upper, np.float64), shape)
    accept = m.get("p") is None
    if not accept:
        slope = float(np.dot(np.ravel(m["grad"]), np.ravel(m["direction"])))
        accept = loss <= m["loss"] + LBFGS_ARMIJO * m["step"] * slope
    if accept:
        s_pairs, y_pairs = list(m.get("s", [])), list(m.get("y", []))
        if m.get("p") is not None:
            sv = (p - np.asarray(m["p"])).ravel()
            yv = (grad - np.asarray(m["grad"])).ravel()
            if float(sv @ yv) > 1e-12 * float(np.linalg.norm(sv) * np.linalg.norm(yv)):
                s_pairs, y_pairs = (s_pairs + [sv.tolist()])[-LBFGS_MEMORY:], \
                    (y_pairs + [yv.tolist()])[-LBFGS_MEMORY:]
        g = grad.ravel()
        if s_pairs:
            d = -LbfgsInvHessProduct(np.asarray(s_pairs), np.asarray(y_pairs)).matvec(g)
        else:
            d = -lr * g
        d = d.reshape(shape)
        held = ((p <= lower) & (d < 0)) | ((p >= high) & (d > 0))
        d = np.where(held, 0.0, d)
        if float(np.dot(d.ravel(), g)) >= 0:  # not a descent direction: projected gradient
            d = np.where(held, 0.0, -lr * grad)
        m = {"p": p.tolist(), "loss": float(loss), "grad": grad.tolist(),
             "direction": d.tolist(), "step": 1.0, "s": s_pairs, "y": y_pairs,
             "accepted": int(m.get("accepted", 0)) + 1}
    else:
        m = {**m, "step": m["step"] / 2}
    new = np.asarray(m["p"]) + m["step"] * np.asarray(m["direction"])
    return np.clip(new, lower, high), m


def default_out(scene_name: str) -> Path:
    """``runs/<scene>-<date>-<time>`` under the current folder (a suffix if it exists)."""
    check_name(scene_name, "scene name", "the default run folder")
    base = Path("runs") / f"{scene_name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out


def resume_command(out: Path, **options) -> str:
    """The shell command that resumes the run in `out` (options given as ``--name value``)."""
    extra = "".join(f" --{k.replace('_', '-')} {shlex.quote(str(v))}" for k, v in
                    options.items())
    return f"cablegrad run --resume {shlex.quote(str(out))}{extra}"


def _check_names(scene, default_out_used: bool, artifacts: bool) -> None:
    """Names that become file names, checked also for scenes built in Python (a scene file's
    are checked when it is read)."""
    where = f"scene {scene.name!r}" if isinstance(scene.name, str) else "scene"
    if default_out_used:
        check_name(scene.name, "scene name", where)
    if artifacts:
        for i, obj in enumerate(scene.objects):
            check_name(obj.name, "object name", f"{where}: object {i}")
        check_distinct([o.name for o in scene.objects], "object name", where)


def optimize(pipe, *, iterations: int | None = None, lr: float | None = None,
             method: str | None = None, upper=None, tolerance: float | None = None,
             out: str | Path | None = None, keyframes: int | None = None,
             result: str | None = None, starts: int | None = None, seed: int | None = None,
             max_step_halvings: int | None = None, snapshot_times=None, progress: bool = True,
             artifacts: bool = True,
             render_resolution: int | None = None, trajectory_frames: int = 24,
             cable_interval: float = 1e-3, callback=None,
             _resume: tuple | None = None, _run_info: dict | None = None) -> OptimizeResult:
    """Optimise the pull ratios of `pipe`'s scene, writing a run folder.

    **Arguments:**

    - `pipe`: a :class:`cablegrad.Pipeline`.
    - `iterations`, `lr`, `method` (``"gd"``, ``"adam"`` or ``"lbfgs"``), `upper` (one bound
      or one per cable), `tolerance` (stop when the loss changes by less between iterations;
      0: never),
      `keyframes` (1: constant p; K >= 2: K keyframes in time), `result` (``"last"``: the
      pull ratios after the last step; ``"best"``: the evaluated iterate of lowest loss),
      `starts` (multi-start: p = 0 and ``starts - 1`` points drawn inside ``[0, upper]``
      with `seed`, see :func:`draw_starts`, optimised in lockstep by one batched evaluation
      per iteration), `max_step_halvings` (how often a step whose forward fails is halved back
      toward the last good iterate before the run ends, see below): default to the scene's
      ``[optimizer]`` table.
    - `out`: the run folder (created atomically with its first state; it may exist if empty).
      Default ``runs/<scene>-<date>-<time>``.
    - `snapshot_times`: times (s) of the exterior snapshots (default: start, middle, end).
    - `progress`: show a tqdm progress bar.
    - `artifacts`: write the plots, maps, snapshots, GIF and ParaView series at the end.
    - `render_resolution`, `trajectory_frames`: size of the snapshots and GIF (default: the
      scene's ``[render] snapshot_resolution``, 256 unless set; rendered by `pipe`'s renderer),
      and the number of frames of the final trajectory (GIF and ParaView series).
    - `cable_interval`: spacing (s) of the dense rollout behind ``cables.csv`` and
      ``plots/cables.png`` (the result's cable tension and stroke).
    - `callback`: called after each iteration, once its log line and state are written, with
      the iteration's row of ``log.jsonl`` (a dict: ``iteration``, ``loss``, ``p``, ``grad``,
      ``timings``, ``path``, ``seconds``); e.g. to report progress to a sweep's scheduler.
      An exception it raises ends the run as any other failure does.

    Starts from p = 0; every step is clipped at 0 (and at `upper`). The folder is locked while
    the run goes on (docs/running.md says what a run folder guarantees). With ``starts > 1``
    each ``log.jsonl`` row holds every start (``starts``: their losses, p and gradients) and,
    at the top level, the start of lowest loss at that iteration (``start``); the result is
    the start whose final loss (``result = "last"``) or best iterate (``"best"``) is lowest,
    named in ``summary.json``'s ``starts``.

    A failed forward at a trial p (a :class:`SimulationError`: no equilibrium, a rollout that
    blows up; or a non-finite loss or gradient) does not end a single-start run: the trial is
    rejected and the step from the last good iterate halved (gd, adam: p moves to the midpoint
    of the last good p and the trial; lbfgs: its step along the search direction is halved, as
    for a failed Armijo test), at most `max_step_halvings` times. A rejected trial updates no
    optimiser state (Adam's moments hold only the gradients of evaluated iterates), is warned
    about, kept in ``state.json`` (``retry``) until the iteration succeeds and then in that
    iteration's ``log.jsonl`` row (``rejected``: each trial's p, error and seconds). Past the
    bound, or when the starting point itself fails, the run ends with the error below. (With
    ``starts > 1`` a failing start is dropped instead.)

    **Returns:** an :class:`OptimizeResult`.

    **Raises:** :class:`SimulationError` when the forward fails (or the loss or its gradient
    is not finite) at the starting point or after `max_step_halvings` halvings, naming the
    iteration, p and the cause,
    :class:`RunFailed` when anything else fails once the folder exists (disk full, the final
    evaluation, the artifacts), both after ``summary.json`` records ``failed`` and why (the run
    folder keeps the iterations before it, and :func:`resume` finishes the run once the cause is
    gone); :class:`cablegrad.run.folder.RunFolderError` when the folder cannot be created.
    """
    from cablegrad._version import __version__

    s = pipe.scene.optimizer
    method = s.method if method is None else method
    lr = s.lr if lr is None else lr
    iterations = s.iterations if iterations is None else iterations
    tolerance = s.tolerance if tolerance is None else tolerance
    upper = s.upper if upper is None else upper
    keyframes = s.keyframes if keyframes is None else keyframes
    result = s.result if result is None else result
    starts = s.starts if starts is None else starts
    seed = s.seed if seed is None else seed
    max_step_halvings = s.max_step_halvings if max_step_halvings is None else max_step_halvings
    if render_resolution is None:
        render_resolution = pipe.scene.render.snapshot_resolution
    n_cables = pipe.num_cables
    _check_settings(method, lr, iterations, tolerance, upper, keyframes, n_cables, result,
                    starts, seed, max_step_halvings)
    if starts > 1:
        check_batch(pipe.scene, starts)   # before the run folder, not at iteration 0
    if _resume is None:
        # What `cablegrad scene check` warns about, a run does not pass in silence.
        from cablegrad.errors import SceneWarning

        for message in pipe.scene.model_warnings() + setting_warnings(
                pipe.scene, keyframes=keyframes, method=method):
            warnings.warn(message, SceneWarning, stacklevel=2)
    if snapshot_times is None:
        duration = pipe.scene.simulation.duration
        snapshot_times = [0.0, duration / 2, duration]

    if _resume is not None:
        out, lock, info, state, history = _resume
    else:
        scene = pipe.scene
        _check_names(scene, out is None, artifacts)
        shape = (n_cables,) if keyframes == 1 else (keyframes, n_cables)
        p0 = np.zeros(shape) if starts == 1 else draw_starts(shape, starts, upper, seed)
        info = {
            "cablegrad_version": __version__,
            "scene": scene.name,
            "scene_source": str(scene.source) if scene.source else None,
            "scene_file": "scene.toml" if scene.source_text is not None else None,
            "scene_sha256": None if scene.source_text is None else scene_digest(
                scene.source_text),
            "variant": getattr(scene, "variant", None),
            **pipe.names, "device": pipe.device,
            "objective_options": _jsonable(options_dict(pipe.objective.options)),
            "simulator_options": _jsonable(options_dict(pipe.simulator.options)),
            "renderer_options": _jsonable(options_dict(pipe.renderer.options)),
            "optimizer": {"method": method, "lr": lr, "iterations": int(iterations),
                          "tolerance": tolerance,
                          "upper": None if upper is None else np.asarray(upper).tolist(),
                          "keyframes": int(keyframes), "result": result,
                          "starts": int(starts), "seed": int(seed),
                          "max_step_halvings": int(max_step_halvings)},
            "outputs": {"artifacts": bool(artifacts),
                        "snapshot_times": [float(t) for t in snapshot_times],
                        "render_resolution": render_resolution,
                        "trajectory_frames": trajectory_frames,
                        "cable_interval": float(cable_interval)},
            "cables": [c.name for c in scene.cables],
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "settings_history": [],
        }
        if _run_info:
            info.update(_run_info)
        memory = {"t": 0, "m": np.zeros(p0.shape).tolist(), "v": np.zeros(p0.shape).tolist()}
        if method == "lbfgs" and starts > 1:
            memory = [{} for _ in range(starts)]
        state = {"iteration": 0, "p": p0.tolist(), "p0": p0.tolist(), "prev_loss": None,
                 "adam": memory, "stopped": None}

        def first_state(folder: Path) -> None:
            # Every file the folder starts with, written before it appears under its name.
            if scene.source_text is not None:
                write_text(inside(folder, "scene.toml"), scene.source_text)
            write_json(inside(folder, "run.json"), info)
            write_json(inside(folder, "state.json"), state)
            write_text(inside(folder, "log.jsonl"), "")

        for attempt in range(100):
            target = Path(out) if out is not None else default_out(scene.name)
            try:
                lock = create_folder(target, first_state)
                break
            except FolderExists:
                if out is not None or attempt == 99:
                    raise  # a default folder taken by a run started in the same second: next
        out = target
        history = []
    try:
        return _run(pipe, out, info, state, history, iterations=iterations, lr=lr,
                    method=method, upper=upper, tolerance=tolerance, result=result,
                    starts=starts, max_step_halvings=max_step_halvings,
                    progress=progress, artifacts=artifacts, callback=callback)
    finally:
        lock.release()


class StepRejected(UserWarning):
    """A trial p whose forward failed was rejected and the step halved (see :func:`optimize`)."""


def _failure_message(cause: str, k: int, p, good, halvings: int, bound: int, lr: float,
                     out: Path) -> str:
    """The one-line error that ends a run whose forward failed: the cause, the iteration, the
    failing p, the halvings done, and how to go on."""
    msg = f"{cause} at iteration {k}, p = {_short(p)}"
    if good is None:
        return (msg + (" (the starting point: there is no earlier iterate to step back to)"
                       if k == 0 else "") +
                f". The run folder {out} keeps the {k} iterations before it")
    if halvings:
        msg += (f", after the step from iteration {k - 1}'s p = {_short(good)} was halved "
                f"{halvings} times, every trial failing (max_step_halvings = {bound}; the "
                f"trials are in state.json's retry)")
    return (msg + f": the learning rate {lr:g} is probably too large for this scene; resume "
            f"with a lower one ({resume_command(out, lr=f'{lr / 10:g}')}), bound p with "
            f"[optimizer] upper or raise [optimizer] max_step_halvings. The run folder {out} "
            f"keeps the {k} iterations before it")


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _short(values) -> str:
    """An array for a message: every value up to 30 of them, else numpy's summary with the
    first and last three (a multi-start batch can hold thousands)."""
    a = np.round(np.asarray(values, dtype=np.float64), 6)
    if a.size <= 30:
        return str(a.tolist())
    return np.array2string(a, threshold=30, edgeitems=3, separator=", ",
                           max_line_width=10**6).replace("\n", "") + f" (shape {a.shape})"


def _bar_summary(p) -> str:
    """Pull ratios for the progress bar's one line: up to four values, else their shape and
    range (a keyframed or multi-start run has dozens to thousands)."""
    a = np.asarray(p, dtype=np.float64)
    if a.size <= 4:
        return "[" + " ".join(f"{v:.3g}" for v in a.ravel()) + "]"
    shape = "x".join(str(n) for n in a.shape)
    return f"{shape} in [{np.nanmin(a):.3g}, {np.nanmax(a):.3g}]"


def _evaluate(pipe, p: np.ndarray, starts: int, failed: dict):
    """One iteration's evaluation: ``(loss, grad, row fields)`` of a single start, or of every
    start in one batched evaluation (the top-level loss, p and gradient then the lowest start's,
    the starts' own under ``starts``; a failed start's are None).

    A start whose rollout blows up (:class:`SimulationError`) is dropped for the rest of the run:
    recorded in `failed` (start -> why, updated in place) while the others go on. Only when
    every start has failed does the error reach the caller.
    """
    if starts == 1:
        ev = pipe.evaluate(p)
        return ev.loss, ev.grad, {"p": p.tolist(), "grad": ev.grad.tolist(),
                                  "timings": ev.timings, "path": ev.path}
    while True:
        active = [i for i in range(starts) if str(i) not in failed]
        if not active:
            raise SimulationError("every start failed: " + "; ".join(
                f"start {i}: {why}" for i, why in sorted(failed.items(), key=lambda kv:
                                                         int(kv[0]))))
        try:
            ev = pipe.evaluate_batch(p[active])
            break
        except SimulationError as exc:
            members = exc.members or _unstable_members(pipe, p[active])
            if not members:
                raise
            for m in members:
                # The simulator numbers the members of the batch it was given: the live starts.
                failed[str(active[m])] = (
                    f"{' '.join(str(exc).split())} (batch members are the live starts "
                    f"{active}, in order)" if exc.members else
                    "its rollout blew up (found by evaluating the starts one by one)")
    losses = np.full(starts, np.nan)
    grads = np.full(p.shape, np.nan)
    losses[active], grads[active] = ev.losses, ev.grads
    best = active[int(np.argmin(ev.losses))]
    return losses, grads, {
        "loss": float(losses[best]), "p": p[best].tolist(), "grad": grads[best].tolist(),
        "start": best, "starts": {"loss": _with_none(losses), "p": p.tolist(),
                                  "grad": _with_none(grads)},
        "timings": ev.timings, "path": "batch"}


def _unstable_members(pipe, P: np.ndarray) -> list[int]:
    """The members of `P` whose rollout fails alone (for a simulator whose batch error does not
    name them)."""
    bad = []
    for b, p in enumerate(P):
        try:
            pipe.evaluate(p, grad=False)
        except SimulationError:
            bad.append(b)
    return bad


def _with_none(a: np.ndarray) -> list:
    """`a` as nested lists with NaN (a failed start's entries) as None: JSON has no NaN."""
    return np.where(np.isnan(a), None, a).tolist()


def _run(pipe, out: Path, info: dict, state: dict, history: list[dict], *, iterations, lr,
         method, upper, tolerance, result, progress, artifacts, callback=None,
         starts=1, max_step_halvings=0) -> OptimizeResult:
    """The loop and the end of a run whose folder is created and locked."""
    log_path = inside(out, "log.jsonl")
    p = np.asarray(state["p"], dtype=np.float64)
    adam = state["adam"]
    phase = f"iteration {state['iteration']}"
    k = int(state["iteration"])
    bar = _progress(iterations, state["iteration"], progress, pipe.scene.name)
    try:
        for k in range(state["iteration"], iterations):
            if state["stopped"]:
                break
            phase = f"iteration {k}"
            while True:  # until the trial p evaluates, or the step cannot be halved again
                t_start = time.perf_counter()
                failed = dict(state.get("failed_starts", {}))
                cause = None
                try:
                    loss, grad, fields = _evaluate(pipe, p, starts, failed)
                except SimulationError as exc:
                    if starts > 1:  # every start failed (a failing start alone is dropped)
                        raise _fail(out, info, history, _failure_message(
                            _one_line(exc), k, p, None, 0, 0, lr, out), type(exc),
                            exc) from exc
                    cause = _one_line(exc)
                except CablegradError as exc:
                    msg = (f"{_one_line(exc)} (at iteration {k}, p = {_short(p)}). The run "
                           f"folder {out} keeps the {k} iterations before it")
                    raise _fail(out, info, history, msg, type(exc), exc) from exc
                live = [i for i in range(starts) if str(i) not in failed] if starts > 1 \
                    else slice(None)
                if cause is None and not (np.all(np.isfinite(np.atleast_1d(loss)[live])) and
                                          np.all(np.isfinite(np.atleast_1d(grad)[live]))):
                    cause = (f"the loss became non-finite (loss {_short(loss)}, gradient "
                             f"{_short(grad)})")
                    if starts > 1:
                        raise _fail(out, info, history, _failure_message(
                            cause, k, p, None, 0, 0, lr, out), SimulationError)
                if cause is None:
                    break
                retry = state.get("retry") or {"halvings": 0, "rejected": []}
                good = np.asarray(history[-1]["p"], np.float64) if history else None
                if good is None or retry["halvings"] >= max_step_halvings:
                    raise _fail(out, info, history, _failure_message(
                        cause, k, p, good, retry["halvings"], max_step_halvings, lr, out),
                        SimulationError)
                # Rejected: back toward the last good iterate. No gradient came of the trial,
                # so the optimiser's memory is left as the last good iterate's step made it.
                rejected = retry["rejected"] + [{"p": p.tolist(), "error": cause,
                                                 "seconds": time.perf_counter() - t_start}]
                warnings.warn(f"iteration {k}: the forward at p = {_short(p)} failed ({cause});"
                              f" step halved ({retry['halvings'] + 1} of at most "
                              f"{max_step_halvings})", StepRejected, stacklevel=2)
                p, adam = _step_back(p, good, method, lr, adam, upper)
                state = {**state, "p": p.tolist(), "adam": adam,
                         "retry": {"halvings": retry["halvings"] + 1, "rejected": rejected}}
                write_json(inside(out, "state.json"), state)
            row = {"iteration": k, "loss": float(np.nanmin(loss)), **fields,
                   "seconds": time.perf_counter() - t_start}
            if state.get("retry"):
                row["rejected"] = state["retry"]["rejected"]
            new_failures = {i: why for i, why in failed.items()
                            if i not in state.get("failed_starts", {})}
            if new_failures:
                row["failed_starts"] = new_failures
                for i, why in sorted(new_failures.items(), key=lambda kv: int(kv[0])):
                    warnings.warn(f"start {i} dropped at iteration {k}: {why}", stacklevel=2)
            row["timings"] = {key: float(v) for key, v in row["timings"].items()}
            append_line(log_path, row)
            history.append(row)
            stopped, adam_before = None, adam
            # Multi-start: the run stops when every start has settled.
            previous = state.get("prev_losses", state["prev_loss"])
            if tolerance > 0 and previous is not None and \
                    np.all(np.abs(np.atleast_1d(np.asarray(loss, float))[live] -
                                  np.atleast_1d(np.asarray(previous, float))[live])
                           < tolerance):
                stopped = "tolerance"
            elif starts > 1:
                p, adam = _step_starts(method, p, grad, lr, adam, upper, loss, live)
            else:
                p, adam = _step(method, p, grad, lr, adam, upper, loss)
            # adam_before: the moments before this step, so a resume with another learning rate
            # can redo the step (see resume).
            state = {**state, "iteration": k + 1, "p": p.tolist(), "prev_loss": row["loss"],
                     "adam": adam, "adam_before": adam_before, "stopped": stopped}
            state.pop("retry", None)
            if starts > 1:
                state["prev_losses"] = _with_none(np.asarray(loss, float))
                state["failed_starts"] = failed
            write_json(inside(out, "state.json"), state)
            write_json(inside(out, "summary.json"), _summary(info, history, status="running"))
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.4g}", p=_bar_summary(row["p"]))
            if callback is not None:
                callback(row)

        stopped = state["stopped"] or "iterations"
        summary = _summary(info, history, status="complete", stopped=stopped)
        phase = "the final evaluation"
        p0 = np.asarray(state["p0"])
        if starts > 1:
            p, final, summary["starts"] = _pick_start(pipe, p, history, result,
                                                      state.get("failed_starts", {}))
            p0 = p0[summary["starts"]["chosen"]]
        else:
            if result == "best" and history:
                p = np.asarray(summary["best"]["p"], dtype=np.float64)
                final = pipe.evaluate(p, grad=False)
            elif max_step_halvings and history:
                # The last step's p was never evaluated: it may fail like any trial.
                p, final, rejected = _evaluate_last(pipe, p, history, method, lr, adam, upper,
                                                    max_step_halvings)
                if rejected:
                    summary["final_rejected"] = rejected
            else:
                final = pipe.evaluate(p, grad=False)
        final_loss = final.loss
        if not (np.isfinite(final_loss) and np.isfinite(float(final.penalty))):
            raise SimulationError(
                f"the loss of the result is not finite (loss {final_loss}, cable-limit penalty "
                f"{float(final.penalty)}, p = {_short(p)}): a term overflowed, so the run has "
                f"no usable result; bound p with [optimizer] upper or lower the learning rate")
        # The loss includes the cable-limit penalty (0 without limits): recorded apart.
        summary["final"] = {"p": p.tolist(), "loss": final_loss, "result": result,
                            "penalty": float(final.penalty)}
        from cablegrad.run.artifacts import cable_report

        if artifacts:
            from cablegrad.run.artifacts import write_artifacts

            phase = "writing the artifacts (plots, maps, snapshots, GIF, ParaView series)"
            summary["metrics"], summary["files"] = write_artifacts(
                pipe, out, history, p0, final, info["outputs"],
                summary["starts"]["chosen"] if starts > 1 else None)
            # Peaks of the dense readout (cables.csv), limits checked along it and at frames.
            summary["cable_readout"] = summary["metrics"].pop("cables")
        else:
            summary["metrics"], summary["files"] = {}, []
            summary["cable_readout"] = cable_report(pipe.scene, final)
        summary["files"] = sorted(set(summary["files"]) | {"run.json", "log.jsonl", "state.json",
                                                            "summary.json"} |
                                  ({"scene.toml"} if info.get("scene_file") else set()))
        phase = "writing summary.json"
        write_json(inside(out, "summary.json"), summary)
    except KeyboardInterrupt:
        _record(out, info, history, "interrupted",
                f"interrupted during {phase}; resume with {resume_command(out)}")
        raise
    except Exception as exc:
        if getattr(exc, "run_folder", None) is not None:
            raise  # already recorded
        if isinstance(exc, OSError):
            what = f"{exc.strerror or exc} ({exc.filename})" if exc.filename else \
                f"{exc.strerror or exc}"
            msg = (f"could not write the run folder during {phase}: {what}. The run folder "
                   f"{out} keeps the {len(history)} iterations done; free space or fix the "
                   f"folder, then finish the run with {resume_command(out)}")
        else:
            msg = (f"{phase} failed: {type(exc).__name__}: {_one_line(exc)}. The run folder "
                   f"{out} keeps the {len(history)} iterations done; fix the cause, then "
                   f"finish the run with {resume_command(out)}")
        cls = type(exc) if isinstance(exc, CablegradError) else RunFailed
        raise _fail(out, info, history, msg, cls, exc) from exc
    finally:
        bar.close()
    return OptimizeResult(p, final_loss, history, out, stopped, summary)


def _step_back(p, good, method, lr, memory, upper):
    """The trial after a rejected one at `p`, and the optimiser's memory: halfway back to the
    last good iterate `good` (gd, adam: their memory is left as it was), or for lbfgs half
    the step along its direction, as after a failed Armijo test."""
    if method == "lbfgs":
        return _lbfgs_step(p, np.zeros_like(p), np.inf, lr, memory, upper)
    return good + (p - good) / 2, memory


def _evaluate_last(pipe, p, history, method, lr, memory, upper, bound: int):
    """The final evaluation of ``result = "last"``: the p after the last step, whose forward
    may fail like any trial's. A failed one is halved back toward the last logged iterate as in
    the loop; past `bound` halvings the result is that iterate (evaluated, so it holds).

    **Returns:** ``(p, its Evaluation, the rejected trials: p, error, seconds)``.
    """
    rejected = []
    good = np.asarray(history[-1]["p"], np.float64)
    while True:
        t_start = time.perf_counter()
        try:
            ev = pipe.evaluate(p, grad=False)
            if np.isfinite(ev.loss) and np.isfinite(float(ev.penalty)):
                return p, ev, rejected
            cause = (f"the loss became non-finite (loss {ev.loss}, cable-limit penalty "
                     f"{float(ev.penalty)})")
        except SimulationError as exc:
            cause = _one_line(exc)
        rejected.append({"p": p.tolist(), "error": cause,
                         "seconds": time.perf_counter() - t_start})
        last = len(rejected) > bound
        warnings.warn(f"the final evaluation: the forward at p = {_short(p)} (after the last "
                      f"step) failed ({cause}); " + (
                          f"after {bound} halvings the result is the last iterate, p = "
                          f"{_short(good)}" if last else
                          f"step halved ({len(rejected)} of at most {bound})"),
                      StepRejected, stacklevel=3)
        if last:
            return good, pipe.evaluate(good, grad=False), rejected
        p, memory = _step_back(p, good, method, lr, memory, upper)


def _pick_start(pipe, P: np.ndarray, history: list[dict], result: str, failed: dict):
    """The result of a multi-start run: the start whose final p (``result = "last"``, all
    evaluated in one batch; failed starts have none) or best logged iterate (``"best"``; a
    start that failed later keeps the iterates it had) has the lowest loss.

    **Returns:** ``(p, final Evaluation, the summary's "starts" entry)``.
    """
    live = [i for i in range(len(P)) if str(i) not in failed]
    losses = np.array([r["starts"]["loss"] for r in history], dtype=np.float64) if history \
        else np.zeros((0, len(P)))
    finite = np.where(np.isfinite(losses), losses, np.inf)
    best_iteration = [int(np.argmin(finite[:, i])) if len(finite) and np.isfinite(
        finite[:, i]).any() else None for i in range(len(P))]
    entry = {"count": len(P), "p0": history[0]["starts"]["p"] if history else P.tolist(),
             "best_loss": [float(finite[j, i]) if j is not None else None
                           for i, j in enumerate(best_iteration)],
             "best_iteration": best_iteration, "failed": dict(failed)}
    if result == "best" and history:
        # A start that failed later still has its evaluated best iterate.
        live = [i for i in range(len(P)) if best_iteration[i] is not None]
    if not live:
        raise SimulationError("every start failed: " + "; ".join(
            f"start {i}: {why}" for i, why in failed.items()))
    if result == "best" and history:
        candidates = np.array([history[best_iteration[i]]["starts"]["p"][i]
                               if best_iteration[i] is not None else P[i]
                               for i in range(len(P))])
    else:
        candidates = P
    batch = pipe.evaluate_batch(candidates[live], grad=False)
    final_loss = np.full(len(P), np.nan)
    final_loss[live] = batch.losses
    k = int(np.argmin(np.where(np.isfinite(batch.losses), batch.losses, np.inf)))
    chosen = live[k]
    entry.update(final_loss=_with_none(final_loss), chosen=chosen)
    return candidates[chosen], batch.member(k), entry


def _jsonable(options: dict) -> dict:
    """The options that survive JSON (the rest cannot be restored on resume anyway)."""
    out = {}
    for key, value in dict(options).items():
        try:
            json.dumps(value)
        except TypeError:
            continue
        out[key] = value
    return out


def _progress(total, done, enabled, name):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc=f"optimising {name}", unit="it",
                disable=not enabled, leave=True, dynamic_ncols=True)


def _summary(info, history, *, status, stopped=None, error=None) -> dict:
    timings = {}
    for key in ("simulate", "render", "objective", "backward", "total"):
        timings[key] = [r["timings"].get(key) for r in history]
    best = int(np.argmin([r["loss"] for r in history])) if history else None
    return {
        "status": status, "stopped": stopped, "error": error,
        "scene": info["scene"], "scene_source": info["scene_source"],
        "simulator": info["simulator"], "renderer": info["renderer"],
        "objective": info["objective"], "device": info["device"],
        "optimizer": info["optimizer"], "cables": info["cables"],
        "iterations": len(history),
        "loss": [r["loss"] for r in history],
        "pull_ratios": [r["p"] for r in history],
        "gradients": [r["grad"] for r in history],
        "timings": timings,
        "seconds_per_iteration": [r["seconds"] for r in history],
        # Trials whose forward failed, rejected and the step halved (each in its row's
        # "rejected"): [iteration, how many].
        "rejected_steps": [[r["iteration"], len(r["rejected"])] for r in history
                           if r.get("rejected")],
        "best": None if best is None else {"iteration": best, "loss": history[best]["loss"],
                                           "p": history[best]["p"]},
        "metrics": {},
        **({"previous_result": info["_previous_result"]} if status != "complete" and
           info.get("_previous_result") is not None else {}),
    }


def _record(out: Path, info, history, status: str, message: str,
            cause: BaseException | None = None) -> str | None:
    """Write ``summary.json`` with `status` and `message`; returns why it could not, or None."""
    summary = _summary(info, history, status=status, stopped="error" if status == "failed"
                       else None, error=message)
    if cause is not None and not isinstance(cause, (CablegradError, OSError)):
        # An unexpected error (a plugin's bug): its traceback is kept for a bug report.
        summary["traceback"] = "".join(traceback.format_exception(cause))
    try:
        write_json(inside(out, "summary.json"), summary)
    except (OSError, CablegradError) as exc:
        return _one_line(getattr(exc, "strerror", None) or exc)
    return None


def _fail(out: Path, info, history, message: str, cls=RunFailed,
          cause: BaseException | None = None) -> CablegradError:
    """Record a failed run in ``summary.json``; returns the exception to raise (of class `cls`,
    its message one line, its ``run_folder`` the folder)."""
    problem = _record(out, info, history, "failed", message, cause)
    if problem:
        message += f" (summary.json could not record the failure: {problem})"
    try:
        exc = cls(message)
    except TypeError:
        exc = RunFailed(message)
    exc.run_folder = out
    return exc


def _read_resumable(out: Path):
    """:func:`cablegrad.run.resumable.read_resumable`, and run.json's optimizer settings
    checked as a run checks them (naming run.json); writes nothing."""
    from cablegrad.run.resumable import UNCHANGED, read_resumable

    def settings(info):
        opt = info["optimizer"]
        try:
            _check_settings(opt["method"], opt["lr"], opt["iterations"], opt["tolerance"],
                            opt.get("upper"), opt["keyframes"], len(info["cables"]) or 1,
                            opt.get("result", "last"), opt.get("starts", 1), opt.get("seed", 0),
                            opt.get("max_step_halvings", 0))
        except InputError as exc:
            raise RunFolderError(f"{out / 'run.json'}: {exc}; {UNCHANGED}") from None

    return read_resumable(out, settings)


def resume(out: str | Path, *, progress: bool = True, iterations: int | None = None,
           lr: float | None = None, artifacts: bool | None = None,
           pipeline_options: dict | None = None, callback=None) -> OptimizeResult:
    """Continue the run in folder `out` where it stopped, with the settings it started with.

    **Arguments:**

    - `out`: a run folder written by :func:`optimize`.
    - `progress`: show a progress bar.
    - `iterations`: a new total number of iterations (to extend a finished run).
    - `lr`: a new learning rate from the next iteration on (e.g. lower, after a run failed
      with a non-finite loss); recorded in ``run.json``'s ``settings_history``.
    - `artifacts`: False to finish without the end-of-run pictures (e.g. after they failed);
      recorded like `lr`.
    - `pipeline_options`: extra keyword arguments for :class:`cablegrad.Pipeline` (e.g. the
      options of plugins that are not recorded in ``run.json``).
    - `callback`: as :func:`optimize`'s, for the iterations run from here on.

    **Returns:** the :class:`OptimizeResult` of the whole run.

    **Raises:** :class:`cablegrad.run.folder.RunFolderError` when `out` is not a run folder, is
    in use (naming the holder), or its log and state do not match (naming the line); nothing
    in the folder is changed then.
    """
    from cablegrad.chain.pipeline import Pipeline

    out = Path(out)
    if not out.is_dir():
        raise RunFolderError(f"{out} is not a run folder: no such folder (a run killed before "
                             f"its first state leaves none; start it again with --out {out})")
    for name in ("run.json", "state.json"):
        if not (out / name).is_file():
            raise RunFolderError(f"{out} is not a run folder (no {name}); give the folder a "
                                 f"`cablegrad run` wrote")
    # Everything the resume reads is checked before anything is written, the lock included:
    # a refused folder is left byte for byte as it was (a planted link is never written
    # through, a finished result never replaced by a failure).
    check_no_links(out)
    _read_resumable(out)
    lock = acquire_lock(out)
    try:
        # Again under the lock: another process may have changed the folder meanwhile.
        checked = _read_resumable(out)
        info, state, scene = checked.info, checked.state, checked.scene
        opt, o = info["optimizer"], info["outputs"]
        history = checked.history
        changes = {}
        if iterations is not None:
            if iterations < state["iteration"]:
                raise InputError(f"{out} has already run {state['iteration']} iterations; "
                                 f"--iterations must be at least that")
            if iterations != opt["iterations"]:
                changes["iterations"] = int(iterations)
            if state["stopped"] == "iterations":
                state["stopped"] = None
        if lr is not None and lr != opt["lr"]:
            changes["lr"] = lr
            if history and not state["stopped"] and "adam_before" in state:
                # The state's p came from the last logged iteration's step with the old rate
                # (after a blow-up, it is the p that failed): redo that step with the new one.
                last = history[-1]
                if "starts" in last:  # multi-start: every live start's step is redone
                    row, failed = last["starts"], state.get("failed_starts", {})
                    live = [i for i in range(len(row["p"])) if str(i) not in failed]
                    p, adam = _step_starts(opt["method"], np.asarray(row["p"], np.float64),
                                           np.asarray(row["grad"], np.float64), lr,
                                           state["adam_before"], opt["upper"],
                                           np.asarray(row["loss"], np.float64), live)
                else:
                    p, adam = _step(opt["method"], np.asarray(last["p"], dtype=np.float64),
                                    np.asarray(last["grad"], dtype=np.float64), lr,
                                    state["adam_before"], opt["upper"], last["loss"])
                state = {**state, "p": p.tolist(), "adam": adam}
                state.pop("retry", None)  # a fresh step at the new rate: nothing rejected yet
        if artifacts is not None and bool(artifacts) != o.get("artifacts", True):
            changes["artifacts"] = bool(artifacts)
        _check_settings(opt["method"], changes.get("lr", opt["lr"]),
                        changes.get("iterations", opt["iterations"]), opt["tolerance"],
                        opt["upper"], opt["keyframes"], len(info.get("cables", [])) or 1,
                        opt.get("result", "last"), opt.get("starts", 1), opt.get("seed", 0),
                        opt.get("max_step_halvings", 0))
        if scene is None:
            raise InputError(f"{out}: the run's scene was built in Python and not stored as a "
                             f"file; resume it with cablegrad.run.optimize on the same pipeline")
        options = dict(pipeline_options or {})
        options.setdefault("simulator_options", info.get("simulator_options") or None)
        options.setdefault("renderer_options", info.get("renderer_options") or None)
        pipe = Pipeline(scene, simulator=info["simulator"], renderer=info["renderer"],
                        objective=info["objective"], device=info["device"],
                        objective_options=info.get("objective_options"), **options)
        if checked.log_rewrite:
            history = reconcile(out, state)
        if changes:
            info.setdefault("settings_history", []).append(
                {"iteration": int(state["iteration"]), "at": time.strftime("%Y-%m-%dT%H:%M:%S"),
                 "changed": {k: {"from": o.get("artifacts", True) if k == "artifacts"
                                 else opt[k], "to": v} for k, v in changes.items()}})
            for key in ("iterations", "lr"):
                opt[key] = changes.get(key, opt[key])
            o["artifacts"] = changes.get("artifacts", o.get("artifacts", True))
            write_json(inside(out, "run.json"), info)
            write_json(inside(out, "state.json"), state)
        if checked.previous_result is not None:
            # Kept in every summary until the run completes again (not in run.json).
            info["_previous_result"] = checked.previous_result
        return optimize(pipe, iterations=opt["iterations"], lr=opt["lr"], method=opt["method"],
                        upper=opt["upper"], tolerance=opt["tolerance"],
                        keyframes=opt["keyframes"], result=opt.get("result", "last"),
                        starts=opt.get("starts", 1), seed=opt.get("seed", 0),
                        max_step_halvings=opt.get("max_step_halvings", 0), out=out,
                        snapshot_times=o["snapshot_times"], progress=progress,
                        artifacts=o.get("artifacts", True),
                        render_resolution=o["render_resolution"],
                        trajectory_frames=o["trajectory_frames"],
                        cable_interval=o.get("cable_interval", 1e-3), callback=callback,
                        _resume=(out, lock, info, state, history))
    finally:
        lock.release()  # optimize released it already unless it failed before its loop
