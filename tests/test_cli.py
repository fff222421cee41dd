"""The `diffshade` command end to end in temporary folders: every subcommand, its outputs, and
bad input (exit status 2, one line naming the culprit, no traceback).

Most cases call `diffshade.cli.main(argv)` in this process (fast); one runs the installed
console script in a subprocess.
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import diffshade as ds
from diffshade import cli
from diffshade.io import load_png, save_png

MESH_SCENE = """
[geometry]
type = "tetra_sphere"
subdivisions = 1

[[lights]]
position = [1.0, 2.0, 3.0]

[material]
diffuse = [0.8, 0.2, 0.2]
specular = 0.4
shininess = 12.0

[camera]
eye = [0.0, 0.0, 3.0]
width = 24
height = 20

[options]
shading = "phong"
"""

GBUFFER_SCENE = """
[geometry]
type = "sphere_gbuffer"
width = 32
height = 32

[[lights]]
position = [{x}, 2.0, 1.0]
ambient = 0.1

[material]
diffuse = {diffuse}
specular = {specular}
shininess = 20.0

[options]
local_viewer = true
"""


@pytest.fixture(autouse=True)
def _keep_precision(monkeypatch):
    # the commands choose float32 / float64; in this process the suite's setting stays
    monkeypatch.setattr(cli, "_x64", lambda enable: None)


def run(capsys, *args):
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def assert_bad(capsys, args, *culprits):
    code, out, err = run(capsys, *args)
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error" in lines[0] and "Traceback" not in err
    for c in culprits:
        assert c in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("command", [[], ["demo"], ["render"], ["fit"], ["contour"],
                                     ["isosurface"]])
def test_help(capsys, command):
    code, out, _ = run(capsys, *command, "--help")
    assert code == 0
    assert "Usage: diffshade" in out


def test_render(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(MESH_SCENE)
    code, out, err = run(capsys, "render", scene, "-o", tmp_path / "img" / "s.png")
    assert code == 0, err
    img = load_png(tmp_path / "img" / "s.png")
    assert img.shape == (20, 24, 4)
    assert img[10, 12, 0] > 0.2 and img[0, 0, 3] == 0.0      # sphere in the middle, clear corner
    assert not list(tmp_path.glob("img/*.tmp*"))


def test_render_bad_input(tmp_path, capsys):
    assert_bad(capsys, ["render", tmp_path / "nope.toml"], "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text(MESH_SCENE.replace("specular = 0.4", "specularity = 0.4"))
    assert_bad(capsys, ["render", bad], "bad.toml", "material.specularity")
    good = tmp_path / "s.toml"
    good.write_text(MESH_SCENE)
    assert_bad(capsys, ["render", good, "-o", tmp_path / "s.jpg"], "s.jpg")
    assert_bad(capsys, ["render", good, "--shading", "toon"], "--shading", "toon")


@pytest.fixture()
def fit_case(tmp_path):
    true = tmp_path / "true.toml"
    # dim enough that an 8-bit target is not clipped
    true.write_text(GBUFFER_SCENE.format(x=2.0, diffuse="[0.7, 0.3, 0.2]", specular=0.2))
    start = tmp_path / "start.toml"
    start.write_text(GBUFFER_SCENE.format(x=1.0, diffuse="0.5", specular=0.2))
    target = tmp_path / "target.npy"
    np.save(target, np.asarray(ds.render(ds.load_scene(true)))[..., :3])
    return tmp_path, start, target


def test_fit(fit_case, capsys):
    tmp_path, start, target = fit_case
    png = tmp_path / "target.png"                                   # an 8-bit target
    save_png(png, np.load(target))
    out_toml = tmp_path / "res" / "fitted.toml"
    code, out, err = run(capsys, "fit", png, start, "--free", "material.diffuse",
                         "--free", "lights[0].position", "-o", out_toml)
    assert code == 0, err
    assert out.count("step") >= 3                                 # progress per step
    fitted = ds.load_scene(out_toml)
    np.testing.assert_allclose(np.asarray(fitted.material.diffuse), [0.7, 0.3, 0.2], atol=0.01)
    np.testing.assert_allclose(np.asarray(fitted.lights[0].position), [2.0, 2.0, 1.0],
                               atol=0.05)
    assert (tmp_path / "res" / "fitted_comparison.png").is_file()
    assert (tmp_path / "res" / "fitted_loss.png").is_file()


def test_fit_bad_input(fit_case, capsys):
    tmp_path, start, target = fit_case
    o = ["-o", tmp_path / "f.toml"]
    assert_bad(capsys, ["fit", target, start, "--free", "lights[3].position", *o],
               "lights[3].position")
    assert_bad(capsys, ["fit", target, start, "--free", "material.colour", *o], "material.colour")
    assert_bad(capsys, ["fit", target, start, "--free", "material", *o], "'material'")
    assert_bad(capsys, ["fit", target, start, "--free", "lights[0]..x", *o], "lights[0]..x")
    assert_bad(capsys, ["fit", tmp_path / "none.png", start, "--free", "material.diffuse", *o],
               "none.png")
    small = tmp_path / "small.npy"
    np.save(small, np.zeros((8, 8, 3)))
    assert_bad(capsys, ["fit", small, start, "--free", "material.diffuse", *o], "small.npy",
               "8x8")
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    assert_bad(capsys, ["fit", junk, start, "--free", "material.diffuse", *o], "junk.png")
    assert_bad(capsys, ["fit", target, start, "--free", "material.diffuse", "-o",
                        tmp_path / "f.json"], "f.json")
    assert_bad(capsys, ["fit", target, start, "--free", "material.diffuse", "--max-steps", "0",
                        *o], "--max-steps")
    assert_bad(capsys, ["fit", target, start, *o], "--free")
    assert not (tmp_path / "f.toml").exists()



OBJECTS_SCENE = """
[[lights]]
position = [1.0, 2.0, 3.0]
ambient = 0.1

