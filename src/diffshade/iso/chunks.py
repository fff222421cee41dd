"""Contours of very large fields in chunks: bounded memory, the unchunked results.

Two drivers, both host-level (NumPy loops over parts of the field; the field may be a
``numpy.memmap`` that is never read whole):

* :func:`find_contours_chunked` (what ``find_contours(..., chunk=n)`` and
  ``find_contours_multi(..., chunk=n)`` call): blocks of ``n x n`` cells, i.e. ``(n+1) x (n+1)``
  samples, that share one row / column of samples with their neighbours.  The blocks of a band
  (a row of blocks) are classified one at a time (float64 copies of the block only) and their
  segments put into scan order (a stable sort by cell, so slot order within a cell stays);
  then the connected pieces of contour that cannot reach the next band (no point on the
  band's last sample row) are joined into polylines with the unchunked stitching, and the
  others wait for the next band.  A piece of contour is joined exactly as in the whole image
  because joining only ever looks at the segments linked to it through shared points, in scan
  order, and every segment keeps its number in the scan order of the whole image; the
  polylines are finally ordered by that number of their first segment.  The output is
  therefore IDENTICAL to the unchunked call (the same arrays bit for bit, the same order).

  Memory: one block (about 10 bytes per sample: the float64 copy, the comparison, the tile
  extrema) plus O(segments) for the segments of one band, the pieces waiting at the band's
  bottom row and the polylines returned (the output itself).  Not O(image).

* :func:`marching_squares_chunked` (what ``marching_squares(..., capacity=, chunk=n)``
  calls): bands of ``n`` cell rows (``n`` a multiple of the 16-cell screening tile), one band on
  the device at a time; each band's cells and edges come from the sparse form's own jit
  screening and classification, the end points from one gather of their corner values on
  the host, so the slots are those of the unchunked ``marching_squares(field, level,
  capacity=K)``: same order, same bits.  It is not traceable (it loops on the host); for
  gradients, :func:`resegment` recomputes the end points of a fixed list of cells from a
  (traced) field and level, jit- and grad-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import contours as _ct
from . import squares as _sq

__all__ = ["find_contours_chunked", "marching_squares_chunked", "resegment"]

AUTO_CHUNK = 2048
"""Block side (cells) that ``find_contours(chunk="auto")`` uses above :data:`AUTO_SAMPLES`."""
AUTO_SAMPLES = 2**26
"""Images with more samples than this (8192^2) are contoured in chunks by default."""
AUTO_MAPPED_SAMPLES = 2**24
"""Memory-mapped images (``np.memmap``, e.g. ``np.load(..., mmap_mode="r")``) with at least
this many samples (4096^2) are contoured in chunks by default: they are read one block at a
time instead of being copied whole (an 8192^2 float32 map: 553 MiB peak instead of 1.1 GiB)."""


def is_mapped(*arrays) -> bool:
    """True when one of ``arrays`` is a memory map (or a view of one)."""
    for a in arrays:
        while a is not None:
            if isinstance(a, np.memmap):
                return True
            a = getattr(a, "base", None)
    return False


def _check_chunk(chunk, name="chunk", multiple=1):
    if isinstance(chunk, bool) or not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"`{name}` must be a positive int (cells per block side), got {chunk!r}")
    if chunk % multiple:
        raise ValueError(f"`{name}` must be a multiple of {multiple}, got {chunk}")
    return int(chunk)


def resolve_chunk(chunk, shape, mapped: bool = False):
    """The block side for ``find_contours(chunk=)``: ``None`` = no chunks, ``"auto"`` =
    :data:`AUTO_CHUNK` for images above :data:`AUTO_SAMPLES` samples, or from
    :data:`AUTO_MAPPED_SAMPLES` on when ``mapped`` (a memory map), else none."""
    if chunk is None:
        return None
    if isinstance(chunk, str):
        if chunk != "auto":
            raise ValueError(f"`chunk` must be None, 'auto' or a positive int, got {chunk!r}")
        n = shape[0] * shape[1]
        big = n >= AUTO_MAPPED_SAMPLES if mapped else n > AUTO_SAMPLES
        return AUTO_CHUNK if big else None
    return _check_chunk(chunk)


def _node_rows(nodes, H, W):
    """Sample row of the nodes that lie on a sample row (horizontal edges and samples), -1 for
    vertical edges and NaN points; ``nodes`` are of one level (offsets removed)."""
    Wc = W - 1
    NH, NV = H * Wc, (H - 1) * W
    out = np.full(nodes.shape, -1, np.int64)
    h = (nodes >= 0) & (nodes < NH)
    out[h] = nodes[h] // Wc
    s = nodes >= NH + NV
    out[s] = (nodes[s] - NH - NV) // W
    return out


def find_contours_chunked(image, levels, positive_orientation="low", *, mask=None,
                          saddle="low", interpolation="linear", ties="below", chunk=AUTO_CHUNK):
    """``find_contours_multi`` in blocks of ``chunk x chunk`` cells; identical output.

    Arguments as :func:`diffshade.find_contours_multi` (already checked: ``saddle`` resolved,
    ``levels`` a 1-D float64 array); ``image`` and ``mask`` ``(H, W)`` NumPy arrays or memory
    maps, read one block at a time.  Returns one list of ``(n, 2)`` float64 polylines per
    level, equal (``np.array_equal``, same order) to the unchunked call.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    chunk = _check_chunk(chunk)
    H, W = image.shape
    Hc, Wc = H - 1, W - 1
    tie_above = ties == "above"
    T = _ct._TILE
    lv = np.asarray(levels, dtype=np.float64)
    L = lv.size
    n_nodes = H * Wc + Hc * W + H * W  # node ids per level, as the unchunked call
    done = [[] for _ in range(L)]  # (index of the first segment, polyline) per level
    # waiting segments: points, node ids (level offsets added), level, index in scan order
    pend = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64),
            np.zeros(0, np.int64), np.zeros(0, np.int64))
    pend_lab = fr_lab = fr_nodes = np.zeros(0, np.int64)  # their pieces: a label per segment,
    # and the points of each piece on the last sample row of the band before
    count = np.zeros(L, np.int64)  # segments so far per level (the scan-order index)
    neg = 0  # NaN points: negative ids, unique over all blocks and levels
    for r0 in range(0, Hc, chunk):
        r1 = min(r0 + chunk, Hc)  # cell rows [r0, r1), sample rows [r0, r1]
        parts = [[] for _ in range(L)]
        for c0 in range(0, Wc, chunk):
            c1 = min(c0 + chunk, Wc)
            fb = np.ascontiguousarray(image[r0:r1 + 1, c0:c1 + 1], dtype=np.float64)
            mb = None
            if mask is not None:
                mb = np.ascontiguousarray(mask[r0:r1 + 1, c0:c1 + 1], dtype=bool).reshape(-1)
            ranges = _ct._tile_ranges(fb, T) if L > 1 else None
            flat = fb.reshape(-1)
            for i in range(L):
                level = float(lv[i])
                ids = _ct._active_cells(fb, level, tie_above, T, ranges)
                if ids.size == 0:
                    continue
                pf, pt, nf, nt, cell = _ct._cell_segments(
                    fb, flat, mb, ids, level, interpolation, saddle, tie_above,
                    origin=(r0, c0), shape=(H, W), with_cells=True)
                if nf.size:
                    parts[i].append((pf, pt, nf, nt, cell))
            del fb, mb, flat, ranges
        new = []
        for i in range(L):
            if not parts[i]:
                continue
            pf, pt, nf, nt, cell = (np.concatenate([p[k] for p in parts[i]]) for k in range(5))
            if len(parts[i]) > 1:  # blocks side by side: back to scan order of the band
                o = np.argsort(cell, kind="stable")
                pf, pt, nf, nt = pf[o], pt[o], nf[o], nt[o]
            n = nf.size
            nan_f, nan_t = nf < 0, nt < 0
            nf = nf + i * n_nodes
            nt = nt + i * n_nodes
            if nan_f.any() or nan_t.any():
                nf[nan_f] = neg - 1 - 2 * np.flatnonzero(nan_f)
                nt[nan_t] = neg - 2 - 2 * np.flatnonzero(nan_t)
                neg -= 2 * n
            new.append((pf, pt, nf, nt, np.full(n, i, np.int64), count[i] + np.arange(n)))
            count[i] += n
        if not new and pend[2].size == 0:
            continue
        new = tuple(np.concatenate([p[k] for p in new]) if new else pend[k][:0]
                    for k in range(6))
        # components of the new segments and of the waiting pieces (each joined to the new
        # segments only through its points on the previous band's last row, r0)
        n, P = new[2].size, fr_lab.max() + 1 if fr_lab.size else 0
        nodes, inv = np.unique(np.concatenate([new[2], new[3], fr_nodes]), return_inverse=True)
        m = nodes.size
        a = np.concatenate([np.arange(n), np.arange(n), n + m + fr_lab])
        b = n + inv
        g = csr_matrix((np.ones(a.size, np.int8), (a, b)), shape=(n + m + P,) * 2)
        _, lab = connected_components(g, directed=False)
        lab_seg = np.concatenate([lab[n + m + pend_lab], lab[:n]])
        pf, pt, nf, nt, lev, idx = (np.concatenate([pend[k], new[k]]) for k in range(6))
        if r1 < Hc:  # pieces with a point on sample row r1 may go on in the next band
            local = np.where(nodes >= 0, nodes % n_nodes, nodes)
            on_row = _node_rows(local, H, W) == r1
            wait = np.zeros(lab.max() + 1, bool)
            wait[lab[n:n + m][on_row]] = True
            w = wait[lab_seg]
            pend = tuple(x[w] for x in (pf, pt, nf, nt, lev, idx))
            relabel = np.cumsum(wait) - 1
            pend_lab = relabel[lab_seg[w]]
            fr_nodes = nodes[on_row]
            fr_lab = relabel[lab[n:n + m][on_row]]
            keep = np.flatnonzero(~w)
            pf, pt, nf, nt, lev, idx = (x[keep] for x in (pf, pt, nf, nt, lev, idx))
        else:
            pend = tuple(x[:0] for x in (pf, pt, nf, nt, lev, idx))
        if nf.size:
            lines, first = _ct._stitch(pf, pt, nf, nt)
            for ln, k in zip(lines, first, strict=True):
                done[lev[k]].append((idx[k], ln))
    out = []
    for i in range(L):
        items = sorted(done[i], key=lambda t: t[0])
        if positive_orientation == "high":
            out.append([ln[::-1] for _, ln in items])
        else:
            out.append([ln for _, ln in items])
    return out


