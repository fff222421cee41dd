"""Photometric stereo: per-texel albedo, specular maps, shininess and normals from 12 lights.

Two surfaces, each with a spatially varying Blinn-Phong material, seen by the orthographic
camera of photometric stereo (viewer (0, 0, 1)) under 12 known directional lights in two rings
(a spiral, elevations 80 to 42 degrees):

1. a textured hemisphere (checkered albedo, specular strength and shininess varying across it);
2. a height field: the Jacksboro fault DEM of matplotlib's sample data, block-averaged to 64 x 64,
   heights scaled to [0, 0.12] over the unit square, normals from `diffshade.terrain_normals`
   (median slope about 25 degrees), albedo by elevation band, a specular layer on gentle slopes.

Images are rendered with `diffshade.shade` (one light per image, no ambient term), once
noise-free and once with 1% Gaussian noise (sigma = 0.01 x the brightest sample). `fit_texels`
recovers the maps; Woodham's Lambertian closed form is reported beside it.

Then the glossy case of the wrong-basin issue, on real OpenGL images: a glossy height field
(a sine pattern and a bump, slopes up to about 40 degrees) and a glossy sphere (r^2 < 0.85),
Blinn-Phong kd (0.6, 0.45, 0.3), ks 0.35, s 20, rendered by Mesa's llvmpipe with the GLSL
per-fragment shader (`diffshade.reference.glsl.render_glsl(shading="phong")`, float32
framebuffer; a mesh with a vertex at every pixel centre, so the true normal of each texel is
its vertex's). Each is fitted noise-free without and with restarts (`restarts=False / True`,
noise floor estimated from the population), and with 1% noise (given as `noise=`) with and
without restarts, where the fitted loss is compared with the truth's (the loss of the
noise-free image against the noisy one). Reported per fit: the normal-angle error (median,
p95, fraction > 1 degree, fraction > 0.05 degree), the fractions restarted, explained,
specular-determined and converged, the steps and the time. Without GL the section is skipped
(and says why in the JSON).

    .venv/bin/python experiments/photometric_stereo.py [--out docs/img] [--size 64]

Writes results/photometric_stereo.json and photometric_stereo_<surface>.png (true and fitted
albedo and normals, error maps of the albedo and the normal angle) under --out, atomically.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.io import save_figure, save_json  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
NAME = "photometric_stereo"


def lights12():
    """12 directional lights on a spiral: azimuth steps of 137.5 degrees, elevation from 80 down
    to 42 degrees. Rings of equal elevation leave a frontal texel unable to tell kd from ks
    (every light has the same n.l and n.h there); a spiral does not."""
    out = []
    for i in range(12):
        a = np.radians(137.5) * i
        t = np.tan(np.radians(10.0 + 38.0 * i / 11))
        out.append(ds.DirectionalLight(direction=(t * np.cos(a), t * np.sin(a), 1.0),
                                       diffuse=1.0, specular=1.0))
    return out


def sphere_surface(n):
    x = (np.arange(n) + 0.5) / n * 2 - 1
    gx, gy = np.meshgrid(x, -x)
    r2 = gx**2 + gy**2
    mask = r2 < 0.85
    normals = np.stack([gx, gy, np.sqrt(np.maximum(1 - r2, 0.0))], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    check = ((np.floor((gx + 1) * 4) + np.floor((gy + 1) * 4)) % 2).astype(bool)
    kd = np.where(check[..., None], [0.75, 0.35, 0.2], [0.2, 0.45, 0.7])
    kd = kd * (0.8 + 0.2 * (gy[..., None] + 1) / 2)
    ks = np.repeat((0.25 + 0.25 * (gx + 1) / 2)[..., None], 3, -1)
    s = 10.0 + 30.0 * (gy + 1) / 2
    return dict(normals=normals, mask=mask, diffuse=kd, specular=ks, shininess=s)


def dem_surface(n):
    from matplotlib.cbook import get_sample_data

    z = np.asarray(get_sample_data("jacksboro_fault_dem.npz")["elevation"], dtype=np.float64)
    z = z[:z.shape[0] // n * n, :z.shape[1] // n * n]
    by, bx = z.shape[0] // n, z.shape[1] // n
    z = z[:by * n, :bx * n].reshape(n, by, n, bx).mean((1, 3))
    z = (z - z.min()) / (z.max() - z.min())                     # 0..1
    normals = np.asarray(ds.terrain_normals(z, dx=1.0 / n, dy=1.0 / n, vert_exag=0.12))
    slope = np.degrees(np.arccos(normals[..., 2]))
    bands = np.array([[0.25, 0.45, 0.2], [0.55, 0.5, 0.3], [0.6, 0.4, 0.3], [0.8, 0.8, 0.8]])
    kd = bands[np.clip((z * 4).astype(int), 0, 3)]
    ks = np.repeat(np.where(slope < 20, 0.4, 0.1)[..., None], 3, -1)
    s = 8.0 + 40.0 * z
    return dict(normals=normals, mask=np.ones((n, n), bool), diffuse=kd, specular=ks,
                shininess=s, max_slope_deg=float(slope.max()))


def render(surface, lights):
    n = surface["normals"]
    h, w, _ = n.shape
    x = (np.arange(w) + 0.5) / w * 2 - 1
    y = 1 - (np.arange(h) + 0.5) / h * 2
    gx, gy = np.meshgrid(x, y)
    pts = np.stack([gx, gy, np.zeros_like(gx)], -1)
    mat = ds.Material(ambient=0.0, diffuse=surface["diffuse"], specular=surface["specular"],
                      shininess=surface["shininess"])
    return np.stack([np.asarray(ds.shade(pts, n, lt, mat, global_ambient=0.0))
                     for lt in lights])


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def angle_stats(ang):
    """Normal-angle error statistics (degrees) of the issue's target."""
    return dict(median=float(np.median(ang)), p95=float(np.percentile(ang, 95)),
                max=float(np.max(ang)), frac_over_1deg=float(np.mean(ang > 1.0)),
                frac_over_0p05deg=float(np.mean(ang > 0.05)))


