"""Fit a point light's position and colours (ambient, diffuse, specular RGB: 12 numbers).

The analytic sphere under one attenuated point light plus a fixed directional fill light, material
and attenuation known. From random starts (position uniform in a box in front of the sphere,
colours uniform in [0.2, 1.5]) Levenberg-Marquardt recovers the 12 numbers; a start counts as a
success when every parameter is within 1e-4 relative error.

Identifiability: with the material known, Ia, Id, Is are determined per channel (the image is
linear in them, with the coefficients ka*att, kd*att*max(n.l, 0), ks*att*(n.h)^s); the position
through the shading pattern (terminator, highlight) and the attenuation's distance dependence.

    .venv/bin/python experiments/fit_point_light.py [--out out/fit_point_light] [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from fit_material import (
    ROOT,
    display,
    field_errors,
    fit_summary,
    parse_args,
    quiet_fit,
    save_figure,
    sphere_renderer,
    write_json,
)

import diffshade as ds

NAME = "fit_point_light"
FIELDS = ("position", "ambient", "diffuse", "specular")
ATT = (1.0, 0.05, 0.01)
TRUE_LIGHT = ds.PointLight(position=(1.2, 1.8, 0.5), ambient=(0.15, 0.1, 0.1),
                           diffuse=(0.9, 0.7, 0.5), specular=(0.8, 0.8, 0.6), attenuation=ATT)
FILL = ds.DirectionalLight(direction=(-1.0, -0.2, 0.5), ambient=0.0, diffuse=0.15, specular=0.0)
MATERIAL = ds.Material(ambient=(0.3, 0.2, 0.2), diffuse=(0.7, 0.5, 0.4),
                       specular=(0.6, 0.6, 0.6), shininess=30.0)
FREE = lambda p: (p[0][0].position, p[0][0].ambient, p[0][0].diffuse,  # noqa: E731
                  p[0][0].specular)


def random_start(rng) -> ds.PointLight:
    pos = rng.uniform([-2.5, -2.5, -1.0], [2.5, 2.5, 3.0])
    col = rng.uniform(0.2, 1.5, size=(3, 3))
    return ds.PointLight(position=pos, ambient=col[0] * 0.3, diffuse=col[1], specular=col[2],
                         attenuation=ATT)


def light_dict(light) -> dict:
    return {n: np.asarray(getattr(light, n)) for n in FIELDS}


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size, n_starts = (32, 3) if quick else (64, 12)
    render, _ = sphere_renderer(size)
    target = render(([TRUE_LIGHT, FILL], MATERIAL))
    rng = np.random.default_rng(0)
    rows, best = [], None
    for k in range(n_starts):
        start = random_start(rng)
        r = quiet_fit(render, ([start, FILL], MATERIAL), target, free=FREE, max_steps=200)
        errs = field_errors(r.params[0][0], TRUE_LIGHT, FIELDS)
        row = {"start": light_dict(start), **fit_summary(r), "errors": errs,
               "max_rel_error": max(errs.values()), "fitted": light_dict(r.params[0][0])}
        row["success"] = bool(row["max_rel_error"] <= 1e-4)
        rows.append(row)
        if best is None or row["loss"] < best[0]["loss"]:
            best = (row, start, r)
        print(f"[{NAME}] start {k}: {r.message}, max rel error {row['max_rel_error']:.2e}",
              flush=True)
    ok = [r for r in rows if r["success"]]
    summary = {
        "success_rate": len(ok) / len(rows),
        "median_steps_success": float(np.median([r["steps"] for r in ok])) if ok else None,
        "median_seconds_success": float(np.median([r["seconds"] for r in ok])) if ok else None,
        "max_rel_error_success": max(r["max_rel_error"] for r in ok) if ok else None,
        "failures": [{"start_position": r["start"]["position"], "loss": r["loss"],
                      "fitted_position": r["fitted"]["position"], "message": r["message"]}
                     for r in rows if not r["success"]],
    }

    # Figure: target, a failed or the first start, the fit, residual.
    row, start, r = best
    imgs = [target, render(([start, FILL], MATERIAL)), render(r.params)]
    fig, ax = plt.subplots(1, 4, figsize=(9, 2.5))
    for a, img, t in zip(ax[:3], imgs, ["target", "start", "fit"], strict=True):
        a.imshow(display(img))
        a.set_title(t, fontsize=8)
    res = np.abs(np.asarray(imgs[2] - imgs[0])).max(-1)
    im = ax[3].imshow(res, cmap="magma")
    ax[3].set_title(f"|fit - target| (max {res.max():.1e})", fontsize=8)
    fig.colorbar(im, ax=ax[3], fraction=0.046)
    for a in ax:
        a.axis("off")
    fig.suptitle(f"Point light: position + colours from {n_starts} random starts, "
                 f"success {len(ok)}/{len(rows)}", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")

    result = {"experiment": NAME, "quick": quick, "seed": 0, "size": size,
              "free": ["light.position (3)", "light.ambient (3)", "light.diffuse (3)",
                       "light.specular (3)"], "n_params": 12,
              "solver": "LevenbergMarquardt(rtol=atol=1e-8), max_steps 200",
              "success_criterion": "max relative parameter error <= 1e-4",
              "truth": light_dict(TRUE_LIGHT), "summary": summary, "runs": rows,
              "note": "seconds of the first run include compilation",
              "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
