"""Host-side contours: polylines as scikit-image's ``find_contours`` returns them.

NumPy (float64) on the host: not traceable by ``jax.jit`` and not differentiable (use
:func:`diffshade.marching_squares` for that).  The only dense work is one comparison pass (one
level) or a tile min/max pre-pass shared by all levels (many); the rest only touches the tiles
and cells a contour passes through.  The cases, saddle rules, orientation and conventions are
those of :mod:`diffshade.iso.squares` (its module docstring explains them); the
stitching into polylines is vectorized (graph traversal with scipy's csgraph).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from .squares import (
    _FIRST,
    _INTERPOLATIONS,
    _SADDLES,
    _SECOND,
    _TABLE,
    Interpolation,
    SaddleRule,
    _check_choice,
)

__all__ = ["find_contours", "find_contours_multi"]

# --------------------------------------------------------------------------------------------
# NumPy: polylines
# --------------------------------------------------------------------------------------------

_TILE = 32


def _reduce_blocks(a: np.ndarray, T: int, op) -> np.ndarray:
    """``op`` (np.minimum / np.maximum) over blocks of T x T samples, last blocks partial.

    Two 1-D stages over contiguous memory: several times faster than one 4-D reduction.
    """
    H, W = a.shape
    Hf, Wf = (H // T) * T, (W // T) * T
    rows = []
    if Hf:
        rows.append(op.reduce(a[:Hf].reshape(H // T, T, W), axis=1))
    if Hf < H:
        rows.append(op.reduce(a[Hf:], axis=0, keepdims=True))
    r = rows[0] if len(rows) == 1 else np.concatenate(rows)
    cols = []
    if Wf:
        cols.append(op.reduce(r[:, :Wf].reshape(r.shape[0], W // T, T), axis=2))
    if Wf < W:
        cols.append(op.reduce(r[:, Wf:], axis=1, keepdims=True))
    return cols[0] if len(cols) == 1 else np.concatenate(cols, axis=1)


def _tile_ranges(a: np.ndarray, T: int):
    """Per tile of T x T cells: min / max over its (T+1) x (T+1) corners (or a superset).

    NaN propagates (a tile with a NaN sample is always examined).
    """
    H, W = a.shape
    nr, nc = -(-(H - 1) // T), -(-(W - 1) // T)
    out = []
    for op in (np.minimum, np.maximum):
        m = np.pad(_reduce_blocks(a, T, op), ((0, 1), (0, 1)), mode="edge")
        # a tile's corners spill one sample into the next blocks: 2 x 2 block neighbourhood
        m = op(op(m[:-1, :-1], m[1:, :-1]), op(m[:-1, 1:], m[1:, 1:]))
        out.append(m[:nr, :nc])
    return out


def _mixed_tiles(s8: np.ndarray, T: int) -> np.ndarray:
    """Tiles whose corner classes (uint8 0/1 array) are not all equal."""
    mn, mx = _tile_ranges(s8, T)
    return mn != mx


def _active_cells(f, level, tie_above, T, ranges=None):
    """Sorted flat ids (r * (W-1) + c) of the cells with mixed corner classes.

    Cells with a NaN corner may or may not be listed; they are dropped later.  With
    ``ranges`` (tile min/max of ``f``, shared between levels) the classification is only
    computed inside candidate tiles; without, one dense comparison pass is made.
    """
    H, W = f.shape
    Hc, Wc = H - 1, W - 1
    if ranges is None:
        s8 = (f >= level if tie_above else f > level).view(np.uint8)
        act = _mixed_tiles(s8, T)
    else:
        tmin, tmax = ranges
        s8 = None
        if tie_above:
            act = ~(tmax < level) & ~(tmin >= level)
        else:
            act = ~(tmax <= level) & ~(tmin > level)
    ti, tj = np.nonzero(act)
    if ti.size == 0:
        return np.zeros(0, np.int64)
    if ti.size * (T + 1) ** 2 > 0.6 * H * W:  # most tiles active: one dense pass is cheaper
        if s8 is None:
            s8 = (f >= level if tie_above else f > level).view(np.uint8)
        hx = s8[:, :-1] ^ s8[:, 1:]  # crossed horizontal edges
        x = hx[:-1] | hx[1:]  # a cell is mixed iff its top, bottom or left edge is crossed
        np.bitwise_or(x, s8[:-1, :-1] ^ s8[1:, :-1], out=x)
        return np.flatnonzero(x.view(bool))
    ar = np.arange(T + 1)
    R = np.minimum(ti[:, None] * T + ar, H - 1)[:, :, None]
    C = np.minimum(tj[:, None] * T + ar, W - 1)[:, None, :]
    if s8 is None:
        blk = f[R, C]  # (tiles, T+1, T+1)
        b8 = (blk >= level if tie_above else blk > level).view(np.uint8)
    else:
        b8 = s8[R, C]
    code = b8[:, :-1, :-1] | (b8[:, :-1, 1:] << 1) | (b8[:, 1:, :-1] << 2) | (b8[:, 1:, 1:] << 3)
    k, lr, lc = np.nonzero((code - np.uint8(1)) < np.uint8(14))
    r = ti[k] * T + lr
    c = tj[k] * T + lc
    inside = (r < Hc) & (c < Wc)  # clipped indices at the far border repeat samples
    ids = r[inside].astype(np.int64) * Wc + c[inside]
    ids.sort()
    return ids


def _cell_segments(f, flat, mask_flat, ids, level, interpolation, saddle, tie_above,
                   origin=(0, 0), shape=None, with_cells=False):
    """Segments of the given cells, in scan order.

    ``f`` may be a block ``image[r0 : r0 + h, c0 : c0 + w]`` of a larger ``shape`` image with
    ``origin = (r0, c0)``; ``ids`` are then the block's flat cell ids and the points and node
    ids are those of the whole image (the same bits as from the whole image).

    Returns (p_from (n, 2), p_to (n, 2), node_from (n,), node_to (n,)), float64 points in
    (row, col) and int64 node ids that are equal iff the points are equal; a NaN point (an
    edge from an infinite sample) gets a negative id of its own, in ``[-2n, -1]``.  With
    ``with_cells``, also the image's flat cell id (``r * (W - 1) + c``) of every segment.
    """
    h, w = f.shape
    H, W = f.shape if shape is None else shape
    Hc, Wc = H - 1, W - 1
    r = ids // (w - 1)
    c = ids - r * (w - 1)
    i00 = r * w + c
    r = r + origin[0]
    c = c + origin[1]
    a, b, cc, d = flat[i00], flat[i00 + 1], flat[i00 + w], flat[i00 + w + 1]
    # NaN corners drop the cell; +-inf corners are classified and interpolated like any value
    ok = ~(np.isnan(a) | np.isnan(b) | np.isnan(cc) | np.isnan(d))
    if mask_flat is not None:
        ok &= mask_flat[i00] & mask_flat[i00 + 1] & mask_flat[i00 + w] & mask_flat[i00 + w + 1]
    if not ok.all():
        r, c, i00, a, b, cc, d = (x[ok] for x in (r, c, i00, a, b, cc, d))
    if tie_above:
        ua, ub, uc, ud = a >= level, b >= level, cc >= level, d >= level
    else:
        ua, ub, uc, ud = a > level, b > level, cc > level, d > level
    case = (ua.astype(np.int8) | (ub.astype(np.int8) << 1) | (uc.astype(np.int8) << 2)
            | (ud.astype(np.int8) << 3))
    sad = (case == 6) | (case == 9)
    high = np.zeros(case.shape, bool)
    if saddle == "high":
        high[:] = True
    elif saddle == "mean":
        m = (a + b + cc + d) / 4
        high = m >= level if tie_above else m > level
    elif saddle == "asymptotic" and sad.any():
        da, db, dc, dd = a[sad] - level, b[sad] - level, cc[sad] - level, d[sad] - level
        num = da * dd - db * dc
        den = da + dd - db - dc
        if tie_above:
            high[sad] = np.where(den > 0, num >= 0, num <= 0)
        else:
            high[sad] = np.where(den > 0, num > 0, num < 0)
    e = _TABLE[case, high.astype(np.int8)]  # (n, 2, 2)
    # order: cell, then slot (scikit-image's emission order)
    has = e[:, :, 0] >= 0
    cell_of = np.nonzero(has)[0]
    ef = e[:, :, 0][has]
    et = e[:, :, 1][has]
    corners = np.stack([a, b, cc, d], axis=1)  # (cells, 4): ul ur ll lr
    rs = r[cell_of]
    cs = c[cell_of]
    NH = H * Wc  # horizontal edges, then vertical edges, then samples
    NV = Hc * W

    def endpoint(edge, side):
        p = corners[cell_of, _FIRST[edge]]
        q = corners[cell_of, _SECOND[edge]]
        if interpolation == "linear":
            # q != p on a crossed edge; an infinite corner gives t = 0 (finite first corner)
            # or NaN (infinite first corner), as scikit-image's (level - p) / (q - p)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (level - p) / (q - p)
        else:
            t = np.full(p.shape, 0.5)
        horiz = edge < 2
        pr = np.where(horiz, rs + (edge == 1), rs + t)
        pc = np.where(horiz, cs + t, cs + (edge == 3))
        node = np.where(horiz, (rs + (edge == 1)) * Wc + cs, NH + rs * W + cs + (edge == 3))
        # points that land exactly on a sample are shared by up to four edges
        on_vertex = (pr == np.floor(pr)) & (pc == np.floor(pc))
        if on_vertex.any():
            vr = np.where(on_vertex, pr, 0).astype(np.int64)
            vc = np.where(on_vertex, pc, 0).astype(np.int64)
            node = np.where(on_vertex, NH + NV + vr * W + vc, node)
        nan_pt = np.isnan(t)
        if nan_pt.any():  # a NaN point equals no other point: it joins nothing
            node = np.where(nan_pt, -1 - side - 2 * np.arange(node.size), node)
        return np.stack([pr, pc], axis=1), node

    pf, nf = endpoint(ef, 0)
    pt, nt = endpoint(et, 1)
    if with_cells:
        return pf, pt, nf, nt, rs * Wc + cs
    return pf, pt, nf, nt


def _stitch_sequential(pf, pt, nf, nt):
    """Greedy joining in scan order (the semantics of scikit-image's assembly), for the
    non-manifold parts where a point starts or ends more than one segment.

    Returns (polylines, index of each polyline's first segment)."""
    coord = {}
    pieces = {}  # creation number -> list of nodes
    first = {}  # creation number -> index of the segment that created it
    by_start = {}
    by_end = {}
    nxt = 0
    for i in range(len(nf)):
        a, b = int(nf[i]), int(nt[i])
        coord.setdefault(a, pf[i])
        coord.setdefault(b, pt[i])
        tail = by_start.pop(b, None)  # piece beginning where this segment ends
        head = by_end.pop(a, None)  # piece ending where this segment begins
        if tail is not None and head is not None:
            if tail == head:  # closes a loop
                pieces[head].append(b)
            elif tail > head:  # keep the older piece (smaller number): append
                pieces[head].extend(pieces.pop(tail))
                by_start[pieces[head][0]] = head
                by_end[pieces[head][-1]] = head
            else:  # prepend
                hp = pieces.pop(head)
                by_start.pop(hp[0], None)
                pieces[tail] = hp + pieces[tail]
                by_start[pieces[tail][0]] = tail
                by_end[pieces[tail][-1]] = tail
        elif tail is None and head is None:
            pieces[nxt] = [a, b]
            first[nxt] = i
            by_start[a] = nxt
            by_end[b] = nxt
            nxt += 1
        elif head is None:
            pieces[tail].insert(0, a)
            by_start[a] = tail
        else:
            pieces[head].append(b)
            by_end[b] = head
    keys = sorted(pieces)
    out = [np.array([coord[n] for n in pieces[k]], dtype=np.float64).reshape(-1, 2)
           for k in keys]
    return out, np.array([first[k] for k in keys], np.int64)


def _stitch(pf, pt, nf, nt):
    """Joins oriented segments (scan order) into polylines.

    Returns (polylines, first): a list of (m, 2) arrays ordered by their first segment in
    scan order, and the index (into the inputs) of that first segment.  A closed polyline
    starts at the end point of its last segment in scan order and repeats its first point; an
    open one starts at its free start (the same output as scikit-image's assembly).
    Components where a point starts or ends several segments (samples equal to the level) are
    joined greedily in scan order, as scikit-image does; the rest is vectorized.  Segments of
    different levels can be joined in one call when their node ids are disjoint.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    empty = ([], np.zeros(0, np.int64))
    keep = np.flatnonzero(nf != nt)  # drop zero-length segments (a sample at the level)
    if keep.size < nf.size:
        pf, pt, nf, nt = pf[keep], pt[keep], nf[keep], nt[keep]
    n = nf.size
    if n == 0:
        return empty
    of = np.argsort(nf)
    sf = nf[of]
    ot = np.argsort(nt)
    st = nt[ot]
    dup_f = sf[1:] == sf[:-1]
    dup_t = st[1:] == st[:-1]
    if not (dup_f.any() or dup_t.any()):
        lines, first = _stitch_manifold(pf, pt, nf, nt, of, sf, ot, st)
        return lines, keep[first]
    # non-manifold nodes: separate the components (segments linked by shared points) that
    # touch one, join those greedily, the rest vectorized; then merge by first segment
    bad_nodes = np.union1d(sf[1:][dup_f], st[1:][dup_t])
    nodes, inv = np.unique(np.concatenate([nf, nt]), return_inverse=True)
    m = nodes.size
    rows = np.concatenate([np.arange(n), np.arange(n)])
    g = csr_matrix((np.ones(2 * n, np.int8), (rows, n + inv)), shape=(n + m, n + m))
    _, lab = connected_components(g, directed=False)
    bad_lab = np.unique(lab[n + np.searchsorted(nodes, bad_nodes)])
    bad = np.isin(lab[:n], bad_lab)
    ib = np.flatnonzero(bad)
    ig = np.flatnonzero(~bad)
    lines_b, first_b = _stitch_sequential(pf[ib], pt[ib], nf[ib], nt[ib])
    first_b = ib[first_b]
    if ig.size:
        gf, gt = nf[ig], nt[ig]
        of = np.argsort(gf)
        ot = np.argsort(gt)
        lines_g, first_g = _stitch_manifold(pf[ig], pt[ig], gf, gt, of, gf[of], ot, gt[ot])
        first_g = ig[first_g]
    else:
        lines_g, first_g = [], np.zeros(0, np.int64)
    lines = lines_g + lines_b
    first = np.concatenate([first_g, first_b])
    order = np.argsort(first, kind="stable")
    return [lines[k] for k in order], keep[first[order]]


def _stitch_manifold(pf, pt, nf, nt, of, sf, ot, st):
    """Vectorized joining when every point starts and ends at most one segment.

    ``of``/``ot`` sort ``nf``/``nt`` into ``sf``/``st``.  Returns (polylines ordered by their
    first segment, index of each one's first segment).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components, depth_first_order

    n = nf.size
    pos = np.minimum(np.searchsorted(sf, st), n - 1)  # sorted queries: cache friendly
    succ = np.empty(n, np.int64)
    succ[ot] = np.where(sf[pos] == st, of[pos], -1)
    idx = np.arange(n)
    has = succ >= 0
    ones = np.ones(int(has.sum()), np.int8)
    g = csr_matrix((ones, succ[has], np.concatenate([[0], np.cumsum(has)])), shape=(n, n))
    ncomp, lab = connected_components(g, directed=True, connection="weak")
    open_comp = np.zeros(ncomp, bool)
    open_comp[lab[~has]] = True
    last = np.full(ncomp, -1, np.int64)
    np.maximum.at(last, lab, idx)
    first = np.full(ncomp, n, np.int64)
    np.minimum.at(first, lab, idx)
    closed_last = last[~open_comp]
    succ_b = succ.copy()
    succ_b[closed_last] = -1  # break each cycle after its last segment in scan order
    has_b = succ_b >= 0
    is_head = np.ones(n, bool)
    is_head[succ_b[has_b]] = False
    heads = np.flatnonzero(is_head)
    indices = np.concatenate([succ_b[has_b], heads])
    indptr = np.concatenate([[0], np.cumsum(has_b), [has_b.sum() + heads.size]])
    g2 = csr_matrix((np.ones(indices.size, np.int8), indices, indptr), shape=(n + 1, n + 1))
    order = depth_first_order(g2, n, directed=True, return_predecessors=False)[1:]
    starts = np.flatnonzero(is_head[order])
    ends = np.concatenate([starts[1:], [n]]) - 1
    pts = np.insert(pf[order], ends + 1, pt[order[ends]], axis=0)
    sizes = ends - starts + 2
    chains = np.split(pts, np.cumsum(sizes)[:-1])
    firsts = first[lab[order[starts]]]
    rank = np.argsort(firsts, kind="stable")
    return [chains[k] for k in rank], firsts[rank]


class ShapeError(ValueError, IndexError):
    """Bad image shape: a ``ValueError`` (and an ``IndexError``, which scikit-image raises for a
    1-D image)."""


def _prepare(image, mask):
    """``image`` as C-contiguous float64 (H, W), ``mask`` as a flat bool array or None.

    Errors follow scikit-image's ``find_contours``: ValueError for a non-2-D image, an image
    with fewer than 2 rows or columns, or a mask of another shape; TypeError for a mask whose
    dtype does not cast safely to bool (only bool does).
    """
    f, m = _check_inputs(image, mask)
    f = np.ascontiguousarray(f, dtype=np.float64)
    mflat = None if m is None else np.ascontiguousarray(m, dtype=bool).reshape(-1)
    return f, mflat


def _check_inputs(image, mask):
    """``image`` and ``mask`` (or None) as NumPy arrays, checked as :func:`_prepare` says but
    not copied (a memory map stays one)."""
    f = np.asarray(image)
    if f.ndim != 2:
        raise ShapeError(f"`image` must be a 2-D array (only 2D arrays are supported), got an "
                         f"array of shape {f.shape}")
    if f.shape[0] < 2 or f.shape[1] < 2:
        raise ShapeError(f"`image` must be at least 2x2, got shape {f.shape}")
    if f.dtype.kind not in "fiub":
        raise TypeError(f"`image` must be a real array, got dtype {f.dtype}")
    m = None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != f.shape:
            raise ValueError(f"`mask` and `image` must have the same shape: `image` {f.shape}, "
                             f"`mask` {m.shape}")
        if not np.can_cast(m.dtype, bool, casting="safe"):
            raise TypeError(f"`mask` must be a binary (bool) array, got dtype {m.dtype}")
    return f, m


def _default_level(image, rows: int | None = None) -> float:
    """scikit-image's default level ``(nanmin + nanmax) / 2``, in the image's float dtype
    (float64 for integer images); NaN for an all-NaN image (which has no contour). With `rows`,
    min and max are taken over bands of that many rows (for memory maps; the same value, since
    min and max are exact in any order)."""
    dt = image.dtype if image.dtype.kind == "f" else np.dtype(np.float64)
    step = image.shape[0] if rows is None else rows
    lo, hi = [], []
    for r0 in range(0, image.shape[0], max(step, 1)):
        b = np.asarray(image[r0:r0 + step]).astype(dt, copy=False)
        v = b[~np.isnan(b)]
        if v.size:
            lo.append(v.min())
            hi.append(v.max())
    if not lo:
        return math.nan
    v = np.array([min(lo), max(hi)], dtype=dt)
    with np.errstate(invalid="ignore"):  # -inf and inf: NaN, as scikit-image
        return float((v.min() + v.max()) / 2.0)


def _check_options(fully_connected, positive_orientation, interpolation, ties, saddle):
    _check_choice("fully_connected", fully_connected, ("low", "high"))
    _check_choice("positive_orientation", positive_orientation, ("low", "high"))
    _check_choice("interpolation", interpolation, _INTERPOLATIONS)
    _check_choice("ties", ties, ("above", "below"))
    if saddle is None:
        saddle = fully_connected
    _check_choice("saddle", saddle, _SADDLES)
    return saddle


def find_contours_multi(
    image,
    levels,
    fully_connected: Literal["low", "high"] = "low",
    positive_orientation: Literal["low", "high"] = "low",
    *,
    mask=None,
    saddle: SaddleRule | None = None,
    interpolation: Interpolation = "linear",
    ties: Literal["above", "below"] = "below",
    chunk: int | Literal["auto"] | None = "auto",
) -> list[list[np.ndarray]]:
    """Polylines at many levels in one call: ``result[i]`` is ``find_contours(image, levels[i])``.

    The tile min/max pre-pass over the image is done once for all levels, so many levels cost
    little more than the cells their contours pass through.  Arguments and errors as
    :func:`find_contours`; ``levels`` is a 1-D sequence of floats (a NaN or infinite level
    gives ``[]``).  ``chunk`` as in :func:`find_contours` (the blocks are shared by all
    levels).
    """
    from .chunks import find_contours_chunked, is_mapped, resolve_chunk

    saddle = _check_options(fully_connected, positive_orientation, interpolation, ties, saddle)
    mapped = is_mapped(image, mask)
    fa, ma = _check_inputs(image, mask)
    lv = np.asarray(levels, dtype=np.float64)
    if lv.ndim != 1:
        raise ValueError(f"`levels` must be a 1-D sequence of levels, got shape {lv.shape}")
    if lv.size == 0:
        return []
    n = resolve_chunk(chunk, fa.shape, mapped)
    if n is not None and n < max(fa.shape) - 1:
        return find_contours_chunked(fa, lv, positive_orientation, mask=ma, saddle=saddle,
                                     interpolation=interpolation, ties=ties, chunk=n)
    f, mflat = _prepare(fa, ma)
    H, W = f.shape
    tie_above = ties == "above"
    T = _TILE
    # one level: a dense comparison; several: tile min/max once, then only candidate tiles
    ranges = _tile_ranges(f, T) if lv.size > 1 else None
    flat = f.reshape(-1)
    n_nodes = H * (W - 1) + (H - 1) * W + H * W  # node ids per level (edges, then samples)
    parts = []
    neg = 0  # NaN points: negative ids, unique over all levels
    for i, level in enumerate(lv):
        ids = _active_cells(f, float(level), tie_above, T, ranges)
        if ids.size == 0:
            continue
        pf, pt, nf, nt = _cell_segments(f, flat, mflat, ids, float(level), interpolation,
                                        saddle, tie_above)
        nf = np.where(nf >= 0, nf + i * n_nodes, nf + neg)
        nt = np.where(nt >= 0, nt + i * n_nodes, nt + neg)
        neg -= 2 * nf.size
        parts.append((i, pf, pt, nf, nt))
    out = [[] for _ in lv]
    if not parts:
        return out
    # all levels joined in one vectorized pass: node ids are disjoint between levels
    seg_level = np.concatenate([np.full(p[1].shape[0], p[0]) for p in parts])
    lines, first = _stitch(*(np.concatenate([p[k] for p in parts]) for k in range(1, 5)))
    for ln, lev in zip(lines, seg_level[first], strict=True):
        out[lev].append(ln[::-1] if positive_orientation == "high" else ln)
    return out


def find_contours(
    image,
    level: float | None = None,
    fully_connected: Literal["low", "high"] = "low",
    positive_orientation: Literal["low", "high"] = "low",
    *,
    mask=None,
    saddle: SaddleRule | None = None,
    interpolation: Interpolation = "linear",
    ties: Literal["above", "below"] = "below",
    chunk: int | Literal["auto"] | None = "auto",
) -> list[np.ndarray]:
    """Iso-contours of a 2-D image as polylines: a drop-in for ``skimage.measure.find_contours``.

    Runs on the host in NumPy (float64): not traceable by ``jax.jit`` and not differentiable;
    use :func:`marching_squares` for that.  Many levels: :func:`find_contours_multi`.

    The first four parameters, their order, defaults and meaning are scikit-image's (0.26);
    ``mask`` is keyword-only as there.  The diffshade extras ``saddle``, ``interpolation`` and
    ``ties`` are keyword-only and default to scikit-image's behaviour.

    Args:
        image: ``(H, W)`` real array (NumPy, JAX or nested lists), ``H, W >= 2``; computed in
            float64.  NaN samples act as masked out; ``+-inf`` samples are classified
            (``inf`` above every level) and interpolated as scikit-image does:
            ``t = (level - a) / (b - a)`` from the top/left corner ``a`` of an edge to ``b``
            gives ``t = 0`` when only ``b`` is infinite (the point sits on ``a``) and NaN when
            ``a`` is infinite (the point has a NaN coordinate and joins no other point).
        level: the iso value.  Default ``None``: ``(nanmin(image) + nanmax(image)) / 2``
            (computed in the image's float dtype, float64 for integer images).  A NaN or
            infinite level, or one outside the data range, gives ``[]``.
        fully_connected: ``"low"`` / ``"high"``: which saddle corners are joined (the
            ``"low"`` default joins the low ones); ignored when ``saddle`` is given.
        positive_orientation: ``"low"``: contours wind counter-clockwise (on screen, row 0 at
            the top) around islands of low values, i.e. low values on the left; ``"high"``
            reverses every polyline.
        mask: optional ``(H, W)`` bool array, ``False`` where no contour may pass; cells with a
            masked or NaN corner emit nothing (contours stay open there).
        saddle: ``"asymptotic"``, ``"mean"``, ``"low"`` or ``"high"`` (see
            :mod:`diffshade.iso.squares`); default ``None`` means ``fully_connected``.
        interpolation: ``"linear"`` or ``"midpoint"``.
        ties: ``"below"`` (default, as scikit-image and contourpy): a sample equal to the
            level counts as below; ``"above"`` counts it as ABOVE, the convention of
            :func:`marching_squares` (only matters when samples equal the level).
        chunk: ``"auto"`` (default): blocks of 2048 x 2048 cells for images of more than
            ``2**26`` (8192^2) samples, and for memory maps (``np.memmap``) of at least
            ``2**24`` (4096^2), else none; ``None``: never; an int ``n``: blocks of
            ``n x n`` cells sharing one row/column of samples with their neighbours (see
            :mod:`diffshade.iso.chunks`).  The output does not depend on it (identical arrays,
            same order); the memory does: one block (about 10 bytes per sample) plus the
            segments of one band of blocks and the output, instead of about 10 bytes per
            sample of the whole image.  ``image`` and ``mask`` may then be memory maps
            (``np.load(..., mmap_mode="r")``): they are read one block at a time.

    Returns:
        List of ``(n, 2)`` float64 arrays of ``(row, col)`` vertices.  A closed contour
        repeats its first point at the end.  With the default extras the list equals
        ``skimage.measure.find_contours(image, level, fully_connected, positive_orientation,
        mask=mask)``: same polylines, same vertices, same orientation, same order (by the
        first cell, row-major, that each contour passes through).

    Raises:
        ValueError: ``image`` not 2-D or smaller than 2x2 (a :class:`ShapeError`, also an
            ``IndexError``), ``fully_connected``/``positive_orientation`` (or an extra) not one
            of its options, ``level`` not a scalar, ``mask`` of another shape.
        TypeError: ``mask`` not boolean, ``image`` not real (scikit-image casts complex
            images to float with a warning; diffshade refuses them).
    """
    from .chunks import is_mapped, resolve_chunk

    saddle = _check_options(fully_connected, positive_orientation, interpolation, ties, saddle)
    mapped = is_mapped(image, mask)
    fa, ma = _check_inputs(image, mask)  # errors before the level, as scikit-image
    n = resolve_chunk(chunk, fa.shape, mapped)
    if level is None:
        level = _default_level(fa, n)
    lv = np.asarray(level, dtype=np.float64)
    if lv.ndim != 0:
        raise ValueError(
            f"`level` must be a scalar (use find_contours_multi for many), got shape {lv.shape}"
        )
    return find_contours_multi(
        fa, [float(lv)], fully_connected, positive_orientation, mask=ma, saddle=saddle,
        interpolation=interpolation, ties=ties, chunk=n,
    )[0]
