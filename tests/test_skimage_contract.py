"""scikit-image's contracts for ``find_contours``, point by point.

Each test calls ``skimage.measure.find_contours`` (0.26) on the same input as the reference:
signature and defaults, positional arguments, errors (same exception types), default level,
NaN / inf samples and levels, masks, and random fields with every special value mixed in.
"""

from __future__ import annotations

import inspect
import warnings

import numpy as np
import pytest
import skimage.measure

from diffshade.iso import find_contours, find_contours_multi

INF = np.inf


def assert_same(ours, ref):
    """Same polylines, same order, same vertices (NaN where scikit-image has NaN)."""
    assert len(ours) == len(ref), (len(ours), len(ref))
    for k, (a, b) in enumerate(zip(ours, ref, strict=True)):
        assert a.dtype == np.float64
        assert a.shape == b.shape, (k, a, b)
        np.testing.assert_allclose(a, b, atol=1e-12, rtol=0, err_msg=f"polyline {k}")


def sk(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices in its default level
        return skimage.measure.find_contours(*args, **kwargs)


def test_signature_matches_skimage():
    ours = inspect.signature(find_contours).parameters
    ref = inspect.signature(skimage.measure.find_contours).parameters
    for name, p in ref.items():
        q = ours[name]
        assert q.kind == p.kind and q.default == p.default, name
    assert list(ours)[: len(ref)] == list(ref)
    for extra in ("saddle", "interpolation", "ties"):
        assert ours[extra].kind == inspect.Parameter.KEYWORD_ONLY


def test_positional_arguments_and_default_level():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(9, 12))
    f32 = f.astype(np.float32)
    for args in [(f,), (f, None), (f, 0.1, "high"), (f, 0.1, "high", "high"), (f, -0.2, "low",
                                                                                "high"),
                 (f32,), (np.round(3 * f).astype(np.int64),)]:
        assert_same(find_contours(*args), sk(*args))
    g = f.copy()
    g[2, 3] = np.nan
    g[5, 5] = INF  # default level: (nanmin + nanmax) / 2 = inf: no contour
    assert_same(find_contours(g), sk(g))
    g[5, 5] = 0
    assert_same(find_contours(g), sk(g))
    assert find_contours(np.full((3, 3), np.nan)) == sk(np.full((3, 3), np.nan)) == []


@pytest.mark.parametrize(
    "call",
    [
        lambda fc: fc(np.zeros((3, 3)), 0.5, "x"),
        lambda fc: fc(np.zeros((3, 3)), 0.5, "low", "x"),
        lambda fc: fc(np.zeros((1, 5)), 0.5),
        lambda fc: fc(np.zeros((5, 1)), 0.5),
        lambda fc: fc(np.zeros((3, 3, 3)), 0.5),
        lambda fc: fc(np.zeros(5), 0.5),
        lambda fc: fc(np.zeros((3, 3)), 0.5, mask=np.ones((3, 2), bool)),
        lambda fc: fc(np.zeros((3, 3)), 0.5, mask=np.ones((3, 3), int)),
        lambda fc: fc(np.zeros((3, 3)), 0.5, mask=np.ones((3, 3), np.uint8)),
        lambda fc: fc(np.zeros((3, 3)), 0.5, mask=np.ones((3, 3), float)),
    ],
)
def test_errors_have_skimage_types(call):
    with pytest.raises(Exception) as ref:
        call(skimage.measure.find_contours)
    with pytest.raises(type(ref.value)) as ours:
        call(find_contours)
    # the message names the argument and says the same thing
    msg, ref_msg = str(ours.value).lower(), str(ref.value).lower()
    for word in ("fully_connected", "positive_orientation", "2x2", "2d", "mask"):
        if word in ref_msg:
            assert word in msg, (msg, ref_msg)
    if isinstance(ref.value, IndexError):  # a 1-D image: ours names the argument
        assert "2-d" in msg


@pytest.mark.parametrize("level", [np.nan, INF, -INF])
def test_non_finite_levels(level):
    a = np.array([[-INF, 0.0, 1.0], [2.0, INF, 0.5], [0.0, 0.0, 3.0]])
    assert_same(find_contours(a, level), sk(a, level))
    assert_same(find_contours_multi(a, [0.5, level, 1.0])[1], sk(a, level))


def test_infinite_samples_are_interpolated_as_skimage():
    for img in ([[INF, 0], [0, 0]], [[0, INF], [0, 0]], [[0, 0], [INF, 0]], [[0, 0], [0, INF]],
                [[-INF, 1], [1, 1]], [[1, 1], [1, -INF]], [[INF, -INF], [0, 0]],
                [[INF, INF], [-INF, -INF]]):
        a = np.array(img, float)
        for fc in ("low", "high"):
            assert_same(find_contours(a, 0.5, fc), sk(a, 0.5, fc))
    a = np.zeros((5, 5))
    a[2, 2] = INF  # NaN points join nothing: four open pieces
    assert_same(find_contours(a, 0.5), sk(a, 0.5))


def test_random_fields_with_special_values_match_skimage():
    rng = np.random.default_rng(20261214)
    vals = np.array([-1.0, 0.0, 0.5, 1.0, 2.0, INF, -INF, np.nan])
    for _ in range(400):
        H, W = rng.integers(2, 8, 2)
        if rng.random() < 0.5:
            a = rng.choice(vals, size=(H, W), p=[0.2, 0.15, 0.1, 0.2, 0.15, 0.08, 0.08, 0.04])
        else:
            a = rng.normal(size=(H, W))
            a[rng.random((H, W)) < 0.2] = rng.choice(vals[5:])
        level = [0.5, 0.0, 1.0, -INF, INF, np.nan, None][rng.integers(7)]
        fc, po = rng.choice(["low", "high"], 2)
        mask = rng.random((H, W)) < 0.8 if rng.random() < 0.3 else None
        assert_same(find_contours(a, level, fc, po, mask=mask), sk(a, level, fc, po, mask=mask))


def test_mask_and_nan_exclude_cells_as_skimage():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(30, 40))
    mask = rng.random(f.shape) < 0.9
    f[rng.random(f.shape) < 0.03] = np.nan
    for fc in ("low", "high"):
        assert_same(find_contours(f, 0.0, fc, mask=mask), sk(f, 0.0, fc, mask=mask))
        multi = find_contours_multi(f, [0.0, 0.3], fc, mask=mask)
        assert_same(multi[0], sk(f, 0.0, fc, mask=mask))
        assert_same(multi[1], sk(f, 0.3, fc, mask=mask))
