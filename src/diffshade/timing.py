"""Timing helpers shared by the benchmarks and experiments.

Figures on a shared machine drift by tens of percent between runs, so compare systems in the same
run (`interleaved` alternates them repetition by repetition) and quote ratios. JAX dispatches
asynchronously: every call here waits for its result (`jax.block_until_ready`) before the clock
stops.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import jax

__all__ = ["median_ms", "first_and_median_ms", "interleaved_ms", "interleaved_wall_cpu_ms"]


def _run(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def median_ms(fn: Callable[[], object], reps: int = 5, warmup: int = 1) -> float:
    """Median wall time of `fn()` in milliseconds over `reps` calls, after `warmup` calls."""
    if reps < 1:
        raise ValueError(f"`reps` must be >= 1, got {reps}")
    for _ in range(warmup):
        _run(fn)
    return statistics.median(_run(fn) for _ in range(reps)) * 1e3


def first_and_median_ms(fn: Callable[[], object], reps: int = 5) -> tuple[float, float]:
    """(first call, median of the next `reps`) in milliseconds; their difference is roughly the
    compilation time of a jitted `fn`."""
    first = _run(fn)
    return first * 1e3, median_ms(fn, reps, warmup=0)


def interleaved_ms(fns: dict[str, Callable[[], object]], reps: int = 5,
                   warmup: int = 1) -> dict[str, float]:
    """Median milliseconds of each function, called in alternation (one repetition of each in
    turn), so that a change in the machine's load affects all of them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            _run(fn)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            times[name].append(_run(fn))
    return {name: statistics.median(ts) * 1e3 for name, ts in times.items()}


def interleaved_wall_cpu_ms(fns: dict[str, Callable[[], object]], reps: int = 5,
                            warmup: int = 1) -> dict[str, tuple[float, float]]:
    """`interleaved_ms` with CPU time as well: {name: (median wall ms, median CPU ms)}. CPU time
    is `time.process_time` (every thread of this process, so work that a library runs on its
    own threads in this process counts too); on a loaded machine it is the steadier figure."""
    if reps < 1:
        raise ValueError(f"`reps` must be >= 1, got {reps}")
    for fn in fns.values():
        for _ in range(warmup):
            _run(fn)
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            c0 = time.process_time()
            wall[name].append(_run(fn))
            cpu[name].append(time.process_time() - c0)
    return {name: (statistics.median(wall[name]) * 1e3, statistics.median(cpu[name]) * 1e3)
            for name in fns}
