"""Shading a 512x512 analytic-sphere G-buffer: diffshade against NumPy and hand-fused JAX, same run.

One attenuated spotlight and one point light, Blinn-Phong, local viewer, float32. Timed, each as a
median of repeated runs after warm-up, the timings interleaved round by round so that a shared
machine slows all of them alike:

* NumPy on (H, W, 3) arrays (dot products as `.sum(-1)`), and NumPy on x, y, z planes;
* a hand-fused JAX version of the same equation for this scene only (x, y, z planes, jit), fed
  with the (H, W, 3) arrays and, as the layout floor, with inputs already stored as (3, H, W)
  planes (no deinterleaving pass);
* `diffshade.shade` forward (jit);
* value_and_grad of an MSE loss against a target image with respect to every light and material
  leaf (reverse mode: autodiff of the kernel; the kernel's closed-form backward,
  `shade(..., backward="closed_form")`), and the same through the reference form of the
  equation (`lighting._shade_reference`, a lax.scan over lights) for comparison;
* one JVP with respect to every light and material leaf (forward mode, as fitting uses), by
  autodiff of the kernel and through the transposed closed-form backward;
* compile times of the forward and of value_and_grad.

Ratios are printed against the diffshade forward and against NumPy (H, W, 3).

    .venv/bin/python benchmarks/bench_shading.py [--size 512] [--repeats 30] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import time

# Compile times are part of the figures: no persistent compilation cache in this process.
os.environ.setdefault("DIFFSHADE_COMPILATION_CACHE", "0")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.raster.gbuffer import sphere_gbuffer  # noqa: E402
from diffshade.shading.lighting import _shade_reference  # noqa: E402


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


def numpy_shade_hw3(p, n, spot, point, mat, ga=0.2):
    """NumPy, float32, the straightforward transcription on (H, W, 3) arrays."""
    f32 = np.float32
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)
    dot = lambda a, b: np.sum(a * b, axis=-1, keepdims=True)
    v = unit(-p)
    out = mat["emission"] + mat["ambient"] * f32(ga) + np.zeros_like(p)
    for light in (spot, point):
        to_light = light["position"] - p
        d = np.linalg.norm(to_light, axis=-1, keepdims=True)
        l = to_light / d
        kc, kl, kq = light["attenuation"]
        att = f32(1) / (kc + kl * d + kq * d * d)
        if "cutoff" in light:
            s = light["direction"] / np.linalg.norm(light["direction"])
            c = -dot(l, s)
            inside = c >= np.cos(np.radians(light["cutoff"]))
            att = att * np.where(inside, np.maximum(c, f32(0)) ** light["exponent"], f32(0))
        ndl = dot(n, l)
        ndh = np.maximum(dot(n, unit(l + v)), f32(0))
        spec = np.where(ndl > 0, ndh ** mat["shininess"], f32(0))
        out = out + att * (mat["ambient"] * light["ambient"]
                           + np.maximum(ndl, f32(0)) * (mat["diffuse"] * light["diffuse"])
                           + spec * (mat["specular"] * light["specular"]))
    return out


def hand_fused(points, normals, spot, point, mat, ga=0.2):
    """The same equation in JAX for this scene only: x, y, z planes, exp(s log x) powers.

    `points` and `normals` are (H, W, 3) arrays, as diffshade.shade takes them.
    """
    return hand_fused_planes(tuple(points[..., i] for i in range(3)),
                             tuple(normals[..., i] for i in range(3)), spot, point, mat, ga)


def hand_fused_planes(p, normals, spot, point, mat, ga=0.2):
    """`hand_fused` on inputs already stored as x, y, z planes: `p`, `normals` of shape (3, H, W).

    No deinterleaving pass: the layout floor of the equation as XLA compiles it here.
    """
    p = tuple(p[i] for i in range(3))
    nx, ny, nz = (normals[i] for i in range(3))
    inv = jax.lax.rsqrt(nx * nx + ny * ny + nz * nz)
    n = (nx * inv, ny * inv, nz * inv)
    iv = jax.lax.rsqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
    v = (-p[0] * iv, -p[1] * iv, -p[2] * iv)
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    pw = lambda x, s: jnp.where(x > 0, jnp.exp(s * jnp.log(jnp.where(x > 0, x, 1.0))), 0.0)
    out = [mat.emission[c] + mat.ambient[c] * ga for c in range(3)]
    for light in (spot, point):
        tl = tuple(light.position[i] - p[i] for i in range(3))
        d2 = dot(tl, tl)
        il = jax.lax.rsqrt(d2)
        l = tuple(c * il for c in tl)
        d = d2 * il
        k = light.attenuation
        att = 1.0 / (k[0] + k[1] * d + k[2] * d2)
        if isinstance(light, ds.SpotLight):
            s = light.direction / jnp.linalg.norm(light.direction)
            c = -dot(l, s)
            att = att * jnp.where(c >= jnp.cos(jnp.deg2rad(light.cutoff)),
                                  pw(jnp.maximum(c, 0.0), light.exponent), 0.0)
        ndl = dot(n, l)
        hv = tuple(a + b for a, b in zip(l, v, strict=True))
        ndh = jnp.maximum(dot(n, hv) * jax.lax.rsqrt(dot(hv, hv)), 0.0)
        spec = jnp.where(ndl > 0, pw(ndh, mat.shininess), 0.0)
        dif = jnp.maximum(ndl, 0.0)
        for ch in range(3):
            out[ch] = out[ch] + att * (mat.ambient[ch] * light.ambient[ch]
                                       + dif * (mat.diffuse[ch] * light.diffuse[ch])
                                       + spec * (mat.specular[ch] * light.specular[ch]))
    stack = lambda c: jnp.stack(c, -1)
    return jax.lax.cond(jnp.isfinite(out[0][0, 0]), stack, stack, out)  # a fusion boundary


def timed_rounds(fns, repeats):
    """Median ms of each function, the functions called in turn within every round."""
    for fn in fns.values():
        fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    lights, mat = scene()
    g = sphere_gbuffer(args.size, args.size, center=(0.0, 0.0, -3.0), dtype=jnp.float32)
    points, normals = g.points, g.normals
    kw = dict(local_viewer=True, global_ambient=jnp.full(3, 0.2, jnp.float32),
              eye=jnp.zeros(3, jnp.float32))

    def compile_s(fn, *a):
        t = time.perf_counter()
        jax.block_until_ready(fn(*a))
        return time.perf_counter() - t

    forward = jax.jit(lambda lg, m: ds.shade(points, normals, lg, m, **kw))
    comp = {"forward": compile_s(forward, lights, mat)}
    target = forward(lights, mat) * 0.9

    def loss(shade_fn):
        return lambda lg, m: jnp.mean((shade_fn(points, normals, lg, m, **kw) - target) ** 2)

    vg = jax.jit(jax.value_and_grad(loss(ds.shade), argnums=(0, 1)))
    vg_ref = jax.jit(jax.value_and_grad(loss(_shade_reference), argnums=(0, 1)))
    tangent = jax.tree_util.tree_map(jnp.ones_like, (lights, mat))
    jvp = jax.jit(lambda lg, m: jax.jvp(forward, (lg, m), tangent))
    fused = jax.jit(lambda lg, m: hand_fused(points, normals, lg[0], lg[1], m))
    p_planes, n_planes = jnp.moveaxis(points, -1, 0), jnp.moveaxis(normals, -1, 0)
    fused_planes = jax.jit(lambda lg, m, p, n: hand_fused_planes(p, n, lg[0], lg[1], m))
    comp["value_and_grad"] = compile_s(vg, lights, mat)
    comp["value_and_grad_autodiff"] = compile_s(vg_ref, lights, mat)
    comp["jvp"] = compile_s(jvp, lights, mat)
    # The same derivatives through the kernel's closed-form backward.
    cf = dict(kw, backward="closed_form")
    vg_cf = jax.jit(jax.value_and_grad(
        lambda lg, m: jnp.mean((ds.shade(points, normals, lg, m, **cf) - target) ** 2),
        argnums=(0, 1)))
    jvp_cf = jax.jit(lambda lg, m: jax.jvp(
        lambda a, b: ds.shade(points, normals, a, b, **cf), (lg, m), tangent))
    comp["value_and_grad_closed_form"] = compile_s(vg_cf, lights, mat)
    comp["jvp_closed_form"] = compile_s(jvp_cf, lights, mat)

    to_np = lambda m: {k: np.asarray(v, np.float32) for k, v in vars(m).items()}
    spot_np, point_np, mat_np = to_np(lights[0]), to_np(lights[1]), to_np(mat)
    p_hw3, n_hw3 = np.asarray(points), np.asarray(normals)
    p_np = tuple(np.ascontiguousarray(p_hw3[..., i]) for i in range(3))
    n_np = tuple(np.ascontiguousarray(n_hw3[..., i]) for i in range(3))
    ref = numpy_shade_hw3(p_hw3, n_hw3, spot_np, point_np, mat_np)
    got = np.asarray(forward(lights, mat))
    errs = {"max_abs_diff_vs_numpy": float(np.max(np.abs(got - ref))),
            "max_abs_diff_hand_fused": float(np.max(np.abs(np.asarray(fused(lights, mat)) - ref))),
            "max_abs_diff_hand_fused_planes": float(np.max(np.abs(np.asarray(
                fused_planes(lights, mat, p_planes, n_planes)) - ref)))}
    (_, g1), (_, g2) = vg(lights, mat), vg_ref(lights, mat)
    errs["max_rel_diff_grad_vs_autodiff"] = max(
        float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-30))
        for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2), strict=True))

    block = jax.block_until_ready
    fns = {
        "numpy_hw3": lambda: numpy_shade_hw3(p_hw3, n_hw3, spot_np, point_np, mat_np),
        "numpy_planes": lambda: numpy_shade(p_np, n_np, spot_np, point_np, mat_np),
        "hand_fused": lambda: block(fused(lights, mat)),
        "hand_fused_planes": lambda: block(fused_planes(lights, mat, p_planes, n_planes)),
        "forward": lambda: block(forward(lights, mat)),
        "value_and_grad": lambda: block(vg(lights, mat)),
        "value_and_grad_autodiff": lambda: block(vg_ref(lights, mat)),
        "jvp": lambda: block(jvp(lights, mat)),
        "value_and_grad_closed_form": lambda: block(vg_cf(lights, mat)),
        "jvp_closed_form": lambda: block(jvp_cf(lights, mat)),
    }
    t = timed_rounds(fns, args.repeats)
    n = args.size
    floor_ms = n * n * 40 / 35e9 * 1e3  # ~40 bytes per pixel at ~35 GB/s (ANCHORS.md)
    res = {"size": n, "device": str(jax.devices()[0]), "jax": jax.__version__,
           "load_average_1min": os.getloadavg()[0], "cpus": os.cpu_count(),
           "ms": t, "compile_s": comp, **errs,
           "forward_speedup_vs_numpy_hw3": t["numpy_hw3"] / t["forward"],
           "forward_over_hand_fused": t["forward"] / t["hand_fused"],
           "forward_over_hand_fused_planes": t["forward"] / t["hand_fused_planes"],
           "forward_over_bandwidth_floor": t["forward"] / floor_ms,
           "value_and_grad_over_forward": t["value_and_grad"] / t["forward"],
           "autodiff_value_and_grad_over_forward": t["value_and_grad_autodiff"] / t["forward"],
           "jvp_over_forward": t["jvp"] / t["forward"],
           "closed_form_value_and_grad_over_forward":
               t["value_and_grad_closed_form"] / t["forward"],
           "closed_form_jvp_over_forward": t["jvp_closed_form"] / t["forward"]}
    f = t["forward"]
    print(f"shading {n}x{n}, spot + point light, Blinn-Phong, local viewer, float32, "
          f"{res['device']}, load average {res['load_average_1min']:.1f} on {res['cpus']} CPUs")
    rows = [("NumPy (H, W, 3)", "numpy_hw3"), ("NumPy x/y/z planes", "numpy_planes"),
            ("hand-fused JAX", "hand_fused"),
            ("hand-fused JAX, planes input", "hand_fused_planes"),
            ("diffshade forward", "forward"),
            ("diffshade value_and_grad", "value_and_grad"),
            ("reference-form value_and_grad", "value_and_grad_autodiff"),
            ("diffshade jvp", "jvp"),
            ("value_and_grad, closed form", "value_and_grad_closed_form"),
            ("jvp, closed form", "jvp_closed_form")]
    for label, key in rows:
        print(f"  {label:30s} {t[key]:8.2f} ms   {t[key] / f:6.2f}x the forward   "
              f"{t['numpy_hw3'] / t[key]:6.1f}x faster than NumPy (H, W, 3)")
    print(f"  bandwidth floor ~{floor_ms:.2f} ms: forward is {f / floor_ms:.1f}x it")
    print("  compile: " + ", ".join(f"{k} {v:.2f} s" for k, v in comp.items()))
    print(f"  max |diffshade - NumPy| = {errs['max_abs_diff_vs_numpy']:.2e}; gradient vs plain "
          f"autodiff, max relative difference {errs['max_rel_diff_grad_vs_autodiff']:.1e}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
