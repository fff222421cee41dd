r"""Marching squares: iso-contours of a sampled 2-D field, differentiable and fast.

The concept
-----------
A field ``f`` is sampled on the integer grid: sample ``f[r, c]`` sits at the point
``(row, col) = (r, c)``, row 0 at the top, columns to the right (image convention, the same
as :func:`skimage.measure.find_contours`).  The four samples ``f[r, c]``, ``f[r, c+1]``,
``f[r+1, c]``, ``f[r+1, c+1]`` span the *cell* ``(r, c)``; an ``(H, W)`` field has
``(H-1, W-1)`` cells.  Marching squares visits every cell and decides, from the four corners
alone, where the level set ``f = level`` crosses the cell's edges and which crossings to join
by straight segments.  Joining the segments of neighbouring cells gives polylines.

Corner convention
-----------------
Each corner is classified as ABOVE (``f >= level``) or BELOW (``f < level``): **a corner exactly
equal to the level counts as ABOVE**: the contour is the boundary of ``{f >= level}``.
scikit-image and contourpy count it as below (the boundary of ``{f > level}``).  The two agree
whenever no sample equals the level; where one does (integer data, plateaus) they can differ,
and ``find_contours``, a drop-in for scikit-image's, defaults to ``ties="below"`` and reproduces
it bit for bit (``ties="above"`` gives this module's convention there too).

The 16 cases
------------
With the bits ``ul = 1, ur = 2, ll = 4, lr = 8`` set for ABOVE corners (``ul`` = ``f[r, c]``,
``ur`` = ``f[r, c+1]``, ``ll`` = ``f[r+1, c]``, ``lr`` = ``f[r+1, c+1]``), every cell gets a case
index in ``0..15``.  An edge is crossed when its two corners are classified differently;
cases 0 and 15 have no crossed edge and emit nothing, the other 14 have two or four.  With
two crossed edges the segment is unique (cases 1-5, 7, 8, 10-14).  The edges are named T
(top, ``ul``-``ur``), B (bottom, ``ll``-``lr``), L (left, ``ul``-``ll``), R (right,
``ur``-``lr``)::

    case  above      segment(s), oriented with BELOW on the left (see "Orientation")
      1   ul         T->L          8   lr          B->R
      2   ur         R->T          7   ul ur ll    R->B
      3   ul ur      R->L         12   ll lr       L->R
      4   ll         L->B         11   ul ur lr    B->L
      5   ul ll      T->B         10   ur lr       B->T
     13   ul ll lr   T->R         14   ur ll lr    L->T
      6   ur ll      saddle: R->T, L->B (below corners joined) | L->T, R->B (above joined)
      9   ul lr      saddle: T->L, B->R (below corners joined) | T->R, B->L (above joined)

Up to rotation, reflection and swapping above/below there are four distinct cases: empty (0),
a corner cut off (1), a straight split (3) and the saddle (6 or 9).

Saddles
-------
In cases 6 and 9 the two ABOVE corners sit on one diagonal and the two BELOW corners on the
other; the four crossings can be joined in two ways: either the above corners are connected
through the cell (the below corners are cut off) or the below corners are.  ``saddle``:

* ``"asymptotic"`` (default, Nielson & Hamann 1991): the bilinear interpolant of the cell,
  after subtracting the level, has a saddle point with value
  ``s = (d00 d11 - d01 d10) / (d00 + d11 - d01 - d10)`` (``dij = f[r+i, c+j] - level``).
  ``s >= 0`` (the saddle is ABOVE, ties as for corners) joins the ABOVE corners; ``s < 0``
  joins the BELOW corners.  This is the topology of the bilinear interpolant itself.
* ``"mean"``: the mean of the four corners stands in for the centre value (contourpy's rule):
  ``mean >= level`` joins the ABOVE corners.
* ``"low"``: the BELOW corners are always joined (scikit-image ``fully_connected="low"``:
  low-valued samples are 8-connected, high-valued ones only 4-connected).
* ``"high"``: the ABOVE corners are always joined (scikit-image ``fully_connected="high"``).

Crossings
---------
On an edge from corner value ``a`` to ``b``, ``interpolation="linear"`` puts the crossing at
the fraction ``t = (level - a) / (b - a)`` (the zero of the linear interpolant), and
``"midpoint"`` at ``t = 1/2``.  ``b - a`` is never 0 on a crossed edge; everywhere else the
division is guarded on both sides of a ``jnp.where`` so that gradients stay finite.

Orientation
-----------
Segments (and polylines) run with BELOW values on their left when the array is displayed with
row 0 at the top (``imshow``): contours wind counter-clockwise on screen around islands of
low values - scikit-image's ``positive_orientation="low"``.

Invalid data
------------
A cell with a NaN, +-inf or masked-out (``mask == False``) corner emits nothing.  Contours
therefore stay open where they meet missing data (as in scikit-image, which also excludes NaN;
scikit-image does not exclude inf).

Two entry points
----------------
* :func:`marching_squares` (JAX): static output shapes, one slot pair per cell -
  ``Segments`` with ``start``/``end`` of shape ``(H-1, W-1, 2, 2)`` (cell row, cell col,
  slot, (row, col)), a ``valid`` mask ``(H-1, W-1, 2)`` and the ``case`` of every cell.
  jit-, vmap- and grad-able with respect to the field values and the level; many levels at
  once by passing a 1-D ``level`` array.  (Measured: this dense per-cell layout is cheaper
  on the CPU than compacting to a fixed capacity, whose ``nonzero(size=)`` pass costs about
  as much as the whole classification; :func:`compact_segments` offers it anyway.)
* :func:`find_contours` / :func:`find_contours_multi` (host, NumPy): polylines as in
  scikit-image.  The only dense work is one comparison pass (one level) or a tile min/max
  pre-pass shared by all levels (many); the rest only touches the tiles and cells a contour
  passes through.  The stitching is vectorized (graph traversal with scipy's csgraph) and
  reproduces scikit-image's output, order and orientation; only connected pieces through a
  sample exactly at the level, where several segments meet in one point, are joined greedily
  in Python as scikit-image does.  (Doing the classification in XLA instead was measured
  slower: the host-to-device copy of a 4096^2 float64 field alone costs more than the NumPy
  pass.)
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

__all__ = [
    "Segments",
    "CompactSegments",
    "marching_squares",
    "compact_segments",
    "find_contours",
    "find_contours_multi",
    "segment_table",
    "CASE_NAMES",
    "terrain_normals",
    "sun_direction",
]

Interpolation = Literal["linear", "midpoint"]
SaddleRule = Literal["asymptotic", "mean", "low", "high"]

_INTERPOLATIONS = ("linear", "midpoint")
_SADDLES = ("asymptotic", "mean", "low", "high")

# Edge indices: T(op) ul-ur, B(ottom) ll-lr, L(eft) ul-ll, R(ight) ur-lr.
_T, _B, _L, _R = 0, 1, 2, 3
_EDGE_NAMES = "TBLR"

# Single-segment cases, oriented with BELOW on the left (on screen, row 0 at the top).
# Derivation: walking along an edge crossing, the below side must be on the walker's left;
# e.g. case 1 (only ul above) runs T->L so the ul corner is on the right.
_ONE = {
    1: (_T, _L), 2: (_R, _T), 3: (_R, _L), 4: (_L, _B), 5: (_T, _B), 7: (_R, _B),
    8: (_B, _R), 10: (_B, _T), 11: (_B, _L), 12: (_L, _R), 13: (_T, _R), 14: (_L, _T),
}
# Saddles: [below corners joined, above corners joined]; two segments each, listed in the
# order scikit-image emits them (it matters for its output order).
_SADDLE_SEGS = {
    6: (((_R, _T), (_L, _B)), ((_L, _T), (_R, _B))),
    9: (((_T, _L), (_B, _R)), ((_T, _R), (_B, _L))),
}

CASE_NAMES = {
    0: "empty", 15: "empty", 1: "corner", 2: "corner", 4: "corner", 8: "corner",
    7: "corner", 11: "corner", 13: "corner", 14: "corner", 3: "split", 12: "split",
    5: "split", 10: "split", 6: "saddle", 9: "saddle",
}
"""Case index -> one of the four distinct cases up to symmetry (empty/corner/split/saddle)."""


def _build_table() -> np.ndarray:
    tbl = -np.ones((16, 2, 2, 2), dtype=np.int8)  # case, above-joined?, slot, (from, to)
    for case, seg in _ONE.items():
        tbl[case, :, 0] = seg
    for case, (low, high) in _SADDLE_SEGS.items():
        tbl[case, 0] = low
        tbl[case, 1] = high
    return tbl


_TABLE = _build_table()


def _pack_table(tbl: np.ndarray) -> np.ndarray:
    """int32 words [half, joined, slot, end] holding edge + 1 in 3 bits per case: cases 0-9
    in half 0, cases 10-15 in half 1 (30 bits at most, fits without x64)."""
    words = np.zeros((2, 2, 2, 2), np.int64)
    for case in range(16):
        half, pos = divmod(case, 10)
        for j in range(2):
            for sl in range(2):
                for k in range(2):
                    words[half, j, sl, k] |= int(tbl[case, j, sl, k] + 1) << (3 * pos)
    assert words.max() < 2**31
    return words.astype(np.int32)


_PACKED = _pack_table(_TABLE)
_FIRST = np.array([0, 2, 0, 1])  # corner (ul ur ll lr = 0 1 2 3) where each edge T B L R starts
_SECOND = np.array([1, 3, 2, 3])  # ... and ends; t runs from the first to the second corner


def segment_table() -> np.ndarray:
    """The case table as an int8 array of shape ``(16, 2, 2, 2)``.

    Index ``[case, joined, slot, k]``: ``case`` in 0..15 (bits ul=1, ur=2, ll=4, lr=8 set for
    ABOVE corners), ``joined`` 0 = the BELOW corners of a saddle are joined, 1 = the ABOVE
    corners are (ignored outside cases 6 and 9), ``slot`` 0/1, ``k`` 0 = from-edge, 1 =
    to-edge; edges 0=T, 1=B, 2=L, 3=R; -1 marks an empty slot.
    """
    return _TABLE.copy()


# --------------------------------------------------------------------------------------------
# JAX: static-shape marching squares
# --------------------------------------------------------------------------------------------


class Segments(eqx.Module):
    """Static-shape output of :func:`marching_squares`: up to two segments per cell.

    Shapes, for an ``(H, W)`` field and a scalar level (a 1-D ``level`` of length ``L``
    prepends an ``L`` axis to every field; ``jax.vmap`` prepends its own):

    * ``start_row``, ``start_col``, ``end_row``, ``end_col``:
      ``Float[Array, "*batch H-1 W-1 2"]`` - per cell and slot, the segment's end points in
      ``(row, col)`` coordinates (row 0 at the top).  Stored as four arrays because XLA on the
      CPU is several times slower on arrays whose last axis has length 2; the properties
      ``start`` / ``end`` stack them into ``Float[Array, "*batch H-1 W-1 2 2"]`` (cell row,
      cell col, slot, (row, col)).  Segments run with values below the level on their left on
      screen (scikit-image's ``positive_orientation="low"``).  Empty slots hold the cell centre
      for both points (finite, zero length, zero gradient).
    * ``valid``: ``Bool[Array, "*batch H-1 W-1 2"]`` - which slots hold a segment.  Slot 1 is
      only used by the saddle cases 6 and 9.  A valid segment may have zero length when a
      corner equals the level.
    * ``case``: ``Int[Array, "*batch H-1 W-1"]`` - the case index 0..15 (bits ul=1, ur=2,
      ll=4, lr=8 for ABOVE corners); ``-1`` for cells with an invalid (NaN, inf, masked)
      corner.
    """

    start_row: Float[Array, "*batch rows cols 2"]
    start_col: Float[Array, "*batch rows cols 2"]
    end_row: Float[Array, "*batch rows cols 2"]
    end_col: Float[Array, "*batch rows cols 2"]
    valid: Bool[Array, "*batch rows cols 2"]
    case: Int[Array, "*batch rows cols"]

    @property
    def start(self) -> Float[Array, "*batch rows cols 2 2"]:
        """Segment start points, ``(..., H-1, W-1, 2 slots, 2)`` as (row, col)."""
        return jnp.stack([self.start_row, self.start_col], axis=-1)

    @property
    def end(self) -> Float[Array, "*batch rows cols 2 2"]:
        """Segment end points, ``(..., H-1, W-1, 2 slots, 2)`` as (row, col)."""
        return jnp.stack([self.end_row, self.end_col], axis=-1)

    def lengths(self) -> Float[Array, "*batch rows cols 2"]:
        """Euclidean length of every slot's segment, 0 for empty slots; finite gradients."""
        dr = self.end_row - self.start_row
        dc = self.end_col - self.start_col
        sq = dr * dr + dc * dc
        pos = self.valid & (sq > 0)
        # double where: sqrt'(0) is infinite
        return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)

    def total_length(self) -> Float[Array, "*batch"]:
        """Total contour length per level (sum over cells and slots)."""
        return jnp.sum(self.lengths(), axis=(-3, -2, -1))

    def count(self) -> Int[Array, "*batch"]:
        """Number of valid segments per level."""
        return jnp.sum(self.valid, axis=(-3, -2, -1))

    def to_numpy(self) -> np.ndarray:
        """Valid segments of a single level as a host array ``(n, 2, 2)``: [segment, (start,
        end), (row, col)], in scan order (cells row-major, then slot).  Not jit-able."""
        if self.valid.ndim != 3:
            raise ValueError(
                f"`to_numpy` needs the segments of one level (valid of shape (H-1, W-1, 2)), "
                f"got valid of shape {self.valid.shape}; index the level axis first"
            )
        v = np.asarray(self.valid)
        comps = [np.asarray(x)[v] for x in (self.start_row, self.start_col, self.end_row,
                                             self.end_col)]
        return np.stack(comps, axis=1).reshape(-1, 2, 2)