# --------------------------------------------------------------------------------------------
# Sparse marching squares in bands
# --------------------------------------------------------------------------------------------


def _band_topology(band, level, mask, *, capacity, saddle):
    """Cells and edge codes (``capacity`` slots) and the segment count of one band (traced)."""
    T = _sq._TILE
    lo, hi = _sq._tile_bounds(band, T)
    return _sq._sparse_topology(band, lo, hi, level, mask, capacity=capacity, saddle=saddle,
                                tie_above=True, T=T, C=min(_sq._CHUNK, lo.size))


_band_topology_jit = jax.jit(_band_topology, static_argnames=("capacity", "saddle"))
_geometry_jit = jax.jit(_sq._geometry_from_values,
                        static_argnames=("interpolation", "tie_above"))

# (dr, dc) of corners ul ur ll lr, and the first / second corner of edges T B L R
_CORNER_RC = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])


def _field_dtype(dtype):
    """The float dtype that ``marching_squares`` computes a field of ``dtype`` in."""
    dt = np.dtype(dtype)
    if dt.kind not in "fiub":
        raise TypeError(f"`field` must be a real array, got dtype {dt}")
    if dt.kind != "f":
        dt = jnp.result_type(float)
    return jax.dtypes.canonicalize_dtype(dt)


def _gather(field, rows, cols, dt):
    """``field[rows, cols]`` as a float ``dt`` JAX array (NumPy fields and memory maps are
    read on the host, only at those samples)."""
    if isinstance(field, jax.Array):
        return field[jnp.asarray(rows), jnp.asarray(cols)].astype(dt)
    return jnp.asarray(np.asarray(field[rows, cols]).astype(dt))


