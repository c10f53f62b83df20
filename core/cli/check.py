"""``cablegrad scene check``: everything ``cablegrad run`` would refuse, found without simulating.

For the scene file and each of its variants: the file itself (every key, via points inside the
mesh, sizes within the memory budget), the time step against the stable estimate, the
simulator, renderer and objective (registered, framework installed, options valid, the
objective able to score the scene's objects), the camera rigs (centres inside their objects, at
least one rig), and the warnings of :meth:`cablegrad.Scene.model_warnings`. The messages are the
ones a run gives, since they come from the same checks.
"""

from __future__ import annotations

import sys
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from cablegrad.errors import CablegradError, SceneError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def _plugin_errors(scene) -> list[str]:
    """The errors building the scene's simulator, renderer and objective would give, found
    without building the simulator or renderer (no framework is imported)."""
    from cablegrad.plugin.interfaces import check_device
    from cablegrad.plugin.registry import lookup, resolve_name
    from cablegrad.settings import parse_options, schema_of

    errors = []
    b = scene.backends
    for kind, name, options in (("simulators", b.simulator, b.simulator_options),
                                ("renderers", b.renderer, b.renderer_options)):
        try:
            resolved = resolve_name(kind, name)
            cls = lookup(kind, resolved)
            parse_options(cls.Options, options, f"the {resolved} {kind[:-1]}'s options")
            # The device the run would build it on (Pipeline checks the same).
            check_device(cls, b.device)
            check = getattr(cls, "check_scene", None)
            if kind == "simulators" and callable(check):
                check(scene)
            if kind == "renderers":  # the coverage the scene asks for, as a run refuses it
                from cablegrad.chain.pipeline import check_coverage

                check_coverage(cls, resolved, scene.render.coverage, dict(options))
        except CablegradError as exc:
            errors.append(str(exc))
    try:
        cls = lookup("objectives", scene.objective.name)
        options = dict(scene.objective.options)
        if "alpha" in schema_of(cls.Options) and "alpha" not in options:
            options["alpha"] = scene.objective.alpha
        objective = cls(**options)
        if objective.framework in ("any", "numpy"):
            # What Pipeline does before any simulation: score empty robot images, so an
            # objective that cannot use these objects (no target, say) says so now.
            objective.forward(_empty_images(scene))
    except CablegradError as exc:
        errors.append(str(exc))
    return errors


def _settings_errors(scene) -> list[str]:
    """What ``cablegrad run`` refuses in the scene's ``[optimizer]`` before it simulates (the
    same check, :func:`cablegrad.run.optimize._check_settings`)."""
    from cablegrad.run.optimize import _check_settings

    errors = []
    o = scene.optimizer
    try:
        _check_settings(o.method, o.lr, o.iterations, o.tolerance, o.upper, o.keyframes,
                        len(scene.cables), o.result, o.starts, o.seed)
    except CablegradError as exc:
        errors.append(f"scene {scene.name!r} [optimizer]: {exc}")
    return errors


def _empty_images(scene) -> dict:
    from cablegrad.plugin.interfaces import ObjectImages

    frames = len(scene.simulation.frame_times)
    out = {}
    for obj in scene.objects:
        if obj.rig.enabled:
            r = obj.rig.resolution
            out[obj.name] = ObjectImages(obj.name, obj.role, np.zeros((frames, 6, r, r)),
                                         np.zeros((frames, 6, r, r), bool),
                                         np.ones((6, r, r)), np.ones((6, r, r), bool))
    return out


def check_scene(scene) -> tuple[list[str], list[str]]:
    """The errors and warnings of a loaded scene, without simulating.

    **Returns:** ``(errors, warnings)``, lists of messages.
    """
    from cablegrad.scene.sizes import check_budget, scene_estimate

    errors: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for check in (scene.check_time_step,
                      lambda: check_budget(scene_estimate(scene),
                                           scene.simulation.memory_budget_gb,
                                           f"scene {scene.name!r}")):
            try:
                check()
            except CablegradError as exc:
                errors.append(str(exc))
        rigs = 0
        for obj in scene.objects:
            if obj.rig.enabled:
                rigs += 1
                try:
                    obj.cameras()
                except CablegradError as exc:
                    errors.append(str(exc))
        if not rigs:
            errors.append(f"scene {scene.name!r} has no object with a camera rig, so no "
                          f"objective can see the robot; add an [[objects]] entry (role = "
                          f"\"target\") with its camera enabled")
        errors += _plugin_errors(scene)
        errors += _settings_errors(scene)
        from cablegrad.run.optimize import setting_warnings

        found = scene.model_warnings() + setting_warnings(
            scene, keyframes=scene.optimizer.keyframes, method=scene.optimizer.method)
    return errors, [str(w.message) for w in caught] + found


def _document(name_or_path: str | Path) -> dict:
    """The scene file's TOML document (for its list of variants), or {} if it is unreadable
    (loading it reports why)."""
    from cablegrad.scene.file import shipped_scenes

    path = Path(name_or_path)
    if not path.is_file() and str(name_or_path) in shipped_scenes():
        path = Path(str(resources.files("cablegrad.data.scenes") / f"{name_or_path}.toml"))
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


def _check_one(name_or_path, variant: str | None) -> dict[str, Any]:
    from cablegrad.scene.file import load_scene
    from cablegrad.scene.sizes import budget_gb, scene_estimate

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            scene = load_scene(name_or_path, variant=variant)
        except CablegradError as exc:
            return {"ok": False, "errors": [str(exc)], "warnings": [str(w.message)
                                                                    for w in caught],
                    "summary": None}
    errors, found = check_scene(scene)
    summary = scene.summary()
    try:
        sizes = scene_estimate(scene).as_dict()
        sizes["budget_gb"] = budget_gb(scene.simulation.memory_budget_gb)[0]
        summary["sizes"] = sizes
    except SceneError as exc:  # a malformed budget variable: already an error above
        errors.append(str(exc))
    return {"ok": not errors, "errors": errors,
            "warnings": [str(w.message) for w in caught] + found, "summary": summary}


def check_scene_file(name_or_path: str | Path, variant: str | None = None) -> dict[str, Any]:
    """Check a scene file (or a shipped scene) and every variant, or only `variant`.

    **Returns:** a JSON-ready report: the summary of the file (or of `variant`) at the top
    level as :meth:`cablegrad.Scene.summary` gives it, with ``sizes``, and ``ok``, ``errors``,
    ``warnings`` (of that one), ``variants`` (``{name: {"ok", "errors", "warnings"}}`` of every
    variant checked besides), ``errors_by_variant`` (``{label: [messages]}`` of all).
    """
    main = _check_one(name_or_path, variant)
    label = "scene" if variant is None else f"variant {variant}"
    report: dict[str, Any] = dict(main["summary"] or {})
    report.update(ok=main["ok"], errors=main["errors"], warnings=main["warnings"],
                  checked=[label], variants={}, errors_by_variant={})
    if main["errors"]:
        report["errors_by_variant"][label] = main["errors"]
    if variant is None:
        variants = _document(name_or_path).get("variants", {})
        for name in variants if isinstance(variants, dict) else ():
            one = _check_one(name_or_path, name)
            report["variants"][name] = {k: one[k] for k in ("ok", "errors", "warnings")}
            report["checked"].append(f"variant {name}")
            if one["errors"]:
                report["errors_by_variant"][f"variant {name}"] = one["errors"]
                report["ok"] = False
    return report
