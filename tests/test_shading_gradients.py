"""Derivatives of shade() (reverse and forward mode) through its kernel.

References: float64 central finite differences of shade itself; JAX's plain autodiff of the
reference implementation (`lighting._shade_reference`: the same equation written with jnp
operations and a lax.scan over lights, no custom derivative), which agrees with the independent
NumPy transcription of OpenGL 2.1 to 1e-12 (tests/test_lighting.py). Every leaf is checked: all
light fields of point, spot (hard and smooth edge) and directional lights, a batched light, every
material field, the global ambient, the eye, points and normals.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from jax.flatten_util import ravel_pytree

import diffshade as ds
from diffshade.shading import kernel, lighting
from diffshade.shading.lighting import _shade_reference
from test_lighting_properties import scenes

N = 12


def scene(rng, *, points=None, normals=None, shininess=12.0):
    """Every light type, a batched light, a smooth and a hard spot edge; N points, some back-facing."""
    lights = [
        ds.PointLight(position=np.array([[1.0, 1.5, 2.0], [-1.0, 0.5, 2.5]]),
                      ambient=rng.uniform(0, 0.2, (2, 3)), diffuse=rng.uniform(0, 1, (2, 3)),
                      specular=rng.uniform(0, 1, (2, 3)), attenuation=(1.0, 0.2, 0.05)),
        ds.SpotLight(position=(-0.5, 0.5, 2.5), direction=(0.2, -0.1, -1.0), cutoff=14.0,
                     exponent=4.0, ambient=0.05, diffuse=(0.5, 0.6, 0.4), specular=0.4,
                     attenuation=(0.8, 0.1, 0.02), softness=8.0),
        ds.SpotLight(position=(0.3, -0.4, 3.0), direction=(0.0, 0.1, -1.0), cutoff=40.0,
                     exponent=1.5, ambient=0.1, diffuse=0.3, specular=0.2),
        ds.DirectionalLight(direction=(0.3, 1.0, 0.8), ambient=0.02, diffuse=(0.3, 0.2, 0.4),
                            specular=(0.2, 0.3, 0.1)),
    ]
    material = ds.Material(ambient=(0.1, 0.2, 0.3), diffuse=(0.6, 0.5, 0.4),
                           specular=(0.3, 0.4, 0.5), emission=(0.01, 0.02, 0.03),
                           shininess=shininess)
    if normals is None:
        theta = rng.uniform(0, 0.8, N)
        phi = rng.uniform(0, 2 * np.pi, N)
        normals = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                            np.cos(theta)], -1) * rng.uniform(0.5, 2.0, (N, 1))
        points = normals * 0.3 + rng.normal(size=(N, 3)) * 0.05
        normals[:3] *= -1  # back faces for two-sided lighting
    return (lights, material, jnp.asarray(points, float), jnp.asarray(normals, float),
            jnp.array([0.1, 0.15, 0.2]), jnp.array([0.05, -0.1, 3.0]))


def weighted(shade_fn, weights, **kw):
    def f(lights, material, points, normals, ga, eye):
        c = shade_fn(points, normals, lights, material, global_ambient=ga, eye=eye, **kw)
        return jnp.sum(weights * c)
    return f


@functools.partial(jax.jit, static_argnames=("model", "local_viewer", "two_sided", "backward"))
def derivatives(params, tangent, weights, *, model, local_viewer, two_sided, backward="autodiff"):
    """Gradient of a weighted sum of shade's colours and its JVP along `tangent`."""
    f = weighted(ds.shade, weights, backward=backward, model=model, local_viewer=local_viewer,
                 two_sided=two_sided)
    return jax.grad(f, tuple(range(len(params))))(*params), jax.jvp(f, params, tangent)[1]


@functools.partial(jax.jit, static_argnames=("model", "local_viewer", "two_sided"))
def reference_gradient(params, weights, *, model, local_viewer, two_sided):
    """The same gradient through the reference; compiled once per option set for both backwards."""
    r = weighted(_shade_reference, weights, model=model, local_viewer=local_viewer,
                 two_sided=two_sided)
    return jax.grad(r, tuple(range(len(params))))(*params)


