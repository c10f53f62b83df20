"""Plugin discovery and construction by name.

Plugins are isolated from each other and from cablegrad: each entry point of the group
``cablegrad`` is imported on its own, and each hook of each plugin is called on its own, so a
plugin that fails to import (an exception, a missing module, ``sys.exit``), returns something
that is not ``{name: class}`` from a hook, or names a framework that cannot be found is listed
by :func:`describe` (``cablegrad plugins``) as unavailable with its error, and every other
plugin and command works. Only ``KeyboardInterrupt`` passes through.

Names. The built-in plugins (those shipped inside cablegrad) keep their names: a third-party
plugin that registers a name a built-in already uses (say simulator ``"warp"``) gets it under
the qualified name ``"<plugin>:<name>"`` (``"myplugin:warp"``) with a :class:`PluginWarning`
saying so; between two third-party plugins, the one registered first keeps the bare name. Any
entry can be chosen by its qualified name, clashing or not (``simulator = "myplugin:fast"``).
"""

from __future__ import annotations

import difflib
import importlib.metadata
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import pluggy

from cablegrad.errors import MissingFrameworkError, PluginError, PluginWarning
from cablegrad.frameworks import framework_available
from cablegrad.plugin import hookspecs

if TYPE_CHECKING:
    from cablegrad.plugin.interfaces import Objective, Renderer, Simulator
    from cablegrad.scene.model import Scene

KINDS = ("simulators", "renderers", "objectives", "generators")
_SINGULAR = {"simulators": "simulator", "renderers": "renderer", "objectives": "objective",
             "generators": "generator"}
#: The hooks a plugin may implement (a function named ``cablegrad_*`` that is not one of these
#: is reported as a misspelled hook).
HOOK_NAMES = tuple(f"cablegrad_{kind}" for kind in KINDS)
#: Entry-point values of the plugins shipped inside cablegrad (their names win clashes).
_BUILTIN_PREFIX = "cablegrad."


@dataclass
class PluginInfo:
    """What is known about one plugin: where it came from, whether it works, what went wrong.

    **Fields:**

    - `name`: the name it is registered under (the entry point's name).
    - `source`: where it came from (``"entry point fake = mod (dist 1.0)"``, ``"register()"``).
    - `builtin`: whether it ships inside cablegrad (its names win clashes).
    - `error`: why it is unavailable (None when it loaded).
    - `problems`: what was wrong with parts of it (a hook that raised or returned the wrong
      type, an entry that is not a class of the right kind, a misspelled hook, a name clash).
    """

    name: str
    source: str
    builtin: bool = False
    error: str | None = None
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "source": self.source, "builtin": self.builtin,
                "available": self.error is None, "error": self.error,
                "problems": list(self.problems)}


_manager: pluggy.PluginManager | None = None
_infos: dict[str, PluginInfo] = {}
# kind -> (key of the registered plugins, {name: entry}); rebuilt when a plugin comes or goes.
_collected: dict[str, tuple[tuple, dict[str, Any]]] = {}


