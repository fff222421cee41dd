"""Tests of the OpenGL reference (Mesa llvmpipe) itself, and of `diffshade.shade` against it.

References: closed forms computed by hand in this file (the OpenGL 2.1 lighting equation written out
with NumPy for single, simple configurations), and Mesa's own fixed-function pipeline (`glLight`,
`glMaterial`), which nobody here wrote. The per-vertex tests draw thousands of random eye-space
points as GL_POINTS and compare each lit colour with `diffshade.shade`.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import diffshade as ds
import gl_reference as glr


@pytest.fixture(autouse=True, scope="module")
def _gl():
    glr.require_gl()


# A full-screen quad at z = -2 facing the camera (+z), seen through an orthographic projection.
QUAD_V = np.array([[-1, -1, -2], [1, -1, -2], [1, 1, -2], [-1, 1, -2]], dtype=float)
QUAD_N = np.tile([0.0, 0.0, 1.0], (4, 1))
QUAD_F = np.array([[0, 1, 2], [0, 2, 3]])
ORTHO = glr.ortho(-1, 1, -1, 1, 0.5, 10.0)
EYE4 = np.eye(4)


def _r32(x):
    """Round to float32 and back: GL sees float32 inputs, so give ds.shade the same numbers."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


_POINTS_RNG = np.random.default_rng(5)
_PTS = _r32(np.stack([_POINTS_RNG.uniform(-2, 2, 128), _POINTS_RNG.uniform(-2, 2, 128),
                      _POINTS_RNG.uniform(-6, -1, 128)], -1))
_NRM = _r32(_POINTS_RNG.normal(size=(128, 3)))


RENDERERS = [
    ("glsl", "gouraud"), ("glsl", "phong"), ("glsl", "flat"), ("glsl", "phong_varyings"),
    ("fixed", "gouraud"), ("fixed", "flat"),
]


def _render(kind, *args, **kw):
    return (glr.render_glsl if kind == "glsl" else glr.render_fixed_function)(*args, **kw)


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------------------------
# The reference itself


def test_renderer_is_llvmpipe():
    core = glr.renderer_string("core")
    compat = glr.renderer_string("compatibility")
    assert "llvmpipe" in core and "Core Profile" in core, core
    assert "llvmpipe" in compat and "Compatibility Profile" in compat, compat


@pytest.mark.parametrize("kind,shading", RENDERERS)
def test_quad_directional_light_closed_form(kind, shading):
    # Reference: the lighting equation by hand for n = (0,0,1), l = (0,.6,.8), v = (0,0,1).
    light = ds.DirectionalLight(direction=(0, 3, 4), ambient=(0.1, 0.2, 0.3),
                                diffuse=(1.0, 0.5, 0.25), specular=0.7)
    mat = ds.Material(ambient=0.3, diffuse=(0.8, 0.6, 0.4), specular=(0.5, 0.4, 0.3),
                      emission=(0.01, 0.02, 0.03), shininess=10.0, alpha=0.75)
    n_dot_l = 0.8
    h = _unit([0.0, 0.6, 1.8])
    expected = (np.array([0.01, 0.02, 0.03]) + 0.3 * 0.25
                + 0.3 * np.array([0.1, 0.2, 0.3])
                + n_dot_l * np.array([0.8, 0.6, 0.4]) * np.array([1.0, 0.5, 0.25])
                + h[2] ** 10 * np.array([0.5, 0.4, 0.3]) * 0.7)
    img, covered = _render(kind, QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 16, 12,
                           shading=shading, global_ambient=0.25, return_coverage=True)
    assert img.shape == (12, 16, 4) and img.dtype == np.float32
    assert covered.all()
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(expected, (12, 16, 3)), atol=1e-6)
    np.testing.assert_array_equal(img[..., 3], 0.75)


def _quad_barycentrics(x, y):
    """Barycentric coordinates of the points (x, y) of the quad's plane in whichever of its two
    triangles (QUAD_F) holds them, with the corner index of each weight; (n, 3) and (n, 3)."""
    out_lam, out_idx = [], []
    for px, py in zip(x, y, strict=True):
        for tri in QUAD_F:
            a, b, c = QUAD_V[tri, :2]
            m = np.array([b - a, c - a]).T
            l1, l2 = np.linalg.solve(m, [px - a[0], py - a[1]])
            lam = np.array([1 - l1 - l2, l1, l2])
            if lam.min() >= -1e-12:
                out_lam.append(lam)
                out_idx.append(tri)
                break
    return np.array(out_lam), np.array(out_idx)


