"""Depth rasterizer tests.

Tests taking `renderer_name` run on every registered renderer (the conftest parametrises them),
so the JAX renderer gets the same checks; the helpers below take a renderer name and a device.
Tests of the torch renderer's internals (stage two's gradcheck, chunking) are marked as such.
Expected values come from analytic depths or from `reference_depth`, an independent brute-force
numpy ray caster (Moller-Trumbore).
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from record_scenes import record_scenes

import cablegrad as cg
from cablegrad.errors import InputError
from cablegrad.frameworks import to_numpy
from cablegrad.plugin import registry
from cablegrad.testing import sphere_mesh
from cablegrad.testing.reference import ray_cast_depth

# --------------------------------------------------------------------------------------------
# helpers (renderer-agnostic)


def devices_for(renderer_name):
    """The devices a renderer can be tested on here."""
    cls = registry.lookup("renderers", renderer_name)
    found = ["cpu"]
    if "cuda" in cls.devices:
        try:
            import torch

            if torch.cuda.is_available():
                found.append("cuda")
        except ImportError:
            pass
    return found


@pytest.fixture(params=["cpu", "cuda"])
def device(request, renderer_name):
    if request.param not in devices_for(renderer_name):
        pytest.skip(f"{renderer_name} cannot run on {request.param} here")
    return request.param


def render(renderer_name, vertices, faces, cameras, device="cpu", **options):
    """Depth and mask as numpy (B, V, H, W), plus the pullback ``d_depth -> d_vertices`` of
    this evaluation (the renderer's vjp with its residuals)."""
    ren = cg.renderer(renderer_name, device=device, **options)
    (depth, mask), residuals = ren.forward(
        np.asarray(vertices)[None] if np.ndim(vertices) == 2 else vertices, faces, cameras)
    return (to_numpy(depth).astype(np.float64), to_numpy(mask),
            lambda d_depth: ren.vjp(residuals, d_depth))


def reference_depth(vertices, faces, cameras):
    """The conformance kit's brute-force ray caster (numpy, float64): depth, mask and each
    hit's distance to its triangle's edge (pixels whose margin is ~0 may go either way)."""
    return ray_cast_depth(vertices, faces, cameras)


def assert_matches_reference(depth, mask, vertices, faces, cameras, rtol=2e-5):
    ref, ref_mask, margin = reference_depth(vertices, faces, cameras)
    disputed = margin < 1e-4
    assert np.all((mask == ref_mask) | disputed), "coverage differs from the ray caster"
    both = mask & ref_mask & ~disputed
    assert both.any()
    np.testing.assert_allclose(depth[both], ref[both], rtol=rtol, atol=1e-7)
    assert np.all(depth[~mask] == 0)


def quad(center, normal, size, up=(0.0, 1.0, 0.0)):
    """A square of side `size` (two triangles) centred at `center`, facing `normal`."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, up)
    if np.linalg.norm(a) < 1e-9:
        a = np.cross(n, (1.0, 0.0, 0.0))
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = np.asarray(center, float)
    h = size / 2
    v = np.array([c - h * a - h * b, c + h * a - h * b, c + h * a + h * b, c - h * a + h * b])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def octahedron(center, radius):
    v = np.asarray(center, float) + radius * np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return v, f


# --------------------------------------------------------------------------------------------
# interior sphere, planes, near plane


def test_closed_sphere_from_centre(renderer_name, device):
    R = 0.05
    v, f = sphere_mesh(R, subdivisions=3)
    cams = cg.cube_rig(np.zeros(3), resolution=32)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    assert depth.shape == (1, 6, 32, 32) and mask.all()
    analytic = R / np.linalg.norm(cams.pixel_rays(), axis=-1)
    # The icosphere's vertices lie on the sphere and its faces inside it: along any ray the
    # surface is between the nearest face plane (distance n . v0 from the centre) and R.
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    plane_distance = np.abs(np.einsum("fk,fk->f", normal, tri[:, 0])) / np.linalg.norm(normal,
                                                                                        axis=1)
    lower = plane_distance.min() / R
    assert lower < 0.999  # the bound is not vacuous: level 3 sags by ~0.3%
    ratio = depth[0] / analytic[None]
    assert ratio.max() <= 1 + 1e-5 and ratio.min() >= lower * (1 - 1e-5)
    assert_matches_reference(depth[0], mask[0], v, f, cams)


def test_sphere_from_off_centre_point_matches_ray_caster(renderer_name, device):
    v, f = sphere_mesh(0.05, subdivisions=2)
    cams = cg.cube_rig([0.012, -0.02, 0.017], resolution=20)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    assert mask.all()
    assert_matches_reference(depth[0], mask[0], v, f, cams)


@pytest.mark.parametrize("view", range(6))
def test_fronto_parallel_plane(renderer_name, device, view):
    d = 0.37
    cams = cg.cube_rig([0.1, -0.2, 0.05], resolution=16)
    axis = cams.rotations[view, 2]
    v, f = quad(cams.centers[view] + d * axis, axis, 3.0)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    assert mask[0, view].all()
    np.testing.assert_allclose(depth[0, view], d, rtol=1e-6)
    opposite = view ^ 1  # views come in pairs +a, -a
    assert not mask[0, opposite].any()  # nothing behind the camera is drawn


def test_tilted_plane_analytic(renderer_name, device):
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=24, fov=60)
    # A plane through (0, 0, d) with unit normal tilted 35 degrees about the view's x axis.
    d, tilt = 0.5, np.radians(35)
    normal = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    v, f = quad([0.0, 0.0, d], normal, 4.0)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    assert mask.all()
    n_view = cams.rotations[0] @ normal
    offset = n_view @ cams.world_to_view(np.array([0.0, 0.0, d]))[0]
    analytic = offset / (cams.pixel_rays() @ n_view)
    np.testing.assert_allclose(depth[0, 0], analytic, rtol=2e-6)
    assert depth.min() < 0.45 and depth.max() > 0.6  # really tilted


def test_triangle_crossing_the_near_plane(renderer_name, device):
    # A plane steep enough that part of the image sees it nearer than z_near (uncovered there),
    # made of triangles with vertices far behind the camera.
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=24, fov=90, near=0.2)
    tilt = np.radians(70)
    normal = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    v, f = quad([0.0, 0.0, 0.3], normal, 20.0)
    assert (cams.world_to_view(v)[0, :, 2] < 0).any()  # some vertices behind the camera
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    n_view = cams.rotations[0] @ normal
    analytic = (n_view @ np.array([0.0, 0.0, 0.3])) / (cams.pixel_rays() @ n_view)
    expected = (analytic >= 0.2) & (analytic <= cams.far)
    assert expected.any() and not expected.all()
    assert np.array_equal(mask[0, 0], expected)
    np.testing.assert_allclose(depth[0, 0][expected], analytic[expected], rtol=2e-6)
    assert_matches_reference(depth[0], mask[0], v, f, cams)


def test_triangle_through_the_camera_centre_plane_matches_ray_caster(renderer_name, device):
    # Random triangles around an interior camera, many straddling z = 0 of some view.
    rng = np.random.default_rng(3)
    v = rng.normal(size=(60, 3)) * 0.3
    f = np.arange(60).reshape(20, 3)
    cams = cg.cube_rig(np.zeros(3), resolution=24, near=0.01)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    assert mask.any()
    assert_matches_reference(depth[0], mask[0], v, f, cams)


def test_no_back_face_culling(renderer_name, device):
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=8, fov=60)
    v, f = quad([0.0, 0.0, 0.4], (0.0, 0.0, 1.0), 2.0)
    d1, m1, _ = render(renderer_name, v, f, cams, device)
    d2, m2, _ = render(renderer_name, v, f[:, ::-1].copy(), cams, device)
    assert m1.all() and m2.all()
    np.testing.assert_array_equal(d1, d2)


def test_batch_renders_each_mesh(renderer_name, device):
    v, f = sphere_mesh(0.05, subdivisions=2)
    cams = cg.cube_rig([0.01, 0.0, 0.0], resolution=12)
    batch = np.stack([v, 1.3 * v, v + 0.01])
    depth, mask, _ = render(renderer_name, batch, f, cams, device)
    for b in range(3):
        d, m, _ = render(renderer_name, batch[b], f, cams, device)
        np.testing.assert_array_equal(mask[b], m[0])
        np.testing.assert_allclose(depth[b], d[0], rtol=1e-6)


# --------------------------------------------------------------------------------------------
# cube-map seams and orientation

# The OpenGL cube-map table (spec section "Cube Map Texture Selection"), written out
# independently of cablegrad.scene.cameras: direction -> (face, sc, tc, ma);
# s = (sc/|ma| + 1)/2 runs along the columns, t = (tc/|ma| + 1)/2 down the rows.
GL_TABLE = {
    "+x": lambda r: (-r[2], -r[1], r[0]), "-x": lambda r: (r[2], -r[1], -r[0]),
    "+y": lambda r: (r[0], r[2], r[1]), "-y": lambda r: (r[0], -r[2], -r[1]),
    "+z": lambda r: (r[0], -r[1], r[2]), "-z": lambda r: (-r[0], -r[1], -r[2]),
}


@pytest.mark.parametrize("direction", [(1, 0.5, -0.4), (-1, -0.3, 0.6), (0.2, 1, 0.5),
                                       (-0.6, -1, 0.3), (0.45, -0.55, 1), (0.3, 0.25, -1)])
def test_each_face_looks_where_the_opengl_table_says(renderer_name, device, direction):
    n = 32
    direction = np.asarray(direction, float)
    face = ("+" if direction[np.abs(direction).argmax()] > 0 else "-") + "xyz"[
        np.abs(direction).argmax()]
    center = np.array([0.02, -0.01, 0.03])
    v, f = octahedron(center + 0.5 * direction / np.linalg.norm(direction), 0.04)
    cams = cg.cube_rig(center, resolution=n)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    view = cams.names.index(face)
    assert mask[0, view].any()
    assert not np.delete(mask[0], view, axis=0).any()
    sc, tc, ma = GL_TABLE[face](direction)
    assert ma > 0
    expected = ((tc / ma + 1) / 2 * n, (sc / ma + 1) / 2 * n)  # (row, column), pixel units
    rows, cols = np.nonzero(mask[0, view])
    assert abs(rows.mean() + 0.5 - expected[0]) < 1.0 and abs(cols.mean() + 0.5 - expected[1]) < 1.0


def test_depth_continuous_across_cube_seams(renderer_name, device):
    # An off-centre camera inside a sphere: the surface distance varies smoothly with
    # direction, so the pixel pairs that face each other across a seam must see nearby points.
    n = 32
    v, f = sphere_mesh(0.05, subdivisions=4)
    cams = cg.cube_rig([0.015, -0.01, 0.02], resolution=n)
    depth, mask, _ = render(renderer_name, v, f, cams, device)
    assert mask.all()
    rays = cams.world_rays()
    points = depth[0][..., None] * rays + cams.centers[:, None, None]  # (V, H, W, 3)
    dirs = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    border = np.zeros((n, n), bool)
    border[[0, -1], :] = border[:, [0, -1]] = True
    # Largest step between neighbouring pixels inside one face sets the scale.
    inner_step = max(np.linalg.norm(np.diff(points, axis=1), axis=-1).max(),
                     np.linalg.norm(np.diff(points, axis=2), axis=-1).max())
    pairs = 0
    for a in range(6):
        for b in range(6):
            if a == b or np.allclose(cams.rotations[a, 2], -cams.rotations[b, 2]):
                continue
            da, db = dirs[a][border], dirs[b][border]
            pa, pb = points[a][border], points[b][border]
            cos = da @ db.T
            nearest = cos.argmax(1)
            close = cos[np.arange(len(da)), nearest] > np.cos(1.5 * 2 / n)  # across the seam
            assert close.sum() >= n - 2
            gap = np.linalg.norm(pa[close] - pb[nearest[close]], axis=-1)
            assert gap.max() <= 1.5 * inner_step
            pairs += close.sum()
    assert pairs >= 24 * (n - 2)


def test_look_at_camera_is_not_mirrored(renderer_name, device):
    # A physical camera at +z looking at the origin with y up sees world +x on the right.
    cams = cg.look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], resolution=32, fov=40)
    assert np.linalg.det(cams.rotations[0]) < 0
    v, f = octahedron([0.15, 0.1, 0.0], 0.03)
    _, mask, _ = render(renderer_name, v, f, cams, device)
    rows, cols = np.nonzero(mask[0, 0])
    assert cols.min() > 16 and rows.max() < 16  # right half, upper half


# --------------------------------------------------------------------------------------------
# gradients


def test_scaling_about_the_camera(renderer_name, device):
    # z(s) = s z for vertices c + s (x - c): the vjp of weights w gives sum w z = g . (x - c).
    v, f = sphere_mesh(0.05, center=(0.003, -0.002, 0.001), subdivisions=3)
    center = np.array([0.01, 0.005, -0.004])
    cams = cg.cube_rig(center, resolution=16)
    depth, mask, pullback = render(renderer_name, v, f, cams, device)
    w = np.random.default_rng(0).uniform(0.5, 1.5, size=depth.shape).astype(np.float32)
    g = to_numpy(pullback(w)).astype(np.float64)
    assert g.shape == (1, len(v), 3)
    np.testing.assert_allclose((g[0] * (v - center)).sum(), (w * depth).sum(), rtol=1e-4)


@pytest.mark.parametrize("view", [0, 3, 5])
def test_translating_a_plane_along_the_view_axis(renderer_name, device, view):
    cams = cg.cube_rig([0.1, 0.0, -0.1], resolution=12)
    axis = cams.rotations[view, 2]
    # Fronto-parallel: dz/dt = 1 on every pixel. Tilted: dz/dt = n_z / (n . r) in view space.
    for normal_view in ([0.0, 0.0, 1.0], [0.3, -0.2, 1.0]):
        n_view = np.asarray(normal_view) / np.linalg.norm(normal_view)
        normal = cams.rotations[view].T @ n_view
        v, f = quad(cams.centers[view] + 0.4 * axis, normal, 5.0)
        depth, mask, pullback = render(renderer_name, v, f, cams, device)
        assert mask[0, view].all()
        for i, j in [(0, 0), (5, 7), (11, 3)]:
            w = np.zeros(depth.shape, np.float32)
            w[0, view, i, j] = 1
            g = to_numpy(pullback(w)).astype(np.float64)
            expected = n_view[2] / (cams.pixel_rays()[i, j] @ n_view)
            np.testing.assert_allclose((g[0] @ axis).sum(), expected, rtol=1e-4)


def _float64(renderer_name):
    """JAX renders float64 only inside its scoped 64-bit mode; PyTorch needs nothing."""
    if renderer_name == "jax":
        import jax

        return jax.enable_x64(True)
    return contextlib.nullcontext()


def _finite_difference_check(renderer_name, device, v, f, cams, interior_only):
    with _float64(renderer_name):
        _finite_difference_check_float64(renderer_name, device, v, f, cams, interior_only)


def _finite_difference_check_float64(renderer_name, device, v, f, cams, interior_only):
    depth, mask, pullback = render(renderer_name, v, f, cams, device, dtype="float64")
    keep = mask.copy()
    if interior_only:  # drop pixels next to a silhouette (their winner may change)
        pad = np.pad(mask, ((0, 0), (0, 0), (1, 1), (1, 1)))
        n = mask.shape[-1]
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                keep &= pad[:, :, 1 + di:1 + di + n, 1 + dj:1 + dj + n]
    rng = np.random.default_rng(1)
    w = np.where(keep, rng.normal(size=depth.shape), 0.0)
    g = to_numpy(pullback(w))
    u = rng.normal(size=v.shape)
    eps = 1e-7
    dp, _, _ = render(renderer_name, v + eps * u, f, cams, device, dtype="float64")
    dm, _, _ = render(renderer_name, v - eps * u, f, cams, device, dtype="float64")
    fd = (w * (dp - dm)).sum() / (2 * eps)
    np.testing.assert_allclose((g[0] * u).sum(), fd, rtol=1e-5)


def test_finite_differences_of_the_whole_renderer(renderer_name, device):
    v, f = sphere_mesh(0.05, center=(0.01, -0.005, 0.3), subdivisions=2)
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=20, fov=30)
    _finite_difference_check(renderer_name, device, v, f, cams, interior_only=True)


def test_finite_differences_interior_rig(renderer_name, device):
    v, f = sphere_mesh(0.05, subdivisions=2)
    v = v * np.array([1.0, 0.8, 1.2])
    cams = cg.cube_rig([0.005, 0.01, -0.01], resolution=10)
    _finite_difference_check(renderer_name, device, v, f, cams, interior_only=False)


# --------------------------------------------------------------------------------------------
# bad input


def test_rejects_bad_faces(renderer_name):
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    ren = cg.renderer(renderer_name)
    for bad in (f + len(v), f - len(v), f[:, :2], f.astype(np.float64) + 0.5):
        with pytest.raises(cg.InputError, match="face"):
            ren.forward(v[None], bad, cams)


def test_rejects_bad_vertices(renderer_name):
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    ren = cg.renderer(renderer_name)
    for bad_value in (np.nan, np.inf):
        vb = v.copy()
        vb[7, 1] = bad_value
        with pytest.raises(cg.InputError, match="NaN or inf"):
            ren.forward(vb[None], f, cams)
    with pytest.raises(cg.InputError, match=r"\(B, Nv, 3\)"):
        ren.forward(v, f, cams)
    with pytest.raises(cg.InputError, match=r"\(B, Nv, 3\)"):
        ren.forward(v[None, :, :2], f, cams)


def test_rejects_bad_cameras_and_images(renderer_name):
    v, f = sphere_mesh(0.05, subdivisions=1)
    ren = cg.renderer(renderer_name)
    with pytest.raises(cg.InputError, match="Cameras"):
        ren.forward(v[None], f, {"resolution": 8})
    # Images are square by construction; zero-size or non-square resolutions never get here.
    for bad in (0, -4, (16, 8), 8.5):
        with pytest.raises(cg.InputError, match="resolution"):
            cg.cube_rig(np.zeros(3), resolution=bad)


def test_rejects_bad_vjp_input(renderer_name):
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    ren = cg.renderer(renderer_name)
    # Not residuals of a forward (the old call vjp(d_depth) is the likely mistake).
    for not_residuals in (None, np.zeros((1, 6, 8, 8))):
        with pytest.raises(cg.InputError, match="residuals that forward returned"):
            ren.vjp(not_residuals, np.zeros((1, 6, 8, 8)))
    _, residuals = ren.forward(v[None], f, cams)
    with pytest.raises(cg.InputError, match="shape"):
        ren.vjp(residuals, np.zeros((1, 6, 8, 9)))


def test_empty_mesh_renders_nothing(renderer_name):
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    ren = cg.renderer(renderer_name)
    (depth, mask), residuals = ren.forward(np.zeros((2, 3, 3)), np.zeros((0, 3), np.int64), cams)
    assert to_numpy(depth).shape == (2, 6, 8, 8) and not to_numpy(mask).any()
    assert np.all(to_numpy(ren.vjp(residuals, np.ones((2, 6, 8, 8)))) == 0)
    ids = to_numpy(ren.face_ids(np.zeros((2, 3, 3)), np.zeros((0, 3), np.int64), cams))
    assert ids.shape == (2, 6, 8, 8) and np.all(ids == -1)


# --------------------------------------------------------------------------------------------
# options


def test_options_are_declared_and_checked(renderer_name):
    ren = cg.renderer(renderer_name, dtype="float32", max_pairs=1000)
    assert (ren.options.dtype, ren.options.max_pairs) == ("float32", 1000)
    assert cg.renderer(renderer_name).options.max_pairs is None  # the backend's default
    with pytest.raises(cg.InputError, match=r"unknown setting 'colour'.*accepted: dtype, "
                                            r"max_pairs"):
        cg.renderer(renderer_name, colour=True)
    # The JAX renderer's old name of the same concept gets a hint.
    with pytest.raises(cg.InputError, match="'fragment_budget' is now called 'max_pairs'"):
        cg.renderer(renderer_name, fragment_budget=256)
    for bad in (0, -5, 2.5, True):
        with pytest.raises(cg.InputError, match="max_pairs"):
            cg.renderer(renderer_name, max_pairs=bad)
    with pytest.raises(cg.InputError, match="dtype.*float32.*float64"):
        cg.renderer(renderer_name, dtype="float16")


# --------------------------------------------------------------------------------------------
# statelessness: evaluations in flight


def test_two_forwards_in_flight_give_their_own_vjps(renderer_name, device):
    # Two evaluations with different meshes, batch sizes, rigs, view counts and resolutions;
    # their VJPs, taken in reverse order and repeated, equal those of fresh single forwards.
    v, f = sphere_mesh(0.05, subdivisions=2)
    rng = np.random.default_rng(7)
    v1 = (v * (1 + 0.05 * rng.random((len(v), 1))))[None]
    v2 = np.stack([v * 1.2 + [0.01, 0.0, 0.0], v * 0.9])
    cams1 = cg.cube_rig([0.004, -0.003, 0.002], resolution=12)
    cams2 = cg.look_at([0.0, 0.0, -0.2], [0.0, 0.0, 0.0], resolution=20, fov=40)
    g1 = rng.normal(size=(1, 6, 12, 12)).astype(np.float32)
    g2 = rng.normal(size=(2, 1, 20, 20)).astype(np.float32)

    def fresh(vertices, cams, g):
        ren = cg.renderer(renderer_name, device=device)
        (depth, mask), residuals = ren.forward(vertices, f, cams)
        return to_numpy(depth), to_numpy(mask), to_numpy(ren.vjp(residuals, g))

    ren = cg.renderer(renderer_name, device=device)
    (depth1, mask1), r1 = ren.forward(v1, f, cams1)
    (depth2, mask2), r2 = ren.forward(v2, f, cams2)
    d_v2 = to_numpy(ren.vjp(r2, g2))
    d_v1 = to_numpy(ren.vjp(r1, g1))
    d_v1_again = to_numpy(ren.vjp(r1, g1))
    for (depth, mask, d_v), args in (((depth1, mask1, d_v1), (v1, cams1, g1)),
                                     ((depth2, mask2, d_v2), (v2, cams2, g2))):
        ref_depth, ref_mask, ref_d_v = fresh(*args)
        assert to_numpy(mask).any() and np.abs(ref_d_v).max() > 0
        np.testing.assert_array_equal(to_numpy(depth), ref_depth)
        np.testing.assert_array_equal(to_numpy(mask), ref_mask)
        assert_same_vjp(d_v, ref_d_v, device)
    assert_same_vjp(d_v1_again, d_v1, device)

    # Visibility of one rig with the instance that rendered the other.
    ids = to_numpy(ren.face_ids(v1, f, cams1))
    assert ids.shape == (1, 6, 12, 12) and np.array_equal(ids >= 0, to_numpy(mask1))


# --------------------------------------------------------------------------------------------
# torch renderer internals


def test_torch_stage_two_gradcheck():
    torch = pytest.importorskip("torch")
    from cablegrad.renderers import _torch_raster_impl as impl

    v, f = sphere_mesh(0.05, center=(0.004, 0.0, -0.003), subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=6)
    vt = torch.tensor(v[None], dtype=torch.float64, requires_grad=True)
    ft = torch.tensor(f)
    ids = impl.winning_faces(impl.gather_triangles(impl.to_view(vt.detach(), cams), ft), cams)
    assert (ids >= 0).all()

    def stage_two(x):
        return impl.depth_from_faces(impl.to_view(x, cams), ft, ids, cams)

    assert torch.autograd.gradcheck(stage_two, (vt,), eps=1e-7, atol=1e-9, rtol=1e-6)


def test_torch_chunking_does_not_change_the_image():
    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.cube_rig([0.01, 0.0, 0.0], resolution=40)
    d1, m1, _ = render("torch", v, f, cams)
    d2, m2, _ = render("torch", v, f, cams, max_pairs=500)  # ~hundreds of chunks
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(d1, d2)


def test_torch_keeps_a_callers_graph():
    torch = pytest.importorskip("torch")
    v, f = sphere_mesh(0.05, subdivisions=2)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    vt = torch.tensor(v[None], dtype=torch.float32, requires_grad=True)
    ren = cg.renderer("torch")
    (depth, mask), residuals = ren.forward(vt, f, cams)
    assert depth.requires_grad
    g = ren.vjp(residuals, np.ones(tuple(depth.shape), np.float32))  # keeps the caller's graph
    depth.sum().backward()
    torch.testing.assert_close(vt.grad, g)


def test_torch_chunking_does_not_change_smooth_images():
    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.look_at((0.0, 0.02, 0.25), (0.0, 0.0, 0.0), resolution=40, fov=40)
    d1, m1, _ = render("torch", v, f, cams, coverage="smooth")
    d2, m2, _ = render("torch", v, f, cams, coverage="smooth", max_pairs=300)
    assert ((m1 > 0) & (m1 < 1)).any()
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(d1, d2)


def _assert_records_equal_the_reference(scenes, dtype):
    """For each ``(vertices, faces, cameras)``, the torch finder's records equal the numpy
    reference's, bit for bit."""
    import torch

    from cablegrad.renderers import _coverage
    from cablegrad.renderers import _torch_raster_impl as impl

    for vertices, faces, cams in scenes:
        ren = cg.renderer("torch", dtype=dtype)
        (depth, mask), _ = ren.forward(vertices, faces, cams)
        ids = to_numpy(ren.face_ids(vertices, faces, cams))
        verts = np.asarray(vertices, np.float32 if dtype == "float32" else np.float64)
        want = _coverage.find_records(ids, to_numpy(depth), verts, faces,
                                      _coverage.edge_neighbours(faces), cams)
        images = depth.shape[0] * depth.shape[1]
        got = impl.find_records(mask.reshape(images, *mask.shape[2:]),
                                depth.reshape(images, *depth.shape[2:]),
                                torch.as_tensor(verts), torch.as_tensor(faces),
                                impl.SilhouetteEdges.of(faces, "cpu"), cams,
                                _coverage.SOFT_WIDTH,
                                torch.as_tensor(ids).reshape(images, *ids.shape[2:]))
        assert len(want) > 0
        for name, a, b in zip(want._fields, want, got, strict=True):
            np.testing.assert_array_equal(to_numpy(b), a, err_msg=name)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_torch_smooth_records_equal_the_numpy_records(dtype):
    """The torch port of find_records makes the choices of the numpy reference, bit for bit."""
    pytest.importorskip("torch")

    _assert_records_equal_the_reference(record_scenes(), dtype)


def _band_scenes():
    """Scenes for the row bands of the torch finder (each row's candidate pixels cut to the
    band along its half-edge, on the outer side): edges exactly horizontal and vertical in
    the image (an axis-aligned quad and octahedron seen head-on), nearly horizontal ones,
    random triangles at random resolutions, and the benchmark's outside views of an
    icosphere at 256 px."""
    rng = np.random.default_rng(11)
    v, f = quad([0.0, 0.0, 0.5], (0.0, 0.0, -1.0), 0.3)
    v2, f2 = octahedron([0.0, 0.0, 0.6], 0.2)
    head_on = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=33, fov=60)
    yield np.concatenate([v, v2])[None], np.concatenate([f, f2 + 4]), head_on
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1e-7], [0.0, -1e-7, 1.0]])
    yield (v @ tilt.T)[None], f, head_on  # edges a hair off the horizontal
    for _ in range(3):
        tris = rng.normal(size=(60, 3)) * 0.2
        cams = cg.cube_rig(rng.normal(size=3) * 0.05, resolution=int(rng.integers(16, 65)),
                           near=0.05)
        yield tris[None], np.arange(60).reshape(20, 3), cams
    s, fs = sphere_mesh(0.05, subdivisions=4)
    eyes = [(0.2, 0.0, 0.0), (0.0, 0.0, 0.2), (-0.14, 0.1, 0.1)]
    yield s[None], fs, cg.Cameras.concat([cg.look_at(e, (0.0, 0.0, 0.0), resolution=256, fov=40)
                                          for e in eyes])


