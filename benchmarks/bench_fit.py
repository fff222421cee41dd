"""Fitting 16 parameters at once (2 lights + material) on a 128x128 analytic sphere:
Levenberg-Marquardt vs BFGS vs Adam (optax through optimistix), same problem, same run.

Free: material ka, kd, ks (RGB) and shininess, the point light's position and the directional
light's direction (16 numbers); light colours fixed (only light x material products are
identifiable). Noise-free target; float64. For each solver: steps and seconds (after compilation)
to reach the loss LM converges to (or 1e-9 of the start, whichever is larger), compile time
separately.

    .venv/bin/python benchmarks/bench_fit.py [--size 128] [--adam-steps 3000]
"""

from __future__ import annotations

import argparse
import json
import warnings

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import optimistix as optx  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.fitting import fit  # noqa: E402
from diffshade.raster.gbuffer import sphere_gbuffer  # noqa: E402


def problem(size):
    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0))

    def render(params):
        lights, material = params
        rgb = ds.shade(g.points, g.normals, lights, material, local_viewer=True,
                       global_ambient=0.1)
        return jnp.where(g.mask[..., None], rgb, 0.0)

    true = ([ds.PointLight(position=(1.5, 2.0, 0.5), ambient=0.1, diffuse=(1.0, 0.9, 0.8),
                           specular=1.0, attenuation=(1.0, 0.05, 0.01)),
             ds.DirectionalLight(direction=(-1.0, 0.5, 1.0), ambient=0.05,
                                 diffuse=(0.3, 0.35, 0.5), specular=0.5)],
            ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                        specular=(0.5, 0.6, 0.7), shininess=30.0))
    start = ([ds.PointLight(position=(1.0, 1.5, 1.0), ambient=0.1, diffuse=(1.0, 0.9, 0.8),
                            specular=1.0, attenuation=(1.0, 0.05, 0.01)),
              ds.DirectionalLight(direction=(-0.5, 0.8, 1.0), ambient=0.05,
                                  diffuse=(0.3, 0.35, 0.5), specular=0.5)],
             ds.Material(ambient=0.2, diffuse=0.5, specular=0.4, shininess=15.0))
    free = lambda p: (p[1].ambient, p[1].diffuse, p[1].specular, p[1].shininess,
                      p[0][0].position, p[0][1].direction)
    return render, true, start, free


def steps_to(history, level):
    best = np.minimum.accumulate(history)
    hit = np.nonzero(best <= level)[0]
    return int(hit[0]) + 1 if hit.size else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--adam-steps", type=int, default=3000)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    render, true, start, free = problem(args.size)
    target = render(true)
    loss0 = 0.5 * float(jnp.sum((render(start) - target) ** 2))

    solvers = {
        "LevenbergMarquardt": (optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10), 100),
        "BFGS": (optx.BFGS(rtol=1e-10, atol=1e-10), 2000),
        "Adam (lr 0.02)": (optx.OptaxMinimiser(optax.adam(0.02), rtol=1e-12, atol=1e-12),
                           args.adam_steps),
    }
    rows = {}
    for name, (solver, max_steps) in solvers.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # non-convergence is in the table
            first = fit(render, start, target, free=free, solver=solver, max_steps=max_steps,
                        progress=False)
            r = fit(render, start, target, free=free, solver=solver, max_steps=max_steps,
                    progress=False)
        rows[name] = dict(steps=r.steps, seconds=r.seconds, compile_s=first.seconds - r.seconds,
                          loss=r.loss, converged=r.converged, history=r.history)
    level = max(rows["LevenbergMarquardt"]["loss"], 1e-9 * loss0)
    print(f"fit of 16 parameters (2 lights + material), {args.size}x{args.size}, float64, "
          f"{jax.devices()[0]}; start loss {loss0:.3e}, target level {level:.3e}")
    print(f"  {'solver':22s} {'steps':>6s} {'to level':>9s} {'s (run)':>8s} {'s to level':>10s}"
          f" {'compile s':>9s} {'final loss':>11s}")
    summary = {"size": args.size, "start_loss": loss0, "level": level, "solvers": {}}
    for name, row in rows.items():
        k = steps_to(row["history"], level)
        t_level = row["seconds"] * k / row["steps"] if k else None
        summary["solvers"][name] = {kk: v for kk, v in row.items() if kk != "history"} | {
            "steps_to_level": k, "seconds_to_level": t_level}
        print(f"  {name:22s} {row['steps']:6d} {k if k else '-':>9} {row['seconds']:8.3f} "
              f"{t_level if t_level else float('nan'):10.3f} {row['compile_s']:9.2f} "
              f"{row['loss']:11.3e}")
    lm = summary["solvers"]["LevenbergMarquardt"]
    for name in ("BFGS", "Adam (lr 0.02)"):
        other = summary["solvers"][name]
        if other["steps_to_level"]:
            print(f"  {name}: {other['steps_to_level'] / lm['steps_to_level']:.1f}x the steps, "
                  f"{other['seconds_to_level'] / lm['seconds_to_level']:.1f}x the time of LM")
        else:
            print(f"  {name}: did not reach the level in {other['steps']} steps "
                  f"(best loss {other['loss']:.3e})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=2)


if __name__ == "__main__":
    main()
