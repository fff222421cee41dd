"""One process of a multi-process `fit_batch` (tests/test_distributed.py; not public API).

    JAX_PLATFORMS=cpu XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
        python -m diffshade.fitting._distributed_child --coordinator 127.0.0.1:PORT \\
        --num-processes 2 --process-id I --out result_I.npz

joins JAX's distributed runtime (`initialize_distributed`), fits the batch of `problem()`
over a mesh of every process's devices and writes what it got back (the full results, in
every process) to `--out` (an .npz). Without `--coordinator` it runs alone, on a mesh of its
own devices. A second fit takes the same batch as a global array that each process builds
from its own rows (`jax.make_array_from_process_local_data`). The problem lives here so
that the test's single-process reference fits the same numbers.

The problem: `gbuffer_batch_case(8)` (an 8x8 sphere G-buffer, free diffuse and shininess),
`batch` targets from `numpy.random.default_rng(seed)` with Gaussian noise of known sigma
(0.01), so that every problem gets error bars, a reduced chi^2 and its verdict.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

SIGMA = 0.01


def problem(batch: int = 8, seed: int = 0):
    """(case, noisy targets (batch, 8, 8, 3), fit_batch keywords)."""
    from ._demo_cases import gbuffer_batch_case

    case = gbuffer_batch_case(8)
    rng = np.random.default_rng(seed)
    _, _, clean = case.targets(rng, batch)
    noisy = clean + SIGMA * rng.normal(size=clean.shape)
    return case, noisy, dict(free=case.free, noise=SIGMA)


def summary(res) -> dict[str, np.ndarray]:
    """The arrays of a `BatchFitResult` of `problem()` to compare (host numpy)."""
    out = {
        "diffuse": res.params[1].diffuse, "shininess": res.params[1].shininess,
        "loss": res.loss, "steps": res.steps, "converged": res.converged,
        "reduced_chi2": res.reduced_chi2, "explained": res.explained,
        "covariance": res.covariance, "stderr_diffuse": res.stderr[1].diffuse,
        "stderr_shininess": res.stderr[1].shininess,
        "stderr_inflated": res.stderr_inflated,
    }
    return {k: np.asarray(v) for k, v in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coordinator", default=None)
    ap.add_argument("--num-processes", type=int, default=None)
    ap.add_argument("--process-id", type=int, default=None)
    ap.add_argument("--timeout", type=int, default=120)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    from .batch import fit_batch, initialize_distributed

    index, count = 0, 1
    if args.coordinator is not None:
        index, count = initialize_distributed(args.coordinator, args.num_processes,
                                              args.process_id, timeout=args.timeout)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    case, targets, kwargs = problem(args.batch)
    res = fit_batch(case.render, case.p0, targets, mesh=mesh, **kwargs)
    out = summary(res)
    # the same batch as a global array that each process builds from its own rows only: its
    # sharding selects the mesh, and the results are the same
    sharding = NamedSharding(mesh, P("batch"))
    rows = [ix[0] for ix in sharding.addressable_devices_indices_map(targets.shape).values()]
    lo, hi = min(r.start or 0 for r in rows), max(r.stop for r in rows)
    placed = jax.make_array_from_process_local_data(sharding, targets[lo:hi], targets.shape)
    again = summary(fit_batch(case.render, case.p0, placed, **kwargs))
    out["presharded_diff"] = np.asarray(max(
        float(np.max(np.abs(again[k].astype(float) - out[k].astype(float)))) for k in out))
    out.update(process_index=np.asarray(index), process_count=np.asarray(count),
               devices=np.asarray(res.devices), global_devices=np.asarray(len(jax.devices())),
               local_devices=np.asarray(jax.local_device_count()))
    tmp = args.out + ".tmp.npz"
    np.savez(tmp, **out)
    os.replace(tmp, args.out)
    print(f"process {index} of {count}: {res.devices} devices, {len(res.loss)} problems, "
          f"{res.seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