def assert_trees_close(got, want, rtol=1e-10):
    flat_got = jax.tree_util.tree_flatten_with_path(got)[0]
    flat_want = jax.tree_util.tree_leaves(want)
    assert len(flat_got) == len(flat_want)
    for (path, g), w in zip(flat_got, flat_want, strict=True):
        g, w = np.asarray(g), np.asarray(w)
        assert np.all(np.isfinite(g)), jax.tree_util.keystr(path)
        np.testing.assert_allclose(g, w, rtol=rtol, atol=rtol * (1 + np.abs(w).max()),
                                   err_msg=jax.tree_util.keystr(path))


# Two compilations cover every option value; the finite-difference test adds blinn with the local
# viewer on a two-sided surface, the hypothesis test blinn-infinite and phong-local-two-sided.
# The third runs the kernel's closed-form backward (blinn with it: the padded-blocks test below).
CONFIGS = [dict(model="blinn", local_viewer=False, two_sided=False),
           dict(model="phong", local_viewer=True, two_sided=True),
           dict(model="phong", local_viewer=True, two_sided=True, backward="closed_form")]
IDS = ["blinn-infinite", "phong-local-two-sided", "phong-local-two-sided-closed-form"]


def check_against_reference(params, kw, weights=None):
    weights = jnp.ones((N, 3)) if weights is None else weights
    tangent = jax.tree_util.tree_map(lambda x: jnp.full_like(x, 0.3), params)
    got, jvp_got = derivatives(params, tangent, weights, **kw)
    want = reference_gradient(params, weights, **{k: kw[k] for k in
                                                  ("model", "local_viewer", "two_sided")})
    assert_trees_close(got, want)
    # Forward mode: the JVP along t equals <reference gradient, t>.
    dot = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(want),
                                              jax.tree_util.tree_leaves(tangent), strict=True))
    np.testing.assert_allclose(jvp_got, dot, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("kw", CONFIGS, ids=IDS)
def test_reverse_and_forward_mode_match_autodiff_of_the_reference(kw):
    rng = np.random.default_rng(0)
    params = scene(rng)
    check_against_reference(params, kw, jnp.asarray(rng.uniform(0.5, 1.5, (N, 3))))


@pytest.mark.parametrize("kw", CONFIGS, ids=IDS)
def test_degenerate_points_exactly(kw):
    # Exact zeros, with the lights of scene() (coordinates chosen so that the zeros are exact in
    # floating point, whatever the order of the operations): a point at a point light; a point
    # below it whose normal is perpendicular to l = (0, 0, 1), so n.l = 0 and, for the infinite
    # viewer, n.h = 0; a zero normal; a point on the smooth spot's axis; shininess 0, 1 and 12.
    axis = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
    spot = np.array([-0.5, 0.5, 2.5])
    points = np.array([[1.0, 1.5, 2.0], [1.0, 1.5, 0.0], [0.1, 0.2, 0.3], [1.0, 1.5, 0.0],
                       spot + 2 * axis, [-1.0, 0.5, 2.5]] * 2)
    normals = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                        -axis, [0.0, 0.3, 1.0]] * 2)
    normals[6:] *= -1
    for shininess in (0.0, 1.0, 12.0):
        params = scene(np.random.default_rng(4), points=points, normals=normals,
                       shininess=shininess)
        check_against_reference(params, kw)


def test_gradient_matches_central_differences_for_every_leaf():
    kw = dict(model="blinn", local_viewer=True, two_sided=True)
    rng = np.random.default_rng(1)
    params = scene(rng)
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (N, 3)))
    flat, unravel = ravel_pytree(params)
    f = jax.jit(lambda x: weighted(ds.shade, weights, **kw)(*unravel(x)))
    grad = jax.jit(jax.grad(f))(flat)
    h = 1e-6
    basis = jnp.eye(flat.size)
    fd = jax.vmap(lambda e: (f(flat + h * e) - f(flat - h * e)) / (2 * h))(basis)
    np.testing.assert_allclose(grad, fd, rtol=2e-6, atol=2e-7)
    # Every leaf reaches the colours (no gradient is silently lost) except the opacity and the
    # hard spot edge (lights[2]), whose cutoff and softness have zero derivatives (OpenGL's step).
    named = jax.tree_util.tree_flatten_with_path(unravel(grad))[0]
    for path, g in named:
        name = jax.tree_util.keystr(path)
        if not (name.endswith(".alpha") or name in ("[0][2].cutoff", "[0][2].softness")):
            assert float(jnp.abs(g).max()) > 0, name


