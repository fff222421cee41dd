"""The OpenGL 3.3 core-profile reference: GLSL shaders written here, run by Mesa's llvmpipe.

The context is moderngl's standalone EGL context (created once per process, made current only for
the duration of each call). Scenes are drawn into an RGBA32F framebuffer, so colours are never
clamped on output. The shaders evaluate OpenGL 2.1's lighting equation (Blinn's (n.h)^s or
Phong's (v.r)^s; several point, directional and spot lights with attenuation; emission and global
ambient; local or infinite viewer; two-sided lighting by window winding):

* "gouraud": per-vertex lighting, colour interpolated perspective-correctly (GL smooth);
* "flat": per-vertex lighting, the colour of each triangle's last (provoking) vertex;
* "phong": per-fragment lighting from the interpolated eye-space position and normal, with the
  light and view vectors recomputed exactly at each fragment;
* "phong_varyings": the classic course's per-fragment shader (Angel & Shreiner). The vertex shader
  computes the unit vectors N (normal matrix x normal), L (towards each light: light position -
  eye-space position, or the light direction for w = 0) and E (-eye-space position, or (0, 0, 1)
  for the infinite viewer) and passes them as smooth varyings; the fragment shader uses them as
  interpolated (`normalize_varyings=False`, the course's WebGL form) or renormalizes them first
  (`normalize_varyings=True`). Attenuation and spot factors use the interpolated eye-space
  position.

`shade_glsl` evaluates the per-vertex lighting at arbitrary eye-space points (one GL_POINTS
primitive per pixel), a reference for `diffshade.shade`; `time_glsl_render` times frames.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ._egl import (
    MAX_LIGHTS,
    STATE,
    check_choice,
    check_matrix,
    check_rgb,
    check_rgba,
    check_size,
    finish_image,
    light_records,
    material_record,
    mesh_arrays,
    pixel_ndc,
    points_arrays,
    points_layout,
)

__all__ = ["render_glsl", "shade_glsl", "time_glsl_render", "GLSL_SHADINGS"]

GLSL_SHADINGS = ("flat", "gouraud", "phong", "phong_varyings")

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


# The classic course's per-fragment lighting (Angel & Shreiner), extended to this module's lights:
# the vertex shader computes the unit vectors N, E and one L per light in eye space and passes
# them as smooth varyings; the fragment shader uses them as interpolated, or renormalizes them
# first when NORMALIZE_VARYINGS is defined. The light's distance (attenuation) and the spot cone
# are evaluated from the interpolated eye-space position.
_GLSL_VARYINGS_VERTEX = """
in vec3 in_position;
in vec3 in_normal;
uniform mat4 model_view;
uniform mat4 projection;
uniform mat3 normal_matrix;
out vec3 v_position;
out vec3 v_n;
out vec3 v_e;
out vec3 v_l[MAX_LIGHTS];

void main() {
    vec4 eye = model_view * vec4(in_position, 1.0);
    vec3 P = eye.xyz / eye.w;
    v_position = P;
    v_n = safe_normalize(normal_matrix * in_normal);
    v_e = local_viewer != 0 ? safe_normalize(-P) : vec3(0.0, 0.0, 1.0);
    for (int i = 0; i < MAX_LIGHTS; ++i) {
        vec4 lp = l_position[i];
        v_l[i] = lp.w == 0.0 ? safe_normalize(lp.xyz) : safe_normalize(lp.xyz - P);
    }
    gl_Position = projection * eye;
}
"""

_GLSL_VARYINGS_FRAGMENT = """
uniform int two_sided;
in vec3 v_position;
in vec3 v_n;
in vec3 v_e;
in vec3 v_l[MAX_LIGHTS];
layout(location = 0) out vec4 frag_colour;

vec3 varying_vector(vec3 v) {
#if defined(NORMALIZE_VARYINGS)
    return safe_normalize(v);
#else
    return v;
#endif
}

void main() {
    vec3 P = v_position;
    vec3 N = varying_vector(v_n);
    vec3 E = varying_vector(v_e);
    if (two_sided != 0 && !gl_FrontFacing) N = -N;
    vec3 c = m_emission + m_ambient * global_ambient;
    for (int i = 0; i < MAX_LIGHTS; ++i) {
        if (i >= n_lights) break;
        vec3 L = varying_vector(v_l[i]);
        float scale = 1.0;
        if (l_position[i].w != 0.0) {
            vec3 d = l_position[i].xyz - P;
            float dist = length(d);
            vec3 k = l_attenuation[i];
            scale = 1.0 / (k.x + k.y * dist + k.z * dist * dist);
            if (l_is_spot[i] != 0) {
                float ca = dist > 0.0 ? dot(-d / dist, l_spot_direction[i]) : 0.0;
                scale *= ca >= l_spot_cos_cutoff[i] ? spow(max(ca, 0.0), l_spot_exponent[i]) : 0.0;
            }
        }
        float ndl = dot(N, L);
        float base;
        if (phong_model != 0) {
            base = max(dot(E, 2.0 * ndl * N - L), 0.0);
        } else {
            base = max(dot(N, safe_normalize(L + E)), 0.0);
        }
        float spec = ndl > 0.0 ? spow(base, m_shininess) : 0.0;
        c += scale * (m_ambient * l_ambient[i] + max(ndl, 0.0) * m_diffuse * l_diffuse[i]
                      + spec * m_specular * l_specular[i]);
    }
    frag_colour = vec4(c, m_alpha);
}
"""


def _core():
    """The process's moderngl core-profile context (created on first use)."""
    if "core" not in STATE:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl", require=330)
        STATE["core"] = ctx
        STATE["programs"] = {}
    return STATE["core"]


