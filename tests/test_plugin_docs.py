"""docs/plugins.md is a plugin author's whole reference (issue 30): every `cablegrad.*` name it
gives exists, and what it says of cameras is what the code does."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import numpy as np

import cablegrad as cg
from cablegrad.scene.cameras import CUBE_FACES

DOC = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()


def _resolve(dotted: str):
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def test_every_cablegrad_name_in_the_doc_exists():
    names = set(re.findall(r"`(cablegrad(?:\.[A-Za-z_]\w*)+)", DOC))
    assert len(names) > 40, sorted(names)
    missing = []
    for name in sorted(names):
        try:
            _resolve(name)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{name}: {exc}")
    assert not missing, missing


def test_the_helpers_table_names_every_public_frameworks_function():
    import cablegrad.frameworks as fw

    functions = [n for n in fw.__all__ if callable(getattr(fw, n)) and n[0].islower()
                 and n not in ("adapter", "adapter_of")]
    for name in functions:
        assert f"`cablegrad.frameworks.{name}(" in DOC, name


def test_the_cube_rig_table_is_the_code():
    rows = re.findall(r"^\| `([+-][xyz])` \| `\(([^)]*)\)` \| `\(([^)]*)\)` \| `\(([^)]*)\)` \|$",
                      DOC, re.M)
    assert [r[0] for r in rows] == [f[0] for f in CUBE_FACES]
    rig = cg.cube_rig(np.zeros(3), resolution=4)
    assert rig.names == tuple(r[0] for r in rows)
    for (name, forward, right, up), R in zip(rows, rig.rotations, strict=True):
        for text, axis in ((right, R[0]), (up, R[1]), (forward, R[2])):
            np.testing.assert_array_equal(np.array(text.split(","), float), axis, err_msg=name)
    np.testing.assert_allclose(np.linalg.det(rig.rotations), 1.0)


def test_the_handedness_and_rays_are_as_documented():
    cam = cg.look_at([0.1, 0.2, 0.3], [0.0, 0.0, 1.0], up=(0.0, 1.0, 0.0), resolution=5, fov=60)
    R = cam.rotations[0]
    assert abs(np.linalg.det(R) + 1) < 1e-12
    np.testing.assert_allclose(np.cross(R[0], R[1]), -R[2], atol=1e-12)
    forward = np.array([-0.1, -0.2, 0.7]) / np.linalg.norm([-0.1, -0.2, 0.7])
    np.testing.assert_allclose(R[2], forward)
    np.testing.assert_allclose(R[0], np.cross(forward, [0, 1, 0]) /
                               np.linalg.norm(np.cross(forward, [0, 1, 0])))
    rays = cam.pixel_rays()
    t, n = np.tan(np.radians(60) / 2), 5
    for i, j in ((0, 0), (2, 2), (4, 1)):
        np.testing.assert_allclose(rays[i, j], [(2 * (j + 0.5) / n - 1) * t,
                                                (1 - 2 * (i + 0.5) / n) * t, 1.0])
    assert rays[0, 0, 1] > 0 and rays[0, 0, 0] < 0  # row 0 on top, column 0 on the left
    x = np.array([0.3, -0.1, 0.9])
    np.testing.assert_allclose(cam.world_to_view(x)[0], R @ (x - cam.centers[0]))
    np.testing.assert_allclose(cam.world_rays()[0], rays @ R)
