"""Tests of diffshade.contours.

References (none written here): scikit-image's find_contours (polylines, order, orientation),
contourpy (the "mean" saddle rule), dense sampling of the bilinear interpolant with
scipy.ndimage.label (saddle topology), closed forms (implicit curves, linear interpolation on
edges), float64 central finite differences (gradients), matplotlib's LightSource (hill shading).
"""

from __future__ import annotations

import contourpy
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.measure
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib import cbook
from scipy import ndimage

import diffshade.iso as dc
from diffshade.iso import find_contours, find_contours_multi, marching_squares

RNG = np.random.default_rng(20261213)


def smooth_field(rng, shape, sigma):
    return ndimage.gaussian_filter(rng.normal(size=shape), sigma, mode="wrap")


def dem() -> np.ndarray:
    return np.asarray(cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"], np.float64)


def assert_same_polylines(ours, ref, tol=1e-9):
    """Same count, same order, same vertices (to tol), same orientation."""
    assert len(ours) == len(ref), (len(ours), len(ref))
    for k, (a, b) in enumerate(zip(ours, ref, strict=True)):
        assert a.shape == b.shape, (k, a.shape, b.shape)
        np.testing.assert_allclose(a, b, atol=tol, rtol=0, err_msg=f"polyline {k}")


def directed_segment_set(lines, decimals=9):
    out = set()
    for ln in lines:
        p = np.round(np.asarray(ln, float), decimals) + 0.0
        out |= {(tuple(a), tuple(b)) for a, b in zip(p[:-1], p[1:], strict=True) if (a != b).any()}
    return out


def segment_set(lines, decimals=9):
    """Undirected segments of polylines, as a set of rounded point pairs (connectivity)."""
    out = set()
    for ln in lines:
        p = np.round(np.asarray(ln, float), decimals) + 0.0
        for a, b in zip(p[:-1], p[1:], strict=True):
            if (a != b).any():
                out.add(tuple(sorted([tuple(a), tuple(b)])))
    return out


# --------------------------------------------------------------------------------------------
# scikit-image equivalence
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fully_connected", ["low", "high"])
@pytest.mark.parametrize("positive_orientation", ["low", "high"])
def test_matches_skimage_random_smooth_fields(fully_connected, positive_orientation):
    rng = np.random.default_rng(1)
    for trial in range(40):
        H, W = rng.integers(2, 70, 2)
        f = smooth_field(rng, (H, W), rng.uniform(0.7, 5))
        if trial % 2:
            f = f.astype(np.float32)
        level = float(np.quantile(f, rng.uniform(0.05, 0.95)))
        level = np.nextafter(level, np.inf)  # not equal to a sample
        ref = skimage.measure.find_contours(f, level, fully_connected, positive_orientation)
        ours = find_contours(f, level, fully_connected=fully_connected,
                             positive_orientation=positive_orientation)
        assert_same_polylines(ours, ref)


def test_matches_skimage_with_masks_and_nan():
    rng = np.random.default_rng(2)
    for trial in range(30):
        H, W = rng.integers(3, 60, 2)
        f = smooth_field(rng, (H, W), 2.0)
        mask = rng.random((H, W)) > 0.08 if trial % 2 else None
        if trial % 3 == 0:
            f[rng.random((H, W)) < 0.05] = np.nan
        ref = skimage.measure.find_contours(f, 0.01, mask=mask)
        assert_same_polylines(find_contours(f, 0.01, mask=mask), ref)


def test_matches_skimage_on_dem_many_levels():
    z = dem()
    levels = np.arange(300.5, 1070, 37.0)  # half-integers: no sample equals a level
    multi = find_contours_multi(z, levels)
    assert len(multi) == len(levels)
    for lv, ours in zip(levels, multi, strict=True):
        assert_same_polylines(ours, skimage.measure.find_contours(z, lv))


def test_ties_below_reproduces_skimage_when_samples_equal_the_level():
    # integer fields: many samples equal the level, many zero-length and non-manifold joins
    rng = np.random.default_rng(3)
    for _ in range(60):
        H, W = rng.integers(2, 16, 2)
        f = rng.integers(0, 4, (H, W)).astype(float)
        lv = float(rng.integers(0, 4))
        for fc in ("low", "high"):
            ref = skimage.measure.find_contours(f, lv, fc)
            assert_same_polylines(find_contours(f, lv, fully_connected=fc, ties="below"), ref)
    z = dem()
    for lv in (500.0, 700.0, 850.0):  # DEM at integer levels: exact ties
        ref = skimage.measure.find_contours(z, lv)
        assert_same_polylines(find_contours(z, lv, ties="below"), ref)


def test_ties_above_is_skimage_of_the_mirrored_field():
    # f >= l  <=>  -f <= -l: counting ties as above on f is scikit-image (ties below) on -f,
    # with the roles of low/high swapped
    rng = np.random.default_rng(4)
    for _ in range(30):
        H, W = rng.integers(2, 14, 2)
        f = rng.integers(0, 4, (H, W)).astype(float)
        lv = float(rng.integers(0, 4))
        for fc, other in (("low", "high"), ("high", "low")):
            ref = skimage.measure.find_contours(-f, -lv, other, "high")
            ours = find_contours(f, lv, fully_connected=fc, ties="above")
            # same directed segments and the same number of polylines (the start point of
            # a closed one and the list order follow the scan, which the mirror changes)
            assert len(ours) == len(ref)
            assert directed_segment_set(ours) == directed_segment_set(ref)


@pytest.mark.parametrize("shape", [(40, 40), (31, 57)])
def test_implicit_curves_closed_and_match_skimage(shape):
    H, W = shape
    r, c = np.mgrid[0:H, 0:W].astype(float)
    circle = (r - H / 2 + 0.3) ** 2 + (c - W / 2 - 0.2) ** 2 - (min(H, W) / 3) ** 2
    x, y = (c - W / 2) / (W / 5), (r - H / 2) / (H / 5)
    a = 1.0
    for f, expected in ((circle, 1), (((x**2 + y**2 + a**2) ** 2 - 4 * a**2 * x**2 - 0.9**4), 2),
                        (((x**2 + y**2 + a**2) ** 2 - 4 * a**2 * x**2 - 1.2**4), 1)):
        ours = find_contours(f, 0.0)
        assert len(ours) == expected
        assert all(np.array_equal(ln[0], ln[-1]) for ln in ours)
        assert_same_polylines(ours, skimage.measure.find_contours(f, 0.0))


# --------------------------------------------------------------------------------------------
# marching_squares (JAX) against the same references
# --------------------------------------------------------------------------------------------


def ms_segments(segs: dc.Segments, decimals=9):
    s = segs.to_numpy()
    return segment_set([pair for pair in s])


@pytest.mark.parametrize("saddle", ["low", "high"])
def test_marching_squares_segments_match_skimage(saddle):
    rng = np.random.default_rng(5)
    f = smooth_field(rng, (48, 37), 1.2)
    ref = skimage.measure.find_contours(f, 0.05, saddle)
    segs = marching_squares(jnp.asarray(f), 0.05, saddle=saddle)
    assert ms_segments(segs) == segment_set(ref)
    # directed too: skimage's polylines run with low values on the left, as our segments
    assert directed_segment_set(list(segs.to_numpy())) == directed_segment_set(ref)


def test_compact_segments_match_skimage_and_flag_overflow():
    rng = np.random.default_rng(12)
    f = smooth_field(rng, (30, 35), 1.5)
    ref = skimage.measure.find_contours(f, 0.02)
    n_ref = sum(len(ln) - 1 for ln in ref)  # no sample equals the level: no empty segments
    fn = jax.jit(lambda x, cap: dc.compact_segments(marching_squares(x, 0.02), cap),
                 static_argnums=1)
    c = fn(jnp.asarray(f), n_ref + 7)
    assert int(c.count) == n_ref and not bool(c.overflow)
    pairs = np.stack([np.asarray(c.start), np.asarray(c.end)], axis=1)[:n_ref]
    assert directed_segment_set(list(pairs)) == directed_segment_set(ref)
    assert not np.asarray(c.start)[n_ref:].any()
    small = fn(jnp.asarray(f), n_ref - 1)
    assert bool(small.overflow) and int(small.count) == n_ref - 1


def test_find_contours_and_marching_squares_agree_for_all_saddle_rules():
    rng = np.random.default_rng(6)
    f = rng.normal(size=(30, 41))  # white noise: many saddle cells
    for rule in ("asymptotic", "mean", "low", "high"):
        for interp in ("linear", "midpoint"):
            lines = find_contours(f, 0.1, saddle=rule, interpolation=interp)
            segs = marching_squares(jnp.asarray(f), 0.1, saddle=rule, interpolation=interp)
            assert segment_set(lines) == ms_segments(segs), (rule, interp)


def test_mean_rule_matches_contourpy():
    rng = np.random.default_rng(7)
    for trial in range(6):
        f = rng.normal(size=(25 + trial, 33))
        lv = 0.07 * trial
        cp = contourpy.contour_generator(z=f, line_type="Separate").lines(lv)
        cp_rc = [ln[:, ::-1] for ln in cp]  # contourpy gives (x, y) = (col, row)
        ours = find_contours(f, lv, saddle="mean")
        assert segment_set(ours) == segment_set(cp_rc)
        pts_ours = {tuple(p) for ln in ours for p in np.round(ln, 9)}
        pts_cp = {tuple(p) for ln in cp_rc for p in np.round(ln, 9)}
        assert pts_ours == pts_cp
        assert len(ours) == len(cp)
        segs = marching_squares(jnp.asarray(f), lv, saddle="mean")
        assert ms_segments(segs) == segment_set(cp_rc)


def test_asymptotic_decider_matches_dense_sampling_of_bilinear_interpolant():
    rng = np.random.default_rng(8)
    n = 400
    mag = rng.uniform(0.05, 1.0, (n, 4))
    flip = rng.random(n) < 0.5
    sgn = np.where(flip[:, None], [-1, 1, 1, -1], [1, -1, -1, 1])  # ul ur ll lr: case 9 or 6
    v = (mag * sgn).reshape(n, 2, 2)
    d00, d01, d10, d11 = v[:, 0, 0], v[:, 0, 1], v[:, 1, 0], v[:, 1, 1]
    sv = (d00 * d11 - d01 * d10) / (d00 + d11 - d01 - d10)
    keep = np.abs(sv) > 0.02  # leave out nearly degenerate saddles (topology at the pixel)
    v = v[keep]
    segs = jax.vmap(lambda x: marching_squares(x, 0.0))(jnp.asarray(v))
    start = np.asarray(segs.start)[:, 0, 0, 0]  # slot 0
    end = np.asarray(segs.end)[:, 0, 0, 0]
    case = np.asarray(segs.case)[:, 0, 0]
    # case 9: slot 0 runs T->R when the above corners are joined, T->L otherwise
    # case 6: slot 0 runs L->T when the above corners are joined, R->T otherwise
    joined_ours = np.where(case == 9, end[:, 1] == 1.0, start[:, 1] == 0.0)
    u = np.linspace(0, 1, 161)
    U, V = np.meshgrid(u, u, indexing="xy")  # U along columns, V along rows
    for k in range(v.shape[0]):
        (a, b), (c, d) = v[k]
        g = a * (1 - U) * (1 - V) + b * U * (1 - V) + c * (1 - U) * V + d * U * V
        lab, _ = ndimage.label(g >= 0)
        if case[k] == 9:
            joined = lab[0, 0] == lab[-1, -1]
        else:
            joined = lab[0, -1] == lab[-1, 0]
        assert joined == joined_ours[k], (v[k], sv[keep][k])


# --------------------------------------------------------------------------------------------
# levels, batching, shapes, dtypes
# --------------------------------------------------------------------------------------------


def test_many_levels_equal_single_levels():
    rng = np.random.default_rng(9)
    f = smooth_field(rng, (40, 50), 3.0)
    levels = np.array([-0.2, -0.05, 0.0, 0.1, 0.3])
    multi = marching_squares(jnp.asarray(f), jnp.asarray(levels))
    assert multi.start.shape == (5, 39, 49, 2, 2)
    for i, lv in enumerate(levels):
        one = marching_squares(jnp.asarray(f), lv)
        np.testing.assert_array_equal(np.asarray(multi.valid[i]), np.asarray(one.valid))
        np.testing.assert_allclose(np.asarray(multi.start[i]), np.asarray(one.start))
        assert_same_polylines(find_contours_multi(f, levels)[i], find_contours(f, lv))
    fields = jnp.asarray(np.stack([f, -f, 2 * f]))
    batched = jax.jit(jax.vmap(lambda x: marching_squares(x, 0.1).total_length()))(fields)
    single = [float(marching_squares(x, 0.1).total_length()) for x in fields]
    np.testing.assert_allclose(np.asarray(batched), single, rtol=1e-12)


def test_edge_cases():
    # constant field, levels outside the data range
    assert find_contours(np.ones((5, 6)), 1.0) == []
    assert find_contours(np.ones((5, 6)), 0.5) == []
    rng = np.random.default_rng(10)
    f = rng.normal(size=(9, 11))
    assert find_contours(f, 100.0) == [] and find_contours(f, -100.0) == []
    assert int(marching_squares(jnp.asarray(f), 100.0).count()) == 0
    # 1 x N and N x 1 fields: no cells (find_contours raises, as scikit-image)
    for shape in ((1, 7), (7, 1), (1, 1)):
        with pytest.raises(ValueError, match="at least 2x2"):
            find_contours(np.zeros(shape), 0.0)
        s = marching_squares(jnp.zeros(shape), 0.0)
        assert s.start.shape == (max(shape[0] - 1, 0), max(shape[1] - 1, 0), 2, 2)
    # NaN and inf: the cell emits nothing, its neighbours are unaffected (marching_squares;
    # find_contours drops NaN cells only, see tests/test_skimage_contract.py for inf)
    g = rng.normal(size=(12, 13))
    for bad in (np.nan, np.inf, -np.inf):
        h = g.copy()
        h[5, 6] = bad
        segs = marching_squares(jnp.asarray(h), 0.0)
        valid = np.asarray(segs.valid)
        assert not valid[4:6, 5:7].any()
        clean = np.asarray(marching_squares(jnp.asarray(g), 0.0).valid)
        keep = np.ones(valid.shape[:2], bool)
        keep[4:6, 5:7] = False
        np.testing.assert_array_equal(valid[keep], clean[keep])
        assert (np.asarray(segs.case)[4:6, 5:7] == -1).all()
        mask = np.ones(h.shape, bool)
        mask[5, 6] = False
        if np.isnan(bad):
            assert segment_set(find_contours(h, 0.0)) == segment_set(
                find_contours(g, 0.0, mask=mask))
    # float32 in, float32 out (JAX); float32 polylines equal scikit-image's of the same array
    f32 = smooth_field(rng, (20, 30), 2.0).astype(np.float32)
    assert marching_squares(jnp.asarray(f32), 0.0).start.dtype == jnp.float32
    assert_same_polylines(find_contours(f32, 0.01), skimage.measure.find_contours(f32, 0.01))
    assert find_contours(jnp.asarray(f32), 0.01)[0].dtype == np.float64


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="`image`"):
        find_contours(np.zeros((3, 3, 3)), 0.0)
    with pytest.raises(ValueError, match="`field`"):
        marching_squares(jnp.zeros(5), 0.0)
    with pytest.raises(TypeError, match="`image`"):
        find_contours(np.array([["a", "b"], ["c", "d"]]), 0.0)
    with pytest.raises(ValueError, match="`mask`"):
        find_contours(np.zeros((3, 3)), 0.0, mask=np.ones((2, 3), bool))
    with pytest.raises(ValueError, match="`mask`"):
        marching_squares(jnp.zeros((3, 3)), 0.0, mask=jnp.ones((3, 2), bool))
    with pytest.raises(ValueError, match="`saddle`"):
        marching_squares(jnp.zeros((3, 3)), 0.0, saddle="diagonal")
    with pytest.raises(ValueError, match="`interpolation`"):
        find_contours(np.zeros((3, 3)), 0.0, interpolation="cubic")
    with pytest.raises(ValueError, match="`fully_connected`"):
        find_contours(np.zeros((3, 3)), 0.0, fully_connected="both")
    with pytest.raises(ValueError, match="`level`"):
        find_contours(np.zeros((3, 3)), [0.0, 1.0])
    with pytest.raises(ValueError, match="`level`"):
        marching_squares(jnp.zeros((3, 3)), jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="`levels`"):
        find_contours_multi(np.zeros((3, 3)), [[0.0]])


