"""Bezier curves and tensor-product (bicubic) Bezier patches, and a teapot built from them.

A degree-n Bezier curve with control points P_0..P_n is c(t) = sum_i B_{i,n}(t) P_i with the
Bernstein polynomials B_{i,n}(t) = C(n, i) t^i (1 - t)^(n - i), t in [0, 1]. A patch with control
net P_ij ((n+1) x (m+1) points, bicubic: 4 x 4) is p(u, v) = sum_ij B_{i,n}(u) B_{j,m}(v) P_ij.
Its normal is dp/du x dp/dv (partials from the derivative of the Bernstein basis), normalized;
where that cross product vanishes
(a collapsed row of the net, e.g. at the apex of a surface of revolution) the normal is taken a
tiny step inside the patch.

Index convention of a control net `ctrl[i, j]`: i along u, j along v; tessellated faces are
counter-clockwise seen from the side dp/du x dp/dv points to (the front side).

The teapot (`teapot()`) is this package's own design, not the Utah teapot data: body and lid are
surfaces of revolution of piecewise-cubic profile curves (each quarter turn a bicubic patch, the
circle approximated by the usual cubic arc with handle length 4/3 tan(pi/8)), spout and handle
are tubes of bicubic patches around cubic spines. The z axis is up.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array
from .mesh import Mesh
from .normals import safe_normalize

__all__ = [
    "bernstein",
    "bezier_curve",
    "bezier_patch",
    "bezier_patch_normals",
    "tessellate_patches",
    "revolve_profile",
    "tube_patches",
    "teapot",
    "teapot_patches",
]

_KAPPA = 4.0 / 3.0 * math.tan(math.pi / 8)   # cubic quarter-circle handle length


def bernstein(n: int, i: int, t: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """Bernstein polynomial B_{i,n}(t) = C(n, i) t^i (1 - t)^(n - i), same shape as `t`."""
    if not (0 <= i <= n):
        raise ValueError(f"`i` must be in [0, n={n}], got {i}")
    t = as_float_array(t, "t")
    return math.comb(n, i) * t**i * (1 - t) ** (n - i)


def bezier_curve(ctrl: Float[ArrayLike, "k d"],
                 t: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch d"]:  # noqa: F821
    """Point of the Bezier curve with control points `ctrl` (n + 1, d) at `t` (*batch,)."""
    c = as_float_array(ctrl, "ctrl")
    if c.ndim != 2 or c.shape[0] < 1:
        raise ValueError(f"`ctrl` must have shape (n + 1, d), got shape {tuple(c.shape)}")
    n = c.shape[0] - 1
    t = as_float_array(t, "t")
    b = jnp.stack([bernstein(n, i, t) for i in range(n + 1)], -1)
    return b @ c


def _check_net(ctrl):
    c = as_float_array(ctrl, "ctrl")
    if c.ndim < 3 or c.shape[-1] != 3 or c.shape[-2] < 2 or c.shape[-3] < 2:
        raise ValueError(
            f"`ctrl` must have shape (..., n + 1, m + 1, 3) with n, m >= 1, got {tuple(c.shape)}"
        )
    return c


def _basis(n, t):
    """Bernstein values (..., n + 1) and their derivatives d/dt (..., n + 1)."""
    b = jnp.stack([bernstein(n, i, t) for i in range(n + 1)], -1)
    low = jnp.stack([bernstein(n - 1, i, t) for i in range(n)], -1)
    zero = jnp.zeros_like(low[..., :1])
    # d/dt B_{i,n} = n (B_{i-1,n-1} - B_{i,n-1})
    db = n * (jnp.concatenate([zero, low], -1) - jnp.concatenate([low, zero], -1))
    return b, db


@jax.jit
def _patch_eval(c, u, v):
    """Point, dp/du and dp/dv of nets c (..., n + 1, m + 1, 3) at (u, v) (broadcast)."""
    n, m = c.shape[-3] - 1, c.shape[-2] - 1
    bu, dbu = _basis(n, u)
    bv, dbv = _basis(m, v)
    ev = lambda a, b: jnp.einsum("...i,...j,...ijk->...k", a, b, c)
    return ev(bu, bv), ev(dbu, bv), ev(bu, dbv)


def bezier_patch(ctrl: Float[ArrayLike, "a b 3"], u: Float[ArrayLike, "*batch"],
                 v: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 3"]:
    """Point p(u, v) (*batch, 3) of the tensor-product Bezier patch `ctrl` (n + 1, m + 1, 3)."""
    c = _check_net(ctrl)
    u, v = jnp.broadcast_arrays(as_float_array(u, "u"), as_float_array(v, "v"))
    return _patch_eval(c, u, v)[0]


@jax.jit
def _patch_normals(c, u, v):
    _, pu, pv = _patch_eval(c, u, v)
    n = jnp.cross(pu, pv)
    scale = jnp.max(jnp.abs(c)) ** 2 + 1e-300
    bad = jnp.sum(n * n, -1, keepdims=True) <= (1e-10 * scale) ** 2
    step = 1e-4
    _, pu2, pv2 = _patch_eval(c, u + step * (0.5 - u), v + step * (0.5 - v))
    return safe_normalize(jnp.where(bad, jnp.cross(pu2, pv2), n))


def bezier_patch_normals(ctrl: Float[ArrayLike, "a b 3"], u: Float[ArrayLike, "*batch"],
                         v: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 3"]:
    """Unit normals dp/du x dp/dv (*batch, 3) of the patch (partials from the derivative of the
    Bernstein basis); a tiny step inside the patch where the cross product vanishes (collapsed
    control rows)."""
    c = _check_net(ctrl)
    u, v = jnp.broadcast_arrays(as_float_array(u, "u"), as_float_array(v, "v"))
    return _patch_normals(c, u, v)


def tessellate_patches(ctrl: Float[ArrayLike, "k a b 3"], n: int = 8) -> Mesh:
    """Mesh of k patches (k, n_u + 1, n_v + 1, 3), each sampled on an (n + 1) x (n + 1) grid of
    (u, v): k (n + 1)^2 vertices (not shared between patches), 2 k n^2 faces, patch normals."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"`n` must be an integer >= 1, got {n!r}")
    c = _check_net(ctrl)
    if c.ndim == 3:
        c = c[None]
    t = jnp.linspace(0.0, 1.0, n + 1, dtype=c.dtype)
    U, V = jnp.meshgrid(t, t, indexing="ij")
    cc = c[:, None, None]                                   # (k, 1, 1, a, b, 3)
    pts = _patch_eval(cc, U[None], V[None])[0].reshape(-1, 3)
    nrm = _patch_normals(cc, U[None], V[None]).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, cc_, d = a + (n + 1), a + (n + 2), a + 1     # (i+1, j), (i+1, j+1), (i, j+1)
    quad = np.concatenate([np.stack([a, b, cc_], -1), np.stack([a, cc_, d], -1)])
    faces = (quad[None] + (n + 1) ** 2 * np.arange(c.shape[0])[:, None, None]).reshape(-1, 3)
    return Mesh(pts, jnp.asarray(faces, jnp.int32), nrm)


