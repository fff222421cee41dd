"""The analytic sphere G-buffer: every hit lies on the sphere, normals are the closed-form ones,
and the silhouette covers the pixels whose centres see the sphere (checked against the exact
angular radius asin(r / |c|))."""

import math

import numpy as np
import pytest

from diffshade.raster.gbuffer import sphere_gbuffer


def test_points_on_sphere_and_normals():
    c = np.array([0.2, -0.1, -3.0])
    g = sphere_gbuffer(64, 48, center=c, radius=0.8, fovy=40.0)
    p, n, m = (np.asarray(x) for x in (g.points, g.normals, g.mask))
    assert m.shape == (48, 64) and m.any() and not m.all()
    np.testing.assert_allclose(np.linalg.norm(p[m] - c, axis=-1), 0.8, rtol=1e-12)
    np.testing.assert_allclose(n[m], (p[m] - c) / 0.8, atol=1e-12)
    assert np.all(np.sum(n[m] * p[m], -1) <= 1e-12)  # visible side faces the eye
    assert np.all(n[~m] == 0)


def test_silhouette_is_the_exact_cone_and_row_zero_is_top():
    g = sphere_gbuffer(101, 101, center=(0.0, 0.5, -3.0), radius=1.0, fovy=60.0)
    t = math.tan(math.radians(30.0))
    y, x = np.mgrid[0:101, 0:101]
    d = np.stack([(2 * (x + 0.5) / 101 - 1) * t, (1 - 2 * (y + 0.5) / 101) * t,
                  -np.ones_like(x, float)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, 0.5, -3.0])
    inside = d @ (c / np.linalg.norm(c)) >= math.cos(math.asin(1.0 / np.linalg.norm(c)))
    np.testing.assert_array_equal(np.asarray(g.mask), inside)
    rows = np.nonzero(np.asarray(g.mask).any(1))[0]
    assert rows.mean() < 50  # the sphere is above the axis, so it appears in the upper half


def test_errors():
    with pytest.raises(ValueError, match="radius"):
        sphere_gbuffer(8, 8, radius=0.0)
    with pytest.raises(ValueError, match="center"):
        sphere_gbuffer(8, 8, center=(0.0, 0.0))
