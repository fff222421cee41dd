"""Contour map of a real terrain over diffshade's own hill shading.

Data: the Jacksboro fault DEM shipped with matplotlib (344 x 403 int16 elevations in metres,
3 arc-second spacing, converted to metres here).  Measured:

1. contours every 20 m with ``find_contours_multi`` (one call for all levels); the polylines
   equal scikit-image's level by level (the default ``ties="below"``: the DEM is integer-valued,
   so integer levels hit samples exactly; the count of levels where ``ties="above"``, the
   convention of ``marching_squares``, differs is reported), and the time against
   scikit-image (a loop) and contourpy (``multi_lines``) in the same run;
2. hill shading with ``diffshade.shade`` (a directional light, Lambert only, viewer along +z)
   against ``matplotlib.colors.LightSource.hillshade``: where the two models coincide (pure
   diffuse, no ambient, no slope facing away from the sun) they must agree to ~1e-6 after
   matplotlib's min-max stretch; with 3x exaggeration OpenGL's max(n.l, 0) clamps shadowed
   slopes, which matplotlib does not, and the difference is reported.

Writes ``results/terrain_contours.json`` (atomically) and PNGs under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import contourpy  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import skimage.measure  # noqa: E402
from matplotlib import cbook  # noqa: E402
from matplotlib.colors import LightSource  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.io import save_figure, save_json  # noqa: E402
from diffshade.iso import find_contours_multi  # noqa: E402
from diffshade.shading.terrain import sun_direction, terrain_normals  # noqa: E402
from diffshade.timing import median_ms  # noqa: E402


def load_dem():
    d = cbook.get_sample_data("jacksboro_fault_dem.npz")
    z = np.asarray(d["elevation"], np.float64)
    lat = np.radians(0.5 * (float(d["ymin"]) + float(d["ymax"])))
    dx = float(d["dx"]) * 111320.0 * np.cos(lat)  # metres per column
    dy = float(d["dy"]) * 110574.0  # metres per row
    return z, dx, dy


def lambert(normals, direction, ambient=0.0, diffuse=1.0):
    light = ds.DirectionalLight(direction=tuple(float(v) for v in direction),
                                ambient=(ambient,) * 3, diffuse=(diffuse,) * 3,
                                specular=(0.0,) * 3)
    mat = ds.Material(ambient=(1.0,) * 3, diffuse=(1.0,) * 3, specular=(0.0,) * 3,
                      emission=(0.0,) * 3, shininess=1.0)
    rgb = ds.shade(jnp.zeros(normals.shape), normals, [light], mat, model="blinn",
                   global_ambient=0.0, local_viewer=False)
    return np.asarray(rgb)


def stretch(x):
    return (x - x.min()) / (x.max() - x.min())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/terrain_contours"))
    ap.add_argument("--results", type=Path, default=Path("results/terrain_contours.json"))
    ap.add_argument("--seed", type=int, default=0, help="unused (deterministic)")
    ap.add_argument("--step", type=float, default=20.0, help="contour interval in metres")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    z, dx, dy = load_dem()
    levels = np.arange(np.ceil(z.min() / args.step) * args.step, z.max(), args.step)

    # 1. contours ---------------------------------------------------------------------------
    lines = find_contours_multi(z, levels, ties="above")
    below = find_contours_multi(z, levels)
    sk = [skimage.measure.find_contours(z, lv) for lv in levels]

    def same(a, b):
        return len(a) == len(b) and all(
            x.shape == y.shape and np.abs(x - y).max() <= 1e-9 for x, y in zip(a, b, strict=True))

    equal_below = sum(same(a, b) for a, b in zip(below, sk, strict=True))
    equal_above = sum(same(a, b) for a, b in zip(lines, sk, strict=True))
    t_ds = median_ms(lambda: find_contours_multi(z, levels))
    t_sk = median_ms(lambda: [skimage.measure.find_contours(z, lv) for lv in levels])
    t_cp = median_ms(lambda: contourpy.contour_generator(z=z).multi_lines(levels))
    n_lines = sum(len(ls) for ls in lines)
    n_closed = sum(int(np.array_equal(c[0], c[-1])) for ls in lines for c in ls)
    n_pts = sum(len(c) for ls in lines for c in ls)

    # 2. hill shading -----------------------------------------------------------------------
    az, alt = 315.0, 45.0
    direction = sun_direction(az, alt)
    ls = LightSource(azdeg=az, altdeg=alt)
    cmp = {}
    for ve in (1.0, 3.0):
        n = terrain_normals(z, dx=dx, dy=dy, vert_exag=ve)
        ndotl = np.asarray(n @ jnp.asarray(direction))
        ours = lambert(n, direction)[..., 0]
        ref = ls.hillshade(z, vert_exag=ve, dx=dx, dy=dy)
        cmp[f"vert_exag={ve:g}"] = {
            "max_abs_diff_after_stretch": float(np.abs(stretch(ours) - ref).max()),
            "fraction_facing_away": float(np.mean(ndotl < 0)),
            "max_abs_diff_unclamped_ndotl_vs_shade": float(
                np.abs(np.maximum(ndotl, 0) - ours).max()),
        }
    n = terrain_normals(z, dx=dx, dy=dy, vert_exag=2.0)
    shade_img = lambert(n, direction, ambient=0.3, diffuse=0.7)[..., 0]

    # figures -------------------------------------------------------------------------------
    H, W = z.shape
    extent = (-0.5, W - 0.5, H - 0.5, -0.5)
    fig_levels = np.arange(250.0, z.max(), 50.0)  # sparser than the measured set, for reading
    fig_lines = find_contours_multi(z, fig_levels)
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    ax.imshow(np.clip(shade_img, 0, 1), cmap="gray", vmin=0, vmax=1, extent=extent)
    cmap = plt.get_cmap("viridis")
    for lv, ls_ in zip(fig_levels, fig_lines, strict=True):
        index = abs(lv % 250) < 1e-9
        col = cmap((lv - fig_levels[0]) / (fig_levels[-1] - fig_levels[0]))
        for c in ls_:
            ax.plot(c[:, 1], c[:, 0], color=col, lw=1.0 if index else 0.45)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_title("Jacksboro fault DEM: contours every 50 m over diffshade.shade hill shading",
                 fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    save_figure(fig, args.out / "terrain_contours.png", dpi=64)
    plt.close(fig)

    n1 = terrain_normals(z, dx=dx, dy=dy, vert_exag=1.0)
    ours = stretch(lambert(n1, direction)[..., 0])
    ref = ls.hillshade(z, vert_exag=1.0, dx=dx, dy=dy)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    for a_, img, title in ((axes[0], ours, "diffshade.shade (Lambert)"),
                           (axes[1], ref, "matplotlib LightSource.hillshade")):
        a_.imshow(img, cmap="gray")
        a_.set_title(title, fontsize=9)
    im = axes[2].imshow(ours - ref, cmap="RdBu_r")
    axes[2].set_title(f"difference (max {np.abs(ours - ref).max():.1e})", fontsize=9)
    fig.colorbar(im, ax=axes[2], fraction=0.04)
    for a_ in axes:
        a_.set_xticks([])
        a_.set_yticks([])
    fig.tight_layout()
    save_figure(fig, args.out / "hillshade_vs_matplotlib.png", dpi=64)
    plt.close(fig)

    res = {
        "data": "matplotlib sample jacksboro_fault_dem.npz",
        "shape": list(z.shape),
        "spacing_m": {"dx": dx, "dy": dy},
        "levels": {"first": float(levels[0]), "last": float(levels[-1]), "step": args.step,
                   "count": len(levels)},
        "lines": n_lines,
        "closed_lines": n_closed,
        "vertices": n_pts,
        "levels_equal_to_skimage_ties_below": f"{equal_below}/{len(levels)}",
        "levels_equal_to_skimage_ties_above": f"{equal_above}/{len(levels)}",
        "time_ms": {"diffshade_find_contours_multi": t_ds, "skimage_loop": t_sk,
                    "contourpy_multi_lines": t_cp},
        "hillshade": {"azimuth": az, "altitude": alt, **cmp},
        "seconds": round(time.perf_counter() - t_start, 2),
    }
    save_json(args.results, res)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
