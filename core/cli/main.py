"""The ``cablegrad`` command line: a thin layer over the Python API.

Exit codes (docs/cli.md): 0 success; 1 a run or simulation that failed (it diverged, or a run
ended ``failed``); 2 a usage error (unknown command or option, from argparse); 3 an input
error (a scene, scene file, plugin name or option that cannot be used; ``scene check`` finding
an error); 130 interrupted (Ctrl-C).

With ``--json`` a command prints one JSON document alone on stdout: whatever else is written
while it runs (a framework's banner, kernel compile messages, a plugin that prints) goes to
stderr, at the level of Python's ``sys.stdout`` and of file descriptor 1 alike.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import textwrap

from cablegrad.errors import CablegradError, SimulationError

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _cmd_plugins(args) -> int:
    from cablegrad.plugin.registry import describe

    info = describe()
    if args.json:
        print(json.dumps(info, indent=2))
        return EXIT_OK
    for kind in ("simulators", "renderers", "objectives"):
        print(f"{kind}:")
        if not info[kind]:
            print("  (none registered)")
        for r in info[kind]:
            if r["available"]:
                state = "available"
            elif r.get("extra") and "not installed" in (r.get("error") or ""):
                state = f"missing: pip install 'cablegrad[{r['extra']}]'"
            else:
                state = f"unavailable: {r.get('error')}"
            batch = f"batch {r['batch']:<7} " if "batch" in r else ""
            coverage = f"coverage {'+'.join(r['coverages']):<11} " if "coverages" in r else ""
            print(f"  {r['name']:<12} {r['framework']:<6} devices {','.join(r['devices']):<9} "
                  f"{batch}{coverage}{state}")
    # Robot generators: a scene file's [robot] generator = NAME, with params = {...}.
    print("generators:")
    if not info["generators"]:
        print("  (none registered)")
    for g in info["generators"]:
        params = ", ".join(g["parameters"]) or "none"
        print(textwrap.fill(f"params {params}", 100, initial_indent=f"  {g['name']:<12} ",
                            subsequent_indent=" " * 22))
    print("plugins:")
    for p in info["plugins"]:
        state = "loaded" if p["available"] else f"unavailable: {p['error']}"
        print(f"  {p['name']:<12} {state} ({p['source']})")
        for problem in p["problems"]:
            print(f"  {'':<12} problem: {problem}")
    return EXIT_OK


def _print_scene(summary: dict) -> None:
    r, s = summary["robot"], summary["simulation"]
    print(f"scene {summary['name']}: {summary['source']}")
    print(f"  robot      {r['nodes']} nodes, {r['tetrahedra']} tetrahedra, "
          f"{r['surface_triangles']} surface triangles, {r['fixed_nodes']} fixed nodes "
          f"({r['source']})")
    print(f"             mass {r['mass_kg'] * 1e3:.2f} g, smallest dihedral angle "
          f"{r['min_dihedral_deg']:.1f} deg")
    for note in r["notes"]:
        print(f"             note: {note}")
    print(f"  cables     {len(summary['cables'])} ({summary['cable_mapping']} mapping)")
    for c in summary["cables"]:
        print(f"             {c['name']}: {c['via_points']} via points, k {c['stiffness']} N/m, "
              f"b {c['damping']} kg/s")
    print(f"  objects    {len(summary['objects'])}")
    for o in summary["objects"]:
        cams = f"{o['cameras']} cameras at {o['resolution']} px" if o["cameras"] else "no cameras"
        print(f"             {o['name']}: {o['shape']}, {o['role']}, contact "
              f"{'on' if o['contact'] else 'off'}, {cams}")
    print(f"  simulation dt {s['dt']:g} s, {s['duration']:g} s, {s['steps']} steps, "
          f"{s['frames']} frame(s) at {s['frame_times']} s")
    est = s["stable_dt"]

    def sec(v):
        return "none (nothing moves)" if v is None else f"{v:.3g} s"

    eig = sec(est["eigenvalue"]) if est["method"] == "eigenvalue" else "not computed"
    print(f"             stable dt estimate {sec(s['stable_dt_estimate'])} (eigenvalue of "
          f"M^-1 K: {eig}; element-height bound: {sec(est['element_height'])})"
          + ("" if s["enforce_stable_dt"] else "; not enforced"))
    if est.get("elastic") is not None:
        # Under load: the cables at their pull-ratio bound and contact (docs/scene-format.md).
        print(f"             with the cables at p <= {max(est['pull_bound'], default=1):g} and "
              f"contact; the elastic model at rest alone: {sec(est['elastic'])}")
    if "sizes" in summary:
        z = summary["sizes"]
        parts = ", ".join(f"{k} {v:.3g}" for k, v in z["parts_gb"].items())
        print(f"  sizes      ~{z['total_gb']:.3g} GB ({parts}) of a {z['budget_gb']:g} GB budget; "
              f"~{z['seconds_per_evaluation_cpu']:.3g} s per evaluation on a CPU (Warp)")
    print(f"  objective  {summary['objective']['name']}; optimizer {summary['optimizer']['method']}"
          f" lr {summary['optimizer']['lr']:g}, {summary['optimizer']['iterations']} iterations")
    b = summary["backends"]
    print(f"  backends   simulator {b['simulator']}, renderer {b['renderer']}, device "
          f"{b['device']}")


def _cmd_scene_check(args) -> int:
    from cablegrad.cli.check import check_scene_file

    if args.quick and args.variant:
        raise argparse.ArgumentTypeError("--quick and --variant exclude each other")
    variant = "quick" if args.quick else args.variant
    report = check_scene_file(args.scene, variant=variant)
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        if "robot" in report:
            _print_scene(report)
        for w in report["warnings"]:
            print(f"  warning: {w}")
        for name, v in report.get("variants", {}).items():
            state = "ok" if v["ok"] else "error"
            extra = f", {len(v['warnings'])} warning(s)" if v["warnings"] else ""
            print(f"  variant {name}: {state}{extra}")
            for w in v["warnings"]:
                print(f"             warning: {w}")
    if report["ok"]:
        return EXIT_OK
    for label, errors in report["errors_by_variant"].items():
        for e in errors:
            # A scene-level message names its file already ("scene file X: ..."); say it once.
            named = label == "scene" and e.startswith(("scene file ", "scene '"))
            prefix = "" if named else f"{label}: "
            print(f"cablegrad: error: {prefix}{e}", file=sys.stderr)
    return EXIT_INPUT


def _cmd_simcheck(args) -> int:
    from cablegrad.chain.compare import compare_simulators
    from cablegrad.scene.file import load_scene

    names = None
    if args.simulators is not None:
        names = [n.strip() for n in args.simulators.split(",") if n.strip()]
        if not names:
            raise argparse.ArgumentTypeError(f"--simulators {args.simulators!r} names no "
                                             f"simulator; give comma-separated names or leave "
                                             f"--simulators out")
    report = compare_simulators(load_scene(args.scene), names, device=args.device)
    if args.json:
        print(json.dumps(report, indent=2))
        return EXIT_OK
    print(f"scene {report['scene']}: {', '.join(report['simulators'])} on {report['device']}, "
          f"p = {report['p']}")
    print(f"  max node distance {report['max_position_difference']:.3g} m over "
          f"{len(report['frame_times'])} frame(s); max relative dl/dp difference "
          f"{report['max_relative_gradient_difference']:.3g}")
    for name, g in report["gradients"].items():
        print(f"  dl/dp {name:<12} {g}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cablegrad",
        description="Program cable-driven soft robots with differentiable rendering. "
                    "Exit codes: 0 ok, 1 failed run, 2 usage error, 3 input error "
                    "(docs/cli.md).")
    parser.add_argument("--version", action="version", version=f"cablegrad {_version()}")
    parser.add_argument("--verbose", action="store_true",
                        help="let frameworks print what they print when they start (Warp's "
                             "banner and module loads, its CUDA-driver warning on a machine "
                             "without a GPU); also accepted after the command")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plugins", help="list registered simulators, renderers and objectives",
                       description="List every registered simulator, renderer and objective "
                                   "with its framework and whether it can be imported here, "
                                   "and every plugin with what failed to load.")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_plugins)

    p = sub.add_parser("scene", help="work with scene files",
                       description="Work with scene files (TOML).")
    ssub = p.add_subparsers(dest="scene_command", required=True)
    c = ssub.add_parser("check", help="validate a scene file and print a summary",
                        description="Validate a scene file (or a shipped scene by name) without "
                                    "simulating: everything `cablegrad run` would refuse (the "
                                    "stable time step, plugin names, their frameworks and "
                                    "options, sizes) for the file and every variant, and "
                                    "warnings about models that run but are probably not what "
                                    "was meant. Exits 3 on an error.")
    c.add_argument("scene", help="a scene file, or a shipped scene's name such as 'example'")
    c.add_argument("--variant", help="check only this [variants.NAME] (default: the file and "
                                     "every variant)")
    c.add_argument("--quick", action="store_true", help="check only the quick variant")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.set_defaults(func=_cmd_scene_check)

    from cablegrad.cli.run import add_run_parsers

    add_run_parsers(sub)

    from cablegrad.cli.simulate import add_simulate_parser

    add_simulate_parser(sub)

    from cablegrad.cli.sweep import add_sweep_parser

    add_sweep_parser(sub)

    from cablegrad.cli.export import add_export_parser

    add_export_parser(sub)

    from cablegrad.cli.view import add_view_parser

    add_view_parser(sub)

    p = sub.add_parser("simcheck", help="compare simulators on a scene (positions and dl/dp)",
                       description="Run the same rollout and gradient on several simulators and "
                                   "report how far their node positions and dl/dp differ.")
    p.add_argument("scene", help="a scene file, or a shipped scene's name such as 'example'")
    p.add_argument("--simulators", help="comma-separated names (default: all installed)")
    p.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_simcheck)
    return parser


def _version() -> str:
    from cablegrad._version import __version__

    return __version__


def _split_json(text: str) -> tuple[str, str]:
    """``(the JSON document that ends `text`, what was printed before it)``; the document is
    the earliest one starting at the beginning of a line that decodes to the end."""
    decoder = json.JSONDecoder()
    starts = [0] if text[:1] in "{[" else []
    starts += [i + 1 for i, ch in enumerate(text) if ch == "\n" and text[i + 1:i + 2] in "{["]
    for start in starts:
        try:
            _, end = decoder.raw_decode(text, start)
        except ValueError:
            continue
        if not text[end:].strip():
            return text[start:], text[:start]
    return "", text


@contextlib.contextmanager
def _json_stdout():
    """Keep stdout for the JSON document alone while a ``--json`` command runs.

    Python-level writes to ``sys.stdout`` are collected; file descriptor 1 points at stderr
    meanwhile, so C-level output (a compiler's, a framework's) goes there. At the end the JSON
    document that ends the collected text goes to stdout and everything before it to stderr.
    """
    real = sys.stdout
    real.flush()
    saved = None
    try:
        saved = os.dup(1)
        os.dup2(2, 1)
    except OSError:  # no file descriptors (an embedded interpreter): Python level only
        saved = None
    collected = io.StringIO()
    sys.stdout = collected
    try:
        yield
    finally:
        sys.stdout = real
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)
        doc, other = _split_json(collected.getvalue())
        if other:
            sys.stderr.write(other)
            sys.stderr.flush()
        if doc:
            real.write(doc)
            real.flush()


def _verbose(argv: list[str]) -> tuple[list[str], bool]:
    """``(argv without --verbose, whether it was given)``: the flag is taken wherever it
    stands before a ``--``, so ``cablegrad run reach --verbose`` works as ``cablegrad
    --verbose run reach`` does."""
    end = argv.index("--") if "--" in argv else len(argv)
    kept = [a for a in argv[:end] if a != "--verbose"] + argv[end:]
    return kept, len(kept) != len(argv)


def _failed_run(exc: BaseException) -> bool:
    """Whether `exc` says a run failed (exit 1) rather than that an input is wrong (exit 3)."""
    try:
        from cablegrad.run.folder import RunFailed
    except ImportError:  # pragma: no cover - the run package is part of cablegrad
        return False
    return isinstance(exc, RunFailed)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (docs/cli.md)."""
    argv, verbose = _verbose(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    from cablegrad.frameworks import _warp

    # Warp's banner and CUDA-driver warning only when asked (cablegrad.frameworks._warp).
    _warp.VERBOSE = verbose or args.verbose
    as_json = bool(getattr(args, "json", False))
    guard = _json_stdout() if as_json else contextlib.nullcontext()
    try:
        with guard:
            return args.func(args)
    except SimulationError as exc:
        print(f"cablegrad: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except argparse.ArgumentTypeError as exc:
        print(f"cablegrad: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CablegradError as exc:
        code = getattr(exc, "exit_code", None) or (EXIT_FAILED if _failed_run(exc)
                                                   else EXIT_INPUT)
        print(f"cablegrad: error: {exc}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print("cablegrad: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader of our output went away (`cablegrad plugins | head`): nothing to report.
        # Point stdout at devnull so the interpreter's flush at exit does not raise again.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
