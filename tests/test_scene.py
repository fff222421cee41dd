"""Camera, Scene and render(scene).

References: closed forms (where a look-at camera puts its eye and target, which pixels an
orthographic camera covers, the lighting equation at the centre of a ray-cast sphere), and the
keyword form of `render`, whose conformance with Mesa is tested in test_conformance_gl.py.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster.scene import changes_coverage


def _scene(**kw):
    mesh = ds.tetra_sphere(3)
    cam = ds.Camera.look_at((0.0, 0.0, 3.0), width=40, height=32)
    light = ds.PointLight(position=(1.0, 2.0, 3.0))
    mat = ds.Material(diffuse=(0.8, 0.2, 0.2), specular=0.5, shininess=10.0)
    return ds.Scene(mesh, [light], mat, cam, **kw)


def test_look_at_camera_maps_eye_to_origin_and_target_to_minus_z():
    eye, target = np.array([1.0, 2.0, 3.0]), np.array([0.5, -1.0, 0.0])
    cam = ds.Camera.look_at(eye, target, (0.0, 1.0, 0.0), fov_y=60.0, width=64, height=32)
    mv = np.asarray(cam.model_view)
    e = mv @ np.append(eye, 1.0)
    t = mv @ np.append(target, 1.0)
    np.testing.assert_allclose(e[:3], 0.0, atol=1e-12)
    np.testing.assert_allclose(t[:2], 0.0, atol=1e-12)
    assert t[2] == pytest.approx(-np.linalg.norm(target - eye))
    # a point on the upper edge of the 60 degree frustum lands on NDC y = 1
    z = -2.0
    clip = np.asarray(cam.projection) @ np.array([0.0, -z * np.tan(np.radians(30.0)), z, 1.0])
    assert clip[1] / clip[3] == pytest.approx(1.0)
    assert cam.aspect == 2.0 and (cam.width, cam.height) == (64, 32)
    assert cam.recipe_dict()["kind"] == "look_at"


def test_orthographic_camera_covers_the_closed_form_square():
    # a plane over [-0.5, 0.5]^2 in front of the default orthographic camera ([-1, 1]^2 -> 64^2):
    # exactly the central 32 x 32 pixels are covered (pixel centres, top-left rule)
    quad = ds.Mesh(np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0],
                             [-0.5, 0.5, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    cam = ds.Camera.orthographic(width=64, height=64)
    scene = ds.Scene(quad, [ds.DirectionalLight(direction=(0.0, 0.0, 1.0))],
                     ds.Material(), cam)
    cover = np.asarray(ds.render(scene)[..., 3]) > 0
    assert cover.sum() == 32 * 32
    assert cover[16:48, 16:48].all()


def test_render_scene_equals_keyword_render():
    scene = _scene(shading="phong", local_viewer=True, global_ambient=0.1,
                   background=(0.1, 0.2, 0.3, 1.0))
    cam = scene.camera
    want = ds.render(scene.geometry, list(scene.lights), scene.material,
                     model_view=cam.model_view, projection=cam.projection, width=cam.width,
                     height=cam.height, shading="phong", local_viewer=True, global_ambient=0.1,
                     background=(0.1, 0.2, 0.3, 1.0))
    got = ds.render(scene)
    assert got.shape == (32, 40, 4)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_defaults_follow_opengl():
    scene = _scene()
    opts = scene.options
    assert opts.shading == "gouraud"  # GL_SMOOTH
    assert opts.model == "blinn" and not opts.local_viewer and not opts.two_sided
    np.testing.assert_allclose(np.asarray(scene.global_ambient), 0.2)  # GL_LIGHT_MODEL_AMBIENT
    np.testing.assert_allclose(np.asarray(scene.background), 0.0)      # default clear colour


def test_gbuffer_scene_equals_the_lighting_equation_at_the_sphere_centre():
    # odd size: the centre pixel's ray is the -z axis, hitting (0, 0, -2) with normal (0, 0, 1)
    g = ds.sphere_gbuffer(33, 33, center=(0.0, 0.0, -3.0))
    light = ds.DirectionalLight(direction=(0.0, 0.0, 1.0), ambient=0.3, diffuse=0.9,
                                specular=0.7)
    mat = ds.Material(ambient=0.5, diffuse=(0.8, 0.4, 0.2), specular=0.25, shininess=7.0)
    img = np.asarray(ds.render(ds.Scene(g, light, mat, global_ambient=0.1)))
    # n.l = 1, n.h = 1 (infinite viewer): c = ka (ga + Ia) + kd Id + ks Is
    want = 0.5 * (0.1 + 0.3) + np.array([0.8, 0.4, 0.2]) * 0.9 + 0.25 * 0.7
    np.testing.assert_allclose(img[16, 16, :3], want, rtol=1e-12)
    assert img[16, 16, 3] == 1.0
    assert (img[0, 0] == 0.0).all()  # background


def test_gbuffer_scene_world_lights_need_a_camera():
    g = ds.sphere_gbuffer(8, 8)
    with pytest.raises(ValueError, match="camera"):
        ds.Scene(g, ds.PointLight(position=(0, 0, 1)), ds.Material(), lights_in="world")
    cam = ds.Camera(jnp.eye(4), jnp.eye(4), 8, 8)
    img = ds.render(ds.Scene(g, ds.PointLight(position=(0, 0, 1)), ds.Material(), cam,
                             lights_in="world"))
    same = ds.render(ds.Scene(g, ds.PointLight(position=(0, 0, 1)), ds.Material()))
    np.testing.assert_array_equal(np.asarray(img), np.asarray(same))


def test_rasterize_once_then_shade_under_jit_and_grad():
    scene = _scene(shading="phong")
    frags = ds.rasterize_scene(scene)
    shade_only = eqx.filter_jit(lambda s: ds.render(s, fragments=frags))
    np.testing.assert_allclose(np.asarray(shade_only(scene)), np.asarray(ds.render(scene)),
                               rtol=0, atol=1e-12)

    def loss(s):
        return jnp.sum(ds.render(s, fragments=frags)[..., :3] ** 2)

    g = eqx.filter_grad(loss)(scene)
    # d/d kd against float64 central differences
    eps = 1e-6
    for c in range(3):
        e = jnp.zeros(3).at[c].set(eps)
        up = eqx.tree_at(lambda s: s.material.diffuse, scene, scene.material.diffuse + e)
        dn = eqx.tree_at(lambda s: s.material.diffuse, scene, scene.material.diffuse - e)
        fd = (loss(up) - loss(dn)) / (2 * eps)
        assert float(g.material.diffuse[c]) == pytest.approx(float(fd), rel=1e-6)


def test_changes_coverage():
    scene = _scene()
    assert not changes_coverage(scene, lambda s: (s.material.diffuse, s.lights[0].position))
    assert not changes_coverage(scene, lambda s: s.background)
    assert changes_coverage(scene, lambda s: s.geometry.vertices)
    assert changes_coverage(scene, lambda s: (s.material.diffuse, s.camera.model_view))


def test_replace_and_options():
    scene = _scene()
    phong = scene.replace(shading="phong", material=ds.Material(diffuse=0.3))
    assert phong.options.shading == "phong" and scene.options.shading == "gouraud"
    np.testing.assert_allclose(np.asarray(phong.material.diffuse), 0.3)
    opts = ds.RenderOptions(shading="flat", two_sided=True)
    assert ds.Scene(scene.geometry, scene.lights, scene.material, scene.camera,
                    options=opts).options == opts


@pytest.mark.parametrize("call, name", [
    (lambda: ds.Camera.look_at((0, 0, 3), width=0), "width"),
    (lambda: ds.Camera.look_at((0, 0, 3), fov_y=180.0), "fov_y"),
    (lambda: ds.Camera.look_at((0, 0, 3), near=0.0), "near"),
    (lambda: ds.Camera(np.eye(3), np.eye(4), 8, 8), "model_view"),
    (lambda: ds.Camera.orthographic(left=1.0, right=1.0), "left"),
    (lambda: ds.Scene(ds.tetra_sphere(1), [], ds.Material()), "camera"),
    (lambda: ds.Scene("mesh", [], ds.Material(), None), "geometry"),
    (lambda: _scene(shading="smooth"), "shading"),
    (lambda: _scene(local_viewer="yes"), "local_viewer"),
    (lambda: _scene(shadng="flat"), "shadng"),
    (lambda: _scene(background=(0, 0, 0)), "background"),
    (lambda: _scene(global_ambient=-1.0), "global_ambient"),
    (lambda: ds.render(ds.tetra_sphere(1), [], ds.Material()), "model_view"),
])
def test_bad_arguments_name_the_culprit(call, name):
    with pytest.raises((TypeError, ValueError), match=name):
        call()
