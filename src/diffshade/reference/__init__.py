"""Independent reference implementations that diffshade is tested against.

Real OpenGL (Mesa's llvmpipe software rasterizer, headless EGL), one module per pipeline:
`diffshade.reference.glsl` (the core profile with GLSL shaders written here) and
`diffshade.reference.fixed_function` (the compatibility profile: `glLight`/`glMaterial`);
`diffshade.reference.opengl` re-exports both. They need the optional `gl` extra (moderngl,
glcontext, PyOpenGL) and the system GL libraries (`scripts/install-gl.sh`); importing them does
not create any GL context.
"""
