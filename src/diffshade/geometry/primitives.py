"""Mesh primitives: spheres, cube, torus, plane, terrain from a height field.

All primitives return a `Mesh` with counter-clockwise (outward) faces, int32 indices and the
default float dtype. Normals are exact where the surface has them (spheres, torus, plane), per face
for the cube (its 24 vertices are not shared between faces, so every face is flat), and
area-averaged for height fields.

* `tetra_sphere(k)`: the sphere obtained by recursively subdividing a regular tetrahedron k times
  (each triangle into four, new vertices pushed onto the sphere): 4 * 4**k triangles. This is the
  classic course construction of a shaded sphere; `icosphere(k)` does the same from an icosahedron
  (20 * 4**k triangles, more uniform).
* `uv_sphere(n_lat, n_lon)`: latitude/longitude grid with one vertex at each pole.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .mesh import Mesh
from .normals import vertex_normals

__all__ = ["tetra_sphere", "icosphere", "uv_sphere", "cube", "torus", "plane", "height_field"]


def _float(x):
    return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=jnp.result_type(float))


def _check_int(value, name, minimum):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}, got {value!r}")


def _check_positive(value, name):
    if not (isinstance(value, (int, float, np.floating, np.integer)) and value > 0
            and math.isfinite(value)):
        raise ValueError(f"`{name}` must be a positive finite number, got {value!r}")


def _orient_outward(v, f):
    """Flip faces whose normal points towards the origin (for star-shaped closed meshes)."""
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    inward = np.einsum("ij,ij->i", n, p0 + p1 + p2) < 0
    f = f.copy()
    f[inward] = f[inward][:, ::-1]
    return f


def _subdivide_sphere(v, f, subdivisions):
    v = [np.asarray(p, float) / np.linalg.norm(p) for p in v]
    f = np.asarray(f, np.int64)
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a, b, cache=cache):
            key = (a, b) if a < b else (b, a)
            if key not in cache:
                p = v[a] + v[b]
                v.append(p / np.linalg.norm(p))
                cache[key] = len(v) - 1
            return cache[key]

        new = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = np.asarray(new, np.int64)
    v = np.asarray(v)
    return v, _orient_outward(v, f)


def _sphere_mesh(v, f, radius, center):
    _check_positive(radius, "radius")
    c = np.asarray(center, float)
    if c.shape != (3,):
        raise ValueError(f"`center` must have shape (3,), got {c.shape}")
    return Mesh(_float(v * radius + c), jnp.asarray(f, jnp.int32), _float(v))


def tetra_sphere(subdivisions: int = 4, radius: float = 1.0,
                 center: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0)) -> Mesh:
    """Sphere by recursive subdivision of a regular tetrahedron: 4 * 4**subdivisions faces,
    2 + 2 * 4**subdivisions vertices, exact normals (v - center) / radius."""
    _check_int(subdivisions, "subdivisions", 0)
    s = 1 / math.sqrt(3)
    v = np.array([[1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1]], float) * s
    f = [(0, 1, 2), (0, 3, 1), (0, 2, 3), (1, 3, 2)]
    v, f = _subdivide_sphere(v, f, subdivisions)
    return _sphere_mesh(v, f, radius, center)


def icosphere(subdivisions: int = 3, radius: float = 1.0,
              center: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0)) -> Mesh:
    """Sphere by recursive subdivision of an icosahedron: 20 * 4**subdivisions faces."""
    _check_int(subdivisions, "subdivisions", 0)
    t = (1 + math.sqrt(5)) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v, f = _subdivide_sphere(v, f, subdivisions)
    return _sphere_mesh(v, f, radius, center)


def uv_sphere(n_lat: int = 16, n_lon: int = 32, radius: float = 1.0,
              center: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0)) -> Mesh:
    """Latitude/longitude sphere, z the polar axis: 2 + (n_lat - 1) * n_lon vertices,
    2 * n_lon * (n_lat - 1) faces; exact normals."""
    _check_int(n_lat, "n_lat", 2)
    _check_int(n_lon, "n_lon", 3)
    theta = np.pi * np.arange(1, n_lat) / n_lat            # polar angle of the rings
    phi = 2 * np.pi * np.arange(n_lon) / n_lon
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (n_lat - 1, n_lon))],
                    -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]])
    south = len(v) - 1
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)
    f = []
    for j in range(n_lon):
        f.append((0, idx(0, j), idx(0, j + 1)))
        f.append((south, idx(n_lat - 2, j + 1), idx(n_lat - 2, j)))
        for i in range(n_lat - 2):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            f += [(a, b, c), (a, c, d)]
    f = _orient_outward(v, np.asarray(f, np.int64))
    return _sphere_mesh(v, f, radius, center)


def cube(size: float = 2.0, center: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0)) -> Mesh:
    """Axis-aligned cube of edge `size`: 6 faces, each two triangles over 4 unshared vertices
    (24 vertices, 12 faces) carrying the face's normal, so that every face shades flat."""
    _check_positive(size, "size")
    c = np.asarray(center, float)
    verts, norms, faces = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            a, b = [(axis + 1) % 3, (axis + 2) % 3][:: int(sign)]
            # corners in the (a, b) plane, counter-clockwise seen from +n
            base = len(verts)
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = n.copy()
                p[a], p[b] = du, dv
                verts.append(p * size / 2 + c)
                norms.append(n)
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return Mesh(_float(verts), jnp.asarray(faces, jnp.int32), _float(norms))


