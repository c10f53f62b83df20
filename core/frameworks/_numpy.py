"""The numpy adapter (also the fallback for anything with ``__array__``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.frameworks._base import FrameworkAdapter


class NumpyAdapter(FrameworkAdapter):
    name = "numpy"
    module = "numpy"

    def is_array(self, x: Any) -> bool:
        return isinstance(x, np.ndarray | np.generic)

    def to_numpy(self, x: Any) -> np.ndarray:
        return np.asarray(x)

    def from_array(self, x, source, device):
        return source.to_numpy(x)

    def take_rows(self, x, index, axis):
        return np.take(x, np.asarray(index), axis=axis)

    def scatter_rows(self, values, index, size, axis):
        shape = list(values.shape)
        shape[axis] = size
        out = np.zeros(shape, dtype=values.dtype)
        out[(slice(None),) * (axis % values.ndim) + (np.asarray(index),)] = values
        return out

    def astype_like(self, x, like):
        return x.astype(like.dtype, copy=False)
