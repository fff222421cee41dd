"""Objects: a geometry with its own material and pose, and scenes of several of them.

`Object(geometry, material, *, transform=None, back_material=None)` is one thing in a scene:
a `Mesh` in object space, posed in the world by its `Transform` (identity by default), lit with
its own material. A `Scene` holds a tuple of them (`scene.objects`). How a scene of several
objects is drawn:

* `scene_mesh(scene)` moves each object's mesh to world space by its transform (scale, then
  rotation, then translation, before the camera's view matrix) and concatenates them into one
  mesh, with `face_object`, the (m,) index of the object each face comes from (faces keep their
  order: object 0's first). That one mesh is rasterized with ONE z-buffer, so objects occlude
  each other as in OpenGL (the nearest fragment wins; ties are the rasterizer's, as for faces
  of one mesh).
* Each pixel is shaded with its own object's material and back material: the fragments are
  split by object (`face_object[triangle_id]`), each object's pixels shaded by
  `shade_fragments` with its own world-space mesh and material, and the results selected per
  pixel. Every pixel is therefore coloured exactly as a one-object scene of its object would
  colour it. Cost: one shading pass per object over the frame.

A `GBuffer` (eye-space points and normals, already posed) can only be the one object of a
one-object scene, and takes no transform.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..geometry.mesh import Mesh, as_geometry
from ..geometry.pose import Transform, _mesh, transform_mesh
from ..shading.lights import Light
from ..shading.materials import Material
from .gbuffer import GBuffer
from .rasterizer import Fragments
from .renderer import RenderOptions, shade_fragments

__all__ = ["Object", "scene_mesh", "object_meshes", "shade_objects"]


class Object(eqx.Module):
    """One object of a scene: geometry, material and pose.

    Args:
        geometry: a `Mesh` (object space: vertices (n, 3), faces (m, 3), optional normals
            (n, 3)) or, in a one-object scene only, a `GBuffer`.
        material: the front `Material`.
        transform: the pose, a `Transform`: object -> world, `translation + R(rotation) @
            (scale * p)` (scale, then rotation (a rotation vector in degrees), then
            translation, before the camera's view matrix); default: identity for a mesh; a
            G-buffer takes none, it is in eye space already.
        back_material: material of back faces when the scene is `two_sided` (default
            `material`).

    Read `obj.transform.translation`, `obj.material.diffuse`; as leaves of a scene:
    `scene.objects[i].transform.rotation` (e.g. in `fit`'s `free=`).
    """

    geometry: Mesh | GBuffer
    material: Material
    transform: Transform | None
    back_material: Material | None

    def __init__(self, geometry: Mesh | GBuffer, material: Material, *,
                 transform: Transform | None = None, back_material: Material | None = None):
        geometry = as_geometry(geometry)    # a marching_cubes_static result: Mesh.from_triangles
        if not isinstance(geometry, Mesh | GBuffer):
            raise TypeError(f"`geometry` must be a diffshade Mesh or GBuffer, got "
                            f"{type(geometry).__name__}")
        if not isinstance(material, Material):
            raise TypeError(f"`material` must be a diffshade Material, got "
                            f"{type(material).__name__}")
        if back_material is not None and not isinstance(back_material, Material):
            raise TypeError(f"`back_material` must be a Material or None, got "
                            f"{type(back_material).__name__}")
        if transform is not None and not isinstance(transform, Transform):
            raise TypeError(f"`transform` must be a diffshade Transform or None, got "
                            f"{type(transform).__name__}")
        if isinstance(geometry, GBuffer):
            if transform is not None:
                raise ValueError("`transform` applies to a Mesh; a GBuffer holds eye-space "
                                 "points and normals and takes no pose")
        elif transform is None:
            transform = Transform()
        self.geometry = geometry
        self.material = material
        self.transform = transform
        self.back_material = back_material


def as_objects(objects) -> tuple[Object, ...]:
    """A tuple of Objects from an Object or a sequence of them; TypeError otherwise."""
    if isinstance(objects, Object):
        return (objects,)
    if not isinstance(objects, Sequence) or isinstance(objects, str):
        raise TypeError(f"`objects` must be a diffshade Object or a sequence of Objects, got "
                        f"{type(objects).__name__}")
    out = tuple(objects)
    if not out:
        raise ValueError("`objects` must hold at least one Object")
    for i, o in enumerate(out):
        if not isinstance(o, Object):
            raise TypeError(f"`objects[{i}]` must be a diffshade Object, got {type(o).__name__}")
    if len(out) > 1:
        for i, o in enumerate(out):
            if isinstance(o.geometry, GBuffer):
                raise TypeError(f"`objects[{i}]` is a GBuffer: a scene of several objects "
                                "needs meshes (a GBuffer can only be a one-object scene)")
    return out


def object_meshes(scene) -> list[Mesh]:
    """Each object's mesh in world space (its transform applied), in order. The object's own
    mesh (the same object) when its transform is a concrete identity."""
    return [transform_mesh(o.geometry, o.transform) for o in scene.objects]


def _face_object(meshes) -> np.ndarray:
    return np.concatenate([np.full((m.n_faces,), i, np.int32) for i, m in enumerate(meshes)])


def scene_mesh(scene) -> tuple[Mesh, Int[Array, " m"]]:
    """The scene's objects as one world-space mesh and the object of each face.

    Returns:
        (mesh, face_object): `mesh` holds every object's vertices moved by its transform
        (world space: apply `scene.camera.view_matrix` for eye space, then the projection),
        faces re-indexed and concatenated in object order, normals rotated (kept only when
        every object has them); `face_object` is the (m,) int32 index into `scene.objects`
        of each face. For a one-object scene, `mesh` is that object's world-space mesh (its
        own mesh object when the transform is a concrete identity) and `face_object` zeros.
        This is exactly the mesh `rasterize_scene` rasterizes: its `triangle_id`s index it.
    """
    meshes = object_meshes(scene)
    if isinstance(scene.objects[0].geometry, GBuffer):
        raise TypeError("`scene_mesh` needs mesh objects; a GBuffer scene has no mesh")
    face_object = jnp.asarray(_face_object(meshes))
    if len(meshes) == 1:
        return meshes[0], face_object
    return _concatenate(meshes), face_object


def _concatenate(meshes) -> Mesh:
    """One mesh from several, without host checks (under jit too)."""
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
    dtype = jnp.result_type(*[m.vertices.dtype for m in meshes])
    v = jnp.concatenate([m.vertices.astype(dtype) for m in meshes])
    f = jnp.concatenate([m.faces + np.int32(o) for m, o in zip(meshes, offsets, strict=True)])
    n = None
    if all(m.normals is not None for m in meshes):
        n = jnp.concatenate([m.normals.astype(dtype) for m in meshes])
    return _mesh(v, f.astype(jnp.int32), n)


def shade_objects(fragments: Fragments, scene, *, lights: Sequence[Light],
                  model_view: Float[Array, "4 4"], options: RenderOptions,
                  meshes: Sequence[Mesh] | None = None) -> Float[Array, "H W 4"]:
    """(H, W, 4) colours of the fragments of `scene_mesh(scene)`: each pixel shaded with its
    own object's mesh, material and back material (see the module docstring).

    `meshes`: the objects' world-space meshes (`object_meshes(scene)`), when already built."""
    meshes = object_meshes(scene) if meshes is None else list(meshes)
    kw = dict(model_view=model_view, background=scene.background,
              global_ambient=scene.global_ambient, options=options)
    objs = scene.objects
    if len(objs) == 1:
        return shade_fragments(fragments, meshes[0], lights, objs[0].material,
                               back_material=objs[0].back_material, **kw)
    tri = fragments.triangle_id
    face_object = jnp.asarray(_face_object(meshes))
    first = np.cumsum([0] + [m.n_faces for m in meshes[:-1]]).astype(np.int32)
    owner = jnp.where(tri >= 0, face_object[jnp.clip(tri, 0, None)], -1)
    out = None
    for i, (o, m) in enumerate(zip(objs, meshes, strict=True)):
        mine = owner == i
        local = eqx.tree_at(lambda f: f.triangle_id, fragments,
                            jnp.where(mine, tri - first[i], -1).astype(tri.dtype))
        rgba = shade_fragments(local, m, lights, o.material, back_material=o.back_material,
                               **kw)
        out = rgba if out is None else jnp.where(mine[..., None], rgba, out)
    return out
