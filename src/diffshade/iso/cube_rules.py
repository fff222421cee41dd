"""Marching cubes: what the host, dense static and sparse static paths share.

Argument checks; the classification of a cell (its *case*, bit ``c`` set when corner ``c`` is
above the level, and its *face word*, the decisions of its ambiguous faces) with scikit-image's
tie rules; MC33's interior test and Lewiner's centre vertex; index-space point gradients. The
functions marked ``xp`` run on NumPy (the host path) and on ``jax.numpy`` (the static paths)
with the same arithmetic, so every path takes the same decisions. See `diffshade.iso.cubes`
for the conventions and `diffshade.iso.cube_table` for the numbering.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import cube_table as _t

GRADIENT_DIRECTIONS = ("descent", "ascent")


# ----------------------------------------------------------------------------------------------
# argument checks


def check_volume(volume, name: str = "volume"):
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


def check_spacing(spacing) -> np.ndarray:
    try:
        sp = np.asarray(spacing, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"`spacing` must be 3 positive floats, got {spacing!r}") from err
    if sp.shape != (3,):
        raise ValueError(f"`spacing` must be 3 positive floats, got shape {sp.shape}")
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ValueError(f"`spacing` must be 3 finite positive floats, got {sp.tolist()}")
    return sp


def check_mask(mask, shape):
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"`mask` must have the volume's shape {tuple(shape)}, got {m.shape}")
    if m.dtype != np.bool_:
        raise TypeError(f"`mask` must be a boolean array, got dtype {m.dtype}")
    return m


def check_direction(gradient_direction: str) -> None:
    if gradient_direction not in GRADIENT_DIRECTIONS:
        raise ValueError(
            f"`gradient_direction` must be 'descent' or 'ascent', got {gradient_direction!r}"
        )


def work_dtype(dtype) -> np.dtype:
    """float64 for float64 input when jax has x64 on; float32 otherwise (as scikit-image)."""
    if np.dtype(dtype) == np.float64 and jax.config.jax_enable_x64:
        return np.dtype(np.float64)
    return np.dtype(np.float32)


# ----------------------------------------------------------------------------------------------
# cell classification (XLA)


def corner(x, c: int, cshape):
    o = _t.CORNER_OFFSETS[c]
    return x[o[0]:o[0] + cshape[0], o[1]:o[1] + cshape[1], o[2]:o[2] + cshape[2]]


def cell_keys(vol, level, mask, tie_joins: bool = False, zero_rule: bool = False):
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
        case = case | (corner(pos, c, cshape).astype(jnp.uint16) << c)
        valid = valid & corner(ok, c, cshape)
    if mask is not None:
        valid = valid & corner(mask, 7, cshape)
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
            joined = joined | (jnp.abs(num) < EPS)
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
                hit = hit | (corner(zero, int(c), cshape) & (((zt >> (4 * f + p_)) & 1) == 1))
            word = word & ~(hit.astype(jnp.uint16) << f)
    key = (case << 6) | word
    active = valid & (case != 0) & (case != 255)
    return jnp.where(active, key, jnp.uint16(0))


EDGE_LO = _t.CORNER_OFFSETS[_t.EDGE_CORNERS[:, 0]]  # (12, 3) offset of each edge's low corner
EDGE_AXIS = _t.EDGE_AXIS
EPS = float(np.spacing(1.0))  # Lewiner's tolerance in its face, interior and centre formulas

# ----------------------------------------------------------------------------------------------
# MC33 interior test and centre vertex (generic over numpy / jax.numpy)

# slice corners A, B, C, D (A opposite C) at axis-0 offset 0 and 1, for the kind-1 test
SLICE0 = (0, 2, 6, 4)
SLICE1 = (1, 3, 7, 5)
# per edge: the three other edges along the same axis (kind-2 test)
PARALLEL = np.array([[x for x in range(12) if EDGE_AXIS[x] == EDGE_AXIS[e] and x != e]
                      for e in range(12)], dtype=np.int64)


def opposite_joined(xp, A, B, C, D):
    """True where the non-negative part of the bilinear square A B C D (A opposite C) joins
    two opposite corners (Lewiner's reading; ``A C - B D`` within eps counts as a separation
    of A and C, and as a join of B and D)."""
    a, b, c, d = A >= 0, B >= 0, C >= 0, D >= 0
    n = a.astype(np.int8) + b.astype(np.int8) + c.astype(np.int8) + d.astype(np.int8)
    det = A * C - B * D
    two_ac = a & c & (n == 2)
    two_bd = b & d & (n == 2)
    return (n >= 3) | (two_ac & (det >= EPS)) | (two_bd & (det < EPS))


def extremal_slice_tunnel(xp, g, sign):
    """Kind 1 of the interior test: the slice normal to axis 0 where A C - B D is extremal;
    ``g`` the 8 corner values (level subtracted, each an array of the cells), ``sign`` the
    tube's sign. True where the tube is built."""
    A0, B0, C0, D0 = (g[i] for i in SLICE0)
    A1, B1, C1, D1 = (g[i] for i in SLICE1)
    dA, dB, dC, dD = A1 - A0, B1 - B0, C1 - C0, D1 - D0
    qa = dA * dC - dB * dD
    qb = C0 * dA + A0 * dC - D0 * dB - B0 * dD
    t = -qb / (2 * qa + EPS)
    inside = (t >= 0) & (t <= 1)
    At, Bt, Ct, Dt = A0 + dA * t, B0 + dB * t, C0 + dC * t, D0 + dD * t
    n_nonneg = ((At >= 0).astype(np.int8) + (Bt >= 0).astype(np.int8)
                + (Ct >= 0).astype(np.int8) + (Dt >= 0).astype(np.int8))
    # a positive tube needs the slice's non-negative part to join opposite corners; a
    # non-positive tube is built unless three slice corners are non-negative (Lewiner's test
    # reads the two-diagonal slices as separating for that sign)
    return inside & xp.where(sign == 1, opposite_joined(xp, At, Bt, Ct, Dt), n_nonneg >= 3)


