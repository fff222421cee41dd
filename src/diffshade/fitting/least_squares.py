"""Fitting light and material parameters to a target image with optimistix.

`fit(scene, target, free=...)` or `fit(render_fn, params0, target, free=...)` solves

    min_theta  sum_pixels w * m * rho(render(params(theta)) - target)

for the leaves that `free` selects, by default with `BoundedLevenbergMarquardt`: the parameters
stay in their own units and their domains (colours >= 0, shininess >= 0, cutoff in [0, 90], ...,
see `diffshade.fitting.domains`) and the user's `bounds` are enforced by the solver, so a true
value on a boundary (a zero colour channel, kl = kq = 0) is reached exactly. Any other optimistix
least-squares solver or minimiser works too; it then sees the domains through smooth maps
(softplus, exp, sigmoid), whose boundaries lie at infinity.

The pure core is `solve(...)`: jit-, vmap- and grad-able (gradients with respect to the target
through the implicit function theorem, bound-aware). Batching it is `jax.vmap` over what varies:

    one = lambda t: solve(render_fn, params0, t, free=free)            # targets (B, H, W, C)
    fitted = jax.jit(jax.vmap(one))(targets)                          # params with leading B

`fit` adds progress output, the per-step loss history, multi-start (`starts=`), error bars
(`covariance`, `stderr`, `identifiability`), the goodness of fit against a known noise
(`reduced_chi2`, `explained`; see `diffshade.fitting.goodness`) and a readable report of how the
solve ended.

Targets as images come: `fit(scene, ds.load_target("target.png"), free=...)` takes a
`diffshade.Target` (linear image, mask, per-sample noise, censored samples; see
`diffshade.fitting.targets`). An 8-bit file's clipped highlight is censored (a one-sided
residual) and its quantisation noise is known, so the fit can say whether the model explains it.

Identifiability: when both a light's intensity and a material's reflectance of the same term are
free, only their product (ka*Ia, kd*Id, ks*Is per channel) is determined by the image;
`result.identifiability` says so in words.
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

from .._domains import display_path
from .._validate import as_float_array, check_choice
from ..raster.scene import Scene
from . import implicit as _implicit
from . import multistart as _ms
from . import uncertainty as _unc
from .bounded_lm import JACOBIANS, LINEAR_SOLVERS, REASONS, BoundedLevenbergMarquardt
from .checks import check_leaf
from .domains import (
    check_start,
    domain_tree,
    free_mask,
    leaf_names,
    resolve_bounds,
    to_constrained,
    to_unconstrained,
)
from .goodness import Goodness, goodness_of_fit, inflate
from .scene_problem import SceneRender, UserRender, capacity_note, scene_render_fn
from .targets import Target, as_target, censored_residual

__all__ = ["FitResult", "StartResults", "fit", "solve", "free_leaf_domains"]


class StartResults(eqx.Module):
    """Per-start outcome of a multi-start fit (leading axis K = number of starts).

    Attributes:
        params: the fitted parameters of every start (pytree like params0, leading K on every
            leaf).
        starts: the starting parameters (same layout).
        loss: (K,) final losses. steps: (K,) solver steps. converged: (K,) bool.
        best: index of the start with the lowest finite loss (the one `FitResult` reports).
        screened: number of candidates the cheap screen evaluated (0 without screen).
    """

    params: PyTree
    starts: PyTree
    loss: np.ndarray
    steps: np.ndarray
    converged: np.ndarray
    best: int
    screened: int


class FitResult(eqx.Module):
    """What `fit` returns.

    Attributes:
        params: the fitted parameters (same structure as `params0`, or the fitted `Scene`).
        loss: final loss 0.5 * sum(residual^2) (residuals weighted and masked); equal to
            `history[-1]` and to the last progress line for the default solver.
        steps: number of solver steps taken.
        result: the optimistix `RESULTS` code (`optx.RESULTS.successful` on convergence).
        converged: True when `result` is successful and the loss is finite.
        message: a sentence saying how the solve ended (for the default solver, which test
            stopped it: e.g. "no decrease beyond float32 rounding").
        history: (steps,) the loss of the iterate after each step (default solver); other
            solvers report the loss of each trial point.
        seconds: wall time of the solve, compilation included.
        covariance: (n, n) Gauss-Newton covariance sigma^2 (J^T J)^-1 of the free parameters at
            the solution, in `jax.flatten_util.ravel_pytree` order of the free leaves (in the
            order `free_leaf_domains` lists them), in the parameters' own units;
            sigma^2 = 2 loss / (residuals - determined parameters). Rows and columns of
            parameters in an undetermined direction are inf. None when `uncertainty=False`.
        stderr: pytree like `params`: standard errors (sqrt of the covariance's diagonal) on the
            free leaves, 0 on fixed leaves.
        identifiability: an `Identifiability` (singular values of J, undetermined directions in
            words), or None.
        active_bounds: names of free parameter components that end on a bound.
        starts: `StartResults` of a multi-start fit, else None.
        cg_steps: conjugate-gradient iterations in all (default solver with
            `linear_solver="cg"`; of the best start in a multi-start fit), else 0.
        noise: the per-sample noise sigma the fit used (a float, or an array shaped like the
            target), or None when unknown.
        reduced_chi2: sum(w r^2 / sigma^2) / (N - p) over the N usable samples (censored
            samples only where they contribute) and p determined parameters; None when the
            noise is unknown.
        explained: True when the residuals are consistent with the noise (reduced chi^2 at
            most the 99.9% quantile of chi^2(N - p) / (N - p), see
            `diffshade.fitting.goodness`), False when not (then `message` says by how much
            and where, and a `UserWarning` is raised), None when the noise is unknown.
            `converged` keeps its own meaning: a fit can converge and not explain its target.
        goodness: the `Goodness` record of the test (chi2, samples, dof, limit, RMS residual
            and noise, where the residual concentrates), or None.
        stderr_inflated: True when `covariance` and `stderr` were scaled by the reduced
            chi^2 (and its square root) because the model does not explain the target: then
            they are a first-order guide (scipy's curve_fit with absolute_sigma=False), not
            the precise error bars of a correct model.

    Error bars: with a known noise the residuals are whitened (divided by sigma), so the
    covariance is (J^T J)^-1 of the whitened residuals, the spread of the fit over noise
    realisations (scipy's curve_fit with absolute_sigma=True); with an unknown noise sigma^2 is
    estimated from the residuals.
    """

    params: PyTree
    loss: float
    steps: int
    result: Any
    converged: bool
    message: str
    history: np.ndarray
    seconds: float
    covariance: np.ndarray | None = None
    stderr: PyTree = None
    identifiability: Any = None
    active_bounds: tuple = ()
    starts: StartResults | None = None
    cg_steps: int = 0
    noise: Any = None
    reduced_chi2: float | None = None
    explained: bool | None = None
    goodness: Goodness | None = None
    stderr_inflated: bool = False


# ----------------------------------------------------------------------------------------------
# The problem


def _freeze(a):
    a = np.asarray(a, dtype=float)
    return (a.shape, tuple(a.ravel().tolist()))


def _thaw(f):
    shape, values = f
    return np.asarray(values, dtype=float).reshape(shape)


def gaussian_blur(image, sigma, radius: int):
    """`image` (H, W, ...) convolved along its first two axes with a Gaussian of width `sigma`
    pixels (traced; > 0), truncated to `radius` taps on each side and normalised; samples past
    the borders count as 0 (render and target are blurred alike, so the borders cancel)."""
    x = jnp.arange(-radius, radius + 1, dtype=image.dtype)
    w = jnp.exp(-0.5 * (x / sigma) ** 2)
    w = w / jnp.sum(w)
    for axis in (0, 1):
        n = image.shape[axis]
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = jnp.pad(image, pad)
        image = sum(w[k] * jax.lax.slice_in_dim(padded, k, k + n, axis=axis)
                    for k in range(2 * radius + 1))
    return image


class _Problem(eqx.Module):
    """Splits params into free (solver variables) and fixed parts and builds the residuals."""

    render_fn: Callable = eqx.field(static=True)
    treedef: Any = eqx.field(static=True)
    free_mask: tuple = eqx.field(static=True)
    kinds: tuple = eqx.field(static=True)
    map_bounds: tuple = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    domains: tuple = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    huber_delta: float = eqx.field(static=True)
    checked: bool = eqx.field(static=True)
    # > 0: the residual images are blurred by a Gaussian of the (traced) width args[5] pixels,
    # with this many taps on each side (a coarse-to-fine stage; see `fit`'s coarse_to_fine)
    blur_radius: int = eqx.field(static=True, default=0)

    def params(self, y, fixed):
        leaves, yi, fi = [], iter(y), iter(fixed)
        for i, is_free in enumerate(self.free_mask):
            if not is_free:
                leaves.append(next(fi))
                continue
            lo, hi = (None, None) if self.map_bounds[i] is None else (
                _thaw(self.map_bounds[i][0]), _thaw(self.map_bounds[i][1]))
            x = to_constrained(self.kinds[i], next(yi), lo, hi)
            if self.checked:
                x = check_leaf(x, self.names[i], self.domains[i])
            leaves.append(x)
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def render(self, y, args):
        return self.render_fn(self.params(y, args[1]), args[3])

    def raw_residuals(self, y, args):
        """render - target in the target's units; a censored sample counts only where the
        model is on the wrong side of it (0 elsewhere)."""
        return censored_residual(self.render(y, args) - args[0], args[4])

    def residuals(self, y, args):
        scale = args[2]
        # in the variables' dtype (a float32 fit stays float32 whatever the renderer promotes to)
        dtype = jax.tree_util.tree_leaves(y)[0].dtype
        r = (self.raw_residuals(y, args) * scale).astype(dtype)
        if self.blur_radius:
            r = gaussian_blur(r, args[5].astype(dtype), self.blur_radius)
        if self.loss == "huber":
            # sqrt(2 huber(r)) with the sign of r: r itself for |r| <= delta, smooth beyond.
            d = self.huber_delta
            a = jnp.abs(r)
            big = a > d
            r = jnp.where(big, jnp.sign(r) * jnp.sqrt(jnp.where(big, 2 * d * a - d * d, 1.0)), r)
        return r

    def loss_value(self, y, args):
        r = self.residuals(y, args)
        return 0.5 * jnp.sum(r * r)


def _is_bounded_solver(solver):
    return isinstance(solver, BoundedLevenbergMarquardt)


class _Setup(eqx.Module):
    problem: _Problem
    y0: list
    args: tuple
    options: dict
    bounded: bool = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    lo: tuple = eqx.field(static=True)
    hi: tuple = eqx.field(static=True)
    params0: Any = None
    noise: Any = None


@eqx.filter_jit
def _render_traced(render_fn, params, extra):
    return render_fn(params, extra)


def _rendered_shape(render_fn, params0, extra):
    """Shape and dtype of `render_fn(params0, extra)`. Through a module-level `filter_jit`, so
    that JAX's trace cache answers a repeated fit of the same problem (tracing the shading
    anew took about 0.1 s per `fit` call); a render function or parameters that cannot be
    hashed as static are traced directly."""
    try:
        return eqx.filter_eval_shape(_render_traced, render_fn, params0, extra)
    except (TypeError, ValueError):
        return jax.eval_shape(lambda p: render_fn(p, extra), params0)


def prepare_target(target, mask, weights, noise, rendered_shape):
    """(image, scale, censor, noise) of a fit: scale = sqrt(weights) * mask / noise per sample
    (0 where masked out), censor the target's int8 censoring (or None)."""
    tgt = as_target(target, mask=mask, noise=noise)
    image = as_float_array(tgt.image, "target")
    if tuple(rendered_shape) != tuple(image.shape):
        raise ValueError(
            f"`target` has shape {tuple(image.shape)} but the render of params0 has shape "
            f"{tuple(rendered_shape)}"
        )
    scale = jnp.ones_like(image)
    if weights is not None:
        weights = as_float_array(weights, "weights")
        try:
            scale = scale * jnp.sqrt(jnp.broadcast_to(weights, image.shape))
        except ValueError as err:
            raise ValueError(f"`weights` {weights.shape} must broadcast to the target "
                             f"{image.shape}") from err
    m = None
    if tgt.mask is not None:
        mask = jnp.asarray(tgt.mask)
        try:
            m = jnp.broadcast_to(mask.reshape(mask.shape + (1,) * (image.ndim - mask.ndim)),
                                 image.shape)
        except ValueError as err:
            raise ValueError(f"`mask` {mask.shape} must broadcast to the target "
                             f"{image.shape}") from err
    # numpy, not jnp: inside a caller's jit a jnp reduction of even a concrete target is traced.
    if not isinstance(image, jax.core.Tracer):
        finite = np.isfinite(np.asarray(image))
        usable = finite if m is None or isinstance(m, jax.core.Tracer) else finite | ~np.asarray(m)
        if not np.all(usable):
            raise ValueError("`target` must be finite where it is used, got NaN or inf (mask "
                             "such pixels with `mask`)")
    if m is not None:
        scale = scale * m.astype(scale.dtype)
        image = jnp.where(m, image, 0.0)
    sigma = None
    if tgt.noise is not None:
        sigma = jnp.asarray(tgt.noise, image.dtype)
        try:
            scale = scale / jnp.broadcast_to(sigma, image.shape)
        except ValueError as err:
            raise ValueError(f"`noise` {sigma.shape} must broadcast to the target "
                             f"{image.shape}") from err
    censor = None
    if tgt.censored is not None:
        censor = jnp.broadcast_to(jnp.asarray(tgt.censored, jnp.int8), image.shape)
    return image, scale, censor, sigma


def setup_problem(render_fn, extra, params0, target, free, mask, weights, loss, huber_delta,
                  bounded_colours, bounds, solver, checked, noise=None, blur=None):
    """The checked problem of one `fit` (`fit_batch` sets each of its problems up with it)."""
    check_choice(loss, "loss", ("l2", "huber"))
    if not callable(render_fn):
        raise TypeError(f"`render_fn` must be callable, got {type(render_fn).__name__}")
    if not (isinstance(solver, optx.AbstractLeastSquaresSolver)
            or isinstance(solver, optx.AbstractMinimiser)):
        raise TypeError(
            "`solver` must be an optimistix least-squares solver or minimiser (e.g. "
            "ds.fitting.BoundedLevenbergMarquardt, optx.LevenbergMarquardt, optx.BFGS, "
            f"optx.OptaxMinimiser), got {type(solver).__name__}"
        )
    bounded = _is_bounded_solver(solver)
    leaves, treedef = jax.tree_util.tree_flatten(params0)
    is_free = tuple(bool(b) for b in jax.tree_util.tree_leaves(free_mask(params0, free)))
    if not any(is_free):
        raise ValueError("`free` selects no parameter leaf")
    domains = tuple(jax.tree_util.tree_leaves(domain_tree(params0, bounded_colours)))
    names = tuple(leaf_names(params0))
    lo, hi = resolve_bounds(params0, leaves, is_free, domains, names, bounds)
    check_start(leaves, is_free, domains, names, lo, hi)
    user_boxed = [bool(bounds is not None and (np.any(a > b0) or np.any(b < b1)))
                  for a, b, b0, b1 in zip(
                      lo, hi,
                      [np.broadcast_to(0.0 if d != "real" else -np.inf, np.shape(x))
                       for x, d in zip(leaves, domains, strict=True)],
                      [np.broadcast_to(np.inf, np.shape(x)) for x in leaves], strict=True)]
    kinds, map_bounds = [], []
    for i, (f, d) in enumerate(zip(is_free, domains, strict=True)):
        if not f:
            kinds.append(None)
            map_bounds.append(None)
        elif d == "unit_vector":
            kinds.append("unit")
            map_bounds.append(None)
        elif bounded:
            kinds.append("box")
            map_bounds.append(None)
        elif d in ("positive", "scale") and not user_boxed[i]:
            kinds.append("exp")
            map_bounds.append(None)
        elif np.all(~np.isfinite(lo[i])) and np.all(~np.isfinite(hi[i])):
            kinds.append("identity")
            map_bounds.append(None)
        else:
            kinds.append("map")
            map_bounds.append((_freeze(lo[i]), _freeze(hi[i])))
    problem = _Problem(render_fn, treedef, is_free, tuple(kinds), tuple(map_bounds), names,
                       domains, loss, float(huber_delta), bool(checked),
                       0 if blur is None else int(blur[1]))
    y0 = []
    for i, (x, f) in enumerate(zip(leaves, is_free, strict=True)):
        if f:
            x = jnp.asarray(x)
            if not jnp.issubdtype(x.dtype, jnp.floating):
                raise TypeError(f"free leaf `{names[i]}` must be a float array, got {x.dtype}")
            mb = map_bounds[i]
            y0.append(to_unconstrained(kinds[i], x, *(
                (None, None) if mb is None else (_thaw(mb[0]), _thaw(mb[1])))))
    fixed = [x for x, f in zip(leaves, is_free, strict=True) if not f]
    rendered = _rendered_shape(render_fn, params0, extra)
    target, scale, censor, sigma = prepare_target(target, mask, weights, noise, rendered.shape)
    args = (target, fixed, scale, extra, censor)
    if blur is not None:
        if len(rendered.shape) < 2:
            raise ValueError("`coarse_to_fine` blurs images: the render must have at least two "
                             f"(row, column) axes, got shape {tuple(rendered.shape)}")
        args = args + (jnp.asarray(blur[0], jnp.asarray(target).dtype),)
    options = {}
    if bounded:
        free_lo = [jnp.asarray(np.where(kinds[i] == "unit", -np.inf, lo[i]), y.dtype)
                   for i, y in zip([j for j, f in enumerate(is_free) if f], y0, strict=True)]
        free_hi = [jnp.asarray(np.where(kinds[i] == "unit", np.inf, hi[i]), y.dtype)
                   for i, y in zip([j for j, f in enumerate(is_free) if f], y0, strict=True)]
        # the y0 leaves are the values themselves: clip rounding of the float conversion
        y0 = [jnp.clip(y, a, b) for y, a, b in zip(y0, free_lo, free_hi, strict=True)]
        options = {"lower": free_lo, "upper": free_hi,
                   "residual_scale": jnp.sqrt(jnp.sum((target * scale) ** 2))}
    free_idx = [i for i, f in enumerate(is_free) if f]
    return _Setup(problem, y0, args, options, bounded, names,
                  tuple(_freeze(lo[i]) for i in free_idx), tuple(_freeze(hi[i]) for i in free_idx),
                  params0, sigma)


def _check_max_steps(max_steps):
    if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer) or max_steps < 1:
        raise ValueError(f"`max_steps` must be an integer >= 1, got {max_steps!r}")


def default_solver(solver, rtol, atol, jacobian, linear_solver):
    """`solver`, or the default `BoundedLevenbergMarquardt` configured by `jacobian` and
    `linear_solver` (which only configure the default)."""
    check_choice(jacobian, "jacobian", JACOBIANS)
    check_choice(linear_solver, "linear_solver", LINEAR_SOLVERS)
    if solver is None:
        return BoundedLevenbergMarquardt(rtol=rtol, atol=atol, jacobian=jacobian,
                                         linear_solver=linear_solver)
    if jacobian != "auto" or linear_solver != "cholesky":
        raise ValueError(
            "`jacobian` and `linear_solver` configure the default solver; with `solver=` set "
            "them on it, e.g. solver=ds.BoundedLevenbergMarquardt(rtol, atol, "
            f"jacobian={jacobian!r}, linear_solver={linear_solver!r})")
    return solver


def _run(problem, solver, y0, args, options, max_steps):
    bounded = _is_bounded_solver(solver)
    if bounded:
        options = dict(options, history_size=max_steps)
    return optx.least_squares(problem.residuals, solver, y0, args, options=options or None,
                              max_steps=max_steps, throw=False)


def _split_call(first, second, third, free, capacity=None):
    if isinstance(first, Scene):
        if third is not None:
            raise TypeError("fit(scene, target, free=...) takes the scene as the starting point "
                            "and no separate params0")
        scene, target = first, second
        image = target.image if isinstance(target, Target) else target
        render_fn, extra, once = scene_render_fn(scene, image, free, capacity)
        return render_fn, extra, scene, target, once
    if capacity is not None:
        raise ValueError("`capacity` applies to fit(scene, target, ...) with a mesh scene; a "
                         "render_fn sizes its own rasterization (rasterize(..., capacity=))")
    if third is None:
        raise TypeError("fit(render_fn, params0, target, free=...) needs a target (or call "
                        "fit(scene, target, free=...))")
    return UserRender(first), None, second, third, False


def solve(render_fn: Callable[[PyTree], Array] | Scene, params0: PyTree, target=None, *, free,
          bounds=None, solver=None, mask=None, weights=None, loss: str = "l2",
          huber_delta: float = 0.1, bounded_colours: bool = False, max_steps: int = 100,
          rtol: float = 1e-8, atol: float = 1e-8, checked: bool = False,
          return_solution: bool = False, jacobian: str = "auto",
          linear_solver: str = "cholesky", capacity: int | None = None, noise=None):
    """The fitted parameters only: pure, jit- and vmap-able, and differentiable with respect to
    `target` (and the fixed parameters) through the implicit function theorem (bound-aware).

    Call forms as `fit`: `solve(render_fn, params0, target, free=...)` or
    `solve(scene, target, free=...)`. With `return_solution=True` returns `(params, solution)`,
    the optimistix `Solution`: `result`, `stats["num_steps"]`, and for the default solver
    `stats["loss"]`, `stats["history"]` (max_steps,), `stats["reason"]` (index into
    `diffshade.fitting.bounded_lm.REASONS`); under vmap each has a leading batch axis.

    Batching: `jax.vmap(lambda t: solve(render_fn, params0, t, free=free))(targets)` fits B
    targets (B, H, W, C); `jax.vmap(lambda p: solve(render_fn, p, target, free=free))(starts)`
    runs B starts (a pytree with leading B). Inside the vmapped while loop every lane runs until
    the last one stops.

    `jacobian` and `linear_solver` configure the default solver, and `capacity` the
    rasterization of a scene whose free leaves move coverage, as in `fit`. A scene traced by
    the caller (e.g. `jax.vmap` over scenes) with free geometry or camera leaves needs
    `capacity`: its slots cannot be counted on the host.
    """
    _check_max_steps(max_steps)
    core, extra, params0, target, _ = _split_call(render_fn, params0, target, free, capacity)
    solver = default_solver(solver, rtol, atol, jacobian, linear_solver)
    s = setup_problem(core, extra, params0, target, free, mask, weights, loss, huber_delta,
                      bounded_colours, bounds, solver, checked, noise)
    stop = jax.lax.stop_gradient
    sol = _run(s.problem, solver, stop(s.y0), stop(s.args), stop(s.options), max_steps)
    y = _implicit.attach(sol.value, s.args, s.problem.residuals, s.options.get("lower"),
                         s.options.get("upper"))
    params = s.problem.params(y, s.args[1])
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
_run_batched = eqx.filter_jit(eqx.filter_vmap(_run, in_axes=(None, None, 0, None, None, None)))


def _message(sol, bounded, steps, max_steps, final, dtype):
    ok = bool(sol.result == optx.RESULTS.successful) and bool(np.isfinite(final))
    if ok:
        why = ""
        if bounded:
            reason = REASONS[int(sol.stats["reason"])]
            why = {"floor": f"no decrease beyond {jnp.dtype(dtype).name} rounding of the loss",
                   "ftol": "relative decrease below rtol",
                   "xtol": "step below atol + rtol |x|",
                   "zero": "zero loss", "gradient": "zero projected gradient"}.get(reason, reason)
            why = f" ({why})"
        return ok, f"converged in {steps} steps{why}, loss {final:.3e}"
    if not np.isfinite(final):
        return ok, f"stopped after {steps} steps with a non-finite loss"
    if steps >= max_steps:
        return ok, f"did not converge: reached max_steps={max_steps}, loss {final:.3e}"
    return ok, f"did not converge after {steps} steps ({sol.result}), loss {final:.3e}"


def _active_bounds(setup, y):
    out = []
    free_names = [n for n, f in zip(setup.names, setup.problem.free_mask, strict=True) if f]
    for name, yi, lo, hi in zip(free_names, y, setup.lo, setup.hi, strict=True):
        v = np.asarray(yi, dtype=float).ravel()
        a, b = _thaw(lo).ravel(), _thaw(hi).ravel()
        for j in range(v.size):
            suffix = f"[{j}]" if v.size > 1 else ""
            if v[j] <= a[j]:
                out.append(f"{name}{suffix} = {a[j]:g} (lower)")
            elif v[j] >= b[j]:
                out.append(f"{name}{suffix} = {b[j]:g} (upper)")
    return tuple(out)


def fit(render_fn: Callable[[PyTree], Array] | Scene, params0: PyTree, target=None, *, free,
        bounds=None, solver=None, mask=None, weights=None, loss: str = "l2",
        huber_delta: float = 0.1, bounded_colours: bool = False, max_steps: int = 100,
        rtol: float = 1e-8, atol: float = 1e-8, progress: bool | Callable[[dict], None] = True,
        starts: int | PyTree | None = None, key=None, screen: int | None = None,
        spread: float = 1.0, checked: bool = False, uncertainty: bool = True,
        jacobian: str = "auto", linear_solver: str = "cholesky",
        capacity: int | None = None, noise=None, coarse_to_fine=None,
        _blur=None) -> FitResult:
    """Fit the parameters that `free` selects so that the render matches `target`.

    Two call forms:

    * `fit(scene, target, free=lambda s: (s.material.diffuse, s.lights[0].position))`: a
      `diffshade.Scene`; `target` is RGB (H, W, 3) or RGBA (H, W, 4) (that many channels of
      `render(scene)` are compared); `result.params` is the fitted Scene. When no free leaf
      changes coverage the scene is rasterized once and only shading runs inside the solve.
      Free geometry or camera leaves of a mesh scene (vertices, `camera.model_view`, ...)
      rasterize at every evaluation, with fixed coverage per evaluation: silhouettes are
      piecewise constant, so the fit sees only the shading's gradients (see `capacity`).
    * `fit(render_fn, params0, target, free=...)`: any traceable `render_fn(params) -> image`
      for custom pipelines; `params0` any pytree of diffshade parameters.

    `target` is an array or a `diffshade.Target` (`ds.load_target("photo.png")`: a linear
    image with its mask, per-sample noise and censored samples). Clipped samples (censored)
    contribute only where the model is on their wrong side (below a sample clipped at the top,
    above one clipped at 0). With a known noise the residuals are whitened by it (the loss is
    then chi^2 / 2) and the result says whether the model explains the target (`explained`,
    `reduced_chi2`).

    Args:
        free: function selecting the leaves (or sub-trees) to fit, like equinox.tree_at's `where`.
        noise: the per-sample noise sigma of the target in its own (linear) units, a scalar
            or an array broadcastable to it; overrides a `Target`'s own noise. None: the
            Target's, or unknown for an array target.
        bounds: extra box bounds, a sequence of `(where, lower, upper)` triples (`where` as
            `free`; lower/upper broadcast to the selected leaves, None for unbounded), e.g.
            `[(lambda s: s.lights[0].position, (-3, -3, -1), (3, 3, 4))]`; intersected with the
            leaves' domains. Unit directions take no bounds.
        solver: an optimistix least-squares solver or minimiser; default
            `BoundedLevenbergMarquardt(rtol, atol)`. Other solvers see the domains and bounds
            through smooth maps (see `diffshade.fitting.domains`).
        mask: optional boolean, broadcastable to the target (or to its leading axes): pixels
            outside the mask are ignored (and-ed with a `Target`'s own mask).
        weights: optional non-negative per-pixel (per-channel) weights of the squared residuals.
        loss: "l2" or "huber" (quadratic up to `huber_delta`, linear beyond; robust to outliers).
        bounded_colours: constrain colour coefficients to [0, 1] instead of [0, inf).
        max_steps: the solver's step limit (>= 1); reaching it is reported, never raised.
        rtol, atol: tolerances of the default solver (see `BoundedLevenbergMarquardt`).
        progress: True prints one line per step (step, loss of the iterate, step size); False is
            silent; a callable receives a dict per step instead. Multi-start fits print one line
            per start at the end instead.
        starts: None (one start, params0); an int K: K starts, the first params0, the others
            drawn around it within the domains and bounds (`key`, `spread`; see
            `diffshade.fitting.multistart.draw_starts`); or a pytree like params0 with a leading
            axis K on the free leaves. All starts are solved in one compiled, vmapped solve.
        key: a `jax.random.key` for drawn starts (default key(0)).
        screen: with an int `starts`, first draw `screen` candidates, evaluate their losses
            (vmapped renders, cheap) and solve from the `starts` best.
        spread: width of the drawn starts around params0 where a leaf has no finite box.
        checked: also check every free leaf at each residual evaluation inside the solve
            (equinox.error_if: finite and in its domain), raising with the leaf's name. Off by
            default: a solver's trial point can overflow (a huge Levenberg-Marquardt step on a
            flat direction), and such a point is rejected by the solver, not an error. The
            starting point is always checked, on the host.
        uncertainty: compute `covariance`, `stderr` and `identifiability` at the solution (one
            Jacobian).
        jacobian: how the default solver forms the Jacobian of the m residuals with respect to
            the n free parameters: "auto" (default: forward mode when n <= m, which is every
            image fit), "fwd" (n JVPs) or "rev" (m VJPs: only for more parameters than
            residuals; hopeless for images). Same fit either way, up to rounding.
        linear_solver: how the default solver solves each damped Gauss-Newton step: "cholesky"
            (default: J^T J from the materialised Jacobian, n x n Cholesky) or "cg"
            (Jacobian-free conjugate gradients, one JVP and one VJP per iteration; the scaling
            is fixed at the start). See `BoundedLevenbergMarquardt` and
            `benchmarks/bench_fit.py --step` for their costs. With `solver=` both must stay at
            their defaults.
        capacity: (triangle, tile) chunk slots of the rasterization inside the solve of a mesh
            scene whose free leaves move coverage. Default: twice the start scene's count
            (counted on the host), rounded up. A trial point that needs more slots renders as
            NaN: the default solver rejects it and shortens the step (so does
            optx.LevenbergMarquardt; other solvers may not recover from a NaN). A fitted scene
            that needs at least 95% of the capacity is reported in `message` and by a
            `RuntimeWarning` (the fit may have stopped at the limit). It must hold the start's
            slots. Only for `fit(scene, ...)` (and `solve`); unused when the scene is
            rasterized once.
        coarse_to_fine: None, or a decreasing sequence of Gaussian blur widths in pixels, e.g.
            `(4, 2, 1)`: the fit first matches the render and the target both blurred by the
            first width, then by the next, each stage starting where the last one ended (at
            most `max_steps` steps each), and ends with the plain fit, whose result (loss, error
            bars, goodness of fit) is the one returned; `steps`, `history` and `seconds` count
            every stage. Blurring widens the basin of convergence of pose, camera and shape
            fits, whose evidence is the edges (the residual of a silhouette moved by more than
            a pixel or two has no gradient pulling it back). The blurred stages share one
            compiled solve. The render must be an image (H, W, ...); not with `starts`.

    Returns:
        A `FitResult`. Non-convergence (step limit, non-finite loss) is reported in
        `result`/`converged`/`message` and as a `RuntimeWarning`, never as an exception; so is
        a scene fit that ends near its `capacity` of chunk slots. A fit whose model does not
        explain its target (known noise) is reported in `explained`/`message` and as a
        `UserWarning`.
    """
    _check_max_steps(max_steps)
    if coarse_to_fine is not None:
        return _coarse_to_fine(coarse_to_fine, locals())
    core, extra, params0, target, _ = _split_call(render_fn, params0, target, free, capacity)
    solver = default_solver(solver, rtol, atol, jacobian, linear_solver)
    setup = setup_problem(core, extra, params0, target, free, mask, weights, loss, huber_delta,
                          bounded_colours, bounds, solver, checked, noise, _blur)
    problem, args = setup.problem, setup.args
    bounded = setup.bounded
    dtype = jax.tree_util.tree_leaves(setup.y0)[0].dtype
    start_results = None

    if starts is None:
        rows = []

        def record(step, this, _accepted, size):
            best = min([float(this)] + [r["loss"] for r in rows])
            row = {"step": int(step), "loss": float(this), "best_loss": best,
                   "step_size": float(size)}
            rows.append(row)
            if callable(progress):
                progress(row)
            elif progress:
                print(f"  step {row['step']:4d}  loss {row['loss']:.6e}  "
                      f"best {row['best_loss']:.6e}  step size {row['step_size']:.3e}",
                      flush=True)

        t = time.perf_counter()
        _RECORDERS.append(record)
        try:
            run_solver = _with_progress(solver) if progress else solver
            sol = _run_jit(problem, run_solver, setup.y0, args, setup.options, max_steps)
            jax.block_until_ready(sol.value)
        finally:
            _RECORDERS.pop()
        seconds = time.perf_counter() - t
        y = sol.value
        steps = int(sol.stats["num_steps"])
        if bounded:
            final = float(sol.stats["loss"])
            history = np.asarray(sol.stats["history"], dtype=float)[:steps]
        else:
            final = float(problem.loss_value(y, args))
            history = np.array([r["loss"] for r in rows], dtype=float)
    else:
        t = time.perf_counter()
        y_starts, screened = _ms.make_starts(setup, starts, key, screen, spread, dtype)
        sol = _run_batched(problem, solver, y_starts, args, setup.options, max_steps)
        jax.block_until_ready(sol.value)
        seconds = time.perf_counter() - t
        if bounded:
            losses = np.asarray(sol.stats["loss"], dtype=float)
        else:
            losses = np.asarray(jax.vmap(problem.loss_value, in_axes=(0, None))(sol.value, args),
                                dtype=float)
        steps_all = np.asarray(sol.stats["num_steps"])
        ok_all = np.asarray(sol.result == optx.RESULTS.successful) & np.isfinite(losses)
        best = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.nan))) if np.any(
            np.isfinite(losses)) else 0
        pick = lambda tree, i=best: jax.tree_util.tree_map(  # noqa: E731
            lambda a: a[i] if eqx.is_array(a) and a.ndim > 0 else a, tree)
        batched_params = jax.vmap(problem.params, in_axes=(0, None))(sol.value, args[1])
        start_params = jax.vmap(problem.params, in_axes=(0, None))(y_starts, args[1])
        start_results = StartResults(params=batched_params, starts=start_params,
                                     loss=losses, steps=steps_all, converged=ok_all, best=best,
                                     screened=screened)
        sol = pick(sol)
        y = sol.value
        steps = int(sol.stats["num_steps"])
        final = float(losses[best])
        history = (np.asarray(sol.stats["history"], dtype=float)[:steps] if bounded
                   else np.array([final]))
        if progress:
            for k in range(losses.shape[0]):
                mark = "  <- best" if k == best else ""
                print(f"  start {k:3d}  steps {int(steps_all[k]):4d}  loss {losses[k]:.6e}  "
                      f"{'converged' if ok_all[k] else 'not converged'}{mark}", flush=True)

    params = problem.params(y, args[1])
    ok, message = _message(sol, bounded, steps, max_steps, final, dtype)
    if start_results is not None:
        message = (f"best of {len(start_results.loss)} starts ({int(start_results.converged.sum())}"
                   f" converged): start {start_results.best} {message}")
    # a scene fit that rasterizes inside the solve and ends near its slot capacity
    overflow = capacity_note(core, params) if isinstance(core, SceneRender) else None
    if overflow:
        message = f"{message}; {overflow}"
    if not ok or overflow:
        warnings.warn(f"fit: {message}", RuntimeWarning, stacklevel=2)
    cov = stderr = ident = None
    noise_known = setup.noise is not None
    p = sum(int(np.size(v)) for v in y)
    whitened = None
    if uncertainty and np.isfinite(final):
        # with a known noise the residuals are whitened: their variance is 1 if the model holds
        cov, stderr, ident, whitened = _unc.uncertainty(
            setup, y, final, sigma2=1.0 if noise_known else None, return_residuals=True)
        p = int(np.sum(ident.relative > ident.tolerance))
    good = _goodness(setup, y, p, whitened) if noise_known and np.isfinite(final) else None
    inflated = False
    if good is not None and good.explained is False:
        message = f"{message}; {good.describe()}"
        if cov is not None:
            cov, stderr, inflated = inflate(cov, stderr, good)
            if inflated:
                message += (f"; stderr inflated by sqrt(reduced chi^2) = "
                            f"{np.sqrt(good.reduced_chi2):.3g}")
        warnings.warn(f"fit: {message}", UserWarning, stacklevel=2)
    if isinstance(params, Scene) and params.camera is not None:
        # a fitted look-at camera: its model_view and recipe from the fitted eye/target/up
        params = eqx.tree_at(lambda s: s.camera, params, params.camera.refreshed())
    return FitResult(params=params, loss=final, steps=steps, result=sol.result, converged=ok,
                     message=message, history=history, seconds=seconds, covariance=cov,
                     stderr=stderr, identifiability=ident,
                     active_bounds=_active_bounds(setup, y) if bounded else (),
                     starts=start_results,
                     cg_steps=int(sol.stats["cg_steps"]) if bounded else 0,
                     noise=_noise_summary(setup.noise),
                     reduced_chi2=None if good is None else good.reduced_chi2,
                     explained=None if good is None else good.explained,
                     goodness=good, stderr_inflated=inflated)


