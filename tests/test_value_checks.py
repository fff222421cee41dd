"""Eager value checks: a bad value set by any route (constructor, eqx.tree_at, replace) raises
a ValueError naming the leaf in shade, render (keyword and Scene forms), shade_fragments and fit
(fixed leaves too); under a trace nothing is checked."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade._validate import check_values, nested_checks_done

NAN, INF = float("nan"), float("inf")
W, H = 12, 10
G = ds.sphere_gbuffer(W, H, center=(0.0, 0.0, -3.0))
MESH = ds.icosphere(1)
CAM = ds.Camera.look_at((0.0, 0.0, 3.0), width=W, height=H)
LIGHTS = (ds.PointLight(position=(1.0, 2.0, 3.0), ambient=0.1),
          ds.SpotLight(position=(0.0, 1.0, 3.0), direction=(0.0, -0.3, -1.0), cutoff=40.0,
                       exponent=2.0),
          ds.DirectionalLight(direction=(1.0, 1.0, 1.0), diffuse=0.5))
MAT = ds.Material(specular=0.5, shininess=10.0)
SCENE = ds.Scene(MESH, LIGHTS, MAT, CAM, back_material=MAT)

# (path of the leaf relative to the call, where on a Scene, bad value, message pattern).
# Values are given as JAX arrays, NumPy arrays and Python floats: tree_at takes any of them.
PARAM_CASES = [
    ("lights[0].position", lambda s: s.lights[0].position, jnp.array([NAN, 1.0, 2.0]),
     r"must be finite, got \[nan +1\. +2\.\]"),
    ("lights[0].position", lambda s: s.lights[0].position, np.array([INF, 1.0, 2.0]),
     "must be finite"),
    ("lights[0].ambient", lambda s: s.lights[0].ambient, jnp.array([NAN, 0.0, 0.0]),
     "must be finite"),
    ("lights[0].diffuse", lambda s: s.lights[0].diffuse, jnp.array([-1.0, 1.0, 1.0]),
     "must be >= 0"),
    ("lights[0].specular", lambda s: s.lights[0].specular, jnp.array([1.0, INF, 1.0]),
     "must be finite"),
    ("lights[0].attenuation", lambda s: s.lights[0].attenuation, jnp.array([-1.0, 0.0, 0.0]),
     "must be >= 0"),
    ("lights[0].attenuation", lambda s: s.lights[0].attenuation, jnp.zeros(3),
     r"\(kc, kl, kq\) must not all be 0"),
    ("lights[1].cutoff", lambda s: s.lights[1].cutoff, 120.0,
     r"must be in \[0, 90\] or 180 \(degrees\), got 120\.0"),
    ("lights[1].cutoff", lambda s: s.lights[1].cutoff, jnp.asarray(-5.0),
     r"must be in \[0, 90\] or 180"),
    ("lights[1].cutoff", lambda s: s.lights[1].cutoff, jnp.asarray(NAN), "must be finite"),
    ("lights[1].exponent", lambda s: s.lights[1].exponent, -1.0, "must be >= 0, got -1.0"),
    ("lights[1].softness", lambda s: s.lights[1].softness, jnp.asarray(-2.0), "must be >= 0"),
    ("lights[1].direction", lambda s: s.lights[1].direction, jnp.zeros(3),
     "must be a non-zero direction"),
    ("lights[1].position", lambda s: s.lights[1].position, jnp.array([0.0, NAN, 0.0]),
     "must be finite"),
    ("lights[2].direction", lambda s: s.lights[2].direction, np.zeros(3),
     "must be a non-zero direction"),
    ("lights[2].direction", lambda s: s.lights[2].direction, jnp.array([0.0, 0.0, -INF]),
     "must be finite"),
    ("lights[2].diffuse", lambda s: s.lights[2].diffuse, jnp.array([0.5, -0.5, 0.5]),
     "must be >= 0"),
    ("material.shininess", lambda s: s.material.shininess, -1.0, "must be >= 0, got -1.0"),
    ("material.shininess", lambda s: s.material.shininess, jnp.asarray(NAN), "must be finite"),
    ("material.alpha", lambda s: s.material.alpha, 1.5, r"must be in \[0, 1\], got 1\.5"),
    ("material.diffuse", lambda s: s.material.diffuse, jnp.array([0.8, NAN, 0.8]),
     "must be finite"),
    ("material.ambient", lambda s: s.material.ambient, jnp.array([-1.0, 0.2, 0.2]),
     "must be >= 0"),
    ("material.specular", lambda s: s.material.specular, jnp.array([INF, 0.5, 0.5]),
     "must be finite"),
    ("material.emission", lambda s: s.material.emission, jnp.array([-0.1, 0.0, 0.0]),
     "must be >= 0"),
    ("back_material.shininess", lambda s: s.back_material.shininess, -3.0, "must be >= 0"),
]
# leaves only the scene (and render's keyword form) has
SCENE_CASES = [
    ("global_ambient", lambda s: s.global_ambient, jnp.array([-0.2, 0.2, 0.2]), "must be >= 0"),
    ("background", lambda s: s.background, jnp.array([0.0, 0.0, 0.0, 2.0]),
     r"must be in \[0, 1\]"),
    ("background", lambda s: s.background, jnp.array([NAN, 0.0, 0.0, 1.0]), "must be finite"),
    ("camera.model_view", lambda s: s.camera.model_view, CAM.model_view.at[0, 0].set(NAN),
     "must be finite"),
    ("camera.projection", lambda s: s.camera.projection, CAM.projection.at[2, 3].set(INF),
     "must be finite"),
    ("geometry.vertices", lambda s: s.geometry.vertices, MESH.vertices.at[5, 1].set(NAN),
     "must be finite"),
]
IDS = [f"{c[0]}={c[2]!r}"[:60] for c in PARAM_CASES]
SCENE_IDS = [f"{c[0]}={c[2]!r}"[:60] for c in SCENE_CASES]


def _set(where, value):
    return eqx.tree_at(where, SCENE, value)


def _match(path, pattern):
    return "`" + path.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.") + "` " + pattern


def _kw(scene):
    """The keyword form's arguments of a Scene."""
    return dict(background=scene.background, global_ambient=scene.global_ambient,
                back_material=scene.back_material, two_sided=True)


