"""The compatibility-profile reference: OpenGL's fixed-function pipeline on Mesa's llvmpipe.

`glLight`, `glMaterial`, `glLightModel`, `GL_SMOOTH` / `GL_FLAT` and two-sided lighting, through
PyOpenGL over a surfaceless EGL context (created once per process, made current only for the
duration of each call, the previous EGL context restored). As GL does by default, each lit vertex
colour is clamped to [0, 1] before interpolation (`clamp_vertex_colors=False` switches that off
through `glClampColor`); the RGBA32F framebuffer itself is never clamped.

PyOpenGL binds its platform once per process. If it was already imported for another platform than
EGL (or `DIFFSHADE_GL_SUBPROCESS=1`), the calls run in a subprocess instead
(`python -m diffshade.reference.fixed_function in.npz out.npz`), arrays passed through a
temporary .npz file and the records as JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from ._egl import (
    MAX_LIGHTS,
    STATE,
    check_choice,
    check_fixed_function_ranges,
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

__all__ = ["render_fixed_function", "shade_fixed_function"]

def _fixed_function_in_subprocess() -> bool:
    """True when PyOpenGL in this process is bound to a platform other than EGL."""
    if os.environ.get("DIFFSHADE_GL_SUBPROCESS") == "1":
        return True
    if os.environ.get("PYOPENGL_PLATFORM") != "egl":
        return True
    platform = getattr(sys.modules.get("OpenGL.platform"), "PLATFORM", None)
    if platform is None or type(platform).__name__ == "EGLPlatform":
        return False
    # PyOpenGL >= 3.1.10 binds one LinuxPlatform that serves GLX and EGL contexts alike (it asks
    # EGL for the current context when PYOPENGL_PLATFORM=egl): usable in this process.
    return not (type(platform).__name__ == "LinuxPlatform"
                and getattr(platform, "EGL", None) is not None)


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
    if "compat" not in STATE:
        STATE["compat"] = _Compat()
    return STATE["compat"]


def renderer() -> str:
    """`GL_RENDERER | GL_VERSION` of the compatibility-profile context (created on first use; in
    the fixed-function subprocess when the pipeline runs there)."""
    if _fixed_function_in_subprocess():
        return _subprocess_call("renderer_string", {}, {})["renderer"].item()
    return _compat().renderer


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
    width, height = points_layout(count)
    ndc = pixel_ndc(count, width, height)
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
    check_choice(shading, "shading", ("gouraud", "smooth", "flat"))
    check_choice(lights_in, "lights_in", ("eye", "world"))
    v, n, f = mesh_arrays(vertices, normals, faces)
    mv = check_matrix(model_view, "model_view")
    proj = check_matrix(projection, "projection")
    width, height = check_size(width, "width"), check_size(height, "height")
    recs = light_records(lights, mv if lights_in == "world" else None)
    mat = material_record(material)
    check_fixed_function_ranges(recs, mat)
    options = dict(shading="flat" if shading == "flat" else "smooth",
                   background=check_rgba(background, "background"),
                   ga=check_rgb(global_ambient, "global_ambient"), local_viewer=bool(local_viewer),
                   two_sided=bool(two_sided), clamp_vertex_colors=bool(clamp_vertex_colors),
                   return_coverage=bool(return_coverage))
    if _fixed_function_in_subprocess():
        out = _subprocess_call(
            "render", dict(v=v, n=n, f=f, mv=mv, proj=proj),
            dict(lights=recs, mat=mat, width=width, height=height, **options))
        rgba, depth = out["rgba"], out.get("depth")
    else:
        rgba, depth = _ff_render_records(v, n, f, recs, mat, mv, proj, width, height, **options)
    return finish_image(rgba, depth, return_coverage)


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
    p, n = points_arrays(points, normals)
    recs = light_records(lights)
    mat = material_record(material)
    check_fixed_function_ranges(recs, mat)
    ga = check_rgb(global_ambient, "global_ambient")
    if _fixed_function_in_subprocess():
        out = _subprocess_call("shade", dict(p=p, n=n),
                               dict(lights=recs, mat=mat, ga=ga, local_viewer=bool(local_viewer),
                                    clamp=bool(clamp)))
        return out["rgb"]
    return _ff_shade_records(p, n, recs, mat, ga, bool(local_viewer), bool(clamp))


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
        proc = subprocess.run([sys.executable, "-m", "diffshade.reference.fixed_function", src, dst],
                              env=env, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"fixed-function GL subprocess failed:\n{proc.stderr[-2000:]}")
        with np.load(dst, allow_pickle=False) as out:
            return {k: out[k] for k in out.files}


def subprocess_main(src: str, dst: str) -> None:
    """The fixed-function subprocess: run the operation stored in the file `src`, write `dst`."""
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
    subprocess_main(sys.argv[1], sys.argv[2])
