"""The ``jax`` depth rasterizer against analytic depths, a float64 brute-force reference, the
OpenGL cube-map table, finite differences and bad input.

Shapes are shared between tests where possible: every new shape costs a few seconds of XLA
compilation.
"""

from __future__ import annotations

import numpy as np
import pytest

import cablegrad as cg
from cablegrad.frameworks import to_numpy
from cablegrad.testing import sphere_mesh

jax = pytest.importorskip("jax")
jnp = pytest.importorskip("jax.numpy")

RES = 24


def _jax_has_gpu() -> bool:
    try:
        return len(jax.devices("gpu")) > 0
    except RuntimeError:
        return False


DEVICES = ["cpu", pytest.param("cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(
    not _jax_has_gpu(), reason="JAX sees no GPU")])]


def render(vertices, faces, cameras, **options):
    """The pullback ``d_depth -> d_vertices`` of one evaluation (the renderer's vjp with its
    residuals), and its depth and mask as numpy."""
    ren = cg.renderer("jax", **options)
    (depth, mask), residuals = ren.forward(
        np.asarray(vertices)[None] if np.ndim(vertices) == 2 else vertices, faces, cameras)
    return lambda d_depth: ren.vjp(residuals, d_depth), to_numpy(depth), to_numpy(mask)


def reference(vertices, faces, cameras):
    """Float64 brute force: every pixel ray against every triangle (small scenes only).

    **Returns:** ``(depth, mask, margin)`` ``(V, H, W)``; `margin` is how far (in barycentric
    units) the pixel is inside its nearest triangle, and how far that triangle's depth is from
    the next one's (relative), whichever is smaller: pixels with a small margin may go either way.
    """
    rays = cameras.pixel_rays().reshape(-1, 3)  # (P, 3)
    out_d, out_m, out_margin = [], [], []
    for rot, cen in zip(cameras.rotations, cameras.centers, strict=True):
        p = (np.asarray(vertices, np.float64) - cen) @ rot.T
        p0, p1, p2 = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
        n = np.cross(p1 - p0, p2 - p0)
        den = rays @ n.T  # (P, F)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.einsum("fi,fi->f", n, p0)[None] / den
            hit = z[..., None] * rays[:, None, :]  # (P, F, 3)
            lam = []
            for a, b in ((p1, p2), (p2, p0), (p0, p1)):
                lam.append(np.einsum("pfi,fi->pf", np.cross(b - a, hit - a), n)
                           / np.einsum("fi,fi->f", n, n)[None])
        lam = np.stack(lam, -1)
        valid = (lam.min(-1) >= 0) & (z >= cameras.near) & (z <= cameras.far)
        zz = np.where(valid, z, np.inf)
        order = np.sort(zz, axis=1)
        nearest = order[:, 0]
        second = order[:, 1] if zz.shape[1] > 1 else np.full_like(nearest, np.inf)
        mask = np.isfinite(nearest)
        inside = np.abs(lam).min(-1)  # distance to the closest edge, barycentric
        near_face = np.argmin(zz, axis=1)
        edge_margin = np.where(mask, inside[np.arange(len(rays)), near_face], 0)
        # A pixel whose ray passes close to any triangle's edge (hit or missed) is ambiguous.
        close_miss = ((np.abs(lam).min(-1) < 1e-4) & (lam.min(-1) > -1e-4)
                      & (z >= cameras.near) & (z <= cameras.far)).any(1)
        gap = np.where(mask, second, 1) - np.where(mask, nearest, 0)
        depth_margin = np.where(mask, gap / np.where(mask, nearest, 1), 1)
        margin = np.minimum(edge_margin, depth_margin)
        margin = np.where(close_miss, 0, np.where(mask, margin, 1))
        n_px = cameras.resolution
        out_d.append(np.where(mask, nearest, 0).reshape(n_px, n_px))
        out_m.append(mask.reshape(n_px, n_px))
        out_margin.append(margin.reshape(n_px, n_px))
    return np.stack(out_d), np.stack(out_m), np.stack(out_margin)


