"""Scene files: a `Scene` as readable TOML (`load_scene`, `save_scene`).

A scene file has one table per part of the scene; every key is optional except the geometry,
the material and (for a mesh) the camera:

```toml
global_ambient = [0.2, 0.2, 0.2]          # or a scalar
background = [0.0, 0.0, 0.0, 1.0]

[geometry]                                # one of the forms below
type = "teapot"                           # a primitive with its arguments:
n = 8                                     #   teapot, tetra_sphere, icosphere, uv_sphere,
                                          #   cube, torus, plane
# type = "file", path = "bunny.obj"       # OBJ / PLY / STL, relative to the scene file
# type = "mesh", vertices = [[...]], faces = [[...]], normals = [[...]]   (normals optional)
# type = "sphere_gbuffer", width = 128, height = 128, center = [0, 0, -3], radius = 1.0, fovy = 45
# type = "gbuffer", points = [[[...]]], normals = [[[...]]], mask = [[...]]

[[lights]]                                # any number; type = "point" | "directional" | "spot"
type = "point"
position = [1.5, 2.0, 3.0]
ambient = 0.2                             # colours: a scalar (grey) or [r, g, b]
diffuse = [1.0, 0.9, 0.8]
specular = 1.0
attenuation = [1.0, 0.0, 0.0]

[material]                                # ambient, diffuse, specular, emission, shininess, alpha
diffuse = [0.8, 0.2, 0.2]
specular = 0.5
shininess = 20.0

[back_material]                           # optional (two-sided lighting)

[camera]                                  # type = "look_at" | "orthographic" | "matrices"
type = "look_at"
eye = [0.0, 0.0, 3.0]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov_y = 45.0
width = 256
height = 256
near = 0.1
far = 100.0

[options]                                 # the fields of RenderOptions
shading = "phong"
lights_in = "world"

[transform]                               # optional: the object's pose (see below)
translation = [0.0, 0.5, 0.0]
```

Several objects. Instead of `[geometry]`, `[material]`, `[back_material]` and `[transform]`, a
file may hold one `[[objects]]` table per object (`ds.Scene([ds.Object(...), ...], ...)`), each
with its own `geometry` (the same forms as `[geometry]`), `material`, optional `back_material`
and optional `transform`; lights, camera, options and colours stay top-level:

```toml
[[objects]]
[objects.geometry]
type = "icosphere"
subdivisions = 2
[objects.material]
diffuse = [0.8, 0.2, 0.2]
[objects.transform]                       # a `Transform`; every key optional
translation = [0.5, 0.0, 0.0]             # world units            (default [0, 0, 0])
rotation = [0.0, 0.0, 90.0]               # rotation vector, degrees (default [0, 0, 0])
scale = 0.5                               # uniform, > 0            (default 1)

[[objects]]
[objects.geometry]
type = "plane"
[objects.material]
diffuse = 0.5
```

Errors name the object: `objects[1].geometry.type`, `objects[0].transform.scale`. The
geometry limits below apply to each object, and to the running total of vertices and faces
after each object is built. `save_scene` writes a scene of several objects as `[[objects]]`
tables (each with its `transform`), and a one-object scene in the one-object form, adding a
`[transform]` table only when its pose is not the identity, so a file written before poses
existed is written back unchanged.

Loading checks every key: an unknown key or a value of the wrong type raises `SceneFileError`
(a `ValueError`) naming the key and the file. `save_scene` writes every field (floats with all
their digits), so that `load_scene(save_scene(scene, p))` gives back an equal scene, leaf by leaf.
A mesh that came from a primitive or a mesh file through `load_scene` is written back in that
form (when its arrays are unchanged); any other mesh is written inline. A camera is written in
its `look_at` / `orthographic` form when its `recipe` still reproduces its matrices, else as
matrices.

Loading has resource limits (`SceneLimits`): sphere subdivisions, every integer resolution of a
primitive, the vertex and face counts of the geometry (predicted from a primitive's arguments, read
from a mesh file's header or counted in its text before it is parsed, and checked again once
loaded), image sizes and file sizes. A file over a limit raises `SceneFileError` naming the key,
its value and the limit before any geometry is built; `load_scene(path,
limits=SceneLimits(faces=...))` raises a limit on purpose.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import re
import tomllib
import weakref
from pathlib import Path

import numpy as np

from .geometry import primitives as _prim
from .geometry.bezier import teapot as _teapot
from .geometry.io import load_mesh
from .geometry.mesh import Mesh
from .geometry.pose import Transform, is_identity
from .io import save_text
from .raster.camera import Camera
from .raster.gbuffer import GBuffer, sphere_gbuffer
from .raster.objects import Object
from .raster.renderer import RenderOptions
from .raster.scene import Scene
from .shading.lights import DirectionalLight, Light, PointLight, SpotLight
from .shading.materials import Material

__all__ = ["load_scene", "save_scene", "scene_to_dict", "scene_from_dict", "SceneFileError",
           "SceneLimits", "leaf_selector", "PRIMITIVES"]

#: Primitives a scene file may name, with the functions that build them.
PRIMITIVES = {
    "teapot": _teapot,
    "tetra_sphere": _prim.tetra_sphere,
    "icosphere": _prim.icosphere,
    "uv_sphere": _prim.uv_sphere,
    "cube": _prim.cube,
    "torus": _prim.torus,
    "plane": _prim.plane,
}

_LIGHTS = {"point": PointLight, "directional": DirectionalLight, "spot": SpotLight}
_LIGHT_NAMES = {cls: name for name, cls in _LIGHTS.items()}
_LIGHT_FIELDS = {
    "point": ("position", "ambient", "diffuse", "specular", "attenuation"),
    "directional": ("direction", "ambient", "diffuse", "specular"),
    "spot": ("position", "direction", "cutoff", "exponent", "ambient", "diffuse", "specular",
             "attenuation", "softness"),
}
_MATERIAL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess", "alpha")
_TOP_KEYS = ("version", "geometry", "lights", "material", "back_material", "transform",
             "objects", "camera", "global_ambient", "background", "options")
_OBJECT_KEYS = ("geometry", "material", "back_material", "transform")
_TRANSFORM_FIELDS = ("translation", "rotation", "scale")
_LOOK_AT = ("eye", "target", "up", "fov_y", "width", "height", "near", "far")
_ORTHO = ("width", "height", "left", "right", "bottom", "top", "near", "far", "model_view")
FORMAT_VERSION = 1


class SceneFileError(ValueError):
    """A scene file that cannot be read: the message names the file and the key."""


@dataclasses.dataclass(frozen=True)
class SceneLimits:
    """Resource limits of `load_scene` / `scene_from_dict`, checked before any work is done.

    A scene file names sizes, and a size is a cost: a `tetra_sphere` of 10 subdivisions takes
    about a minute and 2 GB to build, a camera 10^9 pixels wide asks for petabytes at render
    time. Every size a file gives is checked against these limits before the geometry is built;
    a value over a limit raises `SceneFileError` naming the key, the value and the limit. Pass
    `load_scene(path, limits=SceneLimits(faces=10_000_000))` to allow a larger scene.

    Attributes:
        subdivisions: most recursive subdivisions of `tetra_sphere` and `icosphere`
            (7: an icosphere of 327,680 faces, about 2 s to build).
        resolution: most of each integer resolution argument of a primitive (`teapot`'s `n`,
            `uv_sphere`'s `n_lat` and `n_lon`, `torus`'s `n_major` and `n_minor`, `plane`'s
            `nx` and `ny`).
        vertices: most vertices of the geometry: a primitive's (predicted from its arguments),
            a mesh file's (read from its header or counted in its text before it is parsed,
            then checked again once loaded) or an inline mesh's.
        faces: most triangles of the geometry, counted the same way.
        image_side: most pixels of an image side: the camera's `width` and `height`, a
            G-buffer's.
        pixels: most pixels of an image, `width * height`.
        file_bytes: largest scene file or mesh file, in bytes.
    """

    subdivisions: int = 7
    resolution: int = 4096
    vertices: int = 2_097_152
    faces: int = 2_097_152
    image_side: int = 8192
    pixels: int = 16_777_216
    file_bytes: int = 268_435_456

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"SceneLimits.{f.name} must be an integer >= 0, got {v!r}")


# Meshes and G-buffers built by `load_scene`, with the form they were read in, so that
# `save_scene` can write a primitive or a file path back instead of every vertex.
_SOURCES: list[tuple[weakref.ref, dict, tuple]] = []


def _remember(obj, spec: dict, arrays: tuple) -> None:
    _SOURCES[:] = [s for s in _SOURCES if s[0]() is not None][-31:]
    try:
        ref = weakref.ref(obj)
    except TypeError:
        return
    _SOURCES.append((ref, spec, tuple(np.asarray(a) for a in arrays)))


def _geometry_arrays(g) -> tuple:
    if isinstance(g, Mesh):
        return (g.vertices, g.faces) + (() if g.normals is None else (g.normals,))
    return (g.points, g.normals, g.mask)


def _source_of(g) -> dict | None:
    arrays = None
    for ref, spec, saved in reversed(_SOURCES):
        obj = ref()
        if obj is g:
            return spec
        if obj is None or type(obj) is not type(g):
            continue
        if arrays is None:
            arrays = tuple(np.asarray(a) for a in _geometry_arrays(g))
        if len(arrays) == len(saved) and all(a.shape == b.shape and a.dtype == b.dtype
                                             and np.array_equal(a, b)
                                             for a, b in zip(arrays, saved, strict=True)):
            return spec
    return None


# ----------------------------------------------------------------------------------------------
# Reading


class _Reader:
    def __init__(self, where: str, limits: SceneLimits | None = None):
        self.where = where
        self.limits = SceneLimits() if limits is None else limits

    def fail(self, key: str, message: str):
        message = " ".join(message.split())
        if len(message) > 300:
            message = message[:297] + "..."
        raise SceneFileError(f"{self.where}: `{key}` {message}")

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {_kind(value)}")
        return value

    def keys(self, table: dict, key: str, allowed) -> None:
        for k in table:
            if k not in allowed:
                name = f"{key}.{k}" if key else k
                self.fail(name, f"is not a known key (expected one of: {', '.join(allowed)})")

    def numbers(self, value, key: str) -> np.ndarray:
        def ok(v):
            if isinstance(v, bool):
                return False
            if isinstance(v, int | float):
                return True
            return isinstance(v, list) and len(v) > 0 and all(ok(x) for x in v)

        if not ok(value):
            self.fail(key, f"must be a number or a list of numbers, got {_kind(value)}")
        try:
            return np.asarray(value, dtype=np.float64)
        except ValueError:
            self.fail(key, "must be a rectangular (non-ragged) list of numbers")

    def integer(self, value, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {_kind(value)}")
        return value

    def string(self, value, key: str, choices=None) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_kind(value)}")
        if choices is not None and value not in choices:
            self.fail(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def limit(self, key: str, value: int, name: str, what: str = "") -> None:
        """Refuse `value`, the size that `key` gives (`what`: the size it asks for, when it is
        not the key's own value), when it is over `limits.<name>`."""
        top = getattr(self.limits, name)
        if value > top:
            said = f"asks for {value:,} {what}" if what else f"is {value:,}"
            raise SceneFileError(
                f"{self.where}: `{key}` {said}, over the scene-file limit {name} = {top:,}; "
                f"nothing was built (raise the limit on purpose with load_scene(path, "
                f"limits=SceneLimits({name}=...)))")

    def build(self, key: str, fn, *args, **kwargs):
        """Call a constructor; its ValueError/TypeError becomes a SceneFileError naming `key`."""
        try:
            return fn(*args, **kwargs)
        except (ValueError, TypeError) as err:
            self.fail(key, f"is invalid: {err}")


def _kind(value) -> str:
    if isinstance(value, bool):
        return f"a boolean ({value!r})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list" + (" containing non-numbers" if value else " (empty)")
    return f"{type(value).__name__} ({value!r})"


# (vertices, faces) of each primitive from its integer arguments (the formulas of its docstring)
_PRIMITIVE_SIZES = {
    "teapot": lambda n: (28 * (n + 1) ** 2, 56 * n * n),
    "tetra_sphere": lambda subdivisions: (2 + 2 * 4 ** subdivisions, 4 * 4 ** subdivisions),
    "icosphere": lambda subdivisions: (2 + 10 * 4 ** subdivisions, 20 * 4 ** subdivisions),
    "uv_sphere": lambda n_lat, n_lon: (2 + (n_lat - 1) * n_lon, 2 * n_lon * (n_lat - 1)),
    "cube": lambda: (24, 12),
    "torus": lambda n_major, n_minor: (n_major * n_minor, 2 * n_major * n_minor),
    "plane": lambda nx, ny: ((nx + 1) * (ny + 1), 2 * nx * ny),
}


def _check_primitive(r: _Reader, kind: str, kwargs: dict, key: str = "geometry") -> None:
    """Refuse a primitive whose arguments ask for more than the limits, before building it."""
    size = _PRIMITIVE_SIZES[kind]
    args = {}
    defaults = inspect.signature(PRIMITIVES[kind]).parameters
    for name in inspect.signature(size).parameters:
        value = kwargs.get(name, defaults[name].default)
        if not isinstance(value, int) or value < 0:
            return                       # the primitive itself refuses it, naming the key
        r.limit(f"{key}.{name}", value,
                "subdivisions" if name == "subdivisions" else "resolution")
        args[name] = value
    vertices, faces = size(**args)
    given = f" with {', '.join(f'{k} = {v}' for k, v in args.items())}" if args else ""
    r.limit(key, vertices, "vertices", f"vertices (a {kind}{given})")
    r.limit(key, faces, "faces", f"faces (a {kind}{given})")


def _check_image(r: _Reader, key: str, width: int, height: int) -> None:
    r.limit(f"{key}.width", width, "image_side")
    r.limit(f"{key}.height", height, "image_side")
    r.limit(f"{key}.width * {key}.height", width * height, "pixels",
            f"pixels ({width:,} x {height:,})")


def _check_file_size(r: _Reader, key: str | None, path: Path) -> None:
    """A scene file (`key` None) or the mesh file that `key` names against `file_bytes`."""
    size, top = path.stat().st_size, r.limits.file_bytes
    if size > top:
        subject = "the scene file" if key is None else f"`{key}` names a file that"
        raise SceneFileError(
            f"{r.where}: {subject} is {size:,} bytes ({str(path)!r}), over the scene-file "
            f"limit file_bytes = {top:,}; nothing was read (raise the limit on purpose with "
            f"load_scene(path, limits=SceneLimits(file_bytes=...)))")


def _count(path: Path, patterns: tuple[bytes, ...]) -> list[int]:
    """How often each of `patterns` occurs in a file, the file read as if a newline preceded it
    (a C-speed scan in 16 MB chunks, no parsing)."""
    keep = max(len(p) for p in patterns) - 1     # a match across chunks; too short to hold one
    counts, tail = [0] * len(patterns), b"\n"
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            buf = tail + chunk
            for i, pat in enumerate(patterns):
                counts[i] += buf.count(pat)
            tail = buf[-keep:]
    return counts


def _mesh_file_counts(path: Path) -> tuple[int, int] | None:
    """(vertices, faces) that a mesh file declares, from its header (PLY, OFF, binary STL) or
    by counting its lines (OBJ, ASCII STL), without parsing it; None for other formats.
    Polygons count as one face each (a lower bound of the triangles)."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".ply":
            with open(path, "rb") as fh:
                head = fh.read(1 << 16)
            head = head.split(b"end_header", 1)[0].decode("latin-1")
            counts = dict(re.findall(r"^element\s+(\w+)\s+(\d+)", head, re.M))
            return int(counts.get("vertex", 0)), int(counts.get("face", 0))
        if suffix == ".off":
            with open(path, "rb") as fh:
                lines = [ln.split(b"#", 1)[0].strip() for ln in fh.read(1 << 16).splitlines()]
            words = b" ".join(ln for ln in lines if ln).split()
            if words and words[0].endswith(b"OFF"):
                words = words[1:]
            return int(words[0]), int(words[1])
        if suffix == ".stl":
            size = path.stat().st_size
            with open(path, "rb") as fh:
                head = fh.read(84)
            n = int.from_bytes(head[80:84], "little") if len(head) == 84 else -1
            if size == 84 + 50 * n:                              # binary STL
                return 3 * n, n
            (n,) = _count(path, (b"endfacet",))                  # ASCII STL
            return 3 * n, n
        if suffix == ".obj":                                     # lines "v x y z", "f a b c"
            v, f = _count(path, (b"\nv ", b"\nf "))
            return v, f
    except (OSError, ValueError, IndexError):
        return None                                              # the loader says what is wrong
    return None


def _read_geometry(r: _Reader, g: dict, base: Path | None, key: str = "geometry"):
    """The `Mesh` or `GBuffer` of a geometry table; `key` names it in messages (`geometry`,
    `objects[1].geometry`)."""
    g = dict(r.table(g, key))
    if "type" not in g:
        r.fail(f"{key}.type", "is missing (a primitive name, 'file', 'mesh', "
                                "'sphere_gbuffer' or 'gbuffer')")
    kind = r.string(g.pop("type"), f"{key}.type",
                    tuple(PRIMITIVES) + ("file", "mesh", "sphere_gbuffer", "gbuffer"))
    spec = {"type": kind}
    if kind in PRIMITIVES:
        fn = PRIMITIVES[kind]
        params = inspect.signature(fn).parameters
        r.keys(g, key, ("type",) + tuple(params))
        kwargs = {}
        for k, v in g.items():
            default = params[k].default
            if isinstance(default, bool):
                kwargs[k] = v
            elif isinstance(default, int):
                kwargs[k] = r.integer(v, f"{key}.{k}")
            else:
                arr = r.numbers(v, f"{key}.{k}")
                kwargs[k] = float(arr) if arr.ndim == 0 else tuple(arr.tolist())
            spec[k] = v
        _check_primitive(r, kind, kwargs, key)
        obj = r.build(key, fn, **kwargs)
    elif kind == "file":
        r.keys(g, key, ("type", "path", "keep_normals"))
        if "path" not in g:
            r.fail(f"{key}.path", "is missing")
        rel = r.string(g["path"], f"{key}.path")
        keep = g.get("keep_normals", True)
        if not isinstance(keep, bool):
            r.fail(f"{key}.keep_normals", f"must be true or false, got {_kind(keep)}")
        path = Path(rel)
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.exists():
            r.fail(f"{key}.path", f"names a file that does not exist: {str(path)!r}")
        _check_file_size(r, f"{key}.path", path)
        counts = _mesh_file_counts(path)
        if counts is not None:
            r.limit(f"{key}.path", counts[0], "vertices", f"vertices ({str(path)!r})")
            r.limit(f"{key}.path", counts[1], "faces", f"faces ({str(path)!r})")
        try:
            obj = load_mesh(path, keep_normals=keep)
        except (ImportError, ValueError, OSError) as err:
            r.fail(f"{key}.path", f"could not be read as a mesh ({str(path)!r}): {err}")
        except Exception as err:  # trimesh raises assorted errors on malformed files
            r.fail(f"{key}.path", f"could not be read as a mesh ({str(path)!r}): "
                                    f"{type(err).__name__}: {err}")
        r.limit(f"{key}.path", int(obj.vertices.shape[0]), "vertices",
                f"vertices ({str(path)!r}, loaded)")
        r.limit(f"{key}.path", int(obj.faces.shape[0]), "faces",
                f"faces ({str(path)!r}, loaded)")
        spec = {"type": "file", "path": str(path.resolve())}
        if not keep:
            spec["keep_normals"] = False
    elif kind == "mesh":
        r.keys(g, key, ("type", "vertices", "faces", "normals"))
        for k in ("vertices", "faces"):
            if k not in g:
                r.fail(f"{key}.{k}", "is missing")
        for k, name in (("vertices", "vertices"), ("faces", "faces")):
            if isinstance(g[k], list):
                r.limit(f"{key}.{k}", len(g[k]), name, k)
        v = r.numbers(g["vertices"], f"{key}.vertices")
        f = r.numbers(g["faces"], f"{key}.faces")
        if not np.all(f == np.round(f)):
            r.fail(f"{key}.faces", "must hold integer vertex indices")
        n = r.numbers(g["normals"], f"{key}.normals") if "normals" in g else None
        return r.build(key, Mesh, v, f.astype(np.int64), n)
    elif kind == "sphere_gbuffer":
        r.keys(g, key, ("type", "width", "height", "center", "radius", "fovy"))
        kwargs = {}
        for k in ("width", "height"):
            if k not in g:
                r.fail(f"{key}.{k}", "is missing")
            kwargs[k] = r.integer(g[k], f"{key}.{k}")
        _check_image(r, key, kwargs["width"], kwargs["height"])
        for k in ("center", "radius", "fovy"):
            if k in g:
                arr = r.numbers(g[k], f"{key}.{k}")
                kwargs[k] = float(arr) if arr.ndim == 0 else tuple(arr.tolist())
        spec.update(g)
        obj = r.build(key, sphere_gbuffer, **kwargs)
    else:  # inline G-buffer
        import jax.numpy as jnp

        r.keys(g, key, ("type", "points", "normals", "mask"))
        for k in ("points", "normals", "mask"):
            if k not in g:
                r.fail(f"{key}.{k}", "is missing")
        rows = g["points"]
        if isinstance(rows, list) and rows and isinstance(rows[0], list):
            _check_image(r, f"{key}.points", len(rows[0]), len(rows))
        p = r.numbers(g["points"], f"{key}.points")
        n = r.numbers(g["normals"], f"{key}.normals")
        m = g["mask"]
        if not (isinstance(m, list) and all(isinstance(row, list) and all(
                isinstance(x, bool) for x in row) for row in m)):
            r.fail(f"{key}.mask", "must be a list of lists of booleans")
        m = np.asarray(m, dtype=bool)
        if p.ndim != 3 or p.shape[-1] != 3 or n.shape != p.shape or m.shape != p.shape[:2]:
            r.fail(key, f"needs points and normals of shape (H, W, 3) and a mask (H, W), "
                               f"got {p.shape}, {n.shape}, {m.shape}")
        dt = jnp.result_type(float)
        return GBuffer(points=jnp.asarray(p, dt), normals=jnp.asarray(n, dt),
                       mask=jnp.asarray(m))
    _remember(obj, spec, _geometry_arrays(obj))
    return obj


def _read_light(r: _Reader, d, i: int) -> Light:
    key = f"lights[{i}]"
    d = dict(r.table(d, key))
    kind = r.string(d.pop("type", "point"), f"{key}.type", tuple(_LIGHTS))
    fields = _LIGHT_FIELDS[kind]
    r.keys(d, key, ("type",) + fields)
    kwargs = {k: r.numbers(v, f"{key}.{k}") for k, v in d.items()}
    return r.build(key, _LIGHTS[kind], **kwargs)


def _read_material(r: _Reader, d, key: str) -> Material:
    d = r.table(d, key)
    r.keys(d, key, _MATERIAL_FIELDS)
    return r.build(key, Material, **{k: r.numbers(v, f"{key}.{k}") for k, v in d.items()})


def _read_camera(r: _Reader, d) -> Camera:
    d = dict(r.table(d, "camera"))
    kind = r.string(d.pop("type", "look_at"), "camera.type", ("look_at", "orthographic",
                                                              "matrices"))
    if kind == "matrices":
        r.keys(d, "camera", ("type", "model_view", "projection", "width", "height"))
        for k in ("model_view", "projection", "width", "height"):
            if k not in d:
                r.fail(f"camera.{k}", "is missing")
        return r.build("camera", Camera, r.numbers(d["model_view"], "camera.model_view"),
                       r.numbers(d["projection"], "camera.projection"),
                       r.integer(d["width"], "camera.width"),
                       r.integer(d["height"], "camera.height"))
    allowed = _LOOK_AT if kind == "look_at" else _ORTHO
    r.keys(d, "camera", ("type",) + allowed)
    if kind == "look_at" and "eye" not in d:
        r.fail("camera.eye", "is missing")
    kwargs = {}
    for k, v in d.items():
        if k in ("width", "height"):
            kwargs[k] = r.integer(v, f"camera.{k}")
        else:
            arr = r.numbers(v, f"camera.{k}")
            kwargs[k] = float(arr) if arr.ndim == 0 else arr
    if kind == "look_at":
        return r.build("camera", Camera.look_at, **kwargs)
    return r.build("camera", Camera.orthographic, **kwargs)


def _read_options(r: _Reader, d) -> RenderOptions:
    import dataclasses

    d = r.table(d, "options")
    fields = {f.name: f.default for f in dataclasses.fields(RenderOptions)}
    r.keys(d, "options", tuple(fields))
    for k, v in d.items():
        if isinstance(fields[k], bool):
            if not isinstance(v, bool):
                r.fail(f"options.{k}", f"must be true or false, got {_kind(v)}")
        else:
            r.string(v, f"options.{k}")
    return r.build("options", RenderOptions, **d)


def _check_camera_size(r: _Reader, cam) -> None:
    """The camera's image size against the limits, before anything is built."""
    if not isinstance(cam, dict):
        return                                    # _read_camera says what is wrong
    size = {k: r.integer(cam[k], f"camera.{k}") for k in ("width", "height") if k in cam}
    params = inspect.signature(Camera.look_at).parameters
    _check_image(r, "camera", size.get("width", params["width"].default),
                 size.get("height", params["height"].default))


def _read_transform(r: _Reader, d, key: str) -> Transform:
    d = r.table(d, key)
    r.keys(d, key, _TRANSFORM_FIELDS)
    kwargs = {}
    for k, v in d.items():
        arr = r.numbers(v, f"{key}.{k}")
        kwargs[k] = float(arr) if arr.ndim == 0 else arr
    return r.build(key, Transform, **kwargs)


def _read_object(r: _Reader, d, i: int, base: Path | None):
    """(geometry, material, transform, back material) of the table `objects[i]`."""
    key = f"objects[{i}]"
    d = r.table(d, key)
    r.keys(d, key, _OBJECT_KEYS)
    for k in ("geometry", "material"):
        if k not in d:
            r.fail(f"{key}.{k}", "is missing")
    geometry = _read_geometry(r, d["geometry"], base, f"{key}.geometry")
    material = _read_material(r, d["material"], f"{key}.material")
    back = (_read_material(r, d["back_material"], f"{key}.back_material")
            if "back_material" in d else None)
    transform = (_read_transform(r, d["transform"], f"{key}.transform")
                 if "transform" in d else None)
    return geometry, material, transform, back


def _read_objects(r: _Reader, data: dict, base: Path | None) -> list[Object]:
    """The `[[objects]]` tables, each checked against the limits, and their running total of
    vertices and faces after each one is built (so that many objects under the limit each do
    not add up to a scene over it)."""
    for k in ("geometry", "material", "back_material", "transform"):
        if k in data:
            r.fail(k, "cannot be given with [[objects]] tables (each object has its own "
                      "geometry, material, back_material and transform)")
    tables = data["objects"]
    if not isinstance(tables, list) or not tables:
        r.fail("objects", f"must be a non-empty array of tables ([[objects]]), got "
                          f"{_kind(tables)}")
    objects, vertices, faces = [], 0, 0
    for i, d in enumerate(tables):
        geometry, material, transform, back = _read_object(r, d, i, base)
        key = f"objects[{i}]"
        if isinstance(geometry, Mesh):
            vertices, faces = vertices + geometry.n_vertices, faces + geometry.n_faces
            r.limit(key, vertices, "vertices", "vertices (the objects up to this one)")
            r.limit(key, faces, "faces", "faces (the objects up to this one)")
        objects.append(r.build(key, Object, geometry, material, transform=transform,
                               back_material=back))
    return objects


def scene_from_dict(data: dict, *, base: str | os.PathLike | None = None,
                    where: str = "scene", limits: SceneLimits | None = None) -> Scene:
    """Build a `Scene` from the parsed TOML of a scene file.

    Args:
        data: the tables of the file (as `tomllib.load` returns them).
        base: folder that relative mesh paths are relative to (default: the working folder).
        where: how error messages name the source (usually the file's path).
        limits: the resource limits (default `SceneLimits()`), checked before any geometry is
            built.

    Raises:
        SceneFileError: an unknown key, a missing key, a value of the wrong type, or a size
            over one of `limits`, named.
    """
    r = _Reader(where, limits)
    r.table(data, "")
    r.keys(data, "", _TOP_KEYS)
    if "version" in data and r.integer(data["version"], "version") > FORMAT_VERSION:
        r.fail("version", f"is {data['version']}; this diffshade reads scene files up to "
                          f"version {FORMAT_VERSION}")
    several = "objects" in data
    if not several:
        for k in ("geometry", "material"):
            if k not in data:
                r.fail(k, "is missing (or give [[objects]] tables)")
    if "camera" in data:
        _check_camera_size(r, data["camera"])
    folder = None if base is None else Path(base)
    if several:
        objects = _read_objects(r, data, folder)
    else:
        geometry = _read_geometry(r, data["geometry"], folder)
    if "lights" not in data:
        r.fail("lights", "is missing (add at least one [[lights]] table)")
    lights = data["lights"]
    if not isinstance(lights, list):
        r.fail("lights", f"must be an array of tables ([[lights]]), got {_kind(lights)}")
    lights = [_read_light(r, d, i) for i, d in enumerate(lights)]
    if not several:
        material = _read_material(r, data["material"], "material")
        back = (_read_material(r, data["back_material"], "back_material")
                if "back_material" in data else None)
        transform = (_read_transform(r, data["transform"], "transform")
                     if "transform" in data else None)
        if transform is not None and isinstance(geometry, GBuffer):
            r.fail("transform", "applies to a mesh; a G-buffer holds eye-space points and "
                                "normals and takes no pose")
    camera = _read_camera(r, data["camera"]) if "camera" in data else None
    options = _read_options(r, data.get("options", {}))
    kwargs = {}
    for k in ("global_ambient", "background"):
        if k in data:
            arr = r.numbers(data[k], k)
            kwargs[k] = float(arr) if arr.ndim == 0 else arr
    if several:
        return r.build("scene", Scene, objects, lights, camera=camera, options=options,
                       **kwargs)
    return r.build("scene", Scene, geometry, lights, material, camera, back_material=back,
                   transform=transform, options=options, **kwargs)


def load_scene(path: str | os.PathLike, *, limits: SceneLimits | None = None) -> Scene:
    """Read a scene file (TOML, see the module docstring) into a `Scene`.

    Mesh paths in the file are relative to the file's folder.

    Args:
        path: the scene file.
        limits: the resource limits (default `SceneLimits()`), checked before any geometry
            is built.

    Raises:
        FileNotFoundError: `path` does not exist.
        SceneFileError: the file is not valid TOML, a key is unknown, missing or of the
            wrong type, or a size is over one of `limits` (the message names the file, the
            key and the limit).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scene file not found: {str(path)!r}")
    _check_file_size(_Reader(str(path), limits), None, path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise SceneFileError(f"{path}: not a valid TOML file: {err}") from None
    except UnicodeDecodeError as err:
        raise SceneFileError(f"{path}: not a text (TOML) file: {err}") from None
    return scene_from_dict(data, base=path.parent, where=str(path), limits=limits)


# ----------------------------------------------------------------------------------------------
# Writing


def _plain(x):
    """An array as TOML-ready Python floats (scalars stay scalars, arrays nested lists)."""
    a = np.asarray(x)
    if a.dtype == bool:
        return a.tolist()
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.int64).tolist()
    if a.dtype == np.float32:   # shortest digits that read back as the same float32
        a = a.astype(str).astype(np.float64)
    a = a.astype(np.float64)
    return float(a) if a.ndim == 0 else a.tolist()


def _light_dict(light: Light) -> dict:
    kind = _LIGHT_NAMES.get(type(light))
    if kind is None:
        raise TypeError(f"save_scene: cannot write a light of type {type(light).__name__}")
    return {"type": kind, **{k: _plain(getattr(light, k)) for k in _LIGHT_FIELDS[kind]}}


def _material_dict(m: Material) -> dict:
    return {k: _plain(getattr(m, k)) for k in _MATERIAL_FIELDS}


def _camera_dict(cam: Camera) -> dict:
    recipe = cam.recipe_dict()
    if recipe is not None:
        kind = recipe.pop("kind", None)
        try:
            if kind == "look_at":
                again = Camera.look_at(width=cam.width, height=cam.height, **recipe)
            elif kind == "orthographic":
                mv = recipe.pop("model_view", None)
                if mv is not None:
                    recipe["model_view"] = np.asarray(mv).reshape(4, 4)
                again = Camera.orthographic(width=cam.width, height=cam.height, **recipe)
            else:
                again = None
        except (TypeError, ValueError):
            again = None
        if again is not None and all(
                np.array_equal(np.asarray(a), np.asarray(b))
                for a, b in ((again.model_view, cam.model_view),
                             (again.projection, cam.projection))):
            out = {"type": kind, "width": cam.width, "height": cam.height}
            for k, v in recipe.items():
                out[k] = _plain(v)
            return out
    return {"type": "matrices", "width": cam.width, "height": cam.height,
            "model_view": _plain(cam.model_view), "projection": _plain(cam.projection)}


def _geometry_dict(g, folder: Path | None) -> dict:
    spec = _source_of(g)
    if spec is not None:
        spec = dict(spec)
        if spec["type"] == "file" and folder is not None:
            spec["path"] = os.path.relpath(spec["path"], folder.resolve())
        return spec
    if isinstance(g, Mesh):
        out = {"type": "mesh", "vertices": _plain(g.vertices), "faces": _plain(g.faces)}
        if g.normals is not None:
            out["normals"] = _plain(g.normals)
        return out
    return {"type": "gbuffer", "points": _plain(g.points), "normals": _plain(g.normals),
            "mask": _plain(g.mask)}


def _transform_dict(t: Transform) -> dict:
    return {k: _plain(getattr(t, k)) for k in _TRANSFORM_FIELDS}


def _object_dict(o: Object, folder: Path | None) -> dict:
    out = {"geometry": _geometry_dict(o.geometry, folder), "material": _material_dict(o.material)}
    if o.back_material is not None:
        out["back_material"] = _material_dict(o.back_material)
    if o.transform is not None:
        out["transform"] = _transform_dict(o.transform)
    return out


def scene_to_dict(scene: Scene, *, folder: str | os.PathLike | None = None) -> dict:
    """The tables of a scene file for `scene` (see `save_scene`); `folder` is where the file
    will live (mesh file paths are written relative to it).

    A one-object scene gets the one-object tables (`[geometry]`, `[material]`, optional
    `[back_material]`, and `[transform]` only when its pose is not the identity); a scene of
    several objects gets one `[[objects]]` table per object, each with its `transform`."""
    if not isinstance(scene, Scene):
        raise TypeError(f"`scene` must be a diffshade Scene, got {type(scene).__name__}")
    folder = None if folder is None else Path(folder)
    data = {"version": FORMAT_VERSION,
            "global_ambient": _plain(scene.global_ambient),
            "background": _plain(scene.background),
            "options": scene.options.to_dict()}
    if len(scene.objects) == 1:
        o = scene.objects[0]
        data["geometry"] = _geometry_dict(o.geometry, folder)
    data["lights"] = [_light_dict(light) for light in scene.lights]
    if len(scene.objects) == 1:
        data["material"] = _material_dict(o.material)
        if o.back_material is not None:
            data["back_material"] = _material_dict(o.back_material)
        if not is_identity(o.transform):
            data["transform"] = _transform_dict(o.transform)
    else:
        data["objects"] = [_object_dict(o, folder) for o in scene.objects]
    if scene.camera is not None:
        data["camera"] = _camera_dict(scene.camera.refreshed())
    if not data["lights"]:
        del data["lights"]
    return data


def save_scene(scene: Scene, path: str | os.PathLike) -> str:
    """Write `scene` as a TOML scene file at `path`, atomically; returns the path.

    Every light, material, camera and option field is written, so `load_scene(path)` returns an
    equal scene (floats are written with all their digits).
    """
    import tomli_w

    path = Path(path)
    text = _compact(tomli_w.dumps(scene_to_dict(scene, folder=path.parent.absolute())))
    return save_text(path, text)        # UTF-8, as TOML requires


_INNER_ARRAY = re.compile(r"\[\n((?:[ \t]+[^\[\]\n]+,\n)+)[ \t]*\]")


def _compact(text: str) -> str:
    """Put each innermost array (one without nested arrays) on one line: `[1.0, 2.0, 3.0]`;
    arrays of arrays keep one row per line."""

    def one_line(m):
        return "[" + ", ".join(x.strip().rstrip(",") for x in m.group(1).splitlines()) + "]"

    return _INNER_ARRAY.sub(one_line, text)


# ----------------------------------------------------------------------------------------------
# Naming leaves: "material.diffuse", "lights[0].position"

_STEP = re.compile(r"\.?([A-Za-z_][A-Za-z0-9_]*)|\[(-?[0-9]+)\]")


def leaf_selector(scene: Scene, path: str):
    """A function `scene -> leaf` for a dotted path such as `"material.diffuse"`,
    `"lights[0].position"`, `"objects[1].transform.translation"` or `"global_ambient"` (what
    `fit`'s `free=` takes). A one-object scene also takes the one-object form's names
    (`material.diffuse`, `transform.rotation`, `geometry.vertices`, for `objects[0]....`).

    Raises:
        ValueError: the path does not parse, or names no array field of `scene` (the message
            names the path and says what exists there).
    """
    if not isinstance(path, str) or not path:
        raise ValueError(f"invalid parameter path {path!r}")
    steps, pos = [], 0
    while pos < len(path):
        m = _STEP.match(path, pos)
        if m is None or (pos == 0 and path[0] == ".") or m.end() == pos:
            raise ValueError(f"invalid parameter path {path!r} (expected e.g. 'material.diffuse' "
                             f"or 'lights[0].position')")
        steps.append(m.group(1) if m.group(1) is not None else int(m.group(2)))
        pos = m.end()
    obj, done = scene, ""
    for step in steps:
        if isinstance(step, int):
            if not isinstance(obj, tuple | list):
                raise ValueError(f"parameter path {path!r}: `{done}` is not a list")
            if not -len(obj) <= step < len(obj):
                raise ValueError(f"parameter path {path!r}: `{done}` has {len(obj)} entries, "
                                 f"no index {step}")
            obj, done = obj[step], f"{done}[{step}]"
        else:
            names = _field_names(obj)
            if step not in names:
                raise ValueError(f"parameter path {path!r}: `{done or 'scene'}` has no field "
                                 f"{step!r} (fields: {', '.join(names) or 'none'})")
            obj, done = getattr(obj, step), f"{done}.{step}" if done else step
    if not _is_float_array(obj):
        raise ValueError(f"parameter path {path!r} does not name an array of floats "
                         f"(it is {type(obj).__name__})")

    def select(s):
        o = s
        for step in steps:
            o = o[step] if isinstance(step, int) else getattr(o, step)
        return o

    return select


# the one-object form's names of a Scene (properties for `scene.objects[0].<name>`)
_SINGLE_OBJECT_NAMES = ("geometry", "material", "back_material", "transform")


def _field_names(obj) -> tuple[str, ...]:
    import dataclasses

    if not dataclasses.is_dataclass(obj):
        return ()
    names = tuple(f.name for f in dataclasses.fields(obj)
                  if not f.metadata.get("static", False) and _has_arrays(getattr(obj, f.name)))
    if isinstance(obj, Scene) and len(obj.objects) == 1:
        # a one-object scene also answers to `material.diffuse`, `transform.translation`
        names += tuple(n for n in _SINGLE_OBJECT_NAMES if _has_arrays(getattr(obj, n)))
    return names


def _has_arrays(x) -> bool:
    import jax

    return any(_is_float_array(leaf) for leaf in jax.tree_util.tree_leaves(x))


def _is_float_array(x) -> bool:
    import jax.numpy as jnp

    return hasattr(x, "dtype") and hasattr(x, "shape") and jnp.issubdtype(x.dtype, jnp.floating)