def _check_choice(name: str, value, options) -> None:
    if value not in options:
        raise ValueError(f"`{name}` must be one of {options}, got {value!r}")


def _check_field_shape(shape, name="field") -> None:
    if len(shape) != 2:
        raise ValueError(
            f"`{name}` must be a 2-D array of shape (H, W), got an array of shape {tuple(shape)}"
        )


@jax.custom_jvp
def _fraction(num, den):
    """num / den (den != 0) with the derivative written through the quotient itself.

    JAX's own rule for division uses den**-2, which overflows (0 * inf = NaN in the chain
    rule) for tiny den even when num = 0; here dt = (dnum - t dden) / den stays finite.
    """
    return num / den


@_fraction.defjvp
def _fraction_jvp(primals, tangents):
    num, den = primals
    dnum, dden = tangents
    t = num / den
    return t, (dnum - t * dden) / den


def _ms_single(f, level, mask, interpolation, saddle, tie_above):
    """Marching squares of one (H, W) field at one scalar level (traced)."""
    H, W = f.shape
    dt = f.dtype
    ok = jnp.isfinite(f)
    if mask is not None:
        ok = ok & mask
    fz = jnp.where(ok, f, level)  # double where: invalid values never reach arithmetic
    a, b, c, d = fz[:-1, :-1], fz[:-1, 1:], fz[1:, :-1], fz[1:, 1:]  # ul ur ll lr
    cell_ok = ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:]

    def above(x):
        return x >= level if tie_above else x > level

    ua, ub, uc, ud = above(a), above(b), above(c), above(d)
    case = (ua.astype(jnp.int32) + 2 * ub.astype(jnp.int32) + 4 * uc.astype(jnp.int32)
            + 8 * ud.astype(jnp.int32))

    def frac(p, q, up, uq):
        if interpolation == "midpoint":
            return jnp.full(p.shape, 0.5, dt)
        den = q - p
        # q != p on a crossed edge, but q - p may flush to 0 (denormals): then t is moot
        use = (up != uq) & (den != 0)
        t = _fraction(jnp.where(use, level - p, 0.5), jnp.where(use, den, 1.0))
        # no clip needed: |level - p| <= |q - p| on a crossed edge, and IEEE rounding is
        # monotonic, so t is in [0, 1] (a clip would halve the gradient at t = 0 or 1)
        return jnp.where(use, t, 0.5).astype(dt)

    rr = jnp.arange(H - 1, dtype=dt)[:, None] * jnp.ones((1, W - 1), dt)
    cc = jnp.arange(W - 1, dtype=dt)[None, :] * jnp.ones((H - 1, 1), dt)
    t_t, t_b = frac(a, b, ua, ub), frac(c, d, uc, ud)
    t_l, t_r = frac(a, c, ua, uc), frac(b, d, ub, ud)
    pts = (  # each (row, col), shape (H-1, W-1)
        (rr, cc + t_t),
        (rr + 1, cc + t_b),
        (rr + t_l, cc),
        (rr + t_r, cc + 1),
    )

    if saddle == "low":
        joined_high = jnp.zeros(case.shape, bool)
    elif saddle == "high":
        joined_high = jnp.ones(case.shape, bool)
    elif saddle == "mean":
        m = (a + b + c + d) / 4
        joined_high = m >= level if tie_above else m > level
    else:  # asymptotic decider: sign of the bilinear saddle value, no division needed
        da, db, dc, dd = a - level, b - level, c - level, d - level
        num = da * dd - db * dc
        den = da + dd - db - dc
        if tie_above:
            joined_high = jnp.where(den > 0, num >= 0, num <= 0)
        else:
            joined_high = jnp.where(den > 0, num > 0, num < 0)

    # table lookup by shifts of packed int32 constants (elementwise; XLA's CPU gather is slow)
    low_half = case < 10
    shift = 3 * jnp.where(low_half, case, case - 10)

    def edge_of(slot, k):
        w = [[int(_PACKED[h, j, slot, k]) for j in range(2)] for h in range(2)]
        word = jnp.where(low_half, jnp.where(joined_high, w[0][1], w[0][0]),
                         jnp.where(joined_high, w[1][1], w[1][0])).astype(jnp.int32)
        return ((word >> shift) & 7) - 1  # -1: empty slot

    centre_r, centre_c = rr + 0.5, cc + 0.5

    def pick(edge):  # edge: (H-1, W-1) int -> row, col of that edge's point (centre if -1)
        r = centre_r
        col = centre_c
        for k in range(4):
            sel = edge == k
            r = jnp.where(sel, pts[k][0], r)
            col = jnp.where(sel, pts[k][1], col)
        return r, col

    e_from = [edge_of(sl, 0) for sl in range(2)]
    p_from = [pick(e_from[sl]) for sl in range(2)]
    p_to = [pick(edge_of(sl, 1)) for sl in range(2)]
    valid = jnp.stack([e_from[sl] >= 0 for sl in range(2)], axis=2) & cell_ok[:, :, None]

    def slots(pairs, k):
        return jnp.stack([pairs[0][k], pairs[1][k]], axis=2)
    case = jnp.where(cell_ok, case, -1)
    return Segments(start_row=slots(p_from, 0), start_col=slots(p_from, 1),
                    end_row=slots(p_to, 0), end_col=slots(p_to, 1), valid=valid, case=case)


