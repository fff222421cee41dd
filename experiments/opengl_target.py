"""Target images rendered by real OpenGL (Mesa llvmpipe, fixed function) from known parameters.

A fitting experiment needs a target that diffshade did not render itself: `make_target` lights a
UV sphere standing on a ground grid with a spotlight and a point light through OpenGL 2.1's
fixed-function pipeline (`glLight`/`glMaterial`, GL_SMOOTH, vertex colours clamped as GL does) and
returns the float RGBA image together with every parameter that produced it, ready to be passed
to `diffshade.render` (`params["render_kwargs"]`). The material is drawn from `seed`; the
lights and the camera are fixed. Vertices are snapped to llvmpipe's 1/256-pixel grid so that an
exact renderer can reproduce the target to float32 rounding.

Run as a script it writes `target.npy` (float32 (H, W, 4), row 0 at the top), `target.png` and
`params.json` under `--out` (default out/opengl_target), and `results/opengl_target.json`
(parameters, GL renderer, timings and how closely `diffshade.render` reproduces the target from
the true parameters), all atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import diffshade as ds
from diffshade import transforms
from diffshade.geometry import Mesh
from diffshade.geometry.primitives import plane, uv_sphere
from diffshade.io import save_png
from diffshade.reference import opengl as gl

NAME = "opengl_target"


def _scene_geometry(width, height, snap):
    sphere = uv_sphere(16, 32)
    ground = plane(5.0, 5.0, 10, 10)  # z = 0 facing +z: turn it to y = -1.1 facing +y
    turn = np.asarray(transforms.translate((0.0, -1.1, 0.0)) @ transforms.rotate(-90.0, (1, 0, 0)))
    gv = np.c_[np.asarray(ground.vertices), np.ones(len(ground.vertices))] @ turn.T
    gn = np.asarray(ground.normals if ground.normals is not None
                    else np.tile([0.0, 0.0, 1.0], (len(gv), 1))) @ turn[:3, :3].T
    v = np.concatenate([np.asarray(sphere.vertices), gv[:, :3]])
    n = np.concatenate([np.asarray(sphere.normals), gn])
    f = np.concatenate([np.asarray(sphere.faces), np.asarray(ground.faces) + len(sphere.vertices)])
    mv = np.asarray(transforms.look_at((0.8, 1.4, 3.7), (0.05, -0.3, 0.0), (0.0, 1.0, 0.0)))
    proj = np.asarray(transforms.perspective(42.0, width / height, 0.5, 20.0))
    if snap:
        v = gl.snap_to_subpixel_grid(v, mv, proj, width, height)
    return v, n, f.astype(np.int64), mv, proj


def make_target(width: int = 128, height: int = 128, *, seed: int = 0, shading: str = "gouraud",
                snap: bool = True):
    """Render a target with OpenGL's fixed-function pipeline from known parameters.

    Args:
        width, height: image size in pixels.
        seed: draws the material (ambient, diffuse, specular RGB, shininess in [8, 96]).
        shading: "gouraud" (GL_SMOOTH) or "flat" (GL_FLAT = diffshade's flat_rule="last_vertex").
        snap: move vertices onto llvmpipe's 1/256-pixel grid (see `snap_to_subpixel_grid`).

    Returns:
        (image, params): float32 (H, W, 4) RGBA, row 0 at the top, background (0, 0, 0, 0); and a
        dict with "mesh" (diffshade Mesh), "lights" (eye space), "material", "model_view",
        "projection" ((4, 4) NumPy), "render_kwargs" (the keywords that make `diffshade.render`
        reproduce the image), "coverage" ((H, W) bool) and "seed".
    """
    if shading not in ("gouraud", "flat"):
        raise ValueError(f"`shading` must be 'gouraud' or 'flat', got {shading!r}")
    ok, reason = gl.gl_available()
    if not ok:
        raise RuntimeError(reason)
    rng = np.random.default_rng(seed)
    material = ds.Material(
        ambient=np.round(rng.uniform(0.1, 0.4, 3), 3),
        diffuse=np.round(rng.uniform(0.2, 0.9, 3), 3),
        specular=np.round(rng.uniform(0.2, 0.8, 3), 3), emission=0.0,
        shininess=float(np.round(rng.uniform(8.0, 96.0), 2)))
    v, n, f, mv, proj = _scene_geometry(width, height, snap)
    world_lights = [
        ds.SpotLight(position=(0.8, 3.0, 1.5), direction=(-0.8, -3.6, -1.2), cutoff=30.0,
                     exponent=10.0, ambient=(0.06, 0.05, 0.04), diffuse=(1.2, 1.05, 0.9),
                     specular=1.0, attenuation=(0.9, 0.05, 0.02)),
        ds.PointLight(position=(-2.5, 2.0, 2.5), ambient=0.03, diffuse=(0.35, 0.4, 0.5),
                      specular=0.4, attenuation=(1.0, 0.03, 0.0)),
    ]
    lights = _lights_to_eye(world_lights, mv)
    render_kwargs = dict(shading=shading, clamp_vertex_colors=True, global_ambient=(0.1, 0.1, 0.12),
                         local_viewer=True, two_sided=False, background=(0.0, 0.0, 0.0, 0.0))
    if shading == "flat":
        render_kwargs["flat_rule"] = "last_vertex"
    gl_kw = {k: val for k, val in render_kwargs.items() if k != "flat_rule"}
    image, coverage = gl.render_fixed_function(v, n, f, lights, material, mv, proj, width, height,
                                               return_coverage=True, **gl_kw)
    params = dict(mesh=Mesh(vertices=v, faces=f, normals=n), lights=lights, material=material,
                  model_view=mv, projection=proj, width=width, height=height,
                  render_kwargs=render_kwargs, coverage=coverage, seed=seed)
    return image, params


def _lights_to_eye(lights, mv):
    """World-space lights in eye space, transformed as glLight does (NumPy, float64)."""
    out = []
    for light in lights:
        common = dict(ambient=light.ambient, diffuse=light.diffuse, specular=light.specular)
        if isinstance(light, ds.DirectionalLight):
            out.append(ds.DirectionalLight(direction=mv[:3, :3] @ np.asarray(light.direction),
                                           **common))
            continue
        p = mv @ np.append(np.asarray(light.position), 1.0)
        common.update(position=p[:3] / p[3], attenuation=light.attenuation)
        if isinstance(light, ds.SpotLight):
            out.append(ds.SpotLight(direction=mv[:3, :3] @ np.asarray(light.direction),
                                    cutoff=light.cutoff, exponent=light.exponent, **common))
        else:
            out.append(ds.PointLight(**common))
    return out


def params_to_json(params) -> dict:
    """The parameters of `make_target` as plain JSON values (the mesh as its sizes only)."""
    def fields(obj):
        return {name: np.round(np.asarray(value, dtype=np.float64), 6).tolist()
                for name, value in vars(obj).items() if not name.startswith("_")}

    return {
        "seed": params["seed"], "width": params["width"], "height": params["height"],
        "material": fields(params["material"]),
        "lights": [{"type": type(x).__name__, **fields(x)} for x in params["lights"]],
        "lights_space": "eye",
        "model_view": np.round(params["model_view"], 9).tolist(),
        "projection": np.round(params["projection"], 9).tolist(),
        "render_kwargs": {k: (list(v) if isinstance(v, tuple) else v)
                          for k, v in params["render_kwargs"].items()},
        "mesh": {"vertices": int(params["mesh"].vertices.shape[0]),
                 "faces": int(params["mesh"].faces.shape[0])},
    }


def _atomic_write(path: Path, write):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=f"out/{NAME}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--shading", default="gouraud", choices=("gouraud", "flat"))
    args = parser.parse_args(argv)
    out = Path(args.out)

    t0 = time.perf_counter()
    image, params = make_target(args.width, args.height, seed=args.seed, shading=args.shading)
    gl_ms = (time.perf_counter() - t0) * 1e3

    # How closely diffshade reproduces the target from the true parameters (where both cover).
    from diffshade.raster import render

    t0 = time.perf_counter()
    ours = np.asarray(render(params["mesh"], params["lights"], params["material"],
                             model_view=params["model_view"], projection=params["projection"],
                             width=args.width, height=args.height, **params["render_kwargs"]))
    ds_ms = (time.perf_counter() - t0) * 1e3
    covered = ours[..., 3] > 0.5
    both = covered & params["coverage"]
    max_err = float(np.abs(ours[both] - image[both]).max())

    _atomic_write(out / "target.npy", lambda p: np.save(p, image))
    save_png(out / "target.png", image)
    summary = {
        "renderer": gl.renderer_string("compatibility"),
        "params": params_to_json(params),
        "image": {"shape": list(image.shape), "covered_fraction": float(params["coverage"].mean()),
                  "rgb_max": float(image[..., :3].max()),
                  "clamped_fraction": float(np.mean(image[params["coverage"]][:, :3] >= 1.0))},
        "diffshade_reproduction": {
            "max_abs_error_where_both_cover": max_err,
            "coverage_mismatch_fraction": float(np.mean(covered != params["coverage"])),
        },
        "timings_ms": {"gl_target_first_call": gl_ms, "diffshade_render_first_call": ds_ms},
        "command": "python experiments/opengl_target.py " + " ".join(argv or sys.argv[1:]),
    }
    text = json.dumps(summary, indent=1)
    _atomic_write(out / "params.json", lambda p: Path(p).write_text(json.dumps(
        summary["params"], indent=1)))
    _atomic_write(Path("results") / f"{NAME}.json", lambda p: Path(p).write_text(text))
    mismatch = summary["diffshade_reproduction"]["coverage_mismatch_fraction"]
    print(f"target {image.shape} -> {out}/target.npy, .png; diffshade.render reproduces it to "
          f"{max_err:.2e} (coverage mismatch {mismatch:.2%})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