def small_scene():
    lights = [ds.PointLight(position=(1.0, 1.5, 2.0), specular=0.6, attenuation=(1.0, 0.2, 0.05)),
              ds.SpotLight(position=(-0.5, 0.5, 2.5), direction=(0.2, -0.1, -1.0), cutoff=30.0,
                           exponent=4.0, softness=8.0)]
    material = ds.Material(ambient=0.1, diffuse=(0.6, 0.5, 0.4), specular=0.4, shininess=12.0)
    points = jnp.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.1], [-0.3, 0.1, 0.2]])
    normals = jnp.array([[0.0, 0.0, 1.0], [0.2, 0.1, 1.0], [-0.3, 0.2, 0.9]])
    return lights, material, points, normals


def _composed(fn):
    """jacfwd, jacrev, vmap of grad over points, and a Hessian of `fn`, in one compilation."""
    # jacfwd is vmap over jvp, jacrev vmap over the pullback.
    loss = lambda m, lg, p: jnp.sum(fn(m, lg, p[None]) ** 2)
    return jax.jit(lambda m, lg, p: (
        jax.jacfwd(fn, (0, 1))(m, lg, p),
        jax.jacrev(fn, (0, 1))(m, lg, p),
        # vmap of grad over points: per-point gradients of the material and the lights.
        jax.vmap(jax.grad(loss, (0, 1)), in_axes=(None, None, 0))(m, lg, p),
        # Second order.
        jax.hessian(lambda m: loss(m, lg, p[:1]))(m)))


COMPOSE_KW = dict(model="blinn", local_viewer=True, eye=(0.0, 0.0, 3.0))


@functools.cache
def composed_reference():
    """The composed transforms of the reference (plain autodiff), computed once for both tests."""
    lights, material, points, normals = small_scene()
    r = lambda m, lg, p: _shade_reference(p, normals[: len(p)], lg, m, **COMPOSE_KW)
    return _composed(r)(material, lights, points)


@pytest.mark.parametrize("backward", ["autodiff", "closed_form"])
def test_jit_vmap_jvp_vjp_compose(backward):
    # Reference: the same transforms of JAX's plain autodiff of the reference form.
    lights, material, points, normals = small_scene()
    f = lambda m, lg, p: ds.shade(p, normals[: len(p)], lg, m, backward=backward, **COMPOSE_KW)
    got = _composed(f)(material, lights, points)
    for g, w in zip(got, composed_reference(), strict=True):
        assert_trees_close(g, w)


@pytest.mark.parametrize("case", ["per-point material", "back material"])
def test_per_point_materials_and_back_materials_are_exact(case):
    # Reference: JAX's plain autodiff of the reference form (lighting._shade_reference).
    lights, material, points, normals = small_scene()
    rng = np.random.default_rng(3)
    kw = dict(model="phong", local_viewer=True, eye=(0.0, 0.0, 3.0), two_sided=True)
    normals = normals.at[0].set(-normals[0])  # a back face
    if case == "per-point material":
        material = ds.Material(ambient=rng.uniform(0, 1, (3, 3)), diffuse=rng.uniform(0, 1, (3, 3)),
                               specular=0.5, shininess=rng.uniform(1, 30, 3))
    else:
        kw["back_material"] = ds.Material(ambient=0.3, diffuse=(0.1, 0.9, 0.2), shininess=3.0)
    back = kw.pop("back_material", None)
    g = lambda fn: jax.grad(lambda lg, m, p, n, b: jnp.sum(fn(p, n, lg, m, back_material=b, **kw)),
                            (0, 1, 2, 3, 4))(lights, material, points, normals, back)
    got, want = g(ds.shade), g(_shade_reference)
    assert_trees_close(got, want)
    if back is not None:
        assert float(jnp.abs(got[4].diffuse).max()) > 0


