"""Helpers for tests, benchmarks and experiments that use real OpenGL (Mesa llvmpipe) as reference.

Not a test file. Import it after putting this folder on `sys.path`:

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
    import gl_reference as glr

The renderers live in `diffshade.reference.glsl` and `diffshade.reference.fixed_function`
(gathered by `diffshade.reference.opengl`, re-exported here); this module adds the
test suite's skip policy and small NumPy scene builders written from the textbook formulas
(gluPerspective, gluLookAt, a UV sphere), independent of diffshade's own geometry and transforms.
"""

from __future__ import annotations

import os

import numpy as np

from diffshade.reference.opengl import (  # noqa: F401 - re-exported for tests and benchmarks
    GLSL_SHADINGS,
    LLVMPIPE_SUBPIXEL_BITS,
    MAX_LIGHTS,
    gl_available,
    render_fixed_function,
    render_glsl,
    renderer_string,
    shade_fixed_function,
    shade_glsl,
    snap_to_subpixel_grid,
    time_glsl_render,
)


def in_ci() -> bool:
    """True when the CI environment variable is set (to anything but "", "0" or "false")."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false")


def require_gl() -> None:
    """Skip the calling test when GL is missing, with the reason; fail instead under CI=true."""
    import pytest

    ok, reason = gl_available()
    if not ok:
        if in_ci():
            pytest.fail(f"CI is set and the OpenGL reference is required: {reason}")
        pytest.skip(reason)


# ----------------------------------------------------------------------------------------------
# Scene builders (float64 NumPy, OpenGL conventions: column vectors, eye looks down -z).


def perspective(fovy_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """gluPerspective's matrix."""
    f = 1.0 / np.tan(np.radians(fovy_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2], m[2, 3] = (far + near) / (near - far), 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def ortho(left, right, bottom, top, near, far) -> np.ndarray:
    """glOrtho's matrix."""
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2] = 2 / (right - left), 2 / (top - bottom), -2 / (far - near)
    m[0, 3] = -(right + left) / (right - left)
    m[1, 3] = -(top + bottom) / (top - bottom)
    m[2, 3] = -(far + near) / (far - near)
    return m


def look_at(eye, center, up) -> np.ndarray:
    """gluLookAt's matrix."""
    eye, center, up = (np.asarray(x, dtype=float) for x in (eye, center, up))
    f = center - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def uv_sphere(n_lat: int = 16, n_lon: int = 32, radius: float = 1.0):
    """A closed UV sphere (y the polar axis).

    Returns (vertices (n, 3), exact unit normals (n, 3), faces (m, 3) counter-clockwise outside).
    """
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]  # polar angle, poles added separately
    phi = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.cos(t), -np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    normals = np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    top, bottom = 0, len(normals) - 1
    faces = []
    for j in range(n_lon):
        k = (j + 1) % n_lon
        faces.append([top, 1 + j, 1 + k])
        for i in range(n_lat - 2):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + k
            c, d = a + n_lon, b + n_lon
            faces += [[a, c, d], [a, d, b]]
        last = 1 + (n_lat - 2) * n_lon
        faces.append([last + j, bottom, last + k])
    return radius * normals, normals.copy(), np.asarray(faces, dtype=np.int64)


def ground_grid(n: int = 12, size: float = 4.0, y: float = -1.2):
    """A flat n x n grid of quads at height y facing +y.

    Returns (vertices, normals, faces), faces counter-clockwise seen from above.
    """
    s = np.linspace(-size / 2, size / 2, n + 1)
    x, z = np.meshgrid(s, s, indexing="ij")
    verts = np.stack([x.ravel(), np.full(x.size, y), z.ravel()], -1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    # Seen from +y, (x, z) -> (a, d, c) is counter-clockwise.
    faces = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3),
                            np.stack([a, c, b], -1).reshape(-1, 3)])
    return verts, np.tile([0.0, 1.0, 0.0], (len(verts), 1)), faces


def concat_meshes(*meshes):
    """Concatenate (vertices, normals, faces) triples into one."""
    vs, ns, fs, offset = [], [], [], 0
    for v, n, f in meshes:
        vs.append(v)
        ns.append(n)
        fs.append(f + offset)
        offset += len(v)
    return np.concatenate(vs), np.concatenate(ns), np.concatenate(fs)
