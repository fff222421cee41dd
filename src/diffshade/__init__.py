"""diffshade: exact, differentiable classic shading and isosurfaces on JAX.

The public API is re-exported here. The subpackages follow the pipeline, and nothing imports
"upwards":

    shading/   lights, materials, the lighting equation        (eye-space points and normals)
    geometry/  meshes, primitives, normals, transforms
    raster/    camera, scene, rasterizer, render, G-buffers
    iso/       marching squares and cubes
    fitting/   least-squares fits of scene parameters to images
    reference/ real OpenGL (Mesa llvmpipe) for conformance tests
"""

# `import diffshade` is instant: the public names are loaded on first use (PEP 562), so that the
# `diffshade` command answers `--help` without importing JAX. Every subpackage configures JAX's
# persistent compilation cache (`diffshade.compilation_cache`) when it is first imported.

import importlib as _importlib
from typing import TYPE_CHECKING as _TYPE_CHECKING

__version__ = "0.1.0"

# public name -> (module relative to this package, attribute; None for the module itself)
_LAZY = {
    'compilation_cache': ('._compilation_cache', None),
    'geometry': ('.geometry', None),
    'BatchFitResult': ('.fitting', 'BatchFitResult'),
    'BoundedLevenbergMarquardt': ('.fitting', 'BoundedLevenbergMarquardt'),
    'FitResult': ('.fitting', 'FitResult'),
    'Target': ('.fitting', 'Target'),
    'TexelMaps': ('.fitting', 'TexelMaps'),
    'check_params': ('.fitting', 'check_params'),
    'fit': ('.fitting', 'fit'),
    'fit_batch': ('.fitting', 'fit_batch'),
    'fit_texels': ('.fitting', 'fit_texels'),
    'free_leaf_domains': ('.fitting', 'free_leaf_domains'),
    'load_target': ('.fitting', 'load_target'),
    'solve': ('.fitting', 'solve'),
    'woodham': ('.fitting', 'woodham'),
    'Mesh': ('.geometry', 'Mesh'),
    'Transform': ('.geometry', 'Transform'),
    'laplacian': ('.geometry', 'laplacian'),
    'cube': ('.geometry', 'cube'),
    'face_normals': ('.geometry', 'face_normals'),
    'height_field': ('.geometry', 'height_field'),
    'icosphere': ('.geometry', 'icosphere'),
    'implicit_mesh': ('.geometry', 'implicit_mesh'),
    'load_mesh': ('.geometry', 'load_mesh'),
    'parametric_mesh': ('.geometry', 'parametric_mesh'),
    'plane': ('.geometry', 'plane'),
    'teapot': ('.geometry', 'teapot'),
    'tetra_sphere': ('.geometry', 'tetra_sphere'),
    'torus': ('.geometry', 'torus'),
    'transforms': ('.geometry', 'transforms'),
    'uv_sphere': ('.geometry', 'uv_sphere'),
    'vertex_normals': ('.geometry', 'vertex_normals'),
    'frustum': ('.geometry.transforms', 'frustum'),
    'look_at': ('.geometry.transforms', 'look_at'),
    'normal_matrix': ('.geometry.transforms', 'normal_matrix'),
    'ortho': ('.geometry.transforms', 'ortho'),
    'perspective': ('.geometry.transforms', 'perspective'),
    'rotate': ('.geometry.transforms', 'rotate'),
    'scale': ('.geometry.transforms', 'scale'),
    'translate': ('.geometry.transforms', 'translate'),
    'load_png': ('.io', 'load_png'),
    'save_png': ('.io', 'save_png'),
    'to_uint8': ('.io', 'to_uint8'),
    'CompactSegments': ('.iso', 'CompactSegments'),
    'Segments': ('.iso', 'Segments'),
    'SparseSegments': ('.iso', 'SparseSegments'),
    'SparseTriangles': ('.iso', 'SparseTriangles'),
    'IsoTriangles': ('.iso', 'Triangles'),
    'compact_segments': ('.iso', 'compact_segments'),
    'find_contours': ('.iso', 'find_contours'),
    'find_contours_chunked': ('.iso', 'find_contours_chunked'),
    'find_contours_multi': ('.iso', 'find_contours_multi'),
    'marching_cubes': ('.iso', 'marching_cubes'),
    'marching_cubes_static': ('.iso', 'marching_cubes_static'),
    'marching_squares': ('.iso', 'marching_squares'),
    'marching_squares_chunked': ('.iso', 'marching_squares_chunked'),
    'resegment': ('.iso', 'resegment'),
    'segment_table': ('.iso', 'segment_table'),
    'isosurface_volume': ('.iso', 'signed_volume'),
    'isosurface_area': ('.iso', 'surface_area'),
    'Camera': ('.raster', 'Camera'),
    'Fragments': ('.raster', 'Fragments'),
    'Object': ('.raster', 'Object'),
    'scene_mesh': ('.raster', 'scene_mesh'),
    'GBuffer': ('.raster', 'GBuffer'),
    'RenderOptions': ('.raster', 'RenderOptions'),
    'Scene': ('.raster', 'Scene'),
    'count_chunks': ('.raster', 'count_chunks'),
    'lights_to_eye': ('.raster', 'lights_to_eye'),
    'rasterize': ('.raster', 'rasterize'),
    'rasterize_scene': ('.raster', 'rasterize_scene'),
    'render': ('.raster', 'render'),
    'render_tiled': ('.raster', 'render_tiled'),
    'shade_fragments': ('.raster', 'shade_fragments'),
    'sphere_gbuffer': ('.raster', 'sphere_gbuffer'),
    'SceneFileError': ('.scene_file', 'SceneFileError'),
    'load_scene': ('.scene_file', 'load_scene'),
    'save_scene': ('.scene_file', 'save_scene'),
    'DirectionalLight': ('.shading', 'DirectionalLight'),
    'Light': ('.shading', 'Light'),
    'Material': ('.shading', 'Material'),
    'PointLight': ('.shading', 'PointLight'),
    'SpotLight': ('.shading', 'SpotLight'),
    'attenuation': ('.shading', 'attenuation'),
    'blinn_exponent': ('.shading', 'blinn_exponent'),
    'blinn_specular': ('.shading', 'blinn_specular'),
    'from_homogeneous': ('.shading', 'from_homogeneous'),
    'halfway': ('.shading', 'halfway'),
    'normalize': ('.shading', 'normalize'),
    'phong_specular': ('.shading', 'phong_specular'),
    'reflect': ('.shading', 'reflect'),
    'safe_pow': ('.shading', 'safe_pow'),
    'shade': ('.shading', 'shade'),
    'spot_factor': ('.shading', 'spot_factor'),
    'sun_direction': ('.shading', 'sun_direction'),
    'terrain_normals': ('.shading', 'terrain_normals'),
}

