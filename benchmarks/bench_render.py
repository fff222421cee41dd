"""Rendering a lit sphere mesh: diffshade.render (JAX, jit, CPU) vs Mesa llvmpipe, same run.

Scene: a subdivided-tetrahedron sphere (4096 triangles by default) seen in perspective, one point
light and one directional light, per-fragment Blinn-Phong ("phong" shading), float32. Prints

* compile time of the first call (separately), then medians after warm-up of
* rasterize alone, shade_fragments alone, the full forward render();
* value_and_grad of an MSE loss against a target image with respect to every light and material
  leaf: with the coverage rasterized once (fitting's use) and through render() itself;
* time vs number of triangles (1k..64k at 512^2) and vs pixels (128^2..2048^2 at 4k triangles);
* llvmpipe's GLSL Blinn-Phong frame of the same scene (tests/gl_reference.py, read-back
  included) when a GL context is available, and the ratios.

    .venv/bin/python benchmarks/bench_render.py [--quick] [--repeats 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffshade as ds
from diffshade import transforms as T
from diffshade.geometry import Mesh, tetra_sphere
from diffshade.raster import rasterize, render, shade_fragments

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
try:
    import gl_reference as glr
except Exception as err:  # the hook: no reference module, or it failed to import
    glr = None
    GL_REASON = f"tests/gl_reference.py not importable ({type(err).__name__}: {err})"
else:
    ok, GL_REASON = glr.gl_available()
    if not ok:
        glr = None

LEVELS = {1024: 4, 4096: 5, 16384: 6, 65536: 7}        # triangles -> subdivisions


def scene():
    f = lambda x: jnp.asarray(x, jnp.float32)
    lights = [ds.PointLight(position=f([2.0, 2.5, 1.0]), ambient=f([0.1] * 3),
                            diffuse=f([1.0, 0.9, 0.8]), specular=f([1.0] * 3),
                            attenuation=f([1.0, 0.05, 0.01])),
              ds.DirectionalLight(direction=f([-1.0, 0.3, 1.0]), ambient=f([0.0] * 3),
                                  diffuse=f([0.3, 0.4, 0.6]), specular=f([0.4] * 3))]
    mat = ds.Material(ambient=f([0.2, 0.1, 0.1]), diffuse=f([0.8, 0.3, 0.2]),
                      specular=f([0.6] * 3), emission=f([0.0] * 3), shininess=f(40.0),
                      alpha=f(1.0))
    mv = np.asarray(T.translate((0.0, 0.0, -3.0)), np.float32)
    return lights, mat, mv


def timed(fn, repeats):
    """(first-call seconds, median ms of `repeats` calls after 2 warm-ups)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    for _ in range(2):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts) * 1e3)


def measure(n_tri, size, repeats, grads=True):
    lights, mat, mv = scene()
    mesh = tetra_sphere(LEVELS[n_tri])
    mesh = Mesh(mesh.vertices.astype(jnp.float32), mesh.faces, mesh.normals.astype(jnp.float32))
    proj = np.asarray(T.perspective(40.0, 1.0, 0.5, 20.0), np.float32)
    kw = dict(model_view=mv, projection=proj, width=size, height=size)
    out = {"triangles": n_tri, "pixels": size * size, "size": size}
    out["compile_s"], out["forward_ms"] = timed(
        lambda: render(mesh, lights, mat, shading="phong", **kw), repeats)
    _, out["raster_ms"] = timed(lambda: rasterize(mesh, **kw), repeats)
    frags = rasterize(mesh, **kw)
    _, out["shade_ms"] = timed(
        lambda: shade_fragments(frags, mesh, lights, mat, model_view=mv, shading="phong"),
        repeats)
    out["covered_pixels"] = int(np.asarray(frags.mask).sum())
    if grads:
        target = jnp.full((size, size, 3), 0.5, jnp.float32)

        @jax.jit
        def vg_fixed(params, frags):
            def loss(p):
                img = shade_fragments(frags, mesh, p[0], p[1], model_view=mv, shading="phong")
                return jnp.mean((img[..., :3] - target) ** 2)
            return jax.value_and_grad(loss)(params)

        def vg_render(params):
            def loss(p):
                img = render(mesh, p[0], p[1], shading="phong", **kw)
                return jnp.mean((img[..., :3] - target) ** 2)
            return jax.value_and_grad(loss)(params)

        out["grad_compile_s"], out["value_and_grad_ms"] = timed(
            lambda: vg_fixed((lights, mat), frags), repeats)
        _, out["value_and_grad_render_ms"] = timed(lambda: vg_render((lights, mat)), repeats)
    if glr is not None:
        v = np.asarray(mesh.vertices, np.float64)
        try:
            out["llvmpipe_ms"] = glr.time_glsl_render(
                v, np.asarray(mesh.normals, np.float64), np.asarray(mesh.faces), lights, mat,
                np.asarray(mv, np.float64), np.asarray(proj, np.float64), size, size,
                repeats=repeats, shading="phong")
        except Exception as err:   # report, do not hide
            out["llvmpipe_error"] = f"{type(err).__name__}: {err}"
    return out


