"""Antialiased edges: gradients across silhouettes and occlusion boundaries.

A rasterized image is piecewise constant in the geometry: which triangle covers a pixel centre
changes only in jumps, so d(image)/d(vertex) sees the shading inside the silhouette and nothing
of the silhouette itself. Antialiasing blends the pixels on each visibility edge by where the
edge crosses them; the blend weight is a smooth function of the clip-space vertex positions, so
the gradient reaches the geometry, the poses and the camera.

Method (the analytic antialiasing of Laine et al. 2020, "Modular Primitives for
High-Performance Differentiable Rendering"). For every pair of neighbouring pixels P, Q (left /
right and top / bottom) whose visible triangles differ:

1. The front triangle F is the one of the two with the smaller depth (an empty pixel is behind
   everything). Let P be F's pixel.
2. The segment from P's centre to Q's centre leaves F through an edge at the parameter
   t in [0, 1] (the first edge whose line separates the two centres; t from the edge functions
   at the two centres, in window coordinates computed from the unsnapped vertex positions).
3. Only visibility edges blend: a boundary edge of the mesh, or one whose neighbouring triangle
   faces the other way (a silhouette). Neighbours are found by position, so meshes with
   duplicated seam vertices have no false edges. An interior edge between two triangles of one
   surface changes nothing.
4. Each edge is handled by the pair direction it crosses more steeply: horizontal pairs for
   edges more vertical than horizontal, vertical pairs for the others. Every crossing is
   counted once, so the derivative of the blended image's sum with respect to an edge's
   translation is the edge's length in pixels times the colour step, as for true area coverage.
5. With a = t - 1/2: if a > 0, F reaches past the midpoint into Q's pixel and Q moves towards
   P's colour by a; if a < 0, F falls short of the midpoint and P moves towards Q's colour by
   -a. All blends read the unblended colours, and a pixel sums the blends of its (up to four)
   pairs. At a = 0 neither pixel changes, so the image is continuous as the edge sweeps
   through the midpoint.
6. When the edge reaches a pixel centre, that pixel flips coverage and its blend passes from
   the pair on one side of it to the pair on the other, which reads the colour one pixel
   further along its surface. So that the colour does not jump there (by half the colour
   difference between neighbouring pixels, which a shaded surface has), the blended pixel's
   own surface enters its blend with the colour moved towards the pixel beyond it on the
   pair's line (P' in P' P Q, Q' in P Q Q') by |1 - 2t| of the step between them: nothing at
   the midpoint, the whole step at a centre. Both sides of a flip then give the same colour,
   so the image is continuous in the geometry, and shaded gradients match finite differences
   of supersampled renders to 1-2% where the blend without it was 8-15% off. A pixel beyond
   counts only if no visibility edge lies between it and its neighbour (so the edges are found
   first, then the colours mixed); at the frame's border the colour is not moved.

Cost: only pairs whose visible triangles differ and do not share an interior edge (the
silhouettes, the occlusion edges and pairs across a vertex: about 1% of a 512^2 frame of a
4k-face ellipsoid) are gathered into a list (1/32 of a direction's pairs) and blended there;
every pair is processed only when more of them need it (the same numbers).

Only pixels of pairs across a visibility edge change (within one pixel of an edge); every other
pixel is bit for bit the aliased image. The blend is built from ordinary differentiable JAX
operations (gathers, `where`), so it works in forward mode (`jax.jvp`, `jacfwd`, which the
Levenberg-Marquardt fits use) as in reverse mode, under `jit` and `vmap`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .rasterizer import SUBPIXEL_BITS, Fragments

__all__ = ["antialias", "edge_neighbours"]

_WELD = 1e-6          # vertices closer than this fraction of the mesh's extent are one


def _window_xy(vertices, mvp, width, height):
    """Unsnapped window x, y (y up) of each vertex, (n,) each; 0 where w <= 0 (such triangles
    are never drawn)."""
    ones = jnp.ones(vertices.shape[:-1] + (1,), vertices.dtype)
    clip = jnp.concatenate([vertices, ones], -1) @ mvp.T.astype(vertices.dtype)
    w = clip[:, 3]
    ok = w > 0
    inv_w = jnp.where(ok, 1.0 / jnp.where(ok, w, 1.0), 0.0)
    x = (clip[:, 0] * inv_w + 1.0) * (0.5 * width)
    y = (clip[:, 1] * inv_w + 1.0) * (0.5 * height)
    return x, y


def edge_neighbours(vertices: Float[Array, "n 3"], faces: Int[Array, "m 3"]) -> Int[Array, "m 3"]:
    """The triangle across each edge: (m, 3), entry [f, k] for the edge opposite corner k (from
    corner k+1 to corner k+2), -1 on the mesh boundary.

    Vertices whose positions agree to 1e-6 of the mesh's extent count as one (welded), so seams
    of duplicated vertices are not boundaries; faces with two welded corners (no area, never
    drawn) join nothing. Where more than two faces share an edge, the neighbour is one of them or
    -1. Not differentiated (topology).
    """
    v = jax.lax.stop_gradient(vertices)
    n, m = v.shape[0], faces.shape[0]
    # Weld on a grid of 1e-6 of the mesh's extent: vertices of separately evaluated patches
    # (a Bezier teapot's seams) agree only to rounding.
    extent = jnp.max(jnp.max(v, 0) - jnp.min(v, 0))
    v = jnp.round((v - jnp.min(v, 0)) / jnp.where(extent > 0, extent * _WELD, 1.0))
    order = jnp.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    sv = v[order]
    new = jnp.concatenate([jnp.ones((1,), bool), jnp.any(sv[1:] != sv[:-1], axis=1)])
    canon = jnp.zeros((n,), jnp.int32).at[order].set(jnp.cumsum(new).astype(jnp.int32) - 1)
    f = canon[faces]
    a = jnp.stack([f[:, 1], f[:, 2], f[:, 0]], 1).reshape(-1)
    b = jnp.stack([f[:, 2], f[:, 0], f[:, 1]], 1).reshape(-1)
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    # faces with two welded corners have no area and are never drawn: their edges join nothing
    # (they would make a third and fourth face on their neighbours' edges)
    flat = jnp.repeat((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0]), 3)
    lone = n + jnp.arange(3 * m, dtype=lo.dtype)
    lo, hi = jnp.where(flat, lone, lo), jnp.where(flat, lone, hi)
    he = jnp.lexsort((hi, lo))                       # half-edges sorted by their vertex pair
    klo, khi = lo[he], hi[he]
    same = (klo[1:] == klo[:-1]) & (khi[1:] == khi[:-1])
    false = jnp.zeros((1,), bool)
    same_next = jnp.concatenate([same, false])
    same_prev = jnp.concatenate([false, same])
    i = jnp.arange(3 * m)
    partner = jnp.where(same_next & ~same_prev, i + 1,
                        jnp.where(same_prev & ~same_next, i - 1, -1))
    partner_he = jnp.where(partner >= 0, he[jnp.clip(partner, 0, 3 * m - 1)], -1)
    nb = jnp.full((3 * m,), -1, jnp.int32).at[he].set(
        jnp.where(partner_he >= 0, partner_he // 3, -1).astype(jnp.int32))
    return nb.reshape(m, 3)


_LIST_FRACTION = 32   # the list of pairs to blend holds this fraction of a direction's pairs
_MAX_WALK = 16        # triangles crossed from the front pixel to the silhouette (slivers)
# Coverage comes from vertices snapped to 1/2^SUBPIXEL_BITS of a pixel, the crossings from the
# unsnapped ones: an edge found up to this far past the outside centre (in units of the pair's
# one-pixel segment) still blends, at t = 1, so that the pixel the rasterizer has just left
# uncovered is blended at once (without it, such a pixel kept its plain colour until the
# unsnapped edge passed its centre: a jump of half the colour step).
_REACH = 1.0 + 2.0 / 2 ** SUBPIXEL_BITS


def _crossings(xs, ys, ix, iy, ox, oy):
    """For each of the triangle's edges k: where the segment from the inside centre (ix, iy) to
    the outside one (ox, oy) crosses its line, t_k (2 where it does not leave through it)."""
    big = jnp.asarray(2.0, xs[0].dtype)
    ts = []
    for k in range(3):
        ax, ay = xs[(k + 1) % 3], ys[(k + 1) % 3]
        ex, ey = xs[(k + 2) % 3] - ax, ys[(k + 2) % 3] - ay
        e_in = ex * (iy - ay) - ey * (ix - ax)
        e_out = ex * (oy - ay) - ey * (ox - ax)
        ts.append((e_in, e_out))
    return ts, big


def _exit_edge(tri, tables, ix, iy, ox, oy):
    """(edge, t) through which the segment leaves triangle `tri` (no gradient: topology)."""
    xs = [jnp.take(tables["xg"][k], tri, mode="clip") for k in range(3)]
    ys = [jnp.take(tables["yg"][k], tri, mode="clip") for k in range(3)]
    orient = jnp.take(tables["orient"], tri, mode="clip")
    ts, big = _crossings(xs, ys, ix, iy, ox, oy)
    t = jnp.full(tri.shape, big, xs[0].dtype)
    edge = jnp.zeros(tri.shape, jnp.int32)
    for k, (e_in, e_out) in enumerate(ts):
        e_in, e_out = orient * e_in, orient * e_out
        leaves = e_out < e_in                       # the edge function falls along the segment
        tk = jnp.where(leaves, e_in / jnp.where(leaves, e_in - e_out, 1.0), big)
        first = tk < t
        t, edge = jnp.where(first, tk, t), jnp.where(first, k, edge)
    return edge, t


def _step(tri, tables, ix, iy, ox, oy):
    """One triangle of the walk: the edge the segment leaves `tri` through, its parameter t,
    whether that edge is a visibility edge, and the triangle across it (-1 on a boundary)."""
    k, t = _exit_edge(tri, tables, ix, iy, ox, oy)
    sil = jnp.zeros(tri.shape, bool)
    nxt = tri
    for j in range(3):
        sil = jnp.where(k == j, jnp.take(tables["silhouette"][j], tri, mode="clip"), sil)
        nxt = jnp.where(k == j, jnp.take(tables["neighbour"][j], tri, mode="clip"), nxt)
    return k, t, sil, nxt


def _walk(start, walking, out_tid, tables, ix, iy, ox, oy, steps):
    """Walk from triangle `start` along the segment across interior edges, at most `steps`
    triangles, until a visibility edge: (triangle, edge, found before the outside centre)."""
    def step(state):
        i, tri, edge, status = state
        k, t, sil, nxt = _step(tri, tables, ix, iy, ox, oy)
        go = status == 0
        found = go & (t <= _REACH) & sil
        # stop: the outside centre lies in this triangle, or the mesh ends, or the next
        # triangle is the one visible at the outside centre (the segment ends inside it)
        stop = go & ~found & ((t > _REACH) | (nxt < 0) | (nxt == out_tid))
        status = jnp.where(found, 1, jnp.where(stop, 2, status))
        edge = jnp.where(found, k, edge)
        tri = jnp.where(go & ~found & ~stop, nxt, tri)
        return i + 1, tri, edge, status

    def more(state):
        i, _, _, status = state
        return (i < steps) & jnp.any(status == 0)

    status = jnp.where(walking, 0, 2).astype(jnp.int32)
    init = (jnp.zeros((), jnp.int32), start, jnp.zeros(start.shape, jnp.int32), status)
    _, tri, edge, status = jax.lax.while_loop(more, step, init)
    return tri, edge, status == 1


def _find_silhouette(front, walking, out_tid, tables, ix, iy, ox, oy):
    """The visibility edge between each pair's centres, walking from its front triangle:
    (triangle, edge, found), arrays of the pairs' shape.

    The first triangle is tested for every pair at once; the few pairs whose segment goes on
    into another triangle of the front surface (slivers, fans) are gathered into a short list
    and walked there, so the loop does not sweep the whole frame; when there are more of them
    than the list holds, the loop runs over the frame instead (the same result)."""
    shape = front.shape
    front, walking, out_tid = front.ravel(), walking.ravel(), out_tid.ravel()
    ix, iy, ox, oy = (a.ravel() for a in (ix, iy, ox, oy))
    k, t, sil, nxt = _step(front, tables, ix, iy, ox, oy)
    found = walking & (t <= _REACH) & sil
    further = walking & ~found & (t <= _REACH) & (nxt >= 0) & (nxt != out_tid)
    n = front.shape[0]
    room = min(n, max(1024, n // 16))

    def gathered(_):
        (idx,) = jnp.nonzero(further, size=room, fill_value=n)
        valid = idx < n
        at = jnp.minimum(idx, n - 1)
        pick = lambda a: a[at]                                          # noqa: E731
        tri_w, edge_w, found_w = _walk(pick(nxt), valid, pick(out_tid), tables, pick(ix),
                                       pick(iy), pick(ox), pick(oy), _MAX_WALK - 1)
        put = lambda base, v: base.at[idx].set(v, mode="drop")           # noqa: E731
        return (put(front, tri_w), put(jnp.zeros(n, jnp.int32), edge_w),
                put(jnp.zeros(n, bool), found_w))

    def everywhere(_):
        return _walk(nxt, further, out_tid, tables, ix, iy, ox, oy, _MAX_WALK - 1)

    tri_w, edge_w, found_w = jax.lax.cond(jnp.sum(further) <= room, gathered, everywhere, None)
    tri = jnp.where(found, front, tri_w)
    edge = jnp.where(found, k, edge_w)
    found = found | (further & found_w)
    return tri.reshape(shape), edge.reshape(shape), found.reshape(shape)


def _pair_edges(tid_p, tid_q, dep_p, dep_q, cp, cq, tables, horizontal):
    """Where a visibility edge crosses each pixel pair (P, Q) (arrays of one leading shape;
    `cp`, `cq` the window-space centres ((x, y) each) of P and Q): (p_front, t, share, blend)
    -- whether P is the front triangle's pixel, the crossing's parameter t from the front pixel's
    centre (0) to the other's (1), the edge's share of this direction's pairs, and whether the
    pair blends at all."""
    differ = tid_p != tid_q
    p_front = (tid_q < 0) | ((tid_p >= 0) & (dep_p <= dep_q))
    front = jnp.where(p_front, tid_p, tid_q)
    walking = differ & (front >= 0)
    # the front triangle's pixel is the "inside" end, the other one the "outside" end
    ix, iy = jnp.where(p_front, cp[0], cq[0]), jnp.where(p_front, cp[1], cq[1])
    ox, oy = jnp.where(p_front, cq[0], cp[0]), jnp.where(p_front, cq[1], cp[1])
    out_tid = jnp.where(p_front, tid_q, tid_p)
    tri, edge, found = _find_silhouette(jnp.maximum(front, 0), walking, out_tid, tables, ix, iy,
                                        ox, oy)
    # The crossing of the edge found, differentiable in its end points.
    xs = [jnp.take(tables["x"][k], tri, mode="clip") for k in range(3)]
    ys = [jnp.take(tables["y"][k], tri, mode="clip") for k in range(3)]
    ts, _ = _crossings(xs, ys, ix, iy, ox, oy)
    e_in = sum(jnp.where(edge == k, ts[k][0], 0.0) for k in range(3))
    e_out = sum(jnp.where(edge == k, ts[k][1], 0.0) for k in range(3))
    ex = sum(jnp.where(edge == k, xs[(k + 2) % 3] - xs[(k + 1) % 3], 0.0) for k in range(3))
    ey = sum(jnp.where(edge == k, ys[(k + 2) % 3] - ys[(k + 1) % 3], 0.0) for k in range(3))
    ok = found & (e_in != e_out)
    t = jnp.clip(e_in / jnp.where(ok, e_in - e_out, 1.0), 0.0, 1.0)
    # An edge's share of the horizontal pairs is ey^2 / (ex^2 + ey^2), of the vertical ones
    # ex^2 / (ex^2 + ey^2): the shares sum to one, so the crossings of both directions together
    # move the image's sum by the edge's length, and the share changes smoothly as it turns.
    e2 = ex * ex + ey * ey
    share = jnp.where(e2 > 0, (ey * ey if horizontal else ex * ex) / jnp.where(e2 > 0, e2, 1.0),
                      0.0)
    blend = ok & (share > 0)
    return p_front, t, share, blend


def _pair_colours(edges, col_p, col_q, col_pp, col_qq, join_pp, join_qq):
    """Blend increments (dP, dQ) of pixel pairs whose edges `_pair_edges` found, zero where a
    pair does not blend. `col_pp`, `col_qq`: the colours of the pixels beyond P and beyond Q on
    the pair's line (in the order P', P, Q, Q'); `join_pp`, `join_qq`: whether P' shows P's
    surface (no visibility edge between them) and Q' Q's; where not, those are not used."""
    p_front, t, share, blend = edges
    a = jnp.where(blend, share * (t - 0.5), 0.0)[..., None]
    pf = p_front[..., None]
    col_in, col_out = jnp.where(pf, col_p, col_q), jnp.where(pf, col_q, col_p)
    # Each end's colour steps to the pixel beyond it on the same surface (zero where there is
    # none): F's colour a pixel further inside, and the far surface's a pixel further out.
    step_in = jnp.where(jnp.where(p_front, join_pp, join_qq)[..., None],
                        jnp.where(pf, col_pp, col_qq) - col_in, 0.0)
    step_out = jnp.where(jnp.where(p_front, join_qq, join_pp)[..., None],
                         jnp.where(pf, col_qq, col_pp) - col_out, 0.0)
    # u runs from 1 (edge on the inside centre) through 0 (midpoint) to -1 (on the outside one).
    # The colour that a pixel blends in from the other side of the edge is shifted along its
    # own surface by |u| of a pixel: when the edge crosses a pixel centre, and the pair that
    # blends the pixel hands over to the pair on its other side, the pixel's colour then does
    # not jump by half the colour step between neighbouring pixels, so the image stays
    # continuous in the geometry.
    u = jnp.where(blend, 1.0 - 2.0 * t, 0.0)[..., None]
    s = jnp.where(blend, share, 0.0)[..., None]
    shift_in = jnp.maximum(u, 0.0) * step_in
    shift_out = jnp.maximum(-u, 0.0) * step_out
    # F reaches past the midpoint into the outside pixel / falls short of it in its own pixel
    d_out = jnp.where(a > 0, s * shift_out + a * (col_in - col_out - shift_out), 0.0)
    d_in = jnp.where(a < 0, s * shift_in - a * (col_out - col_in - shift_in), 0.0)
    return jnp.where(pf, d_in, d_out), jnp.where(pf, d_out, d_in)


def _shift(a, k, axis):
    """a[i + k] along `axis` (k = +-1), zero (False) past the ends."""
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, 1) if k > 0 else (1, 0)
    a = jnp.pad(a, pad)
    keep = [slice(None)] * a.ndim
    keep[axis] = slice(1, None) if k > 0 else slice(None, -1)
    return a[tuple(keep)]


def _direction_blend(delta, touched, frame, tables, horizontal):
    """`delta` (H, W, C) and `touched` (H, W) with the blends of one direction's pixel pairs
    added: P = (r, c) and Q = (r, c + 1) when `horizontal`, else Q = (r + 1, c). `frame`:
    (triangle ids, depths, colours, window x and y of the pixel centres, inside the frame).

    Only pairs whose visible triangles differ and do not share an interior edge can blend (about
    1% of a frame: the visibility edges and pairs across a vertex), so they are gathered into a
    list of 1/`_LIST_FRACTION` of the pairs, blended there and added to their pixels; every pair
    is blended only when more of them need it (the same numbers). The edges are found first, so
    that each pair's colours can step along the surface to the pixels beyond it up to the next
    edge."""
    h, w = touched.shape
    axis = 1 if horizontal else 0
    p, q = ((slice(None), slice(None, -1)), (slice(None), slice(1, None))) if horizontal else (
        (slice(None, -1), slice(None)), (slice(1, None), slice(None)))
    tid, depth, rgba, cx, cy, inside = frame
    tid_p, tid_q = tid[p], tid[q]
    shape = tid_p.shape
    rows, cols = shape
    n = tid_p.size
    # Two triangles that share an interior edge (one surface, facing one way) have no
    # visibility edge between them: such pairs, most of the differing ones, are left out.
    across = jnp.maximum(tid_p, 0)
    adjacent = (tid_p >= 0) & functools.reduce(
        jnp.logical_or, [jnp.take(tables["interior"][k], across) == tid_q for k in range(3)])
    in_frame = inside[p] & inside[q]
    differ = (tid_p != tid_q) & ((tid_p >= 0) | (tid_q >= 0)) & ~adjacent & in_frame
    # pairs that may show one surface: both covered or both empty, in the frame
    alike = ((tid_p >= 0) == (tid_q >= 0)) & in_frame
    geometry = (tid_p, tid_q, depth[p], depth[q], (cx[p], cy[p]), (cx[q], cy[q]))
    room = min(n, max(1024, n // _LIST_FRACTION))

    def gathered(delta, touched):
        (idx,) = jnp.nonzero(differ.ravel(), size=room, fill_value=n)
        listed = idx < n
        at = jnp.minimum(idx, n - 1)
        pick = lambda a: a.reshape((n,) + a.shape[len(shape):])[at]     # noqa: E731
        edges = _pair_edges(*jax.tree.map(pick, geometry), tables, horizontal)
        blend = edges[3] & listed
        edges = (*edges[:3], blend)
        # a pair shows one surface unless an edge was found between its pixels
        joined = alike.ravel() & ~jnp.zeros(n, bool).at[idx].set(blend, mode="drop")
        # the pair's pixels in the flattened frame (past its end for the list's padding), the
        # pixels beyond them on its line (P', Q') and the pairs (P', P), (Q, Q')
        pix = jnp.where(listed, (at // cols) * w + at % cols, h * w)
        step, pstep = (1, 1) if horizontal else (w, cols)
        qix = jnp.where(listed, pix + step, h * w)
        along = at % cols if horizontal else at // cols
        has_pp, has_qq = along >= 1, along <= (cols if horizontal else rows) - 2
        flat_rgba = rgba.reshape(h * w, -1)
        d_p, d_q = _pair_colours(
            edges, flat_rgba[jnp.minimum(pix, h * w - 1)], flat_rgba[jnp.minimum(qix, h * w - 1)],
            flat_rgba[jnp.where(has_pp, pix - step, 0)],
            flat_rgba[jnp.where(has_qq, qix + step, 0)],
            has_pp & joined[jnp.where(has_pp, at - pstep, 0)],
            has_qq & joined[jnp.where(has_qq, at + pstep, 0)])
        flat_d = delta.reshape(h * w, -1).at[pix].add(d_p, mode="drop").at[qix].add(
            d_q, mode="drop")
        flat_t = touched.reshape(-1).at[pix].max(blend, mode="drop").at[qix].max(
            blend, mode="drop")
        return flat_d.reshape(delta.shape), flat_t.reshape(touched.shape)

    def everywhere(delta, touched):
        edges = _pair_edges(*geometry, tables, horizontal)
        blend = edges[3] & differ
        edges = (*edges[:3], blend)
        joined = alike & ~blend
        d_p, d_q = _pair_colours(edges, rgba[p], rgba[q], _shift(rgba[p], -1, axis),
                                 _shift(rgba[q], 1, axis), _shift(joined, -1, axis),
                                 _shift(joined, 1, axis))
        return (delta.at[p].add(d_p).at[q].add(d_q),
                touched.at[p].max(blend).at[q].max(blend))

    if room == n:
        return everywhere(delta, touched)
    return jax.lax.cond(jnp.sum(differ) <= room, gathered, everywhere, delta, touched)


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _antialias(rgba, tid, depth, vertices, faces, mvp, offset, *, width, height):
    dt = rgba.dtype
    h, w = tid.shape
    x, y = _window_xy(vertices.astype(dt), mvp.astype(dt), width, height)
    fx = tuple(x[faces[:, k]] for k in range(3))
    fy = tuple(y[faces[:, k]] for k in range(3))
    area2 = (fx[1] - fx[0]) * (fy[2] - fy[0]) - (fx[2] - fx[0]) * (fy[1] - fy[0])
    facing = jnp.sign(jax.lax.stop_gradient(area2))
    nb = edge_neighbours(vertices, faces)
    nb_facing = jnp.where(nb >= 0, facing[jnp.maximum(nb, 0)], 0.0)
    silhouette = tuple((nb[:, k] < 0) | (nb_facing[:, k] * facing <= 0) for k in range(3))
    nbs = tuple(nb[:, k] for k in range(3))
    sg = jax.lax.stop_gradient
    # the neighbour across each edge that is not a visibility edge (-2 across those)
    interior = tuple(jnp.where(silhouette[k], -2, nbs[k]) for k in range(3))
    tables = dict(x=fx, y=fy, xg=tuple(map(sg, fx)), yg=tuple(map(sg, fy)),
                  orient=facing.astype(dt), silhouette=silhouette, neighbour=nbs,
                  interior=interior)

    offset = offset.astype(jnp.int32)
    cx = (offset[1] + jnp.arange(w)).astype(dt)[None, :] + 0.5          # window x of columns
    cy = (height - 1 - offset[0] - jnp.arange(h)).astype(dt)[:, None] + 0.5   # window y of rows
    cx, cy = jnp.broadcast_to(cx, (h, w)), jnp.broadcast_to(cy, (h, w))
    # pixels of the frame (a region's window may reach past its right and bottom borders)
    inside = (((offset[0] + jnp.arange(h)) < height)[:, None]
              & ((offset[1] + jnp.arange(w)) < width)[None, :])
    delta = jnp.zeros_like(rgba)
    touched = jnp.zeros((h, w), bool)
    for horizontal in (True, False):
        delta, touched = _direction_blend(delta, touched, (tid, depth, rgba, cx, cy, inside),
                                          tables, horizontal)
    return jnp.where(touched[..., None], rgba + delta, rgba)


def antialias(
    rgba: Float[Array, "H W C"],
    fragments: Fragments,
    vertices: Float[Array, "n 3"],
    faces: Int[Array, "m 3"],
    mvp: Float[Array, "4 4"],
    *,
    width: int,
    height: int,
    offset: tuple[int, int] | Int[Array, "2"] = (0, 0),
) -> Float[Array, "H W C"]:
    """Blend the pixels on the visibility edges of a rendered image (see the module docstring).

    Args:
        rgba: (H, W, C) shaded image of `fragments` (row 0 at the top), any channels (RGBA).
        fragments: the rasterization that produced it (`triangle_id`, `depth`).
        vertices: (n, 3) object-space vertices, the ones rasterized (traced: the gradient w.r.t.
            them, and `mvp`, comes from here).
        faces: (m, 3) vertex indices, counter-clockwise front faces.
        mvp: (4, 4) projection @ model_view.
        width, height: the frame's size in pixels (the viewport).
        offset: (row0, col0) of the image within the frame, when `rgba` is a region of it.

    Returns:
        (H, W, C), equal to `rgba` except on pixels next to a silhouette or occlusion edge.
    """
    if rgba.shape[:2] != fragments.triangle_id.shape:
        raise ValueError(f"`rgba` of shape {tuple(rgba.shape)} does not match the fragments' "
                         f"{tuple(fragments.triangle_id.shape)} pixels")
    return _antialias(rgba, fragments.triangle_id, fragments.depth, jnp.asarray(vertices),
                      jnp.asarray(faces), jnp.asarray(mvp), jnp.asarray(offset, jnp.int32),
                      width=int(width), height=int(height))
