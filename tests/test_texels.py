"""fit_texels and woodham: per-texel photometric stereo.

References: the maps that generated each synthetic image set (known by construction), images
rendered with `diffshade.shade` (the lighting equation's own tests hold it to OpenGL) and
images of a glossy height field rendered by Mesa's llvmpipe with a per-fragment GLSL shader
(`diffshade.reference.glsl`, nobody here wrote the rasterizer or the interpolation); Woodham's
closed form is checked for exactness on Lambertian data. All problems share one light count,
image size and layout, so that the compiled solve is reused.
"""

import numpy as np
import pytest

import diffshade as ds
import gl_reference as glr

H = W = 16


def sphere(h=H, w=W, radius2=0.8):
    x = (np.arange(w) + 0.5) / w * 2 - 1
    y = 1 - (np.arange(h) + 0.5) / h * 2
    gx, gy = np.meshgrid(x, y)
    r2 = gx**2 + gy**2
    mask = r2 < radius2
    n = np.stack([gx, gy, np.sqrt(np.maximum(1 - r2, 0.0))], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    points = np.stack([gx, gy, np.zeros_like(gx)], -1)
    return gx, gy, n, mask, points


GX, GY, NORMALS, MASK, POINTS = sphere()
KD = np.stack([0.3 + 0.4 * (GX > 0), 0.5 + 0.2 * GY, 0.4 + 0.1 * GX], -1)
KS = np.stack([0.4 + 0.1 * GY] * 3, -1) * np.array([1.0, 0.9, 0.8])
SHININESS = 20.0 + 10.0 * GX


def ring_lights(k=12):
    """Two rings of directional lights at different elevations (highlights over the sphere)."""
    out = []
    for i in range(k):
        a = 2 * np.pi * i / (k // 2) + (0.3 if i >= k // 2 else 0.0)
        tilt = 0.35 if i < k // 2 else 0.9
        out.append(ds.DirectionalLight(direction=(tilt * np.cos(a), tilt * np.sin(a), 1.0),
                                       diffuse=1.0, specular=1.0))
    return out


LIGHTS = ring_lights()


def spiral_lights(k=12):
    """k directional lights on a spiral (azimuth steps of 137.5 degrees, elevation 80 down to
    42 degrees), as in experiments/photometric_stereo.py."""
    out = []
    for i in range(k):
        a = np.radians(137.5) * i
        t = np.tan(np.radians(10.0 + 38.0 * i / (k - 1)))
        out.append(ds.DirectionalLight(direction=(t * np.cos(a), t * np.sin(a), 1.0)))
    return out


SPIRAL = spiral_lights()


def height_field(gx, gy):
    """A glossy test surface: a sine pattern and a bump (heights (n,), normals (n, 3))."""
    g = 0.2 * np.exp(-((gx - 0.3) ** 2 + (gy + 0.2) ** 2) / 0.1)
    zx = 0.45 * np.cos(3 * gx + 0.5) * np.cos(2.5 * gy) - 20 * (gx - 0.3) * g
    zy = -0.375 * np.sin(3 * gx + 0.5) * np.sin(2.5 * gy) - 20 * (gy + 0.2) * g
    z = 0.15 * np.sin(3 * gx + 0.5) * np.cos(2.5 * gy) + g
    n = np.stack([-zx, -zy, np.ones_like(zx)], -1)
    return z, n / np.linalg.norm(n, axis=-1, keepdims=True)


HF_NORMALS = height_field(GX, GY)[1]
HF_KD = np.stack([0.6 + 0.1 * GX, 0.45 + 0 * GX, 0.3 + 0.1 * GY], -1)


def images(lights, kd=KD, ks=KS, s=SHININESS, normals=NORMALS, points=POINTS, model="blinn"):
    mat = ds.Material(ambient=0.0, diffuse=kd, specular=ks, shininess=s)
    return np.stack([np.asarray(ds.shade(points, normals, light, mat, model=model,
                                         global_ambient=0.0)) for light in lights])


IMAGES = images(LIGHTS)


@pytest.fixture(scope="module")
def noise_free():
    return ds.fit_texels(IMAGES, LIGHTS, mask=MASK, progress=False, max_steps=300)


def test_woodham_exact_on_lambertian_data():
    lights = [ds.DirectionalLight(direction=d, diffuse=(1.0, 0.9, 0.8))
              for d in [(0.9, 0.1, 1.0), (-0.8, 0.5, 1.0), (0.1, -0.9, 1.0), (0.5, 0.6, 1.0),
                        (-0.6, -0.6, 1.0), (1.5, -0.2, 0.6)]]
    imgs = images(lights, ks=0.0)
    assert (imgs[:, MASK] == 0).any(), "the data should contain attached shadows"
    n, kd = ds.woodham(imgs, lights, mask=MASK)
    assert np.isnan(n[~MASK]).all() and np.isnan(kd[~MASK]).all()
    assert np.nanmax(np.abs(n[MASK] - NORMALS[MASK])) < 1e-12
    assert np.nanmax(np.abs(kd[MASK] - KD[MASK])) < 1e-12
    assert not np.isnan(n[MASK]).any()


def test_recovers_the_maps_noise_free(noise_free):
    r = noise_free
    m = MASK
    assert r.converged[m].all() and not r.converged[~m].any()
    assert np.isnan(r.diffuse[~m]).all() and np.isnan(r.normals[~m]).all()
    assert np.max(np.abs(r.diffuse[m] - KD[m])) < 1e-4
    assert np.max(np.abs(r.specular[m] - KS[m])) < 1e-4
    assert np.max(np.abs(r.shininess[m] - SHININESS[m]) / SHININESS[m]) < 1e-4
    assert np.max(np.abs(r.normals[m] - NORMALS[m])) < 1e-4
    assert np.allclose(np.linalg.norm(r.normals[m], axis=-1), 1.0, atol=1e-12)
    assert r.diffuse.shape == (H, W, 3) and r.shininess.shape == (H, W)
    assert r.loss[m].max() < 1e-20
    assert np.isfinite(r.diffuse_stderr[m]).all() and r.diffuse_stderr[m].max() < 1e-8
    assert r.explained[m].all() and r.specular_determined[m].all()
    assert not r.explained[~m].any() and np.isnan(r.noise_floor[~m]).all()


def test_zero_specular_is_reached_exactly():
    ks = np.where((GX < 0)[..., None], 0.0, KS)
    imgs = images(LIGHTS, ks=ks)
    r = ds.fit_texels(imgs, LIGHTS, mask=MASK, progress=False, max_steps=300)
    zero = MASK & (GX < 0)
    assert r.converged[MASK].all()
    # ks >= 0 holds everywhere; where the truth is 0 the fitted specular light is nil (a ks of
    # 1e-8 under a shininess of 100 is below the float64 rounding floor of the images)
    assert np.all(r.specular[MASK] >= 0.0) and np.all(r.shininess[MASK] >= 0.0)
    spec = images(LIGHTS, kd=0.0, ks=np.nan_to_num(r.specular), s=np.nan_to_num(r.shininess),
                  normals=np.where(MASK[..., None], r.normals, NORMALS))
    assert np.max(spec[:, zero]) < 1e-12
    assert np.max(np.abs(r.diffuse[zero] - KD[zero])) < 1e-10
    assert np.max(np.abs(r.normals[zero] - NORMALS[zero])) < 1e-10


@pytest.mark.parametrize("model", ["blinn", "phong"])
def test_image_model_is_shade_for_every_light_type(model):
    """The per-texel image model (one vectorized expression for all K lights) is the lighting
    equation of `shade`, attenuation and spot factor included."""
    import jax
    import jax.numpy as jnp

    from diffshade.fitting import texels

    lights = [
        ds.DirectionalLight(direction=(0.3, 0.2, 1.0), diffuse=(1.0, 0.9, 0.8), specular=0.6),
        ds.PointLight(position=(0.5, 0.5, 2.0), diffuse=(1.0, 0.8, 0.6), specular=0.7,
                      attenuation=(1.0, 0.1, 0.05)),
        ds.SpotLight(position=(-0.5, 0.2, 2.5), direction=(0.2, 0.0, -1.0), cutoff=40.0,
                     exponent=4.0, softness=5.0, diffuse=1.2, specular=1.0),
        ds.SpotLight(position=(0.1, -0.3, 1.0), direction=(0.0, 0.3, -1.0), cutoff=25.0,
                     exponent=2.0, diffuse=0.8, specular=0.5),
    ]
    table = texels._light_table(lights, jnp.float64)
    rng = np.random.default_rng(1)
    m = 32
    p = rng.uniform(-1, 1, (m, 3)) * (1, 1, 0.2)
    n = rng.normal(size=(m, 3)) + (0, 0, 2)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    kd, ks, s = rng.uniform(0, 1, (m, 3)), rng.uniform(0, 1, (m, 3)), rng.uniform(0, 50, m)

    def one(p, n, kd, ks, s):
        l, scale = texels._light_geometry(p, table)
        return texels._predict(n, l, scale, table, kd, ks, s, model)

    got = jax.vmap(one)(p, n, kd, ks, s)                                   # (m, K, 3)
    mat = ds.Material(ambient=0.0, diffuse=kd, specular=ks, shininess=s)
    want = np.stack([ds.shade(p, n, light, mat, model=model, global_ambient=0.0)
                     for light in lights], 1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_standard_errors_match_the_scatter_under_noise():
    rng = np.random.default_rng(0)
    flat_n = np.broadcast_to([0.2, 0.1, 1.0] / np.linalg.norm([0.2, 0.1, 1.0]), (H, W, 3))
    kd, ks, s = np.array([0.5, 0.4, 0.3]), np.array([0.5, 0.5, 0.5]), 10.0
    clean = images(LIGHTS, kd=kd, ks=ks, s=s, normals=flat_n)
    sigma = 0.01
    noisy = clean + sigma * rng.standard_normal(clean.shape)
    r = ds.fit_texels(noisy, LIGHTS, mask=MASK, progress=False, max_steps=300)
    m = MASK
    assert r.converged[m].mean() > 0.95
    scatter = np.std(r.diffuse[m], axis=0)
    reported = np.median(r.diffuse_stderr[m], axis=0)
    assert np.all((reported > scatter / 1.6) & (reported < scatter * 1.6)), (scatter, reported)
    assert abs(np.mean(r.diffuse[m] - kd)) < 3 * scatter.max()
    angle = np.arccos(np.clip(np.sum(r.normals[m] * flat_n[m], -1), -1, 1))
    rms = np.sqrt(np.mean(angle**2))
    assert 0.5 < np.median(r.normal_stderr[m]) / rms < 2.0


def test_grey_specular_has_equal_channels():
    ks = np.repeat(KS[..., :1], 3, -1)
    imgs = images(LIGHTS[:12], ks=ks)
    r = ds.fit_texels(imgs, LIGHTS, mask=MASK, specular_colour="grey", progress=False,
                      free=("diffuse", "specular"), shininess=SHININESS, max_steps=300)
    m = MASK
    assert np.all(r.specular[m][:, 0] == r.specular[m][:, 1])
    assert np.max(np.abs(r.specular[m] - ks[m])) < 1e-6
    assert np.all(r.shininess[m] == SHININESS[m])


@pytest.mark.parametrize(("kwargs", "match"), [
    (dict(images=np.zeros((12, H, W))), "`images`"),
    (dict(lights=LIGHTS[:5]), "`lights`"),
    (dict(mask=np.ones((H, W + 1), bool)), "`mask`"),
    (dict(free=("diffuse", "gloss")), "`free`"),
    (dict(normals=np.ones((H, W, 2))), "`normals`"),
    (dict(weights=np.ones((3, H, W))), "`weights`"),
    (dict(model="cook"), "`model`"),
    (dict(specular_colour="blue"), "`specular_colour`"),
    (dict(camera=ds.Camera.orthographic(width=8, height=8)), "`camera`"),
    (dict(noise=np.ones((5, H, W))), "`noise`"),
    (dict(noise=-1.0), "`noise`"),
    (dict(restarts=3), "`restarts`"),
])
def test_errors_name_the_argument(kwargs, match):
    args = dict(images=IMAGES, lights=LIGHTS)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ds.fit_texels(args.pop("images"), args.pop("lights"), progress=False, **args)


def test_woodham_needs_three_lights():
    with pytest.raises(ValueError, match="at least 3"):
        ds.woodham(IMAGES[:2], LIGHTS[:2])


# ----------------------------------------------------------------------------------------------
# Wrong basins, the noise floor, restarts, determined and undetermined specular


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def assert_no_wrong_basins(r, normals, mask):
    """The issue's target: 95% of texels within 0.05 degrees, at most 1% over 1 degree, and
    every texel's loss at its noise floor."""
    ang = angle_deg(r.normals, normals)[mask]
    assert np.mean(ang <= 0.05) >= 0.95, np.sort(ang)[-10:]
    assert np.mean(ang > 1.0) <= 0.01, np.sort(ang)[-10:]
    assert r.explained[mask].all()
    assert r.converged[mask].all()


GLOSSY = images(SPIRAL, kd=HF_KD, ks=0.35, s=20.0, normals=HF_NORMALS)
ALL = np.ones((H, W), bool)


@pytest.fixture(scope="module")
def glossy_fits():
    return {rs: ds.fit_texels(GLOSSY, SPIRAL, progress=False, restarts=rs) for rs in (False, True)}


def test_glossy_height_field_wrong_basins_are_restarted(glossy_fits):
    plain, fixed = glossy_fits[False], glossy_fits[True]
    # without restarts: the reported symptom, texels in a narrow-highlight basin that say
    # converged; the noise floor (estimated from the population) flags them
    ang = angle_deg(plain.normals, HF_NORMALS)
    wrong = ang > 1.0
    assert wrong.mean() > 0.02, "the case should reproduce the wrong basins"
    assert plain.converged[wrong].all() and not plain.explained[wrong].any()
    assert np.all(plain.shininess[wrong] > 40) and np.all(plain.loss[wrong] > 1e-4)
    assert plain.explained.mean() > 0.9 and not plain.restarted.any()
    # with restarts: exactly the unexplained texels are restarted, and none stay wrong
    assert np.array_equal(fixed.restarted, ~plain.explained)
    assert_no_wrong_basins(fixed, HF_NORMALS, ALL)
    assert np.all(fixed.loss <= plain.loss)
    assert fixed.loss.max() < 1e-20
    assert np.max(np.abs(fixed.shininess - 20.0)) < 1e-6
    assert fixed.specular_determined.all() and np.isfinite(fixed.shininess_stderr).all()
    assert 0.0 < fixed.noise_estimate < 1e-28


@pytest.fixture(scope="module")
def mesa_height_field():
    """16 x 16 images of the glossy height field rendered by Mesa (GLSL per-fragment
    Blinn-Phong, float32 framebuffer): a mesh with a vertex at every pixel centre (and one ring
    beyond), so that the interpolated normal at each pixel centre is that vertex's normal."""
    glr.require_gl()
    x = (np.arange(-1, W + 1) + 0.5) / W * 2 - 1
    vx, vy = np.meshgrid(x, -x)
    z, nv = height_field(vx, vy)
    verts = np.stack([vx, vy, 0.3 * z - 2.0], -1).reshape(-1, 3)
    idx = np.arange((W + 2) * (H + 2)).reshape(H + 2, W + 2)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3),
                            np.stack([a, c, b], -1).reshape(-1, 3)])
    mat = ds.Material(ambient=0.0, diffuse=(0.6, 0.45, 0.3), specular=0.35, shininess=20.0)
    proj = glr.ortho(-1, 1, -1, 1, 0.5, 10.0)
    imgs = np.stack([glr.render_glsl(verts, nv.reshape(-1, 3), faces, [lt], mat, np.eye(4),
                                     proj, W, H, shading="phong", global_ambient=0.0)[..., :3]
                     for lt in SPIRAL]).astype(np.float64)
    return imgs, nv[1:-1, 1:-1]


