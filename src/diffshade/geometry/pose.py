"""Poses: an object's scale, rotation and translation as differentiable parameters.

A `Transform` maps object coordinates to world coordinates (the space the camera's
`model_view` starts from):

    p_world = translation + R(rotation) @ (scale * p_object)

scale first, then rotation, then translation, as the OpenGL matrix stack
`glTranslate(t); glRotate(...); glScale(s)` applies them to a vertex. As a 4x4 matrix (column
vectors, `diffshade.transforms`' conventions): `matrix() = translate(t) @ R4 @ scale(s)`.

`rotation` is a rotation vector (axis-angle): its direction is the axis, its length the angle in
DEGREES (the package's angle unit), counter-clockwise looking from the tip of the axis towards
the origin (right-hand rule), as `glRotate`. It is `scipy.spatial.transform.Rotation.from_rotvec(
rotation, degrees=True)`. The zero vector is the identity.

The rotation matrix is Rodrigues' formula with w = rotation * pi / 180, theta = |w|, K = [w]x:

    R = I + A K + B K^2,    A = sin(theta) / theta,    B = (1 - cos(theta)) / theta^2

written with theta^2 = w.w (no square root at 0) and B = (sin(theta / 2) / (theta / 2))^2 / 2
(no cancellation in 1 - cos), and with their Taylor series below theta = 0.1 rad, selected by a
"double where" (the other branch is evaluated at a safe argument, so that a NaN there cannot
poison the gradient). Value, forward and reverse derivatives are finite and exact at zero
rotation and smooth across the switch (the series are exact to float64 rounding there).
"""

from __future__ import annotations

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array, check_finite, is_concrete, single_vector3
from .mesh import Mesh

__all__ = ["Transform", "rotation_matrix", "transform_mesh", "is_identity"]

_DEG = math.pi / 180.0
_SMALL = 1e-2            # theta^2 below which the series are used (theta < 0.1 rad, 5.7 degrees)


def _series_a(t2):
    """sin(t)/t as a series in t^2 (error below t^8 / 9! at t^2 < 0.01: ~3e-14)."""
    return 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0))


def _series_b(t2):
    """(1 - cos t)/t^2 as a series in t^2."""
    return 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0))


def rotation_matrix(rotation: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """The (*batch, 3, 3) rotation matrix of rotation vectors (*batch, 3) in degrees (see the
    module docstring); finite value and derivatives of every order at the zero vector."""
    r = jnp.asarray(rotation)
    w = r * jnp.asarray(_DEG, r.dtype)
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < _SMALL
    safe = jnp.where(small, 1.0, t2)          # the exact branch never sees theta = 0
    t = jnp.sqrt(safe)
    half = jnp.sin(0.5 * t) / (0.5 * t)
    a = jnp.where(small, _series_a(t2), jnp.sin(t) / t)
    b = jnp.where(small, _series_b(t2), 0.5 * half * half)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y], -1),
                   jnp.stack([z, zero, -x], -1),
                   jnp.stack([-y, x, zero], -1)], -2)
    eye = jnp.eye(3, dtype=k.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


class Transform(eqx.Module):
    """An object's pose: `p_world = translation + R(rotation) @ (scale * p_object)`.

    Args:
        translation: (3,) offset in world units.
        rotation: (3,) rotation vector in degrees: axis = direction, angle = length
            (right-hand rule; `Rotation.from_rotvec(rotation, degrees=True)`).
        scale: () uniform scale factor, > 0.

    All three are differentiable leaves (`fit` domains: translation and rotation real, scale
    "scale": > 0, checked by `render` and `fit` however it was set; the default solver bounds
    it below by 0, other solvers see exp(z)). `matrix()` is the (4, 4) object -> world
    matrix, `apply(points)` maps points (*batch, 3).
    """

    translation: Float[Array, "3"]
    rotation: Float[Array, "3"]
    scale: Float[Array, ""]

    domains: ClassVar[dict[str, str]] = {"translation": "real", "rotation": "real",
                                         "scale": "scale"}

    def __init__(self, translation: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
                 rotation: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
                 scale: Float[ArrayLike, ""] | float = 1.0):
        self.translation = single_vector3(translation, "translation")
        self.rotation = single_vector3(rotation, "rotation")
        s = as_float_array(scale, "scale")
        if s.shape != ():
            raise ValueError(f"`scale` must be a scalar (a uniform scale), got shape "
                             f"{tuple(s.shape)}")
        check_finite(s, "scale")
        if is_concrete(s) and not float(s) > 0:
            raise ValueError(f"`scale` must be > 0, got {float(s)!r}")
        self.scale = s

    def rotation_matrix(self) -> Float[Array, "3 3"]:
        """(3, 3) R(rotation)."""
        return rotation_matrix(self.rotation)

    def matrix(self) -> Float[Array, "4 4"]:
        """(4, 4) object -> world matrix translate(t) @ R @ scale(s) (column vectors)."""
        r = self.rotation_matrix() * self.scale
        top = jnp.concatenate([r, self.translation[:, None].astype(r.dtype)], 1)
        return jnp.concatenate([top, jnp.eye(4, dtype=r.dtype)[3:]], 0)

    def apply(self, points: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """World positions (*batch, 3) of object-space points (*batch, 3)."""
        p = jnp.asarray(points)
        r = self.rotation_matrix().astype(p.dtype)
        return (self.scale.astype(p.dtype) * p) @ r.T + self.translation.astype(p.dtype)

    def apply_normals(self, normals: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """Normals (*batch, 3) mapped to world space: R n (a positive uniform scale keeps their
        directions; lengths are kept)."""
        n = jnp.asarray(normals)
        return n @ self.rotation_matrix().astype(n.dtype).T


def is_identity(transform: Transform | None) -> bool:
    """True when `transform` is None, or concrete and exactly the identity (host check)."""
    if transform is None:
        return True
    leaves = (transform.translation, transform.rotation, transform.scale)
    if not all(is_concrete(x) and isinstance(x, jax.Array | np.ndarray) for x in leaves):
        return False
    t, r, s = (np.asarray(x) for x in leaves)
    return not t.any() and not r.any() and s == 1


def _mesh(vertices, faces, normals) -> Mesh:
    """A Mesh without the constructor's host checks (its inputs come from a checked mesh)."""
    m = object.__new__(Mesh)
    object.__setattr__(m, "vertices", vertices)
    object.__setattr__(m, "faces", faces)
    object.__setattr__(m, "normals", normals)
    return m


def transform_mesh(mesh: Mesh, transform: Transform | None) -> Mesh:
    """`mesh` in world space: vertices by `transform.apply`, normals rotated. The mesh itself
    (the same object, so the rasterizer's caches still hit) when the transform is None or a
    concrete identity."""
    if is_identity(transform):
        return mesh
    normals = None if mesh.normals is None else transform.apply_normals(mesh.normals)
    return _mesh(transform.apply(mesh.vertices), mesh.faces, normals)