def _describe_exception(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"SystemExit({exc.code!r}): the plugin called sys.exit"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def _misspelled_hooks(plugin: Any) -> list[str]:
    """Names of ``cablegrad_*`` attributes of `plugin` that are not hooks of cablegrad."""
    out = []
    for attr in dir(plugin):
        if attr.startswith("cablegrad_") and attr not in HOOK_NAMES:
            try:
                if callable(getattr(plugin, attr)):
                    out.append(attr)
            except Exception:  # noqa: BLE001 - a property that raises is not a hook either
                continue
    return out


def _add_plugin(pm: pluggy.PluginManager, plugin: Any, info: PluginInfo) -> str | None:
    """Register `plugin`, recording what went wrong in `info` (never raising, except for a
    name already taken by :func:`register`)."""
    for attr in _misspelled_hooks(plugin):
        close = difflib.get_close_matches(attr, HOOK_NAMES, n=1, cutoff=0.75)
        hint = (f"; did you mean {close[0]}?" if close
                else f"; the hooks are {', '.join(HOOK_NAMES)}")
        msg = f"plugin {info.name!r}: {attr} is not a hook of cablegrad{hint}"
        info.problems.append(msg)
        warnings.warn(msg, PluginWarning, stacklevel=3)
    try:
        name = pm.register(plugin, name=info.name)
    except ValueError:
        raise
    except (Exception, SystemExit) as exc:  # pluggy's validation of hookimpl signatures
        info.error = _describe_exception(exc)
        _infos[info.name] = info
        return None
    _infos[info.name] = info
    return name


def _load_entry_points(pm: pluggy.PluginManager) -> None:
    """Import and register every entry point of the group ``cablegrad``, one at a time.

    pluggy's ``load_setuptools_entrypoints`` stops at the first entry point that fails; here
    each failure is recorded in its :class:`PluginInfo` and the others still load.
    """
    for dist in list(importlib.metadata.distributions()):
        for ep in getattr(dist, "entry_points", ()):
            if ep.group != hookspecs.PROJECT or pm.has_plugin(ep.name) or ep.name in _infos:
                continue
            try:
                dist_name = f"{dist.metadata['name']} {dist.version}"
            except Exception:  # noqa: BLE001 - broken metadata is not worth a failure
                dist_name = "unknown distribution"
            info = PluginInfo(ep.name, f"entry point {ep.name} = {ep.value} ({dist_name})",
                              builtin=ep.value.startswith(_BUILTIN_PREFIX))
            try:
                plugin = ep.load()
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001 - isolate every plugin, SystemExit too
                info.error = f"import failed: {_describe_exception(exc)}"
                _infos[ep.name] = info
                continue
            try:
                _add_plugin(pm, plugin, info)
            except ValueError as exc:  # the same object behind two entry points
                info.error = f"not registered: {exc}"
                _infos[ep.name] = info


def plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager, with entry-point plugins loaded on first use.

    **Returns:** a ``pluggy.PluginManager`` for the project ``cablegrad``.
    """
    global _manager
    if _manager is None:
        pm = pluggy.PluginManager(hookspecs.PROJECT)
        pm.add_hookspecs(hookspecs)
        _manager = pm
        _load_entry_points(pm)
    return _manager


def register(plugin: Any, name: str | None = None) -> str:
    """Register a plugin object (a module, class or instance with hookimpls) at run time.

    **Arguments:**

    - `plugin`: an object whose methods are marked with ``cablegrad.hookimpl``.
    - `name`: the name to register it under (pluggy picks one if omitted).

    **Returns:** the name it was registered under (pass it to :func:`unregister`).

    **Raises:** :class:`PluginError` when pluggy refuses the plugin (a hook implementation
    whose arguments do not match the hook), naming why.
    """
    pm = plugin_manager()
    name = name or pm.get_canonical_name(plugin)
    info = PluginInfo(name, "register()")
    try:
        registered_name = _add_plugin(pm, plugin, info)
    except ValueError as exc:  # a name or plugin registered already
        raise PluginError(f"plugin {name!r} could not be registered: {exc}") from exc
    if registered_name is None:
        _infos.pop(name, None)
        raise PluginError(f"plugin {name!r} could not be registered: {info.error}")
    return registered_name


def unregister(name: str) -> None:
    """Remove a plugin registered with :func:`register`."""
    pm = plugin_manager()
    plugin = pm.get_plugin(name)
    if plugin is not None:
        pm.unregister(plugin)
    _infos.pop(name, None)


def _reset() -> None:
    """Forget the plugin manager so the next use rediscovers entry points (for tests)."""
    global _manager
    _manager = None
    _infos.clear()
    _collected.clear()


def _base_class(kind: str):
    from cablegrad.plugin import interfaces

    return {"simulators": interfaces.Simulator, "renderers": interfaces.Renderer,
            "objectives": interfaces.Objective}.get(kind)


def _entry_problem(kind: str, name: Any, value: Any) -> str | None:
    """Why ``{name: value}`` from a ``cablegrad_<kind>`` hook cannot be used (None: it can)."""
    if not isinstance(name, str) or not name:
        return f"a name must be a non-empty string, got {name!r}"
    if ":" in name:
        return f"name {name!r} may not contain ':' (it separates plugin and name)"
    base = _base_class(kind)
    if base is None:
        return None if callable(value) else (f"generator {name!r} must be callable, got "
                                             f"{type(value).__name__}")
    if not (isinstance(value, type) and issubclass(value, base)):
        what = value.__name__ if isinstance(value, type) else type(value).__name__
        return (f"{_SINGULAR[kind]} {name!r} must be a subclass of cablegrad.{base.__name__}, "
                f"got {what}")
    return None


def _call_hooks(kind: str) -> list[tuple[str, dict[str, Any]]]:
    """``[(plugin name, {name: entry})]`` from every plugin's ``cablegrad_<kind>`` hook, in
    registration order, each hook called on its own and its result checked."""
    hook = getattr(plugin_manager().hook, f"cablegrad_{kind}")
    out = []
    for impl in hook.get_hookimpls():
        pname = impl.plugin_name
        info = _infos.setdefault(pname, PluginInfo(pname, "plugin manager"))
        where = f"plugin {pname!r}: hook cablegrad_{kind}"
        try:
            result = impl.function()
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 - isolate every plugin, SystemExit too
            info.problems.append(f"{where} raised {_describe_exception(exc)}")
            continue
        if result is None:
            continue
        if not isinstance(result, Mapping):
            info.problems.append(f"{where} must return a dict {{name: class}}, got "
                                 f"{type(result).__name__}")
            continue
        good = {}
        for name, value in result.items():
            problem = _entry_problem(kind, name, value)
            if problem is None:
                good[name] = value
            else:
                info.problems.append(f"{where}: {problem}")
        out.append((pname, good))
    return out


def _collect(kind: str) -> dict[str, Any]:
    pm = plugin_manager()
    key = tuple(sorted((n, id(p)) for n, p in pm.list_name_plugin()))
    cached = _collected.get(kind)
    if cached is not None and cached[0] == key:
        return cached[1]
    for info in _infos.values():  # problems are found anew with the entries
        info.problems = [m for m in info.problems if f"hook cablegrad_{kind}" not in m
                         and f"registers {_SINGULAR[kind]} " not in m]
    results = _call_hooks(kind)
    found: dict[str, Any] = {}
    owner: dict[str, str] = {}
    # Built-ins first: they keep their names whatever order the entry points load in.
    results.sort(key=lambda r: not _infos.get(r[0], PluginInfo(r[0], "")).builtin)
    for pname, entries in results:
        for name, value in entries.items():
            found[f"{pname}:{name}"] = value
            if name not in owner:
                owner[name] = pname
                found[name] = value
            elif owner[name] != pname:
                winner = owner[name]
                kind_of_winner = "the built-in plugin" if _infos[winner].builtin else "plugin"
                msg = (f"plugin {pname!r} registers {_SINGULAR[kind]} {name!r}, which "
                       f"{kind_of_winner} {winner!r} already provides; {winner!r}'s keeps the "
                       f"name {name!r}; choose {pname!r}'s as {pname}:{name}")
                _infos[pname].problems.append(msg)
                warnings.warn(msg, PluginWarning, stacklevel=3)
    _collected[kind] = (key, found)
    return found


def registered(kind: str, *, qualified: bool = False) -> dict[str, Any]:
    """All registered entries of one kind.

    **Arguments:**

    - `kind`: ``"simulators"``, ``"renderers"``, ``"objectives"`` or ``"generators"``.
    - `qualified`: also list every entry under its qualified name ``"<plugin>:<name>"``.

    **Returns:** ``{name: class or callable}``, sorted by name.
    """
    if kind not in KINDS:
        raise PluginError(f"plugin kind {kind!r} does not exist; expected one of "
                          f"{', '.join(KINDS)}")
    found = _collect(kind)
    clashes = {n for n in found if ":" in n and n.split(":", 1)[1] in found
               and found[n.split(":", 1)[1]] is not found[n]}
    return dict(sorted((n, v) for n, v in found.items()
                       if qualified or ":" not in n or n in clashes))


def framework_problem(cls: Any) -> str | None:
    """Why the framework `cls` declares cannot be used here (None when it is installed).

    A framework that is not a string, or whose module name is malformed, is a problem of the
    plugin, reported in words rather than raised.
    """
    try:
        framework = getattr(cls, "framework", "numpy")
    except Exception as exc:  # noqa: BLE001
        return f"its framework attribute raised {_describe_exception(exc)}"
    if not isinstance(framework, str) or not framework:
        return f"its framework must be a non-empty string, got {framework!r}"
    try:
        ok = framework_available(framework)
    except Exception as exc:  # noqa: BLE001 - find_spec of a malformed or broken module name
        return f"framework {framework!r} cannot be looked up ({_describe_exception(exc)})"
    if not ok:
        extra = getattr(cls, "extra", None) or framework
        return (f"needs {framework}, which is not installed here; install it with "
                f"`pip install 'cablegrad[{extra}]'`")
    return None


def lookup(kind: str, name: str) -> Any:
    """The class registered as `name` among `kind`, checking that its framework is installed.

    **Raises:** :class:`PluginError` for an unknown name (listing the known ones), and
    :class:`MissingFrameworkError` when the plugin's framework cannot be imported here.
    """
    entries = registered(kind, qualified=True)
    if name not in entries:
        known = ", ".join(registered(kind)) or "(none registered)"
        broken = [i.name for i in _infos.values() if i.error is not None]
        tail = (f"; plugin(s) {', '.join(broken)} failed to load (`cablegrad plugins` says why)"
                if broken else "")
        raise PluginError(
            f"unknown {_SINGULAR[kind]} {name!r}; registered {kind}: {known}{tail}. "
            f"Run `cablegrad plugins` to see them with their frameworks."
        )
    cls = entries[name]
    problem = framework_problem(cls)
    if problem is not None:
        raise MissingFrameworkError(f"{_SINGULAR[kind]} {name!r} {problem}")
    return cls


def _row(kind: str, name: str, cls: Any) -> dict[str, Any]:
    problem = framework_problem(cls)
    framework = getattr(cls, "framework", "numpy")
    row = {"name": name,
           "framework": framework if isinstance(framework, str) else repr(framework),
           "available": problem is None, "error": problem}
    try:
        row["devices"] = [str(d) for d in getattr(cls, "devices", ("cpu",))]
        row["extra"] = getattr(cls, "extra", None)
        row["class"] = f"{cls.__module__}.{cls.__qualname__}"
        if kind == "simulators":
            row["physics"] = str(getattr(cls, "physics", "cablegrad"))
            # Batches: native, or member by member (the pipeline loops, Simulator's default).
            row["batch"] = "native" if getattr(cls, "batched", False) is True else "looped"
        if kind == "renderers":
            row["coverages"] = [str(c) for c in getattr(cls, "coverages", ("hard",))]
    except Exception as exc:  # noqa: BLE001 - a class attribute that raises
        row.update(available=False, error=f"its attributes raised {_describe_exception(exc)}")
        row.setdefault("devices", [])
        row.setdefault("extra", None)
        row.setdefault("class", repr(cls))
    return row


def _generator_row(name: str, generator: Any) -> dict[str, Any]:
    """A robot generator's listing: its callable and the keyword parameters a scene file's
    ``[robot]`` table may give it."""
    import inspect

    try:
        parameters = [p for p in inspect.signature(generator).parameters.values()
                      if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    except (TypeError, ValueError):  # a callable without a signature (a builtin, say)
        parameters = []
    doc = (inspect.getdoc(generator) or "").split("\n\n")[0].replace("\n", " ")
    return {"name": name,
            "callable": f"{getattr(generator, '__module__', '?')}."
                        f"{getattr(generator, '__qualname__', type(generator).__name__)}",
            "parameters": [p.name for p in parameters], "doc": doc}


def describe() -> dict[str, list[dict[str, Any]]]:
    """A JSON-ready listing of every simulator, renderer, objective and robot generator, and of
    every plugin.

    **Returns:** ``{"simulators": [...], "renderers": [...], "objectives": [...],
    "generators": [...], "plugins": [...]}``; each entry of the first three a dict with
    ``name``, ``framework``, ``available``, ``error`` (why it is unavailable, or None),
    ``devices``, ``extra`` and ``class`` (a renderer's also ``coverages``); each generator a
    dict with ``name``, ``callable``, ``parameters`` (its keyword parameters) and ``doc`` (its
    docstring's first paragraph); each plugin a dict with ``name``, ``source``, ``builtin``,
    ``available``, ``error`` (why it did not load) and ``problems`` (what was wrong with parts
    of it).
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for kind in ("simulators", "renderers", "objectives"):
        out[kind] = [_row(kind, name, cls) for name, cls in registered(kind).items()]
    out["generators"] = [_generator_row(name, g) for name, g in registered("generators").items()]
    out["plugins"] = [info.as_dict() for info in sorted(_infos.values(), key=lambda i: i.name)]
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
        if cls is not None and framework_problem(cls) is None:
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
