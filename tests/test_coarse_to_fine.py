"""`fit(..., coarse_to_fine=(...))`: fits of blurred images first, then the plain fit.

References, none of them the code under test: scipy.ndimage.gaussian_filter (the blur of the
residual images); a target whose parameters are known by construction (a disc drawn at a
centre), placed where the plain fit cannot see it (the discs do not overlap).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

import diffshade as ds
from diffshade.fitting.least_squares import gaussian_blur

N = 32
YY, XX = np.mgrid[0:N, 0:N] + 0.5


def disc(centre):
    """(N, N, 1) a disc of radius 3 px at `centre` (x, y) in pixels, with a one-pixel ramp."""
    r = jnp.sqrt((XX - centre[0]) ** 2 + (YY - centre[1]) ** 2)
    return jnp.clip(3.5 - r, 0.0, 1.0)[..., None]


@pytest.mark.parametrize("sigma", [0.7, 2.0, 4.0])
def test_blur_is_scipy_gaussian_filter_with_zero_borders(sigma):
    rng = np.random.default_rng(1)
    img = rng.normal(size=(20, 17, 3))
    radius = 12
    ours = jax.jit(gaussian_blur, static_argnums=2)(jnp.asarray(img), jnp.float64(sigma), radius)
    ref = np.stack([ndimage.gaussian_filter(img[..., c], sigma, mode="constant", cval=0.0,
                                            truncate=radius / sigma) for c in range(3)], -1)
    np.testing.assert_allclose(np.asarray(ours), ref, rtol=0, atol=1e-12)


def test_coarse_to_fine_finds_a_target_the_plain_fit_cannot_see():
    truth = jnp.array([22.0, 12.0])
    start = jnp.array([10.0, 19.0])            # 13.9 px away: the discs (radius 3.5) are apart
    target = disc(truth)
    plain = ds.fit(disc, start, target, free=lambda p: p, max_steps=30, progress=False,
                   uncertainty=False)
    assert float(jnp.abs(plain.params - start).max()) < 1e-6      # no gradient reaches it
    res = ds.fit(disc, start, target, free=lambda p: p, max_steps=30, progress=False,
                 uncertainty=False, coarse_to_fine=(8, 4, 2))
    np.testing.assert_allclose(np.asarray(res.params), np.asarray(truth), atol=1e-6)
    assert res.converged and res.message.startswith("coarse to fine (blur 8 px: ")
    assert res.steps == len(res.history) and res.steps > plain.steps


def test_coarse_to_fine_prints_its_stages(capsys):
    ds.fit(disc, jnp.array([14.0, 15.0]), disc(jnp.array([16.0, 16.0])), free=lambda p: p,
           max_steps=5, uncertainty=False, coarse_to_fine=(2,))
    out = capsys.readouterr().out
    assert "coarse to fine: blur 2 px" in out and "coarse to fine: unblurred" in out


@pytest.mark.parametrize("widths, error, match", [
    ((2, 4), ValueError, "decrease"),
    ((4, 0), ValueError, "positive"),
    ((), ValueError, "one or more"),
    (3, TypeError, "sequence"),
    ((4, float("nan")), ValueError, "positive"),
])
def test_bad_widths_name_the_argument(widths, error, match):
    with pytest.raises(error, match=match):
        ds.fit(disc, jnp.array([1.0, 2.0]), disc(jnp.array([1.0, 2.0])), free=lambda p: p,
               coarse_to_fine=widths)


def test_not_with_starts_and_only_for_images():
    with pytest.raises(ValueError, match="starts"):
        ds.fit(disc, jnp.array([1.0, 2.0]), disc(jnp.array([1.0, 2.0])), free=lambda p: p,
               coarse_to_fine=(2,), starts=3)
    with pytest.raises(ValueError, match="two"):
        ds.fit(lambda p: p, jnp.array([1.0, 2.0]), jnp.array([1.0, 2.0]), free=lambda p: p,
               coarse_to_fine=(2,))
