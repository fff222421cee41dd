"""Raster: cameras and scenes, the rasterizer, render() and G-buffers.

geometry (eye space via the camera) -> fragments (coverage, barycentrics, depth) -> shading.
"""

from .. import _compilation_cache  # noqa: F401  (configures JAX's cache before any compile)
from .camera import Camera as Camera
from .gbuffer import GBuffer as GBuffer
from .gbuffer import sphere_gbuffer as sphere_gbuffer
from .objects import Object as Object
from .objects import scene_mesh as scene_mesh
from .pipeline import render as render
from .rasterizer import Fragments as Fragments
from .rasterizer import count_chunks as count_chunks
from .rasterizer import rasterize as rasterize
from .renderer import RenderOptions as RenderOptions
from .renderer import lights_to_eye as lights_to_eye
from .renderer import shade_fragments as shade_fragments
from .scene import Scene as Scene
from .scene import changes_coverage as changes_coverage
from .scene import rasterize_scene as rasterize_scene
from .tiles import render_tiled as render_tiled
