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

from . import _compilation_cache as compilation_cache  # noqa: F401 - persistent JAX cache, on by default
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
from .geometry import cube as cube
from .geometry import face_normals as face_normals
from .geometry import height_field as height_field
from .geometry import icosphere as icosphere
from .geometry import implicit_mesh as implicit_mesh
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
from .raster import RenderOptions as RenderOptions
from .raster import Scene as Scene
from .raster import count_chunks as count_chunks
from .raster import lights_to_eye as lights_to_eye
from .raster import rasterize as rasterize
from .raster import rasterize_scene as rasterize_scene
from .raster import render as render
from .raster import render_tiled as render_tiled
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

__version__ = "0.1.0"
