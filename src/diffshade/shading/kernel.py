"""The lighting equation as one kernel over component planes, with closed-form derivatives.

`shade` (diffshade.shading.lighting) validates its arguments and hands them here. The kernel works on
vectors stored as three separate component arrays ("planes": x, y and z of every point), which is
how XLA's CPU backend vectorizes best, and evaluates every light and both faces of a two-sided
surface in one pass (a back face is the front face with the normal flipped, so the side is chosen
per point before the lights are summed rather than after).

Derivatives. `shade_kernel` is a `jax.custom_jvp` function:

* Forward mode (`jax.jvp`, `jax.jacfwd`, `linearize`) uses the exact JVP of the kernel.
* Reverse mode (`grad`, `vjp`, `jacrev`) uses a hand-written backward pass: from the cotangent of
  the colours it forms, per point and per light, the partial derivatives of the three factors of
  the equation (the scale att * spot, max(n.l, 0) and the specular factor) in closed form, chains
  them through the attenuation, the spot factor (exponent, hard or smooth edge), the Phong or Blinn
  specular term, the normalizations and the viewer, and reduces them over the points: the colour
  coefficients of every light and of the material with one matrix product of the per-point factors
  with the cotangent image, the remaining leaves with one matrix-vector product of a stack of
  per-point partials. Nothing of the forward pass is stored; the backward recomputes the per-light
  intermediates once (materialized behind an optimization barrier, so that XLA neither recomputes
  them in every consumer nor fuses them into unvectorized reduction loops).
* Second order (`hessian`, `jacfwd` of `grad`) differentiates the exact JVP (plain autodiff).

The two are tied together with `jax.custom_derivatives.linear_call` (a linear function with a
custom transpose): the JVP rule emits the tangent through it, and JAX's transposition of the
tangent (reverse mode) then runs the backward pass. JAX has no batching rule for `linear_call`;
this module registers one (`_register_linear_call_batching`) that batches the linear function and
its transpose together, so `vmap` of `jvp`, of `grad` and of a pullback (`jacrev`) all work.
Where that registration is not possible (a JAX without the internals it uses), reverse mode falls
back to JAX's transposition of the exact JVP, i.e. plain autodiff.

Exactness at degenerate points is that of plain autodiff of the equation as written in
diffshade.shading.lighting (the double-where normalization, `safe_pow`, `max` with the derivative
1/2 at a tie, as `jnp.maximum`): the backward pass agrees with autodiff of that reference to
rounding (tested at n.l = 0, n.h = 0, zero vectors, shininess 0, a light on the surface and points
on the cone edge).

Covered by the closed-form backward: point, spot and directional lights (up to `UNROLL_LIMIT` of a
type, batched light fields flattened), Phong and Blinn, local and infinite viewer, one- and
two-sided lighting, emission, global ambient, shininess and spot exponent 0, and derivatives with
respect to every light and material leaf, the global ambient, the eye, points and normals. Not
covered, and differentiated by plain autodiff of the JVP instead: materials with per-point fields
and a separate `back_material` (their cotangents are per point, not reductions). More than
`UNROLL_LIMIT` lights of one type go through shade()'s lax.scan path (plain autodiff).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_derivatives import SymbolicZero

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


def _project(u, inv, g):
    """Cotangent of v from that of u = v / |v|: inv * (g - u (u.g))."""
    ug = _dot(u, g)
    return tuple(inv * (gc - uc * ug) for gc, uc in zip(g, u, strict=True))


def _tie(x):
    """Derivative of max(x, 0): 1 above 0, 1/2 at 0 (as jnp.maximum), 0 below."""
    return jnp.where(x > 0, 1.0, jnp.where(x == 0, 0.5, 0.0))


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


def _sum_to(x, shape):
    """Sum a broadcast array down to `shape` (the transpose of broadcasting)."""
    x = jnp.asarray(x)
    lead = x.ndim - len(shape)
    axes = tuple(range(lead)) + tuple(
        lead + i for i, s in enumerate(shape) if s == 1 and x.shape[lead + i] != 1)
    out = jnp.sum(x, axis=axes, keepdims=True) if axes else x
    return jnp.reshape(out, shape)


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


def _materialize(x):
    """Compute the arrays of `x` as they are (an XLA fusion boundary).

    Fused into a concatenation or a reduction, XLA's CPU backend would recompute the shared
    per-point intermediates once per output row and run the reduction loop unvectorized.
    """
    return lax.optimization_barrier(x)


def _reduce(planes, dtype):
    """Sums of the (materialized) planes: one matrix-vector product."""
    if not planes:
        return jnp.zeros((0,), dtype)
    return jnp.stack(planes) @ jnp.ones(planes[0].shape, dtype)


# ----------------------------------------------------------------------------------------------
# Backward pass: cotangents of the inputs from the cotangent `ct` (..., 3) of the colours.


def _backward(cfg, active, args, ct):
    """Cotangents of the active leaves of `args`, computed in closed form (see module docstring)."""
    geo = _geometry(cfg, args)
    mat = args["mat"]
    ka, kd, ks = (mat[k] for k in ("ambient", "diffuse", "specular"))
    shin = mat["shininess"]
    ga = args["ga"]
    dtype = ct.dtype
    n_out = math.prod(cfg.out_shape)
    # The cotangent's channels as contiguous planes, split once rather than in every consumer.
    g = _materialize(_channels(ct))
    want_p = active["points"] or (cfg.local_viewer and active["eye"])
    want_n = active["normals"]
    # Per-point cotangents of n (after the flip), v and p, accumulated over the lights.
    gn = [0.0, 0.0, 0.0]
    gv = [0.0, 0.0, 0.0]
    gp = [0.0, 0.0, 0.0]
    phi = []  # per-point factors whose products with the cotangent image give colour cotangents
    sums = []  # per-point partials reduced over the points, (name, array) pairs
    light_cts = []
    for kind, light in zip(cfg.kinds, args["lights"], strict=True):
        t = _light_terms(kind, light, geo, cfg.model, shin)
        t = _materialize(t)
        a = ka * light["ambient"]
        dd = kd * light["diffuse"]
        sp = ks * light["specular"]
        g_a = g[0] * a[0] + g[1] * a[1] + g[2] * a[2]
        g_d = g[0] * dd[0] + g[1] * dd[1] + g[2] * dd[2]
        g_s = g[0] * sp[0] + g[1] * sp[1] + g[2] * sp[2]
        scale = t["scale"]
        one = jnp.ones((), dtype)
        sc = one if scale is None else scale
        phi.extend([sc, sc * t["dif"], sc * t["spec"]])
        s_dif = sc * g_d
        s_spec = sc * g_s
        entry = {"kind": kind, "sums": {}}
        # Specular factor: spec = [n.l > 0] base^shin.
        w = jnp.where(t["lit"] & t["pos_b"], s_spec * t["spec"], 0.0)
        sums.append(("shininess", w * t["log_b"]))
        s_base = jnp.where(t["pos_b"], w * shin / jnp.where(t["pos_b"], t["base"], 1.0), 0.0)
        s_braw = s_base * _tie(t["braw"])
        s_ndl = s_dif * _tie(t["ndl"])
        n, v, l = geo["n"], geo["v"], t["l"]
        gl = [0.0, 0.0, 0.0]
        if cfg.model == "blinn":
            h = t["h"]
            for i in range(3):
                gn[i] = gn[i] + s_braw * h[i]
            # h = unit(l + v): cotangent of l + v from that of h (s_braw n).
            gh = _project(h, t["h_inv"], tuple(s_braw * c for c in n))
            for i in range(3):
                gl[i] = gl[i] + gh[i]
                gv[i] = gv[i] + gh[i]
        else:
            # braw = 2 (n.l)(n.v) - l.v
            s_ndl = s_ndl + 2.0 * t["nv"] * s_braw
            s_nv = 2.0 * t["ndl"] * s_braw
            for i in range(3):
                gn[i] = gn[i] + s_nv * v[i]
                gl[i] = gl[i] - s_braw * v[i]
                gv[i] = gv[i] + s_nv * n[i] - s_braw * l[i]
        for i in range(3):
            gn[i] = gn[i] + s_ndl * l[i]
            gl[i] = gl[i] + s_ndl * n[i]
        if kind == "directional":
            for i in range(3):
                sums.append((("dir", len(light_cts), i), gl[i]))
        else:
            s_sc = g_a + t["dif"] * g_d + t["spec"] * g_s
            att, d = t["att"], t["d"]
            k = light["attenuation"]
            spot = t["spot"] if kind == "spot" else None
            s_att = s_sc if spot is None else s_sc * spot
            s_quad = -(att * att) * s_att
            sums.append((("att", len(light_cts), 0), s_quad))
            sums.append((("att", len(light_cts), 1), s_quad * d))
            sums.append((("att", len(light_cts), 2), s_quad * (d * d)))
            s_d = s_quad * (k[1] + 2.0 * k[2] * d)
            if kind == "spot":
                s_spot = jnp.where(t["no_cone"], 0.0, s_sc * att)
                s_spw = s_spot * t["edge"]
                wc = jnp.where(t["pos_c"], s_spw * t["spw"], 0.0)
                sums.append((("exponent", len(light_cts)), wc * t["log_c"]))
                cos_pos = jnp.where(t["pos_c"], t["cos_a"], 1.0)
                s_cos = jnp.where(t["pos_c"], wc * light["exponent"] / cos_pos, 0.0)
                tt = t["tt"]
                s_traw = jnp.where(t["soft"], s_spot * t["spw"] * 6.0 * tt * (1.0 - tt), 0.0)
                s_traw = s_traw * jnp.where((t["traw"] > 0) & (t["traw"] < 1), 1.0, 0.5)
                s_cos = s_cos + s_traw * t["inv_width"]
                sums.append((("cos_outer", len(light_cts)), -s_traw * t["inv_width"]))
                sums.append((("inv_width", len(light_cts)),
                             s_traw * (t["cos_a"] - t["cos_outer"])))
                s = t["s"]
                for i in range(3):
                    gl[i] = gl[i] - s_cos * s[i]
                    sums.append((("sdir", len(light_cts), i), -s_cos * l[i]))
            # l = unit(P - p), d = |P - p|
            gtl = _project(l, t["l_inv"], gl)
            for i in range(3):
                gti = gtl[i] + s_d * l[i]
                sums.append((("position", len(light_cts), i), gti))
                if want_p:
                    gp[i] = gp[i] - gti
        entry["t"] = t
        light_cts.append(entry)

    # Reductions over the points.
    ct2 = jnp.reshape(jnp.broadcast_to(ct, cfg.out_shape + (3,)), (n_out, 3))
    flat = lambda x: jnp.reshape(jnp.broadcast_to(x, cfg.out_shape), (n_out,))
    names = [name for name, _ in sums]
    phi, planes = _materialize(([flat(f) for f in phi], [flat(x) for _, x in sums]))
    col = jnp.stack(phi) @ ct2  # (3 * lights, 3): sums over points of factor * cotangent channel
    g_total = jnp.sum(ct2, axis=0)
    red = _reduce(planes, dtype)
    total = {nm: red[i] for i, nm in enumerate(names) if nm != "shininess"}

    out = {}
    # Material and global ambient.
    shin_ct = sum((red[i] for i, nm in enumerate(names) if nm == "shininess"),
                  jnp.zeros((), dtype))
    ct_ka = ga * g_total
    ct_kd = jnp.zeros(3, dtype)
    ct_ks = jnp.zeros(3, dtype)
    lights_out = []
    for i, (kind, light) in enumerate(zip(cfg.kinds, args["lights"], strict=True)):
        c_sc, c_dif, c_spec = col[3 * i], col[3 * i + 1], col[3 * i + 2]
        ct_ka = ct_ka + light["ambient"] * c_sc
        ct_kd = ct_kd + light["diffuse"] * c_dif
        ct_ks = ct_ks + light["specular"] * c_spec
        lc = {"ambient": ka * c_sc, "diffuse": kd * c_dif, "specular": ks * c_spec}
        if kind == "directional":
            gdir = tuple(total[("dir", i, j)] for j in range(3))
            t = light_cts[i]["t"]
            lc["direction"] = jnp.stack(_project(t["l"], t["l_inv"], gdir))
        else:
            lc["attenuation"] = jnp.stack([total[("att", i, j)] for j in range(3)])
            lc["position"] = jnp.stack([total[("position", i, j)] for j in range(3)])
            if kind == "spot":
                t = light_cts[i]["t"]
                gs = tuple(total[("sdir", i, j)] for j in range(3))
                lc["direction"] = jnp.stack(_project(t["s"], t["s_inv"], gs))
                lc["exponent"] = total[("exponent", i)]
                _, vjp = jax.vjp(lambda c, s: spot_constants(c, s)[1:3], light["cutoff"],
                                 light["softness"])
                lc["cutoff"], lc["softness"] = vjp((total[("cos_outer", i)],
                                                    total[("inv_width", i)]))
        lights_out.append(lc)
    out["lights"] = lights_out
    out["mat"] = {"ambient": ct_ka, "diffuse": ct_kd, "specular": ct_ks, "emission": g_total,
                  "shininess": shin_ct}
    out["ga"] = ka * g_total
    # Per-point cotangents: normals, viewer (eye), points.
    if cfg.local_viewer and (want_p or active["eye"]):
        gve = _project(geo["v"], geo["v_inv"], gv)
        out["eye"] = jnp.stack([jnp.sum(jnp.broadcast_to(c, cfg.out_shape)) for c in gve])
        for i in range(3):
            gp[i] = gp[i] - gve[i]
    else:
        out["eye"] = jnp.zeros(3, dtype)
    if want_n:
        sign = geo["sign"]
        gn_raw = gn if sign is None else [c * sign for c in gn]
        gnr = _project(geo["n0"], geo["n_inv"], gn_raw)
        out["normals"] = _sum_to(_interleave(tuple(jnp.broadcast_to(c, cfg.out_shape)
                                                   for c in gnr)), args["normals"].shape)
    if active["points"]:
        out["points"] = _sum_to(_interleave(tuple(jnp.broadcast_to(c, cfg.out_shape)
                                                  for c in gp)), args["points"].shape)
    return out


# ----------------------------------------------------------------------------------------------
# The differentiable kernel

_GROUPS = ("lights", "mat", "back", "ga", "eye", "points", "normals")


def _is_zero(t):
    return isinstance(t, SymbolicZero)


def _under_differentiation(args) -> bool:
    """True when the primals carry tangents of an outer derivative (second order).

    `linear_call` takes its residuals (here the primals) as constants, so a derivative of the
    derivative goes through the exact JVP instead, whose transpose is plain autodiff.
    """
    return any(isinstance(x, _AD_TRACERS) for x in jax.tree_util.tree_leaves(args))


def _closed_form_backward_applies(cfg, args):
    """The closed-form backward needs materials without per-point fields and one material."""
    if cfg.two_sided and cfg.has_back:
        return False
    return all(jnp.ndim(args["mat"][k]) == (0 if k == "shininess" else 1) for k in args["mat"])


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _kernel(cfg, args):
    return _forward(cfg, args)


def _kernel_jvp(cfg, primals, tangents):
    (args,), (targs,) = primals, tangents
    out = _forward(cfg, args)
    groups = tuple(g for g in _GROUPS if args.get(g) is not None and not all(
        _is_zero(t) for t in jax.tree_util.tree_leaves(targs[g], is_leaf=_is_zero)))
    if not groups:
        return out, jnp.zeros_like(out)
    # Only the non-zero tangent leaves are linear inputs (zeros of the other leaves are built
    # inside the linear function: an instantiated zero passed in would not be transposable).
    psub = {g: args[g] for g in groups}
    p_leaves, treedef = jax.tree_util.tree_flatten(psub)
    t_leaves = treedef.flatten_up_to({g: targs[g] for g in groups})
    active_idx = [i for i, t in enumerate(t_leaves) if not _is_zero(t)]
    shapes = [(jnp.shape(x), jnp.result_type(x)) for x in p_leaves]

    def tangent(res, lin):
        full = [jnp.zeros(shp, dt) for shp, dt in shapes]
        for i, t in zip(active_idx, lin, strict=True):
            full[i] = t
        tan = jax.tree_util.tree_unflatten(treedef, full)
        sub = {g: res[g] for g in groups}
        return jax.jvp(lambda s: _forward(cfg, {**res, **s}), (sub,), (tan,))[1]

    lin = [t_leaves[i] for i in active_idx]
    if not (_HAS_LINEAR_CALL_BATCHING and _closed_form_backward_applies(cfg, args)
            and not _under_differentiation(args)):
        return out, tangent(args, lin)
    active = {g: g in groups for g in _GROUPS}

    def transpose(res, ct):
        full = _backward(cfg, active, res, ct)
        cts = {}
        for g in groups:
            if g == "lights":
                cts[g] = tuple({k: full["lights"][i][k].astype(res["lights"][i][k].dtype)
                                for k in res["lights"][i]} for i in range(len(res["lights"])))
            elif g == "mat":
                cts[g] = {k: full["mat"][k].astype(res["mat"][k].dtype) for k in res["mat"]}
            else:
                cts[g] = full[g].astype(res[g].dtype)
        flat = treedef.flatten_up_to(cts)
        return [flat[i] for i in active_idx]

    return out, linear_call(tangent, transpose, args, lin)


_kernel.defjvp(_kernel_jvp, symbolic_zeros=True)


def shade_kernel(cfg: Config, args: dict):
    """Evaluate the lighting equation; `args` as prepared by diffshade.shading.lighting.shade."""
    return _kernel(cfg, args)


# ----------------------------------------------------------------------------------------------
# vmap of linear_call


def _register_linear_call_batching() -> bool:
    """Give `linear_call` a batching rule: batch the linear function and its transpose alike.

    JAX defines no batching rule for `linear_call`. The rule here vmaps both functions (residuals
    batched where they are, every linear input batched, so the transpose's outputs are batched
    too) and binds a new `linear_call` of the two, which keeps the custom transpose under `vmap`.
    Returns False (and reverse mode falls back to autodiff) where JAX's internals differ.
    """
    try:
        from jax._src import core
        from jax._src.custom_derivatives import linear_call_p
        from jax._src.interpreters import batching
    except ImportError:  # pragma: no cover - other JAX versions
        return False
    if linear_call_p in getattr(batching, "fancy_primitive_batchers", {}):
        return True

    def rule(args, dims, *, callee, transpose_thunk, num_callee_consts, num_res):
        size = next(a.shape[d] for a, d in zip(args, dims, strict=True)
                    if d is not None)
        moved = [a if d is None else jnp.moveaxis(a, d, 0)
                 for a, d in zip(args, dims, strict=True)]
        mapped = [d is not None for d in dims]
        n_res = num_callee_consts + num_res
        res, lin = moved[:n_res], moved[n_res:]
        lin = [x if m else jnp.broadcast_to(x, (size,) + jnp.shape(x))
               for x, m in zip(lin, mapped[n_res:], strict=True)]
        res_axes = [0 if m else None for m in mapped[:n_res]]
        f = core.jaxpr_as_fun(callee)
        t_jaxpr, t_consts = transpose_thunk()
        t = core.jaxpr_as_fun(t_jaxpr)

        def fun_b(res, lin):
            return jax.vmap(lambda r, x: f(*r, *x), in_axes=(res_axes, 0))(res, lin)

        def transpose_b(res, cts):
            return jax.vmap(lambda r, c: t(*t_consts, *r[num_callee_consts:], *c),
                            in_axes=(res_axes, 0))(res, cts)

        out = linear_call(fun_b, transpose_b, list(res), list(lin))
        return out, [0] * len(out)

    batching.primitive_batchers[linear_call_p] = rule
    return True


from jax.custom_derivatives import linear_call  # noqa: E402

try:
    from jax._src.interpreters.ad import JVPTracer as _JVPTracer
    from jax._src.interpreters.ad import LinearizeTracer as _LinearizeTracer

    _AD_TRACERS: tuple[type, ...] = (_JVPTracer, _LinearizeTracer)
except ImportError:  # pragma: no cover - other JAX versions: never use linear_call
    _AD_TRACERS = (jax.core.Tracer,)

_HAS_LINEAR_CALL_BATCHING = _register_linear_call_batching()
