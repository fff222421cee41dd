"""Marching cubes: diffshade against scikit-image, side by side in one run.

1. Speed: medians (ms, wall clock) after warm-up of ``diffshade.marching_cubes`` and
   ``skimage.measure.marching_cubes`` for both methods ("lewiner", "lorensen"), for a sphere
   and for smooth noise at 128^3 and 256^3 (float32), with the ratios of the same run. The
   machines are shared: compare the ratios, not the absolute times.
2. The static-shape variant `marching_cubes_static` (sphere and noise, 128^3; --quick: 64^3),
   sparse (capacity=K) and dense (max_triangles=K): forward (surface area) and value_and_grad
   with respect to the volume, and the sparse forward with capacity="auto" (host count, then
   the call), interleaved with skimage's marching_cubes (wall and CPU time).
3. Accuracy on random single cells of the ambiguous cases (MC33 4, 6, 7, 10, 12, 13): for each
   method, the area error against the trilinear interpolant's isosurface in the cell (sampled
   finely: marching cubes on a 48^3 grid of the interpolant), and how often the topology (the
   Euler characteristic of the cell's surface) agrees with that reference.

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
from skimage.measure import mesh_surface_area

from diffshade.iso import cube_table as T
from diffshade.iso import cubes as iso


def volumes(n):
    x = np.linspace(-1, 1, n, dtype=np.float32)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    sphere = (0.8 - np.sqrt(X**2 + Y**2 + Z**2)).astype(np.float32)
    rng = np.random.default_rng(0)
    noise = gaussian_filter(rng.standard_normal((n, n, n)).astype(np.float32), n / 32)
    noise = (noise / noise.std()).astype(np.float32)
    return {"sphere": sphere, "noise": noise}


def interleaved(fns, reps):
    """Medians (ms) of wall and CPU time (time.process_time, steadier on a loaded machine) of
    each function, the functions called in turn in each repetition after one warm-up call."""
    for fn in fns:
        fn()
    wall = [[] for _ in fns]
    cpu = [[] for _ in fns]
    for _ in range(reps):
        for i, fn in enumerate(fns):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[i].append(time.perf_counter() - t0)
            cpu[i].append(time.process_time() - c0)
    return ([float(np.median(w)) * 1e3 for w in wall], [float(np.median(c)) * 1e3 for c in cpu])


def speed(sizes, reps):
    print(f"{'case':<14}{'method':<10}{'skimage':>10}{'diffshade':>11}{'ratio':>8}"
          f"{'CPU skimage':>13}{'CPU diffshade':>15}{'CPU ratio':>11}{'faces':>10}")
    for n in sizes:
        for name, vol in volumes(n).items():
            for method in ("lewiner", "lorensen"):
                (sk, ds), (csk, cds) = interleaved(
                    [lambda: sk_mc(vol, 0.0, method=method),
                     lambda: iso.marching_cubes(vol, 0.0, method=method)], reps)
                nf = len(iso.marching_cubes(vol, 0.0, method=method)[1])
                print(f"{name + f' {n}^3':<14}{method:<10}{sk:>10.1f}{ds:>11.1f}"
                      f"{ds / sk:>8.2f}{csk:>13.1f}{cds:>15.1f}{cds / csk:>11.2f}{nf:>10d}")
    print("(ms, medians; ratio = diffshade / skimage, interleaved in the same run)")


def static(n, reps, dense=True):
    """marching_cubes_static, forward (surface area) and value_and_grad w.r.t. the volume, the
    sparse form (capacity=K) and the dense one (max_triangles=K) with the same K (1 % above the
    triangle count), interleaved with skimage's marching_cubes on the same volume."""
    print(f"{'case':<14}{'form':<8}{'forward':>9}{'v_and_g':>9}{'skimage':>9}{'fwd/sk':>8}"
          f"{'vg/fwd':>8}{'CPU fwd':>9}{'CPU vg':>8}{'CPU sk':>8}{'CPU fwd/sk':>11}"
          f"{'CPU vg/fwd':>11}")
    for name, vol in volumes(n).items():
        vj = jnp.asarray(vol)
        cap = int(len(iso.marching_cubes(vol, 0.0)[1]) * 1.01) + 16
        forms = {"sparse": dict(capacity=cap)}
        if dense:
            forms["dense"] = dict(max_triangles=cap)
        fns = [lambda: sk_mc(vol, 0.0)]
        for kw in forms.values():
            def area(v, kw=kw):
                return iso.surface_area(iso.marching_cubes_static(v, 0.0, **kw))

            fwd = jax.jit(area)
            vg = jax.jit(jax.value_and_grad(area))
            fns += [lambda f=fwd: jax.block_until_ready(f(vj)),
                    lambda f=vg: jax.block_until_ready(f(vj))]
        # capacity="auto": counts on the host first (a second pass), then the jitted call
        fns.append(lambda: jax.block_until_ready(
            iso.marching_cubes_static(vj, 0.0, capacity="auto").surface_area()))
        wall, cpu = interleaved(fns, reps)
        for i, form in enumerate(forms):
            f, g = wall[1 + 2 * i], wall[2 + 2 * i]
            cf, cg = cpu[1 + 2 * i], cpu[2 + 2 * i]
            print(f"{name + f' {n}^3':<14}{form:<8}{f:>9.1f}{g:>9.1f}{wall[0]:>9.1f}"
                  f"{f / wall[0]:>8.2f}{g / f:>8.2f}{cf:>9.1f}{cg:>8.1f}{cpu[0]:>8.1f}"
                  f"{cf / cpu[0]:>11.2f}{cg / cf:>11.2f}")
        f, cf = wall[-1], cpu[-1]
        print(f"{name + f' {n}^3':<14}{'auto':<8}{f:>9.1f}{'-':>9}{wall[0]:>9.1f}"
              f"{f / wall[0]:>8.2f}{'-':>8}{cf:>9.1f}{'-':>8}{cpu[0]:>8.1f}{cf / cpu[0]:>11.2f}"
              f"{'-':>11}")
    print("(ms, medians, lewiner, float32; ratios from the same interleaved run)")


