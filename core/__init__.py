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

from cablegrad.chain.gradcheck import gradcheck
from cablegrad.chain.pipeline import Evaluation, Pipeline
from cablegrad.errors import (
    CablegradError,
    InputError,
    MissingFrameworkError,
    PluginError,
    PluginWarning,
    SceneError,
    SceneWarning,
    SimulationError,
)
from cablegrad.plugin.hookspecs import hookimpl
from cablegrad.plugin.interfaces import ObjectImages, Objective, Renderer, Simulator
from cablegrad.plugin.registry import (
    objective,
    plugins,
    register,
    renderer,
    resolve_name,
    simulator,
    unregister,
)
from cablegrad.run.optimize import OptimizeResult, optimize, resume
from cablegrad.scene.cables import Cable, CableModel
from cablegrad.scene.cameras import Cameras, cube_rig, look_at
from cablegrad.scene.file import load_scene, parse_scene, shipped_scenes
from cablegrad.scene.mesh import TetMesh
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
from cablegrad.scene.objects import ContactSettings, RigSettings, SceneObject, Shape

__all__ = [
    "BackendSettings", "Cable", "Evaluation", "OptimizeResult", "Pipeline", "optimize", "resume",
    "gradcheck", "CableModel", "CablegradError", "Cameras", "ContactSettings",
    "FixedRegion", "InputError", "Material", "MissingFrameworkError", "ObjectImages", "Objective",
    "ObjectiveSettings", "OptimizerSettings", "PluginError", "PluginWarning", "RenderSettings",
    "Renderer",
    "RigSettings", "Scene", "SceneError", "SceneObject", "SceneWarning", "Shape",
    "SimulationError", "SimulationSettings", "Simulator", "TetMesh", "cube_rig", "hookimpl",
    "load_scene", "look_at", "objective", "parse_scene", "plugins", "register", "renderer",
    "resolve_name", "shipped_scenes", "simulator", "unregister",
]
