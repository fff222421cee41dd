"""Levenberg-Marquardt with box bounds: an optimistix least-squares solver.

Reparametrising a bounded parameter (softplus, exp, sigmoid) puts its boundary at infinity, so a
true value of 0 (a zero colour channel, kl = kq = 0, shininess 0) is approached at a crawl.
`BoundedLevenbergMarquardt` keeps the parameters in their own units and the bounds in the solver,
in the manner of the projected trust-region methods of Ceres and LeastSquaresOptim.jl:

1. Active set: a variable on a bound whose gradient points out of the box is held there.
2. Step: the damped Gauss-Newton step of the free variables,
   min ||J_F d + r||^2 + lam ||D_F d||^2, with Marquardt's scaling D^2 = the running maximum of
   diag(J^T J). The Jacobian is materialised by forward mode (one JVP per parameter) and reduced
   once per accepted point to J^T J and J^T r (n x n; XLA's QR of a tall matrix is 100x slower
   on the CPU), so that a trial step costs an n x n solve of the scaled normal equations.
3. Two candidates: the projection of x + d onto the box (reaches a bound in one step), and the
   step truncated at the first bound (always decreases the model). The one whose model reduction
   is larger is tried; the ratio actual / predicted reduction accepts it and updates lam
   (Nielsen's rule).

Stopping knows the rounding of the dtype. The loss L = 0.5 ||r||^2 is computed with rounding
error about eps (L + sqrt(2 L) s), where s = ||target|| is passed as `options["residual_scale"]`
(0 when unknown): the rendering's own rounding, of relative size eps per pixel, moves L by that
much. A step whose actual and predicted reductions are both below 16 times that is no decrease:
the solve stops there, converged, with reason "floor". Other reasons: "ftol" (relative decrease
and predicted decrease <= rtol), "xtol" (|dx_i| <= atol + rtol |x_i|), "zero" (L = 0),
"gradient" (projected gradient 0). `stats` of the solution carry `loss` (the loss of the returned
point, bit-identical to the last `history` entry), `history` (loss after each step, NaN-padded to
`options["history_size"]`), `reason` (an index into `REASONS`) and `num_accepted`.

Bounds come as `options["lower"]`, `options["upper"]`: pytrees like `y` (inf where unbounded).
Without them the solver is plain Levenberg-Marquardt. Everything is jit- and vmap-compatible;
`diffshade.fitting.solve` differentiates the solution (see `implicit.py`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float, Int

__all__ = ["BoundedLevenbergMarquardt", "REASONS"]

REASONS = ("running", "floor", "ftol", "xtol", "zero", "gradient")
_FLOOR, _FTOL, _XTOL, _ZERO, _GRAD = 1, 2, 3, 4, 5
_NOISE_FACTOR = 16.0
_ACCEPT = 1e-4


def _no_verbose(**kwargs):
    del kwargs


class _State(eqx.Module):
    f: Float[Array, ""]
    G: Float[Array, "n n"]
    g: Float[Array, " n"]
    d2: Float[Array, " n"]
    lam: Float[Array, ""]
    nu: Float[Array, ""]
    history: Float[Array, " k"]
    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    terminate: Bool[Array, ""]
    reason: Int[Array, ""]
    result: Any


def _flat_out(fn, y, args):
    out, aux = fn(y, args)
    flat, _ = ravel_pytree(out)
    return flat, aux


def _linearize(fn, y, args):
    """Residual (m,) and the flat Jacobian function of `fn` at `y`."""
    flat_y, unravel = ravel_pytree(y)

    def f(v):
        # the solver works in the variables' dtype, whatever the renderer promotes to
        return _flat_out(fn, unravel(v), args)[0].astype(flat_y.dtype)

    r, lin = jax.linearize(f, flat_y)
    return r, lin


def _jacobian_factors(lin, r, n, dtype):
    """J^T J (n, n), g = J^T r and the column norms^2 of J, from the JVP `lin`."""
    eye = jnp.eye(n, dtype=dtype)
    jac = jax.vmap(lin, out_axes=1)(eye)                     # (m, n)
    gram = jnp.matmul(jac.T, jac, precision=jax.lax.Precision.HIGHEST)
    g = jnp.matmul(jac.T, r, precision=jax.lax.Precision.HIGHEST)
    return gram, g, jnp.diagonal(gram)


def _bounds(options, y, dtype):
    flat_y, _ = ravel_pytree(y)
    lo = options.get("lower")
    hi = options.get("upper")
    lo = jnp.full_like(flat_y, -jnp.inf) if lo is None else ravel_pytree(lo)[0].astype(dtype)
    hi = jnp.full_like(flat_y, jnp.inf) if hi is None else ravel_pytree(hi)[0].astype(dtype)
    return lo, hi


def _scale_floor(colsq, dtype):
    """Marquardt's scaling D^2, floored at eps * max(D^2): a parameter with a (numerically) zero
    Jacobian column, e.g. a hard spotlight cutoff, gets a finite scale and a zero step instead
    of a 0 / 0 in the scaled normal equations."""
    eps = jnp.finfo(dtype).eps
    return jnp.maximum(colsq, jnp.maximum(eps * jnp.max(colsq), jnp.finfo(dtype).tiny ** 0.5))


def _damped_step(G, g, d2, lam, solve, fixed):
    """argmin of the model g.d + 0.5 d^T G d + 0.5 lam ||D d||^2 over the components where
    `solve`, the others held at `fixed` (scaled normal equations, solved by Cholesky)."""
    dsc = jnp.sqrt(d2)
    fixed = jnp.where(solve, 0.0, fixed)
    g_eff = g + G @ fixed
    gs = jnp.where(solve, g_eff / dsc, 0.0)
    both = solve[:, None] & solve[None, :]
    a = jnp.where(both, G / (dsc[:, None] * dsc[None, :]), 0.0)
    a = a + jnp.diag(jnp.where(solve, lam, 1.0))
    chol = jax.scipy.linalg.cho_factor(a, lower=True)
    d = -jax.scipy.linalg.cho_solve(chol, gs) / dsc
    return jnp.where(solve, d, fixed)


def _model_reduction(G, g, d):
    """L(x) - m(x + d) for the Gauss-Newton model m: -g.d - 0.5 d^T G d."""
    return -jnp.dot(g, d) - 0.5 * jnp.dot(d, G @ d)


class BoundedLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg-Marquardt with box bounds and a rounding-aware stop (see the module docstring).

    Args:
        rtol, atol: tolerances: stop when an accepted step changes every variable by at most
            `atol + rtol |x_i|`, or when the actual and predicted relative decreases of the loss
            are both at most `rtol`.
        norm: unused (the optimistix interface asks for it); steps are compared per variable.
        lambda0: initial damping, relative to diag(J^T J).
        verbose: called once per step with keyword pairs `(label, value)`: `num_steps`,
            `loss_this_step` (the loss of the iterate after the step), `loss_trial`,
            `step_size` (1 / damping), `accepted`.

    `options`: `lower`, `upper` (pytrees like y), `residual_scale` (scalar, e.g. ||target||),
    `history_size` (static int, default 0: no history kept).
    """

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    lambda0: float = 1.0
    verbose: Callable[..., None] = _no_verbose

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        del f_struct, aux_struct, tags
        flat_y, _ = ravel_pytree(y)
        dtype = flat_y.dtype
        n = flat_y.shape[0]
        r, lin = _linearize(fn, y, args)
        G, g, colsq = _jacobian_factors(lin, r, n, dtype)
        f = 0.5 * jnp.sum(r * r)
        d2 = _scale_floor(colsq, dtype)
        k = int(options.get("history_size", 0))
        return _State(f=f, G=G, g=g, d2=d2,
                      lam=jnp.asarray(self.lambda0, dtype), nu=jnp.asarray(2.0, dtype),
                      history=jnp.full((k,), jnp.nan, dtype),
                      num_steps=jnp.array(0, jnp.int32), num_accepted=jnp.array(0, jnp.int32),
                      terminate=f == 0, reason=jnp.where(f == 0, _ZERO, 0).astype(jnp.int32),
                      result=optx.RESULTS.successful)

    def step(self, fn, y, args, options, state, tags):
        del tags
        x, unravel = ravel_pytree(y)
        dtype = x.dtype
        eps = jnp.finfo(dtype).eps
        n = x.shape[0]
        lo, hi = _bounds(options, y, dtype)
        s = jnp.asarray(options.get("residual_scale", 0.0), dtype)
        g = state.g
        # a variable within rounding of a bound counts as on it (and is snapped onto it)
        tol = 8 * eps * (1 + jnp.abs(x))
        near_lo = x <= jnp.where(jnp.isfinite(lo), lo + tol, -jnp.inf)
        near_hi = x >= jnp.where(jnp.isfinite(hi), hi - tol, jnp.inf)
        act_lo = near_lo & (g > 0)
        act_hi = near_hi & (g < 0)
        active = act_lo | act_hi
        free = ~active
        x0 = jnp.where(act_lo, lo, jnp.where(act_hi, hi, x))
        zero = jnp.zeros_like(x)
        d = _damped_step(state.G, g, state.d2, state.lam, free, zero)
        x_proj = jnp.clip(x0 + d, lo, hi)
        # re-solve with the variables the projection stopped held on their bound
        clamped = free & (x_proj != x0 + d)
        d2_ = _damped_step(state.G, g, state.d2, state.lam, free & ~clamped,
                           jnp.where(clamped, x_proj - x0, 0.0))
        x_proj2 = jnp.clip(x0 + d2_, lo, hi)
        # largest alpha in [0, 1] with x + alpha d inside the box (free variables)
        room = jnp.where(d > 0, (hi - x0) / jnp.where(d > 0, d, 1.0),
                         jnp.where(d < 0, (lo - x0) / jnp.where(d < 0, d, 1.0), jnp.inf))
        alpha = jnp.clip(jnp.min(jnp.where(free, room, jnp.inf)), 0.0, 1.0)
        x_trunc = jnp.clip(x0 + alpha * d, lo, hi)
        cands = jnp.stack([x_proj, x_proj2, x_trunc])
        preds = jax.vmap(lambda xc: _model_reduction(state.G, g, xc - x))(cands)
        best = jnp.argmax(jnp.where(jnp.isfinite(preds), preds, -jnp.inf))
        x_t = cands[best].astype(dtype)
        pred = preds[best]
        dx = x_t - x

        r_t, lin = _linearize(fn, unravel(x_t), args)
        f_t = 0.5 * jnp.sum(r_t * r_t)
        f = state.f
        actual = f - f_t
        finite = jnp.isfinite(f_t)
        rho = actual / jnp.where(pred > 0, pred, 1.0)
        accept = finite & (pred > 0) & (rho > _ACCEPT)

        def on_accept():
            G, gg, colsq = _jacobian_factors(lin, r_t, n, dtype)
            return G, gg, _scale_floor(jnp.maximum(state.d2, colsq), dtype)

        def on_reject():
            return state.G, state.g, state.d2

        G, g_new, d2 = jax.lax.cond(accept, on_accept, on_reject)
        lam = jnp.where(accept, state.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3),
                        state.lam * state.nu)
        lam = jnp.clip(lam, jnp.finfo(dtype).tiny ** 0.5, 1 / jnp.finfo(dtype).tiny ** 0.5)
        nu = jnp.where(accept, jnp.asarray(2.0, dtype), 2 * state.nu)
        f_new = jnp.where(accept, f_t, f)
        x_new = jnp.where(accept, x_t, x)

        noise = _NOISE_FACTOR * eps * (f + jnp.sqrt(2 * f) * s)
        floor = finite & (jnp.abs(actual) <= noise) & (pred <= noise)
        ftol = accept & (actual <= self.rtol * f) & (pred <= self.rtol * f)
        xtol = accept & jnp.all(jnp.abs(dx) <= self.atol + self.rtol * jnp.abs(x_t))
        zero = f_new == 0
        pg = jnp.where(free | (jnp.abs(g_new) == 0), g_new, 0.0)
        gstop = accept & jnp.all(pg == 0) & ~zero
        reason = jnp.select([zero, floor, ftol, xtol, gstop], [_ZERO, _FLOOR, _FTOL, _XTOL, _GRAD],
                            0).astype(jnp.int32)
        terminate = reason > 0
        history = state.history
        if history.shape[0]:
            history = history.at[jnp.minimum(state.num_steps, history.shape[0] - 1)].set(f_new)
        self.verbose(num_steps=("Step", state.num_steps + 1),
                     loss_this_step=("Loss", f_new), loss_trial=("Trial loss", f_t),
                     step_size=("Step size", 1 / lam), accepted=("Accepted", accept))
        new_state = _State(f=f_new, G=G, g=g_new, d2=d2, lam=lam, nu=nu,
                           history=history, num_steps=(state.num_steps + 1).astype(jnp.int32),
                           num_accepted=state.num_accepted + accept.astype(jnp.int32),
                           terminate=terminate, reason=reason, result=optx.RESULTS.successful)
        return unravel(x_new), new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        stats = {"loss": state.f, "history": state.history, "reason": state.reason,
                 "num_accepted": state.num_accepted}
        return y, aux, stats


BoundedLevenbergMarquardt.__init__.__doc__ = BoundedLevenbergMarquardt.__doc__
