"""The viewer's web page, served by viser (https://viser.studio): the 3-D scene and the panel.

viser serves a prebuilt three.js client from its own package (no CDN, no network at run time)
and keeps the page in sync with Python handles over a websocket, so the page is a function of
this module's state: the robot's surface mesh, the cables as polylines through their via points
(coloured by tension), the objects, the camera rigs (off by default), a time slider with a play
button, and the panel of the mode:

- a run folder: its result's trajectory, the loss and pull-ratio curves of its log and, for a
  multi-start run, every start with the chosen one marked;
- a scene: one slider per cable (and per keyframe) that re-simulates with the viewer's
  simulator and redraws the pose, with the loss and task metrics beside it; a dynamic
  simulator's rollout is played once it is done.

Both show the depth images of a chosen object's rig for the pose on screen, rendered by the
scene's renderer from the robot's surface at that frame.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from cablegrad.view.data import (
    Playback,
    cable_polylines,
    cable_tensions,
    depth_mosaic,
    loss_curve,
    pull_ratio_curves,
    scene_rollout,
    tension_colors,
)

ROBOT_RGB = (242, 140, 51)
ROLE_RGB = {"target": (77, 191, 89), "obstacle": (217, 64, 64)}
#: Seconds between frames when playing (24 frames: about 2.4 s for a trajectory).
PLAY_INTERVAL = 0.1
#: Upper end of a pull-ratio slider when the scene sets no ``[optimizer] upper``.
DEFAULT_SLIDER_MAX = 2.0


def _as_rgb(c) -> tuple[int, int, int]:
    return tuple(int(v) for v in c)


class Viewer:
    """The page of one scene on a :class:`viser.ViserServer`.

    **Arguments:**

    - `server`: the started :class:`viser.ViserServer`.
    - `scene`: the :class:`cablegrad.Scene` shown.
    - `renderer`: a constructed :class:`cablegrad.Renderer` for the rigs' depth images (None:
      no depth images).
    - `render_framework`, `device`: where the renderer's arrays live.
    """

    def __init__(self, server, scene, *, renderer=None, render_framework="numpy",
                 device="cpu"):
        self.server = server
        self.scene = scene
        self.renderer = renderer
        self.render_framework = render_framework
        self.device = device
        self.playback: Playback | None = None
        self.tension: np.ndarray | None = None
        self.peak_tension = 1.0
        self.frame = 0
        self._playing = threading.Event()
        self._closed = False
        self._lock = threading.RLock()
        self._object_depth: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.surface_nodes = np.asarray(scene.robot.surface_nodes, dtype=np.int64)
        self.surface_triangles = np.asarray(scene.robot.surface_triangles, dtype=np.uint32)
        server.scene.set_up_direction("+y")  # gravity is -y in every scene
        self._add_static_scene()
        self._add_playback_panel()
        self._add_depth_panel()
        self._player = threading.Thread(target=self._play_loop, daemon=True, name="view-play")
        self._player.start()

    # -------------------------------------------------------------------------------- 3-D scene
    def _bounds(self, positions: np.ndarray) -> tuple[np.ndarray, float]:
        pts = [np.asarray(positions).reshape(-1, 3)]
        pts += [np.asarray(obj.mesh().bounds) for obj in self.scene.objects]
        pts = np.concatenate(pts)
        lo, hi = pts.min(0), pts.max(0)
        return (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)

    def _add_static_scene(self) -> None:
        scene, srv = self.scene, self.server.scene
        rest = scene.robot.nodes
        center, radius = self._bounds(rest)
        direction = np.array([0.55, 0.35, 1.0])
        direction /= np.linalg.norm(direction)
        cam = self.server.initial_camera
        cam.look_at = tuple(center)
        cam.position = tuple(center + 2.6 * radius * direction)
        cam.up = (0.0, 1.0, 0.0)
        lowest = min(float(rest[:, 1].min()),
                     *(float(o.mesh().bounds[0][1]) for o in scene.objects)) - 0.01
        srv.add_grid("/grid", width=8 * radius, height=8 * radius, plane="xz",
                     cell_size=0.01, section_size=0.05, position=(center[0], lowest, center[2]))
        for obj in scene.objects:
            m = obj.mesh()
            srv.add_mesh_simple(f"/objects/{obj.name}", np.asarray(m.vertices, np.float32),
                                np.asarray(m.faces, np.uint32), color=ROLE_RGB[obj.role],
                                opacity=0.55, side="double")
        self.robot = srv.add_mesh_simple(
            "/robot", rest[self.surface_nodes].astype(np.float32), self.surface_triangles,
            color=ROBOT_RGB, opacity=0.6, side="double")  # see-through: cables inside
        self.cables = []
        for cable, pts in zip(scene.cables, cable_polylines(scene, rest), strict=True):
            seg = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
            self.cables.append(srv.add_line_segments(
                f"/cables/{cable.name}", seg, colors=tension_colors(np.zeros(len(seg)), 1.0)[
                    :, None].repeat(2, 1), thickness=5.0, thickness_units="screen"))
        self.rig_frustums = []
        for obj in scene.objects:
            if not obj.rig.enabled:
                continue
            cams = obj.cameras()
            for v in range(cams.num_views):
                # Cameras rows are right, up, forward (right x up = forward, looking along
                # forward); viser's frustum looks down its +z with +y down (OpenCV), so its
                # axes are -right, -up, forward: a proper rotation, the same symmetric frustum.
                r = cams.rotations[v]
                cam_to_world = np.stack([-r[0], -r[1], r[2]], axis=1)
                self.rig_frustums.append(srv.add_camera_frustum(
                    f"/rigs/{obj.name}/{cams.names[v]}", fov=np.radians(cams.fov), aspect=1.0,
                    scale=0.25 * radius, color=(30, 30, 30), thickness=1.5,
                    thickness_units="screen", wxyz=_wxyz(cam_to_world),
                    position=tuple(cams.centers[v]), visible=False))

    def show_frame(self, i: int) -> None:
        """Draw the robot and its cables at frame `i` of the playback."""
        with self._lock:
            pb = self.playback
            if pb is None:
                return
            i = int(np.clip(i, 0, len(pb.times) - 1))
            self.frame = i
            x = pb.positions[i]
            with self.server.atomic():
                self.robot.vertices = x[self.surface_nodes].astype(np.float32)
                for c, (handle, pts) in enumerate(zip(self.cables, cable_polylines(self.scene, x),
                                                      strict=True)):
                    seg = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
                    t = 0.0 if self.tension is None else self.tension[i, c]
                    handle.points = seg
                    handle.colors = np.broadcast_to(tension_colors(t, self.peak_tension),
                                                    seg.shape).astype(np.uint8).copy()
            self.time_text.content = self._time_line(i)
            self._update_depth()

    def _time_line(self, i: int) -> str:
        pb = self.playback
        tension = "" if self.tension is None else ", tension " + ", ".join(
            f"{c.name} {self.tension[i, k]:.3g} N" for k, c in enumerate(self.scene.cables))
        return f"t = {pb.times[i]:.4f} s (frame {i} of {len(pb.times) - 1}){tension}"

    def set_playback(self, playback: Playback, *, frame: int | None = None) -> None:
        """Show `playback`, its tensions colouring the cables, at `frame` (default: the last)."""
        with self._lock:
            self.playback = playback
            self.tension = cable_tensions(self.scene, playback)
            self.peak_tension = max(float(np.max(self.tension, initial=0.0)), 1e-9)
            last = len(playback.times) - 1
            self.time_slider.max = last
            self.time_slider.disabled = last == 0
            self.play_button.disabled = last == 0
            target = last if frame is None else frame
            if self.time_slider.value == target:
                self.show_frame(target)
            else:
                self.time_slider.value = target  # calls show_frame

    # ---------------------------------------------------------------------------- time panel
    def _add_playback_panel(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Playback"):
            self.time_slider = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0,
                                              disabled=True,
                                              hint="the trajectory's frame on screen")
            self.play_button = gui.add_button("Play", icon=None, disabled=True)
            self.time_text = gui.add_markdown("no trajectory yet")
            self.show_rigs = gui.add_checkbox("camera rigs", False,
                                              hint="show each object's six interior cameras")

        @self.time_slider.on_update
        def _(_event) -> None:
            self.show_frame(int(self.time_slider.value))

        @self.play_button.on_click
        def _(_event) -> None:
            self.toggle_play()

        @self.show_rigs.on_update
        def _(_event) -> None:
            for f in self.rig_frustums:
                f.visible = bool(self.show_rigs.value)

    def toggle_play(self, play: bool | None = None) -> None:
        """Start (from the first frame when at the last) or stop playing."""
        play = not self._playing.is_set() if play is None else play
        if play and self.playback is not None:
            if self.frame >= len(self.playback.times) - 1:
                self.time_slider.value = 0
            self.play_button.label = "Pause"
            self._playing.set()
        else:
            self._playing.clear()
            self.play_button.label = "Play"

    def close(self, timeout: float | None = None) -> None:
        """Stop playing and wait (up to `timeout` s) for the player thread to end: it may be
        drawing a frame (the depth images are rendered in native code)."""
        self._closed = True
        self._playing.set()  # wake the player so it sees `_closed`
        self._player.join(timeout)

    def _play_loop(self) -> None:
        while True:
            self._playing.wait(0.5)
            if self._closed:
                return
            if not self._playing.is_set():
                continue
            time.sleep(PLAY_INTERVAL)
            pb = self.playback
            if self._closed:
                return
            if not self._playing.is_set() or pb is None:
                continue
            nxt = self.frame + 1
            if nxt >= len(pb.times):
                self.toggle_play(False)
                continue
            self.time_slider.value = nxt

    # --------------------------------------------------------------------------- depth panel
    def _add_depth_panel(self) -> None:
        rigs = [o.name for o in self.scene.objects if o.rig.enabled]
        self.depth_image = None
        if self.renderer is None or not rigs:
            return
        gui = self.server.gui
        with gui.add_folder("Depth images", expand_by_default=False):
            self.depth_choice = gui.add_dropdown("object rig", rigs, initial_value=rigs[0])
            self.depth_image = gui.add_image(np.full((8, 12, 3), 255, np.uint8),
                                             label="+x -x +y / -y +z -z (robot orange, near "
                                                   "bright; object grey)")

        @self.depth_choice.on_update
        def _(_event) -> None:
            self._update_depth()

    def rig_images(self, name: str, positions: np.ndarray):
        """The rig of object `name` looking at the robot at node positions ``(N, 3)``: an
        :class:`cablegrad.ObjectImages` (numpy) with one frame."""
        from cablegrad.frameworks import to_framework, to_numpy
        from cablegrad.plugin.interfaces import ObjectImages

        obj = next(o for o in self.scene.objects if o.name == name)
        cams = obj.cameras()
        fw, dev = self.render_framework, self.device
        if name not in self._object_depth:
            m = obj.mesh()
            d, k = self.renderer.render(
                to_framework(np.asarray(m.vertices, np.float32)[None], fw, dev),
                to_framework(np.asarray(m.faces, np.int64), fw, dev), cams)
            self._object_depth[name] = (to_numpy(d)[0], to_numpy(k)[0])
        surf = np.asarray(positions, np.float32)[self.surface_nodes][None]
        d, k = self.renderer.render(to_framework(surf, fw, dev),
                                    to_framework(self.surface_triangles.astype(np.int64), fw,
                                                 dev), cams)
        od, ok = self._object_depth[name]
        return ObjectImages(name, obj.role, to_numpy(d), to_numpy(k), od, ok)

    def _update_depth(self) -> None:
        if self.depth_image is None or self.playback is None:
            return
        images = self.rig_images(self.depth_choice.value, self.playback.positions[self.frame])
        self.depth_image.image = depth_mosaic(images)


def _wxyz(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return (float(w), float(x), float(y), float(z))


# ------------------------------------------------------------------------------------ modes
def show_run(viewer: Viewer, run) -> None:
    """Fill `viewer` with the run folder `run` (:class:`cablegrad.view.data.RunView`)."""
    gui = viewer.server.gui
    scene = run.scene
    names = [c.name for c in scene.cables]
    start = run.chosen_start
    s = run.summary
    lines = [f"**run** `{run.folder.name}`: scene `{scene.name}`"
             + (f" ({scene.variant})" if scene.variant else ""),
             f"status {s.get('status', 'unknown')}, {len(run.history)} iteration(s), "
             f"{run.info.get('simulator')} / {run.info.get('renderer')} / "
             f"{run.info.get('objective')}"]
    final = s.get("final") if isinstance(s.get("final"), dict) else None
    best = s.get("best") if isinstance(s.get("best"), dict) else None

    def described(entry: dict) -> str:
        loss = entry.get("loss")
        loss = f"loss {loss:.6g}" if isinstance(loss, (int, float)) else "loss unknown"
        return f"{loss}, p = {np.round(np.asarray(entry.get('p', [])), 4).tolist()}"

    if final and "p" in final:
        lines.append(f"result ({final.get('result', 'last')}): {described(final)}")
    elif best and "p" in best:   # failed or still going: what the viewer shows instead
        lines.append(f"no result; shown: the best iterate ({best.get('iteration', '?')}): "
                     f"{described(best)}")
    if run.playback is None:
        lines.append("no trajectory: the run wrote none yet (`cablegrad run --resume` finishes "
                     "it)")
    else:
        lines.append(f"trajectory: {run.trajectory_source}")
    with gui.add_folder("Run"):
        gui.add_markdown("  \n".join(lines))
        if run.history:
            it, loss = loss_curve(run.history, start)
            # uPlot's axis labels keep few decimals: the loss is drawn in units of a power of
            # ten that makes it about 1 to 10.
            finite = np.abs(loss[np.isfinite(loss)])
            exponent = int(np.floor(np.log10(finite.max()))) if finite.size and finite.max() > 0 \
                else 0
            unit = 10.0 ** exponent
            label = "loss" if exponent == 0 else f"loss (x 1e{exponent})"
            series = [{"label": "iteration"}, {"label": label, "stroke": "#d9480f",
                                                "width": 2}]
            data = [it, loss / unit]
            if start is not None:
                series.append({"label": "lowest of all starts", "stroke": "#868e96",
                               "dash": (4, 4), "width": 1})
                data.append(loss_curve(run.history)[1] / unit)
            gui.add_uplot(tuple(data), tuple(series), title=label, aspect=1.6,
                          scales={"x": {"time": False}})
            it, curves = pull_ratio_curves(run.history, names, start)
            palette = ("#1c7ed6", "#e8590c", "#2f9e44", "#ae3ec9", "#f08c00", "#0c8599")
            series = [{"label": "iteration"}] + [
                {"label": label, "stroke": palette[j % len(palette)], "width": 2}
                for j, label in enumerate(curves)]
            gui.add_uplot((it, *curves.values()), tuple(series), title="pull ratios",
                          aspect=1.6, scales={"x": {"time": False}})
    if run.starts:
        st = run.starts  # summary.json's "starts": one list entry per start
        count = int(st.get("count", len(st.get("p0", []))))

        def at(key, i):
            values = st.get(key) or []
            return values[i] if i < len(values) else None

        rows = ["| start | p0 | final loss | best loss |", "| --- | --- | --- | --- |"]
        for i in range(count):
            mark = " **chosen**" if i == start else ""
            failed = (st.get("failed") or {}).get(str(i))
            p0 = np.round(np.asarray(at("p0", i) or [], dtype=float), 3).tolist()
            rows.append(f"| {i}{mark} | {p0} | "
                        f"{'failed: ' + failed if failed else _num(at('final_loss', i))} | "
                        f"{_num(at('best_loss', i))} |")
        with gui.add_folder("Starts"):
            gui.add_markdown(f"{count} starts; the result is start {start}'s\n\n"
                             + "\n".join(rows))
    if run.playback is not None:
        viewer.set_playback(run.playback)


def _num(v) -> str:
    return "failed" if v is None else f"{float(v):.6g}"


class SceneControls:
    """The pull-ratio sliders of a scene: every change re-simulates with `pipe` (the latest
    values win; a drag's intermediate values are skipped while a rollout runs) and redraws.

    **Arguments:**

    - `viewer`: the :class:`Viewer`.
    - `pipe`: the :class:`cablegrad.Pipeline` that simulates and scores.
    - `static`: whether `pipe`'s simulator is a static one (the pose is shown at once; a
      dynamic one's rollout is played from the start when done).
    """

    def __init__(self, viewer: Viewer, pipe, *, static: bool):
        self.viewer, self.pipe, self.static = viewer, pipe, static
        scene = pipe.scene
        gui = viewer.server.gui
        self.keyframes = scene.optimizer.keyframes
        upper = scene.optimizer.upper
        upper = np.broadcast_to(np.asarray(DEFAULT_SLIDER_MAX if upper is None else upper,
                                           dtype=np.float64), (scene.num_cables,))
        self._pending: np.ndarray | None = None
        self._closed = False
        self._wake = threading.Condition()
        self.state = None
        self.evaluations = 0
        sim = pipe.simulator_name
        kind = "static" if static else f"dynamic, {scene.simulation.num_steps} steps"
        with gui.add_folder("Pull ratios"):
            gui.add_markdown(f"scene `{scene.name}`" + (f" ({scene.variant})" if scene.variant
                                                          else "")
                             + f"; simulator `{sim}` ({kind}), objective "
                               f"`{pipe.objective_name}`")
            self.sliders = []
            for k in range(self.keyframes):
                for c, cable in enumerate(scene.cables):
                    label = cable.name if self.keyframes == 1 else f"{cable.name} key {k}"
                    s = gui.add_slider(label, min=0.0, max=float(upper[c]), step=0.01,
                                       initial_value=0.0)
                    s.on_update(lambda _e: self.request())
                    self.sliders.append(s)
            self.progress = gui.add_progress_bar(0.0, animated=True, visible=False)
            self.status = gui.add_markdown("simulating p = 0 ...")
            self.metrics_text = gui.add_markdown("")
        self.rest_images = None
        self._worker = threading.Thread(target=self._work, daemon=True, name="view-simulate")
        self._worker.start()
        self.request()

    def pull_ratios(self) -> np.ndarray:
        """The sliders' values as ``(C,)``, or ``(K, C)`` with keyframes."""
        p = np.array([float(s.value) for s in self.sliders])
        return p if self.keyframes == 1 else p.reshape(self.keyframes, -1)

    def request(self) -> None:
        """Ask for a rollout at the sliders' current values."""
        with self._wake:
            self._pending = self.pull_ratios()
            self._wake.notify()

    def close(self, timeout: float | None = None) -> None:
        """Stop taking requests and wait (up to `timeout` s) for a rollout in progress."""
        with self._wake:
            self._closed = True
            self._wake.notify()
        self._worker.join(timeout)

    def _work(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                p, self._pending = self._pending, None
            try:
                self._simulate(p)
            except Exception as exc:  # noqa: BLE001 - shown on the page; the server goes on
                self.progress.visible = False
                self.status.content = f"**could not simulate p = {p.tolist()}**: {exc}"

    def _simulate(self, p: np.ndarray) -> None:
        viewer = self.viewer
        viewer.toggle_play(False)
        self.progress.value = 0.0
        self.progress.visible = not self.static
        self.status.content = f"simulating p = {np.round(p, 3).tolist()} ..."
        if self.rest_images is None:
            self.rest_images = self.pipe.evaluate(np.zeros_like(p), grad=False).images_as(
                "numpy")

        def tell(fraction, label):
            self.progress.value = 100.0 * fraction
            self.status.content = f"p = {np.round(p, 3).tolist()}: {label} ..."

        state = scene_rollout(self.pipe, p, self.rest_images, tell)
        self.state = state
        self.progress.visible = False
        self.status.content = (f"p = {np.round(p, 3).tolist()}: **loss {state.loss:.6g}** "
                               f"({state.seconds:.2f} s)")
        self.metrics_text.content = _metrics_markdown(state.metrics)
        if self.static:
            viewer.set_playback(state.playback)
        else:
            viewer.set_playback(state.playback, frame=0)
            viewer.toggle_play(True)
        # Counted once the pose is on the page (a test that waits on it then sees that pose).
        self.evaluations += 1


def _metrics_markdown(metrics: dict) -> str:
    rows = []
    for obj, m in metrics.items():
        parts = []
        for key, value in m.items():
            if isinstance(value, dict):
                value = ", ".join(f"{k} {_fmt(v)}" for k, v in value.items())
                parts.append(f"{key} ({value})")
            else:
                parts.append(f"{key} {_fmt(value)}")
        rows.append(f"- `{obj}`: " + "; ".join(parts))
    return "**task metrics**\n\n" + "\n".join(rows)


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
