"""The ``torch`` renderer: a two-stage hard depth rasterizer in PyTorch (CPU and CUDA).

Importing this module imports no framework; PyTorch is imported when a renderer is built. The
algorithm, its treatment of the near plane and what makes it fast are described in
``_torch_raster_impl``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from cablegrad.errors import InputError
from cablegrad.plugin.interfaces import Renderer
from cablegrad.renderers._coverage import COVERAGE_DOC
from cablegrad.scene.cameras import Cameras
from cablegrad.settings import option


@dataclass(frozen=True)
class TorchRasterOptions:
    """The options of the ``torch`` renderer."""

    dtype: str = option("float32", kind="str", choices=("float32", "float64"),
                        doc="floating-point type of the rendering; inputs are converted to it")
    max_pairs: int | None = option(
        None, kind="posint", optional=True,
        doc="how many triangle-pixel pairs stage one tests at once; it bounds the memory, about "
            "100 bytes a pair, never the result; none: 2^21")
    coverage: str = option("hard", kind="str", choices=("hard", "smooth"),
                           doc=COVERAGE_DOC)


class _Residuals(NamedTuple):
    """What :meth:`TorchRasterizer.vjp` needs of one forward: the vertices the depth was
    computed from (a tensor requiring grad), that depth and (smooth mode) the coverage, with
    their autograd graph (coverage None in hard mode)."""

    vertices: Any
    depth: Any
    coverage: Any = None


class TorchRasterizer(Renderer):
    """Depth images of triangle meshes, differentiable with respect to the vertices.

    **Arguments:**

    - `device`: ``"cpu"`` or ``"cuda:N"``.
    - `dtype`: ``"float32"`` (default) or ``"float64"``; inputs are converted to it.
    - `max_pairs`: how many (triangle, pixel) candidate pairs stage one tests at once; bounds
      its memory (about 100 bytes a pair) at any resolution. Default ``2**21``.
    - `coverage`: ``"hard"`` (default, the paper's) or ``"smooth"`` (docs/rendering.md).

    Depth is exact for the winning triangle of each pixel, and so is its gradient. In hard mode
    the mask is boolean and the winner piecewise constant, so gradients ignore silhouette motion;
    in smooth mode the mask is a float coverage in [0, 1], blended across silhouette edges
    (:mod:`cablegrad.renderers._coverage`; the records are found on the device, with the
    numpy reference's arithmetic), and :meth:`vjp` takes its cotangent too. The renderer keeps
    nothing of an evaluation: each :meth:`forward` returns the residuals its :meth:`vjp` needs
    (the depth's autograd graph), so one instance serves any number of rigs and evaluations in
    flight. It does keep caches of pure functions of its inputs (the checked device copy of
    the last few face lists and their silhouette edges, the cameras' device tensors), which
    never change a result.

    All frames of the batch and all views are rendered by one set of tensor operations.
    """

    framework = "torch"
    extra = "torch"
    devices = ("cpu", "cuda")
    Options = TorchRasterOptions
    coverages = ("hard", "smooth")

    def __init__(self, *, device: str = "cpu", **options: Any):
        super().__init__(device=device, **options)
        try:
            import torch
        except ImportError as e:
            from cablegrad.errors import MissingFrameworkError

            raise MissingFrameworkError(
                "the torch renderer needs PyTorch; install it with "
                "`pip install 'cablegrad[torch]'`") from e
        from cablegrad.renderers import _torch_raster_impl as impl

        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError(f"device {self.device!r} asked for, but PyTorch sees no CUDA "
                             f"device; use device='cpu'")
        self._torch = torch
        self._impl = impl
        self._dtype = getattr(torch, self.options.dtype)
        self._max_pairs = (impl.DEFAULT_MAX_PAIRS if self.options.max_pairs is None
                           else self.options.max_pairs)
        self._smooth = self.options.coverage == "smooth"
        self._faces = _FaceCache()

    # -- inputs -----------------------------------------------------------------------------

    def _inputs(self, vertices, faces, cameras):
        if not isinstance(cameras, Cameras):
            raise InputError(f"cameras must be a cablegrad.Cameras (cube_rig or look_at), got "
                             f"{type(cameras).__name__}")
        impl = self._impl
        v = impl.as_tensor(vertices, dtype=self._dtype, device=self.device, name="vertices")
        impl.check_vertices(v)
        return v, self._faces.faces(faces, v.shape[1], self.device)

    def _stage_one(self, v, f, cameras):
        """View-space vertices ``(B, V, Nv, 3)``, corners ``(3, 3, B V F)`` (differentiable
        where `v` is) and the stage-one ``(covered, index)``, each ``(B V, H W)``."""
        impl = self._impl
        view = impl.to_view(v, cameras)
        corners = impl.corner_columns(view, f)
        images = v.shape[0] * cameras.num_views
        keys = impl.nearest_keys(corners.detach(), images, cameras, self._max_pairs)
        covered, index = impl.decode_keys(keys.reshape(images, -1), cameras)
        return view, corners, covered, index

    # -- the Renderer contract --------------------------------------------------------------

    def forward(self, vertices, faces, cameras: Cameras):
        """Render ``(depth, mask)``, each ``(B, V, H, W)`` torch tensors on the device.

        **Arguments:**

        - `vertices`: ``(B, Nv, 3)`` world positions (numpy or torch; a torch tensor that
          requires grad stays connected to the returned depth).
        - `faces`: ``(F, 3)`` integer vertex indices.
        - `cameras`: :class:`cablegrad.Cameras`.

        **Returns:** ``((depth, mask), residuals)``: depth (float, 0 where uncovered) and mask
        (bool in hard mode, float coverage in smooth mode), and what :meth:`vjp` needs of this
        evaluation.
        """
        torch = self._torch
        impl = self._impl
        v, f = self._inputs(vertices, faces, cameras)
        user_graph = v.requires_grad
        shape = (v.shape[0], cameras.num_views, cameras.resolution, cameras.resolution)
        with torch.enable_grad():
            if not user_graph:
                v = v.detach().requires_grad_(True)
            view, corners, covered, index = self._stage_one(v, f, cameras)
            depth = impl.depth_of_winners(corners, index, cameras)
            mask = covered.reshape(shape)
            if self._smooth:
                from cablegrad.renderers._coverage import SOFT_WIDTH

                image = torch.arange(index.shape[0], device=index.device)[:, None]
                seen = torch.where(covered, index.long() - image * f.shape[0], -1)
                soft = impl.find_soft(covered.reshape(depth.shape), depth.detach(), v, f,
                                            self._faces.edges(faces, v.shape[1], self.device),
                                            cameras, SOFT_WIDTH, seen)
                depth, coverage = impl.smooth_coverage(view, depth.reshape(shape), mask,
                                                       soft, cameras, SOFT_WIDTH)
                out = ((depth, coverage) if user_graph else
                       (depth.detach(), coverage.detach()))
                return out, _Residuals(v, depth, coverage)
            depth = depth.reshape(shape)
        return (depth if user_graph else depth.detach(), mask), _Residuals(v, depth)

    def vjp(self, residuals, d_depth, d_coverage=None):
        """``(B, Nv, 3)`` gradient with respect to the vertices of the forward that returned
        `residuals`, for the upstream gradients `d_depth` and (smooth mode; None: zero)
        `d_coverage`, each ``(B, V, H, W)``.

        The residuals may be used for any number of VJPs, in any order with other forwards'.
        """
        torch = self._torch
        if not isinstance(residuals, _Residuals):
            raise InputError(f"vjp takes the residuals that forward returned (call "
                             f"(depth, mask), residuals = renderer.forward(vertices, faces, "
                             f"cameras), then vjp(residuals, d_depth)), got "
                             f"{type(residuals).__name__}")
        v, depth, coverage = residuals
        outputs, grads = [], []
        for name, out, cot in (("d_depth", depth, d_depth),
                               ("d_coverage", coverage, d_coverage)):
            if cot is None:
                continue
            if name == "d_coverage" and coverage is None:
                raise InputError("d_coverage is given but this renderer's coverage is hard "
                                 "(boolean, no gradient); pass coverage='smooth' or leave "
                                 "d_coverage out")
            g = self._impl.as_tensor(cot, dtype=self._dtype, device=self.device, name=name)
            if tuple(g.shape) != tuple(depth.shape):
                raise InputError(f"{name} must have the depth's shape {tuple(depth.shape)}, "
                                 f"got {tuple(g.shape)}")
            outputs.append(out)
            grads.append(g)
        if not any(o.requires_grad for o in outputs):  # nothing covered: constant images
            return torch.zeros_like(v, requires_grad=False)
        keep = [i for i, o in enumerate(outputs) if o.requires_grad]
        # retain_graph: the residuals serve any number of VJPs.
        (grad,) = torch.autograd.grad([outputs[i] for i in keep], v, [grads[i] for i in keep],
                                      retain_graph=True, allow_unused=True)
        return torch.zeros_like(v).detach() if grad is None else grad.detach()

    # -- extras: visibility and snapshots ---------------------------------------------------

    def face_ids(self, vertices, faces, cameras: Cameras):
        """Stage one only: ``(B, V, H, W)`` int64 index of the visible face, ``-1`` for none."""
        v, f = self._inputs(vertices, faces, cameras)
        with self._torch.no_grad():
            _, _, covered, index = self._stage_one(v, f, cameras)
            image = self._torch.arange(covered.shape[0], device=index.device)[:, None]
            ids = self._torch.where(covered, index - image * f.shape[0], -1)
        return ids.reshape(v.shape[0], cameras.num_views, cameras.resolution,
                           cameras.resolution)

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


class _FaceCache:
    """The validated device copy of the last few face lists, with their silhouette edges once
    smooth coverage asks (a cache of pure functions of the faces, which never changes a
    result): a torch tensor is known by identity and version (the cache holds it, so its
    identity is not reused), anything else by its contents. Checking a face list on the
    device and copying one there each wait for the device; with the cache, a render of the
    same faces does neither."""

    def __init__(self, size: int = 8):
        self._size = size
        self._store: dict = {}

    def _entry(self, faces, num_vertices: int, device: str) -> dict:
        from cablegrad.renderers import _torch_raster_impl as impl

        torch = impl.torch
        if isinstance(faces, torch.Tensor):
            key = ("tensor", id(faces), faces._version, num_vertices, device)
        else:
            from cablegrad.frameworks import to_numpy

            try:
                data = np.ascontiguousarray(to_numpy(faces))
            except (TypeError, ValueError) as e:
                raise InputError(f"faces must be an array (numpy or torch), got "
                                 f"{type(faces).__name__}") from e
            key = ("array", data.shape, data.dtype.str, data.tobytes(), num_vertices, device)
        got = self._store.get(key)
        if got is None:
            # Checked where the faces are (a host array on the host), then moved.
            local = impl.as_tensor(faces, dtype=None, device=None, name="faces")
            local = impl.check_faces(local, num_vertices)
            if len(self._store) >= self._size:
                self._store.pop(next(iter(self._store)))
            # Holding `faces` keeps its id from being reused while the entry lives.
            got = self._store[key] = {"held": faces, "faces": local.to(device), "edges": None}
        return got

    def faces(self, faces, num_vertices: int, device: str):
        """`faces` as validated ``(F, 3)`` int64 on `device` (InputError if they are not)."""
        return self._entry(faces, num_vertices, device)["faces"]

    def edges(self, faces, num_vertices: int, device: str):
        """The :class:`~cablegrad.renderers._torch_raster_impl.SilhouetteEdges` of `faces`."""
        from cablegrad.renderers._torch_raster_impl import SilhouetteEdges

        entry = self._entry(faces, num_vertices, device)
        if entry["edges"] is None:
            entry["edges"] = SilhouetteEdges.of(entry["faces"].cpu().numpy(), device)
        return entry["edges"]
