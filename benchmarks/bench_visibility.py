"""Antialiased edges (`antialias=True`): what gradients across visibility cost, and how they
compare with Mitsuba 3's projective sampling, same run.

Scene of sections 1-3: a 4,096-triangle ellipsoid (`ds.tetra_sphere(5)` scaled by
(0.6, 0.35, 0.45): asymmetric, so that its rotation shows), turned (20, 30, 10) degrees, seen
from (0, 0, 3) with a 30 degree field of view at 512^2, one point light, per-fragment Phong
("phong" shading), float32. Every render is one `jax.jit` of `rasterize_scene(scene,
capacity=cap)` + `render(scene, fragments=...)` with the scene an argument (so that the pose is
traced, as inside a fit), `cap` = twice `count_chunks` of the start scene.

1. forward render with and without antialias -> ratio (the issue's target: <= 1.5x); also the
   eager `ds.render(scene)` entry point (rasterized with counted slots) both ways;
2. value_and_grad of the sum of squared differences to a target (the ellipsoid moved by 0.05
   in x) w.r.t. the pose (translation + rotation) with antialias -> ratio to the antialiased
   forward (target <= 3x);
3. a pose fit (`ds.fit`, free = translation + rotation, 6 parameters, from 5% of the object's
   size and 5 degrees off) against material fits of the same scene and image (free =
   material.diffuse, 3 parameters; and diffuse + specular, 6 parameters), each target rendered
   by diffshade at the true parameters with antialias: wall seconds of a repeat call (the first
   call, which compiles, separately), steps, ratio (target <= 3x);
   the pose fit's basin: experiments/fit_pose.py's 128^2 teapot (896 faces, emission-only and
   shaded), its target rendered by diffshade (antialiased) at the true pose, started with the
   translation off by f of the teapot's length (1.45) and the rotation off by f x 100 degrees
   along random directions (`--basin-degrees 0`: the translation only), f in 5/10/20/40%, several
   seeds each, at most 60 steps, plain and coarse to fine (`coarse_to_fine=(4, 2, 1)`, at
   most 15 steps per stage, 60 in all): success =
   translation error <= 5e-3 and rotation error <= 0.5 degrees;
4. the issue's measurement, beside Mitsuba 3 (its own interpreter, `llvm_ad_rgb`, a subprocess:
   a peer, never a dependency): a constant-colour (emission-only) sphere (`ds.icosphere(3,
   radius=0.5)`, written to an OBJ file for Mitsuba) on black at 128^2, camera look_at from
   (0, 0, 3), fov_y 30 (Mitsuba: perspective, fov_axis "y", box filter). Loss = sum of squared
   differences to the sphere shifted by 0.1 in x, the target supersampled 8 x 8 (diffshade:
   rendered at 1024^2 and box-filtered; Mitsuba: 64 stratified samples per pixel). d loss / dx
   at x = 0: diffshade's antialias gradient (float32 and float64), Mitsuba's projective
   gradients (`direct_projective`, `prb_projective`, 16 spp, several seeds: mean +- std); each
   system's own reference is the central finite difference (h = 0.005) of its 8x8-supersampled
   renders (diffshade float64; Mitsuba renders float32 with one seed on both sides, the loss
   summed in float64). Times: medians after a warm-up; relative errors against the reference.

Times are medians of wall-clock and of process CPU time (`diffshade.timing`); the machine is
shared, so read the ratios and the CPU times, and the load printed at the start.

    .venv/bin/python benchmarks/bench_visibility.py [--quick] [--repeats 5]
        [--only speed fit basin mitsuba] [--fit-size 512] [--seeds 3]
        [--json results/bench_visibility.json]

Mitsuba: `--mitsuba-python /work/mitsuba-venv/bin/python` (default) with
`DRJIT_LIBLLVM_PATH` pointing at libLLVM 19 (found under /usr/lib/llvm-19/lib or
/usr/lib/x86_64-linux-gnu when unset); the section is skipped, with the reason, without it.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

import diffshade as ds
from diffshade.io import save_json
from diffshade.raster.scene import rasterize_scene, scene_mesh
from diffshade.timing import interleaved_wall_cpu_ms

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

SIZE = 512
POSE = dict(translation=(0.0, 0.0, 0.0), rotation=(20.0, 30.0, 10.0), scale=1.0)
AXES = (0.6, 0.35, 0.45)         # the ellipsoid's semi-axes
POSE_FREE = lambda s: (s.objects[0].transform.translation,      # noqa: E731
                       s.objects[0].transform.rotation)
F32 = jnp.float32


def f32(x):
    return jnp.asarray(x, F32)


LIGHT = ds.PointLight(position=f32([2.0, 2.0, 3.0]), ambient=f32([0.1] * 3),
                      diffuse=f32([1.0] * 3), specular=f32([1.0] * 3))
SHINY = ds.Material(ambient=f32([0.1] * 3), diffuse=f32([0.7, 0.5, 0.3]),
                    specular=f32([0.4] * 3), emission=f32([0.0] * 3), shininess=f32(20.0))
EMISSIVE = ds.Material(ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(0, 0, 0),
                       emission=(1.0, 1.0, 1.0))


def ellipsoid():
    m = ds.tetra_sphere(5)
    return ds.Mesh(f32(np.asarray(m.vertices) * np.asarray(AXES)), m.faces)


def camera(n):
    return ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=30.0, width=n, height=n)


def ellipsoid_scene(antialias, n=SIZE, material=SHINY):
    pose = ds.Transform(translation=f32(POSE["translation"]), rotation=f32(POSE["rotation"]),
                        scale=f32(POSE["scale"]))
    return ds.Scene(ellipsoid(), [LIGHT], material, camera(n), shading="phong",
                    antialias=antialias, transform=pose)


def capacity_of(scene):
    cam = scene.camera
    counts = ds.count_chunks(scene_mesh(scene)[0], model_view=cam.view_matrix,
                             projection=cam.projection, width=cam.width, height=cam.height)
    return 2 * max(counts.values())


def traced_render(cap):
    @jax.jit
    def fwd(scene):
        return ds.render(scene, fragments=rasterize_scene(scene, capacity=cap))
    return fwd


def with_pose(scene, pose):
    return eqx.tree_at(POSE_FREE, scene, pose)


def pose_of(scene):
    return POSE_FREE(scene)


def load():
    return os.getloadavg()


def first_call_s(fn):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


# --- 1 and 2: forward with / without antialias, value_and_grad w.r.t. the pose -------------------

def speed(repeats):
    s_off, s_on = ellipsoid_scene(False), ellipsoid_scene(True)
    cap = capacity_of(s_off)
    fwd = traced_render(cap)
    moved = with_pose(s_on, (f32([0.05, 0.0, 0.0]), pose_of(s_on)[1]))
    target = jax.block_until_ready(fwd(moved))[..., :3]

    @jax.jit
    def value_and_grad(pose, scene):
        def loss(p):
            return jnp.sum((fwd(with_pose(scene, p))[..., :3] - target) ** 2)
        return jax.value_and_grad(loss)(pose)

    pose = pose_of(s_on)
    fns = {"forward": lambda: fwd(s_off), "forward_aa": lambda: fwd(s_on),
           "value_and_grad_aa": lambda: value_and_grad(pose, s_on),
           "eager_render": lambda: ds.render(s_off), "eager_render_aa": lambda: ds.render(s_on)}
    compile_s = {k: first_call_s(fn) for k, fn in fns.items()}
    t = interleaved_wall_cpu_ms(fns, reps=repeats, warmup=1)
    out = {"size": SIZE, "triangles": int(ellipsoid().n_faces), "capacity": int(cap),
           "edge_pixels": int(np.sum(np.any(np.asarray(fwd(s_on)) != np.asarray(fwd(s_off)),
                                            -1))),
           "first_call_s": compile_s}
    for k, (w, c) in t.items():
        out[f"{k}_ms"], out[f"{k}_cpu_ms"] = w, c
    for suffix in ("ms", "cpu_ms"):
        out[f"aa_over_plain_{suffix}"] = out[f"forward_aa_{suffix}"] / out[f"forward_{suffix}"]
        out[f"eager_aa_over_plain_{suffix}"] = (out[f"eager_render_aa_{suffix}"]
                                                / out[f"eager_render_{suffix}"])
        out[f"grad_over_forward_aa_{suffix}"] = (out[f"value_and_grad_aa_{suffix}"]
                                                 / out[f"forward_aa_{suffix}"])
    print(f"  forward {out['forward_ms']:.0f} ms (CPU {out['forward_cpu_ms']:.0f}), antialias "
          f"{out['forward_aa_ms']:.0f} ms (CPU {out['forward_aa_cpu_ms']:.0f}): "
          f"{out['aa_over_plain_ms']:.2f}x (CPU {out['aa_over_plain_cpu_ms']:.2f}x)")
    print(f"  eager ds.render {out['eager_render_ms']:.0f} / antialias "
          f"{out['eager_render_aa_ms']:.0f} ms: {out['eager_aa_over_plain_ms']:.2f}x "
          f"(CPU {out['eager_aa_over_plain_cpu_ms']:.2f}x)")
    print(f"  value_and_grad (pose, antialias) {out['value_and_grad_aa_ms']:.0f} ms (CPU "
          f"{out['value_and_grad_aa_cpu_ms']:.0f}): {out['grad_over_forward_aa_ms']:.2f}x the "
          f"antialiased forward (CPU {out['grad_over_forward_aa_cpu_ms']:.2f}x)", flush=True)
    return out


# --- 3: pose fit against material fits, and the pose fit's basin --------------------------------

def timed_fit(start, target, free, repeats, max_steps=60):
    def run():
        return ds.fit(start, target, free=free, max_steps=max_steps, progress=False,
                      uncertainty=False)
    t0 = time.perf_counter()
    res = run()
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        res = run()
        jax.block_until_ready(res.loss)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return res, {"first_call_s": first, "seconds": statistics.median(walls),
                 "cpu_seconds": statistics.median(cpus), "steps": int(res.steps),
                 "converged": bool(res.converged), "loss": float(res.loss)}


def fits(repeats, size):
    truth = ellipsoid_scene(True, n=size)
    fwd = traced_render(capacity_of(truth))
    target = jax.block_until_ready(fwd(truth))[..., :3]
    extent = 2.0 * max(AXES)
    d = np.asarray([0.6, -0.5, 0.3])
    axis = Rotation.from_rotvec(5.0 * np.asarray([0.2, 1.0, -0.4]) / np.linalg.norm(
        [0.2, 1.0, -0.4]), degrees=True)
    rot0 = (axis * Rotation.from_rotvec(POSE["rotation"], degrees=True)).as_rotvec(degrees=True)
    pose0 = (f32(0.05 * extent * d / np.linalg.norm(d)), f32(rot0))
    rows = {}
    res, rows["pose"] = timed_fit(with_pose(truth, pose0), target, POSE_FREE, repeats)
    dt, dr = pose_errors(res.params.objects[0].transform, POSE)
    rows["pose"].update(free=6, translation_error=dt, rotation_error_deg=dr)
    mat = lambda s: s.objects[0].material                                   # noqa: E731
    start = eqx.tree_at(lambda s: mat(s).diffuse, truth, f32([0.4, 0.4, 0.4]))
    res, rows["diffuse"] = timed_fit(start, target, lambda s: mat(s).diffuse, repeats)
    rows["diffuse"].update(free=3, max_error=float(jnp.max(jnp.abs(
        mat(res.params).diffuse - SHINY.diffuse))))
    start = eqx.tree_at(lambda s: (mat(s).diffuse, mat(s).specular), truth,
                        (f32([0.4, 0.4, 0.4]), f32([0.6, 0.6, 0.6])))
    res, rows["diffuse_specular"] = timed_fit(
        start, target, lambda s: (mat(s).diffuse, mat(s).specular), repeats)
    rows["diffuse_specular"].update(free=6, max_error=float(jnp.max(jnp.abs(jnp.concatenate(
        [mat(res.params).diffuse - SHINY.diffuse, mat(res.params).specular - SHINY.specular])))))
    out = {"size": size, "start_offset": "5% of the size (0.06) and 5 degrees", "fits": rows}
    for k in ("diffuse", "diffuse_specular"):
        out[f"pose_over_{k}"] = rows["pose"]["seconds"] / rows[k]["seconds"]
        out[f"pose_over_{k}_cpu"] = rows["pose"]["cpu_seconds"] / rows[k]["cpu_seconds"]
    for k, r in rows.items():
        print(f"  fit {k:17s} {r['seconds']:6.2f} s (CPU {r['cpu_seconds']:6.2f}; first call "
              f"{r['first_call_s']:.1f} s), {r['steps']} steps, loss {r['loss']:.2e}")
    print(f"  pose / diffuse {out['pose_over_diffuse']:.2f}x (CPU "
          f"{out['pose_over_diffuse_cpu']:.2f}x), pose / diffuse+specular "
          f"{out['pose_over_diffuse_specular']:.2f}x", flush=True)
    return out


def pose_errors(transform, truth):
    t = np.asarray(transform.translation) - np.asarray(truth["translation"])
    r_fit = Rotation.from_rotvec(np.asarray(transform.rotation, np.float64), degrees=True)
    r_true = Rotation.from_rotvec(truth["rotation"], degrees=True)
    return float(np.linalg.norm(t)), float(np.degrees((r_fit.inv() * r_true).magnitude()))


def basin(fractions, seeds, degrees_per_offset=100.0):
    import fit_pose as fp  # experiments/fit_pose.py: the teapot setting

    n, rows = 128, []
    for kind in ("silhouette", "shaded"):
        truth = fp.scene(fp.TRUE_POSE, n, fp.MATERIALS[kind], True)
        target = ds.render(truth)[..., :3]
        for frac in fractions:
            ok = {}
            for seed in seeds:
                rng = np.random.default_rng(seed)
                d, axis = rng.normal(size=3), rng.normal(size=3)
                rot = (Rotation.from_rotvec(degrees_per_offset * frac * axis
                                            / np.linalg.norm(axis),
                                            degrees=True)
                       * Rotation.from_rotvec(fp.TRUE_POSE["rotation"], degrees=True))
                start = dict(translation=tuple(np.asarray(fp.TRUE_POSE["translation"])
                                               + frac * fp.SIZE * d / np.linalg.norm(d)),
                             rotation=tuple(rot.as_rotvec(degrees=True)),
                             scale=fp.TRUE_POSE["scale"])
                for mode in ("plain", "coarse_to_fine"):
                    c2f = mode == "coarse_to_fine"
                    t0 = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)    # step limits: rows
                        res = ds.fit(fp.scene(start, n, fp.MATERIALS[kind], True), target,
                                     free=fp.FREE, max_steps=15 if c2f else 60, progress=False,
                                     uncertainty=False,
                                     coarse_to_fine=fp.COARSE_TO_FINE if c2f else None)
                    wall = time.perf_counter() - t0
                    dt, dr = pose_errors(res.params.objects[0].transform, fp.TRUE_POSE)
                    success = dt <= 5e-3 and dr <= 0.5
                    ok[mode] = ok.get(mode, 0) + success
                    rows.append(dict(kind=kind, mode=mode, offset=frac, seed=seed,
                                     steps=int(res.steps), translation_error=dt,
                                     rotation_error_deg=dr, success=bool(success),
                                     seconds=wall))
            print(f"  basin {kind:10s} offset {100 * frac:4.0f}% / "
                  f"{degrees_per_offset * frac:3.0f} deg: {ok.get('plain', 0)}/{len(seeds)} "
                  f"plain, {ok.get('coarse_to_fine', 0)}/{len(seeds)} coarse to fine",
                  flush=True)
    summary = {}
    for kind in ("silhouette", "shaded"):
        for mode in ("plain", "coarse_to_fine"):
            for frac in fractions:
                sel = [r for r in rows if r["kind"] == kind and r["offset"] == frac
                       and r["mode"] == mode]
                summary[f"{kind}_{mode}_{int(round(100 * frac))}"] = (
                    sum(r["success"] for r in sel) / len(sel))
    return {"size": n, "triangles": int(ds.teapot(4).n_faces), "fractions": list(fractions),
            "rotation_offset_deg_per_fraction": degrees_per_offset,
            "seeds": list(seeds), "success_rate": summary, "fits": rows}


# --- 4: the issue's measurement beside Mitsuba 3 -----------------------------------------------

SPHERE_N, SS, SHIFT, FD_H = 128, 8, 0.1, 0.005

_MITSUBA_CHILD = textwrap.dedent(r"""
    import json, statistics, sys, time
    import numpy as np
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    obj, n, spp, seeds, shift, h, integrators = (sys.argv[1], int(sys.argv[2]), int(sys.argv[3]),
        [int(s) for s in sys.argv[4].split(",")], float(sys.argv[5]), float(sys.argv[6]),
        sys.argv[7].split(","))

    def load(integrator, sampler, count):
        # no indirect discontinuities here (a black BSDF): sppi = 0, as Mitsuba advises
        integ = {"type": integrator}
        if integrator.endswith("_projective"):
            integ["sppi"] = 0
        return mi.load_dict({
            "type": "scene", "integrator": integ,
            "sensor": {"type": "perspective", "fov": 30.0, "fov_axis": "y",
                       "near_clip": 0.1, "far_clip": 100.0,
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3],
                                                                   target=[0, 0, 0], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": n, "height": n,
                                "rfilter": {"type": "box"}, "pixel_format": "rgb",
                                "sample_border": True},
                       "sampler": {"type": sampler, "sample_count": count}},
            "sphere": {"type": "obj", "filename": obj, "face_normals": True,
                       "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
                       "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}})

    KEY = "sphere.vertex_positions"
    def shifted(scene, params, v0, x):
        params[KEY] = dr.ravel(v0 + mi.Vector3f(x, 0.0, 0.0))
        params.update()

    # 8x8 stratified samples per pixel: the supersampled renders (target and references)
    ss = load("direct", "stratified", 64)
    ssp = mi.traverse(ss)
    v0_ss = dr.unravel(mi.Point3f, ssp[KEY])
    def supersampled(x, seed=0):
        shifted(ss, ssp, v0_ss, mi.Float(x))
        return np.asarray(mi.render(ss, ssp, seed=seed), np.float64)
    target = supersampled(shift)
    at0 = supersampled(0.0)
    loss_ss = lambda x: float(np.sum((supersampled(x) - target) ** 2))
    t0 = time.perf_counter()
    fd = (loss_ss(h) - loss_ss(-h)) / (2 * h)
    fd_s = time.perf_counter() - t0
    out = {"fd": fd, "fd_seconds": fd_s, "loss_ss_at_0": float(np.sum((at0 - target) ** 2)),
           "spp": spp, "seeds": seeds, "llvm": str(mi.variant())}
    np.save(sys.argv[8], at0)
    tgt = mi.TensorXf(target.astype(np.float32))
    for integrator in integrators:
        scene = load(integrator, "independent", spp)
        params = mi.traverse(scene)
        v0 = dr.unravel(mi.Point3f, params[KEY])
        grads, times, losses = [], [], []
        for i, seed in enumerate([seeds[0]] + seeds):   # the first call (JIT) is a warm-up
            t0 = time.perf_counter()
            x = mi.Float(0.0)
            dr.enable_grad(x)
            shifted(scene, params, v0, x)
            img = mi.render(scene, params, seed=seed, spp=spp)
            loss = dr.sum(dr.square(img - tgt), axis=None)
            dr.backward(loss)
            g = float(np.asarray(dr.grad(x)).ravel()[0])
            t = time.perf_counter() - t0
            if i:
                grads.append(g); times.append(t); losses.append(float(np.asarray(loss).ravel()[0]))
        out[integrator] = {"grads": grads, "mean": statistics.mean(grads),
                           "std": statistics.stdev(grads) if len(grads) > 1 else 0.0,
                           "seconds": statistics.median(times), "loss": statistics.mean(losses)}
        with dr.suspend_grad():
            scene_f = load(integrator, "independent", spp)
            t = []
            for seed in [0] + seeds:
                t0 = time.perf_counter()
                np.asarray(mi.render(scene_f, seed=seed, spp=spp))
                t.append(time.perf_counter() - t0)
            out[integrator]["forward_seconds"] = statistics.median(t[1:])
    print("RESULT " + json.dumps(out))
""")


def libllvm19():
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    for d in ("/usr/lib/llvm-19/lib", "/usr/lib/x86_64-linux-gnu"):
        for name in ("libLLVM.so.19.1", "libLLVM-19.so", "libLLVM.so.1"):
            p = pathlib.Path(d) / name
            if p.exists():
                return str(p)
    return None


def sphere_scene(n, x, antialias, dtype):
    s = ds.Scene(ds.icosphere(3, radius=0.5), [LIGHT], EMISSIVE, camera(n), shading="phong",
                 antialias=antialias, transform=ds.Transform(translation=(x, 0.0, 0.0)))
    return jax.tree.map(lambda a: a.astype(dtype) if eqx.is_array(a) and jnp.issubdtype(
        a.dtype, jnp.floating) else a, s)


def supersampled(x, dtype):
    img = np.asarray(ds.render(sphere_scene(SPHERE_N * SS, x, False, dtype)), np.float64)[..., :3]
    return img.reshape(SPHERE_N, SS, SPHERE_N, SS, 3).mean((1, 3))


def diffshade_gradient(dtype, target, repeats):
    base = sphere_scene(SPHERE_N, 0.0, True, dtype)
    cap = capacity_of(base)
    tgt = jnp.asarray(target, dtype)

    @jax.jit
    def grad(x):
        def loss(x):
            scene = eqx.tree_at(lambda s: s.objects[0].transform.translation, base,
                                jnp.stack([x, jnp.zeros_like(x), jnp.zeros_like(x)]))
            frags = rasterize_scene(scene, capacity=cap)
            return jnp.sum((ds.render(scene, fragments=frags)[..., :3] - tgt) ** 2)
        return jax.value_and_grad(loss)(x)

    x0 = jnp.asarray(0.0, dtype)
    first = first_call_s(lambda: grad(x0))
    (w, c), = interleaved_wall_cpu_ms({"g": lambda: grad(x0)}, reps=repeats, warmup=1).values()
    loss, g = grad(x0)
    return {"grad": float(g), "loss": float(loss), "ms": w, "cpu_ms": c, "first_call_s": first}


def mitsuba_run(python, seeds, spp, tmp, integrators):
    mesh = ds.icosphere(3, radius=0.5)
    obj = pathlib.Path(tmp) / "sphere.obj"
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    obj.write_text("".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
                   + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    env = dict(os.environ)
    lib = libllvm19()
    if lib is not None:
        env["DRJIT_LIBLLVM_PATH"] = lib
    img = pathlib.Path(tmp) / "mitsuba_ss.npy"
    proc = subprocess.run([python, "-c", _MITSUBA_CHILD, str(obj), str(SPHERE_N), str(spp),
                           ",".join(map(str, seeds)), str(SHIFT), str(FD_H), ",".join(integrators),
                           str(img)], env=env, capture_output=True, text=True, timeout=1800)
    for line in proc.stdout.splitlines():
        if "RESULT " in line:        # after the colour codes of Mitsuba's log
            out = json.loads(line.split("RESULT ", 1)[1])
            out["DRJIT_LIBLLVM_PATH"] = lib
            return out, np.load(img)
    raise RuntimeError(f"Mitsuba subprocess failed:\n{proc.stderr[-3000:]}")


def mitsuba_section(args, repeats):
    """Needs float64 (`jax_enable_x64`), switched on by the caller after the float32 sections."""
    target = supersampled(SHIFT, jnp.float64)
    out = {"size": SPHERE_N, "shift": SHIFT, "supersampling": SS, "fd_h": FD_H,
           "triangles": int(ds.icosphere(3).n_faces)}
    t0 = time.perf_counter()
    loss_ss = lambda x: float(np.sum((supersampled(x, jnp.float64) - target) ** 2))  # noqa: E731
    fd = (loss_ss(FD_H) - loss_ss(-FD_H)) / (2 * FD_H)
    out["diffshade_fd"] = fd
    out["diffshade_fd_seconds"] = time.perf_counter() - t0
    out["diffshade_loss_ss_at_0"] = loss_ss(0.0)
    for name, dtype in (("float32", jnp.float32), ("float64", jnp.float64)):
        r = diffshade_gradient(dtype, target, repeats)
        r["relative_error"] = (r["grad"] - fd) / abs(fd)
        out[f"diffshade_{name}"] = r
        print(f"  diffshade antialias ({name}) d loss/dx {r['grad']:.1f} ({r['ms']:.1f} ms, CPU "
              f"{r['cpu_ms']:.1f}); FD of 8x8-supersampled renders {fd:.1f}: relative error "
              f"{100 * r['relative_error']:+.2f}%", flush=True)
    python = pathlib.Path(args.mitsuba_python)
    if not python.exists():
        out["mitsuba"] = f"skipped: no interpreter at {python}"
        print("  Mitsuba", out["mitsuba"])
        return out
    seeds = list(range(2 if args.quick else 5))
    with tempfile.TemporaryDirectory() as tmp:
        try:
            mi, mi_img = mitsuba_run(str(python), seeds, args.spp, tmp, args.integrators)
        except (RuntimeError, subprocess.TimeoutExpired) as err:   # report, do not hide
            out["mitsuba"] = f"failed: {err}"
            print("  Mitsuba", out["mitsuba"])
            return out
    ds_img = supersampled(0.0, jnp.float64)
    mi["supersampled_image_mean_abs_difference_to_diffshade"] = float(np.mean(np.abs(
        mi_img[..., :3] - ds_img)))
    mi["supersampled_image_sum"] = float(np.sum(mi_img[..., :3]))
    out["diffshade_supersampled_image_sum"] = float(np.sum(ds_img))
    print(f"  Mitsuba FD of 8x8-stratified renders {mi['fd']:.1f}; its 8x8 image of the sphere "
          f"differs from diffshade's by {mi['supersampled_image_mean_abs_difference_to_diffshade']:.2e}"
          f" per sample on average (sums {mi['supersampled_image_sum']:.1f} / "
          f"{out['diffshade_supersampled_image_sum']:.1f})")
    for integ in args.integrators:
        r = mi[integ]
        r["relative_error"] = (r["mean"] - mi["fd"]) / abs(mi["fd"])
        r["relative_std"] = r["std"] / abs(mi["fd"])
        print(f"  Mitsuba {integ} ({args.spp} spp, {len(seeds)} seeds) d loss/dx "
              f"{r['mean']:.1f} +- {r['std']:.1f} ({1e3 * r['seconds']:.1f} ms, forward "
              f"{1e3 * r['forward_seconds']:.1f} ms): relative error "
              f"{100 * r['relative_error']:+.2f}% +- {100 * r['relative_std']:.2f}%", flush=True)
    out["mitsuba"] = mi
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, seeds and offsets")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--only", nargs="*", choices=("speed", "fit", "basin", "mitsuba"),
                    default=None, help="run these sections (default: all); the JSON file, if "
                    "it exists, keeps the other sections' figures")
    ap.add_argument("--fit-size", type=int, default=SIZE)
    ap.add_argument("--seeds", type=int, default=None, help="seeds per offset of the basin "
                    "(default 3, --quick 1)")
    ap.add_argument("--basin-degrees", type=float, default=100.0,
                    help="the basin's rotation offset in degrees per unit of translation offset "
                    "(100: 10%% and 10 degrees; 0: translation only, stored as basin_translation)")
    ap.add_argument("--mitsuba-python", default="/work/mitsuba-venv/bin/python")
    ap.add_argument("--integrators", nargs="*", default=["direct_projective", "prb_projective"])
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 7)
    sections = args.only or ["speed", "fit", "basin", "mitsuba"]
    results = {}
    if args.json and pathlib.Path(args.json).exists():
        results = json.loads(pathlib.Path(args.json).read_text())
    results["load_before"] = load()
    print(f"bench_visibility: {jax.devices()[0].platform}, {os.cpu_count()} CPUs, load average "
          f"{load()[0]:.1f}", flush=True)
    if "speed" in sections:
        print(f"1-2. forward and pose gradient at {SIZE}^2", flush=True)
        results["speed"] = speed(repeats)
    if "fit" in sections:
        print(f"3. pose fit against material fits at {args.fit_size}^2", flush=True)
        results["fit"] = fits(max(1, repeats // 3), args.fit_size)
    if "basin" in sections:
        print("3b. the pose fit's basin (the 128^2 teapot)", flush=True)
        fractions = (0.1, 0.4) if args.quick else (0.05, 0.1, 0.2, 0.4)
        key = "basin" if args.basin_degrees else "basin_translation"
        results[key] = basin(fractions, range(args.seeds or (1 if args.quick else 3)),
                             args.basin_degrees)
    if "mitsuba" in sections:
        print("4. the silhouette derivative beside Mitsuba 3 (128^2 sphere)", flush=True)
        jax.config.update("jax_enable_x64", True)
        results["mitsuba"] = mitsuba_section(args, repeats)
    results["load_after"] = load()
    for name in sections:          # each section keeps the load of the run that measured it
        if isinstance(results.get(name), dict):
            results[name]["load_average"] = {"before": results["load_before"],
                                            "after": results["load_after"]}
    print(f"load average after: {load()[0]:.1f}")
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_json(path, results, indent=1)       # atomic, through a hidden temporary file
    return results


if __name__ == "__main__":
    main()
