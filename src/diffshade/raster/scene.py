"""Scenes: geometry, lights, material, camera and render options in one pytree.

`Scene` is what `render(scene)`, `fit(scene, target, free=...)`, the scene files
(`save_scene` / `load_scene`) and the `diffshade` command share. It is an equinox Module: the
float fields of its lights, material, global ambient and background (and of the geometry and
camera) are differentiable leaves; the options are static (they select compiled code).

A scene holds one or more `Object`s (`scene.objects`: geometry, material, pose), rasterized
together with one z-buffer (`diffshade.raster.objects`). The geometry of an object is either

* a `Mesh` (object space, posed in the world by the object's `Transform`, moved to eye space
  by `camera.view_matrix`, rasterized with
  `camera.projection` at `camera.width x camera.height`), or
* a `GBuffer` (per-pixel eye-space points and normals, e.g. `sphere_gbuffer`): shaded directly,
  no rasterization; the camera is optional (only needed with `lights_in="world"`); only as
  the one object of a scene.

Coverage. Rasterization (which triangle covers which pixel) is piecewise constant in every
parameter. `rasterize_scene(scene)` computes it once; `render(scene, fragments=frags)` then only
shades, which is what a fit does when no free leaf changes coverage (lights, materials,
background, global ambient): see `changes_coverage`. A fit of geometry, pose or camera leaves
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

from .._validate import check_values, is_concrete, nested_checks_done
from ..geometry.mesh import Mesh, as_geometry
from ..geometry.pose import Transform
from ..shading.lighting import as_light_list, shade
from ..shading.lights import Light
from ..shading.materials import Material
from .camera import Camera
from .gbuffer import GBuffer
from .objects import Object, as_objects, object_meshes, scene_mesh, shade_objects
from .rasterizer import Fragments, rasterize
from .renderer import (
    RenderOptions,
    antialias_edges,
    check_background,
    check_global_ambient,
    lights_to_eye,
)

__all__ = ["Scene", "Object", "render_scene", "rasterize_scene", "changes_coverage",
           "scene_mesh", "check_free_camera"]


def _as_array(x, dtype=None):
    return jnp.asarray(x, dtype=dtype) if isinstance(x, np.ndarray) else x


class Scene(eqx.Module):
    """Everything needed to render one image.

    Two forms:

    * one object: `Scene(geometry, lights, material, camera, *, transform=None,
      back_material=None, ...)`;
    * several objects: `Scene(objects, lights, camera=camera, ...)` with `objects` a sequence
      of `Object(geometry, material, *, transform=None, back_material=None)` (an `Object`
      alone is a one-object scene), rasterized together with one z-buffer, each pixel shaded
      with its own object's material (see `diffshade.raster.objects`).

    Args:
        geometry: a `Mesh` or a `GBuffer` (one-object form); a `marching_cubes_static` result
            (`Triangles` / `SparseTriangles`) is taken as `Mesh.from_triangles(geometry)`.
        lights: a light or a sequence of lights (stored as a tuple; `scene.lights[0]`).
        material: the front `Material` (one-object form).
        camera: a `Camera` (required for meshes; optional for a G-buffer).
        transform: the object's pose, a `Transform` (one-object form; default identity for a
            mesh, none for a G-buffer).
        back_material: material of back faces when `two_sided` (default: `material`).
        global_ambient: RGB (3,) or scalar ambient light (OpenGL's default 0.2).
        background: RGBA (4,) of empty pixels (OpenGL's default clear colour 0).
        options: a `RenderOptions`; or give its fields as keywords: `shading` ("gouraud",
            OpenGL's default GL_SMOOTH; "flat"; "phong"; "phong_varyings" with
            `normalize_varyings`), `model` ("blinn" | "phong"),
            `lights_in` ("eye" | "world"), `local_viewer`, `two_sided`, `clamp_vertex_colors`,
            `flat_rule`, `cull_backfaces`, `clamp`.

    The objects are stored in `scene.objects` (a tuple, in both forms): a pose leaf is
    `scene.objects[i].transform.translation`. A one-object scene also reads as before:
    `scene.geometry`, `scene.material`, `scene.back_material`, `scene.transform` are its
    object's, and its leaves are named without the `objects[0].` prefix in messages and fit
    reports (`material.diffuse`, `transform.rotation`). Fields are read as
    `scene.lights[0].position`, `scene.options.shading`; change them with `eqx.tree_at` or
    `scene.replace(...)`.
    """

    objects: tuple[Object, ...]
    lights: tuple[Light, ...]
    camera: Camera | None
    global_ambient: Float[Array, "3"]
    background: Float[Array, "4"]
    options: RenderOptions = eqx.field(static=True)

    # parameter domains of the scene's own float fields (see diffshade.fitting)
    domains: ClassVar[dict[str, str]] = {"global_ambient": "nonnegative",
                                         "background": "unit_interval"}

    def __init__(self, geometry=None, lights: Light | Sequence[Light] | None = None,
                 material: Material | None = None, camera: Camera | None = None, *,
                 transform: Transform | None = None,
                 back_material: Material | None = None,
                 global_ambient: Float[Array, "3"] | float = 0.2,
                 background: Float[Array, "4"] | Sequence[float] = (0.0, 0.0, 0.0, 0.0),
                 options: RenderOptions | None = None, objects=None, **option_kwargs):
        if objects is not None:         # Scene(objects=[...], lights=..., camera=...)
            if geometry is not None:
                raise TypeError("give `objects` or a `geometry`, not both")
            geometry = objects
        geometry = as_geometry(geometry)    # a marching_cubes_static result: Mesh.from_triangles
        if lights is None:
            raise TypeError("`lights` is required (a light or a non-empty sequence of lights; "
                            "an emission-only scene can take any light)")
        if isinstance(geometry, Mesh | GBuffer):
            if not isinstance(material, Material):
                raise TypeError(f"`material` must be a diffshade Material, got "
                                f"{type(material).__name__}")
            objs = (Object(geometry, material, transform=transform,
                           back_material=back_material),)
        elif isinstance(geometry, Object | Sequence) and not isinstance(geometry, str):
            if isinstance(material, Camera) and camera is None:
                material, camera = None, material       # Scene(objects, lights, camera)
            for name, v in (("material", material), ("transform", transform),
                            ("back_material", back_material)):
                if v is not None:
                    raise TypeError(f"`{name}` belongs to each Object in the objects form "
                                    f"(Object(geometry, material, transform=..., "
                                    f"back_material=...))")
            objs = as_objects(geometry)
        else:
            raise TypeError(f"`geometry` must be a diffshade Mesh or GBuffer (or the objects "
                            f"form: a sequence of Objects), got {type(geometry).__name__}")
        if camera is not None and not isinstance(camera, Camera):
            raise TypeError(f"`camera` must be a diffshade Camera or None, got "
                            f"{type(camera).__name__}")
        gbuffer = isinstance(objs[0].geometry, GBuffer)
        if not gbuffer and camera is None:
            raise ValueError("`camera` is required when `geometry` is a Mesh "
                             "(e.g. Camera.look_at(eye=(0, 0, 3)))")
        opts = RenderOptions.build(options, option_kwargs)
        if gbuffer and opts.shading == "phong_varyings":
            raise ValueError("shading='phong_varyings' interpolates per-vertex vectors and needs a "
                             "Mesh; a GBuffer is lit exactly per pixel (use the default shading)")
        if gbuffer and opts.antialias:
            raise ValueError("`antialias=True` blends the edges of rasterized triangles and needs "
                             "a Mesh; a GBuffer has no edges")
        if gbuffer and opts.lights_in == "world" and camera is None:
            raise ValueError("`lights_in='world'` with a GBuffer needs a `camera` whose "
                             "model_view maps the lights to eye space")
        self.objects = objs
        self.lights = tuple(as_light_list(lights))
        self.camera = camera
        dtype = objs[0].material.diffuse.dtype
        self.global_ambient = _as_array(check_global_ambient(global_ambient), dtype)
        self.background = _as_array(check_background(background), dtype)
        self.options = opts

    # -- the one-object form's names ------------------------------------------------------

    def _single(self, name: str):
        if len(self.objects) != 1:
            raise AttributeError(f"a scene of {len(self.objects)} objects has no single "
                                 f"`{name}`: use scene.objects[i].{name}")
        return getattr(self.objects[0], name)

    @property
    def geometry(self) -> Mesh | GBuffer:
        """The geometry of a one-object scene (`scene.objects[0].geometry`)."""
        return self._single("geometry")

    @property
    def material(self) -> Material:
        """The material of a one-object scene (`scene.objects[0].material`)."""
        return self._single("material")

    @property
    def back_material(self) -> Material | None:
        """The back material of a one-object scene (`scene.objects[0].back_material`)."""
        return self._single("back_material")

    @property
    def transform(self) -> Transform | None:
        """The pose of a one-object scene (`scene.objects[0].transform`)."""
        return self._single("transform")

    @property
    def has_gbuffer(self) -> bool:
        """True for a G-buffer scene (shaded directly, no rasterization)."""
        return isinstance(self.objects[0].geometry, GBuffer)

    def _display_path(self, path):
        """Key path as shown to users: a one-object scene's `objects[0].` is dropped
        (`material.diffuse`), as in the one-object form's names."""
        if (len(self.objects) == 1 and len(path) >= 2
                and getattr(path[0], "name", None) == "objects"
                and getattr(path[1], "idx", None) == 0):
            return path[2:]
        return path

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the rendered image."""
        if self.has_gbuffer:
            return tuple(self.objects[0].geometry.mask.shape)
        return (self.camera.height, self.camera.width)

    def replace(self, **changes) -> Scene:
        """A copy with some constructor arguments changed, e.g. `scene.replace(shading="phong")`
        or `scene.replace(material=m)` (option names and field names both work; `geometry`,
        `material`, `transform` and `back_material` in a one-object scene, `objects` in
        either)."""
        kw = dict(lights=self.lights, camera=self.camera, global_ambient=self.global_ambient,
                  background=self.background, options=self.options)
        option_names = set(self.options.to_dict())
        overrides = {k: changes.pop(k) for k in list(changes) if k in option_names}
        single = ("geometry", "material", "transform", "back_material")
        allowed = set(kw) | {"objects"} | (set(single) if len(self.objects) == 1 else set())
        unknown = sorted(set(changes) - allowed)
        if unknown:
            raise TypeError(f"Scene.replace: unknown argument(s) {unknown}")
        objects = changes.pop("objects", self.objects)
        parts = {k: changes.pop(k) for k in single if k in changes}
        if parts:
            o = objects[0] if isinstance(objects, Sequence) else objects
            merged = {k: getattr(o, k) for k in single} | parts
            if isinstance(merged["geometry"], GBuffer) and "transform" not in parts:
                merged["transform"] = None
            objects = (Object(merged["geometry"], merged["material"],
                              transform=merged["transform"],
                              back_material=merged["back_material"]),)
        kw.update(changes)
        lights = kw.pop("lights")
        return Scene(objects, lights, **kw, **overrides)


def _coverage_roots(scene: Scene):
    """(root name, tree) of the leaves coverage depends on, named as the scene names them."""
    if len(scene.objects) == 1:
        o = scene.objects[0]
        return (("geometry", o.geometry), ("transform", o.transform), ("camera", scene.camera))
    return (("objects", tuple((o.geometry, o.transform) for o in scene.objects)),
            ("camera", scene.camera))


def rasterize_scene(scene: Scene, *, capacity: int | None = None, chunk: int | None = None,
                    on_overflow: str = "raise") -> Fragments:
    """Coverage of a mesh scene: `rasterize` of `scene_mesh(scene)` (every object posed by
    its transform, one z-buffer) with the camera's view matrix and `cull_backfaces`.

    `capacity` (chunk slots), `chunk` (tile side) and `on_overflow` are passed to `rasterize`:
    they matter when the geometry, a transform or the camera is traced (e.g. inside a fit that
    moves them), where the slots cannot be counted first; size `capacity` with
    `diffshade.count_chunks` on a concrete scene. `triangle_id` indexes the faces of
    `scene_mesh(scene)[0]`.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    if scene.has_gbuffer:
        raise TypeError("`rasterize_scene` needs a mesh scene; a GBuffer scene has no "
                        "rasterization")
    # the leaves coverage depends on, named by their scene paths (skipped inside `render`)
    check_values(*_coverage_roots(scene))
    cam = scene.camera
    mesh, _ = scene_mesh(scene)
    with nested_checks_done():
        return rasterize(mesh, model_view=cam.view_matrix, projection=cam.projection,
                         width=cam.width, height=cam.height,
                         cull_backfaces=scene.options.cull_backfaces, capacity=capacity,
                         chunk=chunk, on_overflow=on_overflow)


def _shade_gbuffer(scene: Scene) -> Float[Array, "H W 4"]:
    g = scene.geometry
    opts = scene.options
    lights = list(scene.lights)
    if opts.lights_in == "world":
        lights = lights_to_eye(lights, scene.camera.view_matrix)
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
    scene's own for this call. Several objects: each pixel is shaded with its own object's
    material (`diffshade.raster.objects.shade_objects`).
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    check_values(("", scene))       # every leaf, named by its path; skipped inside `render`
    if option_kwargs:
        scene = scene.replace(**option_kwargs)
    if scene.has_gbuffer and fragments is not None:
        raise TypeError("`fragments` applies to mesh scenes; a GBuffer scene is shaded "
                        "directly")
    with nested_checks_done():      # the scene's leaves are checked above
        if scene.has_gbuffer:
            return _shade_gbuffer(scene)
        meshes = object_meshes(scene)
        if fragments is None:
            fragments = rasterize_scene(scene)
        rgba = shade_objects(fragments, scene, lights=list(scene.lights),
                             model_view=scene.camera.view_matrix, options=scene.options,
                             meshes=meshes)
        if scene.options.antialias:
            cam = scene.camera
            rgba = antialias_edges(rgba, fragments, scene_mesh(scene)[0], cam.view_matrix,
                                   cam.projection, cam.width, cam.height)
        return rgba


def _picked_ids(scene: Scene, free) -> set[int]:
    picked = free(scene)
    picked = picked if isinstance(picked, tuple | list) else (picked,)
    return {id(x) for x in jax.tree_util.tree_leaves(picked)}


def changes_coverage(scene: Scene, free) -> bool:
    """True when a leaf selected by `free` (a function scene -> leaf or tuple of leaves, as in
    `fit`) lies in an object's geometry or transform or in the camera, i.e. can move
    silhouettes."""
    ids = _picked_ids(scene, free)
    if not ids:
        return False
    moving = (tuple((o.geometry, o.transform) for o in scene.objects), scene.camera)
    return any(id(x) in ids for x in jax.tree_util.tree_leaves(moving))


def check_free_camera(scene: Scene, free) -> None:
    """ValueError when a fit would vary a look-at camera's `model_view` (its view is derived
    from `eye`, `target`, `up`: free those), or starts from one whose `model_view` was
    replaced (that camera renders with look_at(eye, target, up) under a trace)."""
    cam = scene.camera
    if cam is None or cam.eye is None:
        return
    ids = _picked_ids(scene, free)
    if any(id(x) in ids for x in jax.tree_util.tree_leaves(cam.model_view)):
        raise ValueError("`camera.model_view` of a look-at camera is derived from its `eye`, "
                         "`target` and `up`: free those (e.g. lambda s: s.camera.eye), or "
                         "build the camera from matrices (ds.Camera(model_view=..., "
                         "projection=...))")
    vecs = (cam.eye, cam.target, cam.up, cam.model_view)
    if not all(is_concrete(x) for x in vecs) or not np.isfinite(np.asarray(cam.model_view)).all():
        return                          # a NaN or inf matrix: the value checks name it
    if cam.view_matrix is cam.model_view:
        from ..geometry import transforms as T

        derived = np.asarray(T.look_at(cam.eye, cam.target, cam.up))
        if not np.allclose(derived, np.asarray(cam.model_view), rtol=1e-5, atol=1e-6):
            raise ValueError("`camera.model_view` was replaced on a look-at camera (it no "
                             "longer equals look_at(eye, target, up)): move the camera through "
                             "`eye`, `target` and `up`, or build it from matrices "
                             "(ds.Camera(model_view=..., projection=...))")
