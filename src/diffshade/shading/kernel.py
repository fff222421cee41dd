"""The lighting equation as one kernel over component planes, and its closed-form backward pass.

`shade` (diffshade.shading.lighting) validates its arguments and hands them here. The kernel works on
vectors stored as three separate component arrays ("planes": x, y and z of every point), which is
how XLA's CPU backend vectorizes best, and evaluates every light and both faces of a two-sided
surface in one pass (a back face is the front face with the normal flipped, so the side is chosen
per point before the lights are summed rather than after).

Layout. `shade` takes interleaved (..., 3) points and normals and returns (..., 3) colours. XLA
splits the equation into a dozen or more loops (at every exp, log, divide and square root) and
each would re-read interleaved inputs with a stride of 3, which its CPU backend does not
vectorize; so points and normals are deinterleaved into planes once (`_deinterleave`) and the three
colour planes interleaved once at the end (`_interleave`), both behind a conditional, a fusion
boundary XLA keeps.

Derivatives. By default they are JAX's autodiff of the forward pass (forward and reverse mode, any
order), taken over blocks of `FBLOCK` points on frames larger than a block (`_forward_blocked`, a
`lax.map` with a rematerialized body behind a `jax.custom_jvp`): the intermediates of a block stay
in cache instead of a few dozen whole-frame arrays going through memory. The value alone is still
the whole-frame pass, which XLA splits over both cores.

With `shade(..., backward="closed_form")` (`Config.closed_form`) the kernel is a `jax.custom_jvp`
function whose tangent is the transpose (`jax.linear_transpose`) of a hand-written
backward pass, `_backward`: from the cotangent of the colours it forms, per point and per light,
the partial derivatives of the three factors of the equation (att * spot, max(n.l, 0), the
specular factor) in closed form, chains them through the attenuation, the spot factor, the Phong or
Blinn term, the normalizations and the viewer, and sums them over the points. Reverse mode (`grad`,
`vjp`, `jacrev`) is JAX's transposition of that tangent, i.e. the backward pass itself; forward
mode (`jvp`, `jacfwd`, `linearize`) evaluates its transpose. Both are plain JAX operations, so
`vmap` and higher orders (`hessian`) work too.

Speed of the closed form: XLA's CPU backend copies cheap operations into every fusion that uses
them and drops optimization barriers before fusing, so a backward pass with a few dozen per-point
partials recomputes most of the equation once per partial. The backward pass therefore runs over
blocks of `BLOCK` points (a `lax.scan`, its body rematerialized so that nothing per point is
stored between the passes): the per-point quantities of a block are computed once behind a
conditional (a fusion boundary XLA keeps) and every sum over the block is one matrix-vector product
of the stacked partials.

Figures, a 512x512 G-buffer, float32, a spot and a point light (benchmarks/bench_shading.py, one
run on a shared 2-core machine at load average 2.7): forward 8.3 ms, 9.7x faster than NumPy on
(H, W, 3) arrays (80 ms in that run); value_and_grad 4.1x the forward by autodiff over blocks
against 4.2x by the closed form; jvp 2.6x against 4.1x; compile time of value_and_grad 3.2 s
against 4.0 s, of jvp 1.6 s against 5.1 s. Forward mode, which fitting uses, is slower with the
closed form, hence opt-in. Against the whole-frame kernel before the layout passes and the blocked
derivatives (same process, interleaved, load 2.6): forward 7.75 -> 7.05 ms, value_and_grad
55.2 -> 37.0 ms, jvp 27.3 -> 19.0 ms.

Covered by the closed form: point, spot and directional lights (up to `UNROLL_LIMIT` of a type),
Phong and Blinn, local and infinite viewer, one- and two-sided lighting, derivatives with respect
to every light and material leaf, the global ambient, the eye, points and normals. Materials with
per-point fields and a separate `back_material` (cotangents per point, not sums) are
differentiated by JAX's autodiff of the forward pass.

Exactness at degenerate points is that of plain autodiff of the equation as written in
diffshade.shading.lighting (the double-where normalization, `safe_pow`, `max` with the derivative
1/2 at a tie, as `jnp.maximum`): the backward agrees with autodiff of that reference to rounding
(tested at n.l = 0, n.h = 0, zero vectors, shininess 0, a light on the surface, points on the cone
edge, and blocks with padding).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_derivatives import SymbolicZero

from .._validate import is_concrete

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
    closed_form: bool = False  # derivatives through the closed-form backward (else autodiff)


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


# Branches of the fusion-boundary conditionals, defined once: JAX caches a conditional's traced
# branches by function identity, so fresh lambdas would recompile every eager call.
def _planes(a):
    return tuple(a[..., i] for i in range(3))


def stack_last(c):
    """The channel tuple `c` as one (..., len(c)) array."""
    return jnp.stack(c, axis=-1)


def _stack_first(a):
    return jnp.stack(a)


def _deinterleave(x):
    """The x, y, z planes of x (shape (..., 3)), computed once behind a fusion boundary.

    Read straight from the interleaved array, every fusion of the kernel would re-read x with a
    stride of 3, which XLA's CPU backend does not vectorize; contiguous planes are read by
    vector loads. The conditional's two branches are the same transpose (`pred` only keeps XLA
    from folding it). Small arrays (a single broadcast normal) are split in place.
    """
    if x.ndim < 2 or x.size == 0:
        return _planes(x)
    return lax.cond(jnp.isfinite(x.reshape(-1)[0]), _planes, _planes, x)


def _geometry(cfg, args, p, n_raw):
    """Per-point quantities shared by all lights: unit normal (flipped on back faces), viewer.

    `p` and `n_raw` are the points and the (unnormalized) normals as tuples of x, y, z planes.
    """
    n, n_inv, _ = _unit(n_raw)
    if cfg.local_viewer:
        eye = args["eye"]
        v, v_inv, _ = _unit(tuple(eye[i] - p[i] for i in range(3)))
    else:
        dtype = p[0].dtype
        v, v_inv = tuple(jnp.asarray(c, dtype) for c in (0.0, 0.0, 1.0)), None
    facing = sign = None
    if cfg.two_sided:
        facing = args["facing"] if cfg.has_facing else (_dot(n, v) >= 0)
        sign = jnp.where(facing, 1.0, -1.0).astype(p[0].dtype)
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
    geo = _geometry(cfg, args, _deinterleave(args["points"]), _deinterleave(args["normals"]))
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
    if channels[0].size == 0:
        return stack_last(channels)
    return lax.cond(jnp.isfinite(channels[0].reshape(-1)[0]), stack_last, stack_last, channels)


# ----------------------------------------------------------------------------------------------
# Backward pass in closed form, over blocks of points
#
# XLA's CPU backend duplicates cheap operations into every fusion that consumes them and expands
# optimization barriers before fusing, so a backward pass with many per-point outputs would
# recompute the whole chain of the equation once per output. Here the shared per-point quantities
# are materialized behind a conditional (whose two branches are the same stack, a fusion boundary
# XLA keeps), block by block so that they stay in cache, and every sum over the points of a block
# is one matrix-vector product of the stacked partials.

# Points per block of the backward pass.
BLOCK = 4096


def _stack_boundary(arrays, pred):
    """jnp.stack(arrays) computed behind a fusion boundary (`pred` only keeps XLA from folding)."""
    return lax.cond(pred, _stack_first, _stack_first, list(arrays))


def _materialize(x, pred, n):
    """The per-point float arrays (shape (n,)) of the pytree `x`, each computed once."""
    leaves, treedef = jax.tree_util.tree_flatten(x)
    groups = {}
    for i, leaf in enumerate(leaves):
        if (isinstance(leaf, jax.Array) and leaf.shape == (n,)
                and jnp.issubdtype(leaf.dtype, jnp.floating)):
            groups.setdefault(jnp.dtype(leaf.dtype), []).append(i)
    for idx in groups.values():
        if len(idx) < 2:
            continue
        stacked = _stack_boundary([leaves[i] for i in idx], pred)
        for j, i in enumerate(idx):
            leaves[i] = stacked[j]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _project(u, inv, g):
    """Cotangent of v from that of u = v / |v|: inv * (g - u (u.g))."""
    ug = _dot(u, g)
    return tuple(inv * (gc - uc * ug) for gc, uc in zip(g, u, strict=True))


def _tie(x):
    """Derivative of max(x, 0): 1 above 0, 1/2 at 0 (as jnp.maximum), 0 below."""
    return jnp.where(x > 0, 1.0, jnp.where(x == 0, 0.5, 0.0))


def _block_backward(cfg, active, args, ct, pred):
    """Cotangents from the colour cotangent `ct` (a tuple of 3 planes (n,)) of a block of n points.

    Returns (sums, per_point): the reductions over the block (a dict shaped like the light,
    material, global-ambient and eye leaves) and the per-point cotangents of points and normals
    (None where not active).
    """
    n = cfg.out_shape[0]
    dtype = ct[0].dtype
    geo = _materialize(_geometry(cfg, args, args["points"], args["normals"]), pred, n)
    mat = args["mat"]
    ka, kd, ks = (mat[k] for k in ("ambient", "diffuse", "specular"))
    shin = mat["shininess"]
    flat = lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (n,))
    g = _materialize(tuple(flat(c) for c in ct), pred, n)
    want_p = active["points"] or (cfg.local_viewer and active["eye"])
    gn = [0.0, 0.0, 0.0]  # per-point cotangents of n (after the flip), v and p
    gv = [0.0, 0.0, 0.0]
    gp = [0.0, 0.0, 0.0]
    phi = []  # per-point factors: their products with the cotangent channels give the colours'
    sums = []  # (name, per-point partial) pairs, summed over the points
    terms = []
    for li, (kind, light) in enumerate(zip(cfg.kinds, args["lights"], strict=True)):
        t = _materialize(_light_terms(kind, light, geo, cfg.model, shin), pred, n)
        terms.append(t)
        a, dd, sp = ka * light["ambient"], kd * light["diffuse"], ks * light["specular"]
        g_a = g[0] * a[0] + g[1] * a[1] + g[2] * a[2]
        g_d = g[0] * dd[0] + g[1] * dd[1] + g[2] * dd[2]
        g_s = g[0] * sp[0] + g[1] * sp[1] + g[2] * sp[2]
        sc = jnp.ones((), dtype) if t["scale"] is None else t["scale"]
        phi.extend([sc, sc * t["dif"], sc * t["spec"]])
        s_dif, s_spec = sc * g_d, sc * g_s
        # Specular factor: spec = [n.l > 0] base^shin.
        w = jnp.where(t["lit"] & t["pos_b"], s_spec * t["spec"], 0.0)
        sums.append((("shininess",), w * t["log_b"]))
        s_base = jnp.where(t["pos_b"], w * shin / jnp.where(t["pos_b"], t["base"], 1.0), 0.0)
        s_braw = s_base * _tie(t["braw"])
        s_ndl = s_dif * _tie(t["ndl"])
        nn, v, l = geo["n"], geo["v"], t["l"]
        gl = [0.0, 0.0, 0.0]
        if cfg.model == "blinn":
            h = t["h"]
            for i in range(3):
                gn[i] = gn[i] + s_braw * h[i]
            gh = _project(h, t["h_inv"], tuple(s_braw * c for c in nn))  # h = unit(l + v)
            for i in range(3):
                gl[i] = gl[i] + gh[i]
                gv[i] = gv[i] + gh[i]
        else:  # braw = 2 (n.l)(n.v) - l.v
            s_ndl = s_ndl + 2.0 * t["nv"] * s_braw
            s_nv = 2.0 * t["ndl"] * s_braw
            for i in range(3):
                gn[i] = gn[i] + s_nv * v[i]
                gl[i] = gl[i] - s_braw * v[i]
                gv[i] = gv[i] + s_nv * nn[i] - s_braw * l[i]
        for i in range(3):
            gn[i] = gn[i] + s_ndl * l[i]
            gl[i] = gl[i] + s_ndl * nn[i]
        if kind == "directional":
            for i in range(3):
                sums.append((("dir", li, i), gl[i]))
            continue
        s_sc = g_a + t["dif"] * g_d + t["spec"] * g_s
        att, d, k = t["att"], t["d"], light["attenuation"]
        s_att = s_sc if kind == "point" else s_sc * t["spot"]
        s_quad = -(att * att) * s_att
        sums.extend([(("att", li, 0), s_quad), (("att", li, 1), s_quad * d),
                     (("att", li, 2), s_quad * (d * d))])
        s_d = s_quad * (k[1] + 2.0 * k[2] * d)
        if kind == "spot":
            s_spot = jnp.where(t["no_cone"], 0.0, s_sc * att)
            s_spw = s_spot * t["edge"]
            wc = jnp.where(t["pos_c"], s_spw * t["spw"], 0.0)
            sums.append((("exponent", li), wc * t["log_c"]))
            cos_pos = jnp.where(t["pos_c"], t["cos_a"], 1.0)
            s_cos = jnp.where(t["pos_c"], wc * light["exponent"] / cos_pos, 0.0)
            tt = t["tt"]
            s_traw = jnp.where(t["soft"], s_spot * t["spw"] * 6.0 * tt * (1.0 - tt), 0.0)
            s_traw = s_traw * jnp.where((t["traw"] > 0) & (t["traw"] < 1), 1.0, 0.5)
            s_cos = s_cos + s_traw * t["inv_width"]
            sums.append((("cos_outer", li), -s_traw * t["inv_width"]))
            sums.append((("inv_width", li), s_traw * (t["cos_a"] - t["cos_outer"])))
            s = t["s"]
            for i in range(3):
                gl[i] = gl[i] - s_cos * s[i]
                sums.append((("sdir", li, i), -s_cos * l[i]))
        gtl = _project(l, t["l_inv"], gl)  # l = unit(P - p), d = |P - p|
        for i in range(3):
            gti = gtl[i] + s_d * l[i]
            sums.append((("position", li, i), gti))
            if want_p:
                gp[i] = gp[i] - gti
    if cfg.local_viewer and (want_p or active["eye"]):
        gve = _project(geo["v"], geo["v_inv"], gv)
        for i in range(3):
            sums.append((("eye", i), gve[i]))
            gp[i] = gp[i] - gve[i]
    # Every sum over the block: one matrix-vector product of the stacked per-point partials.
    planes = [flat(f * gc) for f in phi for gc in g] + list(g) + [flat(x) for _, x in sums]
    red = _stack_boundary(planes, pred) @ jnp.ones((n,), dtype)
    nl = len(phi)
    col, g_total = red[:3 * nl].reshape(nl, 3), red[3 * nl:3 * nl + 3]
    total = {}
    for (name, _), r in zip(sums, red[3 * nl + 3:], strict=True):
        total[name] = total.get(name, 0.0) + r
    per_point = {}
    if active["normals"]:
        sign = geo["sign"]
        gn_raw = gn if sign is None else [c * sign for c in gn]
        per_point["normals"] = _project(geo["n0"], geo["n_inv"], gn_raw)
    if active["points"]:
        per_point["points"] = tuple(flat(c) for c in gp)
    return (col, g_total, total), per_point


def _backward(cfg, active, args, ct):
    """Cotangents of the light, material, global-ambient, eye, point and normal leaves.

    `ct` is the cotangent of the colours, shape cfg.out_shape + (3,). The points are processed in
    blocks of BLOCK (the last block padded with copies of the last point and a zero cotangent).
    """
    out_shape = cfg.out_shape
    dtype = ct.dtype
    count = math.prod(out_shape)
    size = max(1, min(BLOCK, count))
    blocks = max(1, -(-count // size))
    pad = blocks * size - count

    def planes(x, fill=None):
        """(blocks, components, size) from x of shape out_shape + (components,)."""
        x = jnp.reshape(x, (count, x.shape[-1]))
        if pad:
            x = (jnp.pad(x, ((0, pad), (0, 0)), mode="edge") if fill is None
                 else jnp.pad(x, ((0, pad), (0, 0)), constant_values=fill))
        return jnp.moveaxis(jnp.reshape(x, (blocks, size, x.shape[-1])), -1, 1)

    def full3(x):
        return jnp.broadcast_to(x, out_shape + (3,))

    xs = {"points": planes(full3(args["points"])), "normals": planes(full3(args["normals"])),
          "ct": planes(full3(ct), fill=0)}
    if cfg.has_facing:
        xs["facing"] = planes(jnp.broadcast_to(args["facing"], out_shape)[..., None])
    bcfg = cfg._replace(out_shape=(size,))
    consts = {k: args[k] for k in ("lights", "mat", "back", "ga", "eye")}

    def block(x):
        split = lambda y: tuple(y[i] for i in range(3))
        bargs = dict(consts, points=split(x["points"]), normals=split(x["normals"]),
                     facing=x["facing"][0] if cfg.has_facing else None)
        pred = jnp.isfinite(x["points"][0, 0])
        return _block_backward(bcfg, active, bargs, split(x["ct"]), pred)

    def body(carry, x):
        red, per_point = jax.checkpoint(block, prevent_cse=False)(x)
        return jax.tree_util.tree_map(jnp.add, carry, red), per_point

    first = jax.tree_util.tree_map(lambda y: y[0], xs)
    red0 = jax.eval_shape(block, first)[0]
    carry0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), red0)
    (col, g_total, total), per_point = lax.scan(body, carry0, xs)

    out = _assemble(cfg, args, col, g_total, total, dtype)
    for name, comps in per_point.items():
        full = jnp.stack(comps, axis=-1)  # (blocks, size, 3)
        full = jnp.reshape(jnp.reshape(full, (blocks * size, 3))[:count], out_shape + (3,))
        out[name] = _sum_to(full, jnp.shape(args[name]))
    return out


def _assemble(cfg, args, col, g_total, total, dtype):
    """Leaf cotangents from the sums over the points."""
    mat, ga = args["mat"], args["ga"]
    ka, kd, ks = (mat[k] for k in ("ambient", "diffuse", "specular"))
    shin_ct = total.get(("shininess",), jnp.zeros((), dtype))
    ct_ka, ct_kd, ct_ks = ga * g_total, jnp.zeros(3, dtype), jnp.zeros(3, dtype)
    lights_out = []
    for i, (kind, light) in enumerate(zip(cfg.kinds, args["lights"], strict=True)):
        c_sc, c_dif, c_spec = col[3 * i], col[3 * i + 1], col[3 * i + 2]
        ct_ka = ct_ka + light["ambient"] * c_sc
        ct_kd = ct_kd + light["diffuse"] * c_dif
        ct_ks = ct_ks + light["specular"] * c_spec
        lc = {"ambient": ka * c_sc, "diffuse": kd * c_dif, "specular": ks * c_spec}
        if kind == "directional":
            l, l_inv, _ = _unit(tuple(light["direction"][j] for j in range(3)))
            lc["direction"] = jnp.stack(_project(l, l_inv, [total[("dir", i, j)]
                                                            for j in range(3)]))
        else:
            lc["attenuation"] = jnp.stack([total[("att", i, j)] for j in range(3)])
            lc["position"] = jnp.stack([total[("position", i, j)] for j in range(3)])
            if kind == "spot":
                s, s_inv, _ = _unit(tuple(light["direction"][j] for j in range(3)))
                lc["direction"] = jnp.stack(_project(s, s_inv, [total[("sdir", i, j)]
                                                                for j in range(3)]))
                lc["exponent"] = total[("exponent", i)]
                _, vjp = jax.vjp(lambda c, w: spot_constants(c, w)[1:3], light["cutoff"],
                                 light["softness"])
                lc["cutoff"], lc["softness"] = vjp((total[("cos_outer", i)],
                                                    total[("inv_width", i)]))
        lights_out.append(lc)
    eye = (jnp.stack([total[("eye", j)] for j in range(3)]) if ("eye", 0) in total
           else jnp.zeros(3, dtype))
    return {"lights": lights_out,
            "mat": {"ambient": ct_ka, "diffuse": ct_kd, "specular": ct_ks, "emission": g_total,
                    "shininess": shin_ct},
            "ga": ka * g_total, "eye": eye}


def _sum_to(x, shape):
    """Sum a broadcast array down to `shape` (the transpose of broadcasting)."""
    lead = x.ndim - len(shape)
    axes = tuple(range(lead)) + tuple(
        lead + i for i, s in enumerate(shape) if s == 1 and x.shape[lead + i] != 1)
    out = jnp.sum(x, axis=axes, keepdims=True) if axes else x
    return jnp.reshape(out, shape)


# ----------------------------------------------------------------------------------------------
# The differentiable kernel

_GROUPS = ("lights", "mat", "back", "ga", "eye", "points", "normals")


def _is_zero(t):
    return isinstance(t, SymbolicZero)


def _closed_form_applies(cfg, args):
    """The closed-form backward needs one material without per-point fields."""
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
    psub = {g: args[g] for g in groups}
    p_leaves, treedef = jax.tree_util.tree_flatten(psub)
    t_leaves = treedef.flatten_up_to({g: targs[g] for g in groups})
    active_idx = [i for i, t in enumerate(t_leaves) if not _is_zero(t)]
    lin = [t_leaves[i] for i in active_idx]
    if not _closed_form_applies(cfg, args) or not math.prod(cfg.out_shape):
        full = [jnp.zeros(jnp.shape(x), jnp.result_type(x)) for x in p_leaves]
        for i, t in zip(active_idx, lin, strict=True):
            full[i] = t
        tan = jax.tree_util.tree_unflatten(treedef, full)
        return out, jax.jvp(lambda s: _forward(cfg, {**args, **s}), (psub,), (tan,))[1]
    active = {g: g in groups for g in _GROUPS}

    def backward(ct):  # linear in ct: the cotangents of the leaves with a tangent
        full = _backward(cfg, active, args, ct)
        full["lights"] = tuple({k: c[k] for k in light}
                               for c, light in zip(full["lights"], args["lights"], strict=True))
        full["mat"] = {k: full["mat"][k] for k in args["mat"]}
        flat = treedef.flatten_up_to({g: full[g] for g in groups})
        return [flat[i].astype(p_leaves[i].dtype) for i in active_idx]

    # The tangent is the transpose of the closed-form backward, so that reverse mode (JAX's
    # transposition of the tangent) runs the backward itself.
    transposed = jax.linear_transpose(backward, jax.ShapeDtypeStruct(out.shape, out.dtype))
    return out, transposed(lin)[0]


_kernel.defjvp(_kernel_jvp, symbolic_zeros=True)


# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# Autodiff over blocks of points
#
# JAX's autodiff of the whole-frame forward pass stores (reverse mode) or carries (forward mode)
# a few dozen per-point intermediates through memory. The derivatives of the default backward are
# therefore those of the same forward pass run over blocks of `FBLOCK` points (a `lax.map`, its
# body rematerialized, so that a block's intermediates stay in cache); the value alone is the
# whole-frame pass, which is faster there since XLA splits every loop over both cores.

# Points per block of the autodiff derivatives (larger frames only).
FBLOCK = 8192


def _blocks_apply(cfg, args):
    """Whether the derivatives run over blocks: a frame larger than a block, full per-point
    inputs, and a material that is not per point."""
    full = cfg.out_shape + (3,)
    return (math.prod(cfg.out_shape) > FBLOCK and args["points"].shape == full
            and args["normals"].shape == full and _closed_form_applies(cfg, args))


def _forward_blocked(cfg, args):
    """_forward over blocks of FBLOCK points (the last padded with copies of the last point);
    only called where `_blocks_apply` (shade_kernel checks it)."""
    count = math.prod(cfg.out_shape)
    full = cfg.out_shape + (3,)
    size = FBLOCK
    blocks = -(-count // size)
    pad = blocks * size - count

    def blocked(x, comps):
        x = jnp.reshape(x, (count,) + comps)
        if pad:
            x = jnp.pad(x, ((0, pad),) + ((0, 0),) * len(comps), mode="edge")
        return jnp.reshape(x, (blocks, size) + comps)

    xs = {"points": blocked(args["points"], (3,)), "normals": blocked(args["normals"], (3,))}
    if cfg.has_facing:
        xs["facing"] = blocked(args["facing"], ())
    bcfg = cfg._replace(out_shape=(size,))
    body = jax.checkpoint(lambda x: _forward(bcfg, {**args, **x}), prevent_cse=False)
    out = jnp.reshape(lax.map(body, xs), (blocks * size, 3))
    return jnp.reshape(out[:count] if pad else out, full)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _autodiff_kernel(cfg, args):
    return _forward(cfg, args)


def _autodiff_kernel_jvp(cfg, primals, tangents):
    """JAX's JVP of the blocked forward pass, with respect to the leaves that have a tangent."""
    (args,), (targs,) = primals, tangents
    leaves, treedef = jax.tree_util.tree_flatten(args)
    t_leaves = treedef.flatten_up_to(targs)
    active = [i for i, t in enumerate(t_leaves) if not _is_zero(t)]
    if not active:
        out = _forward(cfg, args)
        return out, jnp.zeros_like(out)

    def f(*xs):
        full = list(leaves)
        for i, x in zip(active, xs, strict=True):
            full[i] = x
        return _forward_blocked(cfg, jax.tree_util.tree_unflatten(treedef, full))

    return jax.jvp(f, tuple(leaves[i] for i in active), tuple(t_leaves[i] for i in active))


_autodiff_kernel.defjvp(_autodiff_kernel_jvp, symbolic_zeros=True)


def shade_kernel(cfg: Config, args: dict):
    """Evaluate the lighting equation; `args` as prepared by diffshade.shading.lighting.shade.

    With `cfg.closed_form` the derivatives go through the closed-form backward pass (see the
    module docstring); otherwise they are JAX's autodiff of the forward pass, run over blocks of
    FBLOCK points on larger frames.
    """
    if cfg.closed_form:
        return _kernel(cfg, args)
    # The blocked derivatives need the custom_jvp only when something may be differentiated (a
    # traced argument) on a frame larger than a block; an eager call on concrete arrays, or a
    # small frame, is the forward pass itself (an eager custom_jvp call costs ~1 s per new shape).
    traced = not all(is_concrete(x) for x in jax.tree_util.tree_leaves(args))
    if traced and _blocks_apply(cfg, args):
        return _autodiff_kernel(cfg, args)
    return _forward(cfg, args)
