"""Small fitting problems shared by the tests/test_fit_*.py modules (not a test file).

Tiny analytic-sphere scenes (a G-buffer: no rasterization), so that each distinct solve compiles
once and runs in milliseconds. The truths are known by construction.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

import diffshade as ds
from diffshade.raster.gbuffer import sphere_gbuffer

SIZE = 20
G = sphere_gbuffer(SIZE, SIZE, center=(0.0, 0.0, -3.0))
LIGHT = ds.PointLight(position=(2.0, 2.5, 1.0), ambient=0.1, diffuse=(0.9, 0.85, 0.8),
                      specular=0.9, attenuation=(1.0, 0.02, 0.005))
SATURATED = ds.Material(ambient=(1.0, 0.0, 1.0), diffuse=(1.0, 0.8, 0.0),
                        specular=(1.0, 0.8, 0.0), shininess=30.0)
GREY = ds.Material(ambient=0.5, diffuse=0.5, specular=0.5, shininess=60.0)
MATERIAL = lambda s: (s.material.ambient, s.material.diffuse, s.material.specular,  # noqa: E731
                      s.material.shininess)


def scene(light=LIGHT, material=SATURATED, lights=None, g=G):
    return ds.Scene(g, [light] if lights is None else lights, material, global_ambient=0.1,
                    local_viewer=True)


def cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def rgb(s):
    return ds.render(s)[..., :3]


def replace(tree, where, value):
    return eqx.tree_at(where, tree, jnp.asarray(value, dtype=where(tree).dtype))
