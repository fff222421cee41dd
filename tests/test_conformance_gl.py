"""Pixel-by-pixel conformance of `diffshade.render` with real OpenGL (Mesa llvmpipe).

References: Mesa's fixed-function pipeline (glLight/glMaterial/glLightModel, GL_SMOOTH/GL_FLAT,
two-sided lighting), and per-vertex / per-fragment Blinn-Phong GLSL shaders run by llvmpipe
(`diffshade.reference.glsl`), among them the classic course's per-fragment shader (N, L, E per
vertex as smooth varyings, renormalized per fragment or not), rendering the same meshes with the
same matrices.

Criteria: where both cover a pixel the RGBA colours agree to 1e-4; coverage differs on at most
0.1% of the pixels. llvmpipe snaps window positions to 1/256 pixel before rasterizing, diffshade
does not; the scenes are therefore built with vertices already on that grid
(`gl_reference.snap_to_subpixel_grid`), otherwise the highlights alone differ by ~2e-4.
"""

from __future__ import annotations

import numpy as np
import pytest

import diffshade as ds
import gl_reference as glr
from diffshade.geometry import Mesh
from diffshade.raster import render

W = H = 128
COLOUR_ATOL = 1e-4
MAX_COVERAGE_MISMATCH = 1e-3  # fraction of all pixels


@pytest.fixture(autouse=True, scope="module")
def _gl():
    glr.require_gl()


def _camera():
    mv = glr.look_at((0.9, 1.3, 3.6), (0.07, -0.31, 0.02), (0.05, 1.0, 0.0))
    proj = glr.perspective(44.0, W / H, 0.5, 20.0)
    return mv, proj


def _scene(kind="sphere_on_ground"):
    """A UV sphere above a ground grid (depth test, spot footprint) or an open hemisphere."""
    mv, proj = _camera()
    if kind == "sphere_on_ground":
        v, n, f = glr.concat_meshes(glr.uv_sphere(16, 32), glr.ground_grid(12, 4.0, -1.2))
    else:  # a bowl: the sphere cut by a plane tilted towards the camera, so that both its
        # outside (front faces) and its inside (back faces) are in view
        v, n, f = glr.uv_sphere(16, 32)
        cut = np.array([0.9, 1.3, 3.6]) / np.linalg.norm([0.9, 1.3, 3.6]) + [0.9, 0.0, 0.0]
        f = f[np.all(v[f] @ cut <= 0.25, axis=1)]
    v = glr.snap_to_subpixel_grid(v, mv, proj, W, H)
    return v, n, f, mv, proj


def _assert_conformant(ours, gl_img, gl_covered, what):
    ours = np.asarray(ours)
    assert ours.shape == gl_img.shape == (H, W, 4)
    covered = ours[..., 3] > 0.5  # background alpha 0, material alpha 1
    mismatch = float(np.mean(covered != gl_covered))
    assert mismatch <= MAX_COVERAGE_MISMATCH, f"{what}: coverage differs on {mismatch:.3%}"
    both = covered & gl_covered
    assert both.sum() > 0.2 * W * H, f"{what}: too little of the scene covered ({both.sum()})"
    err = np.abs(ours[both] - gl_img[both])
    worst = np.unravel_index(np.argmax(err.max(-1)), err.shape[:1])[0]
    rows, cols = np.nonzero(both)
    assert err.max() <= COLOUR_ATOL, (
        f"{what}: max |render - GL| = {err.max():.3g} at pixel ({rows[worst]}, {cols[worst]}): "
        f"render {ours[both][worst]}, GL {gl_img[both][worst]}"
    )
    # Uncovered pixels hold the background in both.
    np.testing.assert_array_equal(ours[~covered & ~gl_covered], 0.0)
    np.testing.assert_array_equal(gl_img[~covered & ~gl_covered], 0.0)


def _render_both(gl_fn, lights, material, *, scene="sphere_on_ground", ds_kw=None, **kw):
    v, n, f, mv, proj = _scene(scene)
    mesh = Mesh(vertices=v, faces=f, normals=n)
    ours = render(mesh, lights, material, model_view=mv, projection=proj, width=W, height=H,
                  **kw, **(ds_kw or {}))
    gl_kw = {k: val for k, val in kw.items() if k != "model" or gl_fn is glr.render_glsl}
    gl_img, gl_cov = gl_fn(v, n, f, lights, material, mv, proj, W, H, return_coverage=True,
                           **gl_kw)
    return ours, gl_img, gl_cov


