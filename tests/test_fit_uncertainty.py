"""Error bars and identifiability: Gauss-Newton standard errors against the Monte-Carlo spread of
fits over noise seeds, and the report for kd x Id.

References: the spread of fitted values over 120 independent noise realisations (a direct
measurement, not the formula under test); the algebraic fact that only products kd*Id are seen.
"""

import jax
import jax.numpy as jnp
import numpy as np

import diffshade as ds
from diffshade.raster.gbuffer import sphere_gbuffer
from fit_cases import LIGHT, rgb, scene

G = sphere_gbuffer(16, 16, center=(0.0, 0.0, -3.0))
TRUE = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2), specular=(0.5, 0.6, 0.7),
                   shininess=25.0)
FREE = lambda s: (s.material.diffuse, s.material.specular, s.material.shininess)  # noqa: E731
SIGMA = 0.01


def test_stderr_matches_the_spread_over_noise_seeds():
    truth = scene(material=TRUE, g=G)
    clean = rgb(truth)
    mask = np.asarray(G.mask)[..., None]
    noise = np.random.default_rng(0).normal(0.0, SIGMA, size=(121,) + clean.shape) * mask
    targets = clean + jnp.asarray(noise)
    r = ds.fit(truth, targets[0], free=FREE, mask=G.mask, progress=False)
    assert r.covariance.shape == (7, 7)
    assert [n for n, _ in ds.free_leaf_domains(truth, FREE)] == [
        ".material.diffuse", ".material.specular", ".material.shininess"]
    se = r.stderr.material
    assert float(jnp.sum(jnp.abs(r.stderr.lights[0].position))) == 0.0

    def one(t):
        m = ds.solve(truth, t, free=FREE, mask=G.mask).material
        return jnp.concatenate([m.diffuse, m.specular, m.shininess[None]])

    fitted = np.asarray(jax.jit(jax.vmap(one))(targets[1:]))
    spread = fitted.std(axis=0, ddof=1)
    predicted = np.concatenate([se.diffuse, se.specular, np.atleast_1d(se.shininess)])
    np.testing.assert_allclose(np.sqrt(np.diag(r.covariance)), predicted)
    ratio = predicted / spread
    assert np.all(np.abs(ratio - 1) <= 0.2), ratio
    assert r.identifiability.identifiable


def test_identifiability_reports_products_of_light_and_material():
    target = rgb(scene(material=TRUE, g=G))
    start = scene(light=ds.PointLight(position=LIGHT.position, ambient=LIGHT.ambient,
                                      diffuse=0.5, specular=LIGHT.specular,
                                      attenuation=LIGHT.attenuation),
                  material=ds.Material(ambient=TRUE.ambient, diffuse=0.4,
                                       specular=TRUE.specular, shininess=25.0), g=G)
    r = ds.fit(start, target, free=lambda s: (s.material.diffuse, s.lights[0].diffuse),
               progress=False)
    ident = r.identifiability
    assert len(ident.undetermined) == 3, ident
    for c in range(3):
        pair = {f"material.diffuse[{c}]", f"lights[0].diffuse[{c}]"}
        assert any(s.startswith("only ") and " × " in s and all(p in s for p in pair)
                   and s.endswith("is determined") for s in ident.undetermined), ident
    assert np.all(np.isinf(np.diag(r.covariance)))
    assert np.all(np.isinf(np.asarray(r.stderr.material.diffuse)))
    got = r.params.material.diffuse * r.params.lights[0].diffuse
    np.testing.assert_allclose(got, TRUE.diffuse * LIGHT.diffuse, rtol=1e-6)
