"""Triangle rasterization with a z-buffer: which triangle covers each pixel, and where.

Pipeline (OpenGL conventions, see `diffshade.transforms`):

1. Vertices go to clip space, c = projection @ model_view @ (p, 1), then to window coordinates
   (x_w, y_w, z_w) by the w divide and the viewport (0, 0, width, height), depth range [0, 1].
   For coverage, window x and y are snapped to 1/256 pixel (8 sub-pixel bits, as GL
   implementations do); barycentrics are computed from the unsnapped positions.
2. Clipping rule. Triangles with a vertex at w <= 0 (at or behind the eye plane) are DISCARDED as
   a whole (GL would clip them and draw the part in front of the eye). For all other triangles,
   fragments with window depth outside [0, 1] are dropped: for w > 0 this is exactly GL's clipping
   by the near and far planes, because window depth is affine in window x, y over a triangle.
   Side clipping is implicit: only pixels inside the viewport are visited.
3. Coverage. A pixel (column i, window row y) is sampled at its centre (i + 0.5, y + 0.5). It is
   covered by a triangle if the sample is inside all three edges, with OpenGL's top-left rule for
   samples exactly on an edge, in GL window coordinates (y up): an edge counts as inside if it is a
   "left" edge (the interior lies to its right) or a "top" edge (horizontal with the interior
   below). Each edge function is evaluated from the edge's end points in a canonical order (sorted
   by (x, y)), so two triangles that share an edge compute bit-identical values of opposite sign:
   meshes have neither gaps nor doubly covered pixels along shared edges.
4. Facing. The signed window area is positive for counter-clockwise triangles (front faces, GL's
   default glFrontFace(GL_CCW)); `cull_backfaces=True` drops the others. Zero-area triangles are
   dropped.
5. Depth test. The nearest fragment (smallest window depth) wins, as GL_LESS; among equal depths
   the triangle with the smallest index wins (the first drawn, as in GL).
6. Output images have row 0 at the TOP: window row y is image row height - 1 - y.

Speed: the cost grows with the number of fragments tested, not pixels x triangles. The window is
cut into square tiles of `chunk` x `chunk` pixels on a fixed grid; every (triangle, tile its pixel
box touches) pair is a slot, listed in triangle order without sorting (a prefix sum of the
triangles' tile counts). A slot tests the pixels of its tile with the triangle's edge and depth
functions, and the depth test is two scatter-min passes over whole tile rows (the nearest depth,
then the smallest triangle index at that depth); the winners' perspective-correct barycentrics
are evaluated once per pixel. Every per-pixel value is computed from the pixel centre's window
coordinates (integers + 1/2, exact in floating point) and per-triangle values only, e.g. an edge
function as d_x (y - y_0) - d_y (x - x_0): the result does not depend on the tile size or on
where a tile starts.

Regions. `rasterize(..., offset=(row0, col0), shape=(rows, cols))` rasterizes only those pixels
of the frame, with the frame's projection and viewport: the fragments are bit for bit those
pixels of the whole frame's (pixels past the frame's edges are empty). The offset is a traced
argument, so one compiled rasterizer serves every region of one shape; `render_tiled` renders
large images region by region. Under jit the number of slots must
be static: `capacity` slots. When `rasterize` is called with concrete geometry (also inside a
caller's jit that closes over the mesh) it counts the slots first on the host and picks the
capacity itself (rounded up to 2^k times 1, 1.25, 1.5 or 1.75, so that recompilations are rare),
and the tile size (4, 8 or 16) with the least work. When the geometry is traced (the caller jits
over the mesh) `capacity` must be given, and a frame that needs more slots raises an error at run
time (`equinox.error_if`): a triangle is never silently missing. Vertex and face arrays are padded
to the same rounded sizes (the extra faces have no area), so that meshes of nearby sizes share one
compiled rasterizer.

Programs. A concrete call runs two compiled programs: `_triangle_setup` (per triangle: window
coordinates, edge functions, interpolation planes, pixel boxes, and the slots each tile size
needs; the frame and region sizes are traced values, so it is compiled once per mesh bucket for
every image size) and `_pixels` (the slots, the z-buffer and the barycentrics; its shapes are the
region's and the capacity's, so a new image size compiles only this one). Under a caller's jit
the two are one program (`_raster`), as before.

Rasterization is not differentiated: coverage is piecewise constant in the geometry. Shading
(`diffshade.render`) differentiates through the values interpolated at fixed coverage.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pathlib
import pickle
import tempfile
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.serialize_executable import deserialize_and_load, serialize
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import _compilation_cache
from .._validate import as_float_array, is_concrete
from ..geometry.mesh import Mesh

__all__ = ["Fragments", "rasterize", "count_chunks", "SUBPIXEL_BITS"]

SUBPIXEL_BITS = 8
_SNAP = float(2**SUBPIXEL_BITS)
_NO_TRI = np.iinfo(np.int32).max
CHUNK_SIZES = (4, 8, 16)   # tile sizes tried when `chunk` is None
_SLOT_COST = 32        # the cost of a slot beyond its pixels, in pixel tests (measured)


class Fragments(eqx.Module):
    """Per-pixel result of `rasterize`, images of shape (height, width), row 0 at the top.

    Attributes:
        triangle_id: (H, W) int32 index of the visible face, -1 where no face covers the pixel.
        barycentric: (H, W, 3) perspective-correct barycentric coordinates of the pixel centre with
            respect to the face's vertices (faces[id, 0], faces[id, 1], faces[id, 2]); they sum
            to 1; zeros where empty.
        depth: (H, W) window depth in [0, 1] (z_ndc / 2 + 1/2); 1.0 where empty (GL's clear).
        front_facing: (H, W) bool, True where the face is counter-clockwise in window space.
        n_chunks: () int32, (triangle, tile) slots the frame needed (<= capacity).
    """

    triangle_id: Int[Array, "H W"]
    barycentric: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]
    front_facing: Bool[Array, "H W"]
    n_chunks: Int[Array, ""]

    @property
    def mask(self) -> Bool[Array, "H W"]:
        """(H, W) True where a face covers the pixel."""
        return self.triangle_id >= 0


def _window(vertices, mvp, width, height):
    """Clip coordinates -> snapped window x, y, depth z and w, per vertex (n,) each."""
    ones = jnp.ones(vertices.shape[:-1] + (1,), vertices.dtype)
    clip = jnp.concatenate([vertices, ones], -1) @ mvp.T.astype(vertices.dtype)
    w = clip[:, 3]
    wpos = w > 0
    inv_w = jnp.where(wpos, 1.0 / jnp.where(wpos, w, 1.0), 0.0)
    # width and height: Python ints or traced int32 scalars (the triangle setup, compiled once
    # for every frame size); the same values in the vertices' dtype either way.
    wf = jnp.asarray(width).astype(vertices.dtype)
    hf = jnp.asarray(height).astype(vertices.dtype)
    xw = (clip[:, 0] * inv_w + 1.0) * (0.5 * wf)
    yw = (clip[:, 1] * inv_w + 1.0) * (0.5 * hf)
    zw = (clip[:, 2] * inv_w + 1.0) * 0.5
    # Keep snapped coordinates well inside float range; far-off vertices only widen boxes.
    lim = 16.0 * jnp.maximum(wf, hf) + 1e4
    xw, yw = jnp.clip(xw, -lim, lim), jnp.clip(yw, -lim, lim)
    xs = jnp.round(xw * _SNAP) / _SNAP
    ys = jnp.round(yw * _SNAP) / _SNAP
    return xs, ys, zw, w, xw, yw


def _triangles(vertices, faces, mvp, width, height, cull_backfaces):
    """Per-triangle window data (all (m, ...)): pixel boxes and whether the triangle is drawn."""
    per_vertex = jnp.stack(_window(vertices, mvp, width, height), 1)   # (n, 6)
    x, y, z, ww, xr, yr = jnp.moveaxis(per_vertex[faces], 2, 0)      # (m, 3) each: one gather
    area2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    front = area2 > 0
    orient = jnp.where(front, 1.0, -1.0).astype(x.dtype)
    keep = jnp.all(ww > 0, axis=1) & (area2 != 0)
    if cull_backfaces:
        keep = keep & front
    # Depth entirely outside [0, 1]: nothing to draw.
    keep = keep & ~jnp.all(z < 0, axis=1) & ~jnp.all(z > 1, axis=1)

    # Pixel boxes: pixel i's centre is i + 0.5.
    lo = jnp.ceil(jnp.stack([jnp.min(x, 1), jnp.min(y, 1)], 1) - 0.5)
    hi = jnp.floor(jnp.stack([jnp.max(x, 1), jnp.max(y, 1)], 1) - 0.5)
    size = jnp.stack([jnp.asarray(width), jnp.asarray(height)]).astype(x.dtype)
    keep = keep & jnp.all((lo <= hi) & (hi >= 0) & (lo <= size - 1), axis=1)
    box = jnp.concatenate([jnp.clip(lo, 0, size - 1), jnp.clip(hi, 0, size - 1)], 1)
    box = jnp.where(keep[:, None], box, 0).astype(jnp.int32)          # (m, 4) x0 y0 x1 y1
    return dict(x=x, y=y, z=z, ww=ww, xr=xr, yr=yr, area2=area2, front=front, orient=orient,
                keep=keep, box=box)


def _setup(vertices, faces, mvp, width, height, cull_backfaces):
    """Per-triangle data (all (m, ...)): pixel boxes and whether the triangle is drawn, the
    canonical edge functions and depth plane (coverage, from the snapped positions) and the
    interpolation planes (barycentrics and depth, from the unsnapped positions)."""
    t = _triangles(vertices, faces, mvp, width, height, cull_backfaces)
    x, y, z, ww, xr, yr = (t[k] for k in ("x", "y", "z", "ww", "xr", "yr"))
    area2, front, orient = t["area2"], t["front"], t["orient"]

    # Edge k is opposite vertex k: from vertex k+1 to vertex k+2 (counter-clockwise when front).
    # Its function is evaluated from the end points in (x, y) order, so that the two triangles
    # that share an edge compute bit-identical values of opposite sign.
    cols = {"lo_x": [], "lo_y": [], "d_x": [], "d_y": [], "sgn": [], "tl": []}
    for k in range(3):
        ax, ay = x[:, (k + 1) % 3], y[:, (k + 1) % 3]
        bx, by = x[:, (k + 2) % 3], y[:, (k + 2) % 3]
        a_first = (ax < bx) | ((ax == bx) & (ay <= by))
        lx, ly = jnp.where(a_first, ax, bx), jnp.where(a_first, ay, by)
        hx, hy = jnp.where(a_first, bx, ax), jnp.where(a_first, by, ay)
        # direction of the edge walked with the interior on its left
        ex, ey = (bx - ax) * orient, (by - ay) * orient
        cols["lo_x"].append(lx)
        cols["lo_y"].append(ly)
        cols["d_x"].append(hx - lx)
        cols["d_y"].append(hy - ly)
        cols["sgn"].append(jnp.where(a_first, 1.0, -1.0).astype(x.dtype) * orient)
        cols["tl"].append(((ey < 0) | ((ey == 0) & (ex < 0))).astype(x.dtype))
    # Depth plane of the snapped triangle (the depth test): z = z0 + gx (x - x0) + gy (y - y0).
    inv_a = 1.0 / jnp.where(area2 != 0, area2, 1.0)
    dz1, dz2 = z[:, 1] - z[:, 0], z[:, 2] - z[:, 0]
    gx = (dz1 * (y[:, 2] - y[:, 0]) - dz2 * (y[:, 1] - y[:, 0])) * inv_a
    gy = (dz2 * (x[:, 1] - x[:, 0]) - dz1 * (x[:, 2] - x[:, 0])) * inv_a
    # Tables are tuples of columns: XLA's CPU gather of one element per index is ~10x faster
    # per element than a gather of short rows.
    edge = tuple(sum(cols.values(), [])) + (x[:, 0], y[:, 0], z[:, 0], gx, gy)

    # Interpolation uses the unsnapped positions: exact barycentrics of the true geometry. With
    # (u, v) = pixel centre - vertex 0, the screen-space weights are l_k = a_k u + b_k v + c_k
    # (c_1 = c_2 = 0); the perspective-correct ones are l_k / w_k, normalized.
    inv_w = jnp.where(ww > 0, 1.0 / jnp.where(ww > 0, ww, 1.0), 0.0)
    a, b = [], []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        a.append(-(yr[:, j] - yr[:, i]))
        b.append(xr[:, j] - xr[:, i])
    c0 = (xr[:, 2] - xr[:, 1]) * (yr[:, 0] - yr[:, 1]) - (yr[:, 2] - yr[:, 1]) * (xr[:, 0] - xr[:, 1])
    inv_c = 1.0 / jnp.where(c0 != 0, c0, 1.0)                        # sum of the l_k
    za = sum(a[k] * zw_k for k, zw_k in enumerate(z.T)) * inv_c
    zb = sum(b[k] * zw_k for k, zw_k in enumerate(z.T)) * inv_c
    resolve = tuple([xr[:, 0], yr[:, 0]] + [a[k] * inv_w[:, k] for k in range(3)]
                    + [b[k] * inv_w[:, k] for k in range(3)]
                    + [c0 * inv_w[:, 0], z[:, 0], za, zb, front.astype(x.dtype)])
    return dict(keep=t["keep"], box=t["box"], edge=edge, resolve=resolve)


def _tile_counts(box, tile):
    """Tiles of side `tile` (aligned to the window grid) that each pixel box touches, and the
    per-triangle (first tile x, first tile y, tiles in x), all (m,) int32."""
    t = box // tile
    nx, ny = t[:, 2] - t[:, 0] + 1, t[:, 3] - t[:, 1] + 1
    return nx * ny, t[:, 0], t[:, 1], nx


def _region_boxes(box, keep, col0, wy0, rows, cols):
    """Pixel boxes (m, 4) cut to the region of `cols x rows` pixels whose bottom-left pixel is
    window (col0, wy0), in the region's own pixel coordinates; and which triangles touch it."""
    origin = jnp.stack([col0, wy0]).astype(jnp.int32)
    top = origin + jnp.asarray([cols - 1, rows - 1], jnp.int32)
    lo = jnp.maximum(box[:, :2], origin)
    hi = jnp.minimum(box[:, 2:], top)
    keep = keep & jnp.all(lo <= hi, axis=1)
    box = jnp.where(keep[:, None], jnp.concatenate([lo - origin, hi - origin], 1), 0)
    return box, keep


def _region_origin(offset, height, rows):
    """(col0, window y of the region's bottom row) from the image offset (row0, col0)."""
    offset = offset.astype(jnp.int32)
    return offset[1], height - offset[0] - rows


@functools.partial(jax.jit, static_argnames=("cull_backfaces", "chunks"))
def _triangle_setup(vertices, faces, mvp, offset, size, *, cull_backfaces, chunks=CHUNK_SIZES):
    """The triangles' setup and the tile slots it needs, for the region of `rows x cols` pixels
    at image `offset` (row0, col0) of the `width x height` frame, `size` = (width, height, rows,
    cols) int32. Every size is a traced value: one compiled program per mesh bucket serves every
    frame and region size (a new image size does not compile it again).

    Returns (counts, tables): the slots for each tile size in `chunks`, and the per-triangle
    tables of `_pixels` (`_triangle_tables`; they do not depend on the region)."""
    width, height, rows, cols = (size[k] for k in range(4))
    s = _setup(vertices, faces, mvp, width, height, cull_backfaces)
    col0, wy0 = _region_origin(offset, height, rows)
    box, keep = _region_boxes(s["box"], s["keep"], col0, wy0, rows, cols)
    counts = jnp.stack([jnp.sum(jnp.where(keep, _tile_counts(box, c)[0], 0)) for c in chunks])
    return counts, _triangle_tables(s)


def _triangle_tables(s):
    """The per-triangle tables the pixel stage reads, from `_setup`'s output."""
    return dict(keep=s["keep"], box=s["box"], edge=jnp.stack(s["edge"], 1), resolve=s["resolve"])


def count_size(width, height, rows, cols) -> np.ndarray:
    """(width, height, rows, cols) as the (4,) int32 `size` argument of `_triangle_setup`."""
    return np.asarray((width, height, rows, cols), np.int32)


def queue_setup(padded, mvp, offset, kw, chunks=CHUNK_SIZES):
    """(slot counts per tile size in `chunks`, triangle tables) of the region `kw` (static width,
    height, cull_backfaces, rows, cols) at `offset` of the padded mesh: device arrays, not
    waited for (see `_triangle_setup`)."""
    size = count_size(kw["width"], kw["height"], kw["rows"], kw["cols"])
    return run_compiled(_triangle_setup, (*padded, mvp, offset, size),
                        dict(cull_backfaces=kw["cull_backfaces"], chunks=chunks), SETUP_TREE)


def queue_counts(padded, mvp, offset, kw, chunks=CHUNK_SIZES):
    """The slot counts of `queue_setup` alone (its tables are dropped)."""
    return queue_setup(padded, mvp, offset, kw, chunks)[0]


def _identity(tree):
    return tree


def _zeros_like(tree):
    return jax.tree.map(jnp.zeros_like, tree)


def materialize(tree, always_true):
    """`tree` unchanged, computed once into buffers. XLA keeps a conditional on a run-time value
    as a fusion boundary (an optimization barrier does not stop it from fusing producers into
    each consumer): small tables (colours per face or vertex, interpolated attributes) would
    otherwise be fused into every consumer and the lighting recomputed per pixel and channel.
    `always_true` must hold at run time, the other branch is never taken. The branches are
    module-level functions, so that eager calls reuse the compiled conditional."""
    return jax.lax.cond(always_true, _identity, _zeros_like, tree)


def _take_rows(table, idx):
    return jnp.take(table, idx, axis=0, mode="clip")


def _take(columns, idx):
    """Rows `idx` of a table given as a tuple of (m,) columns (clipped indices)."""
    return tuple(jnp.take(c, idx, mode="clip") for c in columns)


@functools.partial(jax.jit, static_argnames=("width", "height", "cull_backfaces", "chunk",
                                             "capacity", "rows", "cols"))
def _raster(vertices, faces, mvp, offset, *, width, height, cull_backfaces, chunk, capacity, rows,
            cols):
    """Fragments of the `rows x cols` pixels whose top-left pixel is (row0, col0) = `offset`
    ((2,) int, traced) of the `width x height` frame; pixels beyond the frame are empty. Every
    per-pixel quantity is a function of the pixel's position in the frame alone (not of the
    region or of the tile grid), so regions are pixel for pixel the whole frame. One program:
    the triangles' setup and `_pixel_body` (traced geometry; concrete calls run the two as the
    separately compiled `_triangle_setup` and `_pixels`)."""
    tables = _triangle_tables(_setup(vertices, faces, mvp, width, height, cull_backfaces))
    return _pixel_body(tables, offset, height, chunk=chunk, capacity=capacity, rows=rows,
                       cols=cols)


def _pixel_body(tables, offset, height, *, chunk, capacity, rows, cols):
    """Fragments of the region from the triangle tables (`_triangle_tables`): the tiles, the
    z-buffer and the winners' barycentrics; `height` (the frame's) may be traced."""
    s = tables
    S = chunk
    ntx, nty = -(-cols // S), -(-rows // S)
    n_tiles = ntx * nty
    col0, wy0 = _region_origin(offset, height, rows)
    box, keep = _region_boxes(s["box"], s["keep"], col0, wy0, rows, cols)
    count, tx0, ty0, tnx = _tile_counts(box, S)
    count = jnp.where(keep, count, 0)
    incl = jnp.cumsum(count)
    total = incl[-1]
    # Per-triangle tables are computed once: otherwise XLA fuses their construction into every
    # gather and rebuilds a triangle's row for each slot and each pixel.
    tabs = materialize(dict(edge=s["edge"], resolve=s["resolve"],
                             ints=jnp.stack((incl - count, tx0, ty0, tnx), 1)), total >= 0)

    # Slots: one per (triangle, tile its box touches), in triangle order. A slot's triangle is
    # the number of triangles whose slots all lie before it (sort-free: marks and a prefix sum).
    slot = jnp.arange(capacity, dtype=jnp.int32)
    marks = jnp.zeros((capacity,), jnp.int32).at[incl].add(1, mode="drop")
    tri = jnp.minimum(jnp.cumsum(marks), s["keep"].shape[0] - 1)
    live = slot < total
    # Slot-level tables are gathered as rows (few indices); per-pixel ones by column.
    ti = _take_rows(tabs["ints"], tri).T
    local = slot - ti[0]
    tx = ti[1] + local % ti[3]
    ty = ti[2] + local // ti[3]
    tile = jnp.where(live, ty * ntx + tx, n_tiles)                    # n_tiles: dropped

    # Fragments of a slot: the S x S pixels of its tile, row-major with window y up. The pixel
    # centres (px, py) are window coordinates, exact in floating point (integers + 1/2), and
    # every function of the pixel is evaluated from them and per-triangle values only.
    dt = s["edge"].dtype
    ix = jnp.tile(jnp.arange(S, dtype=dt), S)[None, :] + 0.5          # (1, S*S)
    iy = jnp.repeat(jnp.arange(S, dtype=dt), S)[None, :] + 0.5
    px = (col0 + tx * S).astype(dt)[:, None] + ix                      # (C, S*S)
    py = (wy0 + ty * S).astype(dt)[:, None] + iy
    e = _take_rows(tabs["edge"], tri).T                                # (23, C)
    inside = None
    for k in range(3):
        sg = e[12 + k]
        d_x, d_y = (e[6 + k] * sg)[:, None], (e[9 + k] * sg)[:, None]  # exact: sg = +-1
        f = d_x * (py - e[3 + k][:, None]) - d_y * (px - e[k][:, None])  # canonical edge fn
        ok = jnp.where(e[15 + k][:, None] > 0, f >= 0, f > 0)          # top-left rule
        inside = ok if inside is None else inside & ok
    gx, gy = e[21][:, None], e[22][:, None]
    z = (e[20][:, None] + gx * (px - e[18][:, None])) + gy * (py - e[19][:, None])
    inside = inside & (z >= 0) & (z <= 1)
    # Only the depths carry the coverage test (inf = not covered). Materialize them once: the
    # same stored values feed both passes (so "equal to the minimum" is exact).
    z = materialize(jnp.where(inside, z, jnp.inf), total >= 0)

    # Depth test: per tile, the smallest depth, then the smallest triangle index at that depth.
    # Each slot updates one contiguous row of S * S pixels (a cheap windowed scatter).
    zbuf = jnp.full((n_tiles, S * S), jnp.inf, dt).at[tile].min(z, mode="drop")
    zt = jnp.take(zbuf, tile, axis=0, mode="clip")
    cand = jnp.where((z == zt) & (z < jnp.inf), tri[:, None], _NO_TRI)
    ids = jnp.full((n_tiles, S * S), _NO_TRI, jnp.int32).at[tile].min(cand, mode="drop")
    # Tiles -> region: window rows y up, then row 0 on top.
    ids = ids.reshape(nty, ntx, S, S).transpose(0, 2, 1, 3).reshape(nty * S, ntx * S)
    ids = ids[:rows, :cols][::-1].reshape(-1)
    # Materialized once: otherwise XLA fuses the transpose into every consumer.
    tid = materialize(jnp.where(ids != _NO_TRI, ids, -1), total >= 0)
    hit = tid >= 0
    r = _take(tabs["resolve"], jnp.maximum(tid, 0))                    # 13 x (npix,)

    # Per-pixel barycentrics of the winner (perspective-correct, from 1/w), and its depth, from
    # the pixel's column and window row in the frame (integers, then + 1/2).
    npix = rows * cols
    p = jnp.arange(npix, dtype=jnp.int32)
    u = (col0 + p % cols).astype(dt) + 0.5 - r[0]
    v = (wy0 + rows - 1 - p // cols).astype(dt) + 0.5 - r[1]
    q = (r[2] * u + r[5] * v + r[8], r[3] * u + r[6] * v, r[4] * u + r[7] * v)
    depth = jnp.where(hit, jnp.clip(r[9] + r[10] * u + r[11] * v, 0.0, 1.0), 1.0)
    q, depth = materialize((q, depth), total >= 0)
    qsum = q[0] + q[1] + q[2]
    ok = hit & (qsum != 0)
    inv_q = jnp.where(ok, 1.0 / jnp.where(ok, qsum, 1.0), 0.0)
    # (3, npix) then transposed: much cheaper on the CPU than stacking along a last axis of 3.
    bary = (jnp.stack(q, 0) * inv_q).T
    return Fragments(
        triangle_id=tid.reshape(rows, cols),
        barycentric=bary.reshape(rows, cols, 3),
        depth=depth.reshape(rows, cols),
        front_facing=(hit & (r[12] > 0)).reshape(rows, cols),
        n_chunks=total.astype(jnp.int32),
    )


@functools.partial(jax.jit, static_argnames=("chunk", "capacity", "rows", "cols"))
def _pixels(tables, offset, height, *, chunk, capacity, rows, cols):
    """`_pixel_body` as a program of its own: the only one of a concrete `rasterize` whose
    shapes depend on the image (or region) size."""
    return _pixel_body(tables, offset, height, chunk=chunk, capacity=capacity, rows=rows,
                       cols=cols)

_FRAGMENTS_TREE = jax.tree.structure(Fragments(*[0] * 5))
# the output of `_triangle_setup` (counts and the tables of `_triangle_tables`), for `run_compiled`
SETUP_TREE = jax.tree.structure((0, dict(keep=0, box=0, edge=0, resolve=(0,) * 13)))
_SOURCE: str | None = None         # see _package_source
_EXECUTABLES: dict = {}


def under_trace() -> bool:
    """True while JAX traces (jit, vmap, grad): new arrays are tracers."""
    return isinstance(jnp.zeros(()), jax.core.Tracer)


def _compile_fresh(fn, args, static):
    """The executable, compiled by XLA here with JAX's persistent cache set aside for this one
    compilation. An executable that cache returns was itself deserialized, and serializing it
    again does not give a loadable one; taking it from there would leave diffshade's own cache
    (keyed on the package's source) unfilled after every change to diffshade, and every later
    process would trace, lower and load the program again."""
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    enabled = jax.config.jax_enable_compilation_cache
    if enabled:
        jax.config.update("jax_enable_compilation_cache", False)
        jax_cache.reset_cache()          # JAX remembers whether its cache is in use
    try:
        return fn.lower(*args, **static).compile()
    finally:
        if enabled:
            jax.config.update("jax_enable_compilation_cache", True)
            jax_cache.reset_cache()


def _package_source() -> str:
    """A hash of every module of the diffshade package (computed once): a serialized executable
    is keyed on it, since the program of a function depends on the modules it calls."""
    global _SOURCE
    if _SOURCE is None:
        root = pathlib.Path(__file__).resolve().parents[1]
        digest = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
        _SOURCE = digest.hexdigest()
    return _SOURCE


def _flat(fn, in_def, static):
    """`fn` as a jitted function of the leaves of its arguments, returning a list of leaves: its
    executables then have flat argument and result structures, which serialize (a module's
    structure is rebuilt by the caller, not stored)."""
    def flat(*leaves):
        return jax.tree.leaves(fn(*jax.tree.unflatten(in_def, leaves), **static))

    flat.__name__ = fn.__name__
    return jax.jit(flat)


def run_compiled(fn, args, static, out_tree):
    """`fn(*args, **static)` for concrete `args` (arrays or pytrees of them, e.g. lights and
    materials); outside any trace and with diffshade's compilation cache on, through an
    executable serialized to that folder, so that a later process loads it instead of tracing,
    lowering and compiling (see diffshade._compilation_cache). `out_tree`: the structure of the
    result (a module's structure is rebuilt, not stored)."""
    folder = _compilation_cache.executable_dir()
    leaves, in_def = jax.tree.flatten(args)
    if folder is None or under_trace() or any(isinstance(a, jax.core.Tracer) for a in leaves):
        return fn(*args, **static)
    flat = in_def != jax.tree.structure(tuple(range(len(args))))     # not a tuple of arrays
    sig = [(tuple(np.shape(a)), str(a.dtype if hasattr(a, "dtype") else np.result_type(a)),
            bool(getattr(a, "weak_type", False))) for a in leaves]
    backend = jax.devices()[0].client
    key = hashlib.sha256(repr((
        fn.__name__, sig, str(in_def) if flat else None, sorted(static.items()),
        jax.__version__, jax.lib.__version__, backend.platform, backend.platform_version,
        jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS", ""),
        _package_source())).encode()).hexdigest()
    call_args = tuple(leaves) if flat else args

    def result(out):
        return jax.tree.unflatten(out_tree, out) if flat else out

    exe = _EXECUTABLES.get(key)
    if exe is not None:
        return result(exe(*call_args))
    path = folder / f"{fn.__name__}-{key[:40]}.bin"
    try:
        payload, in_tree = pickle.loads(path.read_bytes())
        exe = deserialize_and_load(payload, in_tree, jax.tree.structure(
            [0] * out_tree.num_leaves) if flat else out_tree)
        out = result(jax.block_until_ready(exe(*call_args)))     # checked once per process
    except Exception:                      # missing, unreadable, stale or broken: compile
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)
        exe = None
    if exe is None:
        if flat:
            exe = _compile_fresh(_flat(fn, in_def, static), call_args, {})
        else:
            exe = _compile_fresh(fn, args, static)
        out = result(exe(*call_args))
        try:
            payload, in_tree, tree = serialize(exe)
            if tree != (jax.tree.structure([0] * out_tree.num_leaves) if flat else out_tree):
                raise ValueError("unexpected result structure")
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
            with os.fdopen(fd, "wb") as fh:
                fh.write(pickle.dumps((payload, in_tree)))
            os.replace(tmp, path)          # atomic: readers never see a partial file
        except Exception:                  # a cache is an optimization
            pass
    if len(_EXECUTABLES) >= 64:
        _EXECUTABLES.pop(next(iter(_EXECUTABLES)))
    _EXECUTABLES[key] = exe
    return out


def round_capacity(n: int) -> int:
    """Round up to 2^k times 1, 1.25, 1.5 or 1.75 (at least 64): few distinct static sizes."""
    n = max(int(n), 64)
    k = 1 << (n.bit_length() - 3)
    return -(-n // k) * k


def _check_size(value, name):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"`{name}` must be a positive integer, got {value!r}")
    return int(value)


def prepare_clip(mesh, model_view, projection, width, height):
    """The checked inputs of `rasterize`: (mvp (4, 4) clip transform, width, height)."""
    if not isinstance(mesh, Mesh):
        raise TypeError(f"`mesh` must be a diffshade Mesh, got {type(mesh).__name__}")
    width = _check_size(width, "width")
    height = _check_size(height, "height")
    mats = []
    for name, m in (("model_view", model_view), ("projection", projection)):
        m = np.asarray(m, dtype=np.float64) if is_concrete(m) else as_float_array(m, name)
        if m.shape != (4, 4):
            raise ValueError(f"`{name}` must be a 4x4 matrix, got shape {tuple(m.shape)}")
        mats.append(m)
    if mesh.n_faces == 0:
        raise ValueError("`mesh` has no faces")
    mv, pr = mats
    if isinstance(mv, np.ndarray) and isinstance(pr, np.ndarray):
        mvp = np.asarray(pr @ mv, dtype=mesh.vertices.dtype)    # stays concrete under a trace
    else:
        mvp = (jnp.asarray(pr) @ jnp.asarray(mv)).astype(mesh.vertices.dtype)
    return mvp, width, height


def _bucket(n: int) -> int:
    """Array length for n vertices or faces: the same rounding as capacities, so that meshes of
    nearby sizes share one compiled rasterizer."""
    return round_capacity(n)


def _pad_rows(a, n):
    """`a` with zero rows appended up to n rows (NumPy stays NumPy)."""
    extra = n - a.shape[0]
    if extra == 0:
        return a
    xp = np if isinstance(a, np.ndarray) else jnp
    return xp.concatenate([a, xp.zeros((extra,) + a.shape[1:], a.dtype)], 0)


class _WeakCache:
    """A few values keyed by (arrays, extra key), dropped when an array is garbage-collected."""

    def __init__(self, size):
        self.size, self.data = size, {}

    def get(self, arrays, key, make):
        full = (tuple(id(a) for a in arrays), key)
        hit = self.data.get(full)
        if hit is not None and all(r() is a for r, a in zip(hit[0], arrays, strict=True)):
            return hit[1]
        value = make()
        try:
            refs = tuple(weakref.ref(a) for a in arrays)
        except TypeError:      # arrays without weak references: do not cache
            return value
        if len(self.data) >= self.size:
            self.data.pop(next(iter(self.data)))
        self.data[full] = (refs, value)
        return value


_PADDED = _WeakCache(16)
_COUNTS = _WeakCache(32)


def padded_mesh(verts, faces):
    """Vertices and faces padded to bucket sizes with zeros; the extra faces (0, 0, 0) have no
    area and are never drawn. Concrete arrays are padded once on the host and remembered."""
    nv, nf = _bucket(verts.shape[0]), _bucket(faces.shape[0])
    if not (is_concrete(verts) and is_concrete(faces)):
        return _pad_rows(verts, nv), _pad_rows(faces.astype(jnp.int32), nf)

    def make():
        v = _pad_rows(np.asarray(verts), nv)
        f = _pad_rows(np.asarray(faces).astype(np.int32), nf)
        # concrete device arrays also when first asked for inside a caller's jit (they are
        # remembered: a tracer must not be)
        with jax.ensure_compile_time_eval():
            return jnp.asarray(v), jnp.asarray(f)

    return _PADDED.get((verts, faces), None, make)


def _check_window(offset, shape, width, height):
    """The region of the frame to rasterize: ((2,) int32 offset (row0, col0), NumPy when
    concrete; rows; cols). Default: the whole frame."""
    if offset is None:
        offset = (0, 0)
    if isinstance(offset, jax.Array):
        if offset.shape != (2,) or not jnp.issubdtype(offset.dtype, jnp.integer):
            raise ValueError(f"`offset` must be two integers (row0, col0), got an array of shape "
                             f"{tuple(offset.shape)} and dtype {offset.dtype}")
        if is_concrete(offset):
            offset = tuple(int(v) for v in np.asarray(offset))
    if not isinstance(offset, jax.Array):
        vals = tuple(offset) if isinstance(offset, tuple | list | np.ndarray) else (offset,)
        if len(vals) != 2 or not all(isinstance(v, int | np.integer) and not isinstance(v, bool)
                                     for v in vals):
            raise ValueError(f"`offset` must be two integers (row0, col0), got {offset!r}")
        row0, col0 = (int(v) for v in vals)
        if not (0 <= row0 < height and 0 <= col0 < width):
            raise ValueError(f"`offset` (row0, col0) must lie in the {height} x {width} frame "
                             f"(0 <= row0 < height, 0 <= col0 < width), got {(row0, col0)}")
        if shape is None:
            shape = (height - row0, width - col0)
        offset = np.asarray((row0, col0), np.int32)
    elif shape is None:
        raise ValueError("`shape` (rows, cols) must be given when `offset` is traced")
    else:
        offset = offset.astype(jnp.int32)
    vals = tuple(shape) if isinstance(shape, tuple | list) else (shape,)
    if len(vals) != 2 or not all(isinstance(v, int | np.integer) and not isinstance(v, bool)
                                 and v >= 1 for v in vals):
        raise ValueError(f"`shape` must be two positive integers (rows, cols), got {shape!r}")
    return offset, int(vals[0]), int(vals[1])


def _frame_setup(mesh_arrays, padded, mvp, offset, chunks, kw, *, counted=True):
    """({tile size: slots} for the region (None unless `counted`), the triangle tables of the
    frame). The tables are computed at every call (one per-triangle program, not waited for);
    the counts are remembered for the last few (mesh arrays, camera, region), so that
    re-rendering a scene (fitting, benchmarks) skips their wait."""
    mvp = np.asarray(mvp)
    with jax.ensure_compile_time_eval():
        pending, tables = queue_setup(padded, mvp, offset, kw, chunks)
    if not counted:
        return None, tables
    key = (mvp.tobytes(), str(mvp.dtype), tuple(offset.tolist()), chunks,
           tuple(sorted(kw.items())))
    counts = _COUNTS.get(mesh_arrays, key,
                         lambda: dict(zip(chunks, np.asarray(pending).tolist(), strict=True)))
    return counts, tables


def count_chunks(mesh: Mesh, *, model_view, projection, width: int, height: int,
                 cull_backfaces: bool = False, offset=None,
                 shape: tuple[int, int] | None = None) -> dict[int, int]:
    """(Triangle, tile) slots a frame needs, {tile size: count} for tile sizes 4, 8 and 16
    (concrete inputs). Use it to size `capacity` before jitting over the geometry. `offset` and
    `shape` select a region of the frame, as in `rasterize`."""
    mvp, width, height = prepare_clip(mesh, model_view, projection, width, height)
    offset, rows, cols = _check_window(offset, shape, width, height)
    counts = queue_counts(padded_mesh(mesh.vertices, mesh.faces), mvp, offset,
                          dict(width=width, height=height, cull_backfaces=bool(cull_backfaces),
                               rows=rows, cols=cols))
    return {c: int(n) for c, n in zip(CHUNK_SIZES, np.asarray(counts), strict=True)}


def best_chunk(counts: dict[int, int]) -> int:
    """The tile size with the least work (slot capacity times the cost of a slot) for the slot
    `counts` {tile size: slots}, as `rasterize` picks it."""
    return min(counts, key=lambda c: round_capacity(counts[c]) * (c * c + _SLOT_COST))


def rasterize(
    mesh: Mesh,
    *,
    model_view: Float[ArrayLike, "4 4"],
    projection: Float[ArrayLike, "4 4"],
    width: int,
    height: int,
    cull_backfaces: bool = False,
    chunk: int | None = None,
    capacity: int | None = None,
    offset: tuple[int, int] | Int[ArrayLike, "2"] | None = None,
    shape: tuple[int, int] | None = None,
    on_overflow: str = "raise",
) -> Fragments:
    """Rasterize `mesh` with a z-buffer (see the module docstring for every rule).

    Args:
        mesh: the triangles (object space).
        model_view, projection: (4, 4) matrices (OpenGL conventions, `diffshade.transforms`).
        width, height: image size in pixels (of the whole frame).
        cull_backfaces: drop clockwise (back-facing) triangles, as glCullFace(GL_BACK).
        chunk: side in pixels of the square window tiles (static). None: the size among 4, 8,
            16 with the least work (8 when traced).
        capacity: number of (triangle, tile) slots (static). With concrete geometry the slots are
            always counted first, and a missing or too small capacity is replaced by the count
            rounded up. Required when the geometry is traced; exceeding it then raises a runtime
            error.
        offset: (row0, col0), image row (0 at the top) and column of the top-left pixel of the
            region to rasterize; default (0, 0). It may be a traced (2,) integer array (one
            compiled rasterizer for every region of a shape).
        shape: (rows, cols) of the region (static); default the rest of the frame from `offset`
            (required when `offset` is traced). The region may extend past the frame's right and
            bottom edges: those pixels are empty.
        on_overflow: what a traced call does when the frame needs more slots than `capacity`:
            "raise" (default: a runtime error) or "flag" (no check: the slots past `capacity`
            are not drawn, and `n_chunks > capacity` tells the caller, who must not use such
            fragments as they are; a fit turns them into a rejected step). Concrete calls
            always count their slots and never overflow.

    Returns:
        `Fragments` with (rows, cols) images, row 0 at the top: (height, width) by default. A
        region holds exactly (bit for bit, whatever `chunk`) the values of those pixels in the
        whole frame: the frame's projection and viewport are used, and every per-pixel quantity
        is computed from the pixel's position in the frame.
    """
    mvp, width, height = prepare_clip(mesh, model_view, projection, width, height)
    if chunk is not None:
        chunk = _check_size(chunk, "chunk")
    if capacity is not None:
        capacity = _check_size(capacity, "capacity")
    if on_overflow not in ("raise", "flag"):
        raise ValueError(f"`on_overflow` must be 'raise' or 'flag', got {on_overflow!r}")
    offset, rows, cols = _check_window(offset, shape, width, height)
    verts, faces = padded_mesh(mesh.vertices, mesh.faces)
    kw = dict(width=width, height=height, cull_backfaces=bool(cull_backfaces), rows=rows,
              cols=cols)
    if all(is_concrete(a) for a in (verts, faces, mvp, offset)):
        # Count the slots on the host (also when called inside someone's jit over other
        # arguments): the capacity is then always sufficient.
        chunks = CHUNK_SIZES if chunk is None else (chunk,)
        counts, tables = _frame_setup((mesh.vertices, mesh.faces), (verts, faces), mvp, offset,
                                      chunks, kw)
        if chunk is None:
            chunk = best_chunk(counts)
        need = round_capacity(counts[chunk])
        capacity = need if capacity is None or capacity < counts[chunk] else capacity
        if under_trace():      # inside a caller's jit: one program over the mesh, as traced
            return _raster(verts, faces, mvp, offset, chunk=chunk, capacity=capacity, **kw)
        return _run_pixels(tables, offset, chunk, capacity, kw)
    if capacity is None:
        raise ValueError(
            "`capacity` (number of chunk slots) must be given when the mesh, the matrices or "
            "`offset` are traced (e.g. under jit over the mesh); size it with count_chunks "
            "beforehand"
        )
    frags = _raster(verts, faces, mvp, offset, chunk=chunk or 8, capacity=capacity, **kw)
    if on_overflow == "flag":
        return frags
    return eqx.error_if(frags, frags.n_chunks > capacity,
                        "rasterize: the frame needs more chunk slots than `capacity`; "
                        "raise `capacity` (see diffshade.count_chunks)")


def _run_pixels(tables, offset, chunk, capacity, kw):
    return run_compiled(_pixels, (tables, np.asarray(offset, np.int32), np.int32(kw["height"])),
                        dict(chunk=chunk, capacity=capacity, rows=kw["rows"], cols=kw["cols"]),
                        _FRAGMENTS_TREE)


def raster_region(mesh: Mesh, mvp, offset, *, chunk: int, capacity: int, kw: dict) -> Fragments:
    """`rasterize` of a region with a capacity the caller counted (concrete inputs, no counting
    pass): `mvp` from `prepare_clip`, `offset` a (2,) int32 NumPy array, `kw` the static width,
    height, cull_backfaces, rows and cols. The caller checks `n_chunks <= capacity`."""
    verts, faces = padded_mesh(mesh.vertices, mesh.faces)
    offset = np.asarray(offset, np.int32)
    _, tables = _frame_setup((mesh.vertices, mesh.faces), (verts, faces), mvp, offset,
                             CHUNK_SIZES, kw, counted=False)
    return _run_pixels(tables, offset, chunk, capacity, kw)
