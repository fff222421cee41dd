"""Tests of the lighting equation (diffshade.lighting.shade and its pieces).

References: closed forms computed by hand in each test; an independent float64 NumPy transcription
of the OpenGL 2.1 specification (tests/opengl21_numpy.py); central finite differences in float64.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import diffshade as ds
from opengl21_numpy import shade_point

SQ2 = math.sqrt(2.0)


def mat(**kw):
    base = dict(ambient=(0.1, 0.2, 0.3), diffuse=(0.6, 0.5, 0.4), specular=(0.3, 0.4, 0.5),
                emission=(0.01, 0.02, 0.03), shininess=16.0)
    base.update(kw)
    return ds.Material(**base)


# --------------------------------------------------------------------------------------------
# Closed forms


def test_head_on_directional_light_closed_form():
    # n = l = v = +z: n.l = n.h = 1, so c = e + ka ga + ka Ia + kd Id + ks Is.
    m = mat()
    light = ds.DirectionalLight(direction=(0, 0, 1), ambient=0.5, diffuse=(1.0, 0.5, 0.25),
                                specular=2.0)
    c = ds.shade((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), [light], m, global_ambient=0.2)
    ka, kd, ks, e = (np.array(x) for x in [(0.1, 0.2, 0.3), (0.6, 0.5, 0.4), (0.3, 0.4, 0.5),
                                           (0.01, 0.02, 0.03)])
    expected = e + ka * 0.2 + ka * 0.5 + kd * np.array([1.0, 0.5, 0.25]) + ks * 2.0
    np.testing.assert_allclose(c, expected, rtol=1e-14)


@pytest.mark.parametrize("model, spec_cos", [("blinn", math.cos(math.radians(22.5))),
                                             ("phong", math.cos(math.radians(45.0)))])
def test_light_at_45_degrees_closed_form(model, spec_cos):
    # l at 45 deg from n = +z, infinite viewer v = +z: n.l = cos 45; the halfway vector is at
    # 22.5 deg from n (Blinn), the mirror direction r at 45 deg from v (Phong).
    s = 10.0
    m = ds.Material(ambient=0, diffuse=1.0, specular=1.0, shininess=s)
    light = ds.DirectionalLight(direction=(0, 1, 1), diffuse=1.0, specular=1.0)
    c = ds.shade((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), light, m, model=model, global_ambient=0)
    np.testing.assert_allclose(c, [1 / SQ2 + spec_cos**s] * 3, rtol=1e-13)


def test_attenuation_closed_form():
    # Light 2 units along the normal; kc + kl d + kq d^2 = 1 + 0.5*2 + 0.25*4 = 3.
    m = ds.Material(ambient=1.0, diffuse=1.0, specular=0.0)
    light = ds.PointLight(position=(0, 0, 2), ambient=0.3, diffuse=1.0, attenuation=(1, 0.5, 0.25))
    c = ds.shade((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), light, m, global_ambient=0)
    np.testing.assert_allclose(c, [(0.3 + 1.0) / 3.0] * 3, rtol=1e-14)
    np.testing.assert_allclose(ds.attenuation(2.0, (1, 0.5, 0.25)), 1 / 3, rtol=1e-14)


@pytest.mark.parametrize("x, inside", [(0.0, True), (1.0, True), (1.9, True), (2.1, False)])
def test_spot_factor_closed_form(x, inside):
    # Spot at (0, 0, 2) pointing down -z with a 45 deg cutoff: the cone meets z = 0 at |x| = 2.
    e = 3.0
    light = ds.SpotLight(position=(0, 0, 2), direction=(0, 0, -1), cutoff=45.0, exponent=e,
                         ambient=0.5, diffuse=0.0, specular=0.0)
    m = ds.Material(ambient=1.0, diffuse=0.0)
    c = ds.shade((x, 0.0, 0.0), (0.0, 0.0, 1.0), light, m, global_ambient=0)
    cos_angle = 2.0 / math.hypot(x, 2.0)
    expected = 0.5 * cos_angle**e if inside else 0.0  # the spot factor scales the ambient term
    np.testing.assert_allclose(c, [expected] * 3, rtol=1e-14, atol=1e-300)


def test_spot_cutoff_180_means_no_cone():
    light = ds.SpotLight(position=(0, 0, 2), direction=(0, 0, 1), cutoff=180.0, exponent=50.0,
                         ambient=1.0, diffuse=0.0, specular=0.0)
    c = ds.shade((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), light, ds.Material(ambient=1.0), global_ambient=0)
    np.testing.assert_allclose(c, [1.0] * 3)


def test_soft_spot_edge_is_smooth_and_matches_hard_far_from_edge():
    l = jnp.array([[0.0, 0.0, 1.0]])
    axis = jnp.array([0.0, 0.0, -1.0])
    # Far inside the cone the smooth edge changes nothing.
    np.testing.assert_allclose(ds.spot_factor(l, axis, 30.0, 2.0, softness=4.0), 1.0)
    # The band spans [cutoff - softness/2, cutoff + softness/2] in angle (smoothstep in cosine):
    # 1 just inside it, 0 just outside, strictly between inside it.
    def at(deg):
        a = math.radians(deg)
        return float(ds.spot_factor(jnp.array([[-math.sin(a), 0.0, math.cos(a)]]), axis, 30.0,
                                    0.0, softness=4.0)[0])

    assert at(27.99) == 1.0 and at(32.01) == 0.0
    assert 0.4 < at(30.0) < 0.6 and 0.0 < at(31.5) < at(30.0) < at(28.5) < 1.0
    ang = math.radians(30.0)
    l_edge = jnp.array([[-math.sin(ang), 0.0, math.cos(ang)]])
    g = jax.grad(lambda c: ds.spot_factor(l_edge, axis, c, 0.0, softness=4.0)[0])(30.0)
    assert g > 0  # a wider cone lights the point more: a useful gradient for fitting
    g_hard = jax.grad(lambda c: ds.spot_factor(l_edge, axis, c, 0.0, softness=0.0)[0])(30.0)
    assert g_hard == 0.0


def test_shininess_zero_gives_constant_specular_where_lit():
    m = ds.Material(ambient=0, diffuse=0, specular=0.7, shininess=0.0)
    light = ds.DirectionalLight(direction=(1, 0, 0.2), specular=1.0, diffuse=0.0)
    normals = jnp.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])  # lit, and facing away (n.l < 0)
    c = ds.shade(jnp.zeros((2, 3)), normals, light, m, global_ambient=0)
    np.testing.assert_allclose(c, [[0.7] * 3, [0.0] * 3])


def test_two_sided_flips_back_facing_normals():
    m = ds.Material(ambient=0, diffuse=1.0)
    light = ds.DirectionalLight(direction=(0, 0, 1), diffuse=1.0, specular=0.0)
    n_back = (0.0, 0.0, -1.0)
    one = ds.shade((0.0, 0.0, 0.0), n_back, light, m, global_ambient=0)
    two = ds.shade((0.0, 0.0, 0.0), n_back, light, m, global_ambient=0, two_sided=True)
    np.testing.assert_allclose(one, [0.0] * 3)
    np.testing.assert_allclose(two, [1.0] * 3)
    back = ds.Material(ambient=0, diffuse=(0.0, 1.0, 0.0))
    c = ds.shade((0.0, 0.0, 0.0), n_back, light, m, global_ambient=0, two_sided=True,
                 back_material=back)
    np.testing.assert_allclose(c, [0.0, 1.0, 0.0])


def test_from_homogeneous():
    d = ds.from_homogeneous((1.0, 2.0, 3.0, 0.0))
    assert isinstance(d, ds.DirectionalLight)
    np.testing.assert_allclose(d.direction, [1, 2, 3])
    p = ds.from_homogeneous((2.0, 4.0, 6.0, 2.0), attenuation=(1, 1, 0))
    assert isinstance(p, ds.PointLight)
    np.testing.assert_allclose(p.position, [1, 2, 3])
    np.testing.assert_allclose(p.attenuation, [1, 1, 0])


def test_reflect_and_halfway_closed_form():
    l = jnp.array([0.0, 1.0, 1.0]) / SQ2
    n = jnp.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(ds.reflect(l, n), [0.0, -1 / SQ2, 1 / SQ2], atol=1e-15)
    h = ds.halfway(l, n)
    np.testing.assert_allclose(h, [0.0, math.sin(math.radians(22.5)), math.cos(math.radians(22.5))],
                               atol=1e-15)
    np.testing.assert_array_equal(ds.normalize(jnp.zeros(3)), np.zeros(3))


def test_safe_pow_values_and_gradients():
    np.testing.assert_allclose(ds.safe_pow(0.5, 3.0), 0.125)
    assert float(ds.safe_pow(0.0, 0.0)) == 1.0 and float(ds.safe_pow(0.0, 2.0)) == 0.0
    gx, gs = jax.grad(ds.safe_pow, argnums=(0, 1))(0.0, 0.0)
    assert np.isfinite(gx) and np.isfinite(gs)
    gx, gs = jax.grad(ds.safe_pow, argnums=(0, 1))(0.5, 3.0)
    np.testing.assert_allclose([gx, gs], [3 * 0.25, 0.125 * math.log(0.5)], rtol=1e-14)


# --------------------------------------------------------------------------------------------
# Against the independent NumPy transcription of the OpenGL 2.1 equation


def random_scene(rng, n_points):
    points = rng.normal(size=(n_points, 3)) * 0.7
    normals = rng.normal(size=(n_points, 3))
    lights, dicts = [], []

    def col():
        return rng.uniform(0, 1.5, size=3)

    for kind in ("point", "directional", "spot", "spot", "point"):
        amb, dif, spe = col(), col(), col()
        att = rng.uniform(0, 1, size=3) + np.array([0.2, 0, 0])
        if kind == "directional":
            d = rng.normal(size=3)
            lights.append(ds.DirectionalLight(direction=d, ambient=amb, diffuse=dif, specular=spe))
            dicts.append(dict(kind=kind, direction=d, ambient=amb, diffuse=dif, specular=spe))
            continue
        pos = rng.normal(size=3) * 2.0
        if kind == "point":
            lights.append(ds.PointLight(position=pos, ambient=amb, diffuse=dif, specular=spe,
                                        attenuation=att))
            dicts.append(dict(kind=kind, position=pos, ambient=amb, diffuse=dif, specular=spe,
                              attenuation=att))
        else:
            sd = -pos + rng.normal(size=3) * 0.5
            cutoff = float(rng.choice([rng.uniform(5, 90), 180.0]))
            e = float(rng.uniform(0, 20))
            lights.append(ds.SpotLight(position=pos, direction=sd, cutoff=cutoff, exponent=e,
                                       ambient=amb, diffuse=dif, specular=spe, attenuation=att))
            dicts.append(dict(kind=kind, position=pos, spot_direction=sd, cutoff=cutoff,
                              exponent=e, ambient=amb, diffuse=dif, specular=spe, attenuation=att))
    m = dict(ambient=col(), diffuse=col(), specular=col(), emission=col() * 0.1,
             shininess=float(rng.choice([0.0, rng.uniform(0.5, 128)])))
    return points, normals, lights, dicts, m


@pytest.mark.parametrize("model", ["blinn", "phong"])
@pytest.mark.parametrize("local_viewer", [False, True])
@pytest.mark.parametrize("two_sided", [False, True])
def test_matches_opengl21_numpy_transcription(model, local_viewer, two_sided):
    rng = np.random.default_rng(hash((model, local_viewer, two_sided)) % 2**32)
    total = 0
    for _ in range(4):
        points, normals, lights, dicts, m = random_scene(rng, 300)
        ga = rng.uniform(0, 0.5, size=3)
        eye = rng.normal(size=3) * 0.1
        got = np.asarray(ds.shade(points, normals, lights, ds.Material(**m), model=model,
                                  global_ambient=ga, local_viewer=local_viewer, eye=eye,
                                  two_sided=two_sided))
        want = np.array([shade_point(p, n, dicts, m, model=model, global_ambient=ga,
                                     local_viewer=local_viewer, eye=eye, two_sided=two_sided)
                         for p, n in zip(points, normals, strict=True)])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        total += len(points)
    assert total == 1200


def test_batched_light_equals_list_of_lights_and_scan_path():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(12, 3)) * 2
    pts = rng.normal(size=(50, 3))
    nrm = rng.normal(size=(50, 3))
    m = mat()
    batched = ds.PointLight(position=pos, ambient=0.1, diffuse=(0.5, 0.6, 0.7), specular=0.3,
                            attenuation=(1.0, 0.1, 0.01))
    singles = [ds.PointLight(position=p, ambient=0.1, diffuse=(0.5, 0.6, 0.7), specular=0.3,
                             attenuation=(1.0, 0.1, 0.01)) for p in pos]
    a = ds.shade(pts, nrm, batched, m)  # 12 lights of one type: the lax.scan path
    b = sum(ds.shade(pts, nrm, [s], m) - (m.emission + m.ambient * 0.2) for s in singles)
    np.testing.assert_allclose(a, b + m.emission + m.ambient * 0.2, rtol=1e-12)


# --------------------------------------------------------------------------------------------
# Gradients against float64 central differences


def scene_for_gradients():
    lights = [
        ds.PointLight(position=(1.0, 1.5, 2.0), ambient=(0.1, 0.2, 0.1), diffuse=(0.9, 0.8, 0.7),
                      specular=(0.6, 0.7, 0.8), attenuation=(1.0, 0.2, 0.05)),
        ds.SpotLight(position=(-0.5, 0.5, 2.5), direction=(0.2, -0.1, -1.0), cutoff=12.0,
                     exponent=4.0, ambient=0.05, diffuse=(0.5, 0.6, 0.4), specular=0.4,
                     attenuation=(0.8, 0.1, 0.02), softness=8.0),
        ds.DirectionalLight(direction=(0.3, 1.0, 0.8), ambient=0.02, diffuse=(0.3, 0.2, 0.4),
                            specular=(0.2, 0.3, 0.1)),
    ]
    material = mat(shininess=12.0)
    rng = np.random.default_rng(3)
    theta = rng.uniform(0, 0.8, 40)
    phi = rng.uniform(0, 2 * np.pi, 40)
    normals = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    points = normals * 0.5 + rng.normal(size=(40, 3)) * 0.01
    return lights, material, jnp.asarray(points), jnp.asarray(normals)


@pytest.mark.parametrize("model", ["blinn", "phong"])
def test_gradients_match_finite_differences(model):
    lights, material, points, normals = scene_for_gradients()
    weights = jnp.asarray(np.random.default_rng(1).uniform(0.5, 1.5, (40, 3)))
    params = (lights, material, points, normals)
    flat, unravel = ravel_pytree(params)

    def f(x):
        lg, m, p, n = unravel(x)
        return jnp.sum(weights * ds.shade(p, n, lg, m, model=model, local_viewer=True, eye=(0, 0, 3.0),
                                          global_ambient=0.15))

    grad = jax.jit(jax.grad(f))(flat)
    f_jit = jax.jit(f)
    h = 1e-6
    eye = np.eye(flat.size)
    fd = np.array([(f_jit(flat + h * e) - f_jit(flat - h * e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(grad, fd, rtol=2e-6, atol=2e-7)
    # Every light and material leaf influences the output (no silently lost gradient), except the
    # opacity, which shade() does not use.
    g_lights, g_material, _, _ = unravel(grad)
    named = jax.tree_util.tree_flatten_with_path((g_lights, g_material))[0]
    for path, g in named:
        if jax.tree_util.keystr(path).endswith(".alpha"):
            assert float(jnp.abs(g).max()) == 0.0
        else:
            assert float(jnp.abs(g).max()) > 0, jax.tree_util.keystr(path)


# --------------------------------------------------------------------------------------------
# Transformations and dtypes


def test_jit_vmap_grad_compose():
    lights, material, points, normals = scene_for_gradients()

    def loss(m, lg):
        return jnp.mean(ds.shade(points, normals, lg, m) ** 2)

    g1 = jax.jit(jax.grad(loss))(material, lights)
    g2 = jax.grad(loss)(material, lights)
    np.testing.assert_allclose(g1.diffuse, g2.diffuse, rtol=1e-12)
    # vmap over a batch of materials (shininess values) and over light positions.
    shin = jnp.array([1.0, 5.0, 50.0])
    mats = jax.vmap(lambda s: eqx.tree_at(lambda m: m.shininess, material, s))(shin)
    out = jax.vmap(lambda m: ds.shade(points, normals, lights, m))(mats)
    for i, s in enumerate(shin):
        np.testing.assert_allclose(out[i], ds.shade(points, normals, lights,
                                                    eqx.tree_at(lambda m: m.shininess, material, s)))
    positions = jnp.array([[1.0, 1.0, 1.0], [0.0, 2.0, 1.0]])
    out = jax.vmap(lambda q: ds.shade(points, normals, [eqx.tree_at(lambda x: x.position,
                                                                     lights[0], q)], material))(
        positions)
    assert out.shape == (2, 40, 3)


def test_float32_and_float64():
    lights, material, points, normals = scene_for_gradients()
    c64 = ds.shade(points, normals, lights, material)
    assert c64.dtype == jnp.float64
    to32 = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), t)
    c32 = ds.shade(to32(points), to32(normals), to32(lights), to32(material),
                   global_ambient=jnp.full(3, 0.2, jnp.float32), eye=jnp.zeros(3, jnp.float32))
    assert c32.dtype == jnp.float32
    np.testing.assert_allclose(c32, c64, rtol=2e-5, atol=1e-6)
    g = jax.grad(lambda m: ds.shade(to32(points), to32(normals), to32(lights), m,
                                    global_ambient=jnp.full(3, 0.2, jnp.float32),
                                    eye=jnp.zeros(3, jnp.float32)).sum())(to32(material))
    assert g.diffuse.dtype == jnp.float32


def test_no_retracing_when_only_values_change():
    lights, material, points, normals = scene_for_gradients()

    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def f(lg, m):
        return ds.shade(points, normals, lg, m, local_viewer=True)

    for s in (1.0, 7.0, 40.0):
        m = eqx.tree_at(lambda m: m.shininess, material, jnp.asarray(s))
        lg = [eqx.tree_at(lambda x: x.position, lights[0], lights[0].position * s)] + lights[1:]
        f(lg, m).block_until_ready()


# --------------------------------------------------------------------------------------------
# Errors name the argument


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ds.PointLight(position=(1.0, 2.0)), "position"),
        (lambda: ds.PointLight(position=(np.nan, 0, 0)), "position"),
        (lambda: ds.PointLight(attenuation=(1.0, -0.1, 0.0)), "attenuation"),
        (lambda: ds.PointLight(attenuation=(0.0, 0.0, 0.0)), "attenuation"),
        (lambda: ds.PointLight(diffuse=(1.0, 2.0)), "diffuse"),
        (lambda: ds.PointLight(specular=-1.0), "specular"),
        (lambda: ds.DirectionalLight(direction=(0, 0, 0)), "direction"),
        (lambda: ds.SpotLight(cutoff=95.0), "cutoff"),
        (lambda: ds.SpotLight(cutoff=-1.0), "cutoff"),
        (lambda: ds.SpotLight(exponent=-2.0), "exponent"),
        (lambda: ds.SpotLight(softness=-1.0), "softness"),
        (lambda: ds.Material(shininess=-1.0), "shininess"),
        (lambda: ds.Material(alpha=1.5), "alpha"),
        (lambda: ds.Material(ambient="red"), "ambient"),
        (lambda: ds.from_homogeneous((1.0, 2.0, 3.0)), "position4"),
    ],
)
def test_bad_parameters_raise_naming_the_argument(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(model="lambert"), "model"),
        (dict(lights=[]), "lights"),
        (dict(lights=["sun"]), r"lights\[0\]"),
        (dict(lights=42), "lights"),
        (dict(material=(0.1, 0.2)), "material"),
        (dict(points=np.zeros((4, 2))), "points"),
        (dict(normals=np.full((4, 3), np.nan)), "normals"),
        (dict(normals=np.zeros((5, 3))), "broadcast"),
        (dict(global_ambient=(0.1, 0.2)), "global_ambient"),
        (dict(eye=(0.0, 0.0)), "eye"),
    ],
)
def test_bad_shade_arguments_raise_naming_the_argument(kwargs, match):
    args = dict(points=np.zeros((4, 3)), normals=np.ones((4, 3)), lights=[ds.PointLight()],
                material=ds.Material())
    args.update(kwargs)
    opts = {k: args.pop(k) for k in ("model", "global_ambient", "eye") if k in args}
    with pytest.raises((ValueError, TypeError), match=match):
        ds.shade(args["points"], args["normals"], args["lights"], args["material"], **opts)
