"""Sweeps over scene settings on Ray Tune (``cablegrad sweep``; docs/sweeps.md).

A sweep file (TOML) names a base scene, a search space over dotted scene keys
(``objective.alpha``, ``cables.*.stiffness``, ``objects.ball.center`` ...), the metric to
minimise or maximise and, optionally, an ASHA early-stopping scheduler. Every trial is an
ordinary run of :func:`cablegrad.run.optimize.optimize` with its own run folder inside the sweep
folder; Ray Tune schedules the trials on this machine or on a cluster.

Everything that can be checked without Ray is checked before Ray starts: the sweep file's
tables, every dotted key (an unknown one is refused with the scene's keys listed), the metric's
name. A value the scene rejects fails that trial only, with the scene's message. Ray is an
optional extra (``pip install "cablegrad[sweep]"``) imported only inside functions here.

The sweep folder::

    sweep.toml      the sweep file as run        sweep.json   resolved settings, for --resume
    scene.toml      the base scene file as read  run.lock     while the sweep runs
    runs/<trial>/   each trial's run folder      trials/<trial>.json  each finished trial
    tune/           Ray Tune's experiment (what Tuner.restore continues)
    results.csv, results.md, best.json, plots/metric.png   written at the end
"""

from __future__ import annotations

import copy
import csv
import inspect
import io
import json
import logging
import math
import os
import re
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cablegrad.errors import CablegradError, InputError
from cablegrad.run.folder import (
    FolderExists,
    RunFolderError,
    acquire_lock,
    create_folder,
    inside,
    read_json,
    subfolder,
    write_json,
)
from cablegrad.settings import REQUIRED, Key, resolve_table, schema_of

#: How the sweep extra is installed (named by every message about Ray missing).
INSTALL = 'pip install "cablegrad[sweep]"'

#: Distributions of a search-space entry: name -> what it takes, in words.
DISTRIBUTIONS = {
    "grid": "a list of values, each run (times num_samples)",
    "choice": "a list of values, one drawn per trial",
    "uniform": "[low, high], a number drawn uniformly",
    "loguniform": "[low, high] with 0 < low < high, a number drawn uniformly in log",
    "randint": "[low, high], an integer drawn from low to high - 1",
}

#: Task metrics a sweep may optimise, per object role (summary.json's ``metrics``).
TASK_METRICS = {
    "target": ("target_distance", "contact_fraction.after", "contact_fraction.before",
               "target_penetration", "wrap_angle", "part_distance"),
    "obstacle": ("obstacle_penetration",),
}

#: ASHA's horizon (iterations): past any run's end (see _execute).
ASHA_MAX_T = 10 ** 6

#: Trial outcomes that are final (a resumed sweep does not run them again): a trial stopped by
#: ASHA stays stopped, as Tune keeps it.
FINAL = ("complete", "failed", "stopped")

# Tables of the sweep file, declared as the scene file's are (cablegrad.settings.Key).
SWEEP_SCHEMA: dict[str, dict[str, Key]] = {
    "": {
        "name": Key("str", None, "sweep name (default: the file's stem); names the sweep folder"),
        "scene": Key("table", REQUIRED, "the base scene: [scene] file, variant"),
        "set": Key("table", {}, "dotted scene keys set to one value in every trial"),
        "search": Key("table", REQUIRED, "dotted scene keys and their distributions"),
        "tune": Key("table", {}, "samples, metric, mode, concurrency, seed"),
        "asha": Key("table", None, "early stopping (ASHA) on the per-iteration loss"),
        "run": Key("table", {}, "how each trial runs: backends, device, resources, pictures"),
    },
    "scene": {
        "file": Key("str", REQUIRED, "a scene file (relative to the sweep file) or a shipped "
                    "scene's name"),
        "variant": Key("str", None, "a [variants.NAME] of the scene file, e.g. quick"),
    },
    "tune": {
        "num_samples": Key("posint", 1, "trials drawn (a grid is run this many times over)"),
        "metric": Key("str", "loss", "loss (the final loss) or OBJECT.METRIC of summary.json's "
                      "metrics, e.g. ball.target_distance"),
        "mode": Key("str", "min", "whether the metric is minimised or maximised",
                    choices=("min", "max")),
        "max_concurrent": Key("posint", None, "most trials at once (default: as many as the "
                              "resources allow)"),
        "seed": Key("nonneg", 0, "seed of the random draws (an integer)"),
    },
    "asha": {
        "grace_period": Key("posint", 5, "iterations every trial runs before it may be stopped"),
        "reduction_factor": Key("positive", 2.0, "1 / fraction of trials kept at each rung "
                                "(> 1)"),
        "brackets": Key("posint", 1, "ASHA brackets"),
    },
    "run": {
        "simulator": Key("str", None, "simulator plugin (default: the scene's)"),
        "renderer": Key("str", None, "renderer plugin (default: the scene's)"),
        "objective": Key("str", None, "objective plugin (default: the scene's)"),
        "device": Key("str", None, "cpu or cuda (default: the scene's [backends] device)"),
        "cpus_per_trial": Key("positive", 1.0, "CPUs Ray reserves for each trial"),
        "gpus_per_trial": Key("positive", 0.5, "the GPU fraction Ray reserves for each trial "
                              "when the device is cuda"),
        "artifacts": Key("bool", True, "write each run's plots, snapshots, GIF and metrics "
                         "(task metrics need them)"),
        "render_resolution": Key("posint", None, "size of each run's snapshots and GIF "
                                 "(default: the scene's [render] snapshot_resolution)"),
        "trajectory_frames": Key("posint", 24, "frames of each run's final trajectory"),
    },
}


class SweepError(InputError):
    """A sweep file, sweep folder or Ray cluster that cannot be used (exit code 3)."""


# ----------------------------------------------------------------------------- the sweep file


