"""Multi-start: drawn and given starts, one vmapped solve, per-start results, success over seeds.

Reference: the parameters that generated the noise-free target (known by construction).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster.gbuffer import sphere_gbuffer
from fit_cases import SIZE, rgb, scene

G = sphere_gbuffer(SIZE, SIZE, center=(0.0, 0.0, -3.0))
POINT = ds.PointLight(position=(1.5, 2.0, 0.5), ambient=0.1, diffuse=(1.0, 0.9, 0.8),
                      specular=1.0, attenuation=(1.0, 0.05, 0.01))
SUN = ds.DirectionalLight(direction=(-1.0, 0.5, 1.0), ambient=0.05, diffuse=(0.3, 0.35, 0.5),
                          specular=0.5)
TRUE = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2), specular=(0.5, 0.6, 0.7),
                   shininess=30.0)
START = scene(lights=[ds.PointLight(position=(1.0, 1.5, 1.0), ambient=0.1,
                                    diffuse=(1.0, 0.9, 0.8), specular=1.0,
                                    attenuation=(1.0, 0.05, 0.01)),
                      ds.DirectionalLight(direction=(-0.5, 0.8, 1.0), ambient=0.05,
                                          diffuse=(0.3, 0.35, 0.5), specular=0.5)],
              material=ds.Material(ambient=0.2, diffuse=0.5, specular=0.4, shininess=15.0), g=G)
FREE = lambda s: (s.material.ambient, s.material.diffuse, s.material.specular,  # noqa: E731
                  s.material.shininess, s.lights[0].position, s.lights[1].direction)
BOUNDS = [(lambda s: s.lights[0].position, (-3.0, -3.0, -1.0), (3.0, 3.0, 4.0)),
          (lambda s: (s.material.ambient, s.material.diffuse, s.material.specular), 0.0, 1.0),
          (lambda s: s.material.shininess, 1.0, 200.0)]
TARGET = rgb(scene(lights=[POINT, SUN], material=TRUE, g=G))


def max_error(s):
    m = s.material
    errs = [np.max(np.abs(np.asarray(getattr(m, n)) - np.asarray(getattr(TRUE, n)))
                   / np.abs(np.asarray(getattr(TRUE, n))))
            for n in ("ambient", "diffuse", "specular", "shininess")]
    errs.append(np.max(np.abs(np.asarray(s.lights[0].position) - np.asarray(POINT.position))))
    d = np.asarray(s.lights[1].direction)
    t = np.asarray(SUN.direction)
    errs.append(np.linalg.norm(d / np.linalg.norm(d) - t / np.linalg.norm(t)))
    return float(max(errs))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_best_of_drawn_starts_recovers_the_truth(seed):
    r = ds.fit(START, TARGET, free=FREE, bounds=BOUNDS, starts=6, key=jax.random.key(seed),
               max_steps=40, progress=False, uncertainty=False)
    st = r.starts
    assert st.loss.shape == (6,) and st.steps.shape == (6,) and st.converged.shape == (6,)
    assert st.params.material.diffuse.shape == (6, 3)
    assert st.starts.lights[0].position.shape == (6, 3)
    # every start inside the box, start 0 is params0
    pos = np.asarray(st.starts.lights[0].position)
    assert np.all(pos >= [-3, -3, -1]) and np.all(pos <= [3, 3, 4])
    np.testing.assert_allclose(pos[0], START.lights[0].position)
    assert r.loss == st.loss[st.best] == np.min(st.loss)
    assert max_error(r.params) <= 1e-4, (r.message, st.loss)
    assert r.history[-1] == r.loss


def test_given_starts_and_screen():
    import equinox as eqx

    # six given starts (the compiled solve of the drawn K = 6 is reused)
    pos = jnp.array([[1.0, 1.5, 1.0], [1.4, 2.1, 0.6], [0.0, 1.0, 2.0], [2.0, 2.0, 2.0],
                     [-1.0, 1.0, 1.0], [1.5, 0.5, 0.5]])
    starts = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 6), START)
    starts = eqx.tree_at(lambda s: s.lights[0].position, starts, pos)
    r = ds.fit(START, TARGET, free=FREE, bounds=BOUNDS, starts=starts, max_steps=40,
               progress=False, uncertainty=False)
    assert r.starts.loss.shape == (6,) and r.starts.screened == 0
    np.testing.assert_allclose(r.starts.starts.lights[0].position, pos)
    s = ds.fit(START, TARGET, free=FREE, bounds=BOUNDS, starts=6, screen=12, max_steps=40,
               progress=False, uncertainty=False)
    assert s.starts.screened == 12 and s.starts.loss.shape == (6,)
    with pytest.raises(ValueError, match="screen"):
        ds.fit(START, TARGET, free=FREE, starts=4, screen=2, progress=False)
    bad = eqx.tree_at(lambda s: s.lights[0].position, starts, pos.at[3, 0].set(9.0))
    with pytest.raises(ValueError, match=r"lights\[0\].position \(start 3\)"):
        ds.fit(START, TARGET, free=FREE, bounds=BOUNDS, starts=bad, progress=False)
