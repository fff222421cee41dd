"""Poses and scenes of several objects: `Transform` against closed forms (Rodrigues' rotation,
scipy's `Rotation.from_rotvec`, OpenGL's matrix-stack order), its derivatives against float64
finite differences and the closed-form derivative at zero rotation; multi-object scenes against
one-object renders of each object alone; look-at camera leaves; `laplacian` against hand
computed values."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import diffshade as ds
from diffshade.raster.scene import changes_coverage, rasterize_scene

DEG = math.pi / 180.0


def _skew(v):
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _rodrigues(axis, degrees):
    """Rodrigues' formula for a unit axis: cos t I + sin t [k]x + (1 - cos t) k k^T."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    t = degrees * DEG
    return math.cos(t) * np.eye(3) + math.sin(t) * _skew(k) + (1 - math.cos(t)) * np.outer(k, k)


# ----------------------------------------------------------------------------------------------
# Transform: closed forms


@pytest.mark.parametrize(("rotation", "x", "expected"), [
    ((0.0, 0.0, 90.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),      # about z: x -> y
    ((90.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),      # about x: y -> z
    ((0.0, 90.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),      # about y: z -> x
    ((0.0, 0.0, 180.0), (1.0, 2.0, 3.0), (-1.0, -2.0, 3.0)),   # half turn about z
    ((0.0, 0.0, -90.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),    # clockwise: x -> -y
])
def test_axis_rotations_map_axes_by_the_right_hand_rule(rotation, x, expected):
    # reference: the right-hand rule (counter-clockwise seen from the tip of the axis)
    got = ds.Transform(rotation=rotation).apply(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-15)


@pytest.mark.parametrize(("axis", "degrees"), [((0, 0, 1), 90.0), ((1, 0, 0), 33.0),
                                               ((1, 2, 3), 123.4), ((-1, 0.5, 2), 359.0),
                                               ((0.3, -0.2, 0.9), 2.0),     # series branch
                                               ((1, 1, 1), 720.0 + 40.0)])
def test_rotation_matrix_is_rodrigues_and_scipy(axis, degrees):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    r = np.asarray(ds.Transform(rotation=k * degrees).rotation_matrix())
    np.testing.assert_allclose(r, _rodrigues(axis, degrees), atol=1e-14)
    # reference: scipy's rotation vectors (the convention the docstring names)
    np.testing.assert_allclose(r, Rotation.from_rotvec(k * degrees, degrees=True).as_matrix(),
                               atol=1e-14)


def test_order_is_scale_then_rotate_then_translate_as_the_opengl_matrix_stack():
    # closed form: 2 * (1, 0, 0) rotated 90 deg about z is (0, 2, 0), plus (1, 0, 0).
    # (translate before rotating would give (0, 3, 0); scaling last (2, 4, 0))
    pose = ds.Transform(translation=(1.0, 0.0, 0.0), rotation=(0.0, 0.0, 90.0), scale=2.0)
    np.testing.assert_allclose(np.asarray(pose.apply(jnp.array([1.0, 0.0, 0.0]))),
                               [1.0, 2.0, 0.0], atol=1e-15)
    # reference: glTranslate(t); glRotate(angle, axis); glScale(s) multiplied onto the stack
    t, axis, angle, s = np.array([0.5, -1.0, 2.0]), np.array([1.0, 2.0, -0.5]), 71.0, 0.7
    k = axis / np.linalg.norm(axis)
    pose = ds.Transform(translation=t, rotation=k * angle, scale=s)
    stack = np.eye(4)
    stack[:3, 3] = t
    rot = np.eye(4)
    rot[:3, :3] = _rodrigues(axis, angle)
    stack = stack @ rot @ np.diag([s, s, s, 1.0])
    np.testing.assert_allclose(np.asarray(pose.matrix()), stack, atol=1e-14)
    p = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(np.asarray(pose.apply(p)), p @ stack[:3, :3].T + t, atol=1e-14)
    # normals: rotated only (a positive uniform scale keeps directions and lengths)
    np.testing.assert_allclose(np.asarray(pose.apply_normals(p)), p @ _rodrigues(axis, angle).T,
                               atol=1e-14)


# ----------------------------------------------------------------------------------------------
# Transform: derivatives


def _posed(rotation, p):
    return eqx.tree_at(lambda t: t.rotation, ds.Transform(), rotation).apply(p)


def _central_difference(f, x, h):
    x = np.asarray(x, np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        e = e.reshape(x.shape)
        cols.append((np.asarray(f(jnp.asarray(x + e))) - np.asarray(f(jnp.asarray(x - e))))
                    / (2 * h))
    return np.stack(cols, -1)


def test_jacobian_at_zero_rotation_is_finite_and_the_cross_product():
    p = jnp.array([0.3, -1.2, 2.0])
    f = lambda r: _posed(r, p)
    zero = jnp.zeros(3)
    fwd = np.asarray(jax.jacfwd(f)(zero))
    rev = np.asarray(jax.jacrev(f)(zero))
    # closed form: R(w) p = p + w x p + O(w^2), w in radians: d/dr = -[p]x * pi / 180
    expected = -_skew(np.asarray(p)) * DEG
    np.testing.assert_allclose(fwd, expected, atol=1e-15)
    np.testing.assert_allclose(rev, expected, atol=1e-15)
    # reference: float64 central differences (across the series / exact switch at 5.7 deg)
    np.testing.assert_allclose(fwd, _central_difference(f, np.zeros(3), 1e-4), atol=1e-10)
    # jax.grad of a scalar and the second derivatives are finite at zero too
    g = jax.grad(lambda r: jnp.sum(f(r) ** 2) + f(r)[0])(zero)
    np.testing.assert_allclose(np.asarray(g), expected[0], atol=1e-15)   # |R p|^2 is constant
    hess = np.asarray(jax.hessian(lambda r: f(r)[1])(zero))
    assert np.isfinite(hess).all()
    # second order of R p at 0: (1/2) [w]x^2 p, so d2/dr_i dr_j of (R p)_1 is its Hessian
    fd_h = _central_difference(lambda r: jax.grad(lambda q: f(q)[1])(r), np.zeros(3), 1e-4)
    np.testing.assert_allclose(hess, fd_h, atol=1e-9)


def test_gradients_of_a_pose_match_finite_differences_away_from_zero():
    p = jnp.array([[0.3, -1.2, 2.0], [1.0, 0.5, -0.2]])

    def f(x):               # x = (translation, rotation, scale): every leaf at once
        pose = ds.Transform(translation=x[:3], rotation=x[3:6], scale=x[6])
        return pose.apply(p).ravel()

    x0 = np.array([0.1, 0.2, -0.3, 40.0, -25.0, 10.0, 1.3])
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(jnp.asarray(x0))),
                               _central_difference(f, x0, 1e-5), atol=1e-8)


@given(st.lists(st.one_of(st.floats(-720.0, 720.0), st.sampled_from([0.0, 1e-300, -1e-12, 1e-7]),
                          st.floats(-6.0, 6.0)), min_size=3, max_size=3))
def test_rotation_is_orthonormal_with_det_one_and_finite_gradients(rotation):
    w = jnp.asarray(rotation, jnp.float64)
    r = np.asarray(ds.geometry.rotation_matrix(w))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-13)
    assert abs(np.linalg.det(r) - 1.0) < 1e-13
    # reference: scipy
    np.testing.assert_allclose(r, Rotation.from_rotvec(np.asarray(rotation),
                                                       degrees=True).as_matrix(), atol=1e-13)
    jac = np.asarray(jax.jacfwd(ds.geometry.rotation_matrix)(w))
    assert np.isfinite(jac).all()
    assert np.isfinite(np.asarray(jax.grad(lambda v: ds.geometry.rotation_matrix(v)[0, 1])(w))).all()


def test_rotation_is_smooth_across_the_series_switch():
    # the series take over below |w| = 0.1 rad (5.73 deg): value and derivative on both sides
    # agree with scipy and with central differences to float64 rounding
    k = np.array([0.6, -0.8, 0.0])
    for deg in (0.1 / DEG - 1e-9, 0.1 / DEG + 1e-9):
        w = k * deg
        np.testing.assert_allclose(np.asarray(ds.geometry.rotation_matrix(jnp.asarray(w))),
                                   Rotation.from_rotvec(w, degrees=True).as_matrix(), atol=1e-15)
        f = lambda v: ds.geometry.rotation_matrix(v).ravel()
        np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(jnp.asarray(w))),
                                   _central_difference(f, w, 1e-4), atol=1e-10)


