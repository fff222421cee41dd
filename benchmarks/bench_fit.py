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
5. With `--step` (only this section): the cost of one step of the default solver by how it
   forms and solves the step, on the 16-parameter problem (`problem`: 2 lights + material on
   the analytic sphere, m = 3 H W residuals) at `--step-sizes` (default 128 and 256), float64
   and float32: forward-mode Jacobian (n = 16 JVPs; the default, `jacobian="auto"`),
   Jacobian-free conjugate gradients (`linear_solver="cg"`, default tolerance and a loose one),
   and the reverse-mode Jacobian (m VJPs: hopeless for images, so only at `--rev-sizes`,
   default 32). Per (size, dtype) the fits are called once each (compile time = first call -
   median) and then interleaved (`diffshade.timing.interleaved_ms`) with the same solves
   inside one `jax.jit` of `ds.solve` (no host-side set-up: `fit` traces the render's shape,
   dispatches and copies results, a fixed cost per fit); the table gives steps, CG iterations,
   whole-fit and jitted-solve medians after compilation, per step (jitted solve / steps),
   compile seconds, final loss, the largest parameter error and the ratios to the forward
   Jacobian (fit / jitted solve). Then the pieces of a step, interleaved: one residual
   evaluation, the forward J^T J and J^T r (linearize + 16 JVPs), the linearisation plus 1 and
   plus 16 J^T J v products (JVP + transposed JVP: what CG iterations cost), and the
   reverse-mode J^T J at the reverse sizes. The persistent compilation cache is off in this
   mode, so that compile times are real.

    .venv/bin/python benchmarks/bench_fit.py [--size 256] [--solvers] [--json out.json]
6. With `--texels` (only this section): `fit_texels` with and without restarts on the glossy
   height field of experiments/photometric_stereo.py (12 spiral lights, kd (0.6, 0.45, 0.3),
   ks 0.35, s 20, rendered with `ds.shade`, float64, noise-free and 1% noise given as
   `noise=`) at `--texels-size` (default 64): seconds after compilation (best of `--reps`
   calls after one compiling call), the fraction of texels restarted, explained and more than
   1 degree off.

7. With `--goodness` (only this section): the cost of the goodness-of-fit test inside a fit
   of an 8-bit target at `--size` (the tour sphere; see `goodness_costs`). Measured: 2.0 ms
   of a 0.31 s 10-step fit at 256x256 (0.66%; 30 ms, 6%, before the test took its residuals
   from the error bars' Jacobian instead of a render of its own).
8. With `--checks` (only this section): the cost of the eager value checks (`check_costs`).

    .venv/bin/python benchmarks/bench_fit.py --step [--step-sizes 128 256] [--rev-sizes 32]
        [--reps 3] [--json out.json]
    .venv/bin/python benchmarks/bench_fit.py --texels [--texels-size 64] [--reps 2]
        [--json out.json]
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
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import optimistix as optx  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.fitting import fit  # noqa: E402
from diffshade.raster.gbuffer import sphere_gbuffer  # noqa: E402
from diffshade.timing import interleaved_ms  # noqa: E402


def problem(size, dtype=None):
    """(render, truth, start, free) of the 16-parameter fit at size x size; `dtype` (e.g.
    jnp.float32) casts the G-buffer and the parameters (default: JAX's default float)."""
    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0), dtype=dtype)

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
    if dtype is not None:
        cast = lambda t: jax.tree_util.tree_map(  # noqa: E731
            lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, t)
        true, start = cast(true), cast(start)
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
    ap.add_argument("--step", action="store_true",
                    help="only the cost of a step: fwd vs rev Jacobian vs CG")
    ap.add_argument("--step-sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--rev-sizes", type=int, nargs="*", default=[32])
    ap.add_argument("--reps", type=int, default=3, help="interleaved repetitions (--step)")
    ap.add_argument("--checks", action="store_true",
                    help="only the cost of the eager value checks (render, shade, fit)")
    ap.add_argument("--texels", action="store_true",
                    help="only fit_texels with and without restarts (glossy height field)")
    ap.add_argument("--texels-size", type=int, default=64)
    ap.add_argument("--goodness", action="store_true",
                    help="only the cost of the goodness-of-fit test in a 256^2 fit")
    args = ap.parse_args()
    # sections that run alone
    alone = [("goodness", lambda: goodness_costs(args)),
             ("texels", lambda: texels_restarts(args.texels_size, max(1, args.reps))),
             ("checks", lambda: check_costs(args)), ("step", lambda: step_costs(args))]
    for name, run in alone:
        if getattr(args, name):
            _write(args.json, {name: run()})
            return
    print(f"zero channels, {args.size}x{args.size} ({jax.devices()[0]}):", flush=True)
    summary = {"zero_channels": zero_channels(args.size)}
    print("multi-start:", flush=True)
    summary["multistart"] = multistart()
    if args.solvers:
        summary["solvers"] = solvers_table(args)
    _write(args.json, summary)


