"""Light sources of the classic (OpenGL 2.1 fixed-function) lighting model.

Every light carries three RGB intensities, `ambient` (Ia), `diffuse` (Id) and `specular` (Is): nine
coefficients per light. Positional lights (point and spot) also carry the distance attenuation
`(kc, kl, kq)` of `1 / (kc + kl d + kq d^2)`.

Conventions (as OpenGL): positions and directions are in eye space unless a call says otherwise
(right-handed, camera at the origin looking down -z). A directional light's `direction` points
*towards* the light, as the homogeneous position (x, y, z, 0) does. A spotlight's `direction` points
from the light into the scene, its `cutoff` is the cone's half-angle in degrees (0..90, or exactly 180
meaning "no cone") and its `exponent` shapes the falloff `max(-l.s, 0)^exponent` inside the cone.

Lights are `equinox.Module`s: pytrees whose float fields are the differentiable leaves. Fields may
carry leading batch axes (e.g. `position` of shape (k, 3)), in which case one object stands for k
lights of that type; a scalar colour broadcasts to grey. Values are validated on construction when
they are concrete (inside `jit`/`vmap` only shapes are checked). A value set otherwise
(`eqx.tree_at`, `Scene.replace`) is checked by the eager calls that use it (`shade`, `render`,
`shade_fragments`, `fit`): every leaf finite and in the domain declared in `domains` below.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._validate import check_finite, is_concrete, rgb, scalar, vector3

__all__ = ["Light", "PointLight", "DirectionalLight", "SpotLight", "from_homogeneous"]


def _attenuation(x, name="attenuation"):
    att = vector3(x, name)
    if is_concrete(att):
        a = np.asarray(att)
        if np.any(a < 0):
            raise ValueError(f"`{name}` (kc, kl, kq) must all be >= 0, got {a!r}")
        if np.any(a.sum(-1) <= 0):
            raise ValueError(f"`{name}` (kc, kl, kq) must not all be 0, got {a!r}")
    return att


def _nonzero_direction(x, name):
    d = vector3(x, name)
    if is_concrete(d) and np.any(np.sum(np.asarray(d) ** 2, axis=-1) == 0):
        raise ValueError(f"`{name}` must be a non-zero vector, got {np.asarray(d)!r}")
    return d


class Light(eqx.Module):
    """Base class of all lights: three RGB intensities (nine coefficients)."""

    ambient: Float[Array, "*batch 3"]
    diffuse: Float[Array, "*batch 3"]
    specular: Float[Array, "*batch 3"]

    # Parameter domains, used by `fit` to map to unconstrained variables and back.
    domains: ClassVar[dict[str, str]] = {
        "ambient": "nonnegative",
        "diffuse": "nonnegative",
        "specular": "nonnegative",
    }

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Broadcast leading shape of all fields: how many lights this object stands for."""
        shapes = []
        for name, value in vars(self).items():
            if isinstance(value, jnp.ndarray):
                core = 1 if self._core_ndim(name) else 0
                shapes.append(value.shape[: value.ndim - core])
        return tuple(np.broadcast_shapes(*shapes)) if shapes else ()

    @staticmethod
    def _core_ndim(name: str) -> int:
        return 0 if name in ("cutoff", "exponent", "softness") else 1


class PointLight(Light):
    """A positional light radiating equally in all directions.

    Args:
        position: (*batch, 3) light position (eye space unless the call says world space).
        ambient, diffuse, specular: RGB intensities (*batch, 3) or scalars (grey), all >= 0.
        attenuation: (kc, kl, kq) >= 0, not all zero; the factor is 1 / (kc + kl d + kq d^2).
    """

    position: Float[Array, "*batch 3"]
    attenuation: Float[Array, "*batch 3"]

    domains: ClassVar[dict[str, str]] = {
        **Light.domains,
        "position": "real",
        "attenuation": "attenuation",
    }

    def __init__(self, position=(0.0, 0.0, 1.0), ambient=0.0, diffuse=1.0, specular=1.0,
                 attenuation=(1.0, 0.0, 0.0)):
        self.position = vector3(position, "position")
        self.ambient = rgb(ambient, "ambient")
        self.diffuse = rgb(diffuse, "diffuse")
        self.specular = rgb(specular, "specular")
        self.attenuation = _attenuation(attenuation)


class DirectionalLight(Light):
    """A light at infinity (homogeneous w = 0); no attenuation.

    Args:
        direction: (*batch, 3) non-zero vector pointing *towards* the light (normalized when used).
        ambient, diffuse, specular: RGB intensities (*batch, 3) or scalars (grey), all >= 0.
    """

    direction: Float[Array, "*batch 3"]

    domains: ClassVar[dict[str, str]] = {**Light.domains, "direction": "unit_vector"}

    def __init__(self, direction=(0.0, 0.0, 1.0), ambient=0.0, diffuse=1.0, specular=1.0):
        self.direction = _nonzero_direction(direction, "direction")
        self.ambient = rgb(ambient, "ambient")
        self.diffuse = rgb(diffuse, "diffuse")
        self.specular = rgb(specular, "specular")


