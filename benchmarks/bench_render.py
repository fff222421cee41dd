"""Rendering a lit sphere mesh: diffshade.render (JAX, jit, CPU) vs Mesa llvmpipe, same run.

Scene: a subdivided-tetrahedron sphere (4,096 triangles) seen in perspective, one point light and
one directional light, per-fragment Blinn-Phong ("phong" shading), float32. Rows:

* forward render() at 256^2 .. 2048^2, with rasterize and shade_fragments alone, and llvmpipe's
  GLSL Blinn-Phong frame of the same scene (buffers uploaded once; clear, draw and read-back
  timed), the two timed in alternation so that both see the same machine load;
* value_and_grad of an MSE loss w.r.t. every light and material leaf with the coverage
  rasterized once (fitting's use) at 512^2 and 1024^2, against the forward render;
* compile time of each jitted entry point (rasterize, shade_fragments, render, a new mesh size)
  and the first render in a fresh process with and without the persistent compilation cache,
  each in its own subprocess;
* with `--tiled-memory`: the peak resident set (`ru_maxrss`) of a fresh process rendering one
  frame with `render_tiled(tile=512)` at 1024^2 .. 8192^2 (a 1280-triangle icosphere, Gouraud,
  float32; tiles handed to `on_tile` and written to a temporary file with plain writes, so that
  the image itself is not held), and untiled `render` at 1024^2 / 2048^2 for comparison.

Times are medians of wall-clock time and of process CPU time (llvmpipe's worker threads run in
this process, so its CPU time is counted too). On a shared machine the wall-clock figures of
both sides swell with the load; the CPU-time ratio is the steadier one.

    .venv/bin/python benchmarks/bench_render.py [--quick] [--repeats 15] [--json PATH]
    .venv/bin/python benchmarks/bench_render.py --sizes --no-startup --tiled-memory
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap

import jax
import jax.numpy as jnp
import numpy as np

import diffshade as ds
from diffshade import transforms as T
from diffshade.geometry import Mesh, tetra_sphere
from diffshade.io import save_json
from diffshade.raster import rasterize, render, shade_fragments
from diffshade.timing import interleaved_wall_cpu_ms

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

LEVEL = 5                      # tetra_sphere(5): 4,096 triangles
SIZES = (256, 512, 1024, 2048)
GRAD_SIZES = (512, 1024)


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
    proj = np.asarray(T.perspective(40.0, 1.0, 0.5, 20.0), np.float32)
    return lights, mat, mv, proj


def sphere(level=LEVEL):
    m = tetra_sphere(level)
    return Mesh(m.vertices.astype(jnp.float32), m.faces, m.normals.astype(jnp.float32))


def interleaved(fns, repeats, warmup=2):
    """{name: (wall ms, CPU ms)} medians; the functions run in turn, `repeats` rounds, after
    `warmup` calls of each (`diffshade.timing.interleaved_wall_cpu_ms`)."""
    return interleaved_wall_cpu_ms(fns, reps=repeats, warmup=warmup)


class Llvmpipe:
    """The same scene uploaded once to Mesa's core-profile context; `draw()` renders it and
    reads the RGBA32F image back."""

    def __init__(self, mesh, lights, mat, mv, proj, size):
        from diffshade.reference.glsl import _GLSLScene

        self._scene = _GLSLScene(
            np.asarray(mesh.vertices, np.float64), np.asarray(mesh.normals, np.float64),
            np.asarray(mesh.faces), lights, mat, np.asarray(mv, np.float64),
            np.asarray(proj, np.float64), size, size, shading="phong", model="blinn",
            background=(0.0, 0.0, 0.0, 0.0), global_ambient=0.2, local_viewer=False,
            two_sided=False, clamp_vertex_colors=False, lights_in="eye")

    def draw(self):
        return self._scene.draw()

    def release(self):
        self._scene.release()


def measure_size(size, repeats, grads):
    lights, mat, mv, proj = scene()
    mesh = sphere()
    kw = dict(model_view=mv, projection=proj, width=size, height=size)
    frags = rasterize(mesh, **kw)
    fns = {
        "render": lambda: render(mesh, lights, mat, shading="phong", **kw),
        "rasterize": lambda: rasterize(mesh, **kw),
        "shade_fragments": lambda: shade_fragments(frags, mesh, lights, mat, model_view=mv,
                                                   shading="phong"),
    }
    if size >= 1024:   # the tiled path (bit-identical to render), 512^2 tiles
        fns["render_tile512"] = lambda: render(mesh, lights, mat, shading="phong", tile=512, **kw)
    if grads:
        target = jnp.full((size, size, 3), 0.5, jnp.float32)

        @jax.jit
        def vg_fixed(params, frags):
            def loss(p):
                img = shade_fragments(frags, mesh, p[0], p[1], model_view=mv, shading="phong")
                return jnp.mean((img[..., :3] - target) ** 2)
            return jax.value_and_grad(loss)(params)

        fns["value_and_grad"] = lambda: vg_fixed((lights, mat), frags)
    gl = None
    if glr is not None:
        try:
            gl = Llvmpipe(mesh, lights, mat, mv, proj, size)
            fns["llvmpipe"] = gl.draw
        except Exception as err:   # report, do not hide
            print(f"  llvmpipe error at {size}^2: {type(err).__name__}: {err}")
    try:
        t = interleaved(fns, repeats)
    finally:
        if gl is not None:
            gl.release()
    out = {"size": size, "triangles": int(mesh.n_faces), "covered_pixels":
           int(np.asarray(frags.mask).sum())}
    for k, (w, c) in t.items():
        out[f"{k}_ms"], out[f"{k}_cpu_ms"] = w, c
    return out


def _fmt(r):
    s = (f"{r['size']:>4}^2: render {r['render_ms']:7.1f} ms (cpu {r['render_cpu_ms']:6.1f}) = "
         f"rasterize {r['rasterize_ms']:6.1f} ({r['rasterize_cpu_ms']:6.1f}) + shade "
         f"{r['shade_fragments_ms']:6.1f} ({r['shade_fragments_cpu_ms']:6.1f})")
    if "llvmpipe_ms" in r:
        s += (f" | llvmpipe {r['llvmpipe_ms']:6.1f} ({r['llvmpipe_cpu_ms']:6.1f}) | ratio "
              f"x{r['render_ms'] / r['llvmpipe_ms']:.2f} wall, "
              f"x{r['render_cpu_ms'] / r['llvmpipe_cpu_ms']:.2f} cpu")
    if "render_tile512_ms" in r:
        s += (f" | render(tile=512) {r['render_tile512_ms']:6.1f} ({r['render_tile512_cpu_ms']:6.1f})"
              f" = x{r['render_tile512_ms'] / r['render_ms']:.2f} untiled")
    if "value_and_grad_ms" in r:
        s += (f" | value_and_grad {r['value_and_grad_ms']:6.1f} ({r['value_and_grad_cpu_ms']:6.1f})"
              f" = x{r['value_and_grad_ms'] / r['render_ms']:.2f} the forward render"
              f" (cpu x{r['value_and_grad_cpu_ms'] / r['render_cpu_ms']:.2f})")
    return s


# --- compile time and first render, each in a fresh process ------------------------------------

_CHILD = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    import jax, jax.numpy as jnp
    sys.path.insert(0, {bench_dir!r})
    import bench_render as b
    import diffshade as ds
    from diffshade.geometry import Mesh
    from diffshade.raster import rasterize, render, shade_fragments
    out = {{"import_s": time.perf_counter() - t0, "cache_dir": ds.compilation_cache.cache_dir()}}
    lights, mat, mv, proj = b.scene()
    mesh = b.sphere()
    kw = dict(model_view=mv, projection=proj, width={size}, height={size})

    def first(name, fn):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        out[name + "_s"] = time.perf_counter() - t0
        out[name + "_cpu_s"] = time.process_time() - c0

    if {parts!r}:
        first("rasterize", lambda: rasterize(mesh, **kw))
        frags = rasterize(mesh, **kw)
        first("shade_fragments", lambda: shade_fragments(frags, mesh, lights, mat, model_view=mv,
                                                         shading="phong"))
    else:
        first("render", lambda: render(mesh, lights, mat, shading="phong", **kw))
        # 8 faces fewer: the same padded mesh size and slot capacity, so no new rasterizer
        # (a change that crosses a capacity step compiles one); the shading compiles anew
        smaller = Mesh(mesh.vertices, mesh.faces[:-8], mesh.normals)
        first("render_new_mesh_size", lambda: render(smaller, lights, mat, shading="phong", **kw))
    print("RESULT " + json.dumps(out))
""")


