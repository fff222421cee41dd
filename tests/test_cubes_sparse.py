"""Tests for the sparse form of marching_cubes_static (``capacity=K``).

References, none written here: the dense form (``max_triangles=T``, every cell classified and
compacted over the whole volume; itself checked against scikit-image in test_isosurface.py)
for the equality tests, and float64 central finite differences for the gradients.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from diffshade.iso import cubes_sparse as iso
from diffshade.iso.cubes import (
    CapacityWarning,
    SparseTriangles,
    marching_cubes_static,
    signed_volume,
    surface_area,
)

SHAPE = (11, 13, 10)  # not a multiple of the 4^3 blocks: border blocks are partial
# one capacity for every test below (compiled once per form and option set): above the 783 to
# 1131 triangles of their fields, and what capacity="auto" gives for field(6) at 0.1
CAP = 1280


def field(seed, *, nan=0.0, ties=False, shape=SHAPE):
    g = gaussian_filter(np.random.default_rng(seed).standard_normal(shape), 1.3)
    g = g / g.std()
    if ties:  # many samples exactly at the level 0 (and equal neighbours)
        g = np.round(g * 2) / 2
    if nan:
        g[np.random.default_rng(seed + 100).random(shape) < nan] = np.nan
    return g


def canon(verts, normals=None):
    """Triangles (n, 3, 3) (with their normals) as a sorted array of rotation-canonical rows."""
    v = np.round(np.asarray(verts, np.float64), 9)
    rows = v if normals is None else np.concatenate(
        [v, np.round(np.asarray(normals, np.float64), 9)], axis=2)
    out = []
    for t in rows:
        r = [tuple(x) for x in t]
        k = min(range(3), key=lambda i: r[i][:3])
        out.append(sum(r[k:] + r[:k], ()))
    return sorted(out)


def held(res):
    ok = np.asarray(res.valid)
    return np.asarray(res.vertices)[ok], np.asarray(res.normals)[ok]


def area_and_volume(v, lev, method, mask, **kw):
    r = marching_cubes_static(v, lev, method=method, mask=mask, **kw)
    return surface_area(r) + 0.3 * signed_volume(r)


_grad = {
    form: jax.jit(jax.value_and_grad(area_and_volume, argnums=(0, 1)),
                  static_argnames=("method", form))
    for form in ("capacity", "max_triangles")
}


@pytest.mark.parametrize("method", ["lewiner", "lorensen", "asymptotic"])
def test_sparse_equals_dense(method):
    """The same triangles (as sets, with their normals), the same total area and (lewiner)
    the same gradient of area + volume w.r.t. the volume and the level as the dense form, on
    a volume with NaN samples, many samples exactly at the level, and a mask."""
    vol = field(1, nan=0.02, ties=True)
    mask = np.random.default_rng(7).random(SHAPE) < 0.8
    lev = 0.0
    dense = marching_cubes_static(vol, lev, max_triangles=CAP, method=method, mask=mask)
    sparse = marching_cubes_static(vol, lev, capacity=CAP, method=method, mask=mask)
    assert isinstance(sparse, SparseTriangles)
    assert not bool(dense.overflow) and not bool(sparse.overflow)
    n = int(dense.count)
    assert n > 200
    assert int(sparse.count) == int(sparse.total) == n == int(sparse.valid.sum())
    assert bool(sparse.valid[:n].all()) and not bool(sparse.valid[n:].any())
    assert canon(*held(sparse)) == canon(*held(dense))
    # each slot's cell: the dense form's triangles of that cell lie in it
    cells = np.asarray(sparse.cell)[:n]
    assert (np.asarray(sparse.cell)[n:] == -1).all()
    ijk = np.stack(np.unravel_index(cells, tuple(s - 1 for s in SHAPE)), 1)
    v = held(sparse)[0]
    assert (v >= ijk[:, None, :] - 1e-12).all() and (v <= ijk[:, None, :] + 1 + 1e-12).all()
    assert abs(float(sparse.surface_area()) - float(surface_area(dense))) < 1e-10
    assert abs(float(sparse.signed_volume()) - float(signed_volume(dense))) < 1e-10
    if method != "lewiner":  # the gradient (same code for every method): lewiner's
        return
    (vs, (gs_v, gs_l)) = _grad["capacity"](jnp.asarray(vol), lev, method, mask, capacity=CAP)
    (vd, (gd_v, gd_l)) = _grad["max_triangles"](jnp.asarray(vol), lev, method, mask,
                                                max_triangles=CAP)
    assert abs(float(vs) - float(vd)) < 1e-10
    assert np.all(np.isfinite(np.asarray(gs_v)))
    np.testing.assert_allclose(np.asarray(gs_v), np.asarray(gd_v), rtol=0, atol=1e-10)
    assert abs(float(gs_l) - float(gd_l)) < 1e-10
    # no gradient reaches a NaN sample
    assert (np.asarray(gs_v)[np.isnan(vol)] == 0).all()


def test_ascent_winding_and_to_numpy():
    """Reference: the dense form's (descent) triangles with their corners in reverse order,
    the documented meaning of "ascent"."""
    vol = field(4)
    d = marching_cubes_static(vol, 0.1, max_triangles=CAP)
    s = marching_cubes_static(vol, 0.1, capacity=CAP, gradient_direction="ascent")
    dv, dn = held(d)
    assert canon(*held(s)) == canon(dv[:, ::-1], dn[:, ::-1]) != canon(dv, dn)
    arr = s.to_numpy()
    assert arr.shape == (int(s.count), 3, 3)
    np.testing.assert_array_equal(arr, held(s)[0])
    # the dense result has the same methods
    np.testing.assert_array_equal(d.to_numpy(), held(d)[0])
    assert float(d.surface_area()) == float(surface_area(d))
    assert float(d.signed_volume()) == float(signed_volume(d)) != 0
    assert abs(float(s.signed_volume()) + float(d.signed_volume())) < 1e-10


def test_sparse_under_vmap():
    """A batch of volumes: the sparse form's areas under vmap equal the dense form's, called
    on each volume alone."""
    vols = np.stack([field(s) for s in (10, 11)])
    sa = jax.vmap(lambda v: marching_cubes_static(v, 0.1, capacity=CAP).surface_area())(vols)
    da = [float(marching_cubes_static(v, 0.1, max_triangles=CAP).surface_area()) for v in vols]
    np.testing.assert_allclose(np.asarray(sa), da, rtol=0, atol=1e-10)
    assert min(da) > 1


def test_overflow_is_flagged_and_never_silent():
    """K below the number of triangles: overflow, a warning off-jit, the first K slots hold
    triangles of the dense result, to_numpy refuses."""
    vol = field(5)
    dense = marching_cubes_static(vol, 0.1, max_triangles=CAP)
    n = int(dense.count)
    k = n // 3
    with pytest.warns(CapacityWarning, match="capacity"):
        over = marching_cubes_static(vol, 0.1, capacity=k)
    assert bool(over.overflow) and int(over.total) == n and int(over.count) == k
    assert bool(over.valid.all())
    full = set(canon(*held(dense)))
    assert set(canon(*held(over))) <= full
    with pytest.raises(ValueError, match="incomplete"):
        over.to_numpy()
    assert over.to_numpy(allow_overflow=True).shape == (k, 3, 3)
    with warnings.catch_warnings():  # enough slots: no warning
        warnings.simplefilter("error")
        assert not bool(marching_cubes_static(vol, 0.1, capacity=CAP).overflow)


def test_auto_capacity_and_empty_surface():
    vol = field(6)
    dense = marching_cubes_static(vol, 0.1, max_triangles=CAP)
    auto = marching_cubes_static(vol, 0.1, capacity="auto")
    # a quarter octave above the count: 1131 -> 1280
    assert not bool(auto.overflow) and int(dense.count) <= auto.capacity < 1.25 * int(dense.count)
    # the count behind "auto" bounds the total also where many cells have an interior test
    # (white noise); reference: the dense form's count
    rough = np.full(SHAPE, -1.0)
    rough[2:9, 2:9, 2:9] = np.random.default_rng(9).standard_normal((7, 7, 7))
    n = int(marching_cubes_static(rough, 0.0, max_triangles=CAP).count)
    bound = iso._sparse_count(jnp.asarray(rough), jnp.asarray(0.0), None, method="lewiner")
    assert int(bound) >= n > 300
    assert canon(*held(auto)) == canon(*held(dense))
    # a surface in one corner block only, and none at all
    small = np.full(SHAPE, -1.0)
    small[9:, 11:, 8:] = 1.0
    d = marching_cubes_static(small, 0.0, max_triangles=CAP)
    s = marching_cubes_static(small, 0.0, capacity=CAP)
    assert int(s.count) == int(d.count) > 0 and canon(*held(s)) == canon(*held(d))
    none = marching_cubes_static(np.full(SHAPE, -1.0), 0.0, capacity=CAP)
    assert int(none.count) == 0 and not bool(none.overflow) and none.to_numpy().shape == (0, 3, 3)
    with pytest.raises(ValueError, match="auto"):
        jax.jit(lambda v: marching_cubes_static(v, 0.1, capacity="auto"))(jnp.asarray(vol))


def test_gradient_matches_finite_differences():
    """Reference: float64 central differences of area + 0.3 volume w.r.t. the level and the
    samples nearest the level (steps small enough to keep the triangulation)."""
    vol = field(8)
    lev = 0.12
    everywhere = np.ones(SHAPE, bool)  # the mask that keeps every cell (as no mask)

    def f(v, lv):
        return _grad["capacity"](jnp.asarray(v), lv, "lewiner", everywhere, capacity=CAP)

    _, (gv, gl) = f(vol, lev)
    assert not bool(marching_cubes_static(vol, lev, capacity=CAP).overflow)
    h = 1e-6
    fd_l = (float(f(vol, lev + h)[0]) - float(f(vol, lev - h)[0])) / (2 * h)
    assert float(gl) == pytest.approx(fd_l, rel=1e-5, abs=1e-7)
    gv = np.asarray(gv)
    near = np.argsort(np.abs(vol - lev).reshape(-1))[:10]
    for i in near:
        e = np.zeros(vol.size)
        e[i] = h
        e = e.reshape(vol.shape)
        fd = (float(f(vol + e, lev)[0]) - float(f(vol - e, lev)[0])) / (2 * h)
        assert gv.reshape(-1)[i] == pytest.approx(fd, rel=1e-5, abs=1e-7)
    assert np.abs(gv).max() > 0


def test_fewer_cell_slots_when_the_cells_fit():
    """The geometry runs on 5/8 of the K cell slots when the crossed cells fit there, else on
    all K (public calls do so from K = 8192; here from 1024, the same code, so that the
    dense reference at CAP is reused): both give the dense form's triangles, area, volume
    and total. Fields: a smooth one (1104 triangles on about 550 cells: the 800 slots) and
    isolated maxima on every second sample (1080 cells of one triangle each: all 1280)."""
    spikes = np.full(SHAPE, -1.0)
    spikes[::2, ::2, ::2] = 1.0
    assert iso._cell_ladder(CAP, 1024) == (800, CAP)
    for vol, lev, n in ((field(4), 0.1, 1104), (spikes, 0.0, 10 * 12 * 9)):
        dense = marching_cubes_static(vol, lev, max_triangles=CAP)
        sparse = iso._sparse_impl(jnp.asarray(vol), jnp.asarray(lev), jnp.ones(3), None,
                                  cap=CAP, ascent=False, method="lewiner", ladder_min=1024)
        assert int(dense.count) == int(sparse.count) == int(sparse.total) == n
        assert not bool(dense.overflow) and not bool(sparse.overflow)
        assert canon(*held(sparse)) == canon(*held(dense))
        assert abs(float(sparse.surface_area()) - float(dense.surface_area())) < 1e-10
        assert abs(float(sparse.signed_volume()) - float(dense.signed_volume())) < 1e-10


@pytest.mark.parametrize("kwargs, match", [
    (dict(), "one of"),
    (dict(max_triangles=10, capacity=10), "one of"),
    (dict(capacity=0), "capacity"),
    (dict(capacity=True), "capacity"),
    (dict(capacity="many"), "capacity"),
    (dict(capacity=2.5), "capacity"),
])
def test_bad_capacity_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        marching_cubes_static(np.zeros((3, 3, 3)), 0.0, **kwargs)
