"""fit_batch: B problems in one vmapped solve.

References: the parameters that generated each target (known by construction), B separate
calls of `diffshade.fitting.solve` and of `ds.fit` on the same problems (the batched results
must equal them: to the bit for `solve`, to 1e-9 with the same step counts for `fit`), and the
rasterizer's host count of chunk slots for mesh scenes. Sharding across devices is tested in
test_sharding.py (a subprocess with 8 CPU devices).
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import transforms as T
from diffshade._validate import is_concrete
from diffshade.fitting.scene_problem import SceneRender, slot_capacity
from diffshade.geometry.primitives import icosphere
from diffshade.raster import scene as scene_module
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


# ----------------------------------------------------------------------------------------------
# Scenes and render functions side by side; mesh scenes are sized on the host for every problem.
# Reference: separate `ds.fit` calls on the same problems (same numbers to 1e-9, same step
# counts) and the rasterizer's own host count of chunk slots (`slot_capacity`).

LIGHT_M = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                        specular=0.9)
START_M = ds.Material(ambient=0.2, diffuse=0.5, specular=0.3, shininess=10.0)
FREE_S = lambda s: (s.material.diffuse, s.material.shininess)  # noqa: E731


def mesh_scene(material=START_M, translation=(0.0, 0.0, -3.0), size=24, subdivisions=2):
    cam = ds.Camera(model_view=T.translate(jnp.asarray(translation)),
                    projection=T.perspective(40.0, 1.0, 0.5, 10.0), width=size, height=size)
    return ds.Scene(icosphere(subdivisions), [LIGHT_M], material, cam, shading="phong",
                    local_viewer=True, global_ambient=0.1)


def gbuffer_scene(material=P0[1]):
    return ds.Scene(G, [LIGHT], material, global_ambient=0.1, local_viewer=True)


def _truths(scene):
    return [scene.replace(material=eqx.tree_at(lambda m: (m.diffuse, m.shininess),
                                               scene.material, (jnp.asarray(KD[i]),
                                                                jnp.asarray(SHININESS[i]))))
            for i in range(B)]


def _case(name):
    """(batch result, [separate FitResult], fitted free leaves of the batch and of a fit)."""
    if name == "render_fn":
        batch = ds.fit_batch(render, P0, TARGETS, free=free)
        fits = [ds.fit(render, P0, TARGETS[i], free=free, progress=False) for i in range(B)]
        return batch, fits, lambda p: (p[1].diffuse, p[1].shininess)
    scene = gbuffer_scene() if name == "gbuffer_scene" else mesh_scene()
    targets = np.stack([np.asarray(ds.render(s))[..., :3] for s in _truths(scene)])
    batch = ds.fit_batch(scene, targets, free=FREE_S)
    fits = [ds.fit(scene, targets[i], free=FREE_S, progress=False) for i in range(B)]
    return batch, fits, lambda s: (s.material.diffuse, s.material.shininess)


@pytest.mark.parametrize("name", ["gbuffer_scene", "mesh_scene", "render_fn"])
def test_batch_equals_separate_fits(name):
    batch, fits, leaves = _case(name)
    assert batch.converged.all()
    np.testing.assert_array_equal(batch.steps, [f.steps for f in fits])
    np.testing.assert_allclose(batch.loss, [f.loss for f in fits], rtol=1e-9, atol=1e-20)
    for i, f in enumerate(fits):
        for got, want in zip(leaves(batch[i]), leaves(f.params), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(leaves(batch.params)[1], SHININESS, rtol=1e-6)
    _assert_error_bars_equal(batch, fits, leaves)


def _assert_error_bars_equal(batch, fits, leaves):
    """Covariance, stderr, identifiability and goodness of each problem equal its fit's."""
    assert batch.covariance.shape == (len(fits),) + fits[0].covariance.shape
    np.testing.assert_array_equal(batch.stderr_inflated, [f.stderr_inflated for f in fits])
    for i, f in enumerate(fits):
        np.testing.assert_allclose(batch.covariance[i], f.covariance, rtol=1e-9, atol=1e-20)
        for got, want in zip(leaves(batch.stderr), leaves(f.stderr), strict=True):
            np.testing.assert_allclose(got[i], want, rtol=1e-9, atol=1e-20)
        # fixed leaves: 0, as in fit
        for got, want in zip(jax.tree_util.tree_leaves(batch.stderr),
                             jax.tree_util.tree_leaves(f.stderr), strict=True):
            np.testing.assert_allclose(got[i], want, rtol=1e-9, atol=1e-20)
        assert batch.identifiability[i].undetermined == f.identifiability.undetermined
        if f.reduced_chi2 is None:
            assert batch.reduced_chi2 is None
        else:
            np.testing.assert_allclose(batch.reduced_chi2[i], f.reduced_chi2, rtol=1e-9)
            assert batch.explained[i] == f.explained
            assert batch.goodness[i].dof == f.goodness.dof