def fit_stats(r, m):
    """What fit_texels says about itself over the texels `m`."""
    return dict(restarted=float(r.restarted[m].mean()), explained=float(r.explained[m].mean()),
                specular_determined=float(r.specular_determined[m].mean()),
                converged=float(r.converged[m].mean()), max_steps=int(r.steps[m].max()),
                at_max_steps=float(np.mean(r.reason[m] == 0)),
                noise_estimate=r.noise_estimate, seconds=r.seconds)


def errors(r, surf):
    m = surf["mask"] & r.mask
    ang = angle_deg(r.normals, surf["normals"])
    wood = angle_deg(r.woodham_normals, surf["normals"])
    kd = np.abs(r.diffuse - surf["diffuse"]).max(-1)
    ks = np.abs(r.specular - surf["specular"]).max(-1)
    s_rel = np.abs(r.shininess - surf["shininess"]) / surf["shininess"]
    q = lambda a: dict(median=float(np.median(a[m])), p95=float(np.percentile(a[m], 95)),
                       max=float(np.max(a[m])))
    return dict(texels=int(m.sum()), converged=float(r.converged[m].mean()),
                normal_deg=q(ang), woodham_normal_deg=q(wood), diffuse_abs=q(kd),
                specular_abs=q(ks), shininess_rel=q(s_rel),
                median_steps=float(np.median(r.steps[m])),
                stderr_normal_deg_median=float(np.degrees(np.median(r.normal_stderr[m]))),
                normal_angle=angle_stats(ang[m])) | fit_stats(r, m), ang, kd


