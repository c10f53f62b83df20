"""Independent numpy references the conformance kit checks backends against."""

from __future__ import annotations

import numpy as np

from cablegrad.scene.cameras import Cameras


def ray_cast_depth(vertices, faces, cameras: Cameras, *, chunk: int = 256):
    """Depth images by brute-force ray casting (Moller-Trumbore), every ray against every
    triangle, in float64 numpy: the reference a renderer's depth is compared with.

    **Arguments:**

    - `vertices`: ``(Nv, 3)`` world positions of one mesh.
    - `faces`: ``(F, 3)`` vertex indices.
    - `cameras`: the :class:`cablegrad.Cameras` to render from.
    - `chunk`: rays intersected at once (bounds the memory to about ``chunk * F * 100`` bytes).

    **Returns:** ``(depth, mask, margin)``, each ``(V, H, W)``: the view-space depth of the
    nearest hit with ``near <= z <= far`` (0 where nothing is hit), whether anything is hit, and
    the hit's distance to its triangle's edge in barycentric units (a pixel whose margin is
    about 0 lies on an edge, where coverage may legitimately go either way).
    """
    view = cameras.world_to_view(np.asarray(vertices, dtype=np.float64))  # (V, Nv, 3)
    rays = cameras.pixel_rays().reshape(-1, 3)
    f = np.asarray(faces)
    depth = np.full((cameras.num_views, len(rays)), np.inf)
    margin = np.zeros_like(depth)
    for k in range(cameras.num_views):
        tri = view[k][f]
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        for lo in range(0, len(rays), chunk):
            # Rays start at the camera centre, the view-space origin, so s = origin - v0 = -v0;
            # with forward component 1 the ray parameter t is the view-space depth.
            r = rays[lo:lo + chunk, None, :]
            p = np.cross(r, e2[None])
            det = np.einsum("fk,rfk->rf", e1, p)
            ok = np.abs(det) > 1e-30
            inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
            s = -v0[None]
            u = np.einsum("rfk,rfk->rf", s, p) * inv
            q = np.cross(s, e1[None])
            w = np.einsum("rfk,rfk->rf", r, q) * inv
            t = np.einsum("fk,rfk->rf", e2, q) * inv
            m = np.minimum(np.minimum(u, w), 1 - u - w)
            hit = ok & (m >= 0) & (t >= cameras.near) & (t <= cameras.far)
            t = np.where(hit, t, np.inf)
            best = t.argmin(1)
            rows = np.arange(len(r))
            depth[k, lo:lo + chunk] = t[rows, best]
            margin[k, lo:lo + chunk] = np.abs(m[rows, best])
    n = cameras.resolution
    mask = np.isfinite(depth)
    return (np.where(mask, depth, 0).reshape(-1, n, n), mask.reshape(-1, n, n),
            margin.reshape(-1, n, n))
