"""Fit a spotlight's direction, cutoff and exponent to a hard-edged (OpenGL) target by
continuation.

Scene: an analytic tilted plane (exact ray-cast G-buffer) lit by one spotlight with OpenGL's hard
cone edge (softness 0), colours and position known. With the hard edge the loss is piecewise
constant in the cutoff (its gradient is zero almost everywhere), so we fit a model with a smooth
edge (`SpotLight.softness` > 0: a smoothstep over a band of that many degrees) and shrink the
band: a sequence of fits with decreasing softness, each started from the previous result. The last
stage's parameters are then evaluated with the hard edge (softness 0) against the target, and
polished by one more fit with the hard edge (which can still move the direction and exponent
through the smooth falloff inside the cone, though not the cutoff).

Baselines from the same start: a direct fit with the hard edge (the cutoff cannot move) and a
direct fit at the final (small) softness without continuation.

    .venv/bin/python experiments/fit_spotlight.py [--out out/fit_spotlight] [--quick]
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import (
    ROOT,
    display,
    fit_summary,
    gbuffer_renderer,
    parse_args,
    plane_gbuffer,
    quiet_fit,
    save_figure,
    write_json,
)

import diffshade as ds

NAME = "fit_spotlight"
POSITION = np.array([1.0, 1.2, -1.0])
AIM = np.array([-0.3, -0.4, -5.3])
TRUE_SPOT = ds.SpotLight(position=POSITION, direction=AIM - POSITION, cutoff=18.0, exponent=12.0,
                         ambient=0.05, diffuse=(1.0, 0.9, 0.7), specular=0.6,
                         attenuation=(1.0, 0.02, 0.005))
START = dict(direction=AIM - POSITION + np.array([0.6, 0.5, 0.0]), cutoff=28.0, exponent=3.0)
MATERIAL = ds.Material(ambient=0.3, diffuse=(0.6, 0.6, 0.5), specular=0.3, shininess=20.0)
SOFTNESS = (8.0, 4.0, 2.0, 1.0, 0.5, 0.25, 0.1)
FREE = lambda p: (p[0][0].direction, p[0][0].cutoff, p[0][0].exponent)  # noqa: E731


def with_softness(params, s):
    return eqx.tree_at(lambda p: p[0][0].softness, params, jnp.asarray(s, float))


def spot_errors(spot) -> dict:
    d = np.asarray(spot.direction) / np.linalg.norm(spot.direction)
    t = np.asarray(TRUE_SPOT.direction) / np.linalg.norm(TRUE_SPOT.direction)
    return {"direction_deg": math.degrees(math.acos(min(1.0, float(d @ t)))),
            "cutoff_deg": float(spot.cutoff - TRUE_SPOT.cutoff),
            "exponent_rel": float(abs(spot.exponent - TRUE_SPOT.exponent) / TRUE_SPOT.exponent)}


def spot_values(spot) -> dict:
    return {"direction": np.asarray(spot.direction) / np.linalg.norm(spot.direction),
            "cutoff": float(spot.cutoff), "exponent": float(spot.exponent)}


def hard_eval(render, params, target, mask) -> dict:
    img = render(with_softness(params, 0.0))
    res = np.asarray(img - target)
    lit_fit = np.asarray(img.max(-1)) > np.asarray(target.min()) + 1e-3
    differs = (np.abs(res).max(-1) > 1e-3) & np.asarray(mask)
    return {"loss": 0.5 * float(np.sum(res ** 2)), "rms": float(np.sqrt(np.mean(res ** 2))),
            "pixels_differing": int(differs.sum()), "lit_pixels": int(lit_fit.sum()),
            **spot_errors(params[0][0])}


def cutoff_interval(g) -> list[float]:
    """Cutoffs that give the same hard-edge image as the truth (true direction): from the largest
    cone angle of a lit pixel to the smallest of an unlit one; the data cannot tell them apart."""
    p = np.asarray(g.points)[np.asarray(g.mask)]
    to_p = p - POSITION
    to_p /= np.linalg.norm(to_p, axis=-1, keepdims=True)
    axis = np.asarray(TRUE_SPOT.direction) / np.linalg.norm(TRUE_SPOT.direction)
    ang = np.degrees(np.arccos(np.clip(to_p @ axis, -1.0, 1.0)))
    c = float(TRUE_SPOT.cutoff)
    return [float(ang[ang <= c].max()), float(ang[ang > c].min())]


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size = 48 if quick else 96
    g = plane_gbuffer(size, size, point=(0.0, 0.0, -5.0), normal=(0.0, 0.45, 0.9))
    render = gbuffer_renderer(g, global_ambient=0.1)
    truth = ([TRUE_SPOT], MATERIAL)
    target = render(truth)
    start_spot = eqx.tree_at(lambda s: (s.direction, s.cutoff, s.exponent), TRUE_SPOT,
                             (jnp.asarray(START["direction"]), jnp.asarray(START["cutoff"]),
                              jnp.asarray(START["exponent"])))
    start = ([start_spot], MATERIAL)
    schedule = SOFTNESS

    stages, params, seconds, steps = [], start, 0.0, 0
    for s in schedule:
        r = quiet_fit(render, with_softness(params, s), target, free=FREE, max_steps=100)
        params = r.params
        seconds += r.seconds
        steps += r.steps
        row = {"softness": s, **fit_summary(r), **spot_values(params[0][0]),
               "errors": spot_errors(params[0][0]),
               "hard_edge": hard_eval(render, params, target, g.mask)}
        stages.append(row)
        e = row["errors"]
        print(f"[{NAME}] softness {s:5.2f}: {r.message}; cutoff err {e['cutoff_deg']:+.4f} deg, "
              f"direction err {e['direction_deg']:.4f} deg, exponent rel err "
              f"{e['exponent_rel']:.2e}", flush=True)
    # Polish with the exact hard edge: the cutoff has no gradient there (it stays where the
    # continuation left it, inside the pixel-quantised interval of zero edge mismatch), but the
    # smooth-band bias on the exponent and direction goes away.
    r = quiet_fit(render, with_softness(params, 0.0), target, free=FREE, max_steps=100)
    polish = {**fit_summary(r), **spot_values(r.params[0][0]),
              "hard_edge": hard_eval(render, r.params, target, g.mask)}
    steps += r.steps
    seconds += r.seconds
    e = polish["hard_edge"]
    print(f"[{NAME}] hard-edge polish: {r.message}; cutoff err {e['cutoff_deg']:+.4f} deg, "
          f"direction err {e['direction_deg']:.2e} deg, exponent rel err "
          f"{e['exponent_rel']:.2e}", flush=True)
    final = stages[-1]["hard_edge"]

    baselines = {}
    for label, s in (("hard edge from the start (softness 0)", 0.0),
                     (f"softness {schedule[-1]} from the start, no continuation", schedule[-1])):
        r = quiet_fit(render, with_softness(start, s), target, free=FREE, max_steps=100)
        baselines[label] = {**fit_summary(r), **spot_values(r.params[0][0]),
                            "hard_edge": hard_eval(render, r.params, target, g.mask)}
        e = baselines[label]["hard_edge"]
        print(f"[{NAME}] baseline {label}: {r.message}; cutoff err {e['cutoff_deg']:+.3f} deg",
              flush=True)

    # Figure: target, start, continuation result (hard edge), its residual, loss per stage.
    fig, ax = plt.subplots(1, 5, figsize=(15, 2.8))
    fig.subplots_adjust(wspace=0.5)
    imgs = [target, render(with_softness(start, 0.0)), render(with_softness(params, 0.0))]
    for a, img, t in zip(ax[:3], imgs, ["target (hard edge)", "start",
                                        "continuation result, hard edge"], strict=True):
        a.imshow(display(img))
        a.set_title(t, fontsize=8)
        a.axis("off")
    res = np.abs(np.asarray(imgs[2] - imgs[0])).max(-1)
    im = ax[3].imshow(res, cmap="magma")
    ax[3].set_title(f"|residual| ({final['pixels_differing']} px > 1e-3)", fontsize=8)
    ax[3].axis("off")
    fig.colorbar(im, ax=ax[3], fraction=0.046)
    sv = [st["softness"] for st in stages]
    ax[4].loglog(sv, [abs(st["errors"]["cutoff_deg"]) + 1e-12 for st in stages], "o-",
                 label="|cutoff error| (deg)")
    ax[4].loglog(sv, [st["errors"]["direction_deg"] + 1e-12 for st in stages], "s-",
                 label="direction error (deg)")
    ax[4].loglog(sv, [st["errors"]["exponent_rel"] + 1e-12 for st in stages], "^-",
                 label="exponent rel. error")
    ax[4].invert_xaxis()
    ax[4].set_xlabel("softness (deg), decreasing", fontsize=8)
    ax[4].legend(fontsize=6)
    ax[4].tick_params(labelsize=7)
    fig.suptitle("Spotlight (direction, cutoff, exponent) by softness continuation", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")

    pix_deg = math.degrees(2 * math.atan(math.tan(math.radians(22.5)) / size * 1))
    result = {
        "experiment": NAME, "quick": quick, "size": size,
        "free": ["spot.direction (3, unit-vector domain: 2 dof)", "spot.cutoff", "spot.exponent"],
        "n_params": 5, "solver": "LevenbergMarquardt(rtol=atol=1e-8), max_steps 100 per stage",
        "truth": spot_values(TRUE_SPOT), "start": spot_values(start_spot),
        "softness_schedule_deg": list(schedule), "stages": stages,
        "total_steps": steps, "total_seconds": seconds,
        "final_hard_edge": final, "hard_edge_polish": polish, "baselines": baselines,
        "pixel_angle_deg": pix_deg,
        "indistinguishable_cutoff_interval_deg": cutoff_interval(g),
        "note": ("the target has OpenGL's hard edge; each stage fits a smooth-edge model to it, "
                 "so every stage is biased by the band and the bias shrinks with the softness; "
                 "below about a pixel's angle the edge is resolved only to within a pixel"),
        "seconds_total": time.perf_counter() - t0,
    }
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
