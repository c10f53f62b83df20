"""Gradient-based optimisation of the pull ratios, writing a run folder complete after every
iteration (see docs/running.md for its layout).

The paper's method is plain gradient descent from p = 0 with p clipped at 0 after every step;
Adam is an option. Each iteration appends one line to ``log.jsonl`` and then atomically replaces
``state.json``, so a run killed at any moment resumes (:func:`resume`, ``cablegrad run --resume
DIR``) from its last whole iteration and ends with the same result as an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cablegrad.errors import CablegradError, InputError, SimulationError
from cablegrad.scene.model import OPTIMIZER_METHODS, OptimizerSettings
from cablegrad.settings import check_table, options_dict, schema_of

METHODS = OPTIMIZER_METHODS
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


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


def _write_json(path: Path, data: Any) -> None:
    """Write JSON atomically: a reader (or a resumed run) never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=1)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a line cut by a kill; the state file decides what counts anyway
    return rows


def _check_settings(method, lr, iterations, tolerance, upper, keyframes, n_cables,
                    result="last"):
    # The declarations of OptimizerSettings are the ones the scene file and the command line
    # check against: one set of checks, one set of messages.
    given = {"method": method, "lr": lr, "iterations": iterations, "tolerance": tolerance,
             # A Python caller may bound p with a tuple or an array: check it as a list.
             "upper": upper if upper is None or np.ndim(upper) == 0
             else np.asarray(upper).tolist(),
             "keyframes": keyframes, "result": result}
    check_table(schema_of(OptimizerSettings), given, "optimizer settings", error=InputError)
    if upper is not None:
        u = np.asarray(upper, dtype=np.float64)
        if u.ndim > 1 or (u.ndim == 1 and u.size != n_cables):
            raise InputError(f"optimizer settings: upper must be one number > 0 or one per "
                             f"cable ({n_cables}), got {upper!r}")


def _step(method, p, grad, lr, adam, upper):
    """One clipped step; returns the new p and the updated Adam moments."""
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


def default_out(scene_name: str) -> Path:
    """``runs/<scene>-<date>-<time>`` under the current folder (a suffix if it exists)."""
    base = Path("runs") / f"{scene_name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out


