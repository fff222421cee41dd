"""`fit(scene, target, free=...)`: the glue between a `Scene` and the least-squares core.

The render function of a scene fit is `render(scene, fragments=frags)[..., :C]`, where C is the
target's channel count (3 for RGB, 4 for RGBA). When no free leaf can move a silhouette
(`changes_coverage`: lights, materials, global ambient, background), the scene is rasterized
once, here, and only shading runs inside the solve.

Otherwise (free geometry, pose (`objects[i].transform`) or camera leaves of a mesh scene) every
residual evaluation rasterizes, under jit, so the number of (triangle, tile) chunk slots must
be fixed beforehand: it is counted here, on the host, for the start scene, and the capacity is
twice that count rounded up (`capacity=` overrides it). A trial point whose frame needs more
slots than the capacity renders as NaN, which the default solver (`BoundedLevenbergMarquardt`)
rejects like any other non-finite trial: it shortens the step and tries again, never draws a
frame with triangles missing; a fit that ends near the capacity says so (`capacity_note`).
Coverage is piecewise constant in these leaves: the fit sees only the shading's gradients (how
the surface points under fixed pixels, their normals and the eye and light vectors move), not
the silhouettes' motion.

Batches (`fit_batch(scene, targets, free=...)`, `batch_scene_render`) are sized the same way on
the host, for every problem: coverage that no free leaf moves is rasterized once for the whole
batch (the batch's free leaves cannot change it); otherwise each problem's start is counted, the
tile side is the one with the least work for the worst problem, and the static capacity is the
largest of the problems' capacities, while every problem keeps its own as a traced limit (a
trial point beyond it renders as NaN, as in that problem's own fit). The tile side and spare
slots do not change the arithmetic of a frame that fits: the batched renders are those of the
separate fits.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validate import is_concrete
from ..raster import scene as scene_module
from ..raster.rasterizer import Fragments, best_chunk, count_chunks, round_capacity
from ..raster.scene import Scene

__all__ = ["SceneRender", "UserRender", "scene_render_fn", "slot_capacity", "capacity_note",
           "check_capacity", "check_target_shape", "batch_scene_render", "BatchScene",
           "CAPACITY_HEADROOM"]

CAPACITY_HEADROOM = 2   # capacity of a moving-coverage fit: this many times the start's slots


class SceneRender(eqx.Module):
    """params (a Scene), fragments or None -> (H, W, channels) image. Hashable (static fields
    only), so that compiled solves are reused across fits.

    With `capacity` set (a fit whose free leaves move coverage) a traced call rasterizes with
    that many chunk slots of side `chunk`, and a frame that needs more renders as NaN (a
    rejected trial point) instead of raising. `limit` (traced, at most `capacity`) lowers that
    threshold for one problem of a batch whose static capacity is the largest of several.
    """

    channels: int = eqx.field(static=True)
    capacity: int | None = eqx.field(static=True, default=None)
    chunk: int | None = eqx.field(static=True, default=None)

    def __call__(self, scene, fragments, limit=None):
        if fragments is not None or self.capacity is None or scene.has_gbuffer:
            img = scene_module.render_scene(scene, fragments=fragments)
            return img[..., : self.channels]
        frags = scene_module.rasterize_scene(scene, capacity=self.capacity, chunk=self.chunk,
                                             on_overflow="flag")
        img = scene_module.render_scene(scene, fragments=frags)[..., : self.channels]
        if not is_concrete(frags.n_chunks):
            # concrete calls count their own slots and never overflow
            img = jnp.where(frags.n_chunks > (self.capacity if limit is None else limit),
                            jnp.nan, img)
        return img


def capacity_note(render: SceneRender, scene: Scene, near: float = 0.95) -> str | None:
    """A sentence for a fit's report when the fitted `scene` needs at least `near` x the slot
    capacity of `render`: trial points beyond the capacity were rendered as NaN and rejected,
    so the fit may have stopped at that limit rather than at a minimum. None otherwise (also
    for a traced scene). Checked on the host after the solve: a callback inside the solve
    would keep its compiled program out of JAX's persistent cache."""
    if render.capacity is None or scene.has_gbuffer or not _is_concrete_scene(scene):
        return None
    need = _slot_counts(scene)[render.chunk or 8]
    if need < near * render.capacity:
        return None
    return (f"the fitted scene needs {need} of the {render.capacity} chunk slots of `capacity`: "
            f"trial points beyond it are rejected, so the fit may have stopped at that limit; "
            f"if so, pass a larger capacity= (e.g. {2 * render.capacity})")


