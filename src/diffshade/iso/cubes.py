"""Marching cubes: triangle meshes of isosurfaces ``{x : f(x) = level}`` of 3-D sampled fields.

The volume ``f`` is sampled on a grid; each *cell* is the cube between 8 neighbouring samples.
A corner is *positive* when its value is strictly above ``level`` (a sample equal to the level
counts as below, like scikit-image). A cell whose corners are not all of one sign is crossed by
the surface; its crossing points lie on the cube edges whose two corners differ in sign, at the
linear interpolation ``p = p_a + t (p_b - p_a)``, ``t = (level - f_a) / (f_b - f_a)``, and a
lookup table, indexed by the cell's 8 corner signs and the resolution of its ambiguous faces,
joins them into triangles.

Numbering (index coordinates, axes in the volume's order 0, 1, 2; see `.cube_table`):
corner ``c`` is at offset ``(c & 1, (c >> 1) & 1, (c >> 2) & 1)``; edge ``e = 4 a + m`` runs along
axis ``a`` with offsets ``m = o_u + 2 o_v`` along the other two axes ``u < v``; face
``f = 2 a + side`` is the cube face at offset ``side`` along axis ``a``. A crossed grid edge is
named globally by its lower grid point and its axis; vertices are shared through that name, so
`marching_cubes` stores one vertex per crossed grid edge (distinct edges can still give
coinciding positions where a sample equals the level, t = 0, as in scikit-image).

The table (16384 rows = 256 sign cases x 64 face words) is *constructed* at import time from the
cube's geometry, not typed in: on each face the marching-squares segments are formed with the
positive side on their left seen from outside, they chain into closed loops (each crossed edge
belongs to two faces, and is a segment start on one and an end on the other), and each loop is
triangulated without chords lying in a cube face (a few loops around several ambiguous faces need
an extra vertex at the mean of the loop's points, like Lewiner's "vertex 12"; such a vertex is
appended after the edge vertices). ``tests/test_isosurface.py`` checks every row: interior
triangle edges are shared by exactly two triangles with opposite orientations, and the boundary
edges are exactly the faces' segments, so neighbouring cells stitch without cracks.

Methods (``method=``, the same tables in `marching_cubes` and `marching_cubes_static`):

* ``"lewiner"`` (default, scikit-image's default): MC33 as implemented by Lewiner et al. 2003.
  An ambiguous face (positive corners on one diagonal, non-positive on the other) is decided by
  the bilinear saddle value ``(g00 g11 - g10 g01) / (g00 + g11 - g10 - g01)`` (``g = f - level``):
  positives joined when it is > 0, and also when ``|g00 g11 - g10 g01| < 2.2e-16`` (Lewiner's
  tie). The interior ambiguities are decided by Lewiner's interior test (`_interior_tunnel`): in
  cases 4 and 10 on the slice normal to axis 0 where ``A C - B D`` is extremal, in cases 6, 7,
  12 and 13 on the slice through the crossing point of a reference edge; a tube then joins two
  loops (MC33 4.2, 6.1.2, 7.4.2, 10.1.2, 12.1.2, 13.5.2). 8-, 9- and 12-point loops (7.3, 10.2,
  12.2, 13.3, 13.4) and the 6.1.2 tube are fanned around Lewiner's centre vertex, the mean of
  the 8 corners weighted by ``1 / (eps + |g|)``.
* ``"lorensen"``: the classic table as scikit-image's: every ambiguous face separates its
  positive corners, no interior test, no extra vertex.
* ``"asymptotic"``: faces as ``"lewiner"`` (a tie separates), no interior test: each loop is
  its own disk (where the trilinear interpolant has a tunnel inside one cell this mesh has two
  sheets); a centre vertex (mean of the loop's points) only where a loop cannot be split
  without a chord lying in a cube face.

What is measured against scikit-image (``tests/test_skimage_cubes.py``): for both of its
methods, on all 256 sign cases with random values and on random volumes, the face counts and
the vertex sets (centre vertices included) agree; the tables are constructed, not copied, so a
polygon of 4 to 7 crossing points may be split along other diagonals than scikit-image's tables
choose: the area of a cell's surface then differs (median ~0.005, at most ~0.7 per cell on
skewed values; 0.3 % / 1 % of the total on white noise for lewiner / lorensen), and so do the
normals of ``compat=True`` at those vertices. Known cases where the topology can differ: exact
ties of the interior tests and samples exactly at the level on an ambiguous face (both depend on
the orientation conventions of scikit-image's tables), and the reference edge of the interior
test in cases 6 and 7 (a mirror-symmetric choice).

Conventions (as scikit-image's ``measure.marching_cubes``): computed from the float32 samples;
vertices in index coordinates times ``spacing`` (float32; float64 when spacing is not 1);
faces int32; with ``gradient_direction="descent"`` (default) the right-hand normal of each face
``(v0, v1, v2)`` points towards higher values (``"ascent"`` reverses the winding); ``values``
are scikit-image's (the largest corner range of the cells using a vertex). ``normals`` point
towards *lower* values (``-grad f / |grad f|``), from central differences of the samples
(one-sided at the border or next to a NaN) interpolated along the edge, in physical coordinates
(divided by ``spacing``); ``compat=True`` gives scikit-image's instead (cell-local one-sided
differences accumulated over the faces, in index space; see `marching_cubes`).

Two entry points:

* `marching_cubes`: the convenience call, returning ``(verts, faces, normals, values)`` NumPy
  arrays; blocks of 8^3 cells are screened by the min and max of their samples, the sample
  windows of the blocks that can hold a crossing are classified by one jit-compiled XLA kernel
  (windows on the last axis, so that it vectorizes over them; every cell at once when most
  blocks are active), and the crossed cells are put in C order and the vertices deduplicated
  with NumPy on the host (faster on the CPU than XLA's ``nonzero(size=)``; see
  ``benchmarks/bench_isosurface.py``);
* `marching_cubes_static`: fixed-capacity triangle soup for use under `jax.jit` and `jax.grad`:
  vertex positions are differentiable with respect to the volume and the level; with
  `surface_area` and `signed_volume` on its result. Dense (``max_triangles=T``: every cell
  classified, compacted over the whole volume) or sparse (``capacity=K``: 4^3 blocks screened
  by their min and max in one pass, the crossed cells of the crossed blocks listed in a loop
  over 256 blocks at a time, and the interior tests and the geometry evaluated only for the
  listed cells, from one gather of each cell's 32-sample stencil, whose transpose is one
  scatter-add into the volume).

NaN samples: every cell touching a NaN (or an infinite value) emits nothing, so no output is ever
NaN (scikit-image emits NaN vertices there); the surface stops at such cells and is open there.
A ``mask`` selects the cells whose far corner (offset (1, 1, 1)) is True, as scikit-image.
"""

from __future__ import annotations

import functools
import warnings
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from . import cube_table as _t
from .squares import CapacityWarning

__all__ = [
    "CapacityWarning",
    "SparseTriangles",
    "Triangles",
    "marching_cubes",
    "marching_cubes_static",
    "signed_volume",
    "surface_area",
]

_GRADIENT_DIRECTIONS = ("descent", "ascent")


# ----------------------------------------------------------------------------------------------
# argument checks


def _check_volume(volume, name: str = "volume"):
    shape = getattr(volume, "shape", None)
    if shape is None:
        try:
            volume = np.asarray(volume)
        except Exception as err:  # pragma: no cover - exotic inputs
            raise TypeError(f"`{name}` must be a 3-D array, got {type(volume).__name__}") from err
        shape = volume.shape
    if len(shape) != 3:
        raise ValueError(f"`{name}` must be a 3-D array (M, N, P), got shape {tuple(shape)}")
    if min(shape) < 2:
        raise ValueError(f"`{name}` must be at least 2 x 2 x 2, got shape {tuple(shape)}")
    dtype = np.dtype(volume.dtype)
    if not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)
            or dtype == np.bool_):
        raise TypeError(f"`{name}` must hold real numbers, got dtype {dtype}")
    return volume


def _check_spacing(spacing) -> np.ndarray:
    try:
        sp = np.asarray(spacing, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"`spacing` must be 3 positive floats, got {spacing!r}") from err
    if sp.shape != (3,):
        raise ValueError(f"`spacing` must be 3 positive floats, got shape {sp.shape}")
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ValueError(f"`spacing` must be 3 finite positive floats, got {sp.tolist()}")
    return sp


def _check_mask(mask, shape):
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"`mask` must have the volume's shape {tuple(shape)}, got {m.shape}")
    if m.dtype != np.bool_:
        raise TypeError(f"`mask` must be a boolean array, got dtype {m.dtype}")
    return m


def _check_direction(gradient_direction: str) -> None:
    if gradient_direction not in _GRADIENT_DIRECTIONS:
        raise ValueError(
            f"`gradient_direction` must be 'descent' or 'ascent', got {gradient_direction!r}"
        )


def _work_dtype(dtype) -> np.dtype:
    """float64 for float64 input when jax has x64 on; float32 otherwise (as scikit-image)."""
    if np.dtype(dtype) == np.float64 and jax.config.jax_enable_x64:
        return np.dtype(np.float64)
    return np.dtype(np.float32)


# ----------------------------------------------------------------------------------------------
# cell classification (XLA)


def _corner(x, c: int, cshape):
    o = _t.CORNER_OFFSETS[c]
    return x[o[0]:o[0] + cshape[0], o[1]:o[1] + cshape[1], o[2]:o[2] + cshape[2]]


def _cell_keys(vol, level, mask, tie_joins: bool = False, zero_rule: bool = False):
    """(M-1, N-1, P-1) uint16 key ``case * 64 + face word`` per cell; 0 = emits nothing.

    Face word: bit set when the face's bilinear saddle value is above the level (positives
    joined); with ``tie_joins`` also when ``|g00 g11 - g10 g01| < 2.2e-16`` (Lewiner's tie).

    With ``zero_rule`` (lewiner, only where ``level`` is the exact iso value), a sample equal
    to the level at one of the corners listed in `cube_table.LEWINER_ZERO_SEPARATES` for the
    cell's case separates the face (scikit-image's decision, probed).

    0 also marks cells touching a non-finite sample and, with ``mask``, cells whose far corner
    (offset (1, 1, 1)) is False (scikit-image's rule: one corner per cell).
    """
    cshape = tuple(n - 1 for n in vol.shape[:3])
    full = cshape + tuple(vol.shape[3:])  # trailing axes: a batch of volumes
    pos = vol > level
    ok = jnp.isfinite(vol)
    g = vol - level
    case = jnp.zeros(full, jnp.uint16)
    valid = jnp.ones(full, bool)
    for c in range(8):
        case = case | (_corner(pos, c, cshape).astype(jnp.uint16) << c)
        valid = valid & _corner(ok, c, cshape)
    if mask is not None:
        valid = valid & _corner(mask, 7, cshape)
    word = jnp.zeros(full, jnp.uint16)
    for a in range(3):
        u, v = [d for d in range(3) if d != a]
        # faces normal to axis a, for every grid plane along a: canonical corner order
        # (offsets along u, v) so that both cells sharing a face decide it identically.
        fshape = list(cshape)
        fshape[a] = vol.shape[a]

        def fc(du, dv, x, fshape=fshape, u=u, v=v):
            idx = [slice(0, fshape[0]), slice(0, fshape[1]), slice(0, fshape[2])]
            idx[u] = slice(du, du + fshape[u])
            idx[v] = slice(dv, dv + fshape[v])
            return x[tuple(idx)]

        g00, g10, g01, g11 = fc(0, 0, g), fc(1, 0, g), fc(0, 1, g), fc(1, 1, g)
        num = g00 * g11 - g10 * g01
        den = (g00 + g11) - (g10 + g01)
        joined = (num > 0) == (den > 0)
        joined = joined & (num != 0)
        if tie_joins:
            joined = joined | (jnp.abs(num) < _EPS)
        for side in range(2):
            idx = [slice(None)] * 3
            idx[a] = slice(side, side + cshape[a])
            bit = joined[tuple(idx)].astype(jnp.uint16) << (2 * a + side)
            word = word | bit
    if zero_rule:
        zt = jnp.asarray(_t.zero_rule_table())[case.astype(jnp.int32)]
        zero = vol == level
        for f in range(6):
            hit = jnp.zeros(full, bool)
            for p_, c in enumerate(_t.FACE_CORNERS[f]):
                hit = hit | (_corner(zero, int(c), cshape) & (((zt >> (4 * f + p_)) & 1) == 1))
            word = word & ~(hit.astype(jnp.uint16) << f)
    key = (case << 6) | word
    active = valid & (case != 0) & (case != 255)
    return jnp.where(active, key, jnp.uint16(0))


