"""Geometry: triangle meshes, primitives, normals, poses, Bezier patches, parametric/implicit
surfaces."""

from .. import _compilation_cache  # noqa: F401  (configures JAX's cache before any compile)
from . import transforms as transforms
from .bezier import bernstein as bernstein
from .bezier import bezier_curve as bezier_curve
from .bezier import bezier_patch as bezier_patch
from .bezier import bezier_patch_normals as bezier_patch_normals
from .bezier import revolve_profile as revolve_profile
from .bezier import teapot as teapot
from .bezier import teapot_patches as teapot_patches
from .bezier import tessellate_patches as tessellate_patches
from .bezier import tube_patches as tube_patches
from .io import load_mesh as load_mesh
from .mesh import Mesh as Mesh
from .mesh import concatenate as concatenate
from .mesh import laplacian as laplacian
from .normals import face_areas as face_areas
from .normals import face_normals as face_normals
from .normals import implicit_normals as implicit_normals
from .normals import parametric_normals as parametric_normals
from .normals import safe_normalize as safe_normalize
from .normals import vertex_normals as vertex_normals
from .pose import Transform as Transform
from .pose import rotation_matrix as rotation_matrix
from .primitives import cube as cube
from .primitives import height_field as height_field
from .primitives import icosphere as icosphere
from .primitives import plane as plane
from .primitives import tetra_sphere as tetra_sphere
from .primitives import torus as torus
from .primitives import uv_sphere as uv_sphere
from .surfaces import ellipsoid as ellipsoid
from .surfaces import ellipsoid_param as ellipsoid_param
from .surfaces import implicit_mesh as implicit_mesh
from .surfaces import implicit_torus as implicit_torus
from .surfaces import parametric_mesh as parametric_mesh
from .surfaces import quadric as quadric
from .surfaces import sphere_param as sphere_param
from .surfaces import torus_param as torus_param
