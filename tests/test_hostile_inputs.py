"""Hostile and careless inputs (issue 19, items 3 to 9): each case asserts the exact outcome.

Classes: broken plugins are isolated; sizes are checked before anything is allocated;
``scene check`` finds what ``run`` would refuse and warns about models that cannot be meant;
the time-step estimate and its opt-out; inputs of real meshes (open fixed boxes, via points in
the mesh's own frame, the rotation convention); forward-only ``simulate``; clean ``--json`` and
documented exit codes. Scenes are tiny, so the whole file runs in well under a minute.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
import textwrap
import types
import warnings

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.plugin import registry
from cablegrad.plugin.registry import PluginWarning

TINY = """
name = "tiny"
[robot]
generator = "beam"
params = {{ size = [0.02, 0.06, 0.02], cells = [1, 3, 1], cable_vias = 3 }}
{extra_robot}
[simulation]
dt = {dt}
duration = {duration}
frames = 2
{extra_sim}
[render]
resolution = 8
[[objects]]
name = "ball"
shape = "sphere"
center = [0.012, -0.05, 0.0]
radius = 0.006
[objective]
name = "reach"
[backends]
simulator = "torch"
renderer = "torch"
{extra}
"""


def tiny(tmp_path, *, dt=1e-4, duration=0.005, extra="", extra_sim="", extra_robot="",
         name="tiny.toml"):
    path = tmp_path / name
    path.write_text(TINY.format(dt=dt, duration=duration, extra=extra, extra_sim=extra_sim,
                                extra_robot=extra_robot))
    return path


def cli(*args, env=None, cwd=None):
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "cablegrad", *args], capture_output=True,
                          text=True, env=full_env, cwd=cwd)


# --------------------------------------------------------------------------- 3. plugins
class _Sim(cg.Simulator):
    framework = "numpy"

    def forward(self, p):  # pragma: no cover - never run
        raise AssertionError

    def vjp(self, residuals, dX):  # pragma: no cover
        raise AssertionError


class _Ren(cg.Renderer):
    framework = "numpy"

    def forward(self, vertices, faces, cameras):  # pragma: no cover
        raise AssertionError

    def vjp(self, residuals, d_depth):  # pragma: no cover
        raise AssertionError


@pytest.fixture
def entry_points(monkeypatch, tmp_path):
    """Fake installed entry points ``{name: module value}`` of the group ``cablegrad``;
    modules given as source text are written to a folder on sys.path."""
    monkeypatch.syspath_prepend(str(tmp_path))

    def install(points: dict[str, str], sources: dict[str, str] | None = None):
        for module, text in (sources or {}).items():
            (tmp_path / f"{module}.py").write_text(textwrap.dedent(text))
            sys.modules.pop(module, None)
        eps = [importlib.metadata.EntryPoint(name=n, value=v, group="cablegrad")
               for n, v in points.items()]

        class FakeDistribution:
            entry_points = eps
            metadata = {"name": "hostile-plugins"}
            version = "0.0"

        real = importlib.metadata.distributions
        monkeypatch.setattr(importlib.metadata, "distributions",
                            lambda: [*real(), FakeDistribution()])
        registry._reset()

    yield install
    monkeypatch.undo()
    for name in list(sys.modules):
        if name.startswith("hostile_"):
            sys.modules.pop(name)
    registry._reset()


def _plugin_row(name):
    return next(p for p in registry.describe()["plugins"] if p["name"] == name)


def test_plugin_raising_at_import_is_listed_and_the_rest_works(entry_points):
    entry_points({"boom": "hostile_boom"}, {"hostile_boom": "raise RuntimeError('boom')\n"})
    row = _plugin_row("boom")
    assert row["available"] is False
    assert row["error"] == "import failed: RuntimeError: boom"
    assert {"warp", "torch"} <= set(cg.plugins()["simulators"])


def test_plugin_naming_a_missing_module_is_listed(entry_points):
    entry_points({"gone": "hostile_no_such_module"})
    assert _plugin_row("gone")["error"] == \
        "import failed: ModuleNotFoundError: No module named 'hostile_no_such_module'"
    assert "reach" in cg.plugins()["objectives"]


def test_plugin_calling_sys_exit_at_import_is_listed(entry_points):
    entry_points({"quitter": "hostile_quit"}, {"hostile_quit": "import sys\nsys.exit(3)\n"})
    assert _plugin_row("quitter")["error"] == \
        "import failed: SystemExit(3): the plugin called sys.exit"
    assert "grip" in cg.plugins()["objectives"]


def test_hook_returning_a_list_is_reported_and_ignored(entry_points):
    entry_points({"listy": "hostile_listy"}, {"hostile_listy": """
        import cablegrad as cg

        @cg.hookimpl
        def cablegrad_simulators():
            return ["not", "a", "dict"]
        """})
    assert _plugin_row("listy")["problems"] == [
        "plugin 'listy': hook cablegrad_simulators must return a dict {name: class}, got list"]
    assert "warp" in cg.plugins()["simulators"]


@pytest.mark.parametrize("value, got", [("42", "int"), ("object", "object"),
                                        ("hostile_kinds.Ren", "Ren")])
def test_hook_entry_of_the_wrong_type_is_reported(entry_points, value, got):
    entry_points({"kinds": "hostile_kinds"}, {"hostile_kinds": f"""
        import cablegrad as cg

        class Ren(cg.Renderer):
            def forward(self, v, f, c): ...
            def vjp(self, r, d): ...

        @cg.hookimpl
        def cablegrad_simulators():
            import hostile_kinds
            return {{"bad": {value}}}
        """})
    assert _plugin_row("kinds")["problems"] == [
        f"plugin 'kinds': hook cablegrad_simulators: simulator 'bad' must be a subclass of "
        f"cablegrad.Simulator, got {got}"]
    assert "bad" not in cg.plugins()["simulators"]


@pytest.mark.parametrize("body, error", [
    ("raise ValueError('no')", "raised ValueError: no"),
    ("import sys; sys.exit(1)", "raised SystemExit(1): the plugin called sys.exit"),
])
def test_hook_that_raises_or_exits_is_reported(entry_points, body, error):
    entry_points({"raiser": "hostile_raiser"}, {"hostile_raiser": f"""
        import cablegrad as cg

        @cg.hookimpl
        def cablegrad_objectives():
            {body}
        """})
    assert _plugin_row("raiser")["problems"] == [
        f"plugin 'raiser': hook cablegrad_objectives {error}"]
    assert "reach" in cg.plugins()["objectives"]


@pytest.mark.parametrize("framework, error", [
    ("'no_such_fw_xyz'", "needs no_such_fw_xyz, which is not installed here; install it with "
                         "`pip install 'cablegrad[no_such_fw_xyz]'`"),
    ("'a..b'", "framework 'a..b' cannot be looked up"),
    ("7", "its framework must be a non-empty string, got 7"),
])
def test_plugin_with_an_unfindable_framework_is_unavailable(entry_points, framework, error):
    entry_points({"fw": "hostile_fw"}, {"hostile_fw": f"""
        import cablegrad as cg

        class Sim(cg.Simulator):
            framework = {framework}
            def forward(self, p): ...
            def vjp(self, r, d): ...

        @cg.hookimpl
        def cablegrad_simulators():
            return {{"odd": Sim}}
        """})
    row = next(r for r in registry.describe()["simulators"] if r["name"] == "odd")
    assert row["available"] is False and row["error"].startswith(error)
    with pytest.raises(cg.MissingFrameworkError, match="simulator 'odd' "):
        cg.simulator("odd", None)


def test_plugin_taking_a_builtin_name_warns_and_the_builtin_keeps_it(entry_points):
    entry_points({"rival": "hostile_rival"}, {"hostile_rival": """
        import cablegrad as cg
        from tests_hostile_classes import Sim

        @cg.hookimpl
        def cablegrad_simulators():
            return {"warp": Sim}
        """})
    sys.modules["tests_hostile_classes"] = types.SimpleNamespace(Sim=_Sim)
    try:
        with pytest.warns(PluginWarning, match=r"plugin 'rival' registers simulator 'warp', "
                                               r"which the built-in plugin 'builtins' already "
                                               r"provides; 'builtins''s keeps the name 'warp'; "
                                               r"choose 'rival''s as rival:warp"):
            sims = registry.registered("simulators")
        assert sims["warp"].__module__ == "cablegrad.backends.warp_fem"
        assert sims["rival:warp"] is _Sim
        assert registry.lookup("simulators", "rival:warp") is _Sim
    finally:
        sys.modules.pop("tests_hostile_classes")


def test_misspelled_hook_is_reported(entry_points):
    entry_points({"typo": "hostile_typo"}, {"hostile_typo": """
        import cablegrad as cg

        @cg.hookimpl
        def cablegrad_simulator():
            return {}
        """})
    with pytest.warns(PluginWarning, match="cablegrad_simulator is not a hook of cablegrad; "
                                           "did you mean cablegrad_simulators"):
        row = _plugin_row("typo")
    assert row["available"] is True and len(row["problems"]) == 1


def _fake_dist(folder, points: dict[str, str], modules: dict[str, str]):
    """An installed distribution on disk (dist-info with entry_points.txt) for subprocesses."""
    info = folder / "hostile_plugins-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hostile-plugins\n"
                                   "Version: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[cablegrad]\n" + "".join(f"{n} = {v}\n" for n, v in points.items()))
    for name, text in modules.items():
        (folder / f"{name}.py").write_text(textwrap.dedent(text))
    return {"PYTHONPATH": f"{folder}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def test_cli_plugins_json_lists_broken_plugins_and_other_commands_work(tmp_path):
    env = _fake_dist(tmp_path, {"boom": "hostile_boom2", "gone": "hostile_gone",
                                "chatty": "hostile_chatty"},
                     {"hostile_boom2": "raise ImportError('needs libfoo')\n",
                      "hostile_chatty": "print('hello from a plugin')\n"})
    out = cli("plugins", "--json", env=env)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)  # JSON alone: the chatty plugin's print went to stderr
    rows = {p["name"]: p for p in info["plugins"]}
    assert rows["boom"]["error"] == "import failed: ImportError: needs libfoo"
    assert rows["gone"]["error"].startswith("import failed: ModuleNotFoundError")
    assert rows["chatty"]["available"] is True
    assert "hello from a plugin" in out.stderr
    table = cli("plugins", env=env)
    assert table.returncode == 0 and "boom         unavailable: import failed" in table.stdout
    assert cli("scene", "check", "example", env=env).returncode == 0


# --------------------------------------------------------------------------- 4. sizes
def test_huge_cameras_are_refused_with_the_numbers(tmp_path):
    path = tiny(tmp_path, extra_sim="", extra="").read_text()
    path = path.replace("resolution = 8", "resolution = 4096").replace("frames = 2",
                                                                       "frames = 40")
    (tmp_path / "big.toml").write_text(path)
    with pytest.raises(cg.SceneError) as err:
        cg.load_scene(tmp_path / "big.toml")
    assert "render: 6 views x 4096^2 px x 40 frame(s) needs ~194 GB" in str(err.value)
    assert "the budget is 16 GB (the default; set [simulation] memory_budget_gb or " \
           "CABLEGRAD_MEMORY_BUDGET_GB to raise it)" in str(err.value)


def test_a_setting_raises_the_budget(tmp_path):
    text = tiny(tmp_path, extra_sim="memory_budget_gb = 1000").read_text()
    (tmp_path / "big.toml").write_text(text.replace("resolution = 8", "resolution = 4096")
                                       .replace("frames = 2", "frames = 40"))
    scene = cg.load_scene(tmp_path / "big.toml")   # nothing image-sized is allocated at load
    assert scene.objects[0].rig.resolution == 4096


def test_environment_budget(tmp_path, monkeypatch):
    monkeypatch.setenv("CABLEGRAD_MEMORY_BUDGET_GB", "0.000001")
    with pytest.raises(cg.SceneError, match=r"the budget is 1e-06 GB "
                                            r"\(CABLEGRAD_MEMORY_BUDGET_GB;"):
        cg.load_scene(tiny(tmp_path))
    monkeypatch.setenv("CABLEGRAD_MEMORY_BUDGET_GB", "lots")
    with pytest.raises(cg.SceneError, match="CABLEGRAD_MEMORY_BUDGET_GB must be a number of "
                                            "gigabytes > 0, got 'lots'"):
        cg.load_scene(tiny(tmp_path))


def test_huge_generator_is_refused_before_it_runs(tmp_path):
    text = tiny(tmp_path).read_text().replace("cells = [1, 3, 1]", "cells = [400, 1200, 400]")
    (tmp_path / "big.toml").write_text(text)
    with pytest.raises(cg.SceneError, match=r"simulation: 193122001 nodes, 1152000000 "
                                            r"tetrahedra, 50 steps, 2 frame\(s\) needs ~"):
        cg.load_scene(tmp_path / "big.toml")


def test_absurd_frame_count_is_refused(tmp_path):
    text = tiny(tmp_path, dt=1e-9, duration=1.0).read_text().replace("frames = 2",
                                                                       "frames = 1000000000")
    (tmp_path / "big.toml").write_text(text)
    with pytest.raises(cg.SceneError, match=r"needs ~.* GB.*the budget is 16 GB"):
        cg.load_scene(tmp_path / "big.toml")


def test_cable_of_too_many_via_points_is_refused(tmp_path):
    ys = np.linspace(-0.01, -0.05, 30000)
    vias = ", ".join(f"[0.004, {y:.9f}, 0.0001]" for y in ys)
    path = tiny(tmp_path, extra=f"[[cables]]\nvia_points = [{vias}]\n")
    with pytest.raises(cg.SceneError, match=r"cables: 30000 via points, 30000 in the largest "
                                            r"cable \(a dense 30000\^2 matrix\) needs ~36 GB"):
        cg.load_scene(path)


def test_absurd_keyframes_are_refused(tmp_path):
    path = tiny(tmp_path, extra="[optimizer]\nkeyframes = 1000000000\niterations = 10\n")
    with pytest.raises(cg.SceneError, match=r"keyframes: 1000000000 keyframes x 1 cable\(s\) "
                                            r"x 10 iteration\(s\) needs ~192 GB"):
        cg.load_scene(path)


def _budget_for_members(scene, members: float) -> str:
    """A memory budget (GB, as the environment variable takes it) that holds about `members`
    batch members of `scene` by its estimate."""
    from cablegrad.scene.sizes import GB, scene_estimate

    return f"{members * scene_estimate(scene, batch=1).total / GB:.9g}"


def test_a_batch_beyond_the_budget_is_refused_before_it_runs(tmp_path, monkeypatch):
    scene = cg.load_scene(tiny(tmp_path))
    monkeypatch.setenv("CABLEGRAD_MEMORY_BUDGET_GB", _budget_for_members(scene, 10))
    pipe = cg.Pipeline(scene, simulator="torch", renderer="torch")
    assert pipe.evaluate_batch(np.full((3, scene.num_cables), 0.1)).losses.shape == (3,)
    with pytest.raises(cg.InputError, match=r"a batch of 40 members: .* x 40 batch members "
                                            r"needs ~.*fewer \[optimizer\] starts"):
        pipe.evaluate_batch(np.full((40, scene.num_cables), 0.1))
    with pytest.raises(cg.InputError, match="a batch of 40 members"):
        pipe.forward_batch(np.zeros((40, scene.num_cables)))


@pytest.mark.parametrize("where", ["command line", "scene file"])
def test_too_many_starts_are_refused_before_the_run_folder_exists(tmp_path, where):
    path = tiny(tmp_path, extra="[optimizer]\nstarts = 40\nupper = 1.0\n"
                if where == "scene file" else "")
    budget = _budget_for_members(cg.load_scene(tiny(tmp_path, name="one.toml")), 10)
    out = tmp_path / "run"
    args = ["--starts", "40", "--upper", "1"] if where == "command line" else []
    r = cli("run", str(path), "--no-progress", "--out", str(out), *args,
            env={"CABLEGRAD_MEMORY_BUDGET_GB": budget})
    assert r.returncode == 3, r.stderr
    assert "x 40 batch members needs" in r.stderr and "fewer [optimizer] starts" in r.stderr
    assert len(r.stderr) < 2000   # the message names sizes, not 40 starting points
    assert not out.exists()


def test_failure_messages_summarise_a_large_batch():
    from cablegrad.run.optimize import _short

    assert _short([0.25, 1.0]) == "[0.25, 1.0]"
    many = _short(np.linspace(0, 1, 100000).reshape(100000, 1))
    assert len(many) < 200 and "(shape (100000, 1))" in many and "..." in many


def test_many_via_points_are_located_as_a_search_of_every_element_would():
    from cablegrad.scene.generators import box_tet_mesh

    mesh = box_tet_mesh([0, 0, 0], [0.03, 0.06, 0.03], (3, 6, 3))
    pts = np.random.default_rng(1).uniform(-0.005, 0.035, (2000, 3))
    index, bary = mesh.locate(pts)
    x = mesh.nodes[mesh.tets]
    Tinv = np.linalg.inv(np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1)))
    for k in range(0, len(pts), 97):   # the brute force of the old search, on a sample
        lam = np.einsum("mij,mj->mi", Tinv, pts[k] - x[:, 0])
        full = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
        m = int(np.argmax(full.min(1)))
        expected = m if full[m].min() >= -1e-9 else -1
        assert index[k] == expected
        if expected >= 0:
            assert np.array_equal(bary[k], full[m])


# --------------------------------------------------------------------------- 5. scene check
def test_check_refuses_a_time_step_the_run_refuses(tmp_path):
    path = tiny(tmp_path, dt=2e-3, duration=0.01)
    out = cli("scene", "check", str(path))
    assert out.returncode == 3
    assert "[simulation] dt = 0.002 s exceeds the largest stable time step" in out.stderr
    assert "Traceback" not in out.stderr
    with pytest.raises(cg.SceneError) as run_error:
        cg.simulator("torch", cg.load_scene(path))
    assert str(run_error.value) in out.stderr


def test_check_finds_an_unknown_simulator(tmp_path):
    path = tiny(tmp_path)
    path.write_text(path.read_text().replace('simulator = "torch"', 'simulator = "wrap"'))
    out = cli("scene", "check", str(path), "--json")
    assert out.returncode == 3
    report = json.loads(out.stdout)
    assert report["ok"] is False
    assert report["errors"][0].startswith("unknown simulator 'wrap'; registered simulators: ")


def test_check_finds_an_error_in_a_variant(tmp_path):
    path = tiny(tmp_path, extra="[variants.fast.simulation]\ndt = 0.01\nduration = 0.02\n")
    out = cli("scene", "check", str(path))
    assert out.returncode == 3
    assert "cablegrad: error: variant fast: scene 'tiny-fast': [simulation] dt = 0.01 s" \
           in out.stderr
    assert "variant fast: error" in out.stdout
    # Only the file: the variant is not checked.
    assert cli("scene", "check", str(path), "--variant", "fast").returncode == 3
    assert cli("scene", "check", str(path), "--quick").returncode == 3  # no such variant


def test_check_finds_invalid_plugin_options(tmp_path):
    path = tiny(tmp_path, extra="[variants.odd.backends]\nrenderer_options = { nope = 1 }\n")
    report = json.loads(cli("scene", "check", str(path), "--json").stdout)
    assert report["ok"] is False and report["variants"]["odd"]["ok"] is False
    assert "unknown setting 'nope'" in report["variants"]["odd"]["errors"][0]


def _warnings_of(path):
    from cablegrad.cli.check import check_scene_file

    report = check_scene_file(path)
    assert report["ok"], report["errors"]
    return report["warnings"]


def test_check_warns_when_every_node_is_fixed(tmp_path):
    path = tiny(tmp_path, extra_robot="[fixed]\nbox_min = [-1, -1, -1]\nbox_max = [1, 1, 1]\n")
    found = _warnings_of(path)
    assert any(w.startswith("every node of the robot (16) is fixed") for w in found)


def test_check_warns_about_a_cable_in_the_fixed_region(tmp_path):
    path = tiny(tmp_path, extra_robot="[fixed]\nbox_min = [-1, -0.03, -1]\nbox_max = [1, 1, 1]"
                                      "\n", extra="[[cables]]\nname = \"stuck\"\n"
                                                  "via_points = [[0.004, -0.001, 0.0001], "
                                                  "[0.004, -0.015, 0.0001]]\n"
                                                  "[[cables]]\nname = \"free\"\n"
                                                  "via_points = [[0.004, -0.035, 0.0001], "
                                                  "[0.004, -0.055, 0.0001]]\n")
    found = _warnings_of(path)
    assert [w for w in found if "lies wholly in the fixed region" in w] == [
        "cable 'stuck' lies wholly in the fixed region (every node around its via points is "
        "fixed), so pulling it moves nothing; move its via points out of the fixed region"]


def _two_bodies(tmp_path, orphan=False):
    """A mesh file of two boxes, only the upper one touching the fixed region."""
    import meshio

    from cablegrad.scene.generators import box_tet_mesh

    a = box_tet_mesh([-0.01, -0.03, -0.01], [0.01, 0.0, 0.01], (1, 2, 1))
    b = box_tet_mesh([-0.01, -0.07, -0.01], [0.01, -0.04, 0.01], (1, 2, 1))
    nodes = np.concatenate([a.nodes, b.nodes] + ([[[0.0, 0.5, 0.0]]] if orphan else []))
    nodes = nodes.reshape(-1, 3)
    tets = np.concatenate([a.tets, b.tets + a.num_nodes])
    meshio.write(tmp_path / "bodies.vtu", meshio.Mesh(nodes, [("tetra", tets)]))
    return a.num_nodes, b.num_nodes


MESH_SCENE = """
[robot]
mesh = "bodies.vtu"
[fixed]
box_min = [-1, -0.001, -1]
box_max = [1, 1, 1]
[[cables]]
via_points = [[0.002, -0.005, 0.0001], [0.002, -0.025, 0.0001]]
[simulation]
dt = 1e-4
duration = 0.002
[render]
resolution = 8
[[objects]]
shape = "sphere"
center = [0.03, -0.02, 0.0]
radius = 0.005
[objective]
name = "reach"
[backends]
simulator = "torch"
renderer = "torch"
"""


def test_check_warns_about_a_body_not_connected_to_the_fixed_region(tmp_path):
    _, nb = _two_bodies(tmp_path)
    (tmp_path / "s.toml").write_text(MESH_SCENE)
    found = _warnings_of(tmp_path / "s.toml")
    falling = [w for w in found if "falls freely" in w]
    assert len(falling) == 1 and falling[0].startswith(f"a body of {nb} node(s) (spanning "
                                                       f"[-0.01, -0.07, -0.01] to")


def test_node_of_no_tetrahedron_is_held_and_warned_not_a_time_step_error(tmp_path):
    na, nb = _two_bodies(tmp_path, orphan=True)
    (tmp_path / "s.toml").write_text(MESH_SCENE.replace('"bodies.vtu"', '"bodies.vtu"'))
    with pytest.warns(cg.SceneWarning, match=r"1 node\(s\) of the mesh .* belong to no "
                                             r"tetrahedron \(first: \[" + str(na + nb) + r"\]\)"):
        scene = cg.load_scene(tmp_path / "s.toml")
    assert scene.fixed_mask[na + nb]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # 1 / mass of the massless node
        X = cg.simulator("torch", scene, dtype="float64").simulate(np.array([0.5]))
    assert np.isfinite(np.asarray(X)).all()
    assert np.array_equal(np.asarray(X)[-1, na + nb], scene.robot.nodes[na + nb])


@pytest.mark.parametrize("value", ["[2.5, 3, 1]", "[1, 3.5, 1]"])
def test_fractional_generator_integers_are_refused(tmp_path, value):
    path = tiny(tmp_path)
    path.write_text(path.read_text().replace("cells = [1, 3, 1]", f"cells = {value}"))
    with pytest.raises(cg.SceneError, match=r"\[robot\] params cells = .*: generator 'beam' "
                                            r"takes whole numbers here .* would be truncated"):
        cg.load_scene(path)


def test_whole_floats_for_generator_integers_are_read_as_integers(tmp_path):
    path = tiny(tmp_path)
    path.write_text(path.read_text().replace("cells = [1, 3, 1]", "cells = [1.0, 3.0, 1.0]")
                    .replace("cable_vias = 3", "cable_vias = 3.0"))
    assert cg.load_scene(path).robot.num_tets == 18


# --------------------------------------------------------------------------- 6. time step
def _beam(dt, enforce):
    from dataclasses import replace

    from cablegrad.testing import beam_scene

    scene = beam_scene(cells=(1, 4, 1), size=(0.01, 0.04, 0.01), dt=dt, steps=400, frames=1)
    return replace(scene, simulation=replace(scene.simulation, enforce_stable_dt=enforce))


def test_a_time_step_well_above_the_estimate_blows_up_and_the_guard_stops_it():
    pytest.importorskip("torch")
    limit = _beam(1e-5, True).stable_dt()
    scene = _beam(1.5 * limit, False)        # enforce_stable_dt = false: built, then guarded
    with pytest.raises(cg.SimulationError, match="the rollout became unstable"):
        cg.simulator("torch", scene, dtype="float64").simulate(np.array([0.2, 0.0]))


def test_a_time_step_below_the_estimate_runs():
    pytest.importorskip("torch")
    limit = _beam(1e-5, True).stable_dt()
    scene = _beam(0.95 * limit, True)
    X = np.asarray(cg.simulator("torch", scene, dtype="float64").simulate(np.array([0.2, 0.0])))
    assert np.isfinite(X).all() and np.abs(X - scene.robot.nodes).max() < 0.01


def test_enforced_refusal_names_both_estimates_and_the_opt_out():
    pytest.importorskip("torch")
    scene = _beam(1.0, True)
    scene = _beam(2 * scene.stable_dt(), True)
    with pytest.raises(cg.SceneError, match=r"estimated at .* s \(largest eigenvalue of M\^-1 "
                                            r"K at rest; the element-height bound is .* s\); "
                                            r"use dt <= .* or set \[simulation\] "
                                            r"enforce_stable_dt = false"):
        cg.simulator("torch", scene)


@pytest.mark.parametrize("name", ["reach", "avoid", "cylinder", "egg"])
def test_the_papers_meshes_at_the_papers_time_step_are_accepted(name):
    scene = cg.load_scene(name)
    assert scene.simulation.dt == 5e-5
    scene.check_time_step()   # no error: the eigenvalue estimate is above 5e-5 s
    est = scene.stable_dt_estimates()
    assert est["eigenvalue"] > 5e-5 and est["element_height"] < est["eigenvalue"]


# --------------------------------------------------------------------------- 7. real meshes
def test_open_fixed_box_is_a_half_space(tmp_path):
    path = tiny(tmp_path, extra_robot="[fixed]\nbox_min = [-inf, -0.02, -inf]\n"
                                      "box_max = [inf, inf, inf]\n")
    scene = cg.load_scene(path)
    assert np.array_equal(scene.fixed_mask, scene.robot.nodes[:, 1] >= -0.02 - 1e-9)
    assert json.loads(json.dumps(scene.summary(), allow_nan=False))["robot"]["fixed_nodes"] == 8


def test_nan_in_a_fixed_box_is_refused(tmp_path):
    path = tiny(tmp_path, extra_robot="[fixed]\nbox_min = [nan, -0.02, -1]\n"
                                      "box_max = [1, 1, 1]\n")
    with pytest.raises(cg.SceneError, match=r"\[fixed\]: box_min must be a list of three "
                                            r"numbers \[x, y, z\] \(-inf and inf allowed\)"):
        cg.load_scene(path)


def _mesh_file(tmp_path):
    import meshio

    from cablegrad.scene.generators import box_tet_mesh

    mm = box_tet_mesh([0, 0, 0], [10.0, 40.0, 10.0], (1, 4, 1))   # a beam in millimetres
    meshio.write(tmp_path / "beam_mm.vtu", meshio.Mesh(mm.nodes, [("tetra", mm.tets)]))


FRAME_SCENE = """
[robot]
mesh = "beam_mm.vtu"
scale = 0.001
rotation = [0, 0, 90]
translation = [0.1, 0.0, 0.0]
[fixed]
nodes = [0, 1, 2, 3]
[[cables]]
{cable}
[simulation]
dt = 1e-4
duration = 0.001
[[objects]]
shape = "sphere"
radius = 0.005
"""


def test_via_points_in_the_mesh_frame_are_transformed_like_the_mesh(tmp_path):
    _mesh_file(tmp_path)
    (tmp_path / "m.toml").write_text(FRAME_SCENE.format(
        cable='frame = "mesh"\nvia_points = [[5.0, 5.0, 5.001], [5.0, 35.0, 5.001]]'))
    scene = cg.load_scene(tmp_path / "m.toml")
    R = cg.scene.mesh.rotation_matrix([0, 0, 90])
    expected = (np.array([[5.0, 5.0, 5.001], [5.0, 35.0, 5.001]]) * 1e-3) @ R.T + [0.1, 0, 0]
    assert np.allclose(scene.cables[0].via_points, expected)
    # x_mesh = (5, 5) mm goes to world (0.1 - 0.005, 0.005): the mesh's +y is world -x.
    assert np.allclose(scene.cables[0].via_points[0], [0.095, 0.005, 0.005001])


def test_via_point_outside_says_which_frame_it_was_read_in(tmp_path):
    _mesh_file(tmp_path)
    for cable, says in [('frame = "mesh"\nvia_points = [[5.0, 5.0, 5.0], [5.0, 95.0, 5.0]]',
                         "at [5.0, 95.0, 5.0] in the mesh file's own frame (read with frame = "
                         "\"mesh\"; "),
                        ("via_points = [[5.0, 5.0, 5.0], [5.0, 95.0, 5.0]]",
                         "at [5.0, 5.0, 5.0] m in world coordinates (read with frame = "
                         "\"world\", the default;")]:
        (tmp_path / "m.toml").write_text(FRAME_SCENE.format(cable=cable))
        with pytest.raises(cg.SceneError) as err:
            cg.load_scene(tmp_path / "m.toml")
        assert says in str(err.value) and "lies outside every tetrahedron" in str(err.value)


def test_unknown_cable_frame_is_refused(tmp_path):
    _mesh_file(tmp_path)
    (tmp_path / "m.toml").write_text(FRAME_SCENE.format(
        cable='frame = "body"\nvia_points = [[5.0, 5.0, 5.0], [5.0, 35.0, 5.0]]'))
    with pytest.raises(cg.SceneError, match="frame must be one of world, mesh, got 'body'"):
        cg.load_scene(tmp_path / "m.toml")


def test_rotation_convention_is_extrinsic_xyz_in_degrees():
    # As docs/scene-format.md states: R = Rz Ry Rx, scipy's from_euler("xyz", degrees=True).
    from scipy.spatial.transform import Rotation

    from cablegrad.scene.mesh import rotation_matrix

    angles = [30.0, -45.0, 110.0]
    assert np.allclose(rotation_matrix(angles),
                       Rotation.from_euler("xyz", angles, degrees=True).as_matrix())
    assert np.allclose(rotation_matrix([0, 0, 90]) @ [1, 0, 0], [0, 1, 0])


# --------------------------------------------------------------------------- 8. simulate
def test_simulate_writes_the_trajectory_artifacts(tmp_path):
    path = tiny(tmp_path)
    out = cli("simulate", str(path), "--p", "0.5", "--out", str(tmp_path / "sim"),
              "--frames", "2", "--resolution", "16", "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["p"] == [0.5] and summary["status"] == "simulated"
    assert "target_distance" in summary["metrics"]["ball"]
    for f in ("summary.json", "trajectory.gif", "trajectory/trajectory.pvd",
              "trajectory/frame_0002.vtu", "snapshots/t0.0000s.png"):
        assert (tmp_path / "sim" / f).is_file(), f


def test_simulate_keyframes_from_csv_and_from_a_run_folder(tmp_path):
    pytest.importorskip("torch")
    from cablegrad.chain.pipeline import Pipeline
    from cablegrad.cli.simulate import _cmd_simulate, read_keyframes

    (tmp_path / "k.csv").write_text("cable0\n0.0\n0.4\n0.8\n")
    assert read_keyframes(tmp_path / "k.csv").tolist() == [[0.0], [0.4], [0.8]]  # K x C
    (tmp_path / "k2.csv").write_text("0.0\n0.4\n")
    path = tiny(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "scene.toml").write_text(path.read_text())
    (run / "run.json").write_text(json.dumps({"scene_file": "scene.toml", "variant": None,
                                              "simulator": "torch", "renderer": "torch",
                                              "objective": "reach"}))
    (run / "summary.json").write_text(json.dumps({"final": {"p": [[0.0], [0.3]]}}))
    from cablegrad.cli.main import build_parser

    args = build_parser().parse_args(["simulate", "--from-run", str(run), "--out",
                                      str(tmp_path / "o"), "--frames", "1",
                                      "--resolution", "8"])
    assert _cmd_simulate(args) == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["p"] == [[0.0], [0.3]]
    assert Pipeline  # the command builds its Pipeline as a run does


@pytest.mark.parametrize("args, message", [
    (["--p", "0.5,0.5"], "pull ratios have shape (2,); expected (1,)"),
    (["--p", "a"], "--p 'a': 'a' is not a number"),
    ([], "needs exactly one of --p, --keyframes or --from-run, got none"),
    (["--p", "0.1", "--keyframes", "k.json"], "got --p, --keyframes"),
    (["--keyframes", "missing.json"], "--keyframes missing.json: no such file"),
])
def test_simulate_refuses_bad_pull_ratios(tmp_path, args, message):
    out = cli("simulate", str(tiny(tmp_path)), *args, "--out", str(tmp_path / "o"),
              cwd=tmp_path)
    assert out.returncode == 3
    assert message in out.stderr and "Traceback" not in out.stderr


def test_simulate_refuses_a_folder_that_holds_something(tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "keep.txt").write_text("mine")
    out = cli("simulate", str(tiny(tmp_path)), "--p", "0.1", "--out", str(tmp_path / "o"))
    assert out.returncode == 3 and "exists and is not an empty folder" in out.stderr
    assert (tmp_path / "o" / "keep.txt").read_text() == "mine"


# --------------------------------------------------------------------------- 9. json, codes
def test_json_is_alone_on_stdout_while_warp_compiles(tmp_path):
    pytest.importorskip("warp")
    path = tiny(tmp_path)
    path.write_text(path.read_text().replace('simulator = "torch"', 'simulator = "warp"'))
    out = cli("simulate", str(path), "--p", "0.2", "--out", str(tmp_path / "w"), "--frames",
              "1", "--resolution", "8", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["simulator"] == "warp"


@pytest.mark.parametrize("args, code", [
    (["nonsense"], 2),
    (["scene", "check", "no-such-scene"], 3),
    (["run", "example", "--lr", "-1"], 2),
])
def test_exit_codes(args, code):
    out = cli(*args)
    assert out.returncode == code and "Traceback" not in out.stderr


def test_diverging_simulation_exits_1(tmp_path):
    pytest.importorskip("torch")
    path = tiny(tmp_path, dt=2e-3, duration=0.2, extra_sim="enforce_stable_dt = false")
    out = cli("simulate", str(path), "--p", "0.5", "--out", str(tmp_path / "o"))
    assert out.returncode == 1, out.stderr
    assert "the rollout became unstable" in out.stderr and "Traceback" not in out.stderr


# ------------------------------------------------ issue 28, item 3: no traceback from any input
import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

import tomllib  # noqa: E402

from cablegrad.cli.main import build_parser, main  # noqa: E402
from cablegrad.scene.file import SCHEMA  # noqa: E402
from cablegrad.settings import schema_of  # noqa: E402

#: Wrong values by kind: each of a type (or a value) the kind does not accept.
WRONG = {
    "number": ["abc", {}, True, [1.0], float("nan"), float("inf")],
    "positive": ["abc", {}, True, [1.0], float("nan"), 0.0, -1.0],
    "nonneg": ["abc", {}, True, float("nan"), -1.0],
    "fraction": ["abc", True, 2.0, float("nan")],
    "posint": ["abc", 1.5, True, 0, [1]],
    "count": ["abc", 1.5, True, -1],
    "bool": ["yes", 1, {}],
    "str": [5, True, {}, [1], ""],
    "vec3": ["abc", [1.0, 2.0], [1.0, "a", 2.0], 5, [1.0, 2.0, float("nan")]],
    "bounds3": ["abc", [1.0, 2.0], ["a", 0.0, 0.0], [float("nan"), 0.0, 0.0]],
    "points": ["abc", [[1.0, 2.0]], [5], [[1.0, "a", 2.0]]],
    "times": ["abc", [], ["a"], 5],
    "nodes": ["abc", [-1], [1.5], 5],
    "bound": ["abc", [], ["a"], -1.0, [0.0]],
    "scale": ["abc", 0.0, [1.0, 2.0], [1.0, -1.0, 1.0]],
    "rotation": ["abc", [1.0, 2.0], {"axis": [0.0, 0.0, 0.0], "angle": 1.0},
                 {"axis": [0.0, 0.0, 1.0]}, {"axis": [0.0, 0.0, 1.0], "angle": "x"}],
    "table": ["abc", 5, [1]],
    "tables": ["abc", 5, [1]],
    "list[number]": ["abc", ["a"], 5],
}


def _wrong_values(key):
    values = list(WRONG[key.kind])[:3]
    if key.choices is not None:
        values.append("not-a-choice" if isinstance(key.choices[0], str) else "abc")
    return values


def _section_cases():
    for section, schema in SCHEMA.items():
        for name, key in schema.items():
            for value in _wrong_values(key):
                yield section, name, value


def _set(data, section, name, value):
    if section == "":
        data[name] = value
    elif section in ("cables", "objects"):
        data[section][0][name] = value
    elif section.startswith("objects."):
        data["objects"][0][section.split(".")[1]] = {name: value}
    else:
        data.setdefault(section, {})[name] = value


def _document():
    return tomllib.loads(cg.load_scene("gradcheck").source_text)


def test_every_scene_file_key_refuses_every_wrong_typed_value_by_name():
    """Every key of every table (SCHEMA), each with several wrong values: a SceneError naming
    the key on one line, never another exception."""
    cases = list(_section_cases())
    assert len(cases) > 250
    problems = []
    for section, name, value in cases:
        data = _document()
        _set(data, section, name, value)
        try:
            cg.parse_scene(data)
        except cg.CablegradError as exc:
            text = str(exc)
            if name not in text or "\n" in text:
                problems.append(f"{section}.{name} = {value!r}: {text[:200]}")
        except Exception as exc:  # noqa: BLE001 - the point: none may escape
            problems.append(f"{section}.{name} = {value!r}: {type(exc).__name__}: {exc}")
        else:
            problems.append(f"{section}.{name} = {value!r}: accepted")
    assert problems == []


def _plugin_option_cases():
    from cablegrad.plugin.registry import registered

    for kind, table, key in (("simulators", "backends", "simulator"),
                             ("renderers", "backends", "renderer"),
                             ("objectives", "objective", "name")):
        for plugin, cls in registered(kind, qualified=True).items():
            options = getattr(cls, "Options", None)
            if options is None:
                continue
            for option, decl in schema_of(options).items():
                for value in _wrong_values(decl)[:3]:
                    yield kind, table, key, plugin, option, value


def test_every_plugin_option_in_a_scene_file_refuses_a_wrong_typed_value():
    problems = []
    cases = list(_plugin_option_cases())
    assert len(cases) > 30
    for _kind, table, key, plugin, option, value in cases:
        data = _document()
        options_key = "options" if table == "objective" else f"{key}_options"
        data[table] = {key: plugin, options_key: {option: value}}
        try:
            cg.parse_scene(data)
        except cg.CablegradError as exc:
            if option not in str(exc):
                problems.append(f"{plugin}.{option} = {value!r}: {exc}")
        except Exception as exc:  # noqa: BLE001
            problems.append(f"{plugin}.{option} = {value!r}: {type(exc).__name__}: {exc}")
        else:
            problems.append(f"{plugin}.{option} = {value!r}: accepted")
    assert problems == []


def _generators():
    from cablegrad.plugin.registry import registered

    return sorted(registered("generators", qualified=True))


@pytest.mark.parametrize("generator", _generators())
def test_every_generator_parameter_refuses_a_string_by_name(generator):
    import inspect

    from cablegrad.plugin.registry import registered

    gen = registered("generators", qualified=True)[generator]
    problems = []
    for name, param in inspect.signature(gen).parameters.items():
        for value in ("abc", [1, "a"], {"x": 1}):
            if param.default is inspect.Parameter.empty or isinstance(param.default, str) \
                    and isinstance(value, str):
                continue
            data = _document()
            data["robot"] = {"generator": generator, "params": {name: value}}
            try:
                cg.parse_scene(data)
            except cg.CablegradError as exc:
                if name not in str(exc) and "do not fit" not in str(exc):
                    problems.append(f"{name} = {value!r}: {exc}")
            except Exception as exc:  # noqa: BLE001
                problems.append(f"{name} = {value!r}: {type(exc).__name__}: {exc}")
    assert problems == []


def _cli_number_options():
    """``(command path, option string, required arguments)`` of every command-line option
    whose value is a number (an argparse ``type`` other than a path or a string)."""
    found = []
    required = {"run": ["gradcheck"], "gradcheck": ["gradcheck"], "simulate": ["gradcheck"],
                "export": ["somewhere"], "simcheck": ["gradcheck"], "sweep": ["x.toml"]}

    def walk(parser, path):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, path + [name])
            elif action.option_strings and action.type not in (None, str, Path) and \
                    action.nargs != 0:
                found.append((tuple(path), action.option_strings[-1],
                              required.get(path[-1], [])))

    walk(build_parser(), [])
    return found


def test_the_command_line_has_the_number_options_this_test_covers():
    names = {(p[-1], o) for p, o, _ in _cli_number_options()}
    assert {("run", "--lr"), ("run", "--iterations"), ("run", "--upper"), ("run", "--seed"),
            ("run", "--starts"), ("gradcheck", "--eps"), ("export", "--rate"),
            ("simulate", "--frames"), ("simulate", "--resolution"),
            ("sweep", "--max-concurrent"), ("sweep", "--cpus")} <= names


@pytest.mark.parametrize("path, option, required", _cli_number_options(),
                         ids=lambda v: v if isinstance(v, str) else None)
def test_every_number_option_refuses_wrong_values_as_a_usage_error(path, option, required,
                                                                   capsys):
    for value in ("abc", "", "nan", "inf", "-inf", "1e400", "[1]", "true", "0x", "1,,2"):
        with pytest.raises(SystemExit) as exc:
            main([*path, *required, f"{option}={value}"])
        err = capsys.readouterr().err
        assert exc.value.code == 2, (option, value, err)
        assert "Traceback" not in err
        last = err.strip().splitlines()[-1]
        assert f"error: argument {option}:" in last and "must be" in last, err


@pytest.mark.parametrize("args, fragment", [
    (["gradcheck", "gradcheck", "--p", "abc"], "--p 'abc': 'abc' is not a number"),
    (["gradcheck", "gradcheck", "--p", "0.1,"], "--p '0.1,': '' is not a number"),
    (["gradcheck", "gradcheck", "--p", "0.1;0.2,0.3"], "every keyframe needs the same number"),
    (["simulate", "gradcheck", "--p", "x,1"], "--p 'x,1': 'x' is not a number"),
])
def test_pull_ratio_text_options_refuse_what_is_not_numbers(args, fragment, capsys):
    assert main(args) == 3
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("args, fragment", [
    (["gradcheck", "gradcheck", "--renderers", ""], "--renderers '' names no plugin"),
    (["gradcheck", "gradcheck", "--simulators", ","], "--simulators ',' names no plugin"),
    (["gradcheck", "gradcheck", "--renderers", " , "], "--renderers ' , ' names no plugin"),
    (["simcheck", "gradcheck", "--simulators", ""], "--simulators '' names no simulator"),
])
def test_an_empty_plugin_list_is_a_usage_error(args, fragment, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("content", [bytes(range(256)), b"\xff\xfe\x00\x01",
                                     b"name = \"caf\xe9\"\n", b"\x00\x00\x00",
                                     "name = \"x\"\n".encode("utf-16")])
@pytest.mark.parametrize("command", [["scene", "check"], ["run"], ["simulate"], ["gradcheck"]])
def test_a_scene_file_that_is_binary_or_not_utf8_is_one_line(tmp_path, content, command,
                                                             capsys):
    path = tmp_path / "scene.toml"
    path.write_bytes(content)
    extra = ["--p", "0.1"] if command == ["simulate"] else []
    rc = main([*command, str(path), *extra])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "is not UTF-8 text" in err or "is not valid TOML" in err
    assert err.count(str(path)) == 1, f"the file is named more than once: {err}"
    assert "error: scene: scene file" not in err, err


@pytest.mark.parametrize("make, fragment", [
    (lambda p: p.mkdir(), "is a folder, not a file"),
    (lambda p: None, "does not exist"),
])
@pytest.mark.parametrize("where", ["robot", "object"])
def test_a_mesh_path_says_what_it_is(tmp_path, make, fragment, where):
    target = tmp_path / "mesh.msh"
    make(target)
    data = _document()
    if where == "robot":
        data["robot"] = {"mesh": str(target)}
    else:
        data["objects"][0] = {"name": "m", "shape": "mesh", "path": str(target)}
    with pytest.raises(cg.SceneError, match=fragment):
        cg.parse_scene(data)


def test_a_device_file_as_a_mesh_path_says_it_is_a_device():
    data = _document()
    data["robot"] = {"mesh": "/dev/null"}
    with pytest.raises(cg.SceneError, match="/dev/null is a device, not a file"):
        cg.parse_scene(data)


def test_a_folder_given_as_the_scene_file_says_so(tmp_path, capsys):
    assert main(["scene", "check", str(tmp_path)]) == 3
    assert "is a folder, not a file" in capsys.readouterr().err


# ---------------------------------- issue 28, items 4-5: run and scene check agree, no silence


def test_a_run_of_a_scene_with_a_falling_body_warns_as_scene_check_does(tmp_path, capsys):
    _two_bodies(tmp_path)
    (tmp_path / "s.toml").write_text(MESH_SCENE)
    rc = main(["run", str(tmp_path / "s.toml"), "--iterations", "1", "--no-progress",
               "--no-artifacts", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert [line for line in err.splitlines() if "falls freely" in line][0].startswith(
        "cablegrad: warning: a body of")


@pytest.mark.parametrize("extra, fragment", [
    ('[backends]\ndevice = "foo"', "not on 'foo'"),
    ('[backends]\ndevice = "cuda:x"', "device 'cuda:x': the part after ':' must be a device"),
    ('[backends]\ndevice = "tpu:0"', "not on 'tpu:0'"),
    ("[optimizer]\nstarts = 3", "starts = 3 draws starting points inside [0, upper], but upper "
                                "is not set"),
    ("[optimizer]\nstarts = 2\nkeyframes = 3", "but upper is not set"),
])
def test_check_refuses_what_run_refuses(tmp_path, extra, fragment, capsys):
    text = cg.load_scene("gradcheck").source_text + "\n" + extra + "\n"
    (tmp_path / "s.toml").write_text(text)
    assert main(["scene", "check", str(tmp_path / "s.toml")]) == 3
    err = capsys.readouterr().err
    assert fragment in err, err
    rc = main(["run", str(tmp_path / "s.toml"), "--iterations", "1", "--no-progress",
               "--no-artifacts", "--out", str(tmp_path / "run")])
    assert rc == 3 and fragment in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("value", ["3", '"fast"', "[1, 2]", "true"])
def test_a_variant_that_is_not_a_table_is_one_error_in_check_and_run(tmp_path, value, capsys):
    (tmp_path / "s.toml").write_text(cg.load_scene("gradcheck").source_text +
                                     f"\n[variants]\nquick = {value}\n")
    assert main(["scene", "check", str(tmp_path / "s.toml")]) == 3
    err = capsys.readouterr().err
    assert "[variants.quick] must be a table of overrides" in err and "Traceback" not in err
    assert main(["run", str(tmp_path / "s.toml"), "--quick", "--out",
                 str(tmp_path / "run")]) == 3
    assert "[variants.quick] must be a table" in capsys.readouterr().err


def _with_vias(count, mapping=None, first=-0.012, last=-0.076):
    data = _document()
    ys = np.linspace(first, last, count)
    data["cables"][0]["via_points"] = [[0.006, float(y), 0.0002] for y in ys]
    if mapping:
        data["simulation"]["cable_mapping"] = mapping
    return data


@pytest.mark.parametrize("count", [1500, 5000, 12000])
def test_thousands_of_via_points_in_few_elements_are_refused_at_once(count):
    # Today's code formed and eigen-decomposed a count x count Gram matrix, then searched every
    # pair of via points: minutes at 5,000.
    with pytest.raises(cg.SceneError, match=f"its {count} via points lie in elements of only "
                                            r"\d+ nodes, so their rows of W are dependent"):
        cg.parse_scene(_with_vias(count))


def test_thousands_of_via_points_with_the_transpose_mapping_are_checked_without_hanging():
    from cablegrad.cli.check import check_scene

    scene = cg.parse_scene(_with_vias(5000, "transpose"))
    errors, _ = check_scene(scene)
    assert errors == []


def test_the_pinv_mapping_refuses_a_cable_above_its_size_bound(monkeypatch):
    import cablegrad.scene.cables as cables

    monkeypatch.setattr(cables, "MAX_PINV_VIA_POINTS", 4)
    with pytest.raises(cg.SceneError, match="cable 'right' has 5 via points: the pinv mapping "
                                            "inverts a 5 x 5 matrix per cable, refused above 4"):
        cg.parse_scene(_document())


@pytest.mark.parametrize("i, j", [(0, 4), (1, 3), (2, 3)])
def test_coincident_via_points_are_named_by_the_sorting_search(i, j):
    data = _document()
    data["cables"][0]["via_points"][j] = list(data["cables"][0]["via_points"][i])
    with pytest.raises(cg.SceneError, match=f"via points {i} and {j} coincide"):
        cg.parse_scene(data)


@pytest.mark.parametrize("simulation, fragment", [
    ({"dt": 0.04, "duration": 0.05, "frames": 2},
     "frames = 2 is more than the 1 time step(s) of the rollout"),
    ({"dt": 1e-3, "duration": 0.01, "frames": 11}, "frames = 11 is more than the 10 time step"),
    ({"dt": 0.03, "duration": 0.05}, "duration = 0.05 s is not a whole number of time steps of "
                                     "dt = 0.03 s"),
    ({"dt": 0.3, "duration": 0.2}, "duration = 0.2 s is not a whole number of time steps"),
])
def test_frame_time_problems_name_the_keys_the_file_set(simulation, fragment):
    data = _document()
    data["simulation"] = simulation
    with pytest.raises(cg.SceneError) as exc:
        cg.parse_scene(data)
    assert fragment in str(exc.value) and "frame times" not in str(exc.value)


@pytest.mark.parametrize("material", [{"youngs_modulus": 1e300}, {"density": 1e-300},
                                      {"damping": 1e300}])
def test_an_absurd_material_says_what_to_change_not_use_dt_0(material, capsys, tmp_path):
    text = cg.load_scene("gradcheck").source_text + "\n[material]\n" + "".join(
        f"{k} = {v:g}\n" for k, v in material.items())
    (tmp_path / "s.toml").write_text(text)
    assert main(["scene", "check", str(tmp_path / "s.toml")]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and "use dt <= 0 s" not in err
    assert "check [material] youngs_modulus and density" in err


def test_a_tiny_stiffness_keeps_an_accurate_estimate():
    from cablegrad.scene.stability import explicit_dt_limit

    # dt^2 lk + 2 dt lc = 4 at the estimate, also where lk << lc^2 (no cancellation).
    for lk, lc in ((1e8, 0.0), (1e8, 1e3), (1e-290, 1e6), (1e6, 1e-3)):
        dt = explicit_dt_limit(lk, lc)
        assert dt * dt * lk + 2 * dt * lc == pytest.approx(4.0, rel=1e-12)


@pytest.mark.parametrize("verbose", [False, True])
def test_warp_initialised_by_cablegrad_is_silent_unless_verbose(verbose):
    code = (f"import cablegrad.frameworks._warp as w; w.VERBOSE = {verbose!r}; "
            f"wp = w.quiet_warp(); wp.zeros(3); print('done')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    both = proc.stdout + proc.stderr
    if verbose:
        assert "Warp 1." in both and "initialized:" in both
    else:
        assert both == "done\n"


@pytest.mark.parametrize("where", [0, -1])
def test_verbose_is_taken_before_or_after_the_command(monkeypatch, where):
    import cablegrad.frameworks._warp as w

    monkeypatch.setattr(w, "VERBOSE", False)
    args = ["plugins", "--json"]
    args.insert(len(args) if where == -1 else 0, "--verbose")
    assert main(args) == 0
    assert w.VERBOSE is True
    assert main(["plugins", "--json"]) == 0 and w.VERBOSE is False


@pytest.mark.slow
def test_warp_prints_its_banner_and_driver_warning_only_with_verbose(tmp_path):
    args = ["gradcheck", "gradcheck", "--simulators", "warp", "--renderers", "torch"]
    quiet = cli(*args)
    assert quiet.returncode == 0, quiet.stderr
    both = quiet.stdout + quiet.stderr
    assert "Warp 1." not in both and "initialized:" not in both
    assert "CUDA warning" not in both and "Module " not in both
    assert quiet.stdout.startswith("dl/dp on gradcheck")
    loud = cli(*args, "--verbose")
    assert loud.returncode == 0 and "Warp 1." in loud.stdout + loud.stderr


# ------------------------------------ issue 28, item 8: per-axis scale, axis-angle rotations


def test_a_per_axis_robot_scale_scales_the_mesh_and_its_mesh_frame_via_points(tmp_path):
    _mesh_file(tmp_path)
    text = FRAME_SCENE.format(cable='frame = "mesh"\nvia_points = [[5.0, 5.0, 5.001], '
                                    '[5.0, 35.0, 5.001]]')
    (tmp_path / "m.toml").write_text(text.replace("scale = 0.001", "scale = [0.001, 0.002, "
                                                                   "0.0005]"))
    scene = cg.load_scene(tmp_path / "m.toml")
    R = cg.scene.mesh.rotation_matrix([0, 0, 90])
    s = np.array([0.001, 0.002, 0.0005])
    mm = cg.scene.generators.box_tet_mesh([0, 0, 0], [10.0, 40.0, 10.0], (1, 4, 1))
    assert np.allclose(scene.robot.nodes, (mm.nodes * s) @ R.T + [0.1, 0, 0])
    expected = (np.array([[5.0, 5.0, 5.001], [5.0, 35.0, 5.001]]) * s) @ R.T + [0.1, 0, 0]
    assert np.allclose(scene.cables[0].via_points, expected)
    assert scene.robot.rest_volumes.min() > 0   # a positive scale keeps every element upright


@pytest.mark.parametrize("scale", ["[1.0, 1.0, 1.0]", "[1, 1, 1]", "1.0"])
def test_a_uniform_per_axis_scale_equals_the_number(tmp_path, scale):
    data = _document()
    data["robot"]["scale"] = tomllib.loads(f"s = {scale}")["s"]
    assert np.array_equal(cg.parse_scene(data).robot.nodes,
                          cg.parse_scene(_document()).robot.nodes)


def test_a_generator_robot_takes_a_per_axis_scale_with_its_cables():
    def generated(scale):
        data = {k: v for k, v in _document().items() if k not in ("cables", "fixed")}
        data["robot"]["scale"] = scale   # the generator's own cables and fixed region
        return cg.parse_scene(data)

    plain, stretched = generated(1.0), generated([1.0, 2.0, 1.0])
    assert np.allclose(stretched.robot.nodes, plain.robot.nodes * [1, 2, 1])
    for a, b in zip(stretched.cables, plain.cables, strict=True):
        assert np.allclose(a.via_points, b.via_points * [1, 2, 1])
    assert np.array_equal(stretched.fixed_mask, plain.fixed_mask)


@pytest.mark.parametrize("rotation, euler", [
    ({"axis": [0, 0, 1], "angle": 90}, [0, 0, 90]),
    ({"axis": [0, 0, 5], "angle": 90}, [0, 0, 90]),     # the axis is normalised
    ({"axis": [1, 0, 0], "angle": -30}, [-30, 0, 0]),
    ({"axis": [0, 1, 0], "angle": 0}, [0, 0, 0]),
    ({"axis": [1, 1, 1], "angle": 120}, [0, 0, 0]),     # x -> y -> z -> x
])
def test_an_axis_angle_rotation_is_the_rotation_it_names(rotation, euler):
    from scipy.spatial.transform import Rotation

    from cablegrad.scene.mesh import rotation_matrix

    axis = np.asarray(rotation["axis"], float)
    expected = Rotation.from_rotvec(rotation["angle"] * axis / np.linalg.norm(axis),
                                    degrees=True).as_matrix()
    assert np.allclose(rotation_matrix(rotation), expected, atol=1e-12)
    if rotation["axis"] != [1, 1, 1]:
        assert np.allclose(rotation_matrix(rotation), rotation_matrix(euler), atol=1e-12)
    else:
        assert np.allclose(rotation_matrix(rotation) @ [1, 0, 0], [0, 1, 0])


@pytest.mark.parametrize("where", ["robot", "object"])
def test_axis_angle_and_euler_rotations_give_the_same_scene(where):
    a, b = _document(), _document()
    if where == "robot":
        a["robot"]["rotation"] = {"axis": [0, 1, 0], "angle": 90}
        b["robot"]["rotation"] = [0, 90, 0]
        for d in (a, b):
            d.pop("cables")
            d.pop("fixed")
        sa, sb = cg.parse_scene(a), cg.parse_scene(b)
        assert np.allclose(sa.robot.nodes, sb.robot.nodes)
        assert np.allclose(sa.cables[0].via_points, sb.cables[0].via_points)
    else:
        a["objects"][0].update(shape="box", extents=[0.01, 0.02, 0.03],
                               rotation={"axis": [0, 0, 1], "angle": 45})
        b["objects"][0].update(shape="box", extents=[0.01, 0.02, 0.03], rotation=[0, 0, 45])
        ra, rb = (cg.parse_scene(d).objects[0].shape.rotation for d in (a, b))
        assert np.allclose(ra, rb)


def test_a_mesh_object_takes_a_per_axis_scale_and_an_axis_angle_rotation(tmp_path):
    import trimesh

    trimesh.creation.box(extents=[10.0, 10.0, 10.0]).export(tmp_path / "cube_mm.stl")
    data = _document()
    data["objects"][0] = {"name": "cube", "shape": "mesh", "path": str(tmp_path / "cube_mm.stl"),
                          "scale": [0.001, 0.002, 0.003], "center": [0.1, 0.0, 0.0],
                          "rotation": {"axis": [0, 0, 1], "angle": 90}}
    m = cg.parse_scene(data).objects[0].mesh()
    # x_world = R (s * x) + c: the file's x (10 mm -> 10 mm) runs along world y, its y
    # (10 mm -> 20 mm) along world -x, its z (-> 30 mm) along world z.
    assert np.allclose(m.extents, [0.02, 0.01, 0.03])
    assert np.allclose(m.bounds.mean(0), [0.1, 0.0, 0.0])
    assert m.is_watertight and m.volume > 0


@pytest.mark.parametrize("value, fragment", [
    ({"axis": [0, 0, 0], "angle": 30}, "rotation must be three Euler angles"),
    ({"axis": [0, 0, 1]}, "rotation must be three Euler angles"),
    ({"axis": [0, 0, 1], "angle": 30, "order": "xyz"}, "rotation must be three Euler angles"),
    ({"axis": [0, 1], "angle": 30}, "rotation must be three Euler angles"),
])
@pytest.mark.parametrize("where", ["robot", "objects"])
def test_a_malformed_axis_angle_rotation_is_refused_naming_both_forms(value, fragment, where):
    data = _document()
    (data["robot"] if where == "robot" else data["objects"][0])["rotation"] = value
    with pytest.raises(cg.SceneError, match=fragment) as exc:
        cg.parse_scene(data)
    assert "{ axis = [x, y, z], angle = degrees }" in str(exc.value)


# ---------------------------- issue 28, item 8: the closest approach over the whole rollout


def _passing_robot(role="target"):
    """The gradcheck beam (x in [-10, 10] mm) and a ball 15 mm beyond its +x side; a
    trajectory that swings the beam 13 mm towards the ball and back, closest at t = 0.3 s."""
    data = _document()
    data["objects"][0].update(center=[0.03, -0.06, 0.0], radius=0.005, role=role)
    scene = cg.parse_scene(data)
    times = np.linspace(0.0, 1.0, 101)
    shift = 0.013 * np.exp(-(((times - 0.3) / 0.05) ** 2))
    X = scene.robot.nodes[None] + shift[:, None, None] * np.array([1.0, 0.0, 0.0])
    return scene, times, X


@pytest.mark.parametrize("role", ["target", "obstacle"])
def test_the_closest_approach_is_found_where_it_happens_not_at_the_last_frame(role):
    from cablegrad.run.metrics import closest_approach, task_metrics

    scene, times, X = _passing_robot(role)
    d, t = closest_approach(scene, times, X, scene.objects[0])
    assert d == pytest.approx(0.002, abs=1e-6) and t == pytest.approx(0.3)
    metrics = task_metrics(scene, X[-1], X, {}, {}, (times, X))["ball"]
    assert metrics["closest_approach"] == pytest.approx(0.002, abs=1e-6)
    assert metrics["closest_approach_time"] == pytest.approx(0.3)
    if role == "target":
        assert metrics["target_distance"] == pytest.approx(0.015, abs=1e-6)
    assert "closest_approach" not in task_metrics(scene, X[-1], X, {}, {})["ball"]


def test_a_closest_approach_that_touches_is_zero_at_the_first_touch():
    from cablegrad.run.metrics import closest_approach

    scene, times, X = _passing_robot()
    X = scene.robot.nodes[None] + (2 * (X - scene.robot.nodes[None]))   # 26 mm: it overlaps
    d, t = closest_approach(scene, times, X, scene.objects[0])
    assert d == 0.0 and 0.2 < t < 0.3
