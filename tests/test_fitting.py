"""fit() and solve(): parameter recovery, domains, identifiability, reporting, gradients.

References: the parameters that generated each noise-free target (known by construction, not
produced by the code under test); float64 central finite differences of re-solved problems for the
implicit-adjoint gradient.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
import pytest

import diffshade as ds
from diffshade.fitting import fit, free_leaf_domains, solve
from diffshade.raster.gbuffer import sphere_gbuffer

G = sphere_gbuffer(40, 40, center=(0.0, 0.0, -3.0))


def render(params):
    lights, material = params
    rgb = ds.shade(G.points, G.normals, lights, material, local_viewer=True, global_ambient=0.1)
    return jnp.where(G.mask[..., None], rgb, 0.0)


LIGHT = ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.2, diffuse=(1.0, 0.9, 0.8),
                      specular=1.0, attenuation=(1.0, 0.05, 0.01))
TRUE_MAT = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                       specular=(0.5, 0.6, 0.7), shininess=25.0)
START_MAT = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=10.0)
ALL_MATERIAL = lambda p: (p[1].ambient, p[1].diffuse, p[1].specular, p[1].shininess)


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


def test_recovers_all_material_coefficients():
    target = render(([LIGHT], TRUE_MAT))
    r = fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, progress=False)
    assert r.converged and r.steps <= 30, r.message
    m = r.params[1]
    for name in ("ambient", "diffuse", "specular", "shininess"):
        assert rel_err(getattr(m, name), getattr(TRUE_MAT, name)) <= 1e-4, name
    assert r.history.shape == (r.steps,) and np.isfinite(r.history).all()
    assert np.minimum.accumulate(r.history)[-1] <= r.history[0] * 1e-6


def test_recovers_point_light_position_and_colours():
    true_light = ds.PointLight(position=(1.2, 1.8, 0.5), ambient=0.1, diffuse=(0.9, 0.7, 0.5),
                               specular=(0.8, 0.8, 0.6), attenuation=(1.0, 0.05, 0.01))
    target = render(([true_light], TRUE_MAT))
    start = ds.PointLight(position=(0.5, 1.0, 1.0), ambient=0.1, diffuse=0.6, specular=0.5,
                          attenuation=(1.0, 0.05, 0.01))
    r = fit(render, ([start], TRUE_MAT), target, progress=False,
            free=lambda p: (p[0][0].position, p[0][0].diffuse, p[0][0].specular))
    assert r.converged, r.message
    fitted = r.params[0][0]
    for name in ("position", "diffuse", "specular"):
        assert rel_err(getattr(fitted, name), getattr(true_light, name)) <= 1e-4, name


def test_domains_are_respected_and_reported():
    doms = dict(free_leaf_domains(([LIGHT], START_MAT), ALL_MATERIAL))
    assert doms == {"[1].ambient": "nonnegative", "[1].diffuse": "nonnegative",
                    "[1].specular": "nonnegative", "[1].shininess": "positive"}
    doms = dict(free_leaf_domains(([LIGHT], START_MAT), ALL_MATERIAL, bounded_colours=True))
    assert doms["[1].diffuse"] == "unit_interval"
    # A target darker than any admissible parameters can make: colours must stay >= 0.
    # The optimum lies on the boundary, which softplus approaches only asymptotically, so the
    # solve may stop at max_steps (reported as a warning, which is not what this test is about).
    target = render(([LIGHT], TRUE_MAT)) - 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, progress=False,
                max_steps=60)
    m = r.params[1]
    assert all(bool(jnp.all(getattr(m, n) >= 0)) for n in ("ambient", "diffuse", "specular"))
    assert float(m.shininess) > 0


def test_identifiability_only_products_of_light_and_material():
    # With kd and Id both free only kd * Id is determined by the image.
    target = render(([LIGHT], TRUE_MAT))
    start_light = eqx.tree_at(lambda l: l.diffuse, LIGHT, jnp.array([0.5, 0.5, 0.5]))
    start_mat = eqx.tree_at(lambda m: m.diffuse, TRUE_MAT, jnp.array([0.4, 0.4, 0.4]))
    r = fit(render, ([start_light], start_mat), target, progress=False,
            free=lambda p: (p[0][0].diffuse, p[1].diffuse))
    got = r.params[0][0].diffuse * r.params[1].diffuse
    assert rel_err(got, LIGHT.diffuse * TRUE_MAT.diffuse) <= 1e-4
    assert r.loss <= 1e-12


def test_non_convergence_is_reported_not_raised():
    target = render(([LIGHT], TRUE_MAT))
    with pytest.warns(RuntimeWarning, match="max_steps"):
        r = fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, max_steps=2,
                progress=False)
    assert not r.converged and r.steps == 2 and r.result != optx.RESULTS.successful


def test_progress_output_and_silence(capsys):
    target = render(([LIGHT], TRUE_MAT))
    fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, progress=False)
    assert capsys.readouterr().out == ""
    fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, progress=True)
    out = capsys.readouterr().out
    assert "step" in out and "loss" in out
    rows = []
    r = fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, progress=rows.append)
    assert len(rows) == r.steps and {"step", "loss", "best_loss", "step_size"} <= set(rows[0])


def test_gradient_through_solve_matches_finite_differences():
    # d(fitted shininess)/d(target) along a random direction, via the implicit adjoint.
    target = render(([LIGHT], TRUE_MAT))
    direction = jnp.asarray(np.random.default_rng(0).normal(size=target.shape)) * G.mask[..., None]

    def fitted(t):
        p = solve(render, ([LIGHT], START_MAT), t, free=ALL_MATERIAL, rtol=1e-12, atol=1e-12)
        return p[1].shininess + jnp.sum(p[1].diffuse)

    _, jvp = jax.jvp(jax.jit(fitted), (target,), (direction,))
    h = 1e-5
    f = jax.jit(fitted)
    fd = (f(target + h * direction) - f(target - h * direction)) / (2 * h)
    np.testing.assert_allclose(jvp, fd, rtol=1e-4)
    g = jax.grad(jax.jit(fitted))(target)
    np.testing.assert_allclose(jnp.sum(g * direction), fd, rtol=1e-4)


def test_solve_under_jit_and_vmap_over_starts():
    # The target closed over inside a jit, and a batch of starting shininess values.
    target = render(([LIGHT], TRUE_MAT))
    starts = jnp.array([5.0, 10.0, 60.0])

    @jax.jit
    def one(s):
        m0 = eqx.tree_at(lambda m: m.shininess, TRUE_MAT, s)
        p, sol = solve(render, ([LIGHT], m0), target, free=lambda p: p[1].shininess,
                       return_solution=True)
        return p[1].shininess, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

    shin, ok, steps = jax.vmap(one)(starts)
    np.testing.assert_allclose(shin, 25.0, rtol=1e-6)
    assert bool(jnp.all(ok)) and steps.shape == (3,)


def test_huber_loss_resists_outliers():
    target = np.array(render(([LIGHT], TRUE_MAT)))
    target[10:13, 15:18] += 3.0  # a few corrupted pixels
    kw = dict(free=lambda p: p[1].diffuse, progress=False)
    r2 = fit(render, ([LIGHT], TRUE_MAT), target, **kw)
    rh = fit(render, ([LIGHT], TRUE_MAT), target, loss="huber", huber_delta=0.01, **kw)
    assert rel_err(rh.params[1].diffuse, TRUE_MAT.diffuse) < rel_err(r2.params[1].diffuse,
                                                                      TRUE_MAT.diffuse) / 3


def test_mask_ignores_pixels():
    target = np.array(render(([LIGHT], TRUE_MAT)))
    bad = np.zeros(target.shape[:2], bool)
    bad[:, :20] = True
    target[bad] = 5.0
    r = fit(render, ([LIGHT], START_MAT), target, free=ALL_MATERIAL, mask=~bad, progress=False)
    assert rel_err(r.params[1].diffuse, TRUE_MAT.diffuse) <= 1e-4


@pytest.mark.parametrize("solver", [optx.BFGS(rtol=1e-6, atol=1e-8),
                                    optx.OptaxMinimiser(optax.adam(0.05), rtol=1e-6, atol=1e-8)])
def test_minimisers_run_on_the_same_problem(solver):
    target = render(([LIGHT], TRUE_MAT))
    start = eqx.tree_at(lambda m: m.diffuse, TRUE_MAT, jnp.array([0.5, 0.5, 0.5]))
    rows = []
    r = fit(render, ([LIGHT], start), target, free=lambda p: p[1].diffuse, solver=solver,
            max_steps=300, progress=rows.append)
    assert r.loss < 0.5 * float(jnp.sum((render(([LIGHT], start)) - target) ** 2)) / 100
    assert len(rows) == r.steps


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(target=np.full((40, 40, 3), np.nan)), "target"),
        (dict(target=np.zeros((8, 8, 3))), "target"),
        (dict(free=lambda p: ()), "free"),
        (dict(free=lambda p: p.nonexistent), "free"),
        (dict(loss="l1"), "loss"),
        (dict(solver="lm"), "solver"),
        (dict(weights=np.ones((3, 3))), "weights"),
    ],
)
def test_bad_arguments(kwargs, match):
    args = dict(target=render(([LIGHT], TRUE_MAT)), free=ALL_MATERIAL)
    args.update(kwargs)
    target = args.pop("target")
    with pytest.raises((ValueError, TypeError), match=match):
        fit(render, ([LIGHT], START_MAT), target, progress=False, **args)