# --------------------------------------------------------------------------------------------
# gradients: float64 central finite differences
# --------------------------------------------------------------------------------------------


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(11)
    f = jnp.asarray(smooth_field(rng, (14, 16), 1.5))
    lv = 0.03

    def pts(x, level):
        s = marching_squares(x, level)
        w = s.valid[..., None].astype(x.dtype)
        return jnp.concatenate([(s.start * w).ravel(), (s.end * w).ravel()])

    def length(x, level):
        return marching_squares(x, level).total_length()

    base = marching_squares(f, lv)
    eps = 1e-6
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=f.shape))
        for args_p, args_m in (((f + eps * v, lv), (f - eps * v, lv)),):
            sp, sm = marching_squares(*args_p), marching_squares(*args_m)
            assert (np.asarray(sp.case) == np.asarray(base.case)).all()
            assert (np.asarray(sm.case) == np.asarray(base.case)).all()
        fd = (pts(f + eps * v, lv) - pts(f - eps * v, lv)) / (2 * eps)
        _, jv = jax.jvp(lambda x: pts(x, lv), (f,), (v,))
        np.testing.assert_allclose(np.asarray(jv), np.asarray(fd), atol=1e-7, rtol=1e-5)
        g = jax.grad(length)(f, lv)
        fdl = (length(f + eps * v, lv) - length(f - eps * v, lv)) / (2 * eps)
        np.testing.assert_allclose(float(jnp.vdot(g, v)), float(fdl), rtol=1e-5, atol=1e-8)
    # with respect to the level
    fd = (pts(f, lv + eps) - pts(f, lv - eps)) / (2 * eps)
    _, jv = jax.jvp(lambda t: pts(f, t), (jnp.asarray(lv),), (jnp.asarray(1.0),))
    np.testing.assert_allclose(np.asarray(jv), np.asarray(fd), atol=1e-7, rtol=1e-5)
    gl = jax.grad(length, argnums=1)(f, jnp.asarray(lv))
    fdl = (length(f, lv + eps) - length(f, lv - eps)) / (2 * eps)
    np.testing.assert_allclose(float(gl), float(fdl), rtol=1e-5)
    # closed form: a circle of radius R in the field |p - p0|; d(length)/d(level) = 2 pi (in
    # the limit of fine grids); linear interpolation of the cone is exact on axis-aligned edges
    r, c = np.mgrid[0:81, 0:81].astype(float)
    cone = jnp.asarray(np.hypot(r - 40.2, c - 39.9))
    gl = jax.grad(length, argnums=1)(cone, jnp.asarray(25.0))
    assert abs(float(gl) - 2 * np.pi) < 0.05