# ----------------------------------------------------------------------------------------------
# Transform: domains


@pytest.mark.parametrize(("kwargs", "named"), [
    (dict(scale=0.0), "`scale`"), (dict(scale=-1.0), "`scale`"),
    (dict(scale=float("nan")), "`scale`"), (dict(scale=(1.0, 1.0, 1.0)), "`scale`"),
    (dict(translation=(0.0, float("inf"), 0.0)), "`translation`"),
    (dict(rotation=(0.0, float("nan"), 0.0)), "`rotation`"),
    (dict(rotation=(0.0, 1.0)), "`rotation`"),
])
def test_bad_transforms_are_refused_naming_the_argument(kwargs, named):
    with pytest.raises(ValueError, match=named):
        ds.Transform(**kwargs)


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_a_bad_scale_set_later_is_refused_naming_the_leaf(value):
    scene = _scene(_ball(0.0, 0.0, 0.0, 0.5), transform=ds.Transform(scale=1.0))
    bad = eqx.tree_at(lambda s: s.objects[0].transform.scale, scene, jnp.asarray(value))
    with pytest.raises(ValueError, match=r"`transform\.scale` must be"):
        ds.render(bad)                      # eager check of every leaf
    two = ds.Scene([ds.Object(_ball(0, 0, 0, 0.5), RED), bad.objects[0]], [LIGHT], camera=CAMERA)
    with pytest.raises(ValueError, match=r"`objects\[1\]\.transform\.scale` must be"):
        ds.render(two)
    # under jit: the run-time checks of check_params
    with pytest.raises(Exception, match=r"transform\.scale"):
        jax.block_until_ready(jax.jit(ds.check_params)(bad))


