"""The main job: `diffshade demo` (the package's diffshade.demo) plus the material fit below.

    make demo                              # = diffshade demo --out out
    .venv/bin/python experiments/demo.py --out out

Writes the PNGs, `summary.json` and `index.html` of `diffshade demo` under --out, and this
script's extra section, a material fit with and without noise (`fit_material.png`). Every step
prints one progress line; files are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade import demo  # noqa: E402
from diffshade.io import save_figure  # noqa: E402
from diffshade.raster.gbuffer import sphere_gbuffer  # noqa: E402


def fit_section(out: Path) -> dict:
    """Recover all material coefficients of a sphere from its image: `fit(scene, target)` with
    the bounded Levenberg-Marquardt, error bars from one noisy image."""
    from diffshade.fitting import fit

    size = 96
    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0))
    light = ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.2, diffuse=(1.0, 0.9, 0.8),
                          specular=1.0, attenuation=(1.0, 0.05, 0.01))
    true = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                       specular=(0.5, 0.6, 0.7), shininess=25.0)
    start = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=8.0)
    scene = ds.Scene(g, [light], start, global_ambient=0.1, local_viewer=True)
    target = ds.render(scene.replace(material=true))[..., :3]
    noise = np.random.default_rng(0).normal(scale=0.01, size=target.shape)
    noisy = target + jnp.asarray(noise) * g.mask[..., None]
    free = lambda s: (s.material.ambient, s.material.diffuse, s.material.specular,  # noqa: E731
                      s.material.shininess)
    runs = {"noise-free": fit(scene, target, free=free, progress=True),
            "1% noise": fit(scene, noisy, free=free, mask=g.mask, progress=False)}

    fig, axes = plt.subplots(1, 4, figsize=(12, 3))
    for ax, img, title in zip(axes[:3], [ds.render(scene)[..., :3], noisy,
                                         ds.render(runs["1% noise"].params)[..., :3]],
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

    noisy_fit = runs["1% noise"]
    return {"figures": ["fit_material.png"],
            "runs": {name: {"converged": r.converged, "steps": r.steps, "loss": r.loss,
                            "seconds": round(r.seconds, 3),
                            "max_relative_error": errors(r.params.material),
                            "message": r.message}
                     for name, r in runs.items()},
            "stderr_1%_noise": {n: np.asarray(getattr(noisy_fit.stderr.material, n)).tolist()
                                for n in ("ambient", "diffuse", "specular", "shininess")}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="diffshade demo: render, fit, write pictures")
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--only", action="append", default=None, metavar="SECTION",
                    help="run only this section (repeatable)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    sections = demo.SECTIONS + [("fit_material", lambda out, log: fit_section(out))]
    demo.run(Path(args.out), sections=sections, only=args.only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