def renderer() -> str:
    """`GL_RENDERER | GL_VERSION` of the core-profile context (created on first use)."""
    ctx = _core()
    return f"{ctx.info['GL_RENDERER']} | {ctx.info['GL_VERSION']}"


def _program(variant: str):
    """Compiled program for "gouraud", "flat", "phong", "points", "phong_varyings" (renormalized)
    or "phong_varyings_raw" (as interpolated) (cached)."""
    ctx = _core()
    programs = STATE["programs"]
    if variant not in programs:
        defines = {
            "gouraud": "#define INTERP smooth\n",
            "flat": "#define INTERP flat\n",
            "phong": "#define PER_FRAGMENT 1\n#define INTERP smooth\n",
            "points": "#define POINTS 1\n#define INTERP smooth\n",
            "phong_varyings": "#define NORMALIZE_VARYINGS 1\n",
            "phong_varyings_raw": "",
        }[variant]
        head = "#version 330 core\n" + defines + _GLSL_LIGHTING
        if variant.startswith("phong_varyings"):
            vertex, fragment = _GLSL_VARYINGS_VERTEX, _GLSL_VARYINGS_FRAGMENT
        else:
            vertex, fragment = _GLSL_VERTEX, _GLSL_FRAGMENT
        programs[variant] = ctx.program(vertex_shader=head + vertex,
                                        fragment_shader=head + fragment)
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
    cache = STATE.setdefault("fbos", {})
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
                 two_sided, clamp_vertex_colors, lights_in, normalize_varyings=True):
        check_choice(shading, "shading", GLSL_SHADINGS)
        if not isinstance(normalize_varyings, bool):
            raise TypeError(f"`normalize_varyings` must be True or False, got "
                            f"{normalize_varyings!r}")
        if not normalize_varyings and shading != "phong_varyings":
            raise ValueError("`normalize_varyings=False` applies to shading='phong_varyings' only")
        check_choice(model, "model", ("blinn", "phong"))
        check_choice(lights_in, "lights_in", ("eye", "world"))
        v, n, f = mesh_arrays(vertices, normals, faces)
        mv = check_matrix(model_view, "model_view")
        proj = check_matrix(projection, "projection")
        self.width, self.height = check_size(width, "width"), check_size(height, "height")
        self.background = check_rgba(background, "background")
        recs = light_records(lights, mv if lights_in == "world" else None)
        mat = material_record(material)
        ga = check_rgb(global_ambient, "global_ambient")
        ctx = _core()
        self.ctx = ctx
        with ctx:
            variant = shading
            if shading == "phong_varyings" and not normalize_varyings:
                variant = "phong_varyings_raw"
            prog = _program(variant)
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



def render_glsl(vertices, normals, faces, lights, material, model_view, projection, width, height,
                *, shading="gouraud", model="blinn", background=(0.0, 0.0, 0.0, 0.0),
                global_ambient=0.2, local_viewer=False, two_sided=False,
                clamp_vertex_colors=False, lights_in="eye", return_coverage=False,
                normalize_varyings=True):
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
            "flat" (per-vertex lighting, colour of each triangle's last vertex, as GL_FLAT),
            "phong" (per-fragment lighting from the interpolated eye-space position and normal)
            or "phong_varyings" (the course's per-fragment shader: unit N, E and L per light
            computed per vertex and interpolated; see the module docstring).
        model: "blinn" ((n.h)^s) or "phong" ((v.r)^s).
        background: RGBA of uncovered pixels. global_ambient: scalar or RGB.
        local_viewer: v = normalize(-p) instead of (0, 0, 1). two_sided: back faces (by window
            winding) are lit with the flipped normal.
        clamp_vertex_colors: clamp per-vertex colours to [0, 1] before interpolation (no effect
            with "phong"). lights_in: "eye", or "world" (transformed by `model_view`).
        return_coverage: also return the (H, W) bool mask of covered pixels (depth < 1).
        normalize_varyings: with "phong_varyings", renormalize the interpolated N, E, L per
            fragment (True) or use them as interpolated (False, the course's WebGL form).

    Returns:
        float32 (H, W, 4) RGBA, row 0 at the top, unclamped; with `return_coverage`,
        `(image, coverage)`.
    """
    scene = _GLSLScene(vertices, normals, faces, lights, material, model_view, projection,
                       width, height, shading=shading, model=model, background=background,
                       global_ambient=global_ambient, local_viewer=local_viewer,
                       two_sided=two_sided, clamp_vertex_colors=clamp_vertex_colors,
                       lights_in=lights_in, normalize_varyings=normalize_varyings)
    try:
        rgba, depth = scene.draw(with_depth=return_coverage)
    finally:
        scene.release()
    return finish_image(rgba, depth, return_coverage)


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
                       "two_sided", "clamp_vertex_colors", "lights_in",
                       "normalize_varyings")}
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
    check_choice(model, "model", ("blinn", "phong"))
    p, n = points_arrays(points, normals)
    recs = light_records(lights)
    mat = material_record(material)
    ga = check_rgb(global_ambient, "global_ambient")
    count = len(p)
    width, height = points_layout(count)
    ndc = pixel_ndc(count, width, height)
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


