"""Batched fits: B independent least-squares problems in one compiled, vmapped solve.

`fit_batch(render_fn, params0, targets, free=...)` or `fit_batch(scene, targets, free=...)`
fits every target of a stack (B, H, W, C) with the same free leaves, by `jax.vmap` over
`diffshade.fitting.solve` (the pure core of `fit`, default solver the bounded
Levenberg-Marquardt; `solve`'s keywords pass through: `bounds`, `solver`, `weights`, `loss`,
`max_steps`, ...). `params0` (or the scene) is shared by all problems, or carries a leading B on
its free leaves (one start per problem); `mask`, `weights` and `noise` are shared or carry a
leading B. `targets` may also be a `Target` whose image has a leading B (its mask, noise and
censoring shared or per problem), or a list of B `Target`s.

Scenes. A G-buffer scene is shaded directly. A mesh scene is sized on the host for every
problem before anything is traced (the rasterizer cannot count its slots under a trace), as
`fit(scene, ...)` sizes one problem (`diffshade.fitting.scene_problem.batch_scene_render`):

* no free leaf moves coverage (materials, lights, ambient, background): the scene is rasterized
  once for the whole batch (the problems differ only in free leaves, so their coverage is the
  same) and only shading runs inside the solve;
* free camera or geometry leaves: each problem's start is counted (B starts when they carry a
  leading B), the tile side is the one with the least work for the largest count, and the
  static slot capacity is the largest of the problems' own capacities (each twice its start's
  count, rounded up, or `capacity=`). Each problem keeps its own capacity as a traced limit: a
  trial point beyond it renders as NaN and is rejected, as in that problem's separate fit.
  Problems that end near their limit are listed in `notes` (and warned about).

Spare slots and the tile side do not change the arithmetic of a frame that fits, so every
problem's result equals its separate `fit` (to rounding, the same step count).

Inside a vmapped while loop every problem keeps stepping until the last one stops (the finished
ones are frozen, their values do not change), so a batch costs about B times the slowest
problem's steps, in one kernel launch per step instead of B.

Error bars and goodness of fit. After the solve, each problem's covariance, standard errors
and identifiability are computed on the host exactly as its separate `fit` computes them
(`diffshade.fitting.uncertainty`, at its solution, one Jacobian per problem; the compiled
Jacobian is shared by the batch): `covariance` (B, n, n), `stderr` (a pytree like `params`),
`identifiability`. With a known noise (a `Target` with `noise`, or `noise=`), every problem
gets `reduced_chi2` and `explained` from `diffshade.fitting.goodness.goodness_of_fit`, with p
its determined directions (as `fit`), and a problem its model does not explain has its error
bars inflated by its reduced chi^2 (`stderr_inflated`). `uncertainty=False` skips the error
bars (then p counts every free component, as `fit(..., uncertainty=False)`).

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

Several processes, on one host or several (JAX's distributed runtime). Every process calls
`initialize_distributed(...)` (a wrapper of `jax.distributed.initialize`) before anything
touches a device; `jax.devices()` then lists the devices of every process, and the same call

    ds.fit_batch(render_fn, params0, targets, free=free,
                 mesh=jax.sharding.Mesh(jax.devices(), ("batch",)))

in every process, with the same arguments, splits the batch over all of them. Each process
passes the full `targets` (every process places its own devices' slices; an input that is
already a global array, e.g. built with `jax.make_array_from_process_local_data` from each
process's own rows, is gathered whole first) and gets the full results: they are gathered
with `jax.experimental.multihost_utils.process_allgather`, a collective, so every process must
make the same `fit_batch` calls in the same order (a process that skips one leaves the others
waiting). Results equal a single-process `fit_batch` of the same batch (every problem's
arithmetic is the same). Writing files is then for one process to do (`jax.process_index() ==
0`). The error bars are computed by every process for every problem (host work, one Jacobian
per problem).

* Several GPUs of one host: one process sees them all, so a plain `Mesh(jax.devices(),
  ("batch",))` needs no distributed runtime. One process per GPU works too:
  `CUDA_VISIBLE_DEVICES=i` or `initialize_distributed(..., local_device_ids=[i])` per
  process, with `coordinator="localhost:PORT"`, `num_processes=N`, `process_id=i`.
* A SLURM cluster: `srun --ntasks=N [--gpus-per-task=1] python script.py`, where the script
  calls `initialize_distributed()` with no arguments: JAX reads the coordinator (the first
  node of the step, a port derived from the job id), the process count and each process's
  id from SLURM's environment (`SLURM_STEP_NODELIST`, `SLURM_NTASKS`, `SLURM_PROCID`,
  `SLURM_LOCALID`, `SLURM_JOB_ID`). Open MPI's `mpirun` likewise.
* Elsewhere: give every process `coordinator="HOST:PORT"` (process 0's host, a free port),
  `num_processes` and its own `process_id` (the `diffshade fit-batch --coordinator HOST:PORT
  --num-processes N --process-id I` options). `timeout` bounds the wait for the others at
  start-up.
* CPU processes (tests, clusters without GPUs): JAX's gloo collectives (the default in JAX
  0.10); `XLA_FLAGS=--xla_force_host_platform_device_count=K` before jax is imported gives each
  process K devices. tests/test_distributed.py runs 2 processes x 4 CPU devices on 127.0.0.1.

For very large B there is also the alternative without any communication: give each process
its own slice of the batch and call `fit_batch` with a mesh of its own devices
(`jax.local_devices()`), then merge the results; the problems are independent.
"""