# The light rig in world space (sphere of radius 1 at the origin, ground at y = -1.2); the tests
# use it in eye space (transformed here with NumPy, as glLight would) unless they say "world".
WORLD_POINT = ds.PointLight(position=(2.5, 2.5, 2.0), ambient=(0.05, 0.05, 0.08),
                            diffuse=(0.8, 0.75, 0.7), specular=(0.9, 0.9, 0.8),
                            attenuation=(1.0, 0.04, 0.01))
WORLD_SUN = ds.DirectionalLight(direction=(-0.6, 1.0, 0.8), ambient=0.04,
                                diffuse=(0.3, 0.35, 0.45), specular=0.5)
WORLD_SPOT = ds.SpotLight(position=(0.8, 3.0, 1.5), direction=(-0.8, -3.6, -1.2), cutoff=28.0,
                          exponent=12.0, ambient=(0.08, 0.06, 0.04), diffuse=(1.8, 1.5, 1.2),
                          specular=1.5, attenuation=(0.9, 0.06, 0.02))


def _to_eye(light):
    mv, _ = _camera()
    if isinstance(light, ds.DirectionalLight):
        return ds.DirectionalLight(direction=mv[:3, :3] @ np.asarray(light.direction),
                                   ambient=light.ambient, diffuse=light.diffuse,
                                   specular=light.specular)
    p = mv @ np.append(np.asarray(light.position), 1.0)
    kw = dict(position=p[:3] / p[3], ambient=light.ambient, diffuse=light.diffuse,
              specular=light.specular, attenuation=light.attenuation)
    if isinstance(light, ds.SpotLight):
        return ds.SpotLight(direction=mv[:3, :3] @ np.asarray(light.direction),
                            cutoff=light.cutoff, exponent=light.exponent, **kw)
    return ds.PointLight(**kw)


POINT, SUN, SPOT = (_to_eye(x) for x in (WORLD_POINT, WORLD_SUN, WORLD_SPOT))


def _material(shininess, emission=0.0):
    return ds.Material(ambient=(0.25, 0.2, 0.2), diffuse=(0.7, 0.45, 0.3),
                       specular=(0.6, 0.6, 0.6), emission=emission, shininess=shininess)


# ----------------------------------------------------------------------------------------------
# GLSL Blinn-Phong (unclamped): per-vertex (gouraud) and per-fragment (phong)


@pytest.mark.parametrize("shininess", [4.0, 32.0, 100.0])
def test_gouraud_point_light_matches_glsl(shininess):
    ours, gl_img, gl_cov = _render_both(glr.render_glsl, POINT, _material(shininess),
                                        shading="gouraud")
    _assert_conformant(ours, gl_img, gl_cov, f"gouraud, point light, shininess {shininess}")


@pytest.mark.parametrize("shininess", [4.0, 32.0, 100.0])
def test_phong_shading_point_and_directional_match_glsl(shininess):
    ours, gl_img, gl_cov = _render_both(glr.render_glsl, [POINT, SUN], _material(shininess),
                                        shading="phong")
    _assert_conformant(ours, gl_img, gl_cov, f"phong shading, shininess {shininess}")


@pytest.mark.parametrize("shading", ["gouraud", "phong"])
def test_local_viewer_and_phong_model_match_glsl(shading):
    ours, gl_img, gl_cov = _render_both(glr.render_glsl, [POINT, SUN], _material(20.0, 0.03),
                                        shading=shading, model="phong", local_viewer=True,
                                        global_ambient=(0.1, 0.12, 0.15))
    _assert_conformant(ours, gl_img, gl_cov, f"{shading}, (v.r)^s, local viewer")


def test_flat_last_vertex_matches_glsl_flat():
    ours, gl_img, gl_cov = _render_both(glr.render_glsl, [POINT, SUN], _material(16.0),
                                        shading="flat", ds_kw={"flat_rule": "last_vertex"})
    _assert_conformant(ours, gl_img, gl_cov, "flat (provoking vertex)")


# ----------------------------------------------------------------------------------------------
# Fixed-function pipeline (GL clamps vertex colours: clamp_vertex_colors=True)


