"""Argument checking shared by the parameter classes and the public functions.

Checks run only on concrete values: inside `jit`/`vmap`/`grad` the arguments are tracers and the
checks that need values are skipped (shapes are still checked), so validation never breaks tracing.

`check_values` is the check of whole parameter trees that the public entries (`shade`,
`render`, `shade_fragments`, `rasterize_scene`) run before any work: every leaf, however it was
set (constructor, `eqx.tree_at`, `Scene.replace`), finite and in the domain its class declares
(`diffshade._domains`), named by its path (`lights[0].position`). `fit` checks its start the
same way (`diffshade.fitting.domains.check_start`, fixed leaves included).
"""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import numpy as np

from ._domains import DOMAIN_BOUNDS, display_path, domain_error, leaf_domain, path_name


def is_concrete(x) -> bool:
    """True when `x` holds values (not a tracer under a JAX transformation)."""
    return not isinstance(x, jax.core.Tracer)


def as_float_array(x, name: str):
    """Convert `x` to a floating JAX array, keeping an existing floating dtype.

    Python scalars, lists and integer arrays become the default float dtype (float64 when
    `jax_enable_x64` is on, else float32).
    """
    dtype = getattr(x, "dtype", None)
    if dtype is not None and jnp.issubdtype(dtype, jnp.floating):
        return jnp.asarray(x)
    if isinstance(x, jax.core.Tracer):
        return x.astype(jnp.result_type(float))
    try:
        arr = np.asarray(x)
    except Exception as err:
        raise TypeError(f"`{name}` must be array-like, got {type(x).__name__}") from err
    if not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool
            or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"`{name}` must be real numbers, got {arr.dtype} ({type(x).__name__})")
    return jnp.asarray(arr, dtype=jnp.result_type(float))


def check_finite(x, name: str) -> None:
    if is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"`{name}` must be finite, got NaN or inf in {np.asarray(x)!r}")


def check_nonnegative(x, name: str) -> None:
    if is_concrete(x) and bool(np.any(np.asarray(x) < 0)):
        raise ValueError(f"`{name}` must be >= 0, got {np.asarray(x)!r}")


def single_vector3(x, name: str):
    """One (3,) float array, finite where concrete (a point, a direction, an offset)."""
    v = as_float_array(x, name)
    if v.shape != (3,):
        raise ValueError(f"`{name}` must have shape (3,), got shape {tuple(v.shape)}")
    check_finite(v, name)
    return v


def vector3(x, name: str):
    """A (*batch, 3) float array; checks the trailing axis and finiteness."""
    arr = as_float_array(x, name)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"`{name}` must have shape (..., 3), got shape {tuple(arr.shape)}")
    check_finite(arr, name)
    return arr


def rgb(x, name: str, *, nonnegative: bool = True):
    """An RGB triple (*batch, 3); a scalar (or shape (*batch, 1)) broadcasts to grey."""
    arr = as_float_array(x, name)
    if arr.ndim == 0:
        arr = jnp.broadcast_to(arr, (3,))
    elif arr.shape[-1] == 1:
        arr = jnp.broadcast_to(arr, arr.shape[:-1] + (3,))
    elif arr.shape[-1] != 3:
        raise ValueError(
            f"`{name}` must be a scalar or an RGB triple of shape (..., 3), got shape "
            f"{tuple(arr.shape)}"
        )
    check_finite(arr, name)
    if nonnegative:
        check_nonnegative(arr, name)
    return arr


def scalar(x, name: str):
    """A float array of shape (*batch,) or ()."""
    arr = as_float_array(x, name)
    check_finite(arr, name)
    return arr


def check_choice(value, name: str, choices) -> None:
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {sorted(choices)!r}, got {value!r}")


# ----------------------------------------------------------------------------------------------
# Value checks of whole parameter trees (the public entries: shade, render, shade_fragments, fit)

# Leaves of at least this many elements (geometry, G-buffers) are checked one by one; the small
# ones (lights, materials, matrices, colours, small meshes) are concatenated and checked by a few
# NumPy operations on one vector: measured 0.07-0.09 ms for a whole scene (18 leaves, CPU),
# against 0.13-0.15 ms leaf by leaf with `domain_error` (numpy's per-call overhead dominates).
_BIG = 4096
# Domains with more than a box to check (180 = no cone; rows not all zero): leaf by leaf.
_SPECIAL = ("cutoff", "attenuation", "unit_vector", "scale")
_CACHE: dict = {}
_CACHE_SIZE = 256
_NESTED = threading.local()


def _plan(trees, treedef):
    """(names, domains) of the leaves of `trees` ((root name, pytree, default domain)
    triples), from the classes' `domains`, and a dict for `_layout`: a function of the tree
    structure, remembered per structure."""
    key = (tuple((root, default) for root, _, default in trees), treedef)
    try:
        hit = _CACHE.get(key)
    except TypeError:                       # an unhashable static field: no cache
        key, hit = None, None
    if hit is not None:
        return hit
    names, domains = [], []
    for root, tree, default in trees:
        for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
            names.append(path_name(display_path(tree, path), root))
            domains.append(leaf_domain(tree, path, default=default))
    plan = (tuple(names), tuple(domains), {})
    if key is not None:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.clear()
        _CACHE[key] = plan
    return plan


