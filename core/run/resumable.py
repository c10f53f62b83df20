"""Everything a resume reads, checked before it writes anything.

:func:`read_resumable` reads ``run.json``, ``state.json``, ``log.jsonl``, ``summary.json``'s
record of the iterations and the run's copy of its scene (``scene.toml``), and refuses the
folder, naming the file and the key or line that is wrong, before :func:`cablegrad.run.
optimize.resume` writes a byte. A refused folder is left byte for byte as it was, so a
finished result in it is never lost to a damaged file.
"""

from __future__ import annotations

import hashlib
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cablegrad.errors import CablegradError
from cablegrad.run.folder import RunFolderError, inside, read_json, reconcile

#: What a refusal message ends with: the folder was not touched.
UNCHANGED = "restore it or start a new run (nothing was changed)"
STOPPED = (None, "tolerance", "iterations")


def scene_digest(text: str) -> str:
    """The SHA-256 of a scene file's text, kept in ``run.json`` (``scene_sha256``) so a resume
    finds a hand-edited copy."""
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Resumable:
    """What :func:`read_resumable` read and checked: ``run.json`` (`info`), ``state.json``
    (`state`), the log rows the state counts (`history`), the scene (None for a scene built in
    Python) and whether the log needs the rewrite :func:`reconcile` does (`log_rewrite`)."""

    info: dict
    state: dict
    history: list[dict]
    scene: Any
    log_rewrite: bool
    previous_result: dict | None = None