[camera]
eye = [0.0, 0.0, 4.0]
width = 24
height = 20

[options]
shading = "phong"

[[objects]]
[objects.geometry]
type = "icosphere"
subdivisions = 1
radius = 0.5
[objects.material]
diffuse = [0.8, 0.2, 0.2]
[objects.transform]
translation = [0.4, 0.0, 0.5]

[[objects]]
[objects.geometry]
type = "icosphere"
subdivisions = 1
[objects.material]
diffuse = {diffuse}
specular = 0.3
shininess = 15.0
[objects.transform]
translation = [-0.3, 0.0, -0.5]
"""


@pytest.fixture()
def objects_case(tmp_path):
    true = tmp_path / "true.toml"
    true.write_text(OBJECTS_SCENE.format(diffuse="[0.2, 0.6, 0.3]"))
    start = tmp_path / "start.toml"
    start.write_text(OBJECTS_SCENE.format(diffuse="0.5"))
    target = tmp_path / "target.npy"
    np.save(target, np.asarray(ds.render(ds.load_scene(true)))[..., :3])
    return tmp_path, start, target


def test_fit_a_material_of_one_of_several_objects(objects_case, capsys):
    # reference: the scene that rendered the target (the far ball's diffuse colour), at the
    # fixed poses of the scene file; the near ball occludes part of it
    tmp_path, start, target = objects_case
    out_toml = tmp_path / "res" / "fitted.toml"
    code, out, err = run(capsys, "fit", target, start, "--free", "objects[1].material.diffuse",
                         "-o", out_toml)
    assert code == 0, err
    assert "objects[1].material.diffuse = " in out
    fitted = ds.load_scene(out_toml)
    assert len(fitted.objects) == 2
    np.testing.assert_allclose(np.asarray(fitted.objects[1].material.diffuse), [0.2, 0.6, 0.3],
                               atol=1e-6)
    np.testing.assert_array_equal(np.asarray(fitted.objects[1].transform.translation),
                                  [-0.3, 0.0, -0.5])


def test_fit_a_translation(objects_case, capsys):
    # without edge gradients a pose fit may converge poorly: only that it runs, exits 0 or 3
    # and writes the fitted scene with a finite translation
    tmp_path, start, target = objects_case
    out_toml = tmp_path / "pose.toml"
    code, out, err = run(capsys, "fit", target, start, "--free",
                         "objects[0].transform.translation", "--max-steps", "3", "-o", out_toml)
    assert code in (0, 3), err
    assert "moves geometry, a pose or the camera" in out
    fitted = ds.load_scene(out_toml)
    assert np.isfinite(np.asarray(fitted.objects[0].transform.translation)).all()
    assert (tmp_path / "pose_comparison.png").is_file()
    # a one-object scene names its pose without the objects[0] prefix too (the selector
    # `--free` builds; the fit itself is the one above)
    from diffshade.scene_file import leaf_selector

    one = tmp_path / "one.toml"
    one.write_text(MESH_SCENE + "\n[transform]\ntranslation = [0.1, 0.0, 0.0]\n")
    scene_one = ds.load_scene(one)
    picked = leaf_selector(scene_one, "transform.translation")(scene_one)
    assert picked is scene_one.objects[0].transform.translation
    np.testing.assert_array_equal(np.asarray(picked), [0.1, 0.0, 0.0])
    assert_bad(capsys, ["fit", target, start, "--free", "objects[2].transform.translation",
                        "-o", tmp_path / "f.toml"], "objects[2]", "2 entries")
    assert_bad(capsys, ["fit", target, start, "--free", "material.diffuse", "-o",
                        tmp_path / "f.toml"], "material.diffuse", "objects")

def _field(tmp_path):
    y, x = np.mgrid[-1.5:1.5:61j, -2.0:2.0:81j]
    f = (x**2 + y**2 + 1.0) ** 2 - 4 * x**2 - 0.8**4          # Cassini, two ovals
    np.save(tmp_path / "f.npy", f)
    np.savez(tmp_path / "f.npz", other=np.zeros(3), cassini=f)
    return f


def test_contour_json_csv_and_image(tmp_path, capsys):
    f = _field(tmp_path)
    code, out, err = run(capsys, "contour", tmp_path / "f.npy", "--level", "0", "-o",
                         tmp_path / "c.json")
    assert code == 0, err
    data = json.loads((tmp_path / "c.json").read_text())
    lines = [np.asarray(c) for c in data["contours"][0]["lines"]]
    assert len(lines) == 2
    ref = ds.find_contours(f, 0.0)
    for a, b in zip(lines, ref, strict=True):
        np.testing.assert_allclose(a, b)
    assert (tmp_path / "c.png").is_file()

    code, _, err = run(capsys, "contour", tmp_path / "f.npz", "--key", "cassini", "--levels",
                       "3", "--level", "0", "-o", tmp_path / "c.csv", "--overlay",
                       tmp_path / "ov.png")
    assert code == 0, err
    rows = (tmp_path / "c.csv").read_text().splitlines()
    assert rows[0] == "level,line,vertex,row,col"
    levels = {float(r.split(",")[0]) for r in rows[1:]}
    assert len(levels) == 4 and 0.0 in levels
    assert (tmp_path / "ov.png").is_file()

    img = np.zeros((20, 30))
    img[5:15, 8:22] = 1.0
    save_png(tmp_path / "square.png", img)
    code, _, err = run(capsys, "contour", tmp_path / "square.png", "-o", tmp_path / "sq.json")
    assert code == 0, err
    sq = json.loads((tmp_path / "sq.json").read_text())
    assert sq["levels"] == [0.5] and len(sq["contours"][0]["lines"]) == 1


def test_contour_bad_input(tmp_path, capsys):
    _field(tmp_path)
    f = tmp_path / "f.npy"
    assert_bad(capsys, ["contour", tmp_path / "missing.npy"], "missing.npy")
    assert_bad(capsys, ["contour", f, "--level", "nan"], "--level", "nan")
    assert_bad(capsys, ["contour", f, "--level", "abc"], "--level", "abc")
    assert_bad(capsys, ["contour", f, "--levels", "0"], "--levels")
    assert_bad(capsys, ["contour", tmp_path / "f.npz", "--key", "nope"], "nope")
    np.save(tmp_path / "v.npy", np.zeros((3, 3, 3)))
    assert_bad(capsys, ["contour", tmp_path / "v.npy"], "v.npy", "2-D")
    assert_bad(capsys, ["contour", f, "-o", tmp_path / "c.txt"], "c.txt")
    (tmp_path / "broken.npy").write_bytes(b"\x93NUMPY garbage")
    assert_bad(capsys, ["contour", tmp_path / "broken.npy"], "broken.npy")


def test_isosurface(tmp_path, capsys):
    trimesh = pytest.importorskip("trimesh")
    x = np.linspace(-1, 1, 24)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    np.save(tmp_path / "ball.npy", 0.7 - np.sqrt(X**2 + Y**2 + Z**2))
    h = float(x[1] - x[0])
    for ext in ("ply", "obj"):
        out = tmp_path / f"ball.{ext}"
        code, _, err = run(capsys, "isosurface", tmp_path / "ball.npy", "--level", "0",
                           "--spacing", h, h, h, "-o", out)
        assert code == 0, err
        m = trimesh.load(out, force="mesh", process=False)
        v, f, _, _ = ds.marching_cubes(np.load(tmp_path / "ball.npy"), 0.0, spacing=(h, h, h))
        assert len(m.faces) == len(f)
        np.testing.assert_allclose(np.sort(np.asarray(m.vertices), 0),
                                   np.sort(np.asarray(v), 0), atol=1e-6)
    assert trimesh.load(tmp_path / "ball.ply", process=True).is_watertight


def test_isosurface_bad_input(tmp_path, capsys):
    np.save(tmp_path / "vol.npy", np.random.default_rng(0).random((6, 6, 6)))
    np.save(tmp_path / "flat.npy", np.zeros((6, 6)))
    v = tmp_path / "vol.npy"
    assert_bad(capsys, ["isosurface", tmp_path / "nothing.npy"], "nothing.npy")
    assert_bad(capsys, ["isosurface", tmp_path / "flat.npy"], "flat.npy", "3-D")
    assert_bad(capsys, ["isosurface", v, "--level", "5"], "--level")
    assert_bad(capsys, ["isosurface", v, "--level", "inf"], "--level")
    assert_bad(capsys, ["isosurface", v, "--spacing", "1", "0", "1"], "--spacing")
    assert_bad(capsys, ["isosurface", v, "-o", tmp_path / "m.xyz"], "m.xyz")


def test_demo_one_section(tmp_path, capsys):
    code, out, err = run(capsys, "demo", "--out", tmp_path / "demo", "--only", "contours")
    assert code == 0, err
    assert "[1/1] contours" in out
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    figures = summary["sections"]["contours"]["figures"]
    assert figures == ["cassini.png", "contours_dem.png"]
    assert summary["sections"]["contours"]["cassini_curve_counts"] == {"b=0.8": 2, "b=1": 1,
                                                                       "b=1.2": 1}
    index = (tmp_path / "demo" / "index.html").read_text()
    for name in figures:
        assert (tmp_path / "demo" / name).is_file() and f'src="{name}"' in index


def test_demo_bad_input(tmp_path, capsys):
    assert_bad(capsys, ["demo", "--only", "teapots"], "teapots")
    (tmp_path / "file").write_text("")
    assert_bad(capsys, ["demo", "--out", tmp_path / "file"], "--out")
    assert_bad(capsys, ["nosuchcommand"], "nosuchcommand")


def test_console_script_reports_one_line(tmp_path):
    exe = shutil.which("diffshade", path=os.path.dirname(sys.executable)) or shutil.which(
        "diffshade")
    cmd = [exe] if exe else [sys.executable, "-m", "diffshade.cli"]
    scene = tmp_path / "s.toml"
    scene.write_text("glow = 1\n" + MESH_SCENE)
    p = subprocess.run(cmd + ["render", str(scene)], capture_output=True, text=True,
                       timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "Traceback" not in p.stderr
    assert "`glow`" in p.stderr and "s.toml" in p.stderr


def test_the_command_starts_without_jax():
    """`diffshade --help` must not wait for JAX: importing the command (and the package) loads
    neither JAX nor the package's subpackages; the first use of a name does."""
    code = ("import sys, diffshade.cli, diffshade; "
            "assert 'jax' not in sys.modules, 'jax imported'; "
            "assert 'diffshade.raster' not in sys.modules; "
            "diffshade.render; assert 'jax' in sys.modules; "
            "import jax; assert jax.config.jax_compilation_cache_dir is not None "
            "or diffshade.compilation_cache.cache_dir() is None")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    from diffshade.raster.renderer import SHADINGS

    assert cli.SHADINGS == SHADINGS            # the command's own copy of the choices