_ms_jit = jax.jit(_ms_single, static_argnames=("interpolation", "saddle", "tie_above"))


def marching_squares(
    field: Float[Array, "H W"],
    level: float | Float[Array, ""] | Float[Array, " L"],
    *,
    interpolation: Interpolation = "linear",
    saddle: SaddleRule = "asymptotic",
    mask: Bool[Array, "H W"] | None = None,
) -> Segments:
    """Marching squares with static output shapes (jit-, vmap- and grad-able).

    Args:
        field: ``(H, W)`` real samples; ``field[r, c]`` sits at ``(row, col) = (r, c)``, row
            0 at the top.  float32 or float64 (the output has the field's float dtype; integer
            fields are promoted).  Fields with ``H < 2`` or ``W < 2`` have no cells and give
            empty (size-0) outputs.
        level: a scalar, or a 1-D array of ``L`` levels (vectorized: every output gains a
            leading ``L`` axis).  Differentiable.
        interpolation: ``"linear"`` (crossing at ``t = (level - a) / (b - a)``) or
            ``"midpoint"`` (edge midpoints; zero gradient w.r.t. values and level).
        saddle: how cases 6 and 9 are resolved: ``"asymptotic"`` (bilinear saddle value,
            Nielson-Hamann), ``"mean"`` (corner mean, as contourpy), ``"low"`` / ``"high"``
            (below / above corners always joined, as scikit-image's ``fully_connected``).
        mask: optional ``(H, W)`` bool; cells with a ``False`` corner emit nothing (as do cells
            with a NaN or infinite corner).

    Returns:
        :class:`Segments` with ``start``/``end`` ``(..., H-1, W-1, 2, 2)``, ``valid``
        ``(..., H-1, W-1, 2)`` and ``case`` ``(..., H-1, W-1)``.  A corner equal to the level
        counts as ABOVE.  Gradients with respect to the field and the level are finite
        everywhere (degenerate edges, ties, invalid cells included); with respect to the
        segment topology they are, of course, zero.

    Raises:
        ValueError: ``field`` not 2-D, ``level`` not scalar or 1-D, ``mask`` of another shape,
            unknown ``interpolation`` or ``saddle``.
    """
    _check_choice("interpolation", interpolation, _INTERPOLATIONS)
    _check_choice("saddle", saddle, _SADDLES)
    field = jnp.asarray(field)
    _check_field_shape(field.shape)
    if not jnp.issubdtype(field.dtype, jnp.floating):
        if not (jnp.issubdtype(field.dtype, jnp.integer) or field.dtype == jnp.bool_):
            raise TypeError(f"`field` must be a real array, got dtype {field.dtype}")
        field = field.astype(jnp.result_type(float))
    level = jnp.asarray(level)
    if level.ndim > 1:
        raise ValueError(f"`level` must be a scalar or a 1-D array, got shape {level.shape}")
    if not jnp.issubdtype(level.dtype, jnp.floating):
        level = level.astype(field.dtype)
    level = level.astype(field.dtype)
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != field.shape:
            raise ValueError(
                f"`mask` must have the shape of `field` {field.shape}, got {mask.shape}"
            )
        mask = mask.astype(bool)
    H, W = field.shape
    if H < 2 or W < 2:
        lead = level.shape
        z = jnp.zeros((*lead, max(H - 1, 0), max(W - 1, 0), 2), field.dtype)
        return Segments(
            start_row=z, start_col=z, end_row=z, end_col=z, valid=jnp.zeros(z.shape, bool),
            case=jnp.zeros(z.shape[:-1], jnp.int32),
        )

    def one(lv):
        return _ms_jit(field, lv, mask, interpolation=interpolation, saddle=saddle,
                       tie_above=True)

    if level.ndim == 1:
        return jax.vmap(one)(level)
    return one(level)


