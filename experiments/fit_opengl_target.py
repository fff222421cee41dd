"""Recover parameters from targets rendered by real OpenGL (Mesa llvmpipe), fitting with render().

Two targets, each from known parameters, rendered into an RGBA32F framebuffer
(`diffshade.reference.opengl`):
1. the teapot mesh with the GLSL 3.3 core-profile per-fragment Blinn-Phong shader
   (`render_glsl(shading="phong")`), fitted with `render(shading="phong")`;
2. an icosphere with the fixed-function pipeline (`render_fixed_function`, GL_SMOOTH, vertex
   colours clamped to [0, 1] as GL does), fitted with `render(shading="gouraud",
   clamp_vertex_colors=True)`; the true parameters keep every vertex colour below 1, so the
   clamp is inactive at the solution.
Free: the material's ka, kd, ks (RGB) and shininess and the point light's position (13 numbers);
light colours known. Same mesh, matrices and lighting options on both sides; only pixels that
both rasterizers cover are compared (silhouette pixels may differ by the fill rules). Errors are
relative to the true parameters; GL renders in float32, so about 1e-6 is the floor.

    .venv/bin/python experiments/fit_opengl_target.py [--out out/fit_opengl_target] [--quick]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from fit_material import (
    ROOT,
    display,
    field_errors,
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
from diffshade.geometry.bezier import teapot
from diffshade.geometry.primitives import icosphere
from diffshade.raster import rasterize, shade_fragments

NAME = "fit_opengl_target"
LIGHT = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                      specular=0.9, attenuation=(1.0, 0.02, 0.005))
TRUE_MAT = ds.Material(ambient=(0.3, 0.15, 0.1), diffuse=(0.6, 0.35, 0.25),
                       specular=(0.45, 0.5, 0.55), shininess=30.0)
START_MAT = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=12.0)
START_POS = (1.0, 1.5, 2.0)
FREE = lambda p: (p[1].ambient, p[1].diffuse, p[1].specular, p[1].shininess,  # noqa: E731
                  p[0][0].position)
GA = 0.1


def scenes(quick):
    size = 48 if quick else 96
    pot = teapot(4 if quick else 6)
    mv_pot = T.look_at(jnp.array([0.0, -5.0, 3.0]), jnp.array([0.0, 0.0, 0.9]),
                       jnp.array([0.0, 0.0, 1.0]))
    sph = icosphere(2 if quick else 3)
    mv_sph = T.translate(jnp.array([0.0, 0.0, -3.0]))
    return size, {
        "teapot, GLSL per-fragment": dict(mesh=pot, mv=mv_pot,
                                          proj=T.perspective(35.0, 1.0, 0.5, 20.0),
                                          gl="glsl", shading="phong", clamp=False),
        "icosphere, fixed-function Gouraud": dict(mesh=sph, mv=mv_sph,
                                                  proj=T.perspective(40.0, 1.0, 0.5, 10.0),
                                                  gl="fixed", shading="gouraud", clamp=True),
    }


def gl_target(sc, size, params):
    from diffshade.reference import opengl as gl

    lights, mat = params
    m = sc["mesh"]
    args = (np.asarray(m.vertices), np.asarray(m.normals), np.asarray(m.faces), lights, mat,
            np.asarray(sc["mv"]), np.asarray(sc["proj"]), size, size)
    kw = dict(global_ambient=GA, local_viewer=True, return_coverage=True)
    if sc["gl"] == "glsl":
        return gl.render_glsl(*args, shading=sc["shading"], **kw)
    return gl.render_fixed_function(*args, shading="gouraud", clamp_vertex_colors=True, **kw)


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    try:
        from diffshade.reference import opengl as gl
        available, why = gl.gl_available()
        renderer = gl.renderer_string("core") if available else None
    except Exception as err:  # no GL stack: say so in the results
        available, why, renderer = False, f"{type(err).__name__}: {err}", None
    result = {"experiment": NAME, "quick": quick, "gl_available": available, "gl_info": why,
              "renderer": renderer, "n_params": 13,
              "free": ["material.ambient (3)", "material.diffuse (3)", "material.specular (3)",
                       "material.shininess", "light.position (3)"],
              "truth": {**material_dict(TRUE_MAT), "position": np.asarray(LIGHT.position)},
              "solver": "LevenbergMarquardt(rtol=atol=1e-8)", "cases": []}
    if not available:
        print(f"[{NAME}] OpenGL not available: {why}", file=sys.stderr)
        result["seconds_total"] = time.perf_counter() - t0
        write_json(NAME, result, results_dir)
        return result

    size, scs = scenes(quick)
    truth = ([LIGHT], TRUE_MAT)
    start = ([ds.PointLight(position=START_POS, ambient=LIGHT.ambient, diffuse=LIGHT.diffuse,
                            specular=LIGHT.specular, attenuation=LIGHT.attenuation)], START_MAT)
    panels = []
    for label, sc in scs.items():
        tg = time.perf_counter()
        img, cov = gl_target(sc, size, truth)
        gl_seconds = time.perf_counter() - tg
        frags = rasterize(sc["mesh"], model_view=sc["mv"], projection=sc["proj"], width=size,
                          height=size)
        ours_cov = np.asarray(frags.triangle_id >= 0)
        mask = ours_cov & np.asarray(cov)

        def render(params, sc=sc, frags=frags):
            lights, material = params
            return shade_fragments(frags, sc["mesh"], lights, material, model_view=sc["mv"],
                                   shading=sc["shading"], global_ambient=GA, local_viewer=True,
                                   clamp_vertex_colors=sc["clamp"])[..., :3]

        target = jnp.asarray(np.asarray(img)[..., :3], float)
        at_truth = np.abs(np.asarray(render(truth)) - np.asarray(target))[mask]
        r = quiet_fit(render, start, target, free=FREE, mask=mask, max_steps=150)
        errs = field_errors(r.params[1], TRUE_MAT, ("ambient", "diffuse", "specular",
                                                    "shininess"))
        errs["position"] = rel_err(r.params[0][0].position, LIGHT.position)
        res = np.where(mask[..., None], np.asarray(render(r.params)) - np.asarray(target), 0.0)
        row = {"scene": label, "size": size, "faces": int(sc["mesh"].faces.shape[0]),
               "gl_pipeline": sc["gl"], "shading": sc["shading"], "gl_render_seconds": gl_seconds,
               "pixels_compared": int(mask.sum()),
               "coverage_mismatch_pixels": int((ours_cov != np.asarray(cov)).sum()),
               "max_abs_diff_at_truth": float(at_truth.max()),
               **fit_summary(r), "errors": errs, "max_rel_error": max(errs.values()),
               "fitted": {**material_dict(r.params[1]),
                          "position": np.asarray(r.params[0][0].position)},
               "residual_max": float(np.abs(res).max())}
        result["cases"].append(row)
        panels.append((label, target, render(start), render(r.params), np.abs(res).max(-1)))
        print(f"[{NAME}] {label}: {r.message}; max rel error {row['max_rel_error']:.2e}; "
              f"|ours - GL| at truth <= {row['max_abs_diff_at_truth']:.1e}", flush=True)

    fig, axes = plt.subplots(len(panels), 4, figsize=(9.5, 2.5 * len(panels)), squeeze=False)
    for (label, tgt, st, ft, res), ax in zip(panels, axes, strict=True):
        for a, im, t in zip(ax[:3], [tgt, st, ft], ["OpenGL target", "start",
                                                   "diffshade fit"], strict=True):
            a.imshow(display(im))
            a.set_title(t, fontsize=8)
        im = ax[3].imshow(res, cmap="magma")
        ax[3].set_title(f"|fit - GL| (max {res.max():.1e})", fontsize=8)
        fig.colorbar(im, ax=ax[3], fraction=0.046)
        ax[0].set_ylabel(label, fontsize=7)
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
    fig.suptitle("Fitting diffshade's render() to Mesa llvmpipe targets", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")
    result["seconds_total"] = time.perf_counter() - t0
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