def _trilinear(g, m):
    """The trilinear interpolant of the 8 corner values g (corner c at offset bits of c) on an
    m^3 grid of the unit cube."""
    t = np.linspace(0.0, 1.0, m)
    X, Y, Z = np.meshgrid(t, t, t, indexing="ij")
    out = np.zeros_like(X)
    for c in range(8):
        o = T.CORNER_OFFSETS[c]
        w = ((X if o[0] else 1 - X) * (Y if o[1] else 1 - Y) * (Z if o[2] else 1 - Z))
        out += g[c] * w
    return out


def _euler(v, f):
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1),
                  axis=0)
    return len(np.unique(f)) - len(e) + len(f)


def accuracy(per_case, m=48):
    rng = np.random.default_rng(1)
    cases = [c for c in range(1, 255) if T.base_case(c) in (4, 6, 7, 10, 12, 13)]
    methods = ("lewiner", "asymptotic", "lorensen")
    err = {k: 0.0 for k in methods}
    topo = {k: 0 for k in methods}
    topo_t = {k: 0 for k in methods}
    total = 0.0
    n = n_t = 0
    for _ in range(per_case):
        for case in cases:
            mags = rng.uniform(0.0, 1.0, 8) ** rng.integers(1, 4)
            vol = np.zeros((2, 2, 2), np.float32)
            for c in range(8):
                vol[tuple(T.CORNER_OFFSETS[c])] = mags[c] if (case >> c) & 1 else -mags[c]
            g = vol[tuple(T.CORNER_OFFSETS.T)].astype(np.float64)
            try:
                fv, ff, _, _ = sk_mc(_trilinear(g, m), 0.0, spacing=(1 / (m - 1),) * 3)
            except RuntimeError:
                continue
            ref_area = mesh_surface_area(fv, ff)
            ref_chi = _euler(fv, ff)
            total += ref_area
            n += 1
            res = {}
            for k in methods:
                v, f, _, _ = iso.marching_cubes(vol, 0.0, method=k)
                err[k] += abs(mesh_surface_area(v, f) - ref_area)
                res[k] = _euler(v, f) == ref_chi
                topo[k] += res[k]
            # cells whose reference topology is not the one of separate disks (tunnels)
            v, f, _, _ = iso.marching_cubes(vol, 0.0, method="asymptotic")
            if _euler(v, f) != ref_chi:
                n_t += 1
                for k in methods:
                    topo_t[k] += res[k]
    print(f"{n} random cells of MC33 cases 4, 6, 7, 10, 12, 13 ({n_t} where the trilinear "
          f"interpolant's surface is not a set of disks); reference: the interpolant sampled "
          f"on {m}^3")
    print(f"{'method':<12}{'area error / area':>19}{'topology agrees':>17}{'(those cells)':>15}")
    for k in methods:
        tt = f"{topo_t[k] / n_t:.1%}" if n_t else "-"
        print(f"{k:<12}{err[k] / total:>19.4f}{topo[k] / n:>16.1%}{tt:>15}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="128^3 only, fewer repeats and cells")
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--only", choices=("speed", "static", "accuracy"), default=None,
                    help="run one part only")
    ap.add_argument("--no-dense", action="store_true",
                    help="static part: the sparse form only (the dense one is slow on noise)")
    args = ap.parse_args()
    sizes = (128,) if args.quick else (128, 256)
    reps = args.reps or (3 if args.quick else 5)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, float32, {reps} repeats")
    print()
    if args.only in (None, "speed"):
        speed(sizes, reps)
        print()
    if args.only in (None, "static"):
        static(64 if args.quick else 128, reps, dense=not args.no_dense)
        print()
    if args.only in (None, "accuracy"):
        accuracy(2 if args.quick else 6)


if __name__ == "__main__":
    main()
