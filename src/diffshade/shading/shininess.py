"""Matching the Blinn (modified Phong) exponent to a Phong shininess.

The course notes say the Blinn exponent beta "is chosen to match shininess". When the viewer lies in
the plane of the normal and the light, the angle psi between n and the halfway vector h is exactly
half the angle phi between the mirror direction r and the viewer v, so the two lobes are

    phong(phi) = cos(phi)^alpha        blinn(phi) = cos(phi / 2)^beta.

`blinn_exponent(alpha)` returns the beta minimising the solid-angle weighted squared difference

    integral_0^{pi/2} (cos(phi/2)^beta - cos(phi)^alpha)^2 sin(phi) dphi,

solved as a one-parameter least-squares problem (Gauss-Legendre nodes, residuals in beta = exp(y))
with optimistix's Levenberg-Marquardt. For large alpha both lobes are Gaussians of widths
1/sqrt(alpha) and 2/sqrt(beta), so beta / alpha tends to 4.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array, check_finite

__all__ = ["blinn_exponent", "lobe_mismatch"]

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(128)


def _quadrature(alpha):
    # Both lobes are negligible beyond ~10 standard deviations: integrate where they live.
    phi_max = jnp.minimum(jnp.pi / 2, 10.0 / jnp.sqrt(jnp.maximum(alpha, 1e-12)))
    phi = 0.5 * phi_max * (jnp.asarray(_NODES) + 1.0)
    w = 0.5 * phi_max * jnp.asarray(_WEIGHTS) * jnp.sin(phi)
    return phi, w


def _residuals(y, alpha):
    phi, w = _quadrature(alpha)
    return jnp.sqrt(w) * (jnp.cos(phi / 2) ** jnp.exp(y) - jnp.cos(phi) ** alpha)


def lobe_mismatch(alpha: ArrayLike, beta: ArrayLike) -> Array:
    """The weighted squared difference between the Phong and Blinn lobes (see module docstring)."""
    return jnp.sum(_residuals(jnp.log(jnp.asarray(beta)), jnp.asarray(alpha)) ** 2)


@jax.jit
def _solve(alpha):
    # imported here: it costs 0.3 s, which building lights and materials need not pay
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-14)
    sol = optx.least_squares(_residuals, solver, jnp.log(4.0 * alpha), args=alpha,
                             max_steps=200, throw=False)
    return jnp.exp(sol.value), sol.result == optx.RESULTS.successful


def blinn_exponent(alpha: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """Blinn exponent beta whose (n.h)^beta lobe best matches the Phong lobe (v.r)^alpha.

    Args:
        alpha: Phong shininess, > 0, any shape.

    Returns:
        beta of the same shape (float). Raises RuntimeError if the solve did not converge.
    """
    a = as_float_array(alpha, "alpha")
    check_finite(a, "alpha")
    if bool(jnp.any(a <= 0)):
        raise ValueError(f"`alpha` must be > 0, got {np.asarray(a)!r}")
    beta, ok = jax.vmap(_solve)(a.reshape(-1))
    if not bool(jnp.all(ok)):
        raise RuntimeError(f"blinn_exponent: the least-squares solve failed for alpha={np.asarray(a)!r}")
    return beta.reshape(a.shape)
