"""PyTorch code of the ``torch`` depth rasterizer (imported only when the renderer is built).

Two stages, as in DESIGN.md "Rendering":

1. **Visibility, no gradient.** Every triangle of every image (batch x view) is projected and
   given a screen bounding box; the (triangle, pixel) pairs inside the boxes are enumerated in
   chunks of bounded size, each pair is tested exactly, and a scatter-min over an ``int64`` key
   ``(float32 depth bits << 32) | face`` keeps the nearest triangle per pixel.
2. **Depth, differentiable.** For the winning triangle of each covered pixel the depth is
   recomputed from its view-space vertices as ``z = (n . v0) / (n . r)`` (``n`` the triangle's
   normal, ``r`` the pixel's ray with forward component 1), which is perspective correct.

**Inside test and the near plane.** The test is homogeneous ("2D homogeneous rasterization",
Olano and Greer 1997): with view-space vertices ``v0, v1, v2`` and a pixel ray ``r``,
``E_k = r . (v_i x v_j)`` over the three edges are the barycentric coordinates of the ray's hit
point times ``det(v0, v1, v2) / z``. The ray meets the triangle *in front of* the camera exactly
when every ``E_k`` has the sign of ``det`` (all opposite means it meets it behind), and then
``z = det / sum(E_k)``. Nothing is divided by a vertex depth, so a triangle crossing the near
plane (or the camera plane) needs no clipping: the per-pixel test ``near <= z <= far`` rejects
exactly the clipped-away part. Only the bounding box needs care: it is the box of the
projection of the triangle's part with ``z >= near`` (its vertices there plus the points where
its edges cross the near plane), which contains every pixel that can pass the test. This is
cheaper and simpler than emitting clipped sub-triangles and gives the same pixels.

Two triangles sharing an edge compute that edge's ``E`` from bitwise identical vertices with
opposite orientation, so it comes out exactly negated: a closed mesh has no cracks.
"""

from __future__ import annotations

import numpy as np
import torch

from cablegrad.errors import InputError

# Pixels are enumerated per chunk of at most this many (triangle, pixel) pairs (about 110 bytes
# each while a chunk is processed), unless one triangle's box alone is larger.
DEFAULT_MAX_PAIRS = 1 << 21
# Bounding boxes are widened by this many pixels so rounding never drops a boundary pixel (the
# exact test decides; a wider box only costs a few extra pairs).
_BOX_SLACK = 1e-3
_NO_HIT = torch.iinfo(torch.int64).max


def as_tensor(x, *, dtype, device, name: str) -> torch.Tensor:
    """`x` (numpy, torch or DLPack-capable) as a torch tensor, keeping a torch graph if any."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        from cablegrad.arrays import to_framework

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
        lo, hi = int(faces.min()), int(faces.max())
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


def _screen_boxes(tri: torch.Tensor, cameras):
    """Pixel boxes ``(i0, i1, j0, j1)`` (inclusive; empty when i1 < i0) of triangles
    ``(..., 3, 3)`` clipped to ``near <= z``, and the triangles' ``det``."""
    n, t = cameras.resolution, cameras.tan_half_fov
    near, far = cameras.near, cameras.far
    z = tri[..., 2]
    # Candidate points of the clipped polygon: the 3 vertices and 3 edge/near-plane crossings.
    a, b = tri, tri.roll(-1, dims=-2)
    za, zb = z, z.roll(-1, dims=-1)
    crosses = (za - near) * (zb - near) < 0
    s = ((near - za) / torch.where(crosses, zb - za, torch.ones_like(za))).unsqueeze(-1)
    edge_pts = a + s * (b - a)
    pts = torch.cat([tri, edge_pts], dim=-2)
    valid = torch.cat([za >= near, crosses], dim=-1)
    pz = torch.where(valid, pts[..., 2], torch.ones_like(pts[..., 2]))
    u, w = pts[..., 0] / pz, pts[..., 1] / pz
    inf = torch.full_like(u, float("inf"))
    umin, umax = torch.where(valid, u, inf).amin(-1), torch.where(valid, u, -inf).amax(-1)
    wmin, wmax = torch.where(valid, w, inf).amin(-1), torch.where(valid, w, -inf).amax(-1)
    # Column j's centre sits at u = (2 (j + 0.5) / n - 1) t, row i's at w = (1 - 2 (i + 0.5) / n) t.
    half = n / 2

    def col(x):
        return (x / t + 1) * half - 0.5

    def row(y):
        return (1 - y / t) * half - 0.5

    lo_bound, hi_bound = -1.0, float(n)
    j0 = torch.ceil((col(umin) - _BOX_SLACK).clamp(lo_bound, hi_bound))
    j1 = torch.floor((col(umax) + _BOX_SLACK).clamp(lo_bound, hi_bound))
    i0 = torch.ceil((row(wmax) - _BOX_SLACK).clamp(lo_bound, hi_bound))
    i1 = torch.floor((row(wmin) + _BOX_SLACK).clamp(lo_bound, hi_bound))
    j0, i0 = j0.clamp(min=0), i0.clamp(min=0)
    j1, i1 = j1.clamp(max=n - 1), i1.clamp(max=n - 1)
    det = (tri[..., 0, :] * torch.linalg.cross(tri[..., 1, :], tri[..., 2, :])).sum(-1)
    visible = valid.any(-1) & (z.amin(-1) <= far) & (det != 0) & (j1 >= j0) & (i1 >= i0)
    i0, i1, j0, j1 = (x.to(torch.int64) for x in (i0, i1, j0, j1))
    return i0, i1, j0, j1, det, visible