@pytest.mark.parametrize(("path", "where", "value", "pattern"), PARAM_CASES, ids=IDS)
def test_shade_raises_naming_the_leaf(path, where, value, pattern):
    s = _set(where, value)
    with pytest.raises(ValueError, match=_match(path, pattern)):
        ds.shade(G.points, G.normals, list(s.lights), s.material, two_sided=True,
                 back_material=s.back_material)


@pytest.mark.parametrize(("path", "where", "value", "pattern"), PARAM_CASES + SCENE_CASES,
                         ids=IDS + SCENE_IDS)
def test_render_scene_raises_naming_the_leaf(path, where, value, pattern):
    with pytest.raises(ValueError, match=_match(path, pattern)):
        ds.render(_set(where, value))


@pytest.mark.parametrize(("path", "where", "value", "pattern"), PARAM_CASES + SCENE_CASES,
                         ids=IDS + SCENE_IDS)
def test_render_keyword_raises_naming_the_leaf(path, where, value, pattern):
    s = _set(where, value)
    path = path.replace("camera.", "").replace("geometry.", "mesh.")
    with pytest.raises(ValueError, match=_match(path, pattern)):
        ds.render(s.geometry, list(s.lights), s.material, model_view=s.camera.model_view,
                  projection=s.camera.projection, width=W, height=H, **_kw(s))


@pytest.mark.parametrize(("path", "where", "value", "pattern"),
                         PARAM_CASES + [c for c in SCENE_CASES if "projection" not in c[0]],
                         ids=IDS + [i for i in SCENE_IDS if "projection" not in i])