def test_mesa_glossy_height_field_no_wrong_basins(mesa_height_field):
    imgs, normals = mesa_height_field
    # the Mesa images are the lighting equation up to float32 rounding and interpolation
    assert np.max(np.abs(imgs - images(SPIRAL, kd=(0.6, 0.45, 0.3), ks=0.35, s=20.0,
                                       normals=normals))) < 1e-5
    r = ds.fit_texels(imgs, SPIRAL, progress=False)
    assert_no_wrong_basins(r, normals, ALL)
    assert r.restarted.any(), "the first solve should leave some texels in a wrong basin"
    # the population's floor is float32 rounding, far below a wrong basin's 1e-2
    assert 1e-18 < r.noise_estimate < 1e-12 and r.loss.max() < 1e-10
    assert np.max(np.abs(r.shininess - 20.0)[r.specular_determined]) < 0.1


def test_noise_floor_given_and_estimated_under_one_percent_noise():
    sigma = 0.01 * GLOSSY.max()
    noisy = GLOSSY + sigma * np.random.default_rng(3).standard_normal(GLOSSY.shape)
    truth = 0.5 * np.sum((noisy - GLOSSY) ** 2, (0, 3))
    given = ds.fit_texels(noisy, SPIRAL, noise=sigma, progress=False)
    estimated = ds.fit_texels(noisy, SPIRAL, progress=False)
    for r in (given, estimated):
        # the global minimum is at or below the truth's loss: no wrong basins left
        assert np.mean(r.loss <= truth * (1 + 1e-9)) >= 0.98
        assert r.explained.mean() >= 0.97 and r.converged.all()
        assert np.all(r.steps < 200)
    assert given.noise_estimate is None
    assert abs(estimated.noise_estimate / sigma**2 - 1) < 0.2
    # the floor: 0.5 sigma^2 (M - P) for M = 36 samples and P = 9 unknowns
    assert np.allclose(given.noise_floor, 0.5 * sigma**2 * (36 - 9))
    # at the noise floor most texels stop there, not at a tolerance of the rounding floor
    assert np.mean(given.reason == ds.fitting.texels.REASONS.index("noise_floor")) > 0.5