from __future__ import annotations

import inspect
import itertools
import time
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, PyTree

from ..raster.scene import Scene
from . import least_squares as _ls
from . import uncertainty as _unc
from .goodness import goodness_of_fit, inflate
from .least_squares import prepare_target, solve
from .scene_problem import (
    SceneRender,
    UserRender,
    batch_scene_render,
    capacity_note,
    check_target_shape,
)
from .targets import Target, censored_residual

__all__ = ["BatchFitResult", "fit_batch", "initialize_distributed"]


class BatchFitResult(eqx.Module):
    """What `fit_batch` returns; every field carries the leading batch axis B.

    Attributes:
        params: the fitted parameters, like `params0` (or the fitted `Scene`) with a leading B
            on every array leaf.
        loss: (B,) final loss 0.5 * sum(residual^2) (masked, weighted and whitened by the
            noise, as `fit`).
        steps: (B,) solver steps.
        result: the optimistix `RESULTS` of each problem (batched).
        converged: (B,) bool: solver successful and loss finite.
        reason: (B,) index into `diffshade.fitting.bounded_lm.REASONS` of why each solve
            stopped (default solver), else None.
        seconds: wall time of the batch, compilation included.
        devices: number of devices the batch was split over.
        reduced_chi2: (B,) reduced chi^2 of each problem when the noise is known, else None.
        explained: (B,) whether each problem's model explains its target (the chi-squared test
            of `diffshade.fitting.goodness`; None entries where too few samples), else None.
        goodness: a tuple of B `Goodness` (the whole test of each problem), else None.
        capacity: the static chunk-slot capacity of a mesh scene batch that rasterizes inside
            the solve, else None; `limits` (B,) each problem's own capacity.
        notes: (problem index, sentence) for every problem whose fitted scene needs at least
            95% of its slot capacity (the fit may have stopped at that limit).
        covariance: (B, n, n) each problem's Gauss-Newton covariance of its free parameters,
            as `FitResult.covariance` of its separate `fit` (same order, units, inf rows of
            undetermined parameters, inflation); NaN for a problem whose loss is not finite.
            None with `uncertainty=False`.
        stderr: a pytree like `params` (leading B): standard errors on the free leaves, 0 on
            the fixed ones, as `FitResult.stderr`; None with `uncertainty=False`.
        stderr_inflated: (B,) bool: `covariance` and `stderr` of that problem were scaled by
            its reduced chi^2 (known noise, model not explaining the target), as `fit`.
        identifiability: a tuple of B `Identifiability` (None entries for non-finite losses),
            else None.
    """

    params: PyTree
    loss: np.ndarray
    steps: np.ndarray
    result: Any
    converged: np.ndarray
    reason: np.ndarray | None
    seconds: float
    devices: int = 1
    reduced_chi2: np.ndarray | None = None
    explained: np.ndarray | None = None
    goodness: tuple | None = None
    capacity: int | None = None
    limits: np.ndarray | None = None
    notes: tuple = ()
    covariance: np.ndarray | None = None
    stderr: PyTree | None = None
    stderr_inflated: np.ndarray | None = None
    identifiability: tuple | None = None

    def __getitem__(self, i):
        """The parameters of problem `i` (a pytree like `params0`)."""
        return _problem(self.params, i)


def _problem(params, i):
    """Problem i of batched results: every array leaf indexed at i (others, static, as
    they are)."""
    return jax.tree_util.tree_map(lambda x: x[i] if eqx.is_array(x) else x, params)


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


