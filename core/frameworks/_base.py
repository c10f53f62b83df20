"""The interface of a framework adapter (einops' ``_backends`` pattern): everything cablegrad
needs to do with one framework's arrays, in one small class per framework."""

from __future__ import annotations

import sys
from typing import Any, ClassVar

import numpy as np


class FrameworkAdapter:
    """Array operations of one framework, importing it only when an array of it is seen or one
    is asked for.

    Subclasses set `name` (the ``framework`` string plugins declare) and `module` (what to
    import), and implement the methods below. Arrays handed to :meth:`from_array` may belong to
    any framework; the others receive arrays of this adapter's own framework.
    """

    name: ClassVar[str]
    module: ClassVar[str]

    def imported(self) -> Any | None:
        """The framework's module if it has been imported already (never imports it)."""
        return sys.modules.get(self.module)

    def is_array(self, x: Any) -> bool:
        """Whether `x` is an array of this framework."""
        raise NotImplementedError

    def to_numpy(self, x: Any) -> np.ndarray:
        """`x` as numpy (a copy from device memory, a view where possible)."""
        raise NotImplementedError

    def from_array(self, x: Any, source: FrameworkAdapter, device: str) -> Any:
        """An array of any framework (its adapter `source`) as this framework's, on `device`,
        through DLPack where both sides allow it (no copy on a shared device)."""
        raise NotImplementedError

    def take_rows(self, x: Any, index: Any, axis: int) -> Any:
        """``x[..., index, ...]`` along `axis`."""
        return self.from_numpy(np.take(self.to_numpy(x), np.asarray(index), axis=axis),
                               self.device_of(x))

    def scatter_rows(self, values: Any, index: Any, size: int, axis: int) -> Any:
        """A zero array with `size` rows along `axis` whose rows `index` (unique) hold
        `values`: the transpose of :meth:`take_rows`."""
        v = self.to_numpy(values)
        shape = list(v.shape)
        shape[axis] = size
        out = np.zeros(shape, dtype=v.dtype)
        out[(slice(None),) * (axis % v.ndim) + (np.asarray(index),)] = v
        return self.from_numpy(out, self.device_of(values))

    def from_numpy(self, x: np.ndarray, device: str) -> Any:
        """A numpy array as this framework's, on `device`."""
        return self.from_array(x, ADAPTERS["numpy"], device)

    def synchronize(self, x: Any) -> None:
        """Wait for the computation producing `x` (honest timings on asynchronous devices)."""

    def device_of(self, x: Any) -> str:
        """``"cpu"`` or ``"cuda:N"``."""
        return "cpu"

    def all_finite(self, x: Any) -> bool:
        """Whether every element of `x` is finite."""
        return bool(np.all(np.isfinite(self.to_numpy(x))))

    def astype_like(self, x: Any, like: Any) -> Any:
        """`x` cast to the dtype of `like` (both of this framework)."""
        return x

    def concat(self, arrays: list, axis: int) -> Any:
        """`arrays` (of this framework) joined along `axis`, through the Python array API."""
        import array_api_compat

        return array_api_compat.array_namespace(*arrays).concat(arrays, axis=axis)


    def stack(self, arrays: list) -> Any:
        """`arrays` (of this framework, one shape) stacked along a new leading axis."""
        import array_api_compat

        return array_api_compat.array_namespace(*arrays).stack(arrays, axis=0)


#: name -> adapter, filled by the adapter modules (see cablegrad.frameworks).
ADAPTERS: dict[str, FrameworkAdapter] = {}


def device_index(device: str) -> int:
    """N of ``"cuda:N"`` (0 for ``"cuda"`` or ``"cpu"``)."""
    return int(device.split(":")[1]) if ":" in device else 0
