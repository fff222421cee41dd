"""Fit 16 parameters at once (2 lights + material) from 20 random starts, noise-free and noisy.

The problem of benchmarks/bench_fit.py (imported from there): the analytic sphere under an
attenuated point light and a directional light; free are the material's ka, kd, ks (RGB) and
shininess, the point light's position and the directional light's direction (16 numbers, 15
degrees of freedom since a direction is a unit vector). The light colours stay fixed: with both
light and material colours free only the products ka*Ia, kd*Id, ks*Is (per channel and light)
would be identifiable, and with two lights even those only through their different geometry.

Starts: material colours uniform in [0.05, 1], shininess log-uniform in [5, 80], point light
uniform in a box in front of the sphere, directional light a random direction towards the
viewer's hemisphere. Levenberg-Marquardt, max_steps 50.

* noise-free target: success = every parameter within 1e-4 relative error (the direction within
  1e-4 rad);
* 1% Gaussian noise (sigma = 0.01 x max of the target): success = final loss within 1e-6
  (relative) of the loss reached from the true parameters (the global minimum of the noisy
  problem); parameter errors against the truth are reported for the successes.

The failures measured here are one local minimum: the two lights swap roles (the directional
light takes the point light's direction, the point light drifts far away, where its attenuated
light imitates the weak directional one); LM then crawls towards infinity until max_steps.

Batched multi-start: `jax.vmap` over `diffshade.fitting.solve` with Levenberg-Marquardt, against
a loop of the same jitted `solve` over the starts (and the loop of `fit` calls, which adds a
per-step host callback for its loss history). Under vmap the solver's while loop runs until the
LAST start stops (the step limit for starts stuck in a local minimum) and both branches of every
accept/reject condition are evaluated for all starts.

    .venv/bin/python experiments/fit_all.py [--out out/fit_all] [--quick]
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optimistix as optx
from fit_material import (
    ROOT,
    add_noise,
    display,
    parse_args,
    quiet_fit,
    rel_err,
    save_figure,
    write_json,
)

import diffshade as ds
from diffshade.fitting import solve

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_fit import problem  # noqa: E402

NAME = "fit_all"
MAX_STEPS = 50
REPEATS = 2  # timings: minimum of this many runs (other jobs share the 2 cores)
RTOL = ATOL = 1e-8
MAT_FIELDS = ("ambient", "diffuse", "specular", "shininess")


def random_start(rng, like):
    lights, _ = like
    m = ds.Material(ambient=rng.uniform(0.05, 0.5, 3), diffuse=rng.uniform(0.05, 1.0, 3),
                    specular=rng.uniform(0.05, 1.0, 3),
                    shininess=float(np.exp(rng.uniform(math.log(5.0), math.log(80.0)))))
    point = ds.PointLight(position=rng.uniform([-2.5, -2.5, -0.5], [2.5, 2.5, 3.0]),
                          ambient=lights[0].ambient, diffuse=lights[0].diffuse,
                          specular=lights[0].specular, attenuation=lights[0].attenuation)
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.3
    sun = ds.DirectionalLight(direction=d, ambient=lights[1].ambient, diffuse=lights[1].diffuse,
                              specular=lights[1].specular)
    return ([point, sun], m)


def errors(params, truth) -> dict:
    (p, s), m = params
    (tp, ts), tm = truth
    out = {f"material.{n}": rel_err(getattr(m, n), getattr(tm, n)) for n in MAT_FIELDS}
    out["point.position"] = rel_err(p.position, tp.position)
    a = np.asarray(s.direction) / np.linalg.norm(s.direction)
    b = np.asarray(ts.direction) / np.linalg.norm(ts.direction)
    # the angle from the chord: arccos loses half the digits near 0; the chord is exact to rounding
    out["sun.direction_rad"] = float(2 * np.arcsin(min(1.0, np.linalg.norm(a - b) / 2)))
    return out


def loss_of(render, params, target) -> float:
    return 0.5 * float(jnp.sum((render(params) - target) ** 2))


def index_tree(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def run_loop(render, starts, target, free, truth, criterion, fitted):
    rows, seconds = [], 0.0
    for k, st in enumerate(starts):
        r = quiet_fit(render, st, target, free=free, max_steps=MAX_STEPS, rtol=RTOL, atol=ATOL)
        e = errors(r.params, truth)
        row = {"start": k, "converged": r.converged, "steps": r.steps, "seconds": r.seconds,
               "loss": r.loss, "errors": e, "max_error": max(e.values()),
               "fitted_point_position": np.asarray(r.params[0][0].position),
               "fitted_sun_direction": np.asarray(r.params[0][1].direction)
               / float(np.linalg.norm(r.params[0][1].direction)),
               "fitted_shininess": float(r.params[1].shininess)}
        row["success"] = bool(criterion(row))
        rows.append(row)
        fitted.append(r.params)
        seconds += r.seconds
    return rows, seconds


def summarize(rows, seconds) -> dict:
    ok = [r for r in rows if r["success"]]
    return {"n_starts": len(rows), "successes": len(ok), "success_rate": len(ok) / len(rows),
            "steps_median_success": float(np.median([r["steps"] for r in ok])) if ok else None,
            "steps_max_success": max(r["steps"] for r in ok) if ok else None,
            "seconds_median_success": float(np.median([r["seconds"] for r in ok])) if ok else None,
            "seconds_all_starts": seconds,
            "max_error_success": max(r["max_error"] for r in ok) if ok else None,
            "median_max_error_success": (float(np.median([r["max_error"] for r in ok]))
                                         if ok else None),
            "failed_losses": [r["loss"] for r in rows if not r["success"]]}


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size, n_starts = (24, 4) if quick else (32, 20)
    render, truth, _, free = problem(size)
    target = render(truth)
    rng = np.random.default_rng(0)
    starts = [random_start(rng, truth) for _ in range(n_starts)]

    # Compile once (from the truth), so the per-start seconds below are solve time only.
    warm = quiet_fit(render, truth, target, free=free, max_steps=MAX_STEPS, rtol=RTOL, atol=ATOL)
    compile_s = warm.seconds
    clean_fits, noisy_fits = [], []
    clean_rows, clean_s = run_loop(render, starts, target, free, truth,
                                   lambda r: r["max_error"] <= 1e-4, clean_fits)
    clean = summarize(clean_rows, clean_s)
    print(f"[{NAME}] noise-free: {clean['successes']}/{n_starts} successes, median steps "
          f"{clean['steps_median_success']}, {clean_s:.1f} s for all starts", flush=True)

    noisy_target, sigma = add_noise(target, 0.01, seed=3)
    ref = quiet_fit(render, truth, noisy_target, free=free, max_steps=MAX_STEPS, rtol=RTOL,
                    atol=ATOL)
    noisy_rows, noisy_s = run_loop(render, starts, noisy_target, free, truth,
                                   lambda r: r["loss"] <= ref.loss * (1 + 1e-6), noisy_fits)
    noisy = summarize(noisy_rows, noisy_s)
    noisy["reference_loss_from_truth"] = ref.loss
    noisy["reference_errors_from_truth"] = errors(ref.params, truth)
    noisy["noise_sigma"] = sigma
    print(f"[{NAME}] 1% noise: {noisy['successes']}/{n_starts} successes, median max error "
          f"{noisy['median_max_error_success']}", flush=True)

    # Batched multi-start: vmap over solve (target passed as an argument, see the README).
    batched = {}
    try:
        solver = optx.LevenbergMarquardt(rtol=RTOL, atol=ATOL)
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *starts)
        fn = jax.jit(jax.vmap(lambda p0, t: solve(render, p0, t, free=free, solver=solver,
                                                  max_steps=MAX_STEPS), in_axes=(0, None)))
        tc = time.perf_counter()
        compiled = fn.lower(stacked, target).compile()
        batched_compile = time.perf_counter() - tc
        # Interleaved repeats; wall time (min) and this process's CPU time (all threads), the
        # latter less sensitive to other jobs on the machine.
        # The loop is timed as a loop of the same jitted `solve` (no per-step history callback,
        # which `fit` adds), so that the comparison isolates vmap.
        one = jax.jit(lambda p0, t: solve(render, p0, t, free=free, solver=solver,
                                          max_steps=MAX_STEPS))
        one_c = one.lower(starts[0], target).compile()
        batched_times, loop_times = [], []
        for _ in range(REPEATS):
            tr, cr = time.perf_counter(), time.process_time()
            fitted = jax.block_until_ready(compiled(stacked, target))
            batched_times.append((time.perf_counter() - tr, time.process_time() - cr))
            tr, cr = time.perf_counter(), time.process_time()
            for st in starts:
                jax.block_until_ready(one_c(st, target))
            loop_times.append((time.perf_counter() - tr, time.process_time() - cr))
        batched_s, batched_cpu = (min(t[i] for t in batched_times) for i in (0, 1))
        loop_s, loop_cpu = (min(t[i] for t in loop_times) for i in (0, 1))
        b_rows = []
        for k in range(n_starts):
            p = index_tree(fitted, k)
            e = errors(p, truth)
            b_rows.append({"start": k, "max_error": max(e.values()),
                           "loss": loss_of(render, p, target)})
        b_ok = [r["max_error"] <= 1e-4 for r in b_rows]
        agree = [abs(b["max_error"] - c["max_error"]) <= 1e-6 or (b["max_error"] > 1e-4) ==
                 (c["max_error"] > 1e-4) for b, c in zip(b_rows, clean_rows, strict=True)]
        batched = {"works": True, "successes": int(sum(b_ok)), "success_rate": sum(b_ok) / n_starts,
                   "same_outcome_as_loop": bool(all(agree)), "seconds": batched_s,
                   "compile_seconds": batched_compile, "loop_seconds": loop_s,
                   "loop_of": "the same jitted solve, one start at a time",
                   "fit_loop_seconds": clean_s,
                   "speedup_vs_loop": loop_s / batched_s,
                   "cpu_seconds": batched_cpu, "loop_cpu_seconds": loop_cpu,
                   "cpu_speedup_vs_loop": loop_cpu / batched_cpu,
                   "batched_repeats_wall_cpu": batched_times, "loop_repeats_wall_cpu": loop_times,
                   "timing": f"minimum of {REPEATS} interleaved repeats each, wall and process "
                             "CPU time (the machine is shared)",
                   "loop_total_steps": int(sum(r["steps"] for r in clean_rows)),
                   "batched_lane_steps": "every start runs until the last one stops "
                                         f"(<= {MAX_STEPS} x {n_starts})"}
        ratio = loop_cpu / batched_cpu
        batched["verdict_caveat"] = (
            "timings on this shared 2-core machine vary by up to 10x between repeats (see the "
            "*_repeats fields); the work count is the stable measure: the loop takes "
            f"{batched['loop_total_steps']} solver steps, the batched solve "
            f"{MAX_STEPS} x {n_starts} = {MAX_STEPS * n_starts} start-steps")
        batched["verdict"] = ("batched is faster" if ratio > 1.15 else
                              "about the same work: each vmapped step is cheaper per start, but "
                              "the vmapped while loop runs every start until the slowest (stuck) "
                              "start reaches max_steps and lax.cond becomes select (both "
                              "branches every step)" if ratio > 1 / 1.15 else
                              "batched is slower: the vmapped while loop runs every start until "
                              "the slowest (stuck) start reaches max_steps, and lax.cond "
                              "becomes select (both branches every step); the loop stops each "
                              "start at its own convergence")
        print(f"[{NAME}] batched vmap(solve): {batched['successes']}/{n_starts} successes, "
              f"{batched_s:.2f} s vs loop {loop_s:.2f} s wall, {batched_cpu:.2f} vs "
              f"{loop_cpu:.2f} s CPU (min of {REPEATS}; compile {batched_compile:.1f} s)",
              flush=True)
    except Exception as err:  # report the failure instead of hiding it
        batched = {"works": False, "error": f"{type(err).__name__}: {str(err)[:500]}"}
        print(f"[{NAME}] batched vmap(solve) failed: {err}", file=sys.stderr)

    # Figure: success/failure of each start (max error) and a success and a failure image.
    fig, ax = plt.subplots(1, 4, figsize=(12, 2.8))
    ax[0].semilogy([r["max_error"] + 1e-16 for r in clean_rows], "o", label="noise-free")
    ax[0].semilogy([r["max_error"] + 1e-16 for r in noisy_rows], "x", label="1% noise")
    ax[0].axhline(1e-4, color="k", lw=0.5)
    ax[0].set_xlabel("start", fontsize=8)
    ax[0].set_ylabel("max relative parameter error", fontsize=8)
    ax[0].legend(fontsize=7)
    ax[0].tick_params(labelsize=7)
    ax[1].imshow(display(target))
    ax[1].set_title("target", fontsize=8)
    bad = [r for r in clean_rows if not r["success"]]
    show = [("a success", next((r for r in clean_rows if r["success"]), None)),
            ("a failure (local minimum)", bad[0] if bad else None)]
    for a, (label, row) in zip(ax[2:], show, strict=True):
        if row is not None:
            a.imshow(display(render(clean_fits[row["start"]])))
            a.set_title(f"{label}: start {row['start']}, loss {row['loss']:.1e}", fontsize=8)
    for a in ax[1:]:
        a.axis("off")
    fig.suptitle(f"16 parameters (2 lights + material) from {n_starts} random starts", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")

    result = {
        "experiment": NAME, "quick": quick, "seed": 0, "noise_seed": 3, "size": size,
        "free": ["material.ambient (3)", "material.diffuse (3)", "material.specular (3)",
                 "material.shininess", "point.position (3)", "sun.direction (3, unit vector)"],
        "n_params": 16, "solver": f"LevenbergMarquardt(rtol=atol={RTOL}), max_steps {MAX_STEPS}",
        "compile_seconds": compile_s, "noise_free": clean, "noisy": noisy, "batched": batched,
        "runs_noise_free": clean_rows, "runs_noisy": noisy_rows,
        "identifiability": ("light colours fixed; with light and material colours both free "
                            "only their products per term and channel are identifiable"),
        "seconds_total": time.perf_counter() - t0,
    }
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
