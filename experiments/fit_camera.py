"""Fit where a mesh sits in front of the camera (the model-view translation) and its material.

A 1280-face sphere under one point light (per-pixel Phong, local viewer), 64 x 64 (32 x 32 with
--quick). Free: the translation column of `camera.model_view` (the other 13 entries pinned by
bounds with lower == upper) and the material's diffuse and specular colours: 9 numbers. The
target is rendered from known values; every start is off in x, y and depth (the sphere is
smaller or larger on screen than in the target).

Two ways to fit the same problem:

* "rasterize each evaluation": `ds.fit(scene, target, free=...)`, which rasterizes the scene at
  every residual evaluation inside the solve, with a chunk-slot capacity of twice the start's
  count (counted on the host). Coverage is piecewise constant: the gradients are the shading's
  (the surface point under each fixed pixel, its normal, the eye and light vectors), not the
  silhouettes'; but every trial point is rendered with its own coverage.
* "start's coverage held fixed": `ds.fit(lambda s: ds.render(s, fragments=frags), scene, ...)`
  with `frags = ds.rasterize_scene(start)`, what `diffshade fit` did for
  geometry or camera leaves before it called `ds.fit(scene, ...)` for them too. The silhouette
  never moves, so the fit explains the target's pixels with the start's triangles.

Reported per start: errors of the translation (in scene units) and of the colours (relative),
steps, loss, and the pixels whose coverage differs between the fitted scene and the target.
Then all starts in one vmapped multi-start fit (`starts=`), and the warm time of one fit of
each way, interleaved (`diffshade.timing.interleaved_ms`).

    .venv/bin/python experiments/fit_camera.py [--out out/fit_camera] [--quick]

Writes results/fit_camera.json (atomically) and fit_camera.png under --out.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from fit_material import ROOT, display, parse_args, quiet_fit, rel_err, save_figure, write_json  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade import transforms as T  # noqa: E402
from diffshade.fitting.scene_problem import slot_capacity  # noqa: E402
from diffshade.geometry.primitives import icosphere  # noqa: E402
from diffshade.timing import interleaved_ms  # noqa: E402

NAME = "fit_camera"
LIGHT = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                      specular=0.9, attenuation=(1.0, 0.02, 0.005))
TRUE_MAT = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                       specular=(0.5, 0.6, 0.7), shininess=25.0)
START_MAT = ds.Material(ambient=TRUE_MAT.ambient, diffuse=0.5, specular=0.3, shininess=25.0)
T_TRUE = (0.1, -0.05, -4.0)
STARTS = [(0.25, -0.2, -5.0), (-0.15, 0.1, -3.5), (0.3, 0.2, -4.6), (0.0, 0.0, -4.0)]
FREE = lambda s: (s.material.diffuse, s.material.specular, s.camera.model_view)  # noqa: E731
_LO, _HI = np.eye(4), np.eye(4)
_LO[:3, 3], _HI[:3, 3] = -np.inf, np.inf
PIN = [(lambda s: s.camera.model_view, _LO, _HI)]


def scene(material, translation, size):
    cam = ds.Camera(model_view=T.translate(jnp.asarray(translation)),
                    projection=T.perspective(40.0, 1.0, 0.5, 10.0), width=size, height=size)
    return ds.Scene(icosphere(3), [LIGHT], material, cam, shading="phong", local_viewer=True,
                    global_ambient=0.1)


def fit_both(start, target):
    """{way: FitResult} for one start."""
    frags = ds.rasterize_scene(start)
    return {
        "rasterize each evaluation": quiet_fit(start, target, free=FREE, bounds=PIN,
                                               uncertainty=False),
        "start's coverage held fixed": quiet_fit(lambda s: ds.render(s, fragments=frags), start,
                                                 target, free=FREE, bounds=PIN,
                                                 uncertainty=False),
    }


def summary(r, target_scene) -> dict:
    p = r.params
    t = np.asarray(p.camera.model_view)[:3, 3]
    cover = np.asarray(ds.rasterize_scene(p).mask) != np.asarray(
        ds.rasterize_scene(target_scene).mask)
    return {"converged": r.converged, "steps": r.steps, "loss": r.loss, "message": r.message,
            "translation": t, "translation_error": float(np.max(np.abs(t - np.asarray(T_TRUE)))),
            "diffuse_rel_error": rel_err(p.material.diffuse, TRUE_MAT.diffuse),
            "specular_rel_error": rel_err(p.material.specular, TRUE_MAT.specular),
            "coverage_pixels_differing": int(cover.sum())}


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size = 32 if quick else 64
    truth = scene(TRUE_MAT, T_TRUE, size)
    target = ds.render(truth)
    rows, panels = [], []
    for k, tr in enumerate(STARTS[:2] if quick else STARTS):
        start = scene(START_MAT, tr, size)
        chunk, capacity = slot_capacity(start)
        results = fit_both(start, target)
        for way, r in results.items():
            row = {"start": tr, "way": way, "capacity": capacity, "chunk": chunk} | summary(
                r, truth)
            rows.append(row)
            print(f"[{NAME}] start {k} {tr}, {way}: translation error "
                  f"{row['translation_error']:.2e}, diffuse {row['diffuse_rel_error']:.2e}, "
                  f"specular {row['specular_rel_error']:.2e}, {row['steps']} steps, coverage "
                  f"differs on {row['coverage_pixels_differing']} px", flush=True)
        if k == 0:
            panels = [("start", ds.render(start)), ("target", target)] + [
                (way, ds.render(r.params)) for way, r in results.items()]

    # All starts in one vmapped solve (`starts=` a Scene with a leading axis on the free
    # leaves); the capacity is sized from params0 (start 0) and must hold every start's slots.
    use = STARTS[:2] if quick else STARTS
    start = scene(START_MAT, STARTS[0], size)
    stacked = eqx.tree_at(lambda s: (s.material.diffuse, s.material.specular,
                                     s.camera.model_view), start,
                          (jnp.stack([start.material.diffuse] * len(use)),
                           jnp.stack([start.material.specular] * len(use)),
                           jnp.stack([T.translate(jnp.asarray(tr)) for tr in use])))
    tm = time.perf_counter()
    rm = quiet_fit(start, target, free=FREE, bounds=PIN, uncertainty=False, starts=stacked)
    multistart = {"starts": use, "seconds_first_call": time.perf_counter() - tm,
                  "converged": rm.starts.converged, "steps": rm.starts.steps,
                  "loss": rm.starts.loss,
                  "translation_error": [float(np.max(np.abs(np.asarray(m)[:3, 3] - T_TRUE)))
                                        for m in rm.starts.params.camera.model_view],
                  "message": rm.message}
    print(f"[{NAME}] vmapped multi-start over {len(use)} starts: {rm.message}; translation "
          f"errors {', '.join(f'{e:.1e}' for e in multistart['translation_error'])}", flush=True)

    frags = ds.rasterize_scene(start)

    def held(s):     # one function object: its compiled solve is reused
        return ds.render(s, fragments=frags)

    ms = interleaved_ms({
        "rasterize each evaluation": lambda: quiet_fit(start, target, free=FREE, bounds=PIN,
                                                       uncertainty=False).params,
        "start's coverage held fixed": lambda: quiet_fit(held, start, target, free=FREE,
                                                         bounds=PIN, uncertainty=False).params,
    }, reps=3 if quick else 5)
    print(f"[{NAME}] warm fit from start 0, interleaved medians: "
          + ", ".join(f"{k} {v:.0f} ms" for k, v in ms.items()), flush=True)

    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels), 2.8))
    for ax, (label, img) in zip(axes, panels, strict=True):
        ax.imshow(display(img))
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    fig.suptitle("translation + diffuse + specular from start 0")
    save_figure(fig, out / f"{NAME}.png")

    result = {"experiment": NAME, "quick": quick, "size": size, "faces": 1280,
              "truth": {"translation": T_TRUE, "diffuse": TRUE_MAT.diffuse,
                        "specular": TRUE_MAT.specular},
              "free": "material.diffuse, material.specular, camera.model_view[:3, 3]",
              "cases": rows, "multistart_vmapped": multistart, "warm_fit_ms": ms,
              "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