class SpotLight(Light):
    """A positional light restricted to a cone, with OpenGL's cutoff and exponent.

    The spot factor is `max(-l.s, 0)^exponent` inside the cone (angle between -l and s at most
    `cutoff`) and 0 outside, where l is the unit vector from the surface to the light and s the
    normalized `direction`. `softness = 0` is OpenGL's hard edge, whose gradient with respect to
    `cutoff` is zero almost everywhere; `softness > 0` replaces the step by a smoothstep over the
    angular band [cutoff - softness/2, cutoff + softness/2] (degrees; the smoothstep runs in
    cos(angle), so its midpoint lies within a fraction of a degree of the cutoff), so that fitting
    can move the cutoff.

    Args:
        position: (*batch, 3) light position.
        direction: (*batch, 3) non-zero axis of the cone, from the light into the scene.
        cutoff: cone half-angle in degrees, in [0, 90], or exactly 180 for no cone (OpenGL).
        exponent: falloff exponent >= 0 (OpenGL's GL_SPOT_EXPONENT).
        ambient, diffuse, specular: RGB intensities (*batch, 3) or scalars, all >= 0.
        attenuation: (kc, kl, kq) as for `PointLight`; it scales the ambient term too (OpenGL).
        softness: width in degrees of the smooth edge, >= 0 (0 = hard edge).
    """

    position: Float[Array, "*batch 3"]
    direction: Float[Array, "*batch 3"]
    cutoff: Float[Array, "*batch"]
    exponent: Float[Array, "*batch"]
    attenuation: Float[Array, "*batch 3"]
    softness: Float[Array, "*batch"]

    domains: ClassVar[dict[str, str]] = {
        **Light.domains,
        "position": "real",
        "direction": "unit_vector",
        "cutoff": "cutoff",
        "exponent": "nonnegative",
        "attenuation": "attenuation",
        "softness": "nonnegative",
    }

    def __init__(self, position=(0.0, 0.0, 1.0), direction=(0.0, 0.0, -1.0), cutoff=180.0,
                 exponent=0.0, ambient=0.0, diffuse=1.0, specular=1.0,
                 attenuation=(1.0, 0.0, 0.0), softness=0.0):
        self.position = vector3(position, "position")
        self.direction = _nonzero_direction(direction, "direction")
        self.cutoff = scalar(cutoff, "cutoff")
        if is_concrete(self.cutoff):
            c = np.asarray(self.cutoff)
            if np.any(((c < 0) | (c > 90)) & (c != 180)):
                raise ValueError(
                    f"`cutoff` must be in [0, 90] degrees or exactly 180 (no cone), got {c!r}"
                )
        self.exponent = scalar(exponent, "exponent")
        if is_concrete(self.exponent) and np.any(np.asarray(self.exponent) < 0):
            raise ValueError(f"`exponent` must be >= 0, got {np.asarray(self.exponent)!r}")
        self.ambient = rgb(ambient, "ambient")
        self.diffuse = rgb(diffuse, "diffuse")
        self.specular = rgb(specular, "specular")
        self.attenuation = _attenuation(attenuation)
        self.softness = scalar(softness, "softness")
        if is_concrete(self.softness) and np.any(np.asarray(self.softness) < 0):
            raise ValueError(f"`softness` must be >= 0 degrees, got {np.asarray(self.softness)!r}")


def from_homogeneous(position4, ambient=0.0, diffuse=1.0, specular=1.0,
                     attenuation=(1.0, 0.0, 0.0)) -> PointLight | DirectionalLight:
    """A light from an OpenGL homogeneous position (x, y, z, w), as `glLightfv(GL_POSITION)`.

    w = 0 gives a `DirectionalLight` towards (x, y, z) (attenuation is then ignored, as in
    OpenGL); otherwise a `PointLight` at (x, y, z) / w. `position4` must be concrete, shape (4,).
    """
    p = np.asarray(position4, dtype=float)
    if p.shape != (4,):
        raise ValueError(f"`position4` must have shape (4,), got shape {p.shape}")
    check_finite(p, "position4")
    if p[3] == 0:
        return DirectionalLight(direction=p[:3], ambient=ambient, diffuse=diffuse,
                                specular=specular)
    return PointLight(position=p[:3] / p[3], ambient=ambient, diffuse=diffuse, specular=specular,
                      attenuation=attenuation)