@torch.no_grad()
def winning_faces(view_vertices: torch.Tensor, faces: torch.Tensor, cameras,
                  max_pairs: int = DEFAULT_MAX_PAIRS) -> torch.Tensor:
    """Stage one: the nearest face per pixel, without gradient.

    Each triangle's box is cut into rows; on each row the three edge functions bound the
    columns the triangle can cover (widened by a rounding slack and kept inside the box), and
    only those pixels are tested exactly. Triangles are processed in chunks whose boxes hold at
    most `max_pairs` pixels together (or one triangle, if its box alone is larger).

    **Arguments:**

    - `view_vertices`: ``(B, V, Nv, 3)`` view-space vertices.
    - `faces`: ``(F, 3)`` int64 vertex indices.
    - `cameras`: the :class:`cablegrad.Cameras` the vertices were transformed with.
    - `max_pairs`: chunk size in (triangle, pixel) pairs (bounds the memory).

    **Returns:** ``(B, V, H, W)`` int64 face index per pixel, ``-1`` where nothing is hit.
    """
    B, V = view_vertices.shape[:2]
    n = cameras.resolution
    device = view_vertices.device
    images = B * V
    num_faces = faces.shape[0]
    none = torch.full((B, V, n, n), -1, dtype=torch.int64, device=device)
    if num_faces == 0 or images == 0:
        return none
    tri = view_vertices.reshape(images, -1, 3)[:, faces]  # (BV, F, 3, 3)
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
    # Edge functions E_k = r . (v_i x v_j), oriented so that inside means all E_k >= 0.
    v0, v1, v2 = tri.unbind(-2)
    edges = torch.stack([torch.linalg.cross(v1, v2), torch.linalg.cross(v2, v0),
                         torch.linalg.cross(v0, v1)], dim=1) * sign[:, None, None]  # (T, 3, 3)
    image = torch.div(sel, num_faces, rounding_mode="floor")
    face = sel - image * num_faces
    c = pixel_coordinates(cameras, view_vertices.dtype, device)
    t, half = cameras.tan_half_fov, n / 2
    near, far = cameras.near, cameras.far
    keys = torch.full((images * n * n,), _NO_HIT, dtype=torch.int64, device=device)

    starts = torch.cumsum(areas, 0) - areas
    budget = max(int(max_pairs), int(areas.max()))
    chunk_of = torch.div(starts, budget, rounding_mode="floor")
    bounds = torch.searchsorted(chunk_of, torch.arange(int(chunk_of[-1]) + 2, device=device))
    for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        if hi <= lo:
            continue
        # Rows: one entry per (triangle, row of its box).
        h = heights[lo:hi]
        row_count = int(h.sum())
        owner = torch.repeat_interleave(torch.arange(hi - lo, device=device), h,
                                        output_size=row_count)
        row_start = (torch.cumsum(h, 0) - h).index_select(0, owner)
        row = i0[lo:hi].index_select(0, owner) + torch.arange(row_count, device=device) - row_start
        ry = -c.index_select(0, row)
        e = edges[lo:hi].index_select(0, owner)  # (R, 3, 3)
        a = e[:, :, 0]  # dE_k / d rx
        b = e[:, :, 1] * ry[:, None] + e[:, :, 2]  # E_k at rx = 0
        # Columns with a_k rx + b_k >= 0 for every k: rx >= -b/a where a > 0, <= where a < 0.
        bound = -b / torch.where(a == 0, torch.ones_like(a), a)
        inf = torch.full_like(bound, float("inf"))
        xlo = torch.where(a > 0, bound, -inf).amax(1)
        xhi = torch.where(a < 0, bound, inf).amin(1)
        xhi = torch.where(((a == 0) & (b < 0)).any(1), -float("inf"), xhi)
        span_lo = torch.ceil(((xlo / t + 1) * half - 0.5 - _BOX_SLACK).clamp(-1.0, float(n)))
        span_hi = torch.floor(((xhi / t + 1) * half - 0.5 + _BOX_SLACK).clamp(-1.0, float(n)))
        col_lo = torch.maximum(span_lo.to(torch.int64), j0[lo:hi].index_select(0, owner))
        col_hi = torch.minimum(span_hi.to(torch.int64), j1[lo:hi].index_select(0, owner))
        width = (col_hi - col_lo + 1).clamp(min=0)
        size = int(width.sum())
        if size == 0:
            continue
        # Pixels: one entry per (triangle, pixel) candidate on those spans.
        per_row_f = torch.cat([a, b, a.sum(1, keepdim=True), b.sum(1, keepdim=True),
                               (det[lo:hi].abs()).index_select(0, owner)[:, None]], dim=1)
        img = image[lo:hi].index_select(0, owner)
        span_start = torch.cumsum(width, 0) - width
        per_row_i = torch.stack([col_lo, img * (n * n) + row * n, face[lo:hi].index_select(
            0, owner), span_start], dim=1)
        pf = torch.repeat_interleave(per_row_f, width, dim=0, output_size=size)
        pi = torch.repeat_interleave(per_row_i, width, dim=0, output_size=size)
        col = pi[:, 0] + torch.arange(size, device=device) - pi[:, 3]
        rx = c.index_select(0, col)
        e_min = torch.minimum(torch.minimum(torch.addcmul(pf[:, 3], pf[:, 0], rx),
                                            torch.addcmul(pf[:, 4], pf[:, 1], rx)),
                              torch.addcmul(pf[:, 5], pf[:, 2], rx))
        depth = pf[:, 8] / torch.addcmul(pf[:, 7], pf[:, 6], rx)
        hit = (e_min >= 0) & (depth >= near) & (depth <= far)
        depth_bits = depth.to(torch.float32).view(torch.int32).to(torch.int64)
        key = torch.where(hit, (depth_bits << 32) | pi[:, 2], _NO_HIT)
        keys.scatter_reduce_(0, pi[:, 1] + col, key, reduce="amin", include_self=True)
        del pf, pi, col, rx, e_min, depth, hit, depth_bits, key
    ids = torch.where(keys == _NO_HIT, -1, keys & 0xFFFFFFFF)
    return ids.reshape(B, V, n, n)


