"""Cassini ovals: topology regimes, crossing placement and convergence of marching squares.

f(x, y) = (x^2 + y^2 + a^2)^2 - 4 a^2 x^2 - b^4 at level 0 is the set of points whose distances
to the foci (+-a, 0) multiply to b^2: two ovals for b < a, the lemniscate of Bernoulli for
b = a, one oval for b > a (dented for b < a sqrt 2), and for b much smaller than the grid
spacing no sample is negative, so a finite grid sees no curve at all.

Measured:
1. curve counts per regime and saddle rule (figure ``regimes.png``);
2. midpoint vs linearly interpolated crossings (figure ``crossings.png``);
3. the maximum distance of contour vertices to the exact curve against the grid spacing h,
   for both crossings, and the fitted convergence orders (expected ~1 midpoint, ~2 linear;
   figure ``convergence.png``).  The distance of a vertex p is |p - q|, q the foot reached by
   Newton steps q <- q - f(q) grad f / |grad f|^2 (converged to 1e-14).

Writes ``results/cassini.json`` (atomically) and PNGs under ``--out`` (default out/cassini).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from diffshade.io import save_figure, save_json  # noqa: E402
from diffshade.iso import find_contours  # noqa: E402

L = 2.0  # domain [-L, L]^2
RULES = ("asymptotic", "mean", "low", "high")


def cassini(x, y, a, b):
    return (x**2 + y**2 + a**2) ** 2 - 4 * a**2 * x**2 - b**4


def grad(x, y, a, b):
    s = x**2 + y**2 + a**2
    return 4 * x * s - 8 * a**2 * x, 4 * y * s


def grid(n, a, b, shift=(0.0, 0.0)):
    """Samples on an n x n grid over [-L, L]^2: column j at x = -L + (j + sx) h, row i at
    y = L - (i + sy) h (``shift`` = (sx, sy) in cells moves the grid against the curve)."""
    h = 2 * L / (n - 1)
    x = -L + h * (np.arange(n) + shift[0])
    y = L - h * (np.arange(n) + shift[1])
    X, Y = np.meshgrid(x, y, indexing="xy")
    return cassini(X, Y, a, b), h


def to_xy(rc, h):
    return -L + h * rc[:, 1], L - h * rc[:, 0]


def distance_to_curve(x, y, a, b, steps=30):
    """|p - q| with q the Newton foot of p on f = 0 (gradient-direction steps)."""
    qx, qy = x.copy(), y.copy()
    for _ in range(steps):
        f = cassini(qx, qy, a, b)
        gx, gy = grad(qx, qy, a, b)
        g2 = gx * gx + gy * gy
        step = np.where(g2 > 0, f / np.where(g2 > 0, g2, 1.0), 0.0)
        qx, qy = qx - step * gx, qy - step * gy
        if np.max(np.abs(f)) < 1e-14:
            break
    return np.hypot(qx - x, qy - y), np.abs(cassini(qx, qy, a, b)).max()


def fit_order(h, err):
    p = np.polyfit(np.log(h), np.log(err), 1)
    return float(p[0])


def regimes(out: Path, n: int):
    a = 1.0
    cases = [("b = 0.02 (b << h)", 0.02), ("b = 0.8 < a", 0.8), ("b = a (lemniscate)", 1.0),
             ("b = 1.2 > a", 1.2), ("b = 1.6 > a sqrt 2", 1.6)]
    counts = {}
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3.4))
    for ax, (title, b) in zip(axes, cases, strict=True):
        f, h = grid(n, a, b)
        counts[title] = {}
        for rule in RULES:
            lines = find_contours(f, 0.0, saddle=rule)
            counts[title][rule] = {
                "curves": len(lines),
                "closed": int(sum(np.array_equal(ln[0], ln[-1]) for ln in lines)),
            }
        lines = find_contours(f, 0.0, saddle="asymptotic")
        vmax = np.abs(f).max() ** 0.5
        ax.imshow(np.sign(f) * np.abs(f) ** 0.5, extent=(-L, L, -L, L), cmap="RdBu_r",
                  vmin=-vmax, vmax=vmax)
        for ln in lines:
            x, y = to_xy(ln, h)
            ax.plot(x, y, "k-", lw=1.2)
        ax.plot([-a, a], [0, 0], "k+", ms=6)
        ax.set_title(f"{title}\n{len(lines)} curve(s)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"Cassini ovals at level 0, a = 1, {n} x {n} grid (asymptotic decider)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / "regimes.png", dpi=72)
    plt.close(fig)
    # the lemniscate's pinch is a saddle of f exactly at the level: which of 1 or 2 curves a
    # grid sees depends on where the pinch falls; tiny ovals vanish between samples
    grid_dep = []
    for m in (200, 201):
        for shift in ((0.0, 0.0), (0.3, 0.1), (0.25, 0.45)):
            row = {"n": m, "shift_cells": list(shift)}
            for label, b in (("lemniscate_b=a", 1.0), ("b=0.02", 0.02)):
                f, _ = grid(m, a, b, shift)
                row[label] = {r: len(find_contours(f, 0.0, saddle=r)) for r in RULES}
            grid_dep.append(row)
    return counts, grid_dep


def crossings(out: Path):
    a, b, n = 1.0, 1.2, 13
    f, h = grid(n, a, b)
    fig, ax = plt.subplots(figsize=(5, 5))
    t = np.linspace(0, 2 * np.pi, 2000)
    # exact curve, polar form: r^2 = a^2 cos 2t + sqrt(b^4 - a^4 sin^2 2t)
    r = np.sqrt(a**2 * np.cos(2 * t) + np.sqrt(b**4 - a**4 * np.sin(2 * t) ** 2))
    ax.plot(r * np.cos(t), r * np.sin(t), color="0.6", lw=3, label="exact")
    for interp, style in (("midpoint", "C3o-"), ("linear", "C0s-")):
        for ln in find_contours(f, 0.0, interpolation=interp, saddle="asymptotic"):
            x, y = to_xy(ln, h)
            ax.plot(x, y, style, ms=3, lw=1, label=interp)
    gx = -L + h * np.arange(n)
    for v in gx:
        ax.axhline(v, color="0.9", lw=0.5, zorder=0)
        ax.axvline(v, color="0.9", lw=0.5, zorder=0)
    ax.set_xlim(-L, L)
    ax.set_ylim(-L, L)
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"crossings on a {n} x {n} grid (a = 1, b = 1.2)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / "crossings.png", dpi=90)
    plt.close(fig)


def convergence(out: Path, sizes):
    rows = []
    for a, b in ((1.0, 1.2), (1.0, 0.9)):
        for interp in ("midpoint", "linear"):
            hs, errs = [], []
            for n in sizes:
                f, h = grid(n, a, b)
                lines = find_contours(f, 0.0, interpolation=interp, saddle="asymptotic")
                pts = np.concatenate(lines)
                x, y = to_xy(pts, h)
                d, resid = distance_to_curve(x, y, a, b)
                hs.append(h)
                errs.append(float(d.max()))
                rows.append({"a": a, "b": b, "interpolation": interp, "n": int(n), "h": h,
                             "max_distance": float(d.max()), "mean_distance": float(d.mean()),
                             "curves": len(lines), "foot_residual": float(resid)})
    out_orders = {}
    fig, ax = plt.subplots(figsize=(5, 4))
    for key in sorted({(r["a"], r["b"], r["interpolation"]) for r in rows}):
        sel = [r for r in rows if (r["a"], r["b"], r["interpolation"]) == key]
        h = np.array([r["h"] for r in sel])
        e = np.array([r["max_distance"] for r in sel])
        fine = slice(2, None)  # the coarsest grids are outside the asymptotic range
        order = fit_order(h[fine], e[fine])
        out_orders[f"a={key[0]},b={key[1]},{key[2]}"] = order
        ax.loglog(h, e, "o-" if key[2] == "linear" else "s--",
                  label=f"b={key[1]} {key[2]}: order {order:.2f}")
    ax.set_xlabel("grid spacing h")
    ax.set_ylabel("max distance of vertices to the curve")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    save_figure(fig, out / "convergence.png", dpi=90)
    plt.close(fig)
    return rows, out_orders


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/cassini"))
    ap.add_argument("--results", type=Path, default=Path("results/cassini.json"))
    ap.add_argument("--seed", type=int, default=0, help="unused: the experiment is deterministic")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    counts, grid_dep = regimes(args.out, 200)
    crossings(args.out)
    sizes = [17, 33, 65, 129, 257, 513, 1025, 2049]
    rows, orders = convergence(args.out, sizes)
    res = {
        "description": "Cassini ovals f = (x^2+y^2+a^2)^2 - 4a^2x^2 - b^4 at level 0 on "
                       "[-2, 2]^2; max distance of find_contours vertices to the exact curve",
        "grid_sizes": sizes,
        "orders": orders,
        "order_midpoint_mean": float(np.mean([v for k, v in orders.items() if "midpoint" in k])),
        "order_linear_mean": float(np.mean([v for k, v in orders.items() if "linear" in k])),
        "regimes_200": counts,
        "grid_dependence": grid_dep,
        "convergence": rows,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    save_json(args.results, res)
    summary = {k: v["asymptotic"] for k, v in counts.items()}
    print(json.dumps({"orders": orders, "regimes_200": summary}, indent=1))


if __name__ == "__main__":
    main()