class CompactSegments(NamedTuple):
    """Fixed-capacity list of segments from :func:`compact_segments`.

    * ``start``, ``end``: ``(capacity, 2)`` (row, col); rows ``[0, count)`` hold the valid
      segments in scan order (cells row-major, then slot), the remaining rows are 0.
    * ``count``: ``()`` int, number of segments kept (at most ``capacity``).
    * ``overflow``: ``()`` bool, True when more than ``capacity`` segments existed (the last
      ones in scan order were dropped).
    """

    start: Float[Array, "capacity 2"]
    end: Float[Array, "capacity 2"]
    count: Int[Array, ""]
    overflow: Bool[Array, ""]


def compact_segments(segments: Segments, capacity: int) -> CompactSegments:
    """Compacts the valid slots of a single-level :class:`Segments` into ``capacity`` rows.

    jit-able and differentiable (``capacity`` is a static Python int).  The compaction is an
    O(cells) ``nonzero(size=capacity)`` pass; on the CPU it costs about as much as
    :func:`marching_squares` itself, so masking with ``segments.valid`` is usually cheaper.
    """
    if segments.valid.ndim != 3:
        raise ValueError(
            f"`segments` must hold one level (valid of shape (H-1, W-1, 2)), "
            f"got {segments.valid.shape}"
        )
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"`capacity` must be a positive int, got {capacity!r}")
    v = segments.valid.reshape(-1)
    (idx,) = jnp.nonzero(v, size=capacity, fill_value=0)
    n = jnp.sum(v)
    keep = (jnp.arange(capacity) < n)[:, None]
    def take(x):
        return jnp.where(keep[:, 0], x.reshape(-1)[idx], 0)

    s = jnp.stack([take(segments.start_row), take(segments.start_col)], axis=-1)
    e = jnp.stack([take(segments.end_row), take(segments.end_col)], axis=-1)
    return CompactSegments(start=s, end=e, count=jnp.minimum(n, capacity),
                           overflow=n > capacity)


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