FAN = [ds.DirectionalLight(direction=(np.tan(np.radians(25 + 12.5 * (i % 3))) * np.cos(a),
                                      np.tan(np.radians(25 + 12.5 * (i % 3))) * np.sin(a), 1.0))
       for i, a in enumerate(np.radians(np.linspace(-60, 60, 12)))]


def test_specular_determined_and_undetermined():
    """Lights on the +x side only: on the -x side of the sphere no highlight reaches a light
    (ks c^s is all the data say), and where ks = 0 the shininess is anything."""
    ks = np.where((GY > 0.5)[..., None], 0.0, 0.35)
    sigma = 0.002
    clean = images(FAN, kd=KD, ks=ks, s=20.0)
    noisy = clean + sigma * np.random.default_rng(1).standard_normal(clean.shape)
    r = ds.fit_texels(noisy, FAN, mask=MASK, noise=sigma, progress=False)
    peak = images(FAN, kd=0.0, ks=ks, s=20.0).max((0, 3))   # the true highlight peak
    visible, hidden, zero = MASK & (peak > 15 * sigma), MASK & (peak < sigma / 2), MASK & (GY > 0.5)
    assert visible.sum() > 30 and hidden.sum() > 30 and zero.sum() > 20
    assert r.specular_determined[visible].all()
    assert np.isfinite(r.shininess_stderr[visible]).all()
    assert np.max(np.abs(r.shininess[visible] - 20.0) / r.shininess_stderr[visible]) < 5
    assert r.specular_determined[hidden].mean() < 0.05 and not r.specular_determined[zero].any()
    und = MASK & ~r.specular_determined
    assert np.isinf(r.shininess_stderr[und]).all() and np.isinf(r.specular_stderr[und]).all()
    assert np.median(r.specular_peak[hidden]) < 0.1 * np.median(r.specular_peak[visible])
    # undetermined texels stop at the noise floor, well before max_steps
    assert r.converged[MASK].all() and r.steps[und].max() < 100
    assert np.isfinite(r.normal_stderr[MASK]).all() and np.isfinite(r.diffuse_stderr[MASK]).all()


