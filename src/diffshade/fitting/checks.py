"""Checked mode: parameter checks that also work inside `jit` (equinox.error_if).

Under `jax.jit` the constructors' checks (shininess >= 0, finite positions, ...) cannot run: a
traced value has no concrete value. `check_params(params)` returns `params` unchanged, with a
runtime check attached to every float leaf: finite, and inside its domain (see
`diffshade._domains`, re-exported by `diffshade.fitting.domains`). A failing check raises at
run time, naming the leaf:

    @jax.jit
    def image(scene):
        return ds.render(ds.check_params(scene))

    image(eqx.tree_at(lambda s: s.material.shininess, scene, -1.0))
    # raises: `material.shininess` outside its domain 'positive' [0.0, inf] ...

`fit(..., checked=True)` (the default) applies it at every residual evaluation of the solve; its
cost there is measured in `benchmarks/bench_fit.py`. Eager calls need none of this: `shade`,
`render`, `shade_fragments` and `fit` check every concrete leaf on the host before they run
(`diffshade._validate.check_values`, one pass over the leaves).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._domains import DOMAIN_BOUNDS, domain_tree, leaf_names

__all__ = ["check_params", "check_leaf"]


def check_leaf(x, name: str, domain: str):
    """`x` with a runtime check that it is finite and within `domain`'s bounds."""
    if not (eqx.is_array(x) and jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)):
        return x
    lo, hi = DOMAIN_BOUNDS.get(domain, (-np.inf, np.inf))
    x = eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"`{name}` is not finite (NaN or inf)")
    if np.isfinite(lo) or np.isfinite(hi):
        bad = jnp.any((x < lo) | (x > hi))
        if domain == "cutoff":
            bad = jnp.any(((x < lo) | (x > hi)) & (x != 180.0))
        x = eqx.error_if(x, bad, f"`{name}` outside its domain {domain!r} [{lo}, {hi}]")
    if domain == "unit_vector" and jnp.ndim(x):
        x = eqx.error_if(x, jnp.any(jnp.sum(x * x, axis=-1) == 0),
                         f"`{name}` is a zero direction")
    if domain == "scale":
        x = eqx.error_if(x, jnp.any(x <= 0), f"`{name}` must be > 0")
    if domain == "attenuation":
        x = eqx.error_if(x, jnp.any(jnp.sum(jnp.atleast_1d(x), axis=-1) <= 0),
                         f"`{name}` (kc, kl, kq) are all 0")
    return x


def check_params(params, *, bounded_colours: bool = False):
    """`params` (any pytree of diffshade lights, materials, scenes) with runtime checks on every
    float leaf that a class declares a domain for (lights, materials, the scene's global ambient
    and background; not geometry or camera): finite and in its domain; errors name the leaf.
    Works under jit, vmap and grad."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    names = leaf_names(params)
    domains = jax.tree_util.tree_leaves(domain_tree(params, bounded_colours, default=""))
    out = [check_leaf(x, n, d) if d else x for x, n, d in zip(leaves, names, domains, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, out)