def check_coarse_to_fine(widths) -> tuple[float, ...]:
    """`coarse_to_fine` as a tuple of positive finite floats, in decreasing order."""
    try:
        out = tuple(float(w) for w in widths)
    except TypeError:
        raise TypeError("`coarse_to_fine` must be a sequence of blur widths in pixels, e.g. "
                        f"(4, 2, 1), got {widths!r}") from None
    if not out or not all(np.isfinite(w) and w > 0 for w in out):
        raise ValueError("`coarse_to_fine` must hold one or more positive blur widths in pixels,"
                         f" got {widths!r}")
    if any(b > a for a, b in zip(out, out[1:], strict=False)):
        raise ValueError(f"`coarse_to_fine` widths must decrease (coarse first), got {widths!r}")
    return out


def _coarse_to_fine(widths, kw) -> FitResult:
    """`fit` with `coarse_to_fine`: one fit per blur width, then the plain fit (see `fit`)."""
    widths = check_coarse_to_fine(widths)
    if kw["starts"] is not None:
        raise ValueError("`coarse_to_fine` and `starts` cannot be combined: run the starts "
                         "without it, or fit each start coarse to fine")
    kw = {k: v for k, v in kw.items() if k not in ("coarse_to_fine", "_blur")}
    scene_form = isinstance(kw["render_fn"], Scene)
    if scene_form and kw["capacity"] is None:
        # every stage rasterizes with the first start's slot capacity: one compiled solve
        core = _split_call(kw["render_fn"], kw["params0"], kw["target"], kw["free"])[0]
        if isinstance(core, SceneRender) and core.capacity is not None:
            kw["capacity"] = core.capacity

    def start_of(params):
        # the next stage starts from `params` (a fitted Scene is the next call's scene)
        return dict(render_fn=params) if scene_form else dict(params0=params)

    radius = int(np.ceil(3.0 * widths[0]))           # one compiled solve for every width
    steps, history, seconds, stages = 0, [], 0.0, []
    current = {}
    progress = kw["progress"]
    for width in widths:
        if progress is True:
            print(f"  coarse to fine: blur {width:g} px", flush=True)
        with warnings.catch_warnings():
            # a stage's own ending (step limit, goodness of the blurred fit) is not the fit's
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.simplefilter("ignore", UserWarning)
            stage = fit(**{**kw, **current, "uncertainty": False}, _blur=(width, radius))
        steps += stage.steps
        history.append(np.asarray(stage.history, float))
        seconds += stage.seconds
        stages.append(f"{width:g} px: {stage.steps}")
        current = start_of(stage.params)
    if progress is True:
        print("  coarse to fine: unblurred", flush=True)
    final = fit(**{**kw, **current})
    history.append(np.asarray(final.history, float))
    message = (f"coarse to fine (blur {', '.join(stages)} steps), then {final.steps} steps "
               f"unblurred: {final.message}")
    return eqx.tree_at(lambda r: (r.steps, r.history, r.seconds, r.message), final,
                       (steps + final.steps, np.concatenate(history), seconds + final.seconds,
                        message))


