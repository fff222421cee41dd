"""Real OpenGL as a reference renderer: Mesa's llvmpipe, headless (EGL), no GPU, no X server.

Two independent pipelines render diffshade's scenes (plain NumPy arrays plus diffshade `Light` and
`Material` objects) into an RGBA32F framebuffer, i.e. float colours that are never clamped on
output:

* `render_glsl`: the OpenGL 3.3 core profile (moderngl's standalone EGL context) with Blinn-Phong
  (or Phong) shaders written here: per-vertex lighting with the colour interpolated ("gouraud",
  or the provoking = last vertex's colour for "flat") and per-fragment lighting ("phong": eye-space
  position and normal interpolated, N, L, V renormalized per fragment).
* `render_fixed_function`: the compatibility profile's fixed-function pipeline through PyOpenGL
  (`glLight`, `glMaterial`, `glLightModel`, `GL_SMOOTH`/`GL_FLAT`, two-sided lighting). As GL does
  by default, each vertex colour is clamped to [0, 1] before interpolation
  (`clamp_vertex_colors=False` switches that off through `glClampColor`).

`shade_fixed_function` and `shade_glsl` evaluate the per-vertex lighting equation of each pipeline
at arbitrary eye-space points: each point is drawn as a `GL_POINTS` primitive of size 1 onto its
own pixel and read back, which makes them drop-in references for `diffshade.shade`.

Conventions are diffshade's (= OpenGL's): matrices are (4, 4) NumPy arrays acting on column vectors
(`clip = projection @ model_view @ [x, y, z, 1]`), eye space is right-handed with the camera at
the origin looking down -z, lights are given in eye space (`lights_in="world"` transforms them by
`model_view` as `glLight` does), counter-clockwise triangles in window space are front faces, no
face culling, depth test `GL_LESS`, pixel centres at half-integers. Returned images are float32
(H, W, 4) RGBA with row 0 at the TOP (GL's bottom-up rows are flipped); uncovered pixels hold
`background`; alpha is `material.alpha` where covered.

Contexts are created lazily, once per process, and made current only for the duration of each call
(the previous EGL context is restored), so the two profiles and any other moderngl context coexist
in one process. `EGL_PLATFORM=surfaceless` and `PYOPENGL_PLATFORM=egl` are set (if unset) when
this module is imported (with `LIBGL_ALWAYS_SOFTWARE=1` and glvnd restricted to Mesa, so that a GPU
is never picked); if PyOpenGL was already imported for another platform, the fixed-function
calls run in a subprocess instead (arrays passed through a temporary .npz file).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence

import numpy as np

# Must happen before PyOpenGL and libEGL are loaded. setdefault: never override a user's choice.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
# The reference is llvmpipe even on a machine with a GPU: only Mesa's EGL vendor, software only.
os.environ.setdefault("LIBGL_ALWAYS_SOFTWARE", "1")
_MESA_EGL_VENDOR = "/usr/share/glvnd/egl_vendor.d/50_mesa.json"
if os.path.exists(_MESA_EGL_VENDOR):
    os.environ.setdefault("__EGL_VENDOR_LIBRARY_FILENAMES", _MESA_EGL_VENDOR)

__all__ = [
    "MAX_LIGHTS",
    "gl_available",
    "renderer_string",
    "render_glsl",
    "render_fixed_function",
    "shade_glsl",
    "shade_fixed_function",
    "snap_to_subpixel_grid",
    "time_glsl_render",
    "LLVMPIPE_SUBPIXEL_BITS",
]

MAX_LIGHTS = 8  # GL_MAX_LIGHTS of the fixed-function pipeline; the shaders use the same bound.
_GL_SPECULAR_MAX = 128.0  # glMaterial(GL_SHININESS) and glLight(GL_SPOT_EXPONENT) range [0, 128]

# ----------------------------------------------------------------------------------------------
# Plain-data view of diffshade lights and materials (float64 NumPy, no JAX needed downstream).


def _light_records(lights, model_view=None) -> list[dict]:
    """Flatten diffshade lights (batched or not) into eye-space records, one per GL light.

    Each record: kind ("point" | "directional" | "spot"), position (4,) homogeneous (w = 0 for a
    directional light, its xyz normalized), ambient/diffuse/specular (3,), attenuation (3,),
    spot_direction (3,) unit, cutoff and exponent (degrees / exponent; 180 and 0 when no cone).
    With `model_view`, positions and spot directions are world space and transformed as glLight
    does (position by the full matrix, direction by its upper-left 3x3).
    """
    from ..shading.lights import DirectionalLight, Light, PointLight, SpotLight

    if isinstance(lights, Light):
        lights = [lights]
    if not isinstance(lights, Sequence) or isinstance(lights, str):
        raise TypeError(
            f"`lights` must be a light or a list of lights, got {type(lights).__name__}")
    records = []
    for i, light in enumerate(lights):
        if not isinstance(light, (PointLight, DirectionalLight, SpotLight)):
            raise TypeError(
                f"`lights[{i}]` must be a PointLight, DirectionalLight or SpotLight, got "
                f"{type(light).__name__}"
            )
        batch = light.batch_shape
        count = math.prod(batch)

        def field(name, light=light, batch=batch, count=count):
            v = np.asarray(getattr(light, name), dtype=np.float64)
            core = v.shape[v.ndim - light._core_ndim(name):]
            return np.broadcast_to(v, batch + core).reshape((count,) + core)

        f = {name: field(name) for name in vars(light) if not name.startswith("_")}
        for j in range(count):
            rec = {
                "ambient": f["ambient"][j], "diffuse": f["diffuse"][j],
                "specular": f["specular"][j], "attenuation": np.array([1.0, 0.0, 0.0]),
                "spot_direction": np.array([0.0, 0.0, -1.0]), "cutoff": 180.0, "exponent": 0.0,
            }
            if isinstance(light, DirectionalLight):
                d = f["direction"][j]
                if model_view is not None:
                    d = model_view[:3, :3] @ d
                rec["kind"] = "directional"
                rec["position"] = np.append(d / np.linalg.norm(d), 0.0)
            else:
                p = np.append(f["position"][j], 1.0)
                if model_view is not None:
                    p = model_view @ p
                    p = p / p[3]
                rec["kind"] = "point"
                rec["position"] = p
                rec["attenuation"] = f["attenuation"][j]
            if isinstance(light, SpotLight):
                if float(f["softness"][j]) != 0.0:
                    raise ValueError(
                        f"`lights[{i}].softness` must be 0 for OpenGL (its spot edge is hard), "
                        f"got {float(f['softness'][j])}"
                    )
                s = f["direction"][j]
                if model_view is not None:
                    s = model_view[:3, :3] @ s
                rec["kind"] = "spot"
                rec["spot_direction"] = s / np.linalg.norm(s)
                rec["cutoff"] = float(f["cutoff"][j])
                rec["exponent"] = float(f["exponent"][j])
            records.append(rec)
    if not records:
        raise ValueError("`lights` must contain at least one light, got none")
    if len(records) > MAX_LIGHTS:
        raise ValueError(
            f"`lights` may hold at most {MAX_LIGHTS} lights (GL_MAX_LIGHTS), got {len(records)}"
        )
    return records


def _material_record(material) -> dict:
    from ..shading.materials import Material

    if not isinstance(material, Material):
        raise TypeError(f"`material` must be a diffshade.Material, got {type(material).__name__}")
    rec = {}
    for name in ("ambient", "diffuse", "specular", "emission"):
        v = np.asarray(getattr(material, name), dtype=np.float64)
        if v.shape != (3,):
            raise ValueError(
                f"`material.{name}` must have shape (3,) here (no batch), got {v.shape}")
        rec[name] = v
    for name in ("shininess", "alpha"):
        v = np.asarray(getattr(material, name), dtype=np.float64)
        if v.shape != ():
            raise ValueError(f"`material.{name}` must be a scalar here (no batch), got {v.shape}")
        rec[name] = float(v)
    return rec


def _rgb3(x, name) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.ndim == 0:
        v = np.full(3, float(v))
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"`{name}` must be a finite scalar or RGB triple, got {x!r}")
    return v


def _rgba(x, name) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (4,) or not np.all(np.isfinite(v)):
        raise ValueError(f"`{name}` must be a finite RGBA 4-tuple, got {x!r}")
    return v


def _matrix(x, name) -> np.ndarray:
    m = np.asarray(x, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"`{name}` must be a finite (4, 4) matrix, got shape {m.shape}")
    return m


def _size(x, name) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or not 1 <= x <= 4096:
        raise ValueError(f"`{name}` must be an int in [1, 4096], got {x!r}")
    return int(x)


def _mesh_arrays(vertices, normals, faces):
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"`vertices` must be a finite (n, 3) array, got shape {v.shape}")
    if normals is None:
        raise ValueError("`normals` must be an (n, 3) array (OpenGL needs per-vertex normals)")
    n = np.asarray(normals, dtype=np.float64)
    if n.shape != v.shape or not np.all(np.isfinite(n)):
        raise ValueError(f"`normals` must be a finite array of shape {v.shape}, got {n.shape}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"`faces` must be an (m, 3) integer array, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"`faces` indices must be in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    return v, n, f


def _points_arrays(points, normals):
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"`points` must be a finite (n, 3) array, got shape {p.shape}")
    if n.shape != p.shape or not np.all(np.isfinite(n)):
        raise ValueError(f"`normals` must be a finite array of shape {p.shape}, got {n.shape}")
    if len(p) == 0 or len(p) > 2**20:
        raise ValueError(f"`points` must hold between 1 and 2**20 points, got {len(p)}")
    return p, n


def _check_choice(value, name, choices):
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {list(choices)!r}, got {value!r}")


def _check_fixed_function_ranges(lights, mat):
    # Outside [0, 128] glMaterial/glLight raise GL_INVALID_VALUE and keep the old value.
    if not 0.0 <= mat["shininess"] <= _GL_SPECULAR_MAX:
        raise ValueError(
            "`material.shininess` must be in [0, 128] for fixed-function GL, got "
            f"{mat['shininess']}"
        )
    for i, rec in enumerate(lights):
        if not 0.0 <= rec["exponent"] <= _GL_SPECULAR_MAX:
            raise ValueError(
                f"spot `exponent` of light {i} must be in [0, 128] for fixed-function GL, got "
                f"{rec['exponent']}"
            )


def _points_layout(count: int) -> tuple[int, int]:
    width = min(count, 256)
    return width, -(-count // width)


def _pixel_ndc(count: int, width: int, height: int) -> np.ndarray:
    """NDC (x, y) of the centres of pixels 0..count-1, filled row by row from GL's bottom row."""
    i = np.arange(count)
    x = (2.0 * (i % width) + 1.0) / width - 1.0
    y = (2.0 * (i // width) + 1.0) / height - 1.0
    return np.stack([x, y], axis=1)


# ----------------------------------------------------------------------------------------------
# Availability


_STATE: dict = {}


def gl_available() -> tuple[bool, str]:
    """Whether both GL profiles can be created here and run on llvmpipe.

    Returns:
        (ok, reason): reason is the renderer strings when ok, else what failed and how to fix it.
    """
    if "available" not in _STATE:
        try:
            core = renderer_string("core")
            compat = renderer_string("compatibility")
        except Exception as err:  # noqa: BLE001 - any failure means "not available", with why
            _STATE["available"] = (
                False,
                f"OpenGL (Mesa llvmpipe over EGL) unavailable: {type(err).__name__}: {err}. "
                "Install the system libraries with scripts/install-gl.sh (as root) and the Python "
                "side with the `gl` extra (moderngl, glcontext, PyOpenGL).",
            )
        else:
            bad = [s for s in (core, compat) if "llvmpipe" not in s]
            if bad:
                _STATE["available"] = (False, f"renderer is not Mesa llvmpipe: {bad[0]!r}")
            else:
                _STATE["available"] = (True, f"core: {core}; compatibility: {compat}")
    return _STATE["available"]


def renderer_string(profile: str = "core") -> str:
    """`GL_RENDERER` and `GL_VERSION` of the "core" (GLSL) or "compatibility" context.

    Creates the context on first use; raises if it cannot be created.
    """
    _check_choice(profile, "profile", ("core", "compatibility"))
    if profile == "core":
        ctx = _core()
        return f"{ctx.info['GL_RENDERER']} | {ctx.info['GL_VERSION']}"
    if _fixed_function_in_subprocess():
        return _subprocess_call("renderer_string", {}, {})["renderer"].item()
    return _compat().renderer


# ----------------------------------------------------------------------------------------------
# Core profile: moderngl standalone EGL context and our shaders.

_GLSL_LIGHTING = """
#define MAX_LIGHTS 8
uniform int n_lights;
uniform vec4 l_position[MAX_LIGHTS];        // eye space; w = 0: directional (xyz unit)
uniform vec3 l_ambient[MAX_LIGHTS];
uniform vec3 l_diffuse[MAX_LIGHTS];
uniform vec3 l_specular[MAX_LIGHTS];
uniform vec3 l_attenuation[MAX_LIGHTS];     // kc, kl, kq
uniform vec3 l_spot_direction[MAX_LIGHTS];  // unit
uniform float l_spot_cos_cutoff[MAX_LIGHTS];
uniform float l_spot_exponent[MAX_LIGHTS];
uniform int l_is_spot[MAX_LIGHTS];
uniform vec3 m_ambient;
uniform vec3 m_diffuse;
uniform vec3 m_specular;
uniform vec3 m_emission;
uniform float m_shininess;
uniform float m_alpha;
uniform vec3 global_ambient;
uniform int local_viewer;
uniform int phong_model;   // 0: Blinn (n.h)^s, 1: Phong (v.r)^s

// x^s with 0^0 = 1 and 0^s = 0 (GLSL's pow is undefined at x = 0).
float spow(float x, float s) {
    if (s == 0.0) return 1.0;
    if (x <= 0.0) return 0.0;
    return pow(x, s);
}

vec3 safe_normalize(vec3 v) {
    float q = dot(v, v);
    return q > 0.0 ? v * inversesqrt(q) : vec3(0.0);
}

// OpenGL 2.1's lighting equation at eye-space point P with normal N (normalized here).
vec3 lighting(vec3 P, vec3 N) {
    N = safe_normalize(N);
    vec3 V = local_viewer != 0 ? safe_normalize(-P) : vec3(0.0, 0.0, 1.0);
    vec3 c = m_emission + m_ambient * global_ambient;
    for (int i = 0; i < n_lights; ++i) {
        vec3 L;
        float scale = 1.0;
        if (l_position[i].w == 0.0) {
            L = l_position[i].xyz;
        } else {
            vec3 d = l_position[i].xyz - P;
            float dist = length(d);
            L = dist > 0.0 ? d / dist : vec3(0.0);
            vec3 k = l_attenuation[i];
            scale = 1.0 / (k.x + k.y * dist + k.z * dist * dist);
            if (l_is_spot[i] != 0) {
                float ca = dot(-L, l_spot_direction[i]);
                scale *= ca >= l_spot_cos_cutoff[i] ? spow(max(ca, 0.0), l_spot_exponent[i]) : 0.0;
            }
        }
        float ndl = dot(N, L);
        float base;
        if (phong_model != 0) {
            base = max(dot(V, 2.0 * ndl * N - L), 0.0);
        } else {
            base = max(dot(N, safe_normalize(L + V)), 0.0);
        }
        float spec = ndl > 0.0 ? spow(base, m_shininess) : 0.0;
        c += scale * (m_ambient * l_ambient[i] + max(ndl, 0.0) * m_diffuse * l_diffuse[i]
                      + spec * m_specular * l_specular[i]);
    }
    return c;
}
"""

_GLSL_VERTEX = """
in vec3 in_position;
in vec3 in_normal;
uniform mat4 model_view;
uniform mat4 projection;
uniform mat3 normal_matrix;
uniform int two_sided;
uniform int clamp_colors;
#if defined(PER_FRAGMENT)
out vec3 v_position;
out vec3 v_normal;
#else
INTERP out vec4 v_front;
INTERP out vec4 v_back;
#endif
#if defined(POINTS)
in vec2 in_pixel;   // NDC of the pixel this point is drawn on; in_position is eye space
#endif

vec4 vertex_colour(vec3 P, vec3 N) {
    vec3 c = lighting(P, N);
    if (clamp_colors != 0) c = clamp(c, 0.0, 1.0);
    return vec4(c, m_alpha);
}

void main() {
#if defined(POINTS)
    vec3 P = in_position;
    vec3 N = in_normal;
    gl_Position = vec4(in_pixel, 0.0, 1.0);
#else
    vec4 eye = model_view * vec4(in_position, 1.0);
    vec3 P = eye.xyz / eye.w;
    vec3 N = normal_matrix * in_normal;
    gl_Position = projection * eye;
#endif
#if defined(PER_FRAGMENT)
    v_position = P;
    v_normal = N;
#else
    v_front = vertex_colour(P, N);
    v_back = two_sided != 0 ? vertex_colour(P, -N) : v_front;
#endif
}
"""

_GLSL_FRAGMENT = """
uniform int two_sided;
#if defined(PER_FRAGMENT)
in vec3 v_position;
in vec3 v_normal;
#else
INTERP in vec4 v_front;
INTERP in vec4 v_back;
#endif
layout(location = 0) out vec4 frag_colour;

void main() {
#if defined(PER_FRAGMENT)
    vec3 N = (two_sided != 0 && !gl_FrontFacing) ? -v_normal : v_normal;
    frag_colour = vec4(lighting(v_position, N), m_alpha);
#else
    frag_colour = (two_sided != 0 && !gl_FrontFacing) ? v_back : v_front;
#endif
}
"""


def _core():
    """The process's moderngl core-profile context (created on first use)."""
    if "core" not in _STATE:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl", require=330)
        _STATE["core"] = ctx
        _STATE["programs"] = {}
    return _STATE["core"]


def _program(variant: str):
    """Compiled program for "gouraud", "flat", "phong" or "points" (cached)."""
    ctx = _core()
    programs = _STATE["programs"]
    if variant not in programs:
        defines = {
            "gouraud": "#define INTERP smooth\n",
            "flat": "#define INTERP flat\n",
            "phong": "#define PER_FRAGMENT 1\n#define INTERP smooth\n",
            "points": "#define POINTS 1\n#define INTERP smooth\n",
        }[variant]
        head = "#version 330 core\n" + defines + _GLSL_LIGHTING
        programs[variant] = ctx.program(
            vertex_shader=head + _GLSL_VERTEX, fragment_shader=head + _GLSL_FRAGMENT
        )
    return programs[variant]


def _set_uniform(prog, name, value, dtype=np.float32):
    if name in prog:  # the GLSL compiler drops unused uniforms
        prog[name].write(np.ascontiguousarray(value, dtype=dtype).tobytes())


def _set_lighting_uniforms(prog, lights, mat, *, global_ambient, local_viewer, model):
    count = len(lights)
    pad = MAX_LIGHTS - count

    def arr(key, n):
        vals = [tuple(float(x) for x in np.atleast_1d(r[key])) for r in lights]
        vals += [tuple([0.0] * n)] * pad
        return vals if n > 1 else [v[0] for v in vals]

    _set_uniform(prog, "n_lights", count, np.int32)
    _set_uniform(prog, "l_position", arr("position", 4))
    for key in ("ambient", "diffuse", "specular", "attenuation", "spot_direction"):
        _set_uniform(prog, f"l_{key}", arr(key, 3))
    cos_cut = [math.cos(math.radians(r["cutoff"])) for r in lights] + [0.0] * pad
    _set_uniform(prog, "l_spot_cos_cutoff", cos_cut)
    _set_uniform(prog, "l_spot_exponent", arr("exponent", 1))
    _set_uniform(prog, "l_is_spot", [int(r["kind"] == "spot" and r["cutoff"] != 180.0)
                                     for r in lights] + [0] * pad, np.int32)
    for key in ("ambient", "diffuse", "specular", "emission"):
        _set_uniform(prog, f"m_{key}", tuple(float(x) for x in mat[key]))
    _set_uniform(prog, "m_shininess", mat["shininess"])
    _set_uniform(prog, "m_alpha", mat["alpha"])
    _set_uniform(prog, "global_ambient", tuple(float(x) for x in global_ambient))
    _set_uniform(prog, "local_viewer", int(bool(local_viewer)), np.int32)
    _set_uniform(prog, "phong_model", int(model == "phong"), np.int32)


def _core_framebuffer(width, height):
    ctx = _core()
    cache = _STATE.setdefault("fbos", {})
    if (width, height) not in cache:
        colour = ctx.renderbuffer((width, height), components=4, dtype="f4")
        depth = ctx.depth_renderbuffer((width, height))
        cache[(width, height)] = ctx.framebuffer(color_attachments=[colour],
                                                 depth_attachment=depth)
    return cache[(width, height)]


def _read_core(fbo, width, height, with_depth):
    rgba = np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32)
    rgba = rgba.reshape(height, width, 4)
    depth = None
    if with_depth:
        depth = np.frombuffer(fbo.read(components=1, attachment=-1, dtype="f4"), dtype=np.float32)
        depth = depth.reshape(height, width)
    return rgba, depth


class _GLSLScene:
    """A mesh scene uploaded to the core context, ready to draw repeatedly."""

    def __init__(self, vertices, normals, faces, lights, material, model_view, projection,
                 width, height, *, shading, model, background, global_ambient, local_viewer,
                 two_sided, clamp_vertex_colors, lights_in):
        _check_choice(shading, "shading", ("flat", "gouraud", "phong"))
        _check_choice(model, "model", ("blinn", "phong"))
        _check_choice(lights_in, "lights_in", ("eye", "world"))
        v, n, f = _mesh_arrays(vertices, normals, faces)
        mv = _matrix(model_view, "model_view")
        proj = _matrix(projection, "projection")
        self.width, self.height = _size(width, "width"), _size(height, "height")
        self.background = _rgba(background, "background")
        recs = _light_records(lights, mv if lights_in == "world" else None)
        mat = _material_record(material)
        ga = _rgb3(global_ambient, "global_ambient")
        ctx = _core()
        self.ctx = ctx
        with ctx:
            prog = _program(shading)
            _set_lighting_uniforms(prog, recs, mat, global_ambient=ga, local_viewer=local_viewer,
                                   model=model)
            _set_uniform(prog, "model_view", tuple(mv.T.ravel()))
            _set_uniform(prog, "projection", tuple(proj.T.ravel()))
            normal_matrix = np.linalg.inv(mv[:3, :3]).T
            _set_uniform(prog, "normal_matrix", tuple(normal_matrix.T.ravel()))
            _set_uniform(prog, "two_sided", int(bool(two_sided)), np.int32)
            _set_uniform(prog, "clamp_colors", int(bool(clamp_vertex_colors)), np.int32)
            data = np.concatenate([v, n], axis=1).astype(np.float32)
            self._vbo = ctx.buffer(data.tobytes())
            self._ibo = ctx.buffer(f.astype(np.uint32).tobytes())
            self.vao = ctx.vertex_array(prog, [(self._vbo, "3f 3f", "in_position", "in_normal")],
                                        index_buffer=self._ibo, index_element_size=4)
            self.fbo = _core_framebuffer(self.width, self.height)

    def draw(self, with_depth=False):
        import moderngl

        ctx = self.ctx
        with ctx:
            self.fbo.use()
            ctx.viewport = (0, 0, self.width, self.height)
            ctx.enable_only(moderngl.DEPTH_TEST)
            ctx.depth_func = "<"
            self.fbo.clear(*(float(x) for x in self.background), depth=1.0)
            self.vao.render(moderngl.TRIANGLES)
            return _read_core(self.fbo, self.width, self.height, with_depth)

    def release(self):
        with self.ctx:
            self.vao.release()
            self._vbo.release()
            self._ibo.release()


def _finish_image(rgba, depth, return_coverage):
    img = np.ascontiguousarray(rgba[::-1], dtype=np.float32)
    if not return_coverage:
        return img
    return img, np.ascontiguousarray(depth[::-1] < 1.0)


def render_glsl(vertices, normals, faces, lights, material, model_view, projection, width, height,
                *, shading="gouraud", model="blinn", background=(0.0, 0.0, 0.0, 0.0),
                global_ambient=0.2, local_viewer=False, two_sided=False,
                clamp_vertex_colors=False, lights_in="eye", return_coverage=False):
    """Render a triangle mesh with this module's GLSL 3.3 Blinn-Phong shaders on llvmpipe.

    Args:
        vertices: (n, 3) model-space positions. normals: (n, 3) model-space normals (transformed
            by the inverse transpose of `model_view`'s 3x3, normalized in the shader).
        faces: (m, 3) integer vertex indices; counter-clockwise in window space = front.
        lights: diffshade lights (at most 8 after flattening batches; spot `softness` must be 0).
        material: an unbatched diffshade `Material`.
        model_view, projection: (4, 4) OpenGL matrices (column-vector convention).
        width, height: image size in pixels.
        shading: "gouraud" (per-vertex lighting, colour interpolated perspective-correctly),
            "flat" (per-vertex lighting, colour of each triangle's last vertex, as GL_FLAT) or
            "phong" (per-fragment lighting from the interpolated eye-space position and normal).
        model: "blinn" ((n.h)^s) or "phong" ((v.r)^s).
        background: RGBA of uncovered pixels. global_ambient: scalar or RGB.
        local_viewer: v = normalize(-p) instead of (0, 0, 1). two_sided: back faces (by window
            winding) are lit with the flipped normal.
        clamp_vertex_colors: clamp per-vertex colours to [0, 1] before interpolation (no effect
            with "phong"). lights_in: "eye", or "world" (transformed by `model_view`).
        return_coverage: also return the (H, W) bool mask of covered pixels (depth < 1).

    Returns:
        float32 (H, W, 4) RGBA, row 0 at the top, unclamped; with `return_coverage`,
        `(image, coverage)`.
    """
    scene = _GLSLScene(vertices, normals, faces, lights, material, model_view, projection,
                       width, height, shading=shading, model=model, background=background,
                       global_ambient=global_ambient, local_viewer=local_viewer,
                       two_sided=two_sided, clamp_vertex_colors=clamp_vertex_colors,
                       lights_in=lights_in)
    try:
        rgba, depth = scene.draw(with_depth=return_coverage)
    finally:
        scene.release()
    return _finish_image(rgba, depth, return_coverage)


def time_glsl_render(vertices, normals, faces, lights, material, model_view, projection, width,
                     height, *, repeats=20, warmup=3, **options) -> float:
    """Median wall time in ms of one llvmpipe GLSL frame of a mesh scene, read-back included.

    The scene (buffers, program, uniforms) is uploaded once; each timed frame clears, draws and
    reads the RGBA32F image back into NumPy (which waits for the rasterizer to finish).
    `options` are `render_glsl`'s keywords (shading, model, ...). `repeats` timed frames follow
    `warmup` untimed ones.
    """
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"`repeats` must be an int >= 1, got {repeats!r}")
    if not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"`warmup` must be an int >= 0, got {warmup!r}")
    options.setdefault("shading", "phong")
    kwargs = {k: options.pop(k) for k in list(options)
              if k in ("shading", "model", "background", "global_ambient", "local_viewer",
                       "two_sided", "clamp_vertex_colors", "lights_in")}
    if options:
        raise TypeError(f"unexpected keyword arguments {sorted(options)!r}")
    kwargs = {"model": "blinn", "background": (0.0, 0.0, 0.0, 0.0), "global_ambient": 0.2,
              "local_viewer": False, "two_sided": False, "clamp_vertex_colors": False,
              "lights_in": "eye", **kwargs}
    scene = _GLSLScene(vertices, normals, faces, lights, material, model_view, projection,
                       width, height, **kwargs)
    try:
        for _ in range(warmup):
            scene.draw()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            scene.draw()
            times.append(time.perf_counter() - t0)
    finally:
        scene.release()
    return float(np.median(times) * 1e3)


