"""Parameter domains and bounds: what a free leaf may take, and how the solver sees it.

Domains are declared once on the parameter classes (`PointLight.domains`, `Material.domains`,
`Scene.domains`, ...) and give each leaf its natural bounds:

| domain        | fields                                   | bounds       | map (other solvers)        |
|---------------|------------------------------------------|--------------|----------------------------|
| nonnegative   | colours, intensities, spot exponent      | [0, inf)     | softplus(z)                |
| positive      | shininess                                | [0, inf)     | exp(z)                     |
| scale         | a pose's uniform scale (> 0)             | [0, inf)     | exp(z)                     |
| attenuation   | (kc, kl, kq)                             | [0, inf)     | softplus(z)                |
| cutoff        | spot cutoff (degrees)                    | [0, 90]      | 90 sigmoid(z)              |
| unit_interval | alpha, background                        | [0, 1]       | sigmoid(z)                 |
| real          | positions                                | (-inf, inf)  | z                          |
| unit_vector   | directions                               | none         | z / |z| (both solvers)     |

User bounds (`bounds=[(where, lower, upper), ...]`) intersect these. The default solver
(`BoundedLevenbergMarquardt`) works on the values themselves and keeps them in the box; any other
optimistix solver gets the map in the last column (for a user box [a, b]: a + (b - a) sigmoid(z);
for [a, inf): a + softplus(z)), whose boundary lies at infinity.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

# The domain knowledge lives below shading/, raster/ and fitting/ (diffshade._domains), so that
# the eager checks of shade and render use it too; these names stay importable from here.
from .._domains import COLOUR_FIELDS as COLOUR_FIELDS
from .._domains import DOMAIN_BOUNDS as DOMAIN_BOUNDS
from .._domains import domain_error
from .._domains import domain_tree as domain_tree
from .._domains import leaf_names as leaf_names

__all__ = ["domain_tree", "leaf_names", "free_mask", "DOMAIN_BOUNDS", "COLOUR_FIELDS",
           "resolve_bounds", "check_start", "to_unconstrained", "to_constrained"]

_TINY = 1e-6


def free_mask(params, where, what="free"):
    """Booleans like `params`: True on the leaves that `where` selects (equinox.tree_at's
    `where`)."""
    false_tree = jax.tree_util.tree_map(lambda _: False, params)
    try:
        return eqx.tree_at(where, false_tree,
                           replace_fn=lambda node: jax.tree_util.tree_map(lambda _: True, node))
    except Exception as err:
        raise ValueError(
            f"`{what}` must be a function selecting leaves or sub-trees of the parameters, like "
            "the `where` of equinox.tree_at (e.g. lambda s: (s.material.diffuse, "
            f"s.lights[0].position)): {err}"
        ) from err


def _as_bound_list(bounds):
    if bounds is None:
        return []
    if isinstance(bounds, tuple) and len(bounds) == 3 and callable(bounds[0]):
        return [bounds]
    try:
        items = list(bounds)
    except TypeError as err:
        raise TypeError("`bounds` must be a sequence of (where, lower, upper) triples, e.g. "
                        "[(lambda s: s.lights[0].position, (-3, -3, -1), (3, 3, 4))]") from err
    for item in items:
        if not (isinstance(item, tuple | list) and len(item) == 3 and callable(item[0])):
            raise TypeError("each entry of `bounds` must be a triple (where, lower, upper) with "
                            f"`where` a function like `free`, got {item!r}")
    return items


def resolve_bounds(params, leaves, is_free, domains, names, bounds):
    """Lower and upper bounds (float64 NumPy, shaped like each leaf) of every leaf: the domain's
    bounds intersected with the user's `bounds`. Raises ValueError naming the leaf when a lower
    bound exceeds its upper bound or a unit direction gets bounds."""
    lo = [np.broadcast_to(np.float64(DOMAIN_BOUNDS.get(d, (-np.inf, np.inf))[0]),
                          np.shape(x)).copy() for x, d in zip(leaves, domains, strict=True)]
    hi = [np.broadcast_to(np.float64(DOMAIN_BOUNDS.get(d, (-np.inf, np.inf))[1]),
                          np.shape(x)).copy() for x, d in zip(leaves, domains, strict=True)]
    for where, lower, upper in _as_bound_list(bounds):
        mask = jax.tree_util.tree_leaves(free_mask(params, where, "bounds"))
        if not any(mask):
            raise ValueError("an entry of `bounds` selects no parameter leaf")
        for i, m in enumerate(mask):
            if not m:
                continue
            if domains[i] == "unit_vector":
                raise ValueError(f"`bounds` on `{names[i]}`: a unit direction keeps its own map "
                                 "(z / |z|) and takes no bounds")
            shape = np.shape(leaves[i])
            try:
                a = np.broadcast_to(np.asarray(-np.inf if lower is None else lower, float), shape)
                b = np.broadcast_to(np.asarray(np.inf if upper is None else upper, float), shape)
            except ValueError as err:
                raise ValueError(f"`bounds` for `{names[i]}`: lower {np.shape(lower)} and upper "
                                 f"{np.shape(upper)} must broadcast to the leaf's shape "
                                 f"{shape}") from err
            if np.any(np.isnan(a)) or np.any(np.isnan(b)):
                raise ValueError(f"`bounds` for `{names[i]}` contain NaN")
            lo[i] = np.maximum(lo[i], a)
            hi[i] = np.minimum(hi[i], b)
    for i, f in enumerate(is_free):
        if f and np.any(lo[i] > hi[i]):
            raise ValueError(f"`bounds` for `{names[i]}`: lower bound {lo[i].tolist()} exceeds "
                             f"upper bound {hi[i].tolist()} (after intersecting with the "
                             f"{domains[i]!r} domain {DOMAIN_BOUNDS[domains[i]]})")
    return lo, hi


def _natural_domain(domain: str, name: str) -> str:
    """The domain a fixed leaf's value must lie in: a colour that `bounded_colours` limits to
    [0, 1] for the search is a valid fixed value above 1 (colours are unclamped)."""
    if domain == "unit_interval" and name.rsplit(".", 1)[-1] in COLOUR_FIELDS:
        return "nonnegative"
    return domain


def check_start(leaves, is_free, domains, names, lo, hi):
    """ValueError naming the leaf when a value of the start is NaN/inf or outside its domain:
    every leaf, fixed or free (a fixed NaN would otherwise surface only as a non-finite loss
    after the solve); free leaves must also lie within their bounds (`lo`, `hi`: the domain
    intersected with the user's `bounds`)."""
    fixed = [i for i, f in enumerate(is_free) if not f
             and not jax.dtypes.issubdtype(getattr(leaves[i], "dtype", float), jax.dtypes.extended)]
    if fixed and not any(isinstance(leaves[i], jax.core.Tracer) for i in fixed):
        values = jax.device_get([leaves[i] for i in fixed])      # one host transfer
        for i, v in zip(fixed, values, strict=True):
            msg = domain_error(v, names[i], _natural_domain(domains[i], names[i]))
            if msg is not None:
                raise ValueError(f"{msg} (fixed in this fit)")
    for x, f, d, name, a, b in zip(leaves, is_free, domains, names, lo, hi, strict=True):
        if not f or isinstance(x, jax.core.Tracer):
            continue
        v = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"the start of `{name}` must be finite, got {v.tolist()}")
        if d == "unit_vector":
            if np.any(np.sum(v * v, axis=-1) == 0):
                raise ValueError(f"the start of `{name}` must be a non-zero direction")
            continue
        if d == "cutoff" and np.any(v == 180.0):
            raise ValueError(f"a free spot cutoff `{name}` must start in [0, 90] degrees, got "
                             "180 (no cone), which has no neighbourhood to search")
        bad = (v < a) | (v > b)
        if np.any(bad):
            raise ValueError(f"the start of `{name}` = {v.tolist()} lies outside its bounds "
                             f"[{a.tolist()}, {b.tolist()}] ({d} domain and `bounds`)")
        if d == "attenuation" and not np.all(np.atleast_1d(v).sum(-1) > 0):
            raise ValueError(f"the start of `{name}` (kc, kl, kq) must not all be 0, got "
                             f"{v.tolist()}")


