"""The course's shading comparisons, rendered with diffshade.render.

1. Flat vs Gouraud vs Phong shading on a coarse (64 triangles) and a fine (4096 triangles) sphere
   built by subdividing a tetrahedron: faceting, Gouraud's smeared and misplaced highlight on the
   coarse mesh, Phong's per-pixel highlight.
2. The teapot material grid: one teapot (this package's own Bezier-patch teapot), nine materials
   that differ only in their modified-Phong (Blinn) parameters: shininess across, ks down. The
   nine images are one `jax.vmap` over a batched Material.
3. A spotlight with distance attenuation on a plane: per-pixel (Phong) shading, Gouraud on a coarse
   grid (the spot is lost between vertices), and three attenuation settings.

    .venv/bin/python experiments/shading_comparison.py [--out out/shading_comparison] [--docs]

Writes PNGs under --out, results/shading_comparison.json (parameters, timings), and with --docs
the small README pictures docs/img/render_*.png. `main(out_dir)` returns the same dict, so that
experiments/demo.py can call it. Deterministic (no randomness).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade import transforms as T  # noqa: E402
from diffshade.geometry import plane, teapot, tetra_sphere  # noqa: E402
from diffshade.io import save_figure, save_json, save_png  # noqa: E402
from diffshade.raster import render  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAME = "shading_comparison"
SIZE = 192
BACKGROUND = (0.06, 0.06, 0.08, 1.0)


def _grid(images, titles, ncols, title, row_labels=None):
    nrows = int(np.ceil(len(images) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.1 * ncols, 2.25 * nrows), squeeze=False)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
        for s in ax.spines.values():
            s.set_visible(False)
    for ax, img, t in zip(axes.flat, images, titles, strict=False):
        ax.imshow(np.clip(np.asarray(img)[..., :3], 0, 1), interpolation="nearest")
        ax.set_title(t, fontsize=8)
    if row_labels:
        for r, lab in enumerate(row_labels):
            axes[r, 0].set_ylabel(lab, fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def _timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, (time.perf_counter() - t0) * 1e3


def sphere_scene():
    """Camera, lights and material of the sphere comparison."""
    lights = [ds.PointLight(position=(2.0, 2.5, 2.0), ambient=0.05, diffuse=(1.0, 0.95, 0.9),
                            specular=1.0),
              ds.DirectionalLight(direction=(-1.0, -0.2, 0.6), diffuse=(0.15, 0.2, 0.3),
                                  specular=0.0)]
    mat = ds.Material(ambient=(0.25, 0.1, 0.08), diffuse=(0.75, 0.25, 0.15), specular=0.7,
                      shininess=40.0)
    return dict(lights=lights, material=mat, model_view=T.translate((0.0, 0.0, -3.2)),
                projection=T.perspective(40.0, 1.0, 0.5, 20.0))


def flat_gouraud_phong(out: Path, size: int = SIZE) -> dict:
    """Flat / Gouraud / Phong on a coarse and a fine tetrahedron sphere."""
    sc = sphere_scene()
    images, titles, times = [], [], {}
    for k in (2, 5):
        mesh = tetra_sphere(k)
        for shading in ("flat", "gouraud", "phong"):
            fn = lambda mesh=mesh, shading=shading: render(
                mesh, sc["lights"], sc["material"], model_view=sc["model_view"],
                projection=sc["projection"], width=size, height=size, shading=shading,
                background=BACKGROUND)
            _, first = _timed(fn)
            img, ms = _timed(fn)
            images.append(img)
            titles.append(f"{shading}, {mesh.n_faces} triangles")
            times[f"{shading}_{mesh.n_faces}"] = {"first_call_ms": first, "ms": ms}
            save_png(out / f"sphere_{mesh.n_faces}_{shading}.png", np.clip(img, 0, 1))
    fig = _grid(images, titles, 3, "Flat vs Gouraud vs Phong shading (Blinn-Phong lighting)")
    figure = save_figure(fig, out / "flat_gouraud_phong.png", dpi=90, bbox_inches="tight")
    return {"figure": figure, "timings_ms": times,
            "images": images}


def teapot_materials(shininess=(5.0, 25.0, 120.0), specular=(0.15, 0.45, 0.9)):
    """Nine materials differing only in shininess (across) and ks (down), batched (9,)."""
    ss, kk = np.meshgrid(np.asarray(shininess), np.asarray(specular))
    return ds.Material(ambient=jnp.tile(jnp.array([0.2, 0.12, 0.05]), (9, 1)),
                       diffuse=jnp.tile(jnp.array([0.65, 0.4, 0.15]), (9, 1)),
                       specular=jnp.asarray(np.repeat(kk.reshape(-1, 1), 3, 1)),
                       emission=jnp.zeros((9, 3)), shininess=jnp.asarray(ss.ravel()),
                       alpha=jnp.ones(9)), ss.ravel(), kk.ravel()


def teapot_grid(out: Path, size: int = 160, n: int = 8) -> dict:
    """The same teapot with nine modified-Phong materials (one vmap over the materials)."""
    mesh = teapot(n)
    light = [ds.PointLight(position=(-2.5, -4.0, 5.0), ambient=0.1, diffuse=1.0, specular=1.0)]
    mv = T.look_at((0.0, -5.2, 3.0), (0.15, 0.0, 0.85), (0.0, 0.0, 1.0))
    proj = T.perspective(38.0, 1.0, 0.5, 30.0)
    mats, ss, kk = teapot_materials()
    fn = jax.vmap(lambda m: render(mesh, light, m, model_view=mv, projection=proj, width=size,
                                   height=size, shading="phong", lights_in="world",
                                   background=BACKGROUND))
    _, first = _timed(lambda: fn(mats))
    imgs, ms = _timed(lambda: fn(mats))
    titles = [f"shininess {s:g}, ks {k:g}" for s, k in zip(ss, kk, strict=True)]
    fig = _grid(list(imgs), titles, 3, "One teapot, materials differing only in shininess and ks")
    for i, img in enumerate(imgs):
        save_png(out / f"teapot_{i}.png", np.clip(np.asarray(img), 0, 1))
    figure = save_figure(fig, out / "teapot_grid.png", dpi=90, bbox_inches="tight")
    return {"figure": figure, "triangles": mesh.n_faces,
            "shininess": ss.tolist(), "ks": kk.tolist(),
            "timings_ms": {"vmap_9_first_call": first, "vmap_9": ms}, "images": list(imgs)}


def spotlight_plane(out: Path, size: int = SIZE) -> dict:
    """A spotlight with attenuation on a plane: Phong vs coarse Gouraud, three attenuations."""
    mv = T.look_at((0.0, -3.2, 3.0), (0.0, 0.2, 0.0), (0.0, 0.0, 1.0))
    proj = T.perspective(45.0, 1.0, 0.5, 30.0)
    mat = ds.Material(ambient=0.2, diffuse=(0.8, 0.8, 0.7), specular=0.3, shininess=20.0)

    def spot(att):
        return ds.SpotLight(position=(0.3, 0.0, 1.6), direction=(-0.2, 0.3, -1.0), cutoff=28.0,
                            exponent=12.0, ambient=0.05, diffuse=(1.0, 0.9, 0.7), specular=0.8,
                            attenuation=att)

    cases = [("phong, 128x128 quads", plane(4.0, 4.0, 128, 128), "phong", (1.0, 0.0, 0.0)),
             ("gouraud, 8x8 quads", plane(4.0, 4.0, 8, 8), "gouraud", (1.0, 0.0, 0.0)),
             ("gouraud, 128x128 quads", plane(4.0, 4.0, 128, 128), "gouraud", (1.0, 0.0, 0.0)),
             ("phong, kl = 0.5", plane(4.0, 4.0, 1, 1), "phong", (1.0, 0.5, 0.0)),
             ("phong, kq = 0.5", plane(4.0, 4.0, 1, 1), "phong", (1.0, 0.0, 0.5)),
             ("phong, kc = 2", plane(4.0, 4.0, 1, 1), "phong", (2.0, 0.0, 0.0))]
    images, titles, times = [], [], {}
    for title, mesh, shading, att in cases:
        fn = lambda mesh=mesh, shading=shading, att=att: render(
            mesh, [spot(att)], mat, model_view=mv, projection=proj, width=size, height=size,
            shading=shading, lights_in="world", background=BACKGROUND)
        img, ms = _timed(fn)
        images.append(img)
        titles.append(title)
        times[title] = ms
    for i, img in enumerate(images):
        save_png(out / f"spot_{i}.png", np.clip(np.asarray(img), 0, 1))
    fig = _grid(images, titles, 3, "Spotlight (cutoff 28 deg, exponent 12) with attenuation")
    figure = save_figure(fig, out / "spotlight_plane.png", dpi=90, bbox_inches="tight")
    return {"figure": figure, "timings_ms": times,
            "attenuations": [c[3] for c in cases], "images": images}


def _strip(images, path: Path, scale: int = 1) -> str:
    """A small horizontal strip PNG of some images (for the README)."""
    row = np.concatenate([np.clip(np.asarray(i)[..., :3], 0, 1)[::scale, ::scale]
                          for i in images], 1)
    return save_png(path, row)


def main(out_dir: str | os.PathLike = f"out/{NAME}", *, docs: bool = False) -> dict:
    out = Path(out_dir)
    t0 = time.perf_counter()
    spheres = flat_gouraud_phong(out)
    print(f"[{NAME}] spheres: {spheres['figure']}", flush=True)
    pots = teapot_grid(out)
    print(f"[{NAME}] teapots: {pots['figure']}", flush=True)
    spots = spotlight_plane(out)
    print(f"[{NAME}] spotlight: {spots['figure']}", flush=True)
    result = {
        "figures": {"flat_gouraud_phong": spheres["figure"], "teapot_grid": pots["figure"],
                    "spotlight_plane": spots["figure"]},
        "spheres": {"timings_ms": spheres["timings_ms"], "size": SIZE},
        "teapots": {k: pots[k] for k in ("triangles", "shininess", "ks", "timings_ms")},
        "spotlight": {"timings_ms": spots["timings_ms"], "attenuations": spots["attenuations"]},
        "jax": jax.__version__, "dtype": str(jnp.result_type(float)),
        "total_s": time.perf_counter() - t0,
    }
    if docs:
        img = ROOT / "docs" / "img"
        result["docs"] = [
            _strip(spheres["images"][:3] + spheres["images"][3:], img / "render_shading.png", 2),
            _strip(pots["images"][::4], img / "render_teapots.png", 1),
            _strip([spots["images"][i] for i in (0, 1, 4)], img / "render_spotlight.png", 2),
        ]
    save_json(ROOT / "results" / f"{NAME}.json", result)
    print(f"[{NAME}] done in {result['total_s']:.1f} s", flush=True)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=f"out/{NAME}")
    ap.add_argument("--docs", action="store_true", help="also write docs/img/render_*.png")
    args = ap.parse_args()
    main(args.out, docs=args.docs)