@dataclass
class Sweep:
    """A checked sweep file.

    **Fields:**

    - `name`: the sweep's name; `text`: the sweep file's text; `source`: its path.
    - `scene_path`: the base scene file; `scene_text`: its text; `variant`: its variant.
    - `base`: the base scene document (the variant merged in, ``variants`` removed).
    - `fixed`: ``{dotted key: value}`` set in every trial; `space`: ``{dotted key: (distribution,
      argument)}``.
    - `tune`, `asha` (None: no early stopping), `run`: the sweep file's tables, defaults filled.
    """

    name: str
    text: str
    source: Path | None
    scene_path: Path
    scene_text: str
    variant: str | None
    base: dict
    fixed: dict
    space: dict
    tune: dict
    asha: dict | None
    run: dict
    keys: list[str] = field(default_factory=list)


def _table(section: str, given: Any, where: str) -> dict:
    return resolve_table(SWEEP_SCHEMA[section], given, f"{where} [{section or 'top level'}]",
                         error=SweepError, see="docs/sweeps.md")


def _flatten(table: dict, prefix: str, leaf) -> dict:
    """``{dotted key: value}`` of a nested table, down to the values `leaf` accepts (TOML
    writes ``objective.alpha = ...`` as a nested table, ``"objective.alpha" = ...`` as a key
    with a dot: both mean the same here)."""
    out = {}
    for key, value in table.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict) and not leaf(value):
            out.update(_flatten(value, name, leaf))
        else:
            out[name] = value
    return out


def _is_distribution(value: Any) -> bool:
    return isinstance(value, dict) and bool(set(value) & set(DISTRIBUTIONS))


def _check_distribution(key: str, spec: Any, where: str) -> tuple[str, Any]:
    usage = "; ".join(f"{{ {k} = ... }}: {v}" for k, v in DISTRIBUTIONS.items())
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise SweepError(f"{where} [search] {key} = {spec!r}: give one distribution as a table "
                         f"of one key: {usage}")
    kind, arg = next(iter(spec.items()))
    if kind in ("grid", "choice"):
        if not isinstance(arg, list) or not arg:
            raise SweepError(f"{where} [search] {key}: {kind} takes a non-empty list of values, "
                             f"got {arg!r}")
        return kind, arg
    numbers = isinstance(arg, list) and len(arg) == 2 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in arg)
    if not numbers or not arg[0] < arg[1]:
        raise SweepError(f"{where} [search] {key}: {kind} takes [low, high] with low < high, "
                         f"got {arg!r}")
    if kind == "loguniform" and arg[0] <= 0:
        raise SweepError(f"{where} [search] {key}: loguniform needs low > 0, got {arg!r}")
    if kind == "randint" and not all(isinstance(v, int) for v in arg):
        raise SweepError(f"{where} [search] {key}: randint takes two integers, got {arg!r}")
    return kind, arg


def load_sweep(path: str | Path | None = None, *, text: str | None = None,
               base_dir: Path | None = None, scene_text: str | None = None) -> Sweep:
    """Read and check a sweep file: its tables, every dotted key against the base scene's keys
    and the metric's name; nothing of Ray is needed.

    **Arguments:**

    - `path`: the sweep file.
    - `text`: its text instead (a sweep folder's ``sweep.toml``), with `base_dir` the folder
      the scene file's relative path is taken from.
    - `scene_text`: the base scene file's text as first read (a resumed sweep uses the copy in
      its folder, so a scene file edited since does not change the trials still to run).

    **Returns:** the :class:`Sweep`.

    **Raises:** :class:`SweepError` saying what is wrong (an unknown key lists the valid ones).
    """
    from cablegrad.scene.file import apply_variant, shipped_scenes, tomllib

    source = Path(path).resolve() if path is not None else None
    if text is None:
        if source is None or not source.is_file():
            raise SweepError(f"sweep file {path} does not exist")
        text = source.read_text()
    where = f"sweep file {path}" if path is not None else "sweep file"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{where} is not valid TOML: {exc}") from None
    top = _table("", data, where)
    scene = _table("scene", top["scene"], where)
    tune = _table("tune", top["tune"], where)
    if not float(tune["seed"]).is_integer():
        raise SweepError(f"{where} [tune] seed must be an integer >= 0, got {tune['seed']!r}")
    tune["seed"] = int(tune["seed"])
    asha = None if top["asha"] is None else _table("asha", top["asha"], where)
    if asha is not None and asha["reduction_factor"] <= 1:
        raise SweepError(f"{where} [asha] reduction_factor must be > 1, got "
                         f"{asha['reduction_factor']}")
    run = _table("run", top["run"], where)

    folder = base_dir if base_dir is not None else (source.parent if source else Path.cwd())
    scene_path = Path(scene["file"]).expanduser()
    if not scene_path.is_absolute():
        scene_path = folder / scene_path
    if not scene_path.is_file():
        shipped = shipped_scenes()
        if scene["file"] not in shipped:
            raise SweepError(f"{where} [scene] file {scene['file']!r} is neither a file (from "
                             f"{folder}) nor a shipped scene; shipped scenes: "
                             f"{', '.join(shipped)}")
        from importlib import resources

        scene_path = Path(str(resources.files("cablegrad.data.scenes") / f"{scene['file']}.toml"))
    scene_path = scene_path.resolve()
    if scene_text is None:
        scene_text = scene_path.read_text()
    try:
        document = tomllib.loads(scene_text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"scene file {scene_path} is not valid TOML: {exc}") from None
    try:
        base = apply_variant(document, scene["variant"], f"scene file {scene_path}")
    except CablegradError as exc:
        raise SweepError(f"{where} [scene]: {exc}") from None
    base = {k: v for k, v in base.items() if k != "variants"}
    if "name" not in base:
        base["name"] = scene_path.stem + (f"-{scene['variant']}" if scene["variant"] else "")

    fixed = _flatten(top["set"], "", lambda v: False)
    raw_space = _flatten(top["search"], "", _is_distribution)
    if not raw_space:
        raise SweepError(f"{where} [search] is empty: give at least one dotted scene key and its "
                         f"distribution, e.g. \"objective.alpha\" = {{ grid = [0.02, 0.03] }}")
    space = {k: _check_distribution(k, v, where) for k, v in raw_space.items()}
    keys = scene_keys(base)
    for key in list(fixed) + list(space):
        check_key(key, base, keys, where)
    both = sorted(set(fixed) & set(space))
    if both:
        raise SweepError(f"{where}: {', '.join(both)} both [set] and [search]; keep one")
    check_metric(tune["metric"], base, where)
    name = top["name"] or (source.stem if source else "sweep")
    from cablegrad.scene.names import check_name

    check_name(name, "sweep name", where)
    return Sweep(name=name, text=text, source=source, scene_path=scene_path,
                 scene_text=scene_text, variant=scene["variant"], base=base, fixed=fixed,
                 space=space, tune=tune, asha=asha, run=run, keys=keys)