# Error bars with a known noise: tiny scenes, two problems, the second with a step its model
# cannot explain (its error bars are inflated by its reduced chi^2). Reference: separate
# `ds.fit` of each problem (covariance, stderr, reduced chi^2, verdict to 1e-9).
SIGMA = 0.01


def _noisy(clean, seed=3):
    rng = np.random.default_rng(seed)
    images = clean + SIGMA * rng.normal(size=clean.shape)
    images[1] += 0.1 * (np.arange(clean.shape[2])[None, :, None] >= clean.shape[2] // 2)
    return images


def _separate_fits(scene, images, free_fn):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)          # problem 1: not explained
        return [ds.fit(scene, images[i], free=free_fn, noise=SIGMA, progress=False)
                for i in range(len(images))]


def test_error_bars_equal_separate_fits_gbuffer_scene_underdetermined():
    # The material's and the light's diffuse colours are both free: only their products are
    # determined (3 of the 7 free components are not), so the goodness's dof counts the 4
    # determined directions, as `fit` does, and their rows of the covariance are inf.
    g = sphere_gbuffer(8, 8, center=(0.0, 0.0, -3.0))
    scene = ds.Scene(g, [LIGHT], P0[1], global_ambient=0.1, local_viewer=True)
    fr = lambda s: (s.material.diffuse, s.lights[0].diffuse, s.material.shininess)  # noqa: E731
    clean = np.stack([np.asarray(ds.render(s))[..., :3] for s in _truths(scene)[:2]])
    images = _noisy(clean)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        r = ds.fit_batch(scene, images, free=fr, noise=SIGMA)
        r_off = ds.fit_batch(scene, images, free=fr, noise=SIGMA, uncertainty=False)
    fits = _separate_fits(scene, images, fr)
    np.testing.assert_array_equal(r.steps, [f.steps for f in fits])
    np.testing.assert_array_equal(r.explained, [True, False])
    np.testing.assert_array_equal(r.stderr_inflated, [False, True])
    assert [g.dof for g in r.goodness] == [clean[0].size - 4] * 2
    assert np.isinf(r.stderr.material.diffuse).all() and np.isfinite(r.stderr.material.shininess).all()
    _assert_error_bars_equal(r, fits, fr)
    # without error bars: no covariance, and every free component counted (as fit does)
    assert r_off.stderr is None and r_off.covariance is None and not r_off.stderr_inflated.any()
    assert [g.dof for g in r_off.goodness] == [clean[0].size - 7] * 2
    np.testing.assert_array_equal(r_off.loss, r.loss)


def test_error_bars_equal_separate_fits_mesh_scene():
    scene = mesh_scene(size=12, subdivisions=1)
    clean = np.stack([np.asarray(ds.render(s))[..., :3] for s in _truths(scene)[:2]])
    images = _noisy(clean)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        r = ds.fit_batch(scene, images, free=FREE_S, noise=SIGMA)
    fits = _separate_fits(scene, images, FREE_S)
    np.testing.assert_array_equal(r.steps, [f.steps for f in fits])
    np.testing.assert_array_equal(r.explained, [True, False])
    np.testing.assert_array_equal(r.stderr_inflated, [False, True])
    _assert_error_bars_equal(r, fits, lambda s: (s.material.diffuse, s.material.shininess))


def test_mesh_scene_with_fixed_coverage_rasterizes_once_on_the_host(monkeypatch):
    scene = mesh_scene()
    targets = np.stack([np.asarray(ds.render(s)) for s in _truths(scene)[:2]])
    calls = []
    original = scene_module.rasterize
    monkeypatch.setattr(scene_module, "rasterize", lambda mesh, **k: calls.append(
        is_concrete(mesh.vertices)) or original(mesh, **k))
    r = ds.fit_batch(scene, targets, free=FREE_S)
    assert calls.count(True) == 1          # (a traced call only probes the render's shape)
    assert r.converged.all() and r.capacity is None and r.limits is None
    np.testing.assert_allclose(r.params.material.diffuse, KD[:2], rtol=1e-7)


