"""Property tests: values and gradients of shade() are finite everywhere in the parameter domain.

Each example builds 32 surface points, many of them at the degenerate places of the equation:
n.l = 0, n.h = 0, a zero normal, a point exactly at a light's position, a point on the spotlight's
cone edge, shininess and exponent 0, cutoff 0, 90 and 180, hard and soft spot edges.
The reference property is mathematical: the derivative exists (or a one-sided one does) at every
such place, so no NaN or inf may appear.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import diffshade as ds

N_POINTS = 32
unit = st.floats(-1.0, 1.0, allow_nan=False)
vec = st.tuples(unit, unit, unit)
pos = st.floats(0.0, 2.0, allow_nan=False)
colour = st.tuples(pos, pos, pos)


def _normalized(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.array([0.0, 0.0, 1.0])


@st.composite
def scenes(draw):
    point_pos = np.array(draw(vec)) * 2
    spot_pos = np.array(draw(vec)) * 2
    spot_axis = _normalized(draw(vec))
    sun_dir = _normalized(draw(vec))
    lights = [
        ds.PointLight(position=point_pos, ambient=draw(colour), diffuse=draw(colour),
                      specular=draw(colour),
                      attenuation=(draw(st.sampled_from([0.0, 0.5, 1.0])) + 1e-3, draw(pos),
                                   draw(pos))),
        ds.SpotLight(position=spot_pos, direction=spot_axis,
                     cutoff=draw(st.sampled_from([0.0, 10.0, 45.0, 90.0, 180.0])),
                     exponent=draw(st.sampled_from([0.0, 0.5, 3.0, 64.0])),
                     softness=draw(st.sampled_from([0.0, 0.0, 5.0])), ambient=draw(colour),
                     diffuse=draw(colour), specular=draw(colour), attenuation=(1.0, draw(pos), 0.0)),
        ds.DirectionalLight(direction=sun_dir, ambient=draw(colour), diffuse=draw(colour),
                            specular=draw(colour)),
    ]
    material = ds.Material(ambient=draw(colour), diffuse=draw(colour), specular=draw(colour),
                           emission=draw(colour),
                           shininess=draw(st.sampled_from([0.0, 0.3, 1.0, 20.0, 500.0])))
    points, normals = [], []
    for _ in range(N_POINTS):
        kind = draw(st.integers(0, 6))
        p = np.array(draw(vec))
        n = np.array(draw(vec))
        r = np.array(draw(vec)) + np.array([0.3, -0.2, 0.1])
        if kind == 1:  # n.l = 0 for the point light
            n = np.cross(point_pos - p, r)
        elif kind == 2:  # the point light (or the spot light) sits on the surface point
            p = point_pos.copy() if draw(st.booleans()) else spot_pos.copy()
        elif kind == 3:  # zero-length normal
            n = np.zeros(3)
        elif kind == 4:  # n.h = 0 for the directional light and the infinite viewer
            n = np.cross(_normalized(sun_dir + np.array([0.0, 0.0, 1.0])), r)
        elif kind == 5:  # on the spot cone's edge for cutoff 90 (perpendicular to the axis)
            p = spot_pos + np.cross(spot_axis, r)
        elif kind == 6:  # normal along the light direction: n.l = 1, n.h and v.r at their peak
            n = point_pos - p
        points.append(p)
        normals.append(n)
    return lights, material, np.array(points), np.array(normals)


@functools.partial(jax.jit, static_argnames=("model", "local_viewer", "two_sided"))
def value_and_grads(lights, material, points, normals, *, model, local_viewer, two_sided):
    def f(lights, material, points, normals):
        c = ds.shade(points, normals, lights, material, model=model, local_viewer=local_viewer,
                     two_sided=two_sided, eye=jnp.array([0.1, -0.2, 0.3]))
        return jnp.sum(c), c

    (_, c), grads = jax.value_and_grad(f, argnums=(0, 1, 2, 3), has_aux=True)(
        lights, material, points, normals)
    return c, grads


# Each flag combination costs one compilation (seconds), so three representative ones are drawn.
@pytest.mark.parametrize("model, local_viewer, two_sided",
                         [("blinn", False, False), ("blinn", True, True), ("phong", True, True)])
@settings(max_examples=40)
@given(scene=scenes())
def test_values_and_gradients_are_finite(scene, model, local_viewer, two_sided):
    lights, material, points, normals = scene
    c, grads = value_and_grads(lights, material, jnp.asarray(points), jnp.asarray(normals),
                               model=model, local_viewer=local_viewer, two_sided=two_sided)
    assert bool(jnp.all(jnp.isfinite(c)))
    assert bool(jnp.all(c >= 0))  # every term of the equation is non-negative
    for path, g in jax.tree_util.tree_flatten_with_path(grads)[0]:
        assert bool(jnp.all(jnp.isfinite(g))), jax.tree_util.keystr(path)


@settings(max_examples=60)
# XLA on the CPU flushes subnormal inputs to zero, so x is 0 or a normal float.
@given(st.floats(0.0, 1.0).filter(lambda x: x == 0 or x >= np.finfo(float).tiny),
       st.floats(0.0, 600.0))
def test_safe_pow_is_exact_and_finite(x, s):
    value = float(ds.safe_pow(x, s))
    expected = x**s  # Python's float power: 0.0 ** 0 == 1.0
    # exp(s log x) is accurate to a few ulps of its argument s log x; results below the smallest
    # normal are flushed to zero, hence the absolute slack.
    eps = np.finfo(float).eps
    cond = 1 + abs(s * np.log(x)) if x > 0 else 1
    assert abs(value - expected) <= 4 * eps * cond * abs(expected) + np.finfo(float).tiny
    gx, gs = jax.grad(ds.safe_pow, argnums=(0, 1))(x, s)
    assert np.isfinite(gx) and np.isfinite(gs)
