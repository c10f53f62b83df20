"""The ``cablegrad`` command line: a thin layer over the Python API."""

from __future__ import annotations

import argparse
import json
import sys
import warnings

from cablegrad.errors import CablegradError


def _cmd_plugins(args) -> int:
    from cablegrad.plugin.registry import describe

    info = describe()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    for kind, rows in info.items():
        print(f"{kind}:")
        if not rows:
            print("  (none registered)")
        for r in rows:
            state = ("available" if r["available"]
                     else f"missing: pip install 'cablegrad[{r['extra']}]'")
            print(f"  {r['name']:<12} {r['framework']:<6} devices {','.join(r['devices']):<9} "
                  f"{state}")
    return 0


def _cmd_scene_check(args) -> int:
    from cablegrad.scene.file import load_scene

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = load_scene(args.scene)
        for obj in scene.objects:
            if obj.rig.enabled:
                obj.cameras()  # validates the rig centre
    summary = scene.summary()
    summary["warnings"] = [str(w.message) for w in caught]
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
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
    print(f"             stable dt estimate {s['stable_dt_estimate']:.3g} s")
    print(f"  objective  {summary['objective']['name']}; optimizer {summary['optimizer']['method']}"
          f" lr {summary['optimizer']['lr']:g}, {summary['optimizer']['iterations']} iterations")
    for w in summary["warnings"]:
        print(f"  warning: {w}")
    return 0


def _cmd_simcheck(args) -> int:
    from cablegrad.chain.compare import compare_simulators
    from cablegrad.scene.file import load_scene

    names = args.simulators.split(",") if args.simulators else None
    report = compare_simulators(load_scene(args.scene), names, device=args.device)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"scene {report['scene']}: {', '.join(report['simulators'])} on {report['device']}, "
          f"p = {report['p']}")
    print(f"  max node distance {report['max_position_difference']:.3g} m over "
          f"{len(report['frame_times'])} frame(s); max relative dl/dp difference "
          f"{report['max_relative_gradient_difference']:.3g}")
    for name, g in report["gradients"].items():
        print(f"  dl/dp {name:<12} {g}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cablegrad",
        description="Program cable-driven soft robots with differentiable rendering.")
    parser.add_argument("--version", action="version", version=f"cablegrad {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plugins", help="list registered simulators, renderers and objectives",
                       description="List every registered simulator, renderer and objective "
                                   "with its framework and whether it can be imported here.")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_plugins)

    p = sub.add_parser("scene", help="work with scene files",
                       description="Work with scene files (TOML).")
    ssub = p.add_subparsers(dest="scene_command", required=True)
    c = ssub.add_parser("check", help="validate a scene file and print a summary",
                        description="Validate a scene file (or a shipped scene by name) and "
                                    "print nodes, tetrahedra, surface triangles, cables, "
                                    "objects, cameras, steps and frames.")
    c.add_argument("scene", help="a scene file, or a shipped scene's name such as 'example'")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.set_defaults(func=_cmd_scene_check)

    from cablegrad.cli.run import add_run_parsers

    add_run_parsers(sub)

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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CablegradError as exc:
        print(f"cablegrad: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
