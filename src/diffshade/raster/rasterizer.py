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

Speed: the cost grows with the number of fragments tested, not pixels x triangles. Each
triangle's pixel bounding box is cut into chunks of `chunk` x `chunk` pixels; every chunk tests its
pixels and the depths are resolved by scatter-min into the z-buffer (then a second scatter-min picks
the smallest triangle index among the nearest fragments). Under jit the number of chunks must be
static: `capacity` chunk slots. When `rasterize` is called with concrete geometry (also inside a
caller's jit that closes over the mesh) it counts the chunks first on the host and picks the
capacity itself (rounded up to 2^k times 1, 1.25, 1.5 or 1.75, so that recompilations are rare),
and the chunk size (4, 8 or 16) that tests the fewest pixels. When the geometry is traced (the
caller jits over the mesh) `capacity` must be given, and a frame that needs more chunks raises an
error at run time (`equinox.error_if`): a triangle is never silently missing.

Rasterization is not differentiated: coverage is piecewise constant in the geometry. Shading
(`diffshade.render`) differentiates through the values interpolated at fixed coverage.
"""

from __future__ import annotations

import functools
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._validate import as_float_array, is_concrete
from ..geometry.mesh import Mesh

__all__ = ["Fragments", "rasterize", "count_chunks", "SUBPIXEL_BITS"]

SUBPIXEL_BITS = 8
_SNAP = float(2**SUBPIXEL_BITS)
_NO_TRI = np.iinfo(np.int32).max
_CHUNKS = (4, 8, 16)   # chunk sizes tried when `chunk` is None


class Fragments(eqx.Module):
    """Per-pixel result of `rasterize`, images of shape (height, width), row 0 at the top.

    Attributes:
        triangle_id: (H, W) int32 index of the visible face, -1 where no face covers the pixel.
        barycentric: (H, W, 3) perspective-correct barycentric coordinates of the pixel centre with
            respect to the face's vertices (faces[id, 0], faces[id, 1], faces[id, 2]); they sum
            to 1; zeros where empty.
        depth: (H, W) window depth in [0, 1] (z_ndc / 2 + 1/2); 1.0 where empty (GL's clear).
        front_facing: (H, W) bool, True where the face is counter-clockwise in window space.
        n_chunks: () int32, chunk slots the frame needed (<= capacity).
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
    xw = (clip[:, 0] * inv_w + 1.0) * (0.5 * width)
    yw = (clip[:, 1] * inv_w + 1.0) * (0.5 * height)
    zw = (clip[:, 2] * inv_w + 1.0) * 0.5
    # Keep snapped coordinates well inside float range; far-off vertices only widen boxes.
    lim = 16.0 * max(width, height) + 1e4
    xw, yw = jnp.clip(xw, -lim, lim), jnp.clip(yw, -lim, lim)
    xs = jnp.round(xw * _SNAP) / _SNAP
    ys = jnp.round(yw * _SNAP) / _SNAP
    return xs, ys, zw, w, xw, yw


def _setup(vertices, faces, mvp, width, height, cull_backfaces, chunk):
    """Per-triangle data: edges, depths, boxes and chunk counts (all (m, ...))."""
    xs, ys, zw, w, xr, yr = _window(vertices, mvp, width, height)
    x, y, z, ww = xs[faces], ys[faces], zw[faces], w[faces]          # (m, 3)
    xr, yr = xr[faces], yr[faces]
    area2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    front = area2 > 0
    orient = jnp.where(front, 1.0, -1.0).astype(x.dtype)
    keep = jnp.all(ww > 0, axis=1) & (area2 != 0)
    if cull_backfaces:
        keep = keep & front
    # Depth entirely outside [0, 1]: nothing to draw.
    keep = keep & ~jnp.all(z < 0, axis=1) & ~jnp.all(z > 1, axis=1)

    # Pixel boxes: pixel i's centre is i + 0.5.
    x_lo = jnp.ceil(jnp.min(x, 1) - 0.5)
    x_hi = jnp.floor(jnp.max(x, 1) - 0.5)
    y_lo = jnp.ceil(jnp.min(y, 1) - 0.5)
    y_hi = jnp.floor(jnp.max(y, 1) - 0.5)
    keep = keep & (x_lo <= x_hi) & (y_lo <= y_hi) & (x_hi >= 0) & (y_hi >= 0)
    keep = keep & (x_lo <= width - 1) & (y_lo <= height - 1)
    x_lo = jnp.clip(x_lo, 0, width - 1).astype(jnp.int32)
    x_hi = jnp.clip(x_hi, 0, width - 1).astype(jnp.int32)
    y_lo = jnp.clip(y_lo, 0, height - 1).astype(jnp.int32)
    y_hi = jnp.clip(y_hi, 0, height - 1).astype(jnp.int32)
    nx = (x_hi - x_lo) // chunk + 1
    ny = (y_hi - y_lo) // chunk + 1
    count = jnp.where(keep, nx * ny, 0).astype(jnp.int32)

    # Edge k is opposite vertex k: from vertex k+1 to vertex k+2 (counter-clockwise when front).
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
    inv_area = 1.0 / jnp.where(area2 != 0, jnp.abs(area2), 1.0)
    # One packed table per stage: a single row gather is much cheaper than many column gathers.
    edge = jnp.stack(sum(cols.values(), []) + [z[:, 0], z[:, 1], z[:, 2], inv_area], axis=1)
    boxes = jnp.stack([x_lo, y_lo, x_hi, y_hi, nx], axis=1)
    # Interpolation uses the unsnapped positions: exact barycentrics of the true geometry.
    inv_w = jnp.where(ww > 0, 1.0 / jnp.where(ww > 0, ww, 1.0), 0.0)
    resolve = jnp.stack([xr[:, 0], xr[:, 1], xr[:, 2], yr[:, 0], yr[:, 1], yr[:, 2], inv_w[:, 0],
                         inv_w[:, 1], inv_w[:, 2], front.astype(x.dtype), z[:, 0], z[:, 1],
                         z[:, 2]], axis=1)
    return dict(count=count, edge=edge, boxes=boxes, resolve=resolve)


@functools.partial(jax.jit, static_argnames=("width", "height", "cull_backfaces", "chunks"))
def _count(vertices, faces, mvp, *, width, height, cull_backfaces, chunks=_CHUNKS):
    """Chunk slots needed for each chunk size in `chunks`."""
    return jnp.stack([jnp.sum(_setup(vertices, faces, mvp, width, height, cull_backfaces,
                                     c)["count"]) for c in chunks])


def _materialize(tree, always_true):
    """`tree` unchanged, computed once into buffers. XLA keeps a conditional on a run-time value
    as a fusion boundary (an optimization barrier does not stop it from fusing producers into
    each consumer); `always_true` must hold at run time, the other branch is never taken."""
    return jax.lax.cond(always_true, lambda t: t,
                        lambda t: jax.tree.map(jnp.zeros_like, t), tree)


def _take(table, idx):
    return jnp.take(table, idx, axis=0, mode="clip")


@functools.partial(jax.jit, static_argnames=("width", "height", "cull_backfaces", "chunk",
                                             "capacity"))
def _raster(vertices, faces, mvp, *, width, height, cull_backfaces, chunk, capacity):
    s = _setup(vertices, faces, mvp, width, height, cull_backfaces, chunk)
    count = s["count"]
    incl = jnp.cumsum(count)
    total = incl[-1]
    excl = incl - count
    # Per-triangle tables are computed once: otherwise XLA fuses their construction into every
    # gather and rebuilds a triangle's row for each fragment and each pixel.
    s = _materialize({k: s[k] for k in ("edge", "boxes", "resolve")}, total >= 0)

    # Which triangle and which of its chunks each slot holds.
    slot = jnp.arange(capacity, dtype=jnp.int32)
    tri = jnp.searchsorted(incl, slot, side="right", method="scan_unrolled").astype(jnp.int32)
    tri = jnp.minimum(tri, faces.shape[0] - 1)
    live = slot < total
    box = _take(s["boxes"], tri)
    local = slot - _take(excl, tri)
    nx = box[:, 4]
    ox = box[:, 0] + (local % nx) * chunk
    oy = box[:, 1] + (local // nx) * chunk

    off = jnp.arange(chunk, dtype=jnp.int32)
    px, py = jnp.broadcast_arrays(ox[:, None, None] + off[None, None, :],   # (C, S, S)
                                  oy[:, None, None] + off[None, :, None])
    col = lambda a, j: a[:, j][:, None, None]
    inside = live[:, None, None] & (px <= col(box, 2)) & (py <= col(box, 3))
    dt = vertices.dtype
    cx = px.astype(dt) + 0.5
    cy = py.astype(dt) + 0.5
    e = _take(s["edge"], tri)                                          # (C, 22)
    ev = []
    for k in range(3):
        f = col(e, 6 + k) * (cy - col(e, 3 + k)) - col(e, 9 + k) * (cx - col(e, k))
        ek = col(e, 12 + k) * f                                        # canonical edge function
        ev.append(ek)
        inside = inside & ((ek > 0) | ((ek == 0) & (col(e, 15 + k) > 0)))
    z = (ev[0] * col(e, 18) + ev[1] * col(e, 19) + ev[2] * col(e, 20)) * col(e, 21)
    inside = inside & (z >= 0) & (z <= 1)
    npix = width * height
    # Only the depths carry the coverage test (inf = not covered): a scatter-min of inf changes
    # nothing, so the pixel index needs no test and is cheap to recompute wherever XLA fuses it.
    pix = jnp.clip((height - 1 - py) * width + px, 0, npix - 1).ravel()
    z = jnp.where(inside, z, jnp.inf).ravel()
    # Materialize the depths once: the same stored values feed both passes (so "equal to the
    # minimum" is exact), and XLA does not recompute the coverage test for each consumer.
    z = _materialize(z, total >= 0)
    zbuf = jnp.full((npix,), jnp.inf, dt).at[pix].min(z, mode="drop")
    zpix = jnp.take(zbuf, pix, mode="clip")
    frag_tri = jnp.broadcast_to(tri[:, None], (capacity, chunk * chunk)).ravel()
    cand = jnp.where((z == zpix) & (z < jnp.inf), frag_tri, _NO_TRI)
    ids = jnp.full((npix,), _NO_TRI, jnp.int32).at[pix].min(cand, mode="drop")
    hit = ids != _NO_TRI
    r = _take(s["resolve"], jnp.where(hit, ids, 0))                    # (npix, 11)

    # Per-pixel barycentrics of the winner (perspective-correct, from 1/w).
    p = jnp.arange(npix, dtype=jnp.int32)
    qx = (p % width).astype(dt) + 0.5
    qy = (height - 1 - p // width).astype(dt) + 0.5
    lam = []
    for k in range(3):
        a, b = (k + 1) % 3, (k + 2) % 3
        # the orientation's sign cancels in the normalizations below
        lam.append((r[:, b] - r[:, a]) * (qy - r[:, 3 + a])
                   - (r[:, 3 + b] - r[:, 3 + a]) * (qx - r[:, a]))
    q = [lam[k] * r[:, 6 + k] for k in range(3)]                # r[:, 6:9] holds 1 / w
    lsum, qsum = lam[0] + lam[1] + lam[2], q[0] + q[1] + q[2]
    ok = hit & (lsum != 0) & (qsum != 0)
    inv_q = jnp.where(ok, 1.0 / jnp.where(ok, qsum, 1.0), 0.0)
    inv_l = jnp.where(ok, 1.0 / jnp.where(ok, lsum, 1.0), 0.0)
    depth = (lam[0] * r[:, 10] + lam[1] * r[:, 11] + lam[2] * r[:, 12]) * inv_l
    b0, b1, b2, depth = _materialize((q[0] * inv_q, q[1] * inv_q, q[2] * inv_q, depth), total >= 0)
    bary = jnp.stack([b0, b1, b2], -1)
    return Fragments(
        triangle_id=jnp.where(hit, ids, -1).reshape(height, width),
        barycentric=bary.reshape(height, width, 3),
        depth=jnp.where(hit, jnp.clip(depth, 0.0, 1.0), 1.0).reshape(height, width),
        front_facing=(hit & (r[:, 9] > 0)).reshape(height, width),
        n_chunks=total.astype(jnp.int32),
    )


def _round_capacity(n: int) -> int:
    """Round up to 2^k times 1, 1.25, 1.5 or 1.75 (at least 64): few distinct static sizes."""
    n = max(int(n), 64)
    k = 1 << (n.bit_length() - 3)
    return -(-n // k) * k


def _check_size(value, name):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"`{name}` must be a positive integer, got {value!r}")
    return int(value)


def _prepare(mesh, model_view, projection, width, height):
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


_COUNT_CACHE: dict = {}


def _cached_counts(verts, faces, mvp, chunks, kw):
    """Chunk counts per chunk size, remembered for the last few (mesh arrays, camera) pairs so
    that re-rendering a scene (fitting, benchmarks) skips the counting pass and its host sync."""
    key = (id(verts), id(faces), np.asarray(mvp).tobytes(), str(np.asarray(mvp).dtype), chunks,
           tuple(sorted(kw.items())))
    hit = _COUNT_CACHE.get(key)
    if hit is not None and hit[0]() is verts and hit[1]() is faces:
        return hit[2]
    with jax.ensure_compile_time_eval():
        counts = np.asarray(_count(verts, faces, mvp, chunks=chunks, **kw)).tolist()
    counts = dict(zip(chunks, counts, strict=True))
    try:
        refs = (weakref.ref(verts), weakref.ref(faces))
    except TypeError:          # arrays without weak references: do not cache
        return counts
    if len(_COUNT_CACHE) >= 32:
        _COUNT_CACHE.pop(next(iter(_COUNT_CACHE)))
    _COUNT_CACHE[key] = (*refs, counts)
    return counts


def count_chunks(mesh: Mesh, *, model_view, projection, width: int, height: int,
                 cull_backfaces: bool = False) -> dict[int, int]:
    """Chunk slots a frame needs, {chunk size: count} for chunk sizes 4, 8 and 16 (concrete
    inputs). Use it to size `capacity` before jitting over the geometry."""
    mvp, width, height = _prepare(mesh, model_view, projection, width, height)
    counts = _count(mesh.vertices, mesh.faces, mvp, width=width, height=height,
                    cull_backfaces=bool(cull_backfaces))
    return {c: int(n) for c, n in zip(_CHUNKS, np.asarray(counts), strict=True)}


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
) -> Fragments:
    """Rasterize `mesh` with a z-buffer (see the module docstring for every rule).

    Args:
        mesh: the triangles (object space).
        model_view, projection: (4, 4) matrices (OpenGL conventions, `diffshade.transforms`).
        width, height: image size in pixels.
        cull_backfaces: drop clockwise (back-facing) triangles, as glCullFace(GL_BACK).
        chunk: side in pixels of the square chunks that triangles' boxes are cut into (static).
            None: the size among 4, 8, 16 that tests the fewest pixels (8 when traced).
        capacity: number of chunk slots (static). With concrete geometry the slots are always
            counted first, and a missing or too small capacity is replaced by the count rounded
            up. Required when the geometry is traced; exceeding it then raises a runtime error.

    Returns:
        `Fragments` with (height, width) images, row 0 at the top.
    """
    mvp, width, height = _prepare(mesh, model_view, projection, width, height)
    if chunk is not None:
        chunk = _check_size(chunk, "chunk")
    if capacity is not None:
        capacity = _check_size(capacity, "capacity")
    verts, faces = mesh.vertices, mesh.faces
    kw = dict(width=width, height=height, cull_backfaces=bool(cull_backfaces))
    if all(is_concrete(a) for a in (verts, faces, mvp)):
        # Count the chunks on the host (also when called inside someone's jit over other
        # arguments): the capacity is then always sufficient.
        chunks = _CHUNKS if chunk is None else (chunk,)
        counts = _cached_counts(verts, faces, mvp, chunks, kw)
        if chunk is None:
            chunk = min(chunks, key=lambda c: _round_capacity(counts[c]) * c * c)
        need = _round_capacity(counts[chunk])
        capacity = need if capacity is None or capacity < counts[chunk] else capacity
        return _raster(verts, faces, mvp, chunk=chunk, capacity=capacity, **kw)
    if capacity is None:
        raise ValueError(
            "`capacity` (number of chunk slots) must be given when the mesh or matrices are "
            "traced (e.g. under jit over the mesh); size it with count_chunks beforehand"
        )
    frags = _raster(verts, faces, mvp, chunk=chunk or 8, capacity=capacity, **kw)
    return eqx.error_if(frags, frags.n_chunks > capacity,
                        "rasterize: the frame needs more chunk slots than `capacity`; "
                        "raise `capacity` (see diffshade.raster.count_chunks)")
