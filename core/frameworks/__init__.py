"""Moving arrays between frameworks through DLPack, importing each framework only when used."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

FRAMEWORKS = ("numpy", "torch", "jax", "warp")


def framework_of(x: Any) -> str:
    """The framework an array belongs to: ``"numpy"``, ``"torch"``, ``"jax"`` or ``"warp"``.

    Looks only at modules already imported, so it never imports a framework itself.
    """
    if isinstance(x, np.ndarray | np.generic):
        return "numpy"
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        return "torch"
    jax = sys.modules.get("jax")
    if jax is not None and isinstance(x, jax.Array):
        return "jax"
    wp = sys.modules.get("warp")
    if wp is not None and isinstance(x, wp.array):
        return "warp"
    if hasattr(x, "__dlpack__") or hasattr(x, "__array__"):
        return "other"
    raise TypeError(f"expected an array (numpy or DLPack-capable), got {type(x).__name__}")


def to_numpy(x: Any) -> np.ndarray:
    """Any supported array as a numpy array (a copy from GPU memory, a view where possible)."""
    kind = framework_of(x)
    if kind == "numpy":
        return np.asarray(x)
    if kind == "torch":
        return x.detach().cpu().numpy()
    if kind == "warp":
        return x.numpy()
    return np.asarray(x)


def to_framework(x: Any, framework: str, device: str = "cpu") -> Any:
    """Hand an array to `framework` on `device`, through DLPack where both sides support it.

    **Arguments:**

    - `x`: a numpy, torch, jax or warp array (or anything with ``__dlpack__``).
    - `framework`: the framework the result belongs to.
    - `device`: ``"cpu"`` or ``"cuda"`` / ``"cuda:N"``.

    **Returns:** the array in the target framework; no copy when source and target share a device.
    """
    source = framework_of(x)
    if framework == "numpy":
        return to_numpy(x)
    on_cpu = device == "cpu"
    if framework == "torch":
        import torch

        if source == "torch":
            return x.to(device)
        if source == "numpy" or (source == "warp" and on_cpu and not x.device.is_cuda):
            return torch.from_numpy(np.ascontiguousarray(to_numpy(x))).to(device)
        return torch.utils.dlpack.from_dlpack(x).to(device)
    if framework == "jax":
        import jax

        target = jax.devices("cpu" if on_cpu else "gpu")[_index(device)]
        if source == "jax":
            return jax.device_put(x, target)
        if source in ("numpy", "other"):
            return jax.device_put(np.asarray(x), target)
        if source == "torch":
            x = x.detach().contiguous()
            if x.device.type == "cpu" and on_cpu:
                return jax.device_put(x.numpy(), target)
        return jax.device_put(jax.dlpack.from_dlpack(x), target)
    if framework == "warp":
        import warp as wp

        if source == "warp":
            return x.to(device)
        if source == "numpy":
            return wp.array(np.ascontiguousarray(x), device=device)
        if source == "torch":
            return wp.from_torch(x.detach().contiguous().to(device))
        return wp.from_dlpack(x)
    raise ValueError(f"framework {framework!r} is not one of {', '.join(FRAMEWORKS)}")


def _index(device: str) -> int:
    return int(device.split(":")[1]) if ":" in device else 0


def take_rows(x: Any, index: Any, axis: int = 1) -> Any:
    """Gather ``x[..., index, ...]`` along `axis`, staying in `x`'s framework (and on its device).

    **Arguments:**

    - `x`: a numpy, torch or jax array (others go through numpy).
    - `index`: integer indices (numpy, or an array of `x`'s framework on its device).
    - `axis`: the axis to gather along.

    **Returns:** an array of `x`'s framework.
    """
    kind = framework_of(x)
    if kind == "numpy":
        return np.take(x, to_numpy(index), axis=axis)
    if kind == "torch":
        import torch

        idx = index if isinstance(index, torch.Tensor) else torch.as_tensor(np.asarray(index))
        return torch.index_select(x, axis, idx.to(device=x.device, dtype=torch.long))
    if kind == "jax":
        import jax.numpy as jnp

        return jnp.take(x, index if framework_of(index) == "jax" else jnp.asarray(index),
                        axis=axis)
    return to_framework(np.take(to_numpy(x), to_numpy(index), axis=axis), kind,
                        device_of(x))


def scatter_rows(values: Any, index: Any, size: int, axis: int = 1) -> Any:
    """The transpose of :func:`take_rows` for unique indices: a zero array with ``size`` rows
    along `axis` whose rows `index` hold `values`.

    **Arguments:**

    - `values`: a numpy, torch or jax array (others go through numpy).
    - `index`: unique integer indices, one per row of `values` along `axis`.
    - `size`: the length of the result along `axis`.

    **Returns:** an array of `values`' framework on its device.
    """
    kind = framework_of(values)
    if kind == "torch":
        import torch

        idx = index if isinstance(index, torch.Tensor) else torch.as_tensor(np.asarray(index))
        shape = list(values.shape)
        shape[axis] = size
        out = torch.zeros(shape, dtype=values.dtype, device=values.device)
        return out.index_copy_(axis, idx.to(device=values.device, dtype=torch.long), values)
    if kind == "jax":
        import jax.numpy as jnp

        shape = list(values.shape)
        shape[axis] = size
        where = (slice(None),) * (axis % values.ndim) + (jnp.asarray(index),)
        return jnp.zeros(shape, values.dtype).at[where].set(values)
    v = to_numpy(values)
    shape = list(v.shape)
    shape[axis] = size
    out = np.zeros(shape, dtype=v.dtype)
    out[(slice(None),) * (axis % v.ndim) + (to_numpy(index),)] = v
    return out if kind == "numpy" else to_framework(out, kind, device_of(values))


def synchronize(x: Any) -> None:
    """Wait until the computation producing `x` has finished (for honest per-stage timings on
    asynchronous devices). A no-op for numpy."""
    kind = framework_of(x)
    if kind == "torch":
        import torch

        if x.device.type == "cuda":
            torch.cuda.synchronize(x.device)
    elif kind == "jax":
        x.block_until_ready()
    elif kind == "warp":
        import warp as wp

        wp.synchronize_device(x.device)


def device_of(x: Any) -> str:
    """``"cpu"`` or ``"cuda:N"`` for an array of any supported framework."""
    kind = framework_of(x)
    if kind == "torch":
        return "cpu" if x.device.type == "cpu" else f"cuda:{x.device.index or 0}"
    if kind == "jax":
        dev = next(iter(x.devices()))
        return "cpu" if dev.platform == "cpu" else f"cuda:{dev.id}"
    if kind == "warp":
        return "cpu" if not x.device.is_cuda else f"cuda:{x.device.ordinal}"
    return "cpu"
