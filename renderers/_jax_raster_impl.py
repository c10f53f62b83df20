"""JAX code of the ``jax`` depth rasterizer (imported only when a :class:`JaxRasterizer` is built).

Two stages, as in the PyTorch rasterizer (cablegrad.renderers._torch_raster_impl):

1. **Visibility, no gradient.** Every (mesh, view, triangle) gets the pixel bounding box of its part
   in front of the near plane (the triangle clipped at ``z = near`` and projected); the box is cut
   into square tiles of ``tile x tile`` pixels. The (triangle, tile) pairs form one bucket whose
   fixed capacity comes from a short host-side count, rounded up (and reused while it suffices) so
   that nearby counts share one compiled program. A ``lax.scan`` over chunks of at most
   ``max_pairs`` (triangle, pixel) pairs tests each triangle against its tiles' pixels only,
   so memory stays bounded at any resolution and the work follows the triangles' screen area. A
   pixel is inside a triangle when the camera ray through its centre crosses it (Plucker edge
   tests against the view-space vertices), which handles triangles that cross the near plane or
   the camera plane without clipping them; there is no culling. One scatter-min over 64-bit keys
   ``(float32 depth bits, face index)`` finds the nearest surface, ties going to the smallest face
   index, independent of the order of the scatters (the keys need JAX's 64-bit mode, switched on
   only around this step with ``jax.enable_x64``; every array stays float32/int32 otherwise).
2. **Depth, differentiable.** For the winning face ``f`` of each pixel the depth is recomputed from
   its view-space vertices as ``z = (n . p0) / (n . r)`` with ``n = (p1 - p0) x (p2 - p0)`` and the
   pixel ray ``r`` (forward component 1), which is the perspective-correct view-space z. The VJP
   (faces fixed) scatters each pixel's ``dz/d(n . p0) = 1/(n . r)`` and ``dz/dn = -(z/(n . r)) r``
   onto its face, then runs ``jax.vjp`` of the per-face planes down to the vertices (with a
   ``custom_vjp`` for the world-to-view map, whose autodiff sum over views XLA's CPU backend runs
   slowly); tests check it against ``jax.vjp`` of the whole of stage two in float64.

Watertightness: each triangle edge's Plucker coefficients are computed with its two vertices in a
canonical order (smaller vertex index first), so two triangles sharing an edge see bit-identical
edge functions of opposite sign; inside tests accept a relative ``1e-6`` band so that pixels on a
shared edge never fall between the two triangles.
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cablegrad.errors import InputError
from cablegrad.frameworks import framework_of, to_framework, to_numpy
from cablegrad.renderers._coverage import CLIP_LINE, SOFT_WIDTH, segment_ends

# Relative width of the band accepted around a triangle's edges (barycentric units of the edge
# functions' magnitude): far above float32 rounding of the edge functions, far below a pixel.
EDGE_TOLERANCE = 1e-6
# Bounding boxes are widened by this many pixels so that rounding in the projection never drops a
# pixel centre the edge tests accept.
BBOX_PAD = 1e-2
EMPTY_KEY = np.iinfo(np.int64).max
# Bounding boxes are cut into square tiles of this many pixels a side by default.
TILE = 4


def pair_capacity(count: int) -> int:
    """`count` rounded up to a multiple of an eighth of its leading power of two (at most 12.5 %
    more, and only eight capacities per doubling, so that similar counts share a program)."""
    count = max(int(count), 1)
    quantum = 1 << max(0, count.bit_length() - 4)
    return -(-count // quantum) * quantum


def _cumsum(x, platform: str):
    """Inclusive cumulative sum of a 1-d int32 array.

    XLA's CPU backend compiles and runs a sequential loop much faster than its parallel-prefix
    lowering of ``cumsum``; GPUs want the parallel one.
    """
    if platform == "cpu":
        return jax.lax.scan(lambda c, a: (c + a, c + a), jnp.zeros((), x.dtype), x)[1]
    return jnp.cumsum(x, dtype=x.dtype)


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _rotate(rot, vec):
    """``rot @ vec`` over the last axes, as products and sums (no matmul, so no TF32 or other
    reduced-precision dot on GPUs, and no slow tiny dots on CPUs)."""
    return rot[..., 0] * vec[..., 0:1] + rot[..., 1] * vec[..., 1:2] + rot[..., 2] * vec[..., 2:3]


@jax.custom_vjp
def _into_views(corners, rotations, centers):
    """``R_v (x - c_v)`` for corners ``(B, F, 3, 3)``: ``(B, V, F, 3, 3)``."""
    rel = corners[:, None] - centers[None, :, None, None, :]
    return _rotate(rotations[None, :, None, None], rel)


def _into_views_fwd(corners, rotations, centers):
    return _into_views(corners, rotations, centers), (corners, rotations, centers)


def _into_views_bwd(res, g):
    # Autodiff would sum the broadcast over the view axis with a reduction that XLA's CPU
    # backend runs some 15 times slower than these explicit per-view adds.
    corners, rotations, centers = res
    d_corners = jnp.zeros_like(corners)
    d_rot, d_centers = [], []
    for v in range(rotations.shape[0]):
        d_rel = _rotate(rotations[v].T, g[:, v])  # R^T g
        d_corners = d_corners + d_rel
        d_centers.append(-d_rel.sum((0, 1, 2)))
        rel = corners - centers[v]
        d_rot.append(jnp.einsum("bfki,bfkj->ij", g[:, v], rel,
                                precision=jax.lax.Precision.HIGHEST))
    return d_corners, jnp.stack(d_rot), jnp.stack(d_centers)


_into_views.defvjp(_into_views_fwd, _into_views_bwd)


def view_corners(vertices, faces, rotations, centers):
    """View coordinates ``(B, V, F, 3, 3)`` of every face's corners: ``R (x - c)`` per view.

    The corners are gathered as contiguous rows of a ``(Nv, B 3)`` table, whose transpose (in
    the VJP) is a fast row scatter-add.
    """
    B, Nv, _ = vertices.shape
    table = jnp.moveaxis(vertices, 1, 0).reshape(Nv, B * 3)
    rows = jnp.take(table, faces.reshape(-1), axis=0)  # (F 3, B 3)
    corners = jnp.moveaxis(rows.reshape(-1, 3, B, 3), 2, 0)  # (B, F, 3, 3)
    return _into_views(corners, rotations, centers)


def triangle_planes(vertices, faces, rotations, centers):
    """Per (mesh, view, face): the view-space normal ``n = (p1 - p0) x (p2 - p0)`` and ``n . p0``.

    **Returns:** ``(B, V, F, 4)``: ``n_x, n_y, n_z, n . p0``.
    """
    tri = view_corners(vertices, faces, rotations, centers)
    n = jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    return jnp.concatenate([n, _dot(n, tri[..., 0, :])[..., None]], axis=-1)


def ray_tables(resolution: int, tan_half_fov: float, dtype) -> tuple[np.ndarray, np.ndarray]:
    """The x components of the pixel rays per column and their y components per row (float64
    formula of :meth:`cablegrad.Cameras.pixel_rays`, then cast)."""
    c = (2 * (np.arange(resolution) + 0.5) / resolution - 1) * tan_half_fov
    return c.astype(dtype), (-c).astype(dtype)


def _flat_faces(face_index, n_faces):
    """Row of each pixel's face in a ``(B V F, ...)`` table (0 where none) and the mask."""
    B, V = face_index.shape[:2]
    mask = face_index >= 0
    bv = jnp.arange(B * V, dtype=jnp.int32).reshape(B, V, 1, 1)
    return jnp.where(mask, bv * n_faces + face_index, 0), mask