def shade_glsl(points, normals, lights, material, *, model="blinn", global_ambient=0.2,
               local_viewer=False, clamp=False) -> np.ndarray:
    """Evaluate the GLSL vertex shader's lighting at eye-space points (a reference for `shade`).

    Each point is a GL_POINTS primitive of size 1 drawn on its own pixel of an RGBA32F buffer.

    Args:
        points, normals: (n, 3) eye-space positions and normals (normalized in the shader).
        lights, material, model, global_ambient, local_viewer: as `render_glsl`.
        clamp: clamp to [0, 1] in the shader.

    Returns:
        float32 (n, 3) RGB.
    """
    _check_choice(model, "model", ("blinn", "phong"))
    p, n = _points_arrays(points, normals)
    recs = _light_records(lights)
    mat = _material_record(material)
    ga = _rgb3(global_ambient, "global_ambient")
    count = len(p)
    width, height = _points_layout(count)
    ndc = _pixel_ndc(count, width, height)
    import moderngl

    ctx = _core()
    with ctx:
        prog = _program("points")
        _set_lighting_uniforms(prog, recs, mat, global_ambient=ga, local_viewer=local_viewer,
                               model=model)
        _set_uniform(prog, "two_sided", 0, np.int32)
        _set_uniform(prog, "clamp_colors", int(bool(clamp)), np.int32)
        data = np.concatenate([p, n, ndc], axis=1).astype(np.float32)
        vbo = ctx.buffer(data.tobytes())
        vao = ctx.vertex_array(prog, [(vbo, "3f 3f 2f", "in_position", "in_normal", "in_pixel")])
        try:
            fbo = _core_framebuffer(width, height)
            fbo.use()
            ctx.viewport = (0, 0, width, height)
            ctx.enable_only(moderngl.NOTHING)
            ctx.point_size = 1.0
            fbo.clear(np.nan, np.nan, np.nan, np.nan)
            vao.render(moderngl.POINTS)
            rgba, _ = _read_core(fbo, width, height, False)
        finally:
            vao.release()
            vbo.release()
    return np.array(rgba.reshape(-1, 4)[:count, :3])


