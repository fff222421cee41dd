"""Scene files: `save_scene` then `load_scene` gives back an equal scene, leaf by leaf (and the
same static configuration); bad files raise errors that name the file and the key."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.io import save_mesh
from diffshade.scene_file import SceneFileError, leaf_selector, load_scene, save_scene


def assert_same_scene(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb                     # structure, options, camera size and recipe
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def _lights():
    return [ds.PointLight(position=(1.5, 2.0, 3.0), ambient=0.2, diffuse=(1.0, 0.9, 0.8),
                          specular=0.7, attenuation=(1.0, 0.1, 0.01)),
            ds.DirectionalLight(direction=(1.0, 1.0, 1.0), diffuse=0.3, specular=0.0),
            ds.SpotLight(position=(0.0, 0.0, 2.0), direction=(0.1, 0.0, -1.0), cutoff=30.0,
                         exponent=8.0, ambient=0.05, diffuse=(1.0, 0.9, 0.7), specular=0.8,
                         attenuation=(1.0, 0.2, 0.05), softness=2.5)]


def _material(**kw):
    base = dict(ambient=(0.2, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2), specular=(0.5, 0.6, 0.7),
                emission=(0.01, 0.0, 0.02), shininess=25.0 + 1 / 3, alpha=0.9)
    base.update(kw)
    return ds.Material(**base)


def _write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


PRIMITIVE = """
[geometry]
type = "tetra_sphere"
subdivisions = 2
radius = 1.25

[[lights]]
position = [1.0, 2.0, 3.0]

[material]
diffuse = [0.8, 0.2, 0.2]

[camera]
eye = [0.0, 0.0, 3.0]
width = 24
height = 20
"""


@pytest.mark.parametrize("dtype_x64", [True, False])
def test_round_trip_primitive_all_lights_back_material_look_at(tmp_path, dtype_x64):
    with jax.enable_x64(dtype_x64):
        p = _write(tmp_path, PRIMITIVE)
        base = load_scene(p)
        scene = ds.Scene(base.geometry, _lights(), _material(), ds.Camera.look_at(
            (0.3, -4.0, 2.5), (0.0, 0.1, 0.2), (0.0, 0.0, 1.0), fov_y=38.5, width=24, height=20,
            near=0.25, far=30.0), back_material=_material(diffuse=(0.1, 0.2, 0.9)),
            global_ambient=(0.1, 0.2, 0.3), background=(0.0, 0.1, 0.2, 1.0), shading="phong",
            lights_in="world", two_sided=True, local_viewer=True, flat_rule="last_vertex",
            cull_backfaces=True, clamp=True, model="phong", clamp_vertex_colors=True)
        out = tmp_path / "sub" / "saved.toml"
        save_scene(scene, out)
        text = out.read_text()
        assert 'type = "tetra_sphere"' in text and "vertices" not in text   # kept readable
        assert 'type = "look_at"' in text
        again = load_scene(out)
        assert_same_scene(scene, again)
        assert again.options == scene.options


def test_round_trip_inline_mesh_orthographic_camera_and_batched_light(tmp_path):
    mesh = ds.Mesh(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.1], [1.0, 1.0, 0.3]]),
                   np.array([[0, 1, 2], [1, 3, 2]]),
                   np.array([[0.0, 0.0, 1.0]] * 4) + 0.1)
    lights = [ds.PointLight(position=np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]]),
                            diffuse=np.array([[1.0, 0.5, 0.2], [0.1, 0.2, 0.3]]))]
    cam = ds.Camera.orthographic(width=16, height=12, left=-2.0, right=2.5, bottom=-1.5, top=1.0,
                                 near=-3.0, far=4.0, model_view=ds.translate((0.1, 0.2, -0.5)))
    scene = ds.Scene(mesh, lights, _material(), cam)
    out = save_scene(scene, tmp_path / "inline.toml")
    assert 'type = "mesh"' in Path(out).read_text()
    assert_same_scene(scene, load_scene(out))


def test_camera_changed_after_construction_is_written_as_matrices(tmp_path):
    import equinox as eqx

    scene = load_scene(_write(tmp_path, PRIMITIVE))
    moved = eqx.tree_at(lambda s: s.camera.model_view, scene,
                        scene.camera.model_view @ ds.translate((0.0, 0.1, 0.0)))
    out = save_scene(moved, tmp_path / "moved.toml")
    assert 'type = "matrices"' in Path(out).read_text()
    again = load_scene(out)
    np.testing.assert_array_equal(np.asarray(again.camera.model_view),
                                  np.asarray(moved.camera.model_view))


def test_mesh_file_relative_to_the_scene_file(tmp_path):
    pytest.importorskip("trimesh")
    sphere = ds.icosphere(1)
    (tmp_path / "meshes").mkdir()
    save_mesh(tmp_path / "meshes" / "ball.ply", sphere.vertices, sphere.faces)
    p = _write(tmp_path, PRIMITIVE.replace('type = "tetra_sphere"\nsubdivisions = 2\n'
                                           'radius = 1.25', 'type = "file"\n'
                                                          'path = "meshes/ball.ply"'))
    scene = load_scene(p)
    assert scene.geometry.n_faces == sphere.n_faces
    out = tmp_path / "elsewhere" / "copy.toml"
    save_scene(scene, out)
    assert 'path = "../meshes/ball.ply"' in out.read_text()
    assert_same_scene(scene, load_scene(out))


def test_sphere_gbuffer_and_inline_gbuffer(tmp_path):
    p = _write(tmp_path, """
