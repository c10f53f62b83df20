"""Smooth coverage shared by both rasterizers: which pixels lie within the soft width of the
robot's silhouette edges, and which edges (no framework; numpy only).

docs/rendering.md describes and argues the method: a soft rasterizer of width ``w`` pixels
over the silhouette edges (edges with one face, or whose two faces face the camera on opposite
sides). Each edge near a pixel, on its outer side, has an opacity ``profile(d)`` of its screen
distance ``d`` (:func:`profile`, a C1 fall from 1 to 0) and the depth of its nearest point; an
uncovered pixel composites all of them, a covered pixel those in front of its hard depth
(occluding contours of the robot over itself), front to back. The loss is then continuous and
piecewise smooth in the vertices.

This module decides (which edges, in which order, without gradient); each rasterizer recomputes
distances, opacities and depths from those records in its own framework, differentiably. Both
use the same records, so they agree.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: The ``coverage`` option's line in the docs (both rasterizers declare it).
COVERAGE_DOC = ("hard: a pixel is covered or not, at its centre (the paper's); smooth: a "
                "fractional coverage across silhouette edges, so the loss is continuous in the "
                "vertices (docs/rendering.md)")
#: The soft width ``w`` of smooth coverage, in pixels: coverage falls from 1 at the outline to
#: 0 at this distance outside it (:func:`profile`).
SOFT_WIDTH = 2.0


def profile(distance, width: float = SOFT_WIDTH):
    """Coverage of an uncovered pixel at `distance` (pixels) from the outline: with
    ``x = 2 d / w``, ``1 - x^2 / 2`` for ``x < 1``, ``(2 - x)^2 / 2`` for ``1 <= x < 2``, else 0.

    Its slope is minus the unit hat function (the linear B-spline on knots 0, 1, 2 for
    ``w = 2``), so coverage is C1 in the distance (meeting the covered pixels' 1 with slope 0),
    and the slopes of pixels one apart sum to 1: the covered area grows at a constant rate as an
    edge moves across the pixel grid, as the exact area would, with no ripple at pixel pitch.
    The price is a bias: the area is the exact one plus about ``w / 2`` pixels along the outline
    (it vanishes as the resolution grows).
    """
    x = np.clip(np.asarray(distance, np.float64) * (2 / width), 0.0, 2.0)
    return np.where(x < 1, 1 - 0.5 * x * x, 0.5 * (2 - x) ** 2)


#: The most silhouette edges one pixel composites (the nearest in the image are kept).
MAX_EDGES = 16


class Records(NamedTuple):
    """The soft pixels of one rasterization: ``P`` pixels, each with up to ``K`` silhouette
    edges sorted front to back (numpy arrays).

    **Fields:**

    - `pixel`: ``(P,)`` flat index ``image * H * W + row * W + col``.
    - `image`: ``(P,)`` its image ``b * V + v``.
    - `covered`: ``(P,)`` whether the hard rasterization covers it.
    - `start`, `end`: ``(P, K)`` vertex indices of its edges, nearest to the camera first.
    - `valid`: ``(P, K)`` which of the ``K`` slots hold an edge.
    - `outer_sign`: ``(P, K)`` +1 or -1: the sign that makes the signed distance from the
      edge's line positive on its outer side (away from its faces).
    """

    pixel: np.ndarray
    image: np.ndarray
    covered: np.ndarray
    start: np.ndarray
    end: np.ndarray
    valid: np.ndarray
    outer_sign: np.ndarray

    @staticmethod
    def empty() -> Records:
        z = np.zeros(0, np.int64)
        e = np.zeros((0, 1), np.int64)
        return Records(z, z, np.zeros(0, bool), e, e, np.zeros((0, 1), bool), np.ones((0, 1)))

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


def find_records(face_ids: np.ndarray, depth: np.ndarray, vertices: np.ndarray,
                 faces: np.ndarray, neighbours: np.ndarray, cameras,
                 width: float = SOFT_WIDTH) -> Records:
    """The soft-coverage records of one hard rasterization.

    A pixel gets the silhouette edges within `width` of its centre on whose outer side it lies
    (away from the edge's faces) and, where the pixel is covered, that are in front of its hard
    depth (an occluding contour of the robot over itself).

    **Arguments:**

    - `face_ids`: ``(B, V, H, W)`` winning face per pixel, ``-1`` where none.
    - `depth`: ``(B, V, H, W)`` hard depth.
    - `vertices`: ``(B, Nv, 3)`` world positions.
    - `faces`: ``(F, 3)`` vertex indices; `neighbours`: their :func:`edge_neighbours`.
    - `cameras`: the :class:`cablegrad.Cameras` (resolution, field of view, near plane).
    - `width`: the soft width in pixels.

    **Returns:** the :class:`Records`. Edges with an end in front of the near plane are left
    out (their projection is unbounded; the interior rigs keep the robot beyond it).
    """
    B, V, H, W = face_ids.shape
    faces = np.asarray(faces, np.int64)
    F = faces.shape[0]
    if F == 0 or B * V == 0:
        return Records.empty()
    n_img = B * V
    # The view transform in float64 here, from the world positions, so that both rasterizers
    # make the same choices from the same vertices; products and sums written out, so that a
    # port to another framework can repeat them bit for bit (the torch renderer's does).
    world = np.asarray(vertices, np.float64)
    rel = world[:, None] - cameras.centers.astype(np.float64)[None, :, None]
    rcol = cameras.rotations.astype(np.float64)[None, :, None]  # [..., j]: column j
    vv = (rcol[..., 0] * rel[..., 0:1] + rcol[..., 1] * rel[..., 1:2]
          + rcol[..., 2] * rel[..., 2:3]).reshape(n_img, -1, 3)
    tri = vv[:, faces]  # (I, F, 3, 3)
    d = tri[:, :, 0] * _cross(tri[:, :, 1], tri[:, :, 2])
    facing = np.sign(d[..., 0] + d[..., 1] + d[..., 2])
    # Silhouette edges: one face, or two faces facing opposite ways. Each edge once.
    f_idx = np.repeat(np.arange(F), 3)
    k_idx = np.tile(np.arange(3), F)
    nb = neighbours.reshape(-1)
    once = (nb < 0) | (f_idx < nb)
    f_idx, k_idx, nb = f_idx[once], k_idx[once], nb[once]
    va = faces[f_idx, (k_idx + 1) % 3]
    vb = faces[f_idx, (k_idx + 2) % 3]
    vc = faces[f_idx, k_idx]  # the face's third corner: its side of the edge
    sil = (nb[None] < 0) | (facing[:, f_idx] != facing[:, np.maximum(nb, 0)])  # (I, E)
    img, e = np.nonzero(sil)
    a, b, c3 = va[e], vb[e], vc[e]
    pa3, pb3, pc3 = vv[img, a], vv[img, b], vv[img, c3]
    near = cameras.near
    front = (pa3[:, 2] >= near) & (pb3[:, 2] >= near) & (pc3[:, 2] >= near)
    img, a, b, pa3, pb3, pc3 = (x[front] for x in (img, a, b, pa3, pb3, pc3))
    if img.size == 0:
        return Records.empty()
    n, t = cameras.resolution, cameras.tan_half_fov
    pa, pb, pc = to_pixels(pa3, n, t), to_pixels(pb3, n, t), to_pixels(pc3, n, t)
    lo = np.floor(np.minimum(pa, pb) - width).clip(0, n - 1).astype(np.int64)
    hi = np.ceil(np.maximum(pa, pb) + width).clip(0, n - 1).astype(np.int64)
    cols, rows = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    area = np.maximum(cols, 0) * np.maximum(rows, 0)
    owner = np.repeat(np.arange(img.size), area)
    if owner.size == 0:
        return Records.empty()
    local = np.arange(owner.size) - np.repeat(np.cumsum(area) - area, area)
    px = np.stack([lo[owner, 0] + local % cols[owner], lo[owner, 1] + local // cols[owner]], -1)
    d, u = point_segment_distance(px.astype(np.float64), pa[owner], pb[owner], parameter=True)
    keep = d < width
    owner, px, d, u = owner[keep], px[keep], d[keep], u[keep]
    # The outer side: the pixel and the edge's face on opposite sides of the edge's line.
    ab = pb[owner] - pa[owner]
    side_p = ab[:, 0] * (px[:, 1] - pa[owner, 1]) - ab[:, 1] * (px[:, 0] - pa[owner, 0])
    side_c = ab[:, 0] * (pc[owner, 1] - pa[owner, 1]) - ab[:, 1] * (pc[owner, 0] - pa[owner, 0])
    ids = face_ids.reshape(n_img, H, W)
    covered = ids[img[owner], px[:, 1], px[:, 0]] >= 0
    z_edge = 1 / ((1 - u) / pa3[owner, 2] + u / pb3[owner, 2])
    z_hard = depth.reshape(n_img, H, W)[img[owner], px[:, 1], px[:, 0]]
    outer = side_p * side_c < 0
    keep = outer & (~covered | (z_edge < z_hard * (1 - 1e-6)))
    sign = np.where(side_c > 0, -1.0, 1.0)  # makes the outer side's line distance positive
    owner, px, z_edge, covered, d, sign = (x[keep] for x in (owner, px, z_edge, covered, d,
                                                             sign))
    if owner.size == 0:
        return Records.empty()
    pixel = (img[owner] * H + px[:, 1]) * W + px[:, 0]

    def grouped(*keys):
        order = np.lexsort(keys)
        first = np.ones(order.size, bool)
        first[1:] = pixel[order][1:] != pixel[order][:-1]
        group = np.cumsum(first) - 1
        return order, group, np.arange(order.size) - np.flatnonzero(first)[group]

    # Each pixel's MAX_EDGES nearest edges (in the image), then sorted front to back.
    order, _, slot = grouped(d, pixel)
    order = order[slot < MAX_EDGES]
    pixel, owner, covered, z_edge, sign = (x[order] for x in (pixel, owner, covered, z_edge,
                                                             sign))
    order, group, slot = grouped(z_edge, pixel)
    pixel, owner, covered, sign = pixel[order], owner[order], covered[order], sign[order]
    P, K = int(group[-1]) + 1, int(slot.max()) + 1
    start, end = np.zeros((P, K), np.int64), np.zeros((P, K), np.int64)
    valid, outer_sign = np.zeros((P, K), bool), np.ones((P, K))
    start[group, slot], end[group, slot], valid[group, slot] = a[owner], b[owner], True
    outer_sign[group, slot] = sign
    heads = slot == 0
    return Records(pixel[heads].astype(np.int64), img[owner[heads]].astype(np.int64),
                   covered[heads], start, end, valid, outer_sign)


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, *,
                           parameter: bool = False):
    """Distance from points ``p`` to segments ``a b`` (all ``(R, 2)``), and with `parameter`
    the nearest point's parameter ``u`` in [0, 1] along each segment."""
    ab = b - a
    den = (ab * ab).sum(-1)
    u = np.clip(((p - a) * ab).sum(-1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    q = a + u[:, None] * ab
    d = np.sqrt(((p - q) ** 2).sum(-1))
    return (d, u) if parameter else d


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
