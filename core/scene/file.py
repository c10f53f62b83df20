"""Scene files (TOML) describing a whole task, and the shipped scenes.

Every key is declared in :data:`SCHEMA` as a :class:`cablegrad.settings.Key` (what it accepts,
its default and meaning); the tables that map one to one onto a settings dataclass
(``[render]``, ``[objective]``, ``[optimizer]``, ``[backends]``) take their keys from that
dataclass's declarations, which the optimizer and the command line check against too. Every
table is checked by :func:`cablegrad.settings.check_table`: unknown keys are errors that name
the key and the accepted ones, values of the wrong type or sign errors that name the key and the
expected value. The plugin options in ``[backends]`` and ``[objective]`` are checked against the
named plugin's ``Options`` declaration. ``docs/scene-format.md``'s tables are generated from
these declarations (``python -m cablegrad.cli.doctables``; a test fails when they drift).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import sys
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from cablegrad.errors import SceneError
from cablegrad.scene.cables import MAPPINGS, Cable
from cablegrad.scene.mesh import TetMesh, scale_vector
from cablegrad.scene.model import (
    BackendSettings,
    FixedRegion,
    Material,
    ObjectiveSettings,
    OptimizerSettings,
    RenderSettings,
    Scene,
    SimulationSettings,
)
from cablegrad.scene.names import check_distinct, check_name
from cablegrad.scene.objects import (
    ROLES,
    SHAPES,
    ContactSettings,
    RigSettings,
    SceneObject,
    Shape,
    axis_rotation,
    euler_rotation,
)
from cablegrad.scene.sizes import check_budget, estimate, generator_size
from cablegrad.settings import REQUIRED, Key, check_table, resolve_table, schema_of

#: Frames a cable's via points may be written in.
CABLE_FRAMES = ("world", "mesh")


#: Where the scene keys are documented (named in the message of an unknown key).
DOC = "docs/scene-format.md"


# section name -> {key: Key}. "objects.contact" and "objects.camera" are sub-tables of each
# [[objects]] entry; "cables" and "objects" are arrays of tables.
SCHEMA: dict[str, dict[str, Key]] = {
    "": {
        "name": Key("str", None, "scene name (default: the file's stem)"),
        "description": Key("str", "", "free text shown by `cablegrad scene check`"),
        "robot": Key("table", REQUIRED, "the [robot] table"),
        "material": Key("table", {}, "the [material] table"),
        "fixed": Key("table", None, "the [fixed] table (optional with a generator)"),
        "cables": Key("tables", [], "the [[cables]] array of tables"),
        "objects": Key("tables", [], "the [[objects]] array of tables"),
        "simulation": Key("table", {}, "the [simulation] table"),
        "render": Key("table", {}, "the [render] table"),
        "objective": Key("table", {}, "the [objective] table"),
        "optimizer": Key("table", {}, "the [optimizer] table"),
        "backends": Key("table", {}, "the [backends] table"),
        "variants": Key("table", {}, "named overrides, e.g. [variants.quick.simulation]; "
                        "`load_scene(name, variant=\"quick\")` or `cablegrad run NAME --quick` "
                        "merges them over the file (table by table; a variant's [objective] "
                        "options replace the file's whole)"),
    },
    "robot": {
        "mesh": Key("str", None, "tetrahedral mesh file read by meshio (.msh, .vtk, .vtu); "
                    "relative to the scene file"),
        "generator": Key("str", None, "name of a registered robot generator (instead of mesh)"),
        "params": Key("table", {}, "keyword parameters of the generator"),
        "scale": Key("scale", 1.0, "factor from the mesh's units to metres (0.001 for mm), or "
                     "one per axis [sx, sy, sz]"),
        "rotation": Key("rotation", [0.0, 0.0, 0.0], "X, Y, Z Euler angles in degrees about "
                        "the fixed world axes, X first (R = Rz Ry Rx), or an axis and an angle "
                        "in degrees (right-handed), after scale"),
        "translation": Key("vec3", [0.0, 0.0, 0.0], "metres, applied last"),
    },
    "material": {
        "youngs_modulus": Key("positive", 149e3, "Young's modulus E (Pa)"),
        "poisson_ratio": Key("nonneg", 0.40, "Poisson's ratio nu, in [0, 0.5)"),
        "density": Key("positive", 1080.0, "density rho (kg/m^3)"),
        "damping": Key("nonneg", 0.40, "damping factor k_d of the stress k_d dF/dt"),
        "mass_damping": Key("nonneg", 0.0, "mass-proportional damping alpha (1/s): force "
                            "-alpha m v per free node; 0 = none, as the paper"),
        # the Material fields declared with cablegrad.settings.option (damping_model)
        **{f.name: f.metadata["key"] for f in dataclasses.fields(Material) if "key" in f.metadata},
    },
    "fixed": {
        "box_min": Key("bounds3", None, "lower corner (m, world) of the box of fixed nodes; "
                       "-inf leaves a side open (a half-space or slab)"),
        "box_max": Key("bounds3", None, "upper corner (m, world) of the box of fixed nodes; "
                       "inf leaves a side open"),
        "nodes": Key("nodes", None, "explicit fixed node indices (with or instead of a box)"),
    },
    "cables": {
        "name": Key("str", None, "label (default cable0, cable1, ...)"),
        "via_points": Key("points", REQUIRED, "via points (rest shape), base to tip, at least "
                          "two; in metres and world coordinates, or in the mesh file's own "
                          "frame with frame = \"mesh\""),
        "frame": Key("str", "world", "frame of via_points: world (metres), or mesh (the robot "
                     "mesh's or generator's own units and axes, transformed with [robot] scale, "
                     "rotation and translation)", choices=CABLE_FRAMES),
        "stiffness": Key("positive", 100.0, "spring stiffness k per interval at p = 1 (N/m)"),
        "damping": Key("nonneg", 0.01, "via-point damping b (kg/s)"),
        "max_tension": Key("positive", None, "optional limit on the base interval's tension "
                           "(N), a penalty in the loss (docs/physics.md)"),
        "max_stroke": Key("positive", None, "optional limit on the cable pulled in since the "
                          "rest shape (m), a penalty in the loss"),
        "limit_weight": Key("nonneg", 10.0, "weight w of the limit penalty: w times the mean over "
                            "the limit times of the squared relative excess"),
    },
    "objects": {
        "name": Key("str", None, "unique label (default object0, ...)"),
        "shape": Key("str", REQUIRED, "the kind of object", choices=tuple(SHAPES)),
        "role": Key("str", "target", "target (to reach or grip) or obstacle (to avoid)",
                    choices=tuple(ROLES)),
        "center": Key("vec3", [0.0, 0.0, 0.0], "translation (m); the centre of a primitive"),
        "rotation": Key("rotation", [0.0, 0.0, 0.0], "X, Y, Z Euler angles in degrees about "
                        "the fixed world axes, X first (R = Rz Ry Rx), or an axis and an angle "
                        "in degrees (right-handed)"),
        "axis": Key("vec3", None, "cylinder or capsule axis (overrides rotation)"),
        "radius": Key("positive", None, "sphere, cylinder, capsule radius; egg: half its "
                      "breadth (m)"),
        "length": Key("positive", None, "cylinder, capsule or egg length along its axis (m)"),
        "shift": Key("number", 0.0, "egg: Hugelschaffer shift w (m); the widest section lies "
                     "w below the centre along the axis (0: a spheroid)"),
        "extents": Key("vec3", None, "box side lengths (m)"),
        "radii": Key("vec3", None, "ellipsoid semi-axes (m)"),
        "path": Key("str", None, "mesh file read by trimesh (.stl, .obj, .ply), relative to the "
                    "scene file"),
        "scale": Key("scale", 1.0, "mesh file's factor to metres, or one per axis of the file "
                     "[sx, sy, sz] (applied before rotation)"),
        "contact": Key("table", {}, "the [objects.contact] sub-table"),
        "camera": Key("table", {}, "the [objects.camera] sub-table"),
    },
    "objects.contact": {
        "enabled": Key("bool", False, "whether the object pushes robot nodes out of itself"),
        "stiffness": Key("positive", 1000.0, "normal penalty stiffness per node (N/m)"),
        "damping": Key("nonneg", 0.5, "normal damping per node (N s/m)"),
        "friction": Key("nonneg", 0.5, "Coulomb friction coefficient"),
        "friction_velocity": Key("positive", 0.1, "slip speed (m/s) of full friction "
                                 "(regularisation)"),
        "margin": Key("nonneg", 0.0, "distance (m) outside the surface where contact starts"),
    },
    "objects.camera": {
        "enabled": Key("bool", True, "whether the object carries six interior cameras"),
        "center": Key("vec3", None, "camera centre (default: the object's centroid)"),
        "resolution": Key("posint", None, "image side in pixels (default: [render] resolution)"),
        "fov": Key("positive", None, "field of view in degrees (default: [render] fov)"),
        "near": Key("positive", None, "near clip (m) (default: [render] near)"),
        "far": Key("positive", None, "far clip (m) (default: [render] far)"),
    },
    "simulation": {
        "dt": Key("positive", 5e-5, "time step (s)"),
        "duration": Key("positive", 1.0, "simulated time (s)"),
        "frames": Key("posint", 1, "number of frames, evenly spaced, the last at the end"),
        "frame_times": Key("times", None, "explicit frame times (s), instead of frames"),
        "gravity": Key("vec3", [0.0, -9.8, 0.0], "gravitational acceleration (m/s^2)"),
        "cable_mapping": Key("str", "pinv", "how via-point forces map to node forces "
                             "(docs/physics.md)", choices=tuple(MAPPINGS)),
        "enforce_stable_dt": Key("bool", True, "refuse a dt above the stable estimate (false: "
                                 "run anyway; the blow-up guard still stops a diverging "
                                 "rollout)"),
        "memory_budget_gb": Key("positive", None, "most memory (GB) the run's estimate may "
                                "need (default: CABLEGRAD_MEMORY_BUDGET_GB, else 16)"),
    },
    # These tables are settings dataclasses of cablegrad.scene.model, declared there once.
    "render": schema_of(RenderSettings),
    "objective": schema_of(ObjectiveSettings),
    "optimizer": schema_of(OptimizerSettings),
    "backends": schema_of(BackendSettings),
}


def _label(section: str) -> str:
    if section in ("cables", "objects"):
        return f"[[{section}]]"
    return f"[{section}]" if section else "(top level)"


def _section(table: Any, section: str, where: str) -> dict[str, Any]:
    """Check a table against ``SCHEMA[section]``; return every key with defaults filled in."""
    return resolve_table(SCHEMA[section], table, f"{where} {_label(section)}", error=SceneError,
                         see=DOC)


def _check_plugin_options(kind: str, name: str, options: Mapping[str, Any], where: str) -> None:
    """Check a named plugin's options from the scene file against its ``Options`` declaration.

    Only where the name is registered (``auto`` and unknown names are left to the pipeline,
    which reports them when it builds the plugin): looking the class up imports the plugin's
    module, which imports no framework, and ``Options`` is a class attribute.
    """
    from cablegrad.plugin.registry import registered

    cls = registered(kind, qualified=True).get(name)
    options_type = getattr(cls, "Options", None)
    if options_type is None:
        return
    check_table(schema_of(options_type), options, where, error=SceneError)


def _resolve(path: str, base: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else base / p


def _build_robot(r: dict, base: Path, where: str):
    from cablegrad.plugin.registry import registered

    if (r["mesh"] is None) == (r["generator"] is None):
        raise SceneError(f"{where}: [robot] needs exactly one of 'mesh' (a file) or 'generator' "
                         f"(a name)")
    transform = dict(scale=r["scale"], rotation=r["rotation"], translation=r["translation"])
    if r["mesh"] is not None:
        if r["params"]:
            raise SceneError(f"{where}: [robot] params belong to a generator, not to a mesh file")
        return TetMesh.load(_resolve(r["mesh"], base), **transform), [], None, {}
    gens = registered("generators", qualified=True)
    if r["generator"] not in gens:
        raise SceneError(f"{where}: unknown robot generator {r['generator']!r}; registered: "
                         f"{', '.join(registered('generators')) or '(none)'}")
    params = _integer_params(gens[r["generator"]], r["generator"], r["params"], where)
    try:
        gen = gens[r["generator"]](**params)
        mesh = gen.mesh.transformed(**transform)
    except SceneError:
        raise
    except (TypeError, ValueError, ArithmeticError, IndexError) as exc:
        # A value of the right type the generator still cannot use (a generator of a plugin
        # may not check its parameters): its own words, in one line.
        raise SceneError(f"{where}: [robot] params do not fit generator {r['generator']!r}: "
                         f"{type(exc).__name__}: {' '.join(str(exc).split())}") from None
    R = euler_rotation(r["rotation"])
    t = np.asarray(r["translation"], dtype=np.float64)
    factors = scale_vector(r["scale"])
    cables = [Cable(c.name, (c.via_points * factors) @ R.T + t, c.stiffness, c.damping)
              for c in gen.cables]
    fixed = None
    if gen.fixed is not None:
        if gen.fixed.box_min is not None and (np.any(R != np.eye(3)) or np.any(factors != 1)):
            # A box does not survive rotation; fix by node indices, which do.
            fixed = FixedRegion(nodes=np.flatnonzero(gen.fixed.mask(gen.mesh)))
        elif gen.fixed.box_min is not None:
            fixed = FixedRegion(gen.fixed.box_min + t, gen.fixed.box_max + t, gen.fixed.nodes)
        else:
            fixed = gen.fixed
    return mesh, cables, fixed, dict(getattr(gen, "parts", {}) or {})


def _is_int_default(value) -> bool:
    if isinstance(value, list | tuple):
        return len(value) > 0 and all(_is_int_default(v) for v in value)
    return isinstance(value, int) and not isinstance(value, bool)


def _integer_params(generator, gname: str, params: dict, where: str) -> dict:
    """`params` with every value of an integer parameter (one whose default is an integer, or
    a list of integers) checked: a whole float (4.0) becomes an int, a fractional one (4.5)
    is refused instead of being truncated by the generator."""
    try:
        defaults = {n: p.default for n, p in inspect.signature(generator).parameters.items()
                    if p.default is not inspect.Parameter.empty}
    except (TypeError, ValueError):  # a callable without a signature: nothing to go by
        return dict(params)

    def kind_of(default):
        if isinstance(default, bool):
            return "bool"
        if isinstance(default, int | float):
            return "number"
        if isinstance(default, str):
            return "str"
        if isinstance(default, list | tuple) and default and \
                all(isinstance(v, int | float) and not isinstance(v, bool) for v in default):
            return "numbers"
        return None

    for name, value in params.items():
        kind = kind_of(defaults.get(name))
        ok = {"bool": lambda v: isinstance(v, bool),
              "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool)
              and math.isfinite(v),
              "str": lambda v: isinstance(v, str),
              "numbers": lambda v, n=name: isinstance(v, list) and len(v) == len(defaults[n])
              and all(isinstance(x, int | float) and not isinstance(x, bool)
                      and math.isfinite(x) for x in v),
              None: lambda v: True}[kind]
        if not ok(value):
            what = f"a list of {len(defaults[name])} finite numbers" if kind == "numbers" \
                else {"bool": "true or false", "number": "a finite number",
                      "str": "a string"}[kind]
            raise SceneError(f"{where}: [robot] params {name} must be {what} for generator "
                             f"{gname!r} (its default is {defaults[name]!r}), got {value!r}")

    def whole(value, name):
        if isinstance(value, list):
            return [whole(v, name) for v in value]
        if isinstance(value, float):
            if not (math.isfinite(value) and value == int(value)):
                raise SceneError(f"{where}: [robot] params {name} = {params[name]!r}: generator "
                                 f"{gname!r} takes whole numbers here (its default is "
                                 f"{defaults[name]!r}); {value!r} would be truncated")
            return int(value)
        return value

    return {n: whole(v, n) if n in defaults and _is_int_default(defaults[n]) else v
            for n, v in params.items()}


def _robot_transform(r: dict):
    """``(scale, R, t)`` of the [robot] table: x_world = scale x_mesh @ R.T + t."""
    return (scale_vector(r["scale"]), euler_rotation(r["rotation"]),
            np.asarray(r["translation"], dtype=np.float64))


def _early_sizes(top: dict, robot: dict, where: str) -> None:
    """Refuse a scene whose numbers need more memory than the budget, before the robot, the
    cables or any image is built (a generator's size is estimated from its parameters; a mesh
    file's is checked once it is read)."""
    size = None
    if robot["generator"] is not None and isinstance(robot["params"], dict):
        size = generator_size(robot["generator"], robot["params"])
    _check_sizes(top, size, where, cables=None)


def _check_sizes(top: dict, size, where: str, cables) -> None:
    s = _section(top["simulation"], "simulation", where)
    render = _section(top["render"], "render", where)
    opt = _section(top["optimizer"], "optimizer", where)
    rigs = []
    for i, o in enumerate(top["objects"]):
        cam = _section(_section(o, "objects", f"{where}: object {i}")["camera"],
                       "objects.camera", f"{where}: object {i}")
        if cam["enabled"]:
            rigs.append((6, cam["resolution"] or render["resolution"]))
    frames = len(s["frame_times"]) if s["frame_times"] is not None else s["frames"]
    steps = max(1, int(round(s["duration"] / s["dt"])))
    nodes, elements = size if size is not None else (0, 0)
    vias = None
    if cables is not None:
        vias = [len(c.via_points) for c in cables]
    elif top["cables"]:
        vias = [len(c.get("via_points", [])) if isinstance(c, dict) else 0
                for c in top["cables"]]
    est = estimate(nodes=nodes, elements=elements, steps=steps, frames=frames, rigs=rigs,
                   keyframes=opt["keyframes"], cables=max(1, len(vias or [1])),
                   via_points=vias, iterations=opt["iterations"],
                   batch=opt["starts"])
    check_budget(est, s["memory_budget_gb"], where)


def _build_object(o: dict, i: int, render: RenderSettings, base: Path, where: str) -> SceneObject:
    name = check_name(f"object{i}" if o["name"] is None else o["name"], "object name",
                      f"{where}: object {i}")
    w = f"{where}: object {name!r}"
    kind = o["shape"]
    need = {"sphere": ["radius"], "cylinder": ["radius", "length"], "capsule": ["radius", "length"],
            "egg": ["radius", "length"], "box": ["extents"], "ellipsoid": ["radii"],
            "mesh": ["path"]}[kind]
    for key in need:
        if o[key] is None:
            raise SceneError(f"{w}: a {kind} needs the key {key!r}")
    if kind in ("box", "ellipsoid") and any(v <= 0 for v in o[need[0]]):
        raise SceneError(f"{w}: {need[0]} must all be > 0, got {o[need[0]]}")
    rotation = axis_rotation(o["axis"]) if o["axis"] is not None else euler_rotation(o["rotation"])
    shape = Shape(kind, center=np.asarray(o["center"], float), rotation=rotation,
                  radius=o["radius"] or 0.0, length=o["length"] or 0.0,
                  extents=np.asarray(o["extents"] or [0, 0, 0], float),
                  radii=np.asarray(o["radii"] or [0, 0, 0], float),
                  path=str(_resolve(o["path"], base)) if o["path"] else None, scale=o["scale"],
                  shift=o["shift"])
    c = _section(o["contact"], "objects.contact", w)
    cam = _section(o["camera"], "objects.camera", w)
    rig = RigSettings(
        enabled=cam["enabled"],
        center=None if cam["center"] is None else np.asarray(cam["center"], float),
        resolution=cam["resolution"] or render.resolution, fov=cam["fov"] or render.fov,
        near=cam["near"] or render.near, far=cam["far"] or render.far)
    obj = SceneObject(name, shape, o["role"], ContactSettings(**c), rig)
    if kind == "mesh":
        obj.mesh()  # reads the file now, so errors and the watertight warning come at load
    return obj


# Tables a variant replaces whole instead of merging: an objective's options go together (a
# variant giving `options = {}` gets the objective's defaults, not the file's options).
_REPLACED_WHOLE = {("objective", "options")}


def _merged(base: dict, override: dict, path: tuple = ()) -> dict:
    """`base` with `override` merged in: tables merge key by key (except those in
    ``_REPLACED_WHOLE``), anything else is replaced."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and \
                path + (key,) not in _REPLACED_WHOLE:
            out[key] = _merged(out[key], value, path + (key,))
        else:
            out[key] = value
    return out


def apply_variant(data: dict, variant: str | None, where: str = "scene") -> dict:
    """The document with the named ``[variants.NAME]`` overrides merged in (None: unchanged).

    **Raises:** :class:`SceneError` naming the variants that exist when `variant` is not one.
    """
    variants = data.get("variants", {})
    if variant is None:
        return data
    if not isinstance(variants, dict) or variant not in variants:
        known = ", ".join(variants) if isinstance(variants, dict) and variants else "(none)"
        raise SceneError(f"{where} has no variant {variant!r}; its variants: {known}")
    if not isinstance(variants[variant], dict):
        raise SceneError(f"{where}: [variants.{variant}] must be a table of overrides, got "
                         f"{type(variants[variant]).__name__} {variants[variant]!r}")
    merged = _merged({k: v for k, v in data.items() if k != "variants"}, variants[variant])
    merged["variants"] = variants
    if "name" in data:
        merged["name"] = f"{data['name']}-{variant}"
    return merged


def parse_scene(data: dict, *, source: Path | None = None, text: str | None = None,
                variant: str | None = None) -> Scene:
    """Build a :class:`Scene` from a parsed TOML document.

    **Arguments:**

    - `data`: the TOML document as a dict.
    - `source`: the file it came from (relative paths are taken from its folder).
    - `text`: the file's text, kept so a run folder can store the scene as run.
    - `variant`: the name of a ``[variants.NAME]`` table to merge over the document.
    """
    where = f"scene file {source}" if source else "scene"
    data = apply_variant(data, variant, where)
    base = source.parent if source else Path.cwd()
    top = _section(data, "", where)
    for name, override in top["variants"].items():
        if not isinstance(override, dict):
            raise SceneError(f"{where}: [variants.{name}] must be a table of overrides")
    robot = _section(top["robot"], "robot", where)
    _early_sizes(top, robot, where)
    mesh, gen_cables, gen_fixed, parts = _build_robot(robot, base, where)

    material = Material(**_section(top["material"], "material", where))
    if top["fixed"] is not None:
        f = _section(top["fixed"], "fixed", where)
        if (f["box_min"] is None) != (f["box_max"] is None):
            raise SceneError(f"{where}: [fixed] needs both box_min and box_max, or neither")
        if f["box_min"] is None and f["nodes"] is None:
            raise SceneError(f"{where}: [fixed] needs box_min and box_max, or nodes")
        if f["box_min"] is not None and np.any(np.asarray(f["box_min"]) > f["box_max"]):
            raise SceneError(f"{where}: [fixed] box_min {f['box_min']} must be <= box_max "
                             f"{f['box_max']} in every coordinate")
        fixed = FixedRegion(None if f["box_min"] is None else np.asarray(f["box_min"], float),
                            None if f["box_max"] is None else np.asarray(f["box_max"], float),
                            None if f["nodes"] is None else np.asarray(f["nodes"], np.int64))
    elif gen_fixed is not None:
        fixed = gen_fixed
    else:
        raise SceneError(f"{where}: the robot needs a [fixed] table (box_min/box_max or nodes): "
                         f"the robot hangs from it")

    if top["cables"]:
        cables = []
        for i, c in enumerate(top["cables"]):
            c = _section(c, "cables", f"{where}: cable {i}")
            cname = check_name(f"cable{i}" if c["name"] is None else c["name"], "cable name",
                               f"{where}: cable {i}")
            written = np.asarray(c["via_points"], float)
            points = written
            if c["frame"] == "mesh" and written.ndim == 2 and written.shape[-1] == 3:
                scale, R, t = _robot_transform(robot)
                points = (written * scale) @ R.T + t
            cables.append(Cable(cname, points, c["stiffness"], c["damping"], c["frame"],
                                written, c["max_tension"], c["max_stroke"],
                                c["limit_weight"]))
    else:
        cables = gen_cables
    if not cables:
        raise SceneError(f"{where}: the robot has no cables; add [[cables]] with via_points")
    # The robot and its cables exist now: their true sizes, before the cables are embedded.
    _check_sizes(top, (mesh.num_nodes, mesh.num_tets), where, cables)

    s = _section(top["simulation"], "simulation", where)
    if s["frame_times"] is not None and "frames" in top["simulation"]:
        raise SceneError(f"{where}: [simulation] takes frames or frame_times, not both")
    dt, duration = s["dt"], s["duration"]
    if s["frame_times"] is not None:
        frame_times = np.asarray(s["frame_times"], float)
    else:
        steps = int(round(duration / dt))
        # The frame times are made here from frames, dt and duration: a problem with them is
        # told in the keys the file set.
        if steps < 1 or steps * dt > duration * (1 + 1e-9):
            raise SceneError(f"{where} [simulation]: duration = {duration:g} s is not a whole "
                             f"number of time steps of dt = {dt:g} s ({duration / dt:.4g} "
                             f"steps), so the last frame would fall after it; set duration to "
                             f"a multiple of dt (e.g. {max(1, int(duration // dt)) * dt:g} s) or "
                             f"a smaller dt")
        if s["frames"] > steps:
            raise SceneError(f"{where} [simulation]: frames = {s['frames']} is more than the "
                             f"{steps} time step(s) of the rollout (duration {duration:g} s / dt "
                             f"{dt:g} s); use frames <= {steps} or a smaller dt")
        frame_times = np.round(np.linspace(0, steps, s["frames"] + 1)[1:]) * dt
    sim = SimulationSettings(dt, duration, frame_times, np.asarray(s["gravity"], float),
                             s["cable_mapping"], s["enforce_stable_dt"], s["memory_budget_gb"])

    render = RenderSettings(**_section(top["render"], "render", where))
    objects = [_build_object(_section(o, "objects", f"{where}: object {i}"), i, render, base,
                             where) for i, o in enumerate(top["objects"])]
    objective = ObjectiveSettings(**_section(top["objective"], "objective", where))
    _check_plugin_options("objectives", objective.name, objective.options,
                          f"{where} [objective] options of objective {objective.name!r}")
    opt = _section(top["optimizer"], "optimizer", where)
    if isinstance(opt["upper"], list) and len(opt["upper"]) != len(cables):
        raise SceneError(f"{where} [optimizer]: upper has {len(opt['upper'])} values for "
                         f"{len(cables)} cables")
    optimizer = OptimizerSettings(**opt)
    backends = BackendSettings(**_section(top["backends"], "backends", where))
    for kind, name, options in (("simulators", backends.simulator, backends.simulator_options),
                                ("renderers", backends.renderer, backends.renderer_options)):
        _check_plugin_options(kind, name, options,
                              f"{where} [backends] {kind[:-1]}_options of {kind[:-1]} {name!r}")
    check_distinct([o.name for o in objects], "object name", where)
    # A name from the file's stem is checked too: the file can be renamed, or name = set.
    given = top["name"] is not None
    name = check_name(top["name"] if given else (source.stem if source else "scene"),
                      "scene name", where if given else f"{where} (its name is the file's stem)")
    return Scene(robot=mesh, material=material, fixed=fixed, cables=cables, objects=objects,
                 simulation=sim, render=render, objective=objective, optimizer=optimizer,
                 backends=backends, name=name, source=source, source_text=text, variant=variant,
                 parts=parts)


def shipped_scenes() -> list[str]:
    """Names of the scenes shipped inside the package (``cablegrad.data.scenes``)."""
    folder = resources.files("cablegrad.data.scenes")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def read_scene_text(path: Path) -> str:
    """A scene file's text, refusing one that cannot be read or is not UTF-8 text (TOML is)."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise SceneError(f"scene file {path} cannot be read: {exc.strerror}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SceneError(f"scene file {path} is not UTF-8 text ({exc.reason} at byte "
                         f"{exc.start}): a scene file is TOML, which is UTF-8; save it as "
                         f"UTF-8") from None


def load_scene(name_or_path: str | Path, variant: str | None = None) -> Scene:
    """Load a scene from a TOML file, or a shipped scene by name.

    **Arguments:**

    - `name_or_path`: a path to a ``.toml`` scene file, or the name of a shipped scene (see
      :func:`shipped_scenes`), e.g. ``"example"``.
    - `variant`: a ``[variants.NAME]`` of the file to apply, e.g. ``"quick"``.

    **Returns:** the validated :class:`Scene`.
    """
    path = Path(name_or_path)
    if not path.is_file():
        shipped = shipped_scenes()
        if str(name_or_path) in shipped:
            path = Path(str(resources.files("cablegrad.data.scenes") / f"{name_or_path}.toml"))
        elif path.exists():
            from cablegrad.scene.mesh import path_problem

            raise SceneError(f"scene file {path} {path_problem(path)}; give a .toml scene file "
                             f"or a shipped scene's name ({', '.join(shipped)})")
        else:
            raise SceneError(f"scene {str(name_or_path)!r} is neither a file nor a shipped scene; "
                             f"shipped scenes: {', '.join(shipped)}")
    text = read_scene_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene file {path} is not valid TOML: {exc}") from exc
    return parse_scene(data, source=path.resolve(), text=text, variant=variant)