def _finite(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _array(out: Path, file: str, key: str, value, shape: tuple, upper=None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RunFolderError(f"{out / file}: {key} must be an array of numbers of shape "
                             f"{shape}, got {str(value)[:80]}; {UNCHANGED}") from None
    if arr.shape != tuple(shape):
        raise RunFolderError(f"{out / file}: {key} has shape {arr.shape}, but this run's "
                             f"settings give {tuple(shape)}; {UNCHANGED}")
    if not np.all(np.isfinite(arr)):
        raise RunFolderError(f"{out / file}: {key} holds a value that is not finite "
                             f"({str(arr.tolist())[:80]}); a run never writes one; {UNCHANGED}")
    if np.any(arr < 0):
        raise RunFolderError(f"{out / file}: {key} holds a negative pull ratio "
                             f"({str(arr.tolist())[:80]}); a run clips them at 0; {UNCHANGED}")
    if upper is not None and np.any(arr > np.broadcast_to(np.asarray(upper, float),
                                                          arr.shape[-1:]) * (1 + 1e-12)):
        raise RunFolderError(f"{out / file}: {key} exceeds the run's bound upper = {upper}; a "
                             f"run clips p there; {UNCHANGED}")
    return arr


def check_info(out: Path, info: Any) -> None:
    """Refuse a ``run.json`` that is not what :func:`cablegrad.optimize` writes, naming the
    key."""
    where = out / "run.json"
    if not isinstance(info, dict):
        raise RunFolderError(f"{where} must hold a JSON object (a table), got "
                             f"{type(info).__name__}; {UNCHANGED}")
    need = {"optimizer": dict, "outputs": dict, "simulator": str, "renderer": str,
            "objective": str, "cables": list}
    for key, kind in need.items():
        if not isinstance(info.get(key), kind):
            got = "nothing" if key not in info else type(info[key]).__name__
            raise RunFolderError(f"{where}: {key!r} must be a {kind.__name__}, found {got}; "
                                 f"{UNCHANGED}")
    for key in ("method", "lr", "iterations", "tolerance", "keyframes"):
        if key not in info["optimizer"]:
            raise RunFolderError(f"{where}: optimizer lacks {key!r}; {UNCHANGED}")
    o = info["outputs"]
    times = o.get("snapshot_times")
    if not (isinstance(times, list) and all(_finite(t) and t >= 0 for t in times)):
        raise RunFolderError(f"{where}: outputs.snapshot_times must be a list of times >= 0 (s), "
                             f"got {times!r}; {UNCHANGED}")
    for key in ("render_resolution", "trajectory_frames"):
        v = o.get(key)
        if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            raise RunFolderError(f"{where}: outputs.{key} must be an integer > 0, got {v!r}; "
                                 f"{UNCHANGED}")
    v = o.get("cable_interval", 1e-3)
    if not (_finite(v) and v > 0):
        raise RunFolderError(f"{where}: outputs.cable_interval must be a number > 0 (s), got "
                             f"{v!r}; {UNCHANGED}")
    if info.get("scene_file") not in (None, "scene.toml"):
        raise RunFolderError(f"{where}: scene_file must be \"scene.toml\" or null, got "
                             f"{info.get('scene_file')!r}; {UNCHANGED}")


def check_state(out: Path, state: Any, info: dict) -> None:
    """Refuse a ``state.json`` whose values a run could not have written, naming the key."""
    where = out / "state.json"
    if not isinstance(state, dict):
        raise RunFolderError(f"{where} must hold a JSON object (a table), got "
                             f"{type(state).__name__}; {UNCHANGED}")
    for key in ("iteration", "p", "p0", "adam"):
        if key not in state:
            raise RunFolderError(f"{where} lacks {key!r}, which a run always writes; "
                                 f"{UNCHANGED}")
    k = state["iteration"]
    if not (isinstance(k, int) and not isinstance(k, bool) and k >= 0):
        raise RunFolderError(f"{where}: iteration must be an integer >= 0, got {k!r}; "
                             f"{UNCHANGED}")
    if state.get("stopped") not in STOPPED:
        raise RunFolderError(f"{where}: stopped must be null, \"tolerance\" or \"iterations\", "
                             f"got {state.get('stopped')!r}; {UNCHANGED}")
    prev = state.get("prev_loss")
    if (k == 0 and prev is not None) or (k > 0 and not _finite(prev)):
        raise RunFolderError(f"{where}: prev_loss must be {'null' if k == 0 else 'a finite number'}"
                             f" after {k} iterations, got {prev!r}; {UNCHANGED}")
    opt = info["optimizer"]
    cables = len(info["cables"]) or 1
    keyframes, starts = opt.get("keyframes", 1), opt.get("starts", 1)
    shape = (cables,) if keyframes == 1 else (keyframes, cables)
    if isinstance(starts, int) and starts > 1:
        shape = (starts,) + shape
    _array(out, "state.json", "p", state["p"], shape, opt.get("upper"))
    _array(out, "state.json", "p0", state["p0"], shape)
    memory = state["adam"]
    if opt.get("method") in ("gd", "adam"):
        ok = isinstance(memory, dict) and isinstance(memory.get("t"), int) and \
            memory["t"] >= 0
        if ok:
            for key in ("m", "v"):
                try:
                    ok = ok and np.asarray(memory[key], np.float64).shape == shape
                except (KeyError, TypeError, ValueError):
                    ok = False
        if not ok:
            raise RunFolderError(f"{where}: adam must hold t (an integer >= 0) and m, v (arrays "
                                 f"of shape {shape}); {UNCHANGED}")
    elif not isinstance(memory, dict | list):
        raise RunFolderError(f"{where}: adam must hold the L-BFGS memory (a table or a list), "
                             f"got {type(memory).__name__}; {UNCHANGED}")
    retry = state.get("retry")
    if retry is not None and not (
            isinstance(retry, dict) and isinstance(retry.get("halvings"), int) and
            not isinstance(retry["halvings"], bool) and retry["halvings"] > 0 and
            isinstance(retry.get("rejected"), list) and
            len(retry["rejected"]) == retry["halvings"] and k > 0):
        raise RunFolderError(f"{where}: retry must hold halvings (an integer > 0, after the first "
                             f"iteration) and rejected (that many trials), got {retry!r}; "
                             f"{UNCHANGED}")
    if not isinstance(state.get("failed_starts", {}), dict):
        raise RunFolderError(f"{where}: failed_starts must be a table; {UNCHANGED}")


def check_log_against_summary(out: Path, history: list[dict]) -> dict | None:
    """Refuse a log line that disagrees with ``summary.json``'s record of the same iteration
    (its loss, p and gradient, written after every iteration): a line edited by hand.

    **Returns:** the result the summary holds (its ``final``, or the ``previous_result`` a
    failed resume kept), which a resume keeps until the run completes again; else None.
    """
    path = out / "summary.json"
    if not path.is_file():
        return None
    try:
        summary = read_json(path, "the run's record")
    except RunFolderError:
        return None  # it is rewritten whole by the run; the log and the state are what count
    if not isinstance(summary, dict):
        return None
    for key, field, what in (("loss", "loss", "loss"), ("pull_ratios", "p", "p"),
                             ("gradients", "grad", "gradient")):
        recorded = summary.get(key)
        if not isinstance(recorded, list):
            continue
        for i, (row, value) in enumerate(zip(history, recorded, strict=False)):
            if row.get(field) != value:
                raise RunFolderError(
                    f"{out / 'log.jsonl'}: line {i + 1} (iteration {i}) has {what} "
                    f"{str(row.get(field))[:60]} but summary.json records {str(value)[:60]} for "
                    f"that iteration: the log was edited; restore it or start a new run "
                    f"(nothing was changed)")
    kept = summary.get("final") or summary.get("previous_result")
    return kept if isinstance(kept, dict) else None


def read_scene_copy(out: Path, info: dict):
    """The run's scene, parsed from its copy in the folder (or from its source for a run
    without one), refusing a missing, unreadable, invalid or hand-edited copy by name."""
    from cablegrad.scene.file import load_scene, parse_scene, tomllib

    if info.get("scene_file"):
        path = inside(out, info["scene_file"])
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise RunFolderError(f"{path} is missing: it is the run's copy of its scene, which "
                                 f"run.json names; {UNCHANGED}") from None
        except OSError as exc:
            raise RunFolderError(f"cannot read {path} (the run's copy of its scene): "
                                 f"{exc.strerror}; {UNCHANGED}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RunFolderError(f"{path} (the run's copy of its scene) is not UTF-8 text "
                                 f"({exc.reason} at byte {exc.start}); {UNCHANGED}") from None
        # Parse the scene as run, with relative paths taken from where it was run.
        source = Path(info["scene_source"]) if info.get("scene_source") else path
        try:
            data = tomllib.loads(text)
            scene = parse_scene(data, source=source, text=text, variant=info.get("variant"))
        except tomllib.TOMLDecodeError as exc:
            raise RunFolderError(f"{path} (the run's copy of its scene) is not valid TOML: "
                                 f"{exc}; {UNCHANGED}") from None
        except CablegradError as exc:
            raise RunFolderError(f"{path} (the run's copy of its scene) cannot be used: {exc}; "
                                 f"{UNCHANGED}") from None
        digest = info.get("scene_sha256")
        if digest is not None and scene_digest(text) != digest:
            raise RunFolderError(f"{path} (the run's copy of its scene) was changed since the "
                                 f"run started (its SHA-256 differs from run.json's "
                                 f"scene_sha256): the iterations done were not run with it; "
                                 f"restore it, or start a new run with the changed scene "
                                 f"(nothing was changed)")
    elif info.get("scene_source"):
        scene = load_scene(info["scene_source"], variant=info.get("variant"))
    else:
        return None
    names = [c.name for c in scene.cables]
    if info["cables"] and names != info["cables"]:
        raise RunFolderError(f"{out}: the scene has cables {names}, run.json records "
                             f"{info['cables']}: they are not from the same run; {UNCHANGED}")
    return scene


def read_resumable(out: Path, check_settings=None) -> Resumable:
    """Read and check every file a resume of `out` reads; writes nothing.

    **Arguments:**

    - `out`: the run folder.
    - `check_settings`: called with ``run.json``'s contents once its shape is checked, before
      the state is read against its settings (the optimizer's own checks, which live with the
      optimizer); raises :class:`RunFolderError`.

    **Raises:** :class:`RunFolderError` naming the file and the key or line that is wrong.
    """
    info = read_json(inside(out, "run.json"), "the run's settings")
    check_info(out, info)
    if check_settings is not None:
        check_settings(info)
    state = read_json(inside(out, "state.json"), "where to resume")
    check_state(out, state, info)
    history, rewrite = reconcile(out, state, write=False)
    kept = check_log_against_summary(out, history)
    return Resumable(info, state, history, read_scene_copy(out, info), rewrite, kept)
