"""Plugin discovery and construction by name."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pluggy

from cablegrad.errors import MissingFrameworkError, PluginError
from cablegrad.frameworks import framework_available
from cablegrad.plugin import hookspecs

if TYPE_CHECKING:
    from cablegrad.plugin.interfaces import Objective, Renderer, Simulator
    from cablegrad.scene.model import Scene

KINDS = ("simulators", "renderers", "objectives", "generators")
_SINGULAR = {"simulators": "simulator", "renderers": "renderer", "objectives": "objective",
             "generators": "generator"}

_manager: pluggy.PluginManager | None = None


def plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager, with entry-point plugins loaded on first use.

    **Returns:** a ``pluggy.PluginManager`` for the project ``cablegrad``.
    """
    global _manager
    if _manager is None:
        pm = pluggy.PluginManager(hookspecs.PROJECT)
        pm.add_hookspecs(hookspecs)
        pm.load_setuptools_entrypoints(hookspecs.PROJECT)
        _manager = pm
    return _manager


def register(plugin: Any, name: str | None = None) -> str:
    """Register a plugin object (a module, class or instance with hookimpls) at run time.

    **Arguments:**

    - `plugin`: an object whose methods are marked with ``cablegrad.hookimpl``.
    - `name`: the name to register it under (pluggy picks one if omitted).

    **Returns:** the name it was registered under (pass it to :func:`unregister`).
    """
    return plugin_manager().register(plugin, name=name)


def unregister(name: str) -> None:
    """Remove a plugin registered with :func:`register`."""
    pm = plugin_manager()
    plugin = pm.get_plugin(name)
    if plugin is not None:
        pm.unregister(plugin)


def _reset() -> None:
    """Forget the plugin manager so the next use rediscovers entry points (for tests)."""
    global _manager
    _manager = None


def _collect(kind: str) -> dict[str, Any]:
    hook = getattr(plugin_manager().hook, f"cablegrad_{kind}")
    found: dict[str, Any] = {}
    # pluggy calls the most recently registered plugin first; let earlier plugins (the
    # built-ins) win name clashes only if nobody overrides them explicitly: later wins.
    for result in reversed(hook()):
        for name, cls in (result or {}).items():
            found[name] = cls
    return found


def registered(kind: str) -> dict[str, Any]:
    """All registered entries of one kind.

    **Arguments:**

    - `kind`: ``"simulators"``, ``"renderers"``, ``"objectives"`` or ``"generators"``.

    **Returns:** ``{name: class or callable}``, sorted by name.
    """
    if kind not in KINDS:
        raise PluginError(f"plugin kind {kind!r} does not exist; expected one of "
                          f"{', '.join(KINDS)}")
    return dict(sorted(_collect(kind).items()))


def lookup(kind: str, name: str) -> Any:
    """The class registered as `name` among `kind`, checking that its framework is installed.

    **Raises:** :class:`PluginError` for an unknown name (listing the known ones), and
    :class:`MissingFrameworkError` when the plugin's framework cannot be imported here.
    """
    entries = registered(kind)
    if name not in entries:
        known = ", ".join(entries) or "(none registered)"
        raise PluginError(
            f"unknown {_SINGULAR[kind]} {name!r}; registered {kind}: {known}. "
            f"Run `cablegrad plugins` to see them with their frameworks."
        )
    cls = entries[name]
    framework = getattr(cls, "framework", "numpy")
    if not framework_available(framework):
        extra = getattr(cls, "extra", None) or framework
        raise MissingFrameworkError(
            f"{_SINGULAR[kind]} {name!r} needs {framework}, which is not installed here; "
            f"install it with `pip install 'cablegrad[{extra}]'`"
        )
    return cls


def describe() -> dict[str, list[dict[str, Any]]]:
    """A JSON-ready listing of every simulator, renderer and objective.

    **Returns:** ``{"simulators": [...], "renderers": [...], "objectives": [...]}``, each entry a
    dict with ``name``, ``framework``, ``available``, ``devices``, ``extra`` and ``class``.
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for kind in ("simulators", "renderers", "objectives"):
        rows = []
        for name, cls in registered(kind).items():
            framework = getattr(cls, "framework", "numpy")
            rows.append({
                "name": name,
                "framework": framework,
                "available": framework_available(framework),
                "devices": list(getattr(cls, "devices", ("cpu",))),
                "extra": getattr(cls, "extra", None),
                "class": f"{cls.__module__}.{cls.__qualname__}",
            })
            if kind == "simulators":
                rows[-1]["physics"] = getattr(cls, "physics", "cablegrad")
        out[kind] = rows
    return out


# ---------------------------------------------------------------------- construction by name
# Built-ins preferred when a scene or a call says "auto", in this order.
AUTO_PREFERENCE = {"simulators": ("warp", "torch"), "renderers": ("torch", "jax")}


def plugins() -> dict[str, list[str]]:
    """Names of every registered plugin.

    **Returns:** ``{"simulators": [...], "renderers": [...], "objectives": [...]}``.
    """
    return {kind: list(registered(kind)) for kind in ("simulators", "renderers", "objectives")}


def resolve_name(kind: str, name: str) -> str:
    """Resolve ``"auto"`` to the first installed built-in of `kind`; other names pass through."""
    if name != "auto":
        return name
    entries = registered(kind)
    for candidate in AUTO_PREFERENCE.get(kind, ()) + tuple(entries):
        cls = entries.get(candidate)
        if cls is not None and framework_available(getattr(cls, "framework", "numpy")):
            return candidate
    raise MissingFrameworkError(
        f"no {kind[:-1]} with an installed framework is registered; install one with "
        f"`pip install 'cablegrad[torch]'` (or [warp], [jax])")


def simulator(name: str, scene: Scene, *, device: str = "cpu", **options: Any) -> Simulator:
    """Construct the simulator registered as `name` for `scene`.

    **Arguments:**

    - `name`: a registered simulator (``cablegrad plugins`` lists them), or ``"auto"``.
    - `scene`: the :class:`Scene`.
    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `**options`: passed to the backend.
    """
    return lookup("simulators", resolve_name("simulators", name))(scene, device=device, **options)


def renderer(name: str, *, device: str = "cpu", **options: Any) -> Renderer:
    """Construct the renderer registered as `name` (or ``"auto"``) on `device`."""
    return lookup("renderers", resolve_name("renderers", name))(device=device, **options)


def objective(name: str, **options: Any) -> Objective:
    """Construct the objective registered as `name` with its options (e.g. ``alpha``)."""
    return lookup("objectives", name)(**options)