def plane_grid(center, axis_u, axis_v, half=1.0, cells=4):
    """A square of ``cells x cells`` quads (two triangles each) spanned by `axis_u`, `axis_v`."""
    t = np.linspace(-half, half, cells + 1)
    uu, vv = np.meshgrid(t, t, indexing="ij")
    verts = (np.asarray(center, float) + uu.reshape(-1, 1) * np.asarray(axis_u, float)
             + vv.reshape(-1, 1) * np.asarray(axis_v, float))
    idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces


# ----------------------------------------------------------------------------- coverage and depth


@pytest.mark.parametrize("device", DEVICES)
def test_sphere_from_centre_covers_every_pixel_within_tessellation_bound(device):
    R = 0.05
    v, f = sphere_mesh(R, center=(0.0, 0.0, 0.0), subdivisions=3)
    cams = cg.cube_rig(np.zeros(3), resolution=RES)
    _, depth, mask = render(v, f, cams, device=device)
    assert depth.shape == (1, 6, RES, RES) and mask.dtype == bool
    assert mask.all()
    # Every facet lies between its plane's distance h_f from the centre and the sphere: along a
    # ray of direction r (forward component 1) the hit is at distance in [min_f h_f, R], and the
    # view-space depth is that distance divided by |r|.
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    normal = np.cross(p1 - p0, p2 - p0)
    h_min = np.min(np.abs(np.einsum("fi,fi->f", normal, p0)) / np.linalg.norm(normal, axis=1))
    ray_len = np.linalg.norm(cams.pixel_rays(), axis=-1)
    assert h_min > 0.98 * R  # the bound is meaningful for this tessellation
    assert np.all(depth[0] <= R / ray_len * (1 + 1e-6))
    assert np.all(depth[0] >= h_min / ray_len * (1 - 1e-6))
    # And each pixel's depth is exactly its winning facet's plane along the ray.
    face = to_numpy(cg.renderer("jax", device=device).face_ids(v[None], f, cams))[0]
    rays = cams.pixel_rays()
    for view in range(6):
        p = (v - cams.centers[view]) @ cams.rotations[view].T
        fv = f[face[view]]
        n = np.cross(p[fv[..., 1]] - p[fv[..., 0]], p[fv[..., 2]] - p[fv[..., 0]])
        z = np.einsum("hwi,hwi->hw", n, p[fv[..., 0]]) / np.einsum("hwi,hwi->hw", n, rays)
        np.testing.assert_allclose(depth[0, view], z, rtol=2e-6)


