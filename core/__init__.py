"""cablegrad: program cable-driven soft robots with differentiable rendering.

```python
import cablegrad as cg
scene = cg.load_scene("example")
cg.plugins()                        # {"simulators": [...], "renderers": [...], "objectives": [...]}
sim = cg.simulator("torch", scene, device="cpu")
```

No framework (Warp, PyTorch, JAX) is imported until a backend that needs it is constructed.
"""

from __future__ import annotations

from typing import Any

from .cables import Cable, CableModel
from .cameras import Cameras, cube_rig, look_at
from .errors import (
    CablegradError,
    InputError,
    MissingFrameworkError,
    PluginError,
    SceneError,
    SceneWarning,
    SimulationError,
)
from .gradcheck import gradcheck
from .hookspecs import hookimpl
from .interfaces import ObjectImages, Objective, Renderer, Simulator
from .mesh import TetMesh
from .objects import ContactSettings, RigSettings, SceneObject, Shape
from .optimize import OptimizeResult, optimize, resume
from .pipeline import Evaluation, Pipeline
from .registry import register, unregister
from .scene import (
    BackendSettings,
    FixedRegion,
    Material,
    ObjectiveSettings,
    OptimizerSettings,
    RenderSettings,
    Scene,
    SimulationSettings,
)
from .scenefile import load_scene, parse_scene, shipped_scenes

__version__ = "0.1.0"

# Built-ins preferred when a scene or a call says "auto", in this order.
AUTO_PREFERENCE = {"simulators": ("warp", "torch"), "renderers": ("torch", "jax")}


def plugins() -> dict[str, list[str]]:
    """Names of every registered plugin.

    **Returns:** ``{"simulators": [...], "renderers": [...], "objectives": [...]}``.
    """
    from .registry import registered

    return {kind: list(registered(kind)) for kind in ("simulators", "renderers", "objectives")}


def resolve_name(kind: str, name: str) -> str:
    """Resolve ``"auto"`` to the first installed built-in of `kind`; other names pass through."""
    from .registry import framework_available, registered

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
    from .registry import lookup

    return lookup("simulators", resolve_name("simulators", name))(scene, device=device, **options)


def renderer(name: str, *, device: str = "cpu", **options: Any) -> Renderer:
    """Construct the renderer registered as `name` (or ``"auto"``) on `device`."""
    from .registry import lookup

    return lookup("renderers", resolve_name("renderers", name))(device=device, **options)


def objective(name: str, **options: Any) -> Objective:
    """Construct the objective registered as `name` with its options (e.g. ``alpha``)."""
    from .registry import lookup

    return lookup("objectives", name)(**options)


__all__ = [
    "BackendSettings", "Cable", "Evaluation", "OptimizeResult", "Pipeline", "optimize", "resume",
    "gradcheck", "CableModel", "CablegradError", "Cameras", "ContactSettings",
    "FixedRegion", "InputError", "Material", "MissingFrameworkError", "ObjectImages", "Objective",
    "ObjectiveSettings", "OptimizerSettings", "PluginError", "RenderSettings", "Renderer",
    "RigSettings", "Scene", "SceneError", "SceneObject", "SceneWarning", "Shape",
    "SimulationError", "SimulationSettings", "Simulator", "TetMesh", "cube_rig", "hookimpl",
    "load_scene", "look_at", "objective", "parse_scene", "plugins", "register", "renderer",
    "resolve_name", "shipped_scenes", "simulator", "unregister",
]
