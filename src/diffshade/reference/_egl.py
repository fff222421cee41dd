"""What both OpenGL reference pipelines share: the headless EGL environment, availability, records.

Importing this module (which `diffshade.reference.glsl` and `diffshade.reference.fixed_function`
do first) sets `EGL_PLATFORM=surfaceless` and `PYOPENGL_PLATFORM=egl` if they are unset, with
`LIBGL_ALWAYS_SOFTWARE=1` and glvnd restricted to Mesa's EGL vendor, so that a GPU is never picked:
the reference is always Mesa's llvmpipe. It must happen before PyOpenGL and libEGL are loaded.

Also here: the plain-data records that both
pipelines upload (diffshade lights and materials flattened to float64 NumPy dictionaries, in eye
space), argument checks, the GL_POINTS pixel layout of the per-point references, and
`snap_to_subpixel_grid` (llvmpipe's 1/256-pixel vertex snapping, applied to test geometry).
Process-wide state (contexts, compiled programs, framebuffers) lives in `STATE`, created lazily.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np

# Must happen before PyOpenGL and libEGL are loaded. setdefault: never override a user's choice.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
# The reference is llvmpipe even on a machine with a GPU: only Mesa's EGL vendor, software only.
os.environ.setdefault("LIBGL_ALWAYS_SOFTWARE", "1")
_MESA_EGL_VENDOR = "/usr/share/glvnd/egl_vendor.d/50_mesa.json"
if os.path.exists(_MESA_EGL_VENDOR):
    os.environ.setdefault("__EGL_VENDOR_LIBRARY_FILENAMES", _MESA_EGL_VENDOR)

__all__ = [
    "MAX_LIGHTS",
    "LLVMPIPE_SUBPIXEL_BITS",
    "snap_to_subpixel_grid",
]

MAX_LIGHTS = 8  # GL_MAX_LIGHTS of the fixed-function pipeline; the shaders use the same bound.
_GL_SPECULAR_MAX = 128.0  # glMaterial(GL_SHININESS) and glLight(GL_SPOT_EXPONENT) range [0, 128]

# ----------------------------------------------------------------------------------------------
# Plain-data view of diffshade lights and materials (float64 NumPy, no JAX needed downstream).


def light_records(lights, model_view=None) -> list[dict]:
    """Flatten diffshade lights (batched or not) into eye-space records, one per GL light.

    Each record: kind ("point" | "directional" | "spot"), position (4,) homogeneous (w = 0 for a
    directional light, its xyz normalized), ambient/diffuse/specular (3,), attenuation (3,),
    spot_direction (3,) unit, cutoff and exponent (degrees / exponent; 180 and 0 when no cone).
    With `model_view`, positions and spot directions are world space and transformed as glLight
    does (position by the full matrix, direction by its upper-left 3x3).
    """
    from ..shading.lights import DirectionalLight, Light, PointLight, SpotLight

    if isinstance(lights, Light):
        lights = [lights]
    if not isinstance(lights, Sequence) or isinstance(lights, str):
        raise TypeError(
            f"`lights` must be a light or a list of lights, got {type(lights).__name__}")
    records = []
    for i, light in enumerate(lights):
        if not isinstance(light, (PointLight, DirectionalLight, SpotLight)):
            raise TypeError(
                f"`lights[{i}]` must be a PointLight, DirectionalLight or SpotLight, got "
                f"{type(light).__name__}"
            )
        batch = light.batch_shape
        count = math.prod(batch)

        def field(name, light=light, batch=batch, count=count):
            v = np.asarray(getattr(light, name), dtype=np.float64)
            core = v.shape[v.ndim - light._core_ndim(name):]
            return np.broadcast_to(v, batch + core).reshape((count,) + core)

        f = {name: field(name) for name in vars(light) if not name.startswith("_")}
        for j in range(count):
            rec = {
                "ambient": f["ambient"][j], "diffuse": f["diffuse"][j],
                "specular": f["specular"][j], "attenuation": np.array([1.0, 0.0, 0.0]),
                "spot_direction": np.array([0.0, 0.0, -1.0]), "cutoff": 180.0, "exponent": 0.0,
            }
            if isinstance(light, DirectionalLight):
                d = f["direction"][j]
                if model_view is not None:
                    d = model_view[:3, :3] @ d
                rec["kind"] = "directional"
                rec["position"] = np.append(d / np.linalg.norm(d), 0.0)
            else:
                p = np.append(f["position"][j], 1.0)
                if model_view is not None:
                    p = model_view @ p
                    p = p / p[3]
                rec["kind"] = "point"
                rec["position"] = p
                rec["attenuation"] = f["attenuation"][j]
            if isinstance(light, SpotLight):
                if float(f["softness"][j]) != 0.0:
                    raise ValueError(
                        f"`lights[{i}].softness` must be 0 for OpenGL (its spot edge is hard), "
                        f"got {float(f['softness'][j])}"
                    )
                s = f["direction"][j]
                if model_view is not None:
                    s = model_view[:3, :3] @ s
                rec["kind"] = "spot"
                rec["spot_direction"] = s / np.linalg.norm(s)
                rec["cutoff"] = float(f["cutoff"][j])
                rec["exponent"] = float(f["exponent"][j])
            records.append(rec)
    if not records:
        raise ValueError("`lights` must contain at least one light, got none")
    if len(records) > MAX_LIGHTS:
        raise ValueError(
            f"`lights` may hold at most {MAX_LIGHTS} lights (GL_MAX_LIGHTS), got {len(records)}"
        )
    return records


def material_record(material) -> dict:
    """A diffshade Material as a record of float64 NumPy fields (RGBA colours, shininess, alpha)."""
    from ..shading.materials import Material

    if not isinstance(material, Material):
        raise TypeError(f"`material` must be a diffshade.Material, got {type(material).__name__}")
    rec = {}
    for name in ("ambient", "diffuse", "specular", "emission"):
        v = np.asarray(getattr(material, name), dtype=np.float64)
        if v.shape != (3,):
            raise ValueError(
                f"`material.{name}` must have shape (3,) here (no batch), got {v.shape}")
        rec[name] = v
    for name in ("shininess", "alpha"):
        v = np.asarray(getattr(material, name), dtype=np.float64)
        if v.shape != ():
            raise ValueError(f"`material.{name}` must be a scalar here (no batch), got {v.shape}")
        rec[name] = float(v)
    return rec


def check_rgb(x, name) -> np.ndarray:
    """`x` (a scalar or RGB) as a finite float64 (3,) array; a ValueError naming `name` else."""
    v = np.asarray(x, dtype=np.float64)
    if v.ndim == 0:
        v = np.full(3, float(v))
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"`{name}` must be a finite scalar or RGB triple, got {x!r}")
    return v


def check_rgba(x, name) -> np.ndarray:
    """`x` as a finite float64 RGBA (4,) array; a ValueError naming `name` else."""
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (4,) or not np.all(np.isfinite(v)):
        raise ValueError(f"`{name}` must be a finite RGBA 4-tuple, got {x!r}")
    return v


def check_matrix(x, name) -> np.ndarray:
    """`x` as a finite float64 (4, 4) matrix; a ValueError naming `name` else."""
    m = np.asarray(x, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"`{name}` must be a finite (4, 4) matrix, got shape {m.shape}")
    return m


def check_size(x, name) -> int:
    """`x` as an image size in pixels, an int in [1, 4096]; a ValueError naming `name` else."""
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or not 1 <= x <= 4096:
        raise ValueError(f"`{name}` must be an int in [1, 4096], got {x!r}")
    return int(x)


def mesh_arrays(vertices, normals, faces):
    """(vertices (n, 3), normals (n, 3), faces (m, 3)) checked, as float64 / int arrays."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"`vertices` must be a finite (n, 3) array, got shape {v.shape}")
    if normals is None:
        raise ValueError("`normals` must be an (n, 3) array (OpenGL needs per-vertex normals)")
    n = np.asarray(normals, dtype=np.float64)
    if n.shape != v.shape or not np.all(np.isfinite(n)):
        raise ValueError(f"`normals` must be a finite array of shape {v.shape}, got {n.shape}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"`faces` must be an (m, 3) integer array, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"`faces` indices must be in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    return v, n, f


def points_arrays(points, normals):
    """(points (n, 3), normals (n, 3)) checked, as float64 arrays."""
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"`points` must be a finite (n, 3) array, got shape {p.shape}")
    if n.shape != p.shape or not np.all(np.isfinite(n)):
        raise ValueError(f"`normals` must be a finite array of shape {p.shape}, got {n.shape}")
    if len(p) == 0 or len(p) > 2**20:
        raise ValueError(f"`points` must hold between 1 and 2**20 points, got {len(p)}")
    return p, n


