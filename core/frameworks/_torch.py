"""The PyTorch adapter."""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.frameworks._base import FrameworkAdapter


class TorchAdapter(FrameworkAdapter):
    name = "torch"
    module = "torch"

    def is_array(self, x: Any) -> bool:
        torch = self.imported()
        return torch is not None and isinstance(x, torch.Tensor)

    def to_numpy(self, x):
        return x.detach().cpu().numpy()

    def from_array(self, x, source, device):
        import torch

        if source is self:
            return x.to(device)
        if source.name == "numpy" or (source.name == "warp" and device == "cpu"
                                      and not x.device.is_cuda):
            return torch.from_numpy(np.ascontiguousarray(source.to_numpy(x))).to(device)
        return torch.utils.dlpack.from_dlpack(x).to(device)

    def _index(self, index, like):
        import torch

        idx = index if isinstance(index, torch.Tensor) else torch.as_tensor(np.asarray(index))
        return idx.to(device=like.device, dtype=torch.long)

    def take_rows(self, x, index, axis):
        import torch

        return torch.index_select(x, axis, self._index(index, x))

    def scatter_rows(self, values, index, size, axis):
        import torch

        shape = list(values.shape)
        shape[axis] = size
        out = torch.zeros(shape, dtype=values.dtype, device=values.device)
        return out.index_copy_(axis, self._index(index, values), values)

    def synchronize(self, x):
        import torch

        if x.device.type == "cuda":
            torch.cuda.synchronize(x.device)

    def device_of(self, x):
        return "cpu" if x.device.type == "cpu" else f"cuda:{x.device.index or 0}"

    def all_finite(self, x):
        import torch

        return bool(torch.isfinite(x).all())

    def astype_like(self, x, like):
        return x.to(like.dtype)