@pytest.mark.parametrize("normalize", [True, False])
def test_course_shader_closed_form_on_a_quad(normalize):
    # Reference by hand: the course's varyings on the quad z = -2 seen through glOrtho (where
    # perspective-correct interpolation is the plain barycentric blend). L is made unit at the
    # corners, blended at each pixel centre, renormalized or not; N = E = (0, 0, 1); diffuse only,
    # attenuated by the distance from the pixel's own eye-space point to the light.
    light = ds.PointLight(position=(0.3, -0.2, -1.4), ambient=0.0, diffuse=(1.0, 0.8, 0.6),
                          specular=0.0, attenuation=(1.0, 0.5, 0.0))
    mat = ds.Material(ambient=0.0, diffuse=(0.9, 0.7, 0.5), specular=0.0)
    w, h = 16, 12
    img = glr.render_glsl(QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, w, h,
                          shading="phong_varyings", normalize_varyings=normalize,
                          global_ambient=0.0)
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    x = (2 * cols.ravel() + 1) / w - 1
    y = 1 - (2 * rows.ravel() + 1) / h                    # row 0 at the top
    lam, idx = _quad_barycentrics(x, y)
    lp = np.array([0.3, -0.2, -1.4])
    corner_l = (lp - QUAD_V) / np.linalg.norm(lp - QUAD_V, axis=1, keepdims=True)
    l = np.einsum("pk,pki->pi", lam, corner_l[idx])
    if normalize:
        l = l / np.linalg.norm(l, axis=1, keepdims=True)
    p = np.stack([x, y, np.full_like(x, -2.0)], -1)
    att = 1.0 / (1.0 + 0.5 * np.linalg.norm(lp - p, axis=1))
    expected = att[:, None] * np.maximum(l[:, 2:], 0.0) * [0.9 * 1.0, 0.7 * 0.8, 0.5 * 0.6]
    np.testing.assert_allclose(img[..., :3].reshape(-1, 3), expected, atol=2e-6)
    exact = glr.render_glsl(QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, w, h,
                            shading="phong", global_ambient=0.0)
    assert np.abs(exact - img).max() > 1e-3                # per-vertex L is not the exact L


def test_opengl_module_re_exports_both_pipelines():
    from diffshade.reference import fixed_function, glsl, opengl

    assert opengl.render_glsl is glsl.render_glsl is glr.render_glsl
    assert opengl.shade_glsl is glsl.shade_glsl
    assert opengl.render_fixed_function is fixed_function.render_fixed_function
    assert opengl.shade_fixed_function is fixed_function.shade_fixed_function
    assert set(opengl.__all__) <= set(dir(opengl))
    assert "phong_varyings" in opengl.GLSL_SHADINGS


@pytest.mark.parametrize("kind", ["glsl", "fixed"])
def test_float_framebuffer_is_unclamped(kind):
    # Reference: kd * Id * (n.l) = 0.9 * 3 * 1 + ka * ga, by hand; the background is read back
    # exactly, negative and above one included.
    light = ds.DirectionalLight(direction=(0, 0, 1), diffuse=3.0, specular=0.0)
    mat = ds.Material(ambient=0.5, diffuse=(0.9, 0.6, 0.3))
    expected = 3.0 * np.array([0.9, 0.6, 0.3]) + 0.5 * 0.2
    kw = {} if kind == "glsl" else {"clamp_vertex_colors": False}
    img = _render(kind, QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 8, 8, **kw)
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(expected, (8, 8, 3)), atol=2e-6)
    background = (-0.5, 2.5, 1e6, 0.25)
    empty = _render(kind, QUAD_V + [0, 0, -100], QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 8, 8,
                    background=background)
    np.testing.assert_array_equal(empty, np.broadcast_to(np.float32(background), (8, 8, 4)))


def test_fixed_function_clamps_vertex_colours_by_default():
    # GL's GL_CLAMP_VERTEX_COLOR = TRUE: the same bright quad reads exactly 1 where > 1.
    light = ds.DirectionalLight(direction=(0, 0, 1), diffuse=3.0, specular=0.0)
    mat = ds.Material(ambient=0.0, diffuse=(0.9, 0.6, 0.1))
    img = glr.render_fixed_function(QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 8, 8)
    np.testing.assert_allclose(img[0, 0, :3], [1.0, 1.0, 0.3], atol=1e-6)


def test_image_row_zero_is_the_top():
    # Reference: geometry: a quad covering y in [0, 1] of the NDC square is the top half.
    top = QUAD_V * [1, 0.5, 1] + [0, 0.5, 0]
    light = ds.DirectionalLight(direction=(0, 0, 1))
    for kind in ("glsl", "fixed"):
        _, covered = _render(kind, top, QUAD_N, QUAD_F, light, ds.Material(), EYE4, ORTHO, 6, 8,
                             return_coverage=True)
        assert covered[:4].all() and not covered[4:].any(), kind


