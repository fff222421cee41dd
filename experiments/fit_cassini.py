"""Fit a Cassini oval's (a, b) and level to a target contour through differentiable marching
squares.

f(x, y) = (x^2 + y^2 + a^2)^2 - 4 a^2 x^2 - b^4; the contour f = level is the target. Target
points are EXACT points of the true curve (polar form r^2 = a^2 cos 2t + sqrt(a^4 cos^2 2t + b^4
+ level - a^4), for the one-oval regime), not produced by the code under test.

Losses (both minimised by Levenberg-Marquardt through `fit`, with render_fn returning the residual
vector and a zero target):
* "implicit": residual (f(p_i) - level) / |grad f(p_i)| at the target points (the Sampson, first-
  order geometric distance); no contouring at all; exact for noise-free points.
* "chamfer": the current contour is `marching_squares(field(a, b), level)` on an N x N grid
  (static shapes: every cell's two slots, with a validity mask). Residuals: for each target point
  the distance to the nearest valid segment, and for each valid segment's midpoint the distance
  to the nearest segment of the target polyline (0 for empty slots). The gradient flows through
  the interpolated crossings t = (level - f0) / (f1 - f0) into (a, b, level); the segment
  topology is piecewise constant. The bias is that of marching squares' linear crossings,
  O(h^2), reported against the grid size.

Identifiability: the curve depends on b^4 + level only (f - level = ... - (b^4 + level)), so of
(a, b, level) only a and b^4 + level are determined; fitting (a, b) at level 0 or (a, level) at
fixed b is well-posed, fitting all three converges to one point of a one-parameter family.

    .venv/bin/python experiments/fit_cassini.py [--out out/fit_cassini] [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import ROOT, fit_summary, parse_args, quiet_fit, rel_err, save_figure, write_json
from jaxtyping import Array, Float

from diffshade.iso import marching_squares

NAME = "fit_cassini"
L = 2.0
TRUE = dict(a=1.0, b=1.15, level=0.0)
START = dict(a=0.8, b=1.3, level=0.0)
N_POINTS = 160


class Cassini(eqx.Module):
    """Oval parameters; `domains` tells `fit` how to map them to unconstrained variables."""

    a: Float[Array, ""]
    b: Float[Array, ""]
    level: Float[Array, ""]
    domains: ClassVar[dict[str, str]] = {"a": "positive", "b": "positive", "level": "real"}

    def __init__(self, a, b, level=0.0):
        self.a, self.b, self.level = (jnp.asarray(a, float), jnp.asarray(b, float),
                                      jnp.asarray(level, float))


def cassini(x, y, p):
    return (x * x + y * y + p.a ** 2) ** 2 - 4 * p.a ** 2 * x * x - p.b ** 4


def cassini_grad(x, y, p):
    s = x * x + y * y + p.a ** 2
    return 4 * x * s - 8 * p.a ** 2 * x, 4 * y * s


def target_points(n, a, b, level):
    """Exact points of {f = level}, one-oval regime (b^4 + level > a^4), closed, ordered."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c = np.cos(2 * t)
    r2 = a * a * c + np.sqrt(a ** 4 * c * c + b ** 4 + level - a ** 4)
    r = np.sqrt(r2)
    return np.stack([r * np.cos(t), r * np.sin(t)], -1)


def to_rc(xy, h):
    return jnp.stack([(L - xy[..., 1]) / h, (xy[..., 0] + L) / h], -1)


