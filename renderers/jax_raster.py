"""The ``jax`` renderer: a two-stage depth rasterizer written in JAX and compiled with ``jit``.

This module imports no framework; JAX is imported when a :class:`JaxRasterizer` is built (the
code lives in ``cablegrad.renderers._jax_raster_impl``, whose docstring describes the algorithm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cablegrad.plugin.interfaces import Renderer
from cablegrad.renderers._coverage import COVERAGE_DOC
from cablegrad.settings import option


@dataclass(frozen=True)
class JaxRasterOptions:
    """The options of the ``jax`` renderer."""

    dtype: str = option("float32", kind="str", choices=("float32", "float64"),
                        doc="floating-point type of the rendering; float64 needs JAX's 64-bit "
                            "mode: render inside `with jax.enable_x64(True):`")
    max_pairs: int | None = option(
        None, kind="posint", optional=True,
        doc="how many triangle-pixel pairs stage one tests in one step; it bounds the memory, "
            "about 60 bytes a pair, never the result; none: 2^18 on CPU, 2^22 on GPU")
    coverage: str = option("hard", kind="str", choices=("hard", "smooth"), doc=COVERAGE_DOC)


class JaxRasterizer(Renderer):
    """Depth rasterizer in JAX, on CPU or CUDA, returning JAX arrays.

    **Arguments:**

    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` (default) or ``"float64"`` (needs JAX's 64-bit mode, e.g. inside
      ``with jax.enable_x64(True):``; the global default is left alone).
    - `max_pairs`: the most (triangle, pixel) pairs tested in one step of stage one; it bounds
      the working memory (about 60 bytes a pair), never the result. Default ``2**18`` on CPU,
      ``2**22`` on GPU.
    - `coverage`: ``"hard"`` (default, the paper's: a boolean mask) or ``"smooth"`` (a float
      coverage in [0, 1] blended across silhouette edges, with its cotangent taken by
      :meth:`vjp`; docs/rendering.md).

    Stage one (no gradient) buckets the triangles by the size of their pixel bounding boxes and
    tests each against the pixels of its box only; stage two recomputes each covered pixel's depth
    from its winning triangle, ``z = (n . p0) / (n . r)``, differentiably. Compiled programs are
    cached per input shapes (and per bucket capacities, which are rounded up and reused so that a
    deforming mesh rarely recompiles); nothing of an evaluation is kept: the winning faces travel
    in the residuals of :meth:`forward`, and :meth:`face_ids` returns them on their own.
    """

    framework = "jax"
    extra = "jax"
    devices = ("cpu", "cuda")
    Options = JaxRasterOptions
    coverages = ("hard", "smooth")

    def __init__(self, *, device: str = "cpu", **options: Any):
        super().__init__(device=device, **options)
        from cablegrad.renderers import _jax_raster_impl

        self._impl = _jax_raster_impl.Rasterizer(self.device, self.options.dtype,
                                                 self.options.max_pairs, self.options.coverage)

    def forward(self, vertices, faces, cameras):
        """Render depth and coverage ``(B, V, H, W)`` (see :meth:`cablegrad.Renderer.forward`).

        **Arguments:**

        - `vertices`: ``(B, Nv, 3)`` world positions, numpy, JAX or any DLPack array.
        - `faces`: ``(F, 3)`` integer vertex indices.
        - `cameras`: a :class:`cablegrad.Cameras`.

        **Returns:** ``((depth, mask), residuals)``: JAX arrays on this renderer's device
        (uncovered pixels have depth 0), and what :meth:`vjp` needs of this evaluation.
        """
        return self._impl.forward(vertices, faces, cameras)

    def vjp(self, residuals, d_depth, d_coverage=None):
        """``(B, Nv, 3)`` gradient with respect to the vertices of the forward that returned
        `residuals`, for the upstream gradients `d_depth` and (smooth mode; None: zero)
        `d_coverage`, each ``(B, V, H, W)``.

        The residuals may be used for any number of VJPs, in any order with other forwards'.
        """
        return self._impl.vjp(residuals, d_depth, d_coverage)

    def face_ids(self, vertices, faces, cameras):
        """Stage one only: ``(B, V, H, W)`` int32 index of the visible face, ``-1`` for none
        (arguments as :meth:`forward`)."""
        return self._impl.face_ids(vertices, faces, cameras)
