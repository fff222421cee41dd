"""The main job: render with the classic lighting equation, fit parameters, write pictures and numbers.

    make demo            # = .venv/bin/python experiments/demo.py --out out

Writes PNGs and `summary.json` (parameters, figures, timings) under --out. Every step prints one
progress line; files are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.io import save_figure, save_json  # noqa: E402
from diffshade.raster.gbuffer import sphere_gbuffer  # noqa: E402
from diffshade.shading.shininess import blinn_exponent  # noqa: E402

SIZE = 160


def sphere_image(lights, material, *, model="blinn", size=SIZE, background=0.08):
    """Shade the analytic (ray-cast) sphere; clamp to [0, 1] for display only."""
    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0), radius=1.0, fovy=45.0)
    rgb = ds.shade(g.points, g.normals, lights, material, model=model, local_viewer=True,
                   global_ambient=0.1)
    rgb = jnp.where(g.mask[..., None], rgb, background)
    return np.clip(np.asarray(rgb), 0.0, 1.0)


def grid_figure(images, titles, ncols, suptitle):
    nrows = int(np.ceil(len(images) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.2 * ncols, 2.4 * nrows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, img, title in zip(axes.flat, images, titles, strict=False):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(title, fontsize=8)
    fig.suptitle(suptitle, fontsize=10)
    return fig


def lighting_section(out: Path) -> dict:
    key = ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.1, diffuse=1.0, specular=1.0)
    mat = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.8, 0.2, 0.2), specular=0.8,
                      shininess=30.0)

    # Phong (v.r)^a vs Blinn (n.h)^b, with b = a and with the matched exponent.
    alphas = [5.0, 30.0, 150.0]
    betas = [float(b) for b in blinn_exponent(np.array(alphas))]
    images, titles = [], []
    for a, b in zip(alphas, betas, strict=True):
        images.append(sphere_image(key, eqx_replace(mat, shininess=a), model="phong"))
        titles.append(f"Phong a={a:g}")
        images.append(sphere_image(key, eqx_replace(mat, shininess=a), model="blinn"))
        titles.append(f"Blinn b=a={a:g}")
        images.append(sphere_image(key, eqx_replace(mat, shininess=b), model="blinn"))
        titles.append(f"Blinn matched b={b:.1f}")
    save_figure(grid_figure(images, titles, 3, "Phong vs Blinn (modified Phong) highlights"),
                out / "phong_vs_blinn.png", dpi=100, bbox_inches="tight")

    # Point vs directional vs spot light.
    lights = {
        "point (attenuated)": ds.PointLight(position=(1.5, 1.5, -1.5), diffuse=1.5, specular=1.0,
                                            attenuation=(0.5, 0.3, 0.2)),
        "directional (w = 0)": ds.from_homogeneous((1.0, 1.0, 1.0, 0.0), diffuse=1.0,
                                                   specular=1.0),
        "spot, hard edge": ds.SpotLight(position=(0.0, 0.0, 0.0), direction=(0.1, 0.1, -1.0),
                                        cutoff=12.0, exponent=10.0, diffuse=1.5, specular=1.0),
        "spot, softness 6 deg": ds.SpotLight(position=(0.0, 0.0, 0.0),
                                             direction=(0.1, 0.1, -1.0), cutoff=12.0,
                                             exponent=10.0, diffuse=1.5, specular=1.0,
                                             softness=6.0),
    }
    images = [sphere_image(light, mat) for light in lights.values()]
    save_figure(grid_figure(images, list(lights), 4, "Light types"), out / "light_types.png",
                dpi=100, bbox_inches="tight")

    # Materials that differ only in their modified-Phong parameters (ks and shininess).
    shin = [2.0, 10.0, 50.0, 250.0]
    ks = [0.1, 0.4, 0.9]
    images, titles = [], []
    for k in ks:
        for s in shin:
            images.append(sphere_image(key, eqx_replace(mat, specular=k, shininess=s)))
            titles.append(f"ks={k:g}, s={s:g}")
    save_figure(grid_figure(images, titles, len(shin), "Modified-Phong material grid"),
                out / "material_grid.png", dpi=100, bbox_inches="tight")

    table = {f"{a:g}": float(b / a) for a, b in zip(
        [1.0, 2, 5, 10, 20, 50, 100, 200, 500],
        blinn_exponent(np.array([1.0, 2, 5, 10, 20, 50, 100, 200, 500])), strict=True)}
    return {"blinn_over_phong_exponent": table,
            "figures": ["phong_vs_blinn.png", "light_types.png", "material_grid.png"]}


def eqx_replace(module, **changes):
    import equinox as eqx

    names = list(changes)
    old = [getattr(module, n) for n in names]
    return eqx.tree_at(lambda m: [getattr(m, n) for n in names], module,
                       [jnp.broadcast_to(jnp.asarray(changes[n], o.dtype), o.shape)
                        for n, o in zip(names, old, strict=True)])


def fit_section(out: Path) -> dict:
    """Recover all material coefficients of a sphere from its image, with Levenberg-Marquardt."""
    from diffshade.fitting import fit

    size = 96
    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0))
    light = ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.2, diffuse=(1.0, 0.9, 0.8),
                          specular=1.0, attenuation=(1.0, 0.05, 0.01))

    def render(material):
        rgb = ds.shade(g.points, g.normals, light, material, local_viewer=True,
                       global_ambient=0.1)
        return jnp.where(g.mask[..., None], rgb, 0.0)

    true = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                       specular=(0.5, 0.6, 0.7), shininess=25.0)
    start = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=8.0)
    target = render(true)
    noise = np.random.default_rng(0).normal(scale=0.01, size=target.shape)
    noisy = target + jnp.asarray(noise) * g.mask[..., None]
    free = lambda m: (m.ambient, m.diffuse, m.specular, m.shininess)
    runs = {"noise-free": fit(render, start, target, free=free, progress=True),
            "1% noise": fit(render, start, noisy, free=free, progress=False)}

    fig, axes = plt.subplots(1, 4, figsize=(12, 3))
    for ax, img, title in zip(axes[:3], [render(start), noisy, render(runs["1% noise"].params)],
                              ["start", "target (1% noise)", "fitted"], strict=True):
        ax.imshow(np.clip(np.asarray(img), 0, 1))
        ax.set_title(title)
        ax.axis("off")
    for name, r in runs.items():
        axes[3].semilogy(np.arange(1, r.steps + 1), r.history, marker="o", ms=3, label=name)
    axes[3].set_xlabel("Levenberg-Marquardt step")
    axes[3].set_ylabel("loss 0.5 sum r^2")
    axes[3].legend()
    axes[3].set_title("loss per step")
    save_figure(fig, out / "fit_material.png", dpi=100, bbox_inches="tight")

    def errors(m):
        return {n: float(np.max(np.abs(np.asarray(getattr(m, n)) - np.asarray(getattr(true, n)))
                             / np.abs(np.asarray(getattr(true, n)))))
                for n in ("ambient", "diffuse", "specular", "shininess")}

    return {"figures": ["fit_material.png"],
            "runs": {name: {"converged": r.converged, "steps": r.steps, "loss": r.loss,
                            "seconds": round(r.seconds, 3), "max_relative_error": errors(r.params),
                            "message": r.message}
                     for name, r in runs.items()}}


def contours_section(out: Path) -> dict:
    """Contours of a real terrain over diffshade's hill shading; the Oval of Cassini's regimes."""
    from matplotlib import cbook

    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")
    z = np.asarray(dem["elevation"], np.float64)
    lat = np.radians(0.5 * (float(dem["ymin"]) + float(dem["ymax"])))
    dx, dy = float(dem["dx"]) * 111320.0 * np.cos(lat), float(dem["dy"]) * 110574.0
    normals = ds.terrain_normals(z, dx=dx, dy=dy, vert_exag=2.0)
    sun = ds.DirectionalLight(direction=tuple(ds.sun_direction(315.0, 45.0)), diffuse=1.0,
                              specular=0.0)
    shade = ds.shade(jnp.zeros_like(normals), normals, sun, ds.Material(ambient=0.0, diffuse=1.0),
                     global_ambient=0.0)[..., 0]
    levels = np.arange(np.ceil(z.min() / 50) * 50, z.max(), 50)
    t = time.perf_counter()
    lines = ds.find_contours_multi(z, levels)
    contour_ms = 1e3 * (time.perf_counter() - t)

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    axes[0].imshow(np.asarray(shade), cmap="gray", vmin=0, vmax=1)
    cmap = plt.get_cmap("terrain")
    for lv, ls in zip(levels, lines, strict=True):
        colour = cmap((lv - levels[0]) / max(levels[-1] - levels[0], 1))
        for c in ls:
            axes[0].plot(c[:, 1], c[:, 0], lw=0.5, color=colour, alpha=0.9)
    axes[0].set_title(f"Jacksboro DEM: {sum(map(len, lines))} contours at {len(levels)} levels")
    axes[0].axis("off")
    # Oval of Cassini (x^2 + y^2 + a^2)^2 - 4 a^2 x^2 - b^4 = 0 for a = 1 and several b.
    y, x = np.mgrid[-1.6:1.6:321j, -2.0:2.0:401j]
    counts = {}
    for b, colour in ((0.8, "tab:blue"), (1.0, "tab:purple"), (1.2, "tab:red")):
        f = (x**2 + y**2 + 1.0) ** 2 - 4 * x**2 - b**4
        curves = ds.find_contours(f, 0.0)
        counts[f"b={b:g}"] = len(curves)
        for c in curves:
            axes[1].plot(-2.0 + c[:, 1] * 0.01, -1.6 + c[:, 0] * 0.01, color=colour,
                         label=f"b = {b:g}" if c is curves[0] else None)
    axes[1].set_aspect("equal")
    axes[1].legend()
    axes[1].set_title("Ovals of Cassini, a = 1")
    save_figure(fig, out / "contours.png", dpi=100, bbox_inches="tight")
    return {"figures": ["contours.png"], "dem_levels": len(levels),
            "dem_contours": sum(map(len, lines)), "dem_contour_ms": round(contour_ms, 1),
            "cassini_curve_counts": counts}


def render_section(out: Path) -> dict:
    """The course comparison through the rasterizer: flat vs Gouraud vs Phong on a coarse and a
    fine sphere, the teapot material grid, a spotlight with attenuation on a plane."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from shading_comparison import flat_gouraud_phong, spotlight_plane, teapot_grid

    spheres, pots, spots = flat_gouraud_phong(out), teapot_grid(out), spotlight_plane(out)
    return {"figures": [Path(r["figure"]).name for r in (spheres, pots, spots)],
            "sphere_timings_ms": spheres["timings_ms"], "teapot_triangles": pots["triangles"],
            "spot_attenuations": spots["attenuations"]}


SECTIONS = [("lighting", lighting_section), ("render", render_section), ("fit", fit_section),
            ("contours", contours_section)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="diffshade demo: render, fit, write pictures")
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"jax": jax.__version__, "device": str(jax.devices()[0]), "sections": {}}
    for i, (name, fn) in enumerate(SECTIONS, 1):
        t = time.perf_counter()
        print(f"[{i}/{len(SECTIONS)}] {name} ...", flush=True)
        result = fn(out)
        result["seconds"] = round(time.perf_counter() - t, 2)
        summary["sections"][name] = result
        print(f"[{i}/{len(SECTIONS)}] {name} done in {result['seconds']} s", flush=True)
        save_json(out / "summary.json", summary)
    n_figures = sum(len(r.get("figures", [])) for r in summary["sections"].values())
    print(f"wrote {out / 'summary.json'} and {n_figures} figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
