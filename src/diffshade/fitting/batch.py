"""Batched fits: B independent least-squares problems in one compiled, vmapped solve.

`fit_batch(render_fn, params0, targets, free=...)` (or `fit_batch(scene, targets, free=...)`)
fits every target of a stack (B, H, W, C) with the same free leaves, by `jax.vmap` over
`diffshade.fitting.solve` (the pure core of `fit`, default solver the bounded
Levenberg-Marquardt; `solve`'s keywords pass through: `bounds`, `solver`, `mask`, `weights`,
`loss`, `max_steps`, ...). `params0` is shared by all problems, or carries a leading B on its free
leaves (one start per problem); `mask` and `weights` are shared or carry a leading B.

Inside a vmapped while loop every problem keeps stepping until the last one stops (the finished
ones are frozen, their values do not change), so a batch costs about B times the slowest
problem's steps, in one kernel launch per step instead of B.

Scale. One host, several devices (GPUs, or CPU devices with
`XLA_FLAGS=--xla_force_host_platform_device_count=8` set before jax is imported):

    mesh = jax.sharding.Mesh(jax.devices(), ("batch",))
    res = ds.fit_batch(render_fn, params0, targets, free=free, mesh=mesh)

splits the batch along the mesh's first axis with `jax.shard_map`: each device runs the solve
loop of its B / n_devices problems to completion, without waiting for the others. B is padded
to a multiple of the device count (the last problem repeated, results cut back to B). Inputs
already placed with a `NamedSharding` whose first dimension is split (e.g.
`jax.device_put(targets, NamedSharding(mesh, P("batch")))`) select that mesh without `mesh=`.
The results equal the unsharded ones: every problem's arithmetic is the same.

Several hosts: start every process with `jax.distributed.initialize(coordinator_address=...,
num_processes=..., process_id=...)` (on SLURM or TPU pods the arguments are found
automatically); `jax.devices()` then lists the devices of all hosts and the same `Mesh` spans
them. Each host passes the full `targets` (or builds a global array with
`jax.make_array_from_process_local_data` from its own slice); results come back as global
arrays, of which `fit_batch` fetches the whole (every process gets every result). For very
large B, give each host its own slice and call `fit_batch` with a host-local mesh instead: the
problems are independent, so no communication is needed at all.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, PyTree

from ..raster.renderer import render
from ..raster.scene import Scene
from .least_squares import solve

__all__ = ["BatchFitResult", "fit_batch"]


class BatchFitResult(eqx.Module):
    """What `fit_batch` returns; every field carries the leading batch axis B.

    Attributes:
        params: the fitted parameters, like `params0` (or the fitted `Scene`) with a leading B
            on every array leaf.
        loss: (B,) final loss 0.5 * sum(residual^2) (masked and weighted, as `fit`).
        steps: (B,) solver steps.
        result: the optimistix `RESULTS` of each problem (batched).
        converged: (B,) bool: solver successful and loss finite.
        reason: (B,) index into `diffshade.fitting.bounded_lm.REASONS` of why each solve
            stopped (default solver), else None.
        seconds: wall time of the batch, compilation included.
        devices: number of devices the batch was split over.
    """

    params: PyTree
    loss: np.ndarray
    steps: np.ndarray
    result: Any
    converged: np.ndarray
    reason: np.ndarray | None
    seconds: float
    devices: int = 1

    def __getitem__(self, i):
        """The parameters of problem `i` (a pytree like `params0`)."""
        return jax.tree_util.tree_map(lambda x: x[i], self.params)


def _free_mask(params, free):
    """A tree like `params` with True on the leaves that `free` selects."""
    false_tree = jax.tree_util.tree_map(lambda _: False, params)
    try:
        return eqx.tree_at(free, false_tree,
                           replace_fn=lambda node: jax.tree_util.tree_map(lambda _: True, node))
    except Exception as err:
        raise ValueError(f"`free` must select leaves or sub-trees of `params0`, like the "
                         f"`where` of equinox.tree_at: {err}") from err


def _is_array(x):
    return isinstance(x, jax.Array | np.ndarray)


def _batch_axes(render_fn, params0, targets, free, batched):
    """in_axes for params0: None (shared) or 0 on the free leaves that carry the batch."""
    b = targets.shape[0]
    single = tuple(targets.shape[1:])
    mask = _free_mask(params0, free)
    shape_of = lambda p: tuple(jax.eval_shape(render_fn, p).shape)
    if batched is None:
        try:
            batched = shape_of(params0) != single
        except Exception:
            batched = True
    if not batched:
        return None
    axes = jax.tree_util.tree_map(
        lambda leaf, m: 0 if (m and _is_array(leaf) and jnp.ndim(leaf) > 0
                              and jnp.shape(leaf)[0] == b) else None, params0, mask)
    if not any(a == 0 for a in jax.tree_util.tree_leaves(axes)):
        raise ValueError(
            f"`params0` renders shape {shape_of(params0)} but each target has shape {single}, "
            f"and none of its free leaves has a leading batch axis of size B = {b}")
    first = jax.tree_util.tree_map(lambda leaf, a: leaf[0] if a == 0 else leaf, params0, axes)
    if shape_of(first) != single:
        raise ValueError(f"`params0` with a leading B on its free leaves renders shape "
                         f"{shape_of(first)} per problem, but each target has shape {single}")
    return axes


def _per_problem(x, name, b, target_shape):
    """0 when `x` (mask / weights) carries a leading B, None when shared."""
    if x is None:
        return None
    shape = np.shape(x)
    full = (b,) + tuple(target_shape)
    if len(shape) >= 1 and shape[0] == b and full[:len(shape)] == tuple(shape) and (
            len(shape) >= len(full) - 1):
        return 0
    try:
        np.broadcast_shapes(shape if len(shape) != len(target_shape) - 1 else shape + (1,),
                            tuple(target_shape))
    except ValueError as err:
        raise ValueError(f"`{name}` {shape} must broadcast to one target {tuple(target_shape)} "
                         f"or carry a leading B = {b}: ({b}, ...)") from err
    return None


def _pad(x, axis, b, n):
    """Pad the leading axis from b to n by repeating the last element."""
    if axis != 0 or n == b:
        return x
    reps = jnp.repeat(x[-1:], n - b, axis=0)
    return jnp.concatenate([jnp.asarray(x), reps], 0)


_CACHE: dict = {}


def _compiled(key, build):
    try:
        hash(key)
    except TypeError:
        return build()
    if key not in _CACHE:
        if len(_CACHE) >= 16:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = build()
    return _CACHE[key]


def _mesh_of(targets, mesh, axis):
    if mesh is not None:
        if not isinstance(mesh, Mesh):
            raise TypeError(f"`mesh` must be a jax.sharding.Mesh, got {type(mesh).__name__}")
        axis = axis or mesh.axis_names[0]
        if axis not in mesh.axis_names:
            raise ValueError(f"`axis` {axis!r} is not an axis of `mesh` {mesh.axis_names}")
        return mesh, axis
    sh = getattr(targets, "sharding", None)
    if isinstance(sh, NamedSharding) and len(sh.spec) > 0 and sh.spec[0] is not None:
        spec0 = sh.spec[0]
        return sh.mesh, spec0 if isinstance(spec0, str) else spec0[0]
    return None, None


def fit_batch(render_fn: Callable[[PyTree], Array] | Scene, params0, targets=None, *, free,
              mesh: Mesh | None = None, axis: str | None = None, batched: bool | None = None,
              mask=None, weights=None, progress: bool = False, **solve_kwargs) -> BatchFitResult:
    """Fit B targets at once: `fit_batch(render_fn, params0, targets, free=...)` or
    `fit_batch(scene, targets, free=...)`.

    Args:
        render_fn: params -> image, or a `Scene` (then `params0` is the stack of targets).
        params0: starting parameters shared by all problems, or with a leading B on the free
            leaves (one start per problem).
        targets: (B, ...) the images, each shaped like one render.
        free: the leaves to fit, as `fit`.
        mesh: a `jax.sharding.Mesh`: split the batch across its devices (see the module
            docstring); `axis` names the mesh axis (default its first).
        batched: whether `params0` carries the batch on its free leaves (default: inferred from
            the render's shape).
        mask, weights: shared, or with a leading B.
        progress: print one line when the batch is done.
        **solve_kwargs: passed to `diffshade.fitting.solve` (`bounds`, `solver`, `loss`,
            `huber_delta`, `bounded_colours`, `max_steps`, `rtol`, `atol`, ...).

    Returns:
        A `BatchFitResult` (leading B on every field).
    """
    t0 = time.perf_counter()
    if isinstance(render_fn, Scene):
        if targets is not None:
            raise TypeError("fit_batch(scene, targets, free=...) takes no separate params0")
        scene, targets = render_fn, params0
        params0, call = scene, lambda p, t, **kw: solve(p, t, free=free, **kw)
        shape_fn = lambda s: render(s)
    else:
        if not callable(render_fn):
            raise TypeError(f"`render_fn` must be callable or a Scene, got "
                            f"{type(render_fn).__name__}")
        if targets is None:
            raise TypeError("fit_batch(render_fn, params0, targets, free=...) needs `targets`")
        fn = render_fn
        call = lambda p, t, **kw: solve(fn, p, t, free=free, **kw)
        shape_fn = render_fn
    if "return_solution" in solve_kwargs:
        raise TypeError("`return_solution` is not an option of fit_batch")
    targets = targets if isinstance(targets, jax.Array) else np.asarray(targets)
    if targets.ndim < 1 or targets.shape[0] < 1:
        raise ValueError(f"`targets` must have a leading batch axis B >= 1, got shape "
                         f"{tuple(targets.shape)}")
    if not jnp.issubdtype(targets.dtype, jnp.floating):
        targets = np.asarray(targets, dtype=jnp.result_type(float))
    if not bool(np.all(np.isfinite(np.asarray(targets)))):
        raise ValueError("`targets` must be finite, got NaN or inf (mask such pixels with "
                         "`mask`)")
    b = int(targets.shape[0])
    p_axes = _batch_axes(shape_fn, params0, targets, free, batched)
    m_axis = _per_problem(mask, "mask", b, targets.shape[1:])
    w_axis = _per_problem(weights, "weights", b, targets.shape[1:])
    dev_mesh, dev_axis = _mesh_of(targets, mesh, axis)
    n_dev = 1 if dev_mesh is None else int(dev_mesh.shape[dev_axis])
    n = -(-b // n_dev) * n_dev

    dyn, static = eqx.partition(params0, eqx.is_array)
    dyn_axes = p_axes          # 0 / None per array leaf; None where `dyn` holds no array

    def one(target, dyn_i, m_i, w_i):
        p = eqx.combine(dyn_i, static)
        params, sol = call(p, target, mask=m_i, weights=w_i, return_solution=True,
                           **solve_kwargs)
        stats = sol.stats
        loss = stats.get("loss", jnp.asarray(jnp.nan, target.dtype))
        reason = stats.get("reason", jnp.asarray(-1, jnp.int32))
        ok = (sol.result == optx.RESULTS.successful) & jnp.isfinite(loss)
        p_dyn, _ = eqx.partition(params, eqx.is_array)
        return p_dyn, loss, stats["num_steps"], sol.result, ok, reason

    d_axes = dyn_axes if p_axes is not None else None
    batched_fn = jax.vmap(one, in_axes=(0, d_axes, m_axis, w_axis))
    args = (_pad(jnp.asarray(targets), 0, b, n),
            dyn if p_axes is None else jax.tree_util.tree_map(
                lambda x, a: _pad(x, a, b, n), dyn, dyn_axes),
            None if mask is None else _pad(jnp.asarray(mask), m_axis, b, n),
            None if weights is None else _pad(jnp.asarray(weights), w_axis, b, n))

    def build():
        if dev_mesh is None:
            return jax.jit(batched_fn)
        spec = P(dev_axis)
        specs = (spec,
                 jax.tree_util.tree_map(lambda _: P(), dyn) if p_axes is None else
                 jax.tree_util.tree_map(lambda _, a: spec if a == 0 else P(), dyn,
                                        dyn_axes),
                 None if mask is None else (spec if m_axis == 0 else P()),
                 None if weights is None else (spec if w_axis == 0 else P()))
        return jax.jit(jax.shard_map(batched_fn, mesh=dev_mesh, in_specs=specs,
                                     out_specs=spec, check_vma=False))

    # Compiled runners are kept per (function, free, options, structure, mesh); the entry
    # holds the function and `free` themselves, so that their ids stay theirs.
    key = (id(render_fn), id(free), repr(sorted(solve_kwargs.items())),
           jax.tree_util.tree_structure(dyn), repr(static), repr(d_axes), m_axis, w_axis,
           mask is None, weights is None, dev_mesh, dev_axis)
    entry = _compiled(key, lambda: (render_fn, free, build()))
    runner = entry[2]
    if dev_mesh is not None:
        sharding = NamedSharding(dev_mesh, P(dev_axis))
        replicated = NamedSharding(dev_mesh, P())
        put = lambda x, a: jax.device_put(x, sharding if a == 0 else replicated)
        args = (put(args[0], 0),
                jax.tree_util.tree_map(lambda x: put(x, None), args[1]) if p_axes is None else
                jax.tree_util.tree_map(put, args[1], dyn_axes),
                None if mask is None else put(args[2], m_axis),
                None if weights is None else put(args[3], w_axis))
    p_dyn, loss, steps, result, ok, reason = runner(*args)
    params = eqx.combine(jax.tree_util.tree_map(lambda x: x[:b], p_dyn), static)
    loss = np.asarray(loss)[:b]
    steps = np.asarray(steps)[:b]
    ok = np.asarray(ok)[:b]
    reason = np.asarray(reason)[:b]
    result = jax.tree_util.tree_map(lambda x: x[:b], result)
    seconds = time.perf_counter() - t0
    if progress:
        print(f"  fit_batch: {b} problems on {n_dev} device(s), {int(ok.sum())} converged, "
              f"median loss {np.median(loss):.3e}, {seconds:.2f} s", flush=True)
    return BatchFitResult(params=params, loss=loss, steps=steps, result=result, converged=ok,
                          reason=None if np.all(reason < 0) else reason, seconds=seconds,
                          devices=n_dev)
