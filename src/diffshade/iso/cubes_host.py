"""Marching cubes on the host: `marching_cubes`, the drop-in for
``skimage.measure.marching_cubes``.

Blocks of 8^3 cells are screened by the min and max of their samples; the sample windows of
the blocks that can hold a crossing are classified by one jit-compiled XLA kernel (windows on
the last axis, so that it vectorizes over them; every cell at once, in slabs along axis 0 for
large volumes, when most blocks are active); the crossed cells are put in C order, the interior
tests evaluated in float64, the vertices deduplicated by grid edge and the normals computed
with NumPy (faster on the CPU than XLA's ``nonzero(size=)``; see
``benchmarks/bench_isosurface.py``). Conventions: `diffshade.iso.cubes`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from . import cube_table as _t
from .cube_rules import (
    EDGE_AXIS,
    EDGE_LO,
    EPS,
    cell_keys,
    check_direction,
    check_method,
    check_spacing,
    check_volume,
    corner,
    float32_below,
    interior_tunnel,
    lewiner_centre,
)

__all__ = ["NoSurfaceError", "marching_cubes"]

def _corner_range(g, cshape):
    """``max(0, g_c) - min(0, g_c)`` over the 8 corners c of every cell (cells of shape
    `cshape`, any trailing axes): scikit-image's per-cell value range."""
    gmax = gmin = jnp.zeros_like(corner(g, 0, cshape))
    for c in range(8):
        gc = corner(g, c, cshape)
        gmax = jnp.maximum(gmax, gc)
        gmin = jnp.minimum(gmin, gc)
    return gmax - gmin


def _host_arrays(vol, level, mask, tie_joins=False, zero_rule=False):
    """Everything the host path needs from XLA, in one kernel.

    keys: (M-1, N-1, P-1) uint16 keys (0 = no triangles); active: keys != 0;
    code: (M, N, P) uint8, bit ``a`` set when the grid edge from the point along axis ``a`` is
    crossed (both ends finite, signs differ); the all-finite flag; (M-1, N-1, P-1) corner range
    ``max(0, g_c) - min(0, g_c)`` of each cell (``g = vol - level``, scikit-image's per-cell
    value, as in `_window_arrays`).
    """
    keys = cell_keys(vol, level, mask, tie_joins, zero_rule)
    spread = _corner_range(vol - level, tuple(n - 1 for n in vol.shape))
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
    return keys, keys != 0, code, code != 0, jnp.all(jnp.isfinite(vol)), spread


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
    keys = cell_keys(win, level, mwin, tie_joins, zero_rule)
    # scikit-image's corner range of each cell (see `_mesh_from_arrays`), float32
    spread = _corner_range(win - level, (_B,) * 3)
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
    return keys, code, spread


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

_POPCOUNT = np.array([bin(c).count("1") for c in range(8)], dtype=np.int64)
# _RANK[code, a]: how many crossed axes below a a point with this code has
_RANK = np.array([[bin(c & ((1 << a) - 1)).count("1") for a in range(3)] for c in range(8)],
                 dtype=np.int64)
_RANK_FLAT = _RANK.reshape(-1)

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
    lo_off = np.append(EDGE_LO @ np.array([s0, s1, 1], dtype=np.int64), 0)
    below = np.append((1 << EDGE_AXIS.astype(np.int64)) - 1, 0)
    return (lo_off[tri] * 4 + below[tri]).astype(dtype)


# ----------------------------------------------------------------------------------------------
# host path


class NoSurfaceError(RuntimeError, ValueError):
    """No surface at the given level: scikit-image's ``RuntimeError`` (also a ``ValueError``,
    the error of a bad argument)."""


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
    volume = check_volume(volume)
    sp = check_spacing(spacing)
    check_direction(gradient_direction)
    check_method(method)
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
    lev32 = float32_below(lev)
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
    """`point_gradient` for NumPy: index-space gradient at flat grid indices ``lin`` (M,).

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
            row[sel] += interior_tunnel(np, corners(sel), test[sel])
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
    wa = 1.0 / (EPS + np.abs(fa - lev))
    wb = 1.0 / (EPS + np.abs(fb - lev))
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
            cv = loc + lewiner_centre(np, gc)
        else:
            member = (tb.center[row[ccells]][:, None] >> np.arange(12)) & 1
            lo_off = EDGE_LO @ strides
            pk = vmap[cbase[ccells][:, None] + lo_off[None, :]]  # (C, 12)
            eid = (pk >> 3) + _RANK_FLAT[(pk & 7) * 3 + EDGE_AXIS[None, :]]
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
    w = 1.0 / (EPS + np.abs(g))  # (cells, 8)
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


