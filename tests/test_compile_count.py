"""A new image size compiles only the programs whose shapes depend on it.

Reference: JAX's own record of every program it hands to XLA, the
`/jax/core/compile/backend_compile_duration` event of `jax.monitoring` with the program's name
(it fires whether XLA compiles the program or JAX's persistent cache supplies it). The
programs of one render (`diffshade.raster.rasterizer`, `diffshade.raster.renderer`):

* size-independent, shaped by the mesh alone: `_triangle_setup` (the triangles' setup, edge functions and
  interpolation planes, and the slots each tile size needs: the frame and region sizes are traced
  values) and `_vertex_stage` (eye space, normals, the vertices' or faces' lit colours);
* size-dependent: `_pixels` (tiles, z-buffer, barycentrics) and `_fragment_stage` (per-pixel
  shading and compositing).

Rendering the same scene at a second image size must compile the size-dependent programs again
and the size-independent ones never: the test fails if `_triangle_setup` or `_vertex_stage` is
compiled for the second size (or for a new tile shape), and it checks that the first render
compiled them (so a listener that heard nothing cannot pass).
"""

import collections

import jax
import numpy as np
import pytest

import diffshade as ds
from diffshade.raster import rasterizer as R

SIZE_INDEPENDENT = {"_triangle_setup", "_vertex_stage"}
SIZE_DEPENDENT = {"_pixels", "_fragment_stage"}
_EVENT = "/jax/core/compile/backend_compile_duration"


class _Programs:
    """Names of the programs handed to XLA while the context is open (jit(f) -> f)."""

    def __enter__(self):
        self.names = collections.Counter()
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def _listen(self, event, duration, fun_name=None, **kwargs):
        if event == _EVENT and fun_name:
            self.names[fun_name.removeprefix("jit(").removesuffix(")")] += 1

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


@pytest.fixture
def fresh_programs(monkeypatch):
    """No compiled program kept in this process, and no serialized executable: every program
    the render needs goes through JAX's compilation path (and its event)."""
    monkeypatch.setattr(R._compilation_cache, "executable_dir", lambda: None)
    jax.clear_caches()
    yield
    jax.clear_caches()


def _scene(shading, width, height):
    mesh = ds.icosphere(2)                                  # 162 vertices, 320 faces
    lights = [ds.PointLight(position=(2.0, 2.5, 1.0), attenuation=(1.0, 0.05, 0.01)),
              ds.DirectionalLight(direction=(-1.0, 0.3, 1.0), diffuse=(0.3, 0.4, 0.6))]
    mat = ds.Material(diffuse=(0.8, 0.3, 0.2), specular=0.6, shininess=40.0)
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=40.0, width=width, height=height)
    return ds.Scene(mesh, lights, mat, cam, shading=shading)


@pytest.mark.parametrize("shading", ["gouraud", "phong"])
def test_a_second_image_size_compiles_only_the_size_dependent_programs(fresh_programs, shading):
    with _Programs() as first:
        img1 = np.asarray(ds.render(_scene(shading, 48, 40)))
    assert SIZE_INDEPENDENT | SIZE_DEPENDENT <= set(first.names), first.names
    with _Programs() as second:
        img2 = np.asarray(ds.render(_scene(shading, 80, 64)))
    assert not SIZE_INDEPENDENT & set(second.names), (
        f"a new image size compiled size-independent programs again: {second.names}")
    assert SIZE_DEPENDENT <= set(second.names), second.names
    # the same size again compiles nothing
    with _Programs() as again:
        np.asarray(ds.render(_scene(shading, 80, 64)))
    assert not (SIZE_INDEPENDENT | SIZE_DEPENDENT) & set(again.names), again.names
    assert img1.shape == (40, 48, 4) and img2.shape == (64, 80, 4)
    assert (img1[..., 3] > 0).sum() > 100 and (img2[..., 3] > 0).sum() > 300   # drawn


def test_a_new_tile_shape_does_not_compile_the_triangle_setup_again(fresh_programs):
    scene = _scene("gouraud", 50, 44)
    with _Programs() as first:
        whole = np.asarray(ds.render(scene, tile=32))           # 32 x 32 and cut edge tiles
    assert "_triangle_setup" in first.names
    with _Programs() as second:
        tiled = np.asarray(ds.render(scene, tile=20))
    assert "_triangle_setup" not in second.names and "_pixels" in second.names, second.names
    np.testing.assert_array_equal(tiled, whole)                 # tiles: the same pixels
