"""The lighting equation of OpenGL 2.1's fixed-function pipeline, exact and differentiable.

For a surface point p with unit normal n, viewer direction v and lights i, `shade` computes

    c = e + ka * ga + sum_i att_i * spot_i * [ka * Ia_i + max(n.l_i, 0) kd * Id_i
                                              + f_i * max(n.h_i, 0)^s ks * Is_i]

per RGB channel ("blinn", the modified Phong model; OpenGL's), or with `max(v.r_i, 0)^s` in place of
`max(n.h_i, 0)^s` ("phong"). Here l_i is the unit vector towards light i, h_i = normalize(l_i + v),
r_i = 2 (n.l_i) n - l_i, f_i = 0 where n.l_i <= 0 (else 1), att_i = 1 / (kc + kl d + kq d^2) for
positional lights (1 for directional ones), spot_i the spotlight factor (1 for other lights), e the
emission, ga the global ambient light. The infinite viewer uses v = (0, 0, 1) (eye space); the local
viewer v = normalize(eye - p). Colours are linear and unclamped.

Exactness and gradients. Every function here has finite gradients everywhere in its domain:
normalization of a zero vector returns 0 with gradient 0 (the "double where": the branch not taken
is fed a safe value so that no NaN reaches the gradient), `x^s` is written so that its value and
gradient are exact and finite at x = 0 and s = 0 (0^0 = 1, as C's `pow`), and the hard spotlight
edge has an optional smooth band (`SpotLight.softness`).

Speed. Vectors are handled as three separate component arrays: XLA fuses the whole equation into one
loop over points, whereas (..., 3) arrays reduced over their short last axis are not fused.
`shade` evaluates the equation through diffshade.shading.kernel (one pass over all lights and
both faces); the functions below are the equation's pieces for direct use, and `_shade_reference`
is the whole equation written with them and a lax.scan over lights (the reference of the
derivative tests).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array, check_choice, check_finite, check_values, rgb
from .kernel import UNROLL_LIMIT, Config, shade_kernel, stack_last
from .kernel import spot_constants as _spot_constants
from .lights import DirectionalLight, Light, PointLight, SpotLight
from .materials import Material

__all__ = [
    "safe_pow",
    "normalize",
    "reflect",
    "halfway",
    "attenuation",
    "spot_factor",
    "phong_specular",
    "blinn_specular",
    "shade",
    "MODELS",
]

MODELS = ("blinn", "phong")
BACKWARDS = ("autodiff", "closed_form")

# Lights of one type up to this count go through the kernel (diffshade.shading.kernel); more go
# through lax.scan with plain autodiff.
_UNROLL_LIMIT = UNROLL_LIMIT


# ----------------------------------------------------------------------------------------------
# Component-wise vector helpers: a vector is a tuple (x, y, z) of broadcastable arrays.


def _split(v):
    return (v[..., 0], v[..., 1], v[..., 2])


def _stack(c):
    return jnp.stack(jnp.broadcast_arrays(*c), axis=-1)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _normalize_with_norm(v):
    sq = _dot(v, v)
    nonzero = sq > 0
    norm = jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    inv = jnp.where(nonzero, 1.0 / norm, 0.0)
    return tuple(c * inv for c in v), jnp.where(nonzero, norm, 0.0)


def _normalize(v):
    return _normalize_with_norm(v)[0]


def safe_pow(x: ArrayLike, s: ArrayLike) -> Array:
    """`x ** s` for x >= 0 and s >= 0, with finite gradients everywhere.

    Computed as exp(s log x), accurate to a few ulps of s log x. At x = 0 the value is exactly 0
    (1 when s = 0, as C's `pow`) and both partial derivatives are taken as 0, where
    `d/ds x^s = x^s log x` would otherwise be NaN.
    """
    x = jnp.asarray(x)
    positive = x > 0
    x_safe = jnp.where(positive, x, 1.0)
    # exp(s log x) rather than pow: XLA's CPU pow is not vectorized (about 1.5x slower here).
    return jnp.where(positive, jnp.exp(s * jnp.log(x_safe)), jnp.where(s == 0, 1.0, 0.0))


def normalize(v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """`v / |v|` along the last axis; the zero vector maps to zero (finite gradient)."""
    return _stack(_normalize(_split(jnp.asarray(v))))


def reflect(l: Float[ArrayLike, "*batch 3"], n: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Mirror direction r = 2 (l.n) n - l of the unit vector `l` about the unit normal `n`."""
    lc, nc = _split(jnp.asarray(l)), _split(jnp.asarray(n))
    ln = _dot(lc, nc)
    return _stack(tuple(2 * ln * ni - li for li, ni in zip(lc, nc, strict=True)))


def halfway(l: Float[ArrayLike, "*batch 3"], v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Halfway vector h = (l + v) / |l + v| (zero where l = -v)."""
    lc, vc = _split(jnp.asarray(l)), _split(jnp.asarray(v))
    return _stack(_normalize(tuple(a + b for a, b in zip(lc, vc, strict=True))))


def attenuation(distance: Float[ArrayLike, "*batch"],
                coefficients: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch"]:
    """Distance attenuation 1 / (kc + kl d + kq d^2) with `coefficients` = (kc, kl, kq)."""
    k = jnp.asarray(coefficients)
    d = jnp.asarray(distance)
    return 1.0 / (k[..., 0] + k[..., 1] * d + k[..., 2] * d * d)


def _spot(cos_angle, cutoff, exponent, softness):
    """Spot factor from cos(angle between -l and the axis); see `spot_factor`."""
    cos_cut, cos_outer, inv_width, soft, no_cone = _spot_constants(cutoff, softness)
    hard = (cos_angle >= cos_cut).astype(cos_angle.dtype)
    t = jnp.clip((cos_angle - cos_outer) * inv_width, 0.0, 1.0)
    edge = jnp.where(soft, t * t * (3.0 - 2.0 * t), hard)
    factor = edge * safe_pow(jnp.maximum(cos_angle, 0.0), exponent)
    return jnp.where(no_cone, 1.0, factor)


def spot_factor(l: Float[ArrayLike, "*batch 3"], direction: Float[ArrayLike, "*batch 3"],
                cutoff: ArrayLike, exponent: ArrayLike, softness: ArrayLike = 0.0) -> Float[Array, "*batch"]:
    """OpenGL's spotlight factor.

    Args:
        l: unit vectors from the surface towards the light, (*batch, 3).
        direction: spot axis (normalized here), from the light into the scene, (*batch, 3).
        cutoff: half-angle in degrees ([0, 90], or 180 for no cone: factor 1).
        exponent: falloff exponent >= 0.
        softness: width in degrees of a smoothstep band centred on the cutoff (0 = hard edge).

    Returns:
        `max(-l.s, 0)^exponent` inside the cone (angle <= cutoff), 0 outside, shape (*batch,).
    """
    lc = _split(jnp.asarray(l))
    s = _normalize(_split(jnp.asarray(direction)))
    cos_angle = -_dot(lc, s)
    return _spot(cos_angle, jnp.asarray(cutoff), jnp.asarray(exponent), jnp.asarray(softness))


def _specular_base(model, n, l, v, n_dot_l):
    if model == "blinn":
        return jnp.maximum(_dot(n, _normalize(tuple(a + b for a, b in zip(l, v, strict=True)))), 0.0)
    r = tuple(2 * n_dot_l * ni - li for li, ni in zip(l, n, strict=True))
    return jnp.maximum(_dot(v, r), 0.0)


def phong_specular(n, l, v, shininess) -> Array:
    """Phong specular factor `f max(v.r, 0)^shininess` (f = 0 where n.l <= 0); unit (*batch, 3) inputs."""
    n, l, v = (_split(jnp.asarray(x)) for x in (n, l, v))
    ndl = _dot(n, l)
    return jnp.where(ndl > 0, safe_pow(_specular_base("phong", n, l, v, ndl), shininess), 0.0)


def blinn_specular(n, l, v, shininess) -> Array:
    """Modified Phong (Blinn) factor `f max(n.h, 0)^shininess` (f = 0 where n.l <= 0)."""
    n, l, v = (_split(jnp.asarray(x)) for x in (n, l, v))
    ndl = _dot(n, l)
    return jnp.where(ndl > 0, safe_pow(_specular_base("blinn", n, l, v, ndl), shininess), 0.0)


# ----------------------------------------------------------------------------------------------
# shade()

_LIGHT_TYPES = (PointLight, SpotLight, DirectionalLight)


def as_light_list(lights) -> list[Light]:
    """`lights` (a light or a non-empty sequence of lights) as a list; a TypeError or
    ValueError naming `lights` otherwise."""
    if isinstance(lights, Light):
        return [lights]
    if not isinstance(lights, Sequence) or isinstance(lights, str):
        raise TypeError(
            f"`lights` must be a light or a list of lights (PointLight, DirectionalLight, "
            f"SpotLight), got {type(lights).__name__}"
        )
    lights = list(lights)
    if not lights:
        raise ValueError("`lights` must contain at least one light, got an empty list")
    for i, light in enumerate(lights):
        if not isinstance(light, _LIGHT_TYPES):
            raise TypeError(
                f"`lights[{i}]` must be a PointLight, DirectionalLight or SpotLight, got "
                f"{type(light).__name__}"
            )
    return lights


def _flatten_light(light: Light) -> Light:
    """Broadcast every field to the light's batch shape and flatten it to one leading axis."""
    batch = light.batch_shape
    n = math.prod(batch)

    def flat(name, value):
        value = jnp.asarray(value)        # a leaf set to a Python number by eqx.tree_at
        core = value.shape[value.ndim - light._core_ndim(name):]
        return jnp.reshape(jnp.broadcast_to(value, batch + core), (n,) + core)

    # Every field of a light is an array leaf, flattened by equinox in field order.
    leaves = [flat(f.name, getattr(light, f.name)) for f in dataclasses.fields(light)]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(light), leaves)


def _group_lights(lights: list[Light]) -> list[Light]:
    """Stack lights of one type (flattening batches) so that each group is one pytree, axis 0."""
    groups = []
    for cls in _LIGHT_TYPES:
        members = [_flatten_light(light) for light in lights if type(light) is cls]
        if members:
            groups.append(jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, 0), *members))
    return groups


