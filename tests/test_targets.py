"""Fit targets as images come (8-bit, sRGB, clipped) and the goodness of fit.

References, none written here: the sRGB curve of IEC 61966-2-1 (its closed form and its
published constants), the variance of a uniform rounding error (step^2 / 12), scipy's
`curve_fit` (its covariance with `absolute_sigma=True`, and with `absolute_sigma=False`, which
scales by the reduced chi^2) and scipy's chi-squared quantiles; and recovery of a known truth.
"""

import warnings

import equinox as eqx
import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize, stats

import diffshade as ds
from diffshade import cli
from diffshade.fitting.scene_fit import fit_scene
from diffshade.io import save_png

Q = 1.0 / (255.0 * np.sqrt(12.0))          # the standard deviation of rounding to 1/255


# ----------------------------------------------------------------------------------------------
# load_target


def test_linear_png_records_its_encoding_and_is_censored_at_both_ends(tmp_path):
    img = np.full((4, 5, 4), 0.5)
    img[0, 0, :3] = 1.7          # clipped highlight
    img[1, 1, :3] = 0.0          # black
    img[..., 3] = 0.5
    img[0, 0, 3] = 1.0           # opaque
    path = save_png(tmp_path / "a.png", img)
    assert iio.immeta(path)["gamma"] == pytest.approx(1.0)       # gAMA chunk written
    t = ds.load_target(path)
    assert t.image.shape == (4, 5, 4)
    np.testing.assert_allclose(t.image[2, 2, :3], 128 / 255)
    assert float(t.noise) == pytest.approx(Q)
    assert t.censored[0, 0].tolist() == [1, 1, 1, 1]
    assert t.censored[1, 1].tolist() == [-1, -1, -1, 0]
    assert t.censored[2, 2].tolist() == [0, 0, 0, 0]
    assert t.mask is None


def test_srgb_decoding_and_its_noise(tmp_path):
    codes = np.arange(256, dtype=np.uint8)
    raw = np.stack([codes, codes[::-1], codes], -1).reshape(16, 16, 3)
    path = tmp_path / "photo.png"
    iio.imwrite(path, raw)                     # no gAMA / sRGB record
    lin = ds.load_target(path)                 # no record: the project's linear convention
    np.testing.assert_allclose(lin.image, raw / 255.0)
    t = ds.load_target(path, encoding="srgb")
    v = raw / 255.0
    # IEC 61966-2-1: linear = v / 12.92 below 0.04045, ((v + 0.055) / 1.055)^2.4 above
    expect = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(t.image, expect, rtol=1e-12, atol=1e-15)
    # the noise is the rounding noise carried through the curve's slope (central difference)
    h = 1e-6
    f = lambda x: np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)  # noqa: E731
    slope = (f(v + h) - f(v - h)) / (2 * h)
    inner = (raw > 0) & (raw < 255) & (np.abs(v - 0.04045) > 2 * h)
    np.testing.assert_allclose(t.noise[inner], Q * slope[inner], rtol=1e-6)
    assert (t.censored == 1).sum() == 3 and (t.censored == -1).sum() == 3


def test_npy_targets_are_linear_uncensored_and_of_unknown_noise(tmp_path):
    a = np.random.default_rng(0).random((6, 7, 3)) * 2.0
    np.save(tmp_path / "t.npy", a)
    t = ds.load_target(tmp_path / "t.npy")
    np.testing.assert_array_equal(t.image, a)
    assert t.noise is None and t.censored is None
    t = ds.load_target(tmp_path / "t.npy", noise=0.01, mask=a[..., 0] > 0.5)
    assert float(t.noise) == 0.01 and t.mask.shape == (6, 7)


