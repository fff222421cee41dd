"""Fitting light and material parameters to a target image with optimistix.

`fit(render_fn, params0, target, free=...)` solves

    min_theta  sum_pixels w * m * rho(render_fn(params(theta)) - target)

for the leaves that `free` selects, by default with Levenberg-Marquardt (the problem is a nonlinear
least-squares problem: a Gauss-Newton-type solver uses that structure, unlike the Adam loops of most
differentiable renderers).

Parameter domains are declared once on the parameter classes (`PointLight.domains`,
`Material.domains`, ...) and mapped to unconstrained variables for the solver:

| domain        | fields                                   | map from unconstrained z     |
|---------------|------------------------------------------|------------------------------|
| nonnegative   | colours, intensities, spot exponent      | softplus(z) (1)              |
| positive      | shininess                                | exp(z)                       |
| attenuation   | (kc, kl, kq)                             | softplus(z) per coefficient  |
| unit_vector   | directions                               | z / |z|                      |
| cutoff        | spot cutoff (degrees)                    | 90 sigmoid(z), in (0, 90)    |
| unit_interval | alpha                                    | sigmoid(z)                   |
| real          | positions                                | z                            |

(1) sigmoid(z) for the colour coefficients when `bounded_colours=True`.

Identifiability: when both a light's intensity and a material's reflectance of the same term are
free, only their product (ka*Ia, kd*Id, ks*Is per channel) is determined by the image; fix one
of each pair (the solver still converges, to one point of the family).

`solve(...)` is the pure, jit- and grad-able core (gradients of the solution with respect to the
target use optimistix's implicit adjoint); `fit(...)` adds progress output, the per-step loss
history, timing and a readable report of non-convergence.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, PyTree

from .._validate import as_float_array, check_choice

__all__ = ["FitResult", "fit", "solve", "free_leaf_domains"]

_COLOUR_FIELDS = ("ambient", "diffuse", "specular", "emission")
_TINY = 1e-6


class FitResult(eqx.Module):
    """What `fit` returns.

    Attributes:
        params: the fitted parameters (same structure as `params0`, constrained values).
        loss: final loss 0.5 * sum(residual^2) (residuals weighted and masked).
        steps: number of solver steps taken.
        result: the optimistix `RESULTS` code (`optx.RESULTS.successful` on convergence).
        converged: True when `result` is successful and the loss is finite.
        message: a sentence saying how the solve ended.
        history: the loss evaluated at each step, shape (steps,); for trust-region solvers
            (Levenberg-Marquardt) rejected trial points show up as bumps, and the running
            minimum is the loss of the accepted iterate.
        seconds: wall time of the solve, compilation included.
    """

    params: PyTree
    loss: float
    steps: int
    result: Any
    converged: bool
    message: str
    history: np.ndarray
    seconds: float


# ----------------------------------------------------------------------------------------------
# Domains


def _domain_tree(params, bounded_colours):
    """A pytree like `params` whose leaves are domain names, from the classes' `domains`."""

    def lookup(path, _leaf):
        parent = params
        for key in path[:-1]:
            parent = _child(parent, key)
        last = path[-1] if path else None
        name = getattr(last, "name", None)
        domain = getattr(type(parent), "domains", {}).get(name, "real")
        if bounded_colours and domain == "nonnegative" and name in _COLOUR_FIELDS:
            domain = "unit_interval"
        return domain

    return jax.tree_util.tree_map_with_path(lookup, params)


def _child(obj, key):
    if isinstance(key, jax.tree_util.GetAttrKey):
        return getattr(obj, key.name)
    if isinstance(key, jax.tree_util.SequenceKey):
        return obj[key.idx]
    if isinstance(key, jax.tree_util.DictKey):
        return obj[key.key]
    return obj


def _to_unconstrained(domain, x):
    if domain in ("nonnegative", "attenuation"):
        x = jnp.maximum(x, _TINY)
        return x + jnp.log(-jnp.expm1(-x))  # inverse softplus
    if domain == "positive":
        return jnp.log(jnp.maximum(x, _TINY))
    if domain == "unit_interval":
        x = jnp.clip(x, _TINY, 1 - _TINY)
        return jnp.log(x) - jnp.log1p(-x)
    if domain == "cutoff":
        x = jnp.clip(x / 90.0, _TINY, 1 - _TINY)
        return jnp.log(x) - jnp.log1p(-x)
    if domain == "unit_vector":
        return x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    return x


