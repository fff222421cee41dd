"""fit(scene, target): equal to fit(render_fn, params0, target) on the same problem, rasterizes once
when coverage is fixed, compares RGBA targets in four channels.

Reference: the parameters that generated the noise-free target (known by construction) and the
render_fn form of the same fit.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import transforms as T
from diffshade.geometry.primitives import icosphere
from diffshade.raster import scene as scene_module

LIGHT = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                      specular=0.9, attenuation=(1.0, 0.02, 0.005))
TRUE = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2), specular=(0.5, 0.6, 0.7),
                   shininess=25.0)
START = ds.Material(ambient=TRUE.ambient, diffuse=0.5, specular=0.3, shininess=10.0)
FREE = lambda s: (s.material.diffuse, s.material.specular, s.material.shininess)  # noqa: E731


def mesh_scene(material):
    cam = ds.Camera(model_view=T.translate(jnp.array([0.0, 0.0, -3.0])),
                    projection=T.perspective(40.0, 1.0, 0.5, 10.0), width=24, height=24)
    return ds.Scene(icosphere(2), [LIGHT], material, cam, shading="phong", local_viewer=True,
                    global_ambient=0.1)


def test_scene_fit_equals_render_fn_fit_and_rasterizes_once(monkeypatch):
    target = ds.render(mesh_scene(TRUE))           # RGBA: all four channels compared
    calls = []
    original = scene_module.rasterize
    monkeypatch.setattr(scene_module, "rasterize",
                        lambda *a, **k: calls.append(1) or original(*a, **k))
    r = ds.fit(mesh_scene(START), target, free=FREE, progress=False, uncertainty=False)
    assert len(calls) == 1
    assert isinstance(r.params, ds.Scene)
    assert r.converged, r.message
    np.testing.assert_allclose(r.params.material.diffuse, TRUE.diffuse, rtol=1e-6)

    frags = ds.rasterize_scene(mesh_scene(TRUE))
    r2 = ds.fit(lambda s: ds.render(s, fragments=frags), mesh_scene(START), target, free=FREE,
                progress=False, uncertainty=False)
    assert r2.steps == r.steps
    np.testing.assert_allclose(r2.params.material.specular, r.params.material.specular,
                               rtol=1e-10)


def test_scene_target_shapes_are_checked():
    s = mesh_scene(START)
    with pytest.raises(ValueError, match=r"RGB \(H, W, 3\) or RGBA"):
        ds.fit(s, np.zeros((24, 24, 2)), free=FREE, progress=False)
    with pytest.raises(ValueError, match="24x24"):
        ds.fit(s, np.zeros((10, 10, 3)), free=FREE, progress=False)
    with pytest.raises(ValueError, match="selects no parameter leaf|free"):
        ds.fit(s, np.zeros((24, 24, 3)), free=lambda s: (), progress=False)
    assert scene_module.changes_coverage(s, lambda s: s.camera.model_view)