def _point_light_vertex_colours(verts, normal, light_pos, mat, light):
    """Closed form (by hand) for one point light, infinite viewer, ga = 0, no specular."""
    out = []
    for p in verts:
        d = light_pos - p
        dist = np.linalg.norm(d)
        att = 1.0 / (light["kc"] + light["kl"] * dist + light["kq"] * dist**2)
        ndl = max(np.dot(normal, d / dist), 0.0)
        out.append(mat["emission"] + att * (mat["ambient"] * light["ambient"]
                                            + ndl * mat["diffuse"] * light["diffuse"]))
    return np.asarray(out)


def test_fixed_function_smooth_triangle_interpolates_closed_form_vertex_colours():
    # One big vertex-lit triangle with a constant normal and an attenuated point light. Reference:
    # the three vertex colours by hand, then GL_SMOOTH's screen-space barycentric interpolation
    # (orthographic, so perspective correction is the identity) at the pixel centres.
    verts = np.array([[-0.9, -0.8, -2.0], [0.8, -0.9, -2.0], [0.1, 0.9, -2.0]])
    normal = np.array([0.0, 0.0, 1.0])
    light_pos = np.array([0.7, 0.5, -1.0])
    lp = {"kc": 0.5, "kl": 0.4, "kq": 0.3, "ambient": np.array([0.1, 0.05, 0.0]),
          "diffuse": np.array([0.9, 0.8, 0.7])}
    mp = {"emission": np.array([0.02, 0.0, 0.01]), "ambient": np.array([0.3, 0.3, 0.3]),
          "diffuse": np.array([0.7, 0.6, 0.5])}
    colours = _point_light_vertex_colours(verts, normal, light_pos, mp, lp)
    assert colours.max() < 1.0  # no clamping involved
    light = ds.PointLight(position=light_pos, ambient=lp["ambient"], diffuse=lp["diffuse"],
                          specular=0.0, attenuation=(lp["kc"], lp["kl"], lp["kq"]))
    mat = ds.Material(ambient=mp["ambient"], diffuse=mp["diffuse"], emission=mp["emission"])
    w = h = 64
    img, covered = glr.render_fixed_function(verts, np.tile(normal, (3, 1)), np.array([[0, 1, 2]]),
                                             light, mat, EYE4, ORTHO, w, h, global_ambient=0.0,
                                             return_coverage=True)
    # Barycentrics of each pixel centre in NDC (row 0 at the top).
    xs = (np.arange(w) + 0.5) / w * 2 - 1
    ys = 1 - (np.arange(h) + 0.5) / h * 2
    px, py = np.meshgrid(xs, ys)
    a, b, c = verts[:, :2]
    t = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
    l12 = np.linalg.solve(t, np.stack([px - a[0], py - a[1]]).reshape(2, -1)).reshape(2, h, w)
    lam = np.stack([1 - l12[0] - l12[1], l12[0], l12[1]], -1)
    inside = (lam > 1e-3).all(-1)  # strictly inside: no ambiguity about coverage
    assert inside.sum() > 1000 and covered[inside].all()
    expected = lam @ colours
    np.testing.assert_allclose(img[inside][:, :3], expected[inside], atol=2e-6)
    # Coverage agrees with the exact triangle up to pixels whose centre is near an edge.
    outside = (lam < -1e-3).any(-1)
    assert not covered[outside].any()


@pytest.mark.parametrize("kind", ["glsl", "fixed"])
def test_flat_shading_takes_the_last_vertex(kind):
    # Reference: GL_FLAT's provoking vertex is the last one of each triangle; its colour by hand.
    verts = np.array([[-0.9, -0.8, -2.0], [0.8, -0.9, -2.0], [0.1, 0.9, -2.0]])
    normal = np.array([0.0, 0.0, 1.0])
    light_pos = np.array([0.7, 0.5, -1.0])
    lp = {"kc": 1.0, "kl": 0.5, "kq": 0.0, "ambient": np.zeros(3), "diffuse": np.ones(3)}
    mp = {"emission": np.zeros(3), "ambient": np.zeros(3), "diffuse": np.array([0.8, 0.5, 0.2])}
    colours = _point_light_vertex_colours(verts, normal, light_pos, mp, lp)
    assert np.ptp(colours, axis=0).min() > 0.05  # the three vertices really differ
    light = ds.PointLight(position=light_pos, ambient=0.0, diffuse=1.0, specular=0.0,
                          attenuation=(1.0, 0.5, 0.0))
    mat = ds.Material(ambient=0.0, diffuse=mp["diffuse"])
    for order, last in (([0, 1, 2], 2), ([1, 2, 0], 0), ([2, 0, 1], 1)):
        img, covered = _render(kind, verts, np.tile(normal, (3, 1)), np.array([order]), light,
                               mat, EYE4, ORTHO, 32, 32, shading="flat", global_ambient=0.0,
                               return_coverage=True)
        assert covered.sum() > 200
        np.testing.assert_allclose(img[covered][:, :3], np.broadcast_to(colours[last], (
            covered.sum(), 3)), atol=2e-6)


