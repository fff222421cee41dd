"""Fit all material coefficients (ka, kd, ks RGB and shininess: 10 numbers) under known lights.

Two scenes, each from a grey start:
1. the analytic (ray-cast) sphere shaded per pixel by `shade`, noise-free and with 1% Gaussian
   noise (sigma = 0.01 x the target's maximum);
2. the Bezier teapot through the rasterizer (`rasterize` once, then `shade_fragments` with
   shading="phong" inside the fit: coverage does not depend on the material).

With the lights known every coefficient is identifiable: ka from the ambient terms (ka * (ga +
sum att Ia)), kd and ks from the diffuse and specular lobes, shininess from the lobe's width.

    .venv/bin/python experiments/fit_material.py [--out out/fit_material] [--quick]

Writes results/fit_material.json (atomically) and fit_material.png under --out.

This module also holds the small helpers the other fit_* experiments share (atomic JSON and PNG
writing, the sphere and analytic tilted-plane G-buffers, error measures).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.fitting import fit  # noqa: E402
from diffshade.io import save_figure as _save_figure  # noqa: E402
from diffshade.io import save_json  # noqa: E402
from diffshade.raster.gbuffer import GBuffer, sphere_gbuffer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAME = "fit_material"
MATERIAL_FIELDS = ("ambient", "diffuse", "specular", "shininess")


# ----------------------------------------------------------------------------------------------
# Shared helpers


def write_json(name: str, data: dict, results_dir: Path | None = None) -> Path:
    """Write results/<name>.json atomically (temporary file in the same folder, then rename)."""
    folder = Path(results_dir) if results_dir is not None else ROOT / "results"
    return Path(save_json(folder / f"{name}.json", to_jsonable(data), indent=1))


def save_figure(fig, path: Path, dpi: int = 90) -> Path:
    """Save a matplotlib figure atomically as PNG and close it."""
    return Path(_save_figure(fig, path, dpi=dpi, bbox_inches="tight"))


def to_jsonable(x):
    """Arrays -> nested lists of floats, NaN -> None, recursively."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (jax.Array, np.ndarray, float, np.floating)):
        a = np.asarray(x, dtype=float)
        if a.ndim == 0:
            v = float(a)
            return v if math.isfinite(v) else None
        return [to_jsonable(v) for v in a.tolist()]
    return x


def rel_err(got, true) -> float:
    """Max over components of |got - true| / |true| (|true| floored at 1e-12)."""
    got, true = np.asarray(got, float), np.asarray(true, float)
    return float(np.max(np.abs(got - true) / np.maximum(np.abs(true), 1e-12)))


def field_errors(fitted, true, names) -> dict:
    return {n: rel_err(getattr(fitted, n), getattr(true, n)) for n in names}


def quiet_fit(*args, **kwargs):
    """fit() with its non-convergence RuntimeWarning silenced (it is recorded in the result)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fit(*args, progress=False, **kwargs)


def fit_summary(r) -> dict:
    """The FitResult's scalars; `seconds` includes compilation on a first call."""
    return {"converged": r.converged, "steps": r.steps, "seconds": r.seconds, "loss": r.loss,
            "message": r.message}


def display(img) -> np.ndarray:
    """(H, W, 3|4) linear image -> clipped RGB for imshow."""
    return np.clip(np.asarray(img)[..., :3], 0.0, 1.0)


def sphere_renderer(size: int, *, center=(0.0, 0.0, -3.0), global_ambient=0.1, background=0.0):
    """params = (lights, material) -> (size, size, 3) image of the ray-cast sphere; and its
    G-buffer."""
    g = sphere_gbuffer(size, size, center=center)
    return gbuffer_renderer(g, global_ambient=global_ambient, background=background), g


def gbuffer_renderer(g: GBuffer, *, global_ambient=0.1, background=0.0, model="blinn"):
    def render(params):
        lights, material = params
        rgb = ds.shade(g.points, g.normals, lights, material, model=model, local_viewer=True,
                       global_ambient=global_ambient)
        return jnp.where(g.mask[..., None], rgb, background)

    return jax.jit(render)  # fit traces through it; the figure and error evaluations reuse it


