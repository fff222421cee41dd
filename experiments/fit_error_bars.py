"""Calibration of `FitResult.stderr`: Gauss-Newton error bars against the spread over noise seeds.

Scene: the analytic sphere (32x32; 20x20 with --quick) under one attenuated point light.
Free: material kd, ks (RGB), shininess and the light position (10 numbers). For each of N noise
seeds (N = 200; 60 with --quick) the target is the noise-free render plus Gaussian noise
(sigma = 0.01); all N fits run in one vmapped `solve`. The standard errors `fit` reports from a
single noisy target (sigma estimated from its residual) are compared with the standard deviation
of the N fitted values, parameter by parameter (ratio 1 = calibrated; the Monte-Carlo spread
itself is uncertain by about 1/sqrt(2N)). A second part shows the identifiability report when
both kd and the light's Id are free.

Writes results/fit_error_bars.json and out/fit_error_bars/fit_error_bars.png (diffshade.io).

    .venv/bin/python experiments/fit_error_bars.py [--out out/fit_error_bars] [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import ROOT, parse_args, quiet_fit, write_json

import diffshade as ds
from diffshade.fitting.uncertainty import component_names
from diffshade.io import save_figure
from diffshade.raster.gbuffer import sphere_gbuffer

NAME = "fit_error_bars"
SIGMA = 0.01
LIGHT = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                      specular=0.9, attenuation=(1.0, 0.02, 0.005))
TRUE = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2), specular=(0.5, 0.6, 0.7),
                   shininess=25.0)
FREE = lambda s: (s.lights[0].position, s.material.diffuse, s.material.specular,  # noqa: E731
                  s.material.shininess)


def flat(s):
    return jnp.concatenate([s.lights[0].position, s.material.diffuse, s.material.specular,
                            s.material.shininess[None]])


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size, n = (20, 60) if quick else (32, 200)
    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0))
    truth = ds.Scene(g, [LIGHT], TRUE, global_ambient=0.1, local_viewer=True)
    clean = ds.render(truth)[..., :3]
    mask = np.asarray(g.mask)[..., None]
    noise = np.random.default_rng(0).normal(0.0, SIGMA, size=(n + 1,) + clean.shape) * mask
    targets = clean + jnp.asarray(noise)

    r = quiet_fit(truth, targets[0], free=FREE, mask=g.mask)
    predicted = np.sqrt(np.diag(r.covariance))
    names = component_names(["lights[0].position", "material.diffuse", "material.specular",
                             "material.shininess"], [np.zeros(3), np.zeros(3), np.zeros(3), 0.0])

    def one(t):
        return flat(ds.solve(truth, t, free=FREE, mask=g.mask))

    tv = time.perf_counter()
    fitted = np.asarray(jax.jit(jax.vmap(one))(targets[1:]))
    mc_seconds = time.perf_counter() - tv
    spread = fitted.std(axis=0, ddof=1)
    ratio = predicted / spread
    print(f"[{NAME}] stderr / Monte-Carlo spread over {n} seeds: "
          f"{np.array2string(ratio, precision=3)}; vmapped fits {mc_seconds:.1f} s", flush=True)

    start = ds.Scene(g, [ds.PointLight(position=LIGHT.position, ambient=LIGHT.ambient,
                                       diffuse=0.5, specular=LIGHT.specular,
                                       attenuation=LIGHT.attenuation)],
                     ds.Material(ambient=TRUE.ambient, diffuse=0.4, specular=TRUE.specular,
                                 shininess=25.0), global_ambient=0.1, local_viewer=True)
    ri = quiet_fit(start, clean, free=lambda s: (s.material.diffuse, s.lights[0].diffuse))
    print(f"[{NAME}] kd and Id free: {ri.identifiability}", flush=True)

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    x = np.arange(len(names))
    ax[0].bar(x - 0.2, spread, 0.4, label=f"spread over {n} noise seeds")
    ax[0].bar(x + 0.2, predicted, 0.4, label="stderr from one fit")
    ax[0].set_yscale("log")
    ax[0].set_xticks(x, names, rotation=60, fontsize=6)
    ax[0].legend(fontsize=7)
    ax[0].set_title("standard errors (parameters' units)", fontsize=8)
    ax[1].plot(x, ratio, "o")
    ax[1].axhline(1.0, color="k", lw=0.5)
    band = 1 / np.sqrt(2 * n)
    ax[1].axhspan(1 - 2 * band, 1 + 2 * band, color="0.9")
    ax[1].set_xticks(x, names, rotation=60, fontsize=6)
    ax[1].set_ylim(0.6, 1.4)
    ax[1].set_title("stderr / spread (grey: 2 sigma of the Monte-Carlo estimate)", fontsize=8)
    save_figure(fig, out / f"{NAME}.png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    result = {"experiment": NAME, "quick": quick, "size": size, "n_seeds": n, "sigma": SIGMA,
              "names": names, "stderr": predicted, "spread": spread, "ratio": ratio,
              "max_abs_ratio_minus_1": float(np.max(np.abs(ratio - 1))),
              "monte_carlo_uncertainty": band, "vmapped_fit_seconds": mc_seconds,
              "identifiability_kd_Id": {"undetermined": list(ri.identifiability.undetermined),
                                        "relative_singular_values":
                                            ri.identifiability.relative},
              "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