def test_torch_smooth_records_with_row_bands_equal_the_numpy_records():
    """Cutting each box row to its band keeps every record of the whole box, bit for bit."""
    pytest.importorskip("torch")

    _assert_records_equal_the_reference(_band_scenes(), "float32")


def test_torch_keys_name_the_nearest_triangle_or_a_spare_plane():
    torch = pytest.importorskip("torch")
    from cablegrad.renderers import _torch_raster_impl as impl

    # A small quad in front of a large one; the large one beyond the far plane in the first
    # mesh of the batch and within it in the second.
    near_quad, f = quad([0.0, 0.0, 0.5], (0.0, 0.0, 1.0), 0.4)
    far_quad, _ = quad([0.0, 0.0, 3.0], (0.0, 0.0, 1.0), 12.0)
    v = np.stack([np.concatenate([near_quad, far_quad]),
                  np.concatenate([near_quad, far_quad * [1.0, 1.0, 0.5]])])
    faces = np.concatenate([f, f + 4])
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=60, far=2.0)
    vt = torch.tensor(v, dtype=torch.float32)
    corners = impl.corner_columns(impl.to_view(vt, cams), torch.tensor(faces))
    keys = impl.nearest_keys(corners, 2, cams)
    covered, index = impl.decode_keys(keys.reshape(2, -1), cams)
    F = len(faces)
    index = index.long()
    face = index - torch.arange(2)[:, None] * F
    assert covered[0].any() and not covered[0].all() and covered[1].all()
    assert ((face[0][covered[0]] == 0) | (face[0][covered[0]] == 1)).all()
    assert set(face[1].unique().tolist()) == {0, 1, 2, 3}
    # Uncovered pixels (the far quad beyond the far plane) name spare planes past the real
    # ones, several of them.
    spare = index[0][~covered[0]]
    assert ((spare >= 2 * F) & (spare < 2 * F + 256)).all() and spare.unique().numel() > 1
    depth, mask, _ = render("torch", v, faces, cams)
    assert np.array_equal(mask[:, 0], to_numpy(covered).reshape(2, 16, 16))
    assert np.all(depth[~mask] == 0)


