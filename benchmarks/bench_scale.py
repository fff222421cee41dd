"""How diffshade scales: time and peak memory against image size, triangles, lights, batch size,
texel count and (simulated) device count.

    .venv/bin/python benchmarks/bench_scale.py            # a few minutes on 2 cores
    .venv/bin/python benchmarks/bench_scale.py --full     # adds the 8192^2 tiled render
    .venv/bin/python benchmarks/bench_scale.py --contours # only: 16384^2 contours in chunks

Peak memory is the peak resident set size of a fresh subprocess (`ru_maxrss`) rendering one
frame, so each figure includes the process baseline (Python, JAX, compiled code). Tiled renders
hand each tile to a callback (`on_tile`) that writes it to a file, so the image
itself is not held in memory (written to a temporary file with plain writes; the dirty pages of
a memory map would count in the resident set). Simulated devices are CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=8` set in a subprocess before jax is imported);
on a 2-core machine they share the same cores, so that part measures the overhead of splitting,
not a speed-up. Times are medians after one warm-up call (compilation excluded), float32.

Writes results/bench_scale.json and docs/img/scale_*.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))


def median_time(fn, repeat=3):
    """Median seconds of `fn()` over `repeat` calls after one warm-up call (the result waited
    for: `diffshade.timing.median_ms`)."""
    from diffshade.timing import median_ms
    return median_ms(fn, reps=repeat, warmup=1) / 1e3


# ----------------------------------------------------------------------------------------------
# Subprocess measurements (peak RSS)

_RENDER_CHILD = textwrap.dedent('''
    import json, resource, sys, tempfile, time
    import numpy as np
    import diffshade as ds
    size, tile, subdiv = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    mesh = ds.icosphere(subdiv)
    cam = ds.Camera.look_at((0.3, 0.4, 3.0), width=size, height=size, fov_y=40.0)
    scene = ds.Scene(mesh, [ds.PointLight(position=(2.0, 2.0, 3.0), specular=1.0)],
                     ds.Material(diffuse=(0.7, 0.4, 0.3), specular=0.5, shininess=20.0), cam)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    if tile == 0:
        img = np.asarray(ds.render(scene))
        total = float(img[..., 3].sum())
    else:
        # tiles go to a file with plain writes: the page cache of a memory map would count
        # in the resident set of this process
        acc = []
        with tempfile.TemporaryFile() as fh:
            def keep(r, c, rgba):
                fh.write(np.ascontiguousarray(rgba, dtype=np.float32).tobytes())
                acc.append(float(rgba[..., 3].sum()))
            ds.render_tiled(scene, tile=tile, on_tile=keep)
        total = sum(acc)
    seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print("RESULT" + json.dumps(dict(size=size, tile=tile, faces=int(mesh.n_faces),
                                     seconds=seconds, peak_mib=peak / 1024.0,
                                     baseline_mib=base / 1024.0, coverage=total)))
''')


def _child(code, args=(), env=None, timeout=900):
    e = dict(os.environ)
    e.update(env or {})
    e.setdefault("JAX_PLATFORMS", "cpu")
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                          text=True, env=e, timeout=timeout, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


def bench_render_memory(sizes_untiled, sizes_tiled, tile, subdiv):
    rows = []
    for size in sizes_untiled:
        rows.append(_child(_RENDER_CHILD, (size, 0, subdiv)))
        print(f"  untiled {size}^2: {rows[-1]['seconds']:.2f} s, peak {rows[-1]['peak_mib']:.0f} MiB",
              flush=True)
    for size in sizes_tiled:
        rows.append(_child(_RENDER_CHILD, (size, tile, subdiv)))
        print(f"  tiled {size}^2 (tile {tile}): {rows[-1]['seconds']:.2f} s, peak "
              f"{rows[-1]['peak_mib']:.0f} MiB", flush=True)
    return rows


_DEVICE_CHILD = textwrap.dedent('''
    import json, sys
    import jax
    import numpy as np
    from jax.sharding import Mesh
    import diffshade as ds
    from diffshade.fitting._demo_cases import gbuffer_batch_case
    from diffshade.timing import first_and_median_ms
    size, b = int(sys.argv[1]), int(sys.argv[2])
    case = gbuffer_batch_case(size)
    _, _, targets = case.targets(np.random.default_rng(0), b)
    targets = targets.astype(np.float32)
    rows = []
    for n in (1, 2, 4, 8):
        mesh = Mesh(np.array(jax.devices()[:n]), ("batch",))
        run = lambda: ds.fit_batch(case.render, case.p0, targets, free=case.free, mesh=mesh)
        first, med = first_and_median_ms(run, reps=3)
        r = run()
        rows.append(dict(devices=n, batch=b, seconds=med / 1e3, first=first / 1e3,
                         converged=int(r.converged.sum())))
    print("RESULT" + json.dumps(rows))
''')


def bench_devices(size=32, batch=16):
    """fit_batch of `batch` problems on a `size`^2 G-buffer (`diffshade.fitting._demo_cases`,
    the problem tests/test_sharding.py checks) over 1, 2, 4 and 8 simulated CPU devices."""
    return _child(_DEVICE_CHILD, (size, batch),
                  env={"XLA_FLAGS": "--xla_force_host_platform_device_count=8"})


# ----------------------------------------------------------------------------------------------
# In-process measurements


def bench_triangles(size, subdivs):
    import diffshade as ds
    rows = []
    for sd in subdivs:
        mesh = ds.icosphere(sd)
        cam = ds.Camera.look_at((0.3, 0.4, 3.0), width=size, height=size, fov_y=40.0)
        scene = ds.Scene(mesh, [ds.PointLight(position=(2.0, 2.0, 3.0), specular=1.0)],
                         ds.Material(specular=0.5, shininess=20.0), cam, shading="phong")
        sec = median_time(lambda s=scene: ds.render(s))
        rows.append(dict(faces=int(mesh.n_faces), size=size, seconds=sec))
        print(f"  render {size}^2, {mesh.n_faces} faces: {1e3 * sec:.1f} ms", flush=True)
    return rows


def bench_lights(size, counts):
    import diffshade as ds
    g = ds.sphere_gbuffer(size, size)
    rows = []
    mat = ds.Material(specular=0.5, shininess=20.0)
    for k in counts:
        lights = [ds.PointLight(position=(np.cos(i), np.sin(i), 1.0), specular=1.0)
                  for i in range(k)]
        sec = median_time(lambda ls=lights: ds.shade(g.points, g.normals, ls, mat))
        rows.append(dict(lights=k, size=size, seconds=sec))
        print(f"  shade {size}^2, {k} lights: {1e3 * sec:.2f} ms", flush=True)
    return rows


def bench_batch(sizes, size=32):
    """fit_batch against a Python loop of `solve` on the same targets (the shared problem of
    `diffshade.fitting._demo_cases`), one generator drawing the batches in turn; the two timed
    in alternation (`diffshade.timing.interleaved_ms`: one warm-up call each, median of 2)."""
    import diffshade as ds
    from diffshade.fitting._demo_cases import gbuffer_batch_case
    from diffshade.timing import interleaved_ms

    case = gbuffer_batch_case(size)
    render, free, p0 = case.render, case.free, case.p0
    rng = np.random.default_rng(0)
    rows = []
    for b in sizes:
        _, _, targets = case.targets(rng, b)
        ms = interleaved_ms({
            "batch": lambda t=targets: ds.fit_batch(render, p0, t, free=free),
            "loop": lambda t=targets: [ds.solve(render, p0, t[i], free=free)
                                       for i in range(len(t))]}, reps=2)
        sec, loop = ms["batch"] / 1e3, ms["loop"] / 1e3
        rows.append(dict(batch=b, seconds=sec, loop_seconds=loop))
        print(f"  fit_batch B={b}: {sec:.3f} s (loop of solve: {loop:.3f} s)", flush=True)
    return rows


def _texel_problem(n, k=12):
    import diffshade as ds
    x = (np.arange(n) + 0.5) / n * 2 - 1
    gx, gy = np.meshgrid(x, -x)
    r2 = gx**2 + gy**2
    normals = np.stack([gx, gy, np.sqrt(np.maximum(1.2 - r2, 0.2))], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    pts = np.stack([gx, gy, 0 * gx], -1)
    mat = ds.Material(ambient=0.0, diffuse=np.stack([0.3 + 0.4 * (gx > 0), 0.5 + 0 * gx,
                                                     0.4 + 0.1 * gy], -1),
                      specular=0.4, shininess=20.0 + 10 * gx)
    lights = []
    for i in range(k):
        a, t = 2 * np.pi * i / (k // 2) + 0.3 * (i >= k // 2), 0.35 if i < k // 2 else 0.9
        lights.append(ds.DirectionalLight(direction=(t * np.cos(a), t * np.sin(a), 1.0)))
    imgs = np.stack([np.asarray(ds.shade(pts, normals, lt, mat, global_ambient=0.0))
                     for lt in lights]).astype(np.float32)
    return imgs, lights


def bench_texels(sizes, chunk):
    import diffshade as ds
    rows = []
    for n in sizes:
        imgs, lights = _texel_problem(n)
        run = lambda i=imgs, lt=lights: ds.fit_texels(i, lt, progress=False, chunk_size=chunk)
        sec = median_time(run, repeat=1)
        r = run()
        rows.append(dict(texels=n * n, seconds=sec, us_per_texel=1e6 * sec / (n * n),
                         converged=r.converged_fraction,
                         median_steps=float(np.median(r.steps)),
                         max_steps=int(r.steps.max())))
        print(f"  fit_texels {n}^2: {sec:.2f} s ({rows[-1]['us_per_texel']:.0f} us/texel), "
              f"converged {100 * r.converged_fraction:.1f}%, steps median "
              f"{rows[-1]['median_steps']:.0f} max {rows[-1]['max_steps']}", flush=True)
    return rows


def bench_texel_solvers(n):
    """The per-texel solver against optimistix's LevenbergMarquardt vmapped over the same
    residuals (no bounds), from the same starts; after a first (compiling) call of each, one
    call of each in alternation (`diffshade.timing.interleaved_ms`)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    import diffshade as ds
    from diffshade.fitting import texels as T
    from diffshade.timing import first_and_median_ms, interleaved_ms

    imgs, lights = _texel_problem(n)
    own_call = lambda: ds.fit_texels(imgs, lights, progress=False, chunk_size=n * n)
    r = own_call()  # compiles; its Woodham starts seed the optimistix solve below
    layout = T._Layout(diffuse=True, specular=True, shininess=True, normals=True, grey=False)
    cfg = T._Config(layout=layout, model="blinn", max_steps=200, ftol=1e-10, xtol=1e-10,
                    max_shininess=1e4)
    table = T._light_table(lights, jnp.float32)
    k = imgs.shape[0]
    obs = jnp.asarray(np.moveaxis(imgs, 0, 2).reshape(n * n, k, 3))
    sw = jnp.ones_like(obs)
    pts = jnp.asarray(T._texel_points(None, None, n, n, np.float32).reshape(-1, 3))
    theta0 = layout.pack(jnp.asarray(r.woodham_diffuse.reshape(-1, 3)),
                         jnp.full((n * n, 3), 0.3, jnp.float32),
                         jnp.full((n * n,), 16.0, jnp.float32),
                         jnp.asarray(r.woodham_normals.reshape(-1, 3)))
    fixed = jnp.zeros((n * n, 10), jnp.float32)

    @eqx.filter_jit
    def optx_solve(theta0, obs, sw, fixed, pts):
        def one(t0, o, w, f, p):
            fn = lambda th, _: T._residual(cfg, th, o, w, f, p, table)
            sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8), t0,
                                     max_steps=200, throw=False)
            return sol.value, sol.stats["num_steps"]
        return jax.vmap(one)(theta0, obs, sw, fixed, pts)

    optx_call = lambda: optx_solve(theta0, obs, sw, fixed, pts)
    optx_first = first_and_median_ms(optx_call, reps=1)[0] / 1e3  # compiles, then a warm call
    ms = interleaved_ms({"own": own_call, "optx": optx_call}, reps=1, warmup=0)  # both warm
    own, optx_time = ms["own"] / 1e3, ms["optx"] / 1e3
    out = dict(texels=n * n, own_seconds=own, optx_seconds=optx_time,
               optx_first_call_seconds=optx_first)
    print(f"  texel solver {n}^2: own projected LM {own:.2f} s (with starts), optimistix LM "
          f"vmapped {optx_time:.2f} s (LM only, no bounds)", flush=True)
    return out