# ----------------------------------------------------------------------------------------------
# Scenes of several objects

LIGHT = ds.PointLight(position=(1.0, 2.0, 3.0), ambient=0.1)
RED = ds.Material(diffuse=(0.8, 0.1, 0.1), specular=0.4, shininess=10.0)
GREEN = ds.Material(diffuse=(0.1, 0.7, 0.2), specular=0.2, shininess=30.0)
CAMERA = ds.Camera.look_at((0.0, 0.0, 4.0), width=40, height=32)


def _ball(x, y, z, r):
    return ds.icosphere(2, radius=r, center=(x, y, z))


def _scene(mesh, material=RED, **kw):
    return ds.Scene(mesh, [LIGHT], material, CAMERA, shading="phong", **kw)


def _alone(obj):
    return np.asarray(ds.render(_scene(obj.geometry, obj.material, transform=obj.transform)))


@pytest.mark.parametrize("near_first", [True, False])
def test_a_near_object_occludes_a_far_one_and_each_pixel_is_its_object_s(near_first):
    # reference: each object rendered alone (a one-object scene); the near ball (z in
    # [0.2, 1.0]) lies wholly in front of the far one (z in [-2.0, 0.0]), so where both cover a
    # pixel the near one's colour must show, whatever the order of the list
    near = ds.Object(ds.icosphere(2, radius=0.4), RED,
                     transform=ds.Transform(translation=(0.3, 0.1, 0.6)))
    far = ds.Object(_ball(0.0, 0.0, 0.0, 1.0), GREEN,
                    transform=ds.Transform(translation=(-0.2, 0.0, -1.0), rotation=(10, 20, 30)))
    objs = [near, far] if near_first else [far, near]
    both = np.asarray(ds.render(ds.Scene(objs, [LIGHT], camera=CAMERA, shading="phong")))
    a, b = _alone(near), _alone(far)
    in_a, in_b = a[..., 3] > 0, b[..., 3] > 0
    assert (in_a & in_b).sum() > 50 and (in_b & ~in_a).sum() > 50     # overlap and far-only
    np.testing.assert_array_equal(both[in_a], a[in_a])                 # near wins
    np.testing.assert_array_equal(both[in_b & ~in_a], b[in_b & ~in_a])
    np.testing.assert_array_equal(both[~in_a & ~in_b], 0.0)            # background
    # one material per object: the red object's pixels are redder than the green one's
    assert both[in_a][:, 0].mean() > both[in_b & ~in_a][:, 0].mean()


