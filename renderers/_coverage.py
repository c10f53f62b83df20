"""Smooth coverage shared by both rasterizers: which uncovered pixels lie within the soft
width of the robot's outline, and which silhouette edge is nearest (no framework; numpy only).

docs/rendering.md argues the method. In short, a one-sided soft rasterizer: a pixel whose centre
the mesh covers keeps coverage 1 and its exact depth; an uncovered pixel whose centre lies at
screen distance ``d < w`` pixels from the projected mesh gets coverage ``1 - d / w`` and the
depth of the mesh at the nearest point. The projected mesh's outline lies on *silhouette
edges* (edges with one face, or whose two faces face the camera on opposite sides), so the
distance from an uncovered pixel to the mesh is its distance to the nearest silhouette edge,
a continuous function of the vertices (a minimum of point-to-segment distances), zero where the
pixel becomes covered; the nearest point's depth there is the depth the pixel then gets. So
coverage, depth times coverage, and the loss are continuous and piecewise smooth.

This module decides (which edge is nearest to which pixel, without gradient); each rasterizer
recomputes the distance and depth from those records in its own framework, differentiably. Both
use the same records, so they agree.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: The ``coverage`` option's line in the docs (both rasterizers declare it).
COVERAGE_DOC = ("hard: a pixel is covered or not, at its centre (the paper's); smooth: a "
                "fractional coverage across silhouette edges, so the loss is continuous in the "
                "vertices (docs/rendering.md)")
#: The soft width ``w`` of smooth coverage, in pixels: coverage falls linearly from 1 at the
#: outline to 0 at this distance outside it.
SOFT_WIDTH = 1.0


class Records(NamedTuple):
    """The softly covered pixels of one rasterization: ``R`` records (numpy arrays of length R).

    **Fields:**

    - `pixel`: flat index ``image * H * W + row * W + col`` of an uncovered pixel within the soft
      width of the outline.
    - `image`: its image ``b * V + v``.
    - `start`, `end`: vertex indices of its nearest silhouette edge.
    """

    pixel: np.ndarray
    image: np.ndarray
    start: np.ndarray
    end: np.ndarray

    @staticmethod
    def empty() -> Records:
        z = np.zeros(0, np.int64)
        return Records(z, z, z, z)

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.pixel.shape[0])


def edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """``(F, 3)`` the face across each edge of each face (edge k joins corners k+1 and k+2),
    ``-1`` for a boundary edge (an edge with more than two faces takes one of the others)."""
    faces = np.asarray(faces, np.int64)
    F = faces.shape[0]
    a = faces[:, [1, 2, 0]].reshape(-1)
    b = faces[:, [2, 0, 1]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * (int(faces.max(initial=0)) + 1) + hi
    order = np.argsort(key, kind="stable")
    sk = key[order]
    out = np.full(3 * F, -1, np.int64)
    same_next = np.zeros(3 * F, bool)
    same_next[:-1] = sk[1:] == sk[:-1]
    i = np.nonzero(same_next)[0]  # entries order[i], order[i + 1] share an edge
    out[order[i]] = order[i + 1] // 3
    out[order[i + 1]] = order[i] // 3
    return out.reshape(F, 3)


def _cross(a, b):
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def to_pixels(view_points: np.ndarray, resolution: int, tan_half_fov: float) -> np.ndarray:
    """``(..., 2)`` (column, row) pixel coordinates of view-space points (pixel centres are at
    integers, as ``Cameras.pixel_rays``)."""
    x, y, z = view_points[..., 0], view_points[..., 1], view_points[..., 2]
    half = resolution / 2
    return np.stack([(x / z / tan_half_fov + 1) * half - 0.5,
                     (1 - y / z / tan_half_fov) * half - 0.5], axis=-1)


def find_records(face_ids: np.ndarray, view_vertices: np.ndarray, faces: np.ndarray,
                 neighbours: np.ndarray, cameras, width: float = SOFT_WIDTH) -> Records:
    """The soft-coverage records of one hard rasterization.

    **Arguments:**

    - `face_ids`: ``(B, V, H, W)`` winning face per pixel, ``-1`` where none.
    - `view_vertices`: ``(B, V, Nv, 3)`` view-space vertices.
    - `faces`: ``(F, 3)`` vertex indices; `neighbours`: their :func:`edge_neighbours`.
    - `cameras`: the :class:`cablegrad.Cameras` (resolution, field of view, near plane).
    - `width`: the soft width in pixels.

    **Returns:** the :class:`Records`: each uncovered pixel within `width` of a silhouette edge,
    with the nearest one. Edges with an end in front of the near plane are left out (their
    projection is unbounded; the interior rigs keep the robot beyond it).
    """
    B, V, H, W = face_ids.shape
    faces = np.asarray(faces, np.int64)
    F = faces.shape[0]
    if F == 0 or B * V == 0:
        return Records.empty()
    n_img = B * V
    vv = view_vertices.reshape(n_img, -1, 3).astype(np.float64)
    tri = vv[:, faces]  # (I, F, 3, 3)
    facing = np.sign(np.einsum("ifk,ifk->if", tri[:, :, 0],
                               _cross(tri[:, :, 1], tri[:, :, 2])))
    # Silhouette edges: one face, or two faces facing opposite ways. Each edge once.
    f_idx = np.repeat(np.arange(F), 3)
    k_idx = np.tile(np.arange(3), F)
    nb = neighbours.reshape(-1)
    once = (nb < 0) | (f_idx < nb)
    f_idx, k_idx, nb = f_idx[once], k_idx[once], nb[once]
    va = faces[f_idx, (k_idx + 1) % 3]
    vb = faces[f_idx, (k_idx + 2) % 3]
    sil = (nb[None] < 0) | (facing[:, f_idx] != facing[:, np.maximum(nb, 0)])  # (I, E)
    img, e = np.nonzero(sil)
    a, b = va[e], vb[e]
    pa3, pb3 = vv[img, a], vv[img, b]
    front = (pa3[:, 2] >= cameras.near) & (pb3[:, 2] >= cameras.near)
    img, a, b, pa3, pb3 = img[front], a[front], b[front], pa3[front], pb3[front]
    if img.size == 0:
        return Records.empty()
    n, t = cameras.resolution, cameras.tan_half_fov
    pa, pb = to_pixels(pa3, n, t), to_pixels(pb3, n, t)
    lo = np.floor(np.minimum(pa, pb) - width).clip(0, n - 1).astype(np.int64)
    hi = np.ceil(np.maximum(pa, pb) + width).clip(0, n - 1).astype(np.int64)
    lo = np.where(np.isfinite(pa).all(1, keepdims=True), lo, 0)
    hi = np.where(np.isfinite(pa).all(1, keepdims=True), hi, -1)
    cols, rows = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    area = np.maximum(cols, 0) * np.maximum(rows, 0)
    owner = np.repeat(np.arange(img.size), area)
    if owner.size == 0:
        return Records.empty()
    local = np.arange(owner.size) - np.repeat(np.cumsum(area) - area, area)
    pc = lo[owner, 0] + local % cols[owner]
    pr = lo[owner, 1] + local // cols[owner]
    ids = face_ids.reshape(n_img, H, W)
    keep = ids[img[owner], pr, pc] < 0
    owner, pc, pr = owner[keep], pc[keep], pr[keep]
    d = point_segment_distance(np.stack([pc, pr], -1).astype(np.float64), pa[owner], pb[owner])
    near = d < width
    owner, pc, pr, d = owner[near], pc[near], pr[near], d[near]
    pixel = (img[owner] * H + pr) * W + pc
    # The nearest edge per pixel: sort by (pixel, distance) and keep each pixel's first.
    order = np.lexsort((d, pixel))
    pixel, owner = pixel[order], owner[order]
    first = np.ones(pixel.size, bool)
    first[1:] = pixel[1:] != pixel[:-1]
    pixel, owner = pixel[first], owner[first]
    return Records(pixel.astype(np.int64), img[owner].astype(np.int64), a[owner], b[owner])


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` to segments ``a b`` (all ``(R, 2)``)."""
    ab = b - a
    den = (ab * ab).sum(-1)
    u = np.clip(((p - a) * ab).sum(-1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    q = a + u[:, None] * ab
    return np.sqrt(((p - q) ** 2).sum(-1))


class NeighbourCache:
    """The :func:`edge_neighbours` of the last few face lists (a cache of a pure function of
    the faces, which never changes a result)."""

    def __init__(self, size: int = 8):
        self._size = size
        self._store: dict[tuple, np.ndarray] = {}

    def __call__(self, faces: np.ndarray) -> np.ndarray:
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        key = (faces.shape, hash(faces.tobytes()))
        got = self._store.get(key)
        if got is None:
            if len(self._store) >= self._size:
                self._store.pop(next(iter(self._store)))
            got = self._store[key] = edge_neighbours(faces)
        return got