[geometry]
type = "sphere_gbuffer"
width = 12
height = 10
center = [0.0, 0.2, -3.0]

[[lights]]
type = "directional"
direction = [0.0, 0.0, 1.0]

[material]
diffuse = 0.5
""")
    scene = load_scene(p)
    assert scene.size == (10, 12)
    assert_same_scene(scene, load_scene(save_scene(scene, tmp_path / "g.toml")))
    g = scene.geometry
    inline = scene.replace(geometry=ds.GBuffer(points=g.points + 0.0, normals=g.normals * 1.0,
                                               mask=g.mask))
    out = save_scene(inline.replace(geometry=ds.GBuffer(points=g.points * 2, normals=g.normals,
                                                        mask=g.mask)), tmp_path / "i.toml")
    assert 'type = "gbuffer"' in Path(out).read_text()
    np.testing.assert_array_equal(np.asarray(load_scene(out).geometry.points),
                                  np.asarray(g.points) * 2)


def test_every_primitive_loads():
    from diffshade.scene_file import PRIMITIVES, scene_from_dict

    for name in PRIMITIVES:
        args = {"teapot": {"n": 2}, "tetra_sphere": {"subdivisions": 1},
                "icosphere": {"subdivisions": 0}, "uv_sphere": {"n_lat": 4, "n_lon": 6},
                "torus": {"n_major": 6, "n_minor": 4}}.get(name, {})
        s = scene_from_dict({"geometry": {"type": name, **args}, "material": {},
                             "lights": [{"type": "point"}],
                             "camera": {"eye": [0, 0, 3], "width": 8, "height": 8}})
        assert s.geometry.n_faces > 0


BAD = [
    ("colour = 1\n" + PRIMITIVE, "`colour`"),
    (PRIMITIVE.replace("[material]", "[material]\nshine = 3"), "`material.shine`"),
    (PRIMITIVE.replace('diffuse = [0.8, 0.2, 0.2]', 'diffuse = "red"'), "`material.diffuse`"),
    (PRIMITIVE.replace('diffuse = [0.8, 0.2, 0.2]', 'diffuse = true'), "`material.diffuse`"),
    (PRIMITIVE.replace('diffuse = [0.8, 0.2, 0.2]', 'diffuse = [0.8, 0.2]'), "`material`"),
    (PRIMITIVE.replace('diffuse = [0.8, 0.2, 0.2]', 'shininess = -1.0'), "`material`"),
    (PRIMITIVE.replace("subdivisions = 2", "subdivisions = 2.5"), "`geometry.subdivisions`"),
    (PRIMITIVE.replace("subdivisions = 2", "levels = 2"), "`geometry.levels`"),
    (PRIMITIVE.replace('"tetra_sphere"', '"dodecahedron"'), "`geometry.type`"),
    (PRIMITIVE.replace("width = 24", 'width = "24"'), "`camera.width`"),
    (PRIMITIVE.replace("eye = ", "position = "), "`camera.position`"),
    (PRIMITIVE.replace("eye = [0.0, 0.0, 3.0]", "eye = [0.0, 0.0, 0.0]"), "`camera`"),
    (PRIMITIVE + '\n[[lights]]\ntype = "area"\n', "`lights[1].type`"),
    (PRIMITIVE + '\n[[lights]]\ntype = "spot"\nradius = 1\n', "`lights[1].radius`"),
    (PRIMITIVE + '\n[[lights]]\ntype = "spot"\ncutoff = 120\n', "`lights[1]`"),
    (PRIMITIVE.replace("[[lights]]\nposition = [1.0, 2.0, 3.0]\n", ""), "`lights`"),
    (PRIMITIVE + '\n[options]\nshading = "toon"\n', "`options`"),
    (PRIMITIVE + '\n[options]\nclamp = "yes"\n', "`options.clamp`"),
    (PRIMITIVE + '\n[options]\nspeed = 3\n', "`options.speed`"),
    (PRIMITIVE.replace("[camera]\neye = [0.0, 0.0, 3.0]\nwidth = 24\nheight = 20\n", ""),
     "`scene`"),
    ("[material]\n", "`geometry`"),
    (PRIMITIVE.replace('type = "tetra_sphere"', 'type = "file"\npath = "nowhere.obj"')
     .replace("subdivisions = 2\nradius = 1.25\n", ""), "`geometry.path`"),
    ("lights = 3\n" + PRIMITIVE.replace("[[lights]]\nposition = [1.0, 2.0, 3.0]\n", ""),
     "`lights`"),
    ("version = 99\n" + PRIMITIVE, "`version`"),
    ("[geometry\n", "not a valid TOML"),
]


@pytest.mark.parametrize(("text", "key"), BAD)
def test_errors_name_the_file_and_the_key(tmp_path, text, key):
    p = _write(tmp_path, text, "bad_scene.toml")
    with pytest.raises(SceneFileError) as err:
        load_scene(p)
    message = str(err.value)
    assert "bad_scene.toml" in message
    assert key in message
    assert "\n" not in message


def test_missing_file():
    with pytest.raises(FileNotFoundError, match="no_such_scene.toml"):
        load_scene("no_such_scene.toml")


def test_leaf_selector(tmp_path):
    scene = load_scene(_write(tmp_path, PRIMITIVE)).replace(lights=_lights())
    assert leaf_selector(scene, "lights[2].cutoff")(scene) is scene.lights[2].cutoff
    assert leaf_selector(scene, "material.diffuse")(scene) is scene.material.diffuse
    assert jnp.shape(leaf_selector(scene, "global_ambient")(scene)) == (3,)
    for bad, part in [("lights[3].position", "3 entries"), ("material.colour", "'colour'"),
                      ("lights[0]", "array of floats"), ("material..x", "invalid"),
                      ("geometry.faces", "'faces'"), ("", "invalid")]:
        with pytest.raises(ValueError, match=part):
            leaf_selector(scene, bad)


# ----------------------------------------------------------------------------------------------
# Resource limits: refused, named, before anything is built


def _refuse_building(monkeypatch):
    """Every builder of geometry raises: a refusal must come before any of them runs."""
    import functools

    from diffshade import scene_file

    def forbid(fn):
        @functools.wraps(fn)              # keeps the signature the limits read defaults from
        def built(*args, **kwargs):
            raise AssertionError(f"{fn.__name__} ran: the limit was checked too late")
        return built

    for name, fn in list(scene_file.PRIMITIVES.items()):
        monkeypatch.setitem(scene_file.PRIMITIVES, name, forbid(fn))
    monkeypatch.setattr(scene_file, "load_mesh", forbid(scene_file.load_mesh))
    monkeypatch.setattr(scene_file, "sphere_gbuffer", forbid(scene_file.sphere_gbuffer))
    monkeypatch.setattr(scene_file, "Mesh", forbid(scene_file.Mesh))


def _geometry(text):
    return PRIMITIVE.replace('type = "tetra_sphere"\nsubdivisions = 2\nradius = 1.25', text)


OVER_LIMITS = [   # (scene file, the key the message names, the limit it names)
    (_geometry('type = "tetra_sphere"\nsubdivisions = 40'), "`geometry.subdivisions` is 40",
     "subdivisions = 7"),
    (_geometry('type = "icosphere"\nsubdivisions = 8'), "`geometry.subdivisions` is 8",
     "subdivisions = 7"),
    (_geometry('type = "teapot"\nn = 5000'), "`geometry.n` is 5,000", "resolution = 4,096"),
    (_geometry('type = "teapot"\nn = 300'), "`geometry` asks for 2,536,828 vertices",
     "vertices = 2,097,152"),
    (_geometry('type = "uv_sphere"\nn_lon = 100000'), "`geometry.n_lon` is 100,000",
     "resolution = 4,096"),
    (_geometry('type = "uv_sphere"\nn_lat = 4096\nn_lon = 4096'),
     "`geometry` asks for 16,773,122 vertices", "vertices = 2,097,152"),
    (_geometry('type = "torus"\nn_major = 2048\nn_minor = 1024'),
     "`geometry` asks for 4,194,304 faces", "faces = 2,097,152"),
    (_geometry('type = "plane"\nnx = 4096\nny = 4096'), "`geometry` asks for 16,785,409 vertices",
     "vertices = 2,097,152"),
    (_geometry('type = "plane"\nny = 4097'), "`geometry.ny` is 4,097", "resolution = 4,096"),
    (PRIMITIVE.replace("width = 24", "width = 1000000000"), "`camera.width` is 1,000,000,000",
     "image_side = 8,192"),
    (PRIMITIVE.replace("height = 20", "height = 8193"), "`camera.height` is 8,193",
     "image_side = 8,192"),
    (PRIMITIVE.replace("width = 24\nheight = 20", "width = 8000\nheight = 8000"),
     "`camera.width * camera.height` asks for 64,000,000 pixels", "pixels = 16,777,216"),
    (_geometry('type = "sphere_gbuffer"\nwidth = 100000\nheight = 10'),
     "`geometry.width` is 100,000", "image_side = 8,192"),
]


@pytest.mark.parametrize(("text", "key", "limit"), OVER_LIMITS)
def test_limits_refuse_before_building(tmp_path, monkeypatch, text, key, limit):
    import time

    _refuse_building(monkeypatch)
    p = _write(tmp_path, text, "big.toml")
    t0 = time.perf_counter()
    with pytest.raises(SceneFileError) as err:
        load_scene(p)
    assert time.perf_counter() - t0 < 0.5          # immediate (the builders would take minutes)
    message = str(err.value)
    assert "big.toml" in message and key in message and limit in message, message
    assert "nothing was built" in message and "SceneLimits(" in message


def test_subdivisions_40_is_refused_at_once_without_mocks(tmp_path):
    """The issue's file, with the real builders in place: before, it never returned."""
    import time

    p = _write(tmp_path, _geometry('type = "tetra_sphere"\nsubdivisions = 40'))
    t0 = time.perf_counter()
    with pytest.raises(SceneFileError, match=r"`geometry.subdivisions` is 40, over the "
                                             r"scene-file limit subdivisions = 7"):
        load_scene(p)
    assert time.perf_counter() - t0 < 0.5