def _host_arrays(vol, level, mask, tie_joins=False, zero_rule=False):
    """Everything the host path needs from XLA, in one kernel.

    keys: (M-1, N-1, P-1) uint16 keys (0 = no triangles); active: keys != 0;
    code: (M, N, P) uint8, bit ``a`` set when the grid edge from the point along axis ``a`` is
    crossed (both ends finite, signs differ); the all-finite flag; (M-1, N-1, P-1) corner range
    ``max(0, g_c) - min(0, g_c)`` of each cell (``g = vol - level``, scikit-image's per-cell
    value, as in `_window_arrays`).
    """
    keys = _cell_keys(vol, level, mask, tie_joins, zero_rule)
    cshape = tuple(n - 1 for n in vol.shape)
    g = vol - level
    gmax = gmin = jnp.zeros(cshape, g.dtype)
    for c in range(8):
        gc = _corner(g, c, cshape)
        gmax = jnp.maximum(gmax, gc)
        gmin = jnp.minimum(gmin, gc)
    pos = vol > level
    ok = jnp.isfinite(vol)
    code = jnp.zeros(vol.shape, jnp.uint8)
    for a in range(3):
        n = vol.shape[a]
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a] = slice(0, n - 1)
        hi[a] = slice(1, n)
        lo, hi = tuple(lo), tuple(hi)
        crossed = (pos[lo] != pos[hi]) & ok[lo] & ok[hi]
        pad = [(0, 0)] * 3
        pad[a] = (0, 1)
        code = code | (jnp.pad(crossed, pad).astype(jnp.uint8) << a)
    return keys, keys != 0, code, code != 0, jnp.all(jnp.isfinite(vol)), gmax - gmin


_host_arrays_jit = jax.jit(_host_arrays, static_argnums=(3, 4))

# host path: blocks of _B^3 cells are screened by the min and max of their (_B + 1)^3 samples
# on the host; only the windows of blocks that can hold a crossing are classified by XLA
_B = 8
_DENSE_FRACTION = 0.5  # above this fraction of active blocks, classify all cells (measured:
# a 128^3 sphere with 35 % active blocks classifies faster by blocks)


def _window_arrays(win, level, mwin, tie_joins=False, zero_rule=False):
    """keys and edge codes (B, B, B, nb) of windows (B+1, B+1, B+1, nb) (windows last: the
    arithmetic vectorizes over them).

    The same arithmetic as `_host_arrays` on each window: cell (l0, l1, l2) of a window has
    its corner 0 at window sample (l0, l1, l2); the code of window point p has bit ``a`` set
    when the edge from p to p + e_a is crossed.
    """
    keys = _cell_keys(win, level, mwin, tie_joins, zero_rule)
    # scikit-image's corner range of each cell (see `_mesh_from_arrays`), float32
    g = win - level
    cshape = (_B,) * 3
    gmax = gmin = jnp.zeros(g[:_B, :_B, :_B].shape, g.dtype)
    for c in range(8):
        gc = _corner(g, c, cshape)
        gmax = jnp.maximum(gmax, gc)
        gmin = jnp.minimum(gmin, gc)
    pos = win > level
    ok = jnp.isfinite(win)
    base = (slice(0, _B),) * 3
    p0, o0 = pos[base], ok[base]
    code = jnp.zeros(p0.shape, jnp.uint8)
    for a in range(3):
        hi = [slice(0, _B)] * 3
        hi[a] = slice(1, _B + 1)
        hi = tuple(hi)
        crossed = (p0 != pos[hi]) & o0 & ok[hi]
        code = code | (crossed.astype(jnp.uint8) << a)
    return keys, code, gmax - gmin


_window_arrays_jit = jax.jit(_window_arrays, static_argnums=(3, 4))