def test_torch_face_cache_follows_changes_to_the_faces():
    torch = pytest.importorskip("torch")
    v, f = sphere_mesh(0.05, subdivisions=1)
    cams = cg.cube_rig(np.zeros(3), resolution=8)
    for smooth in ("hard", "smooth"):
        ren = cg.renderer("torch", coverage=smooth)
        ft = torch.tensor(f)
        ren.forward(v[None], ft, cams)
        ft[0, 0] = len(v)  # in place: the next render checks the faces again
        with pytest.raises(InputError, match="face 0 indexes"):
            ren.forward(v[None], ft, cams)
        fn = f.copy()
        (d1, _), _ = ren.forward(v[None], fn, cams)
        fn[:] = fn[::-1]  # the same triangles in another order: same images
        (d2, _), _ = ren.forward(v[None], fn, cams)
        np.testing.assert_array_equal(to_numpy(d1), to_numpy(d2))
        fn[0, 0] = -1
        with pytest.raises(InputError, match="face"):
            ren.forward(v[None], fn, cams)


def test_torch_bit_select_equals_where():
    torch = pytest.importorskip("torch")
    from cablegrad.renderers import _torch_raster_impl as impl

    rng = np.random.default_rng(0)
    for dtype in (torch.float32, torch.float64, torch.int32, torch.int64):
        x = torch.tensor(rng.normal(size=1000) * 10).to(dtype)
        y = torch.tensor(rng.normal(size=1000) * 10).to(dtype)
        if dtype.is_floating_point:
            x[:4] = torch.tensor([float("nan"), float("inf"), -0.0, float("-inf")])
        condition = torch.tensor(rng.random(1000) < 0.5)
        got, want = impl._where(condition, x, y), torch.where(condition, x, y)
        assert torch.equal(got.view(torch.uint8), want.view(torch.uint8))