def _write(path, summary):
    if path:
        with open(path, "w") as fh:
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


# ----------------------------------------------------------------------------------------------
# 5. The cost of one step: forward vs reverse Jacobian vs Jacobian-free CG

STEP_MODES = {
    "fwd Jacobian (default)": dict(jacobian="fwd"),
    "CG (rtol 1e-6)": dict(linear_solver="cg"),
    "CG (rtol 1e-2)": dict(linear_solver="cg", cg_rtol=1e-2),
    "rev Jacobian": dict(jacobian="rev"),
}


def _errors(fitted, truth, free):
    out = []
    leaves_f, leaves_t = free(fitted), free(truth)
    for i, (a, b) in enumerate(zip(leaves_f, leaves_t, strict=True)):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if i == len(leaves_f) - 1:          # the directional light's direction: a unit vector
            a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        out.append(float(np.max(np.abs(a - b))))
    return max(out)


def _flat_residual(render, start, target, free):
    x0, unravel = ravel_pytree(free(start))

    def f(v):
        return (render(eqx.tree_at(free, start, unravel(v))) - target).ravel().astype(x0.dtype)

    return f, x0


def _step_pieces(render, start, target, free, with_rev, reps):
    """Median ms of the pieces of a step (interleaved)."""
    f, x0 = _flat_residual(render, start, target, free)
    n = x0.shape[0]

    @jax.jit
    def residual(v):
        return f(v)

    @jax.jit
    def fwd_factors(v):
        r, lin = jax.linearize(f, v)
        j = jax.vmap(lin, out_axes=1)(jnp.eye(n, dtype=v.dtype))
        return j.T @ j, j.T @ r

    def products(k):
        @jax.jit
        def run(v):
            _, lin = jax.linearize(f, v)
            lin_t = jax.linear_transpose(lin, v)
            def body(i, u):
                w = lin_t(lin(u))[0]
                return w / jnp.linalg.norm(w)

            return jax.lax.fori_loop(0, k, body, v)
        return run

    one, sixteen = products(1), products(16)
    fns = {"residual": lambda: residual(x0), "fwd J^T J, J^T r": lambda: fwd_factors(x0),
           "linearize + 1 J^T J v": lambda: one(x0), "linearize + 16 J^T J v": lambda: sixteen(x0)}
    out = interleaved_ms(fns, reps=reps)
    out["one J^T J v (CG iteration)"] = (out["linearize + 16 J^T J v"]
                                         - out["linearize + 1 J^T J v"]) / 15
    if with_rev:
        @jax.jit
        def rev_factors(v):
            j = jax.jacrev(f)(v)
            return j.T @ j, j.T @ f(v)

        out |= interleaved_ms({"rev J^T J, J^T r (jacrev)": lambda: rev_factors(x0)}, reps=1)
    return out


