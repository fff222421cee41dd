"""Terrain helpers: normals of a height field and the sun's direction, for hill shading.

Contour maps are usually drawn over a hill-shaded rendering; with these two, a pure-diffuse
``ds.shade`` of a DEM equals matplotlib's ``LightSource.hillshade`` (tested).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["terrain_normals", "sun_direction"]


def _check_field_shape(shape, name="field") -> None:
    if len(shape) != 2:
        raise ValueError(
            f"`{name}` must be a 2-D array of shape (H, W), got an array of shape {tuple(shape)}"
        )



def terrain_normals(
    z: Float[Array, "H W"], *, dx: float = 1.0, dy: float = 1.0, vert_exag: float = 1.0
) -> Float[Array, "H W 3"]:
    """Unit normals of the height field ``height = vert_exag * z[row, col]`` (differentiable).

    Frame (map convention, as matplotlib's ``LightSource``): x points east along columns
    (spacing ``dx``), y points north, i.e. *up the rows* (row 0 is the northern edge, spacing
    ``dy``), z points up.  Slopes come from central differences (``jnp.gradient``; one-sided at
    the border), so ``n = (-dh/dx, -dh/dy, 1) / |.|``.
    """
    z = jnp.asarray(z)
    _check_field_shape(z.shape, "z")
    if not jnp.issubdtype(z.dtype, jnp.floating):
        z = z.astype(jnp.result_type(float))
    h = vert_exag * z
    d_row, d_col = jnp.gradient(h)
    hx = d_col / dx
    hy = -d_row / dy  # rows run south
    n = jnp.stack([-hx, -hy, jnp.ones_like(hx)], axis=-1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)  # norm >= 1: no guard needed


def sun_direction(azimuth: float, altitude: float) -> np.ndarray:
    """Unit vector towards a distant light in the frame of :func:`terrain_normals`.

    ``azimuth``: degrees clockwise from north; ``altitude``: degrees above the horizon (as
    matplotlib's ``LightSource(azdeg, altdeg)``).  Returns a float64 (3,) array.
    """
    az = math.radians(90.0 - azimuth)
    alt = math.radians(altitude)
    return np.array([math.cos(az) * math.cos(alt), math.sin(az) * math.cos(alt), math.sin(alt)])