def _batch_axes(render_fn, params0, b, single, free, batched):
    """in_axes for params0: None (shared) or 0 on the free leaves that carry the batch.

    `batched`: None (True when params0 does not render one target's shape), a bool (True: the
    free leaves with a leading B carry it; where B equals a leaf's own length, e.g. B = 3 and a
    (3,) colour, the largest set of them whose slices render one target's shape), or a
    function selecting the leaves that carry B (like `free`)."""
    mask = _free_mask(params0, free)
    shape_of = lambda p: tuple(jax.eval_shape(render_fn, p).shape)  # noqa: E731
    if callable(batched):
        chosen = _free_mask(params0, batched)
        axes = jax.tree_util.tree_map(
            lambda leaf, m, c: 0 if (c and _is_array(leaf) and jnp.ndim(leaf) > 0
                                     and jnp.shape(leaf)[0] == b) else None,
            params0, mask, chosen)
        if not any(a == 0 for a in jax.tree_util.tree_leaves(axes)):
            raise ValueError(f"`batched` selects no leaf with a leading batch axis of size "
                             f"B = {b}")
        if any(jax.tree_util.tree_leaves(jax.tree_util.tree_map(
                lambda c, m: c and not m, chosen, mask))):
            raise ValueError("`batched` selects leaves that `free` does not: only free leaves "
                             "may differ between the problems")
        renders = shape_of(_take(params0, axes, 0))
        if renders != single:
            raise ValueError(f"`params0` with a leading B on the leaves `batched` selects "
                             f"renders shape {renders} per problem, but each target has shape "
                             f"{single}")
        return axes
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
    leaves, treedef = jax.tree_util.tree_flatten(axes, is_leaf=lambda x: x is None)
    candidates = [i for i, a in enumerate(leaves) if a == 0]
    if not candidates:
        raise ValueError(
            f"`params0` renders shape {shape_of(params0)} but each target has shape {single}, "
            f"and none of its free leaves has a leading batch axis of size B = {b}")
    renders = None
    for k in range(len(candidates), 0, -1):
        for subset in itertools.combinations(candidates, k):
            trial = treedef.unflatten([0 if i in subset else None
                                       for i in range(len(leaves))])
            try:
                renders = shape_of(_take(params0, trial, 0))
            except Exception:
                continue
            if renders == single:
                return trial
    raise ValueError(f"`params0` with a leading B on its free leaves renders shape "
                     f"{renders if renders is not None else 'nothing (it fails)'} per problem, "
                     f"but each target has shape {single}")


def _take(tree, axes, i):
    """Problem `i` of `tree`: its leaves with axis 0 in `axes` indexed at i."""
    return jax.tree_util.tree_map(lambda leaf, a: leaf[i] if a == 0 else leaf, tree, axes)


def _per_problem(x, name, b, target_shape):
    """0 when `x` (mask / weights) carries a leading B, None when shared."""
    if x is None:
        return None
    shape = np.shape(x)
    full = (b,) + tuple(target_shape)
    if len(shape) >= 1 and shape[0] == b and full[:len(shape)] == tuple(shape) and (
            len(shape) >= len(full) - 1):
        return 0
    if len(shape) == len(full) and shape[0] == b:
        try:
            np.broadcast_shapes(shape[1:], tuple(target_shape))
            return 0
        except ValueError:
            pass
    try:
        np.broadcast_shapes(shape if len(shape) != len(target_shape) - 1 else shape + (1,),
                            tuple(target_shape))
    except ValueError as err:
        raise ValueError(f"`{name}` {shape} must broadcast to one target {tuple(target_shape)} "
                         f"or carry a leading B = {b}: ({b}, ...)") from err
    return None


def _noise_axis(x, name, b, target_shape):
    """(value, axis) of a noise (or censoring) array: a (B,) vector that does not broadcast to
    one target is one value per problem (reshaped to (B, 1, ..., 1))."""
    if x is None:
        return None, None
    shape = np.shape(x)
    if len(shape) == 1 and shape[0] == b and b > 1:
        try:
            np.broadcast_shapes(shape, tuple(target_shape))
        except ValueError:
            return jnp.reshape(jnp.asarray(x), (b,) + (1,) * len(target_shape)), 0
    return x, _per_problem(x, name, b, target_shape)


def _expanded(m, ndim):
    """A mask over the leading axes of an ndim-array, with trailing unit axes."""
    return np.reshape(m, np.shape(m) + (1,) * (ndim - np.ndim(m)))


def _host_field(x, axis, i, shape):
    """Problem i's value of a noise or censoring field, broadcast to one target's `shape`
    (host)."""
    return np.broadcast_to(np.asarray(x if axis is None else x[i]), shape)


def _stack_targets(items):
    """A list of `Target`s as one Target with a leading B on every field."""
    images = [np.asarray(t.image) for t in items]
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise ValueError(f"the targets of a batch must share one shape, got {sorted(shapes)}")
    shape = images[0].shape

    def stack(field, fill, dtype):
        vals = [getattr(t, field) for t in items]
        if all(v is None for v in vals):
            return None
        if fill is None and any(v is None for v in vals):
            raise ValueError(f"`{field}` is known for some targets of the batch and not for "
                             f"others; give every target a `{field}` or none")
        return np.stack([np.broadcast_to(fill if v is None else
                                         _expanded(np.asarray(v, dtype), len(shape)),
                                         shape).astype(dtype) for v in vals])

    return Target(image=np.stack(images), mask=stack("mask", True, bool),
                  noise=stack("noise", None, np.float64),
                  censored=stack("censored", 0, np.int8))


