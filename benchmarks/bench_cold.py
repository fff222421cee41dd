"""Cold start: the first render and the first gradient in a fresh process, diffshade vs Mitsuba 3.

Each figure comes from its own new Python process, first with empty caches (a fresh
XDG_CACHE_HOME for diffshade, so its persistent compilation cache starts empty; a fresh HOME for
Mitsuba, whose Dr.Jit keeps its kernel cache in ~/.drjit), then with the caches that this first
process filled (a second process, same folders). The two systems run in turn, size by size, so
that both see the same machine load.

Scene (the one of bench_render.py): a subdivided-tetrahedron sphere (`tetra_sphere(5)`, 4,096
triangles, vertex normals) seen from (0, 0, 3) with a 40 degree vertical field of view, one point
light and one directional light, float32.

* diffshade: per-pixel Blinn-Phong (`shading="phong"`) and Gouraud (`"gouraud"`; `--shadings`),
  each with its own empty cache folder, built as a notebook would
  (`ds.Scene(mesh, lights, material, ds.Camera.look_at(...))`), then `ds.render(scene)`.
  The first gradient is `jax.value_and_grad` of the mean squared difference to a grey image
  with respect to the material's diffuse colour and the point light's diffuse intensity,
  called eagerly (coverage is held fixed: silhouettes give no gradient).
* Mitsuba 3 (`llvm_ad_rgb`, in its own interpreter: `--mitsuba-python`): the same mesh (vertex
  normals), camera and lights (diffshade's lights are given in eye space, Mitsuba's in world
  space: the point light at world (2, 2.5, 4) is diffshade's eye-space (2, 2.5, 1)), a
  `roughplastic` material (a diffuse and a GGX specular lobe,
  the nearest to Blinn-Phong), 1 sample per pixel; `direct` for the render, `prb`
  (max_depth 2, direct light) and `dr.backward` for the gradient w.r.t. the diffuse reflectance
  and the point light's intensity.

"first" is the wall time from after the imports to the result on the host: building the scene
and the first call (compilation included; "call" is the call alone); "again" a second call in the
same process (no compilation); "import" the imports (JAX and diffshade; Mitsuba and Dr.Jit);
"process" the child's whole wall time (interpreter start, imports, both calls). CPU times (every
thread of the process: `time.process_time()` inside, the child's rusage outside) are kept in the
JSON beside the load average before and after each row: on a shared machine the CPU times are the
steadier figure.
Also timed: `diffshade --help` and `diffshade render <scene file>` (the command's wall time with
empty and with warm caches, and the time its own line reports for the work). `--baseline-src`
times a second diffshade (another checkout's src/) in the same run, beside the first.
`--resize` measures only what a new image size costs in a process that has rendered another.
Each child reports the programs it handed to XLA (compiled, or loaded from JAX's persistent
cache) and their XLA time, from `jax.monitoring`.

    .venv/bin/python benchmarks/bench_cold.py [--sizes 256 1024] [--shadings phong gouraud]
        [--mitsuba-python /work/mitsuba-venv/bin/python] [--json results/bench_cold.json]
        [--baseline-src ../main/src]
    .venv/bin/python benchmarks/bench_cold.py --resize [256 1024 512] --json results/bench_resize.json

Mitsuba's gradients need LLVM >= 19 (`DRJIT_LIBLLVM_PATH`, found by `--libllvm` or in the usual
library folders); without a Mitsuba interpreter the peer columns are skipped with a message.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pathlib
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
SIZES = (256, 1024)
MODES = ("render", "grad")
_DEFAULT_MITSUBA = "/work/mitsuba-venv/bin/python"

# --- diffshade's side ---------------------------------------------------------------------------

_DS_CHILD = textwrap.dedent("""
    import json, sys, time
    t0, c0 = time.perf_counter(), time.process_time()
    import jax, jax.numpy as jnp, numpy as np
    import equinox as eqx
    import diffshade as ds
    ds.Scene, ds.render                   # the package's modules load on first use
    out = {"import_s": time.perf_counter() - t0, "cache_dir": ds.compilation_cache.cache_dir()}
    mode, size, shading = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    # programs: XLA programs compiled or loaded from JAX's persistent cache (each traced and
    # lowered first); loaded: those found in that cache. The rasterizer's own serialized
    # executables (diffshade._compilation_cache) are neither.
    compiles = {"programs": 0, "loaded": 0, "traces": 0, "xla_s": 0.0}
    by_program = {}     # program name -> [programs, XLA seconds]: building and the first call

    def on_duration(event, duration, fun_name="?", **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles["programs"] += 1
            compiles["xla_s"] += duration
            entry = by_program.setdefault(fun_name, [0, 0.0])
            entry[0] += 1
            entry[1] += duration
        elif event == "/jax/core/compile/jaxpr_trace_duration":
            compiles["traces"] += 1

    def on_event(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            compiles["loaded"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)

    def build():
        mesh = ds.tetra_sphere(5)
        lights = [ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(1.0, 0.9, 0.8),
                                specular=1.0, attenuation=(1.0, 0.05, 0.01)),
                  ds.DirectionalLight(direction=(-1.0, 0.3, 1.0), ambient=0.0,
                                      diffuse=(0.3, 0.4, 0.6), specular=0.4)]
        mat = ds.Material(ambient=(0.2, 0.1, 0.1), diffuse=(0.8, 0.3, 0.2), specular=0.6,
                          shininess=40.0)
        cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                                fov_y=40.0, width=size, height=size, near=0.5, far=20.0)
        return ds.Scene(mesh, lights, mat, cam, shading=shading)

    def work(scene):
        if mode == "render":
            return np.asarray(ds.render(scene))
        target = jnp.full((size, size, 3), 0.5, scene.material.diffuse.dtype)

        def loss(p):
            s = eqx.tree_at(lambda s: (s.material.diffuse, s.lights[0].diffuse), scene, p)
            return jnp.mean((ds.render(s)[..., :3] - target) ** 2)

        v, g = jax.value_and_grad(loss)((scene.material.diffuse, scene.lights[0].diffuse))
        return [float(v)] + [np.asarray(x).tolist() for x in g]

    t0, c0 = time.perf_counter(), time.process_time()
    scene = build()
    jax.block_until_ready(scene)
    out["scene_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    r = work(scene)
    out["call_s"] = time.perf_counter() - t1
    out["first_s"], out["first_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    out["first_compiles"] = dict(compiles)
    out["first_programs"] = dict(sorted(by_program.items(), key=lambda kv: -kv[1][1]))
    t0, c0 = time.perf_counter(), time.process_time()
    work(scene)
    out["again_s"], out["again_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    out["again_compiles"] = {k: compiles[k] - out["first_compiles"][k] for k in compiles}
    if mode == "render":
        out["covered"] = float((r[..., 3] > 0).mean())
    else:
        out["loss"], out["grads"] = r[0], r[1:]
    print("RESULT " + json.dumps(out))
""")


def _clean_env(**updates) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("DIFFSHADE_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(updates)
    return env


def _result(proc, what):
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{what} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")


def _child(cmd, env, what):
    """Run one child process: its RESULT line, with its whole wall and CPU time added."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = _result(proc, what)
    res["process_s"] = wall
    res["process_cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return res


def diffshade_child(mode, size, shading, cache_home, src=None):
    """One diffshade process; `src`: a source tree to import diffshade from (PYTHONPATH)."""
    env = _clean_env(XDG_CACHE_HOME=str(cache_home))
    if src is not None:
        env["PYTHONPATH"] = str(src)
    return _child([sys.executable, "-c", _DS_CHILD, mode, str(size), shading], env,
                  f"diffshade {shading} {mode} {size}^2")


_RESIZE_CHILD = textwrap.dedent("""
    import json, sys, time
    import jax, numpy as np
    import diffshade as ds
    ds.Scene, ds.render
    shading, sizes = sys.argv[1], [int(v) for v in sys.argv[2:]]
    programs = {}

    def on_duration(event, duration, fun_name="?", **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            programs[fun_name] = programs.get(fun_name, 0.0) + duration

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    mesh = ds.tetra_sphere(5)
    lights = [ds.PointLight(position=(2.0, 2.5, 1.0), attenuation=(1.0, 0.05, 0.01)),
              ds.DirectionalLight(direction=(-1.0, 0.3, 1.0), diffuse=(0.3, 0.4, 0.6))]
    mat = ds.Material(diffuse=(0.8, 0.3, 0.2), specular=0.6, shininess=40.0)
    out = []
    for size in sizes:
        cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=40.0, width=size, height=size,
                                near=0.5, far=20.0)
        scene = ds.Scene(mesh, lights, mat, cam, shading=shading)
        jax.block_until_ready(scene)
        programs.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        np.asarray(ds.render(scene))
        out.append({"size": size, "wall_s": time.perf_counter() - t0,
                    "cpu_s": time.process_time() - c0,
                    "programs": {k: v for k, v in programs.items() if v >= 0.05}})
    print("RESULT " + json.dumps({"renders": out}))
""")


def measure_resize(sizes, shadings, baseline=None):
    """One process per shading (and per source tree): renders at each of `sizes` in turn, with
    an empty cache; what each new size costs (wall, CPU, the XLA time of its programs). The
    scene is built before the clock starts."""
    out = {}
    variants = {"diffshade": None} | ({} if baseline is None else {"baseline": baseline})
    with tempfile.TemporaryDirectory() as tmp:
        for v, src in variants.items():
            for sh in shadings:
                env = _clean_env(XDG_CACHE_HOME=tempfile.mkdtemp(dir=tmp))
                if src is not None:
                    env["PYTHONPATH"] = str(src)
                res = _child([sys.executable, "-c", _RESIZE_CHILD, sh, *map(str, sizes)], env,
                             f"{v} {sh} resize")
                out.setdefault(v, {})[sh] = res
                for r in res["renders"]:
                    top = ", ".join(f"{k.removeprefix('jit(').removesuffix(')')} {t:.2f}"
                                    for k, t in sorted(r["programs"].items(),
                                                       key=lambda kv: -kv[1]))
                    print(f"resize {v:9s} {sh:7s} {r['size']:>4}^2: {r['wall_s']:5.2f} s (cpu "
                          f"{r['cpu_s']:5.2f}); XLA: {top}", flush=True)
    return out


# --- Mitsuba's side -----------------------------------------------------------------------------

_MI_CHILD = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    import numpy as np
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    out = {"import_s": time.perf_counter() - t0, "version": mi.__version__}
    mode, size, mesh_path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    keys = ["sphere.bsdf.diffuse_reflectance.value", "light.intensity.value"]

    def build():
        d = np.load(mesh_path)
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "roughplastic", "distribution": "ggx",
                                      "alpha": 0.1, "diffuse_reflectance":
                                      {"type": "rgb", "value": [0.8, 0.3, 0.2]}})
        mesh = mi.Mesh("sphere", len(d["vertices"]), len(d["faces"]), props=props,
                       has_vertex_normals=True)
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float(np.ascontiguousarray(d["vertices"]).ravel())
        p["faces"] = mi.UInt32(np.ascontiguousarray(d["faces"]).ravel())
        p["vertex_normals"] = mi.Float(np.ascontiguousarray(d["normals"]).ravel())
        p.update()
        integrator = ({"type": "direct"} if mode == "render" else
                      {"type": "prb", "max_depth": 2})
        return mi.load_dict({
            "type": "scene", "integrator": integrator,
            "sensor": {"type": "perspective", "fov": 40.0, "fov_axis": "y", "near_clip": 0.5,
                       "far_clip": 20.0,
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3],
                                                                  target=[0, 0, 0],
                                                                  up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": size, "height": size,
                                "rfilter": {"type": "box"}, "pixel_format": "rgba"},
                       "sampler": {"type": "independent", "sample_count": 1}},
            "sphere": mesh,
            "light": {"type": "point", "position": [2.0, 2.5, 4.0],
                      "intensity": {"type": "rgb", "value": [1.0, 0.9, 0.8]}},
            "sun": {"type": "directional", "direction": [1.0, -0.3, -1.0],
                    "irradiance": {"type": "rgb", "value": [0.3, 0.4, 0.6]}}})

    def work(scene):
        if mode == "render":
            return np.asarray(mi.render(scene, spp=1))
        params = mi.traverse(scene)
        target = mi.TensorXf(np.full((size, size, 4), 0.5, np.float32))
        for k in keys:
            dr.enable_grad(params[k])
        params.update()
        img = mi.render(scene, params, spp=1)
        loss = dr.mean(dr.square(img - target), axis=None)
        dr.backward(loss)
        return [float(np.asarray(loss).ravel()[0])] + [np.asarray(dr.grad(params[k])).tolist()
                                                      for k in keys]

    t0, c0 = time.perf_counter(), time.process_time()
    scene = build()
    out["scene_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    r = work(scene)
    out["call_s"] = time.perf_counter() - t1
    out["first_s"], out["first_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    if mode != "render":
        params = mi.traverse(scene)
        for k in keys:
            dr.set_grad(params[k], 0)
    t0, c0 = time.perf_counter(), time.process_time()
    work(scene)
    out["again_s"], out["again_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    if mode == "render":
        out["covered"] = float((r[..., 3] > 0).mean())
    else:
        out["loss"], out["grads"] = r[0], r[1:]
    print("RESULT " + json.dumps(out))
""")


def find_libllvm(given: str | None) -> str | None:
    """A libLLVM of version >= 19 for Dr.Jit: `given`, $DRJIT_LIBLLVM_PATH, or the newest one in
    the usual library folders."""
    for path in (given, os.environ.get("DRJIT_LIBLLVM_PATH")):
        if path:
            return path if os.path.exists(path) else None
    found = []
    for folder in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64",
                   "/usr/lib", "/usr/local/lib"):
        for path in glob.glob(os.path.join(folder, "libLLVM.so.*")) + glob.glob(
                os.path.join(folder, "libLLVM-*.so")):
            digits = os.path.basename(path).replace("libLLVM", "").strip("-.so")
            major = digits.split(".")[0]
            if major.isdigit() and int(major) >= 19:
                found.append((int(major), path))
    return max(found)[1] if found else None


def mitsuba_child(python, mode, size, mesh_path, home, libllvm):
    env = _clean_env(HOME=str(home))
    if libllvm:
        env["DRJIT_LIBLLVM_PATH"] = libllvm
    return _child([python, "-c", _MI_CHILD, mode, str(size), str(mesh_path)], env,
                  f"Mitsuba {mode} {size}^2")


def mitsuba_available(python) -> str | None:
    """None when `python` runs Mitsuba 3's llvm_ad_rgb variant, else the reason it does not."""
    if not python:
        return "no Mitsuba interpreter given (--mitsuba-python)"
    if not os.path.exists(python):
        return f"{python} does not exist (python3 -m venv DIR && DIR/bin/pip install mitsuba)"
    proc = subprocess.run([python, "-c", "import mitsuba as mi; mi.set_variant('llvm_ad_rgb')"],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return f"{python} cannot load mitsuba's llvm_ad_rgb: {proc.stderr.strip()[-300:]}"
    return None


# --- the command --------------------------------------------------------------------------------

_SCENE_FILE = """\
[geometry]
type = "tetra_sphere"
subdivisions = 5

[[lights]]
type = "point"
position = [2.0, 2.5, 1.0]
ambient = 0.1
diffuse = [1.0, 0.9, 0.8]
specular = 1.0
attenuation = [1.0, 0.05, 0.01]

[[lights]]
type = "directional"
direction = [-1.0, 0.3, 1.0]
ambient = 0.0
diffuse = [0.3, 0.4, 0.6]
specular = 0.4

[material]
ambient = [0.2, 0.1, 0.1]
diffuse = [0.8, 0.3, 0.2]
specular = 0.6
shininess = 40.0

[camera]
type = "look_at"
eye = [0.0, 0.0, 3.0]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov_y = 40.0
width = {size}
height = {size}
near = 0.5
far = 20.0

[options]
shading = "{shading}"
"""


def _command(args, env):
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "diffshade.cli", *args], env=env,
                          capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"diffshade {' '.join(args)} failed:\n{proc.stderr[-2000:]}")
    return wall, proc.stdout


def measure_command(sizes, shading, repeats=3):
    """`diffshade --help` (median of `repeats`) and `diffshade render` of the scene file at each
    size, with empty and with warm caches."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = _clean_env(XDG_CACHE_HOME=os.path.join(tmp, "cache"))
        out["help_s"] = statistics.median(_command(["--help"], env)[0] for _ in range(repeats))
        out["render_help_s"] = statistics.median(_command(["render", "--help"], env)[0]
                                                 for _ in range(repeats))
        for size in sizes:
            scene = pathlib.Path(tmp) / f"sphere{size}.toml"
            scene.write_text(_SCENE_FILE.format(size=size, shading=shading))
            shutil.rmtree(os.path.join(tmp, "cache"), ignore_errors=True)
            for cache in ("empty", "warm"):
                wall, text = _command(["render", str(scene), "-o", str(scene.with_suffix(".png"))],
                                      env)
                # "wrote PATH (WxH) in X s": the command's own timing of the render and write
                work = float(text.rsplit(" in ", 1)[1].split()[0])
                out[f"render_{size}_{cache}"] = {"wall_s": wall, "work_s": work}
    return out


# --- the run ------------------------------------------------------------------------------------

def _write_mesh(path):
    import numpy as np

    import diffshade as ds

    m = ds.tetra_sphere(5)
    np.savez(path, vertices=np.asarray(m.vertices, np.float32),
             faces=np.asarray(m.faces, np.uint32), normals=np.asarray(m.normals, np.float32))
    return int(m.n_faces)


def run(sizes, shadings, mitsuba_python, libllvm, modes=MODES, baseline=None):
    reason = mitsuba_available(mitsuba_python)
    results = {"shadings": list(shadings), "sizes": list(sizes), "cpus": os.cpu_count(),
               "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        mesh_path = pathlib.Path(tmp) / "sphere.npz"
        results["triangles"] = _write_mesh(mesh_path)
        if reason is None:
            libllvm = find_libllvm(libllvm)
            results["libllvm"] = libllvm
            print(f"Mitsuba: {mitsuba_python} (llvm_ad_rgb), DRJIT_LIBLLVM_PATH={libllvm}")
        else:
            print(f"Mitsuba skipped: {reason}")
        results["mitsuba_skipped"] = reason
        for size in sizes:
            for mode in modes:
                row = {"size": size, "mode": mode, "load_before": os.getloadavg()[0],
                       "diffshade": {}}
                # each system and shading its own empty folders, then a second process on them
                home = pathlib.Path(tempfile.mkdtemp(dir=tmp))
                variants = {"diffshade": None} | ({} if baseline is None else
                                                  {"baseline": baseline})
                caches = {(v, sh): pathlib.Path(tempfile.mkdtemp(dir=tmp))
                          for v in variants for sh in shadings}
                for state in ("empty", "warm"):
                    if reason is None:
                        row[f"mitsuba_{state}"] = mitsuba_child(mitsuba_python, mode, size,
                                                                mesh_path, home, libllvm)
                    for (v, sh), cache in caches.items():
                        row.setdefault(v, {}).setdefault(sh, {})[state] = diffshade_child(
                            mode, size, sh, cache, variants[v])
                row["load_after"] = os.getloadavg()[0]
                results["rows"].append(row)
                print(_fmt_row(row), flush=True)
    return results


def _fmt_row(row):
    what = "render" if row["mode"] == "render" else "gradient"
    lines = [f"{row['size']}^2 first {what} (load {row['load_before']:.1f} -> "
             f"{row['load_after']:.1f})"]
    for state in ("empty", "warm"):
        m = row.get(f"mitsuba_{state}")
        if m is not None:
            lines.append(f"  {state:5s} Mitsuba           first {m['first_s']:6.2f} s (cpu "
                         f"{m['first_cpu_s']:5.2f}; call {m['call_s']:.2f}); again "
                         f"{m['again_s'] * 1e3:6.1f} ms; import {m['import_s']:.2f} s")
        for v, sh, by_state in [(name, sh, b) for name in ("diffshade", "baseline")
                                for sh, b in row.get(name, {}).items()]:
            d = by_state[state]
            c = d["first_compiles"]
            ratio = f" = {d['first_s'] / m['first_s']:.2f}x Mitsuba" if m is not None else ""
            lines.append(f"  {state:5s} {v:9s} {sh:7s} first {d['first_s']:6.2f} s (cpu "
                         f"{d['first_cpu_s']:5.2f}; scene {d['scene_s']:.2f}, call "
                         f"{d['call_s']:.2f}; {c['programs'] - c['loaded']} compiled, "
                         f"{c['loaded']} loaded, XLA {c['xla_s']:.2f} s){ratio}; again "
                         f"{d['again_s'] * 1e3:6.1f} ms; import {d['import_s']:.2f} s")
    return "\n".join(lines)


def _fmt_command(c, sizes):
    s = [f"diffshade --help {c['help_s']:.2f} s, render --help {c['render_help_s']:.2f} s"]
    for size in sizes:
        e, w = c[f"render_{size}_empty"], c[f"render_{size}_warm"]
        s.append(f"diffshade render ({size}^2): empty caches {e['wall_s']:.2f} s wall "
                 f"({e['work_s']:.2f} s work), warm {w['wall_s']:.2f} s ({w['work_s']:.2f} s "
                 f"work): fixed cost {w['wall_s'] - w['work_s']:.2f} s")
    return "\n".join(s)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    ap.add_argument("--shadings", nargs="+", default=["phong", "gouraud"],
                    choices=("flat", "gouraud", "phong", "phong_varyings"))
    ap.add_argument("--only", choices=MODES, default=None, help="only renders or gradients")
    ap.add_argument("--mitsuba-python", default=_DEFAULT_MITSUBA,
                    help="an interpreter with Mitsuba 3 installed (its own venv); '' skips it")
    ap.add_argument("--libllvm", default=None, help="libLLVM.so (>= 19) for Dr.Jit")
    ap.add_argument("--no-command", action="store_true", help="skip the command's timings")
    ap.add_argument("--resize", type=int, nargs="*", default=None, metavar="SIZE",
                    help="only the cost of new image sizes in one process (empty cache): renders "
                         "at these sizes in turn (default 256 1024 512)")
    ap.add_argument("--baseline-src", default=None,
                    help="also time diffshade imported from this source folder (e.g. another "
                         "checkout's src/), in the same run, as 'baseline'")
    ap.add_argument("--json", default=str(ROOT / "results" / "bench_cold.json"),
                    help="where to write the figures ('' for nowhere)")
    args = ap.parse_args(argv)
    import jax

    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}; {' and '.join(args.shadings)} shading; seconds of wall "
          f"time")
    if args.resize is not None:
        results = {"resize": measure_resize(args.resize or [256, 1024, 512], args.shadings,
                                            args.baseline_src), "load_average": os.getloadavg()}
        if args.json:
            from diffshade.io import save_json

            save_json(args.json, results)
            print(f"wrote {args.json}")
        return results
    modes = MODES if args.only is None else (args.only,)
    results = run(args.sizes, args.shadings, args.mitsuba_python, args.libllvm, modes,
                  args.baseline_src)
    results["baseline_src"] = args.baseline_src
    if not args.no_command:
        results["command"] = measure_command(args.sizes, args.shadings[0])
        print(_fmt_command(results["command"], args.sizes))
    if args.json:
        from diffshade.io import save_json

        save_json(args.json, results)
        print(f"wrote {args.json}")
    return results


if __name__ == "__main__":
    main()