def _light_terms(light, p, n, v, model, shininess):
    """Per-light factors: (scale = att * spot, n.l clamped, specular factor), scalars per point."""
    if isinstance(light, DirectionalLight):
        l = _normalize(_split(light.direction))
        scale = None
    else:
        to_light = tuple(light.position[..., i] - p[i] for i in range(3))
        l, d = _normalize_with_norm(to_light)
        k = light.attenuation
        scale = 1.0 / (k[..., 0] + k[..., 1] * d + k[..., 2] * d * d)
        if isinstance(light, SpotLight):
            s = _normalize(_split(light.direction))
            scale = scale * _spot(-_dot(l, s), light.cutoff, light.exponent, light.softness)
    ndl = _dot(n, l)
    spec = jnp.where(ndl > 0, safe_pow(_specular_base(model, n, l, v, ndl), shininess), 0.0)
    return scale, jnp.maximum(ndl, 0.0), spec


def _accumulate(group, p, n, v, model, mat, acc):
    """Add the contributions of one stacked group of lights to the RGB accumulator `acc`."""
    ka, kd, ks = (_split(x) for x in (mat.ambient, mat.diffuse, mat.specular))

    def one(light, acc):
        scale, diff, spec = _light_terms(light, p, n, v, model, mat.shininess)
        out = []
        for c in range(3):
            term = (ka[c] * light.ambient[..., c] + diff * kd[c] * light.diffuse[..., c]
                    + spec * ks[c] * light.specular[..., c])
            out.append(acc[c] + (term if scale is None else scale * term))
        return tuple(out)

    count = jax.tree_util.tree_leaves(group)[0].shape[0]
    if count <= _UNROLL_LIMIT:
        for i in range(count):
            acc = one(jax.tree_util.tree_map(lambda x, i=i: x[i], group), acc)
        return acc
    acc = tuple(jnp.broadcast_to(a, jnp.broadcast_shapes(jnp.shape(a), p[0].shape, n[0].shape))
                for a in acc)
    return jax.lax.scan(lambda a, light: (one(light, a), None), acc, group)[0]


