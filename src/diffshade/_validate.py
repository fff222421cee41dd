"""Argument checking shared by the parameter classes and the public functions.

Checks run only on concrete values: inside `jit`/`vmap`/`grad` the arguments are tracers and the
checks that need values are skipped (shapes are still checked), so validation never breaks tracing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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