def optimize(pipe, *, iterations: int | None = None, lr: float | None = None,
             method: str | None = None, upper=None, tolerance: float | None = None,
             out: str | Path | None = None, keyframes: int | None = None,
             result: str | None = None, snapshot_times=None, progress: bool = True,
             artifacts: bool = True,
             render_resolution: int = 256, trajectory_frames: int = 24,
             _resume_state: dict | None = None, _run_info: dict | None = None) -> OptimizeResult:
    """Optimise the pull ratios of `pipe`'s scene, writing a run folder.

    **Arguments:**

    - `pipe`: a :class:`cablegrad.Pipeline`.
    - `iterations`, `lr`, `method` (``"gd"`` or ``"adam"``), `upper` (one bound or one per
      cable), `tolerance` (stop when the loss changes by less between iterations; 0: never),
      `keyframes` (1: constant p; K >= 2: K keyframes in time), `result` (``"last"``: the
      pull ratios after the last step; ``"best"``: the evaluated iterate of lowest loss):
      default to the scene's ``[optimizer]`` table.
    - `out`: the run folder (created; must not hold a run already). Default
      ``runs/<scene>-<date>-<time>``.
    - `snapshot_times`: times (s) of the exterior snapshots (default: start, middle, end).
    - `progress`: show a tqdm progress bar.
    - `artifacts`: write the plots, maps, snapshots, GIF and ParaView series at the end.
    - `render_resolution`, `trajectory_frames`: size of the snapshots and GIF, and the number of
      frames of the final trajectory (GIF and ParaView series).

    Starts from p = 0; every step is clipped at 0 (and at `upper`).

    **Returns:** an :class:`OptimizeResult`.

    **Raises:** :class:`SimulationError` when the loss or its gradient is not finite (the run
    folder keeps the iterations before it).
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
    n_cables = pipe.num_cables
    _check_settings(method, lr, iterations, tolerance, upper, keyframes, n_cables, result)
    if snapshot_times is None:
        duration = pipe.scene.simulation.duration
        snapshot_times = [0.0, duration / 2, duration]

    if _resume_state is None:
        out = Path(out) if out is not None else default_out(pipe.scene.name)
        if out.exists() and any(out.iterdir()):
            raise InputError(f"run folder {out} already holds files; pass --resume {out} to "
                             f"continue that run, or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        scene = pipe.scene
        if scene.source_text is not None:
            (out / "scene.toml").write_text(scene.source_text)
        shape = (n_cables,) if keyframes == 1 else (keyframes, n_cables)
        p0 = np.zeros(shape)
        info = {
            "cablegrad_version": __version__,
            "scene": scene.name,
            "scene_source": str(scene.source) if scene.source else None,
            "scene_file": "scene.toml" if scene.source_text is not None else None,
            "variant": getattr(scene, "variant", None),
            **pipe.names, "device": pipe.device,
            "objective_options": _jsonable(options_dict(pipe.objective.options)),
            "simulator_options": _jsonable(options_dict(pipe.simulator.options)),
            "renderer_options": _jsonable(options_dict(pipe.renderer.options)),
            "optimizer": {"method": method, "lr": lr, "iterations": int(iterations),
                          "tolerance": tolerance,
                          "upper": None if upper is None else np.asarray(upper).tolist(),
                          "keyframes": int(keyframes), "result": result},
            "outputs": {"artifacts": bool(artifacts),
                        "snapshot_times": [float(t) for t in snapshot_times],
                        "render_resolution": render_resolution,
                        "trajectory_frames": trajectory_frames},
            "cables": [c.name for c in scene.cables],
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        if _run_info:
            info.update(_run_info)
        _write_json(out / "run.json", info)
        state = {"iteration": 0, "p": p0.tolist(), "p0": p0.tolist(), "prev_loss": None,
                 "adam": {"t": 0, "m": np.zeros(shape).tolist(), "v": np.zeros(shape).tolist()},
                 "stopped": None}
        _write_json(out / "state.json", state)
        (out / "log.jsonl").write_text("")
    else:
        out = Path(out)
        state = _resume_state
    info = json.loads((out / "run.json").read_text())

    log_path = out / "log.jsonl"
    history = _read_log(log_path)[: state["iteration"]]
    # Drop a line written after the last state (a kill between the two writes).
    log_path.write_text("".join(json.dumps(r) + "\n" for r in history))

    p = np.asarray(state["p"], dtype=np.float64)
    adam = state["adam"]
    bar = _progress(iterations, state["iteration"], progress, pipe.scene.name)
    try:
        for k in range(state["iteration"], iterations):
            if state["stopped"]:
                break
            t_start = time.perf_counter()
            try:
                ev = pipe.evaluate(p)
            except CablegradError as exc:
                hint = (f" The learning rate {lr:g} is probably too large for this scene; "
                        f"lower it (e.g. --lr {lr / 10:g})." if isinstance(exc, SimulationError)
                        and k > 0 else "")
                msg = (f"{exc} (at iteration {k}, p = {np.round(p, 6).tolist()}).{hint} The "
                       f"run folder {out} keeps the {k} iterations before it")
                _fail(out, info, history, msg, k)
                raise type(exc)(msg) from exc
            if not (np.isfinite(ev.loss) and np.all(np.isfinite(ev.grad))):
                msg = (f"the loss became non-finite at iteration {k} (loss {ev.loss}, gradient "
                       f"{np.asarray(ev.grad).tolist()}, p = {np.round(p, 6).tolist()}): the "
                       f"learning rate {lr:g} is probably too large for this scene; lower it "
                       f"(e.g. --lr {lr / 10:g}) or bound p with [optimizer] upper. The run "
                       f"folder {out} keeps the {k} iterations before it")
                _fail(out, info, history, msg, k)
                raise SimulationError(msg)
            row = {"iteration": k, "loss": ev.loss, "p": p.tolist(), "grad": ev.grad.tolist(),
                   "timings": {key: float(v) for key, v in ev.timings.items()},
                   "path": ev.path, "seconds": time.perf_counter() - t_start}
            history.append(row)
            with open(log_path, "a") as fh:
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            stopped = None
            if tolerance > 0 and state["prev_loss"] is not None and \
                    abs(ev.loss - state["prev_loss"]) < tolerance:
                stopped = "tolerance"
            else:
                p, adam = _step(method, p, ev.grad, lr, adam, upper)
            state = {**state, "iteration": k + 1, "p": p.tolist(), "prev_loss": ev.loss,
                     "adam": adam, "stopped": stopped}
            _write_json(out / "state.json", state)
            _write_json(out / "summary.json", _summary(info, history, status="running"))
            bar.update(1)
            bar.set_postfix(loss=f"{ev.loss:.4g}", p=np.array2string(p, precision=3))
    finally:
        bar.close()

    stopped = state["stopped"] or "iterations"
    summary = _summary(info, history, status="complete", stopped=stopped)
    if result == "best" and history:
        p = np.asarray(summary["best"]["p"], dtype=np.float64)
    final = pipe.evaluate(p, grad=False)
    final_loss = final.loss
    summary["final"] = {"p": p.tolist(), "loss": final_loss, "result": result}
    if artifacts:
        from cablegrad.run.artifacts import write_artifacts

        summary["metrics"], summary["files"] = write_artifacts(
            pipe, out, history, np.asarray(state["p0"]), final, info["outputs"])
    else:
        summary["metrics"], summary["files"] = {}, []
    summary["files"] = sorted(set(summary["files"]) | {"run.json", "log.jsonl", "state.json",
                                                        "summary.json"} |
                              ({"scene.toml"} if info.get("scene_file") else set()))
    _write_json(out / "summary.json", summary)
    return OptimizeResult(p, final_loss, history, out, stopped, summary)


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
        "best": None if best is None else {"iteration": best, "loss": history[best]["loss"],
                                           "p": history[best]["p"]},
        "metrics": {},
    }


def _fail(out: Path, info, history, message: str, k: int) -> None:
    summary = _summary(info, history, status="failed", stopped="error", error=message)
    _write_json(out / "summary.json", summary)


def resume(out: str | Path, *, progress: bool = True, iterations: int | None = None,
           pipeline_options: dict | None = None) -> OptimizeResult:
    """Continue the run in folder `out` where it stopped, with the settings it started with.

    **Arguments:**

    - `out`: a run folder written by :func:`optimize`.
    - `progress`: show a progress bar.
    - `iterations`: a new total number of iterations (to extend a finished run).
    - `pipeline_options`: extra keyword arguments for :class:`cablegrad.Pipeline` (e.g. the
      options of plugins that are not recorded in ``run.json``).

    **Returns:** the :class:`OptimizeResult` of the whole run.
    """
    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.scene.file import load_scene, parse_scene, tomllib

    out = Path(out)
    if not (out / "run.json").is_file() or not (out / "state.json").is_file():
        raise InputError(f"{out} is not a run folder (no run.json and state.json); give the "
                         f"folder a `cablegrad run` wrote")
    info = json.loads((out / "run.json").read_text())
    state = json.loads((out / "state.json").read_text())
    if info.get("scene_file"):
        text = (out / info["scene_file"]).read_text()
        # Parse the scene as run, with relative paths taken from where it was run.
        source = Path(info["scene_source"]) if info.get("scene_source") else out / "scene.toml"
        scene = parse_scene(tomllib.loads(text), source=source, text=text,
                            variant=info.get("variant"))
    elif info.get("scene_source"):
        scene = load_scene(info["scene_source"], variant=info.get("variant"))
    else:
        raise InputError(f"{out}: the run's scene was built in Python and not stored as a file; "
                         f"resume it with cablegrad.run.optimize on the same pipeline")
    opt = info["optimizer"]
    if iterations is not None:
        if iterations < state["iteration"]:
            raise InputError(f"{out} has already run {state['iteration']} iterations; "
                             f"--iterations must be at least that")
        opt["iterations"] = int(iterations)
        info["optimizer"] = opt
        _write_json(out / "run.json", info)
        if state["stopped"] == "iterations":
            state["stopped"] = None
    options = dict(pipeline_options or {})
    options.setdefault("simulator_options", info.get("simulator_options") or None)
    options.setdefault("renderer_options", info.get("renderer_options") or None)
    pipe = Pipeline(scene, simulator=info["simulator"], renderer=info["renderer"],
                    objective=info["objective"], device=info["device"],
                    objective_options=info.get("objective_options"), **options)
    o = info["outputs"]
    return optimize(pipe, iterations=opt["iterations"], lr=opt["lr"], method=opt["method"],
                    upper=opt["upper"], tolerance=opt["tolerance"], keyframes=opt["keyframes"],
                    result=opt.get("result", "last"), out=out,
                    snapshot_times=o["snapshot_times"], progress=progress,
                    artifacts=o.get("artifacts", True),
                    render_resolution=o["render_resolution"],
                    trajectory_frames=o["trajectory_frames"], _resume_state=state)
