"""Two metaballs fitted from an image: an implicit field's parameters through marching cubes.

Field: f(p) = r1^2 / (|p - c1|^2 + eps) + r2^2 / (|p - c2|^2 + eps), sampled on a G^3 grid over
[-1, 1]^3 (G = 24; 20 with --quick); the surface is f = 1 (``marching_cubes_static``, dense,
fixed capacity), turned into a mesh by ``ds.Mesh.from_triangles`` (invalid slots collapsed, the
normals those of the sampled field's gradient) and rendered with per-fragment Blinn-Phong at
64 x 64 (48 with --quick), ``antialias=True``, twice: shaded (Blinn-Phong, one point light) and
silhouette only (emission: a white shape on black, only the edges carry the parameters).

Parameters (6): the centres' x and y (c1 = (x1, y1, 0), c2 = (x2, y2, 0)) and the radii
r1, r2. The target is rendered from the true parameters with antialias off, 4 x 4 supersampled
and box-filtered (area coverage, what a camera sees), so the antialiased model is not the
target's own renderer. The start is the truth moved by 0.12 in each centre coordinate and the
radii by -15% / +15%.

Gradients flow pixels -> antialiased edges and shading -> vertices -> marching_cubes_static's
edge interpolation -> field samples -> parameters. The fit is ``ds.fit(render_fn, params0,
target, free=lambda p: p)`` (bounded Levenberg-Marquardt, forward-mode Jacobian), at most 20
steps (12 with --quick); the same fit with antialias off for comparison (its gradient sees
only the shading inside the silhouette). The parameter error per step is the error of the
best point the solver had evaluated when that step's progress line was reported (a Levenberg-
Marquardt iterate is the best point evaluated so far), recorded with a host callback in the
render function with the loss 0.5 sum (image - target)^2 of that point; its last value is
checked against the fitted parameters.

Writes results/fit_isosurface.json and out/fit_isosurface/fit_isosurface.png.

    .venv/bin/python experiments/fit_isosurface.py [--out out/fit_isosurface] [--quick]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import diffshade as ds
from diffshade.io import save_json
from diffshade.raster.scene import rasterize_scene

ROOT = Path(__file__).resolve().parents[1]
NAME = "fit_isosurface"
NAMES = ("x1", "y1", "x2", "y2", "r1", "r2")
TRUE = np.array([-0.32, 0.05, 0.34, -0.08, 0.30, 0.24])
START = TRUE + np.array([0.12, -0.12, -0.12, 0.12, -0.045, 0.036])
EPS = 1e-3
LEVEL = 1.0
LIGHT = ds.PointLight(position=(2.0, 2.0, 3.0))
MATERIALS = {
    "shaded": ds.Material(ambient=(0.1, 0.1, 0.1), diffuse=(0.7, 0.5, 0.3),
                          specular=(0.3, 0.3, 0.3), shininess=20.0),
    "silhouette": ds.Material(ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(0, 0, 0),
                              emission=(1.0, 1.0, 1.0)),
}
SUPER = 4                        # supersampling of the target


def field(points, p):
    """The metaballs' field at points (..., 3) for parameters p (6,)."""
    c1 = jnp.stack([p[0], p[1], 0.0])
    c2 = jnp.stack([p[2], p[3], 0.0])
    d1 = jnp.sum((points - c1) ** 2, -1)
    d2 = jnp.sum((points - c2) ** 2, -1)
    return p[4] ** 2 / (d1 + EPS) + p[5] ** 2 / (d2 + EPS)


class Problem:
    """The grid, camera and capacities of one size: `mesh(p)`, `scene(p, n, antialias)`,
    `render(p, antialias)` (traceable: rasterizes with a fixed capacity) and `target()`."""

    def __init__(self, grid: int, size: int, max_triangles: int | None = None):
        self.grid, self.size = grid, size
        xs = jnp.linspace(-1.0, 1.0, grid)
        self.points = jnp.stack(jnp.meshgrid(xs, xs, xs, indexing="ij"), -1)
        self.spacing = 2.0 / (grid - 1)
        if max_triangles is None:   # twice the triangles of the start and the truth
            counts = [int(ds.marching_cubes_static(field(self.points, jnp.asarray(q)), LEVEL,
                                                   capacity="auto").count)
                      for q in (TRUE, START)]
            max_triangles = 2 * max(counts)
        self.max_triangles = max_triangles
        caps = []
        for q in (TRUE, START):
            cam = self.camera(size)
            counts = ds.count_chunks(self.mesh(jnp.asarray(q)), model_view=cam.view_matrix,
                                     projection=cam.projection, width=size, height=size)
            caps.append(max(counts.values()))
        self.capacity = 2 * max(caps)

    @staticmethod
    def camera(n):
        return ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=40.0, width=n, height=n)

    def mesh(self, p):
        tris = ds.marching_cubes_static(field(self.points, p), LEVEL,
                                        max_triangles=self.max_triangles,
                                        spacing=(self.spacing,) * 3)
        return ds.Mesh.from_triangles(tris, origin=(-1.0, -1.0, -1.0))

    def scene(self, p, n, antialias, kind="shaded"):
        return ds.Scene(self.mesh(p), [LIGHT], MATERIALS[kind], self.camera(n), shading="phong",
                        antialias=antialias)

    def render(self, p, antialias, kind="shaded"):
        scene = self.scene(p, self.size, antialias, kind)
        frags = rasterize_scene(scene, capacity=self.capacity)
        return ds.render(scene, fragments=frags)[..., :3]

    def target(self, kind="shaded", p=TRUE):
        n = self.size * SUPER
        img = np.asarray(ds.render(self.scene(jnp.asarray(p), n, False, kind)),
                         np.float64)[..., :3]
        return img.reshape(self.size, SUPER, self.size, SUPER, 3).mean((1, 3))


