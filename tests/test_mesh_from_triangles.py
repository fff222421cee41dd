"""`Mesh.from_triangles`: marching_cubes_static results (Triangles / SparseTriangles) as geometry.

References, none of them the code under test:
* the render of the compact mesh of the valid triangles alone (`to_numpy()`, a plain `Mesh`
  with the result's own normals, wound by hand from the result's documented convention);
* a sphere's closed-form outward normal (p - c) / |p - c| for the orientation and the
  field-gradient normals;
* back-face culling of a closed surface seen from outside changes nothing (every visible face
  is a front face) exactly when the winding is outward.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster.scene import rasterize_scene

G, N = 18, 48
XS = np.linspace(-1.0, 1.0, G)
POINTS = np.stack(np.meshgrid(XS, XS, XS, indexing="ij"), -1)
SPACING = (2.0 / (G - 1),) * 3
ORIGIN = (-1.0, -1.0, -1.0)
CENTRE = np.array([0.08, -0.05, 0.03])
LIGHT = ds.PointLight(position=(2.0, 2.0, 3.0))
MAT = ds.Material(ambient=(0.1, 0.1, 0.1), diffuse=(0.7, 0.5, 0.3), specular=(0.4, 0.4, 0.4),
                  shininess=20.0)
CAM = ds.Camera.look_at(eye=(0.3, 0.4, 3.0), fov_y=35.0, width=N, height=N)


def density(p, centre=CENTRE):
    """Two overlapping balls, higher inside (level 1): outside is 'lower'."""
    d1 = jnp.sum((p - centre) ** 2, -1)
    d2 = jnp.sum((p - centre - jnp.array([0.35, 0.2, 0.0])) ** 2, -1)
    return 0.3 ** 2 / (d1 + 1e-3) + 0.2 ** 2 / (d2 + 1e-3)


VOLUME = np.asarray(density(jnp.asarray(POINTS)))


def static(volume=VOLUME, **kw):
    kw = kw or {"max_triangles": 3000}
    return ds.marching_cubes_static(volume, 1.0, spacing=SPACING, **kw)


def compact(tris, flip=True, sign=1.0):
    """The valid triangles alone as a plain Mesh, reoriented by hand: the default "descent"
    winding has its right-hand normal towards higher values (inwards for a density), so swap
    two corners; the result's normals point towards lower values (outwards)."""
    v = np.asarray(tris.vertices)[np.asarray(tris.valid)] + np.asarray(ORIGIN)
    n = sign * np.asarray(tris.normals)[np.asarray(tris.valid)]
    if flip:
        v, n = v[:, [0, 2, 1]], n[:, [0, 2, 1]]
    k = v.shape[0]
    return ds.Mesh(v.reshape(-1, 3), np.arange(3 * k).reshape(k, 3), n.reshape(-1, 3))


def render(mesh_or_tris, **kw):
    return np.asarray(ds.render(ds.Scene(mesh_or_tris, [LIGHT], MAT, CAM, shading="phong", **kw)))


@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("form", ["dense", "sparse"])
def test_render_equals_the_compact_mesh_of_the_valid_triangles(form, antialias):
    tris = static() if form == "dense" else static(capacity=4096)
    assert int(tris.count) < tris.capacity and not bool(tris.overflow)
    got = render(ds.Mesh.from_triangles(tris, origin=ORIGIN), antialias=antialias)
    want = render(compact(tris), antialias=antialias)
    assert got[..., 3].mean() > 0.1                 # the surface is in view
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_masked_slots_never_show():
    # fill every empty slot with a triangle that would cover the whole frame in front of the
    # surface: the conversion must collapse them, whatever they hold
    tris = static()
    big = np.array([[-5.0, -5.0, 2.5], [5.0, -5.0, 2.5], [0.0, 5.0, 2.5]]) - np.asarray(ORIGIN)
    valid = np.asarray(tris.valid)
    v = np.where(valid[:, None, None], np.asarray(tris.vertices), big[[0, 2, 1]])
    nrm = np.where(valid[:, None, None], np.asarray(tris.normals), (0.0, 0.0, -1.0))
    dirty = tris._replace(vertices=jnp.asarray(v), normals=jnp.asarray(nrm))
    mesh = ds.Mesh.from_triangles(dirty, origin=ORIGIN)
    scene = ds.Scene(mesh, [LIGHT], MAT, CAM, shading="phong", antialias=True)
    frags = rasterize_scene(scene)
    ids = np.asarray(frags.triangle_id)
    assert ids.max() < int(tris.count) and (ids >= 0).any()
    np.testing.assert_allclose(np.asarray(ds.render(scene, fragments=frags)),
                               render(compact(tris), antialias=True), rtol=0, atol=1e-12)