# ----------------------------------------------------------------------------- dotted keys


def _object_names(data: dict) -> list[str]:
    objects = data.get("objects", [])
    if not isinstance(objects, list):
        return []
    return [o.get("name") if isinstance(o, dict) and o.get("name") else f"object{i}"
            for i, o in enumerate(objects)]


def _plugin_option_names(kind: str, name: Any) -> list[str]:
    from cablegrad.plugin.registry import registered

    cls = registered(kind, qualified=True).get(name) if isinstance(name, str) else None
    options = getattr(cls, "Options", None)
    return list(schema_of(options)) if options is not None else []


def _generator_params(name: Any) -> list[str]:
    from cablegrad.plugin.registry import registered

    gen = registered("generators", qualified=True).get(name) if isinstance(name, str) else None
    if gen is None:
        return []
    try:
        params = inspect.signature(gen).parameters.values()
    except (TypeError, ValueError):
        return []
    return [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def scene_keys(data: dict) -> list[str]:
    """Every dotted key a sweep may set in the scene document `data` (the base scene): the keys
    of its tables, ``robot.params.*`` of its generator, ``objective.options.*`` of its objective,
    the options of its named simulator and renderer, ``cables.N.*`` and ``cables.*.*`` where
    the file lists cables, and ``objects.NAME.*`` (with ``contact`` and ``camera``)."""
    from cablegrad.scene.file import SCHEMA

    keys = []
    for section in ("robot", "material", "fixed", "simulation", "render", "objective",
                    "optimizer", "backends"):
        table = data.get(section) if isinstance(data.get(section), dict) else {}
        for name in SCHEMA[section]:
            if (section, name) == ("robot", "params"):
                keys += [f"robot.params.{p}" for p in _generator_params(table.get("generator"))]
            elif (section, name) == ("objective", "options"):
                keys += [f"objective.options.{o}" for o in
                         _plugin_option_names("objectives", table.get("name", "grip"))]
            elif section == "backends" and name.endswith("_options"):
                kind = name.split("_")[0] + "s"
                keys += [f"backends.{name}.{o}" for o in
                         _plugin_option_names(kind, table.get(name.split("_")[0]))]
            else:
                keys.append(f"{section}.{name}")
    cables = data.get("cables")
    if isinstance(cables, list) and cables:
        for label in ["*", *map(str, range(len(cables)))]:
            keys += [f"cables.{label}.{k}" for k in SCHEMA["cables"] if k != "name"]
    for name in _object_names(data):
        for k in SCHEMA["objects"]:
            if k in ("contact", "camera"):
                keys += [f"objects.{name}.{k}.{s}" for s in SCHEMA[f"objects.{k}"]]
            elif k != "name":
                keys.append(f"objects.{name}.{k}")
    return keys


def _canonical(key: str, data: dict) -> str:
    """`key` with an object's index (``objects.0.center``) replaced by its name."""
    parts = key.split(".")
    if len(parts) > 2 and parts[0] == "objects" and parts[1].isdigit():
        names = _object_names(data)
        if int(parts[1]) < len(names):
            parts[1] = names[int(parts[1])]
    return ".".join(parts)


def _grouped(keys: list[str]) -> str:
    """``material.{damping, density}; objects.ball.{center, radius}``: keys by their parent."""
    groups: dict[str, list[str]] = {}
    for key in keys:
        parent, _, leaf = key.rpartition(".")
        groups.setdefault(parent, []).append(leaf)
    return "; ".join(f"{p}.{{{', '.join(v)}}}" for p, v in groups.items())


def check_key(key: str, data: dict, keys: list[str] | None = None, where: str = "sweep file"):
    """Refuse a dotted key that is not one of the scene's (:func:`scene_keys`), listing them."""
    import difflib

    keys = scene_keys(data) if keys is None else keys
    if _canonical(key, data) in keys:
        return
    hint = ""
    parts = key.split(".")
    if parts[0] == "cables" and not (isinstance(data.get("cables"), list) and data["cables"]):
        hint = (" (this scene's cables come from its robot generator, not from [[cables]]: "
                "sweep their stiffness with robot.params.cable_stiffness where the generator "
                "takes it)")
    else:
        close = difflib.get_close_matches(key, keys, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
    raise SweepError(f"{where}: {key!r} is not a key of scene {data.get('name')!r}{hint}; its "
                     f"keys: {_grouped(keys)} (docs/scene-format.md says what each means)")


def check_metric(metric: str, data: dict, where: str = "sweep file") -> None:
    """Refuse a metric that is neither ``loss`` nor ``OBJECT.METRIC`` of one of the scene's
    objects (with the metrics its role has)."""
    if metric == "loss":
        return
    names = _object_names(data)
    roles = {n: (o.get("role", "target") if isinstance(o, dict) else "target")
             for n, o in zip(names, data.get("objects", []), strict=False)}
    obj, _, name = metric.partition(".")
    valid = ["loss"] + [f"{n}.{m}" for n in names for m in TASK_METRICS.get(roles[n], ())]
    ok = obj in roles and any(name == m or name.startswith(m + ".") for m in
                              TASK_METRICS.get(roles[obj], ()))
    if not ok:
        raise SweepError(f"{where} [tune] metric {metric!r} is not a metric of scene "
                         f"{data.get('name')!r}; its metrics: {', '.join(valid)} (docs/running.md, "
                         f"summary.json)")


def _set(table: dict, parts: list[str], value: Any) -> None:
    for part in parts[:-1]:
        if not isinstance(table.get(part), dict):
            table[part] = {}
        table = table[part]
    table[parts[-1]] = value


def apply_overrides(data: dict, overrides: dict) -> dict:
    """A copy of scene document `data` with each ``{dotted key: value}`` of `overrides` set
    (``cables.*.k`` sets every cable's, ``objects.NAME.k`` the object named NAME's)."""
    data = copy.deepcopy(data)
    for key, value in overrides.items():
        parts = _canonical(key, data).split(".")
        if parts[0] == "cables" and len(parts) > 2:
            cables = data.get("cables", [])
            for i in (range(len(cables)) if parts[1] == "*" else [int(parts[1])]):
                _set(cables[i], parts[2:], value)
        elif parts[0] == "objects" and len(parts) > 2:
            i = _object_names(data).index(parts[1])
            _set(data["objects"][i], parts[2:], value)
        else:
            _set(data, parts, value)
    return data


# ----------------------------------------------------------------------------- TOML out


def _plain(value: Any) -> Any:
    """Numpy scalars and arrays (Tune's draws) as plain Python values."""
    if hasattr(value, "tolist") and not isinstance(value, str):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else
                                                "-inf" if value == -math.inf else repr(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}"
                                for k, v in value.items()) + " }" if value else "{}"
    raise TypeError(f"cannot write {value!r} ({type(value).__name__}) to TOML")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dump_toml(data: dict, header: str = "") -> str:
    """A TOML document of `data` (what ``tomllib.loads`` reads back equal), after the comment
    lines of `header`."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]

    def table(d: dict, path: list[str]) -> None:
        for k, v in d.items():
            if not isinstance(v, dict) and not _is_table_array(v):
                lines.append(f"{_toml_key(k)} = {_toml_value(_plain(v))}")
        for k, v in d.items():
            name = ".".join(_toml_key(p) for p in path + [k])
            if isinstance(v, dict):
                lines.extend(["", f"[{name}]"])
                table(v, path + [k])
            elif _is_table_array(v):
                for item in v:
                    lines.extend(["", f"[[{name}]]"])
                    table(item, path + [k])

    table(data, [])
    return "\n".join(lines) + "\n"


def trial_scene(sweep_spec: dict, overrides: dict):
    """The :class:`cablegrad.Scene` of one trial: the base document with the sweep's fixed
    settings and `overrides` set, parsed by :func:`cablegrad.parse_scene` (so a value the
    scene refuses raises its :class:`cablegrad.errors.SceneError`). Its ``source_text`` is the
    document as run, which the trial's run folder keeps as ``scene.toml``."""
    from cablegrad.scene.file import parse_scene

    settings = {**sweep_spec["fixed"], **overrides}
    document = apply_overrides(sweep_spec["base"], settings)
    header = (f"Scene {sweep_spec['base'].get('name')} of sweep {sweep_spec['name']} as run by "
              f"one trial: {sweep_spec['scene_path']}"
              + (f", variant {sweep_spec['variant']} merged in" if sweep_spec["variant"] else "")
              + ", with\n" + "\n".join(f"  {k} = {_toml_value(_plain(v))}"
                                       for k, v in settings.items()))
    text = dump_toml(document, header)
    return parse_scene(document, source=Path(sweep_spec["scene_path"]), text=text)


# ----------------------------------------------------------------------------- one trial


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def flat_metrics(metrics: dict) -> dict[str, float]:
    """summary.json's ``metrics`` as ``{"ball.target_distance": 0.002, "ball.contact_fraction
    .after": 0.3, ...}``."""
    return {k: v for k, v in _flatten(metrics, "", lambda v: False).items()
            if isinstance(v, int | float) and not isinstance(v, bool)}


def _metric_value(record: dict, metric: str) -> float | None:
    value = record.get("loss") if metric == "loss" else record.get("metrics", {}).get(metric)
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _worst(mode: str) -> float:
    return math.inf if mode == "min" else -math.inf


def _final_report(record: dict, spec: dict) -> dict:
    value = _metric_value(record, spec["tune"]["metric"])
    loss = record.get("loss")
    return {"loss": float(loss) if isinstance(loss, int | float) else math.inf,
            "iteration": int(record.get("iterations") or 0),
            "status": record["status"], "error": record.get("error"),
            "sweep_metric": _worst(spec["tune"]["mode"]) if value is None else value,
            "run_folder": record.get("run_folder")}


def run_trial(config: dict, spec: dict) -> None:
    """One trial, in a Ray worker: build the scene with `config`'s settings and run (or resume)
    it in ``runs/<trial id>`` of the sweep folder, reporting every iteration's loss to Tune.

    A trial already recorded as finished in ``trials/<trial id>.json`` is reported from the
    record and not run again, so a resumed sweep never repeats one (Tune's own state may lag
    behind a sweep killed at any moment). A run folder left by an interrupted attempt is
    resumed (:func:`cablegrad.run.optimize.resume`). A value the scene refuses and a run that
    fails end the trial as ``failed`` with the message; the sweep goes on.
    """
    from ray import tune

    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.run.optimize import optimize, resume

    trial_id = tune.get_context().get_trial_id()
    sweep_dir = Path(spec["sweep_dir"])
    out = inside(sweep_dir, f"runs/{trial_id}")
    record_path = inside(sweep_dir, f"trials/{trial_id}.json")
    if record_path.is_file():
        record = read_json(record_path, "a finished trial's record")
        if record.get("status") in FINAL:
            tune.report(_final_report(record, spec))
            return
    settings = {k: _plain(v) for k, v in config.items()}
    run = spec["run"]
    started = time.time()
    done_before = 0.0

    total = {"iterations": None}

    def report(row: dict) -> None:
        done = int(row["iteration"]) + 1
        # The last iteration is reported with the run's end (its final loss and metrics): a
        # scheduler stopping the trial here would cut off its final evaluation and pictures.
        if total["iterations"] is None or done < total["iterations"]:
            tune.report({"loss": float(row["loss"]), "iteration": done})

    record = {"trial": trial_id, "settings": settings, "run_folder": None, "status": None,
              "error": None, "loss": None, "iterations": 0, "metrics": {}}
    try:
        summary = None
        if (out / "summary.json").is_file():
            summary = read_json(out / "summary.json", "the run's summary")
            done_before = sum(summary.get("seconds_per_iteration", []))
        if summary is not None and summary.get("status") == "complete":
            # The run ended before its trial was recorded (a kill in between): not run again.
            record["run_folder"] = f"runs/{trial_id}"
            result = None
            record.update(status="complete", loss=float(summary["final"]["loss"]),
                          iterations=int(summary["iterations"]),
                          metrics=flat_metrics(summary.get("metrics", {})))
        elif (out / "state.json").is_file():
            record["run_folder"] = f"runs/{trial_id}"
            total["iterations"] = read_json(out / "run.json", "the run's settings")[
                "optimizer"]["iterations"]
            result = resume(out, progress=False, callback=report)
        else:
            scene = trial_scene(spec, settings)
            pipe = Pipeline(scene, simulator=run["simulator"], renderer=run["renderer"],
                            objective=run["objective"], device=run["device"])
            record["run_folder"] = f"runs/{trial_id}"
            total["iterations"] = scene.optimizer.iterations
            result = optimize(pipe, out=out, progress=False, callback=report,
                              artifacts=run["artifacts"],
                              render_resolution=run["render_resolution"],
                              trajectory_frames=run["trajectory_frames"],
                              _run_info={"sweep": {"name": spec["name"], "trial": trial_id,
                                                   "settings": settings}})
        if result is not None:
            record.update(status="complete", loss=float(result.loss),
                          iterations=int(result.summary["iterations"]),
                          metrics=flat_metrics(result.summary.get("metrics", {})))
    except CablegradError as exc:
        record.update(status="failed", error=_one_line(exc))
        if not (out / "state.json").is_file():
            record["run_folder"] = None  # refused before its run folder was made
        elif (out / "summary.json").is_file():
            summary = read_json(out / "summary.json", "the run's summary")
            record["iterations"] = int(summary.get("iterations", 0))
    record["wall_time"] = done_before + time.time() - started
    subfolder(sweep_dir, "trials")
    write_json(record_path, record)
    try:
        tune.report(_final_report(record, spec))
    except SystemExit:
        pass  # the scheduler stopping a trial that has ended anyway


# ----------------------------------------------------------------------------- Ray


def import_ray():
    """``(ray, ray.tune)``, or a :class:`SweepError` saying how to install them."""
    try:
        import ray
        from ray import tune
    except ImportError as exc:
        raise SweepError(f"cablegrad sweep runs on Ray Tune, which cannot be imported here "
                         f"({exc}); install it with: {INSTALL}") from None
    return ray, tune


def _reachable(address: str, timeout: float = 5.0) -> str | None:
    """Why the Ray cluster at `address` cannot be reached (None when its port answers)."""
    if address in ("auto", "local"):
        return None  # ray.init finds (or refuses) a cluster on this machine quickly by itself
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return f"{address!r} is not HOST:PORT (e.g. 10.0.0.5:6379, or ray://HOST:10001)"
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return None
    except OSError as exc:
        return f"nothing answers at {host}:{port} ({exc.strerror or exc})"


def connect(address: str | None, num_cpus: int | None):
    """Start a local Ray (`address` None) or join the cluster at `address`.

    **Returns:** the ``ray`` module, initialised.

    **Raises:** :class:`SweepError` when Ray is not installed or the cluster cannot be reached.
    """
    ray, _ = import_ray()
    # Tune's console reporter and its experiment state: quiet, and saved every 2 s so that a
    # sweep killed at any moment restores with every trial it started.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", "2")
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "60")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    quiet = dict(logging_level=logging.ERROR, log_to_driver=False, configure_logging=True)
    if address is None:
        ray.init(num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False, **quiet)
        return ray
    problem = _reachable(address)
    if problem is None:
        try:
            ray.init(address=address, **quiet)
            return ray
        except (ConnectionError, RuntimeError, ValueError) as exc:
            problem = _one_line(exc)
    raise SweepError(f"cannot join the Ray cluster at --address {address}: {problem}. Start one "
                     f"with `ray start --head` on its head node (it prints the address), or "
                     f"leave --address out to run on this machine")


