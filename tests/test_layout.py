"""The package is laid out by role and no import runs back up.

Layers, lowest first (a module may import its own layer or a lower one, at module level or
inside a function; imports under ``if TYPE_CHECKING:`` do not run and do not count):

0. ``_version``, ``errors``                       -- what everything may raise
1. ``settings``, ``frameworks``                   -- declared settings; arrays across frameworks
2. ``plugin`` (interfaces, hookspecs, registry)   -- the stage contract and plugin discovery
3. ``scene``, ``data``                            -- the inputs: robot, cables, objects, cameras
4. ``backends`` (p -> X), ``renderers`` (X -> I), ``objectives`` (I -> l), ``plugin.builtins``
5. ``chain`` (the pipeline p -> l and back), ``testing`` (the conformance kit)
6. ``run``                                        -- optimisation and the run folder
7. ``cli``, ``__main__``, ``view``                -- the command line; its browser viewer
8. ``cablegrad`` (the package ``__init__``)        -- re-exports only
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"core": "cablegrad", "backends": "cablegrad.backends",
           "renderers": "cablegrad.renderers", "objectives": "cablegrad.objectives"}
LAYERS = [
    ("cablegrad._version", 0), ("cablegrad.errors", 0),
    ("cablegrad.settings", 1), ("cablegrad.frameworks", 1),
    ("cablegrad.plugin.builtins", 4), ("cablegrad.plugin", 2),
    ("cablegrad.scene", 3), ("cablegrad.data", 3),
    ("cablegrad.backends", 4), ("cablegrad.renderers", 4), ("cablegrad.objectives", 4),
    ("cablegrad.chain", 5), ("cablegrad.testing", 5),
    ("cablegrad.run", 6),
    ("cablegrad.cli", 7), ("cablegrad.__main__", 7), ("cablegrad.view", 7),
]


def modules() -> dict[str, Path]:
    out = {}
    for folder, package in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = [p for p in path.relative_to(ROOT / folder).with_suffix("").parts
                     if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


def layer(module: str) -> int:
    if module == "cablegrad":
        return 8
    for prefix, level in LAYERS:  # the more specific prefixes come first
        if module == prefix or module.startswith(prefix + "."):
            return level
    raise AssertionError(f"module {module} is in no layer; add its folder to LAYERS")


def _type_checking_nodes(tree) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for n in ast.walk(node))
    return skip


def imports(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The cablegrad modules `module` imports when it runs."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_nodes(tree)
    base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom):
            target = (".".join(base[:len(base) - node.level + 1] + [node.module or ""])
                      .rstrip(".") if node.level else node.module or "")
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out.update(n for n in names if n in known and n != module)
    return out


def import_levels() -> dict[str, int]:
    """Each module's import level: 1 + the highest level of the cablegrad modules it imports."""
    known = modules()
    deps = {m: imports(m, p, known) for m, p in known.items()}
    levels: dict[str, int] = {}

    def level_of(m, stack=()):
        if m not in levels:
            assert m not in stack, f"import cycle: {' -> '.join(stack + (m,))}"
            levels[m] = 1 + max((level_of(d, stack + (m,)) for d in deps[m]), default=0)
        return levels[m]

    for m in known:
        level_of(m)
    return levels


def test_no_import_runs_back_up():
    known = modules()
    upward = [f"{m} (layer {layer(m)}) imports {d} (layer {layer(d)})"
              for m, p in sorted(known.items()) for d in sorted(imports(m, p, known))
              if layer(d) > layer(m)]
    assert not upward, "imports that run back up:\n" + "\n".join(upward)


def test_no_import_cycles_and_levels_are_bounded():
    levels = import_levels()
    # Longest chain: __main__ -> cli -> run -> chain -> backends -> scene -> plugin ->
    # settings -> errors, with a few steps inside folders.
    assert max(levels.values()) <= 12, sorted(levels.items(), key=lambda kv: -kv[1])[:5]


def test_package_init_only_reexports():
    tree = ast.parse((ROOT / "core" / "__init__.py").read_text())
    for node in tree.body:
        assert isinstance(node, ast.ImportFrom | ast.Import | ast.Assign | ast.Expr), \
            f"cablegrad/__init__.py defines more than re-exports: {ast.unparse(node)[:80]}"
        if isinstance(node, ast.Assign):
            assert [t.id for t in node.targets] == ["__all__"], ast.unparse(node)[:80]


def test_every_folder_is_a_listed_package():
    """Every folder of modules is a package the wheel lists (pyproject's packages)."""
    text = (ROOT / "pyproject.toml").read_text()
    for folder, package in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            name = ".".join([package, *parts])
            assert f'"{name}"' in text, f"{name} is not in pyproject.toml's packages"


def test_architecture_doc_lists_every_module():
    """docs/architecture.md has one line per module; a new or removed module updates it."""
    block = (ROOT / "docs" / "architecture.md").read_text().split("```")[1]
    listed: dict[str, set[str]] = {}
    folder = None
    for line in block.splitlines():
        if line.endswith("/") and not line.startswith(" "):
            folder = line[:-1]
            listed[folder] = set()
        elif line.startswith("  ") and folder:
            listed[folder].add(line.split()[0])
    for folder in FOLDERS:
        present = {str(p.relative_to(ROOT / folder)) for p in (ROOT / folder).rglob("*.py")}
        shown = listed.get(folder, set())
        assert shown == present, (f"docs/architecture.md's {folder}/ block differs from the "
                                  f"files: missing {sorted(present - shown)}, stale "
                                  f"{sorted(shown - present)}")
