"""Model mismatch: a Gouraud-shaded target fitted with per-fragment (Phong) shading, and vice versa.

A coarse icosphere mesh (rasterized once; coverage is the same for both shadings) under one point
light, Blinn-Phong lighting. The target is rendered with one shading mode (`render(shading=...)`
path: `shade_fragments`), and the material (ka, kd, ks RGB, shininess) is fitted with the other.
What the fit absorbs: Gouraud interpolates colours between vertices, which smears and dims a
narrow highlight that falls between vertices, so a per-fragment model fitted to it needs a lower
shininess and a different ks; conversely a Gouraud model cannot make a highlight narrower than
its triangles. The mismatch shrinks as the mesh is refined (two subdivision levels).

    .venv/bin/python experiments/fit_model_mismatch.py [--out out/fit_model_mismatch] [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import (
    FREE_MATERIAL,
    ROOT,
    display,
    fit_summary,
    material_dict,
    parse_args,
    quiet_fit,
    rel_err,
    save_figure,
    write_json,
)

import diffshade as ds
from diffshade import transforms as T
from diffshade.geometry.primitives import icosphere
from diffshade.raster import rasterize, shade_fragments

NAME = "fit_model_mismatch"
LIGHT = ds.PointLight(position=(1.5, 1.5, 1.0), ambient=0.1, diffuse=1.0, specular=1.0)
TRUE_MAT = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                       specular=(0.6, 0.6, 0.6), shininess=40.0)
START_MAT = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=10.0)


def scene(subdivisions, size):
    mesh = icosphere(subdivisions)
    mv = T.translate(jnp.array([0.0, 0.0, -3.0]))
    proj = T.perspective(40.0, 1.0, 0.5, 10.0)
    frags = rasterize(mesh, model_view=mv, projection=proj, width=size, height=size)
    mask = np.asarray(frags.triangle_id >= 0)

    def renderer(shading):
        def render(params):
            lights, material = params
            img = shade_fragments(frags, mesh, lights, material, model_view=mv, shading=shading,
                                  global_ambient=0.1, local_viewer=True)
            return img[..., :3]
        return render

    return renderer, mask, int(mesh.faces.shape[0])


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size = 40 if quick else 80
    levels = (1,) if quick else (1, 3)
    rows, panels = [], []
    truth = ([LIGHT], TRUE_MAT)
    for sub in levels:
        renderer, mask, n_faces = scene(sub, size)
        for tgt_mode, fit_mode in (("gouraud", "phong"), ("phong", "gouraud")):
            target = renderer(tgt_mode)(truth)
            render = renderer(fit_mode)
            r = quiet_fit(render, ([LIGHT], START_MAT), target, free=FREE_MATERIAL)
            res = np.asarray(render(r.params) - target)
            m = r.params[1]
            row = {"subdivisions": sub, "faces": n_faces, "target_shading": tgt_mode,
                   "model_shading": fit_mode, **fit_summary(r), "fitted": material_dict(m),
                   "rel_change": {n: rel_err(getattr(m, n), getattr(TRUE_MAT, n))
                                  for n in ("ambient", "diffuse", "specular", "shininess")},
                   "shininess_ratio": float(m.shininess / TRUE_MAT.shininess),
                   "specular_ratio": np.asarray(m.specular / TRUE_MAT.specular),
                   "diffuse_ratio": np.asarray(m.diffuse / TRUE_MAT.diffuse),
                   "residual_rms": float(np.sqrt(np.mean(res[mask] ** 2))),
                   "residual_max": float(np.abs(res[mask]).max()),
                   "residual_rms_at_truth": float(np.sqrt(np.mean(
                       np.asarray(render(truth) - target)[mask] ** 2)))}
            rows.append(row)
            panels.append((f"{n_faces} faces: {tgt_mode} target, {fit_mode} model", target,
                           render(r.params), np.abs(res).max(-1)))
            print(f"[{NAME}] {sub} subdivisions, {tgt_mode} target / {fit_mode} model: "
                  f"shininess {float(m.shininess):.2f} (true 40), ks "
                  f"{np.asarray(m.specular).round(3)}, residual rms {row['residual_rms']:.2e} "
                  f"(at truth {row['residual_rms_at_truth']:.2e})", flush=True)

    fig, axes = plt.subplots(len(panels), 3, figsize=(7.5, 2.4 * len(panels)), squeeze=False)
    for (label, tgt, ft, res), ax in zip(panels, axes, strict=True):
        ax[0].imshow(display(tgt))
        ax[0].set_title(label.split(", ")[0], fontsize=7)
        ax[1].imshow(display(ft))
        ax[1].set_title(f"fit: {label.split(', ')[1]}", fontsize=7)
        im = ax[2].imshow(res, cmap="magma")
        ax[2].set_title("|fit - target|", fontsize=7)
        fig.colorbar(im, ax=ax[2], fraction=0.046)
        for a in ax:
            a.axis("off")
    fig.suptitle("Shading-model mismatch: what a material fit absorbs", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")

    result = {"experiment": NAME, "quick": quick, "size": size, "n_params": 10,
              "truth": material_dict(TRUE_MAT), "start": material_dict(START_MAT),
              "solver": "LevenbergMarquardt(rtol=atol=1e-8)", "cases": rows,
              "note": "residual statistics over covered pixels, per channel",
              "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
