"""The three stage interfaces every backend implements: Simulator, Renderer, Objective.

Each stage is a differentiable function with a forward pass and a vector-Jacobian product (VJP):

```
p --Simulator--> X --Renderer--> depth images --Objective--> loss
dl/dp <--vjp-- dl/dX <--vjp-- dl/dI <--vjp-- 1
```

Stages are stateless, in the pattern of ``jax.vjp``: ``forward(...)`` returns ``(output,
residuals)``, where `residuals` is whatever the VJP needs (opaque to everyone but the backend),
and ``vjp(residuals, cotangent)`` uses only those. Nothing about an evaluation is kept on the
instance, so one instance serves any number of evaluations in flight (two forwards, then their
VJPs in either order), and one renderer serves every camera rig and the snapshots. Residuals
may be used for any number of VJPs.

Each backend declares its options as a dataclass, ``Options``, whose fields are made by
:func:`cablegrad.settings.option`; the base ``__init__`` checks the keyword options against it
(unknown or ill-typed options are refused there, listing the accepted ones) and stores the
instance as ``self.options``. One name per concept across backends: ``dtype``,
``checkpoint_every`` (steps per checkpoint segment), ``graphs`` (capture work as CUDA graphs),
``max_speed`` (the blow-up guard), ``max_pairs`` (a rasterizer's working-set bound).

The classes here are abstract; concrete backends are final (subclass the abstract class, never a
concrete backend). Each class states its ``framework`` (``"warp"``, ``"torch"``, ``"jax"``,
``"numpy"``, or ``"any"`` for code written against the Python array API), the pip extra that
installs it, and the devices it supports. A backend imports its framework inside ``__init__``,
never at module import, so that listing plugins needs no framework.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from cablegrad.errors import InputError
from cablegrad.settings import NoOptions, parse_options

if TYPE_CHECKING:
    from cablegrad.scene.cameras import Cameras
    from cablegrad.scene.model import Scene


def check_device(cls: type, device: str) -> str:
    """Validate a device string against the devices a backend class supports.

    **Arguments:**

    - `cls`: the backend class (its ``devices`` attribute lists device kinds, e.g. ``("cpu",
      "cuda")``).
    - `device`: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.

    **Returns:** the device string, normalised (``"cuda"`` becomes ``"cuda:0"``).
    """
    if not isinstance(device, str) or not device:
        raise InputError(f"device must be a string such as 'cpu' or 'cuda:0', got {device!r}")
    kind, _, index = device.partition(":")
    if _ and not index.isdigit():
        raise InputError(f"device {device!r}: the part after ':' must be a device number, as "
                         f"in 'cuda:0'")
    if kind not in cls.devices:
        raise InputError(
            f"{cls.__name__} runs on {', '.join(cls.devices)}, not on {device!r}; "
            f"pass device= one of those"
        )
    if kind == "cuda" and ":" not in device:
        device = "cuda:0"
    return device


def _float64(x: Any, expected: str) -> np.ndarray:
    """Any array, list or number as float64 numpy; an InputError saying `expected` if not."""
    from cablegrad.frameworks import to_numpy

    try:
        arr = to_numpy(x)
    except TypeError:  # a list, tuple or number
        arr = x
    try:
        return np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{expected}; got {x!r}") from exc


class Simulator(abc.ABC):
    """A differentiable simulator of the scene's soft robot.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene` to simulate (mesh, material, cables, objects,
      time step and frame times).
    - `device`: where the rollout runs, ``"cpu"`` or ``"cuda:N"`` (see ``devices``).
    - `**options`: the backend's options, checked against its ``Options`` dataclass.

    A rollout starts from the rest shape at rest and integrates the scene's duration with the
    scene's time step. Pull ratios ``p`` are ``(C,)`` (constant in time) or ``(K, C)``
    (keyframes at K evenly spaced times from 0 to the duration, interpolated linearly).

    Memory for a gradient over S steps must not grow like S: backends checkpoint segments and
    recompute them in the backward pass.
    """

    framework: ClassVar[str] = "numpy"
    extra: ClassVar[str | None] = None
    devices: ClassVar[tuple[str, ...]] = ("cpu",)
    #: The physics contract the backend follows: "cablegrad" for docs/physics.md to rounding
    #: (simulators with it must agree with each other), or the engine's own name where its
    #: model differs (its docstring then states how).
    physics: ClassVar[str] = "cablegrad"
    #: The backend's options (a dataclass declared with :func:`cablegrad.settings.option`).
    Options: ClassVar[type] = NoOptions
    #: Whether :meth:`forward_batch` is native (every batch member in one kernel launch or one
    #: tensor operation per step). False: the base class runs the members one by one, and
    #: ``cablegrad plugins`` says so.
    batched: ClassVar[bool] = False

    def __init__(self, scene: Scene, *, device: str = "cpu", **options: Any):
        self.scene = scene
        self.device = check_device(type(self), device)
        self.options = parse_options(type(self).Options, options,
                                     f"the {type(self).__name__} options")

    @property
    def frame_times(self) -> np.ndarray:
        """The times (s) at which :meth:`forward` returns node positions, shape ``(T,)``."""
        return self.scene.simulation.frame_times

    def check_pull_ratios(self, p: Any) -> np.ndarray:
        """Validate pull ratios and return them as a float64 numpy array ``(C,)`` or ``(K, C)``."""

        arr = _float64(p, "pull ratios must be numbers: an array, or a list of numbers (one "
                          "per cable) or of such lists (one per keyframe)")
        n_cables = len(self.scene.cables)
        if arr.ndim not in (1, 2) or arr.shape[-1] != n_cables or (arr.ndim == 2 and
                                                                   arr.shape[0] < 2):
            raise InputError(
                f"pull ratios have shape {arr.shape}; expected ({n_cables},) for constant pull "
                f"ratios or (K, {n_cables}) with K >= 2 keyframes for this scene's {n_cables} "
                f"cable(s)"
            )
        if not np.all(np.isfinite(arr)):
            raise InputError(f"pull ratios must be finite, got {arr.tolist()}")
        if np.any(arr < 0):
            raise InputError(
                f"pull ratios must be >= 0 (a cable can only pull), got {arr.tolist()}; "
                f"clip them at 0"
            )
        return arr

    def check_pull_ratios_batch(self, P: Any) -> np.ndarray:
        """Validate a batch of pull ratios and return them as float64 numpy ``(B, C)`` or
        ``(B, K, C)``, B >= 1 (each member as :meth:`check_pull_ratios` demands)."""

        arr = _float64(P, "batched pull ratios must be numbers: an array (B, C) or (B, K, C)")
        n_cables = len(self.scene.cables)
        if arr.ndim not in (2, 3) or arr.shape[0] < 1:
            raise InputError(
                f"batched pull ratios have shape {arr.shape}; expected (B, {n_cables}) or "
                f"(B, K, {n_cables}) with B >= 1 members (for one member, pass p[None] or use "
                f"forward)")
        for b, member in enumerate(arr):
            try:
                self.check_pull_ratios(member)
            except InputError as exc:
                raise InputError(f"batch member {b}: {exc}") from None
        return arr

    @abc.abstractmethod
    def forward(self, p: Any) -> tuple[Any, Any]:
        """Simulate with pull ratios `p`.

        **Arguments:**

        - `p`: pull ratios, ``(C,)`` or ``(K, C)``, numpy or any DLPack-capable array.

        **Returns:** ``(X, residuals)``: node positions ``X`` at the scene's frame times, shape
        ``(T, N, 3)``, an array of this backend's framework on its device; and the residuals
        :meth:`vjp` needs.
        """

    @abc.abstractmethod
    def vjp(self, residuals: Any, dX: Any) -> Any:
        """The vector-Jacobian product of the forward that returned `residuals`.

        **Arguments:**

        - `residuals`: what :meth:`forward` returned beside ``X``.
        - `dX`: the gradient of a scalar loss with respect to ``X``, shape ``(T, N, 3)``.

        **Returns:** ``dl/dp`` with the shape of the `p` given to that forward.
        """

    def simulate(self, p: Any) -> Any:
        """``X`` alone, for a forward pass whose gradient is not wanted."""
        return self.forward(p)[0]

    def forward_batch(self, P: Any) -> tuple[Any, Any]:
        """Simulate B independent rollouts, one per batch member of `P`.

        **Arguments:**

        - `P`: pull ratios ``(B, C)`` or ``(B, K, C)`` (numpy or any DLPack-capable array).

        **Returns:** ``(X, residuals)``: ``X`` ``(B, T, N, 3)``, member b equal to
        ``forward(P[b])[0]`` (to rounding for a native batch), an array of this backend's
        framework; and the residuals :meth:`vjp_batch` needs. This default runs the members
        one by one; backends with ``batched = True`` override it.
        """
        from cablegrad.frameworks import stack

        P = self.check_pull_ratios_batch(P)
        members = [self.forward(p) for p in P]
        return stack([X for X, _ in members]), LoopedResiduals([r for _, r in members],
                                                                 tuple(P.shape))

    def vjp_batch(self, residuals: Any, dX: Any) -> Any:
        """The vector-Jacobian product of the :meth:`forward_batch` that returned `residuals`.

        **Arguments:**

        - `residuals`: what :meth:`forward_batch` returned beside ``X``.
        - `dX`: ``(B, T, N, 3)``, the gradient of a sum of per-member losses with respect to
          ``X``.

        **Returns:** ``dl/dP`` with the shape of the `P` given to that forward, member b equal
        to ``vjp`` of member b.
        """
        from cablegrad.frameworks import stack

        if not isinstance(residuals, LoopedResiduals):
            raise InputError(f"residuals must be what forward_batch(P) returned beside X, got "
                             f"{type(residuals).__name__}")
        if len(dX) != len(residuals.members):
            raise InputError(f"dX has {len(dX)} batch members; the forward had "
                             f"{len(residuals.members)}")
        return stack([self.vjp(r, dX[b]) for b, r in enumerate(residuals.members)])


@dataclass(frozen=True)
class LoopedResiduals:
    """The residuals of a batch run member by member (the default
    :meth:`Simulator.forward_batch`): each member's own residuals and the batch's shape."""

    members: list
    p_shape: tuple


class Renderer(abc.ABC):
    """A differentiable depth rasterizer.

    **Arguments:**

    - `device`: ``"cpu"`` or ``"cuda:N"`` (see ``devices``).
    - `**options`: the backend's options, checked against its ``Options`` dataclass.

    Depth is the view-space z of the nearest surface along each pixel's ray (perspective
    correct), with a boolean mask of covered pixels; uncovered pixels hold depth 0. There is no
    back-face culling: interior cameras look at the inside of closed meshes.
    """

    framework: ClassVar[str] = "numpy"
    extra: ClassVar[str | None] = None
    devices: ClassVar[tuple[str, ...]] = ("cpu",)
    #: The backend's options (a dataclass declared with :func:`cablegrad.settings.option`).
    Options: ClassVar[type] = NoOptions
    #: The coverage modes it renders: ``("hard",)``, a boolean mask only; or ``("hard",
    #: "smooth")``, also fractional coverage (docs/rendering.md), chosen by an option
    #: ``coverage`` with these choices and default ``"hard"``. A scene asking for a mode the
    #: renderer lacks is refused (docs/plugins.md, the renderer contract).
    coverages: ClassVar[tuple[str, ...]] = ("hard",)

    def __init__(self, *, device: str = "cpu", **options: Any):
        self.device = check_device(type(self), device)
        self.options = parse_options(type(self).Options, options,
                                     f"the {type(self).__name__} options")

    @abc.abstractmethod
    def forward(self, vertices: Any, faces: Any, cameras: Cameras) -> tuple[tuple[Any, Any], Any]:
        """Render depth images of a batch of meshes sharing one face list.

        **Arguments:**

        - `vertices`: ``(B, Nv, 3)`` vertex positions in world coordinates (metres).
        - `faces`: ``(F, 3)`` integer vertex indices.
        - `cameras`: a :class:`cablegrad.Cameras` with ``V`` views of one resolution.

        **Returns:** ``((depth, mask), residuals)``: ``(B, V, H, W)`` float depth and
        ``(B, V, H, W)`` coverage (boolean; or a float fraction in [0, 1] in a smooth-coverage
        mode), arrays of this backend's framework; and the residuals :meth:`vjp` needs.
        """

    @abc.abstractmethod
    def vjp(self, residuals: Any, d_depth: Any, d_coverage: Any = None) -> Any:
        """The vector-Jacobian product of the forward that returned `residuals`.

        **Arguments:**

        - `residuals`: what :meth:`forward` returned beside the images.
        - `d_depth`: ``(B, V, H, W)`` gradient of a scalar with respect to the depth.
        - `d_coverage`: ``(B, V, H, W)`` gradient with respect to the coverage, for a renderer
          whose coverage is fractional (smooth coverage, docs/rendering.md); None where the
          coverage is boolean or the scalar does not depend on it. A renderer with boolean
          coverage only may leave this argument out of its signature.

        **Returns:** ``(B, Nv, 3)`` gradient with respect to the vertices.
        """

    def render(self, vertices: Any, faces: Any, cameras: Cameras) -> tuple[Any, Any]:
        """``(depth, mask)`` alone, for a forward pass whose gradient is not wanted."""
        return self.forward(vertices, faces, cameras)[0]


@dataclass
class ObjectImages:
    """The depth images an objective sees for one scene object's interior camera rig.

    **Fields:**

    - `name`, `role`: the object's name and role (``"target"`` or ``"obstacle"``).
    - `robot_depth`, `robot_mask`: ``(T, V, H, W)`` the robot's depth and coverage per frame.
    - `object_depth`, `object_mask`: ``(V, H, W)`` the object's own depth and coverage (the object
      does not move, so one set serves every frame).
    """

    name: str
    role: str
    robot_depth: Any
    robot_mask: Any
    object_depth: Any
    object_mask: Any


class Objective(abc.ABC):
    """A scalar loss on depth images, with an explicit VJP.

    **Arguments:**

    - `**options`: the objective's options (e.g. ``alpha`` for ``combined``), checked against
      its ``Options`` dataclass.
    """

    framework: ClassVar[str] = "any"
    extra: ClassVar[str | None] = None
    devices: ClassVar[tuple[str, ...]] = ("cpu", "cuda")
    #: The objective's options (a dataclass declared with :func:`cablegrad.settings.option`).
    Options: ClassVar[type] = NoOptions

    def __init__(self, **options: Any):
        self.options = parse_options(type(self).Options, options,
                                     f"the {getattr(type(self), 'name', type(self).__name__)!r} "
                                     f"objective's options")

    @abc.abstractmethod
    def forward(self, images: Mapping[str, ObjectImages]) -> tuple[Any, Any]:
        """The loss.

        **Arguments:**

        - `images`: ``{object name: ObjectImages}`` for every object with a camera rig.

        **Returns:** ``(loss, residuals)``: a scalar (0-d array of the images' framework) and
        the residuals :meth:`vjp` needs.
        """

    @abc.abstractmethod
    def vjp(self, residuals: Any, g: Any = 1.0) -> dict[str, Any]:
        """The gradient of ``g * loss`` with respect to each object's ``robot_depth``, for the
        forward that returned `residuals`.

        **Returns:** ``{object name: (T, V, H, W) array}`` (objects left out have zero
        gradient).
        """

    def coverage_vjp(self, residuals: Any, g: Any = 1.0) -> dict[str, Any]:
        """The gradient of ``g * loss`` with respect to each object's robot coverage (the
        ``robot_mask`` when it is a float fraction), for the forward that returned
        `residuals`.

        **Returns:** ``{object name: (T, V, H, W) array}``; empty (the default) where the loss
        does not depend on the coverage, as with boolean coverage.
        """
        return {}

    def loss(self, images: Mapping[str, ObjectImages]) -> Any:
        """The loss alone, for a forward pass whose gradient is not wanted."""
        return self.forward(images)[0]