def shade(
    points: Float[ArrayLike, "*batch 3"],
    normals: Float[ArrayLike, "*batch 3"],
    lights: Light | Sequence[Light],
    material: Material,
    *,
    model: str = "blinn",
    global_ambient: Float[ArrayLike, "3"] | float = 0.2,
    local_viewer: bool = False,
    two_sided: bool = False,
    eye: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
    front_facing: ArrayLike | None = None,
    back_material: Material | None = None,
    backward: str = "autodiff",
) -> Float[Array, "*batch 3"]:
    """Evaluate the classic lighting equation at surface points (eye space).

    Args:
        points: surface positions, (*batch, 3).
        normals: surface normals, (*batch, 3), broadcastable with `points`; normalized here (a zero
            normal gives only the emission and ambient terms).
        lights: one light or a list mixing `PointLight`, `DirectionalLight` and `SpotLight`; a light
            with batch axes counts as that many lights. Contributions are summed.
        material: the front material; its fields may carry batch axes broadcastable with `points`.
        model: "blinn" (modified Phong, (n.h)^s, OpenGL's) or "phong" ((v.r)^s).
        global_ambient: RGB ambient light `ga` (OpenGL's GL_LIGHT_MODEL_AMBIENT, default 0.2).
        local_viewer: False uses v = (0, 0, 1) (infinite viewer, OpenGL's default); True uses
            v = normalize(eye - p).
        two_sided: light back faces with the flipped normal (and `back_material` if given).
        eye: viewer position for the local viewer, default the eye-space origin.
        front_facing: optional boolean (*batch,) saying which points are front-facing (e.g. from
            the rasterizer's winding); by default a point is back-facing where n.v < 0.
        back_material: material for back faces when `two_sided` (default: `material`).
        backward: how derivatives are computed. "autodiff" (default): JAX's autodiff of the
            kernel's forward pass (over blocks of points on large frames). "closed_form": the
            kernel's closed-form backward pass over blocks of points (reverse mode; forward mode
            evaluates its transpose), equal to autodiff to rounding: on a 512x512 frame on the
            CPU, value_and_grad about as fast, jvp 1.4-1.6x slower and both slower to compile
            (see diffshade.shading.kernel). Values are the same either way.

    Raises:
        ValueError: naming the leaf (e.g. "`lights[0].position` must be finite, got
            [nan 1. 2.]", "`material.shininess` must be >= 0, got -1.0") when a concrete value
            is NaN or inf or outside its domain, however it was set (constructor,
            `eqx.tree_at`): every leaf of `lights`, `material`, `back_material`,
            `global_ambient`, `eye`, `points` and `normals`. Under jit/vmap/grad nothing is
            checked (use `diffshade.check_params` there).

    Returns:
        Unclamped linear RGB, shape broadcast(points, normals)[:-1] + (3,). The opacity is
        `material.alpha`. Differentiable with respect to every float leaf of the inputs, in
        forward and reverse mode, to any order, under jit and vmap, with either `backward`.
    """
    # Every leaf of the parameters, however it was set (constructor, eqx.tree_at, replace):
    # finite and in its domain, when concrete (one host pass; nothing under a trace).
    check_values(("lights", as_light_list(lights)), ("material", material),
                 ("back_material", back_material),
                 ("global_ambient", global_ambient, "nonnegative"), ("eye", eye, "real"))
    return _shade(points, normals, lights, material, model=model, global_ambient=global_ambient,
                  local_viewer=local_viewer, two_sided=two_sided, eye=eye,
                  front_facing=front_facing, back_material=back_material, kernel=True,
                  backward=backward)