def _batch_target(targets, noise):
    """(images (B, ...), Target or None, its in_axes or None): the stack of targets; a
    `Target` (given, stacked from a list, or made for `noise=`) carries the per-problem or
    shared mask, noise and censoring."""
    is_target = isinstance(targets, Target)
    if (isinstance(targets, list | tuple) and targets
            and all(isinstance(t, Target) for t in targets)):
        targets, is_target = _stack_targets(targets), True
    images = targets.image if is_target else targets
    images = images if isinstance(images, jax.Array) else np.asarray(images)
    if images.ndim < 1 or images.shape[0] < 1:
        raise ValueError(f"`targets` must have a leading batch axis B >= 1, got shape "
                         f"{tuple(images.shape)}")
    if not jnp.issubdtype(images.dtype, jnp.floating):
        images = np.asarray(images, dtype=jnp.result_type(float))
    if not is_target and noise is None:
        return images, None, None
    b, single = int(images.shape[0]), tuple(images.shape[1:])
    mask, censored = (targets.mask, targets.censored) if is_target else (None, None)
    noise = noise if noise is not None else (targets.noise if is_target else None)
    m_axis = _per_problem(mask, "targets.mask", b, single)
    noise, n_axis = _noise_axis(noise, "noise", b, single)
    if noise is not None and not isinstance(noise, jax.core.Tracer):
        sig = np.asarray(noise, dtype=np.float64)
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ValueError("`noise` must be finite and > 0 everywhere")
    censored, c_axis = _noise_axis(censored, "targets.censored", b, single)
    tgt = Target(image=images, mask=mask, noise=noise, censored=censored)
    return images, tgt, Target(image=0, mask=m_axis, noise=n_axis, censored=c_axis)


def _check_finite(images, masks):
    """ValueError unless `images` are finite wherever every mask in `masks` ((value, axis),
    per problem or shared) keeps them."""
    bad = ~np.isfinite(np.asarray(images))
    if not bad.any():
        return
    full = images.shape
    for m, axis in masks:
        if m is None:
            continue
        m = np.asarray(m, bool)
        keep = (np.broadcast_to(_expanded(m, len(full)), full) if axis == 0 else
                np.broadcast_to(_expanded(m, len(full) - 1), full[1:]))
        bad = bad & keep
    if bad.any():
        raise ValueError("`targets` must be finite where they are used, got NaN or inf (mask "
                         "such pixels with `mask`)")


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


def _spans_processes(mesh: Mesh) -> bool:
    """Whether `mesh` holds devices of other processes (a multi-process run)."""
    me = jax.process_index()
    return any(d.process_index != me for d in mesh.devices.flat)


def _gather_global(tree):
    """`tree` with every array leaf that spans other processes' devices fetched whole (host
    numpy, in every process: `process_allgather`, a collective)."""
    spans = lambda x: isinstance(x, jax.Array) and not x.is_fully_addressable  # noqa: E731
    if not any(spans(x) for x in jax.tree_util.tree_leaves(tree)):
        return tree
    return jax.tree_util.tree_map(
        lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)) if spans(x)
        else x, tree)


