"""render_tiled: the tiled frame against the untiled one, at sizes where both fit.

Reference: `render` of the whole frame (its conformance with Mesa is tested elsewhere). Coverage
(which triangle owns each pixel) must be identical; colours agree to rounding (the tile's
projection is another product of floats, see the module docstring of diffshade.raster.tiles).
"""

import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster.tiles import subwindow_projection, tile_grid

W, H = 72, 56


def scene(dtype=jnp.float64, shading="phong"):
    mesh = ds.icosphere(2)
    mesh = ds.Mesh(mesh.vertices.astype(dtype), mesh.faces)
    cam = ds.Camera.look_at((0.3, 0.4, 3.0), width=W, height=H, fov_y=40.0)
    light = ds.PointLight(position=(2.0, 2.0, 3.0), specular=1.0)
    mat = ds.Material(diffuse=jnp.asarray((0.7, 0.4, 0.3), dtype), specular=0.5, shininess=20.0)
    return ds.Scene(mesh, [light], mat, cam, shading=shading)


@pytest.mark.parametrize(("dtype", "tol", "tile"), [(jnp.float64, 1e-13, 16),
                                                    (jnp.float64, 1e-13, 25),
                                                    (jnp.float32, 2e-5, 25)])
def test_tiled_equals_untiled(dtype, tol, tile):
    s = scene(dtype)
    full = np.asarray(ds.render(s))
    tiled = ds.render_tiled(s, tile=tile)
    assert tiled.shape == full.shape and tiled.dtype == full.dtype
    np.testing.assert_array_equal(tiled[..., 3], full[..., 3])            # coverage
    np.testing.assert_allclose(tiled, full, rtol=0, atol=tol)


def test_triangle_ids_of_every_tile_equal_the_full_frame():
    s = scene(jnp.float32)
    cam = s.camera
    full = ds.rasterize(s.geometry, model_view=cam.model_view, projection=cam.projection,
                        width=W, height=H)
    for r0, c0, th, tw in tile_grid(W, H, 8):      # 8 divides both sides: one shape
        p = subwindow_projection(cam.projection, W, H, r0, c0, tw, th)
        part = ds.rasterize(s.geometry, model_view=cam.model_view, projection=p, width=tw,
                            height=th, chunk=8, capacity=2048)
        np.testing.assert_array_equal(np.asarray(part.triangle_id),
                                      np.asarray(full.triangle_id)[r0:r0 + th, c0:c0 + tw])


def test_keyword_form_out_and_on_tile(tmp_path):
    s = scene(jnp.float64, shading="gouraud")
    cam = s.camera
    kw = dict(model_view=cam.model_view, projection=cam.projection, width=W, height=H)
    full = np.asarray(ds.render(s.geometry, list(s.lights), s.material, **kw))
    out = np.lib.format.open_memmap(tmp_path / "img.npy", mode="w+", dtype=np.float64,
                                    shape=(H, W, 4))
    got = ds.render_tiled(s.geometry, list(s.lights), s.material, tile=32, out=out, **kw)
    assert got is out
    np.testing.assert_allclose(np.asarray(out), full, atol=1e-13)
    seen = []
    res = ds.render_tiled(s, tile=32, on_tile=lambda r, c, t: seen.append((r, c, t.shape)))
    assert res is None
    assert seen == [(0, 0, (32, 32, 4)), (0, 32, (32, 32, 4)), (0, 64, (32, 8, 4)),
                    (32, 0, (24, 32, 4)), (32, 32, (24, 32, 4)), (32, 64, (24, 8, 4))]


def test_gbuffer_scene_tiles_are_slices():
    g = ds.sphere_gbuffer(W, H)
    s = ds.Scene(g, [ds.PointLight(position=(1.0, 1.0, 1.0))], ds.Material(specular=0.5,
                                                                          shininess=8.0))
    np.testing.assert_allclose(ds.render_tiled(s, tile=24), np.asarray(ds.render(s)),
                               rtol=0, atol=1e-15)


def test_full_size_tile_is_the_identity_window():
    p = np.asarray(ds.perspective(45.0, 1.5, 0.1, 10.0))
    np.testing.assert_array_equal(subwindow_projection(p, 30, 20, 0, 0, 30, 20), p)


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    (dict(tile=0), ValueError, "`tile`"),
    (dict(out=np.zeros((3, 3, 4))), ValueError, "`out`"),
    (dict(out=np.zeros((H, W, 4)), on_tile=print), TypeError, "`on_tile`"),
])
def test_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        ds.render_tiled(scene(), **kwargs)


def test_rejects_other_inputs():
    with pytest.raises(TypeError, match="Scene or a Mesh"):
        ds.render_tiled(np.zeros((3, 3)))
    with pytest.raises(TypeError, match="needs"):
        ds.render_tiled(ds.icosphere(1), tile=8)