def _shade(points, normals, lights, material, *, model, global_ambient, local_viewer, two_sided,
           eye, front_facing, back_material, kernel, backward="autodiff"):
    """shade() after its defaults; `kernel=False` is the plain-autodiff reference (tests)."""
    check_choice(model, "model", MODELS)
    check_choice(backward, "backward", BACKWARDS)
    lights = as_light_list(lights)
    if not isinstance(material, Material):
        raise TypeError(f"`material` must be a diffshade.Material, got {type(material).__name__}")
    if back_material is not None and not isinstance(back_material, Material):
        raise TypeError(
            f"`back_material` must be a diffshade.Material or None, got {type(back_material).__name__}"
        )
    points = as_float_array(points, "points")
    normals = as_float_array(normals, "normals")
    for name, arr in (("points", points), ("normals", normals)):
        if arr.ndim == 0 or arr.shape[-1] != 3:
            raise ValueError(f"`{name}` must have shape (..., 3), got shape {tuple(arr.shape)}")
        check_finite(arr, name)
    try:
        jnp.broadcast_shapes(points.shape, normals.shape)
    except ValueError as err:
        raise ValueError(
            f"`points` {tuple(points.shape)} and `normals` {tuple(normals.shape)} must broadcast"
        ) from err
    ga = rgb(global_ambient, "global_ambient")
    eye = as_float_array(eye, "eye")
    if eye.shape != (3,):
        raise ValueError(f"`eye` must have shape (3,), got shape {tuple(eye.shape)}")

    facing = None
    if two_sided and front_facing is not None:
        out_shape = jnp.broadcast_shapes(points.shape, normals.shape)[:-1]
        facing = jnp.broadcast_to(jnp.asarray(front_facing, bool), out_shape)
    back = back_material if (two_sided and back_material is not None) else None
    groups = _group_lights(lights)
    if not kernel or any(jax.tree_util.tree_leaves(g)[0].shape[0] > _UNROLL_LIMIT
                         for g in groups):
        return _shade_scan(points, normals, groups, material, model=model, global_ambient=ga,
                           local_viewer=local_viewer, two_sided=two_sided, eye=eye,
                           facing=facing, back_material=back)
    return _shade_unrolled(points, normals, groups, material, model=model, global_ambient=ga,
                           local_viewer=local_viewer, two_sided=two_sided, eye=eye,
                           facing=facing, back_material=back,
                           closed_form=backward == "closed_form")