def point_segment_distance(p, s, e):
    """|p - nearest point of segment [s, e]| with finite gradients (zero-length segments too).
    p: (..., 2), s, e: broadcastable (..., 2)."""
    d = e - s
    dd = jnp.sum(d * d, -1)
    ok = dd > 0
    t = jnp.clip(jnp.sum((p - s) * d, -1) / jnp.where(ok, dd, 1.0), 0.0, 1.0)
    t = jnp.where(ok, t, 0.0)
    q = s + t[..., None] * d
    sq = jnp.sum((p - q) ** 2, -1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def make_losses(n_grid, pts):
    h = 2 * L / (n_grid - 1)
    xs = -L + h * jnp.arange(n_grid)
    ys = L - h * jnp.arange(n_grid)
    X, Y = jnp.meshgrid(xs, ys, indexing="xy")
    tgt_rc = to_rc(jnp.asarray(pts), h)                          # (n, 2)
    tgt_s, tgt_e = tgt_rc, jnp.roll(tgt_rc, -1, axis=0)          # closed target polyline
    P = jnp.asarray(pts)

    def implicit(p):
        g = cassini_grad(P[:, 0], P[:, 1], p)
        return (cassini(P[:, 0], P[:, 1], p) - p.level) / jnp.sqrt(g[0] ** 2 + g[1] ** 2)

    def segments(p):
        seg = marching_squares(cassini(X, Y, p), p.level)
        s = seg.start.reshape(-1, 2)
        e = seg.end.reshape(-1, 2)
        return s, e, seg.valid.reshape(-1)

    def chamfer(p):
        s, e, valid = segments(p)
        d = point_segment_distance(tgt_rc[:, None, :], s[None], e[None])     # (n, slots)
        forward = jnp.min(jnp.where(valid[None], d, 1e6), axis=1)
        mid = 0.5 * (s + e)
        d2 = point_segment_distance(mid[:, None, :], tgt_s[None], tgt_e[None])  # (slots, n)
        backward = jnp.where(valid, jnp.min(d2, axis=1), 0.0)
        # grid units -> domain units; the two directions weighted by their point densities
        w_f = jnp.sqrt(1.0 / forward.shape[0])
        w_b = jnp.sqrt(1.0 / jnp.maximum(jnp.sum(valid), 1))
        return jnp.concatenate([w_f * forward, w_b * backward]) * h

    return {"implicit": implicit, "chamfer": chamfer}, segments, h


def errors(p, truth):
    out = {"a": rel_err(p.a, truth["a"]),
           "b^4+level": rel_err(p.b ** 4 + p.level, truth["b"] ** 4 + truth["level"])}
    out["b"] = rel_err(p.b, truth["b"])
    out["level_abs"] = float(abs(p.level - truth["level"]))
    return out


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    grids = (24,) if quick else (24, 32, 48, 64)
    full_grid = 24 if quick else 48  # the grid on which all three choices of `free` are run
    pts = target_points(N_POINTS, **TRUE)
    start = Cassini(**START)
    frees = {"(a, b), level 0": lambda p: (p.a, p.b),
             "(a, level), b fixed": lambda p: (p.a, p.level),
             "(a, b, level): only a and b^4 + level identifiable": lambda p: (p.a, p.b, p.level)}
    rows, fig_data = [], None
    for n_grid in grids:
        losses, segments, h = make_losses(n_grid, pts)
        for loss_name, fn in losses.items():
            if loss_name == "implicit" and n_grid != grids[0]:
                continue  # no grid involved
            for free_name, free in frees.items():
                if quick and not free_name.startswith("(a, b),"):
                    continue
                if (loss_name == "chamfer" and n_grid != full_grid
                        and not free_name.startswith("(a, b),")):
                    continue
                st = start if not free_name.startswith("(a, level)") else Cassini(
                    START["a"], TRUE["b"], 0.4)
                zeros = jnp.zeros(jax.eval_shape(fn, st).shape)
                r = quiet_fit(fn, st, zeros, free=free, max_steps=100)
                e = errors(r.params, TRUE)
                identifiable = ("a", "b^4+level") if "only" in free_name else (
                    ("a", "b") if free_name.startswith("(a, b)") else ("a", "b^4+level"))
                row = {"loss": loss_name, "grid": None if loss_name == "implicit" else n_grid,
                       "h": None if loss_name == "implicit" else h, "free": free_name,
                       **fit_summary(r), "loss_value": r.loss,
                       "fitted": {"a": float(r.params.a), "b": float(r.params.b),
                                  "level": float(r.params.level)},
                       "errors": e, "max_error_identifiable": max(e[k] for k in identifiable)}
                del row["loss"]
                row["objective"] = loss_name
                rows.append(row)
                print(f"[{NAME}] {loss_name:8s} N={row['grid']} {free_name}: {r.message}; "
                      f"a err {e['a']:.1e}, b^4+level err {e['b^4+level']:.1e}, b err "
                      f"{e['b']:.1e}", flush=True)
                if loss_name == "chamfer" and free_name.startswith("(a, b),") and (
                        fig_data is None or n_grid == 48):
                    fig_data = (n_grid, [np.asarray(x) for x in segments(st)],
                                [np.asarray(x) for x in segments(r.params)], h)

    # Bias of the chamfer fit against h (the implicit fit has none)
    chamfer_ab = [r for r in rows if r["objective"] == "chamfer" and r["free"].startswith(
        "(a, b),")]
    if len(chamfer_ab) > 1:
        hs = np.array([r["h"] for r in chamfer_ab])
        es = np.array([max(r["max_error_identifiable"], 1e-16) for r in chamfer_ab])
        order = float(np.polyfit(np.log(hs), np.log(es), 1)[0])
    else:
        order = None

    fig, ax = plt.subplots(1, 2, figsize=(9, 4))
    n_grid, (s0, e0, v0), (s1, e1, v1), h = fig_data
    for s, e, v, col, lab in ((s0, e0, v0, "tab:orange", "start"), (s1, e1, v1, "tab:blue",
                                                                      "fit (chamfer)")):
        seg = np.stack([s[v], e[v]], 1)
        xy = np.stack([-L + h * seg[..., 1], L - h * seg[..., 0]], -1)
        for k, q in enumerate(xy):
            ax[0].plot(q[:, 0], q[:, 1], color=col, lw=1.2, label=lab if k == 0 else None)
    ax[0].plot(pts[:, 0], pts[:, 1], "k.", ms=2, label="target points (exact)")
    ax[0].set_aspect("equal")
    ax[0].legend(fontsize=7)
    ax[0].set_title(f"marching squares contour, N={n_grid}", fontsize=8)
    if len(chamfer_ab) > 1:
        ax[1].loglog([r["h"] for r in chamfer_ab], [r["max_error_identifiable"]
                                                    for r in chamfer_ab], "o-")
        ax[1].set_xlabel("grid spacing h", fontsize=8)
        ax[1].set_ylabel("max rel. error of (a, b), chamfer fit", fontsize=8)
        ax[1].set_title(f"bias vs grid: slope {order:.2f}", fontsize=8)
    fig.suptitle("Cassini oval fitted through differentiable marching squares", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")

    result = {"experiment": NAME, "quick": quick, "truth": TRUE, "start": START,
              "n_target_points": N_POINTS, "domain": [-L, L], "grids": list(grids),
              "solver": "LevenbergMarquardt(rtol=atol=1e-8), max_steps 100",
              "identifiability": "curve depends on (a, b^4 + level) only",
              "cases": rows, "chamfer_error_order_in_h": order,
              "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