def run_fit(problem: Problem, target, antialias: bool, max_steps: int, kind: str = "shaded"):
    """One fit; returns its row (per-step loss and parameter error) and the fitted parameters."""
    evals = []                   # (loss, params) of every primal evaluation of the renderer
    tgt = jnp.asarray(target)

    def record(p, loss):
        evals.append((float(loss), np.asarray(p, np.float64)))

    def render_fn(p):
        img = problem.render(p, antialias, kind)
        jax.debug.callback(record, p, 0.5 * jnp.sum((img - tgt) ** 2))
        return img

    steps = [dict(step=0, loss=None, param_error=float(np.linalg.norm(START - TRUE)))]

    def progress(row):
        loss, best = min(evals, key=lambda e: e[0])
        steps.append(dict(step=row["step"], loss=loss,
                          param_error=float(np.linalg.norm(best - TRUE))))

    t0 = time.perf_counter()
    res = ds.fit(render_fn, jnp.asarray(START), tgt, free=lambda p: p, max_steps=max_steps,
                 progress=progress, uncertainty=False)
    wall = time.perf_counter() - t0
    fitted = np.asarray(res.params, np.float64)
    err = float(np.linalg.norm(fitted - TRUE))
    if len(steps) > 1 and not np.isclose(steps[-1]["param_error"], err, rtol=1e-6, atol=1e-9):
        raise RuntimeError(f"per-step record ({steps[-1]['param_error']}) disagrees with the "
                           f"fitted parameters ({err})")
    steps[0]["loss"] = evals[0][0] if evals else None     # the first evaluation: the start
    row = dict(kind=kind, antialias=antialias, steps=int(res.steps), converged=bool(res.converged),
               loss=float(res.loss), start_error=float(np.linalg.norm(START - TRUE)),
               param_error=err, fitted=dict(zip(NAMES, fitted.tolist(), strict=True)),
               abs_errors=dict(zip(NAMES, np.abs(fitted - TRUE).tolist(), strict=True)),
               history=steps, seconds=wall)
    return row, fitted


def figure(problem, targets, rows, fits, path):
    """Per material: target, start, fitted with antialias on and off, and the convergence."""
    kinds = list(targets)
    fig, axes = plt.subplots(len(kinds), 5, figsize=(15, 3.1 * len(kinds)), layout="constrained",
                             squeeze=False)
    for i, kind in enumerate(kinds):
        imgs = [("target (4x4 supersampled)", targets[kind]),
                ("start", problem.render(jnp.asarray(START), True, kind)),
                ("fitted, antialias on", problem.render(jnp.asarray(fits[kind, True]), True, kind)),
                ("fitted, antialias off",
                 problem.render(jnp.asarray(fits[kind, False]), False, kind))]
        for ax, (title, img) in zip(axes[i, :4], imgs, strict=True):
            ax.imshow(np.clip(np.asarray(img), 0, 1))
            ax.set_title(f"{kind}: {title}", fontsize=9)
            ax.axis("off")
        ax = axes[i, 4]
        for row in rows:
            if row["kind"] != kind:
                continue
            h = row["history"]
            lab = "antialias " + ("on" if row["antialias"] else "off")
            ax.semilogy([r["step"] for r in h], [r["param_error"] for r in h], "o-", ms=3,
                        label=f"{lab}: |p - p_true|")
            ax.semilogy([r["step"] for r in h], [r["loss"] for r in h], "--", lw=1,
                        label=f"{lab}: loss")
        ax.set_xlabel("LM step")
        ax.legend(fontsize=7)
        ax.set_title(f"{kind}: convergence", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / NAME)
    ap.add_argument("--json", type=Path, default=ROOT / "results" / f"{NAME}.json")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    grid, size, max_steps = (20, 48, 12) if args.quick else (24, 64, 20)
    problem = Problem(grid, size)
    targets = {kind: problem.target(kind) for kind in MATERIALS}
    rows, fits = [], {}
    for kind in MATERIALS:
        for aa in (True, False):
            row, fitted = run_fit(problem, targets[kind], aa, max_steps, kind)
            rows.append(row)
            fits[kind, aa] = fitted
            print(f"{kind:10s} antialias={aa!s:5s}  steps {row['steps']:3d}  parameter error "
                  f"{row['start_error']:.3e} -> {row['param_error']:.3e}  loss "
                  f"{row['loss']:.3e}  ({row['seconds']:.1f} s)")
    fig = figure(problem, targets, rows, fits, args.out / f"{NAME}.png")
    plt.close(fig)
    save_json(args.json, {"grid": grid, "size": size, "level": LEVEL, "names": list(NAMES),
                          "true": TRUE.tolist(), "start": START.tolist(),
                          "max_triangles": problem.max_triangles,
                          "capacity": problem.capacity, "cases": rows})
    return rows


if __name__ == "__main__":
    main()
