"""The JAX rasterizer's smooth-coverage record finder on the device
(cablegrad.renderers._jax_coverage): the records of the numpy reference, no image copied to
the host per forward, and its buffers grown when a call needs more room."""

from __future__ import annotations

import numpy as np
import pytest
from record_scenes import record_scenes

import cablegrad as cg
from cablegrad.testing import sphere_mesh

jax = pytest.importorskip("jax")


def _device_records(ids, depth, verts, faces, cams, dtype, finder=None):
    from cablegrad.renderers._coverage import SOFT_WIDTH
    from cablegrad.renderers._jax_coverage import RecordFinder

    B, V, H, W = ids.shape
    finder = finder or RecordFinder()
    got, (P, K) = finder(ids.reshape(B * V, H, W), depth.reshape(B * V, H, W),
                         jax.numpy.asarray(verts), np.asarray(faces), cams, SOFT_WIDTH,
                         jax.devices("cpu")[0], np.dtype(dtype))
    return [np.asarray(a)[:P, :K] if np.ndim(a) == 2 else np.asarray(a)[:P] if np.ndim(a) else
            np.asarray(a) for a in got], finder


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
def test_jax_records_equal_the_numpy_records(dtype):
    """The same soft pixels, and per pixel the same half-edges with the same signs, as the
    numpy reference; front to back in the same order except among records whose depths agree
    to rounding (XLA fuses a * b + c into one rounding where numpy rounds twice), an order
    that does not change the composite."""
    from cablegrad.renderers import _coverage

    with jax.enable_x64(dtype == "float64"):
        for vertices, faces, cams in record_scenes():
            ren = cg.renderer("jax", dtype=dtype)
            (depth, _), _ = ren.forward(vertices, faces, cams)
            ids = ren.face_ids(vertices, faces, cams)
            verts = np.asarray(vertices, dtype)
            want = _coverage.find_records(np.asarray(ids), np.asarray(depth), verts, faces,
                                          _coverage.edge_neighbours(faces), cams)
            got, _ = _device_records(ids, depth, verts, faces, cams, dtype)
            assert len(want) > 0
            for name in ("pixel", "image", "covered", "valid", "orientation"):
                i = want._fields.index(name)
                np.testing.assert_array_equal(got[i], getattr(want, name), err_msg=name)
            # Per pixel, the same records as a set (sorted rows of the five fields).
            fields = ("start", "end", "inner", "outer", "outer_sign")

            def rows(recs, names=fields, index=want._fields.index):
                table = np.stack([np.asarray(recs[index(n)], np.float64) for n in names], -1)
                return np.sort(table.view([("", np.float64)] * len(names)), axis=1)

            np.testing.assert_array_equal(rows(got), rows(list(want)))
            moved = (got[want._fields.index("start")] != want.start).any(1)
            assert moved.mean() < 0.01, moved.mean()  # only where depths tie


class _CountingNumpy:
    """numpy for the renderer modules, recording the size of every JAX array they convert to
    numpy (``asarray``, ``array``) or read with ``jax.device_get``."""

    def __init__(self, read):
        self._read = read

    def __getattr__(self, name):
        real = getattr(np, name)
        if name not in ("asarray", "array"):
            return real

        def convert(x, *args, **kwargs):
            if isinstance(x, jax.Array):
                self._read.append(x.size)
            return real(x, *args, **kwargs)

        return convert


def _jax_devices():
    """The CPU, and the first GPU where JAX has one (where ``transfer_guard`` itself sees
    copies to the host)."""
    params = ["cpu"]
    try:
        if jax.devices("gpu"):
            params.append("gpu")
    except RuntimeError:         # no GPU backend
        pass
    return params