def _depth_from_planes(planes, face_index, rx, ry):
    """Depth ``(B, V, H, W)`` of each pixel on its face's plane (0 where ``face_index < 0``) and
    ``1 / (n . r)`` there (0 where none)."""
    B, V, F, _ = planes.shape
    flat, mask = _flat_faces(face_index, F)
    g = jnp.take(planes.reshape(B * V * F, 4), flat, axis=0)  # (B, V, H, W, 4)
    den = g[..., 0] * rx[None, None, None, :] + g[..., 1] * ry[None, None, :, None] + g[..., 2]
    # Guard the division on uncovered pixels so neither value nor gradient becomes NaN there.
    inv_den = jnp.where(mask, 1.0 / jnp.where(mask, den, 1.0), 0.0)
    return jnp.where(mask, g[..., 3] / jnp.where(mask, den, 1.0), 0.0), inv_den


def depth_from_faces(vertices, faces, rotations, centers, face_index, rx, ry):
    """Stage two: the differentiable depth of every pixel given its winning face.

    **Arguments:**

    - `vertices`: ``(B, Nv, 3)`` world positions.
    - `faces`: ``(F, 3)`` int32 vertex indices.
    - `rotations`, `centers`: the cameras' ``(V, 3, 3)`` and ``(V, 3)``.
    - `face_index`: ``(B, V, H, W)`` int32 winning face per pixel, ``-1`` where none.
    - `rx`, `ry`: ``(W,)`` and ``(H,)`` ray components from :func:`ray_tables`.

    **Returns:** ``(B, V, H, W)`` view-space depth, 0 where no face.
    """
    planes = triangle_planes(vertices, faces, rotations, centers)
    return _depth_from_planes(planes, face_index, rx, ry)[0]