# --------------------------------------------------------------------------------------------
# hypothesis properties
# --------------------------------------------------------------------------------------------

_VALS = st.one_of(
    st.sampled_from([-1.0, 0.0, 0.5, 1.0, 2.0]),
    st.floats(-3, 3, allow_nan=False, width=64),
)
_FIELD = st.lists(_VALS, min_size=42, max_size=42).map(lambda v: np.array(v).reshape(6, 7))
_ms_jit = jax.jit(lambda x, lv: marching_squares(x, lv))


@settings(max_examples=60)
@given(f=_FIELD, level=st.sampled_from([0.0, 0.5, 1.0, 0.25]),
       rule=st.sampled_from(["asymptotic", "mean", "low", "high"]))
def test_vertices_lie_on_edges_at_the_level(f, level, rule):
    scale = 1.0 + np.abs(f).max()
    lines = find_contours(f, level, saddle=rule)
    segs = np.asarray(_ms_jit(jnp.asarray(f), level).to_numpy()).reshape(-1, 2)
    pts = [p for ln in lines for p in ln] + list(segs)
    for r, c in pts:
        on_row, on_col = r == np.floor(r), c == np.floor(c)
        assert on_row or on_col
        if on_row and on_col:
            assert abs(f[int(r), int(c)] - level) <= 1e-12 * scale
        elif on_row:  # horizontal edge: linear interpolation along it equals the level
            c0 = int(np.floor(c))
            t = c - c0
            val = f[int(r), c0] * (1 - t) + f[int(r), c0 + 1] * t
            assert abs(val - level) <= 1e-9 * scale
        else:
            r0 = int(np.floor(r))
            t = r - r0
            val = f[r0, int(c)] * (1 - t) + f[r0 + 1, int(c)] * t
            assert abs(val - level) <= 1e-9 * scale