def test_glsl_and_fixed_function_agree_on_a_sphere():
    # Two independent GL pipelines (Mesa's fixed-function vertex program, our GLSL) on the same
    # scene: perspective, spot + point lights, local viewer, two-sided on an open hemisphere.
    v, n, f = glr.uv_sphere(12, 24)
    keep = np.all(v[f][:, :, 2] >= -1e-9, axis=1)  # the z >= 0 half: open, so back faces show
    f = f[keep]
    mv = glr.look_at((2.0, 1.0, -3.0), (0, 0, 0), (0, 1, 0))
    proj = glr.perspective(45.0, 1.0, 0.5, 20.0)
    lights = [
        ds.SpotLight(position=(0.5, 2.0, 0.0), direction=(0.0, -0.6, -1.0), cutoff=35.0,
                     exponent=6.0, ambient=0.05, diffuse=(0.6, 0.5, 0.4), specular=0.4,
                     attenuation=(1.0, 0.05, 0.01)),
        ds.PointLight(position=(-2.0, 1.0, 1.0), ambient=0.02, diffuse=0.3, specular=0.3,
                      attenuation=(0.8, 0.1, 0.0)),
    ]
    mat = ds.Material(ambient=(0.2, 0.25, 0.3), diffuse=(0.6, 0.5, 0.4), specular=0.4,
                      emission=(0.02, 0.0, 0.0), shininess=24.0)
    kw = dict(global_ambient=(0.1, 0.1, 0.12), local_viewer=True, two_sided=True,
              return_coverage=True)
    a, ca = glr.render_glsl(v, n, f, lights, mat, mv, proj, 96, 96, shading="gouraud", **kw)
    b, cb = glr.render_fixed_function(v, n, f, lights, mat, mv, proj, 96, 96, **kw)
    assert ca.sum() > 1500 and (ca != cb).mean() == 0.0
    assert a[ca][:, :3].max() < 1.0  # the fixed-function clamp stays inactive
    np.testing.assert_allclose(a[ca], b[cb], atol=1e-5)


def test_world_space_lights_and_batched_lights():
    # Reference: glLight's own transform of world-space lights by the current model-view matrix
    # (fixed function) for the GLSL path's CPU transform; and a batch of two lights must light
    # exactly as the two lights given separately.
    v, n, f = glr.uv_sphere(10, 20)
    mv = glr.look_at((1.0, 1.5, 3.0), (0, 0, 0), (0, 1, 0))
    proj = glr.perspective(45.0, 1.0, 0.5, 20.0)
    spot = ds.SpotLight(position=(0.5, 2.5, 1.0), direction=(-0.3, -1.0, -0.4), cutoff=40.0,
                        exponent=4.0, diffuse=0.7, specular=0.5, attenuation=(1.0, 0.1, 0.0))
    sun = ds.DirectionalLight(direction=(1.0, 0.5, 0.2), diffuse=0.4, specular=0.3)
    mat = ds.Material(specular=0.4, shininess=10.0)
    kw = dict(lights_in="world", return_coverage=True)
    a, ca = glr.render_glsl(v, n, f, [spot, sun], mat, mv, proj, 64, 64, **kw)
    b, cb = glr.render_fixed_function(v, n, f, [spot, sun], mat, mv, proj, 64, 64, **kw)
    assert ca.sum() > 500 and (ca == cb).all()
    np.testing.assert_allclose(a[ca], b[cb], atol=1e-5)
    pts, nrm = _PTS[:32], _NRM[:32]
    pair = ds.PointLight(position=[(1.0, 2.0, 0.0), (-1.0, 0.5, -2.0)], diffuse=[[0.5], [0.25]],
                         specular=0.5, attenuation=(1.0, 0.2, 0.0))
    single = [ds.PointLight(position=(1.0, 2.0, 0.0), diffuse=0.5, specular=0.5,
                            attenuation=(1.0, 0.2, 0.0)),
              ds.PointLight(position=(-1.0, 0.5, -2.0), diffuse=0.25, specular=0.5,
                            attenuation=(1.0, 0.2, 0.0))]
    for fn in (glr.shade_glsl, glr.shade_fixed_function):
        np.testing.assert_array_equal(fn(pts, nrm, pair, mat), fn(pts, nrm, single, mat))