def test_one_object_form_and_objects_form_give_the_same_image_bit_for_bit():
    mesh = ds.icosphere(2)
    pose = ds.Transform(translation=(0.1, -0.2, 0.3), rotation=(15.0, -5.0, 40.0), scale=0.8)
    back = ds.Material(diffuse=0.3)
    for transform in (None, pose):
        one = ds.Scene(mesh, [LIGHT], RED, CAMERA, transform=transform, back_material=back,
                       two_sided=True)
        objs = ds.Scene([ds.Object(mesh, RED, transform=transform, back_material=back)], [LIGHT],
                        camera=CAMERA, two_sided=True)
        assert jax.tree_util.tree_structure(one) == jax.tree_util.tree_structure(objs)
        np.testing.assert_array_equal(np.asarray(ds.render(one)), np.asarray(ds.render(objs)))
        assert one.material is one.objects[0].material and one.transform is one.objects[0].transform


def test_a_pose_renders_as_the_opengl_model_view_stack():
    # reference: OpenGL's matrix stack: drawing the object-space mesh with
    # model_view = view @ translate(t) @ rotate(angle, axis) @ scale(s) (glTranslate, glRotate,
    # glScale) puts every vertex where the pose puts it; lights in eye space, so the shading of
    # each covered pixel agrees (normals: the normal matrix of a uniform scale, renormalized)
    mesh = ds.icosphere(2, radius=0.7)
    axis, angle = np.array([1.0, -2.0, 0.5]), 35.0
    t, s = (0.2, -0.1, 0.4), 1.3
    pose = ds.Transform(translation=t, rotation=axis / np.linalg.norm(axis) * angle, scale=s)
    posed = np.asarray(ds.render(_scene(mesh, transform=pose)))
    stack = CAMERA.model_view @ ds.translate(t) @ ds.rotate(angle, axis) @ ds.scale(s)
    cam = ds.Camera(stack, CAMERA.projection, CAMERA.width, CAMERA.height)
    gl = np.asarray(ds.render(ds.Scene(mesh, [LIGHT], RED, cam, shading="phong")))
    same = (posed[..., 3] > 0) == (gl[..., 3] > 0)
    assert same.mean() > 0.99 and (gl[..., 3] > 0).sum() > 200   # edge pixels may round apart
    both = (posed[..., 3] > 0) & (gl[..., 3] > 0)
    np.testing.assert_allclose(posed[both], gl[both], atol=1e-9)


def test_tiles_and_replace_keep_objects_and_poses():
    # reference: the whole-frame render of the same scene (render_tiled promises bit-identity)
    near = ds.Object(ds.icosphere(2, radius=0.4), RED,
                     transform=ds.Transform(translation=(0.3, 0.1, 0.6), rotation=(0, 30, 0)))
    far = ds.Object(_ball(0.0, 0.0, 0.0, 1.0), GREEN,
                    transform=ds.Transform(translation=(-0.2, 0.0, -1.0)))
    scene = ds.Scene([far, near], [LIGHT], camera=CAMERA, shading="phong")
    whole = np.asarray(ds.render(scene))
    np.testing.assert_array_equal(np.asarray(ds.render(scene, tile=16)), whole)
    one = _scene(near.geometry, transform=near.transform)
    again = one.replace(material=GREEN)
    assert again.transform is one.transform and again.material is GREEN
    np.testing.assert_array_equal(np.asarray(ds.render(again.replace(material=RED))),
                                  np.asarray(ds.render(one)))