def _step_case(size, dtype, args):
    """Rows of one (size, dtype): every mode's fit, timed, and the pieces of a step."""
    render, truth, start, free = problem(size, dtype)
    target = render(truth)
    with_rev = size in args.rev_sizes
    # all modes at the reverse sizes; the reverse-mode Jacobian only there
    modes = {k: v for k, v in STEP_MODES.items() if with_rev or k != "rev Jacobian"}
    kw = dict(free=free, progress=False, uncertainty=False, max_steps=100)

    def run(opts):
        return fit(render, start, target, solver=ds.BoundedLevenbergMarquardt(
            rtol=1e-8, atol=1e-8, **opts), **kw)

    def call(opts):
        return lambda: run(opts).params

    def jitted_solve(opts):
        # the solve alone, inside one jit: no host-side set-up, dispatch or result handling
        solver = ds.BoundedLevenbergMarquardt(rtol=1e-8, atol=1e-8, **opts)
        f = jax.jit(lambda t: ds.solve(render, start, t, free=free, solver=solver,
                                       max_steps=100))
        return lambda: f(target)

    results, first = {}, {}
    for name, opts in modes.items():
        t = time.perf_counter()
        results[name] = run(opts)
        first[name] = time.perf_counter() - t
    fast = {k: call(v) for k, v in modes.items() if k != "rev Jacobian"}
    fast |= {f"{k} (jitted solve)": jitted_solve(v) for k, v in modes.items()
             if k != "rev Jacobian"}
    med = interleaved_ms(fast, reps=args.reps, warmup=1) if fast else {}
    if "rev Jacobian" in modes:   # seconds per fit: one repetition
        med |= interleaved_ms({"rev Jacobian": call(modes["rev Jacobian"])}, reps=1, warmup=0)
    print(f"  {size}x{size}, {jnp.dtype(dtype).name}, m = {3 * size * size} residuals",
          flush=True)
    print(f"    {'mode':24s} {'steps':>5s} {'CG it':>6s} {'fit ms':>9s} {'solve ms':>9s} "
          f"{'ms/step':>8s} {'compile s':>9s} {'final loss':>10s} {'max error':>9s}")
    base = med.get("fwd Jacobian (default)")
    base_solve = med.get("fwd Jacobian (default) (jitted solve)")
    rows = []
    for name in modes:
        r = results[name]
        cg_it = r.cg_steps
        solve_ms = med.get(f"{name} (jitted solve)", med[name])
        row = {"size": size, "dtype": jnp.dtype(dtype).name, "mode": name,
               "options": modes[name], "steps": r.steps, "cg_iterations": cg_it,
               "fit_ms": med[name], "solve_ms": solve_ms,
               "ms_per_step": solve_ms / max(r.steps, 1),
               "compile_s": max(first[name] - med[name] / 1e3, 0.0), "loss": r.loss,
               "max_error": _errors(r.params, truth, free), "message": r.message,
               "ratio_to_fwd": (med[name] / base) if base else None,
               "solve_ratio_to_fwd": (solve_ms / base_solve) if base_solve else None}
        rows.append(row)
        ratio = (f"  {row['ratio_to_fwd']:.2f}x / {row['solve_ratio_to_fwd']:.2f}x fwd"
                 if base and name != "rev Jacobian" else
                 f"  {row['ratio_to_fwd']:.2f}x fwd" if base else "")
        print(f"    {name:24s} {r.steps:5d} {cg_it:6d} {row['fit_ms']:9.1f} {solve_ms:9.1f} "
              f"{row['ms_per_step']:8.1f} {row['compile_s']:9.2f} {r.loss:10.2e} "
              f"{row['max_error']:9.1e}{ratio}", flush=True)
    pieces = _step_pieces(render, start, target, free, with_rev, args.reps)
    print("    pieces (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in pieces.items()),
          flush=True)
    rows.append({"size": size, "dtype": jnp.dtype(dtype).name, "pieces_ms": pieces})
    return rows


def step_costs(args):
    ds.compilation_cache.disable()   # compile times below are real compilations
    sizes = sorted(set(args.step_sizes) | set(args.rev_sizes))
    print(f"cost of a step, 16-parameter problem ({jax.devices()[0]}); times after compilation "
          f"are medians of {args.reps} interleaved fits (the reverse-mode fit: one)", flush=True)
    cases = []
    for size in sizes:
        for dtype in (jnp.float64, jnp.float32):
            cases += _step_case(size, dtype, args)
    return {"device": str(jax.devices()[0]), "reps": args.reps, "cases": cases}


