"""Matplotlib helpers shared by the notebooks, the `diffshade` command and the experiments.

Every function returns a matplotlib `Figure` (or draws into a given `Axes`) and never calls
`plt.show()` or chooses a backend: notebooks show the figure inline, scripts save it with
`diffshade.io.save_figure` (atomically). Images are (H, W), (H, W, 3) or (H, W, 4) arrays with
row 0 at the top, linear values shown clipped to [0, 1]; contour polylines are (k, 2) arrays of
(row, column) coordinates, as `find_contours` returns them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["display", "show_image", "image_grid", "loss_curve", "draw_contours",
           "contour_overlay", "comparison_figure", "mesh_figure"]


def display(image) -> np.ndarray:
    """`image` as a float array ready for `imshow`: RGB(A) clipped to [0, 1], alpha dropped."""
    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 3 and a.shape[-1] == 4:
        a = a[..., :3]
    return np.clip(np.nan_to_num(a), 0.0, 1.0)


def show_image(ax, image, title: str | None = None, *, fontsize: int = 8, **imshow_kwargs):
    """Show one image on `ax` without ticks; returns the AxesImage."""
    a = display(image)
    kw = {"interpolation": "nearest"}
    if a.ndim == 2:
        kw.update(cmap="gray", vmin=0.0, vmax=1.0)
    kw.update(imshow_kwargs)
    im = ax.imshow(a, **kw)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    if title:
        ax.set_title(title, fontsize=fontsize)
    return im


def image_grid(images: Sequence, titles: Sequence[str] | None = None, ncols: int = 3,
               suptitle: str | None = None, *, row_labels: Sequence[str] | None = None,
               size: float = 2.2):
    """A grid of images, `ncols` per row, each with its title; returns the Figure.

    The layout is matplotlib's constrained layout: every title sits in its own space above its
    image, clear of the row above, and the suptitle above them all.
    """
    import matplotlib.pyplot as plt

    images = list(images)
    titles = list(titles) if titles is not None else [None] * len(images)
    ncols = max(1, min(ncols, len(images)))
    nrows = int(np.ceil(len(images) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, (size + 0.35) * nrows
                                                    + (0.3 if suptitle else 0.0)),
                             squeeze=False, layout="constrained")
    for ax in axes.flat:
        ax.axis("off")
    for ax, img, title in zip(axes.flat, images, titles, strict=False):
        ax.axis("on")
        show_image(ax, img, title)
    if row_labels:
        for r, label in enumerate(row_labels):
            axes[r, 0].set_ylabel(label, fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return fig


def loss_curve(history, ax=None, *, label: str | None = None, xlabel: str = "step",
               title: str | None = "loss per step"):
    """Plot a per-step loss on a log axis (running minimum dashed); returns the Figure."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(4.5, 3.2), layout="constrained")
    else:
        fig = ax.figure                   # the caller's figure keeps the caller's layout
    h = np.asarray(history, dtype=np.float64).reshape(-1)
    steps = np.arange(1, h.size + 1)
    positive = np.where(h > 0, h, np.nan)
    (line,) = ax.semilogy(steps, positive, marker="o", ms=3, label=label)
    if h.size:
        ax.semilogy(steps, np.fmin.accumulate(positive), ls="--", lw=1, color=line.get_color(),
                    alpha=0.6)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("loss 0.5 Σ r²")
    if title:
        ax.set_title(title)
    if label:
        ax.legend()
    return fig


def draw_contours(ax, lines, *, color="tab:red", lw: float = 1.0, extent=None, **kwargs):
    """Draw polylines given as (row, column) arrays onto `ax` (which shows the field with
    `imshow`, row 0 at the top). `extent = (x0, x1, y0, y1)` with the field's shape maps the
    indices to coordinates instead; then pass `shape=(rows, cols)`."""
    shape = kwargs.pop("shape", None)
    for i, c in enumerate(lines):
        c = np.asarray(c)
        if c.size == 0:
            continue
        rows, cols = c[:, 0], c[:, 1]
        if extent is not None:
            x0, x1, y0, y1 = extent
            nr, nc = shape
            cols = x0 + cols * (x1 - x0) / max(nc - 1, 1)
            rows = y0 + rows * (y1 - y0) / max(nr - 1, 1)
        ax.plot(cols, rows, color=color, lw=lw, label=kwargs.get("label") if i == 0 else None,
                **{k: v for k, v in kwargs.items() if k != "label"})
    return ax