def _fmt(r):
    s = (f"{r['triangles']:>6} tri {r['size']:>4}^2: compile {r['compile_s']:5.2f} s  "
         f"forward {r['forward_ms']:8.2f} ms (raster {r['raster_ms']:7.2f}, shade "
         f"{r['shade_ms']:7.2f})")
    if "value_and_grad_ms" in r:
        vg = r["value_and_grad_ms"]
        s += (f"  value_and_grad {vg:7.2f} ms (x{vg / r['forward_ms']:.2f}"
              f" fwd; through render {r['value_and_grad_render_ms']:.2f})")
    if "llvmpipe_ms" in r:
        gl = r["llvmpipe_ms"]
        s += f"  llvmpipe {gl:6.2f} ms  ratio x{r['forward_ms'] / gl:.2f}"
    elif "llvmpipe_error" in r:
        s += f"  llvmpipe error: {r['llvmpipe_error']}"
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    repeats = args.repeats or (5 if args.quick else 20)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, float32, {os.cpu_count()} CPUs")
    if glr is None:
        print(f"llvmpipe: unavailable ({GL_REASON})")
    else:
        print(f"llvmpipe: {glr.renderer_string('core')}")
    results = {"headline": [], "triangles": [], "pixels": []}
    print("\n-- headline scenes (per-fragment Blinn-Phong, 2 lights) --")
    for size in ((256, 512) if args.quick else (256, 512)):
        r = measure(4096, size, repeats)
        results["headline"].append(r)
        print(_fmt(r))
    print("\n-- time vs triangles at 512^2 --")
    for n in ((1024, 16384) if args.quick else (1024, 4096, 16384, 65536)):
        r = measure(n, 512, repeats, grads=False)
        results["triangles"].append(r)
        print(_fmt(r))
    print("\n-- time vs pixels, 4096 triangles --")
    for size in ((128, 1024) if args.quick else (128, 256, 512, 1024, 2048)):
        r = measure(4096, size, max(3, repeats // (1 if size <= 512 else 4)), grads=False)
        results["pixels"].append(r)
        print(_fmt(r))
    head = results["headline"][0]
    print("\nsummary (256^2, 4096 triangles):")
    print(f"  forward {head['forward_ms']:.2f} ms; "
          f"value_and_grad {head['value_and_grad_ms']:.2f} ms"
          f" = x{head['value_and_grad_ms'] / head['forward_ms']:.2f} forward (target <= x3)")
    if "llvmpipe_ms" in head:
        print(f"  llvmpipe {head['llvmpipe_ms']:.2f} ms: forward = x"
              f"{head['forward_ms'] / head['llvmpipe_ms']:.2f} llvmpipe (target <= x4)")
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".json")
        with os.fdopen(fd, "w") as fh:
            json.dump(results, fh, indent=1)
        os.replace(tmp, path)
    return results


if __name__ == "__main__":
    main()
