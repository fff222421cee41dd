"""`fit(scene, target, free=...)`: the glue between a `Scene` and the least-squares core.

The render function of a scene fit is `render(scene, fragments=frags)[..., :C]`, where C is the
target's channel count (3 for RGB, 4 for RGBA). When no free leaf can move a silhouette
(`changes_coverage`: lights, materials, global ambient, background), the scene is rasterized
once, here, and only shading runs inside the solve; otherwise every residual evaluation
rasterizes (coverage is piecewise constant: the fit then sees only the shading's gradients).
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ..raster import scene as scene_module
from ..raster.gbuffer import GBuffer
from ..raster.scene import Scene

__all__ = ["SceneRender", "UserRender", "scene_render_fn"]


class SceneRender(eqx.Module):
    """params (a Scene), fragments or None -> (H, W, channels) image. Hashable (static fields
    only), so that compiled solves are reused across fits."""

    channels: int = eqx.field(static=True)

    def __call__(self, scene, fragments):
        img = scene_module.render_scene(scene, fragments=fragments)
        return img[..., : self.channels]


class UserRender(eqx.Module):
    """A user's `render_fn(params)` in the (params, extra) form of the core."""

    fn: object = eqx.field(static=True)

    def __call__(self, params, extra):
        del extra
        return self.fn(params)


def scene_render_fn(scene: Scene, target, free):
    """(render_fn, extra, rasterized_once) for a scene fit against `target` (H, W, 3 or 4)."""
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    shape = np.shape(target)
    if len(shape) != 3 or shape[-1] not in (3, 4):
        raise ValueError(f"`target` of a scene fit must be RGB (H, W, 3) or RGBA (H, W, 4), got "
                         f"shape {shape}")
    h, w = scene.size
    if shape[:2] != (h, w):
        raise ValueError(f"`target` is {shape[0]}x{shape[1]} but the scene renders {h}x{w}")
    render_fn = SceneRender(int(shape[-1]))
    if isinstance(scene.geometry, GBuffer):
        return render_fn, None, False
    try:
        moves = scene_module.changes_coverage(scene, free)
    except Exception as err:
        raise ValueError(f"`free` must select leaves of the scene, e.g. lambda s: "
                         f"(s.material.diffuse, s.lights[0].position): {err}") from err
    if moves:
        return render_fn, None, False
    return render_fn, scene_module.rasterize_scene(scene), True
