"""``cablegrad view``: the robot in 3-D in the browser (docs/running.md, "Viewing").

``cablegrad view RUN_FOLDER`` plays a run's result; ``cablegrad view SCENE`` puts one slider
per cable on the page and re-simulates as they move. The page is served on 127.0.0.1 unless
``--host`` says otherwise; Ctrl-C stops it. viser is imported only when this command runs.
"""

from __future__ import annotations

import os
import sys
import time

from cablegrad.errors import InputError

DEFAULT_PORT = 8080


def _port(text: str) -> int:
    import argparse

    # The words of the project's other number arguments (cablegrad.cli.arguments).
    expected = "a whole number from 0 to 65535 (0 picks a free port)"
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
    return value


def _cmd_view(args) -> int:
    from cablegrad.view.server import LOCAL_HOSTS, open_viewer


    if args.quick and args.variant:
        raise InputError("--quick and --variant exclude each other")
    variant = "quick" if args.quick else args.variant
    served = open_viewer(args.target, variant=variant, simulator=args.simulator,
                         renderer=args.renderer, device=args.device, host=args.host,
                         port=args.port)
    if args.host not in LOCAL_HOSTS:  # after the checks, so a refused address is one line
        print(f"cablegrad: warning: --host {args.host}: the viewer is reachable from other "
              f"machines, with no password; anyone who can reach it can drive the simulation",
              file=sys.stderr)
    print(f"cablegrad view: {served.url} ({served.mode} {args.target}; Ctrl-C stops it)",
          flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        served.stop(wait=False)
        print("cablegrad view: stopped", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        # A slider's rollout may be running in the simulation thread, inside Warp or PyTorch;
        # an interpreter shutting down under native code aborts (SIGABRT), so leave at once:
        # the viewer writes no file, so there is nothing to finish.
        os._exit(0)


def add_view_parser(sub) -> None:
    """Add ``view`` to the ``cablegrad`` subparsers `sub`."""
    p = sub.add_parser(
        "view", help="show a run or a scene in 3-D in the browser",
        description="Serve a web page with the robot in 3-D (viser). For a run folder: the "
                    "result's trajectory with a time slider and play button, the loss and "
                    "pull-ratio curves and the starts. For a scene: one slider per cable (and "
                    "keyframe) that re-simulates and redraws the pose, with the loss and task "
                    "metrics. Both show a chosen rig's depth images. Prints the address; "
                    "Ctrl-C stops it (exit 0). Exits 3 for a folder that is not a run, a scene "
                    "that does not load or a port in use.")
    p.add_argument("target", metavar="RUN_FOLDER|SCENE",
                   help="a run folder, a scene file, or a shipped scene's name")
    p.add_argument("--quick", action="store_true", help="a scene's quick variant")
    p.add_argument("--variant", help="a scene's [variants.NAME]")
    p.add_argument("--simulator", help="simulator of a scene's sliders (default: 'static' when "
                                       "installed, else the scene's), or of a run's rollout "
                                       "when it kept no trajectory (default: the run's)")
    p.add_argument("--renderer", help="renderer of the depth images and the loss (default: "
                                      "the scene's or run's)")
    p.add_argument("--device", help="cpu or cuda:N (default: the scene's or run's)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT,
                   help=f"port to listen on (default {DEFAULT_PORT}; 0 picks a free one)")
    p.set_defaults(func=_cmd_view)
