"""Shading a 512x512 analytic-sphere G-buffer: diffshade (JAX, jit) vs plain NumPy, same run.

One attenuated spotlight and one point light, Blinn-Phong, local viewer. Prints the forward time,
the value_and_grad time (MSE against a target, gradient with respect to every light and material
leaf) and their ratios to NumPy's forward time. Medians of repeated runs after warm-up; float32.

    .venv/bin/python benchmarks/bench_shading.py [--size 512] [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffshade as ds
from diffshade.raster.gbuffer import sphere_gbuffer


def scene(dtype=jnp.float32):
    f = lambda x: jnp.asarray(x, dtype)
    spot = ds.SpotLight(position=f([1.0, 1.5, 0.5]), direction=f([-1.0, -1.5, -3.5]),
                        cutoff=f(25.0), exponent=f(6.0), ambient=f([0.05] * 3),
                        diffuse=f([1.0, 0.9, 0.8]), specular=f([1.0] * 3),
                        attenuation=f([1.0, 0.05, 0.02]), softness=f(0.0))
    point = ds.PointLight(position=f([-2.0, 1.0, 1.0]), ambient=f([0.1] * 3),
                          diffuse=f([0.3, 0.4, 0.6]), specular=f([0.5] * 3),
                          attenuation=f([1.0, 0.1, 0.0]))
    mat = ds.Material(ambient=f([0.2, 0.1, 0.1]), diffuse=f([0.8, 0.3, 0.2]),
                      specular=f([0.6] * 3), emission=f([0.0] * 3), shininess=f(40.0),
                      alpha=f(1.0))
    return [spot, point], mat


def numpy_shade(p, n, spot, point, mat, ga=0.2):
    """NumPy, float32, vectors as separate x, y, z planes (faster than (H, W, 3) with .sum(-1))."""
    f32 = np.float32
    px, py, pz = p
    nx, ny, nz = n
    vn = np.sqrt(px * px + py * py + pz * pz)
    vx, vy, vz = -px / vn, -py / vn, -pz / vn
    out = [np.full(px.shape, mat["emission"][c] + mat["ambient"][c] * f32(ga), f32)
           for c in range(3)]
    for light in (spot, point):
        lx, ly, lz = (light["position"][i] - q for i, q in enumerate((px, py, pz)))
        d = np.sqrt(lx * lx + ly * ly + lz * lz)
        lx, ly, lz = lx / d, ly / d, lz / d
        kc, kl, kq = light["attenuation"]
        att = f32(1) / (kc + kl * d + kq * d * d)
        if "cutoff" in light:
            s = light["direction"] / np.linalg.norm(light["direction"])
            c = -(lx * s[0] + ly * s[1] + lz * s[2])
            inside = c >= np.cos(np.radians(light["cutoff"]))
            att = att * np.where(inside, np.maximum(c, f32(0)) ** light["exponent"], f32(0))
        ndl = nx * lx + ny * ly + nz * lz
        hx, hy, hz = lx + vx, ly + vy, lz + vz
        hn = np.sqrt(hx * hx + hy * hy + hz * hz)
        ndh = np.maximum((nx * hx + ny * hy + nz * hz) / hn, f32(0))
        spec = np.where(ndl > 0, ndh ** mat["shininess"], f32(0))
        diff = np.maximum(ndl, f32(0))
        for ch in range(3):
            out[ch] += att * (mat["ambient"][ch] * light["ambient"][ch]
                              + diff * (mat["diffuse"][ch] * light["diffuse"][ch])
                              + spec * (mat["specular"][ch] * light["specular"][ch]))
    return np.stack(out, -1)


def median_ms(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    lights, mat = scene()
    g = sphere_gbuffer(args.size, args.size, center=(0.0, 0.0, -3.0), dtype=jnp.float32)
    points, normals = g.points, g.normals
    kw = dict(local_viewer=True, global_ambient=jnp.full(3, 0.2, jnp.float32),
              eye=jnp.zeros(3, jnp.float32))

    forward = jax.jit(lambda lg, m: ds.shade(points, normals, lg, m, **kw))
    target = forward(lights, mat) * 0.9

    def loss(lg, m):
        return jnp.mean((ds.shade(points, normals, lg, m, **kw) - target) ** 2)

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))

    t = time.perf_counter()
    jax.block_until_ready(vg(lights, mat))
    compile_s = time.perf_counter() - t

    to_np = lambda m: {k: np.asarray(v, np.float32) for k, v in vars(m).items()}
    spot_np, point_np, mat_np = to_np(lights[0]), to_np(lights[1]), to_np(mat)
    p_np = tuple(np.ascontiguousarray(np.asarray(points)[..., i]) for i in range(3))
    n_np = tuple(np.ascontiguousarray(np.asarray(normals)[..., i]) for i in range(3))
    ref = numpy_shade(p_np, n_np, spot_np, point_np, mat_np)
    got = np.asarray(forward(lights, mat))
    err = float(np.max(np.abs(got - ref)))

    t_np = median_ms(lambda: numpy_shade(p_np, n_np, spot_np, point_np, mat_np),
                     max(5, args.repeats // 5))
    t_fwd = median_ms(lambda: forward(lights, mat).block_until_ready(), args.repeats)
    t_vg = median_ms(lambda: jax.block_until_ready(vg(lights, mat)), args.repeats)
    n = args.size
    floor_ms = n * n * 40 / 35e9 * 1e3  # ~40 bytes per pixel at ~35 GB/s (ANCHORS.md)
    res = {
        "size": n, "device": str(jax.devices()[0]), "jax": jax.__version__,
        "numpy_forward_ms": t_np, "jax_forward_ms": t_fwd, "jax_value_and_grad_ms": t_vg,
        "compile_value_and_grad_s": compile_s,
        "speedup_forward_vs_numpy": t_np / t_fwd, "value_and_grad_over_forward": t_vg / t_fwd,
        "forward_over_bandwidth_floor": t_fwd / floor_ms, "max_abs_diff_vs_numpy": err,
    }
    print(f"shading {n}x{n}, spot + point light, Blinn-Phong, float32, {res['device']}")
    print(f"  NumPy forward          {t_np:8.2f} ms")
    print(f"  diffshade forward      {t_fwd:8.2f} ms   ({t_np / t_fwd:5.1f}x faster than NumPy,"
          f" {t_fwd / floor_ms:4.1f}x the ~{floor_ms:.2f} ms bandwidth floor)")
    print(f"  diffshade value_and_grad {t_vg:6.2f} ms   ({t_vg / t_fwd:4.2f}x the forward;"
          f" compile {compile_s:.2f} s)")
    print(f"  max |diffshade - NumPy| = {err:.2e}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
