"""Per-texel material maps from images under known lights (photometric stereo).

K images of a surface, seen from a fixed camera under K known lights, give at every texel K RGB
samples of the lighting equation. `fit_texels` recovers, per texel, the diffuse reflectance kd
(RGB), the specular reflectance ks (RGB, or grey with `specular_colour="grey"`), the shininess
s and, when no normals are given, the unit normal n, by solving the H*W independent small
least-squares problems

    min_theta  0.5 * sum_k sum_c w_kc (shade(p, n, light_k, kd, ks, s)_c - I_kc)^2

with the image model of `diffshade.shade` (one light per image; the material's ambient and
emission terms and the global ambient are taken as zero: subtract a known constant offset from
the images first).

The pipeline, per texel:

1. Woodham's closed form (R. J. Woodham, 1980). For a Lambertian surface I_k = kd (E_k n.l_k),
   so the grey intensities give b = kd_grey * n by linear least squares from >= 3 lights. Samples
   that are dark (attached or cast shadow: below `shadow_threshold` times the texel's brightest
   sample) and the `drop_brightest` brightest ones (specular highlights) are left out; the RGB
   albedo then follows per channel with n fixed. `woodham` returns this stage alone; it is exact
   on Lambertian data.
2. Linear start. With n fixed the image is linear in kd and ks: for each shininess of a grid
   (coarse, then fine) they are solved by non-negative least squares and the best (kd, ks, s)
   kept. Then, `refine_start` times, the fitted specular part is removed from the images,
   Woodham's solve is redone with every lit sample (a better normal) and so is the linear start.
3. Levenberg-Marquardt refinement of all free maps together: one compiled, vmapped solve over
   texels, each a dense problem of 3K residuals and at most 9 unknowns (kd 3, ks 3 or 1, s 1,
   normal 2) with forward-mode Jacobians. Bounds 0 <= kd, ks <= `max_reflectance` and
   0 <= s <= `max_shininess` are
   handled inside the solver by projection onto the box with an active set (variables at a bound
   whose gradient points out of the box are held), so that a true value of 0 is reached exactly.
   Normals are parametrised in gradient space, n = (a, b, 1) / |(a, b, 1)| (visible normals,
   n_z > 0: no singularity at the frontal direction).

Stopping, per texel: the loss falls to the dtype's rounding floor, or an accepted step decreases
it by less than `ftol` relative (never below a few eps: in float32 a smaller decrease is no
decrease), or the step is below `xtol` relative, or the damping grows without an acceptable step,
or the texel is at its noise floor (below) and a step decreased the loss by less than
`noise_ftol` times that floor: what is left to move then (typically ks and s sliding along the
valley ks c^s = const when no highlight reaches a light) is not determined by the data, and the
texel no longer creeps on to `max_steps`. `converged` is False only for texels that reached
`max_steps` or ended with a non-finite loss: it says the solver stopped properly, not that the
texel is in the right basin.

4. The noise floor. A texel at its true minimum has a loss of about
   0.5 sum_j w_j sigma_j^2 (M - P) / M over its M used samples (P free parameters): 2 loss /
   sigma^2 is chi^2 with M - P degrees of freedom. The per-sample sigma comes from `noise=`
   (scalar or broadcastable to the images) or from a `diffshade.Target`'s noise; without either
   it is estimated from the population: each texel's loss gives an estimate of sigma^2 and their
   median (over the chi^2 median) is robust to up to half the texels sitting in wrong basins;
   the tolerance is then widened by the robust spread (1.4826 x the median absolute deviation)
   of the log ratios, so that noise-free images, whose losses are rounding errors spread over a
   decade or more, are judged on their own scale. A texel is `explained` when its loss is at
   most floor (1 + z sqrt(2 / (M - P))) with z = `explain_z` (or the spread's exp(z spread)),
   never below the solver's rounding floor.
5. Restarts. Per-texel Blinn-Phong has narrow-highlight local minima: a large s and ks near its
   bound put the lobe on one bright sample, the normal tilts 5-15 degrees to meet it, and the
   solver stops there properly at a loss ten orders of magnitude above the rest (a glossy
   height field under 12 lights: ~5% of the texels). Started from the true normal the same
   texels converge to the truth: the start is at fault. So the texels that are not explained
   are solved again from other starts and keep their best: stage 0 pairs the current normal
   and Woodham's normals with 0, 1 and 2 brightest samples dropped (the highlight sample
   dropped and not dropped) with a shininess grid (3 ... 300), kd and ks the linear
   least-squares ones at each; stage 1, for those still unexplained, the current normal tilted
   by 3 and 8 degrees in 6 directions, with the same grid. A texel's loss can only go down.
6. Determined specular. At the final solution, ks (grey) and s are `specular_determined` when
   the highlight peak (the largest specular term of any sample) is above 3 sigma and their
   standard errors under the noise (sigma^2 (J^T J)^-1, not the residual variance) are below
   `determined_rtol` of their values; elsewhere the data say only that ks c^s is below the
   noise (or ks = 0, and s is anything), and their `specular_stderr` and `shininess_stderr`
   are inf.

Standard errors come from the Gauss-Newton covariance at the solution, sigma^2 (J^T J)^-1 with
sigma^2 = 2 loss / (3K - P) (the residual variance); texels with no degrees of freedom get NaN,
parameters held at a bound get 0, and an unidentified parameter gets a very large value (and ks
and s get inf where they are not determined, above).

Inputs may be a `diffshade.Target` ((K, H, W, 3) image): its mask (per sample, or (H, W) per
texel) and its censored samples (clipped: only a bound on the true value, so a clipped highlight
must not pull the fit) get weight 0, and its noise sets the floor.

Scale. Texels are solved in chunks of `chunk_size` (bounded memory: the working set is that of one
chunk, whatever the image size). With `mesh=` (a `jax.sharding.Mesh`) each chunk is split along the
mesh's first axis with `jax.shard_map`, every device running its own solve loop to completion;
the results equal the unsharded ones (each texel's arithmetic is the same).

Conventions: images (K, H, W, 3), row 0 at the top, linear; lights in eye space; the camera is
orthographic (default `Camera.orthographic(width=W, height=H)`): surface points at the texel
centres on the plane z = 0 of eye space (or given with `points=`), viewer direction (0, 0, 1).
Texels outside `mask` are not solved and hold NaN in every float map (False in `converged`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, Bool, Float, Int

from ..raster.camera import Camera
from ..shading.lighting import MODELS, as_light_list, safe_pow, spot_factor
from ..shading.lights import DirectionalLight, SpotLight

__all__ = ["TexelMaps", "fit_texels", "woodham"]

_MAPS = ("diffuse", "specular", "shininess", "normals")
# the shininess starts of a restart
_RESTART_SHININESS = (3.0, 8.0, 20.0, 50.0, 125.0, 300.0)
# why a texel's solve ended ("noise_floor": at the noise floor, decreasing by a negligible amount)
REASONS = ("max_steps", "loss_floor", "ftol", "xtol", "damping", "non_finite", "noise_floor")
_CONVERGED_REASONS = (1, 2, 3, 4, 6)


class TexelMaps(eqx.Module):
    """What `fit_texels` returns: (H, W, ...) maps; NaN (False) outside the mask.

    Attributes:
        diffuse: (H, W, 3) kd.
        specular: (H, W, 3) ks (the three channels equal with `specular_colour="grey"`).
        shininess: (H, W) s.
        normals: (H, W, 3) unit normals (eye space).
        loss: (H, W) final 0.5 * sum of squared (weighted) residuals: the best over the
            texel's starts.
        converged: (H, W) bool: the solver stopped properly (a tolerance, the rounding floor or
            the noise floor; not `max_steps`, not a non-finite loss). It says nothing about
            which basin the texel ended in: that is `explained`.
        steps: (H, W) solver steps taken (of the start that was kept).
        reason: (H, W) index into `diffshade.fitting.texels.REASONS` of why the solve stopped.
        diffuse_stderr, specular_stderr: (H, W, 3); shininess_stderr: (H, W); normal_stderr:
            (H, W) angular standard error of the normal in radians. From the residual
            variance (sigma^2 (J^T J)^-1); ks and s get inf where `specular_determined` is
            False.
        woodham_normals, woodham_diffuse: (H, W, 3) the closed-form Lambertian start.
        mask: (H, W) the texels solved.
        explained: (H, W) bool: the final loss is consistent with the texel's noise floor
            (at most `noise_floor` (1 + z sqrt(2 / (M - P))), z = `explain_z`; see the module
            docstring). False marks a texel still in a wrong basin (or a model that does not
            fit, e.g. a cast shadow the weights did not remove).
        specular_determined: (H, W) bool: the data determine the fitted ks and s: the
            highlight peak (largest specular term of any sample) is above 3 noise sigma and
            their standard errors under the noise are below `determined_rtol` of their
            values. False where the highlight never reaches a light (ks c^s is all the data
            say), or ks = 0 (s is then anything). True when neither ks nor s is fitted.
        restarted: (H, W) bool: the texel was restarted (its first solve was not explained).
        noise_floor: (H, W) the loss expected of a correct fit, 0.5 sum w sigma^2 (M - P) / M
            over its M used samples (P free parameters), at least the rounding floor.
        specular_peak: (H, W) the highlight peak above (weighted, linear units).
        noise_estimate: the population estimate of a unit-weight sample's noise variance
            sigma^2 (None when the noise was given).
        seconds: wall time, compilation included.
    """

    diffuse: Float[Array, "H W 3"]
    specular: Float[Array, "H W 3"]
    shininess: Float[Array, "H W"]
    normals: Float[Array, "H W 3"]
    loss: Float[Array, "H W"]
    converged: Bool[Array, "H W"]
    steps: Int[Array, "H W"]
    reason: Int[Array, "H W"]
    diffuse_stderr: Float[Array, "H W 3"]
    specular_stderr: Float[Array, "H W 3"]
    shininess_stderr: Float[Array, "H W"]
    normal_stderr: Float[Array, "H W"]
    woodham_normals: Float[Array, "H W 3"]
    woodham_diffuse: Float[Array, "H W 3"]
    mask: Bool[Array, "H W"]
    explained: Bool[Array, "H W"]
    specular_determined: Bool[Array, "H W"]
    restarted: Bool[Array, "H W"]
    noise_floor: Float[Array, "H W"]
    specular_peak: Float[Array, "H W"]
    noise_estimate: float | None = eqx.field(static=True)
    seconds: float = eqx.field(static=True)

    def _fraction(self, field) -> float:
        m = np.asarray(self.mask)
        return float(np.asarray(field)[m].mean()) if m.any() else 1.0

    @property
    def converged_fraction(self) -> float:
        """Fraction of the masked texels that converged."""
        return self._fraction(self.converged)

    @property
    def explained_fraction(self) -> float:
        """Fraction of the masked texels whose loss is at their noise floor."""
        return self._fraction(self.explained)

    @property
    def restarted_fraction(self) -> float:
        """Fraction of the masked texels that were restarted."""
        return self._fraction(self.restarted)


# ----------------------------------------------------------------------------------------------
# Inputs


def _check_images(images):
    a = jnp.asarray(images)
    if a.ndim != 4 or a.shape[-1] != 3:
        raise ValueError(f"`images` must have shape (K, H, W, 3), got shape {tuple(a.shape)}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    if not bool(np.all(np.isfinite(np.asarray(a)))):
        raise ValueError("`images` must be finite (leave bad texels out with `mask`)")
    return a


def _check_lights(lights, k):
    lights = as_light_list(lights)
    if len(lights) != k:
        raise ValueError(f"`lights` must hold one light per image: {k} images but "
                         f"{len(lights)} lights")
    for i, light in enumerate(lights):
        if light.batch_shape != ():
            raise ValueError(f"`lights[{i}]` must be a single light (no batch axes), got batch "
                             f"shape {light.batch_shape}")
    if k < 3:
        raise ValueError(f"`images` needs at least 3 images (lights) for photometric stereo, "
                         f"got {k}")
    return lights


def _check_mask(mask, h, w):
    if mask is None:
        return np.ones((h, w), bool)
    m = np.asarray(mask)
    if m.shape != (h, w):
        raise ValueError(f"`mask` must have shape (H, W) = {(h, w)}, got {m.shape}")
    return m.astype(bool)


def _texel_points(camera, points, h, w, dtype):
    if points is not None:
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (h, w, 3):
            raise ValueError(f"`points` must have shape (H, W, 3) = {(h, w, 3)}, got {p.shape}")
        return p.astype(dtype)
    cam = Camera.orthographic(width=w, height=h) if camera is None else camera
    if not isinstance(cam, Camera):
        raise TypeError(f"`camera` must be a diffshade Camera, got {type(cam).__name__}")
    if (cam.width, cam.height) != (w, h):
        raise ValueError(f"`camera` is {cam.width}x{cam.height} but the images are {w}x{h} "
                         "(width x height)")
    proj = np.asarray(cam.projection, dtype=np.float64)
    if not np.allclose(proj[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError("`camera` must be orthographic (Camera.orthographic); for another "
                         "camera give the eye-space `points` (H, W, 3)")
    # pixel centres in NDC (row 0 at the top), unprojected on the eye-space plane z = 0
    x = (np.arange(w) + 0.5) / w * 2.0 - 1.0
    y = 1.0 - (np.arange(h) + 0.5) / h * 2.0
    sx, tx, sy, ty = proj[0, 0], proj[0, 3], proj[1, 1], proj[1, 3]
    ex, ey = (x - tx) / sx, (y - ty) / sy
    gx, gy = np.meshgrid(ex, ey)
    return np.stack([gx, gy, np.zeros_like(gx)], -1).astype(dtype)


def _map(value, name, shape, dtype, default):
    """A given (fixed or starting) map broadcast to `shape`, or `default` (None: estimate)."""
    if value is None:
        return None if default is None else np.full(shape, default, dtype)
    try:
        v = np.broadcast_to(np.asarray(value, dtype=np.float64), shape)
    except ValueError as err:
        raise ValueError(f"`{name}` must broadcast to {shape}, got shape "
                         f"{np.shape(value)}") from err
    if not np.all(np.isfinite(v)):
        raise ValueError(f"`{name}` must be finite")
    if name != "normals" and np.any(v < 0):
        raise ValueError(f"`{name}` must be >= 0")
    return v.astype(dtype)


# ----------------------------------------------------------------------------------------------
# The image model, per texel and per light


def _light_table(lights, dtype):
    """The K lights as arrays (K, ...): one vectorized image model for every light type."""
    rows = dict(positional=[], vec=[], diffuse=[], specular=[], att=[], spot_dir=[], cutoff=[],
                exponent=[], softness=[])
    for light in lights:
        directional = isinstance(light, DirectionalLight)
        spot = isinstance(light, SpotLight)
        rows["positional"].append(not directional)
        rows["vec"].append(np.asarray(light.direction if directional else light.position))
        rows["diffuse"].append(np.asarray(light.diffuse))
        rows["specular"].append(np.asarray(light.specular))
        rows["att"].append((1.0, 0.0, 0.0) if directional else np.asarray(light.attenuation))
        rows["spot_dir"].append(np.asarray(light.direction) if spot else (0.0, 0.0, -1.0))
        rows["cutoff"].append(float(light.cutoff) if spot else 180.0)
        rows["exponent"].append(float(light.exponent) if spot else 0.0)
        rows["softness"].append(float(light.softness) if spot else 0.0)
    out = {k: jnp.asarray(np.asarray(v, dtype=np.float64), dtype) for k, v in rows.items()}
    out["positional"] = jnp.asarray(rows["positional"])
    return out


def _light_geometry(point, table):
    """(K, 3) unit vectors towards the lights and (K,) attenuation * spot factors at `point`."""
    pos = table["positional"]
    to = jnp.where(pos[:, None], table["vec"] - point, table["vec"])
    sq = jnp.sum(to * to, -1)
    dist = jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
    l = to / dist[:, None]
    k = table["att"]
    att = jnp.where(pos, 1.0 / (k[:, 0] + k[:, 1] * dist + k[:, 2] * dist * dist), 1.0)
    spot = spot_factor(l, table["spot_dir"], table["cutoff"], table["exponent"],
                       table["softness"])
    return l, att * spot


def _spec_factor(n, l, s, model):
    """(K,) f max(n.h, 0)^s (blinn) or f max(v.r, 0)^s (phong), v = (0, 0, 1); f = [n.l > 0]."""
    ndl = l @ n
    if model == "blinn":
        hv = l + jnp.asarray([0.0, 0.0, 1.0], l.dtype)
        hq = jnp.sum(hv * hv, -1)
        base = jnp.where(hq > 0, (hv @ n) / jnp.sqrt(jnp.where(hq > 0, hq, 1.0)), 0.0)
    else:
        base = 2.0 * ndl * n[2] - l[:, 2]
    return jnp.where(ndl > 0, safe_pow(jnp.maximum(base, 0.0), s), 0.0)


def _predict(n, l, scale, table, kd, ks, s, model):
    """(K, 3): the lighting equation of `shade` for each light alone (no ambient, no emission)."""
    diff = jnp.maximum(l @ n, 0.0)[:, None] * table["diffuse"] * kd
    spec = _spec_factor(n, l, s, model)[:, None] * table["specular"] * ks
    return scale[:, None] * (diff + spec)


class _Layout(eqx.Module):
    """Which maps are free, and where they sit in the per-texel parameter vector."""

    diffuse: bool = eqx.field(static=True)
    specular: bool = eqx.field(static=True)
    shininess: bool = eqx.field(static=True)
    normals: bool = eqx.field(static=True)
    grey: bool = eqx.field(static=True)

    @property
    def sizes(self):
        return (("diffuse", 3 if self.diffuse else 0),
                ("specular", (1 if self.grey else 3) if self.specular else 0),
                ("shininess", 1 if self.shininess else 0),
                ("normals", 2 if self.normals else 0))

    @property
    def size(self):
        return sum(n for _, n in self.sizes)

    def slices(self):
        out, i = {}, 0
        for name, n in self.sizes:
            out[name] = slice(i, i + n)
            i += n
        return out

    def unpack(self, theta, fixed):
        """theta (P,), fixed (10,) = kd 3, ks 3, s 1, n 3 -> kd, ks, s, n."""
        sl = self.slices()
        kd = theta[sl["diffuse"]] if self.diffuse else fixed[0:3]
        if self.specular:
            ks = theta[sl["specular"]]
            ks = jnp.broadcast_to(ks, (3,)) if self.grey else ks
        else:
            ks = fixed[3:6]
        s = theta[sl["shininess"]][0] if self.shininess else fixed[6]
        if self.normals:
            ab = theta[sl["normals"]]
            v = jnp.concatenate([ab, jnp.ones((1,), ab.dtype)])
            n = v / jnp.sqrt(jnp.sum(v * v))
        else:
            n = fixed[7:10]
        return kd, ks, s, n

    def pack(self, kd, ks, s, n):
        """Per-texel maps (N, ...) -> parameter vectors (N, P)."""
        parts = []
        if self.diffuse:
            parts.append(kd)
        if self.specular:
            parts.append(jnp.mean(ks, -1, keepdims=True) if self.grey else ks)
        if self.shininess:
            parts.append(s[:, None])
        if self.normals:
            nz = jnp.maximum(n[:, 2:3], 0.05)
            parts.append(n[:, :2] / nz)
        return jnp.concatenate(parts, -1)

    def bounds(self, max_shininess, dtype, max_reflectance=jnp.inf):
        lo, hi = [], []
        for name, k in self.sizes:
            if name == "normals":
                lo += [-jnp.inf] * k
                hi += [jnp.inf] * k
            else:
                lo += [0.0] * k
                hi += [max_shininess if name == "shininess" else max_reflectance] * k
        return jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)


class _Config(eqx.Module):
    layout: _Layout
    model: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    ftol: float = eqx.field(static=True)
    xtol: float = eqx.field(static=True)
    max_shininess: float = eqx.field(static=True)
    max_reflectance: float = eqx.field(static=True, default=float("inf"))


def _residual(cfg, theta, obs, sw, fixed, point, table):
    kd, ks, s, n = cfg.layout.unpack(theta, fixed)
    l, scale = _light_geometry(point, table)
    pred = _predict(n, l, scale, table, kd, ks, s, cfg.model)
    return ((pred - obs) * sw).reshape(-1)


# ----------------------------------------------------------------------------------------------
# Stage 1 and 2: closed forms, vectorized over texels (N, ...)


def _woodham_core(obs, sw, points, table, shadow_threshold, drop_brightest):
    """obs (N, K, 3), sw (N, K, 3) sqrt-weights -> normals (N, 3), kd (N, 3), ok (N,)."""
    dirs, scale = jax.vmap(lambda p: _light_geometry(p, table))(points)       # (N, K, 3), (N, K)
    e = scale[..., None] * table["diffuse"]                                   # irradiance
    k = obs.shape[1]
    grey = jnp.mean(obs, -1)                                       # (N, K)
    usable = jnp.all(sw > 0, -1)
    top = jnp.max(jnp.where(usable, grey, -jnp.inf), -1, keepdims=True)
    lit = usable & (grey > shadow_threshold * top) & (grey > 0)
    if drop_brightest > 0:
        # drop the brightest samples while at least 3 lit ones remain
        rank = jnp.argsort(jnp.argsort(-jnp.where(lit, grey, -jnp.inf), -1), -1)
        n_lit = jnp.sum(lit, -1, keepdims=True)
        drop = min(int(drop_brightest), k)
        keep_top = jnp.minimum(drop, jnp.maximum(n_lit - 3, 0))
        lit = lit & (rank >= keep_top)
    w = lit.astype(obs.dtype)
    rows = jnp.mean(e, -1)[..., None] * dirs                       # (N, K, 3)
    a = jnp.einsum("nk,nki,nkj->nij", w, rows, rows)
    rhs = jnp.einsum("nk,nki,nk->ni", w, rows, grey)
    det = (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
           - a[:, 0, 1] * (a[:, 1, 0] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 0])
           + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))
    scale3 = jnp.maximum(jnp.max(jnp.abs(a), (1, 2)), jnp.finfo(a.dtype).tiny) ** 3
    ok = (jnp.sum(w, -1) >= 3) & (det > 1e3 * jnp.finfo(a.dtype).eps * scale3)
    a = jnp.where(ok[:, None, None], a, jnp.eye(3, dtype=a.dtype))
    b = jax.vmap(_cholesky_solve)(a, rhs)
    nb = jnp.linalg.norm(b, axis=-1, keepdims=True)
    good = ok & (nb[:, 0] > 0)
    n = jnp.where(good[:, None], b / jnp.where(nb > 0, nb, 1.0),
                  jnp.asarray([0.0, 0.0, 1.0], obs.dtype))
    shading = e * jnp.maximum(jnp.einsum("nki,ni->nk", dirs, n), 0.0)[..., None]   # (N, K, 3)
    num = jnp.sum(w[..., None] * shading * obs, 1)
    den = jnp.sum(w[..., None] * shading * shading, 1)
    kd = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)
    return n, jnp.maximum(kd, 0.0), good


def _cholesky_solve(a, b):
    """Solve a x = b for a small symmetric positive definite `a` (P, P), `b` (P,) or (P, R).

    Unrolled: for the P <= 10 of a texel this compiles in a fraction of the time of LAPACK's
    batched calls and vectorizes over texels under vmap. A non-positive pivot gives inf/NaN."""
    p = a.shape[0]
    low = [[None] * p for _ in range(p)]
    for j in range(p):
        d = a[j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = jnp.sqrt(d)
        for i in range(j + 1, p):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    y = [None] * p
    for i in range(p):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i]
    x = [None] * p
    for i in reversed(range(p)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, p))) / low[i][i]
    return jnp.stack(x)


def _nonneg_lstsq(d, y):
    """min |d u - y| with u >= 0 for a small dense d (M, U): normal equations, then one pass
    that holds the negative components at 0 and solves for the rest (enough for a start)."""
    u_n = d.shape[1]
    a = d.T @ d
    rhs = d.T @ y
    ridge = 1e-12 * jnp.maximum(jnp.max(jnp.diagonal(a)), jnp.finfo(a.dtype).tiny)

    def solve(free):
        both = free[:, None] & free[None, :]
        aa = jnp.where(both, a, 0.0) + jnp.diag(jnp.where(free, ridge, 1.0))
        return jnp.where(free, _cholesky_solve(aa, jnp.where(free, rhs, 0.0)), 0.0)

    u = solve(jnp.ones(u_n, bool))
    u = solve(u > 0)
    u = jnp.maximum(u, 0.0)
    return u, jnp.sum((d @ u - y) ** 2)


def _linear_at(layout, model, o, w, p, n, kd0, ks0, s, table):
    """With the normal n and the shininess s fixed the image is linear in kd and ks: the free
    ones by non-negative least squares. Returns (kd (3,), ks (3,), cost)."""
    l, scale = _light_geometry(p, table)
    a = (scale * jnp.maximum(l @ n, 0.0))[:, None] * table["diffuse"] * w      # (K, 3)
    ch = jnp.eye(3, dtype=a.dtype)
    b = (scale * _spec_factor(n, l, s, model))[:, None] * table["specular"] * w
    y = o * w
    cols = []
    if layout.diffuse:
        cols += [(a * ch[c]).reshape(-1) for c in range(3)]
    else:
        y = y - a * kd0
    if layout.specular:
        if layout.grey:
            cols.append(b.reshape(-1))
        else:
            cols += [(b * ch[c]).reshape(-1) for c in range(3)]
    else:
        y = y - b * ks0
    y = y.reshape(-1)
    if not cols:
        return kd0, ks0, jnp.sum(y * y)
    u, cost = _nonneg_lstsq(jnp.stack(cols, 1), y)
    kd = u[:3] if layout.diffuse else kd0
    rest = u[3:] if layout.diffuse else u
    ks = (jnp.broadcast_to(rest[0], (3,)) if layout.grey else rest) if layout.specular else ks0
    return kd, ks, cost


def _linear_start(layout, model, obs, sw, points, normals, kd_f, ks_f, s_f, table):
    """For each shininess of a grid (coarse, then fine around the best) the linear kd, ks of
    `_linear_at`; the best (kd, ks, s) is kept."""
    def one(o, w, p, n, kd0, ks0, s0):
        trial = lambda s: _linear_at(layout, model, o, w, p, n, kd0, ks0, s, table)  # noqa: E731
        if not layout.shininess:
            kd, ks, _ = trial(s0)
            return kd, ks, s0
        coarse = 2.0 ** jnp.arange(0.0, 10.01, 0.5, dtype=o.dtype)
        kds, kss, cost = jax.vmap(trial)(coarse)
        best = coarse[jnp.argmin(cost)]
        fine = best * 2.0 ** jnp.linspace(-0.5, 0.5, 11, dtype=o.dtype)
        kds, kss, cost = jax.vmap(trial)(fine)
        i = jnp.argmin(cost)
        return kds[i], kss[i], fine[i]

    return jax.vmap(one)(obs, sw, points, normals, kd_f, ks_f, s_f)


# ----------------------------------------------------------------------------------------------
# Stage 3: projected Levenberg-Marquardt per texel


def _lm_texel(cfg, theta0, obs, sw, fixed, point, table, lo, hi, steps0, limit, stop):
    """One texel's projected LM. `stop` (2,) = (loss at or below which the texel is at its noise
    floor, the absolute decrease that is negligible there): an accepted step that ends at the
    floor and decreased the loss by less stops the solve (reason "noise_floor"), so that a texel
    whose remaining freedom (ks and s along their valley) the data do not determine does not
    creep on to `max_steps`. (0, 0) switches it off."""
    dt = theta0.dtype
    eps = float(jnp.finfo(dt).eps)
    ftol = max(cfg.ftol, 4 * eps)
    xtol = max(cfg.xtol, 4 * eps)
    r_fn = lambda th: _residual(cfg, th, obs, sw, fixed, point, table)
    jac = jax.jacfwd(r_fn)
    scale = jnp.max(jnp.abs(obs * sw))
    m = obs.size
    floor = 0.5 * m * (8 * eps * jnp.maximum(scale, eps)) ** 2

    def loss_of(r):
        return 0.5 * jnp.sum(r * r)

    theta0 = jnp.clip(theta0, lo, hi)
    r0 = r_fn(theta0)
    state0 = dict(theta=theta0, r=r0, j=jac(theta0), loss=loss_of(r0),
                  lam=jnp.asarray(1e-3, dt), nu=jnp.asarray(2.0, dt),
                  done=(loss_of(r0) <= floor) | (steps0 >= limit),
                  reason=jnp.where(loss_of(r0) <= floor, 1, 0),
                  steps=jnp.asarray(steps0, jnp.int32))

    def body(s):
        th, r, j, loss, lam = s["theta"], s["r"], s["j"], s["loss"], s["lam"]
        g = j.T @ r
        h = j.T @ j
        active = ((th <= lo) & (g > 0)) | ((th >= hi) & (g < 0))
        dg = jnp.diagonal(h)
        dg = jnp.maximum(dg, 1e-12 * jnp.max(dg) + jnp.finfo(dt).tiny)
        a = h + lam * jnp.diag(dg)
        free = ~active
        both = free[:, None] & free[None, :]
        a = jnp.where(both, a, 0.0) + jnp.diag(active.astype(dt))
        delta = _cholesky_solve(a, jnp.where(free, -g, 0.0))
        th_new = jnp.clip(th + delta, lo, hi)
        d = th_new - th
        r_new = r_fn(th_new)
        loss_new = loss_of(r_new)
        pred = -(g @ d + 0.5 * d @ (h @ d))
        actual = loss - loss_new
        rho = actual / jnp.where(pred > 0, pred, jnp.inf)
        finite = jnp.isfinite(loss_new)
        accept = finite & (loss_new < loss)
        lam_acc = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam_new = jnp.where(accept, jnp.maximum(lam_acc, 1e-12), lam * s["nu"])
        nu_new = jnp.where(accept, 2.0, s["nu"] * 2.0)
        j_new = jax.lax.cond(accept, jac, lambda _: j, th_new)
        rel = actual / jnp.maximum(loss, jnp.finfo(dt).tiny)
        stop_floor = accept & (loss_new <= floor)
        stop_ftol = accept & (((rel <= ftol) & (pred <= ftol * loss)) | (rel <= 4 * eps))
        stop_xtol = jnp.all(jnp.abs(d) <= xtol * (jnp.abs(th) + xtol))
        stop_damp = lam_new > 1e20
        stop_noise = accept & (loss_new <= stop[0]) & (actual <= stop[1])
        steps = s["steps"] + 1
        reason = jnp.select([stop_floor, stop_ftol, stop_xtol, stop_damp, ~jnp.isfinite(loss),
                             stop_noise], [1, 2, 3, 4, 5, 6], 0)
        done = (reason > 0) | (steps >= limit)
        keep = lambda new, old: jnp.where(accept, new, old)
        return dict(theta=keep(th_new, th), r=keep(r_new, r), j=j_new,
                    loss=keep(loss_new, loss), lam=lam_new, nu=nu_new, done=done,
                    reason=reason, steps=steps)

    out = jax.lax.while_loop(lambda s: ~s["done"], body, state0)
    return out


def _stderr(cfg, out, obs):
    """Standard errors of theta (P,) from sigma^2 (J^T J)^-1 over the non-held parameters."""
    j, r, th = out["j"], out["r"], out["theta"]
    dt = th.dtype
    lo, hi = cfg.layout.bounds(cfg.max_shininess, dt, cfg.max_reflectance)
    g = j.T @ r
    held = ((th <= lo) & (g >= 0)) | ((th >= hi) & (g <= 0))
    h = j.T @ j
    p_free = jnp.sum(~held)
    dof = r.size - p_free
    sigma2 = jnp.where(dof > 0, 2.0 * out["loss"] / jnp.maximum(dof, 1), jnp.nan)
    free = ~held
    a = jnp.where(free[:, None] & free[None, :], h, 0.0) + jnp.diag(held.astype(dt))
    a = a + jnp.diag(jnp.where(free, jnp.finfo(dt).eps * jnp.maximum(jnp.max(jnp.diagonal(h)),
                                                                        1.0), 0.0))
    cov = sigma2 * _cholesky_solve(a, jnp.eye(a.shape[0], dtype=dt))
    var = jnp.where(free, jnp.diagonal(cov), 0.0)
    return jnp.sqrt(jnp.maximum(var, 0.0)), cov


def _solve_chunk(cfg, theta0, obs, sw, fixed, points, table, steps0, limit, stop):
    """Solve every texel of a chunk from `theta0`, its step count going from `steps0` up to at
    most `limit` (a run-time value: later rounds reuse the compiled solve); `stop` (N, 2) the
    noise-floor stop of `_lm_texel`."""
    lo, hi = cfg.layout.bounds(cfg.max_shininess, theta0.dtype, cfg.max_reflectance)

    def one(t0, o, w, f, p, s0, st):
        out = _lm_texel(cfg, t0, o, w, f, p, table, lo, hi, s0, limit, st)
        se, cov = _stderr(cfg, out, o)
        kd, ks, s, n = cfg.layout.unpack(out["theta"], f)
        res = dict(diffuse=kd, specular=ks, shininess=s, normals=n, loss=out["loss"],
                   steps=out["steps"], reason=out["reason"], theta=out["theta"])
        sl = cfg.layout.slices()
        z3 = jnp.zeros(3, se.dtype)
        res["diffuse_stderr"] = se[sl["diffuse"]] if cfg.layout.diffuse else z3
        if cfg.layout.specular:
            res["specular_stderr"] = jnp.broadcast_to(se[sl["specular"]], (3,))
        else:
            res["specular_stderr"] = z3
        res["shininess_stderr"] = se[sl["shininess"]][0] if cfg.layout.shininess else z3[0]
        if cfg.layout.normals:
            # angular error: the normal's Jacobian w.r.t. (a, b) times their covariance
            ab = out["theta"][sl["normals"]]
            def nfun(v):
                u = jnp.concatenate([v, jnp.ones((1,), v.dtype)])
                return u / jnp.sqrt(jnp.sum(u * u))
            jn = jax.jacfwd(nfun)(ab)                              # (3, 2)
            c = cov[sl["normals"], sl["normals"]]
            res["normal_stderr"] = jnp.sqrt(jnp.maximum(jnp.trace(jn @ c @ jn.T), 0.0))
        else:
            res["normal_stderr"] = z3[0]
        return res

    return jax.vmap(one)(theta0, obs, sw, fixed, points, steps0, stop)


_solve_chunk_jit = eqx.filter_jit(_solve_chunk)


def _sharded_solver(cfg, mesh, axis):
    spec = P(axis)

    def f(theta0, obs, sw, fixed, points, table, steps0, limit, stop):
        return _solve_chunk(cfg, theta0, obs, sw, fixed, points, table, steps0, limit, stop)

    sm = jax.shard_map(f, mesh=mesh,
                       in_specs=(spec, spec, spec, spec, spec, P(), spec, P(), spec),
                       out_specs=spec, check_vma=False)
    return jax.jit(sm)


_SHARDED_CACHE: dict = {}
_MIN_CHUNK = 64   # the smallest chunk: a power of two


def _start(layout, model, shadow_threshold, drop_brightest, refine, obs, sw, points, table,
           n_given, kd_f, ks_f, s_f):
    """Woodham normals and albedo, then the linear (kd, ks, s) start with those normals;
    `refine` times: remove the fitted specular part from the images, redo Woodham with every
    lit sample (a better normal), and redo the linear start."""
    n_w, kd_w, ok = _woodham_core(obs, sw, points, table, shadow_threshold, drop_brightest)
    n = n_w if n_given is None else n_given
    kd, ks, s = _linear_start(layout, model, obs, sw, points, n, kd_f, ks_f, s_f, table)
    if n_given is None:
        for _ in range(refine):
            def spec(p, nn, kss, ss):
                l, scale = _light_geometry(p, table)
                return (scale * _spec_factor(nn, l, ss, model))[:, None] * table["specular"] * kss
            diffuse_only = obs - jax.vmap(spec)(points, n, ks, s)
            n2, _, ok2 = _woodham_core(diffuse_only, sw, points, table, shadow_threshold, 0)
            n = jnp.where(ok2[:, None], n2, n)
            kd, ks, s = _linear_start(layout, model, obs, sw, points, n, kd_f, ks_f, s_f, table)
    return n_w, kd_w, ok, n, kd, ks, s


_start_jit = jax.jit(_start, static_argnums=(0, 1, 2, 3, 4))


# ----------------------------------------------------------------------------------------------
# Restarts and diagnostics


def _tilted(n, degrees, azimuths):
    """(N, 3) unit normals -> (N, len(degrees) * azimuths, 3): n tilted by each angle towards
    `azimuths` directions evenly spaced around it (kept in front: n_z >= 0.1)."""
    helper = jnp.where(jnp.abs(n[:, 2:3]) < 0.9, jnp.asarray([0.0, 0.0, 1.0], n.dtype),
                       jnp.asarray([1.0, 0.0, 0.0], n.dtype))
    t1 = jnp.cross(n, helper)
    t1 = t1 / jnp.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = jnp.cross(n, t1)
    out = []
    for deg in degrees:
        a = np.radians(deg)
        for i in range(azimuths):
            phi = 2 * np.pi * (i + 0.5 * (deg == degrees[-1])) / azimuths
            v = np.cos(a) * n + np.sin(a) * (np.cos(phi) * t1 + np.sin(phi) * t2)
            v = v.at[:, 2].set(jnp.maximum(v[:, 2], 0.1))
            out.append(v / jnp.linalg.norm(v, axis=-1, keepdims=True))
    return jnp.stack(out, 1)


def _restart_starts(layout, model, shadow_threshold, stage, obs, sw, points, table, n_cur,
                    kd_f, ks_f, s_f):
    """The starts of one restart stage for N texels: (theta0 (N, S, P), fixed (N, S, 10)).

    Stage 0: the current normal and Woodham's with 0, 1 and 2 brightest samples dropped;
    stage 1: the current normal tilted by 3 and 8 degrees in 6 directions each. Every normal is
    paired with each shininess of `_RESTART_SHININESS`, and kd, ks are then the linear
    least-squares ones of `_linear_at` (with a fixed normal, stage 0 only)."""
    if layout.normals:
        if stage == 0:
            cands = [n_cur] + [_woodham_core(obs, sw, points, table, shadow_threshold, d)[0]
                               for d in (0, 1, 2)]
            ns = jnp.stack(cands, 1)
        else:
            ns = _tilted(n_cur, (3.0, 8.0), 6)
    else:
        ns = n_cur[:, None]
    grid = (jnp.asarray(_RESTART_SHININESS, obs.dtype) if layout.shininess
            else None)

    def texel(o, w, p, nc, kd0, ks0, s0):
        ss = grid if grid is not None else s0[None]
        nn = jnp.repeat(nc, ss.shape[0], 0)
        sv = jnp.tile(ss, nc.shape[0])
        kd, ks, _ = jax.vmap(lambda n, s: _linear_at(layout, model, o, w, p, n, kd0, ks0, s,
                                                     table))(nn, sv)
        if layout.grey:
            ks = jnp.broadcast_to(jnp.mean(ks, -1, keepdims=True), ks.shape)
        return (layout.pack(kd, ks, sv, nn),
                jnp.concatenate([kd, ks, sv[:, None], nn], -1))

    return jax.vmap(texel)(obs, sw, points, ns, kd_f, ks_f, s_f)


_restart_starts_jit = jax.jit(_restart_starts, static_argnums=(0, 1, 2, 3))


def _diagnose(cfg, theta, obs, sw, fixed, points, table, sigma2):
    """Per texel at its solution: the highlight peak (the largest weighted specular term of
    any sample) and the relative standard errors of the grey ks and of s under the noise
    variance `sigma2` (per weighted sample), from sigma2 (J^T J)^-1 over the parameters not
    held at a bound. Returns (peak (N,), rel_ks (N,), rel_s (N,)); NaN for maps not fitted."""
    lo, hi = cfg.layout.bounds(cfg.max_shininess, theta.dtype, cfg.max_reflectance)
    sl = cfg.layout.slices()

    def one(th, o, w, f, p, s2):
        r_fn = lambda t: _residual(cfg, t, o, w, f, p, table)  # noqa: E731
        r = r_fn(th)
        j = jax.jacfwd(r_fn)(th)
        kd, ks, s, n = cfg.layout.unpack(th, f)
        l, scale = _light_geometry(p, table)
        spec = (scale * _spec_factor(n, l, s, cfg.model))[:, None] * table["specular"] * ks * w
        peak = jnp.max(jnp.abs(spec))
        dt = th.dtype
        g = j.T @ r
        held = ((th <= lo) & (g >= 0)) | ((th >= hi) & (g <= 0))
        h = j.T @ j
        free = ~held
        a = jnp.where(free[:, None] & free[None, :], h, 0.0) + jnp.diag(held.astype(dt))
        a = a + jnp.diag(jnp.where(free, jnp.finfo(dt).eps * jnp.maximum(
            jnp.max(jnp.diagonal(h)), jnp.finfo(dt).tiny), 0.0))
        cov = s2 * _cholesky_solve(a, jnp.eye(a.shape[0], dtype=dt))
        cov = jnp.where(free[:, None] & free[None, :], cov, 0.0)
        tiny = jnp.finfo(dt).tiny
        nan = jnp.asarray(jnp.nan, dt)
        if cfg.layout.specular:
            c = cov[sl["specular"], sl["specular"]]
            k = th[sl["specular"]]
            mean = jnp.mean(k)
            var = jnp.sum(c) / k.size ** 2
            rel_ks = jnp.where(mean > 0, jnp.sqrt(jnp.maximum(var, 0.0)) / jnp.maximum(mean, tiny),
                               jnp.inf)
        else:
            rel_ks = nan
        if cfg.layout.shininess:
            i = sl["shininess"].start
            rel_s = jnp.where(th[i] > 0, jnp.sqrt(jnp.maximum(cov[i, i], 0.0))
                              / jnp.maximum(th[i], tiny), jnp.inf)
        else:
            rel_s = nan
        # a nonfinite covariance (singular block) is no determination
        rel_ks = jnp.where(jnp.isnan(rel_ks) & cfg.layout.specular, jnp.inf, rel_ks)
        rel_s = jnp.where(jnp.isnan(rel_s) & cfg.layout.shininess, jnp.inf, rel_s)
        return peak, rel_ks, rel_s

    return jax.vmap(one)(theta, obs, sw, fixed, points, sigma2)


_diagnose_jit = eqx.filter_jit(_diagnose)


def _chi2_median_ratio(nu):
    """Median of chi^2_nu / nu (Wilson-Hilferty)."""
    nu = np.maximum(np.asarray(nu, np.float64), 1.0)
    return (1.0 - 2.0 / (9.0 * nu)) ** 3


def _estimate_variance(loss, w, m_used, p):
    """The noise variance of a unit-weight sample from a population of per-texel losses.

    A texel at its true minimum has 2 loss / (sigma^2 w (M - P) / M) ~ chi^2_(M-P) / (M - P):
    each texel's ratio estimates sigma^2, and their median (over the median of that
    distribution) is the estimate, unaffected by up to half the texels sitting in wrong basins.
    Also returns the robust spread of the log ratios (1.4826 x their median absolute
    deviation), which widens the tolerance when the losses are not chi^2 (e.g. float32
    rounding of noise-free images). Returns (sigma2, spread); (0, 0) for an empty population."""
    m = np.maximum(m_used, 1).astype(np.float64)
    nu = np.maximum(m - p, 1.0)
    unit = 0.5 * w * nu / m
    ok = (unit > 0) & np.isfinite(loss)
    if not ok.any():
        return 0.0, 0.0
    ratio = loss[ok] / unit[ok]
    sigma2 = float(np.median(ratio) / _chi2_median_ratio(np.median(nu[ok])))
    logs = np.log(np.maximum(ratio, np.finfo(np.float64).tiny))
    return sigma2, 1.4826 * float(np.median(np.abs(logs - np.median(logs))))


def _noise_floor(w, s2w, m_used, p, rounding, z, estimate=None):
    """The noise floor of each texel, from the given noise or a population estimate.

    Args (host arrays over N texels): w (N,) the sum of the weights of the used samples;
    s2w (N,) the sum of w sigma^2 over them (the given noise), or None with `estimate` =
    (sigma2, spread) of `_estimate_variance`; m_used (N,) the number of used samples; p the
    free parameters per texel; rounding (N,) the solver's rounding floor; z the tolerance in
    standard deviations.

    Returns (expected (N,): the loss expected of a correct fit, 0.5 sum w sigma^2 (M - P) / M,
    at least the rounding floor; threshold (N,): the largest loss consistent with it,
    expected (1 + z sqrt(2 / (M - P))), or expected exp(z spread) if wider for an estimate;
    sigma2 (N,): the noise variance of one weighted sample, averaged over the texel's).
    """
    m = np.maximum(m_used, 1).astype(np.float64)
    nu = np.maximum(m - p, 1.0)
    factor = 1.0 + z * np.sqrt(2.0 / nu)
    if s2w is not None:
        s2w = np.asarray(s2w, np.float64)
    else:
        sigma2_hat, spread = estimate
        s2w = sigma2_hat * np.asarray(w, np.float64)
        factor = np.maximum(factor, np.exp(z * spread))
    expected = 0.5 * s2w * nu / m
    rounding = np.asarray(rounding, np.float64)
    threshold = np.maximum(expected * factor, rounding)
    sigma2 = np.maximum(s2w / m, 2.0 * rounding / m)
    return np.maximum(expected, rounding), threshold, sigma2


# ----------------------------------------------------------------------------------------------
# Public functions


def _field(a, shape, name):
    """`a` broadcast to the image shape (K, H, W, 3): an (H, W) array is per texel, an array over
    the leading axes ((K,), (K, H, W)) gets trailing unit axes, anything else broadcasts as in
    NumPy."""
    a = np.asarray(a)
    if a.shape == tuple(shape[1:3]):
        a = a[None, :, :, None]
    elif 0 < a.ndim < 4 and a.shape == tuple(shape[:a.ndim]):
        a = a.reshape(a.shape + (1,) * (4 - a.ndim))
    try:
        return np.broadcast_to(a, shape)
    except ValueError as err:
        raise ValueError(f"`{name}` must broadcast to the images' {tuple(shape)} (or be "
                         f"(H, W) or (K, H, W)), got shape {np.shape(a)}") from err


def _unpack_target(images, noise):
    """A `Target` -> (image, sample weights from its mask and censoring or None, noise)."""
    from .targets import Target

    if not isinstance(images, Target):
        return images, None, noise
    img = np.asarray(images.image)
    if img.ndim != 4:
        return img, None, noise          # _check_images names the shape
    keep = np.ones(img.shape, bool)
    if images.mask is not None:
        keep &= _field(np.asarray(images.mask, bool), img.shape, "Target.mask")
    if images.censored is not None:
        # a censored sample (clipped: only a bound on the truth) must not pull the fit
        keep &= _field(np.asarray(images.censored), img.shape, "Target.censored") == 0
    if noise is None and images.noise is not None:
        noise = images.noise
    return img, keep.astype(np.float64), noise


def _prepare(images, lights, mask, weights, camera, points, noise=None):
    images, target_w, noise = _unpack_target(images, noise)
    imgs = _check_images(images)
    k, h, w, _ = imgs.shape
    lights = _check_lights(lights, k)
    m = _check_mask(mask, h, w)
    dtype = imgs.dtype
    if weights is None:
        wt = np.ones((k, h, w, 3))
    else:
        wt = np.asarray(weights, dtype=np.float64)
        try:
            wt = np.broadcast_to(wt if wt.ndim != 3 else wt[..., None], (k, h, w, 3))
        except ValueError as err:
            raise ValueError(f"`weights` must broadcast to (K, H, W, 3) = {(k, h, w, 3)} "
                             f"(or be (K, H, W)), got shape {np.shape(weights)}") from err
        if np.any(wt < 0) or not np.all(np.isfinite(wt)):
            raise ValueError("`weights` must be finite and >= 0")
    if target_w is not None:
        wt = wt * target_w
        m = m & np.any(target_w > 0, axis=(0, 3))     # texels with no usable sample: unsolved
    sw = np.sqrt(wt).astype(dtype)
    sigma = None
    if noise is not None:
        sigma = np.asarray(_field(np.asarray(noise, dtype=np.float64), (k, h, w, 3), "noise"))
        if not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
            raise ValueError("`noise` must be finite and >= 0")
    pts = _texel_points(camera, points, h, w, dtype)
    return imgs, _light_table(lights, dtype), m, sw, pts, sigma


def woodham(images, lights, *, mask=None, weights=None, camera=None, points=None,
            shadow_threshold: float = 0.02, drop_brightest: int = 0, model: str = "blinn"):
    """Woodham's closed-form Lambertian photometric stereo (linear least squares per texel).

    Args:
        images: (K, H, W, 3) linear images, one per light, K >= 3.
        lights: K diffshade lights (eye space), e.g. DirectionalLight; their diffuse colour is
            the irradiance scale.
        mask: (H, W) bool, texels to solve (others NaN).
        weights: (K, H, W) or (K, H, W, 3) sample weights (0 leaves a sample out).
        shadow_threshold: samples darker than this fraction of the texel's brightest are shadow.
        drop_brightest: leave out this many brightest samples (specular highlights) while at
            least 3 remain.

    Returns:
        (normals (H, W, 3), diffuse (H, W, 3)) as NumPy arrays; NaN outside the mask and where
        fewer than 3 samples are lit.
    """
    check = MODELS
    if model not in check:
        raise ValueError(f"`model` must be one of {sorted(check)!r}, got {model!r}")
    imgs, table, m, sw, pts, _ = _prepare(images, lights, mask, weights, camera, points)
    k, h, w, _ = imgs.shape
    idx = np.flatnonzero(m.reshape(-1))
    obs = jnp.asarray(np.moveaxis(np.asarray(imgs), 0, 2).reshape(h * w, k, 3)[idx])
    swt = jnp.asarray(np.moveaxis(sw, 0, 2).reshape(h * w, k, 3)[idx])
    n, kd, ok = jax.jit(_woodham_core, static_argnums=(4, 5))(
        obs, swt, jnp.asarray(pts.reshape(-1, 3)[idx]), table, float(shadow_threshold),
        int(drop_brightest))
    out_n = np.full((h * w, 3), np.nan, imgs.dtype)
    out_kd = np.full((h * w, 3), np.nan, imgs.dtype)
    good = np.asarray(ok)
    out_n[idx[good]] = np.asarray(n)[good]
    out_kd[idx[good]] = np.asarray(kd)[good]
    return out_n.reshape(h, w, 3), out_kd.reshape(h, w, 3)


def fit_texels(images: Float[Array, "K H W 3"], lights: Sequence, *, normals=None, mask=None,
               weights=None, noise=None, model: str = "blinn",
               free: Sequence[str] = ("diffuse", "specular", "shininess"),
               diffuse=None, specular=None, shininess=None, specular_colour: str = "rgb",
               camera: Camera | None = None, points=None, shadow_threshold: float = 0.02,
               drop_brightest: int = 1, refine_start: int = 2, restarts: bool | int = True,
               explain_z: float = 4.0, determined_rtol: float = 0.3,
               noise_ftol: float = 1e-6, max_steps: int = 200, ftol: float = 1e-10,
               xtol: float = 1e-10, max_shininess: float = 1e4,
               max_reflectance: float = 1.0, chunk_size: int = 16384,
               round_steps: int = 16,
               mesh: Mesh | None = None, progress: bool = True) -> TexelMaps:
    """Per-texel kd, ks, shininess (and normals) from K images under K known lights.

    Args:
        images: (K, H, W, 3) linear RGB, image k lit by `lights[k]` alone (no ambient term);
            or a `diffshade.Target` whose image is that: its mask and its censored samples
            (clipped highlights: only a bound on the truth) get weight 0, and its noise is the
            noise floor unless `noise` is given. Texels with no usable sample are not solved.
        lights: K diffshade lights in eye space (DirectionalLight for classic photometric
            stereo; point and spot lights work too, with `points` or the camera's texel grid).
        normals: (H, W, 3) known normals (then not fitted unless "normals" is in `free`, when
            they are the start); None: fitted, starting from Woodham's closed form.
        mask: (H, W) bool, the texels to solve; others are NaN (False in `converged`).
        weights: (K, H, W) or (K, H, W, 3) weights of the squared residuals (0: sample ignored,
            e.g. a cast shadow or a saturated pixel).
        noise: the standard deviation of each sample in linear units: a scalar, or an array
            broadcastable to (K, H, W, 3) ((H, W) and (K, H, W) arrays are per texel / per
            image and texel). None (and no Target noise): estimated from the population of
            texels (see the module docstring). It sets each texel's noise floor, `explained`,
            which texels are restarted and whether ks and s are determined.
        model: "blinn" or "phong", as `shade`.
        free: which of "diffuse", "specular", "shininess" (and "normals") to fit.
        diffuse, specular, shininess: (H, W, 3) / (H, W) maps or scalars: the fixed values of
            maps that are not free, the starting values of free ones (None: estimated; a fixed
            specular defaults to 0).
        specular_colour: "rgb" (ks per channel) or "grey" (one ks for the three channels, the
            usual dielectric: fewer unknowns, steadier under noise).
        camera: orthographic `Camera` of the images (default `Camera.orthographic()` at the
            images' size); the texel points are its pixel centres on the eye plane z = 0.
        points: (H, W, 3) eye-space points instead of the camera's grid.
        shadow_threshold, drop_brightest: sample selection of the Woodham start (see `woodham`).
        refine_start: rounds of (remove the specular estimate, redo Woodham with all lit
            samples, redo the linear kd/ks/s start) before the solver.
        restarts: restart the texels whose loss is above their noise floor (not `explained`)
            from other starts and keep each texel's best: True (both stages, the default), an
            int (that many stages, at most 2), False or 0 (none). Stage 0 pairs the current
            normal and Woodham's with 0, 1 and 2 brightest samples dropped with a shininess
            grid; stage 1, for the texels still unexplained, the current normal tilted by 3
            and 8 degrees. Only a fit with a free normal or shininess can have wrong basins;
            otherwise the problem is linear and nothing is restarted.
        explain_z: the tolerance of `explained` in standard deviations of the texel's chi^2.
        determined_rtol: ks (grey) and s count as determined when the highlight peak is above
            3 sigma and their standard errors under the noise are below this fraction of
            their values.
        noise_ftol: a texel at its noise floor stops once a step decreases the loss by less
            than this fraction of the floor (reason "noise_floor"): its remaining freedom is
            not determined by the data (0: off).
        max_steps, ftol, xtol: the per-texel solver's limits (see the module docstring).
        max_shininess: upper bound of the shininess.
        max_reflectance: upper bound of kd and ks (1: physical reflectances under lights of
            intensity 1; raise it when the lights are dimmer than the images' scale). It keeps a
            texel whose highlight is too weak to tell ks from s (ks c^s) from running off.
        chunk_size: texels per compiled solve; the working memory is that of one chunk.
        round_steps: the step limit of the first round; the texels still going are then
            packed into the smallest chunk size (a power of two, at least 64) that holds them
            and continued with the limit doubling, up to `max_steps`. A vmapped loop runs
            until its slowest texel stops, so this keeps the few slow texels from holding up
            a whole chunk.
        mesh: a `jax.sharding.Mesh`: each chunk is split across its devices along its first
            axis (results equal to the unsharded ones).
        progress: print one line per chunk.

    Returns:
        A `TexelMaps`.
    """
    t_start = time.perf_counter()
    if model not in MODELS:
        raise ValueError(f"`model` must be one of {sorted(MODELS)!r}, got {model!r}")
    if specular_colour not in ("rgb", "grey"):
        raise ValueError(f"`specular_colour` must be 'rgb' or 'grey', got {specular_colour!r}")
    free = (free,) if isinstance(free, str) else tuple(free)
    unknown = sorted(set(free) - set(_MAPS))
    if unknown:
        raise ValueError(f"`free` must name maps among {list(_MAPS)}, got {unknown}")
    if int(max_steps) < 1:
        raise ValueError(f"`max_steps` must be >= 1, got {max_steps!r}")
    if int(chunk_size) < 1:
        raise ValueError(f"`chunk_size` must be >= 1, got {chunk_size!r}")
    n_stages = (2 if restarts else 0) if isinstance(restarts, bool) else int(restarts)
    if not 0 <= n_stages <= 2:
        raise ValueError(f"`restarts` must be a bool or 0, 1 or 2, got {restarts!r}")
    if not (explain_z > 0 and determined_rtol > 0 and noise_ftol >= 0):
        raise ValueError("`explain_z` and `determined_rtol` must be > 0 and `noise_ftol` >= 0")
    imgs, table, m, sw, pts, sigma = _prepare(images, lights, mask, weights, camera, points,
                                              noise)
    k, h, w, _ = imgs.shape
    dtype = imgs.dtype
    fit_normals = normals is None or "normals" in free
    layout = _Layout(diffuse="diffuse" in free, specular="specular" in free,
                     shininess="shininess" in free, normals=fit_normals,
                     grey=specular_colour == "grey")
    if layout.size == 0:
        raise ValueError("`free` selects nothing to fit (and `normals` are given)")
    n_map = None
    if normals is not None:
        n_map = _map(normals, "normals", (h, w, 3), dtype, None)
        nn = np.linalg.norm(n_map, axis=-1, keepdims=True)
        if np.any(nn[m] == 0):
            raise ValueError("`normals` must be non-zero inside the mask")
        n_map = n_map / np.where(nn > 0, nn, 1.0)
    kd_map = _map(diffuse, "diffuse", (h, w, 3), dtype, None if layout.diffuse else 0.0)
    ks_map = _map(specular, "specular", (h, w, 3), dtype, None if layout.specular else 0.0)
    s_map = _map(shininess, "shininess", (h, w), dtype, None if layout.shininess else 0.0)

    idx = np.flatnonzero(m.reshape(-1))
    n_tex = idx.size
    n_dev = 1 if mesh is None else int(mesh.devices.shape[0])
    # Chunks of a few bucketed sizes (powers of two, then multiples of the device count), so
    # that images of similar size reuse one compiled solve.
    def bucketed(n):
        pow2 = max(_MIN_CHUNK, 1 << (max(n, 1) - 1).bit_length())
        size = min(int(chunk_size), pow2)
        return -(-size // n_dev) * n_dev

    chunk = bucketed(n_tex)
    cfg = _Config(layout=layout, model=model, max_steps=0,
                  ftol=float(ftol), xtol=float(xtol), max_shininess=float(max_shininess),
                  max_reflectance=float(max_reflectance))
    if mesh is not None:
        if not isinstance(mesh, Mesh):
            raise TypeError(f"`mesh` must be a jax.sharding.Mesh, got {type(mesh).__name__}")
        key = (cfg, mesh)
        if key not in _SHARDED_CACHE:
            _SHARDED_CACHE[key] = _sharded_solver(cfg, mesh, mesh.axis_names[0])
        solver = _SHARDED_CACHE[key]
        sharding = NamedSharding(mesh, P(mesh.axis_names[0]))
    else:
        solver = lambda *a: _solve_chunk_jit(cfg, *a)  # noqa: E731
        sharding = None

    obs_all = np.moveaxis(np.asarray(imgs), 0, 2).reshape(h * w, k, 3)
    sw_all = np.moveaxis(sw, 0, 2).reshape(h * w, k, 3)
    pts_all = pts.reshape(-1, 3)
    # per texel: the used samples, their weights and (given) noise, the rounding floor
    w_all = sw_all.astype(np.float64) ** 2
    m_used = np.sum(w_all > 0, (1, 2))
    wsum = np.sum(w_all, (1, 2))
    s2w = None if sigma is None else np.sum(
        w_all * np.moveaxis(sigma, 0, 2).reshape(h * w, k, 3) ** 2, (1, 2))
    eps = float(np.finfo(dtype).eps)
    scale = np.max(np.abs(obs_all * sw_all), (1, 2)).astype(np.float64)
    rounding = 0.5 * 3 * k * (8 * eps * np.maximum(scale, eps)) ** 2

    names = ("diffuse", "specular", "shininess", "normals", "loss", "steps", "reason",
             "diffuse_stderr", "specular_stderr", "shininess_stderr", "normal_stderr", "theta")
    shapes = dict(diffuse=3, specular=3, normals=3, diffuse_stderr=3, specular_stderr=3,
                  theta=layout.size)

    def new_out(n):
        return {nm: np.full((n,) + ((shapes[nm],) if nm in shapes else ()),
                            0 if nm in ("steps", "reason") else np.nan,
                            np.int32 if nm in ("steps", "reason") else dtype) for nm in names}

    def floor_of(rows, estimate):
        return _noise_floor(wsum[rows], None if s2w is None else s2w[rows], m_used[rows],
                            layout.size, rounding[rows], float(explain_z), estimate)

    def stop_of(rows, estimate):
        """(R, 2) noise-floor stop of the solver for texel rows `rows`."""
        if noise_ftol <= 0 or (s2w is None and estimate is None):
            return np.zeros((rows.size, 2), dtype)
        expected, threshold, _ = floor_of(rows, estimate)
        return np.stack([threshold, float(noise_ftol) * expected], -1).astype(dtype)

    def solve_rows(rows, theta0, fixed, stop, sw_rows=None, label="fit_texels"):
        """Solve texel rows `rows` (R,) of obs_all from theta0 (R, P), fixed (R, 10), in
        chunks and rounds. With an estimated noise floor (`stop` None) the first round runs
        without the noise stop and sets it. Returns the results (R, ...) and the stop."""
        r_n = rows.size
        out = new_out(r_n)
        size0 = bucketed(r_n)
        first = (int(max_steps) if size0 <= _MIN_CHUNK
                 else min(int(max_steps), max(1, int(round_steps))))
        sw_src = sw_all[rows] if sw_rows is None else sw_rows
        st_rows = np.zeros((r_n, 2), dtype) if stop is None else stop
        def run(sel, th0, steps0, limit, size):
            pad = size - sel.size
            sel_p = np.concatenate([sel, np.full(pad, sel[-1])]) if pad else sel
            args = (jnp.asarray(th0[sel_p]), jnp.asarray(obs_all[rows[sel_p]]),
                    jnp.asarray(sw_src[sel_p]), jnp.asarray(fixed[sel_p]),
                    jnp.asarray(pts_all[rows[sel_p]]))
            s0 = jnp.asarray(steps0[sel_p].astype(np.int32))
            st = jnp.asarray(st_rows[sel_p])
            if sharding is not None:
                args = tuple(jax.device_put(a, sharding) for a in args)
                s0, st = jax.device_put(s0, sharding), jax.device_put(st, sharding)
            res = solver(*args, table, s0, jnp.asarray(limit, jnp.int32), st)
            res = jax.tree_util.tree_map(np.asarray, res)
            for nm in names:
                out[nm][sel] = res[nm][:sel.size]

        zeros = np.zeros(r_n, np.int32)
        for c0 in range(0, r_n, size0):
            t_c = time.perf_counter()
            sel = np.arange(c0, min(c0 + size0, r_n))
            run(sel, theta0, zeros, first, size0)
            if progress:
                done = np.mean(out["reason"][sel] > 0)
                print(f"  {label} chunk {c0 // size0 + 1}/{-(-r_n // size0)}: {sel.size} rows, "
                      f"{time.perf_counter() - t_c:.2f} s, {100 * done:.1f}% done in {first} "
                      f"steps, median loss {np.median(out['loss'][sel]):.3e}", flush=True)
        if stop is None and s2w is None and noise_ftol > 0:
            # the floor from the texels that stopped in the first round (if most did)
            fin = out["reason"] > 0
            if fin.mean() >= 0.5:
                est = _estimate_variance(out["loss"][fin], wsum[rows[fin]], m_used[rows[fin]],
                                         layout.size)
                st_rows = stop_of(rows, est)
        limit = first
        while limit < int(max_steps) and r_n:
            limit = min(int(max_steps), 2 * limit)
            going = np.flatnonzero((out["reason"] == 0) & (out["steps"] < limit)
                                   & np.isfinite(out["loss"]))
            if going.size == 0:
                break
            t_c = time.perf_counter()
            size = bucketed(going.size)   # the stragglers in the smallest bucket that holds them
            for c0 in range(0, going.size, size):
                sel = going[c0:c0 + size]
                run(sel, out["theta"], out["steps"], limit, size)
            if progress:
                print(f"  {label}: {going.size} rows continued to {limit} steps, "
                      f"{time.perf_counter() - t_c:.2f} s", flush=True)
        return out, st_rows

    # Stage 1-2: the starts of every texel, chunk by chunk
    wood_n = np.full((h * w, 3), np.nan, dtype)
    wood_kd = np.full((h * w, 3), np.nan, dtype)
    theta0_all = np.zeros((n_tex, layout.size), dtype)
    fixed_all = np.zeros((n_tex, 10), dtype)
    zeros3 = np.zeros((h * w, 3), dtype)
    given = lambda g, default, rows: np.asarray(  # noqa: E731
        (g if g is not None else default).reshape(h * w, -1)[rows])
    kd_f_all = given(kd_map, zeros3, idx)
    ks_f_all = given(ks_map, zeros3, idx)
    s_f_all = given(s_map, np.ones(h * w, dtype), idx)[:, 0]
    n_f_all = None if n_map is None else given(n_map, None, idx)
    for c0 in range(0, n_tex, chunk):
        sel = np.arange(c0, min(c0 + chunk, n_tex))
        pad = chunk - sel.size
        sel_p = np.concatenate([sel, np.full(pad, sel[-1])]) if pad else sel
        rows = idx[sel_p]
        kd_f, ks_f = jnp.asarray(kd_f_all[sel_p]), jnp.asarray(ks_f_all[sel_p])
        s_f = jnp.asarray(s_f_all[sel_p])
        n_f = None if n_f_all is None else jnp.asarray(n_f_all[sel_p])
        n_w, kd_w, _ok, n_s, kd_s, ks_s, s_s = _start_jit(
            layout, model, float(shadow_threshold), int(drop_brightest), int(refine_start),
            jnp.asarray(obs_all[rows]), jnp.asarray(sw_all[rows]), jnp.asarray(pts_all[rows]),
            table, n_f, kd_f, ks_f, s_f)
        wood_n[idx[sel]] = np.asarray(n_w)[:sel.size]
        wood_kd[idx[sel]] = np.asarray(kd_w)[:sel.size]
        # given starting values of free maps replace the estimates
        if layout.diffuse and kd_map is not None:
            kd_s = kd_f
        if layout.specular and ks_map is not None:
            ks_s = ks_f
        if layout.shininess and s_map is not None:
            s_s = s_f
        if layout.grey:
            ks_s = jnp.broadcast_to(jnp.mean(ks_s, -1, keepdims=True), ks_s.shape)
        theta0_all[sel] = np.asarray(layout.pack(kd_s, ks_s, s_s, n_s))[:sel.size]
        fixed_all[sel] = np.asarray(jnp.concatenate([kd_s, ks_s, s_s[:, None], n_s],
                                                    -1))[:sel.size]

    # Stage 3: the solve
    out, _ = solve_rows(idx, theta0_all, fixed_all,
                        None if s2w is None else stop_of(idx, None))

    def estimate():
        if s2w is not None:
            return None
        return _estimate_variance(out["loss"], wsum[idx], m_used[idx], layout.size)

    # Restarts of the texels above their noise floor
    restarted = np.zeros(n_tex, bool)
    can_restart = layout.normals or layout.shininess
    for stage in range(n_stages if can_restart and n_tex else 0):
        est = estimate()
        _, threshold, _ = floor_of(idx, est)
        bad = np.flatnonzero(~(out["loss"] <= threshold))
        if bad.size == 0:
            break
        t_c = time.perf_counter()
        restarted[bad] = True
        stop_bad = stop_of(idx[bad], est)
        n_start = None
        for g0 in range(0, bad.size, max(1, chunk // 16)):
            grp = bad[g0:g0 + max(1, chunk // 16)]
            th_s, fx_s = _restart_starts_jit(
                layout, model, float(shadow_threshold), stage, jnp.asarray(obs_all[idx[grp]]),
                jnp.asarray(sw_all[idx[grp]]), jnp.asarray(pts_all[idx[grp]]), table,
                jnp.asarray(out["normals"][grp]), jnp.asarray(kd_f_all[grp]),
                jnp.asarray(ks_f_all[grp]), jnp.asarray(s_f_all[grp]))
            n_start = th_s.shape[1]
            rows = np.repeat(idx[grp], n_start)
            st = np.repeat(stop_bad[g0:g0 + grp.size], n_start, 0)
            res, _ = solve_rows(rows, np.asarray(th_s).reshape(rows.size, -1),
                                np.asarray(fx_s).reshape(rows.size, -1), st,
                                label=f"restart stage {stage}")
            loss_s = np.where(np.isfinite(res["loss"]), res["loss"], np.inf)
            loss_s = loss_s.reshape(grp.size, n_start)
            best = np.argmin(loss_s, 1)
            take = np.arange(grp.size) * n_start + best
            better = loss_s[np.arange(grp.size), best] < np.where(
                np.isfinite(out["loss"][grp]), out["loss"][grp], np.inf)
            for nm in names:
                out[nm][grp[better]] = res[nm][take[better]]
            fixed_all[grp[better]] = np.asarray(fx_s).reshape(rows.size, -1)[take[better]]
        if progress:
            print(f"  fit_texels restart stage {stage}: {bad.size} texels "
                  f"({100 * bad.size / n_tex:.1f}%), {n_start} starts each, "
                  f"{time.perf_counter() - t_c:.2f} s", flush=True)

    # Diagnostics: the noise floor, explained, whether ks and s are determined
    est = estimate()
    expected, threshold, sigma2 = floor_of(idx, est)
    explained = out["loss"] <= threshold
    spec_free = layout.specular or layout.shininess
    determined = np.ones(n_tex, bool)
    peak = np.full(n_tex, np.nan, dtype)
    if n_tex and spec_free:
        for c0 in range(0, n_tex, chunk):
            sel = np.arange(c0, min(c0 + chunk, n_tex))
            pad = chunk - sel.size
            sel_p = np.concatenate([sel, np.full(pad, sel[-1])]) if pad else sel
            pk, rel_ks, rel_s = (np.asarray(a)[:sel.size] for a in _diagnose_jit(
                cfg, jnp.asarray(out["theta"][sel_p]), jnp.asarray(obs_all[idx[sel_p]]),
                jnp.asarray(sw_all[idx[sel_p]]), jnp.asarray(fixed_all[sel_p]),
                jnp.asarray(pts_all[idx[sel_p]]), table, jnp.asarray(sigma2[sel_p], dtype)))
            ok = pk > 3.0 * np.sqrt(sigma2[sel])
            if layout.specular:
                ok &= rel_ks <= determined_rtol
            if layout.shininess:
                ok &= rel_s <= determined_rtol
            determined[sel] = ok
            peak[sel] = pk
        if layout.specular:
            out["specular_stderr"][~determined] = np.inf
        if layout.shininess:
            out["shininess_stderr"][~determined] = np.inf

    def full(vals, fill, dt=None):
        vals = np.asarray(vals)
        a = np.full((h * w,) + vals.shape[1:], fill, dt or vals.dtype)
        a[idx] = vals
        return a.reshape((h, w) + vals.shape[1:])

    reason = out["reason"]
    converged = np.isin(reason, _CONVERGED_REASONS) & np.isfinite(out["loss"])
    return TexelMaps(
        diffuse=full(out["diffuse"], np.nan), specular=full(out["specular"], np.nan),
        shininess=full(out["shininess"], np.nan), normals=full(out["normals"], np.nan),
        loss=full(out["loss"], np.nan), converged=full(converged, False),
        steps=full(out["steps"], 0), reason=full(reason, 0),
        diffuse_stderr=full(out["diffuse_stderr"], np.nan),
        specular_stderr=full(out["specular_stderr"], np.nan),
        shininess_stderr=full(out["shininess_stderr"], np.nan),
        normal_stderr=full(out["normal_stderr"], np.nan),
        woodham_normals=wood_n.reshape(h, w, 3), woodham_diffuse=wood_kd.reshape(h, w, 3),
        mask=m, explained=full(explained, False), specular_determined=full(determined, False),
        restarted=full(restarted, False), noise_floor=full(expected.astype(dtype), np.nan),
        specular_peak=full(peak, np.nan),
        noise_estimate=None if est is None else float(est[0]),
        seconds=time.perf_counter() - t_start)
