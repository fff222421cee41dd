"""A scene fitted to an image's colour channels: what `diffshade fit` and `fit-batch` run.

`fit_scene(scene, target, free)` is `diffshade.fit(scene, rgb_target(target), free=...)`: the
target's RGB channels (an alpha channel, if any, is dropped, with its mask, noise and censoring
cut to match) in the scene's float dtype. The command line, the demo and the dataset runner all
go through it, so a fit from `diffshade fit-batch` equals the one `diffshade fit` makes.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .least_squares import FitResult, fit
from .targets import Target

__all__ = ["fit_scene", "rgb_target"]


def _rgb(a):
    return a if a is None or np.ndim(a) < 3 else a[..., :3]


def rgb_target(target, dtype=None):
    """The RGB channels of `target` (an (H, W, C >= 3) array or a `Target`), as `dtype`."""
    if isinstance(target, Target):
        noise = target.noise
        return Target(image=jnp.asarray(target.image, dtype)[..., :3], mask=_rgb(target.mask),
                      noise=None if noise is None else jnp.asarray(_rgb(noise), dtype),
                      censored=_rgb(target.censored))
    return jnp.asarray(target, dtype)[..., :3]


def fit_scene(scene, target, free, *, progress=True, max_steps: int = 100,
              coarse_to_fine=None) -> FitResult:
    """`diffshade.fit(scene, target, free=...)` on the RGB channels: fit the leaves `free(scene)`
    selects so that `render(scene)[..., :3]` matches `target` (an (H, W, 3+) array or a
    `diffshade.Target`); returns the `FitResult` (`.params` is the fitted Scene, `.stderr` its
    standard errors, `.explained` whether the model explains a target of known noise).
    Free geometry or camera leaves re-rasterize at every evaluation (fit's own slot capacity);
    `coarse_to_fine` as in `fit`."""
    target = rgb_target(target, scene.objects[0].material.diffuse.dtype)
    return fit(scene, target, free=free, progress=progress, max_steps=max_steps,
               coarse_to_fine=coarse_to_fine)
