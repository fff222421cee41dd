"""Rendering in tiles: images larger than the working memory, bit for bit the same frame.

`render_tiled(...)` (and `render(..., tile=N)`) cuts the image into `tile x tile` windows. Each
tile is rasterized as a region of the whole frame (`rasterize(..., offset=(row0, col0),
shape=(rows, cols))`): the frame's own projection, viewport and snapped window coordinates, and
every per-pixel quantity (edge functions, depth, perspective-correct barycentrics) computed from
the pixel's position in the frame with the same floating-point operations as the untiled frame.
The shading of a pixel depends only on its fragment and on the per-vertex (or per-face) tables,
which every tile computes from the same mesh and matrices. Tiles are therefore bit-identical to
the same pixels of `render` of the whole frame: coverage, depth and colour, in float32 and
float64, in every shading mode (`tests/test_tiles.py` checks it with `np.array_equal`).

All tiles share one shape (edge tiles are padded past the frame, those pixels are empty and
cropped), one chunk size and one slot capacity (the largest any tile needs), and the offset is a
traced argument: one compiled rasterizer and one compiled shader for the whole frame. The
rasterizer's per-pixel buffers and slots scale with the tile, not with the image, and the
per-triangle tables with the mesh. Each finished tile is copied to the host (`out`, or handed to
`on_tile`), so the working set stays bounded whatever the image size.

Memory (float32, one host, peak resident set of a fresh process, `benchmarks/bench_render.py
--tiled-memory`): the process baseline (JAX, compiled code) plus a term in the tile size plus
the mesh tables; it does not grow with the image when the output goes to a memory-mapped file
(`out=np.memmap(...)`) or to `on_tile`; with the default `out=None` the (H, W, 4) host array
itself (16 bytes per pixel in float32) comes on top.

`render_tiled` is a host loop: it runs on concrete inputs only and raises under a JAX trace
(jit, grad, vmap). `render(..., tile=N)` under a trace renders the frame whole instead (the same
values; the memory bound then does not apply).

G-buffer scenes are shaded per pixel, so their tiles are plain slices of the G-buffer.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import jax
import numpy as np

from ..geometry.mesh import Mesh
from .gbuffer import GBuffer
from .rasterizer import (
    CHUNK_SIZES,
    best_chunk,
    padded_mesh,
    prepare_clip,
    queue_counts,
    raster_region,
    round_capacity,
    under_trace,
)
from .renderer import RenderOptions, antialias_edges, shade_fragments
from .scene import Scene, render_scene, scene_mesh

__all__ = ["render_tiled", "tile_grid"]


def tile_grid(width: int, height: int, tile: int) -> Iterator[tuple[int, int, int, int]]:
    """(row0, col0, rows, cols) of each tile, row-major from the top-left; edge tiles are cut."""
    for r0 in range(0, height, tile):
        for c0 in range(0, width, tile):
            yield r0, c0, min(tile, height - r0), min(tile, width - c0)


def check_tile(tile) -> int:
    if isinstance(tile, bool) or not isinstance(tile, int | np.integer) or tile < 1:
        raise ValueError(f"`tile` must be a positive integer number of pixels, got {tile!r}")
    return int(tile)


def is_traced(*trees) -> bool:
    """True under a JAX trace (jit, vmap) or when a leaf of `trees` is a tracer (grad)."""
    return under_trace() or any(isinstance(leaf, jax.core.Tracer)
                                 for leaf in jax.tree_util.tree_leaves(trees))


def _option_overrides(kwargs: dict) -> dict:
    names = set(RenderOptions().to_dict())
    return {k: kwargs[k] for k in kwargs if k in names}


def render_tiled(scene_or_mesh, lights=None, material=None, *, model_view=None,
                 projection=None, width: int | None = None, height: int | None = None,
                 tile: int = 512, out: np.ndarray | None = None,
                 on_tile: Callable[[int, int, np.ndarray], None] | None = None,
                 pad_tiles: bool = True, **render_kwargs) -> np.ndarray | None:
    """Render like `diffshade.render`, one `tile x tile` window at a time, bit-identical to it.

    Args:
        scene_or_mesh: a `Scene` (mesh or G-buffer), or a `Mesh` with `lights`, `material`,
            `model_view`, `projection`, `width`, `height` as in `render`'s keyword form.
        tile: tile side in pixels (a positive integer).
        out: optional writable (height, width, 4) array (e.g. `np.memmap`) that receives the
            image; default a new NumPy array of the render's dtype.
        on_tile: optional `f(row0, col0, rgba)` called with each finished tile (a NumPy array
            of its own size) instead of assembling an image; then None is returned.
        pad_tiles: render edge tiles at the full tile size and crop them (one compiled shape
            for every tile, the default); False renders them at their own size (a compiled
            rasterizer and shader per edge-tile shape; the pixels are the same).
        **render_kwargs: passed on to `render` (options such as `shading=`, `background=`;
            `capacity` is ignored: each tile's slots are counted).

    Returns:
        The (height, width, 4) image (`out` when given), row 0 at the top, equal bit for bit to
        `np.asarray(render(...))` of the whole frame; None with `on_tile`. Concrete inputs only:
        raises a TypeError under a JAX trace (use `render(..., tile=)` there).
    """
    tile = check_tile(tile)
    if is_traced(scene_or_mesh, lights, material, model_view, projection, render_kwargs):
        raise TypeError("`render_tiled` is a host loop over tiles and cannot run under a JAX "
                        "trace (jit, grad, vmap); call `render` (with or without `tile=`, which "
                        "renders the frame whole under a trace) instead")
    if isinstance(scene_or_mesh, Scene):
        if lights is not None or material is not None:
            raise TypeError("`render_tiled(scene)` takes no `lights` or `material`")
        scene = scene_or_mesh
        overrides = _option_overrides(render_kwargs)
        unknown = sorted(set(render_kwargs) - set(overrides))
        if unknown:
            raise TypeError(f"`render_tiled(scene)` takes render options only, got {unknown}")
        if overrides:
            scene = scene.replace(**overrides)
        h, w = scene.size
        _check_out(out, on_tile, h, w)
        if scene.has_gbuffer:
            def draw(r0, c0, th, tw):
                g = scene.geometry
                sub = GBuffer(points=g.points[r0:r0 + th, c0:c0 + tw],
                              normals=g.normals[r0:r0 + th, c0:c0 + tw],
                              mask=g.mask[r0:r0 + th, c0:c0 + tw])
                return render_scene(scene.replace(geometry=sub))
            return _assemble(draw, h, w, tile, False, out, on_tile)
        cam = scene.camera
        # every object posed, one mesh: the tiles rasterize what rasterize_scene does
        mesh, mv, proj = scene_mesh(scene)[0], cam.view_matrix, cam.projection
        cull, aa = scene.options.cull_backfaces, scene.options.antialias
        plain = scene.replace(antialias=False) if aa else scene

        def shade_tile(frags):
            return render_scene(plain, fragments=frags)
    elif isinstance(scene_or_mesh, Mesh):
        missing = [n for n, v in (("lights", lights), ("material", material),
                                  ("model_view", model_view), ("projection", projection),
                                  ("width", width), ("height", height)) if v is None]
        if missing:
            raise TypeError(f"`render_tiled` of a mesh needs {missing} (or pass a Scene)")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
        h, w = int(height), int(width)
        mesh, mv, proj = scene_or_mesh, model_view, projection
        kwargs = dict(render_kwargs)
        kwargs.pop("capacity", None)
        overrides = _option_overrides(kwargs)
        for k in overrides:
            del kwargs[k]
        opts = RenderOptions.build(kwargs.pop("options", None), overrides)
        cull, aa = opts.cull_backfaces, opts.antialias
        _check_out(out, on_tile, h, w)

        def shade_tile(frags):
            return shade_fragments(frags, mesh, lights, material, model_view=mv, options=opts,
                                   **kwargs)
    else:
        raise TypeError(f"`render_tiled` takes a Scene or a Mesh, got "
                        f"{type(scene_or_mesh).__name__}")

    # The whole frame's clip transform, exactly as `rasterize` builds it.
    mvp, w, h = prepare_clip(mesh, mv, proj, w, h)
    padded = padded_mesh(mesh.vertices, mesh.faces)
    grid = list(tile_grid(w, h, tile))
    shapes = {(r0, c0): ((min(tile, h), min(tile, w)) if pad_tiles else (th, tw))
              for r0, c0, th, tw in grid}
    # Antialiasing blends pairs of neighbouring pixels with the colours of the pixels beyond
    # them: each tile is drawn with a two-pixel halo (its window starts two rows and columns
    # earlier where the frame allows) and cropped.
    halo = 2 if aa else 0

    def window(r0, c0, rows, cols):
        start = (max(r0 - halo, 0), max(c0 - halo, 0))
        return start, (rows + 2 * halo, cols + 2 * halo)

    def static(rows, cols):
        return dict(width=w, height=h, cull_backfaces=bool(cull), rows=rows, cols=cols)

    # One chunk size and one capacity for every tile (the largest need): one compiled
    # rasterizer and one compiled shader for the whole frame. The counts are queued first and
    # read back together (one wait, not one per tile).
    windows = [window(r0, c0, *shapes[(r0, c0)]) for r0, c0, _, _ in grid]
    pending = [queue_counts(padded, mvp, np.asarray(start, np.int32), static(*shape))
               for start, shape in windows]
    counts = np.max(np.stack([np.asarray(c) for c in pending]), axis=0)
    need = dict(zip(CHUNK_SIZES, counts.tolist(), strict=True))
    chunk = best_chunk(need)
    capacity = round_capacity(need[chunk])

    def draw(r0, c0, rows, cols):
        start, (wr, wc) = window(r0, c0, rows, cols)
        frags = raster_region(mesh, mvp, start, chunk=chunk, capacity=capacity,
                               kw=static(wr, wc))
        rgba = shade_tile(frags)
        if int(frags.n_chunks) > capacity:       # cannot happen: the capacity was counted
            raise RuntimeError("render_tiled: a tile needs more slots than were counted")
        if aa:
            rgba = antialias_edges(rgba, frags, mesh, mv, proj, w, h, offset=start)
            dr, dc = r0 - start[0], c0 - start[1]
            rgba = rgba[dr:dr + rows, dc:dc + cols]
        return rgba

    return _assemble(draw, h, w, tile, pad_tiles, out, on_tile)


def _check_out(out, on_tile, h, w):
    if out is not None and on_tile is not None:
        raise TypeError("give `out` or `on_tile`, not both")
    if out is not None and tuple(out.shape) != (h, w, 4):
        raise ValueError(f"`out` must have shape (height, width, 4) = {(h, w, 4)}, got "
                         f"{tuple(out.shape)}")


def _assemble(draw, h, w, tile, pad, out, on_tile):
    _check_out(out, on_tile, h, w)
    image = out
    for r0, c0, th, tw in tile_grid(w, h, tile):
        full = (min(tile, h), min(tile, w)) if pad else (th, tw)
        rgba = np.asarray(draw(r0, c0, *full))[:th, :tw]
        if on_tile is not None:
            on_tile(r0, c0, rgba)
            continue
        if image is None:
            image = np.empty((h, w, 4), rgba.dtype)
        image[r0:r0 + th, c0:c0 + tw] = rgba
    return image