def marching_squares_chunked(field, level, *, chunk, capacity="auto", interpolation="linear",
                             saddle="asymptotic", mask=None):
    """Sparse :func:`diffshade.marching_squares` over bands of ``chunk`` cell rows.

    Same result as ``marching_squares(field, level, capacity=K, ...)`` (same slots in the same
    order, same vertices bit for bit, same ``total`` and ``overflow``) while only one band of
    ``(chunk + 1) x W`` samples is on the device at a time.  Host-level: not traceable by
    ``jax.jit``/``grad``/``vmap`` (the field must be concrete); for gradients pass the result
    to :func:`resegment`.

    Args:
        field: ``(H, W)`` real NumPy array, memory map or concrete JAX array; computed in the
            float dtype ``marching_squares`` uses for it.
        level: scalar or 1-D array of ``L`` levels (outputs gain a leading ``L`` axis).
        chunk: cell rows per band, a positive multiple of 16 (the screening tile, so that
            the bands hold whole tile rows and the slot order is the unchunked one).
        capacity: ``"auto"`` (the next power of two at or above the largest count, at least
            16) or a positive int ``K``.  Each band is first classified with the capacity of
            the band before it (at least 2**12 slots), and again with enough slots when it
            overflows.
        interpolation, saddle, mask: as in :func:`diffshade.marching_squares` (``mask`` a
            ``(H, W)`` bool array or memory map, read one band at a time).

    Returns:
        :class:`~diffshade.SparseSegments` with ``K`` slots (``overflow`` and a
        :class:`~diffshade.iso.squares.CapacityWarning` when an int ``K`` is too small).

    Memory: one band on the device (``(chunk + 1) * W`` samples plus its tile extrema), the
    cell list (``8`` bytes per segment on the host) and the ``K`` output slots.
    """
    _sq._check_choice("interpolation", interpolation, _sq._INTERPOLATIONS)
    _sq._check_choice("saddle", saddle, _sq._SADDLES)
    chunk = _check_chunk(chunk, multiple=_sq._TILE)
    if capacity != "auto" and (isinstance(capacity, bool) or not isinstance(
            capacity, int | np.integer) or capacity < 1):
        raise ValueError(f"`capacity` must be a positive int or 'auto', got {capacity!r}")
    if _sq._is_traced(field, level, mask):
        raise ValueError(
            "marching_squares with chunk= loops over the bands on the host and cannot run on "
            "traced values (inside jax.jit, grad or vmap): call it outside and differentiate "
            "diffshade.resegment(field, level, segments) instead"
        )
    if not isinstance(field, jax.Array):
        field = np.asarray(field)
    _sq._check_field_shape(field.shape)
    dt = _field_dtype(field.dtype)
    H, W = field.shape
    if mask is not None:
        if not isinstance(mask, jax.Array):
            mask = np.asarray(mask)
        if mask.shape != field.shape:
            raise ValueError(
                f"`mask` must have the shape of `field` {field.shape}, got {mask.shape}"
            )
    lv = jnp.asarray(level)
    if lv.ndim > 1:
        raise ValueError(f"`level` must be a scalar or a 1-D array, got shape {lv.shape}")
    lv = lv.astype(dt)
    levels = lv.reshape(-1)
    if H < 2 or W < 2:
        return _sq.marching_squares(jnp.asarray(field, dt), lv, interpolation=interpolation,
                                    saddle=saddle, capacity=16 if capacity == "auto" else
                                    int(capacity))
    if (chunk + 1) * W >= 2**31 - 2**24:
        raise ValueError(f"a band of {chunk} rows of a field {field.shape} is too large for the "
                         f"int32 indices of the sparse form: pass a smaller `chunk`")
    Hc, Wc = H - 1, W - 1
    cells = [[] for _ in range(levels.shape[0])]
    codes = [[] for _ in range(levels.shape[0])]
    cap = 1 << 12
    for r0 in range(0, Hc, chunk):
        r1 = min(r0 + chunk, Hc)
        band = field[r0:r1 + 1]
        band = band.astype(dt) if isinstance(band, jax.Array) else jnp.asarray(
            np.asarray(band).astype(dt, copy=False))
        mb = None if mask is None else jnp.asarray(mask[r0:r1 + 1]).astype(bool)
        for i in range(levels.shape[0]):
            cell, code, total = _band_topology_jit(band, levels[i], mb, capacity=cap,
                                                   saddle=saddle)
            n = int(total)
            if n > cap:
                cap = _sq._auto_capacity(n)
                cell, code, total = _band_topology_jit(band, levels[i], mb, capacity=cap,
                                                       saddle=saddle)
            # slice on the host: a device slice would compile once per distinct n
            cells[i].append(np.asarray(cell)[:n].astype(np.int64) + r0 * Wc)
            codes[i].append(np.asarray(code)[:n])
        del band, mb
    cells = [np.concatenate(c) for c in cells]
    codes = [np.concatenate(c) for c in codes]
    totals = [c.size for c in cells]
    K = _sq._auto_capacity(max(totals)) if capacity == "auto" else int(capacity)
    outs = []
    for i in range(levels.shape[0]):
        n = min(totals[i], K)
        cell = np.zeros(K, np.int64)
        cell[:n] = cells[i][:n]
        code = np.zeros(K, np.int32)
        code[:n] = codes[i][:n]
        r, c = cell // Wc, cell % Wc
        edges = (code >> 2, code & 3)
        rows, cols = [], []
        for corners in (_ct._FIRST, _ct._SECOND):
            for e in edges:
                rows.append(r + _CORNER_RC[corners[e], 0])
                cols.append(c + _CORNER_RC[corners[e], 1])
        valid = np.arange(K) < n
        vals = _gather(field, np.concatenate(rows)[np.tile(valid, 4)],
                       np.concatenate(cols)[np.tile(valid, 4)], dt)
        full = jnp.zeros((4, K), dt).at[:, :n].set(vals.reshape(4, n))
        outs.append(_geometry_jit(full, jnp.asarray(r, jnp.int32), jnp.asarray(c, jnp.int32),
                                  jnp.asarray(code), jnp.asarray(valid),
                                  jnp.asarray(totals[i], jnp.int32), levels[i],
                                  interpolation=interpolation, tie_above=True))
    if max(totals) > K:
        import warnings

        warnings.warn(
            f"marching_squares: {max(totals)} segments but capacity={K}; only the first {K} "
            "are kept (overflow=True). Pass a larger capacity or capacity='auto'.",
            _sq.CapacityWarning, stacklevel=3)
    if lv.ndim == 0:
        return outs[0]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *outs)