# ----------------------------------------------------------------------------------------------
# Figures


def figures(res):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffshade.io import save_figure

    img = os.path.join(ROOT, "docs", "img")
    rows = res["render_memory"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for tiled, label in ((False, "untiled"), (True, f"tiled ({res['tile']})")):
        sel = [r for r in rows if (r["tile"] > 0) == tiled]
        if not sel:
            continue
        px = [r["size"] ** 2 / 1e6 for r in sel]
        axes[0].loglog(px, [r["seconds"] for r in sel], "o-", label=label)
        axes[1].semilogx(px, [r["peak_mib"] for r in sel], "o-", label=label)
    axes[0].set(xlabel="megapixels", ylabel="seconds (first frame, incl. compile)",
                title="render time against image size")
    axes[1].set(xlabel="megapixels", ylabel="peak RSS (MiB)",
                title=f"peak memory, {rows[0]['faces']} triangles")
    for ax in axes:
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    save_figure(fig, os.path.join(img, "scale_render.png"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    t = res["triangles"]
    axes[0].loglog([r["faces"] for r in t], [1e3 * r["seconds"] for r in t], "o-")
    axes[0].set(xlabel="triangles", ylabel="ms", title=f"render {t[0]['size']}², Phong")
    li = res["lights"]
    axes[1].plot([r["lights"] for r in li], [1e3 * r["seconds"] for r in li], "o-")
    axes[1].set(xlabel="lights", ylabel="ms", title=f"shade {li[0]['size']}² G-buffer")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    save_figure(fig, os.path.join(img, "scale_geometry_lights.png"))

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    b = res["batch"]
    axes[0].loglog([r["batch"] for r in b], [r["seconds"] for r in b], "o-", label="fit_batch")
    axes[0].loglog([r["batch"] for r in b], [r["loop_seconds"] for r in b], "s--",
                   label="loop of solve")
    axes[0].set(xlabel="problems B", ylabel="seconds", title="batched fits, 32² G-buffer")
    axes[0].legend()
    tx = res["texels"]
    axes[1].loglog([r["texels"] for r in tx], [r["seconds"] for r in tx], "o-")
    axes[1].set(xlabel="texels", ylabel="seconds", title="fit_texels, 12 lights")
    dv = res["devices"]
    axes[2].plot([r["devices"] for r in dv], [r["seconds"] for r in dv], "o-")
    axes[2].set(xlabel="simulated CPU devices (2 real cores)", ylabel="seconds",
                title=f"fit_batch B={dv[0]['batch']} split over devices")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    save_figure(fig, os.path.join(img, "scale_fit.png"))


# ----------------------------------------------------------------------------------------------
# Contours of very large fields: find_contours and the sparse marching_squares in chunks

_FIELD_CHILD = textwrap.dedent('''
    import sys
    import numpy as np
    path, kind, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(n, n))
    rng = np.random.default_rng(0)
    m = 24  # smooth noise: a random trigonometric polynomial of degree < m per axis
    wr, wc = (rng.uniform(0, 40, m) * 2 * np.pi / n for _ in range(2))
    pr, pc = rng.uniform(0, 2 * np.pi, (2, m))
    coef = rng.normal(size=(m, m)) / np.sqrt(m)
    cols = np.cos(np.arange(n)[:, None] * wc + pc)
    x = np.linspace(-2.0, 2.0, n)
    for r0 in range(0, n, 1024):
        rows = np.arange(r0, min(r0 + 1024, n))
        if kind == "cassini":  # ovals of Cassini, a = 1: (x^2 + y^2)^2 - 2 (x^2 - y^2)
            y = -1.5 + 3.0 * rows / (n - 1)
            x2, y2 = (x * x)[None, :], (y * y)[:, None]
            out[rows] = (x2 + y2) ** 2 - 2 * (x2 - y2)
        else:
            out[rows] = np.cos(rows[:, None] * wr + pr) @ coef @ cols.T
    out.flush()
    print("RESULT{}")
''')

_CONTOUR_CHILD = textwrap.dedent('''
    import hashlib, json, resource, sys, time
    import numpy as np
    path, what, level, chunk, mmap = sys.argv[1], sys.argv[2], float(sys.argv[3]), \
        int(sys.argv[4]), sys.argv[5] == "1"
    field = np.load(path, mmap_mode="r" if mmap else None)
    import diffshade as ds
    import skimage.measure
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if what.startswith("find_contours"):
        fn = lambda: ds.find_contours(field, level, chunk=chunk or None)
    elif what == "skimage":
        fn = lambda: skimage.measure.find_contours(field, level)
    else:
        import jax, jax.numpy as jnp
        if what == "ms_unchunked":
            fj = jnp.asarray(field)
            fn = lambda: jax.block_until_ready(ds.marching_squares(fj, level, capacity="auto"))
        else:
            fn = lambda: jax.block_until_ready(
                ds.marching_squares(field, level, capacity="auto", chunk=chunk))
    t = time.perf_counter(); out = fn(); first = time.perf_counter() - t
    t = time.perf_counter(); out = fn(); second = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    h = hashlib.sha256()
    row = dict(what=what, chunk=chunk, mmap=mmap, first_s=first, seconds=second,
               peak_mib=peak / 1024, baseline_mib=base / 1024)
    if isinstance(out, list):
        for ln in out:
            h.update(np.ascontiguousarray(ln).tobytes())
        row.update(lines=len(out), vertices=int(sum(len(ln) for ln in out)))
    else:
        for name in ("start_row", "start_col", "end_row", "end_col", "cell_row", "cell_col"):
            h.update(np.asarray(getattr(out, name)).tobytes())
        row.update(segments=int(out.total), capacity=out.capacity,
                   total_length=float(out.total_length()))
        if what == "ms_chunked":  # gradient w.r.t. the level and the field via resegment
            fj = jnp.asarray(np.asarray(field))
            g = jax.jit(jax.value_and_grad(
                lambda f, lv: ds.resegment(f, lv, out).total_length(), argnums=(0, 1)))
            jax.block_until_ready(g(fj, jnp.float32(level)))
            t = time.perf_counter(); jax.block_until_ready(g(fj, jnp.float32(level)))
            row["resegment_value_and_grad_s"] = time.perf_counter() - t
            row["peak_with_grad_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    row["sha256"] = h.hexdigest()[:16]
    print("RESULT" + json.dumps(row))
''')


def bench_contours(size, chunk, ms_chunk, reps):
    """16384^2 (``size``) Cassini and smooth noise, float32 on disk: find_contours chunked and
    unchunked and skimage's, then the sparse marching_squares chunked and unchunked, one
    subprocess at a time, interleaved over ``reps`` rounds.  Peak RSS includes the field held
    in memory (1 GiB at 16384^2 float32, in ``baseline_mib``) except in the memory-map rows."""
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, level in (("cassini", 0.25), ("noise", 0.0)):
            path = os.path.join(tmp, f"{kind}.npy")
            _child(_FIELD_CHILD, (path, kind, size))
            runs = [("find_contours_chunked", chunk, 0), ("find_contours", 0, 0),
                    ("skimage", 0, 0), ("find_contours_chunked", chunk, 1),
                    ("ms_chunked", ms_chunk, 0), ("ms_unchunked", 0, 0)]
            for rep in range(reps):
                for what, ch, mm in runs:
                    r = _child(_CONTOUR_CHILD, (path, what, level, ch, mm), timeout=1800)
                    r.update(field=kind, size=size, level=level, rep=rep)
                    rows.append(r)
                    print(f"  {kind} {size}^2 {what} chunk={ch} mmap={mm}: "
                          f"{r['seconds']:.2f} s (first {r['first_s']:.2f} s), peak "
                          f"{r['peak_mib']:.0f} MiB (baseline {r['baseline_mib']:.0f}), "
                          f"{r.get('lines', r.get('segments'))} lines/segments, "
                          f"sha {r['sha256']}" + (f", resegment value_and_grad "
                          f"{r['resegment_value_and_grad_s']:.2f} s, peak "
                          f"{r['peak_with_grad_mib']:.0f} MiB"
                          if "resegment_value_and_grad_s" in r else ""), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="add the 8192^2 tiled render")
    ap.add_argument("--tile", type=int, default=512)
    ap.add_argument("--render-only", action="store_true",
                    help="only the render memory part (updates it in results/bench_scale.json)")
    ap.add_argument("--contours", action="store_true",
                    help="only the 16384^2 chunked-contour part (writes "
                         "results/bench_scale_contours.json)")
    ap.add_argument("--contour-size", type=int, default=16384)
    ap.add_argument("--contour-chunk", type=int, default=2048)
    ap.add_argument("--ms-chunk", type=int, default=1024)
    ap.add_argument("--contour-reps", type=int, default=1)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = {"machine": f"{os.cpu_count()} CPU cores, load {os.getloadavg()[0]:.1f} at start"}
    if args.contours:
        print(f"contours: {args.contour_size}^2 in chunks (subprocesses)", flush=True)
        rows = bench_contours(args.contour_size, args.contour_chunk, args.ms_chunk,
                              args.contour_reps)
        from diffshade.io import save_json
        save_json(os.path.join(ROOT, "results", "bench_scale_contours.json"),
                  dict(rows=rows, machine=res["machine"], size=args.contour_size,
                       chunk=args.contour_chunk, ms_chunk=args.ms_chunk))
        return
    res = {"tile": args.tile, "machine": f"{os.cpu_count()} CPU cores, load "
           f"{os.getloadavg()[0]:.1f} at start", "dtype": "float32"}
    print("render: time and peak memory against image size (subprocesses)", flush=True)
    tiled = [512, 1024, 2048, 4096] + ([8192] if args.full else [])
    res["render_memory"] = bench_render_memory([256, 512, 1024, 2048], tiled, args.tile, 3)
    path = os.path.join(ROOT, "results", "bench_scale.json")
    if args.render_only:
        with open(path) as fh:
            old = json.load(fh)
        old.update(render_memory=res["render_memory"], tile=args.tile)
        from diffshade.io import save_json
        save_json(path, old)
        figures(old)
        return
    print("render: triangles", flush=True)
    res["triangles"] = bench_triangles(256, [1, 2, 3, 4])
    print("shade: lights", flush=True)
    res["lights"] = bench_lights(256, [1, 2, 4, 8, 16])
    print("fit_batch: batch size", flush=True)
    res["batch"] = bench_batch([1, 4, 16])
    print("fit_texels: texel count", flush=True)
    res["texels"] = bench_texels([32, 64, 128], chunk=1024)
    print("fit_texels: solver", flush=True)
    res["texel_solvers"] = bench_texel_solvers(32)
    print("fit_batch: simulated devices (subprocess)", flush=True)
    res["devices"] = bench_devices()
    for r in res["devices"]:
        print(f"  {r['devices']} devices: {r['seconds']:.3f} s", flush=True)
    res["seconds_total"] = time.perf_counter() - t0
    from diffshade.io import save_json
    save_json(os.path.join(ROOT, "results", "bench_scale.json"), res)
    figures(res)
    print(f"done in {res['seconds_total']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