# ----------------------------------------------------------------------------------------------
# Compatibility profile: PyOpenGL over EGL (surfaceless), fixed-function pipeline.


def _fixed_function_in_subprocess() -> bool:
    """True when PyOpenGL in this process is bound to a platform other than EGL."""
    if os.environ.get("DIFFSHADE_GL_SUBPROCESS") == "1":
        return True
    if os.environ.get("PYOPENGL_PLATFORM") != "egl":
        return True
    platform = getattr(sys.modules.get("OpenGL.platform"), "PLATFORM", None)
    return platform is not None and type(platform).__name__ != "EGLPlatform"


class _Compat:
    """A compatibility-profile EGL context without surfaces (rendering goes to FBOs)."""

    def __init__(self):
        import ctypes

        from OpenGL import EGL, GL

        self.EGL, self.GL = EGL, GL
        dpy = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        if not dpy or not EGL.eglInitialize(dpy, None, None):
            raise RuntimeError("eglInitialize failed on the default (surfaceless) display")
        if not EGL.eglBindAPI(EGL.EGL_OPENGL_API):
            raise RuntimeError("eglBindAPI(EGL_OPENGL_API) failed")
        cfg, n = EGL.EGLConfig(), EGL.EGLint()
        attrs = (EGL.EGLint * 3)(EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_BIT, EGL.EGL_NONE)
        ok = EGL.eglChooseConfig(dpy, attrs, ctypes.pointer(cfg), 1, ctypes.pointer(n))
        if not ok or n.value < 1:
            cfg = EGL.EGL_NO_CONFIG_KHR if hasattr(EGL, "EGL_NO_CONFIG_KHR") else None
        # No version attributes: the highest compatibility-profile version (fixed function).
        ctx = EGL.eglCreateContext(dpy, cfg, EGL.EGL_NO_CONTEXT, None)
        if not ctx:
            raise RuntimeError(f"eglCreateContext failed (EGL error {EGL.eglGetError():#x})")
        self.display, self.context = dpy, ctx
        with self:
            self.renderer = (f"{GL.glGetString(GL.GL_RENDERER).decode()} | "
                             f"{GL.glGetString(GL.GL_VERSION).decode()}")
            if "Compatibility" not in self.renderer:
                raise RuntimeError(f"no compatibility profile: {self.renderer}")
        self._fbos = {}

    def __enter__(self):
        EGL = self.EGL
        self._previous = (EGL.eglGetCurrentDisplay(), EGL.eglGetCurrentSurface(EGL.EGL_DRAW),
                          EGL.eglGetCurrentSurface(EGL.EGL_READ), EGL.eglGetCurrentContext())
        if not EGL.eglMakeCurrent(self.display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                                  self.context):
            raise RuntimeError(f"eglMakeCurrent failed (EGL error {EGL.eglGetError():#x})")
        return self

    def __exit__(self, *exc):
        EGL = self.EGL
        dpy, draw, read, ctx = self._previous
        if ctx and dpy:
            EGL.eglMakeCurrent(dpy, draw, read, ctx)
        else:
            EGL.eglMakeCurrent(self.display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                               EGL.EGL_NO_CONTEXT)
        return False

    def framebuffer(self, width, height):
        """Bind (creating once per size) an FBO with RGBA32F colour and 32-bit float depth."""
        GL = self.GL
        if (width, height) not in self._fbos:
            fbo = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
            colour, depth = GL.glGenRenderbuffers(2)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, colour)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA32F, width, height)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0,
                                         GL.GL_RENDERBUFFER, colour)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT32F, width, height)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT,
                                         GL.GL_RENDERBUFFER, depth)
            status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
            if status != GL.GL_FRAMEBUFFER_COMPLETE:
                raise RuntimeError(f"framebuffer incomplete ({status:#x})")
            self._fbos[(width, height)] = fbo
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._fbos[(width, height)])
        GL.glViewport(0, 0, width, height)

    def read(self, width, height, with_depth):
        GL = self.GL
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        rgba = np.empty((height, width, 4), np.float32)
        GL.glReadPixels(0, 0, width, height, GL.GL_RGBA, GL.GL_FLOAT, rgba)
        depth = None
        if with_depth:
            depth = np.empty((height, width), np.float32)
            GL.glReadPixels(0, 0, width, height, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, depth)
        return rgba, depth


