"""Bounds in the solver: boundary values reached exactly, user boxes, rounding-aware stopping,
checked mode, and errors that name the leaf.

References: the parameters that generated each noise-free target (known by construction); for
boxes that exclude the truth, the box itself (the solution must end on its face).
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.fitting import BoundedLevenbergMarquardt
from fit_cases import GREY, LIGHT, MATERIAL, SATURATED, cast, replace, rgb, scene


def test_zero_channels_reached_exactly_and_quickly():
    target = rgb(scene())
    r = ds.fit(scene(material=GREY), target, free=MATERIAL, progress=False)
    assert r.converged and r.steps <= 30, r.message
    m = r.params.material
    for name in ("ambient", "diffuse", "specular"):
        np.testing.assert_allclose(getattr(m, name), getattr(SATURATED, name), atol=1e-9)
    np.testing.assert_allclose(m.shininess, 30.0, rtol=1e-9)
    assert float(jnp.min(m.diffuse)) >= 0.0 and float(jnp.min(m.ambient)) >= 0.0
    assert r.history[-1] == r.loss


def test_float32_stops_at_the_rounding_floor():
    s32 = cast(scene(), jnp.float32)
    target = rgb(s32).astype(jnp.float32)
    rows = []
    r = ds.fit(cast(scene(material=GREY), jnp.float32), target, free=MATERIAL,
               progress=rows.append)
    assert r.converged, r.message
    assert "float32 rounding" in r.message or "step below" in r.message
    assert r.history[-1] == r.loss and rows[-1]["loss"] == r.loss
    assert len(rows) == r.steps == len(r.history)
    # no step spent at the floor: once within 10x of the final loss, at most 2 more steps
    near = int(np.argmax(r.history <= 10 * r.loss))
    assert r.steps - near <= 3, r.history
    m = r.params.material
    np.testing.assert_allclose(m.diffuse, SATURATED.diffuse, atol=2e-5)


def test_attenuation_and_exponent_zero_reached():
    # close to the sphere, so that distances to lit points span 0.5 to 2.5 (kc, kl, kq separate)
    spot = ds.SpotLight(position=(0.3, 0.6, -1.6), direction=(-0.3, -0.6, -1.4), cutoff=60.0,
                        exponent=0.0, ambient=0.1, diffuse=0.9, specular=0.7,
                        attenuation=(1.0, 0.0, 0.0), softness=5.0)
    start = eqx.tree_at(lambda s: (s.attenuation, s.exponent), spot,
                        (jnp.array([1.0, 0.1, 0.05]), jnp.asarray(2.0)))
    mat = ds.Material(ambient=0.3, diffuse=0.7, specular=0.5, shininess=20.0)
    target = rgb(scene(light=spot, material=mat))
    r = ds.fit(scene(light=start, material=mat), target, progress=False,
               free=lambda s: (s.lights[0].attenuation, s.lights[0].exponent))
    assert r.converged, r.message
    got = r.params.lights[0]
    np.testing.assert_allclose(got.attenuation, [1.0, 0.0, 0.0], atol=1e-8)
    np.testing.assert_allclose(got.exponent, 0.0, atol=1e-8)
    assert r.steps <= 30


def test_user_box_on_the_light_position():
    target = rgb(scene())
    start = scene(light=replace(LIGHT, lambda l: l.position, (0.5, 1.0, 1.5)))
    free = lambda s: s.lights[0].position  # noqa: E731
    inside = ds.fit(start, target, free=free, progress=False,
                    bounds=[(free, (-3.0, -3.0, -1.0), (3.0, 3.0, 4.0))])
    np.testing.assert_allclose(inside.params.lights[0].position, LIGHT.position, rtol=1e-8)
    assert inside.active_bounds == ()
    # a box whose x range excludes the truth (2.0): the fit ends on the face x = 1
    outside = ds.fit(start, target, free=free, progress=False,
                     bounds=[(free, (-3.0, -3.0, -1.0), (1.0, 3.0, 4.0))])
    assert outside.converged, outside.message
    assert float(outside.params.lights[0].position[0]) == 1.0
    assert any("lights[0].position[0]" in a for a in outside.active_bounds)


def test_bounded_colours_and_other_solvers_keep_working():
    import optimistix as optx

    target = rgb(scene())
    start = scene(material=replace(SATURATED, lambda m: m.diffuse, (0.5, 0.5, 0.5)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the map crawls towards 0 and 1
        r = ds.fit(start, target, free=lambda s: s.material.diffuse,
                   solver=optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8), progress=False,
                   bounds=[(lambda s: s.material.diffuse, 0.0, 1.0)], max_steps=20,
                   uncertainty=False)
    d = np.asarray(r.params.material.diffuse)
    assert np.all((d > 0) & (d < 1))       # the sigmoid map: inside, never on the boundary
    np.testing.assert_allclose(d, [1.0, 0.8, 0.0], atol=5e-2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(bounds=[(lambda s: s.lights[0].position, (1, 1, 1), (0, 0, 0))]),
         r"lights\[0\].position.*exceeds"),
        (dict(bounds=[(lambda s: s.lights[0].position, (3, 3, 3), (4, 4, 4))]),
         r"start of `lights\[0\].position`.*outside"),
        (dict(bounds=[(lambda s: s.material.diffuse, -1.0, -0.5)]), "material.diffuse"),
        (dict(bounds=[lambda s: s.material.diffuse]), "triple"),
        (dict(bounds=[(lambda s: s.material.diffuse, 0, (1, 1))]), "broadcast"),
    ],
)
def test_bad_bounds_name_the_leaf(kwargs, match):
    target = rgb(scene())
    with pytest.raises((ValueError, TypeError), match=match):
        ds.fit(scene(material=GREY), target, progress=False,
               free=lambda s: (s.material.diffuse, s.lights[0].position), **kwargs)


def test_start_is_checked_naming_the_leaf():
    target = rgb(scene())
    bad = eqx.tree_at(lambda s: s.lights[0].position, scene(), jnp.array([jnp.nan, 1.0, 1.0]))
    with pytest.raises(ValueError, match=r"lights\[0\].position.*finite"):
        ds.fit(bad, target, free=lambda s: s.lights[0].position, progress=False)
    neg = eqx.tree_at(lambda s: s.material.shininess, scene(), jnp.asarray(-2.0))
    with pytest.raises(ValueError, match="material.shininess"):
        ds.fit(neg, target, free=lambda s: s.material.shininess, progress=False)


def test_checked_mode_raises_under_jit():
    @jax.jit
    def image(s):
        return ds.render(ds.check_params(s))

    good = scene()
    image(good).block_until_ready()
    neg = eqx.tree_at(lambda s: s.material.shininess, good, jnp.asarray(-1.0))
    with pytest.raises(Exception, match="material.shininess"):
        image(neg).block_until_ready()
    nan = eqx.tree_at(lambda s: s.lights[0].position, good, jnp.array([jnp.nan, 0.0, 1.0]))
    with pytest.raises(Exception, match=r"lights\[0\].position"):
        image(nan).block_until_ready()
    # unchecked, the same jitted render passes the NaN through silently
    assert not bool(jnp.all(jnp.isfinite(jax.jit(ds.render)(nan))))


def test_solver_under_vmap_matches_single_solves():
    target = rgb(scene())
    free = lambda s: s.material.diffuse  # noqa: E731
    starts = jnp.array([[0.5, 0.5, 0.5], [0.2, 0.9, 0.4], [1.5, 0.1, 0.8]])

    def one(d):
        return ds.solve(eqx.tree_at(lambda s: s.material.diffuse, scene(), d), target,
                        free=free).material.diffuse

    batched = jax.jit(jax.vmap(one))(starts)
    np.testing.assert_allclose(batched, jnp.broadcast_to(SATURATED.diffuse, (3, 3)), atol=1e-9)
    assert isinstance(BoundedLevenbergMarquardt(1e-8, 1e-8), ds.BoundedLevenbergMarquardt)