def test_fixed_function_subprocess_fallback_matches(monkeypatch):
    # The fallback used when PyOpenGL is bound to another platform gives the same image.
    light = ds.PointLight(position=(0.3, 0.2, 0.0), diffuse=0.8, specular=0.5)
    mat = ds.Material(specular=0.5, shininess=16.0)
    args = (QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 16, 16)
    direct = glr.render_fixed_function(*args, return_coverage=True)
    monkeypatch.setenv("DIFFSHADE_GL_SUBPROCESS", "1")
    via = glr.render_fixed_function(*args, return_coverage=True)
    np.testing.assert_array_equal(direct[0], via[0])
    np.testing.assert_array_equal(direct[1], via[1])


def test_time_glsl_render_reports_milliseconds():
    v, n, f = glr.uv_sphere(8, 16)
    ms = glr.time_glsl_render(v, n, f, ds.DirectionalLight(), ds.Material(),
                              glr.look_at((0, 0, 3), (0, 0, 0), (0, 1, 0)),
                              glr.perspective(45, 1, 0.1, 10), 32, 32, repeats=3, warmup=1)
    assert np.isfinite(ms) and ms > 0


def test_snap_to_subpixel_grid_lands_on_the_grid():
    # Reference: the viewport transform by hand; snapped window positions are multiples of
    # 1/256 pixel, each vertex moved by at most 1/512 pixel and keeping its eye-space depth.
    v, _, _ = glr.uv_sphere(6, 12)
    mv = glr.look_at((0.3, 0.8, 3.0), (0, 0, 0), (0, 1, 0))
    proj = glr.perspective(50.0, 1.5, 0.5, 10.0)
    snapped = glr.snap_to_subpixel_grid(v, mv, proj, 96, 64)

    def window(x):
        clip = np.c_[x, np.ones(len(x))] @ (proj @ mv).T
        return (clip[:, :2] / clip[:, 3:] + 1) / 2 * [96, 64], (np.c_[x, np.ones(len(x))] @ mv.T)

    (w0, e0), (w1, e1) = window(v), window(snapped)
    np.testing.assert_allclose(w1 * 256, np.round(w1 * 256), atol=1e-6)
    assert np.abs(w1 - w0).max() <= 0.5 / 256 + 1e-9
    np.testing.assert_allclose(e1[:, 2], e0[:, 2], atol=1e-12)


def test_bad_inputs_raise_clear_errors():
    light, mat = ds.DirectionalLight(), ds.Material()
    with pytest.raises(ValueError, match="vertices"):
        glr.render_glsl(QUAD_V[:, :2], QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 4, 4)
    with pytest.raises(ValueError, match="faces"):
        glr.render_glsl(QUAD_V, QUAD_N, QUAD_F + 4, light, mat, EYE4, ORTHO, 4, 4)
    with pytest.raises(ValueError, match="model_view"):
        glr.render_glsl(QUAD_V, QUAD_N, QUAD_F, light, mat, np.eye(3), ORTHO, 4, 4)
    with pytest.raises(ValueError, match="shading"):
        glr.render_glsl(QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 4, 4, shading="toon")
    with pytest.raises(ValueError, match="normalize_varyings"):
        glr.render_glsl(QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 4, 4,
                        shading="gouraud", normalize_varyings=False)
    with pytest.raises(ValueError, match="softness"):
        glr.render_fixed_function(QUAD_V, QUAD_N, QUAD_F, ds.SpotLight(softness=2.0), mat, EYE4,
                                  ORTHO, 4, 4)
    with pytest.raises(ValueError, match="shininess"):
        glr.render_fixed_function(QUAD_V, QUAD_N, QUAD_F, light, ds.Material(shininess=200.0),
                                  EYE4, ORTHO, 4, 4)
    with pytest.raises(ValueError, match="at most 8"):
        glr.shade_glsl(QUAD_V, QUAD_N, [light] * 9, mat)
    with pytest.raises(TypeError, match="lights"):
        glr.shade_fixed_function(QUAD_V, QUAD_N, ["sun"], mat)
    with pytest.raises(ValueError, match="width"):
        glr.render_glsl(QUAD_V, QUAD_N, QUAD_F, light, mat, EYE4, ORTHO, 0, 4)


# ----------------------------------------------------------------------------------------------
# diffshade.shade against Mesa's fixed-function lighting, vertex by vertex (GL_POINTS)

SHININESS = [0.0, 1.0, 5.0, 20.0, 64.0, 128.0]