def test_limits_are_inclusive_and_can_be_raised(tmp_path):
    from diffshade.scene_file import SceneLimits

    p = _write(tmp_path, PRIMITIVE)                  # tetra_sphere(2): 34 vertices, 64 faces
    exact = SceneLimits(vertices=34, faces=64, image_side=24, pixels=24 * 20)
    assert load_scene(p, limits=exact).geometry.n_faces == 64
    for field, value, key in [("faces", 63, "`geometry` asks for 64 faces"),
                              ("vertices", 33, "`geometry` asks for 34 vertices"),
                              ("subdivisions", 1, "`geometry.subdivisions` is 2"),
                              ("pixels", 479, "asks for 480 pixels (24 x 20)"),
                              ("image_side", 23, "`camera.width` is 24"),
                              ("file_bytes", 10, "the scene file is")]:
        with pytest.raises(SceneFileError, match=rf"{re.escape(key)}.*{field} = {value}"):
            load_scene(p, limits=SceneLimits(**{field: value}))
    tall = _write(tmp_path, PRIMITIVE.replace("height = 20\n", ""), "tall.toml")  # height 256
    with pytest.raises(SceneFileError, match=r"asks for 6,144 pixels \(24 x 256\)"):
        load_scene(tall, limits=SceneLimits(pixels=6143))
    big = _write(tmp_path, _geometry('type = "icosphere"\nsubdivisions = 8'), "big.toml")
    with pytest.raises(SceneFileError, match="subdivisions"):
        load_scene(big)
    with pytest.raises(SceneFileError, match="faces = 100"):    # raised one, hit the next
        load_scene(big, limits=SceneLimits(subdivisions=8, faces=100))
    with pytest.raises(ValueError, match="SceneLimits.faces"):
        SceneLimits(faces=-1)