def plane_gbuffer(width: int, height: int, *, point=(0.0, 0.0, -4.0), normal=(0.0, 0.6, 0.8),
                  fovy: float = 45.0, far: float = 40.0) -> GBuffer:
    """Ray-cast the plane through `point` with unit `normal` (eye space): exact points, normals.

    Pixel centres as `sphere_gbuffer` (row 0 at the top, gluPerspective frustum). The ray
    s * d hits the plane at s = (point . n) / (d . n); pixels whose hit is behind the eye, beyond
    `far`, or on the plane's back side (d . n >= 0) are masked out.
    """
    t = math.tan(math.radians(fovy) / 2)
    xs = (2 * (np.arange(width) + 0.5) / width - 1) * t * width / height
    ys = (1 - 2 * (np.arange(height) + 0.5) / height) * t
    dx, dy = np.meshgrid(xs, ys)
    d = np.stack([dx, dy, -np.ones_like(dx)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    dn = d @ n
    facing = dn < -1e-9
    s = np.where(facing, (np.asarray(point, float) @ n) / np.where(facing, dn, -1.0), 1.0)
    hit = facing & (s > 0) & (s < far)
    s = np.where(hit, s, 1.0)
    pts = s[..., None] * d
    nrm = np.where(hit[..., None], n, 0.0)
    return GBuffer(points=jnp.asarray(pts), normals=jnp.asarray(nrm), mask=jnp.asarray(hit))


def add_noise(target, rel_sigma: float, seed: int):
    """target + N(0, (rel_sigma * max|target|)^2), same shape."""
    sigma = rel_sigma * float(jnp.max(jnp.abs(target)))
    noise = np.random.default_rng(seed).normal(0.0, sigma, size=target.shape)
    return target + jnp.asarray(noise), sigma


def parse_args(name: str, doc: str):
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / name), help="figure directory")
    ap.add_argument("--quick", action="store_true", help="small, fast version (used by tests)")
    return ap.parse_args()


# ----------------------------------------------------------------------------------------------
# The experiment

LIGHTS = [ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.2, diffuse=(1.0, 0.9, 0.8),
                        specular=1.0, attenuation=(1.0, 0.05, 0.01)),
          ds.DirectionalLight(direction=(-1.0, 0.3, 0.6), ambient=0.05, diffuse=(0.2, 0.25, 0.4),
                              specular=0.4)]
TRUE_MAT = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                       specular=(0.5, 0.6, 0.7), shininess=25.0)
START_MAT = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=10.0)
FREE_MATERIAL = lambda p: (p[1].ambient, p[1].diffuse, p[1].specular, p[1].shininess)  # noqa: E731


def material_dict(m) -> dict:
    return {n: np.asarray(getattr(m, n)) for n in MATERIAL_FIELDS}


def run_case(render, target, start, truth, label, clean_target=None) -> tuple[dict, object]:
    r = quiet_fit(render, start, target, free=FREE_MATERIAL)
    warm = quiet_fit(render, start, target, free=FREE_MATERIAL)  # compiled: the solve alone
    row = {"scene": label, **fit_summary(r), "seconds_warm": warm.seconds,
           "errors": field_errors(r.params[1], truth[1], MATERIAL_FIELDS),
           "fitted": material_dict(r.params[1])}
    row["max_rel_error"] = max(row["errors"].values())
    if clean_target is not None:
        res = render(r.params) - clean_target
        row["rms_vs_clean_target"] = float(jnp.sqrt(jnp.mean(res ** 2)))
    return row, r


