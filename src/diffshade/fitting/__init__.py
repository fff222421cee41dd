"""Fitting: least-squares fits of scene parameters to images (optimistix solvers)."""

from .. import _compilation_cache  # noqa: F401  (configures JAX's cache before any compile)
from .batch import BatchFitResult as BatchFitResult
from .batch import fit_batch as fit_batch
from .bounded_lm import BoundedLevenbergMarquardt as BoundedLevenbergMarquardt
from .checks import check_params as check_params
from .goodness import Goodness as Goodness
from .least_squares import FitResult as FitResult
from .least_squares import StartResults as StartResults
from .least_squares import fit as fit
from .least_squares import free_leaf_domains as free_leaf_domains
from .least_squares import solve as solve
from .targets import Target as Target
from .targets import load_target as load_target
from .texels import TexelMaps as TexelMaps
from .texels import fit_texels as fit_texels
from .texels import woodham as woodham
from .uncertainty import Identifiability as Identifiability