@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "off"])
def test_mesh_file_counts_are_read_before_parsing(tmp_path, monkeypatch, ext):
    from diffshade.scene_file import SceneLimits, _mesh_file_counts

    sphere = ds.tetra_sphere(2)
    mesh_path = tmp_path / f"ball.{ext}"
    save_mesh(mesh_path, sphere.vertices, sphere.faces)
    p = _write(tmp_path, _geometry(f'type = "file"\npath = "ball.{ext}"'))
    loaded = load_scene(p).geometry              # the counts read ahead are the loaded ones
    assert _mesh_file_counts(mesh_path) == (loaded.n_vertices, loaded.n_faces)
    _refuse_building(monkeypatch)
    with pytest.raises(SceneFileError, match=r"`geometry.path` asks for 64 faces .*ball\."
                                             rf"{ext}.*faces = 63"):
        load_scene(p, limits=SceneLimits(faces=63))
    with pytest.raises(SceneFileError, match=r"`geometry.path` names a file that is [0-9,]+ "
                                             r"bytes .*file_bytes = 1,000"):
        load_scene(p, limits=SceneLimits(file_bytes=1000))   # the scene file is smaller


def test_a_mesh_header_that_declares_a_billion_faces_is_refused_unread(tmp_path):
    import time

    (tmp_path / "huge.ply").write_text("ply\nformat binary_little_endian 1.0\n"
                                       "element vertex 500000000\nproperty float x\n"
                                       "property float y\nproperty float z\n"
                                       "element face 1000000000\n"
                                       "property list uchar int vertex_indices\nend_header\n")
    p = _write(tmp_path, _geometry('type = "file"\npath = "huge.ply"'))
    t0 = time.perf_counter()
    with pytest.raises(SceneFileError, match=r"`geometry.path` asks for 500,000,000 vertices"):
        load_scene(p)
    assert time.perf_counter() - t0 < 0.5


