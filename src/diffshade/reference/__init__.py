"""Independent reference implementations that diffshade is tested against.

`diffshade.reference.opengl`: real OpenGL (Mesa's llvmpipe software rasterizer, headless EGL), both
the fixed-function pipeline (`glLight`/`glMaterial`) and GLSL Blinn-Phong shaders written here. It
needs the optional `gl` extra (moderngl, glcontext, PyOpenGL) and the system GL libraries
(`scripts/install-gl.sh`); importing it does not create any GL context.
"""