def _resegment(field, level, cell_row, cell_col, valid, total, *, interpolation, saddle):
    """Traced core of :func:`resegment` for one level: ``(K,)`` cell lists."""
    dt = field.dtype
    K = valid.shape[0]
    r = jnp.where(valid, cell_row, 0).astype(jnp.int32)
    c = jnp.where(valid, cell_col, 0).astype(jnp.int32)
    fs = jax.lax.stop_gradient(field)
    ls = jax.lax.stop_gradient(level)
    a, b, cc, d = (fs[r + dr, c + dc] for dr, dc in _CORNER_RC)
    case = _sq._case_index(*(_sq._above(x, ls, True) for x in (a, b, cc, d)))
    jh = _sq._joined_high(a, b, cc, d, ls, saddle, True)
    # the second segment of a saddle follows its first in the slot after it
    second = valid & jnp.concatenate([jnp.zeros(1, bool), (cell_row[1:] == cell_row[:-1])
                                      & (cell_col[1:] == cell_col[:-1]) & valid[:-1]])
    e_from = jnp.where(second, _sq._edge_of(case, jh, 1, 0), _sq._edge_of(case, jh, 0, 0))
    e_to = jnp.where(second, _sq._edge_of(case, jh, 1, 1), _sq._edge_of(case, jh, 0, 1))
    ok = valid & (e_from >= 0)
    e_from = jnp.where(ok, e_from, 0)
    e_to = jnp.where(ok, e_to, 0)
    first = jnp.asarray(_ct._FIRST)
    second_c = jnp.asarray(_ct._SECOND)
    rc = jnp.asarray(_CORNER_RC)
    vals = jnp.stack([field[r + rc[k[e], 0], c + rc[k[e], 1]]
                      for k in (first, second_c) for e in (e_from, e_to)])
    del K
    return _sq._geometry_from_values(vals.astype(dt), r, c, e_from * 4 + e_to, ok, total,
                                     level, interpolation=interpolation, tie_above=True)