def test_target_mask_noise_and_censored_samples():
    """A Target: its mask and its censored (clipped) samples get weight 0, its noise is the
    floor. The clipped highlights must not pull the fit: the result is that of the unclipped
    samples alone."""
    from diffshade.fitting.targets import Target

    clip = 0.6
    clipped = np.minimum(IMAGES, clip)
    censored = (IMAGES >= clip).astype(np.int8)
    assert 0 < censored.mean() < 0.1
    sample_mask = np.ones(IMAGES.shape[:3], bool)
    sample_mask[0, MASK] = False                        # image 0 unusable everywhere
    target = Target(image=clipped, mask=sample_mask, noise=1e-3, censored=censored)
    r = ds.fit_texels(target, LIGHTS, mask=MASK, progress=False, restarts=False)
    weights = sample_mask[..., None] & (censored == 0)
    ref = ds.fit_texels(IMAGES, LIGHTS, mask=MASK, weights=weights, noise=1e-3,
                        progress=False, restarts=False)
    ok = MASK & r.converged
    assert ok.sum() == MASK.sum()
    for name in ("normals", "diffuse", "loss"):
        np.testing.assert_array_equal(getattr(r, name)[ok], getattr(ref, name)[ok])
    assert r.noise_estimate is None and np.isnan(r.normals[~MASK]).all()
    # (noise-free data: stopped at the stated floor, far closer than its noise allows)
    assert np.max(angle_deg(r.normals, NORMALS)[MASK]) < 1e-2
    # a Target's (H, W) mask leaves texels unsolved
    part = Target(image=IMAGES, mask=MASK & (GX > 0))
    r2 = ds.fit_texels(part, LIGHTS, progress=False, restarts=False)
    assert np.array_equal(r2.mask, MASK & (GX > 0))


