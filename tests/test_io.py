"""Atomic writers (diffshade.io): hidden temporary files, swept when their writer was killed.

Reference: the file system itself (what `os.listdir` shows), and a real writer process killed by
SIGKILL in the middle of its write.
"""

import os
import signal
import subprocess
import sys

import numpy as np

from diffshade.io import save_json, save_npy, sweep_temporary

_WRITER = """
import sys, time
import diffshade.io as io

def write(tmp):
    with open(tmp, "w") as fh:
        fh.write("partial")
    print("writing", flush=True)
    time.sleep(120)

io._atomic(sys.argv[1], write, ".json")
"""


def test_a_killed_writer_leaves_a_hidden_file_that_the_next_write_sweeps(tmp_path):
    save_json(tmp_path / "done.json", {"a": 1})
    p = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path / "r.json")],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "writing"
        left = [n for n in os.listdir(tmp_path) if n != "done.json"]
        assert len(left) == 1 and left[0].startswith(".r.json.tmp-"), left    # hidden
        # a live writer's file is not swept
        assert sweep_temporary(tmp_path) == [] and len(os.listdir(tmp_path)) == 2
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
        p.stdout.close()
    assert not (tmp_path / "r.json").exists()                 # never half-written
    save_npy(tmp_path / "b.npy", np.zeros(3))                  # the next write sweeps
    assert sorted(os.listdir(tmp_path)) == ["b.npy", "done.json"]


def test_a_failed_write_leaves_nothing(tmp_path):
    import diffshade.io as io

    def boom(tmp):
        with open(tmp, "w") as fh:
            fh.write("x")
        raise RuntimeError("disk full")

    try:
        io._atomic(tmp_path / "x.json", boom, ".json")
    except RuntimeError:
        pass
    assert os.listdir(tmp_path) == []