def _global_array(x, sharding):
    """A global array of `sharding` (spanning several processes) from `x`, the same full
    value in every process: each process places its own devices' slices."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return x if x.sharding == sharding else jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, timeout: int = 300,
                           local_device_ids=None) -> tuple[int, int]:
    """Join JAX's distributed runtime: (process index, process count).

    Calls `jax.distributed.initialize(coordinator, num_processes, process_id,
    initialization_timeout=timeout)` before anything else touches a device. With all three
    None, JAX finds them in the environment: SLURM (`srun`), Open MPI, TPU pods, or
    `JAX_COORDINATOR_ADDRESS` with the others given. `coordinator` is "host:port" of process
    0 (which serves it); every process passes the same one. `timeout` (seconds) bounds the
    wait for the other processes at start-up. A second call in a process that is already
    initialized returns its index and count unchanged. CPU processes communicate through
    gloo (JAX's default CPU collectives, set here unless another was chosen).

    After it, `jax.devices()` lists every process's devices: pass
    `mesh=jax.sharding.Mesh(jax.devices(), ("batch",))` to `fit_batch` in every process, with
    the same arguments in the same order (see the module docstring)."""
    if jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {}
    if local_device_ids is not None:
        kwargs["local_device_ids"] = local_device_ids
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id, initialization_timeout=int(timeout),
                               **kwargs)
    return jax.process_index(), jax.process_count()


class _SceneProblem(eqx.Module):
    """The render of one problem of a scene batch: params are (scene, (fragments, limit)), the
    shared coverage or None and the problem's own slot limit or None. Hashable (static)."""

    core: SceneRender = eqx.field(static=True)

    def __call__(self, params):
        scene, (fragments, limit) = params
        return self.core(scene, fragments, limit)


def _on_scene(where):
    """`where` (a function of the scene) as a function of (scene, extra)."""
    return lambda params: where(params[0])


def _scene_bounds(bounds):
    """`bounds` triples whose `where` selects from the scene, for params (scene, extra)."""
    if bounds is None:
        return None
    items = [bounds] if (isinstance(bounds, tuple) and len(bounds) == 3
                         and callable(bounds[0])) else bounds
    try:
        return [(_on_scene(w), lo, hi) for w, lo, hi in items]
    except (TypeError, ValueError) as err:
        raise TypeError("`bounds` must be a sequence of (where, lower, upper) triples, e.g. "
                        "[(lambda s: s.lights[0].position, (-3, -3, -1), (3, 3, 4))]") from err


def _none_tree(tree):
    return jax.tree_util.tree_map(lambda _: None, tree)


def _goodness(raw, scale, tgt, t_axes, ps):
    """One `Goodness` per problem from its residuals and whitening at the solution; `ps[i]`
    the determined parameters of problem i (its dof is samples - p, as in `fit`)."""
    out = []
    shape = raw.shape[1:]
    for i in range(raw.shape[0]):
        sigma = _host_field(tgt.noise, t_axes.noise, i, shape)
        censor = (None if tgt.censored is None
                  else _host_field(tgt.censored, t_axes.censored, i, shape))
        out.append(goodness_of_fit(raw[i], scale[i], sigma, censor, ps[i]))
    return tuple(out)


_SOLVE_DEFAULTS = {k: v.default for k, v in inspect.signature(solve).parameters.items()
                   if v.default is not inspect.Parameter.empty}


def _problem_target(images, tgt, t_axes, i):
    """Problem i's target: its image, or a `Target` with its mask, noise and censoring."""
    if tgt is None:
        return images[i]
    pick = lambda x, a: None if x is None else (x[i] if a == 0 else x)  # noqa: E731
    return Target(image=images[i], mask=pick(tgt.mask, t_axes.mask),
                  noise=pick(tgt.noise, t_axes.noise),
                  censored=pick(tgt.censored, t_axes.censored))


def _error_bars(core, extra, params, free, images, tgt, t_axes, mask, m_axis, weights, w_axis,
                loss, solve_kwargs, known_noise):
    """Per problem, on the host, what `fit` computes after its solve: ([(covariance, stderr,
    Identifiability) or None], [p]) with p the determined directions (the goodness's dof).

    Each problem is set up as its separate fit sets it up (`least_squares.setup_problem`, at the
    fitted values instead of the start), so its Jacobian, covariance and error bars are that
    fit's; the compiled Jacobian is shared by all problems (same shapes and static structure),
    so each costs one Jacobian evaluation."""
    opts = {**_SOLVE_DEFAULTS, **solve_kwargs}
    solver = _ls.default_solver(opts["solver"], opts["rtol"], opts["atol"], opts["jacobian"],
                                 opts["linear_solver"])
    b = int(loss.shape[0])
    out, ps = [], []
    for i in range(b):
        p_i = _problem(params, i)
        n_free = sum(int(np.size(v)) for v in jax.tree_util.tree_leaves(free(p_i)))
        if not np.isfinite(loss[i]):
            out.append(None)
            ps.append(n_free)
            continue
        setup = _ls.setup_problem(core, extra, p_i, _problem_target(images, tgt, t_axes, i), free,
                                  None if mask is None else (mask[i] if m_axis == 0 else mask),
                                  None if weights is None else (weights[i] if w_axis == 0 else weights),
                                  opts["loss"], opts["huber_delta"], opts["bounded_colours"],
                                  opts["bounds"], solver, False)
        cov, stderr, ident = _unc.uncertainty(setup, setup.y0, float(loss[i]),
                                              sigma2=1.0 if known_noise else None)
        out.append((cov, stderr, ident))
        ps.append(int(np.sum(ident.relative > ident.tolerance)))
    return out, ps


def _stack_error_bars(bars, params, free, good):
    """(covariance (B, n, n), stderr pytree with leading B, identifiabilities, inflated (B,))
    from the per-problem error bars (None for a non-finite loss: NaN on its free parameters);
    inflated by the reduced chi^2 where the known noise does not explain the target, as `fit`
    (scipy's curve_fit(absolute_sigma=False) scaling)."""
    b = len(bars)
    first = _problem(params, 0)
    n = sum(int(np.size(v)) for v in jax.tree_util.tree_leaves(free(first)))
    inflated = np.zeros((b,), bool)
    covs, errs, idents = [], [], []
    for i, item in enumerate(bars):
        if item is None:
            p_i = _problem(params, i)
            covs.append(np.full((n, n), np.nan))
            errs.append(jax.tree_util.tree_map(
                lambda m, x: np.full(np.shape(x), np.nan if m else 0.0),
                _free_mask(p_i, free), p_i))
            idents.append(None)
            continue
        cov, se, ident = item
        cov, se, inflated[i] = inflate(cov, se, None if good is None else good[i])
        covs.append(cov)
        errs.append(se)
        idents.append(ident)
    stderr = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x, float) for x in xs]),
                                    *errs)
    return np.stack(covs), stderr, tuple(idents), inflated


