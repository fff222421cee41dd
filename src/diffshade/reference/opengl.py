"""Real OpenGL as a reference renderer: Mesa's llvmpipe, headless (EGL), no GPU, no X server.

This module gathers the two reference pipelines under one name (`from diffshade.reference import
opengl as gl`); each lives in its own module:

* `diffshade.reference.glsl`: the OpenGL 3.3 core profile with shaders written here
  (`render_glsl`: "gouraud", "flat", "phong" and the course's "phong_varyings";
  `shade_glsl`, `time_glsl_render`);
* `diffshade.reference.fixed_function`: the compatibility profile's fixed-function pipeline
  (`render_fixed_function`, `shade_fixed_function`; a subprocess when PyOpenGL is bound to
  another platform);
* `diffshade.reference._egl`: what both share (the EGL environment, light and material records,
  `snap_to_subpixel_grid`); `gl_available` and `renderer_string`, which ask both, are here.

Conventions are diffshade's (= OpenGL's): matrices are (4, 4) NumPy arrays acting on column vectors
(`clip = projection @ model_view @ [x, y, z, 1]`), eye space is right-handed with the camera at
the origin looking down -z, lights are given in eye space (`lights_in="world"` transforms them by
`model_view` as `glLight` does), counter-clockwise triangles in window space are front faces, no
face culling, depth test `GL_LESS`, pixel centres at half-integers. Returned images are float32
(H, W, 4) RGBA with row 0 at the TOP (GL's bottom-up rows are flipped); uncovered pixels hold
`background`; alpha is `material.alpha` where covered. Importing creates no GL context.
"""

from __future__ import annotations

from . import fixed_function, glsl
from ._egl import LLVMPIPE_SUBPIXEL_BITS, MAX_LIGHTS, STATE, check_choice, snap_to_subpixel_grid
from .fixed_function import render_fixed_function, shade_fixed_function
from .glsl import GLSL_SHADINGS, render_glsl, shade_glsl, time_glsl_render

__all__ = [
    "MAX_LIGHTS",
    "GLSL_SHADINGS",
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

def gl_available() -> tuple[bool, str]:
    """Whether both GL profiles can be created here and run on llvmpipe.

    Returns:
        (ok, reason): reason is the renderer strings when ok, else what failed and how to fix it.
    """
    if "available" not in STATE:
        try:
            core = renderer_string("core")
            compat = renderer_string("compatibility")
        except Exception as err:  # noqa: BLE001 - any failure means "not available", with why
            STATE["available"] = (
                False,
                f"OpenGL (Mesa llvmpipe over EGL) unavailable: {type(err).__name__}: {err}. "
                "Install the system libraries with scripts/install-gl.sh (as root) and the Python "
                "side with the `gl` extra (moderngl, glcontext, PyOpenGL).",
            )
        else:
            bad = [s for s in (core, compat) if "llvmpipe" not in s]
            if bad:
                STATE["available"] = (False, f"renderer is not Mesa llvmpipe: {bad[0]!r}")
            else:
                STATE["available"] = (True, f"core: {core}; compatibility: {compat}")
    return STATE["available"]


def renderer_string(profile: str = "core") -> str:
    """`GL_RENDERER` and `GL_VERSION` of the "core" (GLSL) or "compatibility" context.

    Creates the context on first use; raises if it cannot be created.
    """
    check_choice(profile, "profile", ("core", "compatibility"))
    return glsl.renderer() if profile == "core" else fixed_function.renderer()


if __name__ == "__main__":  # the fixed-function subprocess entry point, under its former name
    import sys

    fixed_function.subprocess_main(sys.argv[1], sys.argv[2])