def test_a_gbuffer_object_takes_no_pose_and_no_company():
    g = ds.sphere_gbuffer(width=8, height=8)
    with pytest.raises(ValueError, match="`transform`"):
        ds.Object(g, RED, transform=ds.Transform())
    with pytest.raises(TypeError, match=r"objects\[1\]"):
        ds.Scene([ds.Object(_ball(0, 0, 0, 1), RED), ds.Object(g, RED)], [LIGHT], camera=CAMERA)
    with pytest.raises(TypeError, match="`material`"):
        ds.Scene([ds.Object(_ball(0, 0, 0, 1), RED)], [LIGHT], RED, CAMERA)


def test_scene_mesh_holds_every_posed_object_and_their_face_owners():
    a, b = ds.icosphere(1), ds.cube()
    pose = ds.Transform(translation=(1.0, 2.0, 3.0), rotation=(0.0, 0.0, 90.0), scale=2.0)
    scene = ds.Scene([ds.Object(a, RED), ds.Object(b, GREEN, transform=pose)], [LIGHT],
                     camera=CAMERA)
    mesh, owner = ds.scene_mesh(scene)
    assert mesh.n_faces == a.n_faces + b.n_faces
    np.testing.assert_array_equal(np.asarray(owner), [0] * a.n_faces + [1] * b.n_faces)
    # closed form of the pose (2 R_z(90) p + t) on object 1's vertices
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(np.asarray(mesh.vertices[a.n_vertices:]),
                               2 * np.asarray(b.vertices) @ rz.T + [1.0, 2.0, 3.0], atol=1e-14)
    np.testing.assert_array_equal(np.asarray(mesh.faces[a.n_faces:]),
                                  np.asarray(b.faces) + a.n_vertices)
    with pytest.raises(AttributeError, match=r"objects\[i\]\.material"):
        _ = scene.material


def _fd_at_fixed_coverage(scene, select, frags, h=1e-6):
    """jax.grad of the image sum w.r.t. the leaf `select` picks, and its float64 central
    difference, both at the coverage `frags` (silhouettes give no gradient here)."""
    def f(x):
        return jnp.sum(ds.render(eqx.tree_at(select, scene, x), fragments=frags)[..., :3])

    x0 = select(scene)
    grad = np.asarray(jax.grad(f)(x0)).ravel()
    fd = _central_difference(f, np.asarray(x0), h).ravel()
    return grad, fd


def test_pose_and_eye_gradients_are_finite_and_match_finite_differences():
    near = ds.Object(ds.icosphere(2, radius=0.4), RED,
                     transform=ds.Transform(translation=(0.3, 0.1, 0.6)))
    far = ds.Object(_ball(0.0, 0.0, 0.0, 1.0), GREEN, transform=ds.Transform(
        translation=(-0.2, 0.0, -1.0)))
    scene = ds.Scene([near, far], [LIGHT], camera=CAMERA, shading="phong", lights_in="world")
    frags = rasterize_scene(scene)
    for select in (lambda s: s.objects[0].transform.translation,
                   lambda s: s.objects[1].transform.rotation,     # at zero rotation
                   lambda s: s.objects[1].transform.scale,
                   lambda s: s.camera.eye):
        assert changes_coverage(scene, select)
        grad, fd = _fd_at_fixed_coverage(scene, select, frags)
        assert np.isfinite(grad).all() and np.abs(grad).max() > 1e-3
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


