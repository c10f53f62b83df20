"""Scene files: the shipped example, mesh files, objects, and every kind of bad input."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest

import cablegrad as cg
from cablegrad.scene.file import SCHEMA
from cablegrad.scene.generators import box_tet_mesh

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scene-format.md"

BASE = """
[robot]
generator = "beam"
params = { size = [0.02, 0.1, 0.02], cells = [2, 10, 2] }
[fixed]
box_min = [-0.02, -0.005, -0.02]
box_max = [0.02, 0.001, 0.02]
[simulation]
duration = 0.01
[[objects]]
name = "ball"
shape = "sphere"
center = [0.03, -0.08, 0.0]
radius = 0.01
"""


def write(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_shipped_example_loads():
    assert "example" in cg.shipped_scenes()
    scene = cg.load_scene("example")
    assert scene.name == "example" and scene.num_cables == 1
    assert scene.targets()[0].name == "ball"
    assert scene.simulation.num_steps == 5000
    assert scene.source_text.startswith("# The example scene")
    cams = scene.objects[0].cameras()
    assert cams.num_views == 6 and cams.resolution == 32


def test_minimal_file_with_defaults(tmp_path):
    scene = cg.load_scene(write(tmp_path, BASE))
    assert scene.name == "scene"
    assert scene.material.youngs_modulus == 149e3
    assert scene.simulation.frame_times.tolist() == [0.01]
    assert scene.simulation.dt == 5e-5


def test_frames_are_evenly_spaced_whole_steps(tmp_path):
    scene = cg.load_scene(write(tmp_path, BASE.replace("duration = 0.01",
                                                       "duration = 0.01\nframes = 4")))
    assert np.allclose(scene.simulation.frame_times, [0.0025, 0.005, 0.0075, 0.01])
    assert scene.simulation.frame_steps.tolist() == [50, 100, 150, 200]


def test_robot_from_a_mesh_file_with_scale_and_transform(tmp_path):
    mesh = box_tet_mesh([-10, -100, -10], [10, 0, 10], (2, 10, 2))  # millimetres
    meshio.write(tmp_path / "beam.vtu", meshio.Mesh(mesh.nodes, [("tetra", mesh.tets)]))
    text = BASE.replace('generator = "beam"\nparams = { size = [0.02, 0.1, 0.02], cells = [2, 10, '
                        '2] }', 'mesh = "beam.vtu"\nscale = 0.001\ntranslation = [0.0, 0.0, 0.0]')
    text += '[[cables]]\nvia_points = [[0.005, -0.01, 0.0011], [0.005, -0.09, 0.0011]]\n'
    scene = cg.load_scene(write(tmp_path, text))
    assert scene.robot.num_nodes == mesh.num_nodes
    assert np.allclose(scene.robot.nodes, mesh.nodes * 1e-3)
    assert any("scaled by 0.001" in n for n in scene.robot.notes)


def test_rotation_applies_to_generated_cables_and_fixed_nodes(tmp_path):
    text = BASE.replace('[robot]', '[robot]\nrotation = [0.0, 90.0, 0.0]').replace(
        '[fixed]\nbox_min = [-0.02, -0.005, -0.02]\nbox_max = [0.02, 0.001, 0.02]\n', '')
    scene = cg.load_scene(write(tmp_path, text))
    via = scene.cables[0].via_points
    # The beam's cable at +x ends up at -z after +90 degrees about y.
    assert np.all(via[:, 2] < 0) and np.allclose(via[:, 0], 0, atol=1e-5)
    assert np.all(scene.robot.nodes[scene.fixed_mask, 1] >= -0.0051)


def test_every_shape_kind(tmp_path):
    text = BASE + """
