"""Packaging: the wheel holds every package of the four folders; no module imports a folder name;
registering plugins imports no framework."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"core": "cablegrad", "backends": "cablegrad/backends",
           "renderers": "cablegrad/renderers", "objectives": "cablegrad/objectives"}


@pytest.mark.slow
def test_wheel_holds_every_package(tmp_path):
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir",
                    str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("cablegrad-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for folder, package in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.relative_to(ROOT / folder).as_posix()
            assert f"{package}/{rel}" in names, f"{folder}/{rel} is missing from the wheel"
        for module in (ROOT / folder).rglob("*.py"):
            rel = module.relative_to(ROOT / folder).as_posix()
            assert f"{package}/{rel}" in names, f"{folder}/{rel} is missing from the wheel"
    assert "cablegrad/data/scenes/example.toml" in names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert "[cablegrad]" in text and "cablegrad.plugin.builtins" in text


def test_every_folder_is_a_package():
    for folder in FOLDERS:
        for d in [ROOT / folder, *(p for p in (ROOT / folder).rglob("*") if p.is_dir())]:
            if d.name == "__pycache__" or not any(d.glob("*.py")) and not any(d.glob("*.toml")):
                continue
            assert (d / "__init__.py").exists(), f"{d.relative_to(ROOT)} has no __init__.py"


def test_no_module_imports_a_folder_name():
    pattern = re.compile(r"^\s*(from|import)\s+(core|backends|renderers|objectives)(\.|\s|$)",
                         re.M)
    for folder in [*FOLDERS, "tests", "benchmarks"]:
        for path in (ROOT / folder).rglob("*.py"):
            match = pattern.search(path.read_text())
            assert match is None, f"{path.relative_to(ROOT)} imports {match.group(2)!r} by folder"


def test_listing_plugins_imports_no_framework():
    code = ("import sys, cablegrad as cg; from cablegrad.plugin import registry; "
            "cg.plugins(); registry.describe(); "
            "cg.load_scene('example'); "
            "print(sorted(m for m in ('torch', 'jax', 'warp') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True).stdout.strip()
    assert out == "[]"


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    test_command = next(b for b in blocks if "pytest" in b)
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_command in ci