def check_choice(value, name, choices):
    """A ValueError naming `name` unless `value` is one of `choices`."""
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {list(choices)!r}, got {value!r}")


def check_fixed_function_ranges(lights, mat):
    """A ValueError when a record is outside what glLight / glMaterial accept."""
    # Outside [0, 128] glMaterial/glLight raise GL_INVALID_VALUE and keep the old value.
    if not 0.0 <= mat["shininess"] <= _GL_SPECULAR_MAX:
        raise ValueError(
            "`material.shininess` must be in [0, 128] for fixed-function GL, got "
            f"{mat['shininess']}"
        )
    for i, rec in enumerate(lights):
        if not 0.0 <= rec["exponent"] <= _GL_SPECULAR_MAX:
            raise ValueError(
                f"spot `exponent` of light {i} must be in [0, 128] for fixed-function GL, got "
                f"{rec['exponent']}"
            )


def points_layout(count: int) -> tuple[int, int]:
    """(width, height) of the framebuffer holding `count` points, one pixel each, row by row."""
    width = min(count, 256)
    return width, -(-count // width)


def pixel_ndc(count: int, width: int, height: int) -> np.ndarray:
    """NDC (x, y) of the centres of pixels 0..count-1, filled row by row from GL's bottom row."""
    i = np.arange(count)
    x = (2.0 * (i % width) + 1.0) / width - 1.0
    y = (2.0 * (i // width) + 1.0) / height - 1.0
    return np.stack([x, y], axis=1)

def finish_image(rgba, depth, return_coverage):
    """GL's bottom-up framebuffer as a float32 image with row 0 on top (and coverage, if asked)."""
    img = np.ascontiguousarray(rgba[::-1], dtype=np.float32)
    if not return_coverage:
        return img
    return img, np.ascontiguousarray(depth[::-1] < 1.0)


# ----------------------------------------------------------------------------------------------
# Process-wide state (contexts, programs, framebuffers; `opengl.gl_available`'s answer)


STATE: dict = {}


# ----------------------------------------------------------------------------------------------
# Comparing with a rasterizer that uses exact positions


LLVMPIPE_SUBPIXEL_BITS = 8  # llvmpipe snaps window x, y to 1/256 pixel before triangle setup


def snap_to_subpixel_grid(vertices, model_view, projection, width, height,
                          bits: int = LLVMPIPE_SUBPIXEL_BITS) -> np.ndarray:
    """Move vertices so that their window positions lie on the rasterizer's subpixel grid.

    GL rasterizers snap window coordinates to a fixed-point grid (llvmpipe: 1/256 pixel) before
    coverage and interpolation; diffshade rasterizes the exact positions. Near a specular highlight
    that 1/512-pixel shift is worth ~1e-4 in colour at 128 px, so comparisons snap the geometry
    first: each vertex keeps its eye-space depth and moves (at most 1/512 pixel) to the grid point,
    found by solving (P_x - x_ndc P_w) e = 0, (P_y - y_ndc P_w) e = 0 for the eye-space e.

    Args:
        vertices: (n, 3) object-space positions; model_view, projection: (4, 4).
        width, height: the viewport in pixels.

    Returns:
        (n, 3) float64 object-space positions.
    """
    v = np.asarray(vertices, dtype=float)
    mv, proj = np.asarray(model_view, dtype=float), np.asarray(projection, dtype=float)
    eye = np.c_[v, np.ones(len(v))] @ mv.T
    clip = eye @ proj.T
    win = (clip[:, :2] / clip[:, 3:] + 1.0) / 2.0 * [width, height]
    ndc = np.round(win * 2**bits) / 2**bits / [width, height] * 2.0 - 1.0
    rows = [proj[0] - ndc[:, :1] * proj[3], proj[1] - ndc[:, 1:] * proj[3]]  # each (n, 4)
    # Unknowns x, y; known z = eye z, w = 1: a x + b y = -(c z + d) for both rows.
    a = np.stack([rows[0][:, :2], rows[1][:, :2]], axis=1)  # (n, 2, 2)
    rhs = -np.stack([rows[k][:, 2] * eye[:, 2] + rows[k][:, 3] for k in range(2)], axis=1)
    xy = np.linalg.solve(a, rhs[..., None])[..., 0]
    snapped = np.c_[xy, eye[:, 2], np.ones(len(v))]
    return (snapped @ np.linalg.inv(mv).T)[:, :3]
