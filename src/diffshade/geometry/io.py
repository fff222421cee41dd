"""Loading triangle meshes from OBJ/PLY/STL/... files through trimesh (an optional dependency).

Install it with `pip install "diffshade[mesh]"` (or `pip install trimesh`). Polygons are
triangulated by trimesh; its vertex normals are kept when the file has them.
"""

from __future__ import annotations

import os

import numpy as np

from .mesh import Mesh

__all__ = ["load_mesh"]


def load_mesh(path: str | os.PathLike, *, keep_normals: bool = True) -> Mesh:
    """Load the triangles of a mesh file (OBJ, PLY, STL, OFF, ...) as a `Mesh`.

    Several objects in one file are concatenated. `keep_normals=False` drops the file's normals
    (they are then averaged from the faces when rendering). Raises ImportError naming the missing
    package when trimesh is not installed.
    """
    try:
        import trimesh
    except ImportError as err:
        raise ImportError(
            "diffshade.geometry.io.load_mesh needs the optional package `trimesh`: "
            'install it with `pip install "diffshade[mesh]"` or `pip install trimesh`'
        ) from err
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"`path` does not exist: {path!r}")
    loaded = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(loaded.vertices, dtype=np.float64)
    f = np.asarray(loaded.faces, dtype=np.int64)
    if v.size == 0 or f.size == 0:
        raise ValueError(f"`path` {path!r} contains no triangles")
    normals = None
    if keep_normals and "vertex_normals" in getattr(loaded, "_cache", {}):
        normals = np.asarray(loaded.vertex_normals, dtype=np.float64)
    return Mesh(v, f, normals)