def contour_overlay(field, lines_per_level: Sequence, levels: Sequence[float], *,
                    background=None, cmap: str = "viridis", title: str | None = None,
                    label: str = "level"):
    """A field (or a given background image, e.g. hill shading) with contour polylines of
    several levels drawn over it, coloured by level, with a colour bar that keys the colours
    to the levels; returns the Figure.

    Args:
        field: (H, W) the contoured field (shown in grey when there is no `background`).
        lines_per_level: one list of (k, 2) polylines per level (`find_contours_multi`).
        levels: the levels, in the order of `lines_per_level`.
        background: (H, W) or (H, W, 3) image shown under the contours instead of `field`.
        cmap: colour map of the levels.
        title: the title (default: how many contours at how many levels).
        label: the colour bar's label (the levels' quantity, e.g. "elevation (m)").
    """
    import matplotlib as mpl
    import matplotlib.pyplot as plt

    f = np.asarray(field, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(6.8, 6.0 * f.shape[0] / max(f.shape[1], 1) + 0.4),
                           layout="constrained")
    if background is None:
        ax.imshow(f, cmap="gray", interpolation="nearest")
    else:
        show_image(ax, background)
    colours = plt.get_cmap(cmap)
    lv = np.asarray(levels, dtype=np.float64)
    lo = float(lv.min()) if lv.size else 0.0
    span = max(float(lv.max()) - lo, 1e-300) if lv.size > 1 else 1.0
    for level, lines in zip(lv, lines_per_level, strict=True):
        colour = colours((level - lo) / span if lv.size > 1 else 0.8)
        draw_contours(ax, lines, color=colour, lw=0.8)
    ax.set_xlim(-0.5, f.shape[1] - 0.5)
    ax.set_ylim(f.shape[0] - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    if lv.size:
        # the key: one colour band per level, the same colours as the lines
        order = np.sort(lv)
        step = float(np.min(np.diff(order))) if lv.size > 1 else 1.0
        edges = np.concatenate([[order[0] - step / 2], (order[1:] + order[:-1]) / 2,
                                [order[-1] + step / 2]])
        band = mpl.colors.ListedColormap([colours((v - lo) / span if lv.size > 1 else 0.8)
                                          for v in order])
        sm = mpl.cm.ScalarMappable(mpl.colors.BoundaryNorm(edges, band.N), band)
        every = max(1, int(np.ceil(lv.size / 12)))          # at most about 12 tick labels
        bar = fig.colorbar(sm, ax=ax, shrink=0.85, pad=0.02, ticks=order[::every],
                           format=mpl.ticker.FormatStrFormatter("%g"))
        bar.set_label(label, fontsize=8)
        bar.ax.tick_params(labelsize=7)
    n = sum(len(x) for x in lines_per_level)
    ax.set_title(title or f"{n} contours at {len(lv)} level(s)", fontsize=9)
    return fig


def comparison_figure(images: Sequence, titles: Sequence[str], history=None, *,
                      suptitle: str | None = None):
    """Images side by side (e.g. start / target / fit), optionally followed by a loss curve."""
    import matplotlib.pyplot as plt

    n = len(images) + (history is not None)
    fig, axes = plt.subplots(1, n, figsize=(3.0 * n, 3.2 + (0.3 if suptitle else 0.0)),
                             squeeze=False, layout="constrained")
    for ax, img, title in zip(axes[0], images, titles, strict=False):
        show_image(ax, img, title, fontsize=9)
    if history is not None:
        loss_curve(history, axes[0, -1])
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return fig


def mesh_figure(vertices, faces, *, title: str | None = None, color=(0.85, 0.55, 0.25),
                light=(0.4, 0.5, 1.0)):
    """A quick matplotlib view of a triangle mesh with Lambert shading per face."""
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    lam = np.clip(n @ (np.asarray(light) / np.linalg.norm(light)), 0.0, 1.0)
    colours = np.clip(0.25 + 0.75 * lam[:, None] * np.asarray(color)[None], 0, 1)
    fig = plt.figure(figsize=(4, 4))
    ax = fig.add_subplot(projection="3d")
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolor="none"))
    lo, hi = v.min(0), v.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    return fig
