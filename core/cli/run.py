"""The ``cablegrad run`` and ``cablegrad gradcheck`` subcommands (added to the parser by
:func:`add_run_parsers`, so they stay self-contained)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

from cablegrad.cli.arguments import positive_float
from cablegrad.errors import CablegradError, InputError

#: Exit codes of ``cablegrad run`` besides 0 and the input errors' (2, from main).
EXIT_RUN_FAILED = 1
EXIT_INTERRUPTED = 130

#: What ``--resume`` may change, and what it refuses (the run's own settings).
RESUME_MAY_CHANGE = ("--iterations", "--lr", "--no-artifacts", "--no-progress")
RESUME_REFUSES = ("simulator", "renderer", "objective", "device", "method", "result", "variant",
                  "coverage", "upper", "starts", "seed")


def _refused_on_resume(args) -> list[str]:
    given = [f"--{f}" for f in RESUME_REFUSES if getattr(args, f) is not None]
    given += ["--quick"] if args.quick else []
    given += ["--estimate"] if getattr(args, "estimate", False) else []
    if getattr(args, "snapshot_resolution", None) is not None:  # run.json keeps the run's
        given.append("--snapshot-resolution")
    if args.out is not None and Path(args.out).absolute() != Path(args.resume).absolute():
        given.append("--out")
    if args.scene:
        given.insert(0, f"SCENE ({args.scene})")
    return given


def _note(message, category, filename, lineno, file=None, line=None):
    # Warnings of a run (a stale lock taken over, a torn log line dropped, the scene's model
    # warnings) as one line each.
    from cablegrad.errors import SceneWarning

    kind = "warning" if issubclass(category, SceneWarning) else "note"
    print(f"cablegrad: {kind}: {' '.join(str(message).split())}", file=sys.stderr)


def _cmd_run(args) -> int:
    """``cablegrad run``: a failed run, or one interrupted by Ctrl-C, ends with one line on
    stderr saying how to finish it (exit codes ``EXIT_RUN_FAILED``, ``EXIT_INTERRUPTED``)."""
    out = Path(args.resume) if args.resume else args.out
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _note
            return _run_or_resume(args, out)
    except KeyboardInterrupt:
        print(f"cablegrad: {_interrupted(args, out)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except CablegradError as exc:
        if getattr(exc, "run_folder", None) is None:
            raise  # an input error: main prints it (exit 2)
        print(f"cablegrad: error: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED


def _interrupted(args, out) -> str:
    from cablegrad.run.optimize import resume_command

    folder = out if out is not None else getattr(args, "_default_out", None)
    state = Path(folder) / "state.json" if folder is not None else None
    if state is None or not state.is_file():
        return "interrupted before the run folder was created; nothing to resume, run the " \
               "same command again"
    try:
        done = json.loads(state.read_text())["iteration"]
    except (OSError, ValueError, KeyError):
        done = "?"
    return f"interrupted after {done} iterations; resume with: {resume_command(folder)}"


def _run_or_resume(args, out):
    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.run.optimize import default_out, optimize, resume
    from cablegrad.scene.file import load_scene

    progress = not args.no_progress
    if args.resume:
        refused = _refused_on_resume(args)
        if refused:
            raise InputError(f"--resume continues {args.resume} with the settings it was "
                             f"started with, so it cannot honour {', '.join(refused)}; drop "
                             f"them (on resume only {', '.join(RESUME_MAY_CHANGE)} may be "
                             f"given), or start a new run with another --out")
        result = resume(args.resume, progress=progress, iterations=args.iterations, lr=args.lr,
                        artifacts=False if args.no_artifacts else None)
    else:
        if not args.scene:
            raise InputError("cablegrad run needs a SCENE (a scene file or a shipped scene's "
                             "name, e.g. 'example') or --resume DIR")
        if args.quick and args.variant:
            import argparse

            raise argparse.ArgumentTypeError("--quick and --variant exclude each other")
        variant = "quick" if args.quick else args.variant
        scene = load_scene(args.scene, variant=variant)
        if args.coverage is not None:
            from cablegrad.chain.gradcheck import with_coverage

            scene = with_coverage(scene, args.coverage)
        if args.estimate:
            from cablegrad.run.estimate import estimate, format_estimate

            print(format_estimate(estimate(scene, simulator=args.simulator,
                                           renderer=args.renderer, objective=args.objective,
                                           device=args.device, starts=args.starts)))
            return 0
        if out is None:
            # Chosen here so that Ctrl-C can name it.
            out = args._default_out = default_out(scene.name)
        pipe = Pipeline(scene, simulator=args.simulator, renderer=args.renderer,
                        objective=args.objective, device=args.device)
        result = optimize(pipe, iterations=args.iterations, lr=args.lr, method=args.method,
                          result=args.result, upper=args.upper, starts=args.starts,
                          seed=args.seed, out=out,
                          progress=progress, render_resolution=args.snapshot_resolution,
                          artifacts=not args.no_artifacts)
    s = result.summary
    print(f"run folder: {result.out}")
    print(f"  {s['simulator']} simulator, {s['renderer']} renderer, {s['objective']} objective;"
          f" {s['iterations']} iterations ({result.stopped})")
    print(f"  loss {s['loss'][0]:.6g} -> {result.loss:.6g}; pull ratios "
          f"{[round(v, 6) for v in result.p.ravel().tolist()]}")
    if s.get("starts"):
        st = s["starts"]
        losses = ", ".join("failed" if v is None else f"{v:.4g}" for v in st["final_loss"])
        print(f"  {st['count']} starts; the result is start {st['chosen']}'s (final losses "
              f"{losses}; plots/starts.png)")
    for name, m in s.get("metrics", {}).items():
        print(f"  {name}: " + ", ".join(f"{k} {v}" for k, v in m.items()))
    cables = s.get("cable_readout") or {}
    for name, pk in cables.get("peaks", {}).items():
        line = (f"  cable {name}: peak tension {pk['tension']:.4g} N (t = "
                f"{pk['time_tension']:.3g} s), peak stroke {pk['stroke'] * 1e3:.4g} mm")
        limit = cables.get("limits", {}).get(name)
        if limit:
            bounds = [f"{k} {limit[k]:g}" for k in ("max_tension", "max_stroke")
                      if limit[k] is not None]
            line += (f"; limits {', '.join(bounds)} "
                     f"{'respected' if limit['respected'] else 'EXCEEDED'} (tolerance "
                     f"{limit['tolerance']:.0%})")
        print(line)
    if cables.get("penalty"):
        print(f"  cable-limit penalty in the final loss: {cables['penalty']:.4g}")
    files = s.get("files", [])
    plots = [f for f in files if f.startswith("plots/")]
    if plots:
        print(f"  plots: {', '.join(str(result.out / f) for f in plots)}")
        shown = [f"{result.out / d}/" for d in ("snapshots", "distance_maps")
                 if any(f.startswith(d + "/") for f in files)]
        if "trajectory.gif" in files:
            shown.append(str(result.out / "trajectory.gif"))
        print(f"  pictures: {', '.join(shown)}")
    print(f"  summary: {result.out / 'summary.json'}")
    return 0


def _parse_list(text):
    return [t.strip() for t in text.split(",") if t.strip()] if text else None


def _cmd_gradcheck(args) -> int:
    import argparse

    import numpy as np

    from cablegrad.chain.gradcheck import gradcheck
    from cablegrad.cli.simulate import parse_pull_ratios
    from cablegrad.scene.file import load_scene

    for flag, names in (("--simulators", args.simulators), ("--renderers", args.renderers)):
        if names is not None and not _parse_list(names):
            raise argparse.ArgumentTypeError(f"{flag} {names!r} names no plugin; give "
                                             f"comma-separated names or leave {flag} out")
    p = None
    if args.p is not None:
        p = parse_pull_ratios(args.p)
    scene = load_scene(args.scene, variant="quick" if args.quick else None)
    result = gradcheck(scene, simulators=_parse_list(args.simulators),
                       renderers=_parse_list(args.renderers), fd=args.fd, p=p, eps=args.eps,
                       device=args.device, coverage=args.coverage)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    # The coverage each pair's renderer rendered, not the one asked for.
    rendered = sorted({q["coverage"] for q in result["pairs"]})
    print(f"dl/dp on {scene.name} at p = {result['p']} ({' and '.join(rendered)} coverage)")
    for q in result["skipped"]:
        print(f"  skipped renderer {q['renderer']}: {q['why']}")
    several = len(result["groups"]) > 1
    for group in result["groups"]:
        indent = "    " if several else "  "
        if several:  # pairs are compared within one physics only
            print(f"  physics {group['physics']!r}:")
        for q in result["pairs"]:
            if q["physics"] != group["physics"]:
                continue
            label = f" ({q['coverage']})" if len(rendered) > 1 else ""
            print(f"{indent}{q['simulator']:>12} + {q['renderer']:<12} loss {q['loss']:.8g}  "
                  f"grad {np.array2string(np.asarray(q['grad']), precision=6)}{label}")
        if group["fd"] is not None:
            print(f"{indent}{'finite differences':>27} grad "
                  f"{np.array2string(np.asarray(group['fd']), precision=6)}")
        print(f"{indent}largest relative difference between pairs: "
              f"{group['pair_rel_diff']:.3g}")
        if group["fd_rel_diff"] is not None:
            print(f"{indent}largest relative difference from finite differences: "
                  f"{group['fd_rel_diff']:.3g}")
    for physics, diff in result["between_physics_rel_diff"].items():
        print(f"  physics {physics!r} against {result['groups'][0]['physics']!r} (another "
              f"model, not checked): relative difference {diff:.3g}")
    print(f"  max_rel_diff {result['max_rel_diff']:.3g}")
    return 0


def _bound_value(text: str):
    """``"2.5"`` -> 2.5, ``"1,2,3"`` -> [1.0, 2.0, 3.0] (one bound, or one per cable)."""
    parts = [float(x) for x in text.split(",")]
    return parts[0] if len(parts) == 1 and "," not in text else parts


def _optimizer_argument(name: str, text: str) -> dict:
    """The ``add_argument`` keywords of the option setting the optimizer's `name`.

    The value is checked against the declaration of `name` in
    :class:`cablegrad.scene.model.OptimizerSettings` (its kind, and its ``choices`` as argparse
    ``choices``), with the message the scene file's ``[optimizer]`` and
    :func:`cablegrad.optimize` give.
    """
    import argparse

    from cablegrad.scene.model import OptimizerSettings
    from cablegrad.settings import check_value, schema_of

    key = schema_of(OptimizerSettings)[name]
    convert = {"posint": int, "count": int, "positive": float, "nonneg": float,
               "number": float, "bound": _bound_value}.get(key.kind, str)

    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = text  # the check names what was expected
        check_value(name, key, value, error=argparse.ArgumentTypeError)
        return value

    parse.__name__ = name  # argparse names the type in some of its messages
    shown = "" if key.choices else f"; {key.expected()}"
    return {"type": parse, "choices": key.choices,
            "help": f"{text}{shown} (default: the scene's [optimizer] {name})"}


def _coverage_argument() -> dict:
    """The ``add_argument`` keywords of ``--coverage`` (its choices from
    :class:`cablegrad.scene.model.RenderSettings`)."""
    from cablegrad.scene.model import RenderSettings
    from cablegrad.settings import schema_of

    return {"choices": schema_of(RenderSettings)["coverage"].choices,
            "help": "the rasterizers' coverage: hard (the paper's) or smooth (fractional across "
                    "the robot's outline, so the loss is continuous; docs/rendering.md) "
                    "(default: the scene's [render] coverage)"}


def _snapshot_resolution_argument() -> dict:
    """The ``add_argument`` keywords of ``--snapshot-resolution``, checked against
    :class:`cablegrad.scene.model.RenderSettings`' declaration (the scene file's key)."""
    import argparse

    from cablegrad.scene.model import RenderSettings
    from cablegrad.settings import check_value, schema_of

    key = schema_of(RenderSettings)["snapshot_resolution"]

    def snapshot_resolution(text: str):
        try:
            value = int(text)
        except ValueError:
            value = text  # the check names what was expected
        check_value("snapshot_resolution", key, value, error=argparse.ArgumentTypeError)
        return value

    return {"type": snapshot_resolution, "metavar": "N",
            "help": f"image side of the end-of-run snapshots and GIF, rendered by the run's "
                    f"renderer; {key.expected()} (default: the scene's [render] "
                    f"snapshot_resolution, {key.default})"}


def add_run_parsers(sub) -> None:
    """Add ``run`` and ``gradcheck`` to the ``cablegrad`` subparsers `sub`."""
    p = sub.add_parser(
        "run", help="optimise a scene's pull ratios and write a run folder",
        description="Optimise the pull ratios of SCENE (a scene file or a shipped scene's "
                    "name) by gradient descent through the chosen simulator, renderer and "
                    "objective, writing a run folder complete after every iteration "
                    "(docs/running.md). Settings default to the scene file's.")
    p.add_argument("scene", nargs="?", help="scene file or shipped scene name, e.g. 'example'")
    p.add_argument("--quick", action="store_true",
                   help="use the scene's quick variant ([variants.quick]) for a 2-core CPU")
    p.add_argument("--variant", help="use the scene's [variants.NAME] overrides")
    p.add_argument("--simulator", help="simulator plugin (default: the scene's, or auto)")
    p.add_argument("--renderer", help="renderer plugin (default: the scene's, or auto)")
    p.add_argument("--objective", help="objective plugin (default: the scene's)")
    # The optimizer's options are checked against OptimizerSettings' declarations, as the
    # scene file's [optimizer] and cablegrad.optimize are.
    p.add_argument("--iterations", **_optimizer_argument("iterations", "number of iterations"))
    p.add_argument("--lr", **_optimizer_argument("lr", "learning rate"))
    p.add_argument("--method", **_optimizer_argument(
        "method", "gd (the paper's gradient descent), adam, or lbfgs (bounded L-BFGS; wants "
                  "--coverage smooth)"))
    p.add_argument("--coverage", **_coverage_argument())
    p.add_argument("--result", **_optimizer_argument(
        "result", "the run's result: the pull ratios after the last step (last) or the "
                  "iterate of lowest loss (best)"))
    p.add_argument("--upper", **_optimizer_argument(
        "upper", "upper bound on the pull ratios: one number, or one per cable separated by "
                 "commas"))
    p.add_argument("--starts", **_optimizer_argument(
        "starts", "multi-start: optimise p = 0 and STARTS - 1 starting points drawn inside "
                  "[0, upper] together, one batched rollout per iteration; the result is the "
                  "best start's"))
    p.add_argument("--seed", **_optimizer_argument("seed", "seed of the drawn starting points"))
    p.add_argument("--device", help="cpu or cuda:N")
    p.add_argument("--out", type=Path, help="run folder (default runs/<scene>-<date>-<time>)")
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="continue the interrupted or failed run in DIR with its own settings "
                        "(only --iterations, --lr and --no-artifacts may change them)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--estimate", action="store_true",
                   help="do not optimise: print the expected time per iteration (forward + "
                        "backward) from a few timed steps, and the warm-up time separately")
    p.add_argument("--no-artifacts", action="store_true",
                   help="skip plots, maps, snapshots, GIF and ParaView output")
    p.add_argument("--snapshot-resolution", **_snapshot_resolution_argument())
    p.set_defaults(func=_cmd_run)

    g = sub.add_parser(
        "gradcheck", help="compare dl/dp across simulator-renderer pairs and finite differences",
        description="Compute dl/dp of SCENE with every requested simulator-renderer pair "
                    "(default: all installed) and, with --fd, central finite differences; "
                    "print them with the largest relative difference. The shipped scene "
                    "'gradcheck' is smooth enough for finite differences.")
    g.add_argument("scene", help="scene file or shipped scene name, e.g. 'gradcheck'")
    g.add_argument("--quick", action="store_true", help="use the scene's quick variant")
    g.add_argument("--simulators", help="comma-separated simulator names")
    g.add_argument("--renderers", help="comma-separated renderer names")
    g.add_argument("--fd", action="store_true", help="also central finite differences")
    g.add_argument("--eps", type=positive_float, default=5e-3,
                   help="finite-difference step in p (a number > 0)")
    g.add_argument("--p", help="comma-separated pull ratios to check at (default 0.3 each)")
    g.add_argument("--device", help="cpu or cuda:N")
    g.add_argument("--coverage", **_coverage_argument())
    g.add_argument("--json", action="store_true",
                   help='print {"pairs": [...], "fd": [...], "max_rel_diff": x} as JSON')
    g.set_defaults(func=_cmd_gradcheck)
