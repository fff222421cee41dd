"""The same truth fitted from the targets researchers have: float, 8-bit linear, 8-bit sRGB, clipped.

Scene: the README's tour scene (a 1280-face sphere, per-fragment Phong, one point light; 96x96,
48x48 with --quick), its truth changed to kd (0.3, 0.6, 0.4) and the light at (-1, 1.5, 2.5):
about 1% of the colour samples exceed 1 (a clipped highlight). Free: kd (RGB) and the light
position (6). Start: the tour's material and light.

Targets, each fitted by `ds.fit(scene, target, free=...)`:

* float: the render itself (an .npy), noise unknown; and with `noise=` the 8-bit quantisation
  noise stated;
* 8-bit linear PNG (`save_png`, gAMA 1.0) read by `load_target`: quantisation noise, clipped
  samples censored;
* 8-bit sRGB PNG (a "photograph": the sRGB curve applied, no record in the file) read with
  `encoding="srgb"`;
* the same sRGB PNG read as linear (the wrong encoding);
* the linear PNG as a plain array (no censoring, no noise): the old way, whose clipped
  highlight pulls the light away.

For each: the errors of the six numbers, |error| / stderr, the reduced chi^2 and `explained`.

Writes results/fit_real_targets.json and out/fit_real_targets/fit_real_targets.png.

    .venv/bin/python experiments/fit_real_targets.py [--out out/fit_real_targets] [--quick]
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import equinox as eqx
import imageio.v3 as iio
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import ROOT, parse_args, save_figure, write_json

import diffshade as ds
from diffshade.fitting.targets import linear_to_srgb, quantisation_noise
from diffshade.io import save_png

NAME = "fit_real_targets"
FREE = lambda s: (s.material.diffuse, s.lights[0].position)  # noqa: E731
NAMES = ["kd_r", "kd_g", "kd_b", "light_x", "light_y", "light_z"]


def scenes(size):
    light = ds.PointLight(position=(1.5, 2.0, 3.0), ambient=0.2, diffuse=1.0, specular=1.0)
    mat = ds.Material(ambient=0.2, diffuse=(0.8, 0.2, 0.2), specular=0.5, shininess=20.0)
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                            fov_y=45.0, width=size, height=size, near=0.1, far=10.0)
    start = ds.Scene(ds.tetra_sphere(3), [light], mat, cam, shading="phong")
    truth = eqx.tree_at(lambda s: (s.material.diffuse, s.lights[0].position), start,
                        (jnp.array([0.3, 0.6, 0.4]), jnp.array([-1.0, 1.5, 2.5])))
    return start, truth


def flat(s):
    return np.concatenate([np.asarray(s.material.diffuse), np.asarray(s.lights[0].position)])


def one(start, truth, target, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        r = ds.fit(start, target, free=FREE, progress=False, **kw)
        seconds = time.perf_counter() - t
    err = flat(r.params) - flat(truth)
    se = flat(r.stderr)
    return {"errors": dict(zip(NAMES, err.tolist(), strict=True)),
            "stderr": dict(zip(NAMES, se.tolist(), strict=True)),
            "abs_error_over_stderr": dict(zip(NAMES, (np.abs(err) / se).tolist(), strict=True)),
            "max_abs_error": float(np.abs(err).max()),
            "max_error_over_stderr": float((np.abs(err) / se).max()),
            "reduced_chi2": r.reduced_chi2, "explained": r.explained,
            "stderr_inflated": r.stderr_inflated, "converged": r.converged, "steps": r.steps,
            "seconds": seconds, "message": r.message}


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    jax.config.update("jax_enable_x64", True)
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    out.mkdir(parents=True, exist_ok=True)
    size = 48 if quick else 96
    start, truth = scenes(size)
    img = np.asarray(ds.render(truth))[..., :3]
    clipped = float(np.mean(img > 1.0))
    linear_png = save_png(out / "target_linear.png", img)
    srgb_png = out / "target_srgb.png"
    iio.imwrite(srgb_png, np.round(linear_to_srgb(np.clip(img, 0, 1)) * 255).astype(np.uint8))
    lin, srgb = ds.load_target(linear_png), ds.load_target(srgb_png, encoding="srgb")
    cases = {
        "float, noise unknown": one(start, truth, img),
        "float, noise stated": one(start, truth, img, noise=quantisation_noise()),
        "8-bit linear PNG (load_target)": one(start, truth, lin),
        "8-bit sRGB PNG (encoding='srgb')": one(start, truth, srgb),
        "8-bit sRGB PNG read as linear": one(start, truth, ds.load_target(srgb_png)),
        "8-bit linear PNG as a plain array": one(start, truth, lin.image),
    }
    for name, c in cases.items():
        print(f"[{NAME}] {name:36s} max |err| {c['max_abs_error']:.2e}  max |err|/se "
              f"{c['max_error_over_stderr']:8.2f}  chi2_red {c['reduced_chi2']}  explained "
              f"{c['explained']}", flush=True)

    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.8 / len(cases)
    for k, (name, c) in enumerate(cases.items()):
        ratio = [c["abs_error_over_stderr"][n] for n in NAMES]
        verdict = {True: "explained", False: "not explained", None: "noise unknown"}
        ax.bar(np.arange(len(NAMES)) + (k - len(cases) / 2 + 0.5) * width, ratio, width,
               label=f"{name} ({verdict[c['explained']]})")
    ax.axhline(4.0, color="k", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(NAMES)), NAMES)
    ax.set_ylabel("|error| / stderr")
    ax.set_title(f"the same truth from six targets ({size}x{size}, {100 * clipped:.1f}% of samples "
                 f"clipped); dashed: 4 standard errors")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save_figure(fig, out / f"{NAME}.png")
    result = {"experiment": NAME, "quick": quick, "size": size, "clipped_fraction": clipped,
              "truth": dict(zip(NAMES, flat(truth).tolist(), strict=True)),
              "start": dict(zip(NAMES, flat(start).tolist(), strict=True)),
              "cases": cases, "seconds": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, quick=args.quick)
