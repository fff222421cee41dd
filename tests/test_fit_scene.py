"""fit(scene, target): equal to fit(render_fn, params0, target) on the same problem, rasterizes once
when coverage is fixed, compares RGBA targets in four channels; with free camera leaves it
rasterizes at every evaluation within a slot capacity counted from the start.

Reference: the parameters that generated the noise-free target (known by construction), the
render_fn form of the same fit, and the rasterizer's host count of chunk slots.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import transforms as T
from diffshade.fitting.scene_problem import slot_capacity
from diffshade.geometry.primitives import icosphere
from diffshade.raster import scene as scene_module
from diffshade.raster.gbuffer import sphere_gbuffer
from diffshade.raster.rasterizer import count_chunks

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


# ----------------------------------------------------------------------------------------------
# Free geometry / camera leaves: the scene is rasterized at every residual evaluation, with a
# chunk-slot capacity counted on the host from the start scene.

# Only the translation column of the model-view matrix moves: the other 13 entries are pinned by
# bounds with lower == upper (the identity's values).
_LO, _HI = np.eye(4), np.eye(4)
_LO[:3, 3], _HI[:3, 3] = -np.inf, np.inf
PIN = [(lambda s: s.camera.model_view, _LO, _HI)]
FREE_MOVE = lambda s: (s.material.diffuse, s.camera.model_view)  # noqa: E731
TRUE_DIFFUSE = eqx.tree_at(lambda m: m.diffuse, START, TRUE.diffuse)
T_TRUE = (0.1, -0.05, -4.0)
T_START = (0.2, -0.15, -8.0)    # twice as far: half the size on screen
T_NEAR = (0.1, -0.05, -3.0)     # a truth that needs more slots than twice the start's


def moved_scene(material, translation):
    cam = ds.Camera(model_view=T.translate(jnp.asarray(translation)),
                    projection=T.perspective(40.0, 1.0, 0.5, 10.0), width=24, height=24)
    return ds.Scene(icosphere(2), [LIGHT], material, cam, shading="phong", local_viewer=True,
                    global_ambient=0.1)


def slots(scene, chunk):
    cam = scene.camera
    return count_chunks(scene.geometry, model_view=cam.model_view, projection=cam.projection,
                        width=cam.width, height=cam.height)[chunk]


def test_fit_recovers_translation_and_material():
    # Reference: the known true translation and diffuse colour that rendered the target. The
    # silhouette does not move with the fit's gradients (coverage is piecewise constant); the
    # shading under fixed pixels does, and it determines the translation.
    target = ds.render(moved_scene(TRUE_DIFFUSE, T_TRUE))
    start = moved_scene(START, T_START)
    chunk, capacity = slot_capacity(start)
    assert slots(start, chunk) < slots(moved_scene(START, T_TRUE), chunk) <= capacity
    r = ds.fit(start, target, free=FREE_MOVE, bounds=PIN, progress=False, uncertainty=False)
    assert r.converged, r.message
    np.testing.assert_allclose(r.params.material.diffuse, TRUE.diffuse, rtol=1e-7)
    np.testing.assert_allclose(r.params.camera.model_view, T.translate(jnp.asarray(T_TRUE)),
                               atol=1e-7)
    assert r.loss < 1e-12


def test_overflowing_trial_points_are_rejected_not_nan():
    # The truth needs more slots than the capacity (twice the start's, counted on the host by
    # `count_chunks`, the reference): trial points beyond it render as NaN and are rejected, so
    # the fit ends at a finite point within the capacity, never with NaN, never with an error.
    target = ds.render(moved_scene(TRUE_DIFFUSE, T_NEAR))
    start = moved_scene(START, T_START)
    chunk, capacity = slot_capacity(start)
    assert slots(moved_scene(START, T_NEAR), chunk) > capacity
    with pytest.warns(RuntimeWarning, match=f"of the {capacity} chunk slots of `capacity`"):
        r = ds.fit(start, target, free=FREE_MOVE, bounds=PIN, progress=False, uncertainty=False)
    assert f"needs {slots(r.params, chunk)} of the {capacity} chunk slots" in r.message
    assert np.isfinite(r.loss) and np.all(np.isfinite(r.history))
    assert np.all(np.diff(r.history) <= 0)
    assert r.loss < 0.5 * float(jnp.sum((ds.render(start) - target) ** 2))
    assert slots(r.params, chunk) <= capacity
    assert np.all(np.isfinite(np.asarray(ds.render(r.params))))


def test_capacity_is_validated():
    start = moved_scene(START, T_START)
    target = np.zeros((24, 24, 4))
    chunk, _ = slot_capacity(start)
    for bad in (0, -3, 2.5, True, "64"):
        with pytest.raises(ValueError, match="`capacity` must be None or a positive integer"):
            ds.fit(start, target, free=FREE_MOVE, progress=False, capacity=bad)
    with pytest.raises(ValueError, match=f"below the {slots(start, chunk)} that the start"):
        ds.fit(start, target, free=FREE_MOVE, progress=False, capacity=slots(start, chunk) - 1)
    with pytest.raises(ValueError, match="`capacity` applies to fit\\(scene"):
        ds.fit(lambda s: ds.render(s), start, target, free=FREE_MOVE, progress=False,
               capacity=64)
    with pytest.raises(ValueError, match="`capacity` applies to mesh scenes"):
        g = ds.Scene(sphere_gbuffer(24, 24), [LIGHT], START)
        ds.fit(g, target, free=FREE, progress=False, capacity=64)
    with pytest.raises(ValueError, match="`on_overflow` must be 'raise' or 'flag'"):
        ds.rasterize_scene(start, on_overflow="drop")
    # a scene traced by the caller cannot be counted on the host
    with pytest.raises(ValueError, match="`capacity` .* must be given when the scene"):
        jax.jit(lambda mv: ds.solve(eqx.tree_at(lambda s: s.camera.model_view, start, mv),
                                    target, free=FREE_MOVE))(start.camera.model_view)