def fresh_process(size, *, cache, parts):
    """Timings of the first calls in a new Python process. `cache`: a folder, or None (off)."""
    env = dict(os.environ)
    env["DIFFSHADE_COMPILATION_CACHE"] = "0" if cache is None else str(cache)
    code = _CHILD.format(bench_dir=str(pathlib.Path(__file__).resolve().parent), size=size,
                         parts=parts)
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=False)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"benchmark subprocess failed:\n{proc.stderr[-2000:]}")


def measure_startup(size=512):
    res = {"uncached_parts": fresh_process(size, cache=None, parts=True),
           "uncached": fresh_process(size, cache=None, parts=False)}
    with tempfile.TemporaryDirectory() as tmp:
        res["cache_cold"] = fresh_process(size, cache=tmp, parts=False)     # fills the cache
        res["cache_warm"] = fresh_process(size, cache=tmp, parts=False)
        res["cache_warm_parts"] = fresh_process(size, cache=tmp, parts=True)
        res["cache_entries"] = len(os.listdir(tmp))
    return res


_MEMORY_CHILD = textwrap.dedent("""
    import json, resource, sys, tempfile, time
    import numpy as np
    import diffshade as ds
    size, tile = int(sys.argv[1]), int(sys.argv[2])
    mesh = ds.icosphere(3)
    cam = ds.Camera.look_at((0.3, 0.4, 3.0), width=size, height=size, fov_y=40.0)
    scene = ds.Scene(mesh, [ds.PointLight(position=(2.0, 2.0, 3.0), specular=1.0)],
                     ds.Material(diffuse=(0.7, 0.4, 0.3), specular=0.5, shininess=20.0), cam)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0, c0 = time.perf_counter(), time.process_time()
    if tile == 0:
        coverage = float(np.asarray(ds.render(scene))[..., 3].sum())
    else:
        acc = []
        with tempfile.TemporaryFile() as fh:
            def keep(r, c, rgba):
                fh.write(np.ascontiguousarray(rgba).tobytes())
                acc.append(float(rgba[..., 3].sum()))
            ds.render_tiled(scene, tile=tile, on_tile=keep)
        coverage = sum(acc)
    out = dict(size=size, tile=tile, seconds=time.perf_counter() - t0,
               cpu_seconds=time.process_time() - c0, coverage=coverage,
               baseline_mib=base / 1024.0,
               peak_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    print("RESULT " + json.dumps(out))
""")