def _cell_segments(f, flat, mask_flat, ids, level, interpolation, saddle, tie_above):
    """Segments of the given cells, in scan order.

    Returns (p_from (n, 2), p_to (n, 2), node_from (n,), node_to (n,)), float64 points in
    (row, col) and int64 node ids that are equal iff the points are equal.
    """
    H, W = f.shape
    Hc, Wc = H - 1, W - 1
    r = ids // Wc
    c = ids - r * Wc
    i00 = r * W + c
    a, b, cc, d = flat[i00], flat[i00 + 1], flat[i00 + W], flat[i00 + W + 1]
    ok = np.isfinite(a) & np.isfinite(b) & np.isfinite(cc) & np.isfinite(d)
    if mask_flat is not None:
        ok &= mask_flat[i00] & mask_flat[i00 + 1] & mask_flat[i00 + W] & mask_flat[i00 + W + 1]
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

    def endpoint(edge):
        p = corners[cell_of, _FIRST[edge]]
        q = corners[cell_of, _SECOND[edge]]
        if interpolation == "linear":
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (level - p) / (q - p)  # q != p on a crossed edge
        else:
            t = np.full(p.shape, 0.5)
        horiz = edge < 2
        pr = np.where(horiz, rs + (edge == 1), rs + t)
        pc = np.where(horiz, cs + t, cs + (edge == 3))
        node = np.where(horiz, (rs + (edge == 1)) * Wc + cs, NH + rs * W + cs + (edge == 3))
        # points that land exactly on a sample are shared by up to four edges
        on_vertex = (pr == np.floor(pr)) & (pc == np.floor(pc))
        if on_vertex.any():
            node = np.where(on_vertex, NH + NV + pr.astype(np.int64) * W + pc.astype(np.int64),
                            node)
        return np.stack([pr, pc], axis=1), node

    pf, nf = endpoint(ef)
    pt, nt = endpoint(et)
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


