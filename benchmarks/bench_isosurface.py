"""Marching cubes: diffshade against scikit-image, side by side in one run.

Prints medians (ms) after warm-up and ratios to skimage.measure.marching_cubes (default method
"lewiner", and "lorensen"), for a sphere and for smooth noise at 64^3, 128^3, 256^3 (float32).
Compile times are reported separately (first call minus the median). Also:

* strategies for the compaction step: the cell classification in XLA alone, then either
  NumPy's flatnonzero on the host (what `marching_cubes` does) or XLA's nonzero(size=) inside
  the kernel;
* the static-shape variant `marching_cubes_static`: forward, and value_and_grad of the surface
  area with respect to the volume.

Usage: .venv/bin/python benchmarks/bench_isosurface.py [--quick] [--reps N]
"""

# ruff: noqa: B023  (the timed lambdas run inside the loop iteration that defines them)
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.ndimage import gaussian_filter
from skimage.measure import marching_cubes as sk_mc

from diffshade.iso import cubes as iso


def timeit(fn, reps):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    return med * 1e3, max(first - med, 0.0) * 1e3


def volumes(n):
    x = np.linspace(-1, 1, n, dtype=np.float32)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    sphere = (0.8 - np.sqrt(X**2 + Y**2 + Z**2)).astype(np.float32)
    rng = np.random.default_rng(0)
    noise = gaussian_filter(rng.standard_normal((n, n, n)).astype(np.float32), n / 32)
    noise = (noise / noise.std()).astype(np.float32)
    return {"sphere": sphere, "noise": noise}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64^3 and 128^3 only, fewer repeats")
    ap.add_argument("--reps", type=int, default=None)
    args = ap.parse_args()
    sizes = (64, 128) if args.quick else (64, 128, 256)
    reps = args.reps or (3 if args.quick else 7)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, float32, {reps} repeats")
    print()
    print(f"{'case':<14}{'skimage':>10}{'lorensen':>10}{'diffshade':>11}{'ratio':>8}"
          f"{'compile':>9}{'faces':>10}")
    for n in sizes:
        for name, vol in volumes(n).items():
            sk, _ = timeit(lambda: sk_mc(vol, 0.0), reps)
            lo, _ = timeit(lambda: sk_mc(vol, 0.0, method="lorensen"), reps)
            ds, comp = timeit(lambda: iso.marching_cubes(vol, 0.0), reps)
            nf = len(iso.marching_cubes(vol, 0.0)[1])
            print(f"{name + f' {n}^3':<14}{sk:>10.1f}{lo:>10.1f}{ds:>11.1f}{ds / sk:>8.2f}"
                  f"{comp:>9.0f}{nf:>10d}")

    print()
    print("compaction strategies (noise volume): XLA classification, then compaction")
    print(f"{'n':<6}{'classify':>10}{'np.flatnonzero':>16}{'jnp.nonzero(size=)':>20}"
          f"{'host rest':>11}")
    for n in sizes:
        vol = volumes(n)["noise"]
        vj = jax.device_put(iso._aligned(vol, np.dtype(np.float32)))
        lev = np.float32(0.0)
        cls, _ = timeit(lambda: iso._host_arrays_jit(vj, lev, None), reps)
        out = [np.asarray(o) for o in iso._host_arrays_jit(vj, lev, None)]
        npnz, _ = timeit(lambda: np.flatnonzero(out[1]), reps)
        cap = int(out[1].sum()) + 16

        @jax.jit
        def xla_nonzero(v):
            keys = iso._cell_keys(v, lev, None)
            (idx,) = jnp.nonzero(keys.reshape(-1) != 0, size=cap, fill_value=0)
            return idx, keys.reshape(-1)[idx]

        xnz, _ = timeit(lambda: xla_nonzero(vj), reps)
        rest, _ = timeit(
            lambda: iso._mesh_from_arrays(vol, 0.0, *out[:4], bool(out[4]), np.ones(3),
                                          "descent"), reps
        )
        print(f"{n:<6}{cls:>10.1f}{npnz:>16.1f}{xnz - cls:>20.1f}{rest:>11.1f}")
    print("(jnp.nonzero column: the classify+nonzero kernel minus the classify kernel)")

    print()
    print("static-shape variant (sphere), capacity = triangle count + 1%")
    print(f"{'n':<6}{'forward':>10}{'compile':>9}{'value_and_grad':>16}{'compile':>9}")
    for n in (sizes[:2] if not args.quick else sizes[:1]):
        vol = volumes(n)["sphere"]
        cap = int(len(iso.marching_cubes(vol, 0.0)[1]) * 1.01) + 16
        vj = jnp.asarray(vol)
        fwd = jax.jit(lambda v: iso.surface_area(iso.marching_cubes_static(v, 0.0,
                                                                          max_triangles=cap)))
        vg = jax.jit(jax.value_and_grad(
            lambda v: iso.surface_area(iso.marching_cubes_static(v, 0.0, max_triangles=cap))))
        f_ms, f_c = timeit(lambda: fwd(vj), reps)
        g_ms, g_c = timeit(lambda: vg(vj), reps)
        print(f"{n:<6}{f_ms:>10.1f}{f_c:>9.0f}{g_ms:>16.1f}{g_c:>9.0f}")


if __name__ == "__main__":
    main()