def test_load_target_errors_name_the_culprit(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        ds.load_target(tmp_path / "empty.png")
    with pytest.raises(FileNotFoundError, match="none.png"):
        ds.load_target(tmp_path / "none.png")
    save_png(tmp_path / "a.png", np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match="encoding"):
        ds.load_target(tmp_path / "a.png", encoding="gamma22")
    with pytest.raises(ValueError, match="noise"):
        ds.load_target(tmp_path / "a.png", noise=-1.0)
    with pytest.raises(ValueError, match="mask"):
        ds.load_target(tmp_path / "a.png", mask=np.ones((3, 3), bool))


# ----------------------------------------------------------------------------------------------
# The goodness of fit and the error bars against scipy's curve_fit


def _line_problem(mismatch=0.0, sigma=0.05, n=200, seed=1):
    x = np.linspace(0.0, 1.0, n)
    noise = np.random.default_rng(seed).normal(0.0, sigma, n)
    y = 0.3 + 1.7 * x + mismatch * np.sin(6 * x) + noise
    render = lambda p, _=None: p[0] + p[1] * jnp.asarray(x)  # noqa: E731
    return x, y, render


@pytest.mark.parametrize("mismatch", [0.0, 0.3])
def test_covariance_and_reduced_chi2_match_curve_fit(mismatch):
    sigma = 0.05
    x, y, render = _line_problem(mismatch, sigma)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = ds.fit(lambda p: render(p), jnp.array([0.0, 0.0]), jnp.asarray(y),
                     free=lambda p: p, noise=sigma, progress=False)
    popt, pcov_abs = optimize.curve_fit(lambda t, a, b: a + b * t, x, y,
                                        sigma=np.full_like(x, sigma), absolute_sigma=True)
    _, pcov_rel = optimize.curve_fit(lambda t, a, b: a + b * t, x, y,
                                     sigma=np.full_like(x, sigma), absolute_sigma=False)
    np.testing.assert_allclose(np.asarray(res.params), popt, rtol=1e-7)
    chi2 = np.sum(((popt[0] + popt[1] * x - y) / sigma) ** 2)
    assert res.reduced_chi2 == pytest.approx(chi2 / (x.size - 2), rel=1e-7)
    limit = stats.chi2.ppf(0.999, x.size - 2) / (x.size - 2)
    assert res.explained is bool(chi2 / (x.size - 2) <= limit)
    assert res.explained is (mismatch == 0.0)
    if res.explained:
        np.testing.assert_allclose(res.covariance, pcov_abs, rtol=1e-6)
        assert not res.stderr_inflated
        assert not [w for w in caught if issubclass(w.category, UserWarning)]
    else:
        # not explained: inflated by the reduced chi^2, as curve_fit(absolute_sigma=False)
        np.testing.assert_allclose(res.covariance, pcov_rel, rtol=1e-6)
        assert res.stderr_inflated
        assert "does not explain" in res.message and "RMS residual" in res.message
        assert any("does not explain" in str(w.message) for w in caught
                   if issubclass(w.category, UserWarning))
        assert res.converged           # the solver stopped properly all the same


def test_unknown_noise_leaves_goodness_untested():
    x, y, render = _line_problem()
    res = ds.fit(lambda p: render(p), jnp.array([0.0, 0.0]), jnp.asarray(y),
                 free=lambda p: p, progress=False)
    assert res.explained is None and res.reduced_chi2 is None and res.noise is None


def test_max_steps_must_be_positive():
    x, y, render = _line_problem()
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="max_steps"):
            ds.fit(lambda p: render(p), jnp.array([0.0, 0.0]), jnp.asarray(y),
                   free=lambda p: p, progress=False, max_steps=bad)


# ----------------------------------------------------------------------------------------------
# Scene fits from 8-bit, sRGB and clipped targets


@pytest.fixture(scope="module")
def scenes():
    light = ds.PointLight(position=(1.5, 2.0, 3.0), ambient=0.2, diffuse=1.0, specular=1.0)
    mat = ds.Material(ambient=0.2, diffuse=(0.8, 0.2, 0.2), specular=0.5, shininess=20.0)
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                            fov_y=45.0, width=48, height=48, near=0.1, far=10.0)
    start = ds.Scene(ds.tetra_sphere(3), [light], mat, cam, shading="phong")
    truth = eqx.tree_at(lambda s: (s.material.diffuse, s.lights[0].position), start,
                        (jnp.array([0.3, 0.6, 0.4]), jnp.array([-1.0, 1.5, 2.5])))
    return start, truth




def _fit(scene, target):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return fit_scene(scene, target, lambda s: (s.material.diffuse, s.lights[0].position),
                             progress=False)


def _errors(res, truth):
    got = np.concatenate([np.asarray(res.params.material.diffuse),
                          np.asarray(res.params.lights[0].position)])
    want = np.concatenate([np.asarray(truth.material.diffuse),
                           np.asarray(truth.lights[0].position)])
    se = np.concatenate([np.asarray(res.stderr.material.diffuse),
                         np.asarray(res.stderr.lights[0].position)])
    return got - want, se


@pytest.mark.parametrize("encoding", ["linear", "srgb"])
def test_clipped_8bit_targets_recover_the_truth_within_their_error_bars(scenes, tmp_path,
                                                                         encoding):
    start, truth = scenes
    img = np.asarray(ds.render(truth))[..., :3]
    assert np.mean(img >= 1.0) > 0.005                   # the highlight is clipped
    path = tmp_path / "target.png"
    if encoding == "linear":
        save_png(path, img)
    else:     # a "photograph": sRGB-encoded by the standard's curve, no record in the file
        v = np.clip(img, 0, 1)
        enc = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)
        iio.imwrite(path, np.round(enc * 255).astype(np.uint8))
    target = ds.load_target(path, encoding=None if encoding == "linear" else "srgb")
    res = _fit(start, target)
    err, se = _errors(res, truth)
    assert res.converged and res.explained is True, res.message
    assert np.all(np.abs(err) <= 4 * se), (err, se)
    assert np.all(np.abs(err) < 0.02)          # at 48x48 the quantisation limit is ~1e-2
    # the same file as a plain array (no censoring, no noise): the clipped highlight pulls
    plain = _fit(start, target.image)
    perr, _ = _errors(plain, truth)
    assert np.max(np.abs(perr)) > 20 * np.max(np.abs(err))


