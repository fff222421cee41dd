"""A saturated material: true colour channels of exactly 0, recovered with bounds in the solver.

Scene: an icosphere (1280 faces) at 256x256 (64x64 with --quick), per-fragment Blinn-Phong
(`render(shading="phong")`), one attenuated point light. Truth: ka = (1, 0, 1), kd = ks =
(1, 0.8, 0), shininess 30, light at (2, 2.5, 1). Free: light position + ka, kd, ks + shininess
(13 numbers). Start: position (0.5, 3, 1), colours 0.5, shininess 60.

Targets: diffshade's own render in float64 and float32 (the exact model), and Mesa llvmpipe with
the GLSL per-fragment shader (`diffshade.reference.opengl.render_glsl`, float32 framebuffer) when
the GL stack is available (`bash scripts/install-gl.sh`); GL pixels compared where both
rasterizers cover. Each target is fitted through `fit(scene, target, free=...)` (rasterized once:
no free leaf moves coverage) with

* the default `BoundedLevenbergMarquardt` (values in their own units, domains as bounds), and
* optimistix's `LevenbergMarquardt` (the domains through softplus/exp maps, boundary at
  infinity: the previous behaviour),

in the same run; the bounded fit's times are after compilation (second call), the baseline's
include it (one call, 100 steps; `benchmarks/bench_fit.py` times both compiled); shared 2-core
machine.

    .venv/bin/python experiments/fit_zero_channels.py [--out out/fit_zero_channels] [--quick]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optimistix as optx
from fit_material import ROOT, display, parse_args, quiet_fit, save_figure, write_json

import diffshade as ds
from diffshade import transforms as T
from diffshade.geometry.primitives import icosphere

NAME = "fit_zero_channels"
LIGHT = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                      specular=0.9, attenuation=(1.0, 0.02, 0.005))
TRUE_MAT = ds.Material(ambient=(1.0, 0.0, 1.0), diffuse=(1.0, 0.8, 0.0),
                       specular=(1.0, 0.8, 0.0), shininess=30.0)
START_POS = (0.5, 3.0, 1.0)
START_MAT = ds.Material(ambient=0.5, diffuse=0.5, specular=0.5, shininess=60.0)
GA = 0.1
FREE = lambda s: (s.lights[0].position, s.material.ambient, s.material.diffuse,  # noqa: E731
                  s.material.specular, s.material.shininess)
MAT_FIELDS = ("ambient", "diffuse", "specular", "shininess")


def cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def make_scene(size, light, material, dtype=jnp.float64):
    mesh = icosphere(3)
    cam = ds.Camera(model_view=T.translate(jnp.array([0.0, 0.0, -3.0])),
                    projection=T.perspective(40.0, 1.0, 0.5, 10.0), width=size, height=size)
    scene = ds.Scene(mesh, [light], material, cam, shading="phong", local_viewer=True,
                     global_ambient=GA)
    return cast(scene, dtype)


def errors(scene) -> dict:
    """Absolute errors against the truth (relative ones are undefined at 0)."""
    m = scene.material
    out = {n: float(np.max(np.abs(np.asarray(getattr(m, n), float)
                                  - np.asarray(getattr(TRUE_MAT, n), float))))
           for n in MAT_FIELDS}
    out["shininess"] /= 30.0  # relative
    out["position"] = float(np.max(np.abs(np.asarray(scene.lights[0].position, float)
                                          - np.asarray(LIGHT.position, float))))
    return out


def gl_target(scene):
    from diffshade.reference import opengl as gl

    m = scene.geometry
    cam = scene.camera
    img, cov = gl.render_glsl(np.asarray(m.vertices), np.asarray(m.normals), np.asarray(m.faces),
                              [LIGHT], TRUE_MAT, np.asarray(cam.model_view),
                              np.asarray(cam.projection), cam.width, cam.height,
                              shading="phong", global_ambient=GA, local_viewer=True,
                              return_coverage=True)
    return np.asarray(img)[..., :3], np.asarray(cov)


def run_pair(label, start, target, mask, max_steps, baseline=True):
    rows = {}
    solvers = {"bounded LM (default)": None}
    if baseline:
        solvers["optx LM + softplus map"] = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
    for sname, solver in solvers.items():
        kw = dict(free=FREE, mask=mask, max_steps=max_steps, uncertainty=False)
        if solver is not None:
            kw["solver"] = solver
        try:
            # the baseline runs once (its seconds include compilation; benchmarks/bench_fit.py
            # times it compiled); the bounded fit is timed on its second call
            first = quiet_fit(start, target, **kw)
            r = quiet_fit(start, target, **kw) if solver is None else first
        except Exception as err:  # optimistix 0.1.0's LM mixes dtypes on float32 under x64
            rows[sname] = ({"target": label, "solver": sname, "converged": False,
                            "error": f"{type(err).__name__}: {str(err)[:200]}"}, None)
            print(f"[{NAME}] {label:28s} {sname:24s} failed: {type(err).__name__}", flush=True)
            continue
        row = {"target": label, "solver": sname, "converged": r.converged, "steps": r.steps,
               "seconds": r.seconds, "compile_seconds": max(first.seconds - r.seconds, 0.0),
               "loss": r.loss, "message": r.message, "errors": errors(r.params),
               "max_error": max(errors(r.params).values()),
               "history_last_equals_loss": bool(len(r.history) and r.history[-1] == r.loss),
               "active_bounds": list(r.active_bounds)}
        rows[sname] = (row, r)
        print(f"[{NAME}] {label:28s} {sname:24s} {r.steps:4d} steps {r.seconds:7.2f} s  "
              f"max error {row['max_error']:.1e}  {r.message}", flush=True)
    return rows


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size = 64 if quick else 256
    max_steps = 100
    start_light = ds.PointLight(position=START_POS, ambient=LIGHT.ambient, diffuse=LIGHT.diffuse,
                                specular=LIGHT.specular, attenuation=LIGHT.attenuation)
    cases = []
    panels = []
    for dtype in (jnp.float64, jnp.float32):
        truth = make_scene(size, LIGHT, TRUE_MAT, dtype)
        start = make_scene(size, start_light, START_MAT, dtype)
        target = ds.render(truth)[..., :3]
        mask = np.asarray(ds.rasterize_scene(truth).mask)
        label = f"diffshade, {jnp.dtype(dtype).name}"
        rows = run_pair(label, start, target, mask, max_steps, baseline=dtype == jnp.float64)
        cases += [r for r, _ in rows.values()]
        if dtype == jnp.float64:
            panels.append((label, target, ds.render(start)[..., :3],
                           ds.render(rows["bounded LM (default)"][1].params)[..., :3]))
    try:
        from diffshade.reference import opengl as gl
        available, why = gl.gl_available()
    except Exception as err:  # no GL stack: say so in the results
        available, why = False, f"{type(err).__name__}: {err}"
    if available:
        truth = make_scene(size, LIGHT, TRUE_MAT)
        img, cov = gl_target(truth)
        mask = np.asarray(ds.rasterize_scene(truth).mask) & cov
        for dtype in (jnp.float64, jnp.float32):
            start = make_scene(size, start_light, START_MAT, dtype)
            label = f"Mesa llvmpipe, fit {jnp.dtype(dtype).name}"
            rows = run_pair(label, start, jnp.asarray(img, dtype), mask, max_steps,
                            baseline=dtype == jnp.float64)
            cases += [r for r, _ in rows.values()]
            if dtype == jnp.float64:
                panels.append((label, img, ds.render(start)[..., :3],
                               ds.render(rows["bounded LM (default)"][1].params)[..., :3]))
    else:
        print(f"[{NAME}] OpenGL not available: {why}", file=sys.stderr)

    fig, axes = plt.subplots(len(panels), 3, figsize=(7.5, 2.6 * len(panels)), squeeze=False)
    for (label, tgt, st, ft), ax in zip(panels, axes, strict=True):
        for a, im, t in zip(ax, [tgt, st, ft], ["target", "start", "bounded LM fit"],
                            strict=True):
            a.imshow(display(im))
            a.set_title(t, fontsize=8)
            a.set_xticks([])
            a.set_yticks([])
        ax[0].set_ylabel(label, fontsize=7)
    fig.suptitle("ka = (1, 0, 1), kd = ks = (1, 0.8, 0): zero channels reached exactly",
                 fontsize=9)
    save_figure(fig, out / f"{NAME}.png")
    result = {"experiment": NAME, "quick": quick, "size": size, "max_steps": max_steps,
              "gl_available": available, "gl_info": why, "n_params": 13,
              "truth": {"position": np.asarray(LIGHT.position), "ambient": [1, 0, 1],
                        "diffuse": [1, 0.8, 0], "specular": [1, 0.8, 0], "shininess": 30.0},
              "start": {"position": START_POS, "colours": 0.5, "shininess": 60.0},
              "timing": "seconds after compilation (second call), shared 2-core machine",
              "cases": cases, "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