@settings(max_examples=40)
@given(r0=st.floats(8, 12), c0=st.floats(8, 12), radius=st.floats(1.6, 6.5),
       rule=st.sampled_from(["asymptotic", "mean", "low", "high"]))
def test_closed_implicit_curves_give_closed_contours(r0, c0, radius, rule):
    r, c = np.mgrid[0:21, 0:21].astype(float)
    f = np.hypot(r - r0, c - c0) - radius
    lines = find_contours(f, 0.0, saddle=rule)
    assert len(lines) == 1
    assert np.array_equal(lines[0][0], lines[0][-1])
    # positive_orientation="low": counter-clockwise on screen around the low inside, i.e.
    # negative signed area in (col, row) coordinates with row pointing down
    x, y = lines[0][:, 1], lines[0][:, 0]
    area = 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1])
    assert area < 0
    assert abs(abs(area) - np.pi * radius**2) < 0.1 * np.pi * radius**2 + 1


_grad_jit = jax.jit(jax.grad(lambda x, lv: marching_squares(x, lv).total_length(),
                             argnums=(0, 1)))
_grad_mid = jax.jit(jax.grad(
    lambda x, lv: marching_squares(x, lv, saddle="mean", interpolation="midpoint",
                                   mask=x > -2.5).total_length(), argnums=(0, 1)))