def check_costs(args):
    """`--checks` (only this section): the cost of the eager value checks (every leaf of the
    parameters finite and in its domain, `diffshade._validate.check_values`; in `fit`, the
    fixed leaves in `check_start` as well) against what they guard, on the zero-channel scene
    (icosphere(3), per-fragment shading, `--size`, float64):

    * the check of the whole scene alone (median of 200 calls);
    * an eager `ds.render(scene)` with and without the checks (`nested_checks_done()` skips
      them), interleaved, `--reps` x 5 repetitions; and an eager `ds.shade` of the analytic
      sphere's G-buffer at the same size;
    * one compiled 100-step zero-channel fit (as section 1) with the time spent in the checks
      counted by timed wrappers around every check the fit calls.

    Measured (2-core CPU shared with other jobs, 256x256, float64): the scene check (18
    leaves) 0.08-0.10 ms; an eager render 6.6 ms on a quiet machine (16-40 ms at load 6), so
    the check is 0.2-1.4% of it (the interleaved checked/unchecked medians differ by less than
    their noise, +-1-2 ms); an eager shade of the G-buffer 35-130 ms, its check 0.065 ms; the
    checks inside a 13-step fit 0.75-0.86 ms of 1.4-3.9 s (0.02-0.06%; the budget is 2%).

        .venv/bin/python benchmarks/bench_fit.py --checks [--size 256] [--reps 3] [--json f]
    """
    import statistics

    from diffshade._validate import check_values, nested_checks_done
    from diffshade.fitting import least_squares, multistart
    from diffshade.raster import renderer
    from diffshade.raster import scene as scene_module
    from diffshade.shading import lighting

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import fit_zero_channels as zc

    size = args.size
    truth = zc.make_scene(size, zc.LIGHT, zc.TRUE_MAT)
    light0 = ds.PointLight(position=zc.START_POS, ambient=zc.LIGHT.ambient,
                           diffuse=zc.LIGHT.diffuse, specular=zc.LIGHT.specular,
                           attenuation=zc.LIGHT.attenuation)
    start = zc.make_scene(size, light0, zc.START_MAT)
    out = {"device": str(jax.devices()[0]), "size": size}
    print(f"eager value checks, {size}x{size} ({jax.devices()[0]}):", flush=True)

    check_values(("", truth))
    ts = []
    for _ in range(200):
        t0 = time.perf_counter()
        check_values(("", truth))
        ts.append(time.perf_counter() - t0)
    out["scene_check_ms"] = statistics.median(ts) * 1e3
    print(f"  check of the scene's {len(jax.tree_util.tree_leaves(truth))} leaves: "
          f"{out['scene_check_ms']:.3f} ms", flush=True)

    def unchecked(fn):
        def run():
            with nested_checks_done():
                return fn()
        return run

    g = sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0))
    mat, lights = zc.TRUE_MAT, list(truth.lights)
    cases = {"render": lambda: ds.render(truth),
             "shade": lambda: ds.shade(g.points, g.normals, lights, mat, local_viewer=True)}
    for name, fn in cases.items():
        med = interleaved_ms({"checked": fn, "unchecked": unchecked(fn)}, reps=5 * args.reps,
                             warmup=2)
        extra = med["checked"] - med["unchecked"]
        out[name] = {"checked_ms": med["checked"], "unchecked_ms": med["unchecked"],
                     "check_share": out["scene_check_ms"] / med["unchecked"]}
        print(f"  eager {name:6s}: checked {med['checked']:.2f} ms, unchecked "
              f"{med['unchecked']:.2f} ms (difference {extra:+.2f} ms); the check alone is "
              f"{100 * out[name]['check_share']:.2f}% of it", flush=True)

    spent = [0.0]

    def timed(fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[0] += time.perf_counter() - t0
        return wrapper

    target = ds.render(truth)[..., :3]
    kw = dict(free=zc.FREE, max_steps=100, progress=False, uncertainty=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        fit(start, target, **kw)                                  # compile
        patched = [(m, n, getattr(m, n)) for m, n in (
            (least_squares, "check_start"), (multistart, "check_start"),
            (renderer, "check_values"), (scene_module, "check_values"),
            (lighting, "check_values")) if hasattr(m, n)]
        for m, n, f in patched:
            setattr(m, n, timed(f))
        try:
            t0 = time.perf_counter()
            r = fit(start, target, **kw)
            total = time.perf_counter() - t0
        finally:
            for m, n, f in patched:
                setattr(m, n, f)
    out["fit"] = {"seconds": total, "steps": r.steps, "check_ms": spent[0] * 1e3,
                  "check_share": spent[0] / total}
    print(f"  fit ({r.steps} steps): {total:.2f} s, of which checks {spent[0] * 1e3:.3f} ms "
          f"({100 * spent[0] / total:.4f}%; budget 2%)", flush=True)
    return out


# ----------------------------------------------------------------------------------------------
# 6. fit_texels with and without restarts


def texels_restarts(size, reps):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import photometric_stereo as ps

    lights = ps.lights12()
    x = (np.arange(size) + 0.5) / size * 2 - 1
    gx, gy = np.meshgrid(x, -x)
    _, normals = ps.height_field(gx, gy)
    pts = np.stack([gx, gy, np.zeros_like(gx)], -1)
    mat = ds.Material(ambient=0.0, **ps.GLOSSY)
    shade = jax.jit(lambda lt: ds.shade(pts, normals, lt, mat, global_ambient=0.0))
    clean = np.stack([np.asarray(shade(lt)) for lt in lights])
    sigma = 0.01 * float(clean.max())
    noisy = clean + sigma * np.random.default_rng(0).standard_normal(clean.shape)
    print(f"fit_texels, glossy height field {size}x{size}, 12 lights ({jax.devices()[0]}); "
          f"seconds after compilation, best of {reps}", flush=True)
    rows = []
    for label, data, noise in (("noise-free", clean, None), ("1% noise", noisy, sigma)):
        base = None
        for restarts in (False, True):
            call = lambda d=data, n=noise, rs=restarts: ds.fit_texels(  # noqa: E731
                d, lights, noise=n, restarts=rs, progress=False)
            t = time.perf_counter()
            r = call()
            first = time.perf_counter() - t
            best = float("inf")
            for _ in range(reps):
                t = time.perf_counter()
                r = call()
                best = min(best, time.perf_counter() - t)
            ang = np.degrees(np.arccos(np.clip(np.sum(r.normals * normals, -1), -1, 1)))
            row = {"size": size, "data": label, "restarts": restarts, "seconds": best,
                   "first_call_seconds": first, "restarted": r.restarted_fraction,
                   "explained": r.explained_fraction, "over_1deg": float(np.mean(ang > 1)),
                   "over_0p05deg": float(np.mean(ang > 0.05)),
                   "max_steps": int(r.steps.max())}
            base = best if not restarts else base
            row["ratio_to_no_restarts"] = best / base
            rows.append(row)
            print(f"  {label:10s} restarts={restarts!s:5s}: {best:7.2f} s "
                  f"({row['ratio_to_no_restarts']:.2f}x), first call {first:6.1f} s, restarted "
                  f"{100 * row['restarted']:.1f}%, explained {100 * row['explained']:.1f}%, "
                  f"> 1 deg {100 * row['over_1deg']:.2f}%, > 0.05 deg "
                  f"{100 * row['over_0p05deg']:.2f}%", flush=True)
    return rows



def goodness_costs(args):
    """`--goodness` (only this section): the cost of the goodness-of-fit test (one render of the
    fitted scene's residuals, the chi-squared sums and quantile, where the residual concentrates:
    `least_squares._goodness`) inside `ds.fit` of an 8-bit target (`ds.load_target`: noise
    known, clipped highlight censored). Scene: the README's tour sphere (tetra_sphere(3),
    per-fragment Phong, one point light) at `--size`, float64, kd and the light position free
    (6). The fit is called once (compilation), then `--reps` times with the time inside
    `_goodness` counted by a timed wrapper; medians.

        .venv/bin/python benchmarks/bench_fit.py --goodness [--size 256] [--reps 3] [--json f]
    """
    import statistics
    import tempfile
    import warnings

    import diffshade.fitting.least_squares as ls
    from diffshade.io import save_png

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    from fit_real_targets import FREE as free  # the tour scene, its truth, kd + light free
    from fit_real_targets import scenes

    size = args.size
    start, truth = scenes(size)
    with tempfile.TemporaryDirectory() as tmp:
        target = ds.load_target(save_png(f"{tmp}/t.png", ds.render(truth)[..., :3]))
    spent = []
    inner = ls._goodness

    def timed(*a, **k):
        t = time.perf_counter()
        out = inner(*a, **k)
        spent.append(time.perf_counter() - t)
        return out

    ls._goodness = timed
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds.fit(start, target, free=free, progress=False)          # compiles
            totals, parts = [], []
            for _ in range(max(1, args.reps)):
                spent.clear()
                r = ds.fit(start, target, free=free, progress=False)
                totals.append(r.seconds + sum(spent))
                parts.append(sum(spent))
    finally:
        ls._goodness = inner
    fit_s, good_s = statistics.median(totals), statistics.median(parts)
    out = {"size": size, "steps": r.steps, "explained": r.explained,
           "reduced_chi2": r.reduced_chi2, "fit_seconds": fit_s, "goodness_seconds": good_s,
           "goodness_fraction": good_s / fit_s}
    print(f"goodness of fit at {size}x{size}: {1e3 * good_s:.2f} ms of a {r.steps}-step fit of "
          f"{fit_s:.3f} s ({100 * good_s / fit_s:.2f}%); reduced chi^2 {r.reduced_chi2:.4f}, "
          f"explained {r.explained}", flush=True)
    return out


if __name__ == "__main__":
    main()
