"""The ``cablegrad sweep`` subcommand (added to the parser by :func:`add_sweep_parser`): a sweep
over scene settings on Ray Tune (docs/sweeps.md). Ray is imported only once a sweep runs."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

from cablegrad.cli.arguments import positive_int
from cablegrad.errors import InputError

#: Exit codes besides 0 and the input errors' (3, from main).
EXIT_NO_TRIAL = 1
EXIT_INTERRUPTED = 130


def _note(message, category, filename, lineno, file=None, line=None):
    print(f"cablegrad: note: {message}", file=sys.stderr)


def _say(text: str) -> None:
    print(text, flush=True)


def _cmd_sweep(args) -> int:
    """``cablegrad sweep``: prints one line per ended trial and the results' files; exit code
    ``EXIT_NO_TRIAL`` when no trial completed."""
    from cablegrad.run.sweep import run_sweep

    if args.resume is not None:
        if args.sweep_file or args.out is not None:
            given = [f"SWEEP_FILE ({args.sweep_file})"] if args.sweep_file else []
            given += ["--out"] if args.out is not None else []
            raise InputError(f"--resume continues the sweep in {args.resume} with its own sweep "
                             f"file; drop {', '.join(given)}")
    elif not args.sweep_file:
        raise InputError("cablegrad sweep needs a SWEEP_FILE (docs/sweeps.md) or --resume DIR")
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _note
            done = run_sweep(args.sweep_file, out=args.out, resume=args.resume,
                             address=args.address, max_concurrent=args.max_concurrent,
                             device=args.device, num_cpus=args.cpus, say=_say)
    except KeyboardInterrupt:
        folder = args.resume or args.out
        tail = f"; resume with: cablegrad sweep --resume {folder}" if folder else \
            "; resume with: cablegrad sweep --resume DIR (the sweep folder it printed)"
        print(f"cablegrad: sweep interrupted{tail}", file=sys.stderr)
        return EXIT_INTERRUPTED
    folder, trials, best = done["folder"], done["trials"], done["best"]
    if any(t["status"] == "interrupted" for t in trials):
        print(f"cablegrad: sweep interrupted; the tables so far are in {folder}; resume with: "
              f"cablegrad sweep --resume {folder}", file=sys.stderr)
        return EXIT_INTERRUPTED
    counts = {}
    for t in trials:
        counts[t["status"]] = counts.get(t["status"], 0) + 1
    print(f"sweep folder: {folder}")
    print(f"  {len(trials)} trials: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    print(f"  results: {folder / 'results.md'}, {folder / 'results.csv'}")
    if (folder / "plots" / "metric.png").is_file():
        print(f"  plot: {folder / 'plots' / 'metric.png'}")
    if best is None:
        print("cablegrad: error: no trial completed; results.md says why each ended",
              file=sys.stderr)
        return EXIT_NO_TRIAL
    print(f"  best: trial {best['trial']}, run folder {folder / best['run_folder']} "
          f"({', '.join(f'{k} = {v}' for k, v in best['settings'].items())})")
    return 0


def add_sweep_parser(sub) -> None:
    """Add ``sweep`` to the ``cablegrad`` subparsers `sub`."""
    p = sub.add_parser(
        "sweep", help="sweep scene settings on Ray Tune, one run folder per trial",
        description="Run the trials of SWEEP_FILE (TOML, docs/sweeps.md): runs of a scene "
                    "with dotted scene keys drawn from a search space, scheduled by Ray Tune "
                    "on this machine or on a Ray cluster (--address). The sweep folder holds "
                    "each trial's run folder, results.csv, results.md, a plot and best.json. "
                    'Needs the sweep extra: pip install "cablegrad[sweep]".')
    p.add_argument("sweep_file", nargs="?", metavar="SWEEP_FILE", help="the sweep file")
    p.add_argument("--out", type=Path,
                   help="sweep folder (default sweeps/<name>-<date>-<time>)")
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="continue the sweep in DIR; its finished trials are not run again")
    p.add_argument("--address", metavar="ADDR",
                   help="join the Ray cluster at ADDR (`ray start --head` prints it) instead of "
                        "starting Ray on this machine")
    p.add_argument("--max-concurrent", type=positive_int, metavar="N",
                   help="most trials at once (default: the sweep file's [tune] max_concurrent, "
                        "else as many as the CPUs allow)")
    p.add_argument("--device", help="the trials' device: cpu or cuda (each trial reserves "
                                    "[run] gpus_per_trial of a GPU)")
    p.add_argument("--cpus", type=positive_int, metavar="N",
                   help="CPUs of the local Ray (default: all of this machine's)")
    p.set_defaults(func=_cmd_sweep)
