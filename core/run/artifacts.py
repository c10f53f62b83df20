"""What a run leaves at its end besides the log: plots, distance maps, snapshots, GIF, ParaView.

All figures use matplotlib's object API on the Agg canvas (no pyplot, no global state).
Snapshots and GIF frames are depth renders of the pipeline's own renderer from an exterior
look-at camera, shaded by the normals of the depth image, so they need no extra dependency.
Every path written goes through :func:`cablegrad.run.folder.inside`, so none leaves the run
folder (an object's name is checked when the scene is read, and again here).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cablegrad.frameworks import to_framework, to_numpy
from cablegrad.run.folder import inside, subfolder
from cablegrad.run.metrics import covered
from cablegrad.scene.cameras import look_at

ROBOT_COLOR = np.array([0.95, 0.55, 0.2])
ROLE_COLORS = {"target": np.array([0.3, 0.75, 0.35]), "obstacle": np.array([0.85, 0.25, 0.25])}


def _figure(rows=1, cols=1, size=(6, 4)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def write_convergence_plots(out: Path, history: list[dict], cable_names: list[str],
                            start: int | None = None) -> list[str]:
    """``plots/loss.png``, ``plots/pull_ratios.png`` and ``plots/gradients.png`` (one line per
    cable, and per keyframe when p has keyframes). For a multi-start run, `start` is the chosen
    start: its loss, pull ratios and gradients are drawn, and ``plots/starts.png`` shows every
    start's loss."""
    subfolder(out, "plots")
    it = [r["iteration"] for r in history]
    multi = start is not None and bool(history) and "starts" in history[0]

    def of_start(r: dict, key: str):
        return r["starts"][key][start] if multi else r[key]

    files = []
    fig, ax = _figure()
    ax[0, 0].plot(it, [of_start(r, "loss") for r in history], marker="o", ms=3,
                  label=f"start {start} (the result)" if multi else None)
    if multi:
        ax[0, 0].plot(it, [r["loss"] for r in history], ls="--", lw=1,
                      label="lowest of all starts")
        ax[0, 0].legend(fontsize=7)
    ax[0, 0].set(xlabel="iteration", ylabel="loss", title="loss")
    ax[0, 0].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(inside(out, "plots/loss.png"))
    files.append("plots/loss.png")
    if multi:
        fig, ax = _figure()
        losses = np.array([r["starts"]["loss"] for r in history], dtype=float)  # None: failed
        for i in range(losses.shape[1]):
            ax[0, 0].plot(it, losses[:, i], lw=2.5 if i == start else 1,
                          alpha=1.0 if i == start else 0.6,
                          label=f"start {i}" + (" (the result)" if i == start else ""))
        ax[0, 0].set(xlabel="iteration", ylabel="loss", title=f"{losses.shape[1]} starts")
        ax[0, 0].grid(alpha=0.3)
        ax[0, 0].legend(fontsize=6, ncol=2)
        fig.tight_layout()
        fig.savefig(inside(out, "plots/starts.png"))
        files.append("plots/starts.png")
    for key, label, name in (("p", "pull ratio", "pull_ratios"), ("grad", "dl/dp", "gradients")):
        fig, ax = _figure()
        values = np.array([np.ravel(of_start(r, key)) for r in history])
        shape = np.shape(of_start(history[0], key))
        for j in range(values.shape[1]):
            if len(shape) == 1:
                lab = cable_names[j]
            else:
                lab = f"{cable_names[j % shape[1]]} key {j // shape[1]}"
            ax[0, 0].plot(it, values[:, j], marker="o", ms=3, label=lab)
        ax[0, 0].set(xlabel="iteration", ylabel=label, title=f"{label} per cable")
        ax[0, 0].grid(alpha=0.3)
        ax[0, 0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(inside(out, f"plots/{name}.png"))
        files.append(f"plots/{name}.png")
    return files


def write_distance_maps(out: Path, before: dict, after: dict) -> list[str]:
    """``distance_maps/<object>.png``: the six views of equation 4's gap (mm) at the last frame,
    before (top row) and after (bottom row) optimisation; grey where robot or object is not
    seen."""
    subfolder(out, "distance_maps")
    files = []
    for name, im_after in after.items():
        rows = []
        for im in (before[name], im_after):
            rd, rm = np.asarray(im.robot_depth[-1]), covered(im.robot_mask[-1])
            both = rm & covered(im.object_mask)
            rows.append(np.where(both, np.maximum(rd - np.asarray(im.object_depth), 0), np.nan))
        stack = np.stack(rows) * 1e3
        vmax = float(np.nanmax(stack)) if np.isfinite(stack).any() else 1.0
        fig, ax = _figure(2, stack.shape[1], size=(2.0 * stack.shape[1], 4.4))
        views = ("+x", "-x", "+y", "-y", "+z", "-z")
        for r, label in enumerate(("before", "after")):
            for v in range(stack.shape[1]):
                a = ax[r, v]
                a.set_facecolor("0.85")
                img = a.imshow(stack[r, v], vmin=0, vmax=max(vmax, 1e-6), cmap="viridis")
                a.set_xticks([])
                a.set_yticks([])
                if r == 0:
                    a.set_title(views[v] if v < len(views) else f"view {v}")
            ax[r, 0].set_ylabel(label)
        fig.colorbar(img, ax=ax, shrink=0.8, label="gap (mm)")
        fig.suptitle(f"{name}: robot-to-object gap seen from inside (last frame)")
        fig.savefig(inside(out, f"distance_maps/{name}.png"))
        files.append(f"distance_maps/{name}.png")
    return files


def exterior_camera(scene, positions: np.ndarray, resolution: int):
    """A look-at camera seeing the robot (at every frame given) and every object."""
    pts = [np.asarray(positions).reshape(-1, 3)]
    for obj in scene.objects:
        pts.append(np.asarray(obj.mesh().bounds))
    pts = np.concatenate(pts)
    lo, hi = pts.min(0), pts.max(0)
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    direction = np.array([0.55, 0.35, 1.0])
    direction /= np.linalg.norm(direction)
    fov = 40.0
    distance = radius / np.sin(np.radians(fov / 2)) * 1.05
    return look_at(center + distance * direction, center, resolution=resolution, fov=fov,
                   near=max(1e-4, distance - 3 * radius), far=distance + 3 * radius)


def shaded_frames(pipe, positions: np.ndarray, camera) -> np.ndarray:
    """Shaded RGB renders ``(F, H, W, 3)`` uint8 of the robot at each frame of
    ``positions (F, N, 3)`` with every scene object, seen through `camera`."""
    ren = pipe.renderer
    fw, dev = pipe.render_framework, pipe.device
    res = camera.resolution
    # Static objects: rendered once.
    layers = []
    for obj in pipe.scene.objects:
        m = obj.mesh()
        d, k = ren.render(to_framework(np.asarray(m.vertices, np.float32)[None], fw, dev),
                          to_framework(np.asarray(m.faces, np.int64), fw, dev), camera)
        layers.append((to_numpy(d)[0, 0], covered(to_numpy(k)[0, 0]), ROLE_COLORS[obj.role]))
    surf = np.asarray(positions, np.float32)[:, pipe.surface_nodes]
    d, k = ren.render(to_framework(surf, fw, dev),
                      to_framework(pipe.surface_triangles, fw, dev), camera)
    d, k = to_numpy(d)[:, 0], covered(to_numpy(k)[:, 0])
    rays = camera.pixel_rays()
    frames = []
    for f in range(len(surf)):
        zbuf = np.full((res, res), np.inf)
        color = np.ones((res, res, 3))
        for depth, mask, c in layers + [(d[f], k[f], ROBOT_COLOR)]:
            closer = mask & (depth < zbuf)
            zbuf[closer] = depth[closer]
            color[closer] = c
        seen = np.isfinite(zbuf)
        pts = np.where(seen, zbuf, 0)[..., None] * rays
        gy, gx = np.gradient(pts, axis=(0, 1))
        n = np.cross(gx, gy)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
        light = np.array([0.4, 0.6, -1.0])
        light /= np.linalg.norm(light)
        shade = 0.3 + 0.7 * np.abs(n @ light)
        img = np.where(seen[..., None], color * shade[..., None], 1.0)
        frames.append((np.clip(img, 0, 1) * 255).astype(np.uint8))
    return np.stack(frames)


def _save_png(path: Path, rgb: np.ndarray) -> None:
    import imageio.v3 as iio

    iio.imwrite(path, rgb)


def write_paraview_series(out: Path, scene, times: np.ndarray, positions: np.ndarray) -> list[str]:
    """``trajectory/trajectory.pvd`` with one ``.vtu`` per frame (tetrahedra, displacement)."""
    import meshio

    subfolder(out, "trajectory")
    rest = scene.robot.nodes
    entries, files = [], []
    for i, (t, x) in enumerate(zip(times, positions, strict=True)):
        name = f"frame_{i:04d}.vtu"
        meshio.write(inside(out, f"trajectory/{name}"), meshio.Mesh(np.asarray(x, np.float64),
                                                [("tetra", scene.robot.tets)],
                                                point_data={"displacement": x - rest}))
        entries.append(f'    <DataSet timestep="{t:.9g}" part="0" file="{name}"/>')
        files.append(f"trajectory/{name}")
    inside(out, "trajectory/trajectory.pvd").write_text(
        '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
        + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n")
    return ["trajectory/trajectory.pvd"] + files


#: The physics label of simulators that return resting poses (docs/physics.md "Static
#: equilibrium"): under constant pull ratios one equilibrium, the same at every frame time.
STATIC_PHYSICS = "cablegrad-static"


def resting(pipe, p) -> bool:
    """Whether `pipe`'s simulator returns one resting pose for every frame at pull ratios `p`:
    a static simulator (physics label :data:`STATIC_PHYSICS`) under constant p (keyframed p
    gives a quasi-static path, which does depend on time)."""
    return getattr(pipe.simulator, "physics", None) == STATIC_PHYSICS and np.ndim(p) == 1


def dense_rollout(pipe, p: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Node positions at `frames` evenly spaced times (plus the rest state at t = 0), from a
    second simulator of the pipeline's kind (the pipeline's own keeps its frames).

    **Returns:** ``(times (F + 1,), positions (F + 1, N, 3))``.
    """
    scene = pipe.scene
    sim = scene.simulation
    steps = sim.num_steps
    frames = max(1, min(frames, steps))
    times = np.unique(np.round(np.linspace(0, steps, frames + 1)[1:]).astype(np.int64)) * sim.dt
    if resting(pipe, p):
        # One equilibrium for every frame: the pipeline's own simulator solves it (warm-started
        # from the equilibria it keeps) instead of a new instance solving from rest per call.
        X = to_numpy(pipe.simulator.simulate(p)).astype(np.float64)[-1]
        return np.concatenate([[0.0], times]), np.concatenate(
            [scene.robot.nodes[None], np.broadcast_to(X, (len(times),) + X.shape)])
    dense = dataclasses.replace(scene, simulation=dataclasses.replace(sim, frame_times=times))
    simulator = type(pipe.simulator)(dense, device=pipe.device, **pipe.simulator_options)
    X = to_numpy(simulator.simulate(p)).astype(np.float64)
    return np.concatenate([[0.0], times]), np.concatenate([scene.robot.nodes[None], X])


# Obstacle penetration is checked on a rollout with a frame at least every this many seconds
# (at the robot's speeds, up to about 2 m/s, nodes move at most about 2 mm between checks).
PENETRATION_CHECK_INTERVAL = 1e-3


def penetration_rollout(pipe, p: np.ndarray, with_times: bool = False):
    """Node positions ``(F, N, 3)`` at every step, or every ``PENETRATION_CHECK_INTERVAL``
    seconds if steps are shorter, for checking obstacle penetration and each object's closest
    approach along the whole trajectory (not only at the rendered frames); with `with_times`,
    ``(times (F,), positions)``."""
    sim = pipe.scene.simulation
    frames = min(sim.num_steps, int(np.ceil(sim.duration / PENETRATION_CHECK_INTERVAL)))
    if resting(pipe, p):
        frames = 1  # the one resting pose (and the rest shape at t = 0)
    times, X = dense_rollout(pipe, p, frames)
    return (times, X) if with_times else X


#: Default spacing (s) of the dense rollout behind ``cables.csv`` and ``plots/cables.png``.
CABLE_INTERVAL = 1e-3


def cable_rollout(pipe, p: np.ndarray, interval: float = CABLE_INTERVAL):
    """Cable tension and stroke of pull ratios `p` at the rest state and every `interval`
    seconds (at most every step), from a dense rollout of the pipeline's simulator.

    **Returns:** a :class:`cablegrad.scene.cable_readout.CableReadout`.
    """
    from cablegrad.scene.cable_readout import cable_readout

    sim = pipe.scene.simulation
    frames = min(sim.num_steps, max(1, int(np.ceil(sim.duration / interval))))
    if resting(pipe, p):
        frames = 1  # the one resting pose
    times, X = dense_rollout(pipe, p, frames)
    return cable_readout(pipe.scene, X, times, p)


def cable_report(scene, final, dense=None) -> dict:
    """What ``summary.json`` records of the result's cables: ``peaks`` (per cable, of the
    dense readout when given, else of the frames), ``frame_peaks``, ``limits`` (whether each
    limit holds, at the frames and on the dense readout, within
    :data:`cablegrad.scene.cable_readout.LIMIT_TOLERANCE`) and the ``penalty`` in the loss."""
    from cablegrad.scene.cable_readout import LIMIT_TOLERANCE, cable_readout, check_limits

    frames = cable_readout(scene, final.positions(), scene.simulation.frame_times, final.p)
    report = {"peaks": (dense or frames).peaks(), "frame_peaks": frames.peaks(),
              "penalty": float(getattr(final, "penalty", 0.0)), "tolerance": LIMIT_TOLERANCE,
              "limits": {}}
    at_frames = check_limits(scene, frames)
    along = check_limits(scene, dense) if dense is not None else {}
    for name, entry in at_frames.items():
        entry = dict(entry, respected_at_frames=entry["respected"])
        if name in along:
            entry.update(peak_tension=along[name]["peak_tension"],
                         peak_stroke=along[name]["peak_stroke"],
                         respected=along[name]["respected"])
        report["limits"][name] = entry
    report["respected"] = all(e["respected"] for e in report["limits"].values())
    return report


def write_cable_outputs(out: Path, scene, readout) -> list[str]:
    """``cables.csv`` (time, then each cable's tension in N and stroke in m) and
    ``plots/cables.png`` (tension and stroke against time, the limits dashed)."""
    names = readout.names
    header = ["time_s"] + [f"{n}_tension_N" for n in names] + [f"{n}_stroke_m" for n in names]
    table = np.column_stack([readout.times, readout.tension, readout.stroke])
    lines = [",".join(header)] + [",".join(f"{v:.9g}" for v in row) for row in table]
    inside(out, "cables.csv").write_text("\n".join(lines) + "\n")
    subfolder(out, "plots")
    fig, ax = _figure(2, 1, size=(6, 6))
    for c, cable in enumerate(scene.cables):
        line, = ax[0, 0].plot(readout.times, readout.tension[:, c], label=cable.name)
        ax[1, 0].plot(readout.times, readout.stroke[:, c] * 1e3, label=cable.name,
                      color=line.get_color())
        if cable.max_tension is not None:
            ax[0, 0].axhline(cable.max_tension, ls="--", lw=0.8, color=line.get_color())
        if cable.max_stroke is not None:
            for sign in (1, -1):
                ax[1, 0].axhline(sign * cable.max_stroke * 1e3, ls="--", lw=0.8,
                                 color=line.get_color())
    ax[0, 0].set(ylabel="tension (N)", title="cable tension at the base interval")
    ax[1, 0].set(xlabel="time (s)", ylabel="stroke (mm)", title="cable pulled in (stroke)")
    for a in ax[:, 0]:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(inside(out, "plots/cables.png"))
    return ["cables.csv", "plots/cables.png"]


def write_artifacts(pipe, out: Path, history: list[dict], p0: np.ndarray, final,
                    outputs: dict, start: int | None = None) -> tuple[dict, list[str]]:
    """Every end-of-run output.

    **Arguments:**

    - `pipe`: the run's :class:`cablegrad.Pipeline`.
    - `out`: the run folder; `history`: the log's rows; `p0`: the start.
    - `final`: the :class:`cablegrad.chain.pipeline.Evaluation` of the result.
    - `outputs`: the run's output settings (snapshot times, resolution, trajectory frames).
    - `start`: the chosen start of a multi-start run (None for one start).

    **Returns:** ``(metrics, files written)``.
    """
    import imageio

    from cablegrad.run.metrics import task_metrics

    scene = pipe.scene
    files = write_convergence_plots(out, history, [c.name for c in scene.cables], start)
    p = final.p
    before = pipe.evaluate(p0, grad=False).images_as("numpy")
    after = final.images_as("numpy")
    last = final.positions()[-1]
    files += write_distance_maps(out, before, after)

    times, traj = dense_rollout(pipe, p, outputs["trajectory_frames"])
    approach = penetration_rollout(pipe, p, with_times=True)
    all_frames = np.concatenate([traj, final.positions(), approach[1]])
    metrics = task_metrics(scene, last, all_frames, before, after, approach)

    camera = exterior_camera(scene, traj, outputs["render_resolution"])
    rgb = shaded_frames(pipe, traj, camera)
    subfolder(out, "snapshots")
    for t in outputs["snapshot_times"]:
        i = int(np.argmin(np.abs(times - t)))
        name = f"snapshots/t{times[i]:.4f}s.png"
        _save_png(inside(out, name), rgb[i])
        files.append(name)
    imageio.mimsave(inside(out, "trajectory.gif"), list(rgb), duration=0.1, loop=0)
    files.append("trajectory.gif")
    files += write_paraview_series(out, scene, times, traj)
    readout = cable_rollout(pipe, p, outputs.get("cable_interval", CABLE_INTERVAL))
    files += write_cable_outputs(out, scene, readout)
    metrics["cables"] = cable_report(scene, final, readout)
    return metrics, files