def _compat() -> _Compat:
    if "compat" not in _STATE:
        _STATE["compat"] = _Compat()
    return _STATE["compat"]


def _f4(x):
    return np.ascontiguousarray(x, dtype=np.float32)


def _ff_state(gl, lights, mat, ga, local_viewer, two_sided, clamp_vertex_colors, shading):
    """Set the fixed-function lighting state (lights in eye space: modelview = identity)."""
    GL = gl
    GL.glMatrixMode(GL.GL_MODELVIEW)
    GL.glLoadIdentity()
    GL.glEnable(GL.GL_LIGHTING)
    GL.glEnable(GL.GL_NORMALIZE)
    GL.glDisable(GL.GL_COLOR_MATERIAL)
    GL.glDisable(GL.GL_CULL_FACE)
    GL.glDisable(GL.GL_BLEND)
    GL.glDisable(GL.GL_DITHER)
    GL.glClampColor(GL.GL_CLAMP_VERTEX_COLOR, GL.GL_TRUE if clamp_vertex_colors else GL.GL_FALSE)
    GL.glClampColor(GL.GL_CLAMP_FRAGMENT_COLOR, GL.GL_FALSE)
    GL.glShadeModel(GL.GL_FLAT if shading == "flat" else GL.GL_SMOOTH)
    GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, _f4(np.append(ga, 1.0)))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, int(bool(local_viewer)))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, int(bool(two_sided)))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL, GL.GL_SINGLE_COLOR)
    face = GL.GL_FRONT_AND_BACK
    # GL's alpha of a lit vertex is the material's diffuse alpha.
    GL.glMaterialfv(face, GL.GL_AMBIENT, _f4(np.append(mat["ambient"], mat["alpha"])))
    GL.glMaterialfv(face, GL.GL_DIFFUSE, _f4(np.append(mat["diffuse"], mat["alpha"])))
    GL.glMaterialfv(face, GL.GL_SPECULAR, _f4(np.append(mat["specular"], mat["alpha"])))
    GL.glMaterialfv(face, GL.GL_EMISSION, _f4(np.append(mat["emission"], mat["alpha"])))
    GL.glMaterialf(face, GL.GL_SHININESS, mat["shininess"])
    for i in range(MAX_LIGHTS):
        GL.glDisable(GL.GL_LIGHT0 + i)
    for i, rec in enumerate(lights):
        li = GL.GL_LIGHT0 + i
        GL.glEnable(li)
        GL.glLightfv(li, GL.GL_AMBIENT, _f4(np.append(rec["ambient"], 1.0)))
        GL.glLightfv(li, GL.GL_DIFFUSE, _f4(np.append(rec["diffuse"], 1.0)))
        GL.glLightfv(li, GL.GL_SPECULAR, _f4(np.append(rec["specular"], 1.0)))
        GL.glLightfv(li, GL.GL_POSITION, _f4(rec["position"]))
        GL.glLightfv(li, GL.GL_SPOT_DIRECTION, _f4(rec["spot_direction"]))
        GL.glLightf(li, GL.GL_SPOT_CUTOFF, float(rec["cutoff"]))
        GL.glLightf(li, GL.GL_SPOT_EXPONENT, float(rec["exponent"]))
        GL.glLightf(li, GL.GL_CONSTANT_ATTENUATION, float(rec["attenuation"][0]))
        GL.glLightf(li, GL.GL_LINEAR_ATTENUATION, float(rec["attenuation"][1]))
        GL.glLightf(li, GL.GL_QUADRATIC_ATTENUATION, float(rec["attenuation"][2]))


