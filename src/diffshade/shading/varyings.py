"""The course's per-fragment shader ("phong_varyings"): lighting from interpolated varyings.

Angel & Shreiner's per-fragment lighting example computes the unit vectors N (normal matrix x
normal), L (towards each light) and E (towards the eye) in its vertex shader; the rasterizer
interpolates them as GLSL smooth varyings; its fragment shader evaluates the lighting equation
with them. This module holds both shader stages: `vertex_varyings` (per vertex) and
`fragment_colours` (per fragment, from the interpolated values). The interpolation between them
belongs to the rasterizer (`diffshade.raster.renderer`).

Vectors are tuples of three component arrays (as in `diffshade.shading.lighting`: XLA fuses
them into one loop over the points). Lights are given as `single_lights(lights)`: each light
object split into its individual lights, `(type, fields)` with the fields as arrays without
batch axes.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from .lighting import safe_pow, spot_factor
from .lights import DirectionalLight, SpotLight

__all__ = ["unit", "dot3", "components", "single_lights", "vertex_varyings",
           "varyings_lighting", "fragment_colours"]


def unit(v):
    """v / |v| and |v| per point for a component tuple `v`; the zero vector gives 0 with
    finite gradients ("double where")."""
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    nonzero = sq > 0
    norm = jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    inv = jnp.where(nonzero, 1.0 / norm, 0.0)
    return tuple(c * inv for c in v), jnp.where(nonzero, norm, 0.0)


def dot3(a, b):
    """a . b of two component tuples."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def components(x):
    """The component tuple (x[..., 0], x[..., 1], x[..., 2]) of a (..., 3) array."""
    return (x[..., 0], x[..., 1], x[..., 2])


def single_lights(lights):
    """Each light object split into its individual lights (batch axes flattened): a list of
    (type, {field name: array without batch axes})."""
    out = []
    for light in lights:
        batch = light.batch_shape
        count = math.prod(batch)
        fields = {}
        for f in dataclasses.fields(light):
            v = getattr(light, f.name)
            core = v.shape[v.ndim - light._core_ndim(f.name):]
            fields[f.name] = jnp.reshape(jnp.broadcast_to(v, batch + core), (count,) + core)
        out += [(type(light), {k: a[i] for k, a in fields.items()}) for i in range(count)]
    return out


def vertex_varyings(pe, n_eye, singles, *, local_viewer):
    """The vertex shader's outputs that vary over a triangle: a list of (n, 3) arrays.

    `pe` (n, 3) eye-space positions and `n_eye` (n, 3) unit eye-space normals come first, then
    E = normalize(-pe) when `local_viewer`, then L = normalize(light position - pe) for each
    positional light of `singles`, in order. Directional lights and the infinite viewer give
    constant vectors, which interpolation leaves unchanged, so they are not listed here.
    """
    columns = [pe, n_eye]
    if local_viewer:
        columns.append(jnp.stack(unit(components(-pe))[0], -1))
    for cls, f in singles:
        if cls is not DirectionalLight:
            columns.append(jnp.stack(unit(components(f["position"] - pe))[0], -1))
    return columns


def varyings_lighting(p, n, e, ls, singles, mat, global_ambient, model):
    """The lighting equation from interpolated varyings, RGB component tuple per pixel.

    `n`, `e` and each `ls[i]` are used as given (unit only when renormalized by the caller); the
    half vector is normalize(l + e), the Phong reflection 2 (n.l) n - l. Attenuation and the spot
    factor use the exact direction and distance from the interpolated position `p` to the light.
    """
    ka, kd, ks, em = (components(x)
                      for x in (mat.ambient, mat.diffuse, mat.specular, mat.emission))
    acc = [em[c] + ka[c] * global_ambient[c] for c in range(3)]
    for (cls, f), l in zip(singles, ls, strict=True):
        scale = None
        if cls is not DirectionalLight:
            to_light, dist = unit(tuple(f["position"][i] - p[i] for i in range(3)))
            k = f["attenuation"]
            scale = 1.0 / (k[0] + k[1] * dist + k[2] * dist * dist)
            if cls is SpotLight:
                scale = scale * spot_factor(jnp.stack(to_light, -1), f["direction"], f["cutoff"],
                                            f["exponent"], f["softness"])
        ndl = dot3(n, l)
        if model == "blinn":
            base = jnp.maximum(dot3(n, unit(tuple(a + b for a, b in zip(l, e, strict=True)))[0]),
                               0.0)
        else:
            base = jnp.maximum(dot3(e, tuple(2 * ndl * ni - li
                                             for ni, li in zip(n, l, strict=True))), 0.0)
        spec = jnp.where(ndl > 0, safe_pow(base, mat.shininess), 0.0)
        diff = jnp.maximum(ndl, 0.0)
        for c in range(3):
            term = (ka[c] * f["ambient"][c] + diff * kd[c] * f["diffuse"][c]
                    + spec * ks[c] * f["specular"][c])
            acc[c] = acc[c] + (term if scale is None else scale * term)
    return acc


def fragment_colours(interpolated, singles, material, back_material, global_ambient, front, *,
                     model, local_viewer, two_sided, normalize):
    """The fragment shader: RGB component tuple per fragment.

    `interpolated` is the list `vertex_varyings` returned, each entry a component tuple of the
    interpolated values per fragment. `normalize` renormalizes N, E and L (False uses them as
    interpolated, as the course's WebGL shader does); `two_sided` lights back faces (where
    `front` is False) with the flipped normal and `back_material` (default `material`).
    """
    dt = interpolated[0][0].dtype
    p, n = interpolated[0], interpolated[1]
    rest = iter(interpolated[2:])
    e = next(rest) if local_viewer else tuple(jnp.asarray(c, dt) for c in (0.0, 0.0, 1.0))
    ls = [unit(components(f["direction"]))[0] if cls is DirectionalLight else next(rest)
          for cls, f in singles]
    if normalize:
        n, e = unit(n)[0], unit(e)[0]
        ls = [unit(l)[0] for l in ls]
    ga = jnp.asarray(global_ambient, dt)
    rgb = varyings_lighting(p, n, e, ls, singles, material, ga, model)
    if two_sided:
        back = varyings_lighting(p, tuple(-c for c in n), e, ls, singles,
                                 back_material if back_material is not None else material,
                                 ga, model)
        rgb = [jnp.where(front, a, b) for a, b in zip(rgb, back, strict=True)]
    return rgb