def test_shade_fragments_raises_naming_the_leaf(path, where, value, pattern):
    frags = ds.rasterize_scene(SCENE)
    s = _set(where, value)
    path = path.replace("camera.", "").replace("geometry.", "mesh.")
    with pytest.raises(ValueError, match=_match(path, pattern)):
        ds.shade_fragments(frags, s.geometry, list(s.lights), s.material,
                           model_view=s.camera.model_view, **_kw(s))


FIT_CASES = [c for c in PARAM_CASES + SCENE_CASES if not c[0].startswith("material.diffuse")]


@pytest.mark.parametrize(("path", "where", "value", "pattern"), FIT_CASES,
                         ids=[f"{c[0]}={c[2]!r}"[:60] for c in FIT_CASES])
def test_fit_checks_fixed_leaves(path, where, value, pattern):
    """A bad fixed leaf raises before the solve (it used to run to 'non-finite loss'); the
    camera and the geometry already when the start is rasterized (`rasterize_scene`)."""
    target = np.zeros((H, W, 3))
    suffix = "" if path.startswith(("camera", "geometry")) else r".*fixed in this fit"
    with pytest.raises(ValueError, match="(?s)" + _match(path, pattern) + suffix):
        ds.fit(_set(where, value), target, free=lambda s: s.material.diffuse, max_steps=2,
               progress=False, uncertainty=False)


def test_fit_render_fn_form_checks_fixed_leaves():
    def render(params):
        lights, material = params
        return ds.shade(G.points, G.normals, lights, material)

    bad = eqx.tree_at(lambda p: p[0][0].position, (list(LIGHTS), MAT),
                      jnp.array([NAN, 1.0, 2.0]))
    with pytest.raises(ValueError, match=r"`\[0\]\[0\]\.position` must be finite"):
        ds.fit(render, bad, np.zeros((H, W, 3)), free=lambda p: p[1].diffuse, max_steps=2,
               progress=False, uncertainty=False)


def test_fit_free_leaf_still_named():
    s = _set(lambda s: s.lights[0].position, jnp.array([NAN, 1.0, 2.0]))
    with pytest.raises(ValueError, match=r"start of `lights\[0\]\.position` must be finite"):
        ds.fit(s, np.zeros((H, W, 3)), free=lambda s: s.lights[0].position, max_steps=2,
               progress=False, uncertainty=False)


def test_fit_fixed_colour_above_one_with_bounded_colours():
    """bounded_colours limits the search of free colours to [0, 1]; a fixed light brighter
    than 1 is a valid value and passes."""
    s = _set(lambda s: s.lights[0].diffuse, jnp.array([2.0, 2.0, 2.0]))
    target = ds.render(s)[..., :3]
    res = ds.fit(s, target, free=lambda s: s.material.diffuse, bounded_colours=True,
                 max_steps=2, progress=False, uncertainty=False)
    assert np.all(np.isfinite(np.asarray(res.params.material.diffuse)))


def test_gbuffer_scene_names_geometry_and_tiles():
    gs = ds.Scene(G, list(LIGHTS), MAT)
    bad = eqx.tree_at(lambda s: s.geometry.points, gs, G.points.at[3, 4, 0].set(NAN))
    with pytest.raises(ValueError, match=r"`geometry\.points` must be finite"):
        ds.render(bad)
    with pytest.raises(ValueError, match=r"`material\.shininess` must be >= 0"):
        ds.render(eqx.tree_at(lambda s: s.material.shininess, SCENE, -1.0), tile=8)


def test_replace_route_is_checked():
    bad_light = eqx.tree_at(lambda l: l.cutoff, LIGHTS[1], 120.0)
    s = SCENE.replace(lights=[LIGHTS[0], bad_light])
    with pytest.raises(ValueError, match=r"`lights\[1\]\.cutoff` must be in \[0, 90\] or 180"):
        ds.render(s)


def test_good_values_pass_and_no_cone_is_valid():
    s = _set(lambda s: s.lights[1].cutoff, jnp.asarray(180.0))
    img = ds.render(s)
    assert img.shape == (H, W, 4) and np.all(np.isfinite(np.asarray(img)))
    rgb = ds.shade(G.points, G.normals, list(s.lights), s.material)
    assert np.all(np.isfinite(np.asarray(rgb)))