[[objects]]
name = "can"
shape = "cylinder"
role = "obstacle"
axis = [1.0, 0.0, 0.0]
radius = 0.01
length = 0.04
center = [0.0, -0.2, 0.0]
[[objects]]
name = "crate"
shape = "box"
extents = [0.01, 0.02, 0.03]
center = [0.0, -0.3, 0.0]
[[objects]]
name = "pill"
shape = "capsule"
radius = 0.01
length = 0.02
center = [0.0, -0.4, 0.0]
[[objects]]
name = "rugby"
shape = "ellipsoid"
radii = [0.02, 0.01, 0.015]
center = [0.0, -0.5, 0.0]
[objects.camera]
resolution = 20
"""
    scene = cg.load_scene(write(tmp_path, text))
    assert [o.shape.kind for o in scene.objects] == ["sphere", "cylinder", "box", "capsule",
                                                     "ellipsoid"]
    for obj in scene.objects:
        m = obj.mesh()
        assert m.is_watertight
        # The analytic SDF is ~0 on the shape's surface mesh and negative at its centre.
        assert np.abs(obj.sdf(m.vertices)).max() < 1e-3
        assert obj.sdf(obj.centroid[None])[0] < 0
        assert obj.cameras().num_views == 6
    assert scene.objects[-1].cameras().resolution == 20
    assert scene.obstacles()[0].name == "can"


def test_object_from_a_mesh_file_and_the_watertight_warning(tmp_path):
    import trimesh

    ball = trimesh.creation.icosphere(radius=0.01)
    ball.export(tmp_path / "ball.stl")
    open_ball = trimesh.Trimesh(ball.vertices, ball.faces[:-3])
    open_ball.export(tmp_path / "open.stl")
    text = BASE.replace('shape = "sphere"', 'shape = "mesh"\npath = "ball.stl"').replace(
        "radius = 0.01", "")
    scene = cg.load_scene(write(tmp_path, text))
    assert scene.objects[0].sdf(np.array([[0.03, -0.08, 0.0]]))[0] == pytest.approx(-0.01,
                                                                                      rel=0.02)
    with pytest.warns(cg.SceneWarning, match="not watertight"):
        cg.load_scene(write(tmp_path, text.replace("ball.stl", "open.stl")))


BAD = [
    ('[robot]\ncolour = "red"', r"\[robot\]: unknown setting 'colour'; accepted: mesh, "
                               r"generator, params, .* \(see docs/scene-format.md\)"),
    ('[material]\nyoungs_modulus = -5.0', r"\[material\]: youngs_modulus must be a number > 0, "
                                          r"got -5.0 \(Young's modulus"),
    ('[material]\npoisson_ratio = "0.3"', r"poisson_ratio must be a number >= 0"),
    ('[simulation]\ndt = 0', r"\[simulation\]: dt must be a number > 0"),
    ('[simulation]\nframes = 2.5', r"frames must be an integer > 0"),
    ('[simulation]\ncable_mapping = "nearest"', r"cable_mapping must be one of pinv, transpose"),
    ('[objective]\nalpha = 1.5', r"alpha must be a number in \[0, 1\]"),
    ('[optimizer]\nmethod = "sgd"',
     r"\[optimizer\]: method must be one of gd, adam, lbfgs, got 'sgd'"),
    ('[optimizer]\nresult = "first"', r"result must be one of last, best, got 'first'"),
    ('[optimizer]\niterations = 0', r"iterations must be an integer > 0"),
    ('[render]\nresolution = 0', "resolution must be an integer > 0"),
    ('[backends]\nsimulator_options = 3', r"\[backends\]: simulator_options must be a table"),
    ('wobble = 3', r"\(top level\): unknown setting 'wobble'"),
    ('cables = 3', r"cables must be an array of tables"),
]


@pytest.mark.parametrize("change, match", BAD)
def test_bad_keys_and_values_are_named(tmp_path, change, match):
    text = BASE
    section = re.match(r"\[(\w+)\]", change)
    if section and f"[{section.group(1)}]" in text:
        # Merge into the existing table so TOML stays valid.
        text = text.replace(f"[{section.group(1)}]", change)
    else:
        text = change + "\n" + text if not section else text + "\n" + change
    with pytest.raises(cg.SceneError, match=match):
        cg.load_scene(write(tmp_path, text))


def test_unknown_key_in_an_object_subtable(tmp_path):
    text = BASE + "[objects.contact]\nenabled = true\nstifness = 10.0\n"
    with pytest.raises(cg.SceneError,
                       match=r"\[objects.contact\]: unknown setting 'stifness'; accepted: enabled"):
        cg.load_scene(write(tmp_path, text))


def test_missing_mesh_file(tmp_path):
    text = BASE.replace('generator = "beam"', 'mesh = "nowhere.msh"').replace(
        "params = { size = [0.02, 0.1, 0.02], cells = [2, 10, 2] }", "")
    with pytest.raises(cg.SceneError, match=r"mesh file .*nowhere.msh does not exist"):
        cg.load_scene(write(tmp_path, text))


def test_unparsable_mesh_file(tmp_path):
    (tmp_path / "junk.vtu").write_text("this is not a mesh")
    text = BASE.replace('generator = "beam"', 'mesh = "junk.vtu"').replace(
        "params = { size = [0.02, 0.1, 0.02], cells = [2, 10, 2] }", "")
    with pytest.raises(cg.SceneError, match=r"junk.vtu could not be read by meshio"):
        cg.load_scene(write(tmp_path, text))


def test_mesh_file_without_tetrahedra(tmp_path):
    meshio.write(tmp_path / "tri.vtu", meshio.Mesh(np.eye(3), [("triangle", [[0, 1, 2]])]))
    text = BASE.replace('generator = "beam"', 'mesh = "tri.vtu"').replace(
        "params = { size = [0.02, 0.1, 0.02], cells = [2, 10, 2] }", "")
    with pytest.raises(cg.SceneError, match="holds no tetrahedra"):
        cg.load_scene(write(tmp_path, text))


def test_cable_errors_from_a_file(tmp_path):
    one = BASE + '[[cables]]\nname = "short"\nvia_points = [[0.005, -0.02, 0.001]]\n'
    with pytest.raises(cg.SceneError, match="cable 'short' has 1 via point"):
        cg.load_scene(write(tmp_path, one))
    outside = BASE + '[[cables]]\nname = "far"\nvia_points = [[0.005, -0.02, 0.001], ' \
                     '[0.05, -0.02, 0.001]]\n'
    with pytest.raises(cg.SceneError, match=r"cable 'far': via point 1 .* outside"):
        cg.load_scene(write(tmp_path, outside))


def test_not_a_scene_and_not_toml(tmp_path):
    with pytest.raises(cg.SceneError, match="neither a file nor a shipped scene.*example"):
        cg.load_scene("no-such-scene")
    with pytest.raises(cg.SceneError, match="not valid TOML"):
        cg.load_scene(write(tmp_path, "[robot\n"))


def test_camera_centre_outside_the_object(tmp_path):
    text = BASE + "[objects.camera]\ncenter = [1.0, 1.0, 1.0]\n"
    scene = cg.load_scene(write(tmp_path, text))
    with pytest.raises(cg.SceneError, match="camera centre .* is not inside"):
        scene.objects[0].cameras()


def test_object_shape_and_role_are_closed_sets(tmp_path):
    with pytest.raises(cg.SceneError, match=r"\[\[objects\]\]: shape must be one of sphere, "):
        cg.load_scene(write(tmp_path, BASE.replace('"sphere"', '"cube"')))
    with pytest.raises(cg.SceneError, match=r"role must be one of target, obstacle, got 'goal'"):
        cg.load_scene(write(tmp_path, BASE.replace('shape = "sphere"',
                                                   'shape = "sphere"\nrole = "goal"')))


def test_every_schema_section_has_its_generated_table():
    # The tables themselves are generated from SCHEMA (tests/test_settings.py checks they are up
    # to date); each section also needs its heading and prose.
    doc = DOCS.read_text()
    for section in SCHEMA:
        if section:
            assert f"## [{section}]" in doc or f"## [[{section}]]" in doc, section
        block = f"keys-{section or 'top'}"
        assert f"<!-- generated: {block}-begin -->" in doc, block


def test_optimizer_section_is_the_optimizer_settings_declaration():
    from cablegrad.scene.model import OptimizerSettings
    from cablegrad.settings import schema_of

    assert SCHEMA["optimizer"] == schema_of(OptimizerSettings)
    assert SCHEMA["optimizer"]["method"].choices == ("gd", "adam", "lbfgs")
    assert SCHEMA["optimizer"]["result"].choices == ("last", "best")


def test_plugin_options_are_kept_and_checked(tmp_path):
    good = BASE + '[backends]\nsimulator = "torch"\nsimulator_options = { dtype = "float64" }\n' \
                  'renderer = "jax"\nrenderer_options = { max_pairs = 4096 }\n'
    backends = cg.load_scene(write(tmp_path, good)).backends
    assert backends.simulator_options == {"dtype": "float64"}
    assert backends.renderer_options == {"max_pairs": 4096}
    with pytest.raises(cg.SceneError, match=r"simulator_options of simulator 'torch': unknown "
                                            r"setting 'checkpoint_steps' \('checkpoint_steps' "
                                            r"is now called 'checkpoint_every'\); accepted: "):
        cg.load_scene(write(tmp_path, good.replace('dtype = "float64"', "checkpoint_steps = 10")))
    with pytest.raises(cg.SceneError, match=r"renderer_options of renderer 'jax': max_pairs "
                                            r"must be an integer > 0"):
        cg.load_scene(write(tmp_path, good.replace("4096", "-1")))
    objective = BASE + '[objective]\nname = "avoid"\noptions = { margin = 0.01, wobble = 1 }\n'
    with pytest.raises(cg.SceneError, match=r"\[objective\] options of objective 'avoid': "
                                            r"unknown setting 'wobble'; accepted: margin"):
        cg.load_scene(write(tmp_path, objective))
    # "auto" names no plugin yet: its options are checked when the pipeline builds it.
    auto = BASE + '[backends]\nsimulator_options = { anything = 1 }\n'
    assert cg.load_scene(write(tmp_path, auto)).backends.simulator_options == {"anything": 1}


def test_example_has_no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cg.load_scene("example")


def test_variants_merge_over_the_file(tmp_path):
    text = BASE + """
