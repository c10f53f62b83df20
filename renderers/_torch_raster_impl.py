"""PyTorch code of the ``torch`` depth rasterizer (imported only when the renderer is built).

Two stages, as in the JAX rasterizer (cablegrad.renderers._jax_raster_impl):

1. **Visibility, no gradient** (:func:`winning_faces`). Every triangle of every image (batch x
   view) gets a screen bounding box; the box's rows are cut to the triangle's exact span of
   columns, the pixels on the spans are enumerated in chunks of bounded size (never all pixels
   against all triangles), and a scatter-max over an ``int64`` key
   ``(float32 bits of 1/z << 32) | face`` keeps the nearest triangle per pixel (positive floats
   order like their bit patterns; ``1/z`` is linear along a span, so it needs no division).
2. **Depth, differentiable** (:func:`depth_from_triangles`). For the winning triangle of each
   covered pixel the depth is recomputed from its view-space corners as
   ``z = (n . v0) / (n . r)`` (``n`` the triangle's normal, ``r`` the pixel's ray with forward
   component 1), which is perspective correct; autograd gives the VJP.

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
"""

from __future__ import annotations

import numpy as np
import torch

from cablegrad.errors import InputError

# Pixels are enumerated per chunk of at most this many (triangle, pixel) pairs (about 100 bytes
# each while a chunk is processed), unless one triangle's box alone is larger.
DEFAULT_MAX_PAIRS = 1 << 21
# Bounding boxes are widened by this many pixels so rounding never drops a boundary pixel (the
# spans decide which pixels are drawn; a wider box only costs a few rows).
_BOX_SLACK = 1e-3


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
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"faces must be (F, 3) vertex indices (triangles), got shape "
                         f"{tuple(faces.shape)}")
    if faces.is_floating_point() or faces.dtype == torch.bool:
        raise InputError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    faces = faces.to(torch.int64)
    if faces.numel():
        lo, hi = torch.stack(torch.aminmax(faces)).tolist()
        if lo < 0 or hi >= num_vertices:
            bad = int(((faces < 0) | (faces >= num_vertices)).any(1).nonzero()[0, 0])
            raise InputError(
                f"face {bad} indexes vertices {faces[bad].tolist()} but there are "
                f"{num_vertices} vertices (0..{num_vertices - 1}); faces must index the "
                f"vertices array they are rendered with")
    return faces


def check_vertices(vertices: torch.Tensor) -> None:
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        hint = "; add a batch axis with vertices[None]" if vertices.ndim == 2 else ""
        raise InputError(f"vertices must be (B, Nv, 3) positions, got shape "
                         f"{tuple(vertices.shape)}{hint}")
    if vertices.numel() and not bool(torch.isfinite(vertices).all()):
        bad = (~torch.isfinite(vertices)).any(-1).nonzero()[0].tolist()
        raise InputError(f"vertices contain NaN or inf (first at batch {bad[0]}, vertex "
                         f"{bad[1]}); a simulation that blew up cannot be rendered")


def pixel_coordinates(cameras, dtype, device) -> torch.Tensor:
    """``(N,)`` tangent-plane coordinate of pixel centres: column j looks along x = c[j],
    row i along y = -c[i] (``Cameras.pixel_rays``), computed in float64 as there."""
    n, t = cameras.resolution, cameras.tan_half_fov
    c = (2 * (np.arange(n) + 0.5) / n - 1) * t
    return torch.as_tensor(c, dtype=dtype, device=device)


