"""Smooth coverage shared by both rasterizers: which pixels lie within the soft width of the
robot's silhouette edges, and which edges (no framework; numpy only).

docs/rendering.md describes and argues the method: a soft rasterizer of width ``w`` pixels
over half-edges (a mesh edge seen from one of its faces, the inner one) whose inner face faces
the camera and whose outer face faces away or is thin. Each such half-edge near a pixel, on its
outer side, has an opacity ``s profile(d)`` of its screen distance ``d`` (:func:`profile`, a
C1 fall from 1 to 0), with the weight ``s = (1 - thinness(inner)) thinness(outer)``
(:func:`thinness`: how far a face is turned away, continuous as it turns edge-on), and the
depth of its nearest point; an uncovered pixel composites all of them, a covered pixel those
in front of its hard depth (occluding contours of the robot over itself), front to back. The
loss is then continuous in the vertices, also where a face turns edge-on (the outline moving
from its far edge to its near one), with the limits docs/rendering.md lists.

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


#: Faces whose projected height (smallest, in pixels) is below this count as partly turned
#: away in the depth compositing (:func:`thinness`): as a face turns edge-on, the outline moves
#: from its far edge to its near one, and this hands the depth over continuously.
THIN_HEIGHT = 1.0


def thinness(height, thin: float = THIN_HEIGHT):
    """How far a face counts as turned away: 1 for a face facing away (``height <= 0``), 0 for
    one facing the camera at least `thin` pixels high, linear between."""
    return np.clip(1 - np.asarray(height, np.float64) / thin, 0.0, 1.0)


class Records(NamedTuple):
    """The soft pixels of one rasterization: ``P`` pixels, each with up to ``K`` half-edges
    sorted front to back (numpy arrays).

    A half-edge is a mesh edge seen from one of its faces (the *inner* face; the other is the
    *outer* face, none for a boundary edge): it stands for the outline the edge makes when the
    inner face faces the camera and the outer one does not, and it weighs
    ``(1 - thinness(inner)) thinness(outer)`` (1 for a boundary edge).

    **Fields:**

    - `pixel`: ``(P,)`` flat index ``image * H * W + row * W + col``.
    - `image`: ``(P,)`` its image ``b * V + v``.
    - `covered`: ``(P,)`` whether the hard rasterization covers it.
    - `start`, `end`: ``(P, K)`` vertex indices of its half-edges, nearest to the camera first.
    - `inner`: ``(P, K)`` the inner face's third corner; `outer`: the outer face's third
      corner, ``-1`` for a boundary edge, ``CLIP_LINE`` (-2) for a near-plane clip line: the
      segment where a face with corners on both sides of the near plane crosses it (the end
      of its drawn part, an outline of weight 1 whichever way the face faces); its face is
      ``(inner, start, end)`` with ``inner`` the corner alone on its side, and its ends lie on
      the edges ``inner start`` and ``inner end`` (:func:`segment_ends`).
    - `valid`: ``(P, K)`` which of the ``K`` slots hold a half-edge.
    - `outer_sign`: ``(P, K)`` +1 or -1: the sign that makes the signed distance from the
      edge's line positive on its outer side (away from its inner face).
    - `orientation`: +1 or -1, the sign that makes :func:`face_heights` positive for the faces
      the pixels see (the mesh's faces may be oriented outward or inward).
    """

    pixel: np.ndarray
    image: np.ndarray
    covered: np.ndarray
    start: np.ndarray
    end: np.ndarray
    inner: np.ndarray
    outer: np.ndarray
    valid: np.ndarray
    outer_sign: np.ndarray
    orientation: np.ndarray

    @staticmethod
    def empty() -> Records:
        z = np.zeros(0, np.int64)
        e = np.zeros((0, 1), np.int64)
        return Records(z, z, np.zeros(0, bool), e, e, e, e, np.zeros((0, 1), bool),
                       np.ones((0, 1)), np.float64(1.0))

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.pixel.shape[0])


def corner_triple_product(tri):
    """``v0 . (v1 x v2)`` of each triangle's view-space corners ``tri`` (..., 3, 3), written
    with indexing and arithmetic only so numpy and torch arrays give the same bits."""
    return (tri[..., 0, 0] * (tri[..., 1, 1] * tri[..., 2, 2] - tri[..., 1, 2] * tri[..., 2, 1])
            + tri[..., 0, 1] * (tri[..., 1, 2] * tri[..., 2, 0] - tri[..., 1, 0] * tri[..., 2, 2])
            + tri[..., 0, 2] * (tri[..., 1, 0] * tri[..., 2, 1] - tri[..., 1, 1] * tri[..., 2, 0]))


#: ``Records.outer`` of a near-plane clip line (see :class:`Records`).
CLIP_LINE = -2


def toward_near(p, q, move, near: float, where=np.where):
    """``p`` moved along the segment ``p q`` to ``z = near`` where `move` (``(...,)`` bool) or
    where ``p`` is in front of the near plane, else ``p`` itself (view-space points
    ``(..., 3)``). Written with `where` and arithmetic only, so that numpy, torch and jax
    arrays give the same bits (pass ``torch.where`` or ``jnp.where``)."""
    zp, zq = p[..., 2], q[..., 2]
    den = zq - zp
    s = where(move | (zp < near), (near - zp) / where(den != 0, den, 1.0), 0.0)
    return p + s[..., None] * (q - p)


def segment_ends(va, vb, vc, clip, near: float, where=np.where):
    """The view-space ends of each record's segment: a half-edge ``va vb`` with an end in
    front of the near plane moved along the edge to ``z = near``; for a clip line (`clip`),
    where the inner face's edges from its lone corner ``vc`` to ``va`` and to ``vb`` cross
    ``z = near``. Both ends lie at ``z >= near`` (up to rounding)."""
    qa = toward_near(where(clip[..., None], vc, va), where(clip[..., None], va, vb), clip, near,
                     where)
    qb = toward_near(where(clip[..., None], vc, vb), where(clip[..., None], vb, va), clip, near,
                     where)
    return qa, qb


def face_heights(pixels: np.ndarray) -> np.ndarray:
    """Signed smallest height (pixels) of projected triangles ``(..., 3, 2)``: twice the area
    over the longest side, of the sign of ``v0 . (v1 x v2)`` of their view-space corners."""
    p0, p1, p2 = pixels[..., 0, :], pixels[..., 1, :], pixels[..., 2, :]
    a, b = p1 - p0, p2 - p0
    area2 = a[..., 1] * b[..., 0] - a[..., 0] * b[..., 1]
    sides = [p1 - p0, p2 - p1, p0 - p2]
    longest = np.maximum(np.maximum(*(np.sqrt((s * s).sum(-1)) for s in sides[:2])),
                         np.sqrt((sides[2] * sides[2]).sum(-1)))
    return area2 / np.where(longest > 0, longest, 1.0)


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


def to_pixels(view_points: np.ndarray, resolution: int, tan_half_fov: float) -> np.ndarray:
    """``(..., 2)`` (column, row) pixel coordinates of view-space points (pixel centres are at
    integers, as ``Cameras.pixel_rays``)."""
    x, y, z = view_points[..., 0], view_points[..., 1], view_points[..., 2]
    half = resolution / 2
    return np.stack([(x / z / tan_half_fov + 1) * half - 0.5,
                     (1 - y / z / tan_half_fov) * half - 0.5], axis=-1)


def half_edges(faces: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """``(4, 3 F)`` every half-edge of the faces: its start and end vertex, its inner face's
    third corner and its outer face's third corner (``-1`` for a boundary edge); half-edge
    ``3 f + k`` is face ``f``'s edge opposite corner ``k``."""
    faces = np.asarray(faces, np.int64)
    F = faces.shape[0]
    start = faces[:, [1, 2, 0]].reshape(-1)
    end = faces[:, [2, 0, 1]].reshape(-1)
    inner = faces.reshape(-1)
    nb = np.asarray(neighbours, np.int64).reshape(-1)
    across = faces[np.maximum(nb, 0)].sum(1) - start - end
    outer = np.where(nb >= 0, across, -1)
    return np.stack([start, end, inner, outer]) if F else np.zeros((4, 0), np.int64)


def find_records(face_ids: np.ndarray, depth: np.ndarray, vertices: np.ndarray,
                 faces: np.ndarray, neighbours: np.ndarray, cameras,
                 width: float = SOFT_WIDTH) -> Records:
    """The soft-coverage records of one hard rasterization.

    A pixel gets the half-edges within `width` of its centre whose inner face faces the camera
    and whose outer face is thin or faces away (:func:`thinness` above 0, or none), on whose
    outer side it lies (away from the inner face) and, where the pixel is covered, that are in
    front of its hard depth (an occluding contour of the robot over itself). Every such
    half-edge is kept (no cap: a cut by rank would change the set discretely).

    **Arguments:**

    - `face_ids`: ``(B, V, H, W)`` winning face per pixel, ``-1`` where none.
    - `depth`: ``(B, V, H, W)`` hard depth.
    - `vertices`: ``(B, Nv, 3)`` world positions.
    - `faces`: ``(F, 3)`` vertex indices; `neighbours`: their :func:`edge_neighbours`.
    - `cameras`: the :class:`cablegrad.Cameras` (resolution, field of view, near plane).
    - `width`: the soft width in pixels.

    **Returns:** the :class:`Records`. Where the near plane cuts the mesh, what is drawn ends
    there: a half-edge with an end in front of it is cut at it, a half-edge with both ends in
    front of it is left out, and each face that it cuts adds its clip line
    (``outer = CLIP_LINE``), so coverage and depth stay continuous as the robot passes through
    the near plane.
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
    n, t = cameras.resolution, cameras.tan_half_fov
    with np.errstate(divide="ignore", invalid="ignore"):  # corners behind the camera
        pix = to_pixels(vv, n, t)  # (I, Nv, 2)
        height = face_heights(pix[:, faces])  # (I, F)
    # A face reaching in front of the near plane has no bounded projection: it counts as seen
    # well or facing away by the sign of v0 . (v1 x v2) (negative: facing the camera).
    tri = vv[:, faces]  # (I, F, 3, 3)
    det = corner_triple_product(tri)
    in_front = (tri[..., 2] >= cameras.near).all(-1)
    # The mesh's orientation (outward or inward faces): for a closed mesh from its signed
    # volume (sum of det, 6 V: a face facing a camera outside has det of the other sign),
    # which holds also where the near plane cuts a hole and the pixels see its inside;
    # otherwise from the faces the pixels see.
    ids = face_ids.reshape(n_img, -1)
    seen = np.take_along_axis(np.where(in_front, np.sign(det), 0.0), np.maximum(ids, 0), 1)
    if (np.asarray(neighbours) >= 0).all():
        orientation = -1.0 if det[0].sum() > 0 else 1.0
    else:
        orientation = 1.0 if (seen * (ids >= 0)).sum() >= 0 else -1.0
    height = np.where(in_front, orientation * height,
                      np.where(det * orientation > 0, np.inf, -1.0))
    start, end, inner, outer = half_edges(faces, neighbours)
    face = np.repeat(np.arange(F), 3)
    across = np.repeat(np.asarray(neighbours, np.int64).reshape(-1)[None], n_img, 0)
    h_outer = np.where(across >= 0, height[np.arange(n_img)[:, None], np.maximum(across, 0)],
                       -1.0)
    near = cameras.near
    ahead = vv[..., 2] >= near  # (I, Nv)
    # A half-edge with an end in front of the near plane is cut there (segment_ends).
    ok = ahead[:, start] | ahead[:, end]
    cand = ok & (height[:, face] > 0) & (h_outer < THIN_HEIGHT)  # (I, 3F)
    img, e = np.nonzero(cand)
    a, b, c3, o3 = start[e], end[e], inner[e], outer[e]
    # Near-plane clip lines: a face with corners on both sides of the near plane is cut there,
    # and the cut is an outline of what is drawn (the hard rasterizer draws z >= near only),
    # whichever way the face faces (through the hole the near plane cuts, the pixels see the
    # mesh's inside), and nothing drawn lies in front of it: record it as a half-edge of
    # weight 1 (inner = the corner alone on its side).
    front = ~ahead[:, faces]  # (I, F, 3)
    n_front = front.sum(-1)
    ci, cf = np.nonzero((n_front > 0) & (n_front < 3))
    lone = np.where(n_front[ci, cf] == 1, np.argmax(front[ci, cf], -1),
                    np.argmin(front[ci, cf], -1))
    cut = faces[cf]
    rows = np.arange(cf.size)
    img = np.concatenate([img, ci])
    a = np.concatenate([a, cut[rows, (lone + 1) % 3]])
    b = np.concatenate([b, cut[rows, (lone + 2) % 3]])
    c3 = np.concatenate([c3, cut[rows, lone]])
    o3 = np.concatenate([o3, np.full(cf.size, CLIP_LINE, np.int64)])
    if img.size == 0:
        return Records.empty()
    clip = o3 == CLIP_LINE
    va, vb, vc = vv[img, a], vv[img, b], vv[img, c3]
    qa, qb = segment_ends(va, vb, vc, clip, near)
    pa, pb = to_pixels(qa, n, t), to_pixels(qb, n, t)
    # The inner face's side of the segment: a point of the face's drawn part off it (the
    # third corner; where that is in front of the near plane, the point towards it halfway
    # from the segment's middle to the near plane; for a clip line whose lone corner is in
    # front, the middle of the other two).
    mid = 0.5 * (qa + qb)
    corner = np.where(clip[:, None] & (vc[:, 2] < near)[:, None], 0.5 * (va + vb), vc)
    s = (0.5 * (mid[:, 2] - near)) / np.maximum(mid[:, 2] - corner[:, 2], 1e-300)
    pc = to_pixels(np.where((corner[:, 2] >= near)[:, None], corner,
                            mid + s[:, None] * (corner - mid)), n, t)
    za, zb = qa[:, 2], qb[:, 2]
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
    # The outer side: the pixel and the inner face on opposite sides of the edge's line.
    ab = pb[owner] - pa[owner]
    side_p = ab[:, 0] * (px[:, 1] - pa[owner, 1]) - ab[:, 1] * (px[:, 0] - pa[owner, 0])
    side_c = ab[:, 0] * (pc[owner, 1] - pa[owner, 1]) - ab[:, 1] * (pc[owner, 0] - pa[owner, 0])
    ids = face_ids.reshape(n_img, H, W)
    covered = ids[img[owner], px[:, 1], px[:, 0]] >= 0
    z_edge = 1 / ((1 - u) / za[owner] + u / zb[owner])
    z_hard = depth.reshape(n_img, H, W)[img[owner], px[:, 1], px[:, 0]]
    outer_side = side_p * side_c < 0
    keep = outer_side & (~covered | (z_edge < z_hard * (1 - 1e-6)))
    sign = np.where(side_c > 0, -1.0, 1.0)  # makes the outer side's line distance positive
    owner, px, z_edge, covered, sign = (x[keep] for x in (owner, px, z_edge, covered, sign))
    if owner.size == 0:
        return Records.empty()
    pixel = (img[owner] * H + px[:, 1]) * W + px[:, 0]
    # Per pixel, sorted front to back (ties in half-edge order).
    order = np.lexsort((z_edge, pixel))
    pixel, owner, covered, sign = pixel[order], owner[order], covered[order], sign[order]
    first = np.ones(order.size, bool)
    first[1:] = pixel[1:] != pixel[:-1]
    group = np.cumsum(first) - 1
    slot = np.arange(order.size) - np.flatnonzero(first)[group]
    P, K = int(group[-1]) + 1, int(slot.max()) + 1
    table = np.zeros((4, P, K), np.int64)
    table[:, group, slot] = np.stack([a[owner], b[owner], c3[owner], o3[owner]])
    valid, outer_sign = np.zeros((P, K), bool), np.ones((P, K))
    valid[group, slot] = True
    outer_sign[group, slot] = sign
    return Records(pixel[first].astype(np.int64), img[owner[first]].astype(np.int64),
                   covered[first], *table, valid, outer_sign, np.float64(orientation))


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
