"""``cablegrad simulate``: a forward-only run at given pull ratios, with its trajectory artifacts.

``cablegrad simulate SCENE --p 0.5,0.2`` (or ``--keyframes FILE.json|.csv``, or
``--from-run RUNDIR`` for a run's result) simulates once, without optimising, and writes to
``--out`` (default ``runs/<scene>-simulate-<date>-<time>``): ``snapshots/``,
``trajectory.gif``, the ParaView series ``trajectory/``, and ``summary.json`` with the pull
ratios, the loss and the task metrics. The pictures and the series are made by the functions of
:mod:`cablegrad.run.artifacts` that a run's end uses, so they look the same.
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np

from cablegrad.cli.arguments import positive_int
from cablegrad.errors import InputError


def parse_pull_ratios(text: str) -> np.ndarray:
    """``"0.5,0.2"`` as ``[0.5, 0.2]``; ``"0,1;1,0"`` (keyframes separated by ``;``) as
    ``[[0, 1], [1, 0]]``.

    **Raises:** :class:`InputError` naming the entry that is not a number.
    """
    rows = []
    for row in text.split(";"):
        values = []
        for item in row.split(","):
            item = item.strip()
            try:
                v = float(item)
            except ValueError:
                raise InputError(f"--p {text!r}: {item!r} is not a number; give pull ratios "
                                 f"as P1,P2,... (one per cable; keyframes separated by ';')"
                                 ) from None
            values.append(v)
        rows.append(values)
    if len({len(r) for r in rows}) != 1:
        raise InputError(f"--p {text!r}: every keyframe needs the same number of pull ratios")
    return np.asarray(rows[0] if len(rows) == 1 else rows, dtype=np.float64)


def read_keyframes(path: Path) -> np.ndarray:
    """Pull ratios from a ``.json`` file (a list per cable or a list of keyframe lists, or an
    object with ``"p"``) or a ``.csv`` file (one keyframe per row, one column per cable; a
    header row of names is skipped).

    **Raises:** :class:`InputError` for a missing or unreadable file, naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--keyframes {path}: no such file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--keyframes {path}: cannot be read ({exc})") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"--keyframes {path}: not valid JSON ({exc})") from None
        if isinstance(data, dict):
            data = data.get("p")
        values = data
    elif path.suffix.lower() == ".csv":
        rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
        values = []
        for i, row in enumerate(rows):
            try:
                values.append([float(c) for c in row])
            except ValueError:
                if i == 0:
                    continue  # a header of cable names
                raise InputError(f"--keyframes {path}: row {i + 1} ({','.join(row)}) is not "
                                 f"numbers") from None
        if len(values) == 1:
            values = values[0]
    else:
        raise InputError(f"--keyframes {path}: expected a .json or .csv file")
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"--keyframes {path}: expected numbers, a list per cable or a list of "
                         f"keyframes") from None
    if arr.ndim not in (1, 2) or arr.size == 0:
        raise InputError(f"--keyframes {path}: expected a list of pull ratios or a list of "
                         f"keyframe lists, got shape {arr.shape}")
    return arr


def _from_run(folder: Path) -> tuple[np.ndarray, dict]:
    """The pull ratios of a run folder (its final result, else its latest state) and its
    ``run.json``."""
    folder = Path(folder)
    info_path = folder / "run.json"
    if not info_path.is_file():
        raise InputError(f"--from-run {folder}: not a run folder (no run.json)")
    docs = {}
    for name in ("run.json", "summary.json", "state.json"):
        path = folder / name
        if not path.is_file():
            docs[name] = {}
            continue
        try:
            docs[name] = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"{path} cannot be read as JSON ({exc}); restore it") from None
    info = docs["run.json"]
    if not isinstance(info, dict):
        raise InputError(f"{info_path} must hold a JSON object (a table), got "
                         f"{type(info).__name__}; restore it")
    summary, state = docs["summary.json"], docs["state.json"]
    final = summary.get("final") if isinstance(summary, dict) else None
    for name, where, holder in (("summary.json", "final p", final),
                                ("state.json", "p", state)):
        if isinstance(holder, dict) and "p" in holder:
            try:
                return np.asarray(holder["p"], dtype=np.float64), info
            except (TypeError, ValueError):
                raise InputError(f"{folder / name}: {where} must be an array of pull ratios, "
                                 f"got {str(holder['p'])[:60]}; restore it") from None
    raise InputError(f"--from-run {folder}: neither summary.json nor state.json holds pull "
                     f"ratios")


def _scene_of_run(folder: Path, info: dict):
    from cablegrad.scene.file import load_scene, parse_scene, read_scene_text, tomllib

    text_path = folder / (info.get("scene_file") or "scene.toml")
    if text_path.is_file():
        text = read_scene_text(text_path)
        source = Path(info["scene_source"]) if info.get("scene_source") else text_path
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{text_path} (the run's copy of its scene) is not valid TOML: "
                             f"{exc}") from None
        return parse_scene(data, source=source, text=text, variant=info.get("variant"))
    if info.get("scene_source"):
        return load_scene(info["scene_source"], variant=info.get("variant"))
    raise InputError(f"--from-run {folder}: the run kept no scene file; give SCENE")


