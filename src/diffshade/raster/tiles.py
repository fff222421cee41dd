"""Rendering in tiles: images larger than the working memory, pixel for pixel the same frame.

`render_tiled(...)` cuts the image into `tile x tile` windows and renders each one with its own
sub-window projection P_t = S_t @ P, where S_t maps the tile's part of normalized device
coordinates onto [-1, 1]^2 (x' = a x + b in NDC, i.e. window coordinates shifted by the tile's
origin); depth and w are untouched. The rasterizer then sees a small frame: its per-pixel
buffers and fragment chunks scale with the tile, not with the image, and the per-triangle
tables with the mesh. Each finished tile is copied to the host (`out`, or handed to
`on_tile`), so the device working set stays bounded whatever the image size.

Equality with the untiled frame. Depth and w are bit-identical (the z and w rows of the
projection do not change), the coverage test runs on window coordinates snapped to 1/256 pixel,
which are the untiled ones shifted by an integer, and the interpolation weights are computed from
the same vertices in a translated window. What may differ is the last bits of the window
coordinates (the tile's matrix is another product of floats): colours agree to a few ulps of the
rendering dtype, and a pixel centre that lies within rounding of a triangle edge may (very
rarely) change owner between two triangles sharing that edge. `tests/test_tiles.py` measures both
at sizes where the untiled frame fits.

Memory (float32, one host, measured by `benchmarks/bench_scale.py` in a subprocess): the peak
resident memory is the process baseline (JAX, compiled code) plus a term in the tile size
(about 0.5 KiB per tile pixel for Gouraud shading) plus the mesh tables, and does not grow with
the image when the output goes to a memory-mapped file (`out=np.memmap(...)`) or to `on_tile`;
with the default `out=None` the (H, W, 4) host array itself (16 bytes per pixel) comes on top.

G-buffer scenes are shaded per pixel, so their tiles are plain slices of the G-buffer.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from ..geometry.mesh import Mesh
from .camera import Camera
from .gbuffer import GBuffer
from .rasterizer import count_chunks, rasterize
from .renderer import render
from .scene import Scene

__all__ = ["render_tiled", "tile_grid", "subwindow_projection"]


def tile_grid(width: int, height: int, tile: int) -> Iterator[tuple[int, int, int, int]]:
    """(row0, col0, rows, cols) of each tile, row-major from the top-left; edge tiles are cut."""
    for r0 in range(0, height, tile):
        for c0 in range(0, width, tile):
            yield r0, c0, min(tile, height - r0), min(tile, width - c0)


def subwindow_projection(projection, width: int, height: int, row0: int, col0: int,
                         tile_width: int, tile_height: int) -> np.ndarray:
    """The (4, 4) projection that renders the window of `tile_width x tile_height` pixels whose
    top-left pixel is (row0, col0) of the `width x height` image of `projection` (float64)."""
    p = np.asarray(projection, dtype=np.float64)
    x0 = float(col0)
    y0 = float(height - row0 - tile_height)          # GL window y of the tile's bottom row
    s = np.eye(4)
    s[0, 0] = width / tile_width
    s[0, 3] = (width - 2.0 * x0) / tile_width - 1.0
    s[1, 1] = height / tile_height
    s[1, 3] = (height - 2.0 * y0) / tile_height - 1.0
    return s @ p


def _check_tile(tile) -> int:
    if isinstance(tile, bool) or not isinstance(tile, int | np.integer) or tile < 1:
        raise ValueError(f"`tile` must be a positive integer number of pixels, got {tile!r}")
    return int(tile)


def render_tiled(scene_or_mesh, lights=None, material=None, *, model_view=None,
                 projection=None, width: int | None = None, height: int | None = None,
                 tile: int = 512, out: np.ndarray | None = None,
                 on_tile: Callable[[int, int, np.ndarray], None] | None = None,
                 pad_tiles: bool = True, **render_kwargs) -> np.ndarray | None:
    """Render like `diffshade.render`, one `tile x tile` window at a time.

    Args:
        scene_or_mesh: a `Scene` (mesh or G-buffer), or a `Mesh` with `lights`, `material`,
            `model_view`, `projection`, `width`, `height` as in `render`'s keyword form.
        tile: tile side in pixels.
        out: optional writable (height, width, 4) array (e.g. `np.memmap`) that receives the
            image; default a new float NumPy array.
        on_tile: optional `f(row0, col0, rgba)` called with each finished tile (a NumPy array
            of its own size) instead of assembling an image; then None is returned.
        pad_tiles: render edge tiles at the full tile size and crop them (one compiled shape
            for every tile); False renders them at their own size.
        **render_kwargs: passed on to `render` (options such as `shading=`, `background=`).

    Returns:
        The (height, width, 4) image (`out` when given), row 0 at the top; None with `on_tile`.
    """
    tile = _check_tile(tile)
    if isinstance(scene_or_mesh, Scene):
        if lights is not None or material is not None:
            raise TypeError("`render_tiled(scene)` takes no `lights` or `material`")
        scene = scene_or_mesh
        h, w = scene.size
        if isinstance(scene.geometry, GBuffer):
            def draw(r0, c0, th, tw):
                g = scene.geometry
                sub = GBuffer(points=g.points[r0:r0 + th, c0:c0 + tw],
                              normals=g.normals[r0:r0 + th, c0:c0 + tw],
                              mask=g.mask[r0:r0 + th, c0:c0 + tw])
                return render(scene.replace(geometry=sub), **render_kwargs)
            return _assemble(draw, h, w, tile, False, out, on_tile)
        cam = scene.camera
        mesh, mv, proj = scene.geometry, np.asarray(cam.model_view), cam.projection
        cull = scene.options.cull_backfaces
        if "cull_backfaces" in render_kwargs:
            cull = bool(render_kwargs["cull_backfaces"])

        def shade_tile(frags, pt, th, tw):
            sub = Camera(cam.model_view, pt, tw, th)
            return render(scene.replace(camera=sub), fragments=frags, **render_kwargs)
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
        mesh = scene_or_mesh
        proj = np.asarray(projection, dtype=np.float64)
        if proj.shape != (4, 4):
            raise ValueError(f"`projection` must be a 4x4 matrix, got shape {proj.shape}")
        mv = np.asarray(model_view, dtype=np.float64)
        if mv.shape != (4, 4):
            raise ValueError(f"`model_view` must be a 4x4 matrix, got shape {mv.shape}")
        opts = render_kwargs.get("options")
        cull = bool(render_kwargs.get("cull_backfaces",
                                      opts.cull_backfaces if opts is not None else False))

        def shade_tile(frags, pt, th, tw):
            return render(mesh, lights, material, model_view=mv, projection=pt, width=tw,
                          height=th, fragments=frags, **render_kwargs)
    else:
        raise TypeError(f"`render_tiled` takes a Scene or a Mesh, got "
                        f"{type(scene_or_mesh).__name__}")
    _check_out(out, on_tile, h, w)

    # One chunk size and one capacity for every tile (the largest need): one compiled
    # rasterizer and one compiled shader for the whole frame.
    windows = []
    for r0, c0, th, tw in tile_grid(w, h, tile):
        fh, fw = ((min(tile, h), min(tile, w)) if pad_tiles else (th, tw))
        pt = subwindow_projection(proj, w, h, r0, c0, fw, fh)
        counts = count_chunks(mesh, model_view=mv, projection=pt, width=fw, height=fh,
                              cull_backfaces=cull)
        windows.append((r0, c0, fh, fw, pt, counts))
    need = {c: max(wd[5][c] for wd in windows) for c in windows[0][5]}
    chunk = min(need, key=lambda c: _round_capacity(need[c]) * c * c)
    capacity = _round_capacity(need[chunk])
    specs = {(r0, c0): (fh, fw, pt) for r0, c0, fh, fw, pt, _ in windows}

    def draw(r0, c0, _th, _tw):
        fh, fw, pt = specs[(r0, c0)]
        frags = rasterize(mesh, model_view=mv, projection=pt, width=fw, height=fh,
                          cull_backfaces=cull, chunk=chunk, capacity=capacity)
        return shade_tile(frags, pt, fh, fw)

    return _assemble(draw, h, w, tile, pad_tiles, out, on_tile)


def _round_capacity(n: int) -> int:
    """Round up to 2^k times 1, 1.25, 1.5 or 1.75 (at least 64), as the rasterizer does."""
    n = max(int(n), 64)
    k = 1 << (n.bit_length() - 3)
    return -(-n // k) * k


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