def _param_space(space: dict, tune) -> dict:
    make = {"grid": tune.grid_search, "choice": tune.choice,
            "uniform": lambda a: tune.uniform(*a), "loguniform": lambda a: tune.loguniform(*a),
            "randint": lambda a: tune.randint(*a)}
    return {key: make[kind](arg) for key, (kind, arg) in space.items()}


def _progress_callback(tune, say, folder: Path):
    """A Tune callback that says one line per ended trial, and records a trial that ASHA
    stopped (it ends without writing its own record)."""

    class Progress(tune.Callback):
        def on_trial_complete(self, iteration, trials, trial, **info):
            r = trial.last_result or {}
            record = folder / "trials" / f"{trial.trial_id}.json"
            if r.get("status") is None and not record.is_file():
                done = int(r.get("iteration", 0) or 0)
                runs = folder / "runs" / trial.trial_id
                subfolder(folder, "trials")
                write_json(record, {
                    "trial": trial.trial_id, "status": "stopped",
                    "settings": {k: _plain(v) for k, v in trial.config.items()},
                    "error": f"stopped early by ASHA after {done} iterations; cablegrad run "
                             f"--resume {runs} finishes its run",
                    "run_folder": f"runs/{trial.trial_id}" if runs.is_dir() else None,
                    "loss": r.get("loss"), "iterations": done, "metrics": {},
                    "wall_time": r.get("time_total_s")})
            settings = ", ".join(f"{k} = {_short(v)}" for k, v in trial.config.items())
            ended = f"{r.get('status', 'stopped')}"
            if r.get("status") == "complete":
                ended += f", loss {r.get('loss'):.6g}, metric {r.get('sweep_metric'):.6g}"
            elif r.get("status") == "failed":
                ended += f": {r.get('error')}"
            else:
                ended = f"stopped early after {r.get('iteration', 0)} iterations"
            say(f"trial {trial.trial_id} ({settings}): {ended}")

        def on_trial_error(self, iteration, trials, trial, **info):
            say(f"trial {trial.trial_id}: error in its worker (see results.md)")

    return Progress()