class UserRender(eqx.Module):
    """A user's `render_fn(params)` in the (params, extra) form of the core."""

    fn: object = eqx.field(static=True)

    def __call__(self, params, extra):
        del extra
        return self.fn(params)


def _slot_counts(scene: Scene) -> dict[int, int]:
    """`count_chunks` of a concrete mesh scene with its camera: {tile side: slots}."""
    cam = scene.camera
    return count_chunks(scene_module.scene_mesh(scene)[0], model_view=cam.view_matrix,
                        projection=cam.projection,
                        width=cam.width, height=cam.height,
                        cull_backfaces=scene.options.cull_backfaces)


def _is_concrete_scene(scene: Scene) -> bool:
    moving = (tuple((o.geometry, o.transform) for o in scene.objects), scene.camera)
    return all(is_concrete(a) for a in jax.tree_util.tree_leaves(moving))


def check_capacity(capacity):
    """`capacity` as an int, or None; ValueError naming the argument otherwise."""
    if capacity is None:
        return None
    if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer) or capacity < 1:
        raise ValueError(f"`capacity` must be None or a positive integer number of chunk slots, "
                         f"got {capacity!r}")
    return int(capacity)


def slot_capacity(scene: Scene, capacity: int | None = None,
                  headroom: float = CAPACITY_HEADROOM) -> tuple[int, int]:
    """(chunk, capacity) for rasterizing `scene` (a concrete mesh scene) under jit while its
    geometry or camera moves: the tile side the rasterizer would pick for it and `headroom`
    times its slot count, rounded up to the rasterizer's buckets; or the given `capacity`,
    which must hold the start's slots."""
    counts = _slot_counts(scene)
    chunk = best_chunk(counts)
    need = counts[chunk]
    if capacity is None:
        return chunk, round_capacity(int(np.ceil(headroom * need)))
    if capacity < need:
        raise ValueError(f"`capacity` = {capacity} chunk slots is below the {need} that the start "
                         f"scene needs (tiles of {chunk} pixels); leave it None for "
                         f"{headroom:g}x the start's count")
    return chunk, capacity


def check_target_shape(scene: Scene, shape) -> int:
    """The channel count (3 or 4) of a scene fit's `target` of `shape`; ValueError otherwise."""
    shape = tuple(shape)
    if len(shape) != 3 or shape[-1] not in (3, 4):
        raise ValueError(f"`target` of a scene fit must be RGB (H, W, 3) or RGBA (H, W, 4), got "
                         f"shape {shape}")
    h, w = scene.size
    if shape[:2] != (h, w):
        raise ValueError(f"`target` is {shape[0]}x{shape[1]} but the scene renders {h}x{w}")
    return int(shape[-1])


def _moves(scene, free):
    try:
        return scene_module.changes_coverage(scene, free)
    except Exception as err:
        raise ValueError(f"`free` must select leaves of the scene, e.g. lambda s: "
                         f"(s.material.diffuse, s.lights[0].position): {err}") from err


_TRACED_CAPACITY = ("`capacity` (chunk slots of the rasterization inside the solve) must be "
                    "given when the scene's geometry or camera is traced and free; size it with "
                    "diffshade.count_chunks on a concrete scene, with headroom for the moves")


