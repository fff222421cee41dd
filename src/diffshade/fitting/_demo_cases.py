"""A small batched-fit problem, defined once for tests/test_sharding.py and
benchmarks/bench_scale.py (not part of the public API).

Both run it in subprocesses started with ``XLA_FLAGS=--xla_force_host_platform_device_count=8``
(the device count is fixed when jax starts), so the problem lives in the installed package: a
subprocess imports it with ``from diffshade.fitting import _demo_cases`` whatever its working
directory or ``sys.path``.

The problem: an analytic sphere G-buffer (``sphere_gbuffer(size, size)``, no rasterization) lit
by one point light with a local viewer; each of B targets is rendered with a random diffuse
colour kd in [0.1, 0.9]^3 and shininess s in [5, 40] (specular 0.5), and ``fit_batch`` recovers
(kd, s) from the shared start kd = 0.5, s = 15. The truths are known by construction. Arrays
are in JAX's default float dtype (float64 when ``jax_enable_x64`` is on).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..raster.gbuffer import GBuffer, sphere_gbuffer
from ..shading.lighting import shade
from ..shading.lights import PointLight
from ..shading.materials import Material

__all__ = ["BatchCase", "gbuffer_batch_case"]


@dataclass(frozen=True)
class BatchCase:
    """The problem's pieces, as ``fit_batch(case.render, case.p0, targets, free=case.free)``
    takes them.

    Attributes:
        gbuffer: the (size, size) sphere G-buffer.
        light: the point light (position (2, 2, 1), ambient 0.2, specular 1).
        render: ``render(params) -> (size, size, 3)`` RGB, zero outside the sphere; ``params``
            is ``([light], material)``.
        free: ``free(params) -> (material.diffuse, material.shininess)``, the fitted leaves.
        p0: the shared start ``([light], Material(diffuse=0.5, specular=0.5, shininess=15))``.
        render_jit: ``jax.jit(render)``, which renders the targets (one compilation for every
            draw; the eager `render` would compile some of its operations again on each call).
    """

    gbuffer: GBuffer
    light: PointLight
    render: Callable[[Any], jnp.ndarray]
    free: Callable[[Any], tuple]
    p0: tuple
    render_jit: Callable[[Any], jnp.ndarray]

    def targets(self, rng: np.random.Generator, batch: int):
        """Draw ``batch`` problems from ``rng`` and render them.

        Draws kd (batch, 3) from U[0.1, 0.9] and then s (batch,) from U[5, 40], in that order
        (callers that share one generator over several batches rely on it).

        Returns:
            ``(kd, s, targets)``: NumPy arrays (batch, 3), (batch,) and (batch, size, size, 3).
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"`rng` must be a numpy.random.Generator, got {type(rng).__name__}")
        if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"`batch` must be a positive integer, got {batch!r}")
        kd, s = rng.uniform(0.1, 0.9, (batch, 3)), rng.uniform(5, 40, batch)
        imgs = np.stack([np.asarray(self.render_jit(([self.light], Material(
            diffuse=kd[i], specular=0.5, shininess=s[i])))) for i in range(batch)])
        return kd, s, imgs


def gbuffer_batch_case(size: int) -> BatchCase:
    """The batched-fit problem on a ``size`` x ``size`` sphere G-buffer (centre (0, 0, -3),
    radius 1, 45° field of view); see the module docstring."""
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"`size` must be a positive integer, got {size!r}")
    g = sphere_gbuffer(int(size), int(size))
    light = PointLight(position=(2.0, 2.0, 1.0), ambient=0.2, specular=1.0)

    def render(params):
        lights, material = params
        rgb = shade(g.points, g.normals, lights, material, local_viewer=True)
        return jnp.where(g.mask[..., None], rgb, 0.0)

    def free(params):
        return (params[1].diffuse, params[1].shininess)

    p0 = ([light], Material(diffuse=0.5, specular=0.5, shininess=15.0))
    return BatchCase(gbuffer=g, light=light, render=render, free=free, p0=p0,
                     render_jit=jax.jit(render))