def interior_tunnel(xp, g, test):
    """MC33 interior test for cells with corner values ``g`` (n, 8) (level subtracted) and
    test descriptors ``test`` (n, 3) = (kind, edge, sign); True where the tube is built."""
    kind, edge, sign = test[:, 0], test[:, 1], test[:, 2]
    p1 = extremal_slice_tunnel(xp, [g[:, i] for i in range(8)], sign)
    # kind 2: slice through the crossing on `edge`, normal to it
    e = xp.maximum(edge, 0)
    lo = xp.asarray(_t.EDGE_CORNERS[:, 0])
    hi = xp.asarray(_t.EDGE_CORNERS[:, 1])
    par = xp.asarray(PARALLEL)[e]  # (n, 3)
    take = (lambda idx: xp.take_along_axis(g, idx, axis=1))
    glo = take(lo[e][:, None])[:, 0]
    ghi = take(hi[e][:, None])[:, 0]
    # the slice corners plo + (phi - plo) t2, t2 = glo / d, d = glo - ghi + eps, compared
    # with 0 without the division (the same rounding in NumPy and XLA)
    d = (glo - ghi + EPS)[:, None]
    plo = take(lo[par])
    phi = take(hi[par])
    scaled = plo * d + (phi - plo) * glo[:, None]  # = value * d
    p2 = (xp.where(d > 0, scaled >= 0, scaled <= 0)).sum(axis=1) >= 2
    p = xp.where(kind == 1, p1, p2)
    return (kind > 0) & (p == (sign == 1))


def lewiner_centre(xp, g):
    """Lewiner's centre vertex: mean of the 8 corner offsets weighted by 1 / (eps + |g|)."""
    w = 1.0 / (EPS + xp.abs(g))  # (n, 8)
    off = xp.asarray(_t.CORNER_OFFSETS, dtype=w.dtype)  # (8, 3)
    return (w @ off) / w.sum(axis=1, keepdims=True)


# ----------------------------------------------------------------------------------------------
# gradients (generic over numpy / jax.numpy)


def point_gradient(xp, vol, pts):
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


def check_method(method: str) -> None:
    if method not in _t.METHODS:
        raise ValueError(f"`method` must be one of {_t.METHODS}, got {method!r}")


def float32_below(x: float) -> np.float32:
    """The largest float32 not above ``x`` (a float32 ``v`` is ``> x`` exactly when it is
    ``> float32_below(x)``)."""
    f = np.float32(x)
    if float(f) > x:
        f = np.nextafter(f, np.float32(-np.inf))
    return f


def positive_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0


def is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