def _to_constrained(domain, z):
    if domain in ("nonnegative", "attenuation"):
        return jax.nn.softplus(z)
    if domain == "positive":
        return jnp.exp(z)
    if domain == "unit_interval":
        return jax.nn.sigmoid(z)
    if domain == "cutoff":
        return 90.0 * jax.nn.sigmoid(z)
    if domain == "unit_vector":
        sq = jnp.sum(z * z, axis=-1, keepdims=True)
        return z / jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
    return z


def free_leaf_domains(params, free, *, bounded_colours=False) -> list[tuple[str, str]]:
    """(path, domain) of every leaf that `free` selects: what `fit` will vary, and how."""
    mask = _free_mask(params, free)
    domains = _domain_tree(params, bounded_colours)
    out = []
    for (path, d), m in zip(jax.tree_util.tree_flatten_with_path(domains)[0],
                            jax.tree_util.tree_leaves(mask), strict=True):
        if m:
            out.append((jax.tree_util.keystr(path), d))
    return out


def _free_mask(params, free):
    false_tree = jax.tree_util.tree_map(lambda _: False, params)
    try:
        return eqx.tree_at(free, false_tree,
                           replace_fn=lambda node: jax.tree_util.tree_map(lambda _: True, node))
    except Exception as err:
        raise ValueError(
            "`free` must be a function selecting leaves or sub-trees of `params0`, like the "
            f"`where` of equinox.tree_at (e.g. lambda p: (p[1].diffuse, p[1].shininess)): {err}"
        ) from err


# ----------------------------------------------------------------------------------------------
# The problem


class _Problem(eqx.Module):
    """Splits params into free (unconstrained) and fixed parts and builds the residuals."""

    render_fn: Callable = eqx.field(static=True)
    treedef: Any = eqx.field(static=True)
    free_mask: tuple = eqx.field(static=True)
    domains: tuple = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    huber_delta: float = eqx.field(static=True)

    def params(self, y, fixed):
        leaves, yi, fi = [], iter(y), iter(fixed)
        for is_free, domain in zip(self.free_mask, self.domains, strict=True):
            leaves.append(_to_constrained(domain, next(yi)) if is_free else next(fi))
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def residuals(self, y, args):
        target, fixed, scale = args
        r = (self.render_fn(self.params(y, fixed)) - target) * scale
        if self.loss == "huber":
            # sqrt(2 huber(r)) with the sign of r: r itself for |r| <= delta, smooth beyond.
            d = self.huber_delta
            a = jnp.abs(r)
            big = a > d
            r = jnp.where(big, jnp.sign(r) * jnp.sqrt(jnp.where(big, 2 * d * a - d * d, 1.0)), r)
        return r


