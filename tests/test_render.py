"""Tests of diffshade.render (render, shade_fragments, lights_to_eye).

References: the independent float64 NumPy transcription of the OpenGL 2.1 lighting equation
(tests/opengl21_numpy.py) evaluated at points computed here in closed form (ray-sphere and
ray-plane intersections, barycentric coordinates solved here, centroids and face normals by hand),
float64 central finite differences for gradients, and loops of single renders for vmap.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

import diffshade as ds
from diffshade import transforms as T
from diffshade.geometry import Mesh, icosphere, plane
from diffshade.raster import lights_to_eye, rasterize, render, shade_fragments
from diffshade.raster.gbuffer import sphere_gbuffer
from opengl21_numpy import shade_point

W, H = 48, 40
FOVY = 40.0
PROJ = T.perspective(FOVY, W / H, 0.5, 20.0)
MV = T.translate((0.0, 0.0, -3.0))
LIGHTS = [ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(1.0, 0.9, 0.8),
                        specular=(1.0, 1.0, 0.9), attenuation=(1.0, 0.05, 0.01)),
          ds.DirectionalLight(direction=(-1.0, 0.3, 1.0), diffuse=0.4, specular=0.3)]
MAT = ds.Material(ambient=(0.2, 0.15, 0.1), diffuse=(0.7, 0.4, 0.3), specular=(0.5, 0.5, 0.5),
                  emission=(0.01, 0.0, 0.02), shininess=12.0)


def light_dict(light):
    d = {k: np.asarray(getattr(light, k)) for k in ("ambient", "diffuse", "specular")}
    if isinstance(light, ds.DirectionalLight):
        return {**d, "kind": "directional", "direction": np.asarray(light.direction)}
    d.update(position=np.asarray(light.position), attenuation=np.asarray(light.attenuation))
    if isinstance(light, ds.SpotLight):
        return {**d, "kind": "spot", "spot_direction": np.asarray(light.direction),
                "cutoff": float(light.cutoff), "exponent": float(light.exponent)}
    return {**d, "kind": "point"}


def mat_dict(m):
    d = {k: np.asarray(getattr(m, k)) for k in ("ambient", "diffuse", "specular", "emission")}
    return {**d, "shininess": float(m.shininess)}


def reference(p, n, lights=LIGHTS, mat=MAT, **kw):
    return np.array([shade_point(pi, ni, [light_dict(x) for x in lights], mat_dict(mat), **kw)
                     for pi, ni in zip(p, n, strict=True)])


def pixel_rays():
    """Unit-free directions (H, W, 3) of the eye rays through the pixel centres, row 0 at top."""
    cot = 1 / math.tan(math.radians(FOVY) / 2)
    x = ((np.arange(W) + 0.5) / W * 2 - 1) * (W / H) / cot
    y = ((H - 1 - np.arange(H) + 0.5) / H * 2 - 1) / cot
    X, Y = np.meshgrid(x, y)
    return np.stack([X, Y, -np.ones_like(X)], -1)


def test_phong_sphere_matches_analytic_sphere_per_pixel():
    mesh = icosphere(4)
    img = np.asarray(render(mesh, LIGHTS, MAT, model_view=MV, projection=PROJ, width=W, height=H,
                            shading="phong"))
    d = pixel_rays()
    c = np.array([0.0, 0.0, -3.0])
    # ray t d meets |p - c| = 1: t^2 |d|^2 - 2 t d.c + |c|^2 - 1 = 0 (nearer root)
    a, b, cc = (d * d).sum(-1), -2 * (d @ c), c @ c - 1
    disc = b * b - 4 * a * cc
    hit = disc > 0
    t = (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a)
    p = t[..., None] * d
    n = p - c
    facing = -(n * d).sum(-1) / np.linalg.norm(d, axis=-1)
    inner = hit & (facing > 0.35)                   # away from the silhouette
    ref = reference(p[inner], n[inner])
    err = np.abs(img[inner][:, :3] - ref)
    assert inner.sum() > 300
    assert err.max() < 1.5e-2 and err.mean() < 2e-3
    np.testing.assert_array_equal(img[inner][:, 3], 1.0)
    np.testing.assert_array_equal(img[~hit], 0.0)    # background (0, 0, 0, 0)


def test_flat_shading_is_the_centroid_colour_of_each_triangle():
    mesh = icosphere(1)
    frags = rasterize(mesh, model_view=MV, projection=PROJ, width=W, height=H)
    img = np.asarray(shade_fragments(frags, mesh, LIGHTS, MAT, model_view=MV, shading="flat"))
    ids = np.asarray(frags.triangle_id)
    v = np.asarray(mesh.vertices) + [0, 0, -3.0]                 # eye space (translation)
    f = np.asarray(mesh.faces)
    visible = np.unique(ids[ids >= 0])
    cen = v[f[visible]].mean(1)
    fn = np.cross(v[f[visible, 1]] - v[f[visible, 0]], v[f[visible, 2]] - v[f[visible, 0]])
    ref = reference(cen, fn)
    for k, tri in enumerate(visible):
        pix = img[ids == tri][:, :3]
        assert np.ptp(pix, axis=0).max() == 0.0                   # constant per triangle
        np.testing.assert_allclose(pix[0], ref[k], atol=1e-12)
    # GL_FLAT: the colour lit at the last vertex with its normal
    last = np.asarray(shade_fragments(frags, mesh, LIGHTS, MAT, model_view=MV, shading="flat",
                                      flat_rule="last_vertex"))
    nv = np.asarray(mesh.normals)
    ref_last = reference(v[f[visible, 2]], nv[f[visible, 2]])
    for k, tri in enumerate(visible[:20]):
        np.testing.assert_allclose(last[ids == tri][:, :3], np.tile(ref_last[k], (
            (ids == tri).sum(), 1)), atol=1e-12)


def _tilted_triangle():
    # eye-space triangle (identity model-view), tilted in depth
    return np.array([[-1.2, -0.9, -2.5], [1.3, -0.7, -3.5], [0.1, 1.0, -5.0]])


def _bary_on_rays(tri):
    """Barycentric coordinates (H, W, 3) of the ray-plane hits, and the hits, in closed form."""
    d = pixel_rays()
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    t = (tri[0] @ n) / (d @ n)
    p = t[..., None] * d
    area = lambda a, b, c: np.einsum("...i,i->...", np.cross(b - a, c - a), n)
    tot = area(tri[0], tri[1], tri[2])
    lam = np.stack([area(p, tri[1], tri[2]), area(tri[0], p, tri[2]),
                    area(tri[0], tri[1], p)], -1) / tot
    return lam, p


@pytest.mark.parametrize("clamp", [False, True])
def test_gouraud_equals_interpolated_vertex_colours(clamp):
    tri = _tilted_triangle()
    normals = np.array([[-0.3, -0.2, 1.0], [0.4, -0.1, 1.0], [0.0, 0.5, 1.0]])
    bright = [ds.PointLight(position=(0.0, 0.0, 1.0), diffuse=2.5, specular=1.5)]
    mesh = Mesh(tri, [[0, 1, 2]], normals)
    img = np.asarray(render(mesh, bright, MAT, model_view=np.eye(4), projection=PROJ, width=W,
                            height=H, shading="gouraud", clamp_vertex_colors=clamp))
    lam, _ = _bary_on_rays(tri)
    inside = np.all(lam > 1e-6, -1)
    cv = reference(tri, normals, bright)
    if clamp:
        cv = np.clip(cv, 0.0, 1.0)
    else:
        assert cv.max() > 1.0 and img[..., :3].max() > 1.0        # unclamped output
    np.testing.assert_allclose(img[inside][:, :3], lam[inside] @ cv, atol=1e-9)
    assert inside.sum() > 200 and np.all(img[~np.all(lam > -1e-6, -1)] == 0.0)


def test_phong_on_a_triangle_interpolates_positions_and_normals():
    tri = _tilted_triangle()
    normals = np.array([[-0.3, -0.2, 1.0], [0.4, -0.1, 1.0], [0.0, 0.5, 1.0]])
    mesh = Mesh(tri, [[0, 1, 2]], normals)
    img = np.asarray(render(mesh, LIGHTS, MAT, model_view=np.eye(4), projection=PROJ, width=W,
                            height=H, shading="phong", model="phong", local_viewer=True))
    lam, p = _bary_on_rays(tri)
    inside = np.all(lam > 1e-6, -1)
    un = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    ref = reference(p[inside], lam[inside] @ un, model="phong", local_viewer=True)
    np.testing.assert_allclose(img[inside][:, :3], ref, atol=1e-9)


def _course_fragment_reference(p, n, e, ls, lights, mat, *, normalize, model):
    """The course's fragment shader in float64 NumPy, one pixel at a time: interpolated varyings
    `n`, `e`, `ls[i]` (renormalized when `normalize`), attenuation and spot from the position."""
    unit = lambda v: v / np.linalg.norm(v) if np.linalg.norm(v) > 0 else v
    if normalize:
        n, e, ls = unit(n), unit(e), [unit(x) for x in ls]
    c = np.asarray(mat.emission) + np.asarray(mat.ambient) * 0.2
    for light, l in zip(lights, ls, strict=True):
        scale = 1.0
        if not isinstance(light, ds.DirectionalLight):
            d = np.asarray(light.position) - p
            dist = np.linalg.norm(d)
            kc, kl, kq = np.asarray(light.attenuation)
            scale = 1.0 / (kc + kl * dist + kq * dist**2)
            if isinstance(light, ds.SpotLight):
                s = unit(np.asarray(light.direction))
                cos = float(-(d / dist) @ s)
                inside = cos >= math.cos(math.radians(float(light.cutoff)))
                scale *= max(cos, 0.0) ** float(light.exponent) if inside else 0.0
        ndl = float(n @ l)
        if model == "blinn":
            base = max(float(n @ unit(l + e)), 0.0)
        else:
            base = max(float(e @ (2 * ndl * n - l)), 0.0)
        spec = base ** float(mat.shininess) if ndl > 0 else 0.0
        c = c + scale * (np.asarray(mat.ambient) * np.asarray(light.ambient)
                         + max(ndl, 0.0) * np.asarray(mat.diffuse) * np.asarray(light.diffuse)
                         + spec * np.asarray(mat.specular) * np.asarray(light.specular))
    return c


@pytest.mark.parametrize("normalize, model, local_viewer", [
    (True, "blinn", True), (False, "phong", True)])
def test_phong_varyings_interpolates_per_vertex_unit_vectors(normalize, model, local_viewer):
    # Reference: N, L, E made unit at the three vertices, blended with the exact barycentrics of
    # each pixel's ray-plane hit (perspective-correct, as GL's smooth varyings), then the
    # course's fragment equation above.
    tri = _tilted_triangle()
    normals = np.array([[-0.3, -0.2, 1.0], [0.4, -0.1, 1.0], [0.0, 0.5, 1.0]])
    lights = [LIGHTS[0], LIGHTS[1],
              ds.SpotLight(position=(0.5, 0.4, -1.0), direction=(-0.1, -0.1, -1.0), cutoff=40.0,
                           exponent=3.0, diffuse=0.8, specular=0.6, attenuation=(1.0, 0.1, 0.0))]
    mesh = Mesh(tri, [[0, 1, 2]], normals)
    img = np.asarray(render(mesh, lights, MAT, model_view=np.eye(4), projection=PROJ, width=W,
                            height=H, shading="phong_varyings", normalize_varyings=normalize,
                            model=model, local_viewer=local_viewer))
    lam, p = _bary_on_rays(tri)
    inside = np.all(lam > 1e-6, -1)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)
    nv = unit(normals)
    ev = unit(-tri) if local_viewer else np.tile([0.0, 0.0, 1.0], (3, 1))
    lv = [np.tile(unit(np.asarray(x.direction)), (3, 1)) if isinstance(x, ds.DirectionalLight)
          else unit(np.asarray(x.position) - tri) for x in lights]
    ref = np.array([_course_fragment_reference(pi, li @ nv, li @ ev, [li @ x for x in lv], lights,
                                               MAT, normalize=normalize, model=model)
                    for pi, li in zip(p[inside], lam[inside], strict=True)])
    assert inside.sum() > 200
    np.testing.assert_allclose(img[inside][:, :3], ref, atol=1e-9)


def test_phong_varyings_two_sided_batched_lights_and_scene():
    mesh = plane(2.0, 2.0)
    mv = T.translate((0, 0, -3)) @ T.rotate(180.0, (0, 1, 0))   # seen from behind
    back = ds.Material(ambient=0.1, diffuse=(0.1, 0.8, 0.2), specular=0.4, shininess=5.0)
    pair = ds.PointLight(position=[[0.5, 0.5, 0.0], [-1.0, 0.2, -1.0]],
                         diffuse=[[0.6] * 3, [0.3] * 3], specular=0.5)
    split = [ds.PointLight(position=(0.5, 0.5, 0.0), diffuse=0.6, specular=0.5),
             ds.PointLight(position=(-1.0, 0.2, -1.0), diffuse=0.3, specular=0.5)]
    kw = dict(model_view=mv, projection=PROJ, width=W, height=H, shading="phong_varyings",
              two_sided=True, back_material=back)
    a = np.asarray(render(mesh, [pair], MAT, **kw))
    b = np.asarray(render(mesh, split, MAT, **kw))
    np.testing.assert_allclose(a, b, atol=1e-12)
    cov = a[..., 3] > 0
    assert cov.sum() > 100 and np.abs(a[cov][:, 1] - a[cov][:, 0]).min() > 0.05  # back: green
    cam = ds.Camera(model_view=mv, projection=PROJ, width=W, height=H)
    scene = ds.Scene(mesh, split, MAT, cam, back_material=back, shading="phong_varyings",
                     two_sided=True)
    np.testing.assert_allclose(ds.render(scene), b, atol=1e-12)
    assert scene.replace(normalize_varyings=False).options.normalize_varyings is False
    with pytest.raises(ValueError, match="phong_varyings.*Mesh"):   # no vertices to interpolate
        ds.Scene(sphere_gbuffer(8, 8), split, MAT, shading="phong_varyings")


def test_world_space_lights_are_transformed_by_the_model_view():
    mv = T.look_at((1.0, 2.0, 3.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    world = [ds.PointLight(position=(2.0, 1.0, 2.0), diffuse=0.8),
             ds.SpotLight(position=(0.0, 3.0, 0.0), direction=(0.0, -1.0, 0.2), cutoff=40.0,
                          exponent=3.0, diffuse=0.9, specular=0.5),
             ds.DirectionalLight(direction=(0.0, 1.0, 1.0), diffuse=0.3)]
    M = np.asarray(mv)
    eye = [ds.PointLight(position=M[:3, :3] @ [2.0, 1.0, 2.0] + M[:3, 3], diffuse=0.8),
           ds.SpotLight(position=M[:3, :3] @ [0.0, 3.0, 0.0] + M[:3, 3],
                        direction=M[:3, :3] @ [0.0, -1.0, 0.2], cutoff=40.0, exponent=3.0,
                        diffuse=0.9, specular=0.5),
           ds.DirectionalLight(direction=M[:3, :3] @ [0.0, 1.0, 1.0], diffuse=0.3)]
    mesh = icosphere(2)
    kw = dict(model_view=mv, projection=PROJ, width=W, height=H, shading="phong")
    a = render(mesh, world, MAT, lights_in="world", **kw)
    b = render(mesh, eye, MAT, **kw)
    np.testing.assert_allclose(a, b, atol=1e-12)
    c = render(mesh, world, MAT, **kw)                         # world lights read as eye lights
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 0.05
    for x, y in zip(lights_to_eye(world, mv), eye, strict=True):
        for leaf_x, leaf_y in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True):
            np.testing.assert_allclose(leaf_x, leaf_y, atol=1e-12)


def test_normals_use_the_normal_matrix_under_non_uniform_scale():
    # A plane z = x (tilted 45 deg) squashed by scale (1, 1, 0.25): the true normal of the image is
    # perpendicular to the scaled plane, i.e. proportional to (-1, 0, 4) / norm before the camera.
    v = np.array([[-1.0, -1.0, -1.0], [1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [-1.0, 1.0, -1.0]])
    n = np.tile([-1.0, 0.0, 1.0], (4, 1))
    mesh = Mesh(v, [[0, 1, 2], [0, 2, 3]], n)
    mv = T.translate((0, 0, -4)) @ T.scale((1.0, 1.0, 0.25))
    light = [ds.DirectionalLight(direction=(0.0, 0.0, 1.0), diffuse=1.0, specular=0.0)]
    m = ds.Material(ambient=0.0, diffuse=1.0, specular=0.0)
    img = np.asarray(render(mesh, light, m, model_view=mv, projection=PROJ, width=W, height=H,
                            shading="gouraud", global_ambient=0.0))
    expect = 4 / math.sqrt(17)                                  # n.l with l = +z
    cov = img[..., 3] > 0
    np.testing.assert_allclose(img[cov][:, :3], expect, atol=1e-12)


def test_two_sided_back_faces_and_alpha_compositing():
    mesh = plane(2.0, 2.0)
    # the plane seen from behind: clockwise in window space
    mv = T.translate((0, 0, -3)) @ T.rotate(180.0, (0, 1, 0))
    light = [ds.DirectionalLight(direction=(0.2, 0.1, 1.0), diffuse=0.9, specular=0.7)]
    back = ds.Material(ambient=0.1, diffuse=(0.1, 0.8, 0.2), specular=0.4, shininess=5.0,
                       alpha=0.6)
    front = ds.Material(diffuse=(0.9, 0.1, 0.1), alpha=0.6)
    bg = np.array([0.2, 0.3, 0.4, 0.5])
    img = np.asarray(render(mesh, light, front, model_view=mv, projection=PROJ, width=W,
                            height=H, shading="flat", two_sided=True, back_material=back,
                            background=bg))
    frags = rasterize(mesh, model_view=mv, projection=PROJ, width=W, height=H)
    cov = np.asarray(frags.mask)
    assert cov.sum() > 100 and not np.asarray(frags.front_facing).any()
    # eye-space normal of the rotated plane is -z; the back side is lit with +z
    ids = np.asarray(frags.triangle_id)
    v = np.asarray(mesh.vertices) @ np.asarray(mv)[:3, :3].T + [0, 0, -3]
    f = np.asarray(mesh.faces)
    for tri in np.unique(ids[cov]):
        c = reference([v[f[tri]].mean(0)], [[0.0, 0.0, 1.0]], light, back)[0]
        want = np.append(0.6 * c + 0.4 * bg[:3], 0.6 + 0.4 * 0.5)
        np.testing.assert_allclose(img[ids == tri], np.tile(want, ((ids == tri).sum(), 1)),
                                   atol=1e-12)
    np.testing.assert_array_equal(img[~cov], np.tile(bg, ((~cov).sum(), 1)))


# ------------------------------------------------------------------------------------------
# Gradients, vmap, jit

SMALL = dict(model_view=MV, projection=T.perspective(40.0, 1.0, 0.5, 20.0), width=20, height=20)
GRAD_LIGHTS = [ds.PointLight(position=(1.5, 1.0, 1.0), ambient=0.1, diffuse=(0.9, 0.8, 0.7),
                             specular=0.8, attenuation=(1.0, 0.1, 0.02)),
               ds.SpotLight(position=(-1.0, 1.0, 0.5), direction=(0.4, -0.4, -1.0), cutoff=35.0,
                            exponent=4.0, diffuse=0.7, specular=0.5, softness=10.0)]


def _loss_fn(shading, model, **options):
    mesh = icosphere(2)
    frags = rasterize(mesh, **SMALL)
    target = np.random.default_rng(0).uniform(0, 1, (20, 20, 3))

    def loss(params):
        lights, mat = params
        img = shade_fragments(frags, mesh, lights, mat, model_view=SMALL["model_view"],
                              shading=shading, model=model, **options)
        return jnp.mean((img[..., :3] - target) ** 2)

    return loss


@pytest.mark.parametrize("shading, model, options", [
    ("phong", "blinn", {}), ("gouraud", "phong", {}),
    ("phong_varyings", "blinn", {"local_viewer": True}),
    ("phong_varyings", "phong", {"normalize_varyings": False, "local_viewer": True})])
def test_gradients_match_float64_finite_differences(shading, model, options):
    # Coverage fixed (one rasterization), every light and material leaf free.
    loss = _loss_fn(shading, model, **options)
    params = (GRAD_LIGHTS, MAT)
    flat, unravel = ravel_pytree(params)
    value, grads = jax.value_and_grad(loss)(params)
    g = np.asarray(ravel_pytree(grads)[0])
    # under jit: a central difference steps just outside the domain (an ambient of 0 - h),
    # which the eager value checks would rightly refuse
    f = jax.jit(lambda x: loss(unravel(x)))
    np.testing.assert_allclose(value, f(flat), rtol=1e-12)
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    rng = np.random.default_rng(1)
    h = 1e-6
    dirs = list(np.eye(flat.size)[rng.choice(flat.size, 6, replace=False)])
    dirs += list(rng.normal(size=(2, flat.size)))
    for d in dirs:
        fd = (float(f(flat + h * d)) - float(f(flat - h * d))) / (2 * h)
        np.testing.assert_allclose(g @ d, fd, rtol=1e-5, atol=1e-9)


def test_render_value_and_grad_through_render():
    mesh = icosphere(2)

    def loss(mat):
        return jnp.sum(render(mesh, GRAD_LIGHTS, mat, shading="phong", **SMALL)[..., :3])

    g = jax.grad(loss)(MAT)
    h = 1e-6
    up = eqx.tree_at(lambda m: m.shininess, MAT, MAT.shininess + h)
    dn = eqx.tree_at(lambda m: m.shininess, MAT, MAT.shininess - h)
    np.testing.assert_allclose(g.shininess, (loss(up) - loss(dn)) / (2 * h), rtol=1e-6)
    covered = np.asarray(rasterize(mesh, **SMALL).mask).sum()
    np.testing.assert_allclose(g.emission, [covered] * 3, rtol=1e-12)   # d(sum)/d(emission)


@settings(max_examples=6)
@given(shininess=st.sampled_from([0.0, 0.5, 1.0, 60.0]),
       on_vertex=st.booleans(), cutoff=st.sampled_from([20.0, 90.0, 180.0]))
def test_gradients_are_finite_in_degenerate_cases(shininess, on_vertex, cutoff):
    # light exactly on a surface vertex (zero distance), shininess 0, a zero-area triangle
    mesh0 = icosphere(2)
    v = np.asarray(mesh0.vertices).copy()
    f = np.asarray(mesh0.faces).copy()
    f[0] = [f[0, 0], f[0, 0], f[0, 1]]
    mesh = Mesh(v, f, mesh0.normals)
    pos = (v[5] if on_vertex else np.array([0.3, 0.2, 2.0])) + [0, 0, -3.0]
    lights = [ds.PointLight(position=pos, specular=1.0),
              ds.SpotLight(position=pos, direction=(0.0, 0.0, -1.0), cutoff=cutoff,
                           exponent=shininess, softness=0.0 if cutoff == 180.0 else 5.0)]
    mat = ds.Material(specular=0.5, shininess=shininess)
    for shading in ("flat", "phong", "phong_varyings"):
        g = jax.grad(lambda p, shading=shading: jnp.sum(
            render(mesh, p[0], p[1], shading=shading, **SMALL)))((lights, mat))
        assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))


def test_vmap_over_lights_and_materials_equals_a_loop():
    mesh = icosphere(2)
    positions = jnp.array([[1.0, 1.0, 1.0], [-1.0, 0.5, 2.0], [0.0, -1.0, 0.5]])
    kw = dict(shading="phong", **SMALL)

    def one_light(p):
        return render(mesh, [ds.PointLight(position=p, specular=1.0)], MAT, **kw)

    batched = jax.vmap(one_light)(positions)
    for i in range(3):
        np.testing.assert_allclose(batched[i], one_light(positions[i]), atol=1e-12)
    mats = jax.tree.map(lambda *x: jnp.stack(x), *[
        ds.Material(diffuse=(0.2 * k, 0.5, 0.1), specular=0.3, shininess=5.0 + 10 * k)
        for k in range(3)])
    out = jax.vmap(lambda m: render(mesh, LIGHTS, m, **kw))(mats)
    for k in range(3):
        m = ds.Material(diffuse=(0.2 * k, 0.5, 0.1), specular=0.3, shininess=5.0 + 10 * k)
        np.testing.assert_allclose(out[k], render(mesh, LIGHTS, m, **kw), atol=1e-12)
    # and under jit
    jitted = jax.jit(lambda m: render(mesh, LIGHTS, m, **kw))
    np.testing.assert_allclose(jitted(MAT), render(mesh, LIGHTS, MAT, **kw), atol=1e-12)


def test_normalize_varyings_applies_to_phong_varyings_only():
    with pytest.raises(ValueError, match="normalize_varyings.*phong_varyings"):
        ds.RenderOptions(shading="phong", normalize_varyings=False)
    with pytest.raises(ValueError, match="normalize_varyings"):
        render(icosphere(0), LIGHTS, MAT, shading="gouraud", normalize_varyings=False, **SMALL)
    with pytest.raises(TypeError, match="normalize_varyings"):
        ds.RenderOptions(shading="phong_varyings", normalize_varyings=1)


@pytest.mark.parametrize("kwargs, err, match", [
    (dict(shading="smooth"), ValueError, "shading"),
    (dict(model="cook"), ValueError, "model"),
    (dict(lights_in="object"), ValueError, "lights_in"),
    (dict(flat_rule="first"), ValueError, "flat_rule"),
    (dict(background=(0, 0, 0)), ValueError, "background"),
])
def test_bad_arguments(kwargs, err, match):
    with pytest.raises(err, match=match):
        render(icosphere(0), LIGHTS, MAT, **{**SMALL, **kwargs})
    with pytest.raises(TypeError, match="lights"):
        render(icosphere(0), "sun", MAT, **SMALL)
    with pytest.raises(TypeError, match="material"):
        render(icosphere(0), LIGHTS, {"diffuse": 1}, **SMALL)


def _float32_scene_parts():
    f = lambda x: jnp.asarray(x, jnp.float32)
    mesh = icosphere(1)
    mesh = Mesh(mesh.vertices.astype(jnp.float32), mesh.faces)
    lights = [ds.PointLight(position=f([2.0, 2.5, 1.0]), ambient=f([0.1] * 3),
                            diffuse=f([1.0] * 3), specular=f([1.0] * 3),
                            attenuation=f([1.0, 0.05, 0.01])),
              ds.DirectionalLight(direction=f([-1.0, 0.3, 1.0]), ambient=f([0.0] * 3),
                                  diffuse=f([0.4] * 3), specular=f([0.3] * 3))]
    mat = ds.Material(ambient=f([0.2] * 3), diffuse=f([0.7, 0.4, 0.3]), specular=f([0.5] * 3),
                      emission=f([0.0] * 3), shininess=f(12.0), alpha=f(1.0))
    return mesh, lights, mat


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong", "phong_varyings"])
def test_float32_scene_renders_float32_with_x64_on(shading):
    # jax_enable_x64 is on (conftest) and the camera matrices and the default global ambient
    # are float64: the output follows the scene's float32 (reference: the float64 render of the
    # same scene, to float32 rounding)
    assert jax.config.jax_enable_x64
    mesh, lights, mat = _float32_scene_parts()
    cam = ds.Camera.look_at((0.0, 0.0, 3.0), width=16, height=12)
    assert cam.model_view.dtype == jnp.float64
    kw = dict(model_view=cam.model_view, projection=cam.projection, width=16, height=12,
              shading=shading, lights_in="world")
    img = render(mesh, lights, mat, **kw)
    assert img.dtype == jnp.float32
    scene_img = render(ds.Scene(mesh, lights, mat, cam, shading=shading, lights_in="world"))
    assert scene_img.dtype == jnp.float32
    to64 = lambda t: jax.tree.map(lambda x: x.astype(jnp.float64)
                                  if jnp.issubdtype(x.dtype, jnp.floating) else x, t)
    img64 = render(to64(mesh), to64(lights), to64(mat), **kw)
    assert img64.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(img), np.asarray(img64), rtol=0, atol=2e-5)


def test_normal_matrix_closed_form_against_numpy_inverse():
    # reference: numpy.linalg.inv in float64, on random well-conditioned matrices (a rotation
    # times positive scales between 0.5 and 2, and a shear; condition number < 10)
    rng = np.random.default_rng(7)
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        a = q @ np.diag(rng.uniform(0.5, 2.0, 3)) @ (np.eye(3) + 0.3 * np.triu(
            rng.uniform(-1, 1, (3, 3)), 1))
        m = np.eye(4)
        m[:3, :3] = a
        m[:3, 3] = rng.normal(size=3)
        assert np.linalg.cond(a) < 10
        got = np.asarray(ds.normal_matrix(m))
        np.testing.assert_allclose(got, np.linalg.inv(a).T, rtol=0, atol=1e-12)
    # under jit (traced: the same closed form)
    np.testing.assert_allclose(np.asarray(jax.jit(ds.normal_matrix)(m)), np.linalg.inv(a).T,
                               rtol=0, atol=1e-12)


def test_normal_matrix_of_a_singular_matrix():
    flat = np.diag([1.0, 1.0, 0.0, 1.0])         # flattens z: rank-2 upper 3x3
    with pytest.raises(ValueError, match="singular"):
        ds.normal_matrix(flat)
    # traced: the cofactor matrix (documented), which maps every normal onto the plane's
    # normal (0, 0, 1) or to 0; reference: the cofactors written out by hand
    got = np.asarray(jax.jit(ds.normal_matrix)(flat))
    np.testing.assert_array_equal(got, np.diag([0.0, 0.0, 1.0]))
    g = jax.grad(lambda m: jnp.sum(ds.normal_matrix(m)))(jnp.asarray(flat))
    assert np.all(np.isfinite(np.asarray(g)))