def _entry(item):
    """(root, tree, default domain) from a (root, tree) pair or a (root, value, domain) triple;
    a tuple or list value of a triple (e.g. `eye=(0, 0, 0)`) is read as one array."""
    if len(item) == 2:
        return item[0], item[1], "real"
    root, tree, domain = item
    if isinstance(tree, tuple | list):
        try:
            tree = np.asarray(tree, dtype=np.float64)
        except (TypeError, ValueError):
            pass
    return root, tree, domain


_MAX = np.finfo(np.float64).max


def _numeric(x):
    """`x`, or None for a leaf with no numeric values to check (a PRNG key, an object)."""
    dtype = getattr(x, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.extended):
        return None
    return x


def _layout(values, domains, layouts):
    """(small, special, lower, upper): the leaves checked in one concatenated vector against
    the bounds `lower <= x <= upper` per element (infinite bounds as +-float64 max, so that
    the two comparisons also reject NaN and inf), and those checked one by one."""
    key = tuple((v.dtype.kind, v.size) for v in values)
    hit = layouts.get(key)
    if hit is not None:
        return hit
    small, special, lo, hi = [], [], [], []
    for i, ((kind, size), d) in enumerate(zip(key, domains, strict=True)):
        if kind not in "fiu":
            continue                        # masks, non-numeric leaves
        if size >= _BIG:
            special.append((i, None))
            continue
        if d in _SPECIAL:
            special.append((i, d))
        a, b = DOMAIN_BOUNDS.get(d, (-np.inf, np.inf))
        b = 180.0 if d == "cutoff" else b   # (90, 180) is rejected by its own check
        small.append(i)
        lo.append(np.full(size, max(a, -_MAX)))
        hi.append(np.full(size, min(b, _MAX)))
    lo = np.concatenate(lo) if lo else np.zeros(0)
    hi = np.concatenate(hi) if hi else np.zeros(0)
    if len(layouts) >= 16:
        layouts.clear()
    layouts[key] = hit = (tuple(small), tuple(special), lo, hi)
    return hit


def check_values(*trees) -> None:
    """Check every leaf of `trees` eagerly: finite and within the domain its class declares
    (`diffshade._domains`); ValueError naming the first bad leaf, e.g. "`lights[0].position`
    must be finite, got [nan  1.  2.]".

    Each entry is a pair (root name, pytree), whose undeclared leaves need only be finite, or
    a triple (root name, value, domain) for a plain value (`("global_ambient", ga,
    "nonnegative")`). The root name is prefixed: ("material", m) gives `material.shininess`;
    ("", scene) the scene's own paths (`lights[0].position`, `camera.model_view`,
    `geometry.vertices`). Entries whose value is None are skipped.

    One host pass over the leaves: on the CPU each leaf is read in place (`np.asarray`), on an
    accelerator all are fetched with one `jax.device_get`; the small leaves are checked as one
    concatenated vector, large ones (vertices, G-buffers: >= 4096 elements) one by one. About
    0.08 ms for a whole mesh scene on the CPU (see benchmarks/bench_fit.py --checks).
    Nothing is checked when any leaf is a tracer (under jit, vmap, grad the values do not
    exist yet: `diffshade.check_params` checks at run time there), nor inside
    `nested_checks_done()` (an outer entry, e.g. `render` around `shade_fragments`, has checked
    the same values under its own names)."""
    if getattr(_NESTED, "depth", 0):
        return
    trees = tuple(_entry(item) for item in trees if item[1] is not None)
    leaves, treedef = jax.tree_util.tree_flatten(tuple(tree for _, tree, _ in trees))
    if not leaves:
        return
    for x in leaves:
        if isinstance(x, jax.core.Tracer):
            return
    leaves = [_numeric(x) for x in leaves]
    if jax.default_backend() == "cpu":
        values = [np.asarray(x) for x in leaves]
    else:
        values = [np.asarray(v) for v in jax.device_get(leaves)]
    names, domains, layouts = _plan(trees, treedef)
    small, special, lo, hi = _layout(values, domains, layouts)
    bad = False
    if small:
        flat = np.concatenate([values[i].ravel() for i in small])
        bad = not ((flat >= lo) & (flat <= hi)).all()
    if not bad:
        for i, d in special:
            v = values[i]
            if d is None:
                bad = domain_error(v, names[i], domains[i]) is not None
            elif d == "cutoff":
                bad = not ((v <= 90) | (v == 180)).all()
            elif d == "attenuation":
                bad = not (np.atleast_1d(v).sum(-1) > 0).all()
            elif d == "scale":
                bad = not (v > 0).all()
            else:                           # unit_vector
                bad = v.ndim > 0 and not ((v * v).sum(-1) > 0).all()
            if bad:
                break
    if bad:                                 # name the first bad leaf, in order
        for v, name, d in zip(values, names, domains, strict=True):
            msg = domain_error(v, name, d)
            if msg is not None:
                raise ValueError(msg)


class nested_checks_done:
    """Context manager: the public entries called inside skip `check_values` (the caller has
    checked the same values, under the caller's names)."""

    def __enter__(self):
        _NESTED.depth = getattr(_NESTED, "depth", 0) + 1
        return self

    def __exit__(self, *exc):
        _NESTED.depth -= 1
        return False