def test_unwritable_outputs_and_out_of_range_levels_fail_before_any_work(tmp_path, capsys,
                                                                         monkeypatch):
    """An output the folder will not take (a /proc path) and a level outside the field's range
    end with one line and exit 2, before the command does its work (the work function is never
    called)."""
    if not os.path.isdir("/proc") or os.access("/proc", os.W_OK) and _writes("/proc"):
        pytest.skip("needs a folder that refuses new files (/proc)")
    import diffshade.fitting.least_squares as ls

    called = []
    monkeypatch.setattr(ls, "fit", lambda *a, **k: called.append("fit"))
    monkeypatch.setattr(ds, "find_contours", lambda *a, **k: called.append("contours"))
    scene = tmp_path / "s.toml"
    scene.write_text(MESH_SCENE)
    np.save(tmp_path / "t.npy", np.zeros((20, 24, 3)))
    np.save(tmp_path / "f.npy", np.arange(36.0).reshape(6, 6))
    np.save(tmp_path / "v.npy", np.random.default_rng(0).random((6, 6, 6)))
    assert_bad(capsys, ["render", scene, "-o", "/proc/x.png"], "/proc/x.png", "cannot be written")
    assert_bad(capsys, ["fit", tmp_path / "t.npy", scene, "--free", "material.diffuse",
                        "-o", "/proc/f.toml"], "/proc/f.toml")
    assert_bad(capsys, ["contour", tmp_path / "f.npy", "--level", "3", "-o", "/proc/c.json"],
               "/proc/c.json")
    assert_bad(capsys, ["isosurface", tmp_path / "v.npy", "-o", "/proc/m.ply"], "/proc/m.ply")
    assert_bad(capsys, ["contour", tmp_path / "f.npy", "--level", "1000"], "--level", "1000",
               "range")
    assert called == []
    assert not list(tmp_path.glob("*_contours.*"))


