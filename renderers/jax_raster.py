"""The ``jax`` renderer: a two-stage depth rasterizer written in JAX and compiled with ``jit``.

This module imports no framework; JAX is imported when a :class:`JaxRasterizer` is built (the
code lives in ``cablegrad.renderers._jax_raster_impl``, whose docstring describes the algorithm).
"""

from __future__ import annotations

from typing import Any

from cablegrad.plugin.interfaces import Renderer


class JaxRasterizer(Renderer):
    """Depth rasterizer in JAX, on CPU or CUDA, returning JAX arrays.

    **Arguments:**

    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` (default) or ``"float64"`` (needs JAX's 64-bit mode, e.g. inside
      ``with jax.enable_x64(True):``; the global default is left alone).
    - `fragment_budget`: the most (triangle, pixel) pairs tested in one step of stage one; it
      bounds the working memory (about 60 bytes a pair), never the result. Default ``2**18`` on
      CPU, ``2**22`` on GPU.

    Stage one (no gradient) buckets the triangles by the size of their pixel bounding boxes and
    tests each against the pixels of its box only; stage two recomputes each covered pixel's depth
    from its winning triangle, ``z = (n . p0) / (n . r)``, differentiably. Compiled programs are
    cached per input shapes (and per bucket capacities, which are rounded up and reused so that a
    deforming mesh rarely recompiles). After :meth:`forward`, ``face_index`` holds the
    ``(B, V, H, W)`` winning face per pixel (-1 where none).
    """

    framework = "jax"
    extra = "jax"
    devices = ("cpu", "cuda")

    def __init__(self, *, device: str = "cpu", dtype: str = "float32",
                 fragment_budget: int | None = None, **options: Any):
        super().__init__(device=device, **options)
        from cablegrad.renderers import _jax_raster_impl

        self._impl = _jax_raster_impl.Rasterizer(self.device, dtype, fragment_budget)

    @property
    def face_index(self):
        """The winning face per pixel of the last :meth:`forward`, ``(B, V, H, W)`` int32."""
        return self._impl.face_index

    def forward(self, vertices, faces, cameras):
        """Render depth and coverage ``(B, V, H, W)`` (see :meth:`cablegrad.Renderer.forward`).

        **Arguments:**

        - `vertices`: ``(B, Nv, 3)`` world positions, numpy, JAX or any DLPack array.
        - `faces`: ``(F, 3)`` integer vertex indices.
        - `cameras`: a :class:`cablegrad.Cameras`.

        **Returns:** ``(depth, mask)`` as JAX arrays on this renderer's device; uncovered pixels
        have depth 0.
        """
        return self._impl.forward(vertices, faces, cameras)

    def vjp(self, d_depth):
        """``(B, Nv, 3)`` gradient with respect to the vertices of the last :meth:`forward`, for
        the upstream gradient `d_depth` ``(B, V, H, W)``."""
        return self._impl.vjp(d_depth)