def test_many_lights_match_the_sum_of_single_light_kernels():
    # More lights of one type than the kernel unrolls go through lax.scan (as the reference form
    # does, so the reference form is no check here). Reference: the kernel one light at a time
    # (a lax.map over the lights); the colours are e + ka ga plus one term per light, so
    # c(L lights) = sum_i c(light i) - (L - 1) (e + ka ga), and so are the gradients.
    _, material, points, normals = small_scene()
    rng = np.random.default_rng(3)
    count = kernel.UNROLL_LIMIT + 2
    lights = lighting._flatten_light(ds.PointLight(position=rng.normal(size=(count, 3)) + 2.0,
                                                   specular=0.5, attenuation=(1.0, 0.1, 0.02)))
    normals = normals.at[0].set(-normals[0])  # a back face
    kw = dict(model="phong", local_viewer=True, eye=(0.0, 0.0, 3.0), two_sided=True,
              global_ambient=0.2)
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (3, 3)))

    def many(lg, m, p, n):
        return jnp.sum(weights * ds.shade(p, n, lg, m, **kw))

    def one_by_one(lg, m, p, n):
        per_light = jax.lax.map(lambda one: ds.shade(p, n, one, m, **kw), lg)
        constant = m.emission + m.ambient * 0.2
        return jnp.sum(weights * (per_light.sum(0) - (count - 1) * constant))

    args = (lights, material, points, normals)
    got = jax.jit(jax.value_and_grad(many, (0, 1, 2, 3)))(*args)
    want = jax.jit(jax.value_and_grad(one_by_one, (0, 1, 2, 3)))(*args)
    assert_trees_close(got, want)


@functools.partial(jax.jit, static_argnames=("model", "local_viewer", "two_sided"))
def per_point_gradients(lights, material, points, normals, *, model, local_viewer, two_sided):
    """Gradients of each point's colour sum (vmap over points): shade and the reference."""
    kw = dict(model=model, local_viewer=local_viewer, two_sided=two_sided, eye=EYE)

    def grads(fn):
        g = lambda lg, m, p, n: jnp.sum(fn(p[None], n[None], lg, m, **kw))
        return jax.vmap(jax.grad(g, (0, 1, 2, 3)), in_axes=(None, None, 0, 0))(
            lights, material, points, normals)

    return grads(ds.shade), grads(_shade_reference)


EYE = jnp.array([0.1, -0.2, 0.3])


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1), 0)


def near_kinks(lights, points, normals, model, local_viewer, two_sided, tol=1e-9):
    """Points within rounding of a place where a derivative jumps or blows up.

    There (n.l = 0, a specular base of 0, cos = 0 or the hard cone edge of a spot, n.v = 0 on a
    two-sided surface) the sign of a rounding error picks the branch, and two compilations of
    the same equation may round differently; elsewhere they must agree to rounding.
    """
    n = _unit(normals)
    v = _unit(np.asarray(EYE) - points) if local_viewer else np.array([0.0, 0.0, 1.0])
    nv = np.sum(n * v, -1)
    near = np.zeros(len(points), bool)
    if two_sided:
        near |= np.abs(nv) < tol
        n = np.where(nv[:, None] < 0, -n, n)
    for light in lights:
        if isinstance(light, ds.DirectionalLight):
            l = _unit(np.asarray(light.direction)) + 0 * points
        else:
            l = _unit(np.asarray(light.position) - points)
        ndl = np.sum(n * l, -1)
        if model == "blinn":
            base = np.sum(n * _unit(l + v), -1)
        else:
            base = 2 * ndl * np.sum(n * v, -1) - np.sum(l * v, -1)
        near |= (np.abs(ndl) < tol) | (np.abs(base) < tol)
        if isinstance(light, ds.SpotLight) and float(light.cutoff) != 180.0:
            c = -np.sum(l * _unit(np.asarray(light.direction)), -1)
            near |= np.abs(c) < tol
            if float(light.softness) == 0.0:
                near |= np.abs(c - np.cos(np.radians(float(light.cutoff)))) < tol
    return near


# Degenerate places drawn by the strategy of test_lighting_properties: n.l = 0, n.h = 0, zero
# normals, a light on the surface, the cone edge, shininess and exponent 0, cutoff 0/90/180.
@pytest.mark.parametrize("model, local_viewer, two_sided",
                         [("blinn", False, False), ("phong", True, True)])
@settings(max_examples=15)
@given(scene=scenes())
def test_gradients_at_degenerate_points_match_the_reference(scene, model, local_viewer,
                                                             two_sided):
    lights, material, points, normals = scene
    got, want = per_point_gradients(lights, material, jnp.asarray(points), jnp.asarray(normals),
                                    model=model, local_viewer=local_viewer, two_sided=two_sided)
    for g in jax.tree_util.tree_leaves(got):
        assert bool(jnp.all(jnp.isfinite(g)))
    keep = ~near_kinks(lights, points, normals, model, local_viewer, two_sided)
    total = lambda tree: jax.tree_util.tree_map(lambda g: np.asarray(g)[keep].sum(0), tree)
    # Exponents up to 500 and attenuation 1/kc = 1000 next to a light amplify rounding: the two
    # compilations differ by up to ~2e-9 relative here (1e-10 in the tests above).
    assert_trees_close(total(got), total(want), rtol=1e-8)


