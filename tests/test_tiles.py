"""Tiled rendering: `render_tiled`, `render(..., tile=)` and `rasterize(..., offset=, shape=)`.

Reference: `render` / `rasterize` of the whole frame (the untiled path, whose conformance with
Mesa is tested in test_conformance_gl.py). A tile rasterizes a region of the whole frame with the
frame's own projection and viewport, so every comparison here is exact (`np.array_equal`):
coverage, depth, barycentrics and colour, float32 and float64, every shading mode, frame sizes
that are not multiples of the tile.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster.tiles import tile_grid

W, H = 45, 37          # 2 x 16 + 13 and 2 x 16 + 5: cut edge tiles at tile 16
FIELDS = ("triangle_id", "barycentric", "depth", "front_facing")


def lights(dtype):
    f = lambda x: jnp.asarray(x, dtype)
    return [ds.PointLight(position=f([2.0, 2.0, 3.0]), ambient=f([0.1] * 3),
                          diffuse=f([1.0, 0.9, 0.8]), specular=f([1.0] * 3),
                          attenuation=f([1.0, 0.05, 0.01])),
            ds.SpotLight(position=f([0.0, 1.0, 3.0]), direction=f([0.0, -0.3, -1.0]),
                         cutoff=f(25.0), exponent=f(4.0), softness=f(0.0), ambient=f([0.0] * 3),
                         diffuse=f([0.5] * 3), specular=f([0.5] * 3),
                         attenuation=f([1.0, 0.0, 0.0]))]


def scene(dtype=jnp.float64, width=W, height=H, **options):
    f = lambda x: jnp.asarray(x, dtype)
    mesh = ds.icosphere(2)
    mesh = ds.Mesh(mesh.vertices.astype(dtype), mesh.faces)
    cam = ds.Camera.look_at((0.3, 0.4, 2.6), width=width, height=height, fov_y=40.0)
    mat = ds.Material(ambient=f([0.2] * 3), diffuse=f([0.7, 0.4, 0.3]), specular=f([0.5] * 3),
                      emission=f([0.0] * 3), shininess=f(20.0), alpha=f(1.0))
    return ds.Scene(mesh, lights(dtype), mat, cam, global_ambient=f([0.2] * 3), **options)


def keyword_args(s):
    cam = s.camera
    return dict(model_view=cam.model_view, projection=cam.projection, width=cam.width,
                height=cam.height, global_ambient=s.global_ambient, background=s.background)


SHADINGS = [
    dict(shading="flat"),
    dict(shading="flat", flat_rule="last_vertex", clamp_vertex_colors=True),
    dict(shading="gouraud", two_sided=True),
    dict(shading="phong", lights_in="world"),
    dict(shading="phong_varyings", normalize_varyings=False, local_viewer=True),
]


# every shading mode in both dtypes; the flat-shading variant (last-vertex rule, clamped vertex
# colours: index and clamp switches, the same in either dtype) in float32 only, since each case
# compiles a whole-frame and a tile shader of its own
GRID = [(jnp.float32, o) for o in SHADINGS] + [(jnp.float64, o) for o in SHADINGS if o is not SHADINGS[1]]


@pytest.mark.parametrize(("dtype", "options"), GRID,
                         ids=[f"{d.__name__}-" + "-".join(map(str, o.values())) for d, o in GRID])
def test_tiled_frame_is_bit_identical_to_the_whole_frame(dtype, options):
    s = scene(dtype, **options)
    full = np.asarray(ds.render(s))
    assert full.dtype == np.dtype(dtype)
    assert 0 < np.count_nonzero(full[..., 3]) < W * H        # the sphere and background
    tiled = ds.render_tiled(s, tile=16)
    assert tiled.dtype == full.dtype and tiled.shape == (H, W, 4)
    assert np.array_equal(tiled, full)
    # render(..., tile=): the same array, scene form and keyword form
    got = ds.render(s, tile=16)
    assert isinstance(got, jax.Array) and got.dtype == full.dtype
    assert np.array_equal(np.asarray(got), full)
    kw = keyword_args(s)
    mesh_form = ds.render(s.geometry, list(s.lights), s.material, **kw, **options)
    assert np.array_equal(np.asarray(mesh_form), full)
    tiled_kw = ds.render(s.geometry, list(s.lights), s.material, tile=16, **kw, **options)
    assert np.array_equal(np.asarray(tiled_kw), full)


def test_another_tile_size():
    s = scene(jnp.float32, **SHADINGS[3])    # the whole frame of a case above: compiled once
    full = np.asarray(ds.render(s))
    assert np.array_equal(ds.render_tiled(s, tile=25), full)


def raster_args(s):
    kw = keyword_args(s)
    del kw["global_ambient"], kw["background"]
    return kw


@pytest.mark.parametrize(("dtype", "offset", "shape", "chunk"), [
    (jnp.float64, (5, 7), (20, 30), 16),      # inside the frame
    (jnp.float32, (30, 40), (16, 16), 4),     # past its bottom and right edges (padding)
])
def test_rasterized_regions_equal_the_whole_frame(dtype, offset, shape, chunk):
    # the whole frame picks its own chunk size; the regions are bit-identical whatever theirs
    s = scene(dtype)
    kw = raster_args(s)
    full = ds.rasterize(s.geometry, **kw)
    (r0, c0), (rows, cols) = offset, shape
    part = ds.rasterize(s.geometry, offset=offset, shape=shape, chunk=chunk, **kw)
    inside = (min(rows, H - r0), min(cols, W - c0))
    for name in FIELDS:
        a = np.asarray(getattr(part, name))
        b = np.asarray(getattr(full, name))[r0:r0 + rows, c0:c0 + cols]
        assert a.shape[:2] == (rows, cols)
        assert np.array_equal(a[:inside[0], :inside[1]], b), name
    tid = np.asarray(part.triangle_id)                        # pixels past the edges: empty
    assert (tid[inside[0]:] == -1).all() and (tid[:, inside[1]:] == -1).all()
    assert (np.asarray(part.depth)[inside[0]:] == 1.0).all()
    if dtype == jnp.float64:       # the default region is the rest of the frame from the offset
        # (from this offset the rest is `shape` again: the region compiled above, at the corner)
        r0, c0 = H - rows, W - cols
        rest = ds.rasterize(s.geometry, offset=(r0, c0), chunk=chunk, **kw)
        assert rest.depth.shape[:2] == (rows, cols)
        assert np.array_equal(np.asarray(rest.depth), np.asarray(full.depth)[r0:, c0:])


def test_traced_offset_one_compiled_region():
    s = scene(jnp.float32)
    kw = raster_args(s)
    full = np.asarray(ds.rasterize(s.geometry, **kw).triangle_id)
    region = jax.jit(lambda o: ds.rasterize(s.geometry, offset=o, shape=(16, 16), chunk=8,
                                            capacity=4096, **kw).triangle_id)
    for r0, c0, th, tw in tile_grid(W, H, 16):
        got = np.asarray(region(jnp.asarray([r0, c0], jnp.int32)))
        assert np.array_equal(got[:th, :tw], full[r0:r0 + th, c0:c0 + tw])


def test_keyword_form_out_and_on_tile(tmp_path):
    options = SHADINGS[2]
    s = scene(jnp.float64, **options)
    kw = keyword_args(s)
    full = np.asarray(ds.render(s.geometry, list(s.lights), s.material, **kw, **options))
    out = np.lib.format.open_memmap(tmp_path / "img.npy", mode="w+", dtype=np.float64,
                                    shape=(H, W, 4))
    got = ds.render_tiled(s.geometry, list(s.lights), s.material, tile=16, out=out, **kw,
                          **options)
    assert got is out
    assert np.array_equal(np.asarray(out), full)
    seen = {}
    res = ds.render_tiled(s, tile=16, on_tile=lambda r, c, t: seen.setdefault((r, c), t))
    assert res is None
    assert list(seen) == [(r, c) for r, c, _, _ in tile_grid(W, H, 16)]
    for (r, c), t in seen.items():                   # own sizes: cut at the frame's edges
        assert np.array_equal(t, full[r:r + 16, c:c + 16])


def test_gbuffer_scene_tiles_are_slices():
    # 2 x 2 tiles of 16 (one tile shape; the G-buffer is shaded eagerly, which compiles anew
    # for every tile, so few tiles); the G-buffer is built in one compiled call, not op by op
    g = jax.jit(ds.sphere_gbuffer, static_argnums=(0, 1))(32, 32)
    s = ds.Scene(g, [ds.PointLight(position=(1.0, 1.0, 1.0))], ds.Material(specular=0.5,
                                                                          shininess=8.0))
    full = np.asarray(ds.render(s))
    assert full.shape == (32, 32, 4)
    assert np.array_equal(ds.render_tiled(s, tile=16), full)
    assert np.array_equal(np.asarray(ds.render(s, tile=16)), full)


def test_under_a_trace_render_tile_renders_the_whole_frame():
    s = scene(jnp.float64, **SHADINGS[3])    # the whole frame of a case above: compiled once
    # jit: the tiled host loop cannot run; render(tile=) renders the whole frame, render_tiled
    # raises. Reference: the program of the untiled render, traced the same way (equal jaxprs
    # are the same computation, bit for bit, without compiling both)
    f_tiled = lambda m: ds.render(s.replace(material=m), tile=16)
    f_whole = lambda m: ds.render(s.replace(material=m))
    assert str(jax.make_jaxpr(f_tiled)(s.material)) == str(jax.make_jaxpr(f_whole)(s.material))
    # and it runs: the eager whole-frame render's values (not its bits: jit fuses differently)
    np.testing.assert_allclose(np.asarray(jax.jit(f_tiled)(s.material)),
                               np.asarray(ds.render(s)), rtol=1e-12, atol=1e-14)
    with pytest.raises(TypeError, match="trace"):
        jax.jit(lambda m: ds.render_tiled(s.replace(material=m), tile=16))(s.material)
    # grad: the same program as the untiled render's gradient (reference: that gradient)
    loss = lambda m, **k: jnp.mean(ds.render(s.replace(material=m), **k)[..., :3])
    g_tiled = jax.make_jaxpr(jax.grad(lambda m: loss(m, tile=16)))(s.material)
    g_whole = jax.make_jaxpr(jax.grad(loss))(s.material)
    assert str(g_tiled) == str(g_whole)


@pytest.mark.parametrize("tile", [0, -3, 1.5, True, "16"])
def test_bad_tile(tile):
    s = scene()
    with pytest.raises(ValueError, match="`tile` must be a positive integer"):
        ds.render_tiled(s, tile=tile)
    with pytest.raises(ValueError, match="`tile` must be a positive integer"):
        ds.render(s, tile=tile)
    with pytest.raises(ValueError, match="`tile` must be a positive integer"):
        ds.render(s.geometry, list(s.lights), s.material, tile=tile, **keyword_args(s))


def test_tile_and_fragments_exclude_each_other():
    s = scene()
    frags = ds.rasterize_scene(s)
    with pytest.raises(TypeError, match="`fragments` or `tile`"):
        ds.render(s, fragments=frags, tile=16)


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    (dict(out=np.zeros((3, 3, 4))), ValueError, "`out`"),
    (dict(out=np.zeros((H, W, 4)), on_tile=print), TypeError, "`on_tile`"),
    (dict(background=(0, 0, 0, 1)), TypeError, "render options only"),
])
def test_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        ds.render_tiled(scene(), **kwargs)


@pytest.mark.parametrize(("kwargs", "match"), [
    (dict(offset=(H, 0)), "`offset`"),
    (dict(offset=(0, -1)), "`offset`"),
    (dict(offset=(1, 2, 3)), "`offset`"),
    (dict(offset=(0.5, 1)), "`offset`"),
    (dict(offset=(0, 0), shape=(0, 4)), "`shape`"),
    (dict(offset=(0, 0), shape=(4,)), "`shape`"),
])
def test_region_errors(kwargs, match):
    s = scene()
    kw = raster_args(s)
    with pytest.raises(ValueError, match=match):
        ds.rasterize(s.geometry, **kw, **kwargs)


def test_rejects_other_inputs():
    with pytest.raises(TypeError, match="Scene or a Mesh"):
        ds.render_tiled(np.zeros((3, 3)))
    with pytest.raises(TypeError, match="needs"):
        ds.render_tiled(ds.icosphere(1), tile=8)
