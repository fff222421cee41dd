"""Contouring speed: diffshade vs scikit-image and contourpy, side by side in one run.

Fields (level 0): a Cassini oval with one closed curve, and smooth band-limited noise with many
lines.  Reported: medians (ms) after a warm-up, and ratios vs scikit-image.

* ``find_contours``: diffshade.find_contours vs skimage.measure.find_contours vs contourpy
  (``contour_generator`` construction + ``lines``, the default serial algorithm, one chunk).
* ``find_contours_multi``: 16 levels in one call vs 16 skimage calls.
* ``marching_squares``: jit forward (static-shape segments), ``jax.grad`` of the total
  length, and the ``compact_segments`` (nonzero(size=)) cost for comparison.

Usage: ``python benchmarks/bench_contours.py [--quick] [--sizes 256 1024 4096]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import contourpy
import jax
import jax.numpy as jnp
import numpy as np
import skimage.measure

import diffshade.iso as dc


def cassini(n: int, dtype=np.float64) -> np.ndarray:
    """(x^2 + y^2 + a^2)^2 - 4 a^2 x^2 - b^4 on [-2, 2]^2 with a=1, b=1.2: one closed oval."""
    x = np.linspace(-2, 2, n, dtype=dtype)
    X, Y = np.meshgrid(x, x, indexing="xy")
    a, b = 1.0, 1.2
    return ((X**2 + Y**2 + a**2) ** 2 - 4 * a**2 * X**2 - b**4).astype(dtype)


def noise(n: int, seed: int = 0, dtype=np.float64) -> np.ndarray:
    """Band-limited Gaussian noise (about 200 lines at level 0), zero mean, unit variance."""
    rng = np.random.default_rng(seed)
    k = np.fft.rfftfreq(n)[None, :] ** 2 + np.fft.fftfreq(n)[:, None] ** 2
    spec = np.fft.rfft2(rng.normal(size=(n, n))) * np.exp(-(np.sqrt(k) * n / 30.0) ** 2)
    f = np.fft.irfft2(spec, s=(n, n))
    return (f / f.std()).astype(dtype)


def timeit(fn, reps: int, warm: int = 1) -> float:
    for _ in range(warm):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def bench_find(name, f, reps):
    lines = dc.find_contours(f, 0.0)
    sk = skimage.measure.find_contours(f, 0.0)
    t_ds = timeit(lambda: dc.find_contours(f, 0.0), reps)
    t_sk = timeit(lambda: skimage.measure.find_contours(f, 0.0), reps)
    t_cp = timeit(lambda: contourpy.contour_generator(z=f).lines(0.0), reps)
    npts = sum(len(c) for c in lines)
    print(
        f"{name:>14} {f.shape[0]:>5}^2  lines {len(lines):>4} (skimage {len(sk):>4}) "
        f"pts {npts:>8}  diffshade {t_ds:8.1f} ms  skimage {t_sk:8.1f} ms  contourpy "
        f"{t_cp:8.1f} ms   skimage/diffshade {t_sk / t_ds:5.2f}x  contourpy/diffshade "
        f"{t_cp / t_ds:5.2f}x"
    )
    return dict(field=name, n=f.shape[0], ds=t_ds, sk=t_sk, cp=t_cp)


def bench_multi(name, f, reps, nlev=16):
    levels = np.linspace(np.nanmin(f), np.nanmax(f), nlev + 2)[1:-1]
    t_ds = timeit(lambda: dc.find_contours_multi(f, levels), reps)
    t_sk = timeit(lambda: [skimage.measure.find_contours(f, lv) for lv in levels], reps)
    gen = lambda: contourpy.contour_generator(z=f).multi_lines(levels)  # noqa: E731
    t_cp = timeit(gen, reps)
    print(
        f"{name:>14} {f.shape[0]:>5}^2  {nlev} levels: diffshade {t_ds:8.1f} ms  skimage "
        f"{t_sk:8.1f} ms  contourpy {t_cp:8.1f} ms   skimage/diffshade {t_sk / t_ds:5.2f}x  "
        f"contourpy/diffshade {t_cp / t_ds:5.2f}x"
    )


def bench_ms(name, f, reps):
    fj = jnp.asarray(f)
    fwd = jax.jit(lambda f: dc.marching_squares(f, 0.0))
    grad = jax.jit(jax.grad(lambda f: dc.marching_squares(f, 0.0).total_length()))
    cap = max(1024, int(2 * sum(len(c) for c in dc.find_contours(f, 0.0))))
    comp = jax.jit(lambda f: dc.compact_segments(dc.marching_squares(f, 0.0), cap))
    t_f = timeit(lambda: jax.block_until_ready(fwd(fj)), reps)
    t_g = timeit(lambda: jax.block_until_ready(grad(fj)), reps)
    t_c = timeit(lambda: jax.block_until_ready(comp(fj)), reps)
    print(
        f"{name:>14} {f.shape[0]:>5}^2  marching_squares jit fwd {t_f:8.1f} ms  "
        f"grad(total length) {t_g:8.1f} ms  fwd+compact(cap={cap}) {t_c:8.1f} ms"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few repetitions")
    ap.add_argument("--sizes", type=int, nargs="*", default=None)
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument("--no-ms", action="store_true", help="skip the JAX marching_squares timings")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    sizes = args.sizes or ([256, 1024] if args.quick else [256, 1024, 4096])
    dtype = np.dtype(args.dtype)
    print(f"dtype {dtype}, jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"contourpy {contourpy.__version__}, scikit-image {skimage.__version__}")
    for n in sizes:
        reps = 3 if args.quick else (5 if n >= 4096 else 11)
        fields = [("cassini", cassini(n, dtype)), ("noise", noise(n, dtype=dtype))]
        for name, f in fields:
            bench_find(name, f, reps)
        for name, f in fields:
            bench_multi(name, f, max(1, reps // 3))
        if not args.no_ms and not (args.quick and n > 1024):
            for name, f in fields:
                bench_ms(name, f, max(1, reps // 2))


if __name__ == "__main__":
    main()