def _attenuated(light):
    """Mesa's `light_attenuated || spot cone`: the lights whose LIT path has the 0^0 quirk."""
    if isinstance(light, ds.DirectionalLight):
        return False
    cone = isinstance(light, ds.SpotLight) and float(light.cutoff) != 180.0
    return cone or not np.array_equal(np.asarray(light.attenuation), [1.0, 0.0, 0.0])


def _random_scene(rng, n_points, *, fixed_function):
    """Random eye-space points/normals and a random light rig (1-3 lights of any type).

    With `fixed_function`, shininess 0 is only drawn with unattenuated, cone-less lights: there
    Mesa's fixed-function path computes (n.l)^(n.l) instead of 1 for the specular factor (see
    `test_mesa_shininess_zero_quirk`).
    """
    points = _r32(np.stack([rng.uniform(-3, 3, n_points), rng.uniform(-3, 3, n_points),
                            rng.uniform(-8, -1, n_points)], -1))
    normals = _r32(rng.normal(size=(n_points, 3)))
    lights = []
    for _ in range(rng.integers(1, 4)):
        kind = rng.choice(["point", "point1", "directional", "spot"])
        colours = dict(ambient=_r32(rng.uniform(0, 0.3, 3)), diffuse=_r32(rng.uniform(0, 0.8, 3)),
                       specular=_r32(rng.uniform(0, 0.8, 3)))
        pos = _r32([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-6, 3)])
        att = _r32([rng.uniform(0.5, 1.5), rng.uniform(0, 0.3), rng.uniform(0, 0.1)])
        if kind == "directional":
            lights.append(ds.DirectionalLight(direction=_r32(_unit(rng.normal(size=3))),
                                              **colours))
        elif kind == "point":
            lights.append(ds.PointLight(position=pos, attenuation=att, **colours))
        elif kind == "point1":  # unattenuated: GL's other code path
            lights.append(ds.PointLight(position=pos, **colours))
        else:
            aim = _r32(_unit(np.array([0.0, 0.0, -4.5]) + rng.normal(scale=1.5, size=3) - pos))
            cutoff = 180.0 if rng.uniform() < 0.15 else float(np.float32(rng.uniform(5, 90)))
            exponent = float(np.float32(rng.choice([0.0, rng.uniform(0, 64), 128.0])))
            lights.append(ds.SpotLight(position=pos, direction=aim, cutoff=cutoff,
                                       exponent=exponent, attenuation=att, **colours))
    shininess = float(np.float32(rng.choice(SHININESS + [rng.uniform(0, 128)])))
    if fixed_function and shininess == 0.0 and any(_attenuated(x) for x in lights):
        shininess = 1.0
    mat = ds.Material(ambient=_r32(rng.uniform(0, 0.5, 3)), diffuse=_r32(rng.uniform(0, 0.9, 3)),
                      specular=_r32(rng.uniform(0, 0.9, 3)),
                      emission=_r32(rng.uniform(0, 0.2, 3) * (rng.uniform() < 0.5)),
                      shininess=shininess)
    ga = _r32(rng.uniform(0, 0.3, 3))
    local_viewer = bool(rng.integers(2))
    return points, normals, lights, mat, ga, local_viewer


ATOL = 1e-5  # float32 GL against float64 diffshade, on identical (float32-rounded) inputs


def _conditioned_tolerance(ref, lights, mat):
    """ATOL plus float32's conditioning of the powers, for adversarial parameters: a relative
    rounding error e of the base (n.h or the spot cosine) becomes s e in x^s, so allow
    4 eps32 (1 + s_max) |value| on top (on the random rigs the plain ATOL holds)."""
    s = float(mat.shininess) + max(float(getattr(x, "exponent", 0.0)) for x in lights)
    return ATOL + 4 * np.finfo(np.float32).eps * (1.0 + s) * np.abs(ref)


def _well_conditioned(points, normals, lights, mat, local_viewer):
    """Mask of points away from the equation's discontinuities (float32 GL vs float64 here):
    n.l = 0 (specular switch), the spot cone's edge, and n.h = 0 when shininess is 0 (0^0)."""
    n = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    v = (-points / np.linalg.norm(points, axis=-1, keepdims=True) if local_viewer
         else np.broadcast_to([0.0, 0.0, 1.0], points.shape))
    ok = np.ones(len(points), bool)
    for light in lights:
        if isinstance(light, ds.DirectionalLight):
            to_l = np.broadcast_to(_unit(light.direction), points.shape)
        else:
            d = np.asarray(light.position) - points
            to_l = d / np.linalg.norm(d, axis=-1, keepdims=True)
        ok &= np.abs(np.sum(n * to_l, -1)) > 1e-4
        if float(mat.shininess) == 0.0:
            hv = to_l + v
            ok &= np.abs(np.sum(n * hv, -1)) > 1e-4 * np.linalg.norm(hv, axis=-1)
        if isinstance(light, ds.SpotLight) and float(light.cutoff) != 180.0:
            cos_angle = -np.sum(to_l * _unit(light.direction), -1)
            ok &= np.abs(cos_angle - np.cos(np.radians(float(light.cutoff)))) > 1e-5
    return ok


