"""The built-in plugins, registered through the ``cablegrad`` entry-point group in
pyproject.toml exactly as a third-party package registers its own.

Hooks import only the backend modules, which import no framework: Warp, PyTorch and JAX are
imported when a backend is constructed.
"""

from __future__ import annotations

from cablegrad.plugin.hookspecs import hookimpl


@hookimpl
def cablegrad_simulators():
    from cablegrad.backends.static_fem import StaticSimulator
    from cablegrad.backends.torch_fem import TorchSimulator
    from cablegrad.backends.warp_fem import WarpSimulator

    return {"warp": WarpSimulator, "torch": TorchSimulator, "static": StaticSimulator}


@hookimpl
def cablegrad_renderers():
    from cablegrad.renderers.jax_raster import JaxRasterizer
    from cablegrad.renderers.torch_raster import TorchRasterizer

    return {"torch": TorchRasterizer, "jax": JaxRasterizer}


@hookimpl
def cablegrad_objectives():
    from cablegrad.objectives.depth import Avoid, Combined, Grip, Reach

    return {"grip": Grip, "avoid": Avoid, "reach": Reach, "combined": Combined}


@hookimpl
def cablegrad_generators():
    from cablegrad.scene.generators import beam, starfish, trunk

    return {"beam": beam, "trunk": trunk, "starfish": starfish}