def test_some_leaves_only_and_linear_transpose_of_linearize():
    # Fitting differentiates a few leaves (the rest are constants) and optimistix transposes
    # jax.linearize's function.
    lights, material, points, normals = small_scene()
    rng = np.random.default_rng(5)
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (3, 3)))

    def loss(fn):
        def f(kd, pos):
            m = eqx.tree_at(lambda m: m.diffuse, material, kd)
            lg = [eqx.tree_at(lambda x: x.position, lights[0], pos), lights[1]]
            return jnp.sum(weights * fn(points, normals, lg, m, local_viewer=True))
        return f

    x = (material.diffuse, lights[0].position)
    assert_trees_close(jax.jit(jax.grad(loss(ds.shade), (0, 1)))(*x),
                       jax.grad(loss(_shade_reference), (0, 1))(*x))
    _, lin = jax.linearize(loss(ds.shade), *x)
    got = jax.linear_transpose(lin, *x)(1.0)
    assert_trees_close(got, jax.grad(loss(_shade_reference), (0, 1))(*x))


def test_closed_form_backward_over_padded_blocks_matches_the_reference(monkeypatch):
    # Reference: JAX's plain autodiff of the reference form (lighting._shade_reference). The
    # kernel's closed-form backward runs over blocks of points; a block of 5 splits the 12 points
    # into three blocks, the last one padded. One normal broadcast over all points (its cotangent
    # is a sum over the blocks) and an explicit front_facing mask (blocked like the points).
    monkeypatch.setattr(kernel, "BLOCK", 5)
    rng = np.random.default_rng(6)
    lights, material, points, normals, ga, eye = scene(rng)
    params = (lights, material, points, normals[4], ga, eye)
    kw = dict(model="blinn", local_viewer=True, two_sided=True,
              front_facing=jnp.asarray(rng.uniform(size=N) > 0.3))
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (N, 3)))
    argnums = tuple(range(len(params)))
    got = jax.jit(jax.grad(weighted(ds.shade, weights, backward="closed_form", **kw),
                           argnums))(*params)
    want = jax.grad(weighted(_shade_reference, weights, **kw), argnums)(*params)
    assert_trees_close(got, want)


def test_backward_must_be_a_known_mode():
    lights, material, points, normals = small_scene()
    with pytest.raises(ValueError, match="`backward` must be one of"):
        ds.shade(points, normals, lights, material, backward="fast")


def test_autodiff_over_padded_blocks_matches_the_reference(monkeypatch):
    # Reference: JAX's plain autodiff of the reference form (lighting._shade_reference). The
    # default backward differentiates the forward pass over blocks of points; a block of 5 splits
    # the 12 points into three blocks, the last one padded, with an explicit front_facing mask
    # (blocked like the points). Reverse mode, forward mode and the value.
    monkeypatch.setattr(kernel, "FBLOCK", 5)
    rng = np.random.default_rng(7)
    params = scene(rng)
    kw = dict(model="blinn", local_viewer=True, two_sided=True,
              front_facing=jnp.asarray(rng.uniform(size=N) > 0.3))
    weights = jnp.asarray(rng.uniform(0.5, 1.5, (N, 3)))
    tangent = jax.tree_util.tree_map(lambda x: jnp.full_like(x, 0.3), params)
    argnums = tuple(range(len(params)))
    f = weighted(ds.shade, weights, **kw)
    (value, got), jvp_got = jax.jit(lambda p, t: (jax.value_and_grad(f, argnums)(*p),
                                                  jax.jvp(f, p, t)[1]))(params, tangent)
    r = weighted(_shade_reference, weights, **kw)
    want_value, want = jax.value_and_grad(r, argnums)(*params)
    assert_trees_close(got, want)
    np.testing.assert_allclose(value, want_value, rtol=1e-12)
    dot = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(want),
                                              jax.tree_util.tree_leaves(tangent), strict=True))
    np.testing.assert_allclose(jvp_got, dot, rtol=1e-10, atol=1e-10)