def to_view(vertices: torch.Tensor, cameras) -> torch.Tensor:
    """View-space vertices ``(B, V, Nv, 3)``: ``R (x - c)`` per view (R used as a linear map)."""
    rot = torch.as_tensor(cameras.rotations, dtype=vertices.dtype, device=vertices.device)
    cen = torch.as_tensor(cameras.centers, dtype=vertices.dtype, device=vertices.device)
    rel = vertices[:, None] - cen[None, :, None]
    return torch.einsum("vij,bvnj->bvni", rot, rel)


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last axis (written out: much faster than ``torch.linalg.cross``
    on CPU for many small vectors, and the same arithmetic for every caller)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def gather_triangles(view_vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(B, V, F, 3, 3)`` view-space corners of every face (differentiable)."""
    B, V, Nv, _ = view_vertices.shape
    flat = view_vertices.reshape(B * V, Nv, 3).index_select(1, faces.reshape(-1))
    return flat.reshape(B, V, faces.shape[0], 3, 3)


def _clipped_extent(tri: torch.Tensor, near: float):
    """Screen extent ``(umin, umax, wmin, wmax)`` of the part of triangles ``(T, 3, 3)`` with
    ``z >= near``: the projections of its corners there and of its edges' crossings of the near
    plane (the corners of the clipped polygon)."""
    z = tri[..., 2]
    zb = z.roll(-1, dims=-1)
    crosses = (z - near) * (zb - near) < 0
    s = ((near - z) / torch.where(crosses, zb - z, torch.ones_like(z))).unsqueeze(-1)
    points = torch.cat([tri, tri + s * (tri.roll(-1, dims=-2) - tri)], dim=-2)  # (T, 6, 3)
    valid = torch.cat([z >= near, crosses], dim=-1)
    pz = torch.where(valid, points[..., 2], torch.ones_like(points[..., 2]))
    u, w = points[..., 0] / pz, points[..., 1] / pz
    inf = torch.full_like(u, float("inf"))
    return (torch.where(valid, u, inf).amin(-1), torch.where(valid, u, -inf).amax(-1),
            torch.where(valid, w, inf).amin(-1), torch.where(valid, w, -inf).amax(-1))


def _screen_boxes(tri: torch.Tensor, cameras):
    """Pixel boxes ``(i0, i1, j0, j1)`` (inclusive) of triangles ``(..., 3, 3)`` clipped to
    ``z >= near``, their ``det = v0 . (v1 x v2)`` and whether they can cover any pixel."""
    n, t = cameras.resolution, cameras.tan_half_fov
    near, far = cameras.near, cameras.far
    z = tri[..., 2]
    zmin = z.amin(-1)
    u, w = tri[..., 0] / z, tri[..., 1] / z
    umin, umax, wmin, wmax = u.amin(-1), u.amax(-1), w.amin(-1), w.amax(-1)
    # Few triangles cross the near plane (those beside the camera): clip only those.
    crossing = ((zmin < near) & (z.amax(-1) >= near)).nonzero(as_tuple=True)
    if crossing[0].numel():
        extent = _clipped_extent(tri[crossing], near)
        for full, part in zip((umin, umax, wmin, wmax), extent, strict=True):
            full.index_put_(crossing, part)
    # Column j's centre sits at u = (2 (j + 0.5) / n - 1) t, row i's at w = (1 - 2 (i + 0.5) / n) t.
    half = n / 2
    lo, hi = -1.0, float(n)
    j0 = torch.ceil(((umin / t + 1) * half - 0.5 - _BOX_SLACK).clamp(lo, hi)).clamp(min=0)
    j1 = torch.floor(((umax / t + 1) * half - 0.5 + _BOX_SLACK).clamp(lo, hi)).clamp(max=n - 1)
    i0 = torch.ceil(((1 - wmax / t) * half - 0.5 - _BOX_SLACK).clamp(lo, hi)).clamp(min=0)
    i1 = torch.floor(((1 - wmin / t) * half - 0.5 + _BOX_SLACK).clamp(lo, hi)).clamp(max=n - 1)
    det = (tri[..., 0, :] * cross(tri[..., 1, :], tri[..., 2, :])).sum(-1)
    visible = (z.amax(-1) >= near) & (zmin <= far) & (det != 0) & (j1 >= j0) & (i1 >= i0)
    return (i0.to(torch.int64), i1.to(torch.int64), j0.to(torch.int64), j1.to(torch.int64),
            det, visible)


@torch.no_grad()
def winning_faces(triangles: torch.Tensor, cameras,
                  max_pairs: int = DEFAULT_MAX_PAIRS) -> torch.Tensor:
    """Stage one: the nearest face per pixel, without gradient.

    Each triangle's box is cut into rows. On a row the edge function ``E_k`` is linear in the
    ray's x, so ``E_k >= 0`` holds on one side of ``x = s_k y + q_k``; the triangle's pixels on
    that row are the span between its lower and upper such bounds, cut to the box. Two faces
    sharing an edge compute that bound from bitwise identical numbers (``s, q`` are ratios of
    the edge's coefficients, which only change sign), one as a lower and one as an upper bound,
    so a closed mesh leaves no pixel uncovered. Only the pixels on the spans are enumerated,
    each given its inverse depth ``(n . r) / det`` and tested against the clip range. Triangles are
    processed in chunks whose boxes hold at most `max_pairs` pixels together (or one triangle,
    if its box alone is larger).

    **Arguments:**

    - `triangles`: ``(B, V, F, 3, 3)`` view-space corners (:func:`gather_triangles`).
    - `cameras`: the :class:`cablegrad.Cameras` the vertices were transformed with.
    - `max_pairs`: chunk size in (triangle, pixel) pairs (bounds the memory).

    **Returns:** ``(B, V, H, W)`` int64 face index per pixel, ``-1`` where nothing is hit.
    """
    B, V, num_faces = triangles.shape[:3]
    n = cameras.resolution
    device = triangles.device
    images = B * V
    none = torch.full((B, V, n, n), -1, dtype=torch.int64, device=device)
    if num_faces == 0 or images == 0:
        return none
    tri = triangles.reshape(images, num_faces, 3, 3)
    i0, i1, j0, j1, det, visible = _screen_boxes(tri, cameras)

    # Keep only triangles with a non-empty box; they are listed as (image, face).
    sel = visible.reshape(-1).nonzero().squeeze(1)
    if sel.numel() == 0:
        return none
    tri = tri.reshape(-1, 3, 3).index_select(0, sel)
    i0, j0 = i0.reshape(-1).index_select(0, sel), j0.reshape(-1).index_select(0, sel)
    i1, j1 = i1.reshape(-1).index_select(0, sel), j1.reshape(-1).index_select(0, sel)
    det = det.reshape(-1).index_select(0, sel)
    heights = i1 - i0 + 1
    areas = heights * (j1 - j0 + 1)
    sign = torch.sign(det)
    # Edge functions E_k = r . (v_i x v_j) = a_k x + e_k y + g_k for r = (x, y, 1), oriented
    # so that inside means every E_k >= 0; then the depth is |det| / sum_k E_k.
    v0, v1, v2 = tri.unbind(-2)
    edges = torch.stack([cross(v1, v2), cross(v2, v0), cross(v0, v1)],
                        dim=1) * sign[:, None, None]  # (T, 3, 3)
    a, e, g = edges.unbind(-1)  # (T, 3) each
    # E_k >= 0 <=> x >= s_k y + q_k where a_k > 0 (a lower bound), x <= where a_k < 0 (upper);
    # an edge with a_k = 0 is horizontal in the image and E_k = e_k y + g_k decides whole rows.
    # Bounds an edge does not impose are -inf / +inf, so each row takes one max and one min.
    horizontal = a == 0
    a_safe = torch.where(horizontal, torch.ones_like(a), a)
    slope, intercept = -e / a_safe, -g / a_safe
    inf = torch.full_like(a, float("inf"))
    zero = torch.zeros_like(a)
    lower, upper = a > 0, a < 0
    row_table = torch.cat([
        torch.where(lower, slope, zero), torch.where(lower, intercept, -inf),
        torch.where(upper, slope, zero), torch.where(upper, intercept, inf),
        torch.where(horizontal, e, zero), torch.where(horizontal, g, zero)], dim=1)  # (T, 18)
    image = torch.div(sel, num_faces, rounding_mode="floor")
    face = sel - image * num_faces
    row_ints = torch.stack([j0, j1, image * (n * n), face], dim=1)  # (T, 4)
    # Per triangle: the sums giving n . r = A x + E y + G, and |det|.
    plane = torch.stack([a.sum(1), e.sum(1), g.sum(1), det.abs()], dim=1)
    c = pixel_coordinates(cameras, triangles.dtype, device)
    t, half = cameras.tan_half_fov, n / 2
    near, far = cameras.near, cameras.far
    # Per pixel, the largest key (inverse-depth bits << 32 | face) is the nearest hit; 0: none.
    keys = torch.zeros(images * n * n, dtype=torch.int64, device=device)

    # One host sync for the sizes (they decide the chunks); most scenes need a single chunk.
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
    for lo, hi, row_count in chunks:
        # Rows: one entry per (triangle, row of its box).
        h = heights[lo:hi]
        row_count = int(h.sum()) if row_count is None else row_count
        local = torch.repeat_interleave(torch.arange(hi - lo, device=device), h,
                                        output_size=row_count)
        first_row = torch.cumsum(h, 0) - h - i0[lo:hi]
        row = torch.arange(row_count, device=device) - first_row.index_select(0, local)
        owner = local + lo
        ry = -c.index_select(0, row)[:, None]
        rt = row_table.index_select(0, owner)
        ri = row_ints.index_select(0, owner)
        xlo = torch.addcmul(rt[:, 3:6], rt[:, 0:3], ry).amax(1)
        xhi = torch.addcmul(rt[:, 9:12], rt[:, 6:9], ry).amin(1)
        blocked = (torch.addcmul(rt[:, 15:18], rt[:, 12:15], ry) < 0).any(1)
        col_lo = torch.ceil(((xlo / t + 1) * half - 0.5).clamp(-1.0, float(n))).to(torch.int64)
        col_hi = torch.floor(((xhi / t + 1) * half - 0.5).clamp(-1.0, float(n))).to(torch.int64)
        col_lo = torch.maximum(col_lo, ri[:, 0])
        col_hi = torch.minimum(col_hi, ri[:, 1])
        width = (col_hi - col_lo + 1).clamp(min=0).masked_fill_(blocked, 0)
        spans = width.nonzero().squeeze(1)
        if spans.numel() == 0:
            continue
        width = width.index_select(0, spans)
        owner = owner.index_select(0, spans)
        span_start = torch.cumsum(width, 0) - width
        size = int(span_start[-1] + width[-1])
        # Pixels: one entry per pixel of every span; `which` says whose span it is.
        marks = torch.zeros(size, dtype=torch.int64, device=device)
        marks.index_fill_(0, span_start[1:], 1)
        which = torch.cumsum(marks, 0)
        ar = torch.arange(size, device=device)
        col_offset = col_lo.index_select(0, spans) - span_start
        pix_offset = ri[:, 2].index_select(0, spans) + row.index_select(0, spans) * n + col_offset
        span_face = ri[:, 3].index_select(0, spans)
        col = ar + col_offset.index_select(0, which)
        pixel = ar + pix_offset.index_select(0, which)
        del marks, ar
        # 1 / z = (A x + E y + G) / |det| is linear along a span: w = alpha x + beta.
        span_plane = plane.index_select(0, owner)
        alpha = span_plane[:, 0] / span_plane[:, 3]
        beta = torch.addcmul(span_plane[:, 2], span_plane[:, 1],
                             ry.squeeze(1).index_select(0, spans)) / span_plane[:, 3]
        inv_depth = torch.addcmul(beta.index_select(0, which), alpha.index_select(0, which),
                                  c.index_select(0, col))
        clipped = ~((inv_depth >= 1 / far) & (inv_depth <= 1 / near))  # NaN counts as clipped
        inv_bits = inv_depth.to(torch.float32).view(torch.int32).to(torch.int64)
        key = (inv_bits << 32) | span_face.index_select(0, which)
        key.masked_fill_(clipped, 0)
        keys.scatter_reduce_(0, pixel, key, reduce="amax", include_self=True)
        del which, col, pixel, inv_depth, clipped, inv_bits, key
    ids = torch.where(keys == 0, -1, keys & 0xFFFFFFFF)
    return ids.reshape(B, V, n, n)


class _PlaneDepth(torch.autograd.Function):
    """``z = d / (n . r)`` per covered pixel from gathered face planes ``(n, d)``, scattered into
    a flat image; the backward is written out (``dz/dd = 1 / (n . r)``,
    ``dz/dn = -z r / (n . r)``) so it costs a few passes over the covered pixels."""

    @staticmethod
    def forward(ctx, planes, plane_index, covered, rx, ry, num_pixels):
        plane = planes.index_select(0, plane_index)  # (P, 4)
        inv = 1 / (plane[:, 0] * rx + plane[:, 1] * ry + plane[:, 2])
        z = plane[:, 3] * inv
        ctx.save_for_backward(plane_index, covered, rx, ry, inv, z)
        ctx.num_planes = planes.shape[0]
        depth = torch.zeros(num_pixels, dtype=planes.dtype, device=planes.device)
        return depth.index_put_((covered,), z)

    @staticmethod
    def backward(ctx, grad_depth):
        plane_index, covered, rx, ry, inv, z = ctx.saved_tensors
        g = grad_depth.index_select(0, covered) * inv
        gz = -g * z
        rows = torch.stack([gz * rx, gz * ry, gz, g], dim=1)
        grad = torch.zeros((ctx.num_planes, 4), dtype=rows.dtype, device=rows.device)
        return grad.index_add_(0, plane_index, rows), None, None, None, None, None


def depth_from_triangles(triangles: torch.Tensor, face_ids: torch.Tensor,
                         cameras) -> torch.Tensor:
    """Stage two: differentiable depth of the given winning faces.

    **Arguments:**

    - `triangles`: ``(B, V, F, 3, 3)`` view-space corners (the gradient flows to these).
    - `face_ids`: ``(B, V, H, W)`` int64 winning face per pixel, ``-1`` for none (stage one).
    - `cameras`: the cameras (for the pixel rays).

    **Returns:** ``(B, V, H, W)`` depth ``z = (n . v0) / (n . r)``, 0 where ``face_ids < 0``.
    """
    B, V, H, W = face_ids.shape
    num_faces = triangles.shape[2]
    v0, v1, v2 = triangles.unbind(-2)
    normal = cross(v1 - v0, v2 - v0)
    offset = (normal * v0).sum(-1, keepdim=True)
    planes = torch.cat([normal, offset], dim=-1).reshape(-1, 4)
    flat_ids = face_ids.reshape(-1)
    covered = (flat_ids >= 0).nonzero().squeeze(1)
    image = torch.div(covered, H * W, rounding_mode="floor")
    pix = covered - image * (H * W)
    row = torch.div(pix, W, rounding_mode="floor")
    col = pix - row * W
    c = pixel_coordinates(cameras, triangles.dtype, triangles.device)
    plane_index = image * num_faces + flat_ids.index_select(0, covered)
    depth = _PlaneDepth.apply(planes, plane_index, covered, c.index_select(0, col),
                              -c.index_select(0, row), B * V * H * W)
    return depth.reshape(B, V, H, W)


def depth_from_faces(view_vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor,
                     cameras) -> torch.Tensor:
    """:func:`depth_from_triangles` of the faces of view-space vertices ``(B, V, Nv, 3)``."""
    return depth_from_triangles(gather_triangles(view_vertices, faces), face_ids, cameras)


def smooth_coverage(view_vertices: torch.Tensor, depth: torch.Tensor, face_ids: torch.Tensor,
                    records, cameras, width: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth mode: depth and coverage with the soft outline of `records`
    (:func:`cablegrad.renderers._coverage.find_records`), differentiable in the vertices.

    **Arguments:**

    - `view_vertices`: ``(B, V, Nv, 3)`` view-space vertices (the gradient flows to these).
    - `depth`: ``(B, V, H, W)`` hard depth (:func:`depth_from_triangles`).
    - `face_ids`: ``(B, V, H, W)`` winning faces; `records`: the soft-coverage records.
    - `cameras`: the cameras; `width`: the soft width in pixels.

    **Returns:** ``(depth, coverage)``. Each recorded edge ``e`` of a pixel has opacity
    ``a_e = profile(d_e)`` (:func:`cablegrad.renderers._coverage.profile`) for its distance
    ``d_e`` (pixels) and depth ``z_e`` (perspective correct, at its nearest point); they are
    composited front to back with weights ``w_e = a_e prod_{front} (1 - a)``. A covered pixel
    keeps coverage 1 and gets ``T z_hard + sum w_e z_e`` (``T = prod (1 - a)``; with no edge in
    front, its hard depth exactly); an uncovered one gets coverage ``max_e a_e`` (the profile
    of its distance to the mesh's projection) and depth ``sum w_e z_e / (1 - T)``.
    """
    B, V, H, W = face_ids.shape
    dtype, device = view_vertices.dtype, view_vertices.device
    hard = (face_ids >= 0).to(dtype)
    if len(records) == 0:
        return depth, hard

    def ix(a):
        return torch.as_tensor(a, dtype=torch.int64, device=device)

    flat = view_vertices.reshape(B * V, -1, 3)
    image = ix(records.image)[:, None]
    valid = torch.as_tensor(records.valid, device=device)
    pa3, pb3 = flat[image, ix(records.start)], flat[image, ix(records.end)]  # (P, K, 3)
    n, tan = cameras.resolution, cameras.tan_half_fov

    def to_pixels(p):
        z = torch.where(valid, p[..., 2], torch.ones_like(p[..., 2]))
        return torch.stack([(p[..., 0] / z / tan + 1) * (n / 2) - 0.5,
                            (1 - p[..., 1] / z / tan) * (n / 2) - 0.5], dim=-1), z

    (pa, za), (pb, zb) = to_pixels(pa3), to_pixels(pb3)
    pix = ix(records.pixel)
    local = pix % (H * W)
    centre = torch.stack([local % W, torch.div(local, W, rounding_mode="floor")], -1)
    centre = centre.to(dtype)[:, None, :]
    ab = pb - pa
    den = (ab * ab).sum(-1)
    u = (((centre - pa) * ab).sum(-1) / torch.where(den > 0, den, torch.ones_like(den))
         ).clamp(0.0, 1.0)
    gap = centre - (pa + u[..., None] * ab)
    dist = torch.sqrt((gap * gap).sum(-1).clamp(min=1e-30))
    # The quadratic B-spline profile (_coverage.profile): C1, and its slopes at pixel spacing
    # sum to 1, so the covered area grows at a constant rate as an edge crosses the pixels.
    x = (dist * (2 / width)).clamp(0.0, 2.0)
    alpha = torch.where(x < 1, 1 - 0.5 * x * x, 0.5 * (2 - x) * (2 - x))
    # Fade an edge out where the pixel nears its line's extension past an end (the outer side
    # ends there): the factor is 1 wherever the nearest point is inside the edge.
    side = torch.as_tensor(records.outer_sign, dtype=dtype, device=device) * (
        ab[..., 0] * (centre[..., 1] - pa[..., 1]) - ab[..., 1] * (centre[..., 0] - pa[..., 0])
    ) / torch.sqrt(torch.where(den > 0, den, torch.ones_like(den)))
    alpha = alpha * (side / dist).clamp(0.0, 1.0)
    alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
    z = 1 / ((1 - u) / za + u / zb)  # 1 / z is linear along the projected edge
    through = torch.cumprod(1 - alpha, dim=1)
    before = torch.cat([torch.ones_like(through[:, :1]), through[:, :-1]], dim=1)
    weight = alpha * before
    front = (weight * torch.where(valid, z, torch.zeros_like(z))).sum(1)
    rest = through[:, -1]
    covered = torch.as_tensor(records.covered, device=device)
    opacity = weight.sum(1)  # = 1 - rest, without its cancellation for faint edges
    new_depth = torch.where(covered, rest * depth.reshape(-1)[pix] + front,
                            front / torch.where(opacity > 0, opacity, torch.ones_like(opacity)))
    # Coverage is the nearest edge's opacity (the distance to the mesh's projection); the
    # composite 1 - T would count a corner's two edges twice.
    new_cov = torch.where(covered, torch.ones_like(opacity), alpha.amax(1))
    shape = (B, V, H, W)
    out_depth = depth.reshape(-1).index_put((pix,), new_depth).reshape(shape)
    return out_depth, hard.reshape(-1).index_put((pix,), new_cov).reshape(shape)
