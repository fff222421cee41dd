"""Tests of the chunked contour drivers (diffshade.iso.chunks).

References (none written here): the unchunked ``find_contours`` / ``find_contours_multi``
(``chunk=None``; equality: the same arrays with ``np.array_equal``, in the same order) and
scikit-image's ``find_contours``; for ``marching_squares(..., chunk=)``, the unchunked sparse
``marching_squares(field, level, capacity=K)`` (every slot equal) and, for the gradients of
``resegment``, JAX's autodiff of the unchunked sparse form (itself tested against float64
finite differences and the dense form in test_marching_squares_sparse.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.measure
from scipy import ndimage

import diffshade as ds
from diffshade.iso import chunks

RNG = np.random.default_rng(20261215)


def assert_same(got, ref):
    """Same list of polylines: same length, same order, bit-identical arrays."""
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        assert a.dtype == b.dtype == np.float64 and a.shape == b.shape
        assert np.array_equal(a, b, equal_nan=True)


def fields(rng, shape):
    """Smooth noise, noise rounded to halves (samples tied with the level 0.5 / 0, plateaus,
    saddles through samples), a small-integer field and white noise with NaN / inf holes."""
    s = ndimage.gaussian_filter(rng.normal(size=shape), 2.0, mode="wrap")
    ties = np.round(2 * rng.normal(size=shape)) / 2
    ints = rng.integers(0, 3, shape).astype(float)
    holes = rng.normal(size=shape)
    holes[rng.random(shape) < 0.05] = np.nan
    holes[rng.random(shape) < 0.02] = np.inf
    holes[rng.random(shape) < 0.02] = -np.inf
    return [(s, 0.0), (ties, 0.5), (ties, 0.0), (ints, 1.0), (holes, 0.1)]


# each saddle rule once and each orientation once: the orientation only reverses finished
# polylines (after the stitching that the saddle rule shapes), so the other two pairings of the
# 2 x 2 product run no code these two do not
@pytest.mark.parametrize(("fully_connected", "positive_orientation"),
                         [("low", "low"), ("high", "high")])
def test_chunked_equals_unchunked(fully_connected, positive_orientation):
    rng = np.random.default_rng([20261215, fully_connected == "low", positive_orientation == "low"])
    n_cases = 0
    for s, shape in enumerate([(15, 19), (24, 11), (2, 9), (9, 2)]):
        mask = rng.random(shape) > 0.07
        for k, (f, level) in enumerate(fields(rng, shape)):
            kw = dict(mask=mask if (s + k) % 2 else None, ties=("below", "above")[k % 2])
            ref = ds.find_contours(f, level, fully_connected, positive_orientation, chunk=None,
                                   **kw)
            n_cases += len(ref) > 0
            # blocks of 1 cell (every saddle and loop crosses a boundary) to several
            for n in (1, 3, 8):
                got = ds.find_contours(f, level, fully_connected, positive_orientation, chunk=n,
                                       **kw)
                assert_same(got, ref)
    assert n_cases >= 15  # most cases have contours


def test_chunked_equals_skimage_and_crosses_blocks():
    """Closed loops and saddles across block boundaries: ovals of Cassini (one loop, two
    loops, the lemniscate's figure eight through its saddle) and smooth noise."""
    y, x = np.mgrid[-1.5:1.5:61j, -2:2:77j]
    cass = (x * x + y * y) ** 2 - 2 * (x * x - y * y)  # a = 1: levels -1 < b^4 - 1 < ..
    noise = ndimage.gaussian_filter(RNG.normal(size=(64, 80)), 3.0, mode="wrap")
    crossing = 0
    for f, levels in [(cass, [-0.5, 0.0, 0.7]), (noise, [-0.02, 0.0, 0.03])]:
        for level in levels:
            ref = skimage.measure.find_contours(f, level)
            for n in (4, 16, 33):
                got = ds.find_contours(f, level, chunk=n)
                assert_same(got, ref)
            for ln in ref:  # the setup must put closed loops across several bands of 4 rows
                if np.array_equal(ln[0], ln[-1]) and np.ptp(ln[:, 0]) > 8:
                    crossing += 1
    assert crossing >= 4


def test_multi_levels_default_level_and_dtypes():
    f = ndimage.gaussian_filter(RNG.normal(size=(37, 45)), 1.5)
    levels = np.linspace(-0.2, 0.2, 5)
    ref = ds.find_contours_multi(f, levels, chunk=None)
    for n in (3, 10):
        for a, b in zip(ds.find_contours_multi(f, levels, chunk=n), ref, strict=True):
            assert_same(a, b)
    # default level (nanmin + nanmax) / 2 in the image's dtype, computed band by band
    g = (10 * f).astype(np.float32)
    g[3, 4] = np.nan
    for img in (g, np.round(10 * f).astype(np.int64), f > 0.05):
        assert_same(ds.find_contours(img, chunk=4), skimage.measure.find_contours(img))
    assert ds.find_contours(np.full((9, 9), np.nan), chunk=2) == []


def test_memmap_input(tmp_path):
    f = ndimage.gaussian_filter(RNG.normal(size=(50, 60)), 2.0).astype(np.float32)
    mask = RNG.random(f.shape) > 0.03
    np.save(tmp_path / "f.npy", f)
    np.save(tmp_path / "m.npy", mask)
    fm = np.load(tmp_path / "f.npy", mmap_mode="r")
    mm = np.load(tmp_path / "m.npy", mmap_mode="r")
    ref = skimage.measure.find_contours(f, 0.0, mask=mask)
    assert_same(ds.find_contours(fm, 0.0, mask=mm, chunk=16), ref)
    assert_same(ds.find_contours(fm, None, "high", "high", mask=mm, chunk=7),
                skimage.measure.find_contours(f, None, "high", "high", mask=mask))


def test_auto_chunk(monkeypatch):
    f = ndimage.gaussian_filter(RNG.normal(size=(40, 40)), 2.0)
    calls = []
    real = chunks.find_contours_chunked

    def spy(*a, **k):
        calls.append(k["chunk"])
        return real(*a, **k)

    monkeypatch.setattr(chunks, "find_contours_chunked", spy)
    ref = ds.find_contours(f, 0.0, chunk=None)
    assert_same(ds.find_contours(f, 0.0), ref)  # small: not chunked
    assert calls == []
    monkeypatch.setattr(chunks, "AUTO_SAMPLES", 1000)
    monkeypatch.setattr(chunks, "AUTO_CHUNK", 8)
    assert_same(ds.find_contours(f, 0.0), ref)
    assert calls == [8]


def test_chunk_errors():
    f = np.zeros((5, 5))
    for bad in (0, -3, True, 2.5, "big"):
        with pytest.raises(ValueError, match="`chunk`"):
            ds.find_contours(f, 0.5, chunk=bad)
    with pytest.raises(ValueError, match="`chunk`"):
        ds.marching_squares(f, 0.5, capacity="auto", chunk=24)  # not a multiple of 16
    with pytest.raises(ValueError, match="`capacity`"):
        ds.marching_squares(f, 0.5, chunk=16)
    with pytest.raises(ValueError, match="traced"):
        jax.jit(lambda g: ds.marching_squares(g, 0.5, capacity=16, chunk=16).total)(f)


# --------------------------------------------------------------------------------------------
# marching_squares(..., chunk=) and resegment: one field shape (49, 40) and bands of 16 and
# 32 rows (band shapes (17, 40) and (33, 40)) to keep the compilations few

SLOTS = ("start_row", "start_col", "end_row", "end_col", "cell_row", "cell_col", "valid",
         "total", "overflow")


def ms_field(rng, dtype=np.float64):
    f = ndimage.gaussian_filter(rng.normal(size=(49, 40)), 1.5, mode="wrap")
    f[rng.random(f.shape) < 0.02] = np.nan
    f[5, :] = 0.0  # a row of samples at the level (ties)
    f[16, 3:9] = 0.0  # ... and on the first band boundary
    return f.astype(dtype)


def ms_case():
    """The field (NaN holes, ties) and mask every test below uses (shared compilations)."""
    rng = np.random.default_rng(7)
    f = ms_field(rng)
    return f, rng.random(f.shape) > 0.05


def assert_slots(got, ref):
    for name in SLOTS:  # every slot, same order, same bits
        a, b = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name


def test_marching_squares_chunked_equals_unchunked():
    f, mask = ms_case()
    ref = ds.marching_squares(jnp.asarray(f), 0.0, capacity="auto", mask=mask)
    assert int(ref.total) > 100
    for n in (16, 32):  # bands of 17 x 40 and 33 x 40 samples (the last one 17 x 40)
        assert_slots(ds.marching_squares(f, 0.0, capacity="auto", chunk=n, mask=mask), ref)
    # several levels (a leading L axis), from a JAX field: level by level as the scalar calls
    lv = np.array([-0.05, 0.0, 0.1])
    got = ds.marching_squares(jnp.asarray(f), lv, capacity="auto", chunk=16, mask=mask)
    assert got.valid.shape[0] == 3
    got = {name: np.asarray(getattr(got, name)) for name in SLOTS}  # host arrays: no indexing
    for i, level in enumerate(lv):                                   # ops to compile
        one = ds.marching_squares(jnp.asarray(f), level, capacity="auto", mask=mask)
        v, v1 = got["valid"][i], np.asarray(one.valid)
        assert int(got["total"][i]) == int(one.total) == v.sum() == v1.sum()
        for name in SLOTS[:6]:
            assert np.array_equal(got[name][i][v], np.asarray(getattr(one, name))[v1]), name


def test_marching_squares_chunked_overflow():
    f, mask = ms_case()
    total = int(ds.marching_squares(f, 0.0, capacity="auto", chunk=16, mask=mask).total)
    K = total // 2
    with pytest.warns(ds.iso.squares.CapacityWarning):
        got = ds.marching_squares(f, 0.0, capacity=K, chunk=16, mask=mask)
    assert bool(got.overflow) and int(got.total) == total
    # the first K segments of the unchunked list, as the unchunked call with K slots keeps them
    ref = ds.marching_squares(jnp.asarray(f), 0.0, capacity="auto", mask=mask)
    for name in SLOTS[:7]:
        assert np.array_equal(np.asarray(getattr(got, name)),
                              np.asarray(getattr(ref, name))[:K]), name


def test_resegment_gradients():
    f, mask = ms_case()
    fj = jnp.asarray(f)
    level = 0.0  # a row of samples at the level: ties and zero-length segments included
    segs = ds.marching_squares(f, level, capacity="auto", chunk=16, mask=mask)
    K = segs.capacity

    def chunked(g, lv):
        return ds.resegment(g, lv, segs).total_length()

    def unchunked(g, lv):  # reference: autodiff of the unchunked sparse form
        return ds.marching_squares(g, lv, capacity=K, mask=mask).total_length()

    # each value_and_grad compiled whole (eagerly, every primitive of the backward pass would
    # compile on its own)
    v1, (gf1, gl1) = jax.jit(jax.value_and_grad(chunked, argnums=(0, 1)))(fj, level)
    v0, (gf0, gl0) = jax.jit(jax.value_and_grad(unchunked, argnums=(0, 1)))(fj, level)
    assert abs(float(v1 - v0)) <= 1e-12 * float(v0)
    assert float(v0) == float(segs.total_length())
    np.testing.assert_allclose(np.asarray(gf1), np.asarray(gf0), rtol=0, atol=1e-12)
    assert abs(float(gl1 - gl0)) <= 1e-12 * abs(float(gl0))
    # resegment of the same field and level reproduces the slots
    assert_slots(jax.jit(lambda g, lv: ds.resegment(g, lv, segs))(fj, level), segs)


def test_resegment_errors():
    f = jnp.zeros((5, 5))
    z, zi = jnp.zeros(16), jnp.full(16, -1, jnp.int32)
    segs = ds.SparseSegments(start_row=z, start_col=z, end_row=z, end_col=z, cell_row=zi,
                             cell_col=zi, valid=z > 0, total=jnp.int32(0),
                             overflow=jnp.bool_(False))
    with pytest.raises(TypeError, match="`segments`"):
        ds.resegment(f, 0.5, segs.start)
    with pytest.raises(ValueError, match="`level`"):
        ds.resegment(f, jnp.zeros(3), segs)


def test_auto_chunks_memory_maps_from_a_lower_size(tmp_path, monkeypatch):
    """chunk="auto" chunks a memory map from AUTO_MAPPED_SAMPLES (4096^2) on, an in-memory
    array only above AUTO_SAMPLES (8192^2); the output is the unchunked one."""
    assert chunks.AUTO_MAPPED_SAMPLES == 4096**2 and chunks.AUTO_SAMPLES == 8192**2
    assert chunks.resolve_chunk("auto", (4096, 4096), True) == chunks.AUTO_CHUNK
    assert chunks.resolve_chunk("auto", (4096, 4095), True) is None
    assert chunks.resolve_chunk("auto", (8192, 8192), False) is None
    f = ndimage.gaussian_filter(RNG.normal(size=(40, 40)), 2.0)
    np.save(tmp_path / "f.npy", f)
    fm = np.load(tmp_path / "f.npy", mmap_mode="r")
    calls = []
    real = chunks.find_contours_chunked

    def spy(*a, **k):
        calls.append(k["chunk"])
        return real(*a, **k)

    monkeypatch.setattr(chunks, "find_contours_chunked", spy)
    monkeypatch.setattr(chunks, "AUTO_MAPPED_SAMPLES", 1600)
    monkeypatch.setattr(chunks, "AUTO_CHUNK", 8)
    ref = ds.find_contours(f, 0.0, chunk=None)
    assert_same(ds.find_contours(f, 0.0), ref)  # in memory: not chunked
    assert calls == []
    assert_same(ds.find_contours(fm, 0.0), ref)  # the map: chunked
    assert_same(ds.find_contours(fm[:, :], None), ds.find_contours(f, None, chunk=None))
    assert calls == [8, 8]
