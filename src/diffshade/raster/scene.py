"""Scenes: geometry, lights, material, camera and render options in one pytree.

`Scene` is what `render(scene)`, `fit(scene, target, free=...)`, the scene files
(`save_scene` / `load_scene`) and the `diffshade` command share. It is an equinox Module: the
float fields of its lights, material, global ambient and background (and of the geometry and
camera) are differentiable leaves; the options are static (they select compiled code).

Geometry is either

* a `Mesh` (object space, moved to eye space by `camera.model_view`, rasterized with
  `camera.projection` at `camera.width x camera.height`), or
* a `GBuffer` (per-pixel eye-space points and normals, e.g. `sphere_gbuffer`): shaded directly,
  no rasterization; the camera is optional (only needed with `lights_in="world"`).

Coverage. Rasterization (which triangle covers which pixel) is piecewise constant in every
parameter. `rasterize_scene(scene)` computes it once; `render(scene, fragments=frags)` then only
shades, which is what a fit does when no free leaf changes coverage (lights, materials,
background, global ambient): see `changes_coverage`. A fit of geometry or camera leaves
rasterizes at every evaluation, `rasterize_scene(scene, capacity=..., on_overflow="flag")`
with a slot capacity counted from its start (`diffshade.fitting.scene_problem`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._validate import check_values, nested_checks_done
from ..geometry.mesh import Mesh
from ..shading.lighting import as_light_list, shade
from ..shading.lights import Light
from ..shading.materials import Material
from .camera import Camera
from .gbuffer import GBuffer
from .rasterizer import Fragments, rasterize
from .renderer import (
    RenderOptions,
    check_background,
    check_global_ambient,
    lights_to_eye,
    shade_fragments,
)

__all__ = ["Scene", "render_scene", "rasterize_scene", "changes_coverage"]


def _as_array(x, dtype=None):
    return jnp.asarray(x, dtype=dtype) if isinstance(x, np.ndarray) else x


class Scene(eqx.Module):
    """Everything needed to render one image.

    Args:
        geometry: a `Mesh` or a `GBuffer`.
        lights: a light or a sequence of lights (stored as a tuple; `scene.lights[0]`).
        material: the front `Material`.
        camera: a `Camera` (required for a mesh; optional for a G-buffer).
        back_material: material of back faces when `two_sided` (default: `material`).
        global_ambient: RGB (3,) or scalar ambient light (OpenGL's default 0.2).
        background: RGBA (4,) of empty pixels (OpenGL's default clear colour 0).
        options: a `RenderOptions`; or give its fields as keywords: `shading` ("gouraud",
            OpenGL's default GL_SMOOTH; "flat"; "phong"; "phong_varyings" with
            `normalize_varyings`), `model` ("blinn" | "phong"),
            `lights_in` ("eye" | "world"), `local_viewer`, `two_sided`, `clamp_vertex_colors`,
            `flat_rule`, `cull_backfaces`, `clamp`.

    Fields are read as `scene.material.diffuse`, `scene.lights[0].position`,
    `scene.options.shading`; change them with `eqx.tree_at` or `scene.replace(...)`.
    """

    geometry: Mesh | GBuffer
    lights: tuple[Light, ...]
    material: Material
    camera: Camera | None
    back_material: Material | None
    global_ambient: Float[Array, "3"]
    background: Float[Array, "4"]
    options: RenderOptions = eqx.field(static=True)

    # parameter domains of the scene's own float fields (see diffshade.fitting)
    domains: ClassVar[dict[str, str]] = {"global_ambient": "nonnegative",
                                         "background": "unit_interval"}

    def __init__(self, geometry: Mesh | GBuffer, lights: Light | Sequence[Light],
                 material: Material, camera: Camera | None = None, *,
                 back_material: Material | None = None,
                 global_ambient: Float[Array, "3"] | float = 0.2,
                 background: Float[Array, "4"] | Sequence[float] = (0.0, 0.0, 0.0, 0.0),
                 options: RenderOptions | None = None, **option_kwargs):
        if not isinstance(geometry, Mesh | GBuffer):
            raise TypeError(f"`geometry` must be a diffshade Mesh or GBuffer, got "
                            f"{type(geometry).__name__}")
        if not isinstance(material, Material):
            raise TypeError(f"`material` must be a diffshade Material, got "
                            f"{type(material).__name__}")
        if back_material is not None and not isinstance(back_material, Material):
            raise TypeError(f"`back_material` must be a Material or None, got "
                            f"{type(back_material).__name__}")
        if camera is not None and not isinstance(camera, Camera):
            raise TypeError(f"`camera` must be a diffshade Camera or None, got "
                            f"{type(camera).__name__}")
        if isinstance(geometry, Mesh) and camera is None:
            raise ValueError("`camera` is required when `geometry` is a Mesh "
                             "(e.g. Camera.look_at(eye=(0, 0, 3)))")
        opts = RenderOptions.build(options, option_kwargs)
        if isinstance(geometry, GBuffer) and opts.shading == "phong_varyings":
            raise ValueError("shading='phong_varyings' interpolates per-vertex vectors and needs a "
                             "Mesh; a GBuffer is lit exactly per pixel (use the default shading)")
        if isinstance(geometry, GBuffer) and opts.lights_in == "world" and camera is None:
            raise ValueError("`lights_in='world'` with a GBuffer needs a `camera` whose "
                             "model_view maps the lights to eye space")
        self.geometry = geometry
        self.lights = tuple(as_light_list(lights))
        self.material = material
        self.camera = camera
        self.back_material = back_material
        dtype = material.diffuse.dtype
        self.global_ambient = _as_array(check_global_ambient(global_ambient), dtype)
        self.background = _as_array(check_background(background), dtype)
        self.options = opts

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the rendered image."""
        if isinstance(self.geometry, GBuffer):
            return tuple(self.geometry.mask.shape)
        return (self.camera.height, self.camera.width)

    def replace(self, **changes) -> Scene:
        """A copy with some constructor arguments changed, e.g. `scene.replace(shading="phong")`
        or `scene.replace(material=m)` (option names and field names both work)."""
        kw = dict(geometry=self.geometry, lights=self.lights, material=self.material,
                  camera=self.camera, back_material=self.back_material,
                  global_ambient=self.global_ambient, background=self.background,
                  options=self.options)
        option_names = set(self.options.to_dict())
        overrides = {k: changes.pop(k) for k in list(changes) if k in option_names}
        unknown = sorted(set(changes) - set(kw))
        if unknown:
            raise TypeError(f"Scene.replace: unknown argument(s) {unknown}")
        kw.update(changes)
        return Scene(**kw, **overrides)


def rasterize_scene(scene: Scene, *, capacity: int | None = None, chunk: int | None = None,
                    on_overflow: str = "raise") -> Fragments:
    """Coverage of a mesh scene (`rasterize` with its camera and `cull_backfaces`).

    `capacity` (chunk slots), `chunk` (tile side) and `on_overflow` are passed to `rasterize`:
    they matter when the geometry or the camera is traced (e.g. inside a fit that moves them),
    where the slots cannot be counted first; size `capacity` with
    `diffshade.count_chunks` on a concrete scene.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    if not isinstance(scene.geometry, Mesh):
        raise TypeError("`rasterize_scene` needs a mesh scene; a GBuffer scene has no "
                        "rasterization")
    # the leaves coverage depends on, named by their scene paths (skipped inside `render`)
    check_values(("geometry", scene.geometry), ("camera", scene.camera))
    cam = scene.camera
    return rasterize(scene.geometry, model_view=cam.model_view, projection=cam.projection,
                     width=cam.width, height=cam.height,
                     cull_backfaces=scene.options.cull_backfaces, capacity=capacity, chunk=chunk,
                     on_overflow=on_overflow)


def _shade_gbuffer(scene: Scene) -> Float[Array, "H W 4"]:
    g = scene.geometry
    opts = scene.options
    lights = list(scene.lights)
    if opts.lights_in == "world":
        lights = lights_to_eye(lights, scene.camera.model_view)
    mat = scene.material
    rgb = shade(g.points, g.normals, lights, mat, model=opts.model,
                global_ambient=scene.global_ambient, local_viewer=opts.local_viewer,
                two_sided=opts.two_sided, back_material=scene.back_material)
    dt = rgb.dtype
    alpha = jnp.asarray(mat.alpha, dt)
    bg = scene.background.astype(dt)
    rgb = alpha * rgb + (1.0 - alpha) * bg[:3]
    a = jnp.broadcast_to(alpha + (1.0 - alpha) * bg[3], rgb.shape[:-1] + (1,))
    rgba = jnp.where(g.mask[..., None], jnp.concatenate([rgb, a], -1), bg)
    return jnp.clip(rgba, 0.0, 1.0) if opts.clamp else rgba


def render_scene(scene: Scene, *, fragments: Fragments | None = None,
                 **option_kwargs) -> Float[Array, "H W 4"]:
    """`render(scene)`: (H, W, 4) linear RGBA, row 0 at the top (see `diffshade.render`).

    `fragments` (from `rasterize_scene`) skips the rasterization; keyword options override the
    scene's own for this call.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    check_values(("", scene))       # every leaf, named by its path; skipped inside `render`
    if option_kwargs:
        scene = scene.replace(**option_kwargs)
    if isinstance(scene.geometry, GBuffer) and fragments is not None:
        raise TypeError("`fragments` applies to mesh scenes; a GBuffer scene is shaded "
                        "directly")
    with nested_checks_done():      # the scene's leaves are checked above
        if isinstance(scene.geometry, GBuffer):
            return _shade_gbuffer(scene)
        if fragments is None:
            fragments = rasterize_scene(scene)
        return shade_fragments(fragments, scene.geometry, list(scene.lights), scene.material,
                               model_view=scene.camera.model_view, background=scene.background,
                               global_ambient=scene.global_ambient,
                               back_material=scene.back_material, options=scene.options)


def changes_coverage(scene: Scene, free) -> bool:
    """True when a leaf selected by `free` (a function scene -> leaf or tuple of leaves, as in
    `fit`) lies in the geometry or the camera, i.e. can move silhouettes."""
    picked = free(scene)
    picked = picked if isinstance(picked, tuple | list) else (picked,)
    ids = {id(x) for x in jax.tree_util.tree_leaves(picked)}
    if not ids:
        return False
    return any(id(x) in ids for x in jax.tree_util.tree_leaves((scene.geometry, scene.camera)))
