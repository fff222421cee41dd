"""Shading: lights, materials, the lighting equation, Blinn-exponent matching, terrain hill shading.

Pure functions of eye-space points and normals; nothing here knows about meshes or images.
"""

from .. import _compilation_cache  # noqa: F401  (configures JAX's cache before any compile)
from . import terrain as terrain
from .lighting import MODELS as MODELS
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
from .shininess import lobe_mismatch as lobe_mismatch
from .terrain import sun_direction as sun_direction
from .terrain import terrain_normals as terrain_normals
