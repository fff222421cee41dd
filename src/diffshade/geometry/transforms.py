"""4x4 homogeneous transforms with OpenGL's conventions (the matrices of glu/gl 2.1).

Conventions, written down once for the whole package:

* Column vectors: a point p = (x, y, z, 1) is transformed as p' = M @ p, so `A @ B` applies B
  first (as OpenGL's matrix stack: `glMultMatrix(B)` after `glMultMatrix(A)` gives A @ B).
* Object -> world -> eye by the model-view matrix; eye space is right-handed with the camera at
  the origin looking down -z, +y up.
* Eye -> clip by the projection matrix; clip -> NDC by dividing by w; NDC is the cube [-1, 1]^3
  with the near plane at z_ndc = -1 and the far plane at +1.
* NDC -> window by the viewport (0, 0, width, height) and the depth range [0, 1]:
  x_w = (x_ndc + 1) width / 2, y_w = (y_ndc + 1) height / 2, z_w = (z_ndc + 1) / 2.
  Window y points *up* (row 0 of the window is the bottom row); images returned by
  `diffshade.raster`/`render` have row 0 at the *top*: window row y is image row height - 1 - y.
* Angles are in degrees, like `glRotate` and `gluPerspective`; rotations are counter-clockwise
  when looking from the tip of the axis towards the origin (right-hand rule).
* Normals transform by the inverse transpose of the upper 3x3 (`normal_matrix`).

All functions return float arrays of the default dtype (float64 when jax_enable_x64 is on); they
are plain JAX functions, so they can be used under jit and differentiated.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array, is_concrete, single_vector3

__all__ = [
    "translate",
    "scale",
    "rotate",
    "look_at",
    "perspective",
    "frustum",
    "ortho",
    "normal_matrix",
    "transform_points",
    "transform_vectors",
    "viewport",
]


def _mat4(x, name):
    m = as_float_array(x, name)
    if m.shape != (4, 4):
        raise ValueError(f"`{name}` must be a 4x4 matrix, got shape {tuple(m.shape)}")
    return m


def translate(offset: Float[ArrayLike, "3"]) -> Float[Array, "4 4"]:
    """Translation by `offset` (3,), as `glTranslate`. Returns (4, 4)."""
    t = single_vector3(offset, "offset")
    return jnp.eye(4, dtype=t.dtype).at[:3, 3].set(t)


def scale(factors: Float[ArrayLike, "3"] | float) -> Float[Array, "4 4"]:
    """Scaling by `factors` (3,) or a scalar (uniform), as `glScale`. Returns (4, 4)."""
    f = as_float_array(factors, "factors")
    if f.ndim == 0:
        f = jnp.broadcast_to(f, (3,))
    f = single_vector3(f, "factors")
    return jnp.diag(jnp.concatenate([f, jnp.ones((1,), f.dtype)]))


def rotate(angle: float | ArrayLike, axis: Float[ArrayLike, "3"]) -> Float[Array, "4 4"]:
    """Rotation by `angle` degrees about `axis` (3,) through the origin, as `glRotate`.

    The axis is normalized; the rotation is counter-clockwise looking from +axis to the origin.
    Returns (4, 4).
    """
    a = single_vector3(axis, "axis")
    angle = as_float_array(angle, "angle")
    if angle.ndim != 0:
        raise ValueError(f"`angle` must be a scalar (degrees), got shape {tuple(angle.shape)}")
    sq = jnp.sum(a * a)
    if is_concrete(sq) and float(sq) == 0.0:
        raise ValueError("`axis` must be a non-zero vector, got (0, 0, 0)")
    x, y, z = a / jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
    t = angle * (math.pi / 180.0)
    c, s = jnp.cos(t), jnp.sin(t)
    C = 1.0 - c
    r = jnp.array([
        [x * x * C + c, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, y * y * C + c, y * z * C - x * s],
        [x * z * C - y * s, y * z * C + x * s, z * z * C + c],
    ])
    return jnp.eye(4, dtype=r.dtype).at[:3, :3].set(r)


def look_at(eye: Float[ArrayLike, "3"], center: Float[ArrayLike, "3"],
            up: Float[ArrayLike, "3"] = (0.0, 1.0, 0.0)) -> Float[Array, "4 4"]:
    """View matrix of a camera at `eye` looking at `center`, as `gluLookAt`. Returns (4, 4).

    The world point `eye` maps to the eye-space origin and `center` onto the -z axis; `up`
    (not parallel to the viewing direction) fixes the +y direction.
    """
    eye, center, up = single_vector3(eye, "eye"), single_vector3(center, "center"), single_vector3(up, "up")
    if all(is_concrete(x) for x in (eye, center, up)):
        # no camera frame: say which argument, instead of returning a NaN matrix
        e, c, u = (np.asarray(x, dtype=float) for x in (eye, center, up))
        view = c - e
        if not np.any(view):
            raise ValueError(f"`eye` and `center` must differ (both are {e.tolist()}): no "
                             f"viewing direction")
        if not np.any(u):
            raise ValueError("`up` must be a non-zero vector, got (0, 0, 0)")
        cos = abs(view @ u) / (np.linalg.norm(view) * np.linalg.norm(u))
        if cos > 1.0 - 1e-12:
            raise ValueError(f"`up` {u.tolist()} is parallel to the viewing direction "
                             f"center - eye = {view.tolist()}: it fixes no +y")
    return _look_at_matrix(eye, center, up)


@jax.jit
def _look_at_matrix(eye, center, up):
    # one compiled program: op by op, a camera's first view matrix in a process cost a dozen
    # small compilations (0.25 s even when each one is a persistent-cache hit)
    f = center - eye
    f = f / jnp.linalg.norm(f)
    s = jnp.cross(f, up)
    s = s / jnp.linalg.norm(s)
    u = jnp.cross(s, f)
    rot = jnp.stack([s, u, -f])
    m = jnp.eye(4, dtype=f.dtype).at[:3, :3].set(rot)
    return m.at[:3, 3].set(-rot @ eye)


def frustum(left: float, right: float, bottom: float, top: float, near: float,
            far: float) -> Float[Array, "4 4"]:
    """Perspective projection of the frustum, as `glFrustum` (0 < near < far). Returns (4, 4)."""
    if not (near > 0 and far > near):
        raise ValueError(f"`near` and `far` must satisfy 0 < near < far, got {near}, {far}")
    if right == left or top == bottom:
        raise ValueError("`left` != `right` and `bottom` != `top` are required")
    l, r, b, t, n, f = (float(v) for v in (left, right, bottom, top, near, far))  # noqa: E741
    return jnp.array([
        [2 * n / (r - l), 0.0, (r + l) / (r - l), 0.0],
        [0.0, 2 * n / (t - b), (t + b) / (t - b), 0.0],
        [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
        [0.0, 0.0, -1.0, 0.0],
    ], dtype=jnp.result_type(float))


def perspective(fovy: float, aspect: float, near: float, far: float) -> Float[Array, "4 4"]:
    """Perspective projection, as `gluPerspective`. Returns (4, 4).

    Args:
        fovy: full vertical field of view in degrees, in (0, 180).
        aspect: width / height of the viewport, > 0.
        near, far: distances to the clipping planes, 0 < near < far.
    """
    if not (0 < fovy < 180):
        raise ValueError(f"`fovy` must be in (0, 180) degrees, got {fovy}")
    if not aspect > 0:
        raise ValueError(f"`aspect` must be > 0, got {aspect}")
    if not (near > 0 and far > near):
        raise ValueError(f"`near` and `far` must satisfy 0 < near < far, got {near}, {far}")
    f = 1.0 / math.tan(math.radians(fovy) / 2.0)
    n, fa = float(near), float(far)
    return jnp.array([
        [f / aspect, 0.0, 0.0, 0.0],
        [0.0, f, 0.0, 0.0],
        [0.0, 0.0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)],
        [0.0, 0.0, -1.0, 0.0],
    ], dtype=jnp.result_type(float))


def ortho(left: float, right: float, bottom: float, top: float, near: float = -1.0,
          far: float = 1.0) -> Float[Array, "4 4"]:
    """Orthographic projection, as `glOrtho` (near != far; may be negative). Returns (4, 4)."""
    if right == left or top == bottom or near == far:
        raise ValueError("`ortho` needs left != right, bottom != top and near != far")
    l, r, b, t, n, f = (float(v) for v in (left, right, bottom, top, near, far))  # noqa: E741
    return jnp.array([
        [2 / (r - l), 0.0, 0.0, -(r + l) / (r - l)],
        [0.0, 2 / (t - b), 0.0, -(t + b) / (t - b)],
        [0.0, 0.0, -2 / (f - n), -(f + n) / (f - n)],
        [0.0, 0.0, 0.0, 1.0],
    ], dtype=jnp.result_type(float))


def inverse_transpose_3x3(a: Float[ArrayLike, "3 3"]) -> tuple[Float[Array, "3 3"],
                                                            Float[Array, ""]]:
    """(cofactor matrix C, determinant d) of a (3, 3) matrix `a`, in closed form: C / d is the
    inverse transpose of `a` (row i of C is the cross product of rows i + 1 and i + 2 of `a`,
    d = a[0] . C[0]). Plain elementwise JAX (no linear-algebra library), for use inside jit."""
    r0, r1, r2 = a[0], a[1], a[2]
    cof = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)])
    return cof, jnp.dot(r0, cof[0])


def normal_matrix(model_view: Float[ArrayLike, "4 4"]) -> Float[Array, "3 3"]:
    """Inverse transpose of the upper-left 3x3 of `model_view` (4, 4): maps normals to eye space.

    Returns (3, 3), computed in closed form as the cofactor matrix divided by the determinant
    (`inverse_transpose_3x3`). Transformed normals are not unit length under scaling; normalize
    them after.

    A singular upper 3x3 (determinant exactly 0) raises a ValueError when the matrix is concrete.
    Under a trace (jit, grad, vmap) it gives the cofactor matrix itself (the division is skipped,
    with finite gradients): for a matrix of rank 2, which flattens the object onto a plane, it
    maps every normal onto that plane's normal (or to 0), which is what a renormalized normal of
    the flattened surface is.
    """
    m = _mat4(model_view, "model_view")
    cof, det = inverse_transpose_3x3(m[:3, :3])
    if is_concrete(det) and float(det) == 0.0:
        raise ValueError("`model_view` has a singular upper 3x3 (determinant 0): normals have no "
                         "inverse transpose to be mapped by")
    nonzero = det != 0
    return cof * jnp.where(nonzero, 1.0 / jnp.where(nonzero, det, 1.0), 1.0)


def transform_points(m: Float[ArrayLike, "4 4"],
                     points: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Homogeneous images M @ (p, 1) of points (*batch, 3); returns (*batch, 4) (no w divide)."""
    m = _mat4(m, "m")
    p = as_float_array(points, "points")
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"`points` must have shape (..., 3), got shape {tuple(p.shape)}")
    return jnp.concatenate([p, jnp.ones(p.shape[:-1] + (1,), p.dtype)], -1) @ m.T


def transform_vectors(m: Float[ArrayLike, "3 3"] | Float[ArrayLike, "4 4"],
                      vectors: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Directions (*batch, 3) mapped by the upper 3x3 of `m` ((3, 3) or (4, 4)): (*batch, 3)."""
    m = as_float_array(m, "m")
    if m.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"`m` must be 3x3 or 4x4, got shape {tuple(m.shape)}")
    return as_float_array(vectors, "vectors") @ m[:3, :3].T


def viewport(ndc: Float[ArrayLike, "*batch 3"], width: int,
             height: int) -> Float[Array, "*batch 3"]:
    """NDC (*batch, 3) -> window coordinates (x_w, y_w, z_w) for glViewport(0, 0, width, height)
    and glDepthRange(0, 1). Window y is up (see the module docstring)."""
    d = as_float_array(ndc, "ndc")
    return jnp.stack([(d[..., 0] + 1) * (0.5 * width), (d[..., 1] + 1) * (0.5 * height),
                      (d[..., 2] + 1) * 0.5], -1)
