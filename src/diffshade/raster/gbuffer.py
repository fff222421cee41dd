"""Analytic G-buffers: exact per-pixel surface points and normals, without a rasterizer.

`sphere_gbuffer` casts one ray per pixel centre from the eye (the eye-space origin, looking down -z
through a `gluPerspective`-style frustum) and intersects it with a sphere in closed form. The result
feeds `shade` directly, which makes it the cleanest test bed for the lighting equation and for
fitting: there is no discretisation of the geometry at all.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._validate import vector3

__all__ = ["GBuffer", "sphere_gbuffer"]


class GBuffer(eqx.Module):
    """Per-pixel eye-space geometry; row 0 is the top of the image.

    Attributes:
        points: (H, W, 3) surface points (the far point of the ray at the background).
        normals: (H, W, 3) unit outward normals (zero at the background).
        mask: (H, W) True where a surface was hit.
    """

    points: Float[Array, "H W 3"]
    normals: Float[Array, "H W 3"]
    mask: Bool[Array, "H W"]


def sphere_gbuffer(width: int, height: int, *, center=(0.0, 0.0, -3.0), radius: float = 1.0,
                   fovy: float = 45.0, dtype=None) -> GBuffer:
    """Ray-cast a sphere: exact points and normals at the pixel centres.

    Args:
        width, height: image size in pixels.
        center: (3,) sphere centre in eye space (in front of the eye means z < 0).
        radius: sphere radius > 0.
        fovy: vertical field of view in degrees (as `gluPerspective`); square pixels.
        dtype: float dtype of the result (default: JAX's default float).

    Returns:
        A `GBuffer` whose background pixels carry zero normals and `mask == False`.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"`width` and `height` must be positive, got {width} x {height}")
    if not radius > 0:
        raise ValueError(f"`radius` must be > 0, got {radius}")
    if not 0 < fovy < 180:
        raise ValueError(f"`fovy` must be in (0, 180) degrees, got {fovy}")
    dtype = dtype or jnp.result_type(float)
    c = vector3(center, "center").astype(dtype)
    t = math.tan(math.radians(fovy) / 2)
    # Pixel centres; row 0 at the top, so y decreases with the row index.
    xs = (2 * (jnp.arange(width, dtype=dtype) + 0.5) / width - 1) * t * width / height
    ys = (1 - 2 * (jnp.arange(height, dtype=dtype) + 0.5) / height) * t
    dx, dy = jnp.meshgrid(xs, ys)
    dz = -jnp.ones_like(dx)
    inv = 1 / jnp.sqrt(dx * dx + dy * dy + 1)
    dx, dy, dz = dx * inv, dy * inv, dz * inv
    # |s d - c|^2 = r^2  ->  s^2 - 2 s (d.c) + |c|^2 - r^2 = 0
    b = dx * c[0] + dy * c[1] + dz * c[2]
    disc = b * b - (c @ c - radius * radius)
    hit = disc >= 0
    s = b - jnp.sqrt(jnp.where(hit, disc, 0.0))
    hit = hit & (s > 0)
    s = jnp.where(hit, s, 1.0)
    points = jnp.stack([s * dx, s * dy, s * dz], -1)
    normals = jnp.where(hit[..., None], (points - c) / radius, 0.0)
    return GBuffer(points=points, normals=normals, mask=hit)