# ----------------------------------------------------------------------------------------------
# Maps for solvers without bounds


def _softplus_inv(u):
    return u + jnp.log(-jnp.expm1(-u))


def to_unconstrained(kind, x, lo, hi):
    """The solver's variable for a leaf value `x` (see `to_constrained`)."""
    x = jnp.asarray(x)
    if kind == "unit":
        return x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    if kind in ("box", "identity"):
        return x
    if kind == "exp":
        return jnp.log(jnp.maximum(x, _TINY))
    lo_f, hi_f = np.isfinite(lo), np.isfinite(hi)
    a = jnp.asarray(np.where(lo_f, lo, 0.0), x.dtype)
    b = jnp.asarray(np.where(hi_f, hi, 1.0), x.dtype)
    both = jnp.clip((x - a) / jnp.where(b > a, b - a, 1.0), _TINY, 1 - _TINY)
    z_both = jnp.log(both) - jnp.log1p(-both)
    z_lo = _softplus_inv(jnp.maximum(x - a, _TINY))
    z_hi = -_softplus_inv(jnp.maximum(b - x, _TINY))
    return jnp.where(lo_f & hi_f, z_both, jnp.where(lo_f, z_lo, jnp.where(hi_f, z_hi, x)))


def to_constrained(kind, z, lo, hi):
    """A leaf value from the solver's variable: identity in the box (bounded solver), the map of
    the module docstring otherwise, z / |z| for unit directions."""
    if kind == "unit":
        sq = jnp.sum(z * z, axis=-1, keepdims=True)
        return z / jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
    if kind in ("box", "identity"):
        return z
    if kind == "exp":
        return jnp.exp(z)
    lo_f, hi_f = np.isfinite(lo), np.isfinite(hi)
    a = jnp.asarray(np.where(lo_f, lo, 0.0), z.dtype)
    b = jnp.asarray(np.where(hi_f, hi, 1.0), z.dtype)
    return jnp.where(lo_f & hi_f, a + (b - a) * jax.nn.sigmoid(z),
                     jnp.where(lo_f, a + jax.nn.softplus(z),
                               jnp.where(hi_f, b - jax.nn.softplus(-z), z)))