def _prepare(field, mask):
    f = np.asarray(field)
    _check_field_shape(f.shape)
    if f.dtype.kind not in "fiub":
        raise TypeError(f"`field` must be a real array, got dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.float64)
    mflat = None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != f.shape:
            raise ValueError(f"`mask` must have the shape of `field` {f.shape}, got {m.shape}")
        if m.dtype != bool:
            if not np.can_cast(m.dtype, bool, casting="safe") and m.dtype.kind not in "iu":
                raise TypeError(f"`mask` must be a boolean array, got dtype {m.dtype}")
            m = m.astype(bool)
        mflat = np.ascontiguousarray(m).reshape(-1)
    return f, mflat


def find_contours_multi(
    field,
    levels,
    *,
    fully_connected: Literal["low", "high"] = "low",
    positive_orientation: Literal["low", "high"] = "low",
    mask=None,
    saddle: SaddleRule | None = None,
    interpolation: Interpolation = "linear",
    ties: Literal["above", "below"] = "below",
) -> list[list[np.ndarray]]:
    """Polylines at many levels in one call: ``result[i]`` is ``find_contours(field, levels[i])``.

    The tile min/max pre-pass over the field is done once for all levels, so many levels cost
    little more than the cells their contours pass through.  Arguments as
    :func:`find_contours`; ``levels`` is a 1-D sequence of finite floats.
    """
    _check_choice("fully_connected", fully_connected, ("low", "high"))
    _check_choice("positive_orientation", positive_orientation, ("low", "high"))
    _check_choice("interpolation", interpolation, _INTERPOLATIONS)
    _check_choice("ties", ties, ("above", "below"))
    if saddle is None:
        saddle = fully_connected
    _check_choice("saddle", saddle, _SADDLES)
    lv = np.asarray(levels, dtype=np.float64)
    if lv.ndim != 1:
        raise ValueError(f"`levels` must be a 1-D sequence of levels, got shape {lv.shape}")
    if not np.isfinite(lv).all():
        raise ValueError(f"`levels` must be finite, got {lv}")
    f, mflat = _prepare(field, mask)
    H, W = f.shape
    if H < 2 or W < 2 or lv.size == 0:
        return [[] for _ in lv]
    tie_above = ties == "above"
    T = _TILE
    # one level: a dense comparison; several: tile min/max once, then only candidate tiles
    ranges = _tile_ranges(f, T) if lv.size > 1 else None
    flat = f.reshape(-1)
    n_nodes = H * (W - 1) + (H - 1) * W + H * W  # node ids per level (edges, then samples)
    parts = []
    for i, level in enumerate(lv):
        ids = _active_cells(f, float(level), tie_above, T, ranges)
        if ids.size == 0:
            continue
        pf, pt, nf, nt = _cell_segments(f, flat, mflat, ids, float(level), interpolation,
                                        saddle, tie_above)
        parts.append((i, pf, pt, nf + i * n_nodes, nt + i * n_nodes))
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
    field,
    level: float,
    *,
    fully_connected: Literal["low", "high"] = "low",
    positive_orientation: Literal["low", "high"] = "low",
    mask=None,
    saddle: SaddleRule | None = None,
    interpolation: Interpolation = "linear",
    ties: Literal["above", "below"] = "below",
) -> list[np.ndarray]:
    """Iso-contours of a 2-D field as polylines (a drop-in for scikit-image's).

    Runs on the host in NumPy (float64): not traceable by ``jax.jit`` and not differentiable;
    use :func:`marching_squares` for that.  Many levels: :func:`find_contours_multi`.

    Args:
        field: ``(H, W)`` real array (NumPy or JAX); computed in float64.  ``H < 2`` or
            ``W < 2`` gives ``[]`` (scikit-image raises).
        level: finite float.  Levels outside the data range give ``[]``.
        fully_connected: ``"low"`` / ``"high"``: which saddle corners are joined (as
            scikit-image); ignored when ``saddle`` is given.
        positive_orientation: ``"low"``: contours wind counter-clockwise (on screen, row 0 at
            the top) around islands of low values, i.e. low values on the left; ``"high"``
            reverses every polyline.
        mask: optional ``(H, W)`` bool, ``False`` where no contour may pass; cells with a
            masked, NaN or infinite corner emit nothing (contours stay open there).
        saddle: ``"asymptotic"``, ``"mean"``, ``"low"`` or ``"high"`` (see the module
            docstring); default ``None`` means ``fully_connected``, i.e. scikit-image's rule.
        interpolation: ``"linear"`` or ``"midpoint"``.
        ties: ``"below"`` (default, as scikit-image and contourpy): a sample equal to the
            level counts as below; ``"above"`` counts it as ABOVE, the convention of
            :func:`marching_squares` (only matters when samples equal the level).

    Returns:
        List of ``(n, 2)`` float64 arrays of ``(row, col)`` vertices.  A closed contour
        repeats its first point at the end.  With the default settings the list equals
        ``skimage.measure.find_contours(field, level, fully_connected, positive_orientation,
        mask=mask)``: same polylines, same vertices, same orientation, same order (by the
        first cell, row-major, that each contour passes through).

    Raises:
        ValueError / TypeError naming the offending argument (``field`` not 2-D, bad option,
        non-finite level, ``mask`` of another shape).
    """
    lv = np.asarray(level, dtype=np.float64)
    if lv.ndim != 0:
        raise ValueError(
            f"`level` must be a scalar (use find_contours_multi for many), got shape {lv.shape}"
        )
    if not math.isfinite(float(lv)):
        raise ValueError(f"`level` must be finite, got {float(lv)}")
    return find_contours_multi(
        field, [float(lv)], fully_connected=fully_connected,
        positive_orientation=positive_orientation, mask=mask, saddle=saddle,
        interpolation=interpolation, ties=ties,
    )[0]