@pytest.mark.parametrize("mismatch", ["missing light", "phong vs blinn", "gouraud vs phong"])
def test_model_mismatches_are_not_explained(scenes, tmp_path, mismatch):
    start, truth = scenes
    if mismatch == "missing light":
        truth = truth.replace(lights=[truth.lights[0], ds.DirectionalLight(
            direction=(-1.0, -0.5, 1.0), diffuse=0.3, specular=0.0, ambient=0.0)])
    elif mismatch == "phong vs blinn":
        truth = truth.replace(model="phong")
    else:
        truth = truth.replace(shading="gouraud")
    path = save_png(tmp_path / "t.png", np.asarray(ds.render(truth))[..., :3])
    res = _fit(start, ds.load_target(path))
    assert res.explained is False, res.message
    assert res.reduced_chi2 > 1.1 and res.stderr_inflated
    assert "does not explain the target" in res.message


def test_command_exit_status_says_whether_the_target_is_explained(scenes, tmp_path, capsys):
    start, truth = scenes
    ds.save_scene(start, tmp_path / "start.toml")
    save_png(tmp_path / "good.png", np.asarray(ds.render(truth))[..., :3])
    code = cli.main(["fit", str(tmp_path / "good.png"), str(tmp_path / "start.toml"),
                     "--free", "material.diffuse", "--free", "lights[0].position",
                     "-o", str(tmp_path / "f.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "reduced chi^2" in out and "explains the target" in out
    fitted = ds.load_scene(tmp_path / "f.toml")
    np.testing.assert_allclose(np.asarray(fitted.lights[0].position), [-1.0, 1.5, 2.5],
                               atol=0.02)
    # only the diffuse colour free: the light is wrong, the model cannot explain the image
    code = cli.main(["fit", str(tmp_path / "good.png"), str(tmp_path / "start.toml"),
                     "--free", "material.diffuse", "-o", str(tmp_path / "g.toml")])
    out, err = capsys.readouterr()
    assert code == 3
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "does not explain the target" in lines[0], err
    assert (tmp_path / "g.toml").is_file()                 # the fit is still written
    # a mask that leaves out the highlight's neighbourhood, and an explicit noise
    mask = np.ones((48, 48), np.uint8)
    mask[:24] = 0
    iio.imwrite(tmp_path / "mask.png", mask * 255)
    code = cli.main(["fit", str(tmp_path / "good.png"), str(tmp_path / "start.toml"),
                     "--free", "material.diffuse", "--free", "lights[0].position",
                     "--mask", str(tmp_path / "mask.png"), "--noise", "0.002",
                     "-o", str(tmp_path / "m.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    for bad, culprit in ((["--noise", "-1"], "--noise"), (["--encoding", "gamma"], "--encoding"),
                         (["--mask", str(tmp_path / "none.png")], "none.png")):
        code = cli.main(["fit", str(tmp_path / "good.png"), str(tmp_path / "start.toml"),
                         "--free", "material.diffuse", *bad, "-o", str(tmp_path / "x.toml")])
        _, err = capsys.readouterr()
        assert code == 2 and culprit in err, err


def test_real_opengl_8bit_target_is_explained_and_recovered(scenes, tmp_path):
    """Reference: Mesa llvmpipe's GLSL per-fragment render of the truth, written as an 8-bit
    PNG the way a GL application would read its framebuffer back (rounded to 1/255, clipped):
    the fit must recover the truth within its error bars and find the residual to be noise."""
    import gl_reference as glr

    glr.require_gl()
    start, truth = scenes
    m = truth.geometry
    img = glr.render_glsl(np.asarray(m.vertices), np.asarray(m.normals), np.asarray(m.faces),
                          truth.lights, truth.material, np.asarray(truth.camera.model_view),
                          np.asarray(truth.camera.projection), 48, 48, shading="phong",
                          global_ambient=0.2)
    assert np.mean(img[..., :3] > 1.0) > 0.005                  # a clipped highlight
    iio.imwrite(tmp_path / "mesa.png", ds.to_uint8(img[..., :3]))   # no gAMA: linear
    res = _fit(start, ds.load_target(tmp_path / "mesa.png"))
    err, se = _errors(res, truth)
    assert res.explained is True, res.message
    assert np.all(np.abs(err) <= 4 * se), (err, se)
