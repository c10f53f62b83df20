"""What the viewer shows, as numpy arrays: no web framework here, so it is tested on its own.

- :func:`load_run` reads a run folder: its scene (the ``scene.toml`` it ran), the result's pull
  ratios, the result's trajectory (the ParaView series ``trajectory/`` the run's end wrote; a
  rollout at the result when the run has none yet), the log's loss and pull-ratio curves and
  the starts of a multi-start run.
- :func:`scene_rollout` simulates a scene at given pull ratios with a pipeline and returns the
  same :class:`Playback` plus the loss, the task metrics and the rigs' depth images.
- :func:`cable_polylines` and :func:`cable_tensions` give each cable's via points at a frame
  and its tension, the same readout as a run's ``cables.csv``.
"""

from __future__ import annotations

import contextlib
import io
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cablegrad.errors import InputError

#: Frames of a rollout the viewer plays (as a run's trajectory: 24 plus the rest state).
PLAYBACK_FRAMES = 24


@dataclass
class Playback:
    """A trajectory to play: ``times (F,)`` seconds and node positions ``(F, N, 3)``, with the
    pull ratios ``p`` it was simulated at (``(C,)`` or ``(K, C)``)."""

    times: np.ndarray
    positions: np.ndarray
    p: np.ndarray


@dataclass
class RunView:
    """A run folder as the viewer shows it.

    **Fields:**

    - `folder`: the run folder; `scene`: the :class:`cablegrad.Scene` it ran.
    - `info`: ``run.json``; `summary`: ``summary.json`` (``{}`` when there is none).
    - `playback`: the result's trajectory; `trajectory_source`: where it came from
      (``"trajectory/trajectory.pvd"`` or ``"simulated"``).
    - `history`: the log's rows (``iteration``, ``loss``, ``p``, ...).
    - `starts`: ``summary.json``'s ``starts`` of a multi-start run (None for one start).
    """

    folder: Path
    scene: object
    info: dict
    summary: dict
    playback: Playback | None
    trajectory_source: str
    history: list[dict] = field(default_factory=list)
    starts: dict | None = None

    @property
    def chosen_start(self) -> int | None:
        return None if not self.starts else self.starts.get("chosen")


def _read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} ({what}) cannot be read ({exc}); give a folder that "
                         f"`cablegrad run` wrote") from None
    if not isinstance(data, dict):
        raise InputError(f"{path} ({what}) is not a JSON object; give a folder that "
                         f"`cablegrad run` wrote")
    return data


def is_run_folder(path: Path) -> bool:
    """Whether `path` is a folder with a ``run.json`` (what every run folder holds first)."""
    return Path(path).is_dir() and (Path(path) / "run.json").is_file()


def read_paraview_series(pvd: Path, num_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """``(times (F,), positions (F, N, 3))`` of a ParaView series written by
    :func:`cablegrad.run.artifacts.write_paraview_series`.

    **Raises:** :class:`InputError` naming the file that is missing, unreadable or holds a mesh
    of another node count than the scene's (`num_nodes`).
    """
    import meshio

    try:
        root = ET.parse(pvd).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(f"{pvd}: not a readable ParaView series ({exc})") from None
    times, positions = [], []
    for entry in root.iter("DataSet"):
        name = entry.get("file") or ""
        path = pvd.parent / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise InputError(f"{pvd}: entry {name!r} points outside the series' folder")
        try:
            # meshio prints and calls sys.exit(1) on a file it cannot parse: keep both here.
            with contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):
                mesh = meshio.read(path)
            t = float(entry.get("timestep"))
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - meshio raises many kinds
            why = "not a VTU mesh" if isinstance(exc, SystemExit) else str(exc)
            raise InputError(f"{path}: cannot be read as a frame of {pvd.name} ({why})") from None
        if mesh.points.shape != (num_nodes, 3):
            raise InputError(f"{path}: {mesh.points.shape[0]} nodes, but the run's scene has "
                             f"{num_nodes}; the series is not this run's")
        times.append(t)
        positions.append(np.asarray(mesh.points, dtype=np.float64))
    if not times:
        raise InputError(f"{pvd}: the series holds no frames")
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], np.stack(positions)[order]


def run_pull_ratios(summary: dict, state: dict) -> np.ndarray | None:
    """The run's result (``summary.json`` ``final``); for a run that failed or is still going,
    its best iterate so far (``best``: the failing iterate itself may not simulate), else its
    latest state's pull ratios."""
    for key in ("final", "best"):
        entry = summary.get(key)
        if isinstance(entry, dict) and "p" in entry:
            return np.asarray(entry["p"], dtype=np.float64)
    if "p" in state:
        return np.asarray(state["p"], dtype=np.float64)
    return None