def test_nothing_checked_under_a_trace():
    """Under jit the values do not exist yet: no check, no error (check_params is the tool)."""
    bad = eqx.tree_at(lambda l: l.position, LIGHTS[0], jnp.array([NAN, 1.0, 2.0]))
    out = jax.jit(lambda lt: ds.shade(G.points, G.normals, [lt], MAT))(bad)
    assert np.all(np.isnan(np.asarray(out)[np.asarray(G.mask)]))
    with pytest.raises(Exception, match=r"lights\[0\]\.position"):
        jax.jit(lambda s: ds.render(ds.check_params(s), fragments=ds.rasterize_scene(SCENE)))(
            eqx.tree_at(lambda s: s.lights[0].position, SCENE, jnp.array([NAN, 1.0, 2.0])))


def test_check_values_helpers():
    check_values(("lights", list(LIGHTS)), ("material", MAT), ("eye", (0.0, 0.0, 0.0), "real"))
    with pytest.raises(ValueError, match=r"`eye` must be finite"):
        check_values(("eye", (0.0, NAN, 0.0), "real"))
    with pytest.raises(ValueError, match=r"`global_ambient` must be >= 0"):
        check_values(("global_ambient", -1.0, "nonnegative"))
    with nested_checks_done():
        check_values(("eye", (0.0, NAN, 0.0), "real"))        # an outer entry has checked
    with pytest.raises(ValueError, match=r"`eye` must be finite"):
        ds.shade(G.points, G.normals, list(LIGHTS), MAT, eye=(0.0, NAN, 0.0), local_viewer=True)


def test_fitting_domains_api_kept():
    from diffshade.fitting import domains

    assert domains.DOMAIN_BOUNDS["cutoff"] == (0.0, 90.0)
    assert "lights[0].position" in domains.leaf_names(SCENE)
    tree = domains.domain_tree(SCENE)
    assert tree.material.shininess == "positive" and tree.lights[1].cutoff == "cutoff"
    assert callable(domains.check_start) and callable(domains.resolve_bounds)


@pytest.mark.parametrize(("kwargs", "pattern"), [
    (dict(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 3.0)), r"`eye` and `target` must differ"),
    (dict(eye=(0.0, 0.0, 3.0), up=(0.0, 0.0, 2.0)), r"`up` must not be parallel"),
    (dict(eye=(0.0, 3.0, 0.0), up=(0.0, -1.0, 0.0)), r"`up` must not be parallel"),
    (dict(eye=(0.0, 0.0, 3.0), up=(0.0, 0.0, 0.0)), r"`up` must be a non-zero vector"),
    (dict(eye=(0.0, NAN, 3.0)), r"`eye` must be finite"),
    (dict(eye=(0.0, 0.0, 3.0), target=(INF, 0.0, 0.0)), r"`target` must be finite"),
    (dict(eye=(0.0, 0.0)), r"`eye` must have shape \(3,\)"),
])
def test_look_at_names_eye_target_up(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        ds.Camera.look_at(**kwargs)


def test_a_python_number_set_by_tree_at_is_a_valid_leaf():
    # eqx.tree_at can put a plain float where the constructor made an array: shading must take
    # it (the reference: the same light built by the constructor)
    spot = ds.SpotLight(position=(0.0, 0.0, 2.0), direction=(0.0, 0.0, -1.0), cutoff=30.0)
    g = ds.sphere_gbuffer(8, 8, center=(0.0, 0.0, -3.0))
    via_tree_at = eqx.tree_at(lambda light: light.cutoff, spot, 180.0)
    built = ds.SpotLight(position=(0.0, 0.0, 2.0), direction=(0.0, 0.0, -1.0), cutoff=180.0)
    np.testing.assert_array_equal(ds.shade(g.points, g.normals, [via_tree_at], ds.Material()),
                                  ds.shade(g.points, g.normals, [built], ds.Material()))
