"""The lighting equation as one kernel over component planes.

`shade` (diffshade.shading.lighting) validates its arguments and hands them here. The kernel works on
vectors stored as three separate component arrays ("planes": x, y and z of every point), which is
how XLA's CPU backend vectorizes best, and evaluates every light and both faces of a two-sided
surface in one pass (a back face is the front face with the normal flipped, so the side is chosen
per point before the lights are summed rather than after).

Derivatives are JAX's own (forward and reverse mode, any order): the kernel is written so that
plain autodiff is exact and finite everywhere. A hand-written closed-form backward (per-light
partials reduced with one matrix product) was built and tested to 1e-10 against autodiff, but it
measured no faster than autodiff on the CPU (value_and_grad 11.0x the forward against 9.6x, same
run) and needed a batching rule registered in JAX's internals for `linear_call`, so it is not used.

Exactness at degenerate points is that of plain autodiff of the equation as written in
diffshade.shading.lighting (the double-where normalization, `safe_pow`, `max` with the derivative
1/2 at a tie, as `jnp.maximum`): the kernel agrees with that reference to rounding, values and
derivatives (tested at n.l = 0, n.h = 0, zero vectors, shininess 0, a light on the surface and points
on the cone edge).

"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

__all__ = ["shade_kernel", "spot_constants", "UNROLL_LIMIT"]

# Lights of one type up to this count are unrolled into the kernel; shade() sends more through
# its lax.scan path (plain autodiff).
UNROLL_LIMIT = 8

_DEG = math.pi / 180.0


class Config(NamedTuple):
    """Static configuration of one kernel: light kinds in order, and the shading options."""

    kinds: tuple[str, ...]  # "point" | "spot" | "directional", one per light
    model: str
    local_viewer: bool
    two_sided: bool
    has_back: bool
    has_facing: bool
    out_shape: tuple[int, ...]


# ----------------------------------------------------------------------------------------------
# Plane helpers: a vector is a tuple (x, y, z) of broadcastable arrays.


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(v):
    """(v / |v|, 1 / |v|, |v|), all zero where v = 0 (no NaN reaches either branch)."""
    sq = _dot(v, v)
    nz = sq > 0
    inv = jnp.where(nz, 1.0 / jnp.sqrt(jnp.where(nz, sq, 1.0)), 0.0)
    return tuple(c * inv for c in v), inv, sq * inv


def _pow(x, s):
    """safe_pow for x >= 0: exp(s log x), 0 at x = 0 (1 when s = 0); also returns log x (0 at 0)."""
    pos = x > 0
    log = jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), 0.0)
    return jnp.where(pos, jnp.exp(s * log), jnp.where(s == 0, 1.0, 0.0)), log, pos


def spot_constants(cutoff, softness):
    """Per-light scalars of the spot factor: (cos_cut, cos_outer, inv_width, soft, no_cone)."""
    smooth_band = softness > 0
    half = 0.5 * jnp.where(smooth_band, softness, 1.0)
    cos_cut = jnp.cos(cutoff * _DEG)
    cos_outer = jnp.cos(jnp.clip(cutoff + half, 0.0, 180.0) * _DEG)
    width = jnp.cos(jnp.clip(cutoff - half, 0.0, 180.0) * _DEG) - cos_outer
    soft = smooth_band & (width > 0)
    inv_width = jnp.where(soft, 1.0 / jnp.where(soft, width, 1.0), 0.0)
    return cos_cut, cos_outer, inv_width, soft, cutoff == 180.0


# ----------------------------------------------------------------------------------------------
# Forward pass


def _geometry(cfg, args):
    """Per-point quantities shared by all lights: unit normal (flipped on back faces), viewer."""
    p = tuple(args["points"][..., i] for i in range(3))
    n_raw = tuple(args["normals"][..., i] for i in range(3))
    n, n_inv, _ = _unit(n_raw)
    if cfg.local_viewer:
        eye = args["eye"]
        v, v_inv, _ = _unit(tuple(eye[i] - p[i] for i in range(3)))
    else:
        dtype = args["points"].dtype
        v, v_inv = tuple(jnp.asarray(c, dtype) for c in (0.0, 0.0, 1.0)), None
    facing = sign = None
    if cfg.two_sided:
        facing = args["facing"] if cfg.has_facing else (_dot(n, v) >= 0)
        sign = jnp.where(facing, 1.0, -1.0).astype(args["points"].dtype)
        n_side = tuple(c * sign for c in n)
    else:
        n_side = n
    return dict(p=p, n_raw=n_raw, n0=n, n=n_side, n_inv=n_inv, v=v, v_inv=v_inv, facing=facing,
                sign=sign)


def _light_terms(kind, light, geo, model, shininess):
    """Per-point factors of one light and the intermediates the backward pass needs."""
    p, n, v = geo["p"], geo["n"], geo["v"]
    t = {}
    if kind == "directional":
        l, l_inv, _ = _unit(tuple(light["direction"][i] for i in range(3)))
        t.update(l=l, l_inv=l_inv)
        scale = None
    else:
        pos, k = light["position"], light["attenuation"]
        l, l_inv, d = _unit(tuple(pos[i] - p[i] for i in range(3)))
        quad = k[0] + k[1] * d + k[2] * (d * d)
        att = 1.0 / quad
        t.update(l=l, l_inv=l_inv, d=d, att=att)
        scale = att
        if kind == "spot":
            s, s_inv, _ = _unit(tuple(light["direction"][i] for i in range(3)))
            cos_cut, cos_outer, inv_width, soft, no_cone = spot_constants(light["cutoff"],
                                                                          light["softness"])
            cos_a = -_dot(l, s)
            hard = (cos_a >= cos_cut).astype(cos_a.dtype)
            traw = (cos_a - cos_outer) * inv_width
            tt = jnp.clip(traw, 0.0, 1.0)
            edge = jnp.where(soft, tt * tt * (3.0 - 2.0 * tt), hard)
            spw, log_c, pos_c = _pow(jnp.maximum(cos_a, 0.0), light["exponent"])
            spot = jnp.where(no_cone, 1.0, edge * spw)
            t.update(s=s, s_inv=s_inv, cos_a=cos_a, cos_outer=cos_outer, inv_width=inv_width,
                     soft=soft, no_cone=no_cone, tt=tt, traw=traw, edge=edge, spw=spw,
                     log_c=log_c, pos_c=pos_c, spot=spot)
            scale = att * spot
    ndl = _dot(n, l)
    if model == "blinn":
        h, h_inv, _ = _unit(tuple(a + b for a, b in zip(l, v, strict=True)))
        braw = _dot(n, h)
        t.update(h=h, h_inv=h_inv)
    else:
        nv, lv = _dot(n, v), _dot(l, v)
        braw = 2.0 * ndl * nv - lv
        t.update(nv=nv)
    base = jnp.maximum(braw, 0.0)
    pw, log_b, pos_b = _pow(base, shininess)
    lit = ndl > 0
    spec = jnp.where(lit, pw, 0.0)
    t.update(ndl=ndl, dif=jnp.maximum(ndl, 0.0), braw=braw, base=base, log_b=log_b, pos_b=pos_b,
             lit=lit, spec=spec, scale=scale)
    return t


def _forward(cfg, args):
    geo = _geometry(cfg, args)
    mat = _select_material(cfg, args, geo)
    ka, kd, ks, em = (_channels(mat[k]) for k in ("ambient", "diffuse", "specular", "emission"))
    ga = args["ga"]
    acc = [em[c] + ka[c] * ga[c] for c in range(3)]
    for kind, light in zip(cfg.kinds, args["lights"], strict=True):
        t = _light_terms(kind, light, geo, cfg.model, mat["shininess"])
        for c in range(3):
            term = (ka[c] * light["ambient"][c] + t["dif"] * (kd[c] * light["diffuse"][c])
                    + t["spec"] * (ks[c] * light["specular"][c]))
            acc[c] = acc[c] + (term if t["scale"] is None else t["scale"] * term)
    return _interleave(tuple(jnp.broadcast_to(a, cfg.out_shape) for a in acc))


def _channels(x):
    return tuple(x[..., c] for c in range(3))


def _select_material(cfg, args, geo):
    mat = args["mat"]
    if not (cfg.two_sided and cfg.has_back):
        return mat
    back, facing = args["back"], geo["facing"]
    out = {}
    for k in mat:
        if k == "shininess":
            out[k] = jnp.where(facing, mat[k], back[k])
        else:
            out[k] = jnp.where(facing[..., None], mat[k], back[k])
    return out


def _interleave(channels):
    """Stack the three channel arrays into (..., 3) behind a fusion boundary.

    Fused into the (..., 3) concatenation, XLA's CPU backend would evaluate the whole lighting
    equation once per channel, without vectorizing. A conditional is a fusion boundary: the
    channels are computed by one loop first, then interleaved. Both branches are the same stack,
    so the data-dependent predicate only keeps XLA from folding it.
    """
    stack = lambda c: jnp.stack(c, axis=-1)
    if channels[0].size == 0:
        return stack(channels)
    return lax.cond(jnp.isfinite(channels[0].reshape(-1)[0]), stack, stack, channels)


# ----------------------------------------------------------------------------------------------


def shade_kernel(cfg: Config, args: dict):
    """Evaluate the lighting equation; `args` as prepared by diffshade.shading.lighting.shade."""
    return _forward(cfg, args)