def _short(value: Any) -> str:
    value = _plain(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_short(v) for v in value) + "]"
    return str(value)


# ----------------------------------------------------------------------------- the sweep folder


def default_out(name: str) -> Path:
    """``sweeps/<name>-<date>-<time>`` under the current folder (a suffix if it exists)."""
    base = Path("sweeps") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out


def _sweep_folder_error(exc: RunFolderError, folder: Path) -> SweepError:
    text = str(exc).replace("cablegrad run --resume", "cablegrad sweep --resume")
    return SweepError(text.replace("run folder", "sweep folder"))


def _spec(sweep: Sweep, folder: Path, device: str | None) -> dict:
    """What every trial needs, as plain data (Ray ships it to the workers)."""
    run = dict(sweep.run)
    run["device"] = device or run["device"]
    return {"name": sweep.name, "sweep_dir": str(folder.resolve()), "base": sweep.base,
            "fixed": sweep.fixed, "scene_path": str(sweep.scene_path), "variant": sweep.variant,
            "tune": sweep.tune, "run": run}


def run_sweep(sweep_file: str | Path | None = None, *, out: str | Path | None = None,
              resume: str | Path | None = None, address: str | None = None,
              max_concurrent: int | None = None, device: str | None = None,
              num_cpus: int | None = None, say=print) -> dict:
    """Run a sweep, or resume one, and write its results.

    **Arguments:**

    - `sweep_file`: the sweep file (TOML, docs/sweeps.md); or `resume`: a sweep folder to
      continue (its finished trials are not run again).
    - `out`: the sweep folder (default ``sweeps/<name>-<date>-<time>``).
    - `address`: a Ray cluster to join (``ray start --head`` prints it); None starts a local
      Ray with `num_cpus` CPUs (default: all) and shuts it down at the end.
    - `max_concurrent`: most trials at once (default: the sweep file's, else the resources').
    - `device`: the trials' device (``cuda`` reserves ``[run] gpus_per_trial`` of a GPU each).
    - `say`: where progress lines go.

    **Returns:** ``{"folder", "trials": [record, ...], "best": record or None}``.

    **Raises:** :class:`SweepError` for a sweep file, folder or cluster that cannot be used
    (before Ray starts where it can be known without Ray).
    """
    from cablegrad._version import __version__

    if resume is not None:
        folder = Path(resume)
        for name in ("sweep.toml", "sweep.json", "scene.toml"):
            if not (folder / name).is_file():
                raise SweepError(f"{folder} is not a sweep folder (no {name}); give the folder "
                                 f"a `cablegrad sweep` wrote")
        try:
            lock = acquire_lock(folder)
        except RunFolderError as exc:
            raise _sweep_folder_error(exc, folder) from None
        try:
            info = read_json(inside(folder, "sweep.json"), "the sweep's settings")
            sweep = load_sweep(info.get("source"), text=inside(folder, "sweep.toml").read_text(),
                               base_dir=Path(info["base_dir"]),
                               scene_text=inside(folder, "scene.toml").read_text())
            for option, value in (("--max-concurrent", max_concurrent), ("--device", device)):
                recorded = info["max_concurrent" if option == "--max-concurrent" else "device"]
                if value is not None and value != recorded:
                    raise SweepError(f"--resume continues {folder} with the settings it was "
                                     f"started with ({option} {recorded}); drop {option} "
                                     f"{value}, or start a new sweep")
            return _execute(sweep, folder, info, address, num_cpus, say, resuming=True)
        finally:
            lock.release()

    sweep = load_sweep(sweep_file)
    import_ray()  # before the folder exists: without Ray nothing is left behind
    max_concurrent = max_concurrent or sweep.tune["max_concurrent"]
    folder = Path(out) if out is not None else default_out(sweep.name)
    info = {"cablegrad_version": __version__, "name": sweep.name,
            "source": str(sweep.source) if sweep.source else None,
            "base_dir": str(sweep.source.parent if sweep.source else Path.cwd()),
            "scene_path": str(sweep.scene_path), "variant": sweep.variant,
            "max_concurrent": max_concurrent, "device": device or sweep.run["device"],
            "started": time.strftime("%Y-%m-%dT%H:%M:%S")}

    def first_state(tmp: Path) -> None:
        inside(tmp, "sweep.toml").write_text(sweep.text)
        inside(tmp, "scene.toml").write_text(sweep.scene_text)
        write_json(inside(tmp, "sweep.json"), info)
        subfolder(tmp, "runs")
        subfolder(tmp, "trials")

    try:
        lock = create_folder(folder, first_state)
    except FolderExists:
        hint = (f"pass --resume {folder} to continue that sweep" if (folder / "sweep.toml")
                .is_file() else "choose another --out or empty it")
        raise SweepError(f"sweep folder {folder} already holds files; {hint}") from None
    except RunFolderError as exc:
        raise _sweep_folder_error(exc, folder) from None
    try:
        return _execute(sweep, folder, info, address, num_cpus, say, resuming=False)
    finally:
        lock.release()