def test_loaded_mesh_counts_are_checked_for_formats_without_a_header(tmp_path):
    from diffshade.scene_file import SceneLimits

    sphere = ds.tetra_sphere(2)
    save_mesh(tmp_path / "ball.glb", sphere.vertices, sphere.faces)
    p = _write(tmp_path, _geometry('type = "file"\npath = "ball.glb"'))
    assert load_scene(p).geometry.n_faces == 64
    with pytest.raises(SceneFileError, match=r"asks for 64 faces .*loaded.*faces = 63"):
        load_scene(p, limits=SceneLimits(faces=63))


def test_inline_mesh_and_gbuffer_sizes_are_limited(tmp_path, monkeypatch):
    from diffshade.scene_file import SceneLimits, scene_from_dict

    _refuse_building(monkeypatch)
    tri = {"type": "mesh", "vertices": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
           "faces": [[0, 1, 2]] * 5}
    base = {"material": {}, "lights": [{"type": "point"}]}
    with pytest.raises(SceneFileError, match=r"`geometry.faces` asks for 5 faces.*faces = 4"):
        scene_from_dict({**base, "geometry": tri}, limits=SceneLimits(faces=4))
    with pytest.raises(SceneFileError, match=r"`geometry.vertices` asks for 3 vertices"):
        scene_from_dict({**base, "geometry": tri}, limits=SceneLimits(vertices=2))
    g = {"type": "gbuffer", "points": [[[0.0, 0.0, -1.0]] * 30] * 2,
         "normals": [[[0.0, 0.0, 1.0]] * 30] * 2, "mask": [[True] * 30] * 2}
    with pytest.raises(SceneFileError, match=r"`geometry.points.width` is 30.*image_side = 29"):
        scene_from_dict({**base, "geometry": g}, limits=SceneLimits(image_side=29))


