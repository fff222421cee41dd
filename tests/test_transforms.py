"""Tests of diffshade.transforms against the closed-form OpenGL/GLU matrices (as printed in the
gluPerspective, glOrtho, glFrustum, gluLookAt and glRotate manual pages), geometric identities
(where the frustum corners must land) and jax.scipy.linalg.expm for rotations."""

import math

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffshade import transforms as T


def _ndc(m, p):
    q = np.asarray(m) @ np.append(np.asarray(p, float), 1.0)
    return q[:3] / q[3]


def test_perspective_matches_glu_manual_matrix():
    fovy, aspect, n, f = 60.0, 1.5, 0.5, 20.0
    c = 1 / math.tan(math.radians(fovy) / 2)   # cotangent(fovy / 2), as in the manual page
    ref = np.array([[c / aspect, 0, 0, 0], [0, c, 0, 0],
                    [0, 0, (f + n) / (n - f), 2 * f * n / (n - f)], [0, 0, -1, 0]])
    np.testing.assert_allclose(T.perspective(fovy, aspect, n, f), ref, rtol=1e-14)


def test_perspective_maps_frustum_corners():
    # The top-right corner of the near plane goes to (1, 1, -1); of the far plane to (1, 1, 1).
    fovy, aspect, n, f = 45.0, 2.0, 1.0, 10.0
    P = T.perspective(fovy, aspect, n, f)
    for d, zn in ((n, -1.0), (f, 1.0)):
        t = d * math.tan(math.radians(fovy) / 2)
        np.testing.assert_allclose(_ndc(P, (t * aspect, t, -d)), (1, 1, zn), atol=1e-12)
        np.testing.assert_allclose(_ndc(P, (-t * aspect, -t, -d)), (-1, -1, zn), atol=1e-12)


def test_frustum_corners_and_equivalence_with_perspective():
    l, r, b, t, n, f = -0.3, 0.5, -0.2, 0.4, 0.7, 9.0  # noqa: E741
    F = T.frustum(l, r, b, t, n, f)
    np.testing.assert_allclose(_ndc(F, (l, b, -n)), (-1, -1, -1), atol=1e-12)
    np.testing.assert_allclose(_ndc(F, (r, t, -n)), (1, 1, -1), atol=1e-12)
    np.testing.assert_allclose(_ndc(F, (r * f / n, t * f / n, -f)), (1, 1, 1), atol=1e-12)
    top = 0.5 * math.tan(math.radians(30) / 2)
    np.testing.assert_allclose(T.frustum(-top * 1.2, top * 1.2, -top, top, 0.5, 7.0),
                               T.perspective(30, 1.2, 0.5, 7.0), atol=1e-14)


def test_ortho_matches_gl_manual_matrix_and_corners():
    l, r, b, t, n, f = -2.0, 3.0, -1.0, 4.0, 0.5, 8.0  # noqa: E741
    ref = np.array([[2 / (r - l), 0, 0, -(r + l) / (r - l)],
                    [0, 2 / (t - b), 0, -(t + b) / (t - b)],
                    [0, 0, -2 / (f - n), -(f + n) / (f - n)], [0, 0, 0, 1]])
    np.testing.assert_allclose(T.ortho(l, r, b, t, n, f), ref, rtol=1e-14)
    np.testing.assert_allclose(_ndc(ref, (l, b, -n)), (-1, -1, -1), atol=1e-14)
    np.testing.assert_allclose(_ndc(ref, (r, t, -f)), (1, 1, 1), atol=1e-14)


def test_look_at_matches_glu_construction():
    eye, center = np.array([1.0, 2.0, 3.0]), np.array([-1.0, 0.5, 0.0])
    up = np.array([0.0, 1.0, 0.2])
    # gluLookAt manual: F = center - eye, f = F/|F|, s = f x up', u = s' x f (s' = s / |s|)
    fwd = (center - eye) / np.linalg.norm(center - eye)
    s = np.cross(fwd, up / np.linalg.norm(up))
    s /= np.linalg.norm(s)
    u = np.cross(s, fwd)
    M = np.eye(4)
    M[0, :3], M[1, :3], M[2, :3] = s, u, -fwd
    tr = np.eye(4)
    tr[:3, 3] = -eye
    np.testing.assert_allclose(T.look_at(eye, center, up), M @ tr, atol=1e-14)
    V = np.asarray(T.look_at(eye, center, up))
    np.testing.assert_allclose(_ndc(V, eye), 0, atol=1e-14)
    d = np.linalg.norm(center - eye)
    np.testing.assert_allclose(_ndc(V, center), (0, 0, -d), atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(V[:3, :3]), 1.0, rtol=1e-13)