# --------------------------------------------------------------------------------------------
# Terrain helpers: contour maps are usually drawn over a hill-shaded rendering
# --------------------------------------------------------------------------------------------


def terrain_normals(
    z: Float[Array, "H W"], *, dx: float = 1.0, dy: float = 1.0, vert_exag: float = 1.0
) -> Float[Array, "H W 3"]:
    """Unit normals of the height field ``height = vert_exag * z[row, col]`` (differentiable).

    Frame (map convention, as matplotlib's ``LightSource``): x points east along columns
    (spacing ``dx``), y points north, i.e. *up the rows* (row 0 is the northern edge, spacing
    ``dy``), z points up.  Slopes come from central differences (``jnp.gradient``; one-sided at
    the border), so ``n = (-dh/dx, -dh/dy, 1) / |.|``.
    """
    z = jnp.asarray(z)
    _check_field_shape(z.shape, "z")
    if not jnp.issubdtype(z.dtype, jnp.floating):
        z = z.astype(jnp.result_type(float))
    h = vert_exag * z
    d_row, d_col = jnp.gradient(h)
    hx = d_col / dx
    hy = -d_row / dy  # rows run south
    n = jnp.stack([-hx, -hy, jnp.ones_like(hx)], axis=-1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)  # norm >= 1: no guard needed


def sun_direction(azimuth: float, altitude: float) -> np.ndarray:
    """Unit vector towards a distant light in the frame of :func:`terrain_normals`.

    ``azimuth``: degrees clockwise from north; ``altitude``: degrees above the horizon (as
    matplotlib's ``LightSource(azdeg, altdeg)``).  Returns a float64 (3,) array.
    """
    az = math.radians(90.0 - azimuth)
    alt = math.radians(altitude)
    return np.array([math.cos(az) * math.cos(alt), math.sin(az) * math.cos(alt), math.sin(alt)])
