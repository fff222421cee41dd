"""Multi-start: starting points drawn around params0 within the domains and bounds.

`fit(..., starts=K, key=jax.random.key(0))` solves from K starts in one compiled, vmapped solve
and reports the best (lowest loss) plus every start's outcome (`FitResult.starts`). Start 0 is
params0 itself; the others are drawn per free leaf component:

| leaf                                  | draw                                                   |
|---------------------------------------|--------------------------------------------------------|
| finite box [a, b] (domain and bounds) | uniform in [a, b]                                      |
| lower bound a only (colours, ...)     | a + (x0 - a) f, f log-uniform in [1/(1+2s), 1+2s];     |
|                                       | a + U(0, s) when x0 = a                                |
| upper bound only                      | mirrored                                               |
| unbounded (positions)                 | x0 + U(-1, 1) s (max |x0| + 1)                         |
| unit direction                        | (u0 + s N(0, I)) / |.|                                 |

with s = `spread`. A box on a point light's position keeps starts (and the solver) out of the
runaway basin where a far, attenuated light imitates a dim directional one.

`screen=M` first draws M candidates (params0 among them), evaluates their losses with vmapped
renders (one residual evaluation each, in chunks of 8) and solves from the K best.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .domains import check_start, to_unconstrained

__all__ = ["make_starts", "draw_starts"]


def _thaw(f):
    shape, values = f
    return np.asarray(values, dtype=float).reshape(shape)


def draw_starts(x0s, kinds, los, his, k, key, spread=1.0):
    """k draws (leading axis k) of each free leaf's natural value; row 0 is x0."""
    out = []
    keys = jax.random.split(key, max(len(x0s), 1))
    for x0, kind, lo, hi, kk in zip(x0s, kinds, los, his, keys, strict=True):
        x0 = np.asarray(x0, dtype=float)
        shape = (k - 1,) + x0.shape
        k1, k2 = jax.random.split(kk)
        u = np.asarray(jax.random.uniform(k1, shape, dtype=jnp.float64
                                          if jax.config.jax_enable_x64 else jnp.float32))
        nrm = np.asarray(jax.random.normal(k2, shape))
        if kind == "unit":
            u0 = x0 / np.linalg.norm(x0, axis=-1, keepdims=True)
            d = u0 + spread * nrm
            draws = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
        else:
            lo_f, hi_f = np.isfinite(lo), np.isfinite(hi)
            box = np.where(lo_f, lo, 0) + u * np.where(lo_f & hi_f, hi - lo, 0)
            g = 1 + 2 * spread
            factor = np.exp((2 * u - 1) * math.log(g))
            above = np.where(x0 > lo, np.where(lo_f, lo, 0) + (x0 - np.where(lo_f, lo, 0))
                             * factor, np.where(lo_f, lo, 0) + u * spread)
            below = np.where(x0 < hi, np.where(hi_f, hi, 0) - (np.where(hi_f, hi, 0) - x0)
                             * factor, np.where(hi_f, hi, 0) - u * spread)
            free = x0 + (2 * u - 1) * spread * (np.max(np.abs(x0)) + 1)
            draws = np.where(lo_f & hi_f, box, np.where(lo_f, above, np.where(hi_f, below, free)))
            draws = np.clip(draws, lo, hi)
        out.append(np.concatenate([x0[None], draws], axis=0))
    return out


def _free_indices(setup):
    return [i for i, f in enumerate(setup.problem.free_mask) if f]


def make_starts(setup, starts, key, screen, spread, dtype):
    """Solver variables of every start (list of leaves with leading K) and the screen count."""
    problem = setup.problem
    idx = _free_indices(setup)
    kinds = [problem.kinds[i] for i in idx]
    los = [_thaw(f) for f in setup.lo]
    his = [_thaw(f) for f in setup.hi]
    leaves0 = jax.tree_util.tree_leaves(setup.params0)
    x0s = [np.asarray(leaves0[i], dtype=float) for i in idx]
    if isinstance(starts, int | np.integer):
        k = int(starts)
        if k < 1:
            raise ValueError(f"`starts` must be >= 1, got {k}")
        n_draw = k
        if screen is not None:
            if int(screen) < k:
                raise ValueError(f"`screen` ({screen}) must be at least `starts` ({k})")
            n_draw = int(screen)
        key = jax.random.key(0) if key is None else key
        natural = draw_starts(x0s, kinds, los, his, n_draw, key, spread)
    else:
        if screen is not None:
            raise ValueError("`screen` applies to drawn starts (`starts=K`), not given ones")
        given = jax.tree_util.tree_leaves(starts)
        if len(given) != len(leaves0):
            raise ValueError("`starts` must be an int or a pytree like params0 with a leading "
                             "axis (the starts) on the free leaves")
        natural = []
        for i in idx:
            a = np.asarray(given[i], dtype=float)
            if a.ndim != np.ndim(leaves0[i]) + 1:
                raise ValueError(f"`starts`: free leaf `{setup.names[i]}` needs a leading starts "
                                 f"axis: shape {np.shape(leaves0[i])} -> (K, ...), got {a.shape}")
            natural.append(a)
        ks = {a.shape[0] for a in natural}
        if len(ks) != 1:
            raise ValueError(f"`starts`: free leaves disagree on the number of starts: {ks}")
        k = n_draw = ks.pop()
        for j in range(k):
            check_start([a[j] for a in natural], [True] * len(idx),
                        [problem.domains[i] for i in idx],
                        [f"{setup.names[i]} (start {j})" for i in idx], los, his)
    ys = []
    for a, kind, lo, hi, y0 in zip(natural, kinds, los, his, setup.y0, strict=True):
        mb = problem.map_bounds[idx[len(ys)]]
        lo_m, hi_m = (None, None) if mb is None else (_thaw(mb[0]), _thaw(mb[1]))
        v = jax.vmap(lambda x, kind=kind, lo_m=lo_m, hi_m=hi_m: to_unconstrained(
            kind, x, lo_m, hi_m))(jnp.asarray(a, y0.dtype))
        if kind == "box":
            v = jnp.clip(v, jnp.asarray(lo, y0.dtype), jnp.asarray(hi, y0.dtype))
        ys.append(v.astype(y0.dtype))
    screened = 0
    if n_draw > k:
        loss = jax.jit(lambda yy, args: jax.lax.map(lambda y: problem.loss_value(y, args), yy,
                                                    batch_size=8))
        losses = np.asarray(loss(ys, setup.args), dtype=float)
        losses = np.where(np.isfinite(losses), losses, np.inf)
        order = np.argsort(losses, kind="stable")[:k]
        ys = [v[jnp.asarray(order)] for v in ys]
        screened = n_draw
    return ys, screened