@pytest.mark.parametrize("platform", _jax_devices())
def test_a_smooth_forward_and_vjp_copy_no_image_to_the_host(monkeypatch, platform):
    """With every input on the device, forward + VJP in smooth mode read nothing from the
    device but a few counts: no implicit copy to the host (``transfer_guard``; on a CPU device
    it sees none at all, so the renderer modules' numpy conversions and ``device_get`` calls
    are counted too: nothing of more than six elements, the record finder's counts and stage
    one's pair count)."""
    from cablegrad.renderers import _jax_coverage, _jax_raster_impl

    v, f = sphere_mesh(0.05, subdivisions=3)
    cams = cg.Cameras.concat([cg.look_at(e, (0.0, 0.0, 0.0), resolution=32, fov=40)
                              for e in [(0.2, 0.0, 0.0), (0.0, -0.15, 0.15)]])
    ren = cg.renderer("jax", coverage="smooth")
    device = jax.devices(platform)[0]
    verts = jax.device_put(np.asarray(v[None], np.float32), device)
    ones = jax.device_put(np.ones((1, 2, 32, 32), np.float32), device)
    ren.vjp(ren.forward(verts, f, cams)[1], ones, ones)  # compiled outside the check
    read: list[int] = []
    device_get = jax.device_get

    def counting_get(x):
        read.extend(int(np.size(a)) for a in jax.tree_util.tree_leaves(x))
        return device_get(x)

    for module in (_jax_coverage, _jax_raster_impl):
        monkeypatch.setattr(module, "np", _CountingNumpy(read))
    monkeypatch.setattr(jax, "device_get", counting_get)
    with jax.transfer_guard_device_to_host("disallow"):
        (depth, coverage), residuals = ren.forward(verts, f, cams)
        grad = ren.vjp(residuals, ones, ones)
    _jax_raster_impl.np.asarray(depth)  # the counter sees an image
    monkeypatch.undo()
    assert read[-1] == depth.size and read[:-1], read
    assert max(read[:-1]) <= 6, read
    assert depth.devices() == coverage.devices() == grad.devices() == {device}
    assert bool(((coverage > 0) & (coverage < 1)).any())
    assert bool(jax.numpy.isfinite(grad).all()) and float(jax.numpy.abs(grad).max()) > 0


@pytest.mark.slow
def test_the_finder_grows_its_buffers_and_gives_the_same_records():
    """Started with buffers far too small, the finder grows them and returns the records of a
    finder that had room from the start."""
    from cablegrad.renderers._jax_coverage import Capacities, RecordFinder

    vertices, faces, cams = next(record_scenes())
    ren = cg.renderer("jax")
    (depth, _), _ = ren.forward(vertices, faces, cams)
    ids = ren.face_ids(vertices, faces, cams)
    verts = np.asarray(vertices, np.float32)
    big, finder = _device_records(ids, depth, verts, faces, cams, "float32")
    small = RecordFinder()
    key = next(iter(finder._caps))
    small._caps[key] = Capacities(8, 1, 64, 16, 8, 1)
    grown, _ = _device_records(ids, depth, verts, faces, cams, "float32", small)
    assert small._caps[key] != Capacities(8, 1, 64, 16, 8, 1)
    for a, b in zip(big, grown, strict=True):
        np.testing.assert_array_equal(a, b)


def test_capacities_fit_the_counts_for_the_next_call():
    """The blind starting sizes are cut for the next call of the same shapes (the finder's work
    and the smooth forward's scale with them: 0.8 s against 27 ms for six 256 px views), but
    never below what the counts need, and a capacity near its count is kept."""
    from cablegrad.renderers._jax_coverage import Capacities

    caps = Capacities(32768, 64, 1 << 20, 1 << 18, 1 << 17, 16)
    counts = (1000, 3, 40000, 9000, 2100, 14)
    fitted = caps.fitted(counts)
    assert fitted == Capacities(2048, 16, 1 << 17, 1 << 15, 8192, 16)
    assert all(c >= n for c, n in zip(fitted, counts, strict=True))
    assert fitted.fitted(counts) == fitted          # stable: no recompilation after