def _compare(gl_rgb, ds_rgb, mask, tol, what):
    assert np.isfinite(gl_rgb).all(), f"{what}: GL returned NaN (a point was not drawn)"
    excess = (np.abs(gl_rgb.astype(np.float64) - ds_rgb) - tol)[mask]
    worst = int(np.argmax(excess.max(-1)))
    err = float(np.abs(gl_rgb - ds_rgb)[mask][worst].max())
    assert excess.max() <= 0.0, (
        f"{what}: |GL - ds.shade| = {err:.3g} above tolerance at point {worst} "
        f"(GL {gl_rgb[mask][worst]}, ds {ds_rgb[mask][worst]})"
    )


@pytest.mark.parametrize("clamp", [False, True])
def test_shade_matches_fixed_function_per_vertex(clamp):
    # Reference: Mesa's fixed-function lighting (glLight/glMaterial/glLightModel), evaluated at
    # 24 random rigs x 400 random points (spot, attenuation, local viewer, several lights,
    # emission, global ambient, shininess 0..128); GL_CLAMP_VERTEX_COLOR off (the raw equation,
    # colours up to ~3) or on (compared with clip(shade, 0, 1)).
    rng = np.random.default_rng(20260 + clamp)
    total = 0
    for trial in range(24):
        points, normals, lights, mat, ga, lv = _random_scene(rng, 400, fixed_function=True)
        gl_rgb = glr.shade_fixed_function(points, normals, lights, mat, global_ambient=ga,
                                          local_viewer=lv, clamp=clamp)
        ref = np.asarray(ds.shade(points, normals, lights, mat, global_ambient=ga,
                                  local_viewer=lv))
        tol = ATOL
        if clamp:
            ref = np.clip(ref, 0.0, 1.0)
        mask = _well_conditioned(points, normals, lights, mat, lv)
        assert mask.mean() > 0.9
        total += mask.sum()
        _compare(gl_rgb, ref, mask, tol, f"trial {trial} (local_viewer={lv}, shininess="
                                         f"{float(mat.shininess)}, {lights})")
    assert total > 8000


@pytest.mark.parametrize("model", ["blinn", "phong"])
def test_shade_matches_glsl_per_vertex(model):
    # Reference: this module's GLSL vertex shader on llvmpipe (Phong (v.r)^s too, which
    # fixed-function GL does not have), 12 random rigs x 400 points, unclamped.
    rng = np.random.default_rng(777 + (model == "phong"))
    for trial in range(12):
        points, normals, lights, mat, ga, lv = _random_scene(rng, 400, fixed_function=False)
        gl_rgb = glr.shade_glsl(points, normals, lights, mat, model=model, global_ambient=ga,
                                local_viewer=lv)
        ref = np.asarray(ds.shade(points, normals, lights, mat, model=model, global_ambient=ga,
                                  local_viewer=lv))
        mask = _well_conditioned(points, normals, lights, mat, lv)
        if model == "phong":  # (v.r)^0 switch: v.r = 0 instead of n.h = 0
            mask &= _phong_base_away_from_zero(points, normals, lights, mat, lv)
        _compare(gl_rgb, ref, mask, ATOL, f"{model} trial {trial}")


def _phong_base_away_from_zero(points, normals, lights, mat, local_viewer):
    if float(mat.shininess) != 0.0:
        return np.ones(len(points), bool)
    n = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    v = (-points / np.linalg.norm(points, axis=-1, keepdims=True) if local_viewer
         else np.broadcast_to([0.0, 0.0, 1.0], points.shape))
    ok = np.ones(len(points), bool)
    for light in lights:
        if isinstance(light, ds.DirectionalLight):
            to_l = np.broadcast_to(_unit(light.direction), points.shape)
        else:
            d = np.asarray(light.position) - points
            to_l = d / np.linalg.norm(d, axis=-1, keepdims=True)
        r = 2 * np.sum(n * to_l, -1, keepdims=True) * n - to_l
        ok &= np.abs(np.sum(v * r, -1)) > 1e-4
    return ok


