"""PyTorch code of the ``torch`` depth rasterizer (imported only when the renderer is built).

Two stages, as in the JAX rasterizer (cablegrad.renderers._jax_raster_impl):

1. **Visibility, no gradient** (:func:`nearest_keys`). Every triangle of every image (batch x
   view) gets a screen bounding box; the box's rows are cut to the triangle's exact span of
   columns, the pixels on the spans are enumerated in chunks of bounded size (never all pixels
   against all triangles), and a scatter-max over an ``int64`` key
   ``(float32 bits of 1/z << 32) | (image * F + face)`` keeps the nearest triangle per pixel
   (positive floats order like their bit patterns; ``1/z`` is linear along a span, so it needs
   no division).
2. **Depth, differentiable** (:func:`depth_of_winners`). For the winning triangle of each
   covered pixel the depth is recomputed from its view-space corners as
   ``z = (n . v0) / (n . r)`` (``n`` the triangle's normal, ``r`` the pixel's ray with forward
   component 1), which is perspective correct; its backward is written out.

**Homogeneous edge functions.** With view-space corners ``v0, v1, v2`` and a pixel ray
``r = (x, y, 1)``, ``E_k = r . (v_i x v_j)`` over the three edges are the barycentric
coordinates of the ray's hit point times ``det(v0, v1, v2) / z`` ("2D homogeneous
rasterization", Olano and Greer 1997). The ray meets the triangle *in front of* the camera
exactly when every ``E_k`` has the sign of ``det`` (all opposite: it meets it behind), and then
``z = det / sum(E_k)``. Nothing is divided by a corner's depth, so a triangle crossing the near
plane (or the camera plane) needs no clipping into sub-triangles: its spans are those of the
rays meeting it in front, and the per-pixel test ``near <= z <= far`` removes exactly the part
that clipping would cut away. Only its bounding box needs care, and is taken as the box of the
projected clipped polygon (corners with ``z >= near`` plus the edges' crossings of the near
plane); this is the cheapest conservative box that stays small for triangles beside the camera.

**Watertight.** Two faces sharing an edge compute that edge's coefficients from bitwise
identical corners with opposite orientation, hence exactly negated, so their span bounds
``x = s y + q`` are bitwise equal, one lower and one upper: a closed mesh has no cracks and no
pixel is drawn twice by one surface.

**Speed.** All images of a call (every frame of the batch, every view) go through the same
tensor operations, so their number, not the image count, sets the cost of small images on a
GPU; the code keeps it low (per-triangle and per-row tables gathered once per row or pixel,
stage two dense over the images with no index lists) and reads sizes from the device only
where an allocation needs them (a handful of scalar reads per call). Smooth coverage
(:func:`find_records`) runs on the device too, with the numpy code's arithmetic.
"""

from __future__ import annotations

import functools
import sys
from typing import NamedTuple

import numpy as np
import torch

from cablegrad.errors import InputError

# Pixels are enumerated per chunk of at most this many (triangle, pixel) pairs (about 100 bytes
# each while a chunk is processed), unless one triangle's box alone is larger.
DEFAULT_MAX_PAIRS = 1 << 21
# Bounding boxes are widened by this many pixels so rounding never drops a boundary pixel (the
# spans decide which pixels are drawn; a wider box only costs a few rows).
_BOX_SLACK = 1e-3
# A stage-one key keeps the triangle's index (image * F + face) in its low 32 bits, read and
# written as the key's first int32 (little-endian); triangle and pixel indices stay below 2^31.
_INDEX_BITS = 32
_INDEX_MASK = (1 << _INDEX_BITS) - 1
_MAX_INDEX = (1 << 31) - 1
# Uncovered pixels send their (zero) stage-two gradient rows to this many spare planes, spread
# so that no single address takes every atomic add on a GPU.
_SPARE_PLANES = 256