@eqx.filter_jit
def _raw_residuals(problem, y, args):
    return problem.raw_residuals(y, args)


def _goodness(setup, y, p, whitened=None):
    """The chi-squared test (`diffshade.fitting.goodness`) of a fit with known noise at y, from
    the whitened residuals there (`whitened`, as the uncertainty's Jacobian gives them; else
    one render). A loss other than l2 is tested on its plain residuals (one render)."""
    args = setup.args
    scale = np.asarray(args[2], dtype=np.float64)
    if whitened is None or setup.problem.loss != "l2":
        raw = np.asarray(_raw_residuals(setup.problem, y, args), dtype=np.float64)
    else:
        w = np.asarray(whitened, dtype=np.float64)
        raw = np.divide(w, scale, out=np.zeros_like(w), where=scale != 0)
    censor = None if args[4] is None else np.asarray(args[4])
    return goodness_of_fit(raw, scale, np.asarray(setup.noise), censor, p)


def _noise_summary(noise):
    """The sigma a fit used: a float when it is one value, else the (host) array."""
    if noise is None:
        return None
    a = np.asarray(noise, dtype=np.float64)
    if a.size and np.all(a == a.ravel()[0]):
        return float(a.ravel()[0])
    return a


def free_leaf_domains(params, free, *, bounded_colours=False) -> list[tuple[str, str]]:
    """(path, domain) of every leaf that `free` selects: what `fit` will vary, and how (the
    order of `FitResult.covariance`)."""
    mask = free_mask(params, free)
    domains = domain_tree(params, bounded_colours)
    out = []
    for (path, d), m in zip(jax.tree_util.tree_flatten_with_path(domains)[0],
                            jax.tree_util.tree_leaves(mask), strict=True):
        if m:
            out.append((jax.tree_util.keystr(display_path(domains, path)), d))
    return out