def test_scene_object_and_render_accept_triangles():
    tris = static()
    want = render(ds.Mesh.from_triangles(tris))
    np.testing.assert_array_equal(render(tris), want)
    obj = ds.Object(tris, MAT)
    np.testing.assert_array_equal(np.asarray(ds.render(ds.Scene([obj], [LIGHT], camera=CAM,
                                                                shading="phong"))), want)
    kw = dict(model_view=CAM.view_matrix, projection=CAM.projection, width=N, height=N,
              shading="phong")
    np.testing.assert_array_equal(np.asarray(ds.render(tris, [LIGHT], MAT, **kw)), want)


@pytest.mark.parametrize("outside,direction", [("lower", "descent"), ("lower", "ascent"),
                                               ("higher", "descent"), ("higher", "ascent")])
def test_winding_and_normals_point_outside(outside, direction):
    # a sphere, as a density (outside lower) or as a signed distance (outside higher)
    r = np.linalg.norm(POINTS - CENTRE, axis=-1)
    vol = (0.6 - r) if outside == "lower" else (r - 0.6)
    tris = ds.marching_cubes_static(vol, 0.0, max_triangles=4000, spacing=SPACING,
                                    gradient_direction=direction)
    mesh = ds.Mesh.from_triangles(tris, outside=outside, gradient_direction=direction,
                                  origin=ORIGIN)
    k = int(tris.count)
    v = np.asarray(mesh.vertices)[: 3 * k]
    radial = (v - CENTRE) / np.linalg.norm(v - CENTRE, axis=1, keepdims=True)
    # vertex normals: the closed-form outward normal to the grid's accuracy
    assert np.min(np.sum(np.asarray(mesh.normals)[: 3 * k] * radial, 1)) > 0.98
    # faces: right-hand normals outwards
    fn = np.asarray(mesh.face_normals())[:k]
    centroid = v.reshape(k, 3, 3).mean(1) - CENTRE
    assert np.all(np.sum(fn * centroid, 1) > 0)
    # culling back faces of a closed, outward-wound surface hides nothing
    np.testing.assert_array_equal(render(mesh, cull_backfaces=True), render(mesh))


def test_field_gradient_normals():
    r = np.linalg.norm(POINTS - CENTRE, axis=-1)
    tris = ds.marching_cubes_static(0.6 - r, 0.0, max_triangles=4000, spacing=SPACING)
    c = jnp.asarray(CENTRE)
    mesh = ds.Mesh.from_triangles(tris, origin=ORIGIN,
                                  normals=lambda p: 0.6 - jnp.sqrt(jnp.sum((p - c) ** 2)))
    k = int(tris.count)
    v = np.asarray(mesh.vertices)[: 3 * k]
    radial = (v - CENTRE) / np.linalg.norm(v - CENTRE, axis=1, keepdims=True)
    # the analytic field's gradient: exactly radial (to rounding), unlike the sampled one
    np.testing.assert_allclose(np.asarray(mesh.normals)[: 3 * k], radial, atol=1e-12)
    assert np.all(np.asarray(mesh.normals)[3 * k:] == 0)
    flat = ds.Mesh.from_triangles(tris, normals=False)
    assert flat.normals is None


def test_jit_and_grad_through_the_conversion():
    tris0 = static()
    base = ds.Scene(ds.Mesh.from_triangles(tris0, origin=ORIGIN), [LIGHT], MAT, CAM,
                    shading="phong", antialias=True)
    counts = ds.count_chunks(base.geometry, model_view=CAM.view_matrix,
                             projection=CAM.projection, width=N, height=N)
    cap = 2 * max(counts.values())

    def img(shift):
        vol = density(jnp.asarray(POINTS), jnp.asarray(CENTRE) + shift)
        tris = ds.marching_cubes_static(vol, 1.0, max_triangles=3000, spacing=SPACING)
        scene = base.replace(geometry=ds.Mesh.from_triangles(tris, origin=ORIGIN))
        return ds.render(scene, fragments=rasterize_scene(scene, capacity=cap))

    def total(shift):
        image = img(shift)
        return jnp.sum(image[..., :3]), image

    # the image and the gradient from one compiled program
    (_, image), g = jax.jit(jax.value_and_grad(total, has_aux=True))(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(image), render(compact(tris0), antialias=True),
                               rtol=0, atol=1e-12)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)[:2]).min() > 0


def test_bad_input_names_the_argument():
    tris = static()
    with pytest.raises(TypeError, match="triangles"):
        ds.Mesh.from_triangles(np.zeros((4, 3, 3)))
    with pytest.raises(ValueError, match="outside"):
        ds.Mesh.from_triangles(tris, outside="in")
    with pytest.raises(ValueError, match="gradient_direction"):
        ds.Mesh.from_triangles(tris, gradient_direction="up")
    with pytest.raises(ValueError, match="normals"):
        ds.Mesh.from_triangles(tris, normals=np.zeros((3, 3)))
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), tris)
    with pytest.raises(ValueError, match="one surface"):
        ds.Mesh.from_triangles(batch)
    small = static(max_triangles=8)
    assert bool(small.overflow)
    with pytest.raises(ValueError, match="overflow"):
        ds.Mesh.from_triangles(small)
    assert ds.Mesh.from_triangles(small, allow_overflow=True).n_faces == 8
