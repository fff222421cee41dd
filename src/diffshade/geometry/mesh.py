"""Triangle meshes.

A `Mesh` is an `equinox.Module` holding

* `vertices`: (n, 3) float positions (object space),
* `faces`: (m, 3) int32 vertex indices; the vertices of a face are listed counter-clockwise seen
  from outside (right-hand rule: the face normal (p1 - p0) x (p2 - p0) points outwards), as
  OpenGL's default front faces;
* `normals`: optional (n, 3) float vertex normals (None: computed when needed, area-weighted).

`faces` is an integer array leaf of the pytree. It is never differentiated; under `jax.grad` pass a
mesh through `equinox.filter_grad`/`filter_jit` (which skip integer leaves) or close over it. The
renderer treats the topology (the shape of `faces`) as static: a new number of faces compiles anew.

`Mesh.from_triangles` turns the fixed-capacity triangle soup of `marching_cubes_static`
(`Triangles` / `SparseTriangles`: vertices (T, 3, 3), a validity mask) into a mesh of T faces whose
empty slots have no area (never drawn), so that isosurfaces of traced fields can be rendered and
differentiated; `Scene`, `Object` and `render` accept such a result directly (`as_geometry`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._validate import as_float_array, check_finite, is_concrete

__all__ = ["Mesh", "as_geometry", "concatenate", "is_triangle_soup", "laplacian"]

_SOUP_FIELDS = ("vertices", "normals", "valid", "count", "overflow")


class Mesh(eqx.Module):
    """A triangle mesh (see the module docstring for conventions).

    Args:
        vertices: (n, 3) float positions.
        faces: (m, 3) integer vertex indices, counter-clockwise = front (outside); stored as int32.
        normals: optional (n, 3) per-vertex normals (need not be unit length).
    """

    vertices: Float[Array, "n 3"]
    faces: Int[Array, "m 3"]
    normals: Float[Array, "n 3"] | None

    def __init__(self, vertices, faces, normals=None):
        v = as_float_array(vertices, "vertices")
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"`vertices` must have shape (n, 3), got shape {tuple(v.shape)}")
        check_finite(v, "vertices")
        f = jnp.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"`faces` must have shape (m, 3), got shape {tuple(f.shape)}")
        if not jnp.issubdtype(f.dtype, jnp.integer):
            raise TypeError(f"`faces` must be integer vertex indices, got dtype {f.dtype}")
        if is_concrete(f) and f.size:
            fa = np.asarray(f)
            if fa.min() < 0 or fa.max() >= v.shape[0]:
                raise ValueError(
                    f"`faces` must index vertices in [0, {v.shape[0]}), got indices in "
                    f"[{fa.min()}, {fa.max()}]"
                )
        self.vertices = v
        self.faces = f.astype(jnp.int32)
        if normals is not None:
            n = as_float_array(normals, "normals")
            if n.shape != v.shape:
                raise ValueError(
                    f"`normals` must have the shape of `vertices` {tuple(v.shape)}, got "
                    f"{tuple(n.shape)}"
                )
            check_finite(n, "normals")
            normals = n
        self.normals = normals

    @classmethod
    def from_triangles(cls, triangles, *, outside: str = "lower",
                       gradient_direction: str = "descent", normals=None,
                       origin=(0.0, 0.0, 0.0), allow_overflow: bool = False) -> Mesh:
        """The mesh of a `marching_cubes_static` result (`Triangles` or `SparseTriangles`).

        One face per slot, its own three vertices (a soup: n = 3T vertices, faces
        ``[[0, 1, 2], [3, 4, 5], ...]``, concrete, so the topology stays static under `jax.jit`).
        Invalid slots are collapsed onto one point (the first slot's first corner, a vertex of
        the surface when it has any): zero-area faces, which the rasterizer drops and
        `antialias` joins to nothing, so they are never drawn; the valid faces keep their slot
        order, so the render equals that of the compact mesh of the valid triangles alone.
        Differentiable in the vertices and normals (jit, grad, jvp); the mask is not
        differentiated.

        Orientation. Faces are wound counter-clockwise seen from `outside` (the mesh
        convention), whatever ``gradient_direction`` the result was computed with, and the
        normals point outside:

        * ``outside="lower"`` (default): values below the level are outside, e.g. a density
          or metaballs (``f > level`` inside); the result's normals ``-grad f / |grad f|`` are
          used as they are;
        * ``outside="higher"``: values above the level are outside, e.g. a signed distance
          (``f < level`` inside); the normals are negated.

        Args:
            triangles: a `Triangles` / `SparseTriangles` (one surface: vertices (T, 3, 3),
                valid (T,)).
            outside: "lower" or "higher", see above.
            gradient_direction: the one given to `marching_cubes_static` ("descent", its
                default, or "ascent"): how the result is wound.
            normals: None (default): the result's own normals (central differences of the
                samples, interpolated along the cell edges); a callable ``f(p) -> scalar``
                of one point (3,) in the mesh's coordinates (``vertices + origin``): unit
                ``grad f`` at every vertex by `jax.grad` (`implicit_normals`), oriented
                outside; an array (T, 3, 3) used as given; False: none (the mesh's area-
                weighted vertex normals, which on a soup are the flat face normals).
            origin: (3,) added to the vertices (index coordinates times spacing), e.g. the
                position of sample (0, 0, 0) of the volume.
            allow_overflow: accept a concrete result whose ``overflow`` is set (its surface
                is incomplete; raises otherwise). Not checked under a trace.

        Raises:
            TypeError: ``triangles`` is not a marching-cubes result.
            ValueError: a batch of results, a bad ``outside`` / ``gradient_direction`` /
                ``normals`` shape, or an overflowed result.
        """
        if not is_triangle_soup(triangles):
            raise TypeError(f"`triangles` must be a Triangles / SparseTriangles result of "
                            f"marching_cubes_static, got {type(triangles).__name__}")
        if outside not in ("lower", "higher"):
            raise ValueError(f"`outside` must be 'lower' or 'higher', got {outside!r}")
        if gradient_direction not in ("descent", "ascent"):
            raise ValueError(f"`gradient_direction` must be 'descent' or 'ascent', got "
                             f"{gradient_direction!r}")
        tv = as_float_array(triangles.vertices, "triangles.vertices")
        valid = jnp.asarray(triangles.valid)
        if tv.ndim != 3 or tv.shape[1:] != (3, 3) or valid.shape != tv.shape[:1]:
            raise ValueError(f"`triangles` must hold one surface (vertices (T, 3, 3), valid "
                             f"(T,)), got vertices {tuple(tv.shape)}, valid "
                             f"{tuple(valid.shape)}; index a batch first")
        if is_concrete(triangles.overflow) and bool(triangles.overflow) and not allow_overflow:
            raise ValueError("`triangles` overflowed (its surface is incomplete): call "
                             "marching_cubes_static with a larger capacity, or pass "
                             "allow_overflow=True")
        t = tv.shape[0]
        o = as_float_array(origin, "origin")
        if o.shape != (3,):
            raise ValueError(f"`origin` must have shape (3,), got {tuple(o.shape)}")
        # descent winds the right-hand normal towards higher values: outside="higher" keeps it
        flip = (outside == "lower") == (gradient_direction == "descent")
        order = [0, 2, 1] if flip else [0, 1, 2]
        anchor = jax.lax.stop_gradient(tv[0, 0])
        v = jnp.where(valid[:, None, None], tv, anchor)[:, order] + o.astype(tv.dtype)
        sign = 1.0 if outside == "lower" else -1.0
        if normals is None:
            n = sign * as_float_array(triangles.normals, "triangles.normals")[:, order]
        elif normals is False:
            n = None
        elif callable(normals):
            from .normals import implicit_normals

            n = -sign * implicit_normals(normals, v)     # grad f points towards higher values
        else:
            n = as_float_array(normals, "normals")
            if n.shape != tv.shape:
                raise ValueError(f"`normals` must have shape {tuple(tv.shape)} (the "
                                 f"triangles' vertices), got {tuple(n.shape)}")
            n = n[:, order]
        if n is not None:
            n = jnp.where(valid[:, None, None], n, 0.0).reshape(3 * t, 3)
        faces = np.arange(3 * t, dtype=np.int32).reshape(t, 3)
        return cls(v.reshape(3 * t, 3), faces, n)

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def n_faces(self) -> int:
        return self.faces.shape[0]

    def face_normals(self) -> Float[Array, "m 3"]:
        """Unit face normals (m, 3) by the right-hand rule (zero for degenerate faces)."""
        from .normals import face_normals

        return face_normals(self.vertices, self.faces)

    def vertex_normals(self, weighting: str = "area") -> Float[Array, "n 3"]:
        """The stored normals if any, else averaged face normals (n, 3), unit length."""
        from .normals import safe_normalize, vertex_normals

        if self.normals is not None:
            return safe_normalize(self.normals)
        return vertex_normals(self.vertices, self.faces, weighting=weighting)

    def with_vertex_normals(self, weighting: str = "area") -> Mesh:
        """A copy whose `normals` are the averaged face normals (see `normals.vertex_normals`)."""
        from .normals import vertex_normals

        return Mesh(self.vertices, self.faces, vertex_normals(self.vertices, self.faces,
                                                              weighting=weighting))

    def transformed(self, matrix) -> Mesh:
        """The mesh under the affine 4x4 `matrix` (normals by its inverse transpose)."""
        m = as_float_array(matrix, "matrix")
        if m.shape != (4, 4):
            raise ValueError(f"`matrix` must be 4x4, got shape {tuple(m.shape)}")
        v = self.vertices @ m[:3, :3].T + m[:3, 3]
        n = None if self.normals is None else self.normals @ jnp.linalg.inv(m[:3, :3])
        return Mesh(v, self.faces, n)


def is_triangle_soup(x) -> bool:
    """True for a `marching_cubes_static` result (`Triangles` / `SparseTriangles`, or any named
    tuple with their fields vertices, normals, valid, count and overflow)."""
    return isinstance(x, tuple) and all(f in getattr(x, "_fields", ()) for f in _SOUP_FIELDS)


def as_geometry(x):
    """`Mesh.from_triangles(x)` (its defaults) for a marching-cubes result, else `x`: what
    `Scene`, `Object` and `render` call on their geometry argument."""
    return Mesh.from_triangles(x) if is_triangle_soup(x) else x


def concatenate(meshes) -> Mesh:
    """One mesh from several (faces re-indexed; normals kept only if every mesh has them)."""
    meshes = list(meshes)
    if not meshes:
        raise ValueError("`meshes` must not be empty")
    offs = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
    v = jnp.concatenate([m.vertices for m in meshes])
    f = jnp.concatenate([m.faces + int(o) for m, o in zip(meshes, offs, strict=True)])
    n = None
    if all(m.normals is not None for m in meshes):
        n = jnp.concatenate([m.normals for m in meshes])
    return Mesh(v, f, n)


def laplacian(mesh: Mesh) -> Float[Array, "n 3"]:
    """The uniform graph Laplacian of the vertex positions, (n, 3): for each vertex,
    `v_i - mean(v_j for j a neighbour of i)`, neighbours being the vertices it shares an edge
    with (each edge counted once, however many faces share it). A vertex on no edge gives 0.

    Zero on a flat regular grid's interior and for any affine image of it; use it as a
    smoothness residual on free vertex positions, e.g. `ds.fit(render_fn, ...)` with
    `lambda m: ds.laplacian(m).ravel() * weight` appended to the image residuals. Works under
    jit, vmap and grad (the edge list is deduplicated with a sort, static shapes).
    """
    if not isinstance(mesh, Mesh):
        raise TypeError(f"`mesh` must be a diffshade Mesh, got {type(mesh).__name__}")
    v, f = mesh.vertices, mesh.faces
    n = v.shape[0]
    e = jnp.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 0)
    lo, hi = jnp.minimum(e[:, 0], e[:, 1]), jnp.maximum(e[:, 0], e[:, 1])
    order = jnp.lexsort((hi, lo))
    lo, hi = lo[order], hi[order]
    first = jnp.concatenate([jnp.ones((1,), bool),
                             (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])])
    w = (first & (lo != hi)).astype(v.dtype)
    deg = (jnp.zeros((n,), v.dtype).at[lo].add(w).at[hi].add(w))
    total = (jnp.zeros_like(v).at[lo].add(w[:, None] * v[hi])
             .at[hi].add(w[:, None] * v[lo]))
    has = deg > 0
    mean = total / jnp.where(has, deg, 1.0)[:, None]
    return jnp.where(has[:, None], v - mean, 0.0)
