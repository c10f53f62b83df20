"""JAX code of the ``jax`` depth rasterizer (imported only when a :class:`JaxRasterizer` is built).

Two stages, as in DESIGN.md "Rendering":

1. **Visibility, no gradient.** Every (mesh, view, triangle) gets the pixel bounding box of its part
   in front of the near plane (the triangle clipped at ``z = near`` and projected) and joins the
   *size class* of the smallest square window that holds that box. Each class is a fixed-size
   bucket (capacity from a short host-side count, rounded up so that nearby counts share one
   compiled program); its triangles are tested against the pixels of their windows only, in
   chunks of at most ``fragment_budget`` (triangle, pixel) pairs under a ``lax.scan``, so memory
   stays bounded at any resolution. A pixel is inside a triangle when the camera ray through its
   centre crosses it (Plucker edge tests against the view-space vertices), which handles triangles
   that cross the near plane or the camera plane without clipping them, and there is no culling.
   A scatter-min over depth finds the nearest surface; a second scatter-min takes, among the
   triangles within a relative ``1e-6`` of that depth, the smallest face index, so the result does
   not depend on the order of the scatters.
2. **Depth, differentiable.** For the winning face ``f`` of each pixel the depth is recomputed from
   its view-space vertices as ``z = (n . p0) / (n . r)`` with ``n = (p1 - p0) x (p2 - p0)`` and the
   pixel ray ``r`` (forward component 1), which is the perspective-correct view-space z. The VJP is
   ``jax.vjp`` of this function with the faces fixed.

Watertightness: each triangle edge's Plucker coefficients are computed with its two vertices in a
canonical order (smaller vertex index first), so two triangles sharing an edge see bit-identical
edge functions of opposite sign; inside tests accept a relative ``1e-6`` band so that pixels on a
shared edge never fall between the two triangles.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from cablegrad.arrays import framework_of, to_framework, to_numpy
from cablegrad.errors import InputError

# Relative width of the band accepted around a triangle's edges (barycentric units of the edge
# functions' magnitude): far above float32 rounding of the edge functions, far below a pixel.
EDGE_TOLERANCE = 1e-6
# Depths within this relative distance of the nearest one tie; the smallest face index wins.
DEPTH_TIE = 1e-6
# Bounding boxes are widened by this many pixels so that rounding in the projection never drops a
# pixel centre the edge tests accept.
BBOX_PAD = 1e-2
NO_FACE = np.iinfo(np.int32).max


def _series_next(s: int) -> int:
    """The number after `s` in 1, 2, 3, 4, 6, 8, 12, 16, 24, ... (ratio at most 1.5)."""
    if s < 2:
        return s + 1
    return s * 3 // 2 if (s & (s - 1)) == 0 else s * 4 // 3


def window_sizes(resolution: int) -> tuple[int, ...]:
    """Side lengths of the square windows of the size classes, 1, 2, 3, 4, 6, 8, ... up to the
    first one at least `resolution` (a triangle's window holds at most 2.25 times the square of
    its bounding box's longer side)."""
    sizes = [1]
    while sizes[-1] < resolution:
        sizes.append(_series_next(sizes[-1]))
    return tuple(sizes)


def bucket_capacity(count: int) -> int:
    """The capacity of a bucket holding `count` triangles: the next of 1, 2, 3, 4, 6, 8, ..."""
    if count <= 0:
        return 0
    cap = 1
    while cap < count:
        cap = _series_next(cap)
    return cap


def _cross(a, b):
    return jnp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                      a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                      a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def view_vertices(vertices, rotations, centers):
    """View coordinates ``(B, V, Nv, 3)`` of world vertices ``(B, Nv, 3)``: ``R (x - c)``.

    Written as products and sums (not a matmul) so that no TF32 or reduced-precision dot is used
    on GPUs.
    """
    rel = vertices[:, None, :, :] - centers[None, :, None, :]  # (B, V, Nv, 3)
    rot = rotations[None, :, None, :, :]  # (1, V, 1, 3, 3)
    return (rot[..., 0] * rel[..., 0:1] + rot[..., 1] * rel[..., 1:2]
            + rot[..., 2] * rel[..., 2:3])


def triangle_planes(vertices, faces, rotations, centers):
    """Per (mesh, view, face): the view-space normal ``n = (p1 - p0) x (p2 - p0)`` and ``n . p0``.

    **Returns:** ``(B, V, F, 4)``: ``n_x, n_y, n_z, n . p0``.
    """
    p = view_vertices(vertices, rotations, centers)
    p0, p1, p2 = (p[:, :, faces[:, k]] for k in range(3))
    n = _cross(p1 - p0, p2 - p0)
    return jnp.concatenate([n, _dot(n, p0)[..., None]], axis=-1)


def ray_tables(resolution: int, tan_half_fov: float, dtype) -> tuple[np.ndarray, np.ndarray]:
    """The x components of the pixel rays per column and their y components per row (float64
    formula of :meth:`cablegrad.Cameras.pixel_rays`, then cast)."""
    c = (2 * (np.arange(resolution) + 0.5) / resolution - 1) * tan_half_fov
    return c.astype(dtype), (-c).astype(dtype)


def _depth_from_planes(planes, face_index, rx, ry):
    """Depth ``(B, V, H, W)`` of each pixel on its face's plane; 0 where ``face_index < 0``."""
    B, V, F, _ = planes.shape
    mask = face_index >= 0
    bv = jnp.arange(B * V, dtype=jnp.int32).reshape(B, V, 1, 1)
    flat = jnp.where(mask, bv * F + face_index, 0)
    g = jnp.take(planes.reshape(B * V * F, 4), flat, axis=0)  # (B, V, H, W, 4)
    den = g[..., 0] * rx[None, None, None, :] + g[..., 1] * ry[None, None, :, None] + g[..., 2]
    # Guard the division on uncovered pixels so neither value nor gradient becomes NaN there.
    den = jnp.where(mask, den, 1.0)
    return jnp.where(mask, g[..., 3] / den, 0.0)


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
    return _depth_from_planes(planes, face_index, rx, ry)


@partial(jax.jit, static_argnames=("resolution", "sizes"))
def _prepare(vertices, faces, rotations, centers, tan_half, near, far, *, resolution, sizes):
    """Per-triangle data of stage one, each triangle's size class and the count per class."""
    n_px = resolution
    p = view_vertices(vertices, rotations, centers)
    pk = [p[:, :, faces[:, k]] for k in range(3)]  # 3 x (B, V, F, 3)
    # Plucker coefficients of each edge with its vertices in canonical order (see module doc).
    edges = []
    for k in range(3):
        a, b = faces[:, k], faces[:, (k + 1) % 3]
        forward = (a < b)[None, None, :, None]
        lo = jnp.where(forward, pk[k], pk[(k + 1) % 3])
        hi = jnp.where(forward, pk[(k + 1) % 3], pk[k])
        edges.append(jnp.where(forward, 1.0, -1.0).astype(p.dtype) * _cross(lo, hi))
    n = _cross(pk[1] - pk[0], pk[2] - pk[0])
    num = _dot(n, pk[0])
    data = jnp.concatenate(edges + [n, num[..., None]], axis=-1)  # (B, V, F, 13)

    # Bounding box of the part of the triangle with z >= near: its vertices in front of the near
    # plane and the points where its edges cross it, projected.
    cand, ok = [], []
    for k in range(3):
        a, b = pk[k], pk[(k + 1) % 3]
        cand.append(a)
        ok.append(a[..., 2] >= near)
        za, zb = a[..., 2], b[..., 2]
        crosses = (za - near) * (zb - near) < 0
        t = jnp.where(crosses, (near - za) / jnp.where(crosses, zb - za, 1.0), 0.0)
        cand.append(a + t[..., None] * (b - a))
        ok.append(crosses)
    cand = jnp.stack(cand, axis=-2)  # (B, V, F, 6, 3)
    ok = jnp.stack(ok, axis=-1)
    z = jnp.where(ok, cand[..., 2], 1.0)
    # Clamp before converting to pixels: points just in front of the plane project far away.
    col = jnp.clip((cand[..., 0] / z / tan_half + 1) * (n_px / 2) - 0.5, -2.0, n_px + 1.0)
    row = jnp.clip((1 - cand[..., 1] / z / tan_half) * (n_px / 2) - 0.5, -2.0, n_px + 1.0)
    big = jnp.asarray(np.inf, p.dtype)
    j_lo = jnp.ceil(jnp.min(jnp.where(ok, col, big), -1) - BBOX_PAD)
    j_hi = jnp.floor(jnp.max(jnp.where(ok, col, -big), -1) + BBOX_PAD)
    i_lo = jnp.ceil(jnp.min(jnp.where(ok, row, big), -1) - BBOX_PAD)
    i_hi = jnp.floor(jnp.max(jnp.where(ok, row, -big), -1) + BBOX_PAD)
    any_front = ok.any(-1)
    all_far = (pk[0][..., 2] > far) & (pk[1][..., 2] > far) & (pk[2][..., 2] > far)
    j_lo = jnp.clip(jnp.where(any_front, j_lo, 0), 0, n_px - 1).astype(jnp.int32)
    i_lo = jnp.clip(jnp.where(any_front, i_lo, 0), 0, n_px - 1).astype(jnp.int32)
    j_hi = jnp.clip(jnp.where(any_front, j_hi, -1), -1, n_px - 1).astype(jnp.int32)
    i_hi = jnp.clip(jnp.where(any_front, i_hi, -1), -1, n_px - 1).astype(jnp.int32)
    visible = any_front & ~all_far & (j_hi >= j_lo) & (i_hi >= i_lo)
    side = jnp.maximum(j_hi - j_lo, i_hi - i_lo) + 1
    size_class = jnp.zeros(side.shape, jnp.int32)
    for s in sizes[:-1]:
        size_class = size_class + (side > s).astype(jnp.int32)
    size_class = jnp.where(visible, size_class, -1)
    bbox = jnp.stack([i_lo, j_lo, i_hi, j_hi], axis=-1)  # (B, V, F, 4)
    counts = jnp.stack([jnp.sum(size_class == k, dtype=jnp.int32) for k in range(len(sizes))])
    finite = jnp.all(jnp.isfinite(vertices))
    return data, bbox, size_class, counts, finite


def _fragments(rows, boxes, bv, window, resolution, rx, ry, near, far):
    """Depth of every (triangle, window pixel) pair of a chunk, ``inf`` where it misses.

    **Returns:** ``(pixel, depth)``, both ``(chunk, window, window)``; misses get pixel index
    ``-1`` (dropped by the scatters).
    """
    d = jnp.arange(window, dtype=jnp.int32)
    i = boxes[:, 0, None, None] + d[None, :, None]
    j = boxes[:, 1, None, None] + d[None, None, :]
    in_box = (i <= boxes[:, 2, None, None]) & (j <= boxes[:, 3, None, None])
    x = jnp.take(rx, jnp.minimum(j, resolution - 1))
    y = jnp.take(ry, jnp.minimum(i, resolution - 1))

    def lin(c):  # c . (x, y, 1) for per-triangle coefficients c (chunk, 3)
        return c[:, 0, None, None] * x + c[:, 1, None, None] * y + c[:, 2, None, None]

    e0, e1, e2 = lin(rows[:, 0:3]), lin(rows[:, 3:6]), lin(rows[:, 6:9])
    den = lin(rows[:, 9:12])
    tol = EDGE_TOLERANCE * (jnp.abs(e0) + jnp.abs(e1) + jnp.abs(e2))
    inside = ((jnp.minimum(jnp.minimum(e0, e1), e2) >= -tol)
              | (jnp.maximum(jnp.maximum(e0, e1), e2) <= tol))
    z = rows[:, 12, None, None] / jnp.where(den == 0, 1.0, den)
    hit = in_box & inside & (den != 0) & (z >= near) & (z <= far)
    pixel = (bv[:, None, None] * resolution + i) * resolution + j
    return jnp.where(hit, pixel, -1), jnp.where(hit, z, jnp.inf)


def _scan_classes(fn, carry, chunks):
    """Thread `carry` through ``fn(carry, chunk)`` for every chunk of every size class."""
    for window, xs in chunks:
        step = partial(fn, window=window)
        if xs[0].shape[0] == 1:
            carry = step(carry, tuple(a[0] for a in xs))
        else:
            carry, _ = jax.lax.scan(lambda c, x, step=step: (step(c, x), None), carry, xs)
    return carry


@partial(jax.jit, static_argnames=("resolution", "sizes", "caps", "budget"))
def _rasterize(data, bbox, size_class, rx, ry, near, far, *, resolution, sizes, caps, budget):
    """Stage one: the winning face ``(B, V, H, W)`` int32 of each pixel, -1 where none, and the
    planes' depth there."""
    B, V, F, _ = data.shape
    n_tri = B * V * F
    n_pix = B * V * resolution * resolution
    # One invalid row at the end pads every bucket (its box is empty).
    rows_all = jnp.concatenate([data.reshape(n_tri, 13), jnp.zeros((1, 13), data.dtype)])
    boxes_all = jnp.concatenate([bbox.reshape(n_tri, 4),
                                 jnp.array([[0, 0, -1, -1]], jnp.int32)])
    cls = size_class.reshape(n_tri)
    chunks = []
    for k, (window, cap) in enumerate(zip(sizes, caps, strict=True)):
        if cap == 0:
            continue
        per_step = max(1, min(cap, budget // (window * window)))
        steps = -(-cap // per_step)
        (sel,) = jnp.nonzero(cls == k, size=steps * per_step, fill_value=n_tri)
        sel = sel.astype(jnp.int32)
        tid = jnp.minimum(sel, n_tri - 1)
        xs = (rows_all[sel].reshape(steps, per_step, 13),
              boxes_all[sel].reshape(steps, per_step, 4),
              (tid // F).reshape(steps, per_step),
              (tid % F).reshape(steps, per_step))
        chunks.append((window, xs))

    def nearest(zbuf, x, window):
        rows, boxes, bv, _ = x
        pixel, z = _fragments(rows, boxes, bv, window, resolution, rx, ry, near, far)
        return zbuf.at[pixel].min(z, mode="drop")

    zbuf = _scan_classes(nearest, jnp.full(n_pix, jnp.inf, data.dtype), chunks)
    limit = zbuf * (1 + DEPTH_TIE)

    def winner(best, x, window):
        rows, boxes, bv, face = x
        pixel, z = _fragments(rows, boxes, bv, window, resolution, rx, ry, near, far)
        ties = (pixel >= 0) & (z <= jnp.take(limit, jnp.maximum(pixel, 0)))
        cand = jnp.where(ties, face[:, None, None], NO_FACE)
        return best.at[pixel].min(cand, mode="drop")

    best = _scan_classes(winner, jnp.full(n_pix, NO_FACE, jnp.int32), chunks)
    face_index = jnp.where(best == NO_FACE, -1, best).reshape(B, V, resolution, resolution)
    return face_index


@partial(jax.jit, static_argnames=("resolution", "sizes", "caps", "budget"))
def _render(vertices, faces, rotations, centers, data, bbox, size_class, rx, ry, near, far, *,
            resolution, sizes, caps, budget):
    face_index = _rasterize(data, bbox, size_class, rx, ry, near, far, resolution=resolution,
                            sizes=sizes, caps=caps, budget=budget)
    B, V, F, _ = data.shape
    planes = data[..., 9:13]
    depth = _depth_from_planes(planes, face_index, rx, ry)
    return depth, face_index >= 0, face_index


@jax.jit
def _depth_vjp(vertices, faces, rotations, centers, face_index, rx, ry, d_depth):
    def depth(v):
        return depth_from_faces(v, faces, rotations, centers, face_index, rx, ry)

    _, pull = jax.vjp(depth, vertices)
    return pull(d_depth)[0]


class Rasterizer:
    """The state behind :class:`cablegrad.renderers.jax_raster.JaxRasterizer` (see there)."""

    def __init__(self, device: str, dtype: str, fragment_budget: int):
        if dtype not in ("float32", "float64"):
            raise InputError(f"JaxRasterizer dtype must be 'float32' or 'float64', got {dtype!r}")
        if not isinstance(fragment_budget, int) or fragment_budget < 1:
            raise InputError(f"fragment_budget must be a positive integer (triangle-pixel pairs "
                             f"per step), got {fragment_budget!r}")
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
        self.dtype = np.dtype(dtype)
        self.fragment_budget = fragment_budget
        self._caps: dict[tuple, tuple[int, ...]] = {}
        self._last = None
        self.face_index = None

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
        if framework_of(vertices) == "numpy":
            vertices = np.asarray(vertices)
            if np.issubdtype(vertices.dtype, np.floating):
                vertices = vertices.astype(self.dtype)  # cast before the transfer
        v = to_framework(vertices, "jax", self.device)
        if not jnp.issubdtype(v.dtype, jnp.floating):
            raise InputError(f"vertices must be floating point, got {v.dtype}")
        return v.astype(self.dtype)

    def _faces(self, faces, n_vertices: int) -> np.ndarray:
        f = np.asarray(to_numpy(faces))
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InputError(f"faces must be (F >= 1, 3) vertex indices of triangles, got shape "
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

    def forward(self, vertices, faces, cameras):
        from cablegrad.cameras import Cameras

        self._check_dtype()
        if not isinstance(cameras, Cameras):
            raise InputError(f"cameras must be a cablegrad.Cameras, got {type(cameras).__name__}")
        v = self._vertices(vertices)
        f_np = self._faces(faces, v.shape[1])
        res = cameras.resolution
        sizes = window_sizes(res)
        dt = self.dtype
        faces_j = self._put(f_np)
        rot = self._put(cameras.rotations.astype(dt))
        cen = self._put(cameras.centers.astype(dt))
        rx, ry = (self._put(a) for a in ray_tables(res, cameras.tan_half_fov, dt))
        tan_half, near, far = (dt.type(x) for x in (cameras.tan_half_fov, cameras.near,
                                                     cameras.far))
        data, bbox, size_class, counts, finite = _prepare(
            v, faces_j, rot, cen, tan_half, near, far, resolution=res, sizes=sizes)
        counts, finite = jax.device_get((counts, finite))
        if not finite:
            bad = np.argwhere(~np.isfinite(to_numpy(v)))[0]
            raise InputError(f"vertices contain NaN or inf (first at mesh {bad[0]}, vertex "
                             f"{bad[1]}); check the simulation that produced them")
        caps = self._capacities(v.shape, f_np.shape[0], cameras.num_views, res, sizes, counts)
        depth, mask, face_index = _render(
            v, faces_j, rot, cen, data, bbox, size_class, rx, ry, near, far, resolution=res,
            sizes=sizes, caps=caps, budget=self.fragment_budget)
        self.face_index = face_index
        self._last = (v, faces_j, rot, cen, face_index, rx, ry, depth.shape)
        return depth, mask

    def _capacities(self, vshape, n_faces, n_views, res, sizes, counts) -> tuple[int, ...]:
        """Bucket capacities for these counts, reusing the last compiled ones when they suffice
        and waste at most twice the work, so that a deforming mesh rarely recompiles."""
        key = (tuple(vshape), n_faces, n_views, res)
        need = tuple(bucket_capacity(int(c)) for c in counts)
        prev = self._caps.get(key)
        if prev is not None and all(p >= c for p, c in zip(prev, counts, strict=True)):
            work = sum(c * s * s for c, s in zip(need, sizes, strict=True))
            if sum(p * s * s for p, s in zip(prev, sizes, strict=True)) <= 2 * work + 64:
                return prev
        self._caps[key] = need
        return need

    def vjp(self, d_depth):
        if self._last is None:
            raise InputError("vjp needs a forward first: call forward(vertices, faces, cameras)")
        v, faces_j, rot, cen, face_index, rx, ry, shape = self._last
        if framework_of(d_depth) == "numpy" or not hasattr(d_depth, "shape"):
            d_depth = np.asarray(d_depth)
        if tuple(d_depth.shape) != tuple(shape):
            raise InputError(f"d_depth must have the depth's shape {tuple(shape)} (B, V, H, W), "
                             f"got {tuple(d_depth.shape)}")
        g = to_framework(d_depth, "jax", self.device).astype(self.dtype)
        return _depth_vjp(v, faces_j, rot, cen, face_index, rx, ry, g)
