"""Arrays across frameworks: one small adapter per framework, importing each only when used.

Each framework cablegrad hands arrays between (numpy, PyTorch, JAX, Warp) has one adapter in
this package (einops' ``_backends`` pattern): :class:`~cablegrad.frameworks._base.
FrameworkAdapter` lists what an adapter does (to and from numpy, DLPack hand-over, gathering
and scattering rows, synchronising, finiteness, dtype casts), and the functions below dispatch
on the array's framework. A new framework is one adapter module registered in
:data:`ADAPTERS`. An adapter never imports its framework to recognise an array: an array of a
framework that has not been imported cannot exist.
"""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

from cablegrad.frameworks._base import ADAPTERS, FrameworkAdapter
from cablegrad.frameworks._jax import JaxAdapter
from cablegrad.frameworks._numpy import NumpyAdapter
from cablegrad.frameworks._torch import TorchAdapter
from cablegrad.frameworks._warp import WarpAdapter


class _OtherAdapter(NumpyAdapter):
    """Any other array with ``__array__`` or ``__dlpack__``: read through numpy."""

    name = "other"

    def is_array(self, x: Any) -> bool:
        return hasattr(x, "__dlpack__") or hasattr(x, "__array__")

    def from_array(self, x, source, device):
        raise ValueError("arrays are handed to numpy, torch, jax or warp, not to 'other'")


for _adapter in (NumpyAdapter(), TorchAdapter(), JaxAdapter(), WarpAdapter()):
    ADAPTERS[_adapter.name] = _adapter
_OTHER = _OtherAdapter()

#: The frameworks arrays can be handed to.
FRAMEWORKS = tuple(ADAPTERS)

#: What a plugin's ``framework`` needs importable: "any" is code written against the Python
#: array API, which needs only array-api-compat.
_MODULES = {"any": "array_api_compat"}


def adapter(framework: str) -> FrameworkAdapter:
    """The adapter of `framework` (``"numpy"``, ``"torch"``, ``"jax"`` or ``"warp"``)."""
    try:
        return ADAPTERS[framework]
    except KeyError:
        raise ValueError(f"framework {framework!r} is not one of {', '.join(FRAMEWORKS)}") \
            from None


def adapter_of(x: Any) -> FrameworkAdapter:
    """The adapter of the framework `x` belongs to (never imports a framework)."""
    for a in ADAPTERS.values():
        if a.is_array(x):
            return a
    if _OTHER.is_array(x):
        return _OTHER
    raise TypeError(f"expected an array (numpy or DLPack-capable), got {type(x).__name__}")


def framework_available(framework: str) -> bool:
    """Whether a framework's Python package can be imported here, without importing it."""
    module = ADAPTERS[framework].module if framework in ADAPTERS else \
        _MODULES.get(framework, framework)
    return importlib.util.find_spec(module) is not None


def cuda_available() -> bool:
    """Whether a CUDA device can be used here, asked of PyTorch, else of Warp (this imports
    whichever of them is installed, unlike :func:`framework_available`)."""
    if importlib.util.find_spec("torch") is not None:
        import torch

        if torch.cuda.is_available():
            return True
    if importlib.util.find_spec("warp") is not None:
        from cablegrad.frameworks._warp import quiet_warp

        return quiet_warp().is_cuda_available()
    return False


def framework_of(x: Any) -> str:
    """The framework an array belongs to: ``"numpy"``, ``"torch"``, ``"jax"``, ``"warp"`` (or
    ``"other"`` for another array with ``__array__``/``__dlpack__``)."""
    return adapter_of(x).name


def to_numpy(x: Any) -> np.ndarray:
    """Any supported array as a numpy array (a copy from GPU memory, a view where possible)."""
    return adapter_of(x).to_numpy(x)


def to_framework(x: Any, framework: str, device: str = "cpu") -> Any:
    """Hand an array to `framework` on `device`, through DLPack where both sides support it.

    **Arguments:**

    - `x`: a numpy, torch, jax or warp array (or anything with ``__dlpack__``).
    - `framework`: the framework the result belongs to.
    - `device`: ``"cpu"`` or ``"cuda"`` / ``"cuda:N"``.

    **Returns:** the array in the target framework; no copy when source and target share a device.
    """
    target = adapter(framework)
    return target.from_array(x, adapter_of(x), device)


def take_rows(x: Any, index: Any, axis: int = 1) -> Any:
    """Gather ``x[..., index, ...]`` along `axis`, staying in `x`'s framework and on its device.

    **Arguments:**

    - `x`: an array of any supported framework.
    - `index`: integer indices (numpy, or an array of `x`'s framework on its device).
    - `axis`: the axis to gather along.

    **Returns:** an array of `x`'s framework.
    """
    return adapter_of(x).take_rows(x, index, axis)


def scatter_rows(values: Any, index: Any, size: int, axis: int = 1) -> Any:
    """The transpose of :func:`take_rows` for unique indices: a zero array with ``size`` rows
    along `axis` whose rows `index` hold `values`.

    **Returns:** an array of `values`' framework on its device.
    """
    return adapter_of(values).scatter_rows(values, index, size, axis)


def stack(arrays: list) -> Any:
    """Arrays of one framework and shape stacked along a new leading axis (in their framework,
    on their device)."""
    return adapter_of(arrays[0]).stack(list(arrays))


def synchronize(x: Any) -> None:
    """Wait until the computation producing `x` has finished (for honest per-stage timings on
    asynchronous devices). A no-op for numpy."""
    adapter_of(x).synchronize(x)


def device_of(x: Any) -> str:
    """``"cpu"`` or ``"cuda:N"`` for an array of any supported framework."""
    return adapter_of(x).device_of(x)


def all_finite(x: Any) -> bool:
    """Whether every element of `x` is finite (computed in `x`'s framework, on its device)."""
    return adapter_of(x).all_finite(x)


def astype_like(x: Any, like: Any) -> Any:
    """`x` cast to the dtype of `like` (both of one framework; unchanged where they match)."""
    if getattr(x, "dtype", None) == getattr(like, "dtype", None):
        return x
    return adapter_of(x).astype_like(x, like)


__all__ = ["ADAPTERS", "FRAMEWORKS", "FrameworkAdapter", "adapter", "adapter_of", "all_finite",
           "astype_like", "cuda_available", "device_of", "framework_available", "framework_of",
           "scatter_rows", "stack", "synchronize", "take_rows", "to_framework", "to_numpy"]
