"""The NVIDIA Warp adapter (rows are gathered and scattered through numpy: Warp arrays only
cross to other frameworks, they are not computed on here)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.frameworks._base import FrameworkAdapter


class WarpAdapter(FrameworkAdapter):
    name = "warp"
    module = "warp"

    def is_array(self, x: Any) -> bool:
        wp = self.imported()
        return wp is not None and isinstance(x, wp.array)

    def to_numpy(self, x):
        return x.numpy()

    def from_array(self, x, source, device):
        import warp as wp

        if source is self:
            return x.to(device)
        if source.name == "numpy":
            return wp.array(np.ascontiguousarray(x), device=device)
        if source.name == "torch":
            return wp.from_torch(x.detach().contiguous().to(device))
        return wp.from_dlpack(x)

    def from_numpy(self, x, device):
        import warp as wp

        return wp.array(np.ascontiguousarray(x), device=device)

    def concat(self, arrays, axis):
        return self.from_numpy(np.concatenate([a.numpy() for a in arrays], axis=axis),
                               self.device_of(arrays[0]))

    def stack(self, arrays):
        return self.from_numpy(np.stack([a.numpy() for a in arrays]), self.device_of(arrays[0]))

    def synchronize(self, x):
        import warp as wp

        wp.synchronize_device(x.device)

    def device_of(self, x):
        return "cpu" if not x.device.is_cuda else f"cuda:{x.device.ordinal}"
