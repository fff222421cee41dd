"""Surface normals: of triangles, of mesh vertices, of implicit and parametric surfaces.

* Face normal of a triangle (p0, p1, p2): n = (p1 - p0) x (p2 - p0) / |...| (right-hand rule:
  counter-clockwise vertices seen from the side the normal points to).
* Vertex normals: the normalized sum of the adjacent faces' normals, either each unit face normal
  counted once ("uniform") or weighted by the face's area ("area": the sum of the raw cross
  products,
  which are twice the areas times the unit normals).
* Implicit surface f(p) = 0: n = grad f / |grad f| (pointing towards increasing f), via `jax.grad`.
* Parametric surface p(u, v): n = dp/du x dp/dv normalized, via `jax.jacfwd`.

Normalization is safe: a zero vector (degenerate triangle, singular point) maps to zero with a
finite (zero) gradient, using the "double where".
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._validate import as_float_array, check_choice

__all__ = [
    "safe_normalize",
    "face_normals",
    "face_areas",
    "vertex_normals",
    "implicit_normals",
    "parametric_normals",
]


def safe_normalize(v: Float[ArrayLike, "*batch 3"], eps: float = 0.0) -> Float[Array, "*batch 3"]:
    """v / |v| along the last axis; vectors with |v|^2 <= eps map to 0 (finite gradients)."""
    v = jnp.asarray(v)
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = sq > eps
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _corners(vertices, faces):
    v = as_float_array(vertices, "vertices")
    f = jnp.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"`vertices` must have shape (n, 3), got shape {tuple(v.shape)}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"`faces` must have shape (m, 3), got shape {tuple(f.shape)}")
    return v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]


@functools.partial(jax.jit, static_argnames=("normalized",))
def _face_normals(v, f, normalized):
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = jnp.cross(p1 - p0, p2 - p0)
    return safe_normalize(n) if normalized else n


def face_normals(vertices: Float[ArrayLike, "n 3"], faces: Int[ArrayLike, "m 3"], *,
                 normalized: bool = True) -> Float[Array, "m 3"]:
    """Face normals (m, 3) by the right-hand rule: (p1 - p0) x (p2 - p0), unit unless
    `normalized=False` (then |n| = twice the face area). Degenerate faces give 0."""
    _corners(vertices, faces)
    return _face_normals(as_float_array(vertices, "vertices"), jnp.asarray(faces), bool(normalized))


def face_areas(vertices: Float[ArrayLike, "n 3"],
               faces: Int[ArrayLike, "m 3"]) -> Float[Array, "m"]:  # noqa: F821
    """Triangle areas (m,), finite gradient at zero area."""
    n = face_normals(vertices, faces, normalized=False)
    sq = jnp.sum(n * n, -1)
    ok = sq > 0
    return jnp.where(ok, 0.5 * jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def vertex_normals(vertices: Float[ArrayLike, "n 3"], faces: Int[ArrayLike, "m 3"], *,
                   weighting: str = "area") -> Float[Array, "n 3"]:
    """Unit vertex normals (n, 3): the normalized sum of adjacent face normals.

    Args:
        vertices: (n, 3) positions; faces: (m, 3) indices, counter-clockwise = outside.
        weighting: "area" (faces weighted by their area) or "uniform" (each face counts once).

    Vertices in no (non-degenerate) face get the zero vector.
    """
    check_choice(weighting, "weighting", ("area", "uniform"))
    _corners(vertices, faces)
    return _vertex_normals(as_float_array(vertices, "vertices"), jnp.asarray(faces),
                           weighting == "uniform")


@functools.partial(jax.jit, static_argnames=("uniform",))
def _vertex_normals(v, f, uniform):
    fn = _face_normals(v, f, uniform)
    acc = jnp.zeros_like(v)
    for k in range(3):
        acc = acc.at[f[:, k]].add(fn)
    return safe_normalize(acc)


def implicit_normals(f: Callable[[Array], Array],
                     points: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Unit normals grad f / |grad f| (*batch, 3) of the implicit surface f(p) = 0 at `points`.

    `f` maps one point (3,) to a scalar; the normal points towards increasing f (outwards for
    f < 0 inside). Where grad f = 0 the result is 0.
    """
    p = as_float_array(points, "points")
    g = jax.grad(f)
    flat = p.reshape(-1, 3)
    return jax.jit(lambda q: safe_normalize(jax.vmap(g)(q)))(flat).reshape(p.shape)


def parametric_normals(f: Callable[[Array, Array], Array], u: Float[ArrayLike, "*batch"],
                       v: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 3"]:
    """Unit normals dp/du x dp/dv normalized (*batch, 3) of the surface p = f(u, v) ((3,)).

    Partial derivatives by `jax.jacfwd`; at singular points (e.g. the poles of a sphere
    parametrisation) the cross product vanishes and the result is 0.
    """
    u = as_float_array(u, "u")
    v = as_float_array(v, "v")
    u, v = jnp.broadcast_arrays(u, v)
    du = jax.jacfwd(f, argnums=0)
    dv = jax.jacfwd(f, argnums=1)

    @jax.jit
    def normals(a, b):
        return safe_normalize(jnp.cross(jax.vmap(du)(a, b), jax.vmap(dv)(a, b)))

    return normals(u.ravel(), v.ravel()).reshape(u.shape + (3,))
