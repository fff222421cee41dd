"""Fit 16 parameters at once (2 lights + material): multi-start with bounds, over 20 seeds.

The problem of benchmarks/bench_fit.py (imported from there): the analytic sphere (32x32) under
an attenuated point light and a directional light; free are the material's ka, kd, ks (RGB) and
shininess, the point light's position and the directional light's direction (16 numbers, 15
degrees of freedom since a direction is a unit vector). Light colours fixed (with light and
material colours both free only their products would be identifiable).

Bounds: the point light in the box [-3, 3] x [-3, 3] x [-1, 4] (eye space; the truth is
(1.5, 2, 0.5)), colours in [0, 1], shininess in [1, 200]. Without the box the failures of a single
start are one basin: the lights swap roles and the point light runs away to where its attenuated
light imitates the weak directional one; the box ends such runs on its face, quickly, with a high
loss, so that another start wins.

1. Single starts: the 20 random starts of the earlier version of this experiment (material
   colours uniform, shininess log-uniform in [5, 80], point light uniform in the box, directional
   light towards the viewer's hemisphere), solved in one vmapped call with the bounds.
2. Multi-start: for each of 20 seeds, `fit(..., starts=K, key=jax.random.key(seed))` (K = 8: start
   0 is bench_fit's start, the others drawn within the bounds); success = the best start recovers
   every parameter to 1e-4 (relative; direction in radians).
3. Timing: the K starts of one seed in one vmapped solve against a loop of K single fits (both
   compiled; the machine is shared, so read the ratio).
4. 1% noise: multi-start on seed 0 reaches the loss of the fit started from the truth.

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
from fit_material import ROOT, add_noise, display, parse_args, quiet_fit, rel_err, save_figure, write_json

import diffshade as ds

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_fit import problem  # noqa: E402

NAME = "fit_all"
MAX_STEPS = 50
K = 8
MAT_FIELDS = ("ambient", "diffuse", "specular", "shininess")
BOUNDS = [(lambda p: p[0][0].position, (-3.0, -3.0, -1.0), (3.0, 3.0, 4.0)),
          (lambda p: (p[1].ambient, p[1].diffuse, p[1].specular), 0.0, 1.0),
          (lambda p: p[1].shininess, 1.0, 200.0)]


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


def index_tree(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def main(out_dir=None, quick: bool = False, results_dir=None) -> dict:
    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else ROOT / "out" / NAME
    size, n_seeds = (24, 3) if quick else (32, 20)
    render, truth, start, free = problem(size)
    target = render(truth)
    kw = dict(free=free, bounds=BOUNDS, max_steps=MAX_STEPS, uncertainty=False)

    # 1. single starts (the earlier experiment's 20), one vmapped solve with the bounds
    rng = np.random.default_rng(0)
    singles = [random_start(rng, truth) for _ in range(n_seeds)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *singles)
    r1 = quiet_fit(render, start, target, starts=stacked, **kw)
    single_rows = []
    for k in range(n_seeds):
        e = errors(index_tree(r1.starts.params, k), truth)
        single_rows.append({"start": k, "loss": r1.starts.loss[k], "steps": r1.starts.steps[k],
                            "max_error": max(e.values()), "success": max(e.values()) <= 1e-4,
                            "fitted_point_position": np.asarray(
                                r1.starts.params[0][0].position[k])})
    n_single = sum(r["success"] for r in single_rows)
    print(f"[{NAME}] single starts with bounds: {n_single}/{n_seeds} succeed "
          f"(earlier, unbounded: 13/20)", flush=True)

    # 2. multi-start over seeds
    seed_rows = []
    for seed in range(n_seeds):
        r = quiet_fit(render, start, target, starts=K, key=jax.random.key(seed), **kw)
        e = errors(r.params, truth)
        row = {"seed": seed, "best_start": r.starts.best, "loss": r.loss,
               "max_error": max(e.values()), "success": max(e.values()) <= 1e-4,
               "start_losses": r.starts.loss, "start_steps": r.starts.steps,
               "starts_succeeding": int(sum(
                   max(errors(index_tree(r.starts.params, k), truth).values()) <= 1e-4
                   for k in range(K))),
               "seconds": r.seconds, "message": r.message}
        seed_rows.append(row)
    n_ok = sum(r["success"] for r in seed_rows)
    print(f"[{NAME}] multi-start K={K}: {n_ok}/{n_seeds} seeds recover the truth to 1e-4; "
          f"max error of the best {max(r['max_error'] for r in seed_rows):.1e}", flush=True)

    # 3. vmapped K starts against a loop of K single fits (both compiled)
    draws = quiet_fit(render, start, target, starts=K, key=jax.random.key(0), **kw)
    each = [index_tree(draws.starts.starts, k) for k in range(K)]
    quiet_fit(render, each[0], target, **kw)                        # compile the single fit
    timing = {"vmapped": [], "loop": []}
    for _ in range(2):
        tv = time.perf_counter()
        quiet_fit(render, start, target, starts=draws.starts.starts, **kw)
        timing["vmapped"].append(time.perf_counter() - tv)
        tl = time.perf_counter()
        for st in each:
            quiet_fit(render, st, target, **kw)
        timing["loop"].append(time.perf_counter() - tl)
    vm, lp = min(timing["vmapped"]), min(timing["loop"])
    print(f"[{NAME}] {K} starts: vmapped {vm:.2f} s, loop of fits {lp:.2f} s "
          f"({lp / vm:.2f}x)", flush=True)

    # 4. 1% noise
    noisy, sigma = add_noise(target, 0.01, seed=3)
    ref = quiet_fit(render, truth, noisy, **kw)
    rn = quiet_fit(render, start, noisy, starts=K, key=jax.random.key(0), **kw)
    noisy_row = {"sigma": sigma, "loss_from_truth": ref.loss, "loss_multistart": rn.loss,
                 "reaches_global_minimum": rn.loss <= ref.loss * (1 + 1e-6),
                 "errors_multistart": errors(rn.params, truth)}
    print(f"[{NAME}] 1% noise: multi-start loss {rn.loss:.6e}, from the truth "
          f"{ref.loss:.6e}", flush=True)

    fig, ax = plt.subplots(1, 3, figsize=(10, 2.8))
    ax[0].semilogy([r["max_error"] + 1e-16 for r in single_rows], "x", label="single start")
    ax[0].semilogy([r["max_error"] + 1e-16 for r in seed_rows], "o", label=f"best of {K}")
    ax[0].axhline(1e-4, color="k", lw=0.5)
    ax[0].set_xlabel("start / seed", fontsize=8)
    ax[0].set_ylabel("max relative parameter error", fontsize=8)
    ax[0].legend(fontsize=7)
    ax[0].tick_params(labelsize=7)
    ax[1].imshow(display(target))
    ax[1].set_title("target", fontsize=8)
    worst = max(range(n_seeds), key=lambda k: single_rows[k]["loss"])
    ax[2].imshow(display(render(index_tree(r1.starts.params, worst))))
    ax[2].set_title(f"worst single start {worst}: loss {single_rows[worst]['loss']:.1e}",
                    fontsize=8)
    for a in ax[1:]:
        a.axis("off")
    fig.suptitle(f"16 parameters (2 lights + material): bounds + best of {K} starts", fontsize=9)
    save_figure(fig, out / f"{NAME}.png")
    result = {
        "experiment": NAME, "quick": quick, "size": size, "K": K, "max_steps": MAX_STEPS,
        "bounds": {"point.position": [[-3, -3, -1], [3, 3, 4]], "colours": [0, 1],
                   "shininess": [1, 200]},
        "free": ["material.ambient (3)", "material.diffuse (3)", "material.specular (3)",
                 "material.shininess", "point.position (3)", "sun.direction (3, unit vector)"],
        "single_starts": {"successes": n_single, "n": n_seeds, "runs": single_rows,
                          "earlier_unbounded_successes": "13/20"},
        "multistart": {"successes": n_ok, "n_seeds": n_seeds, "runs": seed_rows},
        "timing": {"vmapped_seconds": vm, "loop_seconds": lp, "speedup": lp / vm,
                   "repeats": timing, "note": "minimum of 2 interleaved repeats, compiled, "
                                              "shared 2-core machine"},
        "noisy": noisy_row, "seconds_total": time.perf_counter() - t0,
    }
    write_json(NAME, result, results_dir)
    return result


if __name__ == "__main__":
    args = parse_args(NAME, __doc__)
    main(args.out, args.quick)