def _check_gl_error(GL, what):
    err = GL.glGetError()
    if err != GL.GL_NO_ERROR:
        raise RuntimeError(f"OpenGL error {err:#x} during {what}")


def _ff_render_records(v, n, f, lights, mat, mv, proj, width, height, *, shading, background,
                       ga, local_viewer, two_sided, clamp_vertex_colors, return_coverage):
    compat = _compat()
    GL = compat.GL
    with compat:
        compat.framebuffer(width, height)
        _ff_state(GL, lights, mat, ga, local_viewer, two_sided, clamp_vertex_colors, shading)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glFrontFace(GL.GL_CCW)
        GL.glClearColor(*(float(x) for x in background))
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glMatrixMode(GL.GL_PROJECTION)
        GL.glLoadMatrixf(_f4(proj.T))
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadMatrixf(_f4(mv.T))
        vf, nf = _f4(v), _f4(n)
        idx = np.ascontiguousarray(f, dtype=np.uint32)
        GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
        GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
        GL.glVertexPointer(3, GL.GL_FLOAT, 0, vf)
        GL.glNormalPointer(GL.GL_FLOAT, 0, nf)
        GL.glDrawElements(GL.GL_TRIANGLES, idx.size, GL.GL_UNSIGNED_INT, idx)
        GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
        GL.glDisableClientState(GL.GL_NORMAL_ARRAY)
        rgba, depth = compat.read(width, height, return_coverage)
        _check_gl_error(GL, "render_fixed_function")
    return rgba, depth


