"""blinn_exponent: the Blinn exponent matching a Phong lobe.

References: scipy's bounded scalar minimiser on the same objective (an independent solver), and the
large-alpha limit beta / alpha -> 4 (both lobes become Gaussians of widths 1/sqrt(alpha) and
2/sqrt(beta)).
"""

import numpy as np
import pytest
import scipy.optimize

from diffshade.shading.shininess import blinn_exponent, lobe_mismatch


def test_matches_an_independent_scalar_minimiser():
    alphas = np.array([1.0, 3.0, 10.0, 60.0, 500.0])
    betas = np.asarray(blinn_exponent(alphas))
    for a, b in zip(alphas, betas, strict=True):
        ref = scipy.optimize.minimize_scalar(lambda x, a=a: float(lobe_mismatch(a, x)),
                                             bounds=(a, 10 * a), method="bounded",
                                             options={"xatol": 1e-9 * a})
        np.testing.assert_allclose(b, ref.x, rtol=1e-6)
        assert lobe_mismatch(a, b) <= lobe_mismatch(a, 4 * a)


def test_large_alpha_limit_is_four():
    ratio = float(blinn_exponent(2000.0)) / 2000.0
    assert abs(ratio - 4.0) < 2e-3


def test_shape_and_errors():
    assert blinn_exponent(np.full((2, 3), 5.0)).shape == (2, 3)
    with pytest.raises(ValueError, match="alpha"):
        blinn_exponent(0.0)
    with pytest.raises(ValueError, match="alpha"):
        blinn_exponent(np.nan)
