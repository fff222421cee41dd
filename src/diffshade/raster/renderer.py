"""Rendering: rasterize a mesh, shade its fragments with the classic lighting equation, composite.

`render(mesh, lights, material, ...)` = `rasterize(...)` (coverage, `diffshade.raster`) followed by
`shade_fragments(...)` (colours). Fitting can rasterize once and shade many times.

Spaces. Vertices are transformed to eye space by `model_view` (positions as points, normals by
`normal_matrix(model_view)`); lighting (`diffshade.lighting.shade`) runs in eye space with the
infinite viewer v = (0, 0, 1) unless `local_viewer=True`. Lights are given in eye space
(`lights_in="eye"`, "a light fixed to the camera") or in world space (`lights_in="world"`: light
positions are transformed by `model_view` as points, directional-light and spot directions by its
upper 3x3, as glLight does with the current model-view matrix).

Shading modes (`shading=`):

* "flat": one colour per triangle. `flat_rule="centroid"` (default) evaluates the lighting at the
  triangle's centroid with its face normal (right-hand rule, mapped to eye space by the normal
  matrix). `flat_rule="last_vertex"` reproduces OpenGL's GL_FLAT: the colour lit at the triangle's
  LAST vertex with that vertex's normal (the provoking vertex).
* "gouraud": lighting at the vertices (vertex normals), colours interpolated with the
  perspective-correct barycentrics (as GL_SMOOTH).
* "phong": eye-space positions and unit vertex normals interpolated per pixel
  (perspective-correct), normals renormalized, lighting per pixel with the exact light and view
  vectors of the interpolated position.
* "phong_varyings": the per-fragment shader of the classic course (Angel & Shreiner's per-fragment
  lighting example). As its vertex shader does, the unit vectors N (normal matrix x normal),
  L (towards each light: light position - eye-space position, or the direction of a directional
  light) and E (-eye-space position with `local_viewer=True`, else (0, 0, 1)) are computed at the
  vertices and interpolated perspective-correctly, as GLSL's smooth varyings are.
  `normalize_varyings=True` (default) renormalizes N, L and E per pixel; False uses them as
  interpolated (shorter than unit inside a triangle), which is what the course's WebGL fragment
  shader does (it normalizes only the half vector L + E). Attenuation and the spot cone use the
  interpolated eye-space position. This is what a GPU running that shader computes: it differs
  from "phong" by up to ~2e-3 on the test scenes (a 16 x 32 UV sphere, a spot light with
  shininess 100), and matches Mesa running the course's shader to 1.6e-5
  (`tests/test_conformance_gl.py`). The Phong model uses r = 2 (N.L) N - L, Blinn the half vector
  normalize(L + E); two-sided lighting flips N for back faces.

Vertex normals are `mesh.normals` when given, else area-weighted averages of the face normals.
`clamp_vertex_colors=True` reproduces the fixed-function pipeline, which clamps each vertex colour
to [0, 1] before interpolation (gouraud; per face/provoking vertex for flat; no effect with
"phong" and "phong_varyings", which have no vertex colours). `two_sided=True`
lights back faces (clockwise in window space) with the flipped normal and `back_material`.

Output: (height, width, 4) float RGBA, row 0 at the TOP, linear and unclamped (`clamp=True` clips
to [0, 1]). Covered pixels are composited over `background` with the material's opacity a, as GL
blending with glBlendFunc(GL_SRC_ALPHA, GL_ONE_MINUS_SRC_ALPHA) for RGB, and alpha
a + (1 - a) * background_alpha. Only the nearest surface is kept by the z-buffer (no sorting of
transparent layers). No anti-aliasing: one sample per pixel centre.

Gradients. The output is differentiable with respect to every float leaf of the lights and the
material (and of `global_ambient`, `background`). Coverage (which triangle covers a pixel) is held
fixed: it is piecewise constant, so silhouettes contribute no gradient. Shading is two compiled
programs: `_vertex_stage` (eye space, normals, lit vertex or face colours: the mesh's shapes only,
so a new image size does not compile it again) and `_fragment_stage` (per pixel; static: the image
size, shading, model and flags); both work under `jax.vmap` over lights or materials.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array, check_choice, check_values
from ..geometry.mesh import Mesh
from ..geometry.normals import face_normals, safe_normalize, vertex_normals
from ..geometry.transforms import inverse_transpose_3x3
from ..shading.lighting import MODELS, as_light_list, shade
from ..shading.lights import DirectionalLight, Light, SpotLight
from ..shading.materials import Material
from ..shading.varyings import components, fragment_colours, single_lights, vertex_varyings
from .antialias import antialias
from .rasterizer import Fragments, materialize, run_compiled

__all__ = ["shade_fragments", "antialias_edges", "lights_to_eye", "check_leaves", "RenderOptions", "SHADINGS"]

SHADINGS = ("flat", "gouraud", "phong", "phong_varyings")
_FLAT_RULES = ("centroid", "last_vertex")


def lights_to_eye(lights: Light | Sequence[Light],
                  model_view: Float[ArrayLike, "4 4"]) -> list[Light]:
    """World-space lights mapped to eye space by `model_view` (4, 4), as glLight does.

    Positions are transformed as points (with the w divide), directional-light directions and
    spot directions by the upper 3x3. Returns a list of lights of the same types.
    """
    mv = as_float_array(model_view, "model_view")
    if mv.shape != (4, 4):
        raise ValueError(f"`model_view` must be a 4x4 matrix, got shape {tuple(mv.shape)}")
    out = []
    for light in as_light_list(lights):
        if isinstance(light, DirectionalLight):
            d = light.direction @ mv[:3, :3].T.astype(light.direction.dtype)
            out.append(eqx.tree_at(lambda lt: lt.direction, light, d))
            continue
        p4 = light.position @ mv[:3, :3].T + mv[:3, 3]
        w = light.position @ mv[3, :3] + mv[3, 3]
        pos = (p4 / w[..., None]).astype(light.position.dtype)
        new = eqx.tree_at(lambda lt: lt.position, light, pos)
        if isinstance(light, SpotLight):
            s = light.direction @ mv[:3, :3].T
            new = eqx.tree_at(lambda lt: lt.direction, new, s.astype(light.direction.dtype))
        out.append(new)
    return out


def _host_or_traced(x, name):
    """Python/NumPy values stay NumPy (no device round trip, no sync with queued work); JAX
    arrays and tracers go through `as_float_array`. Checked finite when concrete."""
    if isinstance(x, jax.Array):
        return as_float_array(x, name)
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"`{name}` must be real numbers, got {type(x).__name__}") from err
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"`{name}` must be finite, got {arr!r}")
    return arr


def _take(table, idx):
    return jnp.take(table, idx, axis=0, mode="clip")


def _vertex_options(shading, two_sided, clamp_vertex_colors, flat_rule):
    """The static options of the vertex stage that select what it computes."""
    return dict(shading=shading, two_sided=two_sided,
                clamp_vertex_colors=clamp_vertex_colors and shading in ("flat", "gouraud"),
                flat_rule=flat_rule if shading == "flat" else "centroid")


@functools.partial(jax.jit, static_argnames=(
    "shading", "model", "lights_in", "local_viewer", "two_sided", "clamp_vertex_colors",
    "flat_rule"))
def _vertex_stage(vertices, faces, normals, lights, material, back_material, model_view,
                  global_ambient, on, *, shading, model, lights_in, local_viewer, two_sided,
                  clamp_vertex_colors, flat_rule):
    """Everything of shading that is per vertex or per face, not per pixel: a program of its own,
    whose shapes are the mesh's, so that a new image size does not compile it again.

    Returns (tables, lights in eye space): `tables` is a list of per-vertex or per-face arrays,
    computed once into buffers (`on`, a run-time True, keeps them so):
    "phong": [(n, 6) eye-space positions and unit normals]; "phong_varyings": [(n, k) the
    vertex shader's varyings]; "gouraud", "flat" with `flat_rule="last_vertex"`: the vertices'
    lit colours [(n, 3) front] (+ [(n, 3) back] when two-sided); "flat" (centroid): the same per
    face, (m, 3)."""
    dt = jnp.result_type(vertices.dtype, material.diffuse.dtype)
    mv = model_view.astype(dt)
    if lights_in == "world":
        lights = lights_to_eye(lights, mv)
    v4 = jnp.concatenate([vertices.astype(dt), jnp.ones((vertices.shape[0], 1), dt)], 1) @ mv.T
    pe = v4[:, :3] / v4[:, 3:]
    # Normal matrix, the inverse transpose of the upper 3x3 in closed form (cofactors over the
    # determinant; the cofactors alone when singular, see transforms.normal_matrix).
    cof, det = inverse_transpose_3x3(mv[:3, :3])
    nm = cof * jnp.where(det != 0, 1.0 / jnp.where(det != 0, det, 1.0), 1.0)

    def vertex_normals_eye():
        n = normals if normals is not None else vertex_normals(vertices, faces)
        return safe_normalize(n.astype(dt) @ nm.T)     # unit before interpolation

    def per_element(points, nrm):
        """(front, back) colour tables for vertices or faces, clamped when asked."""
        kw = dict(model=model, global_ambient=global_ambient.astype(dt),
                  local_viewer=local_viewer)
        cols = [shade(points, nrm, lights, material, **kw)]
        if two_sided:
            cols = [shade(points, nrm, lights, material, two_sided=True,
                          front_facing=jnp.full(points.shape[:-1], front, bool),
                          back_material=back_material, **kw) for front in (True, False)]
        if clamp_vertex_colors:
            cols = [jnp.clip(c, 0.0, 1.0) for c in cols]
        return materialize(cols, on)

    if shading == "phong_varyings":
        table = jnp.concatenate(vertex_varyings(pe, vertex_normals_eye(), single_lights(lights),
                                                local_viewer=local_viewer), 1)
        return materialize([table], on), lights
    if shading == "phong":
        return materialize([jnp.concatenate([pe, vertex_normals_eye()], 1)], on), lights
    if shading == "gouraud" or flat_rule == "last_vertex":
        return per_element(pe, vertex_normals_eye()), lights
    centroid = (pe[faces[:, 0]] + pe[faces[:, 1]] + pe[faces[:, 2]]) / 3.0
    fn = face_normals(vertices, faces).astype(dt) @ nm.T
    return per_element(centroid, fn), lights


@functools.partial(jax.jit, static_argnames=(
    "shading", "model", "local_viewer", "two_sided", "flat_rule", "clamp", "normalize_varyings",
    "dtype"))
def _fragment_stage(fragments, faces, tables, lights, material, back_material, background,
                    global_ambient, *, shading, model, local_viewer, two_sided, flat_rule, clamp,
                    normalize_varyings, dtype):
    """The per-pixel part of shading: (H, W, 4) RGBA from the fragments and the vertex stage's
    `tables` and eye-space `lights` (see `_vertex_stage`); `dtype` is the scene's float type."""
    dt = jnp.dtype(dtype)
    global_ambient = global_ambient.astype(dt)              # NumPy float64 when given as 0.2
    h, w = fragments.triangle_id.shape
    keep = fragments.n_chunks >= 0                          # always true, known at run time
    tri = fragments.triangle_id.reshape(-1)
    hit = tri >= 0
    corner = _take(faces, jnp.where(hit, tri, 0))            # (P, 3) vertex indices
    bary = fragments.barycentric.reshape(-1, 3).astype(dt)
    front = fragments.front_facing.reshape(-1)

    def pick(idx):
        if len(tables) == 1:
            return _take(tables[0], idx)
        return jnp.where(front[:, None], _take(tables[0], idx), _take(tables[1], idx))

    if shading == "phong_varyings":
        singles = single_lights(lights)
        att = sum(bary[:, k:k + 1] * _take(tables[0], corner[:, k]) for k in range(3))
        att = materialize(att, keep)
        vec = [components(att[:, 3 * i:3 * i + 3]) for i in range(att.shape[1] // 3)]
        rgb = fragment_colours(vec, singles, material, back_material, global_ambient, front,
                               model=model, local_viewer=local_viewer, two_sided=two_sided,
                               normalize=normalize_varyings)
        # The channels are computed by one loop first (a fusion boundary), then interleaved:
        # fused into the (P, 3) stack, XLA's CPU backend would evaluate the equation once per
        # channel.
        rgb = materialize([jnp.broadcast_to(c, front.shape) for c in rgb], keep)
        colour = jnp.stack(rgb, -1)
    elif shading == "phong":
        att = sum(bary[:, k:k + 1] * _take(tables[0], corner[:, k]) for k in range(3))
        # Positions and normals as buffers of their own: the lighting kernel then reads
        # contiguous (P, 3) arrays, and XLA compiles the per-pixel loop the same way whatever the
        # number of pixels (fused slices of `att` gave last-bit differences between frame sizes).
        points, nrm = materialize((att[:, :3], att[:, 3:]), keep)
        kw = dict(model=model, global_ambient=global_ambient, local_viewer=local_viewer)
        if two_sided:
            colour = shade(points, nrm, lights, material, two_sided=True, front_facing=front,
                           back_material=back_material, **kw)
        else:
            colour = shade(points, nrm, lights, material, **kw)
        colour = materialize(colour, keep)
    elif shading == "gouraud":
        colour = sum(bary[:, k:k + 1] * pick(corner[:, k]) for k in range(3))
    elif flat_rule == "last_vertex":
        colour = pick(corner[:, 2])
    else:  # flat, centroid: the faces' colours
        colour = pick(jnp.where(hit, tri, 0))

    alpha = jnp.asarray(material.alpha, dt)
    bg = background.astype(dt)
    rgb_out = alpha * colour + (1.0 - alpha) * bg[:3]
    a_out = alpha + (1.0 - alpha) * bg[3]
    rgba = jnp.concatenate([rgb_out, jnp.broadcast_to(a_out, rgb_out.shape[:-1] + (1,))], -1)
    rgba = jnp.where(hit[:, None], rgba, bg)
    if clamp:
        rgba = jnp.clip(rgba, 0.0, 1.0)
    return rgba.reshape(h, w, 4)


def _shade_core(fragments, vertices, faces, normals, lights, material, back_material, model_view,
                background, global_ambient, *, shading, model, lights_in, local_viewer, two_sided,
                clamp_vertex_colors, flat_rule, clamp, normalize_varyings=True):
    """Shading in two compiled programs: `_vertex_stage` (the mesh's shapes only) and
    `_fragment_stage` (the image's)."""
    dt = jnp.result_type(vertices.dtype, material.diffuse.dtype)
    vopts = _vertex_options(shading, two_sided, clamp_vertex_colors, flat_rule)
    n_tables = 2 if two_sided and shading in ("flat", "gouraud") else 1
    # concrete calls go through diffshade's executable cache (a later process loads them)
    tables, eye_lights = run_compiled(
        _vertex_stage, (vertices, faces, normals, lights, material, back_material, model_view,
                        global_ambient, np.True_),
        dict(model=model, lights_in=lights_in, local_viewer=local_viewer, **vopts),
        jax.tree.structure(([0] * n_tables, lights)))
    phong = shading in ("phong", "phong_varyings")
    return run_compiled(
        _fragment_stage, (fragments, faces, tables, eye_lights if phong else None, material,
                          back_material if phong and two_sided else None, background,
                          global_ambient),
        dict(shading=shading, model=model, local_viewer=local_viewer, two_sided=two_sided,
             flat_rule=vopts["flat_rule"], clamp=clamp, normalize_varyings=normalize_varyings,
             dtype=str(dt)), _LEAF)


_LEAF = jax.tree.structure(0)


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """The static options of `render`, `shade_fragments` and `Scene` (one object, hashable).

    Attributes:
        shading: "gouraud" (default: OpenGL's default shade model GL_SMOOTH, lighting at the
            vertices), "flat" (one colour per triangle), "phong" (lighting per pixel with
            interpolated, renormalized normals and exact light and view vectors) or
            "phong_varyings" (the course's per-fragment shader: unit N, L, E computed at the
            vertices and interpolated as GLSL smooth varyings; attenuation and spot from the
            interpolated position; mesh scenes only).
        model: "blinn" (OpenGL's half-vector specular, the default) or "phong" (reflection).
        lights_in: "eye" (lights fixed to the camera) or "world" (moved by `model_view`).
        local_viewer: view vector towards the eye per point (GL_LIGHT_MODEL_LOCAL_VIEWER);
            False (OpenGL's default) uses v = (0, 0, 1).
        two_sided: light back faces with the flipped normal and `back_material`.
        clamp_vertex_colors: clamp lit vertex (or face) colours to [0, 1] before interpolation,
            as the fixed-function pipeline does.
        flat_rule: "centroid" | "last_vertex" (OpenGL's GL_FLAT provoking vertex), for flat.
        cull_backfaces: drop clockwise (back-facing) triangles in the rasterizer.
        clamp: clip the output image to [0, 1].
        normalize_varyings: with "phong_varyings", renormalize the interpolated N, L, E per
            pixel (True, default) or use them as interpolated (False: the course's WebGL
            fragment shader, which normalizes only L + E). False with another shading raises.
        antialias: blend the pixels on silhouette and occlusion edges by where the edge crosses
            them (`diffshade.raster.antialias`), so that the image and its gradient change
            continuously with the vertices, poses and camera. False (default) keeps the aliased,
            OpenGL-conformant image. Meshes only.
    """

    shading: str = "gouraud"
    model: str = "blinn"
    lights_in: str = "eye"
    local_viewer: bool = False
    two_sided: bool = False
    clamp_vertex_colors: bool = False
    flat_rule: str = "centroid"
    cull_backfaces: bool = False
    clamp: bool = False
    normalize_varyings: bool = True
    antialias: bool = False

    def __post_init__(self):
        check_choice(self.shading, "shading", SHADINGS)
        check_choice(self.model, "model", MODELS)
        check_choice(self.lights_in, "lights_in", ("eye", "world"))
        check_choice(self.flat_rule, "flat_rule", _FLAT_RULES)
        for name in ("local_viewer", "two_sided", "clamp_vertex_colors", "cull_backfaces",
                     "clamp", "normalize_varyings", "antialias"):
            value = getattr(self, name)
            if not isinstance(value, bool | np.bool_):
                raise TypeError(f"`{name}` must be True or False, got {value!r}")
            object.__setattr__(self, name, bool(value))
        if not self.normalize_varyings and self.shading != "phong_varyings":
            raise ValueError("`normalize_varyings=False` applies to shading='phong_varyings' "
                             f"only (got shading={self.shading!r}); leave it True otherwise")

    @classmethod
    def build(cls, options: RenderOptions | None, overrides: dict) -> RenderOptions:
        """`options` (or the defaults) with the keyword `overrides`; unknown names raise."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown render option(s) {unknown}; the options are {sorted(names)}")
        if options is None:
            return cls(**overrides)
        if not isinstance(options, RenderOptions):
            raise TypeError(f"`options` must be a RenderOptions, got {type(options).__name__}")
        return dataclasses.replace(options, **overrides) if overrides else options

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _check_scene_inputs(fragments, mesh, material, back_material):
    if not isinstance(fragments, Fragments):
        raise TypeError(f"`fragments` must be diffshade Fragments, got {type(fragments).__name__}")
    if not isinstance(mesh, Mesh):
        raise TypeError(f"`mesh` must be a diffshade Mesh, got {type(mesh).__name__}")
    if not isinstance(material, Material):
        raise TypeError(f"`material` must be a diffshade Material, got {type(material).__name__}")
    if back_material is not None and not isinstance(back_material, Material):
        raise TypeError(f"`back_material` must be a Material or None, got "
                        f"{type(back_material).__name__}")


def check_background(background):
    """RGBA (4,) background, NumPy when given as Python/NumPy values."""
    bg = _host_or_traced(background, "background")
    if bg.shape != (4,):
        raise ValueError(f"`background` must be RGBA of shape (4,), got shape {tuple(bg.shape)}")
    return bg


def check_global_ambient(global_ambient):
    """RGB (3,) global ambient light (a scalar broadcasts to grey), >= 0."""
    ga = _host_or_traced(global_ambient, "global_ambient")
    if ga.ndim == 0 or ga.shape == (1,):
        ga = (np.broadcast_to(ga.reshape(()), (3,)) if isinstance(ga, np.ndarray)
              else jnp.broadcast_to(ga.reshape(()), (3,)))
    if ga.shape != (3,):
        raise ValueError(f"`global_ambient` must be a scalar or RGB (3,), got shape {ga.shape}")
    if isinstance(ga, np.ndarray) and np.any(ga < 0):
        raise ValueError(f"`global_ambient` must be >= 0, got {ga!r}")
    return ga


def antialias_edges(rgba, fragments, mesh, model_view, projection, width, height, offset=(0, 0)):
    """`antialias` of an image of `mesh` drawn with these camera matrices; `offset` (row0, col0)
    places a region of the frame."""
    mvp = jnp.asarray(_host_or_traced(projection, "projection")) @ jnp.asarray(
        _host_or_traced(model_view, "model_view"))
    return antialias(rgba, fragments, mesh.vertices, mesh.faces, mvp, width=width, height=height,
                     offset=offset)


def check_leaves(mesh, lights, material, back_material, model_view, projection, background,
                  global_ambient):
    """Every leaf of the keyword form's arguments, finite and in its domain, when concrete
    (one host pass over the parameters and the mesh's vertices; see `check_values`)."""
    check_values(("lights", lights), ("material", material), ("back_material", back_material),
                 ("mesh", mesh), ("model_view", model_view, "real"),
                 ("projection", projection, "real"), ("background", background, "unit_interval"),
                 ("global_ambient", global_ambient, "nonnegative"))


def shade_fragments(
    fragments: Fragments,
    mesh: Mesh,
    lights: Light | Sequence[Light],
    material: Material,
    *,
    model_view: Float[ArrayLike, "4 4"],
    background: Float[ArrayLike, "4"] = (0.0, 0.0, 0.0, 0.0),
    global_ambient: Float[ArrayLike, "3"] | float = 0.2,
    back_material: Material | None = None,
    options: RenderOptions | None = None,
    **option_kwargs,
) -> Float[Array, "H W 4"]:
    """Colour the rasterized `fragments` of `mesh` (see the module docstring).

    Args:
        fragments: `rasterize(mesh, ...)` output for the same mesh and `model_view`.
        mesh: the mesh (object space); `mesh.normals` used when present.
        lights: a light or list of lights (eye space unless `lights_in="world"`).
        material: front material (`back_material` for back faces when `two_sided`).
        model_view: (4, 4) object -> eye matrix.
        background: RGBA (4,) of empty pixels.
        global_ambient: RGB or scalar ambient light.
        back_material: material of back faces when two-sided (default: `material`).
        options: a `RenderOptions`; keyword arguments named like its fields (`shading=`,
            `model=`, `lights_in=`, `local_viewer=`, `two_sided=`, `clamp_vertex_colors=`,
            `flat_rule=`, `clamp=`, `normalize_varyings=`) override it.

    Returns:
        (H, W, 4) float RGBA, row 0 at the top.

    Raises:
        ValueError: naming the leaf (`lights[0].position`, `material.shininess`, `model_view`,
            `mesh.vertices`, ...) when a concrete value is NaN or inf or outside its domain,
            however it was set (constructor, `eqx.tree_at`); nothing is checked under a trace.
    """
    opts = RenderOptions.build(options, option_kwargs)
    _check_scene_inputs(fragments, mesh, material, back_material)
    lights = as_light_list(lights)
    check_leaves(mesh, lights, material, back_material, model_view, None, background,
                  global_ambient)
    mv = _host_or_traced(model_view, "model_view")
    if mv.shape != (4, 4):
        raise ValueError(f"`model_view` must be a 4x4 matrix, got shape {tuple(mv.shape)}")
    bg = check_background(background)
    ga = check_global_ambient(global_ambient)
    return _shade_core(fragments, mesh.vertices, mesh.faces, mesh.normals, lights, material,
                       back_material, mv, bg, ga, shading=opts.shading, model=opts.model,
                       lights_in=opts.lights_in, local_viewer=opts.local_viewer,
                       two_sided=opts.two_sided, clamp_vertex_colors=opts.clamp_vertex_colors,
                       flat_rule=opts.flat_rule, clamp=opts.clamp,
                       normalize_varyings=opts.normalize_varyings)