def _ff_shade_records(p, n, lights, mat, ga, local_viewer, clamp):
    import ctypes

    from OpenGL.raw.GL.VERSION import GL_1_0, GL_1_1

    compat = _compat()
    GL = compat.GL
    count = len(p)
    width, height = _points_layout(count)
    ndc = _pixel_ndc(count, width, height)
    with compat:
        compat.framebuffer(width, height)
        _ff_state(GL, lights, mat, ga, local_viewer, False, clamp, "smooth")
        GL.glDisable(GL.GL_DEPTH_TEST)
        GL.glDisable(GL.GL_POINT_SMOOTH)
        GL.glPointSize(1.0)
        GL.glClearColor(np.nan, np.nan, np.nan, np.nan)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT)
        pf, nf = _f4(p), _f4(n)
        GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
        GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
        GL.glVertexPointer(3, GL.GL_FLOAT, 0, pf)
        GL.glNormalPointer(GL.GL_FLOAT, 0, nf)
        GL.glMatrixMode(GL.GL_PROJECTION)
        # Per point, a projection that sends every eye-space point to that point's pixel centre;
        # lighting only sees the modelview (identity), so positions stay arbitrary.
        mats = np.zeros((count, 4, 4), np.float32)
        mats[:, 3, 0], mats[:, 3, 1], mats[:, 3, 3] = ndc[:, 0], ndc[:, 1], 1.0  # column-major
        mats[:, 3, 2] = 0.0
        base = mats.ctypes.data
        fptr = ctypes.POINTER(ctypes.c_float)
        for i in range(count):  # raw entry points: the wrapped ones cost ~100 us per call
            GL_1_0.glLoadMatrixf(ctypes.cast(base + 64 * i, fptr))
            GL_1_1.glDrawArrays(GL.GL_POINTS, i, 1)
        GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
        GL.glDisableClientState(GL.GL_NORMAL_ARRAY)
        rgba, _ = compat.read(width, height, False)
        _check_gl_error(GL, "shade_fixed_function")
    return np.array(rgba.reshape(-1, 4)[:count, :3])