def _writes(folder):
    try:
        with open(os.path.join(folder, ".diffshade-probe"), "w"):
            pass
    except OSError:
        return False
    os.remove(os.path.join(folder, ".diffshade-probe"))
    return True


def test_fit_coarse_to_fine_reaches_the_fit_and_bad_widths_exit_2(objects_case, capsys,
                                                                   monkeypatch):
    tmp_path, start, target = objects_case
    for bad in ("2,4", "4,-1", "four", ""):
        assert_bad(capsys, ["fit", target, start, "--free", "objects[1].material.diffuse",
                            "--coarse-to-fine", bad, "-o", tmp_path / "f.toml"],
                   "--coarse-to-fine")
    assert not (tmp_path / "f.toml").exists()
    # the widths reach the fit (a stand-in for it records them and stops the command)
    import diffshade.fitting.scene_fit as scene_fit

    seen = {}

    def stand_in(*args, **kw):
        seen.update(kw)
        raise ValueError("stand-in fit")

    monkeypatch.setattr(scene_fit, "fit_scene", stand_in)
    line = assert_bad(capsys, ["fit", target, start, "--free", "objects[1].material.diffuse",
                               "--coarse-to-fine", "4,2,1", "-o", tmp_path / "f.toml"],
                      "stand-in fit")
    assert seen["coarse_to_fine"] == (4.0, 2.0, 1.0), line
