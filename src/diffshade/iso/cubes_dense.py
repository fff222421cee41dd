"""Marching cubes with static output shapes, dense form (``max_triangles=T``): every cell
classified, the crossed ones compacted with XLA's ``nonzero(size=)``; `Triangles`, and the
differentiable measures `surface_area` and `signed_volume` of any triangle list. Conventions:
`diffshade.iso.cubes`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import cube_table as _t
from .cube_rules import (
    EDGE_AXIS,
    EDGE_LO,
    cell_keys,
    interior_tunnel,
    point_gradient,
)

__all__ = ["Triangles", "dense_triangles", "signed_volume", "surface_area"]

# ----------------------------------------------------------------------------------------------
# static-shape path (jit / grad)


class Triangles(NamedTuple):
    """Fixed-capacity triangle soup from `marching_cubes_static` (a pytree).

    Attributes:
        vertices: (T, 3, 3) float, the three corners of each triangle in index coordinates times
            spacing, wound as in `marching_cubes` ("descent": right-hand normal towards higher
            values); 0 in invalid slots.
        normals: (T, 3, 3) float unit ``-grad f / |grad f|`` at each corner; 0 in invalid slots.
        valid: (T,) bool, the first ``count`` slots.
        count: () int32 number of triangles stored, ``min(total, T)``.
        overflow: () bool, True when the surface had more than T triangles (then the triangles
            of the cells last in C order are dropped).
    """

    vertices: Float[Array, "T 3 3"]
    normals: Float[Array, "T 3 3"]
    valid: Bool[Array, " T"]
    count: Int[Array, ""]
    overflow: Bool[Array, ""]

    @property
    def capacity(self) -> int:
        """The number of slots (T, or K for `SparseTriangles`)."""
        return self.valid.shape[-1]

    def surface_area(self) -> Float[Array, ""]:
        """Total area of the triangles held, see `surface_area`."""
        return surface_area(self)

    def signed_volume(self) -> Float[Array, ""]:
        """Signed enclosed volume of the triangles held, see `signed_volume`."""
        return signed_volume(self)

    def to_numpy(self, *, allow_overflow: bool = False) -> np.ndarray:
        """The triangles held as a host array (n, 3, 3) [triangle, corner, axis], slot order.
        Not jit-able.

        Raises:
            ValueError: ``overflow`` is set (the list is incomplete) and ``allow_overflow`` is
                False, or a batch of results (index it first).
        """
        if self.valid.ndim != 1:
            raise ValueError(f"`to_numpy` needs one surface (valid of shape (K,)), got valid of "
                             f"shape {self.valid.shape}; index the batch axis first")
        if bool(self.overflow) and not allow_overflow:
            total = getattr(self, "total", None)
            has = "more" if total is None else f"{int(total)}"
            raise ValueError(
                f"the surface has {has} triangles but the capacity is {self.capacity}: the "
                "list is incomplete; call marching_cubes_static with a larger capacity (or "
                "capacity='auto'), or pass allow_overflow=True to take the first ones")
        return np.asarray(self.vertices)[np.asarray(self.valid)]


@functools.partial(jax.jit, static_argnums=(4, 5, 6))
def dense_triangles(vol, level, spacing, mask, cap: int, ascent: bool, method: str) -> Triangles:
    dt = vol.dtype
    tb = _t.method_table(method)
    ok = jnp.isfinite(vol)
    vsafe = jnp.where(ok, vol, jnp.zeros((), dt))  # double where: NaN never reaches arithmetic
    lw = method == "lewiner"
    keys = cell_keys(jax.lax.stop_gradient(vol), jax.lax.stop_gradient(level), mask, lw, lw)
    cshape = keys.shape
    flat = keys.reshape(-1).astype(jnp.int32)
    n_active = (flat > 0).sum()
    ncell = min(cap, flat.shape[0])  # every active cell has at least one triangle
    (cells,) = jnp.nonzero(flat > 0, size=ncell, fill_value=0)
    cell_ok = jnp.arange(ncell) < n_active
    k = flat[cells]
    cidx = jnp.stack(jnp.unravel_index(cells, cshape), axis=-1)  # (ncell, 3)
    corners = cidx[:, None, :] + jnp.asarray(_t.CORNER_OFFSETS)[None]  # (ncell, 8, 3)
    gc = vsafe[corners[..., 0], corners[..., 1], corners[..., 2]] - level  # (ncell, 8)
    row = k * 2
    if method == "lewiner":
        test = jnp.asarray(tb.test, jnp.int32)[k]
        tun = interior_tunnel(jnp, jax.lax.stop_gradient(gc), test)
        row = row + tun.astype(jnp.int32)
    ntc = jnp.where(cell_ok, jnp.asarray(tb.ntri, jnp.int32)[row], 0)
    total = ntc.sum()
    slot_ok = jnp.arange(tb.max_tris)[None, :] < ntc[:, None]  # (ncell, MAX)
    (sel,) = jnp.nonzero(slot_ok.reshape(-1), size=cap, fill_value=0)
    count = jnp.minimum(total, cap).astype(jnp.int32)
    valid = jnp.arange(cap) < count
    ci = sel // tb.max_tris
    si = sel % tb.max_tris
    edges = jnp.asarray(tb.tris, jnp.int32)[row[ci], si]  # (cap, 3), 12 = centre vertex
    edges = jnp.where(valid[:, None], edges, 0)
    if ascent:
        edges = edges[:, ::-1]

    # the 12 edge points (and the centre) of every compacted cell: (ncell, 13, 3)
    lo = cidx[:, None, :] + jnp.asarray(EDGE_LO)[None]  # (ncell, 12, 3) grid points
    e = jnp.asarray(np.eye(3, dtype=np.int64)[EDGE_AXIS])  # (12, 3)
    hi = lo + e
    fa = vsafe[lo[..., 0], lo[..., 1], lo[..., 2]]
    fb = vsafe[hi[..., 0], hi[..., 1], hi[..., 2]]
    den = fb - fa
    crossed = ((fa > level) != (fb > level)) & cell_ok[:, None]
    good = crossed & (den != 0)
    t = jnp.where(good, (level - fa) / jnp.where(good, den, jnp.ones((), dt)), 0.5)
    pos = (lo.astype(dt) + t[..., None] * e.astype(dt)) * spacing

    ga = point_gradient(jnp, vol, lo)
    gb = point_gradient(jnp, vol, hi)
    g = ((1 - t)[..., None] * ga + t[..., None] * gb) / spacing
    # fallback direction along the edge for a vanishing gradient
    g_edge = jnp.where(den >= 0, 1.0, -1.0).astype(dt)[..., None] * e.astype(dt) / spacing
    n2 = jnp.sum(g * g, -1, keepdims=True)
    use = n2 > 0
    g = jnp.where(use, g, g_edge)
    n2 = jnp.where(use, n2, jnp.sum(g_edge * g_edge, -1, keepdims=True))
    nrm = -g / jnp.sqrt(n2)

    if method == "lewiner":
        # Lewiner's centre: corners weighted by 1 / (eps + |g|); its normal: mean of the
        # normals of the cell's crossed edges
        w = 1.0 / (jnp.finfo(dt).eps + jnp.abs(gc))  # (ncell, 8)
        off = jnp.asarray(_t.CORNER_OFFSETS, dt)
        cpos = (cidx.astype(dt) + (w @ off) / w.sum(1, keepdims=True)) * spacing
        member = crossed.astype(dt)
    else:
        member = ((jnp.asarray(tb.center, jnp.int32)[row][:, None] >> jnp.arange(12))
                  & 1).astype(dt)
    msum = member.sum(1, keepdims=True)
    wm = member / jnp.where(msum > 0, msum, 1)  # (ncell, 12)
    if method != "lewiner":
        cpos = jnp.einsum("ce,ced->cd", wm, pos)
    cn = jnp.einsum("ce,ced->cd", wm, nrm)
    cn2 = jnp.sum(cn * cn, -1, keepdims=True)
    cn_ok = cn2 > 0
    cn = jnp.where(cn_ok, cn / jnp.sqrt(jnp.where(cn_ok, cn2, 1)), 0)
    pos = jnp.concatenate([pos, cpos[:, None]], axis=1)  # (ncell, 13, 3)
    nrm = jnp.concatenate([nrm, cn[:, None]], axis=1)

    pos = pos[ci[:, None], edges]  # (cap, 3, 3)
    nrm = nrm[ci[:, None], edges]
    pos = jnp.where(valid[:, None, None], pos, 0)
    nrm = jnp.where(valid[:, None, None], nrm, 0)
    return Triangles(pos, nrm, valid, count, (total > cap) | (n_active > ncell))


def _safe_norm(x, axis=-1):
    s = jnp.sum(x * x, axis=axis)
    ok = s > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s, 1)), 0)


def surface_area(tris: Triangles) -> Float[Array, ""]:
    """Total area of the valid triangles (differentiable; finite gradient for degenerate ones)."""
    v = tris.vertices
    c = jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return 0.5 * jnp.sum(jnp.where(tris.valid, _safe_norm(c), 0))


def signed_volume(tris: Triangles) -> Float[Array, ""]:
    """``(1/6) sum v0 . (v1 x v2)`` over valid triangles: divergence theorem with the winding.

    For a closed surface this is the enclosed volume with the sign of the winding: with the
    default "descent" winding (normals of the winding towards higher values) a region of values
    above the level, enclosed by the surface, gives a *negative* number; "ascent" a positive one.
    """
    v = tris.vertices
    d = jnp.sum(v[:, 0] * jnp.cross(v[:, 1], v[:, 2]), -1)
    return jnp.sum(jnp.where(tris.valid, d, 0)) / 6.0