def face_planes(view_vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(B, V, F, 4)`` per face: the normal ``n = (v1 - v0) x (v2 - v0)`` and ``n . v0``."""
    tri = view_vertices[:, :, faces]  # (B, V, F, 3, 3)
    v0, v1, v2 = tri.unbind(-2)
    normal = torch.linalg.cross(v1 - v0, v2 - v0)
    offset = (normal * v0).sum(-1, keepdim=True)
    return torch.cat([normal, offset], dim=-1)


def depth_from_faces(view_vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor,
                     cameras) -> torch.Tensor:
    """Stage two: differentiable depth of the given winning faces.

    **Arguments:**

    - `view_vertices`: ``(B, V, Nv, 3)`` view-space vertices (the gradient flows to these).
    - `faces`: ``(F, 3)`` int64.
    - `face_ids`: ``(B, V, H, W)`` int64 winning face per pixel, ``-1`` for none (stage one).
    - `cameras`: the cameras (for the pixel rays).

    **Returns:** ``(B, V, H, W)`` depth ``z = (n . v0) / (n . r)``, 0 where ``face_ids < 0``.
    """
    B, V, H, W = face_ids.shape
    planes = face_planes(view_vertices, faces).reshape(-1, 4)
    flat_ids = face_ids.reshape(-1)
    covered = (flat_ids >= 0).nonzero().squeeze(1)
    image = torch.div(covered, H * W, rounding_mode="floor")
    pix = covered - image * (H * W)
    row = torch.div(pix, W, rounding_mode="floor")
    col = pix - row * W
    c = pixel_coordinates(cameras, view_vertices.dtype, view_vertices.device)
    plane = planes[image * faces.shape[0] + flat_ids[covered]]
    denom = plane[:, 0] * c[col] - plane[:, 1] * c[row] + plane[:, 2]
    z = plane[:, 3] / denom
    depth = torch.zeros(B * V * H * W, dtype=view_vertices.dtype, device=view_vertices.device)
    return depth.scatter(0, covered, z).reshape(B, V, H, W)