def test_documented_limits_are_the_code_s():
    import dataclasses

    from diffshade.scene_file import SceneLimits

    doc = (Path(__file__).resolve().parents[1] / "docs" / "scene-files.md").read_text()
    for f in dataclasses.fields(SceneLimits):
        assert f"| `{f.name}` | {f.default:,} |" in doc, f.name


# ----------------------------------------------------------------------------------------------
# Poses and scenes of several objects: [transform] and [[objects]]

OBJECTS = """
[[lights]]
position = [1.0, 2.0, 3.0]

[camera]
eye = [0.0, 0.5, 4.0]
width = 24
height = 20

[options]
shading = "phong"

[[objects]]
[objects.geometry]
type = "icosphere"
subdivisions = 1
[objects.material]
diffuse = [0.8, 0.2, 0.2]
[objects.transform]
translation = [0.5, 0.0, 0.25]
rotation = [0.0, 0.0, 90.0]
scale = 0.5

[[objects]]
[objects.geometry]
type = "plane"
[objects.material]
diffuse = 0.5
[objects.back_material]
diffuse = [0.1, 0.2, 0.9]
"""


def _objects_by_hand():
    """The scene OBJECTS describes, built in Python."""
    return ds.Scene([ds.Object(ds.icosphere(1), ds.Material(diffuse=(0.8, 0.2, 0.2)),
                               transform=ds.Transform(translation=(0.5, 0.0, 0.25),
                                                      rotation=(0.0, 0.0, 90.0), scale=0.5)),
                     ds.Object(ds.plane(), ds.Material(diffuse=0.5),
                               back_material=ds.Material(diffuse=(0.1, 0.2, 0.9)))],
                    [ds.PointLight(position=(1.0, 2.0, 3.0))],
                    camera=ds.Camera.look_at((0.0, 0.5, 4.0), width=24, height=20),
                    shading="phong")


@pytest.mark.parametrize("dtype_x64", [True, False])
def test_objects_tables_load_save_and_render_the_same(tmp_path, dtype_x64):
    with jax.enable_x64(dtype_x64):
        scene = load_scene(_write(tmp_path, OBJECTS))
        # reference: the same scene written in Python
        assert_same_scene(scene, _objects_by_hand())
        assert len(scene.objects) == 2 and scene.objects[1].back_material is not None
        out = tmp_path / "sub" / "saved.toml"
        save_scene(scene, out)
        text = out.read_text()
        assert text.count("[[objects]]") == 2 and "\n[geometry]" not in text
        assert 'type = "icosphere"' in text and "vertices" not in text      # kept readable
        again = load_scene(out)
        assert_same_scene(scene, again)
        assert again.options == scene.options
        for a, b in zip(scene.objects, again.objects, strict=True):
            for k in ("translation", "rotation", "scale"):
                np.testing.assert_array_equal(np.asarray(getattr(a.transform, k)),
                                              np.asarray(getattr(b.transform, k)))
        np.testing.assert_array_equal(np.asarray(ds.render(again)), np.asarray(ds.render(scene)))


