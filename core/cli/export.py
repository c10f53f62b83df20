"""``cablegrad export``: a run's result as the schedule a motor controller takes.

The result's pull ratios are simulated again with the run's scene and simulator, with a frame
every ``1 / rate`` seconds (rounded to whole steps), and each cable's stroke (m of cable pulled
in since the rest shape) and tension (N at its base interval) are written at those times
(docs/physics.md, "Cable tension and stroke").
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from cablegrad.cli.arguments import positive_float
from cablegrad.errors import InputError

FORMATS = ("csv", "json")


def control_schedule(folder: Path, rate: float = 100.0, *, device: str | None = None) -> dict:
    """The result of run folder `folder` as a stroke and tension schedule at `rate` Hz.

    **Arguments:**

    - `folder`: a run folder (its ``summary.json`` final result, else its latest state).
    - `rate`: samples per second (> 0); the samples lie at ``k / rate`` s rounded to steps,
      from 0 to the rollout's end.
    - `device`: where to simulate (default: the run's).

    **Returns:** ``{"scene", "simulator", "rate_hz", "p", "times", "cables": {name:
    {"stroke_m", "tension_N", "pull_ratio"}}}`` with plain lists.
    """
    from cablegrad.cli.simulate import _from_run, _scene_of_run
    from cablegrad.frameworks import to_numpy
    from cablegrad.plugin.registry import resolve_name
    from cablegrad.plugin.registry import simulator as make_simulator
    from cablegrad.run.folder import check_no_links, describe_holder, lock_holder
    from cablegrad.scene.cable_readout import cable_readout, pull_ratios_at

    if not (np.isfinite(rate) and rate > 0):
        raise InputError(f"--rate must be a number of samples per second > 0, got {rate}")
    folder = Path(folder)
    if folder.is_dir():
        check_no_links(folder)
        holder = lock_holder(folder)
        if holder is not False:
            raise InputError(f"{folder} is still running (locked by {describe_holder(holder)});"
                             f" export its result once the run has ended")
    p, info = _from_run(folder)
    scene = _scene_of_run(folder, info)
    sim = scene.simulation
    if rate * sim.dt > 1 + 1e-9:
        # Samples lie on steps: a rate above one per step only repeats them (and an absurd one
        # would allocate its sample times before finding that out).
        raise InputError(f"--rate {rate:g} Hz is above one sample per time step ({1 / sim.dt:g} "
                         f"Hz for dt = {sim.dt:g} s); give --rate {1 / sim.dt:g} or less")
    steps = np.unique(np.round(np.arange(1, int(np.floor(sim.duration * rate + 1e-9)) + 1)
                               / rate / sim.dt).astype(np.int64))
    steps = steps[(steps >= 1) & (steps <= sim.num_steps)]
    if len(steps) == 0:
        raise InputError(f"--rate {rate:g} Hz gives no sample within the {sim.duration:g} s "
                         f"rollout; use a higher rate")
    times = steps * sim.dt
    dense = dataclasses.replace(scene, simulation=dataclasses.replace(sim, frame_times=times))
    name = resolve_name("simulators", info.get("simulator") or scene.backends.simulator)
    simulator = make_simulator(name, dense, device=device or info.get("device") or "cpu",
                               **(info.get("simulator_options") or {}))
    X = to_numpy(simulator.simulate(p)).astype(np.float64)
    times = np.concatenate([[0.0], times])
    X = np.concatenate([scene.robot.nodes[None], X])
    readout = cable_readout(scene, X, times, p)
    pulls = pull_ratios_at(p, times, sim.duration)
    cables = {n: {"stroke_m": readout.stroke[:, c].tolist(),
                  "tension_N": readout.tension[:, c].tolist(),
                  "pull_ratio": pulls[:, c].tolist()} for c, n in enumerate(readout.names)}
    return {"scene": scene.name, "simulator": name, "rate_hz": float(rate),
            "p": np.asarray(p).tolist(), "times": times.tolist(), "cables": cables}


def write_schedule(schedule: dict, path: Path, fmt: str) -> None:
    """Write `schedule` (from :func:`control_schedule`) as ``csv`` (a header ``time_s``, then
    ``<cable>_stroke_m``, ``<cable>_tension_N`` per cable) or ``json``."""
    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    from cablegrad.run.folder import write_text

    path = Path(path)
    if fmt == "json":
        write_text(path, json.dumps(schedule, indent=1) + "\n")
        return
    names = list(schedule["cables"])
    header = ["time_s"] + [f"{n}_{q}" for n in names for q in ("stroke_m", "tension_N")]
    columns = [schedule["times"]] + [schedule["cables"][n][q] for n in names
                                     for q in ("stroke_m", "tension_N")]
    rows = [",".join(f"{v:.9g}" for v in row) for row in zip(*columns, strict=True)]
    write_text(path, ",".join(header) + "\n" + "\n".join(rows) + "\n")


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that cannot be written as a file, before simulating."""
    if out.is_dir():
        raise InputError(f"--out {out} is a folder; give a file name, e.g. {out / 'control.csv'}")
    if not out.parent.is_dir():
        raise InputError(f"--out {out}: the folder {out.parent} does not exist; create it or "
                         f"give another --out")


def _cmd_export(args) -> int:
    from cablegrad.run.folder import inside

    rate = f"{args.rate:g}".replace(".", "p").replace("+", "")
    if args.out is not None:
        out = Path(args.out)
    elif Path(args.run_folder).is_dir():
        # Into the run folder: through its inside-the-folder check, as every file a run writes.
        out = inside(Path(args.run_folder), f"control_{rate}hz.{args.format}")
    else:
        out = Path(args.run_folder) / f"control_{rate}hz.{args.format}"
    _check_out(out)
    schedule = control_schedule(args.run_folder, args.rate, device=args.device)
    try:
        write_schedule(schedule, out, args.format)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write it: {exc.strerror}") from None
    print(f"wrote {out}: {len(schedule['times'])} samples at {args.rate:g} Hz of "
          f"{', '.join(schedule['cables'])} (stroke m, tension N)")
    for name, c in schedule["cables"].items():
        print(f"  {name}: peak tension {max(c['tension_N']):.4g} N, peak stroke "
              f"{max(abs(v) for v in c['stroke_m']) * 1e3:.4g} mm")
    return 0


def add_export_parser(sub) -> None:
    """Add ``export`` to the ``cablegrad`` subparsers `sub`."""
    p = sub.add_parser(
        "export", help="write a run's per-cable stroke and tension schedule (csv or json)",
        description="Simulate a run folder's result again with a sample every 1/RATE seconds "
                    "and write each cable's stroke (m pulled in since rest) and tension (N at "
                    "its base interval), the schedule a motor controller takes.")
    p.add_argument("run_folder", type=Path, help="a run folder written by `cablegrad run`")
    p.add_argument("--format", choices=FORMATS, default="csv", help="csv (default) or json")
    p.add_argument("--rate", type=positive_float, default=100.0,
                   help="samples per second (default 100)")
    p.add_argument("--device", help="cpu or cuda:N (default: the run's)")
    p.add_argument("--out", type=Path, help="output file (default "
                                            "RUN_FOLDER/control_<rate>hz.<format>)")
    p.set_defaults(func=_cmd_export)
