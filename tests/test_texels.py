"""fit_texels and woodham: per-texel photometric stereo.

References: the maps that generated each synthetic image set (known by construction) and images
rendered with `diffshade.shade` (the lighting equation's own tests hold it to OpenGL); Woodham's
closed form is checked for exactness on Lambertian data. All problems share one light count,
image size and layout, so that the compiled solve is reused.
"""

import numpy as np
import pytest

import diffshade as ds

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
])
def test_errors_name_the_argument(kwargs, match):
    args = dict(images=IMAGES, lights=LIGHTS)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ds.fit_texels(args.pop("images"), args.pop("lights"), progress=False, **args)


def test_woodham_needs_three_lights():
    with pytest.raises(ValueError, match="at least 3"):
        ds.woodham(IMAGES[:2], LIGHTS[:2])
