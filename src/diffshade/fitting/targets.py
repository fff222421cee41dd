"""Fit targets as images come: encodings, quantisation noise and clipped samples.

A `Target` is what a fit compares its render with:

* `image`: linear float (H, W, C) (or any shape a `render_fn` returns; leading batch axes for
  `fit_batch` / `fit_texels`), the project's convention (OpenGL writes linear values);
* `mask`: usable samples (bool, broadcastable to `image`, or to its leading axes), or None;
* `noise`: the standard deviation of each sample in linear units (a scalar or an array
  broadcastable to `image`), or None when unknown;
* `censored`: int8 per sample (broadcastable), or None: +1 where the sample is clipped at the
  top of its range (the true value is *at least* `image`), -1 where it is clipped at 0 (the true
  value is *at most* `image`), 0 for exact samples.

`load_target(path)` reads PNG (8 or 16 bit) and other images through imageio, and .npy/.npz
arrays:

* 8-bit (16-bit) files are quantised: each value stands for an interval of width 1/255
  (1/65535) in the file's encoding, so `noise` is 1/(255·√12) there (the standard deviation of a
  uniform rounding error), carried through the decoding curve's slope for `encoding="srgb"`.
* Samples at the top of the range (255) are censored (+1): a clipped highlight says only "at
  least this bright". Samples at 0 are censored too (-1): "at most this dark" (the same as an
  exact 0 wherever the model cannot go below 0). A fit uses censored samples one-sidedly: they
  contribute a residual only where the model is on the wrong side of them (a Tobit-style
  residual), so a clipped highlight never pulls the fit down to 1.
* An alpha channel is linear (never sRGB-decoded); its samples at 0 and 1 are censored like
  the others (an exact 0 or 1 has no rounding error to measure).
* `.npy` / float files are linear, uncensored and have `noise=None` unless `noise` is given.

Encodings: `"linear"` (the project's convention; `save_png` records it in the file with a
gAMA chunk of 1.0) or `"srgb"` (photographs: decoded with the IEC 61966-2-1 curve).
`encoding=None` (the default) takes the file's own record: a gAMA chunk of 1.0 means linear,
a gAMA of 1/2.2, an sRGB chunk or an ICC profile means sRGB; a file without a record is linear.
"""

from __future__ import annotations

import os
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

__all__ = ["Target", "load_target", "as_target", "censored_residual", "srgb_to_linear", "linear_to_srgb",
           "quantisation_noise", "ENCODINGS"]

ENCODINGS = ("linear", "srgb")


class Target(eqx.Module):
    """A fit target: a linear image with its usable samples, noise and censoring.

    Attributes:
        image: linear float array, e.g. (H, W, C), row 0 at the top.
        mask: bool array broadcastable to `image` (e.g. (H, W) or (H, W, C)): the usable
            samples; None: all.
        noise: per-sample standard deviation in linear units, a scalar or an array
            broadcastable to `image`; None: unknown (then a fit estimates the residual variance
            and cannot say whether the model explains the image).
        censored: int8 array broadcastable to `image`, or None: +1 the true value is at least
            `image` (clipped at the top), -1 at most `image` (clipped at 0), 0 exact.

    A `Target` is a pytree (an equinox Module): it can be stacked, indexed and vmapped like an
    array of targets (`jax.tree_util.tree_map(lambda x: x[i], batch)`).
    """

    image: Array
    mask: Array | None = None
    noise: Array | None = None
    censored: Array | None = None

    @property
    def shape(self):
        return self.image.shape

    @property
    def usable(self) -> np.ndarray:
        """(image.shape) bool: samples inside the mask (host array)."""
        shape = np.shape(self.image)
        if self.mask is None:
            return np.ones(shape, bool)
        return np.broadcast_to(_expand(np.asarray(self.mask, bool), len(shape)), shape)


def _expand(mask, ndim):
    """A mask over the leading axes of an ndim-array gets trailing unit axes."""
    while mask.ndim < ndim:
        mask = mask[..., None]
    return mask


def censored_residual(r, censor):
    """model - target `r` with censoring: 0 where a censored sample is satisfied (the model
    above a sample clipped at the top, below one clipped at 0), `r` elsewhere. `censor` int8
    broadcastable to `r`, or None."""
    if censor is None:
        return r
    censor = jnp.broadcast_to(censor, jnp.shape(r))
    return jnp.where(((censor > 0) & (r > 0)) | ((censor < 0) & (r < 0)), 0.0, r)


