"""Derivatives of a fitted solution with respect to the target and the fixed parameters.

At a solution y* of min 0.5 ||r(y, theta)||^2 within bounds, the variables held on a bound do
not move under small changes of theta, and the free ones follow the implicit function theorem on
the gradient J_F^T r = 0. With the Gauss-Newton Hessian J_F^T J_F (exact where the residual
vanishes, as for a noise-free target; the usual approximation elsewhere):

    dy_F = -pinv(J_F) dr,    dy_A = 0,    dr = (d r / d theta) dtheta.

Only first derivatives of the renderer are used (J by forward mode, dr by one JVP, and its
transpose for reverse mode), so renderers with hand-written first-order rules differentiate
through the fit. `attach(y_star, args, residual_fn, lower, upper)` returns y_star with these
tangents (an `equinox.filter_custom_jvp`); the solver's own inputs are stop-gradiented.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

__all__ = ["attach"]


@eqx.filter_custom_jvp
def attach(y_star, args, residual_fn, lower, upper):
    """`y_star`, differentiable with respect to `args` (see the module docstring)."""
    del args, residual_fn, lower, upper
    return y_star


@attach.def_jvp
def _attach_jvp(primals, tangents):
    y_star, args, residual_fn, lower, upper = primals
    _, t_args, _, _, _ = tangents
    x, unravel = ravel_pytree(y_star)

    def res_y(v):
        return ravel_pytree(residual_fn(unravel(v), args))[0]

    r = res_y(x)
    jac = jax.jacfwd(res_y)(x)                                     # (m, n)
    g = jac.T @ r
    if lower is not None:
        lo = ravel_pytree(lower)[0].astype(x.dtype)
        hi = ravel_pytree(upper)[0].astype(x.dtype)
        active = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
        jac = jnp.where(active[None, :], 0.0, jac)
    diff, nondiff = eqx.partition(args, eqx.is_inexact_array)
    t_diff = jax.tree_util.tree_map(
        lambda a, t: None if a is None else (jnp.zeros_like(a) if t is None else t),
        diff, t_args, is_leaf=lambda v: v is None)

    def res_args(d):
        return ravel_pytree(residual_fn(y_star, eqx.combine(d, nondiff)))[0]

    _, dr = jax.jvp(res_args, (diff,), (t_diff,))
    dx = -(jnp.linalg.pinv(jac) @ dr)
    return y_star, unravel(dx)
