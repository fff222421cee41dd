"""Surface materials of the classic lighting model.

A material has nine reflection coefficients, RGB `ambient` (ka), `diffuse` (kd) and `specular` (ks),
plus an RGB `emission`, the specular `shininess` exponent and an opacity `alpha`. Defaults are
OpenGL's (`glMaterial`): ka = 0.2, kd = 0.8, ks = 0, emission 0, shininess 0, alpha 1.

Values are checked on construction when concrete, and, however they were set (`eqx.tree_at`
too), by the eager `shade`, `render`, `shade_fragments` and `fit`: finite and in the domain
declared in `Material.domains` (colours >= 0, shininess >= 0, alpha in [0, 1]).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from .._validate import is_concrete, rgb, scalar

__all__ = ["Material"]


class Material(eqx.Module):
    """Reflection coefficients of a surface.

    Args:
        ambient, diffuse, specular: RGB reflectances (*batch, 3) or scalars (grey), all >= 0.
            Colours are linear and unclamped; values above 1 are allowed.
        emission: RGB emitted colour (*batch, 3) or scalar, >= 0.
        shininess: specular exponent >= 0 (*batch,) or scalar; 0 gives a constant specular term.
        alpha: opacity in [0, 1], returned as the alpha channel by `render`.
    """

    ambient: Float[Array, "*batch 3"]
    diffuse: Float[Array, "*batch 3"]
    specular: Float[Array, "*batch 3"]
    emission: Float[Array, "*batch 3"]
    shininess: Float[Array, "*batch"]
    alpha: Float[Array, "*batch"]

    domains: ClassVar[dict[str, str]] = {
        "ambient": "nonnegative",
        "diffuse": "nonnegative",
        "specular": "nonnegative",
        "emission": "nonnegative",
        "shininess": "positive",
        "alpha": "unit_interval",
    }

    def __init__(self, ambient=0.2, diffuse=0.8, specular=0.0, emission=0.0, shininess=0.0,
                 alpha=1.0):
        self.ambient = rgb(ambient, "ambient")
        self.diffuse = rgb(diffuse, "diffuse")
        self.specular = rgb(specular, "specular")
        self.emission = rgb(emission, "emission")
        self.shininess = scalar(shininess, "shininess")
        if is_concrete(self.shininess) and np.any(np.asarray(self.shininess) < 0):
            raise ValueError(f"`shininess` must be >= 0, got {np.asarray(self.shininess)!r}")
        self.alpha = scalar(alpha, "alpha")
        if is_concrete(self.alpha):
            a = np.asarray(self.alpha)
            if np.any((a < 0) | (a > 1)):
                raise ValueError(f"`alpha` must be in [0, 1], got {a!r}")