def _setup(render_fn, params0, target, free, mask, weights, loss, huber_delta, bounded_colours):
    check_choice(loss, "loss", ("l2", "huber"))
    if not callable(render_fn):
        raise TypeError(f"`render_fn` must be callable, got {type(render_fn).__name__}")
    target = as_float_array(target, "target")
    # numpy, not jnp: inside a caller's jit a jnp reduction of even a concrete target is traced.
    if not isinstance(target, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(target))):
        raise ValueError("`target` must be finite, got NaN or inf (mask such pixels with `mask`)")
    rendered = jax.eval_shape(render_fn, params0)
    if tuple(rendered.shape) != tuple(target.shape):
        raise ValueError(
            f"`target` has shape {tuple(target.shape)} but render_fn(params0) has shape "
            f"{tuple(rendered.shape)}"
        )
    scale = jnp.ones_like(target)
    if weights is not None:
        weights = as_float_array(weights, "weights")
        try:
            scale = scale * jnp.sqrt(jnp.broadcast_to(weights, target.shape))
        except ValueError as err:
            raise ValueError(f"`weights` {weights.shape} must broadcast to the target "
                             f"{target.shape}") from err
    if mask is not None:
        mask = jnp.asarray(mask)
        try:
            m = jnp.broadcast_to(mask if mask.ndim == target.ndim else mask[..., None],
                                 target.shape)
        except ValueError as err:
            raise ValueError(f"`mask` {mask.shape} must broadcast to the target "
                             f"{target.shape}") from err
        scale = scale * m.astype(scale.dtype)
        target = jnp.where(m, target, 0.0)

    leaves, treedef = jax.tree_util.tree_flatten(params0)
    free_mask = tuple(bool(b) for b in jax.tree_util.tree_leaves(_free_mask(params0, free)))
    if not any(free_mask):
        raise ValueError("`free` selects no parameter leaf")
    domains = tuple(jax.tree_util.tree_leaves(_domain_tree(params0, bounded_colours)))
    for leaf, is_free, d in zip(leaves, free_mask, domains, strict=True):
        if is_free and d == "cutoff" and bool(jnp.any(jnp.asarray(leaf) == 180.0)):
            raise ValueError("a free spot `cutoff` must start in (0, 90) degrees, got 180 "
                             "(no cone), which has no neighbourhood to search")
    problem = _Problem(render_fn, treedef, free_mask, domains, loss, float(huber_delta))
    y0 = [_to_unconstrained(d, jnp.asarray(x)) for x, f, d in zip(leaves, free_mask, domains,
                                                                    strict=True) if f]
    fixed = [x for x, f in zip(leaves, free_mask, strict=True) if not f]
    return problem, y0, (target, fixed, scale)


def _default_solver(rtol, atol):
    return optx.LevenbergMarquardt(rtol=rtol, atol=atol)


def _run(problem, solver, y0, args, max_steps):
    if isinstance(solver, optx.AbstractLeastSquaresSolver) or isinstance(
            solver, optx.AbstractMinimiser):
        return optx.least_squares(problem.residuals, solver, y0, args, max_steps=max_steps,
                                  throw=False)
    raise TypeError(
        "`solver` must be an optimistix least-squares solver or minimiser (e.g. "
        f"optx.LevenbergMarquardt, optx.BFGS, optx.OptaxMinimiser), got {type(solver).__name__}"
    )


def solve(render_fn: Callable[[PyTree], Array], params0: PyTree, target, *, free,
          solver=None, mask=None, weights=None, loss: str = "l2", huber_delta: float = 0.1,
          bounded_colours: bool = False, max_steps: int = 100, rtol: float = 1e-8,
          atol: float = 1e-8, return_solution: bool = False):
    """The fitted parameters only: pure, jit- and vmap-able, and differentiable with respect to
    `target` (and the fixed parameters) through optimistix's implicit adjoint. See `fit` for the
    arguments. With `return_solution=True` returns `(params, solution)`, the optimistix
    `Solution` giving `result` and `stats["num_steps"]` (per start under vmap).
    """
    problem, y0, args = _setup(render_fn, params0, target, free, mask, weights, loss,
                               huber_delta, bounded_colours)
    sol = _run(problem, solver or _default_solver(rtol, atol), y0, args, max_steps)
    params = problem.params(sol.value, args[1])
    return (params, sol) if return_solution else params


# The per-step hook is one module-level function, so that the compiled solve is cached across
# `fit` calls; it forwards to the recorder of the fit that is running.
_RECORDERS: list[Callable] = []


def _dispatch(step, this, accepted, size):
    if _RECORDERS:
        _RECORDERS[-1](step, this, accepted, size)


def _verbose_hook(**kwargs):
    nan = ("", jnp.asarray(jnp.nan))
    loss_keys = [k for k in kwargs if "loss" in k]
    accepted = kwargs.get("loss_last_accepted_step", kwargs[loss_keys[0]] if loss_keys else nan)[1]
    this = kwargs.get("loss_this_step", ("", accepted))[1]
    size = kwargs.get("step_size", nan)[1]
    step = kwargs.get("num_steps", ("", jnp.asarray(-1)))[1]
    jax.debug.callback(_dispatch, step, this, accepted, size, ordered=True)