@partial(jax.jit, static_argnames=("resolution", "tile", "platform"))
def _prepare(vertices, faces, rotations, centers, tan_half, near, far, *, resolution, tile,
             platform):
    """Per-triangle data of stage one and the tiles of each triangle's bounding box.

    **Returns:** ``data (T, 13)`` (the three edges' Plucker coefficients, the normal and
    ``n . p0`` of each of the ``T = B V F`` triangles), ``bbox (T, 4)`` (first row, first column,
    last row, last column; empty boxes have last < first), ``first_pair (T,)`` (exclusive cumsum of
    the tile counts), the total number of pairs and whether all vertices are finite.
    """
    n_px = resolution
    tri = view_corners(vertices, faces, rotations, centers)  # (B, V, F, 3 corners, 3)
    nxt = jnp.roll(tri, -1, axis=-2)  # the next corner: edge k runs from corner k to k + 1
    # Plucker coefficients of each edge with its vertices in canonical order (see module doc).
    forward = (faces < jnp.roll(faces, -1, axis=1))[None, None, :, :, None]
    sign = jnp.where(forward, 1.0, -1.0).astype(tri.dtype)
    edges = sign * jnp.cross(jnp.where(forward, tri, nxt), jnp.where(forward, nxt, tri))
    n = jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    num = _dot(n, tri[..., 0, :])
    data = jnp.concatenate([edges.reshape(edges.shape[:-2] + (9,)), n, num[..., None]], axis=-1)

    # Bounding box of the part of the triangle with z >= near: its corners in front of the near
    # plane and the points where its edges cross it, projected.
    za, zb = tri[..., 2], nxt[..., 2]
    crosses = (za - near) * (zb - near) < 0
    t = jnp.where(crosses, (near - za) / jnp.where(crosses, zb - za, 1.0), 0.0)
    cand = jnp.concatenate([tri, tri + t[..., None] * (nxt - tri)], axis=-2)  # (B, V, F, 6, 3)
    ok = jnp.concatenate([za >= near, crosses], axis=-1)
    z = jnp.where(ok, cand[..., 2], 1.0)
    # Clamp before converting to pixels: points just in front of the plane project far away.
    col = jnp.clip((cand[..., 0] / z / tan_half + 1) * (n_px / 2) - 0.5, -2.0, n_px + 1.0)
    row = jnp.clip((1 - cand[..., 1] / z / tan_half) * (n_px / 2) - 0.5, -2.0, n_px + 1.0)
    big = jnp.asarray(np.inf, tri.dtype)
    j_lo = jnp.ceil(jnp.min(jnp.where(ok, col, big), -1) - BBOX_PAD)
    j_hi = jnp.floor(jnp.max(jnp.where(ok, col, -big), -1) + BBOX_PAD)
    i_lo = jnp.ceil(jnp.min(jnp.where(ok, row, big), -1) - BBOX_PAD)
    i_hi = jnp.floor(jnp.max(jnp.where(ok, row, -big), -1) + BBOX_PAD)
    all_far = jnp.all(za > far, axis=-1)
    # Decide visibility before clipping the box to the image: a box left of the image must not
    # collapse onto its first column.
    visible = (ok.any(-1) & ~all_far & (j_lo <= j_hi) & (i_lo <= i_hi) & (j_lo <= n_px - 1)
               & (i_lo <= n_px - 1) & (j_hi >= 0) & (i_hi >= 0))
    j_lo = jnp.where(visible, jnp.clip(j_lo, 0, n_px - 1), 0).astype(jnp.int32)
    i_lo = jnp.where(visible, jnp.clip(i_lo, 0, n_px - 1), 0).astype(jnp.int32)
    j_hi = jnp.where(visible, jnp.clip(j_hi, 0, n_px - 1), -1).astype(jnp.int32)
    i_hi = jnp.where(visible, jnp.clip(i_hi, 0, n_px - 1), -1).astype(jnp.int32)
    n_tiles = ((j_hi - j_lo + tile) // tile) * ((i_hi - i_lo + tile) // tile)
    n_tiles = jnp.where(visible, n_tiles, 0).reshape(-1)
    first_pair = _cumsum(n_tiles, platform) - n_tiles
    bbox = jnp.stack([i_lo, j_lo, i_hi, j_hi], axis=-1).reshape(-1, 4)
    finite = jnp.all(jnp.isfinite(vertices))
    return data.reshape(-1, 13), bbox, first_pair, jnp.sum(n_tiles), finite


def _tile_keys(data, bbox, first_pair, n_pairs, pairs, *, tile, resolution, n_faces, rx, ry,
               near, far):
    """Pixel indices and 64-bit ``(depth, face)`` keys of the pixels of some (triangle, tile)
    pairs, ``(chunk, tile, tile)`` each; misses get an index past the buffer (dropped)."""
    n_pix_total = (data.shape[0] // n_faces) * resolution * resolution
    tri = pairs[1]
    pair = pairs[0]
    valid = pair < n_pairs
    box = bbox[tri]
    local = pair - first_pair[tri]
    tiles_across = (box[:, 3] - box[:, 1] + tile) // tile
    i0 = box[:, 0] + tile * (local // tiles_across)
    j0 = box[:, 1] + tile * (local % tiles_across)
    rows = data[tri]
    d = jnp.arange(tile, dtype=jnp.int32)
    i = (i0[:, None] + d[None, :])[:, :, None]  # (chunk, tile, 1)
    j = (j0[:, None] + d[None, :])[:, None, :]  # (chunk, 1, tile)
    in_box = (valid[:, None, None] & (i <= box[:, 2, None, None])
              & (j <= box[:, 3, None, None]))
    x = jnp.take(rx, jnp.minimum(j, resolution - 1))
    y = jnp.take(ry, jnp.minimum(i, resolution - 1))

    def lin(c):  # c . (x, y, 1) for per-triangle coefficients c (chunk, 3): a row and a column
        return (c[:, 1, None, None] * y + c[:, 2, None, None]) + c[:, 0, None, None] * x

    e0, e1, e2 = lin(rows[:, 0:3]), lin(rows[:, 3:6]), lin(rows[:, 6:9])
    den = lin(rows[:, 9:12])
    tol = EDGE_TOLERANCE * (jnp.abs(e0) + jnp.abs(e1) + jnp.abs(e2))
    inside = ((jnp.minimum(jnp.minimum(e0, e1), e2) >= -tol)
              | (jnp.maximum(jnp.maximum(e0, e1), e2) <= tol))
    z = rows[:, 12, None, None] / jnp.where(den == 0, 1.0, den)
    hit = in_box & inside & (den != 0) & (z >= near) & (z <= far)
    bv = tri // n_faces
    face = (tri % n_faces).astype(jnp.int64)
    pixel = (bv[:, None, None] * resolution + i) * resolution + j
    bits = jax.lax.bitcast_convert_type(z.astype(jnp.float32), jnp.int32).astype(jnp.int64)
    key = (bits << 32) | face[:, None, None]
    return jnp.where(hit, pixel, n_pix_total), key


@partial(jax.jit, static_argnames=("resolution", "tile", "n_faces", "capacity", "chunk",
                                   "platform"))
def _rasterize(data, bbox, first_pair, n_pairs, rx, ry, near, far, *, resolution, tile, n_faces,
               capacity, chunk, platform):
    """Stage one: the winning face ``(B V, H, W)`` int32 of each pixel, -1 where none.

    Must run under ``jax.enable_x64(True)`` (64-bit keys)."""
    n_tri = data.shape[0]
    n_img = n_tri // n_faces
    n_pix = n_img * resolution * resolution
    # The triangle of each pair: mark where each triangle's pairs start and count the marks.
    marks = jnp.zeros(capacity, jnp.int32).at[first_pair].add(1, mode="drop")
    tri = jnp.clip(_cumsum(marks, platform) - 1, 0, n_tri - 1)
    pair = jnp.arange(capacity, dtype=jnp.int32)
    steps = capacity // chunk
    xs = (pair.reshape(steps, chunk), tri.reshape(steps, chunk))

    def step(keys, pairs):
        pixel, key = _tile_keys(data, bbox, first_pair, n_pairs, pairs, tile=tile,
                                resolution=resolution, n_faces=n_faces, rx=rx, ry=ry, near=near,
                                far=far)
        return keys.at[pixel].min(key, mode="drop"), None

    keys = jnp.full(n_pix, EMPTY_KEY, jnp.int64)
    if steps == 1:
        keys, _ = step(keys, (xs[0][0], xs[1][0]))
    else:
        keys, _ = jax.lax.scan(step, keys, xs)
    face = (keys & 0xFFFFFFFF).astype(jnp.int32)
    return jnp.where(keys == EMPTY_KEY, -1, face).reshape(n_img, resolution, resolution)


@jax.jit
def _depth(data, face_index, rx, ry):
    """Depth from stage one's planes (the value of :func:`depth_from_faces`), the mask, and
    ``1 / (n . r)`` per pixel for the VJP."""
    B, V = face_index.shape[:2]
    planes = data[:, 9:13].reshape(B, V, -1, 4)
    depth, inv_den = _depth_from_planes(planes, face_index, rx, ry)
    return depth, face_index >= 0, inv_den


@jax.jit
def _depth_vjp(vertices, faces, rotations, centers, face_index, depth, inv_den, rx, ry, d_depth):
    """The VJP of :func:`depth_from_faces` from the forward's per-pixel values.

    Per pixel ``z = num / den`` with ``num = n . p0`` and ``den = n . r``, so ``dz/dnum = 1/den``
    and ``dz/dn = -(z / den) r``: one scatter-add of these four numbers per pixel onto its face
    (no per-pixel gather), then ``jax.vjp`` of the per-face planes down to the vertices.
    """
    F = faces.shape[0]
    flat, mask = _flat_faces(face_index, F)
    d_num = jnp.where(mask, d_depth, 0.0) * inv_den
    d_den = -d_num * depth
    rows = jnp.stack([d_den * rx[None, None, None, :], d_den * ry[None, None, :, None], d_den,
                      d_num], axis=-1)
    B, V = face_index.shape[:2]
    d_planes = jnp.zeros((B * V * F, 4), rows.dtype).at[flat.reshape(-1)].add(rows.reshape(-1, 4))
    _, pull = jax.vjp(lambda v: triangle_planes(v, faces, rotations, centers), vertices)
    return pull(d_planes.reshape(B, V, F, 4))[0]


def _face_height(p0, p1, p2):
    """:func:`cablegrad.renderers._coverage.face_heights` of the triangles with projected
    corners ``p0, p1, p2`` (``(..., 2)`` each), differentiably."""
    a, b = p1 - p0, p2 - p0
    area2 = a[..., 1] * b[..., 0] - a[..., 0] * b[..., 1]
    c, d = p2 - p1, p0 - p2
    longest = jnp.sqrt(jnp.maximum(jnp.maximum(jnp.maximum(jnp.sum(a * a, -1),
                                                           jnp.sum(c * c, -1)),
                                               jnp.sum(d * d, -1)), 1e-30))
    return area2 / longest


def _thinness(height):
    """:func:`cablegrad.renderers._coverage.thinness`."""
    from cablegrad.renderers._coverage import THIN_HEIGHT

    return jnp.clip(1 - height / THIN_HEIGHT, 0.0, 1.0)


def _smooth_terms(vertices, rotations, centers, depth, hard, rec, tan_half, near, width,
                  resolution):
    """Smooth mode's depth and coverage ``(B, V, H, W)``, differentiable in the vertices (and
    in the hard `depth`), from the soft-coverage records `rec` (padded arrays; see
    :func:`cablegrad.renderers._coverage.find_records`) and the hard mask `hard`.

    The same arithmetic as ``smooth_coverage`` of the PyTorch rasterizer (see there): each
    pixel's edges are composited front to back with opacities ``profile(d_e)``.
    """
    pixel, image, covered, start, end, inner, outer, valid, outer_sign, facing = rec
    B, V, H, W = hard.shape
    n = resolution
    view = _rotate(rotations[None, :, None], vertices[:, None] - centers[None, :, None, :])
    flat = view.reshape(B * V, -1, 3)
    has_outer = outer >= 0
    one = jnp.ones((), vertices.dtype)

    def to_pixels(index):
        p = flat[image[:, None], index]  # (P, K, 3)
        z = jnp.where(valid & (p[..., 2] >= near), p[..., 2], one)  # see in_front below
        return jnp.stack([(p[..., 0] / z / tan_half + 1) * (n / 2) - 0.5,
                          (1 - p[..., 1] / z / tan_half) * (n / 2) - 0.5], axis=-1), z, p

    (pa, _, va), (pb, _, vb) = to_pixels(start), to_pixels(end)
    pc, _, vc = to_pixels(inner)
    po, _, vo = to_pixels(jnp.maximum(outer, 0))
    # The segment's ends (_coverage.segment_ends), as the torch rasterizer's.
    qa, qb = segment_ends(va, vb, vc, outer == CLIP_LINE, near, jnp.where)

    def project(q):
        zq = jnp.where(valid & (q[..., 2] > 0), q[..., 2], one)
        return jnp.stack([(q[..., 0] / zq / tan_half + 1) * (n / 2) - 0.5,
                          (1 - q[..., 1] / zq / tan_half) * (n / 2) - 0.5], axis=-1), zq

    (ea, za), (eb, zb) = project(qa), project(qb)

    def height(p0, p1, p2, v0, v1, v2):
        # A face reaching in front of the near plane has no bounded projection: seen well or
        # facing away by the sign of v0 . (v1 x v2), as the finder decides.
        det = jax.lax.stop_gradient(jnp.sum(v0 * jnp.cross(v1, v2), -1))
        in_front = (v0[..., 2] >= near) & (v1[..., 2] >= near) & (v2[..., 2] >= near)
        return jnp.where(in_front, facing * _face_height(p0, p1, p2),
                         jnp.where(det * facing > 0, jnp.inf, -1.0).astype(p0.dtype))

    # The half-edge's weight (1 - thinness(inner)) thinness(outer), as the torch rasterizer's.
    thin_in = _thinness(height(pc, pa, pb, vc, va, vb))
    h_out = height(po, pb, pa, vo, vb, va)
    weight_edge = jnp.where(outer == CLIP_LINE, 1.0,  # a near-plane cut: weight 1
                            (1 - thin_in) * jnp.where(has_outer, _thinness(h_out), 1.0))
    fold = valid & (~has_outer | (h_out < 0))  # the outline proper: coverage's edges
    local = pixel % (H * W)
    centre = jnp.stack([local % W, local // W], axis=-1).astype(pa.dtype)[:, None, :]
    ab = eb - ea
    den = jnp.sum(ab * ab, -1)
    u = jnp.clip(jnp.sum((centre - ea) * ab, -1) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
    gap = centre - (ea + u[..., None] * ab)
    dist = jnp.sqrt(jnp.maximum(jnp.sum(gap * gap, -1), 1e-30))
    x = jnp.clip(dist * (2 / width), 0.0, 2.0)  # the profile of _coverage.profile
    side = outer_sign * (ab[..., 0] * (centre[..., 1] - ea[..., 1])
                         - ab[..., 1] * (centre[..., 0] - ea[..., 0])) / jnp.sqrt(
        jnp.where(den > 0, den, 1.0))
    fade = jnp.clip(side / dist, 0.0, 1.0)  # 1 wherever the nearest point is inside the edge
    reach = jnp.where(valid, jnp.where(x < 1, 1 - 0.5 * x * x, 0.5 * (2 - x) * (2 - x)), 0.0)
    alpha = reach * fade * weight_edge
    z = 1 / ((1 - u) / za + u / zb)  # 1 / z is linear along the projected edge
    through = jnp.cumprod(1 - alpha, axis=1)
    before = jnp.concatenate([jnp.ones_like(through[:, :1]), through[:, :-1]], axis=1)
    weight = alpha * before
    front = jnp.sum(weight * jnp.where(valid, z, 0.0), axis=1)
    rest = through[:, -1]
    opacity = jnp.sum(weight, axis=1)  # = 1 - rest, without its cancellation for faint edges
    flat_depth = depth.reshape(-1)
    n_pix = B * V * H * W
    row_ok = valid[:, 0]  # padding rows have no edge
    target = jnp.where(row_ok, pixel, n_pix)  # padding is dropped
    new_depth = jnp.where(covered, rest * flat_depth[jnp.where(row_ok, pixel, 0)] + front,
                          front / jnp.where(opacity > 0, opacity, 1.0))
    # The profile of the distance to the projection: the nearest edge's unfaded opacity.
    new_cov = jnp.where(covered, 1.0, jnp.max(jnp.where(fold, reach, 0.0), axis=1))
    shape = (B, V, H, W)
    out_depth = flat_depth.at[target].set(new_depth, mode="drop").reshape(shape)
    out_cov = hard.reshape(-1).astype(alpha.dtype).at[target].set(new_cov, mode="drop")
    return out_depth, out_cov.reshape(shape)


@partial(jax.jit, static_argnames=("width", "resolution"))
def _smooth_forward(vertices, rotations, centers, depth, hard, rec, tan_half, near, *, width,
                    resolution):
    return _smooth_terms(vertices, rotations, centers, depth, hard, rec, tan_half, near, width,
                         resolution)


@partial(jax.jit, static_argnames=("width", "resolution"))
def _smooth_vjp(vertices, rotations, centers, depth, hard, rec, tan_half, near, d_depth,
                d_coverage,
                *, width, resolution):
    """The VJP of :func:`_smooth_terms` in the vertices and in the hard depth."""
    _, pull = jax.vjp(lambda v, d: _smooth_terms(v, rotations, centers, d, hard, rec, tan_half,
                                                 near, width, resolution), vertices, depth)
    return pull((d_depth, d_coverage))


class Residuals(NamedTuple):
    """What :meth:`Rasterizer.vjp` needs of one forward (``face_index is None``: no faces, so
    the depth is constant and the gradient zero)."""

    vertices: Any
    faces: Any
    rotations: Any
    centers: Any
    face_index: Any
    depth: Any
    inv_den: Any
    rx: Any
    ry: Any
    smooth: Any = None  # smooth mode: (records, tan of half the field of view); None if hard


class Rasterizer:
    """The code behind :class:`cablegrad.renderers.jax_raster.JaxRasterizer` (see there).

    It holds the device, the dtype, the step size of stage one and the bucket capacities last
    compiled per input shapes (a cache of compiled programs' sizes, which never changes a
    result); nothing of an evaluation.
    """

    def __init__(self, device: str, dtype: str, max_pairs: int | None,
                 coverage: str = "hard"):
        if max_pairs is None:  # GPUs want wide steps; CPUs want cache-sized ones
            max_pairs = 1 << 18 if device == "cpu" else 1 << 22
        kind = "cpu" if device == "cpu" else "gpu"
        try:
            devices = jax.devices(kind)
        except RuntimeError as exc:
            raise InputError(f"JAX has no {kind} backend here ({exc}); install jax with CUDA "
                             f"support or pass device='cpu'") from exc
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= len(devices):
            raise InputError(f"device {device!r} does not exist; JAX sees {len(devices)} "
                             f"{kind} device(s)")
        self.device = device
        self.jax_device = devices[index]
        self.platform = kind
        self.dtype = np.dtype(dtype)
        self.max_pairs = max_pairs
        self.tile = TILE
        self._caps: dict[tuple, tuple[int, int]] = {}
        self.smooth = coverage == "smooth"
        if self.smooth:
            from cablegrad.renderers._jax_coverage import RecordFinder

            self._finder = RecordFinder()

    # ---------------------------------------------------------------- input checks
    def _check_dtype(self):
        if self.dtype == np.float64 and not jax.config.jax_enable_x64:
            raise InputError("JaxRasterizer(dtype='float64') needs JAX's 64-bit mode; render "
                             "inside `with jax.enable_x64(True):` or use dtype='float32'")

    def _vertices(self, vertices):
        shape = getattr(vertices, "shape", None)
        if shape is None:
            vertices = np.asarray(vertices)
            shape = vertices.shape
        if len(shape) != 3 or shape[-1] != 3 or shape[1] == 0:
            raise InputError(f"vertices must be (B, Nv, 3) world positions (a batch of meshes "
                             f"sharing one face list), got shape {tuple(shape)}; add a leading "
                             f"axis for a single mesh")
        kind = framework_of(vertices)
        if kind == "numpy":
            vertices = np.asarray(vertices)
            if np.issubdtype(vertices.dtype, np.floating):
                vertices = vertices.astype(self.dtype)  # cast before the transfer
        if kind == "other" and hasattr(vertices, "__dlpack__"):  # e.g. CuPy: no copy via DLPack
            v = jax.device_put(jax.dlpack.from_dlpack(vertices), self.jax_device)
        else:
            v = to_framework(vertices, "jax", self.device)
        if not jnp.issubdtype(v.dtype, jnp.floating):
            raise InputError(f"vertices must be floating point, got {v.dtype}")
        return v.astype(self.dtype)

    def _faces(self, faces, n_vertices: int) -> np.ndarray:
        if framework_of(faces) == "other" and hasattr(faces, "__dlpack__"):
            faces = jax.dlpack.from_dlpack(faces)
        f = np.asarray(to_numpy(faces))
        if f.ndim != 2 or f.shape[1] != 3:
            raise InputError(f"faces must be (F, 3) vertex indices of triangles, got shape "
                             f"{f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise InputError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
        bad = (f < 0).any(1) | (f >= n_vertices).any(1)
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"face {i} indexes vertices {f[i].tolist()} but the mesh has "
                             f"{n_vertices} vertices (0..{n_vertices - 1}); {int(bad.sum())} "
                             f"face(s) index past the vertices")
        return f.astype(np.int32)

    # ---------------------------------------------------------------- rendering
    def _put(self, x):
        return jax.device_put(np.asarray(x), self.jax_device)

    def _stage_one(self, vertices, faces, cameras):
        """Checked inputs on the device and stage one's result.

        **Returns:** ``(v, faces_j, rot, cen, rx, ry, data, face_index, faces)`` (``faces``:
        the checked numpy face list); ``faces_j``, ``data`` and ``face_index`` are None when
        there are no faces.
        """
        from cablegrad.scene.cameras import Cameras

        self._check_dtype()
        if not isinstance(cameras, Cameras):
            raise InputError(f"cameras must be a cablegrad.Cameras, got {type(cameras).__name__}")
        v = self._vertices(vertices)
        f_np = self._faces(faces, v.shape[1])
        res = cameras.resolution
        dt = self.dtype
        rot = self._put(cameras.rotations.astype(dt))
        cen = self._put(cameras.centers.astype(dt))
        rx, ry = (self._put(a) for a in ray_tables(res, cameras.tan_half_fov, dt))
        if len(f_np) == 0:
            return v, None, rot, cen, rx, ry, None, None, f_np
        faces_j = self._put(f_np)
        tan_half, near, far = (dt.type(x) for x in (cameras.tan_half_fov, cameras.near,
                                                     cameras.far))
        B, V, F = v.shape[0], cameras.num_views, f_np.shape[0]
        if B * V * res * res >= 2**31 - 1 or B * V * F >= 2**31 - 1:
            raise InputError(f"{B} meshes x {V} views of {res} x {res} pixels is too many for one "
                             f"call (over 2^31 pixels or triangles); render fewer meshes at once")
        data, bbox, first_pair, n_pairs, finite = _prepare(
            v, faces_j, rot, cen, tan_half, near, far, resolution=res, tile=self.tile,
            platform=self.platform)
        n_pairs, finite = (int(x) for x in jax.device_get((n_pairs, finite)))
        if not finite:
            bad = np.argwhere(~np.isfinite(to_numpy(v)))[0]
            raise InputError(f"vertices contain NaN or inf (first at mesh {bad[0]}, vertex "
                             f"{bad[1]}); check the simulation that produced them")
        capacity, chunk = self._capacity((B, V, F, res), n_pairs)
        with jax.enable_x64(True):
            face_index = _rasterize(data, bbox, first_pair, n_pairs, rx, ry, near, far,
                                    resolution=res, tile=self.tile, n_faces=F,
                                    capacity=capacity, chunk=chunk, platform=self.platform)
        face_index = face_index.reshape(B, V, res, res)
        return v, faces_j, rot, cen, rx, ry, data, face_index, f_np

    def forward(self, vertices, faces, cameras):
        v, faces_j, rot, cen, rx, ry, data, face_index, f_np = self._stage_one(vertices, faces,
                                                                                cameras)
        if face_index is None:  # nothing to draw: an empty image, and a zero gradient
            res = cameras.resolution
            shape = (v.shape[0], cameras.num_views, res, res)
            depth = jnp.zeros(shape, self.dtype)
            return ((depth, jnp.zeros(shape, bool)),
                    Residuals(v, None, rot, cen, None, depth, None, rx, ry))
        depth, mask, inv_den = _depth(data, face_index, rx, ry)
        if not self.smooth:
            return (depth, mask), Residuals(v, faces_j, rot, cen, face_index, depth, inv_den,
                                            rx, ry)
        rec = self._records(v, rot, cen, face_index, depth, f_np, cameras)
        tan_half = self.dtype.type(cameras.tan_half_fov)
        near = self.dtype.type(cameras.near)
        smooth_depth, coverage = _smooth_forward(v, rot, cen, depth, mask, rec, tan_half, near,
                                                 width=SOFT_WIDTH, resolution=cameras.resolution)
        return ((smooth_depth, coverage),
                Residuals(v, faces_j, rot, cen, face_index, depth, inv_den, rx, ry,
                          (rec, tan_half, near, cameras.resolution)))

    def _records(self, v, rot, cen, face_index, depth, faces, cameras):
        """Smooth mode's records (:func:`cablegrad.renderers._coverage.find_records`), found
        on the device (:mod:`cablegrad.renderers._jax_coverage`) and padded to its capacities
        (the padding marked invalid), so that nearby counts share one compiled program."""
        from cablegrad.renderers._jax_coverage import _pow2

        B, V, H, W = face_index.shape
        rec, (pixels, per_pixel) = self._finder(face_index.reshape(B * V, H, W),
                                                depth.reshape(B * V, H, W), v, faces, cameras,
                                                SOFT_WIDTH, self.jax_device, self.dtype)
        # The finder's buffers start large and only grow (2^17 pixels x 16 slots for six
        # 256 px views of a 20k-face mesh); the smooth forward and VJP over all of them cost
        # 0.8 s where a few thousand pixels are soft. Cut to the counts rounded up to powers
        # of two: the padding stays marked invalid, and few shapes compile.
        P = min(_pow2(pixels), rec[0].shape[0])
        K = min(_pow2(per_pixel), rec[3].shape[1])
        return (*(a[:P] for a in rec[:3]), *(a[:P, :K] for a in rec[3:9]), *rec[9:])

    def face_ids(self, vertices, faces, cameras):
        v, _, _, _, _, _, _, face_index, _ = self._stage_one(vertices, faces, cameras)
        if face_index is None:
            res = cameras.resolution
            return jnp.full((v.shape[0], cameras.num_views, res, res), -1, jnp.int32)
        return face_index

    def _capacity(self, key, n_pairs: int) -> tuple[int, int]:
        """The static number of (triangle, tile) pairs to process and the pairs per scan step.

        The capacity is :func:`pair_capacity` of `n_pairs`, split into equal steps of at most
        ``max_pairs`` pixels; the last one compiled for these shapes is reused while it
        suffices and wastes at most a third, so a deforming mesh rarely recompiles.
        """
        cap = pair_capacity(n_pairs)
        prev = self._caps.get(key)
        if prev is not None and n_pairs <= prev[0] <= 1.34 * cap:
            return prev
        most = max(1, self.max_pairs // (self.tile * self.tile))
        steps = -(-cap // most)
        chunk = -(-cap // steps)
        self._caps[key] = (steps * chunk, chunk)
        return self._caps[key]

    def vjp(self, residuals, d_depth, d_coverage=None):
        if not isinstance(residuals, Residuals):
            raise InputError(f"vjp takes the residuals that forward returned (call "
                             f"(depth, mask), residuals = renderer.forward(vertices, faces, "
                             f"cameras), then vjp(residuals, d_depth)), got "
                             f"{type(residuals).__name__}")
        shape = residuals.depth.shape
        if framework_of(d_depth) == "numpy" or not hasattr(d_depth, "shape"):
            d_depth = np.asarray(d_depth)
        if tuple(d_depth.shape) != tuple(shape):
            raise InputError(f"d_depth must have the depth's shape {tuple(shape)} (B, V, H, W), "
                             f"got {tuple(d_depth.shape)}")
        if residuals.face_index is None:
            return jnp.zeros_like(residuals.vertices)
        if d_coverage is not None and residuals.smooth is None:
            raise InputError("d_coverage is given but this renderer's coverage is hard "
                             "(boolean, no gradient); pass coverage='smooth' or leave "
                             "d_coverage out")
        if d_coverage is not None and tuple(d_coverage.shape) != tuple(shape):
            raise InputError(f"d_coverage must have the depth's shape {tuple(shape)} "
                             f"(B, V, H, W), got {tuple(d_coverage.shape)}")
        g = to_framework(d_depth, "jax", self.device).astype(self.dtype)
        r = residuals
        if r.smooth is not None:
            # The smooth images depend on the hard depth and directly on the vertices.
            rec, tan_half, near, resolution = r.smooth
            gc = (jnp.zeros_like(g) if d_coverage is None else
                  to_framework(np.asarray(d_coverage) if framework_of(d_coverage) == "numpy"
                               else d_coverage, "jax", self.device).astype(self.dtype))
            direct, g = _smooth_vjp(r.vertices, r.rotations, r.centers, r.depth,
                                    r.face_index >= 0, rec, tan_half, near, g, gc,
                                    width=SOFT_WIDTH,
                                    resolution=resolution)
        grad = _depth_vjp(r.vertices, r.faces, r.rotations, r.centers, r.face_index, r.depth,
                          r.inv_den, r.rx, r.ry, g)
        return grad if r.smooth is None else grad + direct