def test_a_posed_inline_mesh_among_objects_round_trips(tmp_path):
    mesh = ds.Mesh(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.1]]),
                   np.array([[0, 1, 2]]))
    pose = ds.Transform(translation=(0.1, 0.2, 0.3), rotation=(1 / 3, 0.0, -40.0), scale=1.7)
    scene = ds.Scene([ds.Object(mesh, _material(), transform=pose),
                      ds.Object(ds.cube(), _material(diffuse=0.3))], _lights(),
                     camera=ds.Camera.look_at((1.0, 2.0, 5.0), width=16, height=12),
                     lights_in="world")
    again = load_scene(save_scene(scene, tmp_path / "inline.toml"))
    assert_same_scene(scene, again)
    np.testing.assert_array_equal(np.asarray(ds.render(again)), np.asarray(ds.render(scene)))


def test_a_one_object_scene_keeps_the_one_object_form_and_its_pose(tmp_path):
    base = load_scene(_write(tmp_path, PRIMITIVE))
    # a file without poses is written back unchanged: no [transform], no [[objects]], and
    # saving what was loaded gives the same text again
    first = Path(save_scene(base, tmp_path / "a.toml")).read_text()
    assert "transform" not in first and "objects" not in first and "\n[geometry]" in first
    assert Path(save_scene(load_scene(tmp_path / "a.toml"), tmp_path / "b.toml")).read_text() \
        == first
    # a posed one-object scene: a [transform] table beside [geometry]
    posed = base.replace(transform=ds.Transform(translation=(0.0, 0.3, -0.2),
                                                rotation=(10.0, 20.0, 30.0), scale=0.75))
    text = Path(save_scene(posed, tmp_path / "posed.toml")).read_text()
    assert "\n[transform]" in text and "objects" not in text
    again = load_scene(tmp_path / "posed.toml")
    assert_same_scene(posed, again)
    np.testing.assert_array_equal(np.asarray(ds.render(again)), np.asarray(ds.render(posed)))
    assert not np.array_equal(np.asarray(ds.render(again)), np.asarray(ds.render(base)))
    # the same scene written as one [[objects]] table loads to the same scene
    one = OBJECTS.split("[[objects]]\n[objects.geometry]\ntype = \"plane\"")[0]
    alone = load_scene(_write(tmp_path, one, "one.toml"))
    assert len(alone.objects) == 1
    assert_same_scene(alone, ds.Scene(_objects_by_hand().objects[0], alone.lights,
                                      camera=alone.camera, shading="phong"))


def test_a_moved_look_at_eye_is_saved(tmp_path):
    import equinox as eqx

    scene = load_scene(_write(tmp_path, PRIMITIVE))
    moved = eqx.tree_at(lambda s: s.camera.eye, scene, jnp.array([0.5, 0.0, 3.0]))
    again = load_scene(save_scene(moved, tmp_path / "eye.toml"))
    np.testing.assert_array_equal(np.asarray(again.camera.eye), [0.5, 0.0, 3.0])
    np.testing.assert_array_equal(np.asarray(again.camera.view_matrix),
                                  np.asarray(moved.camera.view_matrix))


