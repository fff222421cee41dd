"""The 16 marching-squares cases, the ambiguous saddles, and how often saddle rules disagree.

1. Figure ``cases.png``: all 16 cases as drawn by ``diffshade.marching_squares`` on 2 x 2 fields
   (filled corners are ABOVE the level; arrows show the orientation, below values on the
   left), the saddles 6 and 9 with both interpretations; figure ``unique_cases.png``: the four
   cases that remain up to rotation, reflection and swapping above/below.
2. On real data - the matplotlib Jacksboro fault DEM (contours every 10 m) and a seeded random
   smooth field (Gaussian-filtered white noise, 9 levels) - count the saddle cells and the
   cells where each pair of rules (asymptotic, mean, low, high) joins the crossings
   differently, and how many polylines each rule produces.

Writes ``results/ambiguous_cases.json`` (atomically) and PNGs under ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import cbook  # noqa: E402
from scipy import ndimage  # noqa: E402

from diffshade.io import save_figure, save_json  # noqa: E402
from diffshade.iso import CASE_NAMES, find_contours_multi, marching_squares  # noqa: E402

RULES = ("asymptotic", "mean", "low", "high")


def case_field(case: int, saddle_value: float = 0.0) -> np.ndarray:
    """2 x 2 field of the given case: ABOVE corners +1, below -1 (ul ur / ll lr bits 1 2 4 8).

    ``saddle_value`` shifts all corners so that the bilinear saddle moves above or below."""
    bits = [(case >> k) & 1 for k in range(4)]
    v = np.array([[bits[0], bits[1]], [bits[2], bits[3]]], float) * 2 - 1
    return v + saddle_value


def draw_cell(ax, field, saddle, color="C0", ls="-", label=None):
    segs = marching_squares(jnp.asarray(field), 0.0, saddle=saddle)
    for k, (s, e) in enumerate(segs.to_numpy()):
        # (row, col) -> plot (x = col, y = row), row axis pointing down
        ax.annotate("", xy=(e[1], e[0]), xytext=(s[1], s[0]),
                    arrowprops=dict(arrowstyle="-|>", color=color, lw=1.8, ls=ls,
                                    shrinkA=0, shrinkB=0))
        if label and k == 0:
            ax.plot([], [], color=color, ls=ls, label=label)


def frame(ax, field, title):
    ax.plot([0, 1, 1, 0, 0], [0, 0, 1, 1, 0], color="0.5", lw=0.8)
    for r in (0, 1):
        for c in (0, 1):
            above = field[r, c] >= 0
            ax.plot(c, r, "o", ms=9, mfc="k" if above else "w", mec="k")
    ax.set_xlim(-0.2, 1.2)
    ax.set_ylim(1.2, -0.2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def figure_cases(out: Path):
    fig, axes = plt.subplots(4, 4, figsize=(7.5, 8))
    for case in range(16):
        ax = axes[case // 4, case % 4]
        f = case_field(case)
        frame(ax, f, f"case {case}: {CASE_NAMES[case]}")
        if case in (6, 9):
            draw_cell(ax, f, "low", "C0", "-", "below joined")
            draw_cell(ax, f, "high", "C3", "--", "above joined")
            ax.legend(fontsize=6, loc="lower center", bbox_to_anchor=(0.5, -0.32))
        else:
            draw_cell(ax, f, "asymptotic")
    fig.suptitle("the 16 cases (filled = ABOVE the level, a tie counts as above)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / "cases.png", dpi=72)
    plt.close(fig)

    fig, axes = plt.subplots(1, 5, figsize=(9, 2.4))
    for ax, case, title in zip(axes[:3], (0, 1, 3), ("empty (0, 15)", "corner (x8)",
                                                     "split (x4)"), strict=True):
        frame(ax, case_field(case), title)
        draw_cell(ax, case_field(case), "asymptotic")
    # the saddle, resolved by the asymptotic decider with the saddle value below / above
    for ax, sv, title in ((axes[3], -0.5, "saddle, s < 0: below joined"),
                          (axes[4], +0.5, "saddle, s >= 0: above joined")):
        f = case_field(9) + np.array([[0.0, sv], [sv, 0.0]])
        frame(ax, f, title)
        draw_cell(ax, f, "asymptotic", "C3" if sv > 0 else "C0")
    fig.suptitle("the four distinct cases up to symmetry (saddle: both interpretations)",
                 fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "unique_cases.png", dpi=72)
    plt.close(fig)


_ms = jax.jit(lambda f, lv, rule: marching_squares(f, lv, saddle=rule), static_argnums=2)


def disagreements(field: np.ndarray, levels: np.ndarray):
    f = jnp.asarray(field)
    pair_counts = {f"{a}/{b}": 0 for a, b in itertools.combinations(RULES, 2)}
    saddles = 0
    active = 0
    for lv in levels:
        res = {r: _ms(f, float(lv), r) for r in RULES}
        case = np.asarray(res["low"].case)
        sad = (case == 6) | (case == 9)
        saddles += int(sad.sum())
        active += int(((case > 0) & (case < 15)).sum())
        # slot 0's end points (case 9 keeps its start, case 6 its end across rules)
        ends = {r: np.concatenate([np.asarray(res[r].start)[..., 0, :][sad],
                                   np.asarray(res[r].end)[..., 0, :][sad]], axis=-1)
                for r in RULES}
        for a, b in itertools.combinations(RULES, 2):
            pair_counts[f"{a}/{b}"] += int(np.any(ends[a] != ends[b], axis=-1).sum())
    lines = {r: sum(len(x) for x in find_contours_multi(field, levels, saddle=r, ties="above"))
             for r in RULES}
    return {
        "levels": len(levels),
        "cells_per_level": int(np.prod(np.array(field.shape) - 1)),
        "active_cells": active,
        "saddle_cells": saddles,
        "disagreeing_cells": pair_counts,
        "polylines": lines,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/ambiguous_cases"))
    ap.add_argument("--results", type=Path, default=Path("results/ambiguous_cases.json"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    figure_cases(args.out)

    z = np.asarray(cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"], np.float64)
    dem_levels = np.arange(240.0, z.max(), 10.0)
    rng = np.random.default_rng(args.seed)
    smooth = ndimage.gaussian_filter(rng.normal(size=(512, 512)), 3.0, mode="wrap")
    smooth /= smooth.std()
    smooth_levels = np.linspace(-2, 2, 9)
    white = rng.normal(size=(256, 256))
    res = {
        "rules": list(RULES),
        "note": "disagreeing_cells counts saddle cells (cases 6, 9) where two rules join the "
                "crossings differently, summed over levels; ties count as ABOVE",
        "dem_every_10m": disagreements(z, dem_levels),
        "smooth_random_512_sigma3": disagreements(smooth, smooth_levels),
        "white_noise_256": disagreements(white, np.array([-0.5, 0.0, 0.5])),
        "seed": args.seed,
    }
    res["seconds"] = round(time.perf_counter() - t0, 2)
    save_json(args.results, res)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
