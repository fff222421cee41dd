"""Datasets: targets per second of `diffshade fit-batch` against a shell loop of `diffshade fit`
and a Python loop of `ds.fit` on the same targets, in one run; ratios.

Targets: N 8-bit PNGs (default 64) of the analytic sphere (`sphere_gbuffer` scene, 32x32, one
point light), each rendered from its own diffuse colour and light position; free: the diffuse
colour and the light position (6 numbers). All three fit the same targets from the same start
to the same numbers (`fit-batch` is tested to equal separate fits):

* `diffshade fit-batch DIR start.toml --free ... -o OUT --batch-size B` in one process (a cold
  process: imports, loading the compiled programs from the persistent cache, then the batches);
* a shell loop of `diffshade fit TARGET start.toml --free ...`, one process per target (each
  pays the imports and the cache loads; only the first `--shell` targets, default 16, and the
  time per target extrapolated);
* a Python loop of `ds.fit(scene, load_target(path), free=...)` in one warm process (compiled
  once, before the timing).

Both command-line forms run once untimed first, so that the persistent compilation cache holds
their programs. Wall time per target and the throughput ratios are printed (and with `--json`
written). With `--processes 2`, `fit-batch` also runs as two processes on this machine
(`--coordinator 127.0.0.1:PORT`, each with half the CPU devices simulated by XLA_FLAGS),
against one process with the same device count: the overhead of the distributed runtime here.

    .venv/bin/python benchmarks/bench_dataset.py [--targets 64] [--batch-size 16] [--shell 16]
                                                 [--processes 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SCENE = """
[geometry]
type = "sphere_gbuffer"
width = 32
height = 32

[[lights]]
position = [{x}, {y}, 1.0]
ambient = 0.1

[material]
diffuse = {diffuse}
specular = 0.2
shininess = 20.0

[options]
local_viewer = true
"""
FREE = ["--free", "material.diffuse", "--free", "lights[0].position"]


def make_targets(folder: Path, n: int) -> None:
    import diffshade as ds
    from diffshade.io import save_png

    rng = np.random.default_rng(0)
    (folder / "targets").mkdir(parents=True)
    (folder / "start.toml").write_text(SCENE.format(x=1.0, y=2.0, diffuse="0.5"))
    for i in range(n):
        kd = [round(float(v), 4) for v in rng.uniform(0.2, 0.7, 3)]
        x, y = (round(float(v), 3) for v in rng.uniform(0.5, 2.5, 2))
        (folder / "t.toml").write_text(SCENE.format(x=x, y=y, diffuse=kd))
        save_png(folder / "targets" / f"t{i:03d}.png",
                 np.asarray(ds.render(ds.load_scene(folder / "t.toml")))[..., :3])


def _cli(*args, env=None):
    exe = Path(sys.executable).with_name("diffshade")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "diffshade.cli"]
    t = time.perf_counter()
    p = subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, env=env)
    if p.returncode not in (0, 3):
        raise RuntimeError(f"{' '.join(map(str, args))} failed:\n{p.stderr[-2000:]}")
    return time.perf_counter() - t


def fit_batch_cli(folder, out, batch_size, env=None):
    if out.exists():
        shutil.rmtree(out)
    return _cli("fit-batch", folder / "targets", folder / "start.toml", *FREE, "-o", out,
                "--batch-size", batch_size, "--no-progress", env=env)


def shell_loop(folder, files, out):
    t = time.perf_counter()
    for f in files:
        _cli("fit", f, folder / "start.toml", *FREE, "-o", out / f"{f.stem}.toml")
    return time.perf_counter() - t


def python_loop(folder, files):
    import warnings

    import jax

    import diffshade as ds

    jax.config.update("jax_enable_x64", True)
    scene = ds.load_scene(folder / "start.toml")
    free = lambda s: (s.material.diffuse, s.lights[0].position)  # noqa: E731

    def one(f):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t = ds.load_target(f)
            t = ds.Target(t.image[..., :3], t.mask, t.noise,
                          None if t.censored is None else t.censored[..., :3])
            return ds.fit(scene, t, free=free, progress=False)

    one(files[0])                                     # compiles
    t = time.perf_counter()
    for f in files:
        one(f)
    return time.perf_counter() - t


def two_processes(folder, out, batch_size, devices):
    """(seconds with 2 processes, seconds with 1 process), each with `devices` CPU devices."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    half = dict(os.environ, JAX_PLATFORMS="cpu",
                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices // 2}")
    exe = Path(sys.executable).with_name("diffshade")
    if out.exists():
        shutil.rmtree(out)
    args = [str(exe), "fit-batch", str(folder / "targets"), str(folder / "start.toml"), *FREE,
            "-o", str(out), "--batch-size", str(batch_size), "--no-progress",
            "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    t = time.perf_counter()
    procs = [subprocess.Popen(args + ["--process-id", str(i)], env=half,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    errs = [p.communicate(timeout=1800)[1] for p in procs]
    two = time.perf_counter() - t
    if any(p.returncode not in (0, 3) for p in procs):
        raise RuntimeError("two-process fit-batch failed:\n" + "\n".join(e[-1500:] for e in errs))
    whole = dict(os.environ, JAX_PLATFORMS="cpu",
                 XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    one = fit_batch_cli(folder, out.with_name(out.name + "_one"), batch_size, env=whole)
    return two, one


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--shell", type=int, default=16, help="targets in the shell loop")
    ap.add_argument("--processes", type=int, default=0, choices=(0, 2),
                    help="also time fit-batch over 2 processes against 1")
    ap.add_argument("--devices", type=int, default=4, help="CPU devices in all (--processes)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_targets(folder, args.targets)
        files = sorted((folder / "targets").glob("*.png"))
        n, k = len(files), min(args.shell, len(files))
        fit_batch_cli(folder, folder / "warm", args.batch_size)           # fills the cache
        _cli("fit", files[0], folder / "start.toml", *FREE, "-o", folder / "warm.toml")
        batch_s = fit_batch_cli(folder, folder / "out", args.batch_size)
        shell_s = shell_loop(folder, files[:k], folder / "shell") * n / k
        py_s = python_loop(folder, files)
        rows = {"fit-batch (one process)": batch_s, "shell loop of diffshade fit": shell_s,
                "Python loop of ds.fit (warm)": py_s}
        out = {"targets": n, "batch_size": args.batch_size, "shell_targets_timed": k,
               "load_average": os.getloadavg(), "seconds": rows,
               "targets_per_second": {r: n / s for r, s in rows.items()},
               "speedup_of_fit_batch": {r: s / batch_s for r, s in rows.items()}}
        print(f"{n} targets, 32x32, 6 free parameters, batch size {args.batch_size} "
              f"(load average {os.getloadavg()[0]:.1f}):")
        for r, s in rows.items():
            print(f"  {r:32s} {s:8.2f} s  {n / s:7.2f} targets/s  fit-batch is "
                  f"{s / batch_s:5.2f}x faster")
        if args.processes:
            two, one = two_processes(folder, folder / "dist", args.batch_size, args.devices)
            out["two_processes"] = {"seconds_2_processes": two, "seconds_1_process": one,
                                    "devices": args.devices, "overhead": two / one}
            print(f"  fit-batch over 2 processes x {args.devices // 2} devices: {two:.2f} s, "
                  f"1 process x {args.devices} devices: {one:.2f} s ({two / one:.2f}x)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
