"""A teapot's pose fitted from real OpenGL images: translation and rotation from edges.

Scene: the Utah teapot (`ds.teapot(4)`, 896 faces, z up), turned y up, scaled to 1.45 units
long and seen from (0, 0, 3) with a 30 degree field of view at 128 x 128 (64 with --quick).
Truth: a pose a little off the canonical one. Targets, each rendered by Mesa's llvmpipe
(`diffshade.reference`, the world-space vertices posed in NumPy with SciPy's rotation, not
with diffshade's Transform):

* shaded: per-fragment Blinn-Phong, one point light;
* silhouette: emission only (a white teapot on black: only the edges carry the pose).

Start: the truth's translation off by 10% of the teapot's size (0.145 units) and its rotation
off by 10 degrees, along fixed random directions (`--seed`). Fit: `ds.fit(scene, target,
free=lambda s: (s.objects[0].transform.translation, s.objects[0].transform.rotation))` with
`antialias=True` (the edges carry the gradient), at most 60 steps; the same fit coarse to fine
(`coarse_to_fine=(4, 2, 1)`: blurred images first, at most 15 steps per stage, 60 in all),
which widens the basin; and the plain fit with antialias off for comparison. The rotation error
is the angle of R_fit^T R_true.

Writes results/fit_pose.json and out/fit_pose/fit_pose.png.

    .venv/bin/python experiments/fit_pose.py [--out out/fit_pose] [--quick] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial.transform import Rotation

import diffshade as ds
from diffshade.io import save_json

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
NAME = "fit_pose"
FREE = lambda s: (s.objects[0].transform.translation,          # noqa: E731
                  s.objects[0].transform.rotation)
TRUE_POSE = dict(translation=(-0.05, -0.36, 0.05), rotation=(-88.0, 12.0, 4.0), scale=0.4)
SIZE = 1.45                      # the posed teapot's length (units)
LIGHT = ds.PointLight(position=(2.0, 2.0, 3.0))
MATERIALS = {
    "shaded": ds.Material(ambient=(0.1, 0.1, 0.1), diffuse=(0.7, 0.5, 0.3),
                          specular=(0.4, 0.4, 0.4), shininess=20.0),
    "silhouette": ds.Material(ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(0, 0, 0),
                              emission=(1.0, 1.0, 1.0)),
}


def camera(n):
    return ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=30.0, width=n, height=n)


def scene(pose, n, material, antialias):
    return ds.Scene(ds.teapot(4), [LIGHT], material, camera(n), shading="phong",
                    transform=ds.Transform(**pose), antialias=antialias)


def mesa_target(pose, n, material):
    """The teapot posed in NumPy (p' = t + R (s p), SciPy's rotation vector in degrees) and
    drawn by llvmpipe with per-fragment lighting."""
    import gl_reference as glr

    glr.require_gl()
    mesh = ds.teapot(4)
    rot = Rotation.from_rotvec(np.asarray(pose["rotation"]), degrees=True).as_matrix()
    v = np.asarray(mesh.vertices, np.float64) * pose["scale"] @ rot.T + np.asarray(
        pose["translation"])
    nrm = np.asarray(mesh.normals, np.float64) @ rot.T
    cam = camera(n)
    img = glr.render_glsl(v, nrm, np.asarray(mesh.faces), [LIGHT], material,
                          np.asarray(cam.model_view), np.asarray(cam.projection), n, n,
                          shading="phong", global_ambient=0.2)
    return np.asarray(img, np.float64)[..., :3]


def start_pose(seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    return dict(translation=tuple(np.asarray(TRUE_POSE["translation"])
                                  + 0.1 * SIZE * d / np.linalg.norm(d)),
                rotation=tuple((Rotation.from_rotvec(10.0 * axis / np.linalg.norm(axis),
                                                     degrees=True)
                                * Rotation.from_rotvec(TRUE_POSE["rotation"], degrees=True))
                               .as_rotvec(degrees=True)),
                scale=TRUE_POSE["scale"])


def pose_errors(transform):
    t = np.asarray(transform.translation) - np.asarray(TRUE_POSE["translation"])
    r_fit = Rotation.from_rotvec(np.asarray(transform.rotation), degrees=True)
    r_true = Rotation.from_rotvec(TRUE_POSE["rotation"], degrees=True)
    return float(np.linalg.norm(t)), float(np.degrees((r_fit.inv() * r_true).magnitude()))


COARSE_TO_FINE = (4, 2, 1)        # blur widths (pixels) of the coarse-to-fine stages


def run_case(kind, n, seed, antialias, target, coarse_to_fine=False):
    start = scene(start_pose(seed), n, MATERIALS[kind], antialias)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the step limit: in the row
        result = ds.fit(start, jnp.asarray(target), free=FREE,
                        max_steps=15 if coarse_to_fine else 60, progress=False,
                        uncertainty=False,
                        coarse_to_fine=COARSE_TO_FINE if coarse_to_fine else None)
    wall = time.perf_counter() - t0
    dt, dr = pose_errors(result.params.objects[0].transform)
    return dict(kind=kind, antialias=antialias, coarse_to_fine=coarse_to_fine, seed=seed,
                steps=int(result.steps),
                converged=bool(result.converged), translation_error=dt, rotation_error_deg=dr,
                loss=float(result.loss), seconds=wall), result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / NAME)
    ap.add_argument("--json", type=Path, default=ROOT / "results" / f"{NAME}.json")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    n = 64 if args.quick else 128
    rows, images = [], {}
    for kind in ("shaded", "silhouette"):
        target = mesa_target(TRUE_POSE, n, MATERIALS[kind])
        for aa, c2f in ((True, False), (True, True), (False, False)):
            row, result = run_case(kind, n, args.seed, aa, target, c2f)
            rows.append(row)
            print(f"{kind:10s} antialias={aa!s:5s} coarse_to_fine={c2f!s:5s}  steps "
                  f"{row['steps']:3d}  translation error {row['translation_error']:.2e}  "
                  f"rotation error {row['rotation_error_deg']:.3f} deg  ({row['seconds']:.1f} s)")
            if c2f:
                start_img = ds.render(scene(start_pose(args.seed), n, MATERIALS[kind], True))
                images[kind] = (target, np.asarray(start_img)[..., :3],
                                np.asarray(ds.render(result.params))[..., :3])
    args.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 3, figsize=(9, 6.2), layout="constrained")
    for i, kind in enumerate(images):
        for j, (title, img) in enumerate(zip(("target (Mesa)", "start", "fitted coarse to fine"),
                                             images[kind], strict=True)):
            axes[i, j].imshow(np.clip(img, 0, 1))
            axes[i, j].set_title(f"{kind}: {title}", fontsize=9)
            axes[i, j].axis("off")
    fig.savefig(args.out / f"{NAME}.png", dpi=110)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    save_json(args.json, {"size": n, "true_pose": TRUE_POSE, "cases": rows})
    return rows


if __name__ == "__main__":
    main()
