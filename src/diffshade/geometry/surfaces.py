"""Parametric surfaces p(u, v) and implicit surfaces f(p) = 0, as meshes with exact normals.

* Parametric: `parametric_mesh(f, ...)` samples p = f(u, v) on a regular (u, v) grid; the normal
  is dp/du x dp/dv (partials by `jax.jacfwd`), normalized. Faces are counter-clockwise seen from
  the side that normal points to. At singular points (poles: dp/du = 0) the normal is taken a
  tiny step inside the parameter domain.
* Implicit: a function f maps a point (3,) to a scalar, negative inside. `implicit_mesh` projects
  the vertices of a star-shaped base mesh (by default a subdivided sphere) onto f = 0 by Newton
  steps along the gradient; its normals are grad f / |grad f| (`jax.grad`), pointing outwards.
  `quadric(A, b, c)` gives f(p) = p.A p + b.p + c (ellipsoids, hyperboloids, ...), `ellipsoid`
  and `implicit_torus` are examples. (General isosurfaces of sampled volumes: marching cubes.)

Examples of parametrisations: `sphere_param`, `torus_param`, `ellipsoid_param`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array
from .mesh import Mesh
from .normals import implicit_normals, safe_normalize

__all__ = [
    "parametric_mesh",
    "sphere_param",
    "torus_param",
    "ellipsoid_param",
    "quadric",
    "ellipsoid",
    "implicit_torus",
    "implicit_mesh",
]


def sphere_param(radius: float = 1.0):
    """p(u, v) = r (sin v cos u, sin v sin u, cos v); u in [0, 2 pi], v in [0, pi].
    With v from 0 to pi, dp/du x dp/dv points inwards: use v_range=(pi, 0) for outward."""
    return lambda u, v: radius * jnp.stack([jnp.sin(v) * jnp.cos(u), jnp.sin(v) * jnp.sin(u),
                                            jnp.cos(v)])


def ellipsoid_param(radii=(1.0, 1.0, 1.0)):
    """p(u, v) = (a sin v cos u, b sin v sin u, c cos v); as `sphere_param`."""
    a, b, c = radii
    return lambda u, v: jnp.stack([a * jnp.sin(v) * jnp.cos(u), b * jnp.sin(v) * jnp.sin(u),
                                   c * jnp.cos(v)])


def torus_param(major_radius: float = 1.0, minor_radius: float = 0.35):
    """p(u, v) = ((R + r cos v) cos u, (R + r cos v) sin u, r sin v); u, v in [0, 2 pi];
    dp/du x dp/dv points outwards."""
    R, r = major_radius, minor_radius
    return lambda u, v: jnp.stack([(R + r * jnp.cos(v)) * jnp.cos(u),
                                   (R + r * jnp.cos(v)) * jnp.sin(u), r * jnp.sin(v)])


def parametric_mesh(f: Callable[[Array, Array], Array], u_range: tuple[float, float],
                    v_range: tuple[float, float], nu: int = 32, nv: int = 16) -> Mesh:
    """Mesh of p = f(u, v) ((3,) from two scalars) on an (nu + 1) x (nv + 1) grid.

    Returns a Mesh with (nu + 1)(nv + 1) vertices (seams duplicated), 2 nu nv faces and unit normals
    dp/du x dp/dv (front side = the side the normal points to). A range given backwards, e.g.
    v_range=(pi, 0), flips both the faces and the normals (so they always agree).
    """
    for name, val in (("nu", nu), ("nv", nv)):
        if not isinstance(val, int) or val < 1:
            raise ValueError(f"`{name}` must be an integer >= 1, got {val!r}")
    dt = jnp.result_type(float)
    u = jnp.linspace(u_range[0], u_range[1], nu + 1, dtype=dt)
    v = jnp.linspace(v_range[0], v_range[1], nv + 1, dtype=dt)
    U, V = (x.ravel() for x in jnp.meshgrid(u, v, indexing="ij"))
    du, dv = u_range[1] - u_range[0], v_range[1] - v_range[0]
    cu, cv = u_range[0] + du / 2, v_range[0] + dv / 2

    def normal(a, b):
        return jnp.cross(jax.jacfwd(f, 0)(a, b), jax.jacfwd(f, 1)(a, b))

    @jax.jit
    def sample(U, V):
        pts = jax.vmap(f)(U, V)
        n = jax.vmap(normal)(U, V)
        scale = jnp.max(jnp.abs(pts)) ** 2 + 1e-300
        bad = jnp.sum(n * n, -1, keepdims=True) <= (1e-10 * scale) ** 2
        # a tiny step towards the middle of the domain at singular points
        n2 = jax.vmap(normal)(U + 1e-4 * (cu - U), V + 1e-4 * (cv - V))
        return pts, safe_normalize(jnp.where(bad, n2, n))

    pts = jax.eval_shape(jax.vmap(f), U, V)
    if pts.shape != (U.shape[0], 3):
        raise ValueError(f"`f(u, v)` must return a (3,) point, got shape {pts.shape[1:]}")
    pts, nrm = sample(U, V)
    # Walking a range backwards flips the faces: flip the normals with them.
    nrm = float(np.sign(du) * np.sign(dv)) * nrm
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + (nv + 1), a + (nv + 2), a + 1
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).astype(np.int32)
    return Mesh(pts, jnp.asarray(faces), nrm)


def quadric(A: Float[ArrayLike, "3 3"], b: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
            c: float = -1.0) -> Callable[[Array], Array]:
    """The implicit quadric f(p) = p.A p + b.p + c (A symmetrized) as a function of p (3,)."""
    A = as_float_array(A, "A")
    if A.shape != (3, 3):
        raise ValueError(f"`A` must be 3x3, got shape {tuple(A.shape)}")
    A = 0.5 * (A + A.T)
    b = as_float_array(b, "b")
    if b.shape != (3,):
        raise ValueError(f"`b` must have shape (3,), got shape {tuple(b.shape)}")
    return lambda p: p @ A @ p + b @ p + c


def ellipsoid(radii=(1.0, 1.0, 1.0)) -> Callable[[Array], Array]:
    """f(p) = (x/a)^2 + (y/b)^2 + (z/c)^2 - 1 (a quadric), negative inside."""
    r = np.asarray(radii, float)
    if r.shape != (3,) or np.any(r <= 0):
        raise ValueError(f"`radii` must be three positive numbers, got {radii!r}")
    return quadric(np.diag(1.0 / r**2), (0.0, 0.0, 0.0), -1.0)


def implicit_torus(major_radius: float = 1.0, minor_radius: float = 0.35):
    """f(p) = (sqrt(x^2 + y^2) - R)^2 + z^2 - r^2 (torus around z), negative inside."""
    R, r = major_radius, minor_radius

    def f(p):
        q = p[0] ** 2 + p[1] ** 2
        rho = jnp.sqrt(jnp.where(q > 0, q, 1.0))
        return (jnp.where(q > 0, rho, 0.0) - R) ** 2 + p[2] ** 2 - r**2

    return f


def implicit_mesh(f: Callable[[Array], Array], base: Mesh | None = None, *,
                  iterations: int = 30) -> Mesh:
    """Project the vertices of `base` onto f = 0 by Newton steps p -= f grad f / |grad f|^2.

    Suits surfaces that the base mesh's vertices reach along the gradient (star-shaped ones such as
    ellipsoids from a sphere; the default base is `tetra_sphere(4)`). Normals by `jax.grad`.
    """
    from .primitives import tetra_sphere

    if base is None:
        base = tetra_sphere(4)
    g = jax.grad(f)

    def step(p, _):
        gp = g(p)
        sq = gp @ gp
        ok = sq > 0
        return p - jnp.where(ok, f(p) / jnp.where(ok, sq, 1.0), 0.0) * gp, None

    proj = jax.vmap(lambda p: jax.lax.scan(step, p, None, length=iterations)[0])(base.vertices)
    return Mesh(proj, base.faces, implicit_normals(f, proj))