[render]
resolution = 48
[variants.quick.simulation]
duration = 0.005
[variants.quick.robot.params]
cells = [1, 5, 1]
"""
    path = write(tmp_path, text)
    full = cg.load_scene(path)
    quick = cg.load_scene(path, variant="quick")
    assert full.simulation.duration == 0.01 and quick.simulation.duration == 0.005
    assert quick.robot.num_tets == 6 * 5 < full.robot.num_tets
    assert quick.render.resolution == 48          # untouched keys survive the merge
    assert quick.name == "scene" and quick.variant == "quick"
    with pytest.raises(cg.SceneError, match="no variant 'fast'; its variants: quick"):
        cg.load_scene(path, variant="fast")


def test_a_variants_objective_options_replace_the_files(tmp_path):
    # Tables merge key by key, but an objective's options go together: the variant's replace
    # the file's whole (here the paper's terms, no options, over the file's margin).
    text = BASE + """
[objective]
name = "combined"
alpha = 0.02
options = { margin = 0.01, push_out = true }
[variants.paper.objective]
alpha = 0.7
options = {}
[variants.push.objective]
options = { push_out = true }
"""
    path = write(tmp_path, text)
    assert cg.load_scene(path).objective.options == {"margin": 0.01, "push_out": True}
    paper = cg.load_scene(path, variant="paper").objective
    assert (paper.name, paper.alpha, paper.options) == ("combined", 0.7, {})
    assert cg.load_scene(path, variant="push").objective.options == {"push_out": True}
