"""fit_batch: B problems in one vmapped solve.

References: the parameters that generated each target (known by construction) and B separate
calls of `diffshade.fitting.solve` on the same problems (the batched results must be identical).
Sharding across devices is tested in test_sharding.py (a subprocess with 8 CPU devices).
"""

import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster.gbuffer import sphere_gbuffer

G = sphere_gbuffer(20, 20, center=(0.0, 0.0, -3.0))
LIGHT = ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.2, diffuse=(1.0, 0.9, 0.8),
                      specular=1.0)
KD = np.array([[0.7, 0.3, 0.2], [0.2, 0.5, 0.6], [0.4, 0.4, 0.4], [0.9, 0.1, 0.5]])
SHININESS = np.array([25.0, 10.0, 40.0, 5.0])
B = len(KD)


def render(params):
    lights, material = params
    rgb = ds.shade(G.points, G.normals, lights, material, local_viewer=True, global_ambient=0.1)
    return jnp.where(G.mask[..., None], rgb, 0.0)


def free(p):
    return (p[1].diffuse, p[1].shininess)


P0 = ([LIGHT], ds.Material(diffuse=0.5, specular=0.5, shininess=15.0))
TARGETS = np.stack([np.asarray(render(([LIGHT], ds.Material(diffuse=KD[i], specular=0.5,
                                                            shininess=SHININESS[i]))))
                    for i in range(B)])


@pytest.fixture(scope="module")
def batch():
    return ds.fit_batch(render, P0, TARGETS, free=free)


def test_recovers_every_problem(batch):
    r = batch
    assert r.converged.shape == (B,) and r.converged.all()
    assert r.loss.shape == (B,) and r.steps.shape == (B,)
    np.testing.assert_allclose(r.params[1].diffuse, KD, atol=1e-9)
    np.testing.assert_allclose(r.params[1].shininess, SHININESS, rtol=1e-9)
    assert r.params[1].specular.shape == (B, 3)          # fixed leaves carry B as well
    assert r[2][1].diffuse.shape == (3,)


def test_equals_separate_solves(batch):
    for i in range(B):
        p = ds.solve(render, P0, TARGETS[i], free=free)
        np.testing.assert_array_equal(np.asarray(p[1].diffuse), batch.params[1].diffuse[i])
        np.testing.assert_array_equal(np.asarray(p[1].shininess), batch.params[1].shininess[i])


def test_one_start_per_problem_and_per_problem_masks():
    starts = ([LIGHT], ds.Material(diffuse=np.full((B, 3), 0.5), specular=0.5,
                                   shininess=np.array([20.0, 12.0, 30.0, 8.0])))
    masks = np.ones((B,) + TARGETS.shape[1:3], bool)
    masks[1, :10] = False
    r = ds.fit_batch(render, starts, TARGETS, free=free, mask=masks)
    assert r.converged.all()
    np.testing.assert_allclose(r.params[1].shininess, SHININESS, rtol=1e-9)
    p1 = ds.solve(render, ([LIGHT], ds.Material(diffuse=0.5, specular=0.5, shininess=12.0)),
                  TARGETS[1], free=free, mask=masks[1])
    np.testing.assert_array_equal(np.asarray(p1[1].shininess), r.params[1].shininess[1])


def test_scene_form():
    scene = ds.Scene(G, [LIGHT], ds.Material(diffuse=0.5, specular=0.5, shininess=15.0),
                     global_ambient=0.1, local_viewer=True)
    targets = np.stack([np.asarray(ds.render(scene.replace(
        material=ds.Material(diffuse=KD[i], specular=0.5, shininess=SHININESS[i]))))
        for i in range(2)])
    r = ds.fit_batch(scene, targets, free=lambda s: (s.material.diffuse, s.material.shininess))
    assert isinstance(r.params, ds.Scene)
    np.testing.assert_allclose(r.params.material.diffuse, KD[:2], atol=1e-8)


@pytest.mark.parametrize(("args", "kwargs", "error", "match"), [
    ((render, P0, TARGETS[:, :5]), {}, ValueError, "`params0`"),
    ((render, P0, TARGETS[0, ..., 0] * np.nan), {}, ValueError, "`targets`"),
    ((render, P0, TARGETS), dict(mask=np.ones((3, 7), bool)), ValueError, "`mask`"),
    ((render, P0, TARGETS), dict(mesh="gpus"), TypeError, "`mesh`"),
    ((render, P0), {}, TypeError, "`targets`"),
])
def test_errors_name_the_argument(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        ds.fit_batch(*args, free=free, **kwargs)
