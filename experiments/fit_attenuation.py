"""Fit the distance attenuation (kc, kl, kq) of a point light from scenes spanning many depths.

Two exact (ray-cast) G-buffers: a floor-like tilted plane seen at a grazing angle (distances to
the light from about 3 to 24) and three spheres at depths 3, 6 and 11 (distances 2 to 10).
The light sits near the eye; its colours and the material are known.

Case A, kc, kl, kq free (3 numbers): identifiable because the scene spans a range of distances
d (a single distance would only fix kc + kl d + kq d^2). Noise-free and with 1% noise.

Case B, kc, kl, kq AND the light's ambient, diffuse, specular colours free (12 numbers): the
image depends on I / (kc + kl d + kq d^2) only, which is unchanged under (k, I) -> (c k, c I):
one scale is not identifiable. Only I/kc, kl/kc, kq/kc are determined; the fit converges to one
point of the family (errors of the ratios reported beside the raw errors).

    .venv/bin/python experiments/fit_attenuation.py [--out out/fit_attenuation] [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import (
    ROOT,
    add_noise,
    display,
    fit_summary,
    gbuffer_renderer,
    parse_args,
    plane_gbuffer,
    quiet_fit,
    rel_err,
    save_figure,
    write_json,
)

import diffshade as ds
from diffshade.raster.gbuffer import GBuffer, sphere_gbuffer

NAME = "fit_attenuation"
TRUE_ATT = np.array([1.0, 0.12, 0.03])
START_ATT = np.array([0.5, 0.5, 0.5])
LIGHT = ds.PointLight(position=(0.0, 1.0, -1.0), ambient=0.2, diffuse=(1.6, 1.5, 1.3),
                      specular=1.0, attenuation=TRUE_ATT)
START_LIGHT = eqx.tree_at(lambda q: (q.attenuation, q.ambient, q.diffuse, q.specular), LIGHT,
                          (jnp.asarray(START_ATT), jnp.full(3, 0.5), jnp.full(3, 0.5),
                           jnp.full(3, 0.5)))
MATERIAL = ds.Material(ambient=0.3, diffuse=(0.7, 0.6, 0.5), specular=0.4, shininess=15.0)
FREE_A = lambda p: p[0][0].attenuation  # noqa: E731
FREE_B = lambda p: (p[0][0].attenuation, p[0][0].ambient, p[0][0].diffuse,  # noqa: E731
                    p[0][0].specular)


def spheres_gbuffer(size) -> GBuffer:
    """Nearest hit of three ray-cast spheres at different depths."""
    gs = [sphere_gbuffer(size, size, center=c, radius=r) for c, r in
          (((-1.1, -0.3, -3.0), 0.7), ((0.9, 0.4, -6.0), 1.2), ((-0.2, 1.4, -11.0), 1.8))]
    depth = jnp.stack([jnp.where(g.mask, -g.points[..., 2], jnp.inf) for g in gs])
    k = jnp.argmin(depth, axis=0)
    pick = lambda a: jnp.take_along_axis(jnp.stack(a), k[None, ..., None], 0)[0]  # noqa: E731
    return GBuffer(points=pick([g.points for g in gs]), normals=pick([g.normals for g in gs]),
                   mask=jnp.any(jnp.stack([g.mask for g in gs]), 0))


def distances(g) -> list[float]:
    d = np.linalg.norm(np.asarray(g.points)[np.asarray(g.mask)] - np.asarray(LIGHT.position),
                       axis=-1)
    return [float(d.min()), float(d.max())]


def case_b_errors(light) -> dict:
    k = np.asarray(light.attenuation)
    t = TRUE_ATT
    out = {"kl/kc": rel_err(k[1] / k[0], t[1] / t[0]), "kq/kc": rel_err(k[2] / k[0], t[2] / t[0])}
    for n in ("ambient", "diffuse", "specular"):
        out[f"{n}/kc"] = rel_err(np.asarray(getattr(light, n)) / k[0],
                                 np.asarray(getattr(LIGHT, n)) / t[0])
    out["raw kc"] = rel_err(k[0], t[0])
    out["raw diffuse"] = rel_err(light.diffuse, LIGHT.diffuse)
    return out


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size = 40 if quick else 80
    scenes = {
        "tilted plane": plane_gbuffer(size, size, point=(0.0, -1.0, -4.0),
                                      normal=(0.0, 0.85, 0.25), far=25.0),
        "three spheres": spheres_gbuffer(size),
    }
    if quick:  # tests: one scene, no noise
        scenes.pop("three spheres")
    rows, figs = [], []
    for label, g in scenes.items():
        render = gbuffer_renderer(g, global_ambient=0.05)
        target = render(([LIGHT], MATERIAL))
        base = {"scene": label, "distance_range": distances(g)}
        start = ([eqx.tree_at(lambda q: q.attenuation, LIGHT, jnp.asarray(START_ATT))], MATERIAL)
        r = quiet_fit(render, start, target, free=FREE_A)
        att = np.asarray(r.params[0][0].attenuation)
        rows.append({**base, "case": "A: kc, kl, kq", **fit_summary(r), "fitted": att,
                     "errors": {n: rel_err(a, t) for n, a, t in zip(("kc", "kl", "kq"), att,
                                                                    TRUE_ATT, strict=True)},
                     "max_rel_error": rel_err(att, TRUE_ATT)})
        figs.append((label, target, render(start), render(r.params)))
        print(f"[{NAME}] {label} A: {r.message}, max rel error {rows[-1]['max_rel_error']:.2e}",
              flush=True)

        if quick:
            continue
        noisy, sigma = add_noise(target, 0.01, seed=2)
        r = quiet_fit(render, start, noisy, free=FREE_A)
        att = np.asarray(r.params[0][0].attenuation)
        rows.append({**base, "case": "A: kc, kl, kq, 1% noise", "noise_sigma": sigma,
                     **fit_summary(r), "fitted": att,
                     "errors": {n: rel_err(a, t) for n, a, t in zip(("kc", "kl", "kq"), att,
                                                                    TRUE_ATT, strict=True)},
                     "max_rel_error": rel_err(att, TRUE_ATT)})
        print(f"[{NAME}] {label} A + noise: {r.message}, max rel error "
              f"{rows[-1]['max_rel_error']:.2e}", flush=True)

        r = quiet_fit(render, ([START_LIGHT], MATERIAL), target, free=FREE_B, max_steps=200)
        light = r.params[0][0]
        errs = case_b_errors(light)
        ratio_max = max(v for k, v in errs.items() if not k.startswith("raw"))
        rows.append({**base, "case": "B: kc, kl, kq + light colours (scale not identifiable)",
                     **fit_summary(r), "fitted": np.asarray(light.attenuation),
                     "fitted_diffuse": np.asarray(light.diffuse), "errors": errs,
                     "max_rel_error_of_identifiable_ratios": ratio_max})
        print(f"[{NAME}] {label} B: {r.message}, ratio error {ratio_max:.2e}, raw kc error "
              f"{errs['raw kc']:.2e}", flush=True)

    fig, axes = plt.subplots(len(figs), 4, figsize=(9, 2.4 * len(figs)), squeeze=False)
    for (label, tgt, st, ft), ax in zip(figs, axes, strict=True):
        for a, img, t in zip(ax[:3], [tgt, st, ft], ["target", "start", "fit"], strict=True):
            a.imshow(display(img))
            a.set_title(f"{label}: {t}", fontsize=8)
        res = np.abs(np.asarray(ft - tgt)).max(-1)
        im = ax[3].imshow(res, cmap="magma")
        ax[3].set_title(f"|fit - target| (max {res.max():.1e})", fontsize=8)
        fig.colorbar(im, ax=ax[3], fraction=0.046)
        for a in ax:
            a.axis("off")
    fig.suptitle("Attenuation (kc, kl, kq) from scenes spanning many depths", fontsize=10)
    save_figure(fig, out / f"{NAME}.png")

    result = {"experiment": NAME, "quick": quick, "size": size, "n_params": {"A": 3, "B": 12},
              "truth": {"attenuation": TRUE_ATT, "light_diffuse": np.asarray(LIGHT.diffuse)},
              "start": {"attenuation": START_ATT},
              "solver": "LevenbergMarquardt(rtol=atol=1e-8)",
              "identifiability": ("with the light colours known, kc, kl, kq are identifiable "
                                  "given a spread of distances; with the colours free only "
                                  "I/kc, kl/kc, kq/kc are (common scale of k and I)"),
              "cases": rows, "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
