"""The NVIDIA Warp adapter (rows are gathered and scattered through numpy: Warp arrays only
cross to other frameworks, they are not computed on here)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cablegrad.frameworks._base import FrameworkAdapter

#: Whether Warp may print its initialisation banner, module-load lines and the native CUDA
#: driver warning (``cablegrad --verbose`` sets it; a user reads them as errors otherwise).
VERBOSE = False
#: What Warp's native library writes to stderr when it finds no CUDA driver (a CPU machine).
_DRIVER_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"


def quiet_warp():
    """Import and initialise Warp, quietly unless :data:`VERBOSE`.

    Every module of cablegrad that uses Warp gets it from here before it defines a kernel, so
    the banner Warp prints at its initialisation and the driver warning its native library
    writes to file descriptor 2 (on a machine without a GPU) stay out of normal output. Other
    lines written to stderr meanwhile are passed on.

    **Returns:** the ``warp`` module.
    """
    import warp as wp

    if VERBOSE:
        return wp
    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.10: a log level (config.quiet is gone)
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    else:  # pragma: no cover - older Warp
        wp.config.quiet = True
    from warp._src import context

    if getattr(context, "runtime", None) is not None:
        return wp
    import os
    import sys
    import tempfile

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no file descriptors (an embedded interpreter)
        wp.init()
        return wp
    with tempfile.TemporaryFile() as caught:
        try:
            os.dup2(caught.fileno(), 2)
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        other = [line for line in caught.read().decode(errors="replace").splitlines(True)
                 if not line.startswith(_DRIVER_WARNING)]
    if other:
        sys.stderr.write("".join(other))
    return wp


class WarpAdapter(FrameworkAdapter):
    name = "warp"
    module = "warp"

    def is_array(self, x: Any) -> bool:
        wp = self.imported()
        return wp is not None and isinstance(x, wp.array)

    def to_numpy(self, x):
        return x.numpy()

    def from_array(self, x, source, device):
        wp = quiet_warp()

        if source is self:
            return x.to(device)
        if source.name == "numpy":
            return wp.array(np.ascontiguousarray(x), device=device)
        if source.name == "torch":
            return wp.from_torch(x.detach().contiguous().to(device))
        return wp.from_dlpack(x)

    def from_numpy(self, x, device):
        wp = quiet_warp()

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
