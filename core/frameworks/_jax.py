"""The JAX adapter."""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.frameworks._base import FrameworkAdapter, device_index


class JaxAdapter(FrameworkAdapter):
    name = "jax"
    module = "jax"

    def is_array(self, x: Any) -> bool:
        jax = self.imported()
        return jax is not None and isinstance(x, jax.Array)

    def to_numpy(self, x):
        return np.asarray(x)

    def from_array(self, x, source, device):
        import jax

        target = jax.devices("cpu" if device == "cpu" else "gpu")[device_index(device)]
        if source is self:
            return jax.device_put(x, target)
        if source.name in ("numpy", "other"):
            return jax.device_put(np.asarray(x), target)
        if source.name == "torch":
            x = x.detach().contiguous()
            if x.device.type == "cpu" and device == "cpu":
                return jax.device_put(x.numpy(), target)
        return jax.device_put(jax.dlpack.from_dlpack(x), target)

    def _index(self, index):
        import jax.numpy as jnp

        return index if self.is_array(index) else jnp.asarray(np.asarray(index))

    def take_rows(self, x, index, axis):
        import jax.numpy as jnp

        return jnp.take(x, self._index(index), axis=axis)

    def scatter_rows(self, values, index, size, axis):
        import jax.numpy as jnp

        shape = list(values.shape)
        shape[axis] = size
        where = (slice(None),) * (axis % values.ndim) + (self._index(index),)
        return jnp.zeros(shape, values.dtype).at[where].set(values)

    def synchronize(self, x):
        x.block_until_ready()

    def device_of(self, x):
        dev = next(iter(x.devices()))
        return "cpu" if dev.platform == "cpu" else f"cuda:{dev.id}"

    def all_finite(self, x):
        import jax.numpy as jnp

        return bool(jnp.all(jnp.isfinite(x)))

    def astype_like(self, x, like):
        return x.astype(like.dtype)