@pytest.mark.filterwarnings("ignore:fit. did not converge:RuntimeWarning")
def test_a_pose_is_a_fit_parameter():
    # a fit of a translation from a rendered target: without edge gradients it may converge
    # poorly, so this checks that it runs and returns finite values, in both scene forms
    mesh = ds.icosphere(2, radius=0.8)
    cam = ds.Camera.look_at((0.0, 0.0, 4.0), width=20, height=16)
    true = ds.Scene(mesh, [LIGHT], RED, cam, shading="phong", lights_in="world",
                    transform=ds.Transform(translation=(0.05, -0.03, 0.1)))
    target = np.asarray(ds.render(true))[..., :3]
    for start in (true.replace(transform=ds.Transform()),
                  ds.Scene([ds.Object(mesh, RED), ds.Object(_ball(0, 0, -3, 0.5), GREEN)],
                           [LIGHT], camera=cam, shading="phong", lights_in="world")):
        res = ds.fit(start, target, free=lambda s: (s.objects[0].transform.translation,
                                                    s.objects[0].transform.scale),
                     max_steps=4, progress=False)
        assert np.isfinite(np.asarray(res.params.objects[0].transform.translation)).all()
        assert float(res.params.objects[0].transform.scale) > 0      # its domain
        assert np.isfinite(float(res.loss))
        ((name, domain),) = ds.fitting.free_leaf_domains(
            start, lambda s: s.objects[0].transform.scale)
        assert name.endswith("transform.scale") and domain == "scale"


# ----------------------------------------------------------------------------------------------
# Look-at camera leaves


def test_look_at_leaves_drive_the_view():
    cam = ds.Camera.look_at((0.5, 1.0, 3.0), (0.0, 0.2, 0.0), (0.0, 1.0, 0.0), width=8, height=8)
    assert cam.view_matrix is cam.model_view               # construction values: the same matrix
    moved = eqx.tree_at(lambda c: c.eye, cam, jnp.array([1.0, 0.0, 2.0]))
    # reference: gluLookAt's matrix, written out (s = f x up, u = s x f)
    e, c, up = np.array([1.0, 0.0, 2.0]), np.array([0.0, 0.2, 0.0]), np.array([0.0, 1.0, 0.0])
    f = (c - e) / np.linalg.norm(c - e)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ e
    np.testing.assert_allclose(np.asarray(moved.view_matrix), m, atol=1e-14)
    assert np.allclose(np.asarray(moved.refreshed().model_view), m, atol=1e-14)


@pytest.mark.filterwarnings("ignore:fit. did not converge:RuntimeWarning")
def test_free_eye_in_fit():
    mesh = ds.icosphere(2, radius=0.8)
    cam = ds.Camera.look_at((0.0, 0.0, 4.0), width=20, height=16)
    scene = ds.Scene(mesh, [LIGHT], RED, cam, shading="phong", lights_in="world")
    target = np.asarray(ds.render(scene.replace(
        camera=ds.Camera.look_at((0.05, 0.0, 4.0), width=20, height=16))))[..., :3]
    res = ds.fit(scene, target, free=lambda s: s.camera.eye, max_steps=4, progress=False)
    eye = np.asarray(res.params.camera.eye)
    assert np.isfinite(eye).all() and np.isfinite(float(res.loss))
    # the fitted camera's matrix is rebuilt from its eye
    np.testing.assert_allclose(np.asarray(res.params.camera.model_view),
                               np.asarray(ds.transforms.look_at(eye, (0, 0, 0), (0, 1, 0))),
                               atol=1e-12)
    with pytest.raises(ValueError, match="`eye`"):
        ds.fit(scene, target, free=lambda s: s.camera.model_view, max_steps=2, progress=False)


@pytest.mark.parametrize(("kwargs", "named"), [
    (dict(eye=(0.0, 0.0, 0.0)), "`eye`"),                                 # eye == target
    (dict(eye=(0.0, 0.0, 3.0), up=(0.0, 0.0, 1.0)), "`up`"),              # up parallel to view
    (dict(eye=(0.0, 0.0, 3.0), up=(0.0, 0.0, 0.0)), "`up`"),
    (dict(eye=(0.0, 3.0)), "`eye`"),
    (dict(eye=(0.0, 0.0, 3.0), target=(0.0, float("nan"), 0.0)), "`target`"),
])
def test_look_at_errors_name_eye_target_up(kwargs, named):
    with pytest.raises(ValueError, match=named):
        ds.Camera.look_at(**kwargs)