_KINDS = {PointLight: "point", SpotLight: "spot", DirectionalLight: "directional"}
_LIGHT_FIELDS = {
    "point": ("ambient", "diffuse", "specular", "position", "attenuation"),
    "spot": ("ambient", "diffuse", "specular", "position", "direction", "cutoff", "exponent",
             "attenuation", "softness"),
    "directional": ("ambient", "diffuse", "specular", "direction"),
}
_MATERIAL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess")


def _shade_unrolled(points, normals, groups, material, *, model, global_ambient, local_viewer,
                    two_sided, eye, facing, back_material, closed_form=False):
    """shade() through the kernel: every light unrolled."""
    kinds, lights = [], []
    for group in groups:
        kind = _KINDS[type(group)]
        count = jax.tree_util.tree_leaves(group)[0].shape[0]
        for i in range(count):
            kinds.append(kind)
            lights.append({f: getattr(group, f)[i] for f in _LIGHT_FIELDS[kind]})
    mat = {f: getattr(material, f) for f in _MATERIAL_FIELDS}
    back = None if back_material is None else {f: getattr(back_material, f)
                                               for f in _MATERIAL_FIELDS}
    cfg = Config(kinds=tuple(kinds), model=model, local_viewer=bool(local_viewer),
                 two_sided=bool(two_sided), has_back=back is not None,
                 has_facing=facing is not None,
                 out_shape=tuple(jnp.broadcast_shapes(points.shape, normals.shape)[:-1]),
                 closed_form=closed_form)
    args = dict(lights=tuple(lights), mat=mat, back=back, ga=global_ambient, eye=eye,
                points=points, normals=normals, facing=facing)
    return shade_kernel(cfg, args)


def _shade_scan(points, normals, groups, material, *, model, global_ambient, local_viewer,
                two_sided, eye, facing, back_material):
    """shade() for many lights of one type: lax.scan over each group, plain autodiff.

    Also the reference implementation the kernel's derivatives are tested against."""
    ga = global_ambient
    p = _split(points)
    n = _normalize(_split(normals))
    if local_viewer:
        v = _normalize(tuple(eye[i] - p[i] for i in range(3)))
    else:
        v = tuple(jnp.asarray(c, dtype=points.dtype) for c in (0.0, 0.0, 1.0))

    def side(n, mat):
        ka, em = _split(mat.ambient), _split(mat.emission)
        acc = tuple(em[c] + ka[c] * ga[c] for c in range(3))
        for group in groups:
            acc = _accumulate(group, p, n, v, model, mat, acc)
        return acc

    rgb_front = side(n, material)
    if two_sided:
        front = (_dot(n, v) >= 0) if facing is None else facing
        flipped = tuple(-c for c in n)
        rgb_back = side(flipped, back_material if back_material is not None else material)
        rgb_front = tuple(jnp.where(front, f, b) for f, b in zip(rgb_front, rgb_back, strict=True))
    out_shape = jnp.broadcast_shapes(points.shape, normals.shape)[:-1]
    return _interleave(tuple(jnp.broadcast_to(c, out_shape) for c in rgb_front))


def _interleave(channels):
    """Stack the three channel arrays into (..., 3).

    Fused into the (..., 3) concatenation, XLA's CPU backend would evaluate the whole lighting
    equation once per channel, without vectorizing. A conditional is a fusion boundary: the
    channels are computed by one loop first, then interleaved (1.5-3x faster here). Both
    branches are the same stack, so the data-dependent predicate only keeps XLA from folding it.
    """
    if channels[0].size == 0:
        return stack_last(channels)
    return jax.lax.cond(jnp.isfinite(channels[0].reshape(-1)[0]), stack_last, stack_last,
                        channels)


def _shade_reference(points, normals, lights, material, *, model="blinn", global_ambient=0.2,
                     local_viewer=False, two_sided=False, eye=(0.0, 0.0, 0.0), front_facing=None,
                     back_material=None):
    """shade() without the kernel: the equation as written above, differentiated by JAX."""
    return _shade(points, normals, lights, material, model=model, global_ambient=global_ambient,
                  local_viewer=local_viewer, two_sided=two_sided, eye=eye,
                  front_facing=front_facing, back_material=back_material, kernel=False)