def _default_out(name: str) -> Path:
    base = Path("runs") / f"{name}-simulate-{time.strftime('%Y%m%d-%H%M%S')}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out


def simulate_to_folder(pipe, p: np.ndarray, out: Path, *, frames: int = 24,
                       resolution: int | None = None, snapshot_times=None) -> dict:
    """Simulate `pipe`'s scene at `p` and write the trajectory artifacts to `out`.

    **Arguments:**

    - `pipe`: a :class:`cablegrad.Pipeline`.
    - `p`: pull ratios ``(C,)`` or ``(K, C)``.
    - `out`: a folder that does not exist or is empty.
    - `frames`: frames of the GIF and the ParaView series.
    - `resolution`: the snapshots' and GIF's image side (default: the scene's ``[render]
      snapshot_resolution``).
    - `snapshot_times`: times (s) of the snapshots (default: start, middle, end).

    **Returns:** the summary written to ``summary.json``.

    **Raises:** what the simulation raises; `out` is then not created, nor are the parent
    folders this call would have made.
    """
    p = pipe.simulator.check_pull_ratios(p)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"--out {out} exists and is not an empty folder; give a new folder")
    # Written in a hidden sibling and renamed into place at the end (as a run folder is), so a
    # simulation or a writer that fails leaves no folder behind.
    import shutil
    import tempfile

    from cablegrad.run.folder import NEW_PREFIX

    parent = out.absolute().parent
    created = []  # the parent folders this call makes, removed again if it fails
    for folder in (parent, *parent.parents):
        if folder.exists():
            break
        created.append(folder)
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=NEW_PREFIX, dir=parent))
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create it: {exc.strerror}; choose an --out you "
                         f"can write to") from None
    try:
        summary = _simulate_into(pipe, p, tmp, frames, resolution, snapshot_times)
        try:
            os.rename(tmp, out)  # over an empty folder too (POSIX)
        except OSError as exc:
            raise InputError(f"--out {out}: cannot create it: {exc.strerror}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for folder in created:   # innermost first; one that something else filled stays
            try:
                folder.rmdir()
            except OSError:
                break
        raise
    return summary


def _simulate_into(pipe, p, out: Path, frames, resolution, snapshot_times) -> dict:
    import imageio
    import imageio.v3 as iio

    from cablegrad.run.artifacts import (
        dense_rollout,
        exterior_camera,
        penetration_rollout,
        resting,
        shaded_frames,
        write_paraview_series,
    )
    from cablegrad.run.folder import inside, subfolder, write_json
    from cablegrad.run.metrics import task_metrics

    scene = pipe.scene
    if resolution is None:
        resolution = scene.render.snapshot_resolution
    started = time.time()
    ev = pipe.evaluate(p, grad=False)
    rest = pipe.evaluate(np.zeros_like(p), grad=False)
    times, traj = dense_rollout(pipe, p, frames)
    approach = penetration_rollout(pipe, p, with_times=True)
    still = resting(pipe, p)
    metrics = task_metrics(scene, ev.positions()[-1],
                           np.concatenate([traj, ev.positions(), approach[1]]),
                           rest.images_as("numpy"), ev.images_as("numpy"), approach)
    if still:
        for m in metrics.values():  # one pose: its closest approach has no time
            m.pop("closest_approach_time", None)
    camera = exterior_camera(scene, traj, resolution)
    rgb = shaded_frames(pipe, traj, camera)
    files = []
    subfolder(out, "snapshots")
    duration = scene.simulation.duration
    if still:
        # The resting pose at p, and at p = 0 (gravity alone) to compare it with.
        poses = np.stack([ev.positions()[-1], rest.positions()[-1]])
        for name, image in zip(("snapshots/resting.png", "snapshots/resting_p0.png"),
                               shaded_frames(pipe, poses, camera), strict=True):
            iio.imwrite(inside(out, name), image)
            files.append(name)
    for t in () if still else snapshot_times if snapshot_times is not None else (
            0.0, duration / 2, duration):
        i = int(np.argmin(np.abs(times - t)))
        name = f"snapshots/t{times[i]:.4f}s.png"
        iio.imwrite(inside(out, name), rgb[i])
        files.append(name)
    imageio.mimsave(inside(out, "trajectory.gif"), list(rgb), duration=0.1, loop=0)
    files.append("trajectory.gif")
    files += write_paraview_series(out, scene, times, traj)
    summary = {"status": "simulated", "scene": scene.name, "variant": scene.variant,
               **pipe.names, "device": pipe.device, "p": p.tolist(), "loss": ev.loss,
               "loss_at_rest": rest.loss, "frame_times": scene.simulation.frame_times.tolist(),
               "resting": still, "metrics": metrics, "seconds": time.time() - started,
               "files": sorted(files + ["summary.json"])}
    write_json(inside(out, "summary.json"), summary)
    return summary


def _cmd_simulate(args) -> int:
    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.scene.file import load_scene

    given = [n for n, v in (("--p", args.p), ("--keyframes", args.keyframes),
                            ("--from-run", args.from_run)) if v is not None]
    if len(given) != 1:
        raise InputError(f"cablegrad simulate needs exactly one of --p, --keyframes or "
                         f"--from-run, got {', '.join(given) or 'none'}")
    if args.quick and args.variant:
        raise InputError("--quick and --variant exclude each other")
    info = {}
    if args.from_run is not None:
        p, info = _from_run(args.from_run)
    elif args.keyframes is not None:
        p = read_keyframes(args.keyframes)
    else:
        p = parse_pull_ratios(args.p)
    variant = "quick" if args.quick else args.variant
    if args.scene:
        scene = load_scene(args.scene, variant=variant)
    elif args.from_run is not None:
        if variant is not None:
            raise InputError("--from-run without SCENE simulates the run's own scene; give "
                             "SCENE to use a variant")
        scene = _scene_of_run(Path(args.from_run), info)
    else:
        raise InputError("cablegrad simulate needs a SCENE (a scene file or a shipped scene's "
                         "name) unless --from-run gives the run's")
    pipe = Pipeline(scene, simulator=args.simulator or info.get("simulator"),
                    renderer=args.renderer or info.get("renderer"),
                    objective=args.objective or info.get("objective"), device=args.device)
    source = (f"--p {args.p!r}" if args.p is not None else f"--keyframes {args.keyframes}"
              if args.keyframes is not None else f"--from-run {args.from_run}")
    try:  # before the folder: bad pull ratios name the option they came from
        p = pipe.simulator.check_pull_ratios(p)
    except InputError as exc:
        cables = ", ".join(c.name for c in scene.cables)
        raise InputError(f"{source}: {exc} (give one pull ratio >= 0 per cable: "
                         f"{len(scene.cables)}, {cables})") from None
    out = args.out or _default_out(scene.name)
    summary = simulate_to_folder(pipe, p, out, frames=args.frames,
                                 resolution=args.resolution)
    if args.json:
        print(json.dumps({**summary, "out": str(out)}, indent=1))
        return 0
    if summary["resting"]:
        print(f"resting pose of {scene.name} at p = {summary['p']} ({pipe.names['simulator']}"
              f" simulator: the equilibrium, the same at every frame): loss "
              f"{summary['loss']:.6g} (at p = 0 {summary['loss_at_rest']:.6g})")
    else:
        print(f"simulated {scene.name} at p = {summary['p']}: loss {summary['loss']:.6g} "
              f"(at rest {summary['loss_at_rest']:.6g})")
    for name, m in summary["metrics"].items():
        print(f"  {name}: " + ", ".join(f"{k} {v}" for k, v in m.items()))
    shots = ", ".join(f for f in summary["files"] if f.startswith("snapshots/"))
    print(f"  pictures: {shots} in {out}; {out / 'trajectory.gif'}")
    print(f"  ParaView: {out / 'trajectory' / 'trajectory.pvd'}")
    print(f"  summary: {out / 'summary.json'}")
    return 0


def add_simulate_parser(sub) -> None:
    """Add ``simulate`` to the ``cablegrad`` subparsers `sub`."""
    p = sub.add_parser(
        "simulate", help="simulate given pull ratios and write the trajectory's pictures",
        description="Simulate SCENE once at the given pull ratios, without optimising, and "
                    "write snapshots, a GIF, a ParaView series and summary.json (pull ratios, "
                    "loss, task metrics) to --out.")
    p.add_argument("scene", nargs="?", help="scene file or shipped scene name (default with "
                                            "--from-run: the run's scene)")
    p.add_argument("--quick", action="store_true", help="use the scene's quick variant")
    p.add_argument("--variant", help="use the scene's [variants.NAME] overrides")
    p.add_argument("--p", help="pull ratios P1,P2,... (one per cable); keyframes separated by "
                               "';', e.g. '0,0;0.5,1'")
    p.add_argument("--keyframes", type=Path, metavar="FILE",
                   help="pull ratios from a .json or .csv file (one keyframe per row)")
    p.add_argument("--from-run", type=Path, metavar="RUNDIR",
                   help="the result of a run folder (its scene too, unless SCENE is given)")
    p.add_argument("--simulator", help="simulator plugin (default: the scene's)")
    p.add_argument("--renderer", help="renderer plugin (default: the scene's)")
    p.add_argument("--objective", help="objective plugin (default: the scene's)")
    p.add_argument("--device", help="cpu or cuda:N")
    p.add_argument("--frames", type=positive_int, default=24,
                   help="frames of the GIF and ParaView series (default 24)")
    p.add_argument("--resolution", type=positive_int,
                   help="snapshot image side in pixels (default: the scene's [render] "
                        "snapshot_resolution, 256 unless set)")
    p.add_argument("--out", type=Path, help="output folder (default "
                                            "runs/<scene>-simulate-<date>-<time>)")
    p.add_argument("--json", action="store_true", help="print summary.json's contents as JSON")
    p.set_defaults(func=_cmd_simulate)