def figure(name, surf, fits, out_dir):
    fig, axes = plt.subplots(2, 4, figsize=(15, 7.5))
    m = surf["mask"]
    show_n = lambda n: np.where(m[..., None], (np.nan_to_num(n) + 1) / 2, 1.0)
    show_c = lambda c: np.where(m[..., None], np.clip(np.nan_to_num(c), 0, 1), 1.0)
    axes[0, 0].imshow(show_c(surf["diffuse"]))
    axes[0, 0].set_title("true albedo kd")
    axes[0, 1].imshow(show_n(surf["normals"]))
    axes[0, 1].set_title("true normals (n+1)/2")
    (r0, _, _), (r1, ang, kd_err) = fits["noise-free"], fits["1% noise"]
    panels = [(axes[0, 2], show_c(r0.diffuse), "fitted kd (noise-free)"),
              (axes[0, 3], show_n(r0.normals), "fitted normals (noise-free)"),
              (axes[1, 0], show_c(r1.diffuse), "fitted kd (1% noise)"),
              (axes[1, 1], show_n(r1.normals), "fitted normals (1% noise)")]
    for ax, im, title in panels:
        ax.imshow(im)
        ax.set_title(title)
    for ax, data, title in ((axes[1, 2], kd_err, "|kd error| (1% noise)"),
                            (axes[1, 3], ang, "normal error, degrees (1% noise)")):
        im = ax.imshow(np.where(m, data, np.nan), cmap="magma")
        ax.set_title(title)
        fig.colorbar(im, ax=ax, fraction=0.046)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"photometric stereo, {name}: 12 lights, fit_texels")
    fig.tight_layout()
    return save_figure(fig, Path(out_dir) / f"{NAME}_{name}.png")


# ----------------------------------------------------------------------------------------------
# The glossy surfaces of the wrong-basin issue, rendered by Mesa

GLOSSY = dict(diffuse=(0.6, 0.45, 0.3), specular=0.35, shininess=20.0)


def height_field(gx, gy):
    """(heights, unit normals) of the glossy height field at (gx, gy) in [-1, 1]^2."""
    g = 0.2 * np.exp(-((gx - 0.3) ** 2 + (gy + 0.2) ** 2) / 0.1)
    zx = 0.45 * np.cos(3 * gx + 0.5) * np.cos(2.5 * gy) - 20 * (gx - 0.3) * g
    zy = -0.375 * np.sin(3 * gx + 0.5) * np.sin(2.5 * gy) - 20 * (gy + 0.2) * g
    z = 0.15 * np.sin(3 * gx + 0.5) * np.cos(2.5 * gy) + g
    n = np.stack([-zx, -zy, np.ones_like(zx)], -1)
    return z, n / np.linalg.norm(n, axis=-1, keepdims=True)


def sphere_field(gx, gy):
    r2 = np.minimum(gx**2 + gy**2, 0.95)
    z = np.sqrt(1 - r2)
    n = np.stack([gx, gy, z], -1)
    return z, n / np.linalg.norm(n, axis=-1, keepdims=True)


def mesa_images(field, n, lights):
    """(K, n, n, 3) float64 images rendered by llvmpipe (GLSL per-fragment Blinn-Phong) of the
    surface `field` and the true normals (n, n, 3). The mesh has a vertex at every pixel
    centre (and a ring beyond), so each texel's interpolated normal is its vertex's."""
    import gl_reference as glr

    x = (np.arange(-1, n + 1) + 0.5) / n * 2 - 1
    vx, vy = np.meshgrid(x, -x)
    z, nv = field(vx, vy)
    verts = np.stack([vx, vy, 0.3 * z - 2.0], -1).reshape(-1, 3)
    idx = np.arange((n + 2) ** 2).reshape(n + 2, n + 2)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3),
                            np.stack([a, c, b], -1).reshape(-1, 3)])
    mat = ds.Material(ambient=0.0, **GLOSSY)
    proj = glr.ortho(-1, 1, -1, 1, 0.5, 10.0)
    imgs = [glr.render_glsl(verts, nv.reshape(-1, 3), faces, [lt], mat, np.eye(4), proj, n, n,
                            shading="phong", global_ambient=0.0)[..., :3] for lt in lights]
    return np.stack(imgs).astype(np.float64), nv[1:-1, 1:-1]