def resegment(field, level, segments, *, interpolation="linear", saddle="asymptotic"):
    """The end points of ``segments``' cells and edges recomputed from ``field`` and ``level``.

    The differentiable half of a sparse :func:`diffshade.marching_squares` with the topology
    held fixed: which cells and which of their edges carry a segment is read from
    ``segments`` (their ``cell_row``/``cell_col`` and the cases of those cells in ``field`` at
    ``level``), and the crossings are interpolated as ``marching_squares`` does.  jit-, grad-
    and vmap-able (``K`` is ``segments``' static capacity); gradients w.r.t. ``field`` and
    ``level`` equal those of ``marching_squares(field, level, capacity=K)`` (its backward
    pass is the same scatter-add into the corners of the listed cells).

    The recipe for large fields::

        segs = ds.marching_squares(field, level, capacity="auto", chunk=1024)  # host, bands
        loss = lambda f, lv: ds.resegment(f, lv, segs).total_length()
        dl_dfield, dl_dlevel = jax.grad(loss, argnums=(0, 1))(field, level)

    Args:
        field: ``(H, W)`` float JAX array, the field ``segments`` came from (or values close
            enough to keep its cases: a slot whose cell no longer has a segment there becomes
            empty).
        level: scalar (or 1-D, matching a multi-level ``segments``), the level it came from.
        segments: :class:`~diffshade.SparseSegments` from the sparse ``marching_squares``
            (chunked or not) with the same ``saddle``.
        interpolation, saddle: as in :func:`diffshade.marching_squares`.

    Returns:
        :class:`~diffshade.SparseSegments` with the slots of ``segments``.
    """
    _sq._check_choice("interpolation", interpolation, _sq._INTERPOLATIONS)
    _sq._check_choice("saddle", saddle, _sq._SADDLES)
    if not isinstance(segments, _sq.SparseSegments):
        raise TypeError(f"`segments` must be SparseSegments, got {type(segments).__name__}")
    field = jnp.asarray(field)
    _sq._check_field_shape(field.shape)
    if not jnp.issubdtype(field.dtype, jnp.floating):
        field = field.astype(jnp.result_type(float))
    level = jnp.asarray(level).astype(field.dtype)
    if level.shape != segments.total.shape:
        raise ValueError(f"`level` must have the shape of `segments.total` "
                         f"{segments.total.shape}, got {level.shape}")

    def one(lv, cr, cc, v, t):
        return _resegment(field, lv, cr, cc, v, t, interpolation=interpolation, saddle=saddle)

    args = (level, segments.cell_row, segments.cell_col, segments.valid, segments.total)
    if level.ndim == 1:
        return jax.vmap(one)(*args)
    return one(*args)