def scene_of_run(folder: Path, info: dict):
    """The scene a run ran: its ``scene.toml`` (the text exactly as run, with its variant),
    else the scene source ``run.json`` names.

    **Raises:** :class:`InputError` when the run kept neither; the scene's own errors
    (:class:`cablegrad.errors.SceneError`) when it no longer loads.
    """
    from cablegrad.scene.file import load_scene, parse_scene, tomllib

    text_path = folder / (info.get("scene_file") or "scene.toml")
    if text_path.is_file():
        text = text_path.read_text()
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{text_path}: not valid TOML ({exc}); the run wrote it, so it "
                             f"was damaged: restore it") from None
        source = Path(info["scene_source"]) if info.get("scene_source") else text_path
        return parse_scene(table, source=source, text=text, variant=info.get("variant"))
    if info.get("scene_source"):
        return load_scene(info["scene_source"], variant=info.get("variant"))
    raise InputError(f"{folder}: the run kept no scene file (scene.toml) and run.json names "
                     f"no scene_source; restore scene.toml")


def load_run(folder: Path, *, simulate=None) -> RunView:
    """Read the run folder `folder` for the viewer.

    **Arguments:**

    - `folder`: a folder ``cablegrad run`` wrote.
    - `simulate`: called as ``simulate(scene, p)`` and returning a :class:`Playback` when the
      run has no trajectory series yet (a run still going, or one run with ``--no-artifacts``);
      None leaves `playback` None then.

    **Raises:** :class:`InputError` when `folder` is not a run folder (no ``run.json``) or a
    file the viewer needs is damaged, naming it.
    """
    from cablegrad.run.folder import read_log

    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{folder}: no such file or folder; give a run folder or a scene")
    if not is_run_folder(folder):
        raise InputError(f"{folder} is not a run folder (it has no run.json); give a folder "
                         f"that `cablegrad run` wrote, or a scene file")
    info = _read_json(folder / "run.json", "the run's settings")
    summary = _read_json(folder / "summary.json", "the run's summary") \
        if (folder / "summary.json").is_file() else {}
    state = _read_json(folder / "state.json", "the run's state") \
        if (folder / "state.json").is_file() else {}
    scene = scene_of_run(folder, info)
    completed = int(state.get("iteration", 0)) if isinstance(state.get("iteration"), int) else 0
    history, _ = read_log(folder / "log.jsonl", completed)
    p = run_pull_ratios(summary, state)
    if p is not None and not (p.ndim in (1, 2) and p.shape[-1] == scene.num_cables
                              and np.all(np.isfinite(p))):
        raise InputError(f"{folder}: the run's pull ratios have shape {p.shape} (or are not "
                         f"finite), but its scene has {scene.num_cables} cable(s); summary.json "
                         f"or state.json was changed from outside: restore it")
    playback, source = None, "none"
    pvd = folder / "trajectory" / "trajectory.pvd"
    if pvd.is_file():
        times, positions = read_paraview_series(pvd, scene.robot.num_nodes)
        if p is None:
            p = np.zeros(scene.num_cables)
        playback, source = Playback(times, positions, p), "trajectory/trajectory.pvd"
    elif simulate is not None:
        if p is None:
            p = np.zeros(scene.num_cables)
        playback, source = simulate(scene, p), "simulated"
    starts = summary.get("starts") if isinstance(summary.get("starts"), dict) else None
    return RunView(folder, scene, info, summary, playback, source, history, starts)