def render_fixed_function(vertices, normals, faces, lights, material, model_view, projection,
                          width, height, *, shading="gouraud", background=(0.0, 0.0, 0.0, 0.0),
                          global_ambient=0.2, local_viewer=False, two_sided=False,
                          clamp_vertex_colors=True, lights_in="eye", return_coverage=False):
    """Render a triangle mesh with OpenGL's fixed-function lighting (compatibility profile).

    Args:
        vertices, normals, faces, lights, material, model_view, projection, width, height,
        background, global_ambient, local_viewer, two_sided, lights_in, return_coverage: as
            `render_glsl` (GL_NORMALIZE is on; material shininess and spot exponents must lie in
            GL's range [0, 128]; the same material is used for front and back faces).
        shading: "gouraud" (or "smooth": GL_SMOOTH) or "flat" (GL_FLAT: the colour of each
            triangle's last vertex).
        clamp_vertex_colors: GL_CLAMP_VERTEX_COLOR, True by default as in GL: each lit vertex
            colour is clamped to [0, 1] before interpolation. The framebuffer itself is float.

    Returns:
        float32 (H, W, 4) RGBA, row 0 at the top; with `return_coverage`, `(image, coverage)`.
    """
    _check_choice(shading, "shading", ("gouraud", "smooth", "flat"))
    _check_choice(lights_in, "lights_in", ("eye", "world"))
    v, n, f = _mesh_arrays(vertices, normals, faces)
    mv = _matrix(model_view, "model_view")
    proj = _matrix(projection, "projection")
    width, height = _size(width, "width"), _size(height, "height")
    recs = _light_records(lights, mv if lights_in == "world" else None)
    mat = _material_record(material)
    _check_fixed_function_ranges(recs, mat)
    options = dict(shading="flat" if shading == "flat" else "smooth",
                   background=_rgba(background, "background"),
                   ga=_rgb3(global_ambient, "global_ambient"), local_viewer=bool(local_viewer),
                   two_sided=bool(two_sided), clamp_vertex_colors=bool(clamp_vertex_colors),
                   return_coverage=bool(return_coverage))
    if _fixed_function_in_subprocess():
        out = _subprocess_call(
            "render", dict(v=v, n=n, f=f, mv=mv, proj=proj),
            dict(lights=recs, mat=mat, width=width, height=height, **options))
        rgba, depth = out["rgba"], out.get("depth")
    else:
        rgba, depth = _ff_render_records(v, n, f, recs, mat, mv, proj, width, height, **options)
    return _finish_image(rgba, depth, return_coverage)