@settings(max_examples=25)
@given(angle=st.floats(-720, 720), axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(
    lambda a: sum(x * x for x in a) > 1e-2))
def test_rotate_equals_matrix_exponential(angle, axis):
    a = np.asarray(axis) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    ref = np.asarray(jsl.expm(jnp.asarray(K * math.radians(angle))))
    np.testing.assert_allclose(np.asarray(T.rotate(angle, axis))[:3, :3], ref, atol=1e-10)


def test_rotate_right_hand_rule_and_translate_scale():
    np.testing.assert_allclose(_ndc(T.rotate(90, (0, 0, 1)), (1, 0, 0)), (0, 1, 0), atol=1e-15)
    np.testing.assert_allclose(_ndc(T.rotate(90, (1, 0, 0)), (0, 1, 0)), (0, 0, 1), atol=1e-15)
    np.testing.assert_allclose(_ndc(T.translate((1, 2, 3)), (1, 1, 1)), (2, 3, 4))
    np.testing.assert_allclose(_ndc(T.scale((2, 3, 4)), (1, 1, 1)), (2, 3, 4))
    np.testing.assert_allclose(_ndc(T.scale(2.0), (1, 1, 1)), (2, 2, 2))


def test_normal_matrix_under_non_uniform_scale():
    # Tangents transform by M, normals by N = M^-T: N n stays perpendicular to M t1, M t2 and
    # parallel to (M t1) x (M t2).
    M = np.asarray(T.rotate(33, (1, 2, 0.5)) @ T.scale((3.0, 0.5, 1.7)) @ T.translate((1, -2, 4)))
    t1, t2 = np.array([1.0, 1.0, 0.0]), np.array([0.0, 1.0, -2.0])
    n = np.cross(t1, t2)
    N = np.asarray(T.normal_matrix(M))
    m1, m2 = M[:3, :3] @ t1, M[:3, :3] @ t2
    nn = N @ n
    assert abs(nn @ m1) < 1e-12 and abs(nn @ m2) < 1e-12
    ref = np.cross(m1, m2)
    np.testing.assert_allclose(nn / np.linalg.norm(nn), ref / np.linalg.norm(ref), atol=1e-12)
    # the naive upper 3x3 would not be perpendicular
    assert abs((M[:3, :3] @ n) @ m1) > 1e-3


def test_viewport_and_helpers():
    ndc = jnp.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0, 0, 0]])
    w = np.asarray(T.viewport(ndc, 640, 480))
    np.testing.assert_allclose(w, [[0, 0, 0], [640, 480, 1], [320, 240, 0.5]])
    p = T.transform_points(T.translate((1, 0, 0)), jnp.zeros((2, 3)))
    np.testing.assert_allclose(p, [[1, 0, 0, 1]] * 2)
    np.testing.assert_allclose(T.transform_vectors(T.translate((1, 0, 0)), jnp.ones(3)), 1.0)


@pytest.mark.parametrize("call", [
    lambda: T.perspective(0, 1, 0.1, 1), lambda: T.perspective(45, 1, 1.0, 0.5),
    lambda: T.perspective(45, -1, 0.1, 1), lambda: T.ortho(0, 0, 0, 1),
    lambda: T.rotate(10, (0, 0, 0)), lambda: T.translate((1, 2)),
    lambda: T.normal_matrix(np.eye(3)), lambda: T.frustum(0, 1, 0, 1, -1, 2),
])
def test_bad_arguments_raise_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_look_at_without_a_camera_frame_names_the_argument():
    # Reference: gluLookAt needs eye != center and up not parallel to center - eye
    with pytest.raises(ValueError, match="`eye` and `center` must differ"):
        T.look_at((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="`up`.*parallel"):
        T.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 2.0))
    with pytest.raises(ValueError, match="`up` must be a non-zero"):
        T.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert np.all(np.isfinite(np.asarray(T.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0)))))