def scene_render_fn(scene: Scene, target, free, capacity: int | None = None):
    """(render_fn, extra, rasterized_once) for a scene fit against `target` (H, W, 3 or 4).

    `capacity`: chunk slots of the rasterization inside the solve when a free leaf moves
    coverage (default: `slot_capacity` of the start); required when the scene is traced."""
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    capacity = check_capacity(capacity)
    channels = check_target_shape(scene, np.shape(target))
    scene_module.check_free_camera(scene, free)
    if scene.has_gbuffer:
        if capacity is not None:
            raise ValueError("`capacity` applies to mesh scenes; a GBuffer scene is shaded "
                             "directly, without rasterization")
        return SceneRender(channels), None, False
    if _moves(scene, free):
        if _is_concrete_scene(scene):
            chunk, capacity = slot_capacity(scene, capacity)
        elif capacity is None:
            raise ValueError(_TRACED_CAPACITY)
        else:
            chunk = None
        return SceneRender(channels, capacity, chunk), None, False
    return SceneRender(channels), scene_module.rasterize_scene(scene, capacity=capacity), True


class BatchScene(NamedTuple):
    """How the B problems of a batched scene fit render (`batch_scene_render`).

    Attributes:
        render: the `SceneRender` of every problem (static: channels, capacity, tile side).
        fragments: the coverage shared by all problems when no free leaf moves it (rasterized
            once, on the host), else None.
        limits: (B,) int32: each problem's own slot capacity (what its separate fit would use;
            the static `render.capacity` is their maximum), when free leaves move coverage;
            else None.
    """

    render: SceneRender
    fragments: Fragments | None
    limits: np.ndarray | None


def batch_scene_render(starts, target_shape, free, capacity: int | None = None,
                       batch: int | None = None,
                       headroom: float = CAPACITY_HEADROOM) -> BatchScene:
    """The rendering of B scene fits that share `free`, sized on the host.

    Args:
        starts: the start scenes: one (shared by every problem) or B (one per problem), all
            with the same static structure (only the free leaves differ).
        target_shape: the shape of one target, (H, W, 3) or (H, W, 4).
        free: the free leaves, as `fit`.
        capacity: chunk slots (every problem's limit); default each problem's `headroom` x its
            start's count, rounded up, as its own fit sizes it. It must hold every start's slots.
        batch: B (default `len(starts)`).

    Coverage that no free leaf moves is the same for every problem (only free leaves differ
    between them): it is rasterized once, from the first start. Otherwise the tile side is the
    one with the least work for the problems' largest slot counts, and `limits` holds each
    problem's capacity in that tile side (the separate fit's, when it picks the same side).
    """
    starts = list(starts)
    if not starts or not all(isinstance(s, Scene) for s in starts):
        raise TypeError("`starts` must be one or more diffshade Scenes")
    b = len(starts) if batch is None else int(batch)
    if len(starts) not in (1, b):
        raise ValueError(f"{len(starts)} start scenes for a batch of {b}")
    scene = starts[0]
    capacity = check_capacity(capacity)
    channels = check_target_shape(scene, target_shape)
    scene_module.check_free_camera(scene, free)
    if scene.has_gbuffer:
        if capacity is not None:
            raise ValueError("`capacity` applies to mesh scenes; a GBuffer scene is shaded "
                             "directly, without rasterization")
        return BatchScene(SceneRender(channels), None, None)
    if not _moves(scene, free):
        return BatchScene(SceneRender(channels),
                          scene_module.rasterize_scene(scene, capacity=capacity), None)
    if not all(_is_concrete_scene(s) for s in starts):
        if capacity is None:
            raise ValueError(_TRACED_CAPACITY)
        return BatchScene(SceneRender(channels, capacity, None), None,
                          np.full((b,), capacity, np.int32))
    counts = [_slot_counts(s) for s in starts]
    worst = {c: max(n[c] for n in counts) for c in counts[0]}
    chunk = best_chunk(worst)
    if capacity is None:
        limits = [round_capacity(int(np.ceil(headroom * n[chunk]))) for n in counts]
    else:
        i = int(np.argmax([n[chunk] for n in counts]))
        if capacity < worst[chunk]:
            which = "the start scene" if len(starts) == 1 else f"the start of problem {i}"
            raise ValueError(f"`capacity` = {capacity} chunk slots is below the {worst[chunk]} "
                             f"that {which} needs (tiles of {chunk} pixels); leave it None for "
                             f"{headroom:g}x each start's count")
        limits = [capacity] * len(counts)
    limits = np.broadcast_to(np.asarray(limits, np.int32), (b,)).copy()
    return BatchScene(SceneRender(channels, int(limits.max()), chunk), None, limits)