@settings(max_examples=60)
@given(f=st.lists(st.one_of(st.sampled_from([0.0, 1.0, 1.0, np.nan, np.inf, -np.inf]),
                            st.floats(-3, 3, width=64)), min_size=42, max_size=42)
       .map(lambda v: np.array(v).reshape(6, 7)),
       level=st.sampled_from([0.0, 1.0, 0.5]))
def test_no_nan_gradients(f, level):
    for fn in (_grad_jit, _grad_mid):
        gf, gl = fn(jnp.asarray(f), jnp.asarray(level))
        assert np.isfinite(np.asarray(gf)).all()
        assert np.isfinite(float(gl))


# --------------------------------------------------------------------------------------------
# hill shading with diffshade's lighting vs matplotlib's LightSource (pure Lambert)
# --------------------------------------------------------------------------------------------


def test_lambert_hillshade_matches_matplotlib():
    from matplotlib.colors import LightSource

    import diffshade as ds
    from diffshade.shading.terrain import sun_direction, terrain_normals

    data = cbook.get_sample_data("jacksboro_fault_dem.npz")
    z = np.asarray(data["elevation"], np.float64)[:120, :150]
    # sample spacing in metres from the DEM's degrees (the exaggeration 1 then keeps every
    # slope lit: the models coincide only where OpenGL's max(n.l, 0) does not clamp)
    lat = np.radians(0.5 * (float(data["ymin"]) + float(data["ymax"])))
    dx = float(data["dx"]) * 111320 * np.cos(lat)
    dy = float(data["dy"]) * 110574
    az, alt = 315.0, 45.0
    ref = LightSource(azdeg=az, altdeg=alt).hillshade(z, vert_exag=1.0, dx=dx, dy=dy)
    n = terrain_normals(z, dx=dx, dy=dy)
    assert float(jnp.min(n @ jnp.asarray(sun_direction(az, alt)))) > 0
    light = ds.DirectionalLight(direction=tuple(sun_direction(az, alt)), ambient=(0.0,) * 3,
                                diffuse=(1.0,) * 3, specular=(0.0,) * 3)
    mat = ds.Material(ambient=(0.0,) * 3, diffuse=(1.0,) * 3, specular=(0.0,) * 3,
                      emission=(0.0,) * 3, shininess=1.0)
    rgb = ds.shade(jnp.zeros(n.shape), jnp.asarray(n), [light], mat, model="blinn",
                   global_ambient=0.0, local_viewer=False)
    # matplotlib rescales the intensity to [0, 1] (min-max); do the same to ours
    ours = np.asarray(rgb)[..., 0]
    ours = (ours - ours.min()) / (ours.max() - ours.min())
    np.testing.assert_allclose(ours, ref, atol=1e-6)
