"""Smooth coverage's record finder in ``jax.numpy`` (imported only by the JAX rasterizer):
:func:`cablegrad.renderers._coverage.find_records` (the numpy reference) as one compiled
program on the rasterizer's device, so that no image goes to the host per forward.

The reference makes its choices in float64 from the world positions; this port repeats its
arithmetic operation for operation under ``jax.enable_x64`` (a test holds the records equal to
the reference's, as the PyTorch port's are). What a compiled program needs and numpy does not
is a static size for every array whose length depends on the geometry. They are the
:class:`Capacities`: the candidate half-edges, the near-plane clip lines, the (half-edge,
pixel) pairs of the half-edges' pixel boxes, the records kept, the soft pixels and the records
per pixel. The program returns its true counts beside the records; :func:`find_records` reads
those six integers (the only transfer to the host) and, where one exceeds its capacity, runs
again with room for it (a recompilation, rounded up so that nearby counts share a program; the
last capacities are reused while they suffice). A count above :data:`MAX_PAIRS` (pairs) is
refused with an :class:`~cablegrad.errors.InputError` naming it.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cablegrad.errors import InputError
from cablegrad.renderers._coverage import CLIP_LINE, THIN_HEIGHT

#: The most (half-edge, pixel) pairs of one call's pixel boxes (about 200 bytes each while the
#: program runs): past it the finder refuses the call instead of allocating more.
MAX_PAIRS = 1 << 26


class Capacities(NamedTuple):
    """Static sizes of the finder's buffers (see the module docstring)."""

    edges: int  # candidate half-edges
    clips: int  # near-plane clip lines
    pairs: int  # (half-edge, pixel) pairs of the pixel boxes
    records: int  # records kept
    pixels: int  # soft pixels
    per_pixel: int  # records per pixel

    def grown(self, counts) -> Capacities:
        """Room for `counts` (the same fields): the capacities up to the first that is too
        small as they are, that one grown to its count rounded up to a power of two, and the
        later ones (whose counts are lower bounds: they saw a truncated list) at least their
        counts times the same growth, at most 64 times, rounded up likewise: fewer runs, hence
        fewer compilations, than growing one at a time, with no compounding."""
        out, ratio = list(self), None
        for i, (cap, count) in enumerate(zip(self, counts, strict=True)):
            if ratio is None and count > cap:
                ratio = min(count / cap, 64.0)
                out[i] = _pow2(count)
            elif ratio is not None:
                scale = 1.0 if i == len(out) - 1 else ratio  # records per pixel: not scaled
                out[i] = max(cap, _pow2(count * scale))
        return Capacities(*out)

    def fitted(self, counts) -> Capacities:
        """For the next call of the same shapes: each capacity over four times its count (all
        exact here: no buffer overflowed) cut to twice the count rounded up to a power of two,
        so that the starting sizes, chosen blind, do not stay (the finder's work and the
        smooth forward's scale with them); a later overflow grows them again."""
        return Capacities(*(cap if cap <= 4 * count else max(_pow2(2 * count), 16)
                            for cap, count in zip(self, counts, strict=True)))

    @staticmethod
    def first(images: int, faces: int) -> Capacities:
        """Starting capacities for `images` images of a mesh of `faces` faces (about a fifth
        of the half-edges as candidates, 64 box pairs and 10 records each), bounded so that a
        large batch starts small and grows."""
        edges = min(_pow2(max(images * faces // 4, 64)), 1 << 16)
        return Capacities(edges, 64, min(edges * 64, 1 << 20), min(edges * 16, 1 << 18),
                          min(edges * 8, 1 << 17), 16)


def _pow2(count) -> int:
    return 1 << max(int(np.ceil(count)) - 1, 1).bit_length()


def _m(a, b):
    """``a * b``, kept from being fused into an addition: XLA contracts ``a * b + c`` into one
    fused multiply-add, which rounds once where the reference rounds twice (and which record
    sorts first can then differ)."""
    return jax.lax.optimization_barrier(a * b)


def _segment_ends(va, vb, vc, clip, near):
    """:func:`cablegrad.renderers._coverage.segment_ends` with :func:`_m`."""

    def toward_near(p, q, move):
        zp, zq = p[..., 2], q[..., 2]
        den = zq - zp
        s = jnp.where(move | (zp < near), (near - zp) / jnp.where(den != 0, den, 1.0), 0.0)
        return p + _m(s[..., None], q - p)

    c = clip[..., None]
    return (toward_near(jnp.where(c, vc, va), jnp.where(c, va, vb), clip),
            toward_near(jnp.where(c, vc, vb), jnp.where(c, vb, va), clip))


def _to_pixels(v, n, t):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    half = n / 2
    # The barrier keeps XLA from rewriting (x / z) / t as x / (z t), which rounds otherwise
    # than the reference.
    xz, yz = jax.lax.optimization_barrier((x / z, y / z))
    return jnp.stack([_m(xz / t + 1, half) - 0.5, _m(1 - yz / t, half) - 0.5], axis=-1)


def _face_heights(pixels):
    p0, p1, p2 = pixels[..., 0, :], pixels[..., 1, :], pixels[..., 2, :]
    a, b = p1 - p0, p2 - p0
    area2 = _m(a[..., 1], b[..., 0]) - _m(a[..., 0], b[..., 1])
    s0, s1, s2 = p1 - p0, p2 - p1, p0 - p2

    def norm(s):
        return jnp.sqrt(_m(s[..., 0], s[..., 0]) + _m(s[..., 1], s[..., 1]))

    longest = jnp.maximum(jnp.maximum(norm(s0), norm(s1)), norm(s2))
    return area2 / jnp.where(longest > 0, longest, 1.0)


def _corner_triple_product(tri):
    t = tri
    return (_m(t[..., 0, 0], _m(t[..., 1, 1], t[..., 2, 2]) - _m(t[..., 1, 2], t[..., 2, 1]))
            + _m(t[..., 0, 1], _m(t[..., 1, 2], t[..., 2, 0]) - _m(t[..., 1, 0], t[..., 2, 2]))
            + _m(t[..., 0, 2], _m(t[..., 1, 0], t[..., 2, 1]) - _m(t[..., 1, 1], t[..., 2, 0])))


@partial(jax.jit, static_argnames=("caps", "resolution", "closed", "width", "dtype"))
def _find(face_ids, depth, vertices, faces, table, rotations, centers, tan_half, near, *,
          caps: Capacities, resolution: int, closed: bool, width: float, dtype: str):
    """The records of :func:`cablegrad.renderers._coverage.find_records`, padded to `caps`,
    and the true counts ``(6,)`` (the fields of :class:`Capacities`). Runs in float64; the
    records come as int32, bool and `dtype` arrays."""
    f64 = jnp.float64
    I, H, W = face_ids.shape
    F = faces.shape[0]
    n, t = resolution, tan_half
    world = vertices.astype(f64)
    rel = world[:, None] - centers.astype(f64)[None, :, None]
    rcol = rotations.astype(f64)[None, :, None]
    vv = (_m(rcol[..., 0], rel[..., 0:1]) + _m(rcol[..., 1], rel[..., 1:2])
          + _m(rcol[..., 2], rel[..., 2:3])).reshape(I, -1, 3)
    Nv = vv.shape[1]
    pix = _to_pixels(vv, n, t)
    height = _face_heights(pix[:, faces])  # (I, F)
    tri = vv[:, faces]
    det = _corner_triple_product(tri)
    in_front = jnp.all(tri[..., 2] >= near, -1)
    ids = face_ids.reshape(I, -1).astype(jnp.int64)
    seen = jnp.take_along_axis(jnp.where(in_front, jnp.sign(det), 0.0), jnp.maximum(ids, 0), 1)
    if closed:
        orientation = jnp.where(det[0].sum() > 0, -1.0, 1.0)
    else:
        orientation = jnp.where((seen * (ids >= 0)).sum() >= 0, 1.0, -1.0)
    height = jnp.where(in_front, orientation * height,
                       jnp.where(det * orientation > 0, jnp.inf, -1.0))
    start, end, inner, outer, across = table  # (3 F,) each
    face = jnp.repeat(jnp.arange(F), 3)
    h_outer = jnp.where(across[None] >= 0, height[:, jnp.maximum(across, 0)], -1.0)
    ahead = vv[..., 2] >= near
    ok = ahead[:, start] | ahead[:, end]
    cand = ok & (height[:, face] > 0) & (h_outer < THIN_HEIGHT)
    n_edges = cand.sum()
    img1, e = jnp.nonzero(cand, size=caps.edges, fill_value=0)
    live1 = jnp.arange(caps.edges) < n_edges
    # Near-plane clip lines (inner = the corner alone on its side).
    front = ~ahead[:, faces]
    n_front = front.sum(-1)
    cut_any = (n_front > 0) & (n_front < 3)
    n_clips = cut_any.sum()
    ci, cf = jnp.nonzero(cut_any, size=caps.clips, fill_value=0)
    live2 = jnp.arange(caps.clips) < n_clips
    fr = front[ci, cf]
    lone = jnp.where(n_front[ci, cf] == 1, jnp.argmax(fr, -1), jnp.argmin(fr, -1))
    cut = faces[cf]
    rows = jnp.arange(caps.clips)
    img = jnp.concatenate([img1, ci])
    a = jnp.concatenate([start[e], cut[rows, (lone + 1) % 3]])
    b = jnp.concatenate([end[e], cut[rows, (lone + 2) % 3]])
    c3 = jnp.concatenate([inner[e], cut[rows, lone]])
    o3 = jnp.concatenate([outer[e], jnp.full(caps.clips, CLIP_LINE, outer.dtype)])
    live = jnp.concatenate([live1, live2])
    clip = o3 == CLIP_LINE
    flat = vv.reshape(-1, 3)
    va, vb, vc = flat[a + img * Nv], flat[b + img * Nv], flat[c3 + img * Nv]
    qa, qb = _segment_ends(va, vb, vc, clip, near)
    pa, pb = _to_pixels(qa, n, t), _to_pixels(qb, n, t)
    mid = 0.5 * (qa + qb)
    corner = jnp.where((clip & (vc[:, 2] < near))[:, None], 0.5 * (va + vb), vc)
    s = (0.5 * (mid[:, 2] - near)) / jnp.maximum(mid[:, 2] - corner[:, 2], 1e-300)
    pc = _to_pixels(jnp.where((corner[:, 2] >= near)[:, None], corner,
                              mid + _m(s[:, None], corner - mid)), n, t)
    za, zb = qa[:, 2], qb[:, 2]
    lo = jnp.clip(jnp.floor(jnp.minimum(pa, pb) - width), 0, n - 1).astype(jnp.int64)
    hi = jnp.clip(jnp.ceil(jnp.maximum(pa, pb) + width), 0, n - 1).astype(jnp.int64)
    cols = hi[:, 0] - lo[:, 0] + 1
    area = jnp.where(live, jnp.maximum(cols, 0) * jnp.maximum(hi[:, 1] - lo[:, 1] + 1, 0), 0)
    n_pairs = area.sum()
    M = caps.pairs
    owner = jnp.repeat(jnp.arange(area.shape[0]), area, total_repeat_length=M)
    m = jnp.arange(M)
    in_box = m < n_pairs
    local = m - (jnp.cumsum(area) - area)[owner]
    oc = cols[owner]
    px0 = lo[owner, 0] + local % jnp.maximum(oc, 1)
    px1 = lo[owner, 1] + local // jnp.maximum(oc, 1)
    p0, p1 = px0.astype(f64), px1.astype(f64)
    pa0, pa1, pb0, pb1 = pa[owner, 0], pa[owner, 1], pb[owner, 0], pb[owner, 1]
    ab0, ab1 = pb0 - pa0, pb1 - pa1
    den = _m(ab0, ab0) + _m(ab1, ab1)
    r0, r1 = p0 - pa0, p1 - pa1
    u = jnp.clip((_m(r0, ab0) + _m(r1, ab1)) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
    g0, g1 = p0 - (pa0 + _m(u, ab0)), p1 - (pa1 + _m(u, ab1))
    dist = jnp.sqrt(_m(g0, g0) + _m(g1, g1))
    side_p = _m(ab0, r1) - _m(ab1, r0)
    side_c = _m(ab0, pc[owner, 1] - pa1) - _m(ab1, pc[owner, 0] - pa0)
    img_o = img[owner]
    pixel = (img_o * H + px1) * W + px0
    pixel = jnp.where(in_box, pixel, 0)
    hit = face_ids.reshape(-1)[pixel] >= 0
    z_edge = 1 / ((1 - u) / za[owner] + u / zb[owner])
    z_hard = depth.reshape(-1)[pixel]  # in its own dtype, as the reference compares it
    keep = (in_box & (dist < width) & (side_p * side_c < 0)
            & (~hit | (z_edge < z_hard * (1 - 1e-6))))
    n_records = keep.sum()
    (kept,) = jnp.nonzero(keep, size=caps.records, fill_value=0)
    real = jnp.arange(caps.records) < n_records
    big = jnp.iinfo(jnp.int64).max
    pixel_k = jnp.where(real, pixel[kept], big)  # padding sorts last
    # Per pixel, front to back, ties in half-edge order (np.lexsort((z_edge, pixel))).
    pixel_k, _, order = jax.lax.sort(
        (pixel_k, jnp.where(real, z_edge[kept], 0.0), jnp.arange(caps.records)), num_keys=3)
    kept = kept[order]
    real = real[order]
    owner_k = owner[kept]
    first = jnp.concatenate([jnp.ones(1, bool), pixel_k[1:] != pixel_k[:-1]])
    group = jnp.cumsum(first) - 1
    r = jnp.arange(caps.records)
    slot = r - jax.lax.cummax(jnp.where(first, r, 0))
    n_pixels = jnp.where(n_records > 0, jnp.where(real, group, -1).max() + 1, 0)
    per_pixel = jnp.where(n_records > 0, jnp.where(real, slot, -1).max() + 1, 0)
    g = jnp.where(real, group, caps.pixels)  # padding dropped
    P, K = caps.pixels, caps.per_pixel

    def lay(values, fill, dtype):
        return jnp.full((P, K), fill, dtype).at[g, slot].set(values.astype(dtype), mode="drop")

    sign = jnp.where(side_c[kept] > 0, -1.0, 1.0)
    i32 = jnp.int32
    recs = (jnp.zeros(P, i32).at[g].set(pixel_k.astype(i32), mode="drop"),
            jnp.zeros(P, i32).at[g].set(img[owner_k].astype(i32), mode="drop"),
            jnp.zeros(P, bool).at[g].set(hit[kept], mode="drop"),
            lay(a[owner_k], 0, i32), lay(b[owner_k], 0, i32),
            lay(c3[owner_k], 0, i32), lay(o3[owner_k], 0, i32),
            lay(jnp.ones_like(real), False, bool), lay(sign, 1.0, dtype),
            orientation.astype(dtype))
    counts = jnp.stack([n_edges, n_clips, n_pairs, n_records, n_pixels, per_pixel]
                       ).astype(jnp.int64)
    return recs, counts


class RecordFinder:
    """The records of one rasterization on its device (see the module docstring), with the
    capacities last used per input shapes (a cache of compiled programs' sizes, which never
    changes a result)."""

    def __init__(self):
        self._caps: dict[tuple, Capacities] = {}
        self._tables: dict[bytes, tuple] = {}

    def _table(self, faces: np.ndarray, device):
        from cablegrad.renderers._coverage import edge_neighbours, half_edges

        key = faces.tobytes() + str(faces.shape).encode()
        got = self._tables.get(key)
        if got is None:
            nb = edge_neighbours(faces)
            table = np.concatenate([half_edges(faces, nb), nb.reshape(1, -1)])
            if len(self._tables) >= 8:
                self._tables.pop(next(iter(self._tables)))
            with jax.enable_x64(True):
                got = self._tables[key] = (jax.device_put(table.astype(np.int64), device),
                                           jax.device_put(faces.astype(np.int64), device),
                                           bool((nb >= 0).all()))
        return got

    def __call__(self, face_ids, depth, vertices, faces: np.ndarray, cameras, width: float,
                 device, dtype):
        """Records as :func:`cablegrad.renderers._coverage.find_records` returns them, as
        device arrays padded to the capacities (padding rows and slots marked invalid), and
        the true ``(pixels, per_pixel)`` counts.

        **Arguments:** `face_ids` ``(I, H, W)``, `depth` ``(I, H, W)``, `vertices`
        ``(B, Nv, 3)`` (device arrays); `faces` ``(F, 3)`` (numpy); the cameras (their
        float64 rotations and centres, as the reference uses them), the soft width, the JAX
        device and the records' float dtype.
        """
        table, faces_j, closed = self._table(np.asarray(faces), device)
        I = face_ids.shape[0]
        key = (I, face_ids.shape[1], faces.shape[0], vertices.shape[1])
        caps = self._caps.get(key) or Capacities.first(I, faces.shape[0])
        with jax.enable_x64(True):
            tan_half, near = np.float64(cameras.tan_half_fov), np.float64(cameras.near)
            rotations, centers = (jax.device_put(np.asarray(a, np.float64), device)
                                  for a in (cameras.rotations, cameras.centers))
            while True:
                recs, counts = _find(face_ids, depth, vertices, faces_j, table, rotations,
                                     centers, tan_half, near, caps=caps,
                                     resolution=cameras.resolution, closed=closed,
                                     width=float(width), dtype=np.dtype(dtype).name)
                counts = np.asarray(jax.device_get(counts))  # six integers
                if counts[2] > MAX_PAIRS:
                    raise InputError(
                        f"smooth coverage would test {int(counts[2])} (half-edge, pixel) pairs "
                        f"in one call, over the cap of {MAX_PAIRS}; render fewer meshes or "
                        f"views at once, or at a lower resolution")
                grown = caps.grown(counts)
                if grown == caps:
                    break
                caps = grown
        self._caps[key] = caps.fitted(counts)
        return recs, (int(counts[4]), int(counts[5]))