def shade_fixed_function(points, normals, lights, material, *, global_ambient=0.2,
                         local_viewer=False, clamp=True) -> np.ndarray:
    """OpenGL's fixed-function vertex lighting at eye-space points (a reference for `shade`).

    Each point is drawn as a GL_POINTS primitive of size 1 onto its own pixel (with a per-point
    projection; the modelview is the identity, so the lighting sees the given eye-space position
    and normal) and its lit colour is read back from an RGBA32F buffer. Points are front-facing
    in GL, so two-sided lighting does not apply here.

    Args:
        points, normals: (n, 3) eye-space positions and normals (GL_NORMALIZE is on).
        lights, material, global_ambient, local_viewer: as `render_fixed_function`.
        clamp: GL_CLAMP_VERTEX_COLOR (GL's default True clamps to [0, 1]; False gives the raw
            equation).

    Returns:
        float32 (n, 3) RGB.
    """
    p, n = _points_arrays(points, normals)
    recs = _light_records(lights)
    mat = _material_record(material)
    _check_fixed_function_ranges(recs, mat)
    ga = _rgb3(global_ambient, "global_ambient")
    if _fixed_function_in_subprocess():
        out = _subprocess_call("shade", dict(p=p, n=n),
                               dict(lights=recs, mat=mat, ga=ga, local_viewer=bool(local_viewer),
                                    clamp=bool(clamp)))
        return out["rgb"]
    return _ff_shade_records(p, n, recs, mat, ga, bool(local_viewer), bool(clamp))


# ----------------------------------------------------------------------------------------------
# Comparing with a rasterizer that uses exact positions


LLVMPIPE_SUBPIXEL_BITS = 8  # llvmpipe snaps window x, y to 1/256 pixel before triangle setup


def snap_to_subpixel_grid(vertices, model_view, projection, width, height,
                          bits: int = LLVMPIPE_SUBPIXEL_BITS) -> np.ndarray:
    """Move vertices so that their window positions lie on the rasterizer's subpixel grid.

    GL rasterizers snap window coordinates to a fixed-point grid (llvmpipe: 1/256 pixel) before
    coverage and interpolation; diffshade rasterizes the exact positions. Near a specular highlight
    that 1/512-pixel shift is worth ~1e-4 in colour at 128 px, so comparisons snap the geometry
    first: each vertex keeps its eye-space depth and moves (at most 1/512 pixel) to the grid point,
    found by solving (P_x - x_ndc P_w) e = 0, (P_y - y_ndc P_w) e = 0 for the eye-space e.

    Args:
        vertices: (n, 3) object-space positions; model_view, projection: (4, 4).
        width, height: the viewport in pixels.

    Returns:
        (n, 3) float64 object-space positions.
    """
    v = np.asarray(vertices, dtype=float)
    mv, proj = np.asarray(model_view, dtype=float), np.asarray(projection, dtype=float)
    eye = np.c_[v, np.ones(len(v))] @ mv.T
    clip = eye @ proj.T
    win = (clip[:, :2] / clip[:, 3:] + 1.0) / 2.0 * [width, height]
    ndc = np.round(win * 2**bits) / 2**bits / [width, height] * 2.0 - 1.0
    rows = [proj[0] - ndc[:, :1] * proj[3], proj[1] - ndc[:, 1:] * proj[3]]  # each (n, 4)
    # Unknowns x, y; known z = eye z, w = 1: a x + b y = -(c z + d) for both rows.
    a = np.stack([rows[0][:, :2], rows[1][:, :2]], axis=1)  # (n, 2, 2)
    rhs = -np.stack([rows[k][:, 2] * eye[:, 2] + rows[k][:, 3] for k in range(2)], axis=1)
    xy = np.linalg.solve(a, rhs[..., None])[..., 0]
    snapped = np.c_[xy, eye[:, 2], np.ones(len(v))]
    return (snapped @ np.linalg.inv(mv).T)[:, :3]


# ----------------------------------------------------------------------------------------------
# Subprocess fallback for the fixed-function calls (when PyOpenGL here is bound elsewhere).


def _to_json(x):
    if isinstance(x, np.ndarray):
        return {"__array__": x.tolist()}
    if isinstance(x, dict):
        return {k: _to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_json(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def _from_json(x):
    if isinstance(x, dict):
        if "__array__" in x:
            return np.asarray(x["__array__"], dtype=np.float64)
        return {k: _from_json(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_from_json(v) for v in x]
    return x


def _subprocess_call(op: str, arrays: dict, options: dict) -> dict:
    with tempfile.TemporaryDirectory(prefix="diffshade-gl-") as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        np.savez(src, __options__=np.array(json.dumps({"op": op, **_to_json(options)})), **arrays)
        env = {**os.environ, "PYOPENGL_PLATFORM": "egl", "EGL_PLATFORM": "surfaceless",
               "DIFFSHADE_GL_SUBPROCESS": "0"}
        proc = subprocess.run([sys.executable, "-m", "diffshade.reference.opengl", src, dst],
                              env=env, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"fixed-function GL subprocess failed:\n{proc.stderr[-2000:]}")
        with np.load(dst, allow_pickle=False) as out:
            return {k: out[k] for k in out.files}


def _subprocess_main(src: str, dst: str) -> None:
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "__options__"}
        options = _from_json(json.loads(str(data["__options__"])))
    op = options.pop("op")
    if op == "renderer_string":
        out = {"renderer": np.array(_compat().renderer)}
    elif op == "render":
        o = options
        rgba, depth = _ff_render_records(
            arrays["v"], arrays["n"], arrays["f"].astype(np.int64), o["lights"], o["mat"],
            arrays["mv"], arrays["proj"], o["width"], o["height"], shading=o["shading"],
            background=o["background"], ga=o["ga"], local_viewer=o["local_viewer"],
            two_sided=o["two_sided"], clamp_vertex_colors=o["clamp_vertex_colors"],
            return_coverage=o["return_coverage"])
        out = {"rgba": rgba} if depth is None else {"rgba": rgba, "depth": depth}
    elif op == "shade":
        o = options
        out = {"rgb": _ff_shade_records(arrays["p"], arrays["n"], o["lights"], o["mat"], o["ga"],
                                        o["local_viewer"], o["clamp"])}
    else:
        raise ValueError(f"unknown operation {op!r}")
    tmp = dst + ".tmp.npz"
    np.savez(tmp, **out)
    os.replace(tmp, dst)


if __name__ == "__main__":
    _subprocess_main(sys.argv[1], sys.argv[2])