def test_look_at_leaves_set_later_are_checked_by_name():
    cam = ds.Camera.look_at((0.0, 0.0, 3.0), width=8, height=8)
    with pytest.raises(ValueError, match="`up`"):
        _ = eqx.tree_at(lambda c: c.up, cam, jnp.array([0.0, 0.0, 2.0])).view_matrix
    with pytest.raises(ValueError, match="`eye`, `target` and `up`"):
        ds.Camera(cam.model_view, cam.projection, 8, 8, eye=(0.0, 0.0, 3.0))


# ----------------------------------------------------------------------------------------------
# laplacian


def _grid():
    """A flat 3 x 3 grid of vertices (z = 0) in 8 triangles, all diagonals the same way."""
    v = np.array([[x, y, 0.0] for y in range(3) for x in range(3)])
    f = []
    for r in range(2):
        for c in range(2):
            i = 3 * r + c
            f += [[i, i + 1, i + 4], [i, i + 4, i + 3]]
    return v, np.array(f)


def test_laplacian_of_a_flat_grid_and_of_a_lifted_vertex():
    v, f = _grid()
    lap = np.asarray(ds.laplacian(ds.Mesh(v, f)))
    np.testing.assert_allclose(lap[4], 0.0, atol=1e-15)          # interior: neighbours' mean
    # corner 0: neighbours 1, 3, 4 (edges 0-1, 0-4, 0-3), mean (1/3, 1/3... ) by hand
    np.testing.assert_allclose(lap[0], [0.0, 0.0, 0.0] - np.array([2.0, 2.0, 0.0]) / 3, atol=1e-15)
    # lift the centre by h: its Laplacian is (0, 0, h); a neighbour j of degree d_j gets -h/d_j
    h = 0.7
    lifted = v.copy()
    lifted[4, 2] = h
    lap2 = np.asarray(ds.laplacian(ds.Mesh(lifted, f)))
    np.testing.assert_allclose(lap2[4], [0.0, 0.0, h], atol=1e-15)
    # by hand (diagonals 0-4, 1-5, 3-7, 4-8): corners 0 and 8 have degree 3 and neighbour 4;
    # edge midpoints 1, 3, 5, 7 degree 4; corners 2 and 6 (neighbours 1, 5 / 3, 7) miss 4
    np.testing.assert_allclose(lap2[:, 2] - lap[:, 2],
                               [-h / 3, -h / 4, 0.0, -h / 4, h, -h / 4, 0.0, -h / 4, -h / 3],
                               atol=1e-15)


def test_laplacian_counts_a_shared_edge_once_and_is_linear():
    # two triangles sharing edge 0-2, an isolated vertex 4 and a degenerate face (3, 3, 1)
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.5], [0.0, 1.0, 0.0],
                  [5.0, 5.0, 5.0]])
    f = np.array([[0, 1, 2], [0, 2, 3], [3, 3, 1]])
    lap = np.asarray(ds.laplacian(ds.Mesh(v, f)))
    # by hand: 0 ~ {1, 2, 3}; 1 ~ {0, 2, 3}; 2 ~ {0, 1, 3}; 3 ~ {0, 2, 1}; 4 ~ {}
    nb = {0: [1, 2, 3], 1: [0, 2, 3], 2: [0, 1, 3], 3: [0, 1, 2]}
    for i, js in nb.items():
        np.testing.assert_allclose(lap[i], v[i] - v[js].mean(0), atol=1e-15)
    np.testing.assert_array_equal(lap[4], 0.0)
    # linear in the vertices: its Jacobian is the matrix I - A / deg, under jit too
    jac = np.asarray(jax.jit(jax.jacfwd(lambda x: ds.laplacian(ds.Mesh(x, f))[:, 0]))(
        jnp.asarray(v)))[:, :, 0]
    ref = np.eye(5)
    for i, js in nb.items():
        ref[i, js] -= 1.0 / len(js)
    ref[4, 4] = 0.0
    np.testing.assert_allclose(jac, ref, atol=1e-15)