def fit_batch(render_fn: Callable[[PyTree], Array] | Scene, params0, targets=None, *, free,
              mesh: Mesh | None = None, axis: str | None = None, batched: bool | None = None,
              mask=None, weights=None, noise=None, capacity: int | None = None,
              progress: bool = False, uncertainty: bool = True,
              **solve_kwargs) -> BatchFitResult:
    """Fit B targets at once: `fit_batch(render_fn, params0, targets, free=...)` or
    `fit_batch(scene, targets, free=...)`.

    Args:
        render_fn: params -> image, or a `Scene` (then `params0` is the stack of targets):
            a G-buffer scene, or a mesh scene sized on the host for every problem (see the
            module docstring).
        params0: starting parameters shared by all problems, or with a leading B on the free
            leaves (one start per problem); the same for the scene of the scene form.
        targets: (B, ...) the images, each shaped like one render ((H, W, 3) or (H, W, 4) for
            a scene); or a `Target` whose image has a leading B (mask, noise, censored shared
            or with a leading B); or a list of B `Target`s (stacked).
        free: the leaves to fit, as `fit`.
        mesh: a `jax.sharding.Mesh`: split the batch across its devices (see the module
            docstring); `axis` names the mesh axis (default its first).
        batched: whether `params0` (the scene) carries the batch on its free leaves (default:
            True when params0 does not render one target's shape), or a function selecting
            the free leaves that carry it. With True, the free leaves with a leading B carry
            it, or where B equals a leaf's own length (B = 3 and (3,) colours) the largest set
            of them whose slices render one target's shape. Say it when a batched start
            happens to render one target's shape too.
        mask, weights: shared, or with a leading B (a mask is and-ed with a Target's own).
        noise: the per-sample standard deviation (overrides a Target's): shared (a scalar or
            broadcastable to one target), one per problem ((B,), unless that also broadcasts
            to one target), or with a leading B. Gives `reduced_chi2` and `explained`.
        capacity: chunk slots of a mesh scene batch whose free leaves move coverage, every
            problem's limit (default: each problem's own, twice its start's count); as `fit`.
        progress: print one line when the batch is done.
        uncertainty: compute each problem's `covariance`, `stderr` and `identifiability` at its
            solution, as its separate `fit` does (on the host after the solve: one Jacobian per
            problem, compiled once for the batch); the goodness of fit then counts the
            determined directions of each problem, as `fit`.
        **solve_kwargs: passed to `diffshade.fitting.solve` (`bounds`, `solver`, `loss`,
            `huber_delta`, `bounded_colours`, `max_steps`, `rtol`, `atol`, ...).

    Returns:
        A `BatchFitResult` (leading B on every field). Each problem's result equals its
        separate `fit` (to rounding, with the same step count), error bars and goodness of fit
        included. In a multi-process run (a `mesh` over several processes' devices) every
        process gets every result.
    """
    t0 = time.perf_counter()
    if "return_solution" in solve_kwargs:
        raise TypeError("`return_solution` is not an option of fit_batch")
    if "target" in solve_kwargs:
        raise TypeError("fit_batch takes the stack of targets as `targets`")
    scene_form = isinstance(render_fn, Scene)
    if scene_form:
        if targets is not None:
            raise TypeError("fit_batch(scene, targets, free=...) takes no separate params0")
        scene, targets = render_fn, params0
    else:
        if not callable(render_fn):
            raise TypeError(f"`render_fn` must be callable or a Scene, got "
                            f"{type(render_fn).__name__}")
        if targets is None:
            raise TypeError("fit_batch(render_fn, params0, targets, free=...) needs `targets`")
        if capacity is not None:
            raise ValueError("`capacity` applies to fit_batch(scene, targets, ...) with a mesh "
                             "scene; a render_fn sizes its own rasterization")
    images, tgt, t_axes = _batch_target(targets, noise)
    dev_mesh, dev_axis = _mesh_of(images, mesh, axis)
    # inputs that are global arrays of a multi-process run: every process gets the whole
    # (a collective, in the same order in every process); they are placed again below
    if scene_form:
        images, tgt, mask, weights, scene = _gather_global((images, tgt, mask, weights, scene))
    else:
        images, tgt, mask, weights, params0 = _gather_global((images, tgt, mask, weights,
                                                              params0))
    b, single = int(images.shape[0]), tuple(images.shape[1:])
    m_axis = _per_problem(mask, "mask", b, single)
    w_axis = _per_problem(weights, "weights", b, single)
    _check_finite(images, [(mask, m_axis)] + ([] if tgt is None else
                                              [(tgt.mask, t_axes.mask)]))

    plan = None
    if scene_form:
        channels = check_target_shape(scene, single)
        probe = SceneRender(channels, 64, 8)      # shapes only: a traced rasterization
        s_axes = _batch_axes(lambda s: probe(s, None), scene, b, single, free, batched)
        starts = [scene] if s_axes is None else [_take(scene, s_axes, i) for i in range(b)]
        plan = batch_scene_render(starts, single, free, capacity, b)
        limits = None if plan.limits is None else jnp.asarray(plan.limits)
        params0 = (scene, (plan.fragments, limits))
        p_axes = (_none_tree(scene) if s_axes is None else s_axes,
                  (_none_tree(plan.fragments), None if limits is None else 0))
        if not any(a == 0 for a in jax.tree_util.tree_leaves(p_axes)):
            p_axes = None
        fn, fn_free = _SceneProblem(plan.render), _on_scene(free)
        kwargs = dict(solve_kwargs)
        if "bounds" in kwargs:
            kwargs["bounds"] = _scene_bounds(kwargs["bounds"])
        key_fn = fn
    else:
        p_axes = _batch_axes(render_fn, params0, b, single, free, batched)
        fn, fn_free, kwargs, key_fn = render_fn, free, solve_kwargs, id(render_fn)
    known_noise = tgt is not None and tgt.noise is not None
    n_dev = 1 if dev_mesh is None else int(dev_mesh.shape[dev_axis])
    n = -(-b // n_dev) * n_dev

    dyn, static = eqx.partition(params0, eqx.is_array)
    dyn_axes = p_axes          # 0 / None per array leaf; None where `dyn` holds no array

    def one(target, dyn_i, m_i, w_i):
        p = eqx.combine(dyn_i, static)
        params, sol = solve(fn, p, target, free=fn_free, mask=m_i, weights=w_i,
                            return_solution=True, **kwargs)
        stats = sol.stats
        image = target.image if tgt is not None else target
        loss = stats.get("loss", jnp.asarray(jnp.nan, image.dtype))
        reason = stats.get("reason", jnp.asarray(-1, jnp.int32))
        ok = (sol.result == optx.RESULTS.successful) & jnp.isfinite(loss)
        p_dyn, _ = eqx.partition(params, eqx.is_array)
        out = (p_dyn, loss, stats["num_steps"], sol.result, ok, reason)
        if known_noise:
            # the residuals and whitening at the solution, as `fit` forms them
            img, scale, censor, _ = prepare_target(target, m_i, w_i, None, image.shape)
            raw = censored_residual(fn(params) - img, censor)
            out = out + (raw, scale)
        return out

    d_axes = dyn_axes if p_axes is not None else None
    batched_fn = jax.vmap(one, in_axes=(0 if tgt is None else t_axes, d_axes, m_axis, w_axis))
    pad = lambda x, a: x if x is None else _pad(jnp.asarray(x), a, b, n)  # noqa: E731
    args = (pad(images, 0) if tgt is None else
            Target(image=pad(tgt.image, 0), mask=pad(tgt.mask, t_axes.mask),
                   noise=pad(tgt.noise, t_axes.noise),
                   censored=pad(tgt.censored, t_axes.censored)),
            dyn if p_axes is None else jax.tree_util.tree_map(
                lambda x, a: _pad(x, a, b, n), dyn, dyn_axes),
            None if mask is None else pad(mask, m_axis),
            None if weights is None else pad(weights, w_axis))

    def build():
        if dev_mesh is None:
            return jax.jit(batched_fn)
        spec = P(dev_axis)
        specs = (spec if tgt is None else
                 jax.tree_util.tree_map(lambda _, a: spec if a == 0 else P(), tgt, t_axes),
                 jax.tree_util.tree_map(lambda _: P(), dyn) if p_axes is None else
                 jax.tree_util.tree_map(lambda _, a: spec if a == 0 else P(), dyn,
                                        dyn_axes),
                 None if mask is None else (spec if m_axis == 0 else P()),
                 None if weights is None else (spec if w_axis == 0 else P()))
        return jax.jit(jax.shard_map(batched_fn, mesh=dev_mesh, in_specs=specs,
                                     out_specs=spec, check_vma=False))

    # Compiled runners are kept per (function, free, options, structure, mesh); the entry
    # holds the function and `free` themselves, so that their ids stay theirs.
    key = (key_fn, id(free), repr(sorted(solve_kwargs.items())),
           jax.tree_util.tree_structure(dyn), repr(static), repr(d_axes), m_axis, w_axis,
           mask is None, weights is None, dev_mesh, dev_axis,
           None if tgt is None else (jax.tree_util.tree_structure(tgt), repr(t_axes)))
    entry = _compiled(key, lambda: (render_fn, free, build()))
    runner = entry[2]
    multi = dev_mesh is not None and _spans_processes(dev_mesh)
    if dev_mesh is not None:
        sharding = NamedSharding(dev_mesh, P(dev_axis))
        replicated = NamedSharding(dev_mesh, P())

        def put(x, a):
            where = sharding if a == 0 else replicated
            return _global_array(x, where) if multi else jax.device_put(x, where)
        args = (put(args[0], 0) if tgt is None else
                jax.tree_util.tree_map(put, args[0], t_axes),
                jax.tree_util.tree_map(lambda x: put(x, None), args[1]) if p_axes is None else
                jax.tree_util.tree_map(put, args[1], dyn_axes),
                None if mask is None else put(args[2], m_axis),
                None if weights is None else put(args[3], w_axis))
    outs = runner(*args)
    if multi:
        # global arrays spanning other processes' devices: every process gathers the whole
        # (a collective: every process reaches this point in the same order)
        outs = jax.tree_util.tree_map(jnp.asarray, multihost_utils.process_allgather(outs, tiled=True))
    p_dyn, loss, steps, result, ok, reason = outs[:6]
    params = eqx.combine(jax.tree_util.tree_map(lambda x: x[:b], p_dyn), static)
    if scene_form:
        params = params[0]
    loss = np.asarray(loss)[:b]
    steps = np.asarray(steps)[:b]
    ok = np.asarray(ok)[:b]
    reason = np.asarray(reason)[:b]
    result = jax.tree_util.tree_map(lambda x: x[:b], result)

    bars = None
    if uncertainty:
        if scene_form:
            core, extra = plan.render, plan.fragments
        else:
            core, extra = UserRender(render_fn), None
        bars, ps = _error_bars(core, extra, params, free, images, tgt, t_axes, mask, m_axis,
                               weights, w_axis, loss, solve_kwargs, known_noise)
    else:
        first = _problem(params, 0)
        ps = [sum(int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(free(first)))] * b

    red = explained = good = None
    if known_noise:
        raw, scale = (np.asarray(x, dtype=np.float64)[:b] for x in outs[6:8])
        good = _goodness(raw, scale, tgt, t_axes, ps)
        red = np.array([g.reduced_chi2 for g in good])
        flags = [g.explained for g in good]
        explained = (np.array(flags, bool) if all(f is not None for f in flags)
                     else np.array(flags, object))

    cov = stderr = ident = None
    inflated = np.zeros((b,), bool)
    if bars is not None:
        cov, stderr, ident, inflated = _stack_error_bars(bars, params, free, good)

    notes = ()
    if plan is not None and plan.limits is not None:
        notes = tuple((i, note) for i in range(b) if (note := capacity_note(
            SceneRender(plan.render.channels, int(plan.limits[i]), plan.render.chunk),
            _problem(params, i))))
        if notes:
            warnings.warn("fit_batch: " + "; ".join(f"problem {i}: {s}" for i, s in notes),
                          RuntimeWarning, stacklevel=2)
    seconds = time.perf_counter() - t0
    if progress:
        print(f"  fit_batch: {b} problems on {n_dev} device(s), {int(ok.sum())} converged, "
              f"median loss {np.median(loss):.3e}, {seconds:.2f} s", flush=True)
    return BatchFitResult(params=params, loss=loss, steps=steps, result=result, converged=ok,
                          reason=None if np.all(reason < 0) else reason, seconds=seconds,
                          devices=n_dev, reduced_chi2=red, explained=explained, goodness=good,
                          capacity=None if plan is None or plan.limits is None else
                          plan.render.capacity,
                          limits=None if plan is None else plan.limits, notes=notes,
                          covariance=cov, stderr=stderr, stderr_inflated=inflated,
                          identifiability=ident)
