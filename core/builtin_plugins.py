"""The built-in plugins, registered through the ``cablegrad`` entry-point group in
pyproject.toml exactly as a third-party package registers its own.

Hooks import only the backend modules, which import no framework: Warp, PyTorch and JAX are
imported when a backend is constructed.
"""

from __future__ import annotations

from .hookspecs import hookimpl


@hookimpl
def cablegrad_simulators():
    return {}


@hookimpl
def cablegrad_renderers():
    from cablegrad.renderers.jax_raster import JaxRasterizer

    return {"jax": JaxRasterizer}


@hookimpl
def cablegrad_objectives():
    return {}


@hookimpl
def cablegrad_generators():
    from .generators import beam

    return {"beam": beam}