__all__ = sorted(n for n in _LAZY if not n.startswith("_"))


def __getattr__(name: str):
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'diffshade' has no attribute {name!r}") from None
    value = _importlib.import_module(module, __name__)
    if attr is not None:
        value = getattr(value, attr)
    globals()[name] = value             # later lookups skip __getattr__
    return value


def __dir__():
    return sorted(n for n in set(globals()) | set(_LAZY) if not n.startswith("_") or
                  n.startswith("__"))


if "jax" in __import__("sys").modules:       # JAX is loaded already: configure its cache now
    from . import _compilation_cache  # noqa: F401


if _TYPE_CHECKING:     # static analysers and IDEs see the names as plain imports
    from . import _compilation_cache as compilation_cache  # noqa: F401
    from . import geometry as geometry
    from .fitting import BatchFitResult as BatchFitResult
    from .fitting import BoundedLevenbergMarquardt as BoundedLevenbergMarquardt
    from .fitting import FitResult as FitResult
    from .fitting import Target as Target
    from .fitting import TexelMaps as TexelMaps
    from .fitting import check_params as check_params
    from .fitting import fit as fit
    from .fitting import fit_batch as fit_batch
    from .fitting import fit_texels as fit_texels
    from .fitting import free_leaf_domains as free_leaf_domains
    from .fitting import load_target as load_target
    from .fitting import solve as solve
    from .fitting import woodham as woodham
    from .geometry import Mesh as Mesh
    from .geometry import Transform as Transform
    from .geometry import cube as cube
    from .geometry import face_normals as face_normals
    from .geometry import height_field as height_field
    from .geometry import icosphere as icosphere
    from .geometry import implicit_mesh as implicit_mesh
    from .geometry import laplacian as laplacian
    from .geometry import load_mesh as load_mesh
    from .geometry import parametric_mesh as parametric_mesh
    from .geometry import plane as plane
    from .geometry import teapot as teapot
    from .geometry import tetra_sphere as tetra_sphere
    from .geometry import torus as torus
    from .geometry import transforms as transforms
    from .geometry import uv_sphere as uv_sphere
    from .geometry import vertex_normals as vertex_normals
    from .geometry.transforms import frustum as frustum
    from .geometry.transforms import look_at as look_at
    from .geometry.transforms import normal_matrix as normal_matrix
    from .geometry.transforms import ortho as ortho
    from .geometry.transforms import perspective as perspective
    from .geometry.transforms import rotate as rotate
    from .geometry.transforms import scale as scale
    from .geometry.transforms import translate as translate
    from .io import load_png as load_png
    from .io import save_png as save_png
    from .io import to_uint8 as to_uint8
    from .iso import CompactSegments as CompactSegments
    from .iso import Segments as Segments
    from .iso import SparseSegments as SparseSegments
    from .iso import SparseTriangles as SparseTriangles
    from .iso import Triangles as IsoTriangles  # noqa: F401
    from .iso import compact_segments as compact_segments
    from .iso import find_contours as find_contours
    from .iso import find_contours_chunked as find_contours_chunked
    from .iso import find_contours_multi as find_contours_multi
    from .iso import marching_cubes as marching_cubes
    from .iso import marching_cubes_static as marching_cubes_static
    from .iso import marching_squares as marching_squares
    from .iso import marching_squares_chunked as marching_squares_chunked
    from .iso import resegment as resegment
    from .iso import segment_table as segment_table
    from .iso import signed_volume as isosurface_volume  # noqa: F401
    from .iso import surface_area as isosurface_area  # noqa: F401
    from .raster import Camera as Camera
    from .raster import Fragments as Fragments
    from .raster import GBuffer as GBuffer
    from .raster import Object as Object
    from .raster import RenderOptions as RenderOptions
    from .raster import Scene as Scene
    from .raster import count_chunks as count_chunks
    from .raster import lights_to_eye as lights_to_eye
    from .raster import rasterize as rasterize
    from .raster import rasterize_scene as rasterize_scene
    from .raster import render as render
    from .raster import render_tiled as render_tiled
    from .raster import scene_mesh as scene_mesh
    from .raster import shade_fragments as shade_fragments
    from .raster import sphere_gbuffer as sphere_gbuffer
    from .scene_file import SceneFileError as SceneFileError
    from .scene_file import load_scene as load_scene
    from .scene_file import save_scene as save_scene
    from .shading import DirectionalLight as DirectionalLight
    from .shading import Light as Light
    from .shading import Material as Material
    from .shading import PointLight as PointLight
    from .shading import SpotLight as SpotLight
    from .shading import attenuation as attenuation
    from .shading import blinn_exponent as blinn_exponent
    from .shading import blinn_specular as blinn_specular
    from .shading import from_homogeneous as from_homogeneous
    from .shading import halfway as halfway
    from .shading import normalize as normalize
    from .shading import phong_specular as phong_specular
    from .shading import reflect as reflect
    from .shading import safe_pow as safe_pow
    from .shading import shade as shade
    from .shading import spot_factor as spot_factor
    from .shading import sun_direction as sun_direction
    from .shading import terrain_normals as terrain_normals