@pytest.mark.skipif("not __import__('torch').cuda.is_available()")
def test_torch_cuda_matches_cpu():
    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.cube_rig([0.01, 0.0, 0.0], resolution=32)
    d1, m1, pullback1 = render("torch", v, f, cams, "cpu")
    d2, m2, pullback2 = render("torch", v, f, cams, "cuda")
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_allclose(d1, d2, rtol=1e-6)
    w = np.ones(d1.shape, np.float32)
    g1, g2 = to_numpy(pullback1(w)), to_numpy(pullback2(w))
    # Components that cancel to ~0 differ by float32 summation order: compare against the scale.
    np.testing.assert_allclose(g1, g2, rtol=1e-4, atol=1e-5 * np.abs(g1).max())


# --------------------------------------------------------------------------------------------
# snapshots


def test_shaded_snapshot_of_a_scene(tmp_path, renderer_name):
    from cablegrad.scene.shading import ROBOT_COLOR, render_scene, write_png
    from cablegrad.testing import beam_scene

    scene = beam_scene()
    ren = cg.renderer(renderer_name)
    image = render_scene(ren, scene, resolution=64)
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    white = (image == 255).all(-1)
    assert white.any() and not white.all()
    # Robot pixels carry the robot's hue (orange: red > green > blue).
    orange = (image[..., 0] > image[..., 1]) & (image[..., 1] > image[..., 2])
    assert orange.sum() > 20
    assert ROBOT_COLOR[0] > ROBOT_COLOR[1] > ROBOT_COLOR[2]
    path = write_png(tmp_path / "snap" / "beam.png", image)
    import imageio.v3 as iio

    np.testing.assert_array_equal(iio.imread(path), image)


def test_shade_lights_faces_by_their_angle():
    cams = cg.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], resolution=16, fov=40)
    flat, f = quad([0.0, 0.0, 0.5], (0.0, 0.0, 1.0), 2.0)
    tilted, _ = quad([0.0, 0.0, 0.5], (0.0, 0.8, 0.6), 2.0)
    ren = cg.renderer("torch")
    bright = ren.shade(flat, f, cams, face_colors=(1.0, 1.0, 1.0))
    dim = ren.shade(tilted, f, cams, face_colors=(1.0, 1.0, 1.0))
    assert bright.shape == (1, 16, 16, 3)
    assert bright[0, 8, 8, 0] > dim[0, 8, 8, 0] > 0.25 * 255


def assert_same_vjp(actual, desired, device):
    """Bitwise on CPU; on CUDA the scatter-add of per-pixel gradients into vertices runs in no
    fixed order (atomics), so two equal VJPs differ in float32 rounding."""
    if device == "cpu":
        np.testing.assert_array_equal(actual, desired)
    else:
        np.testing.assert_allclose(actual, desired, rtol=1e-5, atol=1e-6 * np.abs(desired).max())
