"""Isosurfaces: marching squares (jit and host paths) and marching cubes.

* :mod:`.squares`: the 16 cases, saddle rules, static-shape jit/vmap/grad segments.
* :mod:`.contours`: host-side polylines, scikit-image's ``find_contours`` contract.
* :mod:`.chunks`: both in chunks for very large (memory-mapped) fields, same results.
* :mod:`.cubes` with its case table :mod:`.cube_table`.
"""

from .. import _compilation_cache  # noqa: F401  (configures JAX's cache before any compile)
from .chunks import find_contours_chunked as find_contours_chunked
from .chunks import marching_squares_chunked as marching_squares_chunked
from .chunks import resegment as resegment
from .contours import ShapeError as ShapeError
from .contours import find_contours as find_contours
from .contours import find_contours_multi as find_contours_multi
from .cubes import NoSurfaceError as NoSurfaceError
from .cubes import SparseTriangles as SparseTriangles
from .cubes import Triangles as Triangles
from .cubes import marching_cubes as marching_cubes
from .cubes import marching_cubes_static as marching_cubes_static
from .cubes import signed_volume as signed_volume
from .cubes import surface_area as surface_area
from .squares import CASE_NAMES as CASE_NAMES
from .squares import CompactSegments as CompactSegments
from .squares import Segments as Segments
from .squares import SparseSegments as SparseSegments
from .squares import compact_segments as compact_segments
from .squares import marching_squares as marching_squares
from .squares import segment_table as segment_table