def glossy_mesa(size, lights, rng):
    """The Mesa section: rows per surface and fit."""
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    import gl_reference as glr

    ok, why = glr.gl_available()
    if not ok:
        print(f"glossy Mesa surfaces skipped: {why}", flush=True)
        return {"skipped": why}
    x = (np.arange(size) + 0.5) / size * 2 - 1
    gx, gy = np.meshgrid(x, -x)
    out = {"material": GLOSSY, "renderer": glr.renderer_string("core")}
    for name, field, mask in (("glossy_height_field", height_field, np.ones_like(gx, bool)),
                              ("glossy_sphere", sphere_field, gx**2 + gy**2 < 0.85)):
        clean, normals = mesa_images(field, size, lights)
        sigma = 0.01 * float(clean.max())
        noisy = clean + sigma * rng.standard_normal(clean.shape)
        truth_loss = 0.5 * np.sum((noisy - clean) ** 2, (0, 3))
        slope = angle_deg(normals, np.array([0.0, 0.0, 1.0]))
        rows = {"texels": int(mask.sum()), "max_slope_deg": float(slope[mask].max()),
                "noise_sigma": sigma}
        for label, data, kw in (
                ("noise-free, no restarts", clean, dict(restarts=False)),
                ("noise-free", clean, dict()),
                ("1% noise, no restarts", noisy, dict(restarts=False, noise=sigma)),
                ("1% noise", noisy, dict(noise=sigma))):
            r = ds.fit_texels(data, lights, mask=mask, progress=False, max_steps=200, **kw)
            ang = angle_deg(r.normals, normals)[mask]
            row = dict(normal_angle=angle_stats(ang)) | fit_stats(r, mask)
            wrong = ang > 1.0
            row["wrong_basin_median_loss"] = (float(np.median(r.loss[mask][wrong]))
                                              if wrong.any() else None)
            row["median_loss"] = float(np.median(r.loss[mask]))
            if data is noisy:
                row["loss_at_or_below_truth"] = float(np.mean(
                    r.loss[mask] <= truth_loss[mask] * (1 + 1e-9)))
            rows[label] = row
            a = row["normal_angle"]
            print(f"{name:20s} {label:24s}: angle median {a['median']:.1e}, p95 "
                  f"{a['p95']:.1e}, > 1 deg {100 * a['frac_over_1deg']:.2f}%, > 0.05 deg "
                  f"{100 * a['frac_over_0p05deg']:.2f}%; restarted "
                  f"{100 * row['restarted']:.1f}%, explained {100 * row['explained']:.1f}%, "
                  f"determined {100 * row['specular_determined']:.1f}%"
                  + (f", loss <= truth {100 * row['loss_at_or_below_truth']:.1f}%"
                     if "loss_at_or_below_truth" in row else "")
                  + f", {row['seconds']:.1f} s", flush=True)
        out[name] = rows
    return out


def main(out_dir=None, size=64, results_dir=None):
    out_dir = Path(out_dir) if out_dir is not None else ROOT / "docs" / "img"
    t0 = time.perf_counter()
    lights = lights12()
    rng = np.random.default_rng(0)
    result = dict(lights=len(lights), size=size, noise="sigma = 0.01 x max sample",
                  surfaces={})
    for name, surf in (("sphere", sphere_surface(size)), ("dem", dem_surface(size))):
        imgs = render(surf, lights)
        sigma = 0.01 * float(imgs.max())
        fits, rows = {}, {}
        for label, data in (("noise-free", imgs),
                            ("1% noise", imgs + sigma * rng.standard_normal(imgs.shape))):
            r = ds.fit_texels(data, lights, mask=surf["mask"], progress=False,
                              max_steps=200)
            row, ang, kd_err = errors(r, surf)
            rows[label] = row
            fits[label] = (r, ang, kd_err)
            print(f"{name:6s} {label:10s}: normals median {row['normal_deg']['median']:.2e} deg"
                  f" (Woodham {row['woodham_normal_deg']['median']:.2e}), kd median "
                  f"{row['diffuse_abs']['median']:.2e}, converged {100 * row['converged']:.1f}%, "
                  f"{row['seconds']:.1f} s", flush=True)
        if "max_slope_deg" in surf:
            rows["max_slope_deg"] = surf["max_slope_deg"]
        result["surfaces"][name] = rows
        result["surfaces"][name]["figure"] = str(figure(name, surf, fits, out_dir))
    result["glossy_mesa"] = glossy_mesa(size, lights, rng)
    result["seconds"] = time.perf_counter() - t0
    folder = Path(results_dir) if results_dir is not None else ROOT / "results"
    save_json(folder / f"{NAME}.json", result)
    print(f"done in {result['seconds']:.0f} s", flush=True)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="folder of the figures (default docs/img)")
    ap.add_argument("--size", type=int, default=64)
    args = ap.parse_args()
    main(args.out, args.size)