def _execute(sweep: Sweep, folder: Path, info: dict, address, num_cpus, say, *,
             resuming: bool) -> dict:
    ray = connect(address, num_cpus)
    try:
        _, tune = import_ray()
        from ray.tune.search.basic_variant import BasicVariantGenerator

        spec = _spec(sweep, folder, info["device"])
        run = spec["run"]
        resources = {"cpu": run["cpus_per_trial"]}
        if str(run["device"] or "").startswith("cuda"):
            resources["gpu"] = run["gpus_per_trial"]
        trainable = tune.with_resources(tune.with_parameters(run_trial, spec=spec), resources)
        tune_dir = (folder / "tune").resolve()
        where = "on this machine" if address is None else f"on the Ray cluster at {address}"
        if resuming and tune.Tuner.can_restore(str(tune_dir)):
            say(f"resuming sweep {folder} {where}")
            tuner = tune.Tuner.restore(str(tune_dir), trainable, resume_errored=True)
        else:
            say(f"sweep {folder} {where}: {sweep.tune['num_samples']} sample(s) of "
                f"{', '.join(sweep.space)}")
            scheduler = None
            if sweep.asha is not None:
                from ray.tune.schedulers import ASHAScheduler

                # max_t beyond any run's iterations: the scheduler never stops a trial for
                # having reached it, so a trial it keeps ends by itself, with its pictures
                # and task metrics.
                scheduler = ASHAScheduler(
                    time_attr="iteration", metric="loss", mode="min", max_t=ASHA_MAX_T,
                    grace_period=sweep.asha["grace_period"],
                    reduction_factor=sweep.asha["reduction_factor"],
                    brackets=sweep.asha["brackets"])
            tuner = tune.Tuner(
                trainable, param_space=_param_space(sweep.space, tune),
                tune_config=tune.TuneConfig(
                    num_samples=sweep.tune["num_samples"], scheduler=scheduler,
                    max_concurrent_trials=info["max_concurrent"],
                    search_alg=BasicVariantGenerator(random_state=sweep.tune["seed"]),
                    trial_dirname_creator=lambda trial: trial.trial_id),
                run_config=tune.RunConfig(name="tune", storage_path=str(folder.resolve()),
                                          verbose=0,
                                          callbacks=[_progress_callback(tune, say, folder)],
                                          failure_config=tune.FailureConfig(max_failures=0)))
        grid = tuner.fit()
        trials = collect(folder, grid)
    finally:
        # A local Ray stops here; on a cluster only this driver disconnects.
        ray.shutdown()
    return write_results(folder, sweep, trials)