def teapot_scene(quick: bool):
    from diffshade import transforms as T
    from diffshade.geometry.bezier import teapot
    from diffshade.raster import rasterize, shade_fragments

    size = 48 if quick else 96
    mesh = teapot(4 if quick else 6)
    mv = T.look_at(jnp.array([0.0, -5.0, 3.0]), jnp.array([0.0, 0.0, 0.9]),
                   jnp.array([0.0, 0.0, 1.0]))
    proj = T.perspective(35.0, 1.0, 0.5, 20.0)
    frags = rasterize(mesh, model_view=mv, projection=proj, width=size, height=size)

    def render(params):
        lights, material = params
        img = shade_fragments(frags, mesh, lights, material, model_view=mv, shading="phong",
                              global_ambient=0.1, local_viewer=True)
        return img[..., :3]

    info = {"size": size, "faces": int(mesh.faces.shape[0]),
            "coverage": float(jnp.mean(frags.triangle_id >= 0)), "shading": "phong"}
    return render, info


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    truth, start = (LIGHTS, TRUE_MAT), (LIGHTS, START_MAT)
    rows, panels = [], []

    size = 32 if quick else 64
    render_s, _ = sphere_renderer(size)
    target = render_s(truth)
    row, r = run_case(render_s, target, start, truth, f"sphere {size}x{size} (shade)")
    rows.append(row)
    panels.append(("sphere", target, render_s(start), render_s(r.params)))
    print(f"[{NAME}] sphere: {row['message']}, max rel error {row['max_rel_error']:.2e}",
          flush=True)

    noisy, sigma = add_noise(target, 0.01, seed=1)
    row, _ = run_case(render_s, noisy, start, truth, f"sphere {size}x{size}, 1% noise",
                      clean_target=target)
    row["noise_sigma"] = sigma
    rows.append(row)
    print(f"[{NAME}] sphere + noise: {row['message']}, max rel error "
          f"{row['max_rel_error']:.2e}", flush=True)

    teapot_info = None
    try:
        render_t, teapot_info = teapot_scene(quick)
        target_t = render_t(truth)
        row, r = run_case(render_t, target_t, start, truth,
                          f"teapot {teapot_info['size']}^2 (render, phong)")
        row |= teapot_info
        rows.append(row)
        panels.append(("teapot", target_t, render_t(start), render_t(r.params)))
        print(f"[{NAME}] teapot: {row['message']}, max rel error {row['max_rel_error']:.2e}",
              flush=True)
    except Exception as err:  # the rasterizer is developed alongside; report, do not hide
        rows.append({"scene": "teapot", "error": f"{type(err).__name__}: {err}"})
        print(f"[{NAME}] teapot failed: {err}", file=sys.stderr)

    fig, axes = plt.subplots(len(panels), 4, figsize=(9, 2.4 * len(panels)), squeeze=False)
    for (label, tgt, st, ft), ax in zip(panels, axes, strict=True):
        res = np.abs(np.asarray(ft) - np.asarray(tgt)).max(-1)
        for a, img, title in zip(ax[:3], [tgt, st, ft], ["target", "start", "fit"], strict=True):
            a.imshow(display(img))
            a.set_title(f"{label}: {title}", fontsize=8)
        im = ax[3].imshow(res, cmap="magma")
        ax[3].set_title(f"|fit - target| (max {res.max():.1e})", fontsize=8)
        fig.colorbar(im, ax=ax[3], fraction=0.046)
        for a in ax:
            a.axis("off")
    fig.suptitle("Material fit (ka, kd, ks RGB + shininess), lights known", fontsize=10)
    save_figure(fig, out / f"{NAME}.png")

    result = {
        "experiment": NAME, "quick": quick, "seed": 1,
        "free": ["material.ambient (3)", "material.diffuse (3)", "material.specular (3)",
                 "material.shininess"],
        "n_params": 10, "solver": "LevenbergMarquardt(rtol=atol=1e-8)",
        "truth": material_dict(TRUE_MAT), "start": material_dict(START_MAT),
        "identifiability": "lights known: all 10 coefficients identifiable",
        "cases": rows, "seconds_total": time.perf_counter() - t0,
    }
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
