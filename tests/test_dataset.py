"""Datasets: `diffshade fit-batch` and `diffshade.fitting.dataset` on a folder of targets.

References: separate `diffshade fit` runs (`fit_scene`, what that command fits) on each
target; the parameters that rendered each target; a real run of the command killed by SIGKILL
while it writes; the file system (what is on disk after each step).
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import diffshade as ds
from diffshade import cli
from diffshade.fitting.dataset import FolderBusy, _Lock, fit_dataset, read_results
from diffshade.fitting.scene_fit import fit_scene
from diffshade.io import save_png

SCENE = """
[geometry]
type = "sphere_gbuffer"
width = 12
height = 12

[[lights]]
position = [1.5, 2.0, 1.0]
ambient = 0.1

[material]
diffuse = {diffuse}
specular = 0.2
shininess = 20.0

[options]
local_viewer = true
"""
FREE = ["material.diffuse"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """12 targets (8-bit PNGs and float .npy alternating) of known diffuse colours."""
    root = tmp_path_factory.mktemp("dataset")
    (root / "start.toml").write_text(SCENE.format(diffuse="0.5"))
    (root / "targets").mkdir()
    truth = {}
    rng = np.random.default_rng(0)
    for i in range(12):
        kd = [round(float(v), 4) for v in rng.uniform(0.2, 0.7, 3)]
        (root / "t.toml").write_text(SCENE.format(diffuse=kd))
        img = np.asarray(ds.render(ds.load_scene(root / "t.toml")))[..., :3]
        name = f"t{i:02d}.png" if i % 2 else f"t{i:02d}.npy"
        if i % 2:
            save_png(root / "targets" / name, img)
        else:
            np.save(root / "targets" / name, img)
        truth[name] = kd
    return root, truth


def _separate(root, name):
    """What `diffshade fit TARGET start.toml --free material.diffuse` fits."""
    scene = ds.load_scene(root / "start.toml")
    target = ds.load_target(root / "targets" / name)
    return fit_scene(scene, target, lambda s: s.material.diffuse, progress=False)


def _run(*args):
    return cli.main(["fit-batch", *[str(a) for a in args], "--no-progress"])


def test_killed_run_resumes_without_loss_or_duplicates(dataset, tmp_path, capsys):
    root, truth = dataset
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "diffshade.cli", "fit-batch", str(root / "targets"),
           str(root / "start.toml"), "--free", "material.diffuse", "-o", str(out),
           "--batch-size", "4", "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and p.poll() is None:
            if (out / "results.jsonl").exists() and (out / "results.jsonl").read_bytes():
                break
            time.sleep(0.05)
        assert p.poll() is None, p.stderr.read()
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        p.stderr.close()
    first = read_results(out / "results.jsonl")
    assert 1 <= len(first) < 12                    # killed part-way
    assert (out / ".lock").exists()                # left by the killed run: stale
    code = _run(root / "targets", root / "start.toml", "--free", "material.diffuse", "-o", out,
                "--batch-size", "4")
    text = capsys.readouterr().out
    assert code == 0, text
    assert f"{len(first)} already recorded" in text
    records = read_results(out / "results.jsonl")
    names = [r["target"] for r in records]
    assert sorted(names) == sorted(truth) and len(set(names)) == 12   # each exactly once
    assert not (out / ".lock").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["targets"] == 12 and summary["fitted"] == 12 - len(first)
    for r in records:
        sep = _separate(root, r["target"])
        np.testing.assert_allclose(r["params"]["material.diffuse"],
                                   np.asarray(sep.params.material.diffuse), rtol=0, atol=1e-9)
        assert r["steps"] == sep.steps and r["converged"] == sep.converged
        assert r["explained"] == sep.explained
        np.testing.assert_allclose(r["params"]["material.diffuse"], truth[r["target"]],
                                   atol=0.01 if r["target"].endswith(".png") else 1e-6)
        fitted = ds.load_scene(out / r["fitted"])
        np.testing.assert_allclose(np.asarray(fitted.material.diffuse),
                                   r["params"]["material.diffuse"], rtol=1e-12)
        assert (r["explained"] is None) == r["target"].endswith(".npy")
    # a finished folder: nothing is refitted
    mtime = (out / "results.jsonl").stat().st_mtime_ns
    assert _run(root / "targets", root / "start.toml", "--free", "material.diffuse",
                "-o", out) == 0
    assert "0 fitted" in capsys.readouterr().out
    assert (out / "results.jsonl").stat().st_mtime_ns == mtime


def test_a_partial_last_line_is_repaired(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text('{"target": "a.png", "loss": 1.0}\n{"target": "b.png", "lo')
    assert [r["target"] for r in read_results(path)] == ["a.png"]
    assert path.read_text().endswith('"lo')                 # reading alone changes nothing
    assert [r["target"] for r in read_results(path, repair=True)] == ["a.png"]
    assert path.read_text() == '{"target": "a.png", "loss": 1.0}\n'
    path.write_text('{"target": "a.png"}\nnot json\n{"target": "c.png"}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_results(path)


_HOLDER = """
import sys, time
from pathlib import Path
from diffshade.fitting.dataset import _Lock
_Lock(Path(sys.argv[1])).acquire()
print("held", flush=True)
time.sleep(120)
"""


def test_a_second_run_on_a_busy_folder_refuses_naming_the_holder(dataset, tmp_path, capsys):
    root, _ = dataset
    out = tmp_path / "out"
    out.mkdir()
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        code = _run(root / "targets", root / "start.toml", "--free", "material.diffuse",
                    "-o", out)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and str(p.pid) in err[0] and "in use" in err[0]
        with pytest.raises(FolderBusy, match=str(p.pid)):
            fit_dataset(root / "targets", ds.load_scene(root / "start.toml"), FREE, out)
        assert not (out / "results.jsonl").exists()
    finally:
        p.kill()
        p.wait(timeout=30)
        p.stdout.close()
    lock = _Lock(out).acquire()                  # the holder is dead: its lock is taken over
    assert json.loads((out / ".lock").read_text())["pid"] == os.getpid()
    lock.release()
    assert not (out / ".lock").exists()


def test_bad_input_exits_2_naming_the_culprit(dataset, tmp_path, capsys):
    root, _ = dataset
    start = root / "start.toml"

    def bad(folder, *culprits):
        code = _run(folder, start, "--free", "material.diffuse", "-o", tmp_path / "o")
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
        for c in culprits:
            assert c in err[0], err[0]

    bad(tmp_path / "missing", "missing", "does not exist")
    (tmp_path / "empty").mkdir()
    bad(tmp_path / "empty", "no PNG or .npy")
    other = tmp_path / "other"
    other.mkdir()
    np.save(other / "a.npy", np.zeros((12, 12, 3)))
    np.save(other / "b.npy", np.zeros((10, 12, 3)))
    bad(other, "b.npy", "12x10")
    (other / "b.npy").unlink()
    (other / "c.png").write_bytes(b"not a png")
    bad(other, "c.png")
    (other / "c.png").write_bytes(b"")
    bad(other, "c.png", "empty")
    (other / "c.png").unlink()
    code = _run(other, start, "--free", "material.colour", "-o", tmp_path / "o")
    assert code == 2 and "material.colour" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.jsonl").exists()


def test_two_processes_write_one_results_file_equal_to_separate_fits(dataset, tmp_path):
    """`diffshade fit-batch --coordinator ... --num-processes 2 --process-id I` on loopback, two
    CPU devices per process: one results file, each target once, equal to separate fits."""
    import shutil
    import socket

    root, _ = dataset
    folder = tmp_path / "four"
    folder.mkdir()
    for name in ("t01.png", "t03.png", "t05.png", "t07.png"):
        shutil.copy(root / "targets" / name, folder / name)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "diffshade.cli", "fit-batch", str(folder),
           str(root / "start.toml"), "--free", "material.diffuse", "-o", str(out),
           "--batch-size", "4", "--no-progress", "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2"]
    procs = [subprocess.Popen(cmd + ["--process-id", str(i)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:                   # a dead peer must not leave the other hanging
            if p.poll() is None:
                p.kill()
                p.communicate()
    for p, (_, e) in zip(procs, outs, strict=True):
        assert p.returncode == 0, e[-3000:]
    assert "process 0 of 2, 4 devices in all" in outs[0][0]
    records = read_results(out / "results.jsonl")
    assert sorted(r["target"] for r in records) == sorted(os.listdir(folder))
    for r in records:
        sep = _separate(root, r["target"])
        np.testing.assert_allclose(r["params"]["material.diffuse"],
                                   np.asarray(sep.params.material.diffuse), rtol=0, atol=1e-9)
        np.testing.assert_allclose(r["stderr"]["material.diffuse"],
                                   np.asarray(sep.stderr.material.diffuse), rtol=1e-9)
        assert r["steps"] == sep.steps and r["explained"] == sep.explained
