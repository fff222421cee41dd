"""Marching cubes with static output shapes, sparse form (``capacity=K``): only the blocks of
cells the surface passes through.

4^3 blocks are screened by their min and max in one pass, the crossed cells of the crossed
blocks listed in a loop over 256 blocks at a time, and the interior tests and the geometry
evaluated only for the listed cells, from one gather of each cell's 32-sample stencil, whose
transpose is one scatter-add into the volume. Conventions: `diffshade.iso.cubes`.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import cube_table as _t
from .cube_rules import (
    EDGE_AXIS,
    EDGE_LO,
    EPS,
    PARALLEL,
    cell_keys,
    corner,
    extremal_slice_tunnel,
    is_traced,
)
from .cubes_dense import Triangles
from .squares import CapacityWarning

__all__ = ["SparseTriangles", "sparse_triangles"]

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
    sign (see `interior_tunnel`)."""
    tb = _t.method_table(method)
    nt = tb.ntri.astype(np.int32)
    test = tb.test.astype(np.int32)
    info = (nt[0::2] | (nt[1::2] << 4) | (test[:, 0] << 8) | ((test[:, 1] + 1) << 10)
            | (test[:, 2] << 14))
    return (jnp.asarray(tb.tris, jnp.int32), jnp.asarray(tb.center, jnp.int32),
            jnp.asarray(info, jnp.int32))


def _interior_tunnel_lanes(g, kind, edge, sign):
    """`interior_tunnel` for JAX on a list of 8 same-shape arrays ``g[c]`` (corner values,
    level subtracted), elementwise (the edge of a kind-2 test picked by selects, not
    gathers): the same arithmetic, so the same decisions."""
    p1 = extremal_slice_tunnel(jnp, g, sign)

    def pick(corner_of_edge):  # g at the corner corner_of_edge[edge] (edge -1: edge 0's)
        out = g[int(corner_of_edge[0])]
        for ee in range(1, 12):
            out = jnp.where(edge == ee, g[int(corner_of_edge[ee])], out)
        return out

    glo = pick(_t.EDGE_CORNERS[:, 0])
    ghi = pick(_t.EDGE_CORNERS[:, 1])
    d = glo - ghi + EPS
    n_ok = jnp.zeros(glo.shape, np.int32)
    for j in range(3):
        plo = pick(_t.EDGE_CORNERS[PARALLEL[:, j], 0])
        phi = pick(_t.EDGE_CORNERS[PARALLEL[:, j], 1])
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
    k = cell_keys(win, lv, mwin, tie_joins, tie_joins).astype(jnp.int32)  # (B, B, B, C)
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
    g = [corner(win, c, cshape) - lv for c in range(8)] if tie_joins else None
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
    keys = cell_keys(vs, lv, mask, tie_joins, tie_joins)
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

    # index-space gradient at the 8 corners (as `point_gradient`: central where both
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
        ax = int(EDGE_AXIS[e])
        fa, fb = f[a], f[b]
        den = fb - fa
        cr = ((fa > level) != (fb > level)) & cell_ok
        good = cr & (den != 0)
        t = jnp.where(good, (level - fa) / jnp.where(good, den, jnp.ones((), dt)), 0.5)
        lo = EDGE_LO[e]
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
    lw = method == "lewiner"
    inf = info[cell_keys(vol, level, mask, lw, lw).astype(jnp.int32)]
    nt = jnp.maximum(inf & 15, (inf >> 4) & 15) if method == "lewiner" else inf & 15
    return jnp.sum(nt, dtype=jnp.int32)


def sparse_triangles(vol, level, spacing, mask, capacity, ascent: bool, method: str):
    if vol.size >= 2**31 - 2**24:
        raise ValueError(f"the sparse form indexes samples with int32: volume {vol.shape} is "
                         "too large")
    if capacity == "auto":
        if is_traced(vol, level, mask):
            raise ValueError(
                "capacity='auto' counts the triangles on the host and cannot run on traced "
                "values (inside jax.jit, grad or vmap); pass an int capacity there")
        capacity = _auto_capacity(int(_sparse_count(vol, level, mask, method=method)))
    out = _sparse_impl(vol, level, spacing, mask, cap=int(capacity), ascent=ascent,
                       method=method)
    if not is_traced(out.overflow) and bool(out.overflow):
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