def _quarter_arcs():
    """Control points (4 arcs, 4, 2) of the unit circle as four cubic quarter arcs (CCW)."""
    arcs = []
    for q in range(4):
        a0, a1 = q * math.pi / 2, (q + 1) * math.pi / 2
        p0 = np.array([math.cos(a0), math.sin(a0)])
        p3 = np.array([math.cos(a1), math.sin(a1)])
        p1 = p0 + _KAPPA * np.array([-math.sin(a0), math.cos(a0)])
        p2 = p3 + _KAPPA * np.array([math.sin(a1), -math.cos(a1)])
        arcs.append([p0, p1, p2, p3])
    return np.asarray(arcs)


def revolve_profile(profile: Float[ArrayLike, "k 2"]) -> Float[Array, "p 4 4 3"]:
    """Bicubic patches of the surface of revolution about z of a piecewise-cubic profile.

    Args:
        profile: (3 s + 1, 2) control points (r, z) of s cubic segments sharing end points.

    Returns:
        (4 s, 4, 4, 3) control nets; u goes around z counter-clockwise, v along the profile, so
        the front side is on the right of the profile walked in (r, z) (e.g. bottom centre ->
        outwards -> up -> top centre walks a closed outline with its front outside).
    """
    prof = np.asarray(profile, float)
    if prof.ndim != 2 or prof.shape[1] != 2 or (prof.shape[0] - 1) % 3 or prof.shape[0] < 4:
        raise ValueError(f"`profile` must have shape (3 s + 1, 2), got {prof.shape}")
    arcs = _quarter_arcs()
    nets = []
    for s in range((prof.shape[0] - 1) // 3):
        seg = prof[3 * s: 3 * s + 4]                    # (4, 2): (r, z) along v
        for arc in arcs:                                # (4, 2): around, along u
            net = np.empty((4, 4, 3))
            net[..., 0] = arc[:, None, 0] * seg[None, :, 0]
            net[..., 1] = arc[:, None, 1] * seg[None, :, 0]
            net[..., 2] = np.broadcast_to(seg[None, :, 1], (4, 4))
            nets.append(net)
    return jnp.asarray(np.asarray(nets), dtype=jnp.result_type(float))


def tube_patches(spine: Float[ArrayLike, "k 3"], radii: Float[ArrayLike, "k"],  # noqa: F821
                 up: Float[ArrayLike, "3"] = (0.0, 1.0, 0.0)) -> Float[Array, "p 4 4 3"]:
    """Bicubic patches of a tube around a piecewise-cubic spine (3 s + 1, 3) with radii (3 s + 1,).

    The cross-section at each spine control point is a circle of that radius in the plane spanned
    by `up` and `up` x tangent (the spine should be roughly perpendicular to `up`). Returns
    (4 s, 4, 4, 3) nets with the front side outside.
    """
    sp = np.asarray(spine, float)
    r = np.asarray(radii, float)
    if sp.ndim != 2 or sp.shape[1] != 3 or (sp.shape[0] - 1) % 3 or sp.shape[0] < 4:
        raise ValueError(f"`spine` must have shape (3 s + 1, 3), got {sp.shape}")
    if r.shape != (sp.shape[0],):
        raise ValueError(f"`radii` must have shape ({sp.shape[0]},), got {r.shape}")
    b = np.asarray(up, float)
    b = b / np.linalg.norm(b)
    tang = np.gradient(sp, axis=0)
    normal = np.cross(b, tang)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tang / np.linalg.norm(tang, axis=1, keepdims=True), normal)
    arcs = _quarter_arcs()
    nets = []
    for s in range((sp.shape[0] - 1) // 3):
        k = slice(3 * s, 3 * s + 4)
        for arc in arcs:
            net = (sp[None, k] + r[None, k, None] * (arc[:, None, 0, None] * normal[None, k]
                                                     + arc[:, None, 1, None] * binormal[None, k]))
            nets.append(net)
    return jnp.asarray(np.asarray(nets), dtype=jnp.result_type(float))


# Profiles (r, z) and spines of the teapot, z up, body radius about 1.2.
_BODY = [(0.0, 0.0), (0.6, 0.0), (0.95, 0.0), (1.05, 0.25),
         (1.2, 0.6), (1.2, 1.1), (0.85, 1.35),
         (0.7, 1.45), (0.65, 1.5), (0.6, 1.5)]
_LID = [(0.62, 1.5), (0.55, 1.62), (0.2, 1.65), (0.1, 1.72),
        (0.18, 1.8), (0.15, 1.92), (0.0, 1.92)]
_SPOUT = [(1.0, 0.0, 0.45), (1.5, 0.0, 0.5), (1.6, 0.0, 1.2), (1.95, 0.0, 1.45)]
_SPOUT_R = [0.24, 0.17, 0.1, 0.08]
_HANDLE = [(-1.1, 0.0, 1.15), (-1.75, 0.0, 1.3), (-1.8, 0.0, 0.35), (-1.05, 0.0, 0.45)]
_HANDLE_R = [0.07, 0.07, 0.07, 0.07]


def teapot_patches() -> Float[Array, "p 4 4 3"]:
    """Control nets (28, 4, 4, 3) of the teapot: body 12, lid 8, spout 4, handle 4."""
    return jnp.concatenate([revolve_profile(_BODY), revolve_profile(_LID),
                            tube_patches(_SPOUT, _SPOUT_R), tube_patches(_HANDLE, _HANDLE_R)])


def teapot(n: int = 8) -> Mesh:
    """The teapot as a mesh: each of its 28 bicubic patches tessellated on an (n + 1)^2 grid (see
    the module docstring): 56 n^2 faces, 28 (n + 1)^2 vertices; z up, the body centred on the z
    axis, 0 <= z <= 1.92, spout towards +x. Open tubes (spout, handle) are seen from both sides."""
    return tessellate_patches(teapot_patches(), n)