def _bucket(n: int) -> int:
    """Padded block count (few distinct sizes, so few compilations): powers of 2 up to 64,
    then steps of a quarter octave."""
    if n <= 64:
        return 1 << max(n - 1, 0).bit_length()
    q = 1 << (n.bit_length() - 3)
    return -(-n // q) * q


def _block_extrema(vol):
    """Min and max over the (B+1)^3 samples of each block of B^3 cells (NaN where a NaN is),
    an upper bound on them: the 2 x 2 x 2 neighbourhood of B^3 sample blocks."""
    nb = [-(-n // _B) for n in vol.shape]
    padw = [(0, b * _B - n) for b, n in zip(nb, vol.shape, strict=True)]
    v = np.pad(vol, padw, mode="edge") if any(w[1] for w in padw) else vol
    # first along axis 0, one slab of B planes at a time (read once for both, from the cache)
    first = [np.empty((nb[0],) + v.shape[1:], v.dtype) for _ in range(2)]
    for b in range(nb[0]):
        slab = v[b * _B:(b + 1) * _B]
        np.min(slab, axis=0, out=first[0][b])
        np.max(slab, axis=0, out=first[1][b])
    out = []
    for red, r in zip((np.min, np.max), first, strict=True):
        r = r.reshape(nb[0], nb[1], _B, -1)
        r = red(r, axis=2)
        f = np.minimum if red is np.min else np.maximum
        last_axis = r[..., 0::_B].copy()  # strided slices: a short last axis reduces slowly
        for i in range(1, _B):
            f(last_axis, r[..., i::_B], out=last_axis)
        r = last_axis
        for a in range(3):
            nxt = [slice(None)] * 3
            nxt[a] = slice(1, None)
            last = [slice(None)] * 3
            last[a] = slice(-1, None)
            r = f(r, np.concatenate([r[tuple(nxt)], r[tuple(last)]], axis=a))
        out.append(r)
    return out


def _windows(a):
    """(B+1, B+1, B+1, W0, W1, W2) view of the sample windows of the blocks inside ``a``
    (window axes first: indexing the blocks then copies straight into the windows-last
    layout)."""
    w = np.lib.stride_tricks.sliding_window_view(a, (_B + 1,) * 3)[::_B, ::_B, ::_B]
    return w.transpose(3, 4, 5, 0, 1, 2)


# dense classification of volumes above _SLAB_MIN samples: slabs of about _SLAB_SAMPLES samples
# along axis 0 (the kernel's passes then stay in the cache; the host gathers one slab's results
# while XLA classifies the next)
_SLAB_MIN = 1 << 22
_SLAB_SAMPLES = 1 << 19


def _dense_arrays(vol, lev32, mask, tie_joins, zero_rule=False):
    """`_host_arrays` on the whole volume (in slabs of S cells along axis 0, S + 1 sample
    planes each, for large volumes): the active cells (C-order flat indices), their keys, the
    (M N P,) uint8 edge codes, the crossed points and the active cells' corner ranges."""
    n0, n1, n2 = vol.shape
    plane, cplane = n1 * n2, (n1 - 1) * (n2 - 1)
    S = n0 - 1 if vol.size <= _SLAB_MIN else max(1, _SLAB_SAMPLES // plane - 1)
    if S >= n0 - 1:
        out = _host_arrays_jit(jax.device_put(_aligned(vol, np.dtype(np.float32))), lev32,
                               None if mask is None else jnp.asarray(mask), tie_joins,
                               zero_rule)
        keys, active, code, crossed, _, rng = (np.asarray(x) for x in out)
        cells = np.flatnonzero(active)
        return (cells, keys.reshape(-1)[cells], code.reshape(-1), np.flatnonzero(crossed),
                rng.reshape(-1)[cells])

    def launch(a):
        v = vol[a:a + S + 1]
        m = None if mask is None else mask[a:a + S + 1]
        if v.shape[0] < S + 1:
            # the last slab: NaN planes (mask False) after the end, so that every slab has one
            # shape; no cell touching them is active, no edge into them is crossed (as the
            # volume's last plane's edges along axis 0)
            pad = S + 1 - v.shape[0]
            v = np.concatenate([v, np.full((pad, n1, n2), np.nan, np.float32)])
            if m is not None:
                m = np.concatenate([m, np.zeros((pad, n1, n2), bool)])
        return _host_arrays_jit(v, lev32, None if m is None else jnp.asarray(m), tie_joins,
                                zero_rule)

    starts = list(range(0, n0 - 1, S))
    codef = np.empty(vol.size, np.uint8)
    cells, k, pts, rng_c = [], [], [], []
    pending = launch(starts[0])
    for i, a in enumerate(starts):
        out = pending
        if i + 1 < len(starts):
            pending = launch(starts[i + 1])
        keys, active, code, crossed, _, rng = (np.asarray(x) for x in out)
        last = i + 1 == len(starts)
        nc = min(S, n0 - 1 - a)  # cells of this slab along axis 0
        npl = n0 - a if last else S  # sample planes it owns (the next slab owns its last one)
        loc = np.flatnonzero(active[:nc])
        cells.append(loc + a * cplane)
        k.append(keys.reshape(-1)[loc])
        rng_c.append(rng.reshape(-1)[loc])
        codef[a * plane:(a + npl) * plane] = code[:npl].reshape(-1)
        pts.append(np.flatnonzero(crossed[:npl]) + a * plane)
    return (np.concatenate(cells), np.concatenate(k), codef, np.concatenate(pts),
            np.concatenate(rng_c))


def _screened_arrays(vol, lev32, mask, tie_joins, zero_rule=False):
    """Active cells (C-order flat indices into the (M-1, N-1, P-1) cells) and their keys, the
    (M N P,) uint8 edge codes (see `_host_arrays`), the crossed points and the all-finite flag,
    classifying only the blocks whose samples straddle the level (or hold a NaN)."""
    shape = vol.shape
    c1, c2 = shape[1] - 1, shape[2] - 1
    mn, mx = _block_extrema(vol)
    finite = bool(np.isfinite(mn).all() and np.isfinite(mx).all())
    blocks = np.argwhere(~((mn > lev32) | (mx <= lev32)))  # NaN blocks are kept
    nb = blocks.shape[0]
    if nb > _DENSE_FRACTION * mn.size:
        # most blocks hold a crossing: classifying every cell is cheaper
        cells, k, codef, pts, rng_c = _dense_arrays(vol, lev32, mask, tie_joins, zero_rule)
        return cells, k, codef, pts, finite, rng_c
    codef = np.zeros(vol.size, np.uint8)
    if nb == 0:
        return (np.zeros(0, np.int64), np.zeros(0, np.int64), codef, np.zeros(0, np.int64),
                finite, None)
    nbp = _bucket(nb)
    # windows of blocks inside the volume: copied from a strided view; the others (at the far
    # border) gathered with clipped indices, NaN (and mask False) outside
    inner = (blocks * _B + _B + 1 <= np.asarray(shape)).all(1)
    blocks = np.concatenate([blocks[inner], blocks[~inner]])
    ni = int(inner.sum())
    if ni == nb:
        # all inside: one copy; the padding repeats the last window, its output is dropped
        bi = tuple(blocks[np.minimum(np.arange(nbp), nb - 1)].T)
        win = _windows(vol)[(Ellipsis,) + bi]
        mwin = None if mask is None else _windows(mask)[(Ellipsis,) + bi]
    else:
        win = np.full((_B + 1,) * 3 + (nbp,), np.float32(np.nan), np.float32)
        mwin = None if mask is None else np.zeros((_B + 1,) * 3 + (nbp,), bool)
        bi = tuple(blocks[:ni, d] for d in range(3))
    if 0 < ni < nb:
        win[..., :ni] = _windows(vol)[(Ellipsis,) + bi]
        if mask is not None:
            mwin[..., :ni] = _windows(mask)[(Ellipsis,) + bi]
    if ni < nb:
        r = np.arange(_B + 1)
        ix, ok = [], []
        for d in range(3):
            i = blocks[ni:, d] * _B + r[:, None]  # (B+1, n)
            ok.append(i < shape[d])
            ix.append(np.minimum(i, shape[d] - 1))
        sel = (ix[0][:, None, None], ix[1][None, :, None], ix[2][None, None, :])
        inside = ok[0][:, None, None] & ok[1][None, :, None] & ok[2][None, None, :]
        win[..., ni:nb] = np.where(inside, vol[sel], np.float32(np.nan))
        if mask is not None:
            mwin[..., ni:nb] = mask[sel] & inside
    kb, cb, rb = (np.asarray(x).reshape(-1) for x in
                  _window_arrays_jit(win, lev32, mwin, tie_joins, zero_rule))

    def nonzero(x):
        nz = np.flatnonzero(x)
        return nz[nz % nbp < nb] if nbp > nb else nz

    def place(nz, n1, n2):
        loc = nz // nbp
        blk = blocks[nz - loc * nbp]
        return (((blk[:, 0] * _B + (loc >> 6)) * n1 + blk[:, 1] * _B + ((loc >> 3) & 7)) * n2
                + blk[:, 2] * _B + (loc & 7))

    # C order: sort (flat index, position) pairs packed in one int64 (codes < 2^3)
    nz = nonzero(kb)
    m = max(nz.size, 1)
    enc = np.sort(place(nz, c1, c2) * m + np.arange(nz.size))
    cells = enc // m
    at = nz[enc - cells * m]
    k, rng_c = kb[at], rb[at]
    nz = nonzero(cb)
    enc = np.sort((place(nz, shape[1], shape[2]) << 3) | cb[nz])
    pts = enc >> 3
    codef[pts] = enc & 7
    return cells, k, codef, pts, finite, rng_c

_EDGE_LO = _t.CORNER_OFFSETS[_t.EDGE_CORNERS[:, 0]]  # (12, 3) offset of each edge's low corner
_EDGE_AXIS = _t.EDGE_AXIS
_POPCOUNT = np.array([bin(c).count("1") for c in range(8)], dtype=np.int64)
# _RANK[code, a]: how many crossed axes below a a point with this code has
_RANK = np.array([[bin(c & ((1 << a) - 1)).count("1") for a in range(3)] for c in range(8)],
                 dtype=np.int64)
_RANK_FLAT = _RANK.reshape(-1)
_EPS = float(np.spacing(1.0))  # Lewiner's tolerance in its face, interior and centre formulas


class _Flat(NamedTuple):
    ntri: np.ndarray  # (R,) int64
    row_start: np.ndarray  # (R,) int64
    tri_flat: np.ndarray  # (sum ntri, 3) int64
    center: np.ndarray  # (R,) int64
    test: np.ndarray  # (16384, 3) int64


@functools.cache
def _flat_table(method: str) -> _Flat:
    """A method's table as a ragged array: row r's triangles are tri_flat[row_start[r]:][:ntri]."""
    tb = _t.method_table(method)
    ntri = tb.ntri.astype(np.int64)
    row_start = np.cumsum(ntri) - ntri
    tri_flat = np.concatenate([tb.tris[r, : tb.ntri[r]] for r in range(tb.tris.shape[0])])
    return _Flat(ntri, row_start, tri_flat.astype(np.int64), tb.center.astype(np.int64),
                 tb.test.astype(np.int64))


@functools.lru_cache(maxsize=16)
def _corner_table(method: str, s0: int, s1: int, dtype=np.int64) -> np.ndarray:
    """(R, 3) ``dtype`` per entry of ``_flat_table(method).tri_flat``: ``4 o + (2^a - 1)``, with
    ``o`` the flat offset (grid strides ``(s0, s1, 1)``) of the low end of the entry's edge from
    the cell's corner 0 and ``a`` the edge's axis (0 for the centre vertex)."""
    tri = _flat_table(method).tri_flat
    lo_off = np.append(_EDGE_LO @ np.array([s0, s1, 1], dtype=np.int64), 0)
    below = np.append((1 << _EDGE_AXIS.astype(np.int64)) - 1, 0)
    return (lo_off[tri] * 4 + below[tri]).astype(dtype)


# ----------------------------------------------------------------------------------------------
# MC33 interior test and centre vertex (generic over numpy / jax.numpy)

# slice corners A, B, C, D (A opposite C) at axis-0 offset 0 and 1, for the kind-1 test
_SLICE0 = (0, 2, 6, 4)
_SLICE1 = (1, 3, 7, 5)
# per edge: the three other edges along the same axis (kind-2 test)
_PARALLEL = np.array([[x for x in range(12) if _EDGE_AXIS[x] == _EDGE_AXIS[e] and x != e]
                      for e in range(12)], dtype=np.int64)


def _opposite_joined(xp, A, B, C, D):
    """True where the non-negative part of the bilinear square A B C D (A opposite C) joins
    two opposite corners (Lewiner's reading; ``A C - B D`` within eps counts as a separation
    of A and C, and as a join of B and D)."""
    a, b, c, d = A >= 0, B >= 0, C >= 0, D >= 0
    n = a.astype(np.int8) + b.astype(np.int8) + c.astype(np.int8) + d.astype(np.int8)
    det = A * C - B * D
    two_ac = a & c & (n == 2)
    two_bd = b & d & (n == 2)
    return (n >= 3) | (two_ac & (det >= _EPS)) | (two_bd & (det < _EPS))


def _interior_tunnel(xp, g, test):
    """MC33 interior test for cells with corner values ``g`` (n, 8) (level subtracted) and
    test descriptors ``test`` (n, 3) = (kind, edge, sign); True where the tube is built."""
    kind, edge, sign = test[:, 0], test[:, 1], test[:, 2]
    # kind 1: slice normal to axis 0 where A C - B D is extremal
    A0, B0, C0, D0 = (g[:, i] for i in _SLICE0)
    A1, B1, C1, D1 = (g[:, i] for i in _SLICE1)
    dA, dB, dC, dD = A1 - A0, B1 - B0, C1 - C0, D1 - D0
    qa = dA * dC - dB * dD
    qb = C0 * dA + A0 * dC - D0 * dB - B0 * dD
    t = -qb / (2 * qa + _EPS)
    inside = (t >= 0) & (t <= 1)
    At, Bt, Ct, Dt = A0 + dA * t, B0 + dB * t, C0 + dC * t, D0 + dD * t
    n_nonneg = ((At >= 0).astype(np.int8) + (Bt >= 0).astype(np.int8)
                + (Ct >= 0).astype(np.int8) + (Dt >= 0).astype(np.int8))
    # a positive tube needs the slice's non-negative part to join opposite corners; a
    # non-positive tube is built unless three slice corners are non-negative (Lewiner's test
    # reads the two-diagonal slices as separating for that sign)
    p1 = inside & xp.where(sign == 1, _opposite_joined(xp, At, Bt, Ct, Dt), n_nonneg >= 3)
    # kind 2: slice through the crossing on `edge`, normal to it
    e = xp.maximum(edge, 0)
    lo = xp.asarray(_t.EDGE_CORNERS[:, 0])
    hi = xp.asarray(_t.EDGE_CORNERS[:, 1])
    par = xp.asarray(_PARALLEL)[e]  # (n, 3)
    take = (lambda idx: xp.take_along_axis(g, idx, axis=1))
    glo = take(lo[e][:, None])[:, 0]
    ghi = take(hi[e][:, None])[:, 0]
    # the slice corners plo + (phi - plo) t2, t2 = glo / d, d = glo - ghi + eps, compared
    # with 0 without the division (the same rounding in NumPy and XLA)
    d = (glo - ghi + _EPS)[:, None]
    plo = take(lo[par])
    phi = take(hi[par])
    scaled = plo * d + (phi - plo) * glo[:, None]  # = value * d
    p2 = (xp.where(d > 0, scaled >= 0, scaled <= 0)).sum(axis=1) >= 2
    p = xp.where(kind == 1, p1, p2)
    return (kind > 0) & (p == (sign == 1))


def _lewiner_centre(xp, g):
    """Lewiner's centre vertex: mean of the 8 corner offsets weighted by 1 / (eps + |g|)."""
    w = 1.0 / (_EPS + xp.abs(g))  # (n, 8)
    off = xp.asarray(_t.CORNER_OFFSETS, dtype=w.dtype)  # (8, 3)
    return (w @ off) / w.sum(axis=1, keepdims=True)


# ----------------------------------------------------------------------------------------------
# gradients (generic over numpy / jax.numpy)


def _point_gradient(xp, vol, pts):
    """Index-space gradient of ``vol`` at integer grid points ``pts`` (..., 3).

    Central differences where both neighbours are finite, one-sided where only one is, 0 where
    neither. Non-finite samples are replaced by 0 right after the gather (and flagged), so no NaN
    reaches the arithmetic, nor a gradient taken through it.
    """
    shape = vol.shape

    def take(ix):
        f = vol[ix[..., 0], ix[..., 1], ix[..., 2]]
        fin = xp.isfinite(f)
        return xp.where(fin, f, xp.zeros_like(f)), fin

    f0, _ = take(pts)
    comps = []
    for d in range(3):
        step = np.zeros(3, dtype=np.int64)
        step[d] = 1
        hi = pts + step
        lo = pts - step
        in_hi = hi[..., d] <= shape[d] - 1
        in_lo = lo[..., d] >= 0
        hi = xp.where(in_hi[..., None], hi, pts)
        lo = xp.where(in_lo[..., None], lo, pts)
        fh, hok = take(hi)
        fl, lok = take(lo)
        hok = hok & in_hi
        lok = lok & in_lo
        comp = xp.where(hok & lok, 0.5 * (fh - fl),
                        xp.where(hok, fh - f0, xp.where(lok, f0 - fl, xp.zeros_like(f0))))
        comps.append(comp)
    return xp.stack(comps, axis=-1)


# ----------------------------------------------------------------------------------------------
# host path


class NoSurfaceError(RuntimeError, ValueError):
    """No surface at the given level: scikit-image's ``RuntimeError`` (also a ``ValueError``,
    the error of a bad argument)."""


def _check_method(method: str) -> None:
    if method not in _t.METHODS:
        raise ValueError(f"`method` must be one of {_t.METHODS}, got {method!r}")


def marching_cubes(
    volume: ArrayLike,
    level: float | None = None,
    *,
    spacing=(1.0, 1.0, 1.0),
    gradient_direction: str = "descent",
    step_size: int = 1,
    allow_degenerate: bool = True,
    method: str = "lewiner",
    mask: ArrayLike | None = None,
    compat: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Triangle mesh of the isosurface ``volume == level``: a drop-in for
    ``skimage.measure.marching_cubes`` (same signature, defaults, dtypes and errors).

    Args:
        volume: (M, N, P) samples, M, N, P >= 2, any real dtype; computed from its float32
            values, as scikit-image. NaN/inf samples are allowed: the cells touching them
            emit nothing (scikit-image emits NaN vertices there).
        level: the iso value; default ``(min + max) / 2`` of the float32 volume's finite
            samples. A value outside ``[min, max]`` raises ValueError.
        spacing: (3,) positive sample spacing along axes 0, 1, 2; vertices are scaled by it.
        gradient_direction: "descent" (default): the right-hand normal of each face points
            towards higher values, in index order (i0, i1, i2); "ascent": the reverse winding.
        step_size: int >= 1, cells of ``step_size`` samples: the volume is sampled at
            ``volume[::s, ::s, ::s]`` (vertex coordinates stay in the full grid's units).
        allow_degenerate: False removes the triangles with two coinciding (float32) vertices
            and merges those vertices (faces are then int64, as scikit-image).
        method: "lewiner" (default): MC33 as Lewiner et al. 2003, face ambiguities decided by
            the bilinear saddle (the asymptotic decider) and the interior ambiguities of cases
            4, 6, 7, 10, 12 and 13 by Lewiner's interior test (tunnels), with Lewiner's centre
            vertex (a mean of the 8 corners weighted by ``1 / (eps + |f - level|)``) in
            subcases 6.1.2, 7.3, 10.2, 12.2, 13.3 and 13.4; "lorensen": the classic table
            (every ambiguous face separates the minority sign, positives when 4 and 4; no
            interior test; can leave holes); "asymptotic": faces decided as "lewiner", no
            interior test, a centre vertex (mean of the loop's points) only where a loop
            cannot be split without a chord in a cube face.
        mask: optional (M, N, P) array, cast to bool; a cell (after ``step_size``) is
            processed when the mask is True at its far corner (offset (1, 1, 1)), as
            scikit-image.
        compat: False (default): ``normals`` are ``-grad f / |grad f|`` from central
            differences of the samples (one-sided at the border or next to a NaN),
            interpolated along the edge, in physical coordinates (divided by ``spacing``).
            True: scikit-image's normals, the normalized sum over the faces using a vertex of
            the cell-local one-sided differences of the two edge corners, weighted by
            ``1 / (eps + |f - level|)`` (in index space; for scikit-image's centre vertex only
            two of three components).

    Returns:
        verts: (V, 3) float32 (float64 when ``spacing`` is not (1, 1, 1)),
            ``(i0, i1, i2) * spacing``. Crossed grid edges first, ordered by (grid point,
            axis), each shared by all the triangles that use it; then the centre vertices, one
            per cell that has one. (scikit-image orders vertices by first use; the sets agree.)
        faces: (F, 3) int32 indices into ``verts`` (int64 with ``allow_degenerate=False``);
            cells in C order, as scikit-image.
        normals: (V, 3) float32 unit vectors, see ``compat``.
        values: (V,) float32, scikit-image's: for each vertex, the largest
            ``max(0, max g) - min(0, min g)`` (``g = f - level`` at the 8 corners) over the
            cells whose triangles use it.

    Triangulation: the vertex sets, face counts and topology are those of scikit-image's
    method (exact ties of the face and interior tests aside); the tables are constructed from
    the cube's geometry (see `diffshade.iso.cube_table`), so a polygon with more than three
    crossing points may be split along other diagonals than scikit-image's tables choose
    (same vertices, slightly different area; see ``tests/test_skimage_cubes.py``).

    Raises:
        ValueError: bad ``volume`` shape, ``level`` outside the data range, ``spacing``,
            ``step_size < 1``, ``gradient_direction``, ``method`` or ``mask`` shape.
        NoSurfaceError: no surface at this level; a ``RuntimeError`` as scikit-image's
            (and a ``ValueError``).
    """
    volume = _check_volume(volume)
    sp = _check_spacing(spacing)
    _check_direction(gradient_direction)
    _check_method(method)
    try:
        st = int(step_size)
    except (TypeError, ValueError) as err:
        raise TypeError(f"`step_size` must be an int >= 1, got {step_size!r}") from err
    if st < 1:
        raise ValueError(f"`step_size` must be at least one, got {step_size!r}")
    vol = np.ascontiguousarray(np.asarray(volume), np.float32)
    m = None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != vol.shape:
            raise ValueError(f"`mask` must have the volume's shape {vol.shape}, got {m.shape}")
        m = m.astype(bool, copy=False)
    if level is None:
        lo, hi = vol.min(), vol.max()
        if not (np.isfinite(lo) and np.isfinite(hi)):
            # scikit-image's min and max are NaN with a NaN sample: use the finite ones
            fin = vol[np.isfinite(vol)]
            if fin.size == 0:
                raise NoSurfaceError("`volume` has no finite sample: no surface")
            lo, hi = fin.min(), fin.max()
        level = 0.5 * (lo + hi)
    else:
        try:
            level = float(level)
        except (TypeError, ValueError) as err:
            raise TypeError(f"`level` must be a real number, got {level!r}") from err
        if level < vol.min() or level > vol.max():
            raise ValueError(f"`level` must be within the volume's data range "
                             f"[{vol.min()}, {vol.max()}], got {level}")
    lev = float(level)
    if st > 1:
        vol = np.ascontiguousarray(vol[::st, ::st, ::st])
        if m is not None:
            m = m[::st, ::st, ::st]
        if min(vol.shape) < 2:
            raise NoSurfaceError("No surface found at the given iso value.")
    # scikit-image compares the float32 samples with the level in float64: v > lev exactly
    # when v > lev32, the largest float32 not above lev; a sample equals the level only when
    # lev is a float32
    lev32 = _float32_below(lev)
    zero_rule = (method == "lewiner" and float(lev32) == lev
                 and bool(np.any(vol == lev32)))
    cells, k, codef, pts, finite, rng_c = _screened_arrays(vol, lev32, m, method == "lewiner",
                                                           zero_rule)
    verts, faces, normals, values = _mesh_from_arrays(
        vol, lev, cells, k, codef, pts, finite, method, compat, st,
        gradient_direction, sp, m is not None, rng_c)
    if faces.shape[0] == 0:
        raise NoSurfaceError(f"No surface found at the given iso value ({lev}).")
    if not allow_degenerate:
        verts, faces, normals, values = _remove_degenerate(verts, faces, normals, values)
    if not np.array_equal(sp, (1.0, 1.0, 1.0)):
        # float32 * float64: float64, as scikit-image; but float32 after
        # allow_degenerate=False (scikit-image scales before it merges, in float32)
        verts = verts * sp
        if not allow_degenerate:
            verts = verts.astype(np.float32)
    return verts, faces, normals, values


def _float32_below(x: float) -> np.float32:
    """The largest float32 not above ``x`` (a float32 ``v`` is ``> x`` exactly when it is
    ``> _float32_below(x)``)."""
    f = np.float32(x)
    if float(f) > x:
        f = np.nextafter(f, np.float32(-np.inf))
    return f


def _remove_degenerate(verts, faces, normals, values):
    """Drop faces with two coinciding vertices; merge such vertices into the lowest index."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = verts[faces]  # (F, 3, 3)
    eq01 = (v[:, 0] == v[:, 1]).all(1)
    eq02 = (v[:, 0] == v[:, 2]).all(1)
    eq12 = (v[:, 1] == v[:, 2]).all(1)
    bad = eq01 | eq02 | eq12
    if not bad.any():
        return verts, faces.astype(np.int64), normals, values
    pairs = np.concatenate([faces[eq01][:, [0, 1]], faces[eq02][:, [0, 2]],
                            faces[eq12][:, [1, 2]]])
    n = verts.shape[0]
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    rep = np.full(lab.max() + 1, n, np.int64)
    np.minimum.at(rep, lab, np.arange(n))
    target = rep[lab]
    keep = target == np.arange(n)
    new = np.cumsum(keep) - 1
    f2 = new[target[faces[~bad]]]
    return verts[keep], f2.astype(np.int64), normals[keep], values[keep]


_FACE_CHUNK = 1 << 14  # triangles per pass of the face ids in `_mesh_from_arrays`
_GRAD_CHUNK = 1 << 14  # edges per pass of the normals (their samples stay in the cache)


def _np_gradient(vf, shape, strides, lin, ijk, all_finite):
    """`_point_gradient` for NumPy: index-space gradient at flat grid indices ``lin`` (M,).

    ``ijk`` is the list of the three (M,) coordinate arrays; returns a list of three (M,) float64
    components. Central differences for all points first (indices clipped into range), then the
    general rule only for the few points at the border or next to a non-finite sample.
    """
    # gathered in the volume's dtype, the difference taken in float64; one index buffer
    ix = np.empty(lin.shape, np.int64)
    fh = np.empty(lin.shape, vf.dtype)
    fl = np.empty(lin.shape, vf.dtype)
    out = []
    special = np.zeros(lin.shape, dtype=bool)
    for s in strides:
        np.take(vf, np.add(lin, s, out=ix), mode="clip", out=fh)
        np.take(vf, np.subtract(lin, s, out=ix), mode="clip", out=fl)
        o = np.subtract(fh, fl, dtype=np.float64)
        o *= 0.5
        out.append(o)
        if not all_finite:
            special |= ~(np.isfinite(fh) & np.isfinite(fl))
    # at the border: c == 0 or c == n - 1, i.e. c - 1 >= n - 2 as unsigned
    for d in range(3):
        np.subtract(ijk[d], 1, out=ix)
        special |= ix.view(np.uint64) >= np.uint64(shape[d] - 2)
    sp = np.flatnonzero(special)
    if sp.size:
        lin_s = lin[sp]
        f0 = vf[lin_s].astype(np.float64)
        for d in range(3):
            c_s = ijk[d][sp]
            in_hi = c_s < shape[d] - 1
            in_lo = c_s > 0
            fh = vf[np.where(in_hi, lin_s + strides[d], lin_s)].astype(np.float64)
            fl = vf[np.where(in_lo, lin_s - strides[d], lin_s)].astype(np.float64)
            hok = in_hi & np.isfinite(fh)
            lok = in_lo & np.isfinite(fl)
            with np.errstate(invalid="ignore"):
                c = np.where(hok & lok, 0.5 * (fh - fl), 0.0)
                c = np.where(hok & ~lok, fh - f0, c)
                c = np.where(lok & ~hok, f0 - fl, c)
            out[d][sp] = c
    return out


def _edge_normals(vf, shape, strides, p, q, ijk, on, axis, t, fa, fb, gsp, all_finite, out):
    """Unit normals (n, 3) into ``out`` of n edge vertices: minus the physical gradient
    interpolated at ``t`` between the edges' ends ``p`` (coordinates ``ijk``) and ``q`` (one step
    along ``axis``; ``on[d]``: axis == d), the edge direction where it vanishes."""
    ga = _np_gradient(vf, shape, strides, p, ijk, all_finite)
    gb = _np_gradient(vf, shape, strides, q, [ijk[d] + on[d] for d in range(3)],
                            all_finite)
    # (ga + t (gb - ga)) / gsp, nrm = sqrt((g0 g0 + g1 g1) + g2 g2), in place (x / 1 = x)
    gp = []
    for d in range(3):
        g = np.subtract(gb[d], ga[d], out=gb[d])
        g *= t
        g += ga[d]
        if gsp[d] != 1.0:
            g /= gsp[d]
        gp.append(g)
    nrm = gp[0] * gp[0]
    for d in (1, 2):
        nrm += gp[d] * gp[d]
    np.sqrt(nrm, out=nrm)
    # a vanishing interpolated gradient (possible at saddles): fall back to the edge
    bad = ~(nrm > 0)
    if np.any(bad):
        edge_dir = np.sign(fb - fa)
        for d in range(3):
            gp[d] = np.where(bad, np.where(on[d], edge_dir / gsp[d], 0.0), gp[d])
        nrm = np.where(bad, 1.0 / gsp[axis], nrm)
    for d in range(3):
        np.divide(gp[d], nrm, out=out[:, d])
    np.negative(out, out=out)  # -(a / b) = (-a) / b


def _aligned(a: np.ndarray, dtype) -> np.ndarray:
    """``a`` as a C-contiguous, 64-byte aligned array of ``dtype`` (copied only if needed)."""
    if a.dtype == dtype and a.flags.c_contiguous and a.ctypes.data % 64 == 0:
        return a
    buf = np.empty(a.size * dtype.itemsize + 64, dtype=np.uint8)
    off = (-buf.ctypes.data) % 64
    out = buf[off:off + a.size * dtype.itemsize].view(dtype).reshape(a.shape)
    out[...] = a
    return out


# skimage's cell-local corner gradients: corner q gets the one-sided differences (low minus
# high along each axis) taken on the cube line through corner _SK_SWAP[q] (its internal corner
# numbering pairs corners (.., 1, 0) <-> (.., 1, 1) of axes (0, 1, 2) here)
_SK_SWAP = np.array([c ^ (((c >> 1) & 1) << 2) for c in range(8)], dtype=np.int64)


def _corner_descents(g):
    """(n, 8, 3): at each corner, ``g(low) - g(high)`` along each axis on the cube."""
    out = np.empty(g.shape + (3,), g.dtype)
    for c in range(8):
        for a in range(3):
            lo, hi = c & ~(1 << a), c | (1 << a)
            out[:, c, a] = g[:, lo] - g[:, hi]
    return out


def _mesh_from_arrays(vol, lev, cells, k, codef, pts, all_finite, method, compat, st,
                      gradient_direction, sp, masked, rng_c=None):
    n0, n1, n2 = vol.shape
    strides = np.array([n1 * n2, n2, 1], dtype=np.int64)
    c1, c2 = n1 - 1, n2 - 1
    tb = _flat_table(method)
    if cells.size == 0:
        return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                np.zeros((0, 3), np.float32), np.zeros((0,), np.float32))
    k = k.astype(np.int64)
    i = cells // (c1 * c2)
    r = cells - i * (c1 * c2)
    j = r // c2
    cbase = i * strides[0] + j * strides[1] + (r - j * c2)  # grid point of each cell's corner 0
    vf = vol.reshape(-1)
    corner_lin = (_t.CORNER_OFFSETS @ strides).astype(np.int64)  # (8,)

    def corners(sel):  # (len(sel), 8) float64 corner values minus the level
        return vf[cbase[sel][:, None] + corner_lin[None, :]].astype(np.float64) - lev

    row = k * 2
    if method == "lewiner":
        test = tb.test[k]
        sel = np.flatnonzero(test[:, 0] > 0)
        if sel.size:
            row[sel] += _interior_tunnel(np, corners(sel), test[sel])
    nt = tb.ntri[row]
    # ragged gather of each cell's triangles from the flat table: idx (T,) table rows
    first = np.cumsum(nt) - nt
    ntot = int(first[-1] + nt[-1])
    # int32 index arithmetic (half the memory traffic) unless the grid or the ids need more
    it = np.int32 if max(vol.size * 4, pts.size * 24, ntot) < 2**31 else np.int64
    idx = np.repeat((tb.row_start[row] - first).astype(it), nt)
    idx += np.arange(ntot, dtype=it)

    # vertices, numbered by (grid point, axis) over the crossed grid edges
    pcode = codef[pts]
    pfirst = np.cumsum(_POPCOUNT[pcode]) - _POPCOUNT[pcode]
    # per crossed point: its first vertex id times 8 plus its edge code, so that one gather
    # gives both; only read where written (page faults only); int32 unless the ids need more
    vmap = np.empty(codef.size, dtype=it)
    vmap[pts] = (pfirst << 3) | pcode
    bits = np.unpackbits(pcode[:, None], axis=1, count=3, bitorder="little")  # (P, 3) 0/1
    flat_bits = np.flatnonzero(bits.reshape(-1).view(np.bool_))
    axis = flat_bits % 3
    pcount = _POPCOUNT[pcode]  # edges (vertices) per crossed point
    p = np.repeat(pts, pcount)  # = pts[flat_bits // 3]
    n_edge = p.size

    # triangle corners -> vertex ids: the id of the point at the low end of each corner's edge
    # plus the edge axis's rank among the point's crossed axes
    # (rank: the popcount of the code's bits below the axis, v - (v >> 1) for 2-bit v)
    # in chunks of triangles (cells in order: each chunk reads a few grid planes of vmap)
    table = _corner_table(method, int(strides[0]), int(strides[1]), it)
    tcb = np.repeat(cbase.astype(it), nt)
    faces = np.empty((ntot, 3), it)
    for a in range(0, ntot, _FACE_CHUNK):
        b = min(a + _FACE_CHUNK, ntot)
        ent = np.take(table, idx[a:b], axis=0)
        tp = ent >> 2
        tp += tcb[a:b, None]  # low grid point of each corner's edge
        f = np.take(vmap, tp)  # packed (first id, code) of that point
        ent &= 3
        ent &= f  # v: the code's bits below the axis
        f >>= 3
        f += ent
        ent >>= 1
        f -= ent  # first id + popcount(v)
        faces[a:b] = f
    del tcb
    ccells = np.flatnonzero(tb.center[row])  # cells (in `cells`) with a centre vertex
    has_centre = ccells.size > 0
    if has_centre:
        # the triangles of those cells (in order) and which of ccells each belongs to
        ntc = nt[ccells]
        tsel = np.repeat(first[ccells] - (np.cumsum(ntc) - ntc), ntc) + np.arange(ntc.sum())
        tsel_c = np.repeat(np.arange(ccells.size), ntc)
        rc, cols_c = np.nonzero(tb.tri_flat[idx[tsel]] == _t.CENTER)
        faces[tsel[rc], cols_c] = n_edge + tsel_c[rc]

    q = p + strides[axis]
    fa = np.repeat(vf[pts].astype(np.float64), pcount)
    fb = vf[q].astype(np.float64)
    # scikit-image's weighting t = wb / (wa + wb), w = 1 / (eps + |f - level|): the linear
    # interpolation (level - fa) / (fb - fa) up to eps; a sample at the level lands eps away
    # from its grid point, as there (which decides what allow_degenerate=False merges)
    wa = 1.0 / (_EPS + np.abs(fa - lev))
    wb = 1.0 / (_EPS + np.abs(fb - lev))
    t = wb / (wa + wb)
    # grid coordinates of the crossed points, then of each edge's low end
    i0 = pts // strides[0]
    rr = pts - i0 * strides[0]
    i1 = rr // strides[1]
    ijk_pts = [i0, i1, rr - i1 * strides[1]]
    ijk = [np.repeat(c, pcount) for c in ijk_pts]
    on = [axis == d for d in range(3)]
    # the low end's coordinates (exact in float64), plus t along the edge's axis
    verts = np.empty((n_edge, 3), dtype=np.float64)
    for d in range(3):
        col = verts[:, d]
        col[...] = ijk[d]
        np.add(col, t, out=col, where=on[d])

    if not compat:
        # in chunks of edges (points in order): the gathers and the arithmetic stay in the cache
        gsp = sp * st
        normals = np.empty((n_edge, 3), dtype=np.float64)
        for a in range(0, n_edge, _GRAD_CHUNK):
            c = slice(a, min(a + _GRAD_CHUNK, n_edge))
            _edge_normals(vf, vol.shape, strides, p[c], q[c], [x[c] for x in ijk],
                          [x[c] for x in on], axis[c], t[c], fa[c], fb[c], gsp, all_finite,
                          normals[c])

    if has_centre:
        gc = corners(ccells)
        if method == "lewiner":
            loc = np.stack(np.unravel_index(cbase[ccells], vol.shape), axis=1)
            cv = loc + _lewiner_centre(np, gc)
        else:
            member = (tb.center[row[ccells]][:, None] >> np.arange(12)) & 1
            lo_off = _EDGE_LO @ strides
            pk = vmap[cbase[ccells][:, None] + lo_off[None, :]]  # (C, 12)
            eid = (pk >> 3) + _RANK_FLAT[(pk & 7) * 3 + _EDGE_AXIS[None, :]]
            eid = np.where(member > 0, eid, 0)
            w = member / member.sum(1, keepdims=True)
            cv = np.einsum("ce,ced->cd", w, verts[eid])
        verts = np.concatenate([verts, cv])
        if not compat:
            # centre normal: the centre's own interpolated gradient direction, from the
            # mean of the cell's edge-vertex normals it is surrounded by
            cn = _centre_normals(faces, tsel, tsel_c, ccells.size, normals, n_edge)
            normals = np.concatenate([normals, cn])

    # values (scikit-image's): largest corner range of the cells using each vertex
    # (corner values of every active cell, float32: the ranges are float32 in scikit-image)
    if rng_c is None:
        gmax = np.zeros(cells.size, np.float32)
        gmin = np.zeros(cells.size, np.float32)
        lev32 = np.float32(lev)
        for c in range(8):
            gc8 = vf[cbase + corner_lin[c]] - lev32
            np.maximum(gmax, gc8, out=gmax)
            np.minimum(gmin, gc8, out=gmin)
        rng_c = gmax - gmin
    values = np.zeros(verts.shape[0], np.float32)
    np.maximum.at(values, faces.reshape(-1), np.repeat(rng_c, nt * 3))
    if compat:
        cell_of = np.repeat(np.arange(cells.size), nt)
        normals = _skimage_normals(verts.shape[0], faces, tb.tri_flat[idx], cell_of,
                                   corners(slice(None)))

    if gradient_direction == "ascent":
        faces = faces[:, ::-1]
    # crossed edges next to NaN or masked-out cells only may be unused: drop them (without
    # those, every crossed edge lies in a cell that emits triangles with it)
    used = None
    if masked or not all_finite:
        used = np.zeros(verts.shape[0], dtype=bool)
        used[faces] = True
    if used is not None and not used.all():
        remap = np.cumsum(used) - 1
        faces = remap[faces]
        verts, normals, values = verts[used], normals[used], values[used]
    verts = (verts * st).astype(np.float32)
    return (verts, np.ascontiguousarray(faces, dtype=np.int32), normals.astype(np.float32),
            values.astype(np.float32))


def _centre_normals(faces, tsel, tsel_c, nc, normals, n_edge):
    """Unit mean of the edge-vertex normals of each centre vertex's cell triangles.

    tsel: (S,) increasing indices of the triangles of the nc cells with a centre vertex;
    tsel_c: (S,) which of those cells (0..nc-1) each belongs to."""
    fv = faces[tsel].T.reshape(-1)  # columns in turn, triangles in order (as a loop of add.at)
    ok = fv < n_edge
    ci = np.tile(tsel_c, 3)[ok]
    nv = normals[fv[ok]]
    # bincount adds in index order: the same sums, rounding included, as np.add.at
    acc = np.stack([np.bincount(ci, weights=nv[:, d], minlength=nc) for d in range(3)], axis=1)
    nn = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.where(nn > 0, nn, 1.0)


def _skimage_normals(nv, faces, tri, cell_of, g):
    """scikit-image's normals: see `marching_cubes` (``compat=True``)."""
    acc = np.zeros((nv, 3))
    desc = _corner_descents(g)  # (cells, 8, 3)
    w = 1.0 / (_EPS + np.abs(g))  # (cells, 8)
    ec = _t.EDGE_CORNERS
    for col in range(3):
        e = tri[:, col]
        cell = cell_of
        is_edge = e < 12
        ee = np.where(is_edge, e, 0)
        ca, cb = ec[ee, 0], ec[ee, 1]
        contrib = (w[cell, ca][:, None] * desc[cell, _SK_SWAP[ca]]
                   + w[cell, cb][:, None] * desc[cell, _SK_SWAP[cb]])
        if not is_edge.all():
            s = (w[cell][:, :, None] * desc[cell]).sum(1)  # (T, 3)
            # scikit-image's centre gradient keeps two components, axis 0's sum on axis 2
            centre = np.stack([np.zeros(len(cell)), s[:, 1], s[:, 0]], axis=1)
            contrib = np.where(is_edge[:, None], contrib, centre)
        np.add.at(acc, faces[:, col], contrib)
    nn = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.where(nn > 0, nn, 1.0)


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


def marching_cubes_static(
    volume: Float[ArrayLike, "M N P"],
    level: Float[ArrayLike, ""],
    *,
    max_triangles: int | None = None,
    capacity: int | Literal["auto"] | None = None,
    spacing=(1.0, 1.0, 1.0),
    mask: Bool[ArrayLike, "M N P"] | None = None,
    gradient_direction: str = "descent",
    method: str = "lewiner",
) -> Triangles | SparseTriangles:
    """Marching cubes with static output shapes: works under `jax.jit`, `jax.grad`, `jax.vmap`.

    Same table, ambiguity rule and conventions as `marching_cubes`, but returns a triangle soup
    (vertices not shared) of fixed capacity. Two forms, the same triangles:

    * dense (``max_triangles=T``): every cell is classified and the crossed ones compacted
      with XLA's ``nonzero(size=)`` over the whole volume; `Triangles`, cells in C order and
      within a cell the table's order. For small volumes and `jax.vmap`.
    * sparse (``capacity=K``): blocks of 4^3 cells are screened by the min and max of their
      samples in one pass, the crossed cells of the blocks whose range holds the level (or a
      NaN) are listed (a loop over 256 blocks at a time; the cells' keys, cheap, are
      computed for the whole volume at once), and the interior tests and triangles are
      evaluated only for the listed cells (on 5/8 of K cell slots when the cells fit there
      and K >= 8192, else on K); `SparseTriangles` with K slots, ``count``, ``total`` and
      ``overflow``. Beyond the keys, the work grows with the blocks the surface passes
      through, not with the volume. A call outside
      `jax.jit` that overflows warns (`CapacityWarning`), and ``to_numpy()`` of an overflowed
      result raises. ``capacity="auto"`` counts the triangles first (a second, cheaper pass
      over the cells' keys; not on traced values; a cell with an interior test counts with
      the larger of its two triangulations, so the count is an upper bound) and rounds up to
      a quarter octave (few compilations).

    Differentiability: vertex positions ``p_a + t e`` with ``t = (level - f_a) / (f_b - f_a)``
    are differentiable with respect to ``volume``, ``level`` and ``spacing`` (the triangulation,
    a discrete choice, has zero derivative). The division is guarded on both sides of a
    ``where`` (never divides by 0, also in padding slots), and NaN samples are replaced by 0
    before any arithmetic, so gradients are finite everywhere; the gradient with respect to a
    NaN sample is 0.

    Args:
        volume: (M, N, P) float samples (NaN allowed: cells touching one emit nothing).
        level: scalar iso value.
        max_triangles: capacity T of the dense form (static int > 0).
        capacity: capacity K of the sparse form (static int > 0) or "auto"; give one of
            ``max_triangles`` and ``capacity``.
        spacing: (3,) positive spacing (may be traced).
        mask: optional (M, N, P) bool; a cell is processed when True at its far corner
            (offset (1, 1, 1)), as `marching_cubes`.
        gradient_direction: "descent" (default) or "ascent", see `marching_cubes`.
        method: "lewiner" (default), "lorensen" or "asymptotic": the same tables and tests as
            `marching_cubes` (static). Lewiner's centre vertex uses the weights
            ``1 / (eps + |f - level|)`` with the dtype's eps (scikit-image: float64's), so
            that its gradient stays finite.

    Returns:
        `Triangles` (dense) with (T, 3, 3) vertices and normals, (T,) valid, count and
        overflow; `SparseTriangles` (sparse) with (K, 3, 3) vertices and normals, (K,) valid
        and cell, count, total and overflow.

    Raises:
        ValueError: bad ``volume``, ``level``, ``spacing``, ``mask``, ``method`` or
            ``gradient_direction``; neither or both of ``max_triangles`` and ``capacity``, or
            one that is not a positive int (or "auto" for ``capacity``); ``capacity="auto"`` on
            traced values.
    """
    _check_volume(volume)
    if (max_triangles is None) == (capacity is None):
        raise ValueError("give one of `max_triangles` (dense form) and `capacity` (sparse "
                         f"form), got max_triangles={max_triangles!r}, capacity={capacity!r}")
    if capacity is not None:
        if capacity != "auto" and not _positive_int(capacity):
            raise ValueError(f"`capacity` must be a positive int or 'auto', got {capacity!r}")
    elif not _positive_int(max_triangles):
        raise ValueError(f"`max_triangles` must be a positive int, got {max_triangles!r}")
    _check_direction(gradient_direction)
    _check_method(method)
    if not isinstance(spacing, jax.core.Tracer):
        _check_spacing(spacing)
    if not isinstance(level, jax.core.Tracer):
        lv = np.asarray(level)
        if lv.shape != ():
            raise ValueError(f"`level` must be a scalar, got shape {lv.shape}")
        if not np.isfinite(lv):
            raise ValueError(f"`level` must be finite, got {lv}")
    vol = jnp.asarray(volume)
    if not jnp.issubdtype(vol.dtype, jnp.floating):
        vol = vol.astype(jnp.result_type(float))
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != vol.shape or mask.dtype != jnp.bool_:
            raise ValueError(
                f"`mask` must be a bool array of shape {vol.shape}, got {mask.dtype}{mask.shape}"
            )
    level = jnp.asarray(level, vol.dtype)
    spacing = jnp.asarray(spacing, vol.dtype)
    if capacity is not None:
        return _marching_cubes_sparse(vol, level, spacing, mask, capacity,
                                      gradient_direction == "ascent", method)
    return _static_impl(vol, level, spacing, mask, int(max_triangles),
                        gradient_direction == "ascent", method)


@functools.partial(jax.jit, static_argnums=(4, 5, 6))
def _static_impl(vol, level, spacing, mask, cap: int, ascent: bool, method: str) -> Triangles:
    dt = vol.dtype
    tb = _t.method_table(method)
    ok = jnp.isfinite(vol)
    vsafe = jnp.where(ok, vol, jnp.zeros((), dt))  # double where: NaN never reaches arithmetic
    keys = _cell_keys(jax.lax.stop_gradient(vol), jax.lax.stop_gradient(level), mask,
                      method == "lewiner")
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
        tun = _interior_tunnel(jnp, jax.lax.stop_gradient(gc), test)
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
    lo = cidx[:, None, :] + jnp.asarray(_EDGE_LO)[None]  # (ncell, 12, 3) grid points
    e = jnp.asarray(np.eye(3, dtype=np.int64)[_EDGE_AXIS])  # (12, 3)
    hi = lo + e
    fa = vsafe[lo[..., 0], lo[..., 1], lo[..., 2]]
    fb = vsafe[hi[..., 0], hi[..., 1], hi[..., 2]]
    den = fb - fa
    crossed = ((fa > level) != (fb > level)) & cell_ok[:, None]
    good = crossed & (den != 0)
    t = jnp.where(good, (level - fa) / jnp.where(good, den, jnp.ones((), dt)), 0.5)
    pos = (lo.astype(dt) + t[..., None] * e.astype(dt)) * spacing

    ga = _point_gradient(jnp, vol, lo)
    gb = _point_gradient(jnp, vol, hi)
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


# ----------------------------------------------------------------------------------------------
# sparse static-shape path (capacity=K): only the blocks of cells the surface passes through

_SB = 4  # cells per block side of the screening pass of the sparse static path
_SC = 256  # blocks classified per loop step


class SparseTriangles(NamedTuple):
    """Fixed-capacity triangle list from ``marching_cubes_static(..., capacity=K)`` (a pytree).

    Attributes:
        vertices: (K, 3, 3) float, the corners of each triangle as in `Triangles`; 0 in empty
            slots.
        normals: (K, 3, 3) float unit ``-grad f / |grad f|`` at each corner; 0 in empty slots.
        valid: (K,) bool, which slots hold a triangle (the first ``count``).
        count: () int32, triangles held, ``min(total, K)``.
        overflow: () bool, ``total > K``: the triangles after the first K (in the order below)
            are missing. Never False when one is missing.
        total: () int32, how many triangles the surface has, also those beyond the capacity.
        cell: (K,) int32, flat C-order index of the cell each triangle comes from (into the
            (M-1, N-1, P-1) cells); -1 in empty slots.

    Order (deterministic): the blocks of 4^3 cells that can hold a crossing, in C order, taken
    256 at a time; within such a chunk by the cell's position in its block (C order), then by
    block; a cell's triangles in the table's order. (The dense form orders all cells in C
    order instead: the two hold the same triangles, in different slots.)
    """

    vertices: Float[Array, "K 3 3"]
    normals: Float[Array, "K 3 3"]
    valid: Bool[Array, " K"]
    count: Int[Array, ""]
    overflow: Bool[Array, ""]
    total: Int[Array, ""]
    cell: Int[Array, " K"]

    # the dense form's members: they read only the fields both forms share (and `total` where
    # there is one)
    capacity = Triangles.capacity
    surface_area = Triangles.surface_area
    signed_volume = Triangles.signed_volume
    to_numpy = Triangles.to_numpy


def _static_table(method: str):
    """The method's table as device arrays (the sparse static path's one use of the table):
    tris (R, MAX, 3) int32 edge ids (12 = centre), center (R,) int32 edge bits of the loop a
    centre vertex averages, and per key (16384,) int32 packed: bits 0-3 the triangle count
    without the tunnel, 4-7 with it, 8-9 the interior test's kind, 10-13 its edge + 1, 14 its
    sign (see `_interior_tunnel`)."""
    tb = _t.method_table(method)
    nt = tb.ntri.astype(np.int32)
    test = tb.test.astype(np.int32)
    info = (nt[0::2] | (nt[1::2] << 4) | (test[:, 0] << 8) | ((test[:, 1] + 1) << 10)
            | (test[:, 2] << 14))
    return (jnp.asarray(tb.tris, jnp.int32), jnp.asarray(tb.center, jnp.int32),
            jnp.asarray(info, jnp.int32))


def _interior_tunnel_lanes(g, kind, edge, sign):
    """`_interior_tunnel` for JAX on a list of 8 same-shape arrays ``g[c]`` (corner values,
    level subtracted), elementwise (the edge of a kind-2 test picked by selects, not
    gathers): the same arithmetic, so the same decisions."""
    A0, B0, C0, D0 = (g[i] for i in _SLICE0)
    A1, B1, C1, D1 = (g[i] for i in _SLICE1)
    dA, dB, dC, dD = A1 - A0, B1 - B0, C1 - C0, D1 - D0
    qa = dA * dC - dB * dD
    qb = C0 * dA + A0 * dC - D0 * dB - B0 * dD
    t = -qb / (2 * qa + _EPS)
    inside = (t >= 0) & (t <= 1)
    At, Bt, Ct, Dt = A0 + dA * t, B0 + dB * t, C0 + dC * t, D0 + dD * t
    n_nonneg = ((At >= 0).astype(np.int8) + (Bt >= 0).astype(np.int8)
                + (Ct >= 0).astype(np.int8) + (Dt >= 0).astype(np.int8))
    p1 = inside & jnp.where(sign == 1, _opposite_joined(jnp, At, Bt, Ct, Dt), n_nonneg >= 3)

    def pick(corner_of_edge):  # g at the corner corner_of_edge[edge] (edge -1: edge 0's)
        out = g[int(corner_of_edge[0])]
        for ee in range(1, 12):
            out = jnp.where(edge == ee, g[int(corner_of_edge[ee])], out)
        return out

    glo = pick(_t.EDGE_CORNERS[:, 0])
    ghi = pick(_t.EDGE_CORNERS[:, 1])
    d = glo - ghi + _EPS
    n_ok = jnp.zeros(glo.shape, np.int32)
    for j in range(3):
        plo = pick(_t.EDGE_CORNERS[_PARALLEL[:, j], 0])
        phi = pick(_t.EDGE_CORNERS[_PARALLEL[:, j], 1])
        scaled = plo * d + (phi - plo) * glo
        n_ok = n_ok + jnp.where(d > 0, scaled >= 0, scaled <= 0).astype(np.int32)
    p = jnp.where(kind == 1, p1, n_ok >= 2)
    return (kind > 0) & (p == (sign == 1))


def _static_block_extrema(vs, B: int):
    """Min and max of the (B+1)^3 samples of every block of B^3 cells, (nb0, nb1, nb2) each,
    ``nb = ceil((n - 1) / B)``: one strided window reduction per axis (separable; windows of
    B + 1 samples, stride B, the last one clipped). A NaN either propagates (the block is kept)
    or is skipped (the extrema of the block's other samples): either screens correctly, as
    the cells touching a NaN emit nothing."""
    lo = hi = vs
    for a in range(3):
        n = vs.shape[a]
        nb = -(-(n - 1) // B)
        win, step, pad = [1, 1, 1], [1, 1, 1], [(0, 0)] * 3
        win[a], step[a], pad[a] = B + 1, B, (0, nb * B + 1 - n)
        lo = jax.lax.reduce_window(lo, jnp.array(jnp.inf, vs.dtype), jax.lax.min, win, step, pad)
        hi = jax.lax.reduce_window(hi, jnp.array(-jnp.inf, vs.dtype), jax.lax.max, win, step,
                                   pad)
    return lo, hi


def _chunk_keys(vflat, mflat, shape, nbs, tid, lv, tie_joins: bool, B: int):
    """Classify the cells of the blocks ``tid`` (C,) (``>= n_blocks``: none) by their key.

    Returns the flat C-order cell index (B^3 C,) and key (B^3 C,) int32 (0: no triangle),
    flat in (cell position in the block, block) order, and the blocks' sample windows
    (B+1, B+1, B+1, C) and keys (B, B, B, C) for `_chunk_ntri`.
    """
    M, N, P = shape
    nb0, nb1, nb2 = nbs
    live = tid < nb0 * nb1 * nb2
    b0 = tid // (nb1 * nb2)
    r = tid - b0 * (nb1 * nb2)
    b1 = r // nb2
    b2 = r - b1 * nb2
    ar = jnp.arange(B + 1, dtype=jnp.int32)[:, None]
    ix, ins = [], []
    for b, n in zip((b0, b1, b2), (M, N, P), strict=True):
        i = b[None, :] * B + ar  # (B+1, C)
        ins.append(i < n)
        ix.append(jnp.minimum(i, n - 1))
    flat = (ix[0][:, None, None, :] * (N * P) + ix[1][None, :, None, :] * P
            + ix[2][None, None, :, :])  # (B+1, B+1, B+1, C): windows last (vectorizes)
    inside = (ins[0][:, None, None, :] & ins[1][None, :, None, :] & ins[2][None, None, :, :]
              & live[None, None, None, :])
    win = jnp.where(inside, vflat[flat], jnp.asarray(jnp.nan, vflat.dtype))
    mwin = None if mflat is None else (mflat[flat] & inside)
    k = _cell_keys(win, lv, mwin, tie_joins).astype(jnp.int32)  # (B, B, B, C)
    loc = jnp.arange(B, dtype=jnp.int32)
    cell = (((b0[None, None, None, :] * B + loc[:, None, None, None]) * (N - 1)
             + b1[None, None, None, :] * B + loc[None, :, None, None]) * (P - 1)
            + b2[None, None, None, :] * B + loc[None, None, :, None])
    # flat in the (B, B, B, C) order of the arrays: a transpose to blocks first costs more
    # than the whole classification on the CPU
    return cell.reshape(-1), k.reshape(-1), win, k


def _row_and_ntri(g, key, info, tie_joins: bool):
    """Table row (key * 2 + tunnel) and triangle count of cells of keys ``key`` (any shape)
    whose corner values minus the level are ``g`` (8 arrays of that shape): the interior test
    (lewiner) is evaluated here, on the cells given, not during the classification."""
    inf = info[key]
    nt = inf & 15
    row = key * 2
    if tie_joins:  # lewiner: the interior test
        tun = _interior_tunnel_lanes(g, (inf >> 8) & 3, ((inf >> 10) & 15) - 1,
                                     (inf >> 14) & 1)
        row = row + tun.astype(jnp.int32)
        nt = jnp.where(tun, (inf >> 4) & 15, nt)
    return row, nt


def _chunk_ntri(win, k, lv, info, tie_joins: bool, B: int):
    """Triangles per cell (B, B, B, C) of a classified chunk (`_chunk_keys`' window and keys)."""
    cshape = (B,) * 3
    g = [_corner(win, c, cshape) - lv for c in range(8)] if tie_joins else None
    return _row_and_ntri(g, k, info, tie_joins)[1]


def _sparse_cells(vs, lv, mask, *, cap: int, tie_joins: bool, info, B: int, C: int):
    """The first ``cap`` crossed cells (integers, no gradient): screening of the blocks by
    their extrema, then a loop that classifies C blocks at a time and appends their crossed
    cells.

    Returns (ck (cap, 2) int32 [flat cell index, key] per cell slot, in the order documented
    in `SparseTriangles`; ncell: crossed cells, also those past the capacity; tail: the
    triangles of the cells past the capacity, counted only in a chunk that has such cells).
    """
    shape = vs.shape
    mn, mx = _static_block_extrema(vs, B)
    nbs = mn.shape
    n_blocks = mn.size
    active = ((mx > lv) & (mn <= lv)) | jnp.isnan(mn) | jnp.isnan(mx)
    C = min(C, n_blocks)
    n_chunks = -(-n_blocks // C)
    (ids,) = jnp.nonzero(active.reshape(-1), size=n_chunks * C, fill_value=n_blocks)
    ids = ids.astype(jnp.int32)
    n_steps = (jnp.sum(active, dtype=jnp.int32) + C - 1) // C
    vflat = vs.reshape(-1)
    mflat = None if mask is None else mask.reshape(-1)

    def classify(k):
        tid = jax.lax.dynamic_slice(ids, (k * C,), (C,))
        return _chunk_keys(vflat, mflat, shape, nbs, tid, lv, tie_joins, B)

    K = cap
    # every cell's key at once: cheaper than gathering the blocks' sample windows (the
    # windows are gathered only in a chunk whose cells overflow, for their interior tests)
    # (indexed in 3-D: a flat view of it costs XLA a copy in another layout, 7x the keys)
    keys = _cell_keys(vs, lv, mask, tie_joins)
    cshape = tuple(n - 1 for n in shape)
    loc = jnp.arange(B, dtype=jnp.int32)

    def chunk_cells(k):  # flat cell index and key (B^3 C,) of the chunk's cells
        tid = jax.lax.dynamic_slice(ids, (k * C,), (C,))
        live = tid < n_blocks
        bi = jnp.unravel_index(jnp.minimum(tid, n_blocks - 1), nbs)
        ci = [b[None, :] * B + loc[:, None] for b in bi]  # (B, C) cell coordinates per axis
        ok = [c < n for c, n in zip(ci, cshape, strict=True)]
        inside = (ok[0][:, None, None, :] & ok[1][None, :, None, :] & ok[2][None, None, :, :]
                  & live[None, None, None, :]).reshape(-1)
        cell = ((ci[0][:, None, None, :] * cshape[1] + ci[1][None, :, None, :]) * cshape[2]
                + ci[2][None, None, :, :]).reshape(-1)
        cc = [jnp.minimum(c, n - 1) for c, n in zip(ci, cshape, strict=True)]
        key = keys[cc[0][:, None, None, :], cc[1][None, :, None, :], cc[2][None, None, :, :]]
        return jnp.where(inside, cell, 0), jnp.where(inside, key.reshape(-1).astype(jnp.int32), 0)

    def body(state):
        k, ccur, tail, out = state
        cell, key = chunk_cells(k)
        has = key > 0
        nc = has.astype(jnp.int32)
        at = ccur + jnp.cumsum(nc, dtype=jnp.int32) - nc
        n = jnp.sum(nc, dtype=jnp.int32)
        # empty cells get distinct indices past the end (dropped), and so do the cells past
        # the capacity
        cs = jnp.where(has, at, K + jnp.arange(key.size, dtype=jnp.int32))
        out = out.at[cs].set(jnp.stack([cell, key], axis=1), mode="drop", unique_indices=True)

        def past():  # triangles of the cells that found no slot (then the list overflows)
            _, _, win, k4 = classify(k)
            nt = _chunk_ntri(win, k4, lv, info, tie_joins, B).reshape(-1)
            return jnp.sum(jnp.where(has & (at >= K), nt, 0), dtype=jnp.int32)

        tail = tail + jax.lax.cond(ccur + n > K, past, lambda: jnp.int32(0))
        return k + 1, ccur + n, tail, out

    state = (jnp.int32(0), jnp.int32(0), jnp.int32(0), jnp.zeros((K, 2), jnp.int32))
    _, ncell, tail, out = jax.lax.while_loop(lambda s: s[0] < n_steps, body, state)
    return out, ncell, tail


# stencil of a cell, positions in the 4^3 window of samples at offsets -1 .. 2 from its corner
# 0: each corner's sample and, along each axis d, the sample one further out (offset -1 when
# the corner is at offset 0 along d, +2 when at 1)
def _window_pos(o):
    return tuple(int(x) + 1 for x in o)


_OUTER = [[_window_pos([(c >> e) & 1 if e != d else (2 if (c >> d) & 1 else -1)
                        for e in range(3)]) for c in range(8)] for d in range(3)]
_WIN = [_window_pos(_t.CORNER_OFFSETS[c]) for c in range(8)] + [o for r in _OUTER for o in r]
_WIN_ROW = {p: i for i, p in enumerate(_WIN)}  # the 32 stencil samples, gathered as rows
_WIN_OFF = np.asarray(_WIN, np.int64) - 1  # (32, 3) their offsets from the cell's corner 0


def _sparse_geometry(vol, level, spacing, ck, ncell, tail, *, kc: int, ascent: bool,
                     method: str, tables) -> SparseTriangles:
    """Triangles of the first ``kc`` cell slots of ``ck`` (``kc >= min(ncell, K)``), in K
    triangle slots (differentiable w.r.t. ``vol``, ``level`` and ``spacing``): one gather of
    each cell's 32-sample stencil (its transpose: one scatter-add into the volume), the
    interior test and the triangle count per cell, the cells' 12 edge points and centre,
    then one gather per triangle corner."""
    tris, center, info = tables
    M, N, P = vol.shape
    dt = vol.dtype
    K = ck.shape[0]
    cell, key = ck[:kc, 0], ck[:kc, 1]
    cell_ok = jnp.arange(kc) < jnp.minimum(ncell, K)
    cf = jnp.where(cell_ok, cell, 0)
    nc12 = (N - 1) * (P - 1)
    i0 = cf // nc12
    rr = cf - i0 * nc12
    i1 = rr // (P - 1)
    i2 = rr - i1 * (P - 1)
    cidx = [i0, i1, i2]
    # one gather of the 32 stencil samples of every cell from the volume, slots last (the
    # arithmetic vectorizes); samples outside the volume read as NaN (the one-sided
    # differences there): their index is the cell's corner 0, masked (a padded copy of the
    # volume would be fused into the gather by XLA and recomputed per sample, 3x slower)
    base = (i0 * N + i1) * P + i2
    off = jnp.asarray(_WIN_OFF[:, 0] * (N * P) + _WIN_OFF[:, 1] * P + _WIN_OFF[:, 2], jnp.int32)
    inside = None
    for d, (i, n) in enumerate(zip(cidx, (M, N, P), strict=True)):
        for o, edge in ((-1, 0), (2, n - 2)):
            rows = _WIN_OFF[:, d] == o
            out_d = jnp.asarray(rows)[:, None] & (i == edge)[None, :]
            inside = ~out_d if inside is None else inside & ~out_d
    raw = vol.reshape(-1)[jnp.where(inside, off[:, None] + base[None, :], base[None, :])]
    fin = inside & jnp.isfinite(raw)  # (32, kc)
    wz = jnp.where(fin, raw, jnp.zeros((), dt))  # double where: NaN never reaches arithmetic

    def at(p):
        return wz[_WIN_ROW[p]]

    corner = [_window_pos(_t.CORNER_OFFSETS[c]) for c in range(8)]
    f = [at(corner[c]) for c in range(8)]  # (kc,) each
    # the table row and the triangle count: the classification's arithmetic on the same
    # samples (a crossed cell's corners are finite), so the same interior-test decisions
    lv = jax.lax.stop_gradient(level)
    g0 = [jax.lax.stop_gradient(x) - lv for x in f] if method == "lewiner" else None
    row, nt = _row_and_ntri(g0, key, info, method == "lewiner")
    nt = jnp.where(cell_ok, nt, 0)
    tfirst = jnp.cumsum(nt, dtype=jnp.int32) - nt
    total = jnp.sum(nt, dtype=jnp.int32) + tail
    count = jnp.minimum(total, K).astype(jnp.int32)
    slot = jnp.arange(K, dtype=jnp.int32)
    valid = slot < count
    # each triangle slot belongs to the last cell that starts at or before it
    first = jnp.full((K,), -1, jnp.int32).at[
        jnp.where(cell_ok, tfirst, K + jnp.arange(kc, dtype=jnp.int32))].set(
        jnp.arange(kc, dtype=jnp.int32), mode="drop", unique_indices=True)
    tri_cell = jnp.maximum(jax.lax.cummax(first), 0)
    tri_j = slot - tfirst[tri_cell]

    # index-space gradient at the 8 corners (as `_point_gradient`: central where both
    # neighbours are finite, else one-sided; the neighbour inside the cell always is)
    G = []
    for c in range(8):
        comps = []
        for d in range(3):
            fp = f[c ^ (1 << d)]
            o = _OUTER[d][c]
            fo, ok_o = at(o), fin[_WIN_ROW[o]]
            if (c >> d) & 1:  # the partner below, the outer sample above
                comps.append(jnp.where(ok_o, 0.5 * (fo - fp), f[c] - fp))
            else:
                comps.append(jnp.where(ok_o, 0.5 * (fp - fo), fp - f[c]))
        G.append(comps)
    sp = [spacing[d] for d in range(3)]
    cf_ = [cidx[d].astype(dt) for d in range(3)]
    pos, nrm, crossed = [], [], []
    for e in range(12):
        a, b = (int(x) for x in _t.EDGE_CORNERS[e])
        ax = int(_EDGE_AXIS[e])
        fa, fb = f[a], f[b]
        den = fb - fa
        cr = ((fa > level) != (fb > level)) & cell_ok
        good = cr & (den != 0)
        t = jnp.where(good, (level - fa) / jnp.where(good, den, jnp.ones((), dt)), 0.5)
        lo = _EDGE_LO[e]
        pos.append([(cf_[d] + lo[d] + (t if d == ax else 0)) * sp[d] for d in range(3)])
        g = [((1 - t) * G[a][d] + t * G[b][d]) / sp[d] for d in range(3)]
        n2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
        use = n2 > 0
        # fallback direction along the edge for a vanishing gradient
        ge = jnp.where(den >= 0, 1.0, -1.0).astype(dt) / sp[ax]
        g = [jnp.where(use, g[d], ge if d == ax else 0) for d in range(3)]
        n2 = jnp.where(use, n2, ge * ge)
        inv = 1 / jnp.sqrt(n2)
        nrm.append([-g[d] * inv for d in range(3)])
        crossed.append(cr)
    if method == "lewiner":
        # Lewiner's centre: corners weighted by 1 / (eps + |g|); its normal: mean of the
        # normals of the cell's crossed edges
        w = [1.0 / (jnp.finfo(dt).eps + jnp.abs(f[c] - level)) for c in range(8)]
        ws = sum(w)
        cpos = [(cf_[d] + sum(w[c] for c in range(8) if (c >> d) & 1) / ws) * sp[d]
                for d in range(3)]
        member = [x.astype(dt) for x in crossed]
    else:
        bits = center[row]
        member = [((bits >> e) & 1).astype(dt) for e in range(12)]
    msum = sum(member)
    wm = [m / jnp.where(msum > 0, msum, 1) for m in member]
    if method != "lewiner":
        cpos = [sum(wm[e] * pos[e][d] for e in range(12)) for d in range(3)]
    cn = [sum(wm[e] * nrm[e][d] for e in range(12)) for d in range(3)]
    cn2 = cn[0] * cn[0] + cn[1] * cn[1] + cn[2] * cn[2]
    cn_ok = cn2 > 0
    cinv = jnp.where(cn_ok, 1 / jnp.sqrt(jnp.where(cn_ok, cn2, 1)), 0)
    cn = [x * cinv for x in cn]
    # (13 * 3, kc) rows: vertex e's coordinate d in row 3 e + d
    P_ = jnp.stack([x for p in pos + [cpos] for x in p]).reshape(-1)
    N_ = jnp.stack([x for n in nrm + [cn] for x in n]).reshape(-1)

    tc = jnp.where(valid, tri_cell, 0)
    edges = tris[row[tc], jnp.where(valid, tri_j, 0)]  # (K, 3), 12 = centre vertex
    edges = jnp.where(valid[:, None], edges, 0)
    if ascent:
        edges = edges[:, ::-1]
    src = (edges[:, :, None] * 3 + jnp.arange(3, dtype=jnp.int32)) * kc + tc[:, None, None]
    vpos = jnp.where(valid[:, None, None], P_[src], 0)  # (K, 3, 3)
    vnrm = jnp.where(valid[:, None, None], N_[src], 0)
    return SparseTriangles(vpos, vnrm, valid, count, total > K, total,
                           jnp.where(valid, cell[tc], -1))


_LADDER_MIN = 1 << 13  # capacities from which the geometry runs on fewer cell slots than K
_LADDER = (5 / 8,)  # ... namely the first of these fractions of K
# that holds the crossed cells (a cell has 1 to 12 triangles, about 2 on smooth surfaces)


def _cell_ladder(K: int, ladder_min: int = _LADDER_MIN) -> tuple[int, ...]:
    """Cell-slot counts of the geometry variants for capacity K, ascending, the last K."""
    if K < ladder_min:
        return (K,)
    return tuple(sorted({-(-K * int(f * 8) // 8) for f in _LADDER} | {K}))


@functools.partial(jax.jit,
                   static_argnames=("cap", "ascent", "method", "B", "C", "ladder_min"))
def _sparse_impl(vol, level, spacing, mask, *, cap: int, ascent: bool, method: str,
                 B: int = _SB, C: int = _SC, ladder_min: int = _LADDER_MIN) -> SparseTriangles:
    tables = _static_table(method)
    ck, ncell, tail = _sparse_cells(
        jax.lax.stop_gradient(vol), jax.lax.stop_gradient(level), mask, cap=cap,
        tie_joins=method == "lewiner", info=tables[2], B=B, C=C)
    sizes = _cell_ladder(cap, ladder_min)
    branches = [functools.partial(_sparse_geometry, kc=kc, ascent=ascent, method=method,
                                  tables=tables) for kc in sizes]
    if len(branches) == 1:
        return branches[0](vol, level, spacing, ck, ncell, tail)
    # the smallest variant that holds the listed cells
    i = jnp.sum(jnp.asarray(sizes, jnp.int32) < jnp.minimum(ncell, cap), dtype=jnp.int32)
    return jax.lax.switch(i, branches, vol, level, spacing, ck, ncell, tail)


@functools.partial(jax.jit, static_argnames=("method",))
def _sparse_count(vol, level, mask, *, method: str):
    """An upper bound of the number of triangles, exact but for the cells with an interior
    test (lewiner), counted with the larger of their two triangulations: the cells' keys over
    the whole volume and one table lookup each (no interior tests, no listing)."""
    info = _static_table(method)[2]
    inf = info[_cell_keys(vol, level, mask, method == "lewiner").astype(jnp.int32)]
    nt = jnp.maximum(inf & 15, (inf >> 4) & 15) if method == "lewiner" else inf & 15
    return jnp.sum(nt, dtype=jnp.int32)


def _positive_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def _marching_cubes_sparse(vol, level, spacing, mask, capacity, ascent: bool, method: str):
    if vol.size >= 2**31 - 2**24:
        raise ValueError(f"the sparse form indexes samples with int32: volume {vol.shape} is "
                         "too large")
    if capacity == "auto":
        if _is_traced(vol, level, mask):
            raise ValueError(
                "capacity='auto' counts the triangles on the host and cannot run on traced "
                "values (inside jax.jit, grad or vmap); pass an int capacity there")
        capacity = _auto_capacity(int(_sparse_count(vol, level, mask, method=method)))
    out = _sparse_impl(vol, level, spacing, mask, cap=int(capacity), ascent=ascent,
                       method=method)
    if not _is_traced(out.overflow) and bool(out.overflow):
        warnings.warn(
            f"marching_cubes_static: {int(out.total)} triangles but capacity={capacity}; only "
            f"the first {capacity} are kept (overflow=True). Pass a larger capacity or "
            "capacity='auto'.", CapacityWarning, stacklevel=3)
    return out


def _auto_capacity(total: int) -> int:
    """``total`` rounded up to a quarter octave (at least 64): few distinct capacities, so few
    compilations, and at most 19 % unused slots."""
    n = max(int(total), 64)
    q = 1 << (n.bit_length() - 3)
    return -(-n // q) * q
