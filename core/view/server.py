"""Start the viewer: load a run folder or a scene, check the address, start viser, fill the page.

viser is imported here and only here (and in :mod:`cablegrad.view.app`, which this imports
after the input is checked), so no other command pays for it or needs it installed.
"""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import socket
import sys
from dataclasses import dataclass
from pathlib import Path

from cablegrad.errors import InputError, MissingFrameworkError

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


@dataclass
class Served:
    """A running viewer: the viser `server`, the :class:`cablegrad.view.app.Viewer`, its
    `url`, the `mode` (``"run"`` or ``"scene"``) and, for a scene, the
    :class:`cablegrad.view.app.SceneControls` (`controls`)."""

    server: object
    viewer: object
    url: str
    mode: str
    controls: object = None

    def stop(self, wait: bool = True) -> None:
        """Stop serving; viser's own goodbye line is swallowed so the caller's is the only one.
        With `wait`, a scene's rollout in progress is waited for (its thread ends)."""
        if self.controls is not None:
            self.controls.close(None if wait else 0.0)
        self.viewer.close(None if wait else 0.0)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


def default_simulator(scene, given: str | None) -> str:
    """The simulator the scene sliders use: `given`, else ``"static"`` when a simulator of that
    name is registered (the pose follows a slider at once), else the scene's own."""
    from cablegrad.plugin.registry import registered

    if given:
        return given
    if "static" in registered("simulators"):
        return "static"
    return scene.backends.simulator


def is_static(pipe) -> bool:
    """Whether `pipe`'s simulator computes a static equilibrium (its class says ``static =
    True``, or it is registered as ``"static"``) rather than a dynamic rollout."""
    return bool(getattr(type(pipe.simulator), "static", False)) or pipe.simulator_name == "static"


def check_port(host: str, port: int) -> None:
    """Refuse an address another program already listens on (viser would silently move to the
    next port), or a host that is not this machine's (viser would try port after port). Port 0
    checks the host alone.

    **Raises:** :class:`InputError` naming the address and what to do.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server itself does
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InputError(f"--port {port}: {host}:{port} is already in use by another "
                                 f"program; give another --port (0 picks a free one)") from None
            raise InputError(f"--host {host} --port {port}: cannot listen there "
                             f"({exc.strerror}); give an address of this machine") from None


def _import_viser():
    try:
        import viser
    except ImportError:
        raise MissingFrameworkError("cablegrad view needs viser, which is not installed; "
                                    "pip install 'cablegrad[view]'") from None
    return viser


def _tell(message: str) -> None:
    """A line on stderr before the address is printed (stdout carries only the address)."""
    print(f"cablegrad view: {message}", file=sys.stderr, flush=True)


def _warn(message: str) -> None:
    _tell(f"warning: {message}")


def open_viewer(target: str | Path, *, variant: str | None = None, simulator: str | None = None,
                renderer: str | None = None, device: str | None = None,
                host: str = "127.0.0.1", port: int = 8080) -> Served:
    """Load `target` and serve its page.

    **Arguments:**

    - `target`: a run folder, a scene file or a shipped scene's name.
    - `variant`: the scene's ``[variants.NAME]`` (scenes only; a run shows its own).
    - `simulator`: the simulator of a scene's sliders (default :func:`default_simulator`), or
      of a run's rollout when the run kept no trajectory (default: the run's).
    - `renderer`: the renderer of the depth images and of a scene's loss (default: the
      scene's or run's).
    - `device`: ``"cpu"`` or ``"cuda:N"`` (default: the scene's or run's).
    - `host`, `port`: the address to listen on (port 0: a free one).

    **Returns:** a :class:`Served`.

    **Raises:** :class:`InputError` for a folder that is not a run, a port in use;
    :class:`cablegrad.errors.SceneError` for a scene that does not load.
    """
    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.scene.file import load_scene
    from cablegrad.view.data import PLAYBACK_FRAMES, Playback, is_run_folder, load_run

    viser = _import_viser()
    path = Path(target)
    run = None
    if path.is_dir():
        if variant is not None:
            raise InputError(f"{path}: a run folder shows the variant it ran; --quick and "
                             f"--variant are for a scene")
        info = {}

        def simulate(scene, p):
            from cablegrad.run.artifacts import dense_rollout

            pipe = Pipeline(scene, simulator=simulator or info.get("simulator"),
                            renderer=renderer or info.get("renderer"),
                            objective=info.get("objective"), device=device or info.get("device"))
            # Before the address is printed, so say why nothing shows yet.
            _tell(f"{path} kept no trajectory; rolling out its result with the "
                  f"{pipe.simulator_name} simulator first")
            times, positions = dense_rollout(pipe, pipe.simulator.check_pull_ratios(p),
                                             PLAYBACK_FRAMES)
            return Playback(times, positions, p)

        if is_run_folder(path):
            import json

            with contextlib.suppress(OSError, ValueError):
                info.update(json.loads((path / "run.json").read_text()))
        if device is None and str(info.get("device", "cpu")).startswith("cuda"):
            from cablegrad.frameworks import cuda_available

            if not cuda_available():
                # A run made on a GPU machine, looked at on a laptop: the viewer needs no GPU.
                _warn(f"{path} ran on {info['device']}, which this machine lacks; showing it "
                      f"on the CPU (--device cpu)")
                device = "cpu"
        run = load_run(path, simulate=simulate)
        scene = run.scene
        renderer_name = renderer or run.info.get("renderer")
        device = device or run.info.get("device") or "cpu"
    else:
        scene = load_scene(target, variant=variant)
        renderer_name = renderer
        device = device or scene.backends.device
    check_port(host, port)
    pipe = None
    if run is None:
        pipe = Pipeline(scene, simulator=default_simulator(scene, simulator),
                        renderer=renderer_name, device=device)
        ren, fw = pipe.renderer, pipe.render_framework
    else:
        from cablegrad.plugin.registry import renderer as make_renderer
        from cablegrad.plugin.registry import resolve_name

        name = resolve_name("renderers", renderer_name or scene.backends.renderer)
        options = run.info.get("renderer_options") if name == run.info.get("renderer") else {}
        try:
            ren = make_renderer(name, device=device, **(options or {}))
            fw = ren.framework
        except MissingFrameworkError as exc:
            if renderer is not None:   # asked for by name: the user wants to know
                raise
            # The run's renderer is only for the rigs' depth images; the rest still shows.
            _warn(f"no depth images: {exc} (or pass --renderer NAME)")
            ren, fw = None, "numpy"

    from cablegrad.view.app import SceneControls, Viewer, show_run

    # A connection that is not HTTP (a port scan, a browser's preconnect) makes websockets log
    # a traceback; it is not the user's to read.
    logging.getLogger("websockets").setLevel(logging.CRITICAL)
    # viser prints its own banner whatever `verbose` says; the command prints the address.
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    bound = server.get_port()
    if port and bound != port:  # taken between the check and the bind
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
        raise InputError(f"--port {port}: {host}:{port} is already in use by another program; "
                         f"give another --port (0 picks a free one)")
    viewer = Viewer(server, scene, renderer=ren, render_framework=fw, device=device)
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{bound}"
    if run is not None:
        show_run(viewer, run)
        return Served(server, viewer, url, "run")
    controls = SceneControls(viewer, pipe, static=is_static(pipe))
    return Served(server, viewer, url, "scene", controls)