def as_tensor(x, *, dtype, device, name: str) -> torch.Tensor:
    """`x` (numpy, torch or DLPack-capable) as a torch tensor, keeping a torch graph if any."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        from cablegrad.frameworks import to_framework

        try:
            t = to_framework(x, "torch", "cpu")
        except (TypeError, ValueError) as e:
            raise InputError(f"{name} must be an array (numpy or torch), got {type(x).__name__}"
                             ) from e
    if dtype is not None:
        if not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64, torch.int16,
                                                     torch.uint8, torch.bool)):
            raise InputError(f"{name} must hold real numbers, got dtype {t.dtype}")
        t = t.to(device=device, dtype=dtype)
    else:
        t = t.to(device=device)
    return t


def check_faces(faces: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """Validate an ``(F, 3)`` face list against ``num_vertices`` and return it as int64."""
    faces = _face_shape(faces)
    _raise_bad_inputs(None, faces, num_vertices)
    return faces


def check_vertices(vertices: torch.Tensor) -> None:
    """Raise InputError unless `vertices` are ``(B, Nv, 3)`` finite positions."""
    _vertex_shape(vertices)
    _raise_bad_inputs(vertices, None, 0)


def check_inputs(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """:func:`check_vertices` and :func:`check_faces` with one read from the device for both;
    returns the faces as int64."""
    _vertex_shape(vertices)
    faces = _face_shape(faces)
    _raise_bad_inputs(vertices, faces, vertices.shape[1])
    return faces


def _vertex_shape(vertices):
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        hint = "; add a batch axis with vertices[None]" if vertices.ndim == 2 else ""
        raise InputError(f"vertices must be (B, Nv, 3) positions, got shape "
                         f"{tuple(vertices.shape)}{hint}")


def _face_shape(faces):
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"faces must be (F, 3) vertex indices (triangles), got shape "
                         f"{tuple(faces.shape)}")
    if faces.is_floating_point() or faces.dtype == torch.bool:
        raise InputError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    return faces.to(torch.int64)


def _raise_bad_inputs(vertices, faces, num_vertices: int) -> None:
    """Check finiteness of `vertices` and the range of `faces` (either may be None) with a
    single host read per device, and raise the InputError that names the first bad entry."""
    flags = {}
    if vertices is not None and vertices.numel():
        flags["vertices"] = (vertices.device, torch.isfinite(vertices).all())
    if faces is not None and faces.numel():
        lo, hi = torch.aminmax(faces)
        flags["faces"] = (faces.device, (lo >= 0) & (hi < num_vertices))
    by_device: dict = {}
    for name, (device, ok) in flags.items():
        by_device.setdefault(device, []).append((name, ok))
    bad = set()
    for items in by_device.values():
        for (name, _), ok in zip(items, torch.stack([ok for _, ok in items]).tolist(),
                                 strict=True):
            if not ok:
                bad.add(name)
    if "vertices" in bad:
        where = (~torch.isfinite(vertices)).any(-1).nonzero()[0].tolist()
        raise InputError(f"vertices contain NaN or inf (first at batch {where[0]}, vertex "
                         f"{where[1]}); a simulation that blew up cannot be rendered")
    if "faces" in bad:
        first = int(((faces < 0) | (faces >= num_vertices)).any(1).nonzero()[0, 0])
        raise InputError(
            f"face {first} indexes vertices {faces[first].tolist()} but there are "
            f"{num_vertices} vertices (0..{num_vertices - 1}); faces must index the "
            f"vertices array they are rendered with")


def pixel_coordinates(cameras, dtype, device) -> torch.Tensor:
    """``(N,)`` tangent-plane coordinate of pixel centres: column j looks along x = c[j],
    row i along y = -c[i] (``Cameras.pixel_rays``), computed in float64 as there."""
    return _pixel_tables(cameras.resolution, float(cameras.tan_half_fov), dtype,
                         torch.device(device))[0]


@functools.lru_cache(maxsize=16)
def _pixel_tables(n: int, tan_half_fov: float, dtype, device):
    """Per-resolution constants on the device: the pixel coordinates ``c`` (n,), the rays
    ``(x, y)`` of an image's pixels ``(2, H W)`` (forward component 1), the same negated as
    complex numbers ``-(x + i y)`` (stage two's backward), and the spread of the spare planes
    over an image's pixels."""
    c = (2 * (np.arange(n) + 0.5) / n - 1) * tan_half_fov
    cx = np.broadcast_to(c[None, :], (n, n)).reshape(-1)
    cy = np.broadcast_to(-c[:, None], (n, n)).reshape(-1)
    c_t = torch.as_tensor(c, dtype=dtype).to(device)
    rays = torch.as_tensor(np.stack([cx, cy]), dtype=dtype).to(device)
    minus_rays = torch.complex(-rays[0], -rays[1])
    spare = torch.arange(n * n, device=device) % _SPARE_PLANES
    return c_t, rays, minus_rays, spare


def camera_tensors(cameras, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The cameras' rotations ``(V, 3, 3)`` and centres ``(V, 3)`` on the device, copied there
    once per rig (a copy from host memory waits for the device)."""
    rot = np.ascontiguousarray(cameras.rotations, np.float64)
    cen = np.ascontiguousarray(cameras.centers, np.float64)
    return _camera_tensors(rot.tobytes(), cen.tobytes(), len(cen), dtype, torch.device(device))


@functools.lru_cache(maxsize=64)
def _camera_tensors(rot: bytes, cen: bytes, views: int, dtype, device):
    r = np.frombuffer(rot, np.float64).reshape(views, 3, 3).copy()
    c = np.frombuffer(cen, np.float64).reshape(views, 3).copy()
    return (torch.as_tensor(r, dtype=dtype).to(device), torch.as_tensor(c, dtype=dtype).to(device))


def to_view(vertices: torch.Tensor, cameras) -> torch.Tensor:
    """View-space vertices ``(B, V, Nv, 3)``: ``R (x - c)`` per view (R used as a linear map)."""
    rot, cen = camera_tensors(cameras, vertices.dtype, vertices.device)
    rel = vertices[:, None] - cen[None, :, None]
    return torch.einsum("vij,bvnj->bvni", rot, rel)


def cross(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Cross product over axis `dim`, as ``a[1 2 0] b[2 0 1] - a[2 0 1] b[1 2 0]`` (the
    arithmetic of the written-out formula, in a few operations on all components at once)."""
    order = _constants(a.dtype, a.device).cross_order
    pa, pb = a.index_select(dim, order), b.index_select(dim, order)  # [1 2 0 2 0 1]
    first, second = pa.split(3, dim), pb.split(3, dim)
    return first[0] * second[1] - first[1] * second[0]


def gather_triangles(view_vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(B, V, F, 3, 3)`` view-space corners of every face (differentiable): the layout of
    :func:`corner_columns`, transposed."""
    B, V = view_vertices.shape[:2]
    cols = corner_columns(view_vertices, faces)  # (3, 3, B V F)
    return cols.permute(2, 1, 0).reshape(B, V, faces.shape[0], 3, 3)


def corner_columns(view_vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(3 coordinates, 3 corners, B V F)`` view-space corners of every face of every image
    (differentiable), image-major (``image F + face`` along the last axis).

    Columns, not rows: every operation on triangles then runs over one long axis (a CPU does
    those many times faster than operations over short trailing axes), and the gather's
    backward is one scatter-add per coordinate row.
    """
    B, V, Nv, _ = view_vertices.shape
    columns = view_vertices.reshape(B * V * Nv, 3).t()  # (3, B V Nv)
    base = torch.arange(0, B * V * Nv, Nv, device=faces.device)
    index = faces.t()[:, None, :] + base[None, :, None]  # (3 corners, B V, F)
    return columns.index_select(1, index.reshape(-1)).reshape(3, 3, -1)


def _clipped_extent(tri: torch.Tensor, near: float) -> torch.Tensor:
    """Screen extent ``(4, T)``: min of ``x / z``, min of ``-y / z``, max of ``x / z``, max of
    ``-y / z`` over the part of triangles ``(3, 3, T)`` (coordinate, corner) with ``z >= near``:
    the projections of its corners there and of its edges' crossings of the near plane (the
    corners of the clipped polygon)."""
    z = tri[2]
    zb = z.roll(-1, 0)
    crosses = (z - near) * (zb - near) < 0
    s = (near - z) / torch.where(crosses, zb - z, torch.ones_like(z))
    points = torch.cat([tri, tri + s * (tri.roll(-1, 1) - tri)], dim=1)  # (3, 6, T)
    valid = torch.cat([z >= near, crosses], dim=0)
    pz = torch.where(valid, points[2], 1.0)
    q = torch.stack([points[0] / pz, -(points[1] / pz)])  # (2, 6, T)
    inf = float("inf")
    return torch.cat([torch.where(valid, q, inf).amin(1), torch.where(valid, q, -inf).amax(1)])


def _screen_boxes(tri: torch.Tensor, cameras):
    """Pixel boxes of triangles ``(3, 3, T)`` (coordinate, corner) clipped to ``z >= near``:
    ``(4, T)`` int64 first column, first row, last column, last row (inclusive), their
    ``det = v0 . (v1 x v2)`` and whether they can cover any pixel."""
    n, t = cameras.resolution, cameras.tan_half_fov
    near, far = cameras.near, cameras.far
    z = tri[2]
    zmin, zmax = z.amin(0), z.amax(0)
    # (x / z, -y / z): both grow with the pixel index (column, row).
    q = torch.stack([tri[0] / z, -(tri[1] / z)])  # (2, 3, T)
    extent = torch.cat([q.amin(1), q.amax(1)])  # (4, T)
    # Few triangles cross the near plane (those beside the camera): clip only those.
    crossing = ((zmin < near) & (zmax >= near)).nonzero().squeeze(1)
    if crossing.numel():
        extent.index_copy_(1, crossing, _clipped_extent(tri.index_select(2, crossing), near))
    # Column j's centre sits at u = (2 (j + 0.5) / n - 1) t, row i's at w = (1 - 2 (i + 0.5) / n) t.
    slack = _constants(tri.dtype, tri.device).slack
    pix = (((extent / t + 1) * (n / 2) - 0.5) + slack).clamp(-1.0, float(n))
    box = torch.cat([torch.ceil(pix[:2]).clamp(min=0),
                     torch.floor(pix[2:]).clamp(max=n - 1)]).to(torch.int64)
    d = tri[:, 0] * cross(tri[:, 1], tri[:, 2], dim=0)
    det = d[0] + d[1] + d[2]
    visible = (zmax >= near) & (zmin <= far) & (det != 0) & (box[2] >= box[0]) & \
        (box[3] >= box[1])
    return box, det, visible


class _Constants(NamedTuple):
    slack: torch.Tensor  # (-box slack, -box slack, +box slack, +box slack) as a column
    spare_planes: torch.Tensor  # (_SPARE_PLANES, 4) planes (0, 0, 1, 0) of uncovered pixels
    cross_order: torch.Tensor  # the components (1, 2, 0, 2, 0, 1) of a cross product


@functools.lru_cache(maxsize=16)
def _constants(dtype, device) -> _Constants:
    """Small constant tensors on the device (made once, not copied to it per call)."""
    spare = torch.zeros((_SPARE_PLANES, 4), dtype=dtype)
    spare[:, 2] = 1
    return _Constants(torch.tensor([[-_BOX_SLACK], [-_BOX_SLACK], [_BOX_SLACK], [_BOX_SLACK]],
                                   dtype=dtype).to(device), spare.to(device),
                      torch.tensor([1, 2, 0, 2, 0, 1]).to(device))


@torch.no_grad()
def nearest_keys(corners: torch.Tensor, images: int, cameras,
                 max_pairs: int = DEFAULT_MAX_PAIRS) -> torch.Tensor:
    """Stage one: per pixel, the key ``(float32 bits of 1/z) << 32 | (image F + face)`` of the
    nearest triangle, without gradient; :func:`decode_keys` reads it.

    Each triangle's box is cut into rows. On a row the edge function ``E_k`` is linear in the
    ray's x, so ``E_k >= 0`` holds on one side of ``x = s_k y + q_k``; the triangle's pixels on
    that row are the span between its lower and upper such bounds, cut to the box. Two faces
    sharing an edge compute that bound from bitwise identical numbers (``s, q`` are ratios of
    the edge's coefficients, which only change sign), one as a lower and one as an upper bound,
    so a closed mesh leaves no pixel uncovered. Only the pixels on the spans are enumerated,
    each given its inverse depth ``(n . r) / det`` and tested against the clip range (on its
    float32 bits). Triangles are processed in chunks whose boxes hold at most `max_pairs`
    pixels together (or one triangle, if its box alone is larger).

    **Arguments:**

    - `corners`: ``(3, 3, I F)`` view-space corners of every image's faces
      (:func:`corner_columns`); `images`: ``I``.
    - `cameras`: the :class:`cablegrad.Cameras` the vertices were transformed with.
    - `max_pairs`: chunk size in (triangle, pixel) pairs (bounds the memory).

    **Returns:** ``(I H W,)`` int64 keys. A pixel that no triangle covers within the clip range
    keeps a key below :func:`far_key` whose low half is the index of a spare plane
    (``I F + pixel % 256``, see :func:`depth_of_winners`).
    """
    n = cameras.resolution
    device = corners.device
    num_tri = corners.shape[2]
    if sys.byteorder != "little":
        raise InputError("the torch renderer reads int64 keys as int32 halves and needs a "
                         "little-endian machine; use the jax renderer here")
    if num_tri + _SPARE_PLANES > _MAX_INDEX or images * n * n > _MAX_INDEX:
        raise InputError(f"{images} images of {num_tri // max(images, 1)} faces at {n} x {n} "
                         f"pixels are more triangles or pixels than one render can index "
                         f"(2^31); render the batch in parts")
    _, _, _, spare = _pixel_tables(n, float(cameras.tan_half_fov), corners.dtype, device)
    keys = (spare + num_tri).repeat(images)
    if num_tri == 0 or images == 0:
        return keys
    box, det, visible = _screen_boxes(corners, cameras)

    # Keep only triangles with a non-empty box; `index` is image * F + face.
    index = visible.nonzero().squeeze(1)
    if index.numel() == 0:
        return keys
    tri = corners.reshape(9, -1).index_select(1, index).reshape(3, 3, -1)
    box, det = box.index_select(1, index), det.index_select(0, index)
    heights = box[3] - box[1] + 1
    areas = (box[2] - box[0] + 1) * heights
    # Edge functions E_k = r . (v_i x v_j) = a_k x + e_k y + g_k for r = (x, y, 1), oriented
    # so that inside means every E_k >= 0; then 1 / z = sum_k E_k / |det|.
    edges = cross(tri.roll(-1, 1), tri.roll(-2, 1), dim=0) * torch.sign(det)  # (3, 3, T)
    a, e, g = edges  # (3 edges, T) each
    # E_k >= 0 <=> x >= s_k y + q_k where a_k > 0 (a lower bound), x <= where a_k < 0 (upper);
    # an edge with a_k = 0 is horizontal in the image and E_k = e_k y + g_k decides whole rows.
    # Bounds an edge does not impose are -inf / +inf (slope 0), and a non-horizontal edge
    # has E = 0 + 0 y in the horizontal rows: each row takes one max and two mins.
    horizontal, lower, upper = a == 0, a > 0, a < 0
    a_safe = _where(horizontal, torch.ones_like(a), a)
    slope, intercept = -e / a_safe, -g / a_safe
    zero = torch.zeros_like(a)
    inf = torch.full_like(a, float("inf"))
    image = torch.div(index, num_tri // images, rounding_mode="floor")
    # Per triangle: 1 / z = alpha x + (E y + G) / |det| with (A, E, G) the sums of the edges.
    absdet = det.abs()
    plane = edges[:, 0] + edges[:, 1] + edges[:, 2]  # (3, T)
    alpha = plane[0] / absdet
    tri_floats = torch.cat([  # (22, T): slopes (9), intercepts (9) of the three roles, E, G...
        _where(lower, slope, zero), _where(upper, slope, zero), _where(horizontal, e, zero),
        _where(lower, intercept, -inf), _where(upper, intercept, inf),
        _where(horizontal, g, zero), plane[1:], absdet[None], alpha[None]])
    c, _, _, _ = _pixel_tables(n, float(cameras.tan_half_fov), corners.dtype, device)
    minus_c = -c
    t, half = cameras.tan_half_fov, n / 2
    near_bits, far_bits = (int(np.array([1 / d], np.float32).view(np.int32)[0])
                           for d in (cameras.near, cameras.far))

    # One host read for the sizes (they decide the chunks); most scenes need a single chunk.
    largest, total_area, total_rows = torch.stack(
        [areas.max(), areas.sum(), heights.sum()]).tolist()
    budget = max(int(max_pairs), largest)
    if total_area <= budget:
        chunks = [(0, len(areas), total_rows)]
    else:
        starts = torch.cumsum(areas, 0) - areas
        chunk_of = torch.div(starts, budget, rounding_mode="floor")
        bounds = torch.searchsorted(chunk_of, torch.arange(int(chunk_of[-1]) + 2,
                                                           device=device)).tolist()
        chunks = [(lo, hi, None) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
                  if hi > lo]
    # Per triangle, what its rows need: the offset of its first row, its first and last
    # column, its image's first pixel and its index.
    tri_ints = torch.stack([torch.cumsum(heights, 0) - heights - box[1], box[0], box[2],
                            image * (n * n), index])  # (5, T)
    # Column coordinate of every pixel (c[j] at pixel i n + j of an image, for any image).
    cx = c.repeat(images * n)
    for lo, hi, row_count in chunks:
        # Rows: one entry per (triangle, row of its box).
        h = heights[lo:hi]
        if row_count is None:
            row_count = int(h.sum())
        owner = torch.repeat_interleave(torch.arange(lo, hi, device=device), h,
                                        output_size=row_count)
        first_row, j0, j1, image_pixel, tri_index = tri_ints.index_select(1, owner)
        rf = tri_floats.index_select(1, owner)
        row = torch.arange(row_count, device=device) - first_row
        if lo:  # the first-row offsets count the rows of the chunks before
            row += heights[:lo].sum()
        ry = minus_c.index_select(0, row)
        bound = torch.addcmul(rf[9:18], rf[:9], ry)  # (9, R): lower, upper, horizontal
        cols = ((torch.stack([bound[:3].amax(0), bound[3:6].amin(0)]) / t + 1) * half
                - 0.5).clamp(-1.0, float(n))
        col_lo = torch.maximum(torch.ceil(cols[0]).to(torch.int64), j0)
        col_hi = torch.minimum(torch.floor(cols[1]).to(torch.int64), j1)
        # A horizontal edge with E < 0 on the row blocks it.
        width = (col_hi - col_lo + 1).clamp_(min=0).mul_(bound[6:9].amin(0) >= 0)
        span_start = torch.cumsum(width, 0) - width
        pairs = int(span_start[-1] + width[-1])
        if pairs == 0:
            continue
        # Per row, packed so that each pixel gathers it in two reads: a key template (the
        # triangle index in its low half, the offset from the running pair count to the pixel
        # index in its high half, two int32), and 1 / z = alpha x + beta along the row.
        offset = image_pixel + row * n + col_lo - span_start
        template = torch.stack([tri_index, offset], dim=1).to(torch.int32).view(torch.int64)
        beta = torch.addcmul(rf[19], rf[18], ry) / rf[20]
        line = _pack(torch.stack([rf[21], beta], dim=1))
        # Pixels: one entry per pixel of every span; `which` says whose span it is.
        which = torch.repeat_interleave(width, output_size=pairs)
        key = template.squeeze(1).index_select(0, which)
        halves = key.view(torch.int32).view(pairs, 2)  # little-endian: (low, high)
        pixel = torch.arange(pairs, device=device).add_(halves[:, 1])
        ab = _unpack(line.index_select(0, which), corners.dtype)
        inv_depth = torch.addcmul(ab[:, 1], ab[:, 0], cx.index_select(0, pixel))
        # The high half becomes the float32 bits of 1 / z, or -1 (a negative key, which
        # never wins) outside the clip range 1 / far <= 1 / z <= 1 / near or for NaN: positive
        # floats order like their bits, so (near - bits) | (bits - far) < 0 says outside.
        bits = inv_depth.to(torch.float32).view(torch.int32)
        outside = (near_bits - bits).bitwise_or_(bits - far_bits).bitwise_right_shift_(31)
        torch.bitwise_or(bits, outside, out=halves[:, 1])
        keys.scatter_reduce_(0, pixel, key, reduce="amax", include_self=True)
    return keys


def _where(condition: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``torch.where(condition, x, y)`` for same-shaped tensors of a 4- or 8-byte type, without
    gradient: on a CPU as bit operations (several times faster there than ``torch.where``)."""
    if condition.device.type != "cpu" or x.element_size() not in (4, 8):
        return torch.where(condition, x, y)
    bits = torch.int32 if x.element_size() == 4 else torch.int64
    xb, yb = x.view(bits), y.view(bits)
    return ((xb ^ yb) & condition.to(bits).neg_() ^ yb).view(x.dtype)


def _pack(pairs: torch.Tensor) -> torch.Tensor:
    """``(M, 2)`` floats as ``(M,)`` elements of twice their size (bits unchanged), for a
    one-dimensional gather (much faster than a gather of rows on a CPU)."""
    wide = torch.int64 if pairs.dtype == torch.float32 else torch.complex128
    return pairs.contiguous().view(wide).squeeze(1)


def _unpack(packed: torch.Tensor, dtype) -> torch.Tensor:
    """The inverse of :func:`_pack`: ``(M, 2)`` of `dtype`."""
    if packed.dtype == torch.complex128:
        packed = torch.view_as_real(packed)
    return packed.view(dtype).reshape(-1, 2)


def far_key(cameras) -> int:
    """The smallest key of a pixel in front of the far plane (``1 / z >= 1 / far``, compared
    in float32)."""
    bits = int(np.array([1 / cameras.far], np.float32).view(np.int32)[0])
    return bits << _INDEX_BITS


def decode_keys(keys: torch.Tensor, cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """``(covered, index)`` of stage-one keys: whether a triangle is within the clip range at
    each pixel and its index ``image F + face``, a spare plane's where not covered (an int32
    view of the keys' low halves)."""
    return keys >= far_key(cameras), keys.view(torch.int32)[..., 0::2]


def triangle_columns(triangles: torch.Tensor) -> torch.Tensor:
    """``(3 coordinates, 3 corners, T)`` of triangles ``(..., 3, 3)`` (differentiable)."""
    return triangles.reshape(-1, 3, 3).permute(2, 1, 0)


def winning_faces(triangles: torch.Tensor, cameras,
                  max_pairs: int = DEFAULT_MAX_PAIRS) -> torch.Tensor:
    """Stage one as face indices: ``(B, V, H, W)`` int64 index of the visible face of each
    pixel, ``-1`` where nothing is hit (:func:`nearest_keys` of ``(B, V, F, 3, 3)``
    view-space corners)."""
    B, V, F = triangles.shape[:3]
    n = cameras.resolution
    keys = nearest_keys(triangle_columns(triangles), B * V, cameras, max_pairs)
    covered, index = decode_keys(keys.reshape(B * V, n * n), cameras)
    image = torch.arange(B * V, device=keys.device)[:, None]
    return torch.where(covered, index - image * F, -1).reshape(B, V, n, n)


class _PlaneDepth(torch.autograd.Function):
    """``z = d / (n . r)`` at every pixel from the face plane ``(n, d)`` of its winning
    triangle, 0 where none; dense over the images (no index lists). The backward is written out
    (``dz/dd = 1 / (n . r)``, ``dz/dn = -z r / (n . r)``): a few passes over the pixels.

    Uncovered pixels read the plane ``(0, 0, 1, 0)`` (``n . r = 1``, ``z = 0``, exactly) from
    spare rows past the real planes (stage one's keys name them), and send their gradients
    there, spread over several rows so that no one address takes every atomic add on a GPU.
    A plane's four numbers travel as one or two complex numbers (bits unchanged): a gather or
    scatter-add of those is one pass, much faster on a CPU than one of rows, and adds the
    components as the reals would be."""

    @staticmethod
    def forward(ctx, planes, index, rays, minus_rays):
        images, pixels = index.shape
        target = index.reshape(-1)
        padded = torch.cat([planes, _constants(planes.dtype, planes.device).spare_planes])
        wide = padded.view(torch.complex128)  # (M, 1) for float32, (M, 2) for float64
        plane = torch.view_as_real(wide.index_select(0, target) if wide.shape[1] > 1 else
                                   wide.squeeze(1).index_select(0, target))
        plane = plane.view(planes.dtype).reshape(images, pixels, 4)
        inv = 1 / (plane[..., 0] * rays[0] + plane[..., 1] * rays[1] + plane[..., 2])
        z = plane[..., 3] * inv
        ctx.save_for_backward(target, minus_rays, inv, z)
        ctx.num_planes = planes.shape[0]
        return z

    @staticmethod
    def backward(ctx, grad_depth):
        target, minus_rays, inv, z = ctx.saved_tensors
        g = grad_depth * inv
        gz = g * z
        # Per pixel (dz/dn, dz/dd) = (-gz r, g), as complex pairs (x, y) and (1, d); the
        # product of a real and a complex number is the two real products.
        pairs = ((gz * minus_rays).reshape(-1), torch.complex(-gz, g).reshape(-1))
        sums = [torch.zeros(ctx.num_planes + _SPARE_PLANES, dtype=p.dtype, device=p.device)
                .scatter_add_(0, target, p) for p in pairs]
        grad = torch.stack([torch.view_as_real(s) for s in sums], dim=1).reshape(-1, 4)
        return grad[:ctx.num_planes], None, None, None


def face_planes(corners: torch.Tensor) -> torch.Tensor:
    """``(T, 4)`` plane ``(n, n . v0)`` of triangles ``(3, 3, T)`` (coordinate, corner),
    ``n = (v1 - v0) x (v2 - v0)`` (differentiable)."""
    v0 = corners[:, 0]
    sides = corners[:, 1:] - v0[:, None]
    normal = cross(sides[:, 0], sides[:, 1], dim=0)
    offset = normal * v0
    return torch.cat([normal, (offset[0] + offset[1] + offset[2])[None]]).t()


def depth_of_winners(corners: torch.Tensor, index: torch.Tensor, cameras) -> torch.Tensor:
    """Stage two: differentiable depth of the winning triangles of stage one.

    **Arguments:**

    - `corners`: ``(3, 3, I F)`` view-space corners (:func:`corner_columns`; the gradient
      flows to these).
    - `index`: ``(I, H W)`` each pixel's triangle ``image F + face``, or where no triangle
      covers it a spare plane ``I F + k``, ``0 <= k < 256`` (:func:`decode_keys` of
      :func:`nearest_keys`).
    - `cameras`: the cameras (for the pixel rays).

    **Returns:** ``(I, H, W)`` depth ``z = (n . v0) / (n . r)``, 0 where not covered.
    """
    images = index.shape[0]
    n = cameras.resolution
    _, rays, minus_rays, _ = _pixel_tables(n, float(cameras.tan_half_fov), corners.dtype,
                                           corners.device)
    depth = _PlaneDepth.apply(face_planes(corners), index, rays, minus_rays)
    return depth.reshape(images, n, n)


def depth_from_triangles(triangles: torch.Tensor, face_ids: torch.Tensor,
                         cameras) -> torch.Tensor:
    """Stage two from face indices: ``(B, V, H, W)`` depth of the given winning faces of
    view-space corners ``(B, V, F, 3, 3)`` (``face_ids`` ``-1``: none, depth 0)."""
    B, V, F = triangles.shape[:3]
    n = cameras.resolution
    ids = face_ids.reshape(B * V, n * n)
    image = torch.arange(B * V, device=ids.device)[:, None]
    _, _, _, spare = _pixel_tables(n, float(cameras.tan_half_fov), triangles.dtype,
                                   triangles.device)
    index = torch.where(ids >= 0, image * F + ids, spare + B * V * F)
    return depth_of_winners(triangle_columns(triangles), index, cameras).reshape(B, V, n, n)


def depth_from_faces(view_vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor,
                     cameras) -> torch.Tensor:
    """:func:`depth_from_triangles` of the faces of view-space vertices ``(B, V, Nv, 3)``."""
    return depth_from_triangles(gather_triangles(view_vertices, faces), face_ids, cameras)


# ------------------------------------------------------------------------------------------
# smooth coverage


class Records(NamedTuple):
    """:class:`cablegrad.renderers._coverage.Records` as torch tensors on the device (the same
    fields and meaning)."""

    pixel: torch.Tensor
    image: torch.Tensor
    covered: torch.Tensor
    start: torch.Tensor
    end: torch.Tensor
    inner: torch.Tensor
    outer: torch.Tensor
    valid: torch.Tensor
    outer_sign: torch.Tensor
    orientation: torch.Tensor

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.pixel.shape[0])


class SilhouetteEdges(NamedTuple):
    """The mesh's half-edges as smooth coverage tests them, device tensors ``(3 F,)``
    (:func:`cablegrad.renderers._coverage.half_edges`): their ends, the third corner of their
    inner face and of their outer face (``-1``: none), and the outer face (``-1``: none)."""

    start: torch.Tensor
    end: torch.Tensor
    inner: torch.Tensor
    outer: torch.Tensor
    across: torch.Tensor
    closed: bool = False  # every edge has two faces (known on the host)

    @staticmethod
    def of(faces: np.ndarray, device) -> SilhouetteEdges:
        """The half-edges of an ``(F, 3)`` face list (numpy)."""
        from cablegrad.renderers._coverage import edge_neighbours, half_edges

        faces = np.asarray(faces, np.int64)
        nb = edge_neighbours(faces)
        table = np.concatenate([half_edges(faces, nb), nb.reshape(1, -1)])
        return SilhouetteEdges(*torch.as_tensor(table).to(device).unbind(0),
                               closed=bool((nb >= 0).all()))


def _stable_lexsort(minor: torch.Tensor, major: torch.Tensor) -> torch.Tensor:
    """``np.lexsort((minor, major))``: the order sorting by `major`, ties by `minor`, ties of
    both in input order."""
    order = torch.sort(minor, stable=True).indices
    return order.index_select(0, torch.sort(major.index_select(0, order), stable=True).indices)


def _groups(sorted_pixel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(group, slot)`` of entries sorted by pixel: which pixel's group each is (0, 1, ...)
    and its rank within that group."""
    first = torch.ones_like(sorted_pixel, dtype=torch.bool)
    first[1:] = sorted_pixel[1:] != sorted_pixel[:-1]
    group = torch.cumsum(first, 0) - 1
    ar = torch.arange(sorted_pixel.shape[0], device=sorted_pixel.device)
    start = torch.where(first, ar, 0).cummax(0).values
    return group, ar - start


def _no_records(device, dtype) -> Records:
    z = torch.zeros(0, dtype=torch.int64, device=device)
    e = torch.zeros((0, 1), dtype=torch.int64, device=device)
    return Records(z, z, torch.zeros(0, dtype=torch.bool, device=device), e, e, e, e,
                   torch.zeros((0, 1), dtype=torch.bool, device=device),
                   torch.ones((0, 1), dtype=torch.float64, device=device),
                   torch.ones((), dtype=torch.float64, device=device))


class SoftSet(NamedTuple):
    """The soft pixels of one rasterization in flat form (what :func:`smooth_coverage`
    consumes; :func:`find_records` lays it out as :class:`Records`): ``E`` candidate
    half-edges (and clip lines), ``N`` records (a pixel and one of its half-edges), sorted by
    pixel and, within a pixel, front to back, and ``P`` pixels of up to ``K`` records.

    **Fields:**

    - `image`, `start`, `end`, `inner`, `outer`: ``(E,)`` the candidates' image and vertices
      (the fields of :class:`cablegrad.renderers._coverage.Records`).
    - `owner`: ``(N,)`` each record's candidate; `sign`: ``(N,)`` its ``outer_sign``.
    - `group`, `slot`: ``(N,)`` its pixel (0 to ``P - 1``) and rank within that pixel.
    - `pixel`, `covered`: ``(P,)`` flat pixel index and hard coverage; `head`: ``(P,)`` each
      pixel's first record.
    - `shape`: ``(P, K)``; `orientation`: as in :class:`Records`.
    """

    image: torch.Tensor
    start: torch.Tensor
    end: torch.Tensor
    inner: torch.Tensor
    outer: torch.Tensor
    owner: torch.Tensor
    sign: torch.Tensor
    group: torch.Tensor
    slot: torch.Tensor
    pixel: torch.Tensor
    covered: torch.Tensor
    head: torch.Tensor
    shape: tuple[int, int]
    orientation: torch.Tensor

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.pixel.shape[0])


def find_records(covered: torch.Tensor, depth: torch.Tensor, vertices: torch.Tensor,
                 faces: torch.Tensor, edges: SilhouetteEdges, cameras,
                 width: float, faces_seen: torch.Tensor) -> Records:
    """:func:`cablegrad.renderers._coverage.find_records` on the device: the same records from
    the same float64 arithmetic (the numpy function is the reference; a test holds them equal),
    with no copy to the host but a few scalar sizes. The arguments are :func:`find_soft`'s.

    **Returns:** :class:`Records` (int64, bool and float64 tensors on the device).
    """
    soft = find_soft(covered, depth, vertices, faces, edges, cameras, width, faces_seen)
    if soft is None:
        return _no_records(covered.device, torch.float64)
    P, K = soft.shape
    at = (soft.group, soft.slot)
    device = covered.device
    table = torch.zeros((4, P, K), dtype=torch.int64, device=device)
    ints = torch.stack([soft.start, soft.end, soft.inner, soft.outer]).index_select(1, soft.owner)
    for k in range(4):
        table[k].index_put_(at, ints[k])
    valid = torch.zeros((P, K), dtype=torch.bool, device=device).index_put_(
        at, torch.ones_like(soft.group, dtype=torch.bool))
    outer_sign = torch.ones((P, K), dtype=torch.float64, device=device).index_put_(at, soft.sign)
    return Records(soft.pixel, torch.div(soft.pixel, covered.shape[1] * covered.shape[2],
                                         rounding_mode="floor"),
                   soft.covered, *table.unbind(0), valid, outer_sign, soft.orientation)


def find_soft(covered: torch.Tensor, depth: torch.Tensor, vertices: torch.Tensor,
              faces: torch.Tensor, edges: SilhouetteEdges, cameras,
              width: float, faces_seen: torch.Tensor) -> SoftSet | None:
    """The soft pixels and their half-edges (:func:`find_records`) in flat form, or None where
    there are none.

    **Arguments:**

    - `covered`: ``(I, H, W)`` bool, the hard coverage; `depth`: ``(I, H, W)`` hard depth.
    - `vertices`: ``(B, Nv, 3)`` world positions (``I = B V``); `faces`: ``(F, 3)`` int64.
    - `edges`: the faces' :class:`SilhouetteEdges`.
    - `cameras`, `width`: the cameras and the soft width in pixels.
    - `faces_seen`: ``(I, H, W)`` int64 winning face of each pixel, ``-1`` where none.

    **Returns:** :class:`SoftSet` (int64, bool and float64 tensors on the device) or None.
    """
    from cablegrad.renderers._coverage import (
        CLIP_LINE,
        THIN_HEIGHT,
        corner_triple_product,
        segment_ends,
    )

    I, H, W = covered.shape
    device = covered.device
    f64 = torch.float64
    F = faces.shape[0]
    if F == 0 or I == 0:
        return None
    # The view transform in float64, from the world positions, as the numpy code does.
    world = vertices.detach().to(f64)
    rot, cen = camera_tensors(cameras, f64, device)
    rel = world[:, None] - cen[None, :, None]
    rcol = rot[None, :, None]  # (1, V, 1, 3, 3): rcol[..., j] is column j
    vv = (rcol[..., 0] * rel[..., 0:1] + rcol[..., 1] * rel[..., 1:2]
          + rcol[..., 2] * rel[..., 2:3]).reshape(I, -1, 3)
    Nv = vv.shape[1]
    n, t = cameras.resolution, cameras.tan_half_fov
    half = n / 2
    x, y, z = vv.unbind(-1)
    pix = torch.stack([(x / z / t + 1) * half - 0.5, (1 - y / z / t) * half - 0.5], -1)
    tri = pix[:, faces]  # (I, F, 3, 2)
    height = _face_height_np_order(tri)  # (I, F)
    # A face reaching in front of the near plane has no bounded projection: it counts as seen
    # well or facing away by the sign of v0 . (v1 x v2) (negative: facing the camera).
    t3 = vv[:, faces]  # (I, F, 3, 3)
    det = corner_triple_product(t3)
    in_front = (t3[..., 2] >= cameras.near).all(-1)
    # The mesh's orientation (outward or inward faces), from the faces the pixels see.
    if edges.closed:  # a closed mesh: from its signed volume, as the numpy finder
        orientation = torch.where(det[0].sum() > 0, -1.0, 1.0).to(f64)
    else:  # from the faces the pixels see
        winner = faces_seen.reshape(I, -1)
        seen = torch.where(in_front, torch.sign(det), 0.0).gather(1, winner.clamp(min=0))
        orientation = torch.where((seen * (winner >= 0)).sum() >= 0, 1.0, -1.0).to(f64)
    height = torch.where(in_front, orientation * height,
                         torch.where(det * orientation > 0, float("inf"), -1.0))
    face = torch.arange(F, device=device).repeat_interleave(3)
    h_outer = torch.where(edges.across >= 0, height.index_select(1, edges.across.clamp(min=0)),
                          -1.0)
    near = cameras.near
    ahead = z >= near  # (I, Nv)
    # A half-edge with an end in front of the near plane is cut there (segment_ends).
    ok = ahead.index_select(1, edges.start) | ahead.index_select(1, edges.end)
    cand = ok & (height.index_select(1, face) > 0) & (h_outer < THIN_HEIGHT)
    img, e = cand.nonzero().unbind(1)
    a, b = edges.start.index_select(0, e), edges.end.index_select(0, e)
    c3, o3 = edges.inner.index_select(0, e), edges.outer.index_select(0, e)
    # Near-plane clip lines (as the numpy finder): inner = the corner alone on its side.
    front = ~ahead[:, faces]  # (I, F, 3)
    n_front = front.sum(-1)
    ci, cf = ((n_front > 0) & (n_front < 3)).nonzero().unbind(1)
    fr = front[ci, cf].to(torch.int8)
    lone = torch.where(n_front[ci, cf] == 1, fr.argmax(-1), (1 - fr).argmax(-1))
    cut = faces.index_select(0, cf)
    rows = torch.arange(cf.numel(), device=device)
    img = torch.cat([img, ci])
    a = torch.cat([a, cut[rows, (lone + 1) % 3]])
    b = torch.cat([b, cut[rows, (lone + 2) % 3]])
    c3 = torch.cat([c3, cut[rows, lone]])
    o3 = torch.cat([o3, torch.full_like(cf, CLIP_LINE)])
    if img.numel() == 0:
        return None
    clip = o3 == CLIP_LINE
    flat_vv = vv.reshape(-1, 3)
    va, vb = flat_vv.index_select(0, a + img * Nv), flat_vv.index_select(0, b + img * Nv)
    vc = flat_vv.index_select(0, c3 + img * Nv)
    qa, qb = segment_ends(va, vb, vc, clip, near, torch.where)

    def to_pix(q):
        return torch.stack([(q[:, 0] / q[:, 2] / t + 1) * half - 0.5,
                            (1 - q[:, 1] / q[:, 2] / t) * half - 0.5], -1)

    pa, pb = to_pix(qa), to_pix(qb)
    # The inner face's side of the segment (as the numpy finder).
    mid = 0.5 * (qa + qb)
    corner = torch.where(clip[:, None] & (vc[:, 2] < near)[:, None], 0.5 * (va + vb), vc)
    s = (0.5 * (mid[:, 2] - near)) / torch.clamp(mid[:, 2] - corner[:, 2], min=1e-300)
    pc = to_pix(torch.where((corner[:, 2] >= near)[:, None], corner,
                            mid + s[:, None] * (corner - mid)))
    za, zb = qa[:, 2], qb[:, 2]
    lo = torch.floor(torch.minimum(pa, pb) - width).clamp(0, n - 1).to(torch.int64)
    hi = torch.ceil(torch.maximum(pa, pb) + width).clamp(0, n - 1).to(torch.int64)
    rows = hi[:, 1] - lo[:, 1] + 1  # lo <= hi always
    # The pixels of each half-edge's box, row by row (each row's pixels one run): what the
    # tests below need of a row is gathered once per row, and per pixel only its column.
    # Per half-edge, the numbers every pixel of its box shares (the reference's arithmetic:
    # the same bits as computing them per pixel).
    ab0, ab1 = pb[:, 0] - pa[:, 0], pb[:, 1] - pa[:, 1]
    den = ab0 * ab0 + ab1 * ab1
    den = torch.where(den > 0, den, 1.0)
    side_c = ab0 * (pc[:, 1] - pa[:, 1]) - ab1 * (pc[:, 0] - pa[:, 0])
    row_edge = torch.repeat_interleave(torch.arange(img.numel(), device=device), rows)
    if row_edge.numel() == 0:
        return None
    row_first = torch.cumsum(rows, 0) - rows
    y = lo[:, 1].index_select(0, row_edge) + (torch.arange(row_edge.numel(), device=device)
                                              - row_first.index_select(0, row_edge))
    p1 = y.to(f64)
    e_pa0, e_pa1, e_ab0, e_ab1, e_den, e_side_c = torch.stack(
        [pa[:, 0], pa[:, 1], ab0, ab1, den, side_c], 1).index_select(0, row_edge).unbind(1)
    r1 = p1 - e_pa1
    # Each row's pixels that can pass the tests below: within `width` of the part of the
    # segment in the row's slab |y' - y| <= width and of the segment's line, on its outer side.
    # The bounds are widened by BAND_SLACK px (float64 rounding is ~1e-13 px here) so they
    # never cut off a pixel the exact tests keep: the records are those of the whole box.
    row_lo, row_hi = _row_band(p1, e_pa0, e_pa1, e_ab0, e_ab1, e_side_c, width,
                               lo[:, 0].index_select(0, row_edge),
                               hi[:, 0].index_select(0, row_edge))
    row_cols = (row_hi - row_lo + 1).clamp(min=0)
    # Per row: its edge, first column and y, and the row's shares of u and of the side test.
    row_ints = torch.stack([row_edge, row_lo, torch.cumsum(row_cols, 0) - row_cols, y], 1)
    row_floats = torch.stack([p1, r1 * e_ab1, e_ab0 * r1, e_pa0, e_pa1, e_ab0, e_ab1, e_den,
                              e_side_c], 1)
    owner_row = torch.repeat_interleave(torch.arange(row_edge.numel(), device=device), row_cols)
    owner, lx, first, px1 = row_ints.index_select(0, owner_row).unbind(1)
    p1, r1ab1, ab0r1, pa0, pa1, ab0, ab1, den, side_c = row_floats.index_select(
        0, owner_row).unbind(1)
    px0 = lx + (torch.arange(owner.numel(), device=device) - first)
    p0 = px0.to(f64)
    r0 = p0 - pa0
    u = ((r0 * ab0 + r1ab1) / den).clamp(0.0, 1.0)
    g0, g1 = p0 - (pa0 + u * ab0), p1 - (pa1 + u * ab1)
    dist = torch.sqrt(g0 * g0 + g1 * g1)
    # The outer side: the pixel and the inner face on opposite sides of the edge's line.
    side_p = ab0r1 - ab1 * r0
    # The geometric tests first, then the pixels' hard coverage and depth for the few left
    # (the same arithmetic per entry as the reference, in the same order).
    near_side = ((dist < width) & (side_p * side_c < 0)).nonzero().squeeze(1)
    if near_side.numel() == 0:
        return None
    px0, px1, u, owner, side_c = (v.index_select(0, near_side)
                                  for v in (px0, px1, u, owner, side_c))
    img_o, za, zb = (v.index_select(0, owner) for v in (img, za, zb))
    pixel = (img_o * H + px1) * W + px0
    hit = covered.reshape(-1).index_select(0, pixel)
    z_edge = 1 / ((1 - u) / za + u / zb)
    z_hard = depth.reshape(-1).index_select(0, pixel)
    kept = (~hit | (z_edge < z_hard * (1 - 1e-6))).nonzero().squeeze(1)
    if kept.numel() == 0:
        return None
    pixel, owner, hit, z_edge = (v.index_select(0, kept) for v in (pixel, owner, hit, z_edge))
    sign = torch.where(side_c.index_select(0, kept) > 0, -1.0, 1.0).to(f64)
    # Per pixel, sorted front to back (ties in half-edge order).
    order = _stable_lexsort(z_edge, pixel)
    pixel, owner, hit, sign = (v.index_select(0, order) for v in (pixel, owner, hit, sign))
    group, slot = _groups(pixel)
    P, K = (int(v) + 1 for v in torch.stack([group[-1], slot.max()]).tolist())
    # Per pixel: its group's first entry (every entry of a group has its pixel and coverage).
    head = torch.zeros(P, dtype=torch.int64, device=device).index_put_(
        (group,), torch.arange(group.numel(), device=device))
    return SoftSet(img, a, b, c3, o3, owner, sign, group, slot, pixel.index_select(0, head),
                   hit.index_select(0, head), head, (P, K), orientation)


#: How far (pixels) :func:`_row_band` widens each row's band of candidate pixels beyond its
#: exact bounds, for rounding: far above float64's error, far below a pixel.
BAND_SLACK = 1e-6


def _row_band(y, pa0, pa1, ab0, ab1, side_c, width: float, box_lo, box_hi):
    """The columns ``[first, last]`` (int64, ``last < first`` where none) of each row's
    pixels that can lie within `width` of their half-edge's segment, on the outer side of its
    line: a superset (by :data:`BAND_SLACK`) of the pixels :func:`find_soft`'s float64 tests
    keep, within the box ``[box_lo, box_hi]``.

    A pixel centre ``(x, y)`` within `width` of a segment point ``q`` has ``|q_y - y| <
    width``: ``q`` lies on the part of the segment in that slab, and ``x`` within `width` of
    that part's x range. It is also within `width` of the segment's line, and on its outer
    side (``side_p side_c < 0``, ``side_p`` linear in ``x`` with slope ``-ab1``): an interval
    of the row from where the row meets the line, ``width |ab| / |ab1|`` long.

    **Arguments:** per row, `y` its centre's y (float64), `pa0`, `pa1` the segment's first end,
    `ab0`, `ab1` its direction, `side_c` the inner face's side; `width`; `box_lo`, `box_hi`
    the box's columns.

    **Returns:** ``(first, last)`` int64 column bounds per row.
    """
    flat = ab1 == 0
    safe_ab1 = torch.where(flat, 1.0, ab1)
    slab = width + BAND_SLACK  # the slab's half-height, widened for rounding as well
    s1 = (y - slab - pa1) / safe_ab1
    s2 = (y + slab - pa1) / safe_ab1
    s_lo = torch.where(flat, 0.0, torch.minimum(s1, s2))
    s_hi = torch.where(flat, 1.0, torch.maximum(s1, s2))
    empty = (s_lo > 1) | (s_hi < 0) | (flat & ((y - pa1).abs() > slab))
    x1 = pa0 + s_lo.clamp(0.0, 1.0) * ab0
    x2 = pa0 + s_hi.clamp(0.0, 1.0) * ab0
    x_lo = torch.minimum(x1, x2) - (width + BAND_SLACK)
    x_hi = torch.maximum(x1, x2) + (width + BAND_SLACK)
    # Within `width` of the segment is within `width` of its line: |side_p| < width |ab|,
    # `reach` on either side of the row's crossing x_line with the line. The outer side:
    # side_p(x) = ab0 (y - pa1) - ab1 (x - pa0) has the sign opposite to side_c beyond
    # x_line on the side where -ab1 side_c < 0, so one half of the strip is kept. The
    # crossing's rounding grows with its distance from pa0 (a line near the horizontal):
    # its slack is relative.
    offset = ab0 * (y - pa1) / safe_ab1
    x_line = pa0 + offset
    reach = width * torch.sqrt(ab0 * ab0 + ab1 * ab1) / safe_ab1.abs()
    slack = BAND_SLACK * (1 + offset.abs() + reach)
    keep_above = (-safe_ab1 * side_c) < 0  # side_p side_c falls with x: x > x_line
    strip_lo = torch.where(keep_above, x_line, x_line - reach) - slack
    strip_hi = torch.where(keep_above, x_line + reach, x_line) + slack
    x_lo = torch.where(flat, x_lo, torch.maximum(x_lo, strip_lo))
    x_hi = torch.where(flat, x_hi, torch.minimum(x_hi, strip_hi))
    big = 4.0 * 2**40  # keeps the int64 conversion of far bounds defined
    first = torch.maximum(torch.ceil(x_lo.clamp(-big, big)).to(torch.int64), box_lo)
    last = torch.minimum(torch.floor(x_hi.clamp(-big, big)).to(torch.int64), box_hi)
    return first, torch.where(empty, first - 1, last)


def _face_height_np_order(tri: torch.Tensor) -> torch.Tensor:
    """:func:`cablegrad.renderers._coverage.face_heights` of ``(..., 3, 2)`` corners, with
    its arithmetic (so the records match the numpy reference's)."""
    p0, p1, p2 = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    a, b = p1 - p0, p2 - p0
    area2 = a[..., 1] * b[..., 0] - a[..., 0] * b[..., 1]
    s0, s1, s2 = p1 - p0, p2 - p1, p0 - p2
    longest = torch.maximum(torch.maximum(torch.sqrt((s0 * s0).sum(-1)),
                                          torch.sqrt((s1 * s1).sum(-1))),
                            torch.sqrt((s2 * s2).sum(-1)))
    return area2 / torch.where(longest > 0, longest, 1.0)


def _face_height(p0: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor) -> torch.Tensor:
    """:func:`cablegrad.renderers._coverage.face_heights` of the triangles with projected
    corners ``p0, p1, p2`` (``(..., 2)`` each), differentiably."""
    a, b = p1 - p0, p2 - p0
    area2 = a[..., 1] * b[..., 0] - a[..., 0] * b[..., 1]
    c = p0 - p2
    longest = torch.sqrt(torch.stack([(a * a).sum(-1), ((p2 - p1) ** 2).sum(-1), (c * c).sum(-1)]
                                     ).amax(0).clamp(min=1e-30))
    return area2 / longest


def _outer_height(po, pb, pa, p3, near: float, facing) -> torch.Tensor:
    """:func:`_face_height` of the face with projected corners ``po, pb, pa`` and view-space
    corners ``p3`` (``(..., 3, 3)``), or where it reaches in front of the near plane (no
    bounded projection) +inf or -1 by the sign of its ``v0 . (v1 x v2)`` (as the finder)."""
    vo, vb, va = p3[..., 0, :], p3[..., 1, :], p3[..., 2, :]
    det = (vo * torch.linalg.cross(vb, va)).sum(-1).detach()
    in_front = (vo[..., 2] >= near) & (vb[..., 2] >= near) & (va[..., 2] >= near)
    far_side = facing * torch.where(det * facing > 0, float("inf"), -1.0).to(po.dtype)
    return torch.where(in_front, _face_height(po, pb, pa), far_side)


def _thinness(height: torch.Tensor) -> torch.Tensor:
    """:func:`cablegrad.renderers._coverage.thinness`."""
    from cablegrad.renderers._coverage import THIN_HEIGHT

    return (1 - height / THIN_HEIGHT).clamp(0.0, 1.0)


def smooth_coverage(view_vertices: torch.Tensor, depth: torch.Tensor, covered: torch.Tensor,
                    soft: SoftSet | None, cameras, width: float
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth mode: depth and coverage with the soft outline of `soft` (:func:`find_soft`),
    differentiable in the vertices.

    **Arguments:**

    - `view_vertices`: ``(B, V, Nv, 3)`` view-space vertices (the gradient flows to these).
    - `depth`: ``(B, V, H, W)`` hard depth (stage two).
    - `covered`: ``(B, V, H, W)`` hard coverage (bool); `soft`: the soft pixels (None: none).
    - `cameras`: the cameras; `width`: the soft width in pixels.

    **Returns:** ``(depth, coverage)``. Each recorded edge ``e`` of a pixel has opacity
    ``a_e = profile(d_e)`` (:func:`cablegrad.renderers._coverage.profile`) for its distance
    ``d_e`` (pixels) and depth ``z_e`` (perspective correct, at its nearest point); they are
    composited front to back with weights ``w_e = a_e prod_{front} (1 - a)``. A covered pixel
    keeps coverage 1 and gets ``T z_hard + sum w_e z_e`` (``T = prod (1 - a)``; with no edge in
    front, its hard depth exactly); an uncovered one gets coverage ``profile(min_e d_e)`` (the
    profile of its distance to the mesh's projection, without the opacities' fades) and depth
    ``sum w_e z_e / (1 - T)``.

    What depends on a half-edge only (its projected ends, depths, weight) is computed once per
    half-edge, what depends on the pixel once per record; only the compositing is laid out as
    ``(P, K)``.
    """
    from cablegrad.renderers._coverage import CLIP_LINE, segment_ends

    B, V, H, W = covered.shape
    dtype = view_vertices.dtype
    hard = covered.to(dtype)
    if soft is None or len(soft) == 0:
        return depth, hard
    Nv = view_vertices.shape[2]
    flat = view_vertices.reshape(-1, 3)
    n, tan, near = cameras.resolution, cameras.tan_half_fov, cameras.near
    # -- per half-edge (E) --
    has_outer = soft.outer >= 0
    clip = soft.outer == CLIP_LINE  # a near-plane cut: weight 1 (_coverage.Records)
    corners = torch.stack([soft.start, soft.end, soft.inner, soft.outer.clamp(min=0)], -1
                          ) + (soft.image * Nv)[:, None]
    p3 = flat.index_select(0, corners.reshape(-1)).reshape(*corners.shape, 3)  # (E, 4, 3)
    # (An outer corner in front of the near plane is not projected: see _outer_height.)
    z = torch.where(p3[..., 2] >= near, p3[..., 2], 1.0)
    pix = torch.stack([(p3[..., 0] / z / tan + 1) * (n / 2) - 0.5,
                       (1 - p3[..., 1] / z / tan) * (n / 2) - 0.5], dim=-1)  # (E, 4, 2)
    pa, pb, pc, po = pix.unbind(1)
    # The segment's ends (_coverage.segment_ends): cut at the near plane where an end is in
    # front of it; a clip line's ends on its face's edges from the lone corner.
    qa, qb = segment_ends(p3[:, 0], p3[:, 1], p3[:, 2], clip, near, torch.where)

    def project(q):
        zq = torch.where(q[..., 2] > 0, q[..., 2], 1.0)
        return torch.stack([(q[..., 0] / zq / tan + 1) * (n / 2) - 0.5,
                            (1 - q[..., 1] / zq / tan) * (n / 2) - 0.5], dim=-1), zq

    (ea, za), (eb, zb) = project(qa), project(qb)
    # The half-edge's weight (1 - thinness(inner)) thinness(outer): 1 for an outline edge
    # between faces seen well, handed over continuously as a face turns edge-on.
    facing = soft.orientation.to(dtype)
    thin_in = _thinness(facing * _outer_height(pc, pa, pb, p3[:, [2, 0, 1]], near, facing))
    h_out = facing * _outer_height(po, pb, pa, p3[:, [3, 1, 0]], near, facing)
    thin_out = torch.where(has_outer, _thinness(h_out), 1.0)
    weight_edge = torch.where(clip, 1.0, (1 - thin_in) * thin_out)
    fold = (~has_outer | (h_out < 0)).to(dtype)  # the outline proper: coverage's edges
    ab = eb - ea
    den = (ab * ab).sum(-1)
    den_safe = torch.where(den > 0, den, 1.0)
    edge_table = torch.cat([ea, ab, den_safe[:, None], torch.sqrt(den_safe)[:, None],
                            za[:, None], zb[:, None], weight_edge[:, None], fold[:, None]], 1)
    # -- per record (N) --
    ea0, ea1, ab0, ab1, den_r, len_r, za_r, zb_r, weight_r, fold_r = edge_table.index_select(
        0, soft.owner).unbind(1)
    local = soft.pixel % (H * W)
    centre = torch.stack([local % W, torch.div(local, W, rounding_mode="floor")], 0).to(dtype)
    c0, c1 = centre.index_select(1, soft.group).unbind(0)
    t0, t1 = c0 - ea0, c1 - ea1
    u = ((t0 * ab0 + t1 * ab1) / den_r).clamp(0.0, 1.0)
    g0, g1 = t0 - u * ab0, t1 - u * ab1
    dist = torch.sqrt((g0 * g0 + g1 * g1).clamp(min=1e-30))
    # The quadratic B-spline profile (_coverage.profile): C1, and its slopes at pixel spacing
    # sum to 1, so the covered area grows at a constant rate as an edge crosses the pixels.
    x = (dist * (2 / width)).clamp(0.0, 2.0)
    reach = torch.where(x < 1, 1 - 0.5 * x * x, 0.5 * (2 - x) * (2 - x))
    # Fade an edge out where the pixel nears its line's extension past an end (the outer side
    # ends there): the factor is 1 wherever the nearest point is inside the edge.
    side = soft.sign.to(dtype) * (ab0 * t1 - ab1 * t0) / len_r
    alpha = reach * (side / dist).clamp(0.0, 1.0) * weight_r
    z_edge = 1 / ((1 - u) / za_r + u / zb_r)  # 1 / z is linear along the projected edge
    # -- per pixel (P, K): front-to-back compositing --
    at = (soft.group, soft.slot)
    grid = torch.zeros((3, *soft.shape), dtype=dtype, device=flat.device).index_put(
        (torch.arange(3, device=flat.device)[:, None], *at),
        torch.stack([alpha, z_edge, reach * fold_r]))
    alpha_k, z_k, fold_k = grid.unbind(0)
    through = torch.cumprod(1 - alpha_k, dim=1)
    before = torch.cat([torch.ones_like(through[:, :1]), through[:, :-1]], dim=1)
    weight = alpha_k * before
    front = (weight * z_k).sum(1)
    rest = through[:, -1]
    opacity = weight.sum(1)  # = 1 - rest, without its cancellation for faint edges
    pix_index = soft.pixel
    flat_depth = depth.reshape(-1)
    new_depth = torch.where(soft.covered, rest * flat_depth.index_select(0, pix_index) + front,
                            front / torch.where(opacity > 0, opacity, 1.0))
    # Coverage is the profile of the distance to the mesh's projection: the nearest edge's
    # unfaded opacity. Faded opacities would dip where a pixel beyond a corner has two edges
    # with the same nearest point (the corner), and their max kink where the fades cross; the
    # composite 1 - T would count those two edges twice.
    new_cov = torch.where(soft.covered, 1.0, fold_k.amax(1))
    shape = (B, V, H, W)
    return (flat_depth.index_put((pix_index,), new_depth).reshape(shape),
            hard.reshape(-1).index_put((pix_index,), new_cov).reshape(shape))