_OBJ0 = "[[objects]]\n[objects.geometry]\ntype = \"icosphere\"\nsubdivisions = 1\n"
BAD_OBJECTS = [
    (OBJECTS.replace("scale = 0.5", "scale = -0.5"), "`objects[0].transform`", "`scale`"),
    (OBJECTS.replace("scale = 0.5", "scale = 0.0"), "`objects[0].transform`", "> 0"),
    (OBJECTS.replace("scale = 0.5", "shear = 0.5"), "`objects[0].transform.shear`", "known"),
    (OBJECTS.replace("rotation = [0.0, 0.0, 90.0]", "rotation = [0.0, 90.0]"),
     "`objects[0].transform`", "`rotation`"),
    (OBJECTS.replace("rotation = [0.0, 0.0, 90.0]", 'rotation = "z"'),
     "`objects[0].transform.rotation`", "number"),
    (OBJECTS.replace('type = "plane"', 'type = "dodecahedron"'), "`objects[1].geometry.type`",
     "dodecahedron"),
    (OBJECTS.replace("subdivisions = 1", "levels = 1"), "`objects[0].geometry.levels`", "known"),
    (OBJECTS.replace("[objects.material]\ndiffuse = 0.5\n", ""), "`objects[1].material`",
     "missing"),
    (OBJECTS.replace("[objects.back_material]\ndiffuse = [0.1, 0.2, 0.9]",
                     "[objects.back_material]\nshine = 1"), "`objects[1].back_material.shine`",
     "known"),
    (OBJECTS + "\n[objects.colour]\nred = 1\n", "`objects[1].colour`", "known"),
    (OBJECTS + "\n[material]\ndiffuse = 1.0\n", "`material`", "[[objects]]"),
    (OBJECTS + "\n[geometry]\ntype = \"cube\"\n", "`geometry`", "[[objects]]"),
    ("objects = 3\n" + PRIMITIVE.split("[geometry]")[0], "`objects`", "array of tables"),
    ("objects = []\n[[lights]]\n", "`objects`", "non-empty"),
    (PRIMITIVE + "\n[transform]\nscale = -2.0\n", "`transform`", "`scale`"),
    (PRIMITIVE + "\n[transform]\ntranslation = [0.0, true, 0.0]\n", "`transform.translation`",
     "number"),
    ('[geometry]\ntype = "sphere_gbuffer"\nwidth = 8\nheight = 8\n[material]\n[[lights]]\n'
     '[transform]\nscale = 2.0\n', "`transform`", "G-buffer"),
    (OBJECTS.replace('type = "plane"', 'type = "sphere_gbuffer"\nwidth = 8\nheight = 8'),
     "`scene`", "objects[1]"),
]


@pytest.mark.parametrize(("text", "key", "why"), BAD_OBJECTS)
def test_bad_objects_and_transform_tables_name_the_key(tmp_path, text, key, why):
    p = _write(tmp_path, text, "bad_scene.toml")
    with pytest.raises(SceneFileError) as err:
        load_scene(p)
    message = str(err.value)
    assert "bad_scene.toml" in message and key in message and why in message, message
    assert "\n" not in message


def test_limits_bound_the_objects_together(tmp_path):
    from diffshade.scene_file import SceneLimits

    cube = '[[objects]]\n[objects.geometry]\ntype = "cube"\n[objects.material]\n'
    text = "[[lights]]\n[camera]\neye = [0.0, 0.0, 5.0]\n" + cube * 3
    p = _write(tmp_path, text)
    assert len(load_scene(p, limits=SceneLimits(faces=36)).objects) == 3      # 3 x 12 faces
    with pytest.raises(SceneFileError, match=r"`objects\[2\]` asks for 36 faces.*faces = 30"):
        load_scene(p, limits=SceneLimits(faces=30))


def test_leaf_selector_of_objects(tmp_path):
    scene = load_scene(_write(tmp_path, OBJECTS))
    select = leaf_selector(scene, "objects[0].transform.translation")
    assert select(scene) is scene.objects[0].transform.translation
    assert leaf_selector(scene, "objects[1].material.diffuse")(scene) is \
        scene.objects[1].material.diffuse
    with pytest.raises(ValueError, match="no field 'material'"):
        leaf_selector(scene, "material.diffuse")         # several objects: name the object
    one = load_scene(_write(tmp_path, PRIMITIVE, "one.toml"))
    assert leaf_selector(one, "transform.rotation")(one) is one.objects[0].transform.rotation
    assert leaf_selector(one, "objects[0].material.diffuse")(one) is one.material.diffuse