def srgb_to_linear(v):
    """The sRGB decoding curve (IEC 61966-2-1) on values in [0, 1]."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x):
    """The sRGB encoding curve, the inverse of `srgb_to_linear`, on values in [0, 1]."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _srgb_slope(v):
    """d(linear)/d(encoded) of the sRGB decoding curve at encoded values v."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, 1 / 12.92,
                    (2.4 / 1.055) * ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 1.4)


def quantisation_noise(levels: int = 255) -> float:
    """Standard deviation of rounding to `levels` steps of [0, 1]: 1 / (levels·√12)."""
    return 1.0 / (levels * np.sqrt(12.0))


def _encoding_from_meta(meta) -> str | None:
    gamma = meta.get("gamma")
    if gamma is not None:
        g = float(gamma)
        if abs(g - 1.0) < 1e-3:
            return "linear"
        if abs(g - 1 / 2.2) < 5e-3:
            return "srgb"
    if "srgb" in meta or "icc_profile" in meta:
        return "srgb"
    return None


def _read(path):
    """(array as stored, metadata dict) of an image file."""
    import imageio.v3 as iio

    with open(path, "rb") as fh:
        data = fh.read()
    if not data:
        raise ValueError(f"target {os.fspath(path)!r} is empty (0 bytes)")
    ext = os.path.splitext(os.fspath(path))[1].lower() or None
    try:
        arr = np.asarray(iio.imread(data, extension=ext))
        try:
            meta = dict(iio.immeta(data, extension=ext))
        except Exception:
            meta = {}
    except Exception as err:
        raise ValueError(f"target {os.fspath(path)!r} cannot be read as an image: {err}") from None
    return arr, meta


def _as_mask(mask, shape, name="mask"):
    if mask is None:
        return None
    if isinstance(mask, str | os.PathLike):
        from ..io import load_field

        m = load_field(mask)
        if m.ndim == 3 and m.shape[-1] in (3, 4):
            m = m[..., :3].max(-1)
        m = m > 0
    else:
        m = np.asarray(mask)
        if m.dtype != bool:
            if not np.issubdtype(m.dtype, np.number):
                raise TypeError(f"`{name}` must be a bool array or an image path, got {m.dtype}")
            m = m != 0
    try:
        np.broadcast_to(_expand(m, len(shape)), shape)
    except ValueError:
        raise ValueError(f"`{name}` has shape {m.shape}; it must cover the target's "
                         f"{shape[:2]} pixels (or broadcast to {shape})") from None
    return m


def _as_noise(noise, shape, name="noise"):
    if noise is None:
        return None
    s = np.asarray(noise, dtype=np.float64)
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"`{name}` must be finite and > 0, got {noise!r}" if s.ndim == 0 else
                         f"`{name}` must be finite and > 0 everywhere")
    try:
        np.broadcast_to(s, shape)
    except ValueError:
        raise ValueError(f"`{name}` has shape {s.shape}, which does not broadcast to the "
                         f"target's {shape}") from None
    return s


def load_target(path: str | os.PathLike, *, encoding: str | None = None, mask=None,
                noise=None, key: str | None = None) -> Target:
    """Read an image file (PNG, JPEG, TIFF, ...) or a .npy/.npz array as a fit `Target`.

    Args:
        path: the file. Images are (H, W), (H, W, 3) or (H, W, 4); a grey image becomes
            (H, W, 1).
        encoding: "linear", "srgb" or None (the file's own record, else "linear"); see the
            module docstring. Only integer images are decoded; float arrays are linear.
        mask: usable samples: a bool array (H, W) or (H, W, C), or the path of a mask image
            (non-zero = usable); None: all.
        noise: the per-sample standard deviation in linear units (scalar or broadcastable),
            overriding the quantisation noise of an integer file; None: the quantisation noise
            of 8/16-bit files, unknown for float arrays.
        key: the array to read from a .npz file (default its first).

    Returns:
        A `Target` with a float64 image (H, W, C), mask, noise and censoring (integer files:
        samples at the top and bottom of the range; float files: none).

    Raises:
        FileNotFoundError: no such file.
        ValueError: an empty or unreadable file, an unknown encoding, a mask or noise that does
            not fit the image.
    """
    if encoding is not None and encoding not in ENCODINGS:
        raise ValueError(f"`encoding` must be one of {list(ENCODINGS)} or None (the file's own "
                         f"record), got {encoding!r}")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such target file: {path!r}")
    ext = os.path.splitext(path)[1].lower()
    meta = {}
    if ext in (".npy", ".npz"):
        if os.path.getsize(path) == 0:
            raise ValueError(f"target {path!r} is empty (0 bytes)")
        if ext == ".npy":
            try:
                raw = np.load(path, allow_pickle=False)
            except Exception as err:
                raise ValueError(f"target {path!r} cannot be read as .npy: {err}") from None
        else:
            from ..io import load_field

            raw = load_field(path, key=key)
        if not (np.issubdtype(raw.dtype, np.number) or raw.dtype == bool):
            raise ValueError(f"target {path!r} does not hold numbers (dtype {raw.dtype})")
    else:
        raw, meta = _read(path)
    if raw.ndim == 2:
        raw = raw[..., None]
    if raw.ndim != 3 or raw.shape[-1] not in (1, 3, 4):
        raise ValueError(f"target {path!r} must be an (H, W), (H, W, 3) or (H, W, 4) image, "
                         f"got shape {raw.shape}")
    colour = min(raw.shape[-1], 3)
    if np.issubdtype(raw.dtype, np.integer) or raw.dtype == bool:
        levels = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535,
                  np.dtype(bool): 1}.get(raw.dtype, int(np.iinfo(raw.dtype).max))
        recorded = _encoding_from_meta(meta)
        enc = encoding or recorded or "linear"
        if encoding is not None and recorded is not None and encoding != recorded:
            warnings.warn(f"load_target: {path!r} records a {recorded} encoding; decoding it "
                          f"as {encoding} as asked", UserWarning, stacklevel=2)
        v = raw.astype(np.float64) / levels
        sigma_enc = quantisation_noise(levels)
        image = v.copy()
        sigma = np.full(v.shape, sigma_enc)
        if enc == "srgb":
            image[..., :colour] = srgb_to_linear(v[..., :colour])
            sigma[..., :colour] = sigma_enc * _srgb_slope(v[..., :colour])
        # every channel: alpha at 0 or 1 is exact, and so carries no rounding error to count
        censored = np.where(raw >= levels, 1, np.where(raw <= 0, -1, 0)).astype(np.int8)
        if noise is None:
            noise = np.asarray(sigma_enc) if np.all(sigma == sigma_enc) else sigma
        censored = censored if np.any(censored) else None
    else:
        image = np.asarray(raw, dtype=np.float64)
        if not np.all(np.isfinite(image)):
            raise ValueError(f"target {path!r} contains NaN or infinite values (give a `mask` "
                             f"and replace them)")
        censored = None
    shape = image.shape
    return Target(image=image, mask=_as_mask(mask, shape), noise=_as_noise(noise, shape),
                  censored=censored)


def as_target(target, *, mask=None, noise=None, name: str = "target") -> Target:
    """A `Target` from an array or a `Target`, combining `mask` (logical and with the target's
    own) and `noise` (overrides the target's). Arrays are linear and uncensored. Values stay
    as they are (jnp or np arrays, traced or concrete)."""
    if isinstance(target, Target):
        image = target.image
        own_mask, own_noise, censored = target.mask, target.noise, target.censored
    else:
        image, own_mask, own_noise, censored = target, None, None, None
    if mask is not None and own_mask is not None:
        ndim = max(jnp.ndim(mask), jnp.ndim(own_mask))
        expand = lambda m: m.reshape(m.shape + (1,) * (ndim - m.ndim))  # noqa: E731
        mask = jnp.logical_and(expand(jnp.asarray(mask, bool)), expand(jnp.asarray(own_mask, bool)))
    elif mask is None:
        mask = own_mask
    if noise is not None:
        if not isinstance(noise, jax.core.Tracer):
            noise = _as_noise(noise, jnp.shape(image), "noise")
    else:
        noise = own_noise
    return Target(image=image, mask=mask, noise=noise, censored=censored)
