"""fit_batch over two processes on JAX's distributed runtime (loopback, gloo CPU collectives).

Two child processes (`python -m diffshade.fitting._distributed_child`), each with 4 simulated
CPU devices (XLA_FLAGS set in the child's environment before jax is imported), join one
runtime on 127.0.0.1 and fit a batch of 8 problems over the 8 devices of both. Reference:
every process must get the full results, equal in both processes and equal to a plain
single-process `fit_batch` of the same batch (here, in the test's process) to 1e-9: the same
arithmetic per problem. A child that dies can leave its peer waiting in a collective, so both
are killed after a deadline and the test fails instead of hanging.
"""

import os
import socket
import subprocess
import sys
import time

import numpy as np

import diffshade as ds
from diffshade.fitting import _distributed_child as child

DEADLINE = 240          # seconds for both children, compilation included


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_children(tmp_path, n=2):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    coordinator = f"127.0.0.1:{_free_port()}"
    procs, outs = [], []
    for i in range(n):
        out = tmp_path / f"result_{i}.npz"
        log = open(tmp_path / f"log_{i}.txt", "w")  # noqa: SIM115 (closed below)
        procs.append((subprocess.Popen(
            [sys.executable, "-m", "diffshade.fitting._distributed_child", "--coordinator",
             coordinator, "--num-processes", str(n), "--process-id", str(i), "--timeout", "120",
             "--out", str(out)], env=env, stdout=log, stderr=subprocess.STDOUT), log))
        outs.append(out)
    return procs, outs


def _wait(procs, deadline):
    end = time.monotonic() + deadline
    try:
        for p, _ in procs:
            p.wait(timeout=max(end - time.monotonic(), 1))
    except subprocess.TimeoutExpired:
        pass
    finally:
        for p, log in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            log.close()
    return [p.returncode for p, _ in procs]


def test_two_processes_split_the_batch_and_each_gets_every_result(tmp_path):
    procs, outs = _run_children(tmp_path)
    # meanwhile, the single-process reference (one CPU device)
    case, targets, kwargs = child.problem()
    ref = child.summary(ds.fit_batch(case.render, case.p0, targets, **kwargs))
    codes = _wait(procs, DEADLINE)
    logs = "\n".join(f"--- process {i} (exit {c}):\n" + (tmp_path / f"log_{i}.txt").read_text()[-3000:]
                     for i, c in enumerate(codes))
    assert codes == [0, 0], logs
    got = [dict(np.load(o)) for o in outs]
    for i, g in enumerate(got):
        assert int(g["process_index"]) == i and int(g["process_count"]) == 2
        assert int(g["local_devices"]) == 4 and int(g["global_devices"]) == 8
        assert int(g["devices"]) == 8                          # the batch spans both processes
        assert float(g["presharded_diff"]) == 0.0              # inputs built from local rows
    assert ref["converged"].all() and ref["explained"].dtype == bool
    assert set(ref) < set(got[0])
    for key, want in ref.items():
        np.testing.assert_array_equal(got[0][key], got[1][key], err_msg=key)
        if want.dtype == bool or np.issubdtype(want.dtype, np.integer):
            np.testing.assert_array_equal(got[0][key], want, err_msg=key)
        else:
            np.testing.assert_allclose(got[0][key], want, rtol=1e-9, atol=1e-15, err_msg=key)
