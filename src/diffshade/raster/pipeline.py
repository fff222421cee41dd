"""`render`: the entry point of the raster pipeline, for a `Scene` or the keyword form, whole or
in tiles.

It sits above the modules it dispatches to: `rasterize` (coverage, `diffshade.raster.rasterizer`),
`shade_fragments` (colours, `diffshade.raster.renderer`, whose module docstring states the
shading modes, spaces and conventions), `render_scene` (`diffshade.raster.scene`) and
`render_tiled` (`diffshade.raster.tiles`); none of those imports this module.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._validate import check_values, nested_checks_done
from ..geometry.mesh import Mesh, as_geometry
from ..shading.lighting import as_light_list
from ..shading.lights import Light
from ..shading.materials import Material
from .rasterizer import Fragments, rasterize
from .renderer import RenderOptions, antialias_edges, check_leaves, shade_fragments
from .scene import Scene, render_scene
from .tiles import check_tile, is_traced, render_tiled

__all__ = ["render"]


def render(
    mesh,
    lights: Light | Sequence[Light] | None = None,
    material: Material | None = None,
    *,
    model_view: Float[ArrayLike, "4 4"] | None = None,
    projection: Float[ArrayLike, "4 4"] | None = None,
    width: int | None = None,
    height: int | None = None,
    background: Float[ArrayLike, "4"] = (0.0, 0.0, 0.0, 0.0),
    global_ambient: Float[ArrayLike, "3"] | float = 0.2,
    back_material: Material | None = None,
    capacity: int | None = None,
    fragments: Fragments | None = None,
    tile: int | None = None,
    options: RenderOptions | None = None,
    **option_kwargs,
) -> Float[Array, "H W 4"]:
    """Render a scene: (height, width, 4) linear RGBA, row 0 at the top.

    Two forms:

    * `render(scene)`: a `diffshade.Scene` (mesh or G-buffer, lights, material, camera and
      options in one pytree). `fragments=` reuses a rasterization (`rasterize_scene(scene)`),
      so that only shading runs, e.g. inside a fit.
    * `render(mesh, lights, material, *, model_view, projection, width, height, ...)`: the
      keyword form. `rasterize` (coverage; `cull_backfaces`, `capacity` as there) followed by
      `shade_fragments` (colours; `background`, `global_ambient`, `back_material`). The mesh
      may be a `marching_cubes_static` result, taken as `Mesh.from_triangles(mesh)`.

    The static options (`shading`, `model`, `lights_in`, `local_viewer`, `two_sided`,
    `clamp_vertex_colors`, `flat_rule`, `cull_backfaces`, `clamp`, `normalize_varyings`) are the
    fields of `RenderOptions`, given as keywords or as `options=`; the default shading is
    Gouraud, as OpenGL's default GL_SMOOTH; `shading="phong_varyings"` reproduces the course's
    per-fragment shader (see the module docstring). Differentiable w.r.t. light and material
    leaves at fixed coverage. The output dtype is the scene's: the result type of the mesh's
    vertices and the material (float32 for a float32 scene, also with jax_enable_x64 on and
    the camera matrices in float64), promoted by the lights' leaves.

    `tile=N` (a positive integer; default None) renders the frame `N x N` pixels at a time
    (`diffshade.render_tiled`): the working memory is bounded by the tile, and the result is
    the same (H, W, 4) array, bit for bit. It takes no `fragments` (each tile rasterizes its
    own; `capacity` is ignored). Under a JAX trace (jit, grad, vmap) the tiled path, a host
    loop, cannot run: the frame is then rendered whole (the same values, no memory bound).

    Value checks: an eager call checks every leaf of its arguments (of the scene), however it
    was set (constructor, `eqx.tree_at`, `scene.replace`): finite and in its domain, raising a
    ValueError that names the leaf, e.g. "`lights[0].position` must be finite, got
    [nan  1.  2.]". One host pass over the leaves (lights, materials, colours, camera, the
    mesh's vertices), not over the rendered pixels: about 0.1 ms for a mesh scene, ~1% of an
    eager 256x256 render on the CPU (a G-buffer scene's per-pixel points and normals add
    ~0.1 ms at 256x256). It reads the values, so an eager call waits for the computation that
    produced them. Under jit, vmap or grad nothing is checked (`diffshade.check_params` adds
    run-time checks there).
    """
    mesh = as_geometry(mesh)    # a marching_cubes_static result: Mesh.from_triangles (defaults)
    if tile is not None:
        tile = check_tile(tile)
        if fragments is not None:
            raise TypeError("`render` takes `fragments` or `tile`, not both: a tiled render "
                            "rasterizes each tile itself")
        if is_traced(mesh, lights, material, model_view, projection, background,
                      global_ambient, back_material):
            tile = None                 # a host loop cannot run under a trace: whole frame
    if isinstance(mesh, Scene):
        if lights is not None or material is not None:
            raise TypeError("`render(scene)` takes no `lights` or `material`: they are in the scene")
        # every leaf of the scene, named by its path (`lights[0].position`), once for the call
        check_values(("", mesh))
        with nested_checks_done():
            if tile is not None:
                return jnp.asarray(render_tiled(mesh, tile=tile, **option_kwargs))
            return render_scene(mesh, fragments=fragments, **option_kwargs)
    if lights is None or material is None:
        raise TypeError("`render(mesh, lights, material, ...)` needs `lights` and `material` "
                        "(or pass a Scene)")
    missing = [n for n, v in (("model_view", model_view), ("projection", projection),
                              ("width", width), ("height", height)) if v is None]
    if missing:
        raise TypeError(f"`render` of a mesh needs the keyword arguments {missing} "
                        "(or pass a Scene with a Camera)")
    opts = RenderOptions.build(options, option_kwargs)
    if isinstance(mesh, Mesh):
        check_leaves(mesh, as_light_list(lights), material, back_material, model_view,
                      projection, background, global_ambient)
    with nested_checks_done():      # rasterize, shade_fragments and the tiles: checked above
        if tile is not None:
            return jnp.asarray(render_tiled(
                mesh, lights, material, model_view=model_view, projection=projection,
                width=width, height=height, tile=tile, background=background,
                global_ambient=global_ambient, back_material=back_material, options=opts))
        if fragments is None:
            fragments = rasterize(mesh, model_view=model_view, projection=projection,
                                  width=width, height=height, cull_backfaces=opts.cull_backfaces,
                                  capacity=capacity)
        rgba = shade_fragments(fragments, mesh, lights, material, model_view=model_view,
                               background=background, global_ambient=global_ambient,
                               back_material=back_material, options=opts)
        if opts.antialias:
            rgba = antialias_edges(rgba, fragments, mesh, model_view, projection, width, height)
        return rgba
