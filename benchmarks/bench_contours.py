"""Contouring speed: diffshade vs scikit-image and contourpy, side by side in one run.

Fields (level 0): a Cassini oval with one closed curve, and smooth band-limited noise with many
lines.  Reported: medians (ms) after a warm-up, and ratios vs scikit-image.

* ``find_contours``: diffshade.find_contours vs skimage.measure.find_contours vs contourpy
  (``contour_generator`` construction + ``lines``, the default serial algorithm, one chunk).
* ``find_contours_multi``: 16 levels in one call vs 16 skimage calls.
* ``marching_squares``: the dense form (two slots per cell) and the sparse one
  (``capacity=K``, tile screening) beside skimage's find_contours on the same field: jitted
  forward and ``value_and_grad`` of the total length, ratios from the same run, compile times
  (``--only-ms`` runs just these rows, ``--no-dense`` skips the dense form).

Usage: ``python benchmarks/bench_contours.py [--quick] [--sizes 256 1024 4096]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import contourpy
import jax
import jax.numpy as jnp
import numpy as np
import skimage.measure

import diffshade.iso as dc
from diffshade.timing import median_ms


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
    return median_ms(fn, reps, warmup=warm)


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


def _interleaved(fns: dict, reps: int) -> dict:
    """Median ms of each callable, the repetitions interleaved (fair on a loaded machine)."""
    ts = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) * 1e3 for k, v in ts.items()}


def _compile_s(fn, *args) -> float:
    """Seconds to trace, lower and compile ``jax.jit(fn)`` for ``args`` (a warm persistent
    compilation cache shortens it: run with DIFFSHADE_COMPILATION_CACHE=0 for cold figures)."""
    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def bench_ms(name, f, reps, dense=True):
    """marching_squares, dense (all cells) vs sparse (capacity=K) vs skimage find_contours.

    Forward and value_and_grad of the total length, each jitted; the sparse capacity is the one
    ``capacity="auto"`` picks (the segment count rounded up to a power of two).  Also the
    compile times and the cost of the host count behind ``capacity="auto"``.
    """
    fj = jnp.asarray(f)
    cap = dc.marching_squares(fj, 0.0, capacity="auto").capacity

    def sparse(x):
        return dc.marching_squares(x, 0.0, capacity=cap)

    def sparse_len(x):
        return sparse(x).total_length()

    def dense_len(x):
        return dc.marching_squares(x, 0.0).total_length()

    fns = {
        "skimage": lambda: skimage.measure.find_contours(f, 0.0),
        "sparse": partial(jax.jit(sparse), fj),
        "sparse_vg": partial(jax.jit(jax.value_and_grad(sparse_len)), fj),
        "auto": lambda: dc.marching_squares(fj, 0.0, capacity="auto").valid,
    }
    if dense:
        fns["dense"] = partial(jax.jit(lambda x: dc.marching_squares(x, 0.0)), fj)
        fns["dense_vg"] = partial(jax.jit(jax.value_and_grad(dense_len)), fj)
    comp = {"sparse": _compile_s(sparse, fj),
            "sparse_vg": _compile_s(jax.value_and_grad(sparse_len), fj)}
    if dense:
        comp["dense"] = _compile_s(lambda x: dc.marching_squares(x, 0.0), fj)
        comp["dense_vg"] = _compile_s(jax.value_and_grad(dense_len), fj)
    for fn in fns.values():  # warm-up
        jax.block_until_ready(fn())
    t = _interleaved(fns, reps if dense else max(reps, 7))  # the dense form is the slow one
    segs = fns["sparse"]()
    line = (
        f"{name:>14} {f.shape[0]:>5}^2  marching_squares  segments {int(segs.total):>7} "
        f"(capacity {cap})  skimage find_contours {t['skimage']:7.1f} ms | sparse fwd "
        f"{t['sparse']:7.1f} ms  value_and_grad {t['sparse_vg']:7.1f} ms  capacity='auto' "
        f"{t['auto']:7.1f} ms | sparse fwd / skimage {t['sparse'] / t['skimage']:4.2f}  "
        f"vg / fwd {t['sparse_vg'] / t['sparse']:4.2f}"
    )
    if dense:
        line += (
            f" | dense fwd {t['dense']:7.1f} ms  value_and_grad {t['dense_vg']:7.1f} ms  "
            f"dense / sparse: fwd {t['dense'] / t['sparse']:5.1f}x  vg "
            f"{t['dense_vg'] / t['sparse_vg']:5.1f}x"
        )
    line += "  | compile " + "  ".join(f"{k} {v:4.2f} s" for k, v in comp.items())
    print(line)
    return t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few repetitions")
    ap.add_argument("--sizes", type=int, nargs="*", default=None)
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument("--no-ms", action="store_true", help="skip the JAX marching_squares timings")
    ap.add_argument("--only-ms", action="store_true", help="only the marching_squares timings")
    ap.add_argument("--no-dense", action="store_true", help="marching_squares: sparse form only")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    sizes = args.sizes or ([256, 1024] if args.quick else [256, 1024, 4096])
    dtype = np.dtype(args.dtype)
    print(f"dtype {dtype}, jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"contourpy {contourpy.__version__}, scikit-image {skimage.__version__}")
    for n in sizes:
        reps = 3 if args.quick else (5 if n >= 4096 else 11)
        fields = [("cassini", cassini(n, dtype)), ("noise", noise(n, dtype=dtype))]
        for name, f in fields if not args.only_ms else []:
            bench_find(name, f, reps)
        for name, f in fields if not args.only_ms else []:
            bench_multi(name, f, max(1, reps // 3))
        if not args.no_ms and not (args.quick and n > 1024):
            for name, f in fields:
                bench_ms(name, f, max(1, reps // 2), dense=not args.no_dense)


if __name__ == "__main__":
    main()
