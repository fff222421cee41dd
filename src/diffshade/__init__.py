"""diffshade: exact, differentiable classic shading and isosurfaces on JAX.

The public API is re-exported here; implementation modules stay small and follow the pipeline
parameters -> lighting -> geometry -> raster -> render -> fit.
"""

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

__version__ = "0.1.0"