def collect(folder: Path, grid) -> list[dict]:
    """One record per trial: ``trials/<id>.json`` where the trial ended (complete, failed, or
    stopped by ASHA), else what Tune knows: an ``error`` (its worker died, or a bug) or
    ``interrupted`` (the sweep was stopped, e.g. by Ctrl-C, before it ended)."""
    records = []
    for result in grid:
        metrics = result.metrics or {}
        trial_id = metrics.get("trial_id") or Path(str(result.path)).name
        path = folder / "trials" / f"{trial_id}.json"
        if path.is_file():
            records.append(read_json(path, "a finished trial's record"))
            continue
        record = {"trial": trial_id, "settings": {k: _plain(v) for k, v in
                                                  (result.config or {}).items()},
                  "run_folder": f"runs/{trial_id}" if (folder / "runs" / trial_id).is_dir()
                  else None, "loss": None, "metrics": {},
                  "iterations": int(metrics.get("iteration", 0) or 0),
                  "wall_time": metrics.get("time_total_s")}
        if result.error is not None:
            lines = [line for line in str(result.error).splitlines() if line.strip()]
            record.update(status="error", error=_one_line(lines[-1] if lines else result.error))
        else:
            record.update(status="interrupted", error=f"interrupted after "
                                                      f"{record['iterations']} iterations; "
                                                      f"cablegrad sweep --resume {folder} "
                                                      f"continues it")
        records.append(record)
    return sorted(records, key=lambda r: r["trial"])


# ----------------------------------------------------------------------------- results


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return _short(value)


def best_trial(trials: list[dict], metric: str, mode: str) -> dict | None:
    """The complete trial of lowest (`mode` min) or highest metric, ties going to the lower
    final loss (a task metric is often 0 for several trials); None if none has one."""
    sign = 1.0 if mode == "min" else -1.0
    scored = [(sign * v, t.get("loss") if t.get("loss") is not None else math.inf, t)
              for t in trials if t.get("status") == "complete"
              and (v := _metric_value(t, metric)) is not None]
    if not scored:
        return None
    return min(scored, key=lambda s: (s[0], s[1]))[2]


