"""diffshade: exact, differentiable classic shading and isosurfaces on JAX.

The public API is re-exported here; implementation modules stay small and follow the pipeline
parameters -> lighting -> geometry -> raster -> render -> fit. Mesh constructors live in
`diffshade.geometry`, matrices in `diffshade.transforms` (both also importable from here).
"""

from . import geometry as geometry
from . import transforms as transforms
from .contours import CompactSegments as CompactSegments
from .contours import Segments as Segments
from .contours import compact_segments as compact_segments
from .contours import find_contours as find_contours
from .contours import find_contours_multi as find_contours_multi
from .contours import marching_squares as marching_squares
from .contours import segment_table as segment_table
from .contours import sun_direction as sun_direction
from .contours import terrain_normals as terrain_normals
from .fitting import FitResult as FitResult
from .fitting import fit as fit
from .fitting import free_leaf_domains as free_leaf_domains
from .fitting import solve as solve
from .gbuffer import GBuffer as GBuffer
from .gbuffer import sphere_gbuffer as sphere_gbuffer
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
from .geometry import uv_sphere as uv_sphere
from .geometry import vertex_normals as vertex_normals
from .io import load_png as load_png
from .io import save_png as save_png
from .io import to_uint8 as to_uint8
from .isosurface import Triangles as IsoTriangles  # noqa: F401
from .isosurface import marching_cubes as marching_cubes
from .isosurface import marching_cubes_static as marching_cubes_static
from .isosurface import signed_volume as isosurface_volume  # noqa: F401
from .isosurface import surface_area as isosurface_area  # noqa: F401
from .lighting import attenuation as attenuation
from .lighting import blinn_specular as blinn_specular
from .lighting import halfway as halfway
from .lighting import normalize as normalize
from .lighting import phong_specular as phong_specular
from .lighting import reflect as reflect
from .lighting import safe_pow as safe_pow
from .lighting import shade as shade
from .lighting import spot_factor as spot_factor
from .lights import DirectionalLight as DirectionalLight
from .lights import Light as Light
from .lights import PointLight as PointLight
from .lights import SpotLight as SpotLight
from .lights import from_homogeneous as from_homogeneous
from .materials import Material as Material
from .raster import Fragments as Fragments
from .raster import rasterize as rasterize
from .render import lights_to_eye as lights_to_eye
from .render import render as render
from .render import shade_fragments as shade_fragments
from .shininess import blinn_exponent as blinn_exponent
from .transforms import frustum as frustum
from .transforms import look_at as look_at
from .transforms import normal_matrix as normal_matrix
from .transforms import ortho as ortho
from .transforms import perspective as perspective
from .transforms import rotate as rotate
from .transforms import scale as scale
from .transforms import translate as translate

__version__ = "0.1.0"