def peak_memory(size, tile):
    """Peak RSS (MiB) and time of one frame in a fresh process; tile 0: untiled `render`."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    proc = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(size), str(tile)], env=env,
                          capture_output=True, text=True, check=False)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"benchmark subprocess failed:\n{proc.stderr[-2000:]}")


def measure_tiled_memory(tiled_sizes=(1024, 4096, 8192), untiled_sizes=(1024, 2048), tile=512):
    rows = []
    for size in untiled_sizes:
        rows.append(peak_memory(size, 0))
    for size in tiled_sizes:
        rows.append(peak_memory(size, tile))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    ap.add_argument("--no-startup", action="store_true", help="skip the fresh-process rows")
    ap.add_argument("--tiled-memory", action="store_true",
                    help="peak RSS of tiled (512) renders at 1024^2 .. 8192^2, each in a fresh "
                         "process")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    repeats = args.repeats or (5 if args.quick else 15)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, float32, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"llvmpipe: {GL_REASON if glr is None else glr.renderer_string('core')}")
    results = {"sizes": []}
    print(f"\n-- forward render vs llvmpipe, {sphere().n_faces} triangles, per-fragment "
          "Blinn-Phong, 2 lights (wall ms, cpu ms in parentheses) --")
    for size in args.sizes:
        reps = max(3, repeats if size <= 512 else repeats // (2 if size <= 1024 else 4))
        r = measure_size(size, reps, grads=size in GRAD_SIZES)
        results["sizes"].append(r)
        print(_fmt(r), flush=True)
    if not args.no_startup:
        print("\n-- first calls in a fresh process, 512^2 (seconds; compile time included) --")
        st = measure_startup(512)
        results["startup"] = st
        def t(r, k):
            return f"{r[k + '_s']:.2f} s (cpu {r[k + '_cpu_s']:.2f})"

        for name, parts, whole in (("no cache", "uncached_parts", "uncached"),
                                   ("warm cache", "cache_warm_parts", "cache_warm")):
            p, w = st[parts], st[whole]
            print(f"{name}: rasterize {t(p, 'rasterize')}, then shade_fragments "
                  f"{t(p, 'shade_fragments')}; render {t(w, 'render')}, then a mesh with 8 "
                  f"faces fewer {t(w, 'render_new_mesh_size')}")
        c = st["cache_cold"]
        print(f"empty cache (compiles and stores): render {t(c, 'render')}; "
              f"{st['cache_entries']} cache entries; import diffshade "
              f"{st['uncached']['import_s']:.2f} s, not included")
    if args.tiled_memory:
        print("\n-- peak RSS of one frame in a fresh process (icosphere(3), Gouraud, float32; "
              "tiles written to a file) --")
        rows = measure_tiled_memory()
        results["tiled_memory"] = rows
        for r in rows:
            what = f"render_tiled(tile={r['tile']})" if r["tile"] else "render (untiled)"
            print(f"{r['size']:>5}^2 {what}: peak {r['peak_mib']:.0f} MiB (baseline "
                  f"{r['baseline_mib']:.0f}), {r['seconds']:.1f} s (cpu {r['cpu_seconds']:.1f}), "
                  f"coverage {r['coverage']:.0f} px", flush=True)
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_json(path, results, indent=1)       # atomic, through a hidden temporary file
    return results


if __name__ == "__main__":
    main()
