"""Tests of the sparse form ``marching_squares(field, level, capacity=K)``.

Reference: the dense form ``marching_squares(field, level)`` (itself tested against
scikit-image, contourpy and finite differences in test_contours.py).  The sparse form must give
the same segments (as sets: the two forms order them differently), the same vertices and the
same gradients with respect to the field and the level, for every option, and must flag every
segment it could not keep.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

import diffshade as ds
from diffshade.iso import squares as sq

RNG = np.random.default_rng(20261214)


def seg_set(arr: np.ndarray, decimals: int = 12) -> list[tuple]:
    """Segments ``(n, 2, 2)`` as a sorted list of rounded tuples (a multiset)."""
    return sorted(map(tuple, np.round(np.asarray(arr).reshape(-1, 4), decimals)))


def smooth(shape, sigma=2.0, rng=RNG):
    return ndimage.gaussian_filter(rng.normal(size=shape), sigma, mode="wrap")


def nasty_field(shape, rng=RNG):
    """Smooth field with NaN / inf holes, values tied to the level 0 and equal neighbours."""
    f = smooth(shape, 1.5, rng)
    f[rng.random(shape) < 0.03] = np.nan
    f[rng.random(shape) < 0.01] = np.inf
    f[rng.random(shape) < 0.04] = 0.0  # corners exactly at the level
    f[:, 3] = f[:, 4]  # a == b on horizontal edges
    return f


def weighted_vertices(s):
    """An order-independent smooth function of the vertices of the valid segments."""
    w = (jnp.sin(1.3 * s.start_row + 0.7 * s.start_col)
         + jnp.cos(0.9 * s.end_row - 0.4 * s.end_col) * s.end_row)
    return jnp.sum(jnp.where(s.valid, w, 0.0))


def dense(f, lv, **kw):
    return ds.marching_squares(jnp.asarray(f), lv, **kw)


def sparse(f, lv, capacity=1024, **kw):
    return ds.marching_squares(jnp.asarray(f), lv, capacity=capacity, **kw)


SHAPE = (33, 29)  # one shape for most tests: every compiled form is reused


def both_losses(s):
    return jnp.stack([s.total_length(), weighted_vertices(s)])


@pytest.mark.parametrize("saddle", ["asymptotic", "mean", "low", "high"])
def test_sparse_equals_dense(saddle):
    """Segments as sets, cells, counts; gradients of the total length and of a weighted sum of
    the vertices w.r.t. the field and the level; NaN, inf, ties, masks, equal neighbours."""
    f = jnp.asarray(nasty_field(SHAPE))
    mask = jnp.asarray(RNG.random(SHAPE) > 0.08)
    lv = jnp.asarray(0.05)
    # midpoints only move vertices: once is enough (the topology is the same as for "linear")
    for interpolation in ("linear", "midpoint") if saddle == "asymptotic" else ("linear",):
        kw = dict(saddle=saddle, interpolation=interpolation, mask=mask)
        for level in (lv, jnp.asarray(0.0)):
            d = dense(f, level, **kw)
            s = sparse(f, level, **kw)
            assert not bool(s.overflow)
            assert int(s.total) == int(s.count()) == int(d.count())
            assert seg_set(s.to_numpy()) == seg_set(d.to_numpy()), interpolation
            v = np.asarray(s.valid)
            cells = sorted(zip(np.asarray(s.cell_row)[v], np.asarray(s.cell_col)[v], strict=True))
            rr, cc, _ = np.nonzero(np.asarray(d.valid))
            assert cells == sorted(zip(rr, cc, strict=True))
            assert np.all(np.asarray(s.cell_row)[~v] == -1)
            assert np.all(np.asarray(s.start_row)[~v] == 0) and np.all(np.asarray(s.end_col)[~v] == 0)

        def loss(x, level, cap, kw=kw):
            return both_losses(ds.marching_squares(x, level, capacity=cap, **kw))

        jd = jax.jacrev(loss, argnums=(0, 1))(f, lv, None)
        js = jax.jit(jax.jacrev(loss, argnums=(0, 1)), static_argnums=2)(f, lv, 1024)
        np.testing.assert_allclose(loss(f, lv, 1024), loss(f, lv, None), rtol=0, atol=1e-10)
        for a, b in zip(js, jd, strict=True):
            assert np.all(np.isfinite(np.asarray(a)))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
        if interpolation == "linear":  # the comparison is not vacuous
            assert np.abs(np.asarray(jd[0])).max() > 0.1 and np.abs(np.asarray(jd[1])).max() > 0.1


def test_sparse_borders_tiles_and_chunks():
    """Sizes that are not multiples of the tile, and several loop steps (small tiles and chunks
    through the private entry point)."""
    for shape in [(18, 49)]:  # 2 x 4 tiles, the last row and column of tiles partial
        f = smooth(shape, 1.0)
        f[0, 0] = np.nan
        assert seg_set(sparse(f, 0.1).to_numpy()) == seg_set(dense(f, 0.1).to_numpy()), shape
    f = nasty_field(SHAPE)
    d = dense(f, 0.1)
    for T, C in [(3, 5)]:  # 11 x 10 tiles, partial in both directions; 22 loop steps
        s = sq._ms_sparse_jit(jnp.asarray(f), jnp.asarray(0.1), None, capacity=1024,
                              interpolation="linear", saddle="asymptotic", tie_above=True,
                              T=T, C=C)
        assert int(s.total) == int(d.count()), (T, C)
        assert seg_set(s.to_numpy()) == seg_set(d.to_numpy()), (T, C)


def test_sparse_screening_keeps_nan_tiles_and_ties():
    f = np.full(SHAPE, np.nan)
    f[5:9, 20:24] = [[1, 1, 1, 1], [1, -1, -1, 1], [1, -1, 0, 1], [1, 1, 1, 1]]
    f[30, :] = 0.0  # a row exactly at the level (ABOVE), the rest NaN: nothing crosses
    f[31, :] = -1.0
    for lv in (0.0, -1.0, 1.0, 0.5):
        d, s = dense(f, lv), sparse(f, lv)
        assert int(s.total) == int(d.count())
        assert seg_set(s.to_numpy()) == seg_set(d.to_numpy()), lv
    # a level that no sample reaches, NaN level, constant field
    assert int(sparse(f, 5.0).total) == 0
    assert int(sparse(f, np.nan).total) == 0
    assert int(sparse(np.zeros(SHAPE), 0.0).total) == 0


def test_overflow_is_flagged_and_nothing_is_dropped_silently():
    f = smooth(SHAPE, 2.0)
    d = dense(f, 0.0)
    n = int(d.count())
    full = seg_set(d.to_numpy())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        exact = sparse(f, 0.0, capacity=n)
    assert not bool(exact.overflow) and int(exact.total) == n
    assert seg_set(exact.to_numpy()) == full
    for cap in (n - 1,):
        with pytest.warns(sq.CapacityWarning, match=f"{n} segments but capacity={cap}"):
            s = sparse(f, 0.0, capacity=cap)
        assert bool(s.overflow) and int(s.total) == n and int(s.count()) == cap
        kept = seg_set(s.to_numpy(allow_overflow=True))
        assert len(kept) == cap and set(kept) <= set(full)
        with pytest.raises(ValueError, match="incomplete"):
            s.to_numpy()
    # under jit: no warning, the flag says it
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = jax.jit(lambda x: ds.marching_squares(x, 0.0, capacity=n // 3))(jnp.asarray(f))
    assert bool(s.overflow) and int(s.total) == n and int(s.count()) == n // 3
    kept = seg_set(s.to_numpy(allow_overflow=True))
    assert len(kept) == n // 3 and set(kept) <= set(full)


def test_auto_capacity_levels_and_errors():
    f = smooth(SHAPE, 2.0)
    levels = jnp.asarray([-0.1, 0.0, 0.2])
    s = sparse(f, levels, capacity="auto")
    counts = [int(dense(f, float(lv)).count()) for lv in levels]
    assert s.valid.shape[0] == 3 and s.capacity >= max(counts)
    assert s.capacity == 1 << max(counts).bit_length() or s.capacity == max(counts)
    assert [int(x) for x in s.total] == counts and not np.any(np.asarray(s.overflow))
    for k, lv in enumerate(levels):
        one = jax.tree.map(lambda x, k=k: x[k], s)
        assert seg_set(one.to_numpy()) == seg_set(dense(f, lv).to_numpy())
    np.testing.assert_allclose(
        s.total_length(), [dense(f, float(lv)).total_length() for lv in levels], atol=1e-10)
    np.testing.assert_array_equal(s.count(), counts)
    assert s.start.shape == (3, s.capacity, 2) and s.end.shape == (3, s.capacity, 2)
    with pytest.raises(ValueError, match="one level"):
        s.to_numpy()
    with pytest.raises(ValueError, match="auto"):
        jax.jit(lambda x: ds.marching_squares(x, 0.0, capacity="auto"))(jnp.asarray(f))
    for bad in (0, -3, 2.5, True, "big"):
        with pytest.raises(ValueError, match="capacity"):
            sparse(f, 0.0, capacity=bad)
    # empty grids
    e = sparse(np.zeros((1, 9)), 0.0, capacity=8)
    assert e.valid.shape == (8,) and int(e.total) == 0 and e.to_numpy().shape == (0, 2, 2)
    # dtype follows the field
    s32 = ds.marching_squares(jnp.asarray(f, jnp.float32), 0.0, capacity=1024)
    assert s32.start_row.dtype == jnp.float32 and int(s32.total) == counts[1]
    assert isinstance(s32, ds.SparseSegments)


def test_sparse_under_jit_equals_eager():
    f = jnp.asarray(smooth(SHAPE, 1.5))
    fn = jax.jit(lambda x, lv: ds.marching_squares(x, lv, capacity=1024))
    a, b = fn(f, 0.1), ds.marching_squares(f, 0.1, capacity=1024)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    # the level is a traced argument: a second level does not recompile into a wrong result
    assert seg_set(fn(f, -0.2).to_numpy()) == seg_set(dense(f, -0.2).to_numpy())


_values = st.sampled_from([-1.0, -0.5, 0.0, 0.0, 0.5, 1.0, 2.0])


@settings(max_examples=30)
@given(st.lists(_values, min_size=20, max_size=20), st.sampled_from([0.0, 0.5, -0.5]))
def test_gradients_finite_at_degenerate_places(vals, level):
    """Samples equal to the level and equal neighbours (a == b on an edge) everywhere."""
    f = jnp.asarray(np.asarray(vals).reshape(4, 5))
    lv = jnp.asarray(level)
    gs = _sparse_grad(f, lv)
    gd = _dense_grad(f, lv)
    for a, b in zip(gs, gd, strict=True):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)


def _loss(x, level, cap):
    s = ds.marching_squares(x, level, capacity=cap)
    return s.total_length() + weighted_vertices(s)


_sparse_grad = jax.jit(jax.grad(functools.partial(_loss, cap=32), argnums=(0, 1)))
_dense_grad = jax.jit(jax.grad(functools.partial(_loss, cap=None), argnums=(0, 1)))