def write_results(folder: Path, sweep: Sweep, trials: list[dict]) -> dict:
    """``results.csv``, ``results.md``, ``best.json`` and ``plots/metric.png`` of the sweep in
    `folder`; returns ``{"folder", "trials", "best"}``."""
    metric, mode = sweep.tune["metric"], sweep.tune["mode"]
    keys = list(sweep.space)
    task = sorted({k for t in trials for k in t.get("metrics", {})})
    columns = ["trial", "status", *keys, "loss", *task, "iterations", "wall_time_s",
               "run_folder", "error"]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(columns)
    for t in trials:
        writer.writerow([t["trial"], t["status"], *[json.dumps(t["settings"].get(k))
                                                     for k in keys],
                         t.get("loss"), *[t.get("metrics", {}).get(k) for k in task],
                         t.get("iterations"), t.get("wall_time"), t.get("run_folder"),
                         t.get("error") or ""])
    inside(folder, "results.csv").write_text(buffer.getvalue())

    best = best_trial(trials, metric, mode)
    best_doc = None if best is None else {
        "trial": best["trial"], "run_folder": best["run_folder"],
        "run_folder_absolute": str((folder / best["run_folder"]).resolve()),
        "metric": metric, "mode": mode, "value": _metric_value(best, metric),
        "loss": best.get("loss"), "settings": best["settings"]}
    write_json(inside(folder, "best.json"), best_doc)
    plot = plot_metric(folder, sweep, trials, best)

    md = [f"# Sweep {sweep.name}", "",
          f"Scene {sweep.scene_path.name}" + (f", variant {sweep.variant}" if sweep.variant
                                              else "")
          + f"; {mode}imise {metric}; {sweep.tune['num_samples']} sample(s)"
          + (f"; ASHA (grace period {sweep.asha['grace_period']}, reduction factor "
             f"{sweep.asha['reduction_factor']:g})" if sweep.asha else "") + ".", "",
          "Search space: " + "; ".join(f"`{k}` {kind} {_short(arg)}"
                                        for k, (kind, arg) in sweep.space.items()) + "."]
    if sweep.fixed:
        md += ["", "Set in every trial: " + "; ".join(f"`{k}` = {_short(v)}"
                                                      for k, v in sweep.fixed.items()) + "."]
    md += ["", "| " + " | ".join(["trial", "status", *[f"`{k}`" for k in keys], "final loss",
                                  *task, "iterations", "wall time (s)"]) + " |",
           "|" + " --- |" * (len(keys) + len(task) + 5)]
    for t in trials:
        md.append("| " + " | ".join([
            f"[{t['trial']}]({t['run_folder']})" if t.get("run_folder") else t["trial"],
            t["status"], *[_cell(t["settings"].get(k)) for k in keys], _cell(t.get("loss")),
            *[_cell(t.get("metrics", {}).get(k)) for k in task], str(t.get("iterations", "")),
            _cell(t.get("wall_time"))]) + " |")
    md.append("")
    if best is not None:
        md.append(f"Best ({mode} {metric}): trial {best['trial']}, {metric} "
                  f"{_metric_value(best, metric):.6g}, run folder {best['run_folder']} "
                  f"({', '.join(f'{k} = {_short(v)}' for k, v in best['settings'].items())}).")
    else:
        md.append(f"No trial completed with a value of {metric}.")
    notes = [t for t in trials if t.get("error")]
    if notes:
        md += ["", "Trials that did not complete:", ""]
        md += [f"- {t['trial']} ({t['status']}): {t['error']}" for t in notes]
    if plot:
        md += ["", f"![{metric} against each swept key]({plot})"]
    inside(folder, "results.md").write_text("\n".join(md) + "\n")
    return {"folder": folder, "trials": trials, "best": best}


def _as_number(value: Any) -> float | None:
    value = _plain(value)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    return None


def plot_metric(folder: Path, sweep: Sweep, trials: list[dict], best: dict | None) -> str | None:
    """``plots/metric.png``: the metric of every complete trial against each swept key (a
    categorical axis for values that are not numbers, a log axis for log-uniform keys)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    metric = sweep.tune["metric"]
    done = [(t, v) for t in trials if t.get("status") == "complete"
            and (v := _metric_value(t, metric)) is not None]
    if not done:
        return None
    keys = list(sweep.space)
    fig = Figure(figsize=(4.2 * len(keys), 3.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    for ax, key in zip(axes, keys, strict=True):
        values = [t["settings"].get(key) for t, _ in done]
        numbers = [_as_number(v) for v in values]
        if all(n is not None for n in numbers):
            xs = numbers
        else:
            labels = sorted({_short(v) for v in values})
            xs = [labels.index(_short(v)) for v in values]
            ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
        ys = [v for _, v in done]
        ax.scatter(xs, ys, color="tab:blue", zorder=2)
        for (t, v), x in zip(done, xs, strict=True):
            if best is not None and t["trial"] == best["trial"]:
                ax.scatter([x], [v], s=120, facecolors="none", edgecolors="tab:red", zorder=3,
                           label="best")
        if sweep.space[key][0] == "loguniform":
            ax.set_xscale("log")
        if min(ys) > 0 and max(ys) > 100 * min(ys):
            ax.set_yscale("log")  # losses of trials that did and did not do the task
        ax.set(xlabel=key, ylabel=metric)
        ax.grid(alpha=0.3)
        if best is not None:
            ax.legend(fontsize=8)
    fig.suptitle(f"sweep {sweep.name}: {metric} ({sweep.tune['mode']}) per trial", fontsize=10)
    fig.tight_layout()
    subfolder(folder, "plots")
    fig.savefig(inside(folder, "plots/metric.png"))
    return "plots/metric.png"


__all__ = ["DISTRIBUTIONS", "INSTALL", "Sweep", "SweepError", "apply_overrides", "check_key",
           "check_metric", "collect", "connect", "dump_toml", "flat_metrics", "import_ray",
           "load_sweep", "run_sweep", "run_trial", "scene_keys", "trial_scene",
           "write_results"]
