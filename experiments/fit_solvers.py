"""Levenberg-Marquardt vs BFGS vs Adam on the same 16-parameter fit: steps and seconds to a loss.

The problem and start of benchmarks/bench_fit.py (imported from there): material ka, kd, ks
(RGB) and shininess, a point light's position and a directional light's direction, on the
analytic sphere, noise-free target, float64. Each solver runs through `fit` (minimisers minimise
the same 0.5 * sum of squared residuals); each is run three times and the faster of the last two
(compiled) runs timed, since other jobs share the machine.
We report the steps and seconds until the best loss so far falls below two levels, 1e-4 and
1e-9 times the starting loss, and the final loss and parameter error.

Adam (optax.adam through optx.OptaxMinimiser) at two learning rates; BFGS (optx.BFGS).

    .venv/bin/python experiments/fit_solvers.py [--out out/fit_solvers] [--quick]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax
import optimistix as optx
from fit_all import errors
from fit_material import ROOT, parse_args, quiet_fit, save_figure, write_json

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_fit import problem  # noqa: E402

NAME = "fit_solvers"
LEVELS = (1e-4, 1e-9)


def steps_to(history, level):
    best = np.minimum.accumulate(history)
    hit = np.nonzero(best <= level)[0]
    return int(hit[0]) + 1 if hit.size else None


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size, adam_steps, bfgs_steps = (16, 300, 300) if quick else (32, 2500, 1000)
    render, truth, start, free = problem(size)
    target = render(truth)
    loss0 = 0.5 * float(jnp.sum((render(start) - target) ** 2))
    solvers = {
        "LevenbergMarquardt": (optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10), 100),
        "BFGS": (optx.BFGS(rtol=1e-10, atol=1e-10), bfgs_steps),
        "Adam lr 0.01": (optx.OptaxMinimiser(optax.adam(0.01), rtol=1e-12, atol=1e-12),
                         adam_steps),
        "Adam lr 0.05": (optx.OptaxMinimiser(optax.adam(0.05), rtol=1e-12, atol=1e-12),
                         adam_steps),
    }
    rows, histories = {}, {}
    for name, (solver, max_steps) in solvers.items():
        first = quiet_fit(render, start, target, free=free, solver=solver, max_steps=max_steps)
        runs = [quiet_fit(render, start, target, free=free, solver=solver, max_steps=max_steps)
                for _ in range(2)]
        r = min(runs, key=lambda x: x.seconds)  # identical solves; the least disturbed timing
        e = errors(r.params, truth)
        row = {"steps": r.steps, "seconds": r.seconds, "compile_seconds": first.seconds - r.seconds,
               "seconds_repeats": [x.seconds for x in runs],
               "seconds_per_step": r.seconds / max(r.steps, 1), "final_loss": r.loss,
               "converged": r.converged, "message": r.message, "max_param_error": max(e.values()),
               "errors": e}
        for lv in LEVELS:
            k = steps_to(r.history, lv * loss0) if r.history.size else None
            row[f"steps_to_{lv:g}"] = k
            row[f"seconds_to_{lv:g}"] = r.seconds * k / r.steps if k else None
        rows[name] = row
        histories[name] = r.history
        print(f"[{NAME}] {name}: {r.message}; steps to 1e-4/1e-9 x start: "
              f"{row['steps_to_0.0001']}/{row['steps_to_1e-09']}, "
              f"{row['seconds_per_step'] * 1e3:.1f} ms/step, max param error "
              f"{row['max_param_error']:.1e}", flush=True)

    lm = rows["LevenbergMarquardt"]
    ratios = {}
    for name, row in rows.items():
        for lv in LEVELS:
            key = f"seconds_to_{lv:g}"
            if row[key] and lm[key]:
                ratios[f"{name} / LM, time to {lv:g} x start"] = row[key] / lm[key]
            elif lm[key]:
                ratios[f"{name} / LM, time to {lv:g} x start"] = "not reached"

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    for name, h in histories.items():
        best = np.minimum.accumulate(h) / loss0
        ax[0].loglog(np.arange(1, len(h) + 1), best, label=name)
        t = np.linspace(0, rows[name]["seconds"], len(h) + 1)[1:]
        ax[1].semilogy(t, best, label=name)
    for a, xl in zip(ax, ["step", "seconds (compiled run)"], strict=True):
        for lv in LEVELS:
            a.axhline(lv, color="k", lw=0.5, ls=":")
        a.set_xlabel(xl, fontsize=8)
        a.set_ylabel("best loss / start loss", fontsize=8)
        a.tick_params(labelsize=7)
    ax[0].legend(fontsize=7)
    fig.suptitle(f"Same 16-parameter fit ({size}x{size} sphere, 2 lights): solvers", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")

    result = {"experiment": NAME, "quick": quick, "size": size, "n_params": 16,
              "start_loss": loss0, "levels_relative_to_start": list(LEVELS),
              "problem": "benchmarks/bench_fit.py problem(size), its start, noise-free",
              "solvers": rows, "ratios_vs_lm": ratios,
              "note": "seconds: the faster of two compiled runs; the machine is shared, so "
                      "compare ratios within this run",
              "seconds_total": time.perf_counter() - t0}
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
