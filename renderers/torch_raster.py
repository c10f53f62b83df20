"""The ``torch`` renderer: a two-stage hard depth rasterizer in PyTorch (CPU and CUDA).

Importing this module imports no framework; PyTorch is imported when a renderer is built. The
algorithm and its treatment of the near plane are described in ``_torch_raster_impl``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.errors import InputError
from cablegrad.plugin.interfaces import Renderer
from cablegrad.scene.cameras import Cameras

_DTYPES = ("float32", "float64")


class TorchRasterizer(Renderer):
    """Depth images of triangle meshes, differentiable with respect to the vertices.

    **Arguments:**

    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` (default) or ``"float64"``; inputs are converted to it.
    - `max_pairs`: how many (triangle, pixel) candidate pairs stage one tests at once; bounds
      its memory (about 100 bytes a pair) at any resolution. Default ``2**21``.

    Depth is exact for the winning triangle of each pixel, and so is its gradient; the winner
    itself is piecewise constant, so gradients ignore silhouette motion (a documented
    limitation of hard rasterization).
    """

    framework = "torch"
    extra = "torch"
    devices = ("cpu", "cuda")

    def __init__(self, *, device: str = "cpu", dtype: str = "float32",
                 max_pairs: int | None = None, **options: Any):
        super().__init__(device=device, **options)
        if options:
            raise InputError(f"unknown option(s) {sorted(options)} for the torch renderer; it "
                             f"takes dtype and max_pairs")
        try:
            import torch
        except ImportError as e:
            from cablegrad.errors import MissingFrameworkError

            raise MissingFrameworkError(
                "the torch renderer needs PyTorch; install it with "
                "`pip install 'cablegrad[torch]'`") from e
        from cablegrad.renderers import _torch_raster_impl as impl

        if dtype not in _DTYPES:
            raise InputError(f"dtype must be one of {_DTYPES}, got {dtype!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"device {self.device!r} asked for, but PyTorch sees no CUDA "
                             f"device; use device='cpu'")
        if max_pairs is not None and (not isinstance(max_pairs, int) or max_pairs < 1):
            raise InputError(f"max_pairs must be a positive integer, got {max_pairs!r}")
        self._torch = torch
        self._impl = impl
        self.dtype = getattr(torch, dtype)
        self.max_pairs = impl.DEFAULT_MAX_PAIRS if max_pairs is None else max_pairs
        self._last = None

    # -- inputs -----------------------------------------------------------------------------

    def _inputs(self, vertices, faces, cameras):
        if not isinstance(cameras, Cameras):
            raise InputError(f"cameras must be a cablegrad.Cameras (cube_rig or look_at), got "
                             f"{type(cameras).__name__}")
        impl = self._impl
        v = impl.as_tensor(vertices, dtype=self.dtype, device=self.device, name="vertices")
        impl.check_vertices(v)
        f = impl.as_tensor(faces, dtype=None, device=self.device, name="faces")
        f = impl.check_faces(f, v.shape[1])
        return v, f

    # -- the Renderer contract --------------------------------------------------------------

    def forward(self, vertices, faces, cameras: Cameras):
        """Render ``(depth, mask)``, each ``(B, V, H, W)`` torch tensors on the device.

        **Arguments:**

        - `vertices`: ``(B, Nv, 3)`` world positions (numpy or torch; a torch tensor that
          requires grad stays connected to the returned depth).
        - `faces`: ``(F, 3)`` integer vertex indices.
        - `cameras`: :class:`cablegrad.Cameras`.

        **Returns:** depth (float, 0 where uncovered) and mask (bool).
        """
        torch = self._torch
        v, f = self._inputs(vertices, faces, cameras)
        user_graph = v.requires_grad
        with torch.enable_grad():
            if not user_graph:
                v = v.detach().requires_grad_(True)
            tri = self._impl.gather_triangles(self._impl.to_view(v, cameras), f)
            ids = self._impl.winning_faces(tri.detach(), cameras, self.max_pairs)
            depth = self._impl.depth_from_triangles(tri, ids, cameras)
        self._last = (v, depth)
        mask = ids >= 0
        return (depth if user_graph else depth.detach()), mask

    def vjp(self, d_depth):
        """``(B, Nv, 3)`` gradient with respect to the vertices of the last :meth:`forward`."""
        torch = self._torch
        if self._last is None:
            raise InputError("vjp needs a forward pass first; call forward(vertices, faces, "
                             "cameras) before vjp")
        v, depth = self._last
        g = self._impl.as_tensor(d_depth, dtype=self.dtype, device=self.device, name="d_depth")
        if tuple(g.shape) != tuple(depth.shape):
            raise InputError(f"d_depth must have the depth's shape {tuple(depth.shape)}, got "
                             f"{tuple(g.shape)}")
        if not depth.requires_grad:  # nothing covered: the depth is constant
            return torch.zeros_like(v, requires_grad=False)
        (grad,) = torch.autograd.grad(depth, v, g, retain_graph=True, allow_unused=True)
        return torch.zeros_like(v).detach() if grad is None else grad.detach()

    # -- extras: visibility and snapshots ---------------------------------------------------

    def face_ids(self, vertices, faces, cameras: Cameras):
        """Stage one only: ``(B, V, H, W)`` int64 index of the visible face, ``-1`` for none."""
        v, f = self._inputs(vertices, faces, cameras)
        with self._torch.no_grad():
            tri = self._impl.gather_triangles(self._impl.to_view(v, cameras), f)
            return self._impl.winning_faces(tri, cameras, self.max_pairs)

    def shade(self, vertices, faces, cameras: Cameras, face_colors=None) -> np.ndarray:
        """A Lambert-shaded colour image of one mesh, for snapshots.

        **Arguments:**

        - `vertices`: ``(Nv, 3)`` world positions; `faces`: ``(F, 3)``.
        - `cameras`: the views (usually one :func:`cablegrad.look_at` camera).
        - `face_colors`: optional ``(F, 3)`` RGB in [0, 1] per face.

        **Returns:** ``(V, H, W, 3)`` uint8 numpy images (white background).
        """
        from cablegrad.frameworks import to_numpy
        from cablegrad.scene.shading import shade_faces

        verts = np.asarray(to_numpy(vertices), dtype=np.float64)
        if verts.ndim != 2:
            raise InputError(f"shade takes one mesh's vertices (Nv, 3), got {verts.shape}")
        ids = to_numpy(self.face_ids(verts[None], faces, cameras))[0]
        return shade_faces(ids, verts, np.asarray(to_numpy(faces)), cameras, face_colors)