def test_mesa_shininess_zero_quirk():
    # Documents where Mesa's fixed-function pipeline departs from the GL 2.1 equation, which is
    # why the comparisons above avoid it: with shininess exactly 0 and an attenuated light,
    # Mesa's vertex program feeds n.l as LIT's exponent, so the specular factor is (n.l)^(n.l)
    # instead of (n.h)^0 = 1. Reference for the quirk: that closed form; diffshade (and our GLSL)
    # keep the equation's value 1.
    rng = np.random.default_rng(3)
    points = _r32(np.stack([rng.uniform(-1, 1, 64), rng.uniform(-1, 1, 64), np.full(64, -3.0)],
                           -1))
    normals = np.tile([0.0, 0.0, 1.0], (64, 1))
    light = ds.PointLight(position=(0.0, 0.0, 0.0), ambient=0.0, diffuse=0.0, specular=1.0,
                          attenuation=(1.0, 0.0, 0.0))
    mat = ds.Material(ambient=0.0, diffuse=0.0, specular=1.0, shininess=0.0)
    d = -points
    ndl = d[:, 2] / np.linalg.norm(d, axis=-1)
    kw = dict(global_ambient=0.0, clamp=False)
    plain = glr.shade_fixed_function(points, normals, light, mat, **kw)[:, 0]
    np.testing.assert_allclose(plain, 1.0, atol=1e-6)  # unattenuated: Mesa gives 1, as GL says
    att = ds.PointLight(position=(0.0, 0.0, 0.0), ambient=0.0, diffuse=0.0, specular=1.0,
                        attenuation=(1.0, 0.0, 0.0 + 1e-7))
    quirk = glr.shade_fixed_function(points, normals, att, mat, **kw)[:, 0]
    np.testing.assert_allclose(quirk, ndl**ndl, atol=1e-5)
    np.testing.assert_allclose(glr.shade_glsl(points, normals, att, mat, global_ambient=0.0)[:, 0],
                               1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ds.shade(points, normals, att, mat, global_ambient=0.0)
                                          )[:, 0], 1.0, atol=1e-5)


@settings(max_examples=25)
@given(
    shininess=st.one_of(st.sampled_from(SHININESS), st.floats(0.0, 128.0, width=32)),
    exponent=st.one_of(st.sampled_from([0.0, 1.0, 128.0]), st.floats(0.0, 128.0, width=32)),
    cutoff=st.one_of(st.sampled_from([0.0, 90.0, 180.0]), st.floats(0.0, 90.0, width=32)),
    kc=st.floats(0.0, 2.0, width=32), kl=st.floats(0.0, 1.0, width=32),
    kq=st.floats(0.0, 1.0, width=32),
    local_viewer=st.booleans(),
    spot_z=st.floats(-3.0, 2.0, width=32),
)
def test_shade_matches_fixed_function_edge_parameters(shininess, exponent, cutoff, kc, kl, kq,
                                                      local_viewer, spot_z):
    # Reference: Mesa's fixed-function lighting, at the ends of every parameter's GL range
    # (shininess and spot exponent 0 and 128, cutoff 0/90/180, attenuation terms 0).
    if kc + kl + kq < 1e-3:
        kc = 1.0
    if shininess == 0.0:  # Mesa's quirk (test_mesa_shininess_zero_quirk): unattenuated, no cone
        cutoff, kc, kl, kq = 180.0, 1.0, 0.0, 0.0
    spot = ds.SpotLight(position=(0.25, 0.5, spot_z), direction=_r32(_unit([0.0, -0.1, -1.0])),
                        cutoff=cutoff, exponent=exponent, ambient=0.125, diffuse=(0.5, 0.625, 0.75),
                        specular=0.625, attenuation=(kc, kl, kq))
    sun = ds.DirectionalLight(direction=_r32(_unit([1.0, 2.0, 2.0])), ambient=0.0625,
                              diffuse=0.375, specular=0.5)
    mat = ds.Material(ambient=0.25, diffuse=(0.625, 0.5, 0.375), specular=0.75, emission=0.0625,
                      shininess=shininess)
    lights = [spot, sun]
    gl_rgb = glr.shade_fixed_function(_PTS, _NRM, lights, mat, local_viewer=local_viewer,
                                      clamp=False)
    ref = np.asarray(ds.shade(_PTS, _NRM, lights, mat, local_viewer=local_viewer))
    mask = _well_conditioned(_PTS, _NRM, lights, mat, local_viewer)
    # Attenuation 1/(kc + kl d + kq d^2) can be large close to the light: relative tolerance.
    scale = np.maximum(1.0, np.abs(ref))
    _compare(gl_rgb / scale, ref / scale, mask, _conditioned_tolerance(ref / scale, lights, mat),
             "edge parameters")
