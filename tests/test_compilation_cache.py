"""Tests of diffshade's persistent compilation cache (diffshade/_compilation_cache.py).

References: the same render computed in fresh processes with an empty cache (compiled as without
a cache, then stored) and with the filled cache (loaded): the images must be bit-identical.
JAX's own configuration, read back in each process, tells which folder is in use.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np

import diffshade as ds

_CHILD = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    import diffshade as ds
    from diffshade import transforms as T
    info = {"dir": ds.compilation_cache.cache_dir(),
            "min_time": jax.config.jax_persistent_cache_min_compile_time_secs}
    if sys.argv[2] == "config":
        print("RESULT " + json.dumps(info))
        raise SystemExit
    mesh = ds.icosphere(2)
    mesh = ds.Mesh(mesh.vertices.astype(jnp.float32), mesh.faces)
    light = ds.PointLight(position=jnp.asarray([1.0, 2.0, 2.0], jnp.float32))
    mat = ds.Material(diffuse=jnp.asarray([0.8, 0.4, 0.2], jnp.float32),
                      shininess=jnp.asarray(30.0, jnp.float32))
    img = ds.render(mesh, [light], mat, model_view=np.asarray(T.translate((0, 0, -3)), np.float32),
                    projection=np.asarray(T.perspective(45.0, 1.0, 0.5, 10.0), np.float32),
                    width=40, height=32, shading="phong")
    np.save(sys.argv[1], np.asarray(img))
    print("RESULT " + json.dumps(info))
""")


def _run(tmp_path, name, env_updates, what="render"):
    env = {k: v for k, v in os.environ.items()
           if k not in ("DIFFSHADE_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(env_updates)
    out = tmp_path / f"{name}.npy"
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(out), what], env=env, capture_output=True,
                          text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")][0]
    return (np.load(out) if what == "render" else None), json.loads(line[7:])


def test_cached_compilation_gives_identical_images_and_the_switches_work(tmp_path):
    cache = tmp_path / "cache"
    _, info_off = _run(tmp_path, "off", {"DIFFSHADE_COMPILATION_CACHE": "0"}, "config")
    assert info_off["dir"] is None and info_off["min_time"] == 1.0      # JAX left alone
    # an empty cache: everything is compiled as without one, then stored
    cold, info_cold = _run(tmp_path, "cold", {"DIFFSHADE_COMPILATION_CACHE": str(cache)})
    assert info_cold["dir"] == str(cache) and info_cold["min_time"] == 0.0
    stored = sorted(os.listdir(cache))
    assert len(stored) >= 3                      # count, rasterize and shade at least
    executables = sorted(os.listdir(cache / "diffshade-executables"))
    # the rasterizer's setup and pixel programs, the shading's vertex and fragment stages
    assert sorted(n.split("-")[0] for n in executables) == ["_fragment_stage", "_pixels",
                                                            "_triangle_setup", "_vertex_stage"]
    warm, info_warm = _run(tmp_path, "warm", {"DIFFSHADE_COMPILATION_CACHE": str(cache)})
    assert info_warm["dir"] == str(cache)
    assert sorted(os.listdir(cache)) == stored   # everything was found: nothing new written
    assert sorted(os.listdir(cache / "diffshade-executables")) == executables
    assert cold[..., 3].sum() > 100              # something was drawn
    np.testing.assert_array_equal(warm, cold)    # loaded executables compute the same bits
    # unreadable executables are dropped and the programs compiled again, past JAX's own cache
    # (which still holds them, as after an upgrade of diffshade changes the executables' key):
    # an executable JAX's cache returns cannot be serialized again, so taking it from there
    # would leave these files missing for every later process
    for name in executables:
        (cache / "diffshade-executables" / name).write_bytes(b"not an executable")
    broken, _ = _run(tmp_path, "broken", {"DIFFSHADE_COMPILATION_CACHE": str(cache)})
    np.testing.assert_array_equal(broken, cold)
    assert sorted(os.listdir(cache / "diffshade-executables")) == executables
    assert all((cache / "diffshade-executables" / name).read_bytes() != b"not an executable"
               for name in executables)
    stamps = {n: (cache / "diffshade-executables" / n).stat().st_mtime_ns for n in executables}
    healed, _ = _run(tmp_path, "healed", {"DIFFSHADE_COMPILATION_CACHE": str(cache)})
    np.testing.assert_array_equal(healed, cold)
    # the next process loads them as they are (a file that failed to load would be rewritten)
    assert {n: (cache / "diffshade-executables" / n).stat().st_mtime_ns
            for n in executables} == stamps
    # the default folder follows XDG_CACHE_HOME; a user's own JAX folder is respected
    _, info_xdg = _run(tmp_path, "xdg", {"XDG_CACHE_HOME": str(tmp_path / "xdg")}, "config")
    assert info_xdg["dir"] == str(tmp_path / "xdg" / "diffshade" / "jax")
    _, info_user = _run(tmp_path, "user", {"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "mine")},
                        "config")
    assert info_user["dir"] == str(tmp_path / "mine") and info_user["min_time"] == 1.0


def test_enable_and_disable_at_run_time(tmp_path, monkeypatch):
    cc = ds.compilation_cache
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cc.default_cache_dir() == tmp_path / "x" / "diffshade" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert str(cc.default_cache_dir()).endswith(os.path.join(".cache", "diffshade", "jax"))
    saved = (jax.config.jax_compilation_cache_dir, cc._owned)
    try:
        folder = cc.enable(tmp_path / "rt")
        assert folder == str(tmp_path / "rt") == cc.cache_dir()
        assert (tmp_path / "rt").is_dir() and (os.stat(tmp_path / "rt").st_mode & 0o077) == 0
        cc.disable()
        assert cc.cache_dir() is None
        (tmp_path / "file.txt").write_text("not a folder")
        assert cc.enable(tmp_path / "file.txt" / "sub") is None and cc.cache_dir() is None
    finally:
        if saved[0] is None:
            cc.disable()
        else:
            cc.enable(saved[0]) if saved[1] else jax.config.update("jax_compilation_cache_dir",
                                                                   saved[0])
