"""Fitting benchmarks, each comparison in the same run (times after compilation, float64 unless
stated; the machine is shared, so read the ratios):

1. Zero channels (experiments/fit_zero_channels.py's problem, 256x256 icosphere, per-fragment
   shading, 13 free parameters, true ka = (1, 0, 1), kd = ks = (1, 0.8, 0)): the default bounded
   Levenberg-Marquardt against optimistix's LevenbergMarquardt on the previous softplus/exp maps;
   float64 and float32 (bounded only). Steps, seconds, max error.
2. Multi-start: K = 8 starts of the 16-parameter problem (2 lights + material, 32x32), one
   vmapped solve against a loop of K compiled single fits.
3. Checked mode: the zero-channel fit with `checked=True` (equinox.error_if on every free leaf at
   every residual evaluation) against `checked=False`.
4. With `--solvers`: LM vs BFGS vs Adam on the 16-parameter problem at 128x128 (`problem`, also
   used by experiments/fit_all.py and fit_solvers.py).

    .venv/bin/python benchmarks/bench_fit.py [--size 256] [--solvers] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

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


def _timed(fn, repeats=2):
    """(result, min seconds) of `fn()` after one warm-up (compilation) call."""
    fn()
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def zero_channels(size):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import fit_zero_channels as zc

    rows = {}
    light0 = ds.PointLight(position=zc.START_POS, ambient=zc.LIGHT.ambient,
                           diffuse=zc.LIGHT.diffuse, specular=zc.LIGHT.specular,
                           attenuation=zc.LIGHT.attenuation)
    for dtype in (jnp.float64, jnp.float32):
        truth = zc.make_scene(size, zc.LIGHT, zc.TRUE_MAT, dtype)
        start = zc.make_scene(size, light0, zc.START_MAT, dtype)
        target = ds.render(truth)[..., :3]
        solvers = {"bounded LM": None}
        if dtype == jnp.float64:
            solvers["optx LM + softplus map"] = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
        for name, solver in solvers.items():
            kw = dict(free=zc.FREE, max_steps=100, progress=False, uncertainty=False)
            if solver is not None:
                kw["solver"] = solver
            for checked in ((True, False) if name == "bounded LM" else (True,)):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    r, sec = _timed(lambda kw=kw, c=checked, s0=start, t=target: fit(
                        s0, t, checked=c, **kw), repeats=2 if solver is None else 1)
                label = f"{name}, {jnp.dtype(dtype).name}" + ("" if checked else ", unchecked")
                rows[label] = {"steps": r.steps, "seconds": sec, "loss": r.loss,
                               "max_error": max(zc.errors(r.params).values()),
                               "message": r.message}
                print(f"  {label:38s} {r.steps:4d} steps {sec:8.3f} s  max error "
                      f"{rows[label]['max_error']:.1e}  {r.message}", flush=True)
    return rows


def multistart(k=8):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import fit_all

    render, truth, start, free = problem(32)
    target = render(truth)
    kw = dict(free=free, bounds=fit_all.BOUNDS, max_steps=50, progress=False,
              uncertainty=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        draws = fit(render, start, target, starts=k, key=jax.random.key(0), **kw)
        each = [jax.tree.map(lambda x, i=i: x[i], draws.starts.starts) for i in range(k)]
        _, vm = _timed(lambda: fit(render, start, target, starts=draws.starts.starts, **kw))
        _, lp = _timed(lambda: [fit(render, st, target, **kw) for st in each])
    print(f"  {k} starts, 16 parameters, 32x32: vmapped {vm:.3f} s, loop {lp:.3f} s "
          f"({lp / vm:.2f}x); steps per start {list(map(int, draws.starts.steps))}", flush=True)
    return {"K": k, "vmapped_seconds": vm, "loop_seconds": lp, "speedup": lp / vm,
            "steps": [int(x) for x in draws.starts.steps]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256, help="zero-channel image size")
    ap.add_argument("--solvers", action="store_true", help="also LM vs BFGS vs Adam")
    ap.add_argument("--solver-size", type=int, default=128)
    ap.add_argument("--adam-steps", type=int, default=3000)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    print(f"zero channels, {args.size}x{args.size} ({jax.devices()[0]}):", flush=True)
    summary = {"zero_channels": zero_channels(args.size)}
    print("multi-start:", flush=True)
    summary["multistart"] = multistart()
    if args.solvers:
        summary["solvers"] = solvers_table(args)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=2)


def solvers_table(args):
    render, true, start, free = problem(args.solver_size)
    target = render(true)
    loss0 = 0.5 * float(jnp.sum((render(start) - target) ** 2))

    solvers = {
        "LevenbergMarquardt": (ds.BoundedLevenbergMarquardt(rtol=1e-10, atol=1e-10), 100),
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
    print(f"fit of 16 parameters (2 lights + material), {args.solver_size}^2, float64, "
          f"{jax.devices()[0]}; start loss {loss0:.3e}, target level {level:.3e}")
    print(f"  {'solver':22s} {'steps':>6s} {'to level':>9s} {'s (run)':>8s} {'s to level':>10s}"
          f" {'compile s':>9s} {'final loss':>11s}")
    summary = {"size": args.solver_size, "start_loss": loss0, "level": level, "solvers": {}}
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
    return summary


if __name__ == "__main__":
    main()