def test_restart_starts_tilt_the_normal_and_span_the_shininess_grid():
    import jax.numpy as jnp

    from diffshade.fitting import texels

    n = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.9]])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    tilted = np.asarray(texels._tilted(jnp.asarray(n), (3.0, 8.0), 6))      # (2, 12, 3)
    ang = angle_deg(tilted, n[:, None, :])
    np.testing.assert_allclose(ang[:, :6], 3.0, atol=1e-9)
    np.testing.assert_allclose(ang[:, 6:], 8.0, atol=1e-9)
    assert len({tuple(np.round(v, 9)) for v in tilted[1]}) == 12        # 12 distinct starts
    layout = texels._Layout(diffuse=True, specular=True, shininess=True, normals=True,
                            grey=False)
    table = texels._light_table(LIGHTS, jnp.float64)
    o = jnp.asarray(np.moveaxis(IMAGES, 0, 2)[MASK][:2])
    args = (o, jnp.ones_like(o), jnp.asarray(POINTS[MASK][:2]), table,
            jnp.asarray(NORMALS[MASK][:2]), jnp.zeros((2, 3)), jnp.zeros((2, 3)), jnp.ones(2))
    for stage, normals in ((0, 4), (1, 12)):
        theta, fixed = texels._restart_starts_jit(layout, "blinn", 0.02, stage, *args)
        grid = len(texels._RESTART_SHININESS)
        assert theta.shape == (2, normals * grid, layout.size)
        assert set(np.asarray(fixed[0, :, 6])) == set(texels._RESTART_SHININESS)
        assert np.all(np.asarray(theta[..., :6]) >= 0) and np.isfinite(np.asarray(theta)).all()