@pytest.mark.parametrize("local_viewer", [False, True])
def test_spot_and_point_light_match_fixed_function(local_viewer):
    # Spot cutoff + exponent, attenuation, emission, global ambient, two lights, GL_SMOOTH.
    ours, gl_img, gl_cov = _render_both(
        glr.render_fixed_function, [SPOT, POINT], _material(24.0, (0.03, 0.02, 0.0)),
        shading="gouraud", clamp_vertex_colors=True, local_viewer=local_viewer,
        global_ambient=(0.15, 0.12, 0.1))
    _assert_conformant(ours, gl_img, gl_cov, f"fixed function, local_viewer={local_viewer}")
    assert (gl_img[gl_cov][:, :3] == 1.0).mean() > 0.01  # the vertex clamp is exercised


def test_flat_matches_fixed_function_gl_flat():
    ours, gl_img, gl_cov = _render_both(
        glr.render_fixed_function, [SPOT, SUN], _material(8.0), shading="flat",
        clamp_vertex_colors=True, ds_kw={"flat_rule": "last_vertex"})
    _assert_conformant(ours, gl_img, gl_cov, "GL_FLAT")


def test_two_sided_matches_fixed_function():
    ours, gl_img, gl_cov = _render_both(
        glr.render_fixed_function, [POINT, SUN], _material(12.0), scene="hemisphere",
        shading="gouraud", clamp_vertex_colors=True, two_sided=True)
    _assert_conformant(ours, gl_img, gl_cov, "two-sided")
    v, n, f, mv, proj = _scene("hemisphere")
    one_sided = glr.render_fixed_function(v, n, f, [POINT, SUN], _material(12.0), mv, proj, W, H)
    changed = np.abs(one_sided - gl_img).max(-1) > 0.05
    assert changed.mean() > 0.05  # back faces are in view and lit differently


def test_world_space_lights_match_fixed_function():
    # glLight transforms positions and spot directions by the current model-view matrix.
    ours, gl_img, gl_cov = _render_both(
        glr.render_fixed_function, [WORLD_SPOT, WORLD_POINT], _material(24.0),
        shading="gouraud", clamp_vertex_colors=True, lights_in="world")
    _assert_conformant(ours, gl_img, gl_cov, "world-space lights")


# ----------------------------------------------------------------------------------------------
# The course's per-fragment shader: N, L, E per vertex, interpolated as GLSL smooth varyings


VARYINGS_CASES = {
    # name: (lights, material, options)
    "spot+point+sun, shininess 100": ([SPOT, POINT, SUN], _material(100.0, 0.03), {}),
    "local viewer, (v.r)^s": ([POINT, SUN, SPOT], _material(4.0, 0.03),
                              dict(model="phong", local_viewer=True,
                                   global_ambient=(0.1, 0.12, 0.15))),
    "two-sided bowl": ([POINT, SUN], _material(12.0), dict(two_sided=True, scene="hemisphere")),
    "world-space lights": ([WORLD_SPOT, WORLD_POINT], _material(24.0), dict(lights_in="world")),
}


@pytest.mark.parametrize("normalize", [True, False], ids=["renormalized", "as_interpolated"])
@pytest.mark.parametrize("case", list(VARYINGS_CASES))
def test_phong_varyings_matches_the_course_shader(case, normalize):
    lights, material, options = VARYINGS_CASES[case]
    ours, gl_img, gl_cov = _render_both(glr.render_glsl, lights, material,
                                        shading="phong_varyings", normalize_varyings=normalize,
                                        **options)
    _assert_conformant(ours, gl_img, gl_cov, f"phong_varyings ({case}, normalize={normalize})")


def test_exact_phong_differs_from_the_course_shader():
    # What "phong_varyings" is for: exact per-pixel L and E ("phong") are off by more than the
    # conformance tolerance from GL running the course's shader, even with renormalization.
    lights, material, _ = VARYINGS_CASES["spot+point+sun, shininess 100"]
    ours, gl_img, gl_cov = _render_both(glr.render_glsl, lights, material, shading="phong")
    v, n, f, mv, proj = _scene()
    course = glr.render_glsl(v, n, f, lights, material, mv, proj, W, H, shading="phong_varyings")
    both = (np.asarray(ours)[..., 3] > 0.5) & gl_cov
    assert np.abs(np.asarray(ours)[both] - gl_img[both]).max() <= COLOUR_ATOL  # exact = GL phong
    assert np.abs(np.asarray(ours)[both] - course[both]).max() > 5 * COLOUR_ATOL