# Free camera leaves move coverage: each problem's start is counted on the host. Only the
# translation column of the model-view matrix moves (bounds with lower == upper pin the rest).
_LO, _HI = np.eye(4), np.eye(4)
_LO[:3, 3], _HI[:3, 3] = -np.inf, np.inf
PIN = [(lambda s: s.camera.model_view, _LO, _HI)]
FREE_MOVE = lambda s: (s.material.diffuse, s.camera.model_view)  # noqa: E731
# Problem 0 starts far away and its truth needs more slots than its own capacity (its fit
# stops at that limit, below the batch's static capacity); problem 1 starts as far, with the
# same capacity, and converges within it (so the two separate fits share one compiled solve);
# problem 2 starts near, with twice the capacity: the batch's.
T_STARTS = [(0.2, -0.15, -8.0), (0.0, 0.1, -7.5), (0.0, 0.1, -4.0)]
T_TRUTHS = [(0.1, -0.05, -3.0), (0.05, 0.0, -7.2), (0.05, 0.0, -4.2)]


def test_mesh_scene_moving_coverage_counts_every_start_and_equals_separate_fits():
    starts = [mesh_scene(START_M, t) for t in T_STARTS]
    own = [slot_capacity(s) for s in starts]
    assert len({c for c, _ in own}) == 1       # one tile side: the limits are the fits' own
    assert own[0] == own[1] and own[2][1] > own[0][1]
    # the targets through one compiled render (eagerly, every frame's slot count would
    # compile its own operations); spare slots do not change a frame that fits
    draw = jax.jit(SceneRender(4, own[2][1], own[2][0]))
    targets = np.stack([np.asarray(draw(mesh_scene(
        eqx.tree_at(lambda m: m.diffuse, START_M, jnp.asarray(KD[i])), t), None))
        for i, t in enumerate(T_TRUTHS)])
    scene = eqx.tree_at(lambda s: s.camera.model_view, starts[0],
                        jnp.stack([s.camera.model_view for s in starts]))
    with pytest.warns(RuntimeWarning, match="problem 0: the fitted scene needs"):
        r = ds.fit_batch(scene, targets, free=FREE_MOVE, bounds=PIN, uncertainty=False)
    np.testing.assert_array_equal(r.limits, [cap for _, cap in own])
    assert r.capacity == max(cap for _, cap in own) > own[0][1]
    assert [i for i, _ in r.notes] == [0]
    for i, s in enumerate(starts[:2]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # problem 0 ends at its capacity
            f = ds.fit(s, targets[i], free=FREE_MOVE, bounds=PIN, progress=False,
                       uncertainty=False)
        assert r.steps[i] == f.steps
        np.testing.assert_allclose(r.loss[i], f.loss, rtol=1e-9, atol=1e-20)
        np.testing.assert_allclose(r.params.camera.model_view[i], f.params.camera.model_view,
                                   rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(r.params.material.diffuse[i], f.params.material.diffuse,
                                   rtol=1e-9, atol=1e-12)
    assert r.loss[0] > 1.0                                     # stopped at its limit
    assert r.converged[1:].all() and r.loss[1:].max() < 1e-12     # within their capacities
    np.testing.assert_allclose(r.params.camera.model_view[1:, :3, 3], T_TRUTHS[1:], atol=1e-7)
    np.testing.assert_allclose(r.params.material.diffuse[1:], KD[1:3], atol=1e-7)


def test_capacity_and_tile_side_do_not_change_the_coverage():
    # the batch's shared capacity (and tile side) against each problem's own: the fragments of
    # a frame that fits, and so its render, are the same to the bit
    scene = mesh_scene(START_M, T_STARTS[2])
    chunk, cap = slot_capacity(scene)
    want = ds.rasterize_scene(scene)
    for c, k in [(chunk, 4 * cap), (8, 2 * cap)]:
        got = jax.jit(lambda s, c=c, k=k: ds.rasterize_scene(s, capacity=k, chunk=c,
                                                              on_overflow="flag"))(scene)
        for field in ("triangle_id", "barycentric", "depth", "front_facing"):
            np.testing.assert_array_equal(np.asarray(getattr(got, field)),
                                          np.asarray(getattr(want, field)))
        assert int(got.n_chunks) <= k


def test_batched_leaves_where_b_equals_a_colour_length():
    # B = 3 light positions (3, 3) beside a shared (3,) diffuse. Both have a leading 3 and the
    # (3, 3) positions even render one target's shape, so the batch is said: batched=True takes
    # the largest set of free leaves whose slices render (the positions: a diffuse sliced to a
    # scalar does not), or `batched` selects them.
    pos = np.array([[2.0, 2.0, 1.0], [1.0, 2.5, 1.5], [-1.0, 2.0, 2.0]])
    lights = [ds.PointLight(position=pos, ambient=0.2, diffuse=(1.0, 0.9, 0.8), specular=1.0)]
    truth = ds.Material(diffuse=KD[0], specular=0.5, shininess=15.0)
    targets = np.stack([np.asarray(render(([eqx.tree_at(lambda l: l.position, lights[0],
                                                        jnp.asarray(p))], truth)))
                        for p in pos])
    fr = lambda p: (p[0][0].position, p[1].diffuse)  # noqa: E731
    p0 = (lights, P0[1])
    r = ds.fit_batch(render, p0, targets, free=fr, batched=True)
    r2 = ds.fit_batch(render, p0, targets, free=fr, batched=lambda p: p[0][0].position)
    assert r.converged.all() and r.params[1].diffuse.shape == (3, 3)
    np.testing.assert_allclose(r.params[1].diffuse, np.broadcast_to(KD[0], (3, 3)), rtol=1e-7)
    np.testing.assert_allclose(r.params[0][0].position, pos, rtol=1e-7)
    np.testing.assert_array_equal(r2.params[0][0].position, r.params[0][0].position)
    with pytest.raises(ValueError, match="`batched` selects leaves that `free` does not"):
        ds.fit_batch(render, p0, targets, free=lambda p: p[1].diffuse,
                     batched=lambda p: p[0][0].position)


def test_targets_with_noise_give_each_problem_its_goodness_of_fit():
    # Reference: separate fits of the same Targets (their reduced chi^2 and verdict); problem 2
    # has a step the model cannot explain, problem 1 NaN pixels outside its mask.
    from diffshade.fitting.targets import Target

    scene = mesh_scene()
    rng = np.random.default_rng(1)
    clean = np.stack([np.asarray(ds.render(s))[..., :3] for s in _truths(scene)])
    sigma = np.array([0.01, 0.02, 0.01, 0.015])
    images = clean + rng.normal(size=clean.shape) * sigma[:, None, None, None]
    images[2] += 0.05 * (np.arange(24)[None, :, None] > 12)
    masks = np.ones(images.shape[:3], bool)
    masks[1, :4] = False
    images[1, :4] = np.nan
    items = [Target(image=images[i], mask=masks[i], noise=sigma[i]) for i in range(B)]
    r = ds.fit_batch(scene, items, free=FREE_S)
    stacked = Target(image=images, mask=masks, noise=sigma[:, None, None, None])
    r2 = ds.fit_batch(scene, stacked, free=FREE_S)
    r3 = ds.fit_batch(scene, images, free=FREE_S, mask=masks, noise=sigma)
    np.testing.assert_array_equal(r.explained, [True, True, False, True])
    for other in (r2, r3):
        np.testing.assert_array_equal(other.reduced_chi2, r.reduced_chi2)
        np.testing.assert_array_equal(other.params.material.diffuse, r.params.material.diffuse)
    for i in range(B):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)     # problem 2: not explained
            f = ds.fit(scene, items[i], free=FREE_S, progress=False)
        assert r.steps[i] == f.steps and r.explained[i] == f.explained
        np.testing.assert_allclose(r.reduced_chi2[i], f.reduced_chi2, rtol=1e-9)
        np.testing.assert_allclose(r.loss[i], f.loss, rtol=1e-9)
        np.testing.assert_allclose(r.params.material.diffuse[i], f.params.material.diffuse,
                                   rtol=1e-9, atol=1e-12)
    assert ds.fit_batch(scene, clean, free=FREE_S).reduced_chi2 is None


@pytest.mark.parametrize(("args", "kwargs", "match"), [
    ((render, P0, TARGETS), dict(capacity=64), "`capacity` applies to fit_batch\\(scene"),
    ((mesh_scene(), np.zeros((2, 24, 24, 3))), dict(capacity=1, free=FREE_MOVE),
     "below the .* that the start scene needs"),
    ((mesh_scene(), np.zeros((2, 16, 16, 3))), {}, "24x24"),
    ((render, P0, TARGETS), dict(noise=-1.0), "`noise`"),
])
def test_scene_batch_errors_name_the_argument(args, kwargs, match):
    kwargs = {"free": FREE_S if isinstance(args[0], ds.Scene) else free, **kwargs}
    with pytest.raises(ValueError, match=match):
        ds.fit_batch(*args, **kwargs)