@pytest.mark.parametrize("camera", ["look_at", "cube"])
def test_frontal_and_tilted_planes_match_analytic_depth(camera):
    if camera == "look_at":  # a physical camera (det R = -1) at an arbitrary pose
        cams = cg.look_at([0.1, 0.2, -0.3], [0.15, 0.1, 0.5], up=(0.1, 1.0, 0.0), resolution=RES,
                          fov=60)
    else:  # the +y face of a cube rig (det R = +1) away from the origin
        cams = cg.cube_rig([0.05, -0.1, 0.2], resolution=RES).select(2)
    rot, cen = cams.rotations[0], cams.centers[0]
    right, up, fwd = rot
    rays = cams.pixel_rays()
    for d, tilt in ((0.4, 0.0), (0.3, 0.5), (0.7, -0.4)):
        # Plane through cen + d fwd with normal tilted towards `right` by atan(tilt).
        normal_view = np.array([tilt, 0.3 * tilt, 1.0])
        normal_view /= np.linalg.norm(normal_view)
        u_view = np.cross(normal_view, [0.0, 1.0, 0.0])
        u_view /= np.linalg.norm(u_view)
        w_view = np.cross(normal_view, u_view)
        to_world = rot.T
        verts, faces = plane_grid(cen + d * fwd, to_world @ u_view * 8 * d,
                                  to_world @ w_view * 8 * d, cells=3)
        _, depth, mask = render(verts, faces, cams)
        assert mask.all()
        analytic = d * normal_view[2] / (rays @ normal_view)  # n . (z r) = n . (d e_z)
        np.testing.assert_allclose(depth[0, 0], analytic, rtol=2e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_matches_float64_brute_force_on_random_triangles_and_near_plane_crossings(device):
    rng = np.random.default_rng(3)
    cams = cg.cube_rig([0.01, -0.02, 0.03], resolution=RES, near=0.05)
    # A soup of triangles around the rig, many crossing the near plane or the camera plane.
    centers = rng.normal(size=(60, 3)) * 0.3
    verts = (centers[:, None, :] + rng.normal(size=(60, 3, 3)) * 0.15).reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    # Two large triangles through the camera centre's neighbourhood, certain to cross z = near.
    big = np.array([[-1.0, -0.02, -1.0], [1.5, 0.01, -0.5], [0.0, 0.03, 2.0],
                    [0.02, -1.0, 0.04], [0.01, 1.0, 0.05], [0.5, 0.0, 1.5]])
    verts = np.concatenate([verts, big + cams.centers[0]])
    faces = np.concatenate([faces, len(verts) - 6 + np.arange(6).reshape(2, 3)])
    _, depth, mask = render(verts, faces, cams, device=device)
    ref_d, ref_m, margin = reference(verts, faces, cams)
    sure = margin > 1e-4
    assert sure.mean() > 0.95
    assert np.array_equal(mask[0][sure], ref_m[sure])
    np.testing.assert_allclose(depth[0][sure], ref_d[sure], rtol=1e-5)
    assert (mask[0] == ref_m).mean() > 0.995
    # The near plane clips: a pixel whose only hit lies closer than `near` stays empty.
    assert np.all(depth[0][mask[0]] >= cams.near * (1 - 1e-6))


def test_chunked_scan_gives_the_same_images():
    """A tiny max_pairs runs stage one as a scan over many chunks: same result."""
    v, f = sphere_mesh(0.05, center=(0.005, 0.0, -0.003), subdivisions=3)
    cams = cg.cube_rig(np.zeros(3), resolution=RES)
    ren_a, ren_b = cg.renderer("jax"), cg.renderer("jax", max_pairs=256)
    (depth_a, mask_a), _ = ren_a.forward(v[None], f, cams)
    (depth_b, mask_b), _ = ren_b.forward(v[None], f, cams)
    face_a = to_numpy(ren_a.face_ids(v[None], f, cams))
    assert np.array_equal(to_numpy(mask_a), to_numpy(mask_b))
    assert np.array_equal(face_a, to_numpy(ren_b.face_ids(v[None], f, cams)))
    np.testing.assert_array_equal(to_numpy(depth_a), to_numpy(depth_b))
    # The GPU code path (parallel prefix sums instead of sequential ones), run here on the CPU.
    ren_c = cg.renderer("jax", max_pairs=256)
    ren_c._impl.platform = "gpu"
    (depth_c, _), _ = ren_c.forward(v[None], f, cams)
    assert np.array_equal(to_numpy(ren_c.face_ids(v[None], f, cams)), face_a)
    np.testing.assert_array_equal(to_numpy(depth_c), to_numpy(depth_a))


def test_batch_renders_each_mesh_as_alone():
    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.cube_rig(np.array([0.0, 0.0, 0.2]), resolution=RES)
    batch = np.stack([v + [0.0, 0.0, 0.3], 1.3 * v + [0.05, 0.0, 0.25]])
    ren = cg.renderer("jax")
    depth, mask = (to_numpy(a) for a in ren.render(batch, f, cams))
    for b in range(2):
        d1, m1 = (to_numpy(a) for a in ren.render(batch[b:b + 1], f, cams))
        assert np.array_equal(mask[b], m1[0])
        np.testing.assert_array_equal(depth[b], d1[0])


# ----------------------------------------------------------------------------- cube-map rig


def opengl_face_and_st(direction):
    """The OpenGL cube-map lookup (spec table 8.19): face index in CUBE_FACES order, s, t."""
    rx, ry, rz = direction
    ax = np.abs(direction)
    if ax[0] >= ax[1] and ax[0] >= ax[2]:
        face, sc, tc, ma = (0, -rz, -ry, ax[0]) if rx > 0 else (1, rz, -ry, ax[0])
    elif ax[1] >= ax[2]:
        face, sc, tc, ma = (2, rx, rz, ax[1]) if ry > 0 else (3, rx, -rz, ax[1])
    else:
        face, sc, tc, ma = (4, rx, -ry, ax[2]) if rz > 0 else (5, -rx, -ry, ax[2])
    return face, (sc / ma + 1) / 2, (tc / ma + 1) / 2


def test_cube_faces_look_where_the_opengl_table_says():
    rng = np.random.default_rng(0)
    centre = np.array([0.02, -0.01, 0.03])
    cams = cg.cube_rig(centre, resolution=RES)
    dirs = rng.normal(size=(12, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # A small triangle facing the centre at distance 0.5 in each direction, one at a time.
    for d in dirs:
        face, s, t = opengl_face_and_st(d)
        if min(s, t, 1 - s, 1 - t) < 0.15:  # keep the marker inside one face
            continue
        a = np.cross(d, [0.3, 0.5, 0.7])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        p = centre + 0.5 * d
        tri = np.stack([p + 0.1 * a, p - 0.05 * a + 0.087 * b, p - 0.05 * a - 0.087 * b])
        _, depth, mask = render(tri, np.array([[0, 1, 2]]), cams)
        hit_views = np.nonzero(mask[0].any(axis=(1, 2)))[0]
        assert hit_views.tolist() == [face]
        rows, cols = np.nonzero(mask[0, face])
        # The marker's centroid direction lands on texel (s, t); row 0 is the top (t = 0).
        assert abs(rows.mean() - (t * RES - 0.5)) < 1.5
        assert abs(cols.mean() - (s * RES - 0.5)) < 1.5


def test_depth_is_continuous_across_cube_face_seams():
    """A plane x = 0.1 seen from the origin spans five faces; the world points seen by the edge
    pixels of adjacent faces lie on the plane and meet across each seam."""
    cams = cg.cube_rig(np.zeros(3), resolution=RES)
    verts, faces = plane_grid([0.1, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 3.0, 0.0], cells=4)
    _, depth, mask = render(verts, faces, cams)
    rays = cams.world_rays()  # (V, H, W, 3), forward component 1
    points = depth[0][..., None] * rays
    assert mask[0, 0].all() and not mask[0, 1].any()
    np.testing.assert_allclose(points[mask[0]][:, 0], 0.1, rtol=1e-5)
    edge = np.zeros((RES, RES), bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    pixel_angle = 2.0 / RES  # a pixel spans at most this many radians (tan half fov = 1)
    covered = [v for v in range(6) if mask[0, v].any()]
    for a in covered:
        pa = points[a][edge & mask[0, a]]
        others = np.concatenate([points[b][edge & mask[0, b]] for b in covered if b != a])
        dist = np.linalg.norm(pa[:, None] - others[None], axis=-1).min(1)
        reach = 1.5 * pixel_angle * np.linalg.norm(pa, axis=1) ** 2 / 0.1  # grazing stretch
        # Edge pixels at the image border of the +x face have no neighbour past the plane's
        # extent; all others meet one within the stretch of a pixel and a half.
        assert np.all(dist <= reach)


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("camera", ["look_at", "cube"])
def test_scaling_about_the_camera_gives_dz_ds_equal_z_over_s(camera, device):
    rng = np.random.default_rng(1)
    v, f = sphere_mesh(0.05, center=(0.02, -0.01, 0.3), subdivisions=3)
    if camera == "look_at":
        cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=RES, fov=40)
    else:
        cams = cg.cube_rig([0.0, 0.0, 0.28], resolution=RES)  # inside the sphere
    c = cams.centers[0]
    s = 1.3
    vs = c + s * (v - c)
    pullback, depth, mask = render(vs, f, cams, device=device)
    w = rng.normal(size=depth.shape).astype(np.float32)
    g = to_numpy(pullback(w))[0]
    # L(s) = sum w z(s) with z(s) = s z(1): dL/ds = L / s, and dL/ds = sum_i g_i . (v_i - c).
    lhs = float(np.sum(g * (v - c)))
    rhs = float(np.sum(w * depth)) / s
    assert np.isclose(lhs, rhs, rtol=1e-4)


def test_translating_a_fronto_parallel_plane_along_the_view_axis_gives_one():
    cams = cg.look_at([0.1, 0.0, 0.0], [0.1, 0.0, -1.0], resolution=RES, fov=50)
    fwd = cams.rotations[0, 2]
    verts, faces = plane_grid(cams.centers[0] + 0.4 * fwd, cams.rotations[0, 0],
                              cams.rotations[0, 1], half=0.5, cells=3)
    pullback, depth, mask = render(verts, faces, cams)
    assert mask.all()
    np.testing.assert_allclose(depth, 0.4, rtol=1e-6)
    # d depth(pixel) / d t for a translation t along the view axis is 1 at every pixel.
    for i, j in ((0, 0), (RES // 2, RES // 3), (RES - 1, 5)):
        onehot = np.zeros(depth.shape, np.float32)
        onehot[0, 0, i, j] = 1.0
        g = to_numpy(pullback(onehot))[0]
        assert np.isclose(float(np.sum(g @ fwd)), 1.0, rtol=1e-5)
        # A translation within the plane leaves the depth unchanged.
        assert abs(float(np.sum(g @ cams.rotations[0, 0]))) < 1e-5


def test_stage_two_gradcheck_in_float64_with_winning_faces_fixed():
    from jax.test_util import check_grads

    from cablegrad.renderers._jax_raster_impl import depth_from_faces, ray_tables

    v, f = sphere_mesh(0.05, center=(0.01, 0.0, 0.3), subdivisions=2)
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=RES, fov=40)
    with jax.enable_x64(True):
        ren = cg.renderer("jax", dtype="float64")
        (depth, _), residuals = ren.forward(v[None], f, cams)
        rx, ry = ray_tables(RES, cams.tan_half_fov, np.float64)
        args = (jnp.asarray(f, jnp.int32), jnp.asarray(cams.rotations),
                jnp.asarray(cams.centers), ren.face_ids(v[None], f, cams), jnp.asarray(rx),
                jnp.asarray(ry))

        @jax.jit
        def depth_of(vertices):
            return depth_from_faces(vertices, *args)

        x = jnp.asarray(v[None], jnp.float64)
        np.testing.assert_allclose(to_numpy(depth_of(x)), to_numpy(depth), rtol=1e-12)
        check_grads(depth_of, (x,), order=1, modes=("rev",), eps=1e-8, atol=1e-7, rtol=1e-5)
        # The renderer's own VJP (per-pixel derivatives scattered onto their faces) equals
        # autodiff of stage two.
        w = jnp.asarray(np.random.default_rng(4).normal(size=depth.shape))
        autodiff = to_numpy(jax.vjp(depth_of, x)[1](w)[0])
        np.testing.assert_allclose(to_numpy(ren.vjp(residuals, w)), autodiff, rtol=1e-9,
                                   atol=1e-12 * np.abs(autodiff).max())
    assert not jax.config.jax_enable_x64  # the global default is left alone


def test_whole_renderer_matches_finite_differences_away_from_silhouettes():
    rng = np.random.default_rng(2)
    v, f = sphere_mesh(0.05, center=(0.01, 0.005, 0.3), subdivisions=2)
    v = v * (1 + 0.1 * rng.random((len(v), 1)))  # a bumpy, non-spherical surface
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=RES, fov=40)
    direction = rng.normal(size=v.shape)
    eps = 1e-6
    with jax.enable_x64(True):
        ren = cg.renderer("jax", dtype="float64")
        (depth, mask), residuals = ren.forward(v[None], f, cams)
        depth, mask = to_numpy(depth), to_numpy(mask)
        assert depth.dtype == np.float64
        face0 = to_numpy(ren.face_ids(v[None], f, cams))
        v_plus, v_minus = (v + eps * direction)[None], (v - eps * direction)[None]
        d_plus = to_numpy(ren.render(v_plus, f, cams)[0])
        face_plus = to_numpy(ren.face_ids(v_plus, f, cams))
        d_minus = to_numpy(ren.render(v_minus, f, cams)[0])
        face_minus = to_numpy(ren.face_ids(v_minus, f, cams))
        # Pixels whose winning face does not change and whose neighbours are all covered.
        pad = np.pad(mask[0, 0], 1)
        interior = np.all([pad[1 + di:1 + di + RES, 1 + dj:1 + dj + RES]
                           for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
        keep = interior[None, None] & (face0 == face_plus) & (face0 == face_minus)
        assert keep.sum() > 50
        w = np.where(keep, rng.normal(size=depth.shape), 0.0)
        g = to_numpy(ren.vjp(residuals, w))  # after the probes: their forwards leave it alone
    fd = float(np.sum(w * (d_plus - d_minus)) / (2 * eps))
    assert np.isclose(float(np.sum(g[0] * direction)), fd, rtol=1e-5)
    assert not jax.config.jax_enable_x64


# ----------------------------------------------------------------------------- arrays and caching


def test_accepts_jax_and_torch_arrays_and_returns_jax_arrays():
    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.cube_rig(np.zeros(3), resolution=RES)
    _, depth, _ = render(v, f, cams)
    ren = cg.renderer("jax")
    from_jax = ren.render(jnp.asarray(v[None], jnp.float32), jnp.asarray(f), cams)
    assert isinstance(from_jax[0], jax.Array) and isinstance(from_jax[1], jax.Array)
    assert from_jax[1].dtype == jnp.bool_ and from_jax[0].dtype == jnp.float32
    np.testing.assert_array_equal(to_numpy(from_jax[0]), depth)
    torch = pytest.importorskip("torch")
    (from_torch, _), residuals = ren.forward(torch.from_numpy(v[None]), torch.from_numpy(f),
                                             cams)
    np.testing.assert_array_equal(to_numpy(from_torch), depth)
    g = ren.vjp(residuals, torch.ones(depth.shape))
    assert isinstance(g, jax.Array) and g.shape == (1, len(v), 3)

    class DLPackOnly:  # an array type the renderer knows only through the DLPack protocol
        def __init__(self, a):
            self.a = a
            self.shape = a.shape

        def __dlpack__(self, **kwargs):
            return self.a.__dlpack__(**kwargs)

        def __dlpack_device__(self):
            return self.a.__dlpack_device__()

    from_dlpack = ren.render(DLPackOnly(v[None].astype(np.float32)), DLPackOnly(f), cams)
    np.testing.assert_array_equal(to_numpy(from_dlpack[0]), depth)


def test_compiled_programs_are_reused_for_the_same_shapes():
    from cablegrad.renderers import _jax_raster_impl as impl

    rng = np.random.default_rng(5)
    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.cube_rig(np.zeros(3), resolution=RES)
    ren = cg.renderer("jax")
    (depth, _), residuals = ren.forward(v[None], f, cams)
    ren.vjp(residuals, np.ones(depth.shape, np.float32))
    functions = (impl._prepare, impl._rasterize, impl._depth, impl._depth_vjp)
    sizes = [fn._cache_size() for fn in functions]
    for _ in range(3):  # a deforming mesh and moving cameras: same programs
        moved = cg.cube_rig(rng.normal(size=3) * 0.005, resolution=RES)
        (depth, _), residuals = ren.forward((v * (1 + 0.02 * rng.random((len(v), 1))))[None], f,
                                            moved)
        ren.vjp(residuals, np.ones(depth.shape, np.float32))
    assert [fn._cache_size() for fn in functions] == sizes


def test_nothing_in_view_gives_empty_images_and_zero_gradients():
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8, far=10.0)
    ren = cg.renderer("jax")
    big = 100 * v  # radius 5 m
    for offset in ([0.0, 0.0, 20.0], [0.0, -30.0, 0.0]):  # beyond the far plane
        (depth, mask), residuals = ren.forward((big + offset)[None], f, cams)
        depth, mask = to_numpy(depth), to_numpy(mask)
        assert not mask.any() and np.all(depth == 0)
        assert np.all(to_numpy(ren.vjp(residuals, np.ones(depth.shape, np.float32))) == 0)
    # Straddling the far plane (from 9 m to 19 m): only hits in front of it count, exactly as a
    # brute-force reference with that far plane, and fewer than without it.
    cams = cg.cube_rig(np.zeros(3), resolution=RES, far=10.0)
    moved = big + [0.0, 0.0, 14.0]
    depth, mask = (to_numpy(a) for a in ren.render(moved[None], f, cams))
    ref_d, ref_m, margin = reference(moved, f, cams)
    _, ref_m_far, _ = reference(moved, f, cg.cube_rig(np.zeros(3), resolution=RES, far=100.0))
    assert mask.any() and ref_m_far.sum() > ref_m.sum()
    sure = margin > 1e-4
    assert np.array_equal(mask[0][sure], ref_m[sure])
    np.testing.assert_allclose(depth[0][sure], ref_d[sure], rtol=1e-5)
    assert np.all(depth[mask] <= 10.0)


# ----------------------------------------------------------------------------- bad input


def test_bad_input_is_rejected_with_a_clear_message():
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    ren = cg.renderer("jax")
    with pytest.raises(cg.InputError, match="residuals that forward returned"):
        ren.vjp(np.zeros((1, 6, 8, 8)), np.zeros((1, 6, 8, 8)))
    with pytest.raises(cg.InputError, match="face 0 indexes"):
        ren.forward(v[None], f + len(v), cams)
    with pytest.raises(cg.InputError, match="face"):
        ren.forward(v[None], -f - 1, cams)
    with pytest.raises(cg.InputError, match="integer"):
        ren.forward(v[None], f.astype(float), cams)
    bad = v.copy()
    bad[7, 1] = np.nan
    with pytest.raises(cg.InputError, match="NaN.*vertex 7"):
        ren.forward(bad[None], f, cams)
    with pytest.raises(cg.InputError, match=r"\(B, Nv, 3\)"):
        ren.forward(v, f, cams)
    with pytest.raises(cg.InputError, match="Cameras"):
        ren.forward(v[None], f, "cube")
    with pytest.raises(cg.InputError, match="resolution"):
        cg.cube_rig(np.zeros(3), resolution=0)
    with pytest.raises(cg.InputError, match="resolution"):
        cg.Cameras(cams.rotations, cams.centers, (8, 6))  # images are square
    _, residuals = ren.forward(v[None], f, cams)
    with pytest.raises(cg.InputError, match="d_depth must have"):
        ren.vjp(residuals, np.zeros((1, 6, 8, 9)))
    with pytest.raises(cg.InputError, match="64-bit"):
        cg.renderer("jax", dtype="float64").forward(v[None], f, cams)
    with pytest.raises(cg.InputError, match="dtype"):
        cg.renderer("jax", dtype="float16")
    # Options are declared: unknown ones are refused, naming the accepted ones.
    with pytest.raises(cg.InputError, match="unknown setting 'tile'.*accepted: dtype, max_pairs"):
        cg.renderer("jax", tile=8)
    with pytest.raises(cg.InputError, match="'fragment_budget' is now called 'max_pairs'"):
        cg.renderer("jax", fragment_budget=2**18)
    with pytest.raises(cg.InputError, match="max_pairs"):
        cg.renderer("jax", max_pairs=0)
    with pytest.raises(cg.InputError, match="runs on"):
        cg.renderer("jax", device="tpu")
    if not any(d.platform == "gpu" for d in jax.devices()):
        with pytest.raises(cg.InputError, match="cuda|gpu|GPU"):
            cg.renderer("jax", device="cuda:0")


def test_the_renderer_keeps_no_arrays_of_an_evaluation():
    """Everything an evaluation's VJP needs travels in its residuals: after forwards and VJPs
    the renderer holds no array (only its settings and the compiled capacities per shape)."""
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    ren = cg.renderer("jax")
    before = {k: repr(x) for k, x in vars(ren._impl).items() if k != "_caps"}
    (depth, _), residuals = ren.forward(v[None], f, cams)
    ren.vjp(residuals, np.ones(depth.shape, np.float32))
    ren.face_ids(v[None], f, cams)
    for obj in (ren, ren._impl):
        assert not [k for k, x in vars(obj).items() if isinstance(x, jax.Array | np.ndarray)]
    assert {k: repr(x) for k, x in vars(ren._impl).items() if k != "_caps"} == before
    assert all(isinstance(k, tuple) and all(isinstance(n, int) for n in cap)
               for k, cap in ren._impl._caps.items())