def _with_progress(solver):
    """A copy of `solver` whose per-step `verbose` hook reports to the running fit."""
    if not hasattr(solver, "verbose"):
        return solver
    return eqx.tree_at(lambda s: s.verbose, solver, _verbose_hook)


_run_jit = eqx.filter_jit(_run)


def fit(render_fn: Callable[[PyTree], Array], params0: PyTree, target, *, free,
        solver=None, mask=None, weights=None, loss: str = "l2", huber_delta: float = 0.1,
        bounded_colours: bool = False, max_steps: int = 100, rtol: float = 1e-8,
        atol: float = 1e-8, progress: bool | Callable[[dict], None] = True) -> FitResult:
    """Fit the parameters that `free` selects so that `render_fn(params)` matches `target`.

    Args:
        render_fn: params -> image (any shape, e.g. (H, W, 3) or (H, W, 4)); must be traceable by
            JAX (it is compiled once).
        params0: starting parameters, any pytree of diffshade lights/materials (e.g.
            `([light], material)`); leaves not selected by `free` stay fixed.
        target: the image to match, same shape as `render_fn(params0)`, finite.
        free: function selecting the leaves (or sub-trees) to fit, like equinox.tree_at's `where`,
            e.g. `lambda p: (p[1].diffuse, p[1].shininess)`.
        solver: an optimistix least-squares solver or minimiser; default
            `optx.LevenbergMarquardt(rtol, atol)`. Minimisers (BFGS, OptaxMinimiser for Adam)
            minimise the same sum of squares.
        mask: optional boolean, broadcastable to the target (or to its leading axes): pixels
            outside the mask are ignored.
        weights: optional non-negative per-pixel (per-channel) weights of the squared residuals.
        loss: "l2" or "huber" (quadratic up to `huber_delta`, linear beyond; robust to outliers).
        bounded_colours: constrain colour coefficients to [0, 1] instead of [0, inf).
        max_steps: the solver's step limit; reaching it is reported, never raised.
        rtol, atol: tolerances of the default solver.
        progress: True prints one line per step (step, loss, step size); False is silent; a
            callable receives a dict per step instead.

    Returns:
        A `FitResult`. Non-convergence (step limit, non-finite loss) is reported in
        `result`/`converged`/`message` and as a `RuntimeWarning`, never as an exception.
    """
    problem, y0, args = _setup(render_fn, params0, target, free, mask, weights, loss,
                               huber_delta, bounded_colours)
    solver = solver or _default_solver(rtol, atol)
    rows = []

    def record(step, this, _accepted, size):
        best = min([float(this)] + [r["loss"] for r in rows])
        row = {"step": int(step), "loss": float(this), "best_loss": best, "step_size": float(size)}
        rows.append(row)
        if callable(progress):
            progress(row)
        elif progress:
            print(f"  step {row['step']:4d}  loss {row['loss']:.6e}  "
                  f"best {row['best_loss']:.6e}  step size {row['step_size']:.3e}", flush=True)

    t = time.perf_counter()
    _RECORDERS.append(record)
    try:
        sol = _run_jit(problem, _with_progress(solver), y0, args, max_steps)
        jax.block_until_ready(sol.value)
    finally:
        _RECORDERS.pop()
    seconds = time.perf_counter() - t
    params = problem.params(sol.value, args[1])
    final = 0.5 * float(jnp.sum(problem.residuals(sol.value, args) ** 2))
    steps = int(sol.stats["num_steps"])
    ok = bool(sol.result == optx.RESULTS.successful) and bool(np.isfinite(final))
    if ok:
        message = f"converged in {steps} steps, loss {final:.3e}"
    elif not np.isfinite(final):
        message = f"stopped after {steps} steps with a non-finite loss"
    elif steps >= max_steps:
        message = f"did not converge: reached max_steps={max_steps}, loss {final:.3e}"
    else:
        message = f"did not converge after {steps} steps ({sol.result}), loss {final:.3e}"
    if not ok:
        warnings.warn(f"fit: {message}", RuntimeWarning, stacklevel=2)
    history = np.array([r["loss"] for r in rows], dtype=float)
    return FitResult(params=params, loss=final, steps=steps, result=sol.result, converged=ok,
                     message=message, history=history, seconds=seconds)