def torus(major_radius: float = 1.0, minor_radius: float = 0.35, n_major: int = 48,
          n_minor: int = 24) -> Mesh:
    """Torus around the z axis: p = ((R + r cos v) cos u, (R + r cos v) sin u, r sin v),
    n_major * n_minor vertices (seams shared), 2 * n_major * n_minor faces, exact normals."""
    _check_positive(major_radius, "major_radius")
    _check_positive(minor_radius, "minor_radius")
    _check_int(n_major, "n_major", 3)
    _check_int(n_minor, "n_minor", 3)
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_minor) / n_minor
    U, V = np.meshgrid(u, v, indexing="ij")
    R, r = major_radius, minor_radius
    p = np.stack([(R + r * np.cos(V)) * np.cos(U), (R + r * np.cos(V)) * np.sin(U),
                  r * np.sin(V)], -1).reshape(-1, 3)
    n = np.stack([np.cos(V) * np.cos(U), np.cos(V) * np.sin(U), np.sin(V)], -1).reshape(-1, 3)
    idx = lambda i, j: (i % n_major) * n_minor + (j % n_minor)
    f = []
    for i in range(n_major):
        for j in range(n_minor):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            f += [(a, b, c), (a, c, d)]   # dp/du x dp/dv points outwards
    return Mesh(_float(p), jnp.asarray(f, jnp.int32), _float(n))


def plane(width: float = 2.0, height: float = 2.0, nx: int = 1, ny: int = 1) -> Mesh:
    """Rectangle [-width/2, width/2] x [-height/2, height/2] in the z = 0 plane facing +z,
    split into nx * ny quads (2 triangles each); (nx + 1) * (ny + 1) vertices."""
    _check_positive(width, "width")
    _check_positive(height, "height")
    _check_int(nx, "nx", 1)
    _check_int(ny, "ny", 1)
    x = np.linspace(-width / 2, width / 2, nx + 1)
    y = np.linspace(-height / 2, height / 2, ny + 1)
    X, Y = np.meshgrid(x, y, indexing="xy")             # (ny + 1, nx + 1)
    v = np.stack([X, Y, np.zeros_like(X)], -1).reshape(-1, 3)
    f = _grid_faces(ny + 1, nx + 1)
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    return Mesh(_float(v), jnp.asarray(f, jnp.int32), _float(n))


def _grid_faces(rows, cols):
    """Faces of a rows x cols vertex grid (row-major, x along columns, y along rows),
    counter-clockwise seen from +z."""
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (i * cols + j).ravel()
    b, c, d = a + 1, a + cols + 1, a + cols
    return np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).astype(np.int32)


def height_field(z: Float[ArrayLike, "rows cols"], x_range: tuple[float, float] = (-1.0, 1.0),
                 y_range: tuple[float, float] = (-1.0, 1.0), z_scale: float = 1.0) -> Mesh:
    """Terrain mesh of the 2-D array `z` (rows, cols), both >= 2.

    Vertex (i, j) sits at (x_j, y_i, z_scale * z[i, j]) with x_j = linspace(*x_range, cols)[j] and
    y_i = linspace(*y_range, rows)[i] (row index along +y). Faces are counter-clockwise seen from
    +z (2 (rows - 1)(cols - 1) triangles); normals are area-weighted vertex averages.
    """
    za = np.asarray(z, dtype=np.float64)
    if za.ndim != 2 or za.shape[0] < 2 or za.shape[1] < 2:
        raise ValueError(f"`z` must be a 2-D array with both sides >= 2, got shape {za.shape}")
    if not np.all(np.isfinite(za)):
        raise ValueError("`z` must be finite (no NaN/inf)")
    rows, cols = za.shape
    x = np.linspace(x_range[0], x_range[1], cols)
    y = np.linspace(y_range[0], y_range[1], rows)
    X, Y = np.meshgrid(x, y, indexing="xy")
    v = _float(np.stack([X, Y, z_scale * za], -1).reshape(-1, 3))
    f = jnp.asarray(_grid_faces(rows, cols))
    if (x_range[1] - x_range[0]) * (y_range[1] - y_range[0]) < 0:
        f = f[:, ::-1]   # a mirrored grid: keep the faces counter-clockwise seen from +z
    return Mesh(v, f, vertex_normals(v, f))