def pull_ratio_curves(history: list[dict], cable_names: list[str],
                      start: int | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(iterations, {label: pull ratio per iteration})`` from the log (one curve per cable,
    and per keyframe ``"<cable> key <k>"``); for a multi-start run, start `start`'s."""
    it = np.array([r["iteration"] for r in history], dtype=np.float64)
    rows = []
    for r in history:
        p = r["starts"]["p"][start] if start is not None and "starts" in r else r["p"]
        rows.append(np.ravel(np.asarray(p, dtype=np.float64)))
    curves: dict[str, np.ndarray] = {}
    if not rows:
        return it, curves
    values = np.stack(rows)
    keyframes = values.shape[1] // max(len(cable_names), 1)
    for j in range(values.shape[1]):
        name = cable_names[j % len(cable_names)]
        curves[name if keyframes <= 1 else f"{name} key {j // len(cable_names)}"] = values[:, j]
    return it, curves


def loss_curve(history: list[dict], start: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(iterations, loss)`` from the log; a failed start's missing loss is NaN."""
    it = np.array([r["iteration"] for r in history], dtype=np.float64)
    loss = [r["starts"]["loss"][start] if start is not None and "starts" in r else r["loss"]
            for r in history]
    return it, np.array([np.nan if v is None else v for v in loss], dtype=np.float64)


def cable_polylines(scene, positions: np.ndarray) -> list[np.ndarray]:
    """Each cable's via points ``(H_c, 3)`` for node positions ``(N, 3)``: the barycentric
    embedding the simulators use (``scene.cable_model.W()``)."""
    model = scene.cable_model
    vias = model.W() @ np.asarray(positions, dtype=np.float64)
    off = model.via_offsets
    return [vias[off[c]:off[c + 1]] for c in range(model.num_cables)]


def cable_tensions(scene, playback: Playback) -> np.ndarray:
    """Tension (N) at each cable's base interval, ``(F, C)``, at every frame of `playback`
    (:func:`cablegrad.scene.cable_readout.cable_readout`, as ``cables.csv``)."""
    from cablegrad.scene.cable_readout import cable_readout

    return np.asarray(cable_readout(scene, playback.positions, playback.times,
                                    playback.p).tension, dtype=np.float64)


def tension_colors(tension: np.ndarray, peak: float) -> np.ndarray:
    """RGB ``uint8 (..., 3)`` for tensions (N): from blue (0) to red (`peak`), viridis-free so
    slack and taut read at a glance."""
    t = np.clip(np.asarray(tension, dtype=np.float64) / max(peak, 1e-12), 0.0, 1.0)[..., None]
    slack, taut = np.array([60, 110, 230.0]), np.array([230, 40, 40.0])
    return np.round(slack + t * (taut - slack)).astype(np.uint8)


@dataclass
class SceneState:
    """One simulated pose of a scene for given pull ratios.

    **Fields:**

    - `playback`: the rollout to play (rest state plus :data:`PLAYBACK_FRAMES` frames).
    - `loss`: the objective's loss at `p` (cable-limit penalty included).
    - `metrics`: :func:`cablegrad.run.metrics.task_metrics` of the pose.
    - `images`: ``{object: numpy ObjectImages}`` of the rigs at the loss frames.
    - `seconds`: wall time of the two rollouts and the scoring.
    """

    playback: Playback
    loss: float
    metrics: dict
    images: dict
    seconds: float


def scene_rollout(pipe, p, rest_images: dict, progress=None) -> SceneState:
    """Simulate `pipe`'s scene at pull ratios `p`: a rollout for the loss, images and metrics,
    and one with :data:`PLAYBACK_FRAMES` evenly spaced frames to play.

    **Arguments:**

    - `pipe`: a :class:`cablegrad.Pipeline`.
    - `p`: pull ratios ``(C,)`` or ``(K, C)``.
    - `rest_images`: the rigs' images at p = 0 (``contact_fraction``'s "before").
    - `progress`: called with a fraction in [0, 1] and a label as the steps finish.
    """
    import time

    from cablegrad.run.artifacts import dense_rollout
    from cablegrad.run.metrics import task_metrics

    started = time.perf_counter()
    tell = progress or (lambda fraction, label: None)
    p = pipe.simulator.check_pull_ratios(p)
    tell(0.0, "simulating the loss frames")
    ev = pipe.evaluate(p, grad=False)
    tell(0.5, "simulating the trajectory")
    times, positions = dense_rollout(pipe, p, PLAYBACK_FRAMES)
    images = ev.images_as("numpy")
    metrics = task_metrics(pipe.scene, ev.positions()[-1],
                           np.concatenate([positions, ev.positions()]), rest_images, images)
    tell(1.0, "done")
    return SceneState(Playback(times, positions, p), float(ev.loss), metrics, images,
                      time.perf_counter() - started)


def depth_mosaic(images, frame: int = -1) -> np.ndarray:
    """The six interior views of one rig as one RGB ``uint8`` image (two rows of three): the
    robot's depth at the given loss frame, near bright, with the object's own surface grey
    where the robot is not seen and white where neither is."""
    from cablegrad.run.metrics import covered

    rd = np.asarray(images.robot_depth[frame], dtype=np.float64)
    rm = covered(images.robot_mask[frame])
    om = covered(images.object_mask)
    views, h, w = rd.shape
    seen = rd[rm]
    lo, hi = (float(seen.min()), float(seen.max())) if seen.size else (0.0, 1.0)
    shade = 1.0 - 0.75 * (rd - lo) / max(hi - lo, 1e-12)
    robot = np.array([242, 140, 51.0])
    rgb = np.full((views, h, w, 3), 255.0)
    rgb[om & ~rm] = 170.0
    rgb[rm] = robot * shade[rm][:, None]
    cols = 3
    rows = -(-views // cols)
    out = np.full((rows * (h + 2), cols * (w + 2), 3), 255, np.uint8)
    for v in range(views):
        r, c = divmod(v, cols)
        out[r * (h + 2):r * (h + 2) + h, c * (w + 2):c * (w + 2) + w] = np.clip(rgb[v], 0, 255)
    return out
