"""diffshade: exact, differentiable classic shading and isosurfaces on JAX.

The public API is re-exported here; implementation modules stay small and follow the pipeline
parameters -> lighting -> geometry -> raster -> render -> fit.
"""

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
from .isosurface import Triangles as IsoTriangles
from .isosurface import marching_cubes as marching_cubes
from .isosurface import marching_cubes_static as marching_cubes_static
from .isosurface import signed_volume as isosurface_volume
from .isosurface import surface_area as isosurface_area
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
from .shininess import blinn_exponent as blinn_exponent

__version__ = "0.1.0"
