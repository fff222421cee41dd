"""Marching cubes: triangle meshes of isosurfaces ``{x : f(x) = level}`` of 3-D sampled fields.

The volume ``f`` is sampled on a grid; each *cell* is the cube between 8 neighbouring samples.
A corner is *positive* when its value is strictly above ``level`` (a sample equal to the level
counts as below, like scikit-image). A cell whose corners are not all of one sign is crossed by
the surface; its crossing points lie on the cube edges whose two corners differ in sign, at the
linear interpolation ``p = p_a + t (p_b - p_a)``, ``t = (level - f_a) / (f_b - f_a)``, and a
lookup table, indexed by the cell's 8 corner signs and the resolution of its ambiguous faces,
joins them into triangles.

Numbering (index coordinates, axes in the volume's order 0, 1, 2; see `.cube_table`):
corner ``c`` is at offset ``(c & 1, (c >> 1) & 1, (c >> 2) & 1)``; edge ``e = 4 a + m`` runs along
axis ``a`` with offsets ``m = o_u + 2 o_v`` along the other two axes ``u < v``; face
``f = 2 a + side`` is the cube face at offset ``side`` along axis ``a``. A crossed grid edge is
named globally by its lower grid point and its axis; vertices are shared through that name, so
`marching_cubes` stores one vertex per crossed grid edge (distinct edges can still give
coinciding positions where a sample equals the level, t = 0, as in scikit-image).

The table (16384 rows = 256 sign cases x 64 face words) is *constructed* at import time from the
cube's geometry, not typed in: on each face the marching-squares segments are formed with the
positive side on their left seen from outside, they chain into closed loops (each crossed edge
belongs to two faces, and is a segment start on one and an end on the other), and each loop is
triangulated without chords lying in a cube face (a few loops around several ambiguous faces need
an extra vertex at the mean of the loop's points, like Lewiner's "vertex 12"; such a vertex is
appended after the edge vertices). ``tests/test_isosurface.py`` checks every row: interior
triangle edges are shared by exactly two triangles with opposite orientations, and the boundary
edges are exactly the faces' segments, so neighbouring cells stitch without cracks.

Methods (``method=``, the same tables in `marching_cubes` and `marching_cubes_static`):

* ``"lewiner"`` (default, scikit-image's default): MC33 as implemented by Lewiner et al. 2003.
  An ambiguous face (positive corners on one diagonal, non-positive on the other) is decided by
  the bilinear saddle value ``(g00 g11 - g10 g01) / (g00 + g11 - g10 - g01)`` (``g = f - level``):
  positives joined when it is > 0, and also when ``|g00 g11 - g10 g01| < 2.2e-16`` (Lewiner's
  tie). The interior ambiguities are decided by Lewiner's interior test (`_interior_tunnel`): in
  cases 4 and 10 on the slice normal to axis 0 where ``A C - B D`` is extremal, in cases 6, 7,
  12 and 13 on the slice through the crossing point of a reference edge; a tube then joins two
  loops (MC33 4.2, 6.1.2, 7.4.2, 10.1.2, 12.1.2, 13.5.2). 8-, 9- and 12-point loops (7.3, 10.2,
  12.2, 13.3, 13.4) and the 6.1.2 tube are fanned around Lewiner's centre vertex, the mean of
  the 8 corners weighted by ``1 / (eps + |g|)``.
* ``"lorensen"``: the classic table as scikit-image's: every ambiguous face separates its
  positive corners, no interior test, no extra vertex.
* ``"asymptotic"``: faces as ``"lewiner"`` (a tie separates), no interior test: each loop is
  its own disk (where the trilinear interpolant has a tunnel inside one cell this mesh has two
  sheets); a centre vertex (mean of the loop's points) only where a loop cannot be split
  without a chord lying in a cube face.

What is measured against scikit-image (``tests/test_skimage_cubes.py``): for both of its
methods, on all 256 sign cases with random values and on random volumes, the face counts and
the vertex sets (centre vertices included) agree; the tables are constructed, not copied, so a
polygon of 4 to 7 crossing points may be split along other diagonals than scikit-image's tables
choose: the area of a cell's surface then differs (median ~0.005, at most ~0.7 per cell on
skewed values; 0.3 % / 1 % of the total on white noise for lewiner / lorensen), and so do the
normals of ``compat=True`` at those vertices. Ties, as scikit-image decides them (probed as a
black box, see ``docs/skimage-compatibility.md``): corners are compared as float32 samples
against the float64 level; a face saddle exactly at the level joins the positive corners; a
sample exactly at the level on an ambiguous face separates it for the (case, face, corner)
triples of `cube_table.LEWINER_ZERO_SEPARATES`; a few reference edges of the interior test are
probed (`cube_table.LEWINER_REFERENCE_EDGES`). Known to differ still: some exact ties inside
the interior test of cases 6, 7, 12 and 13 on integer volumes (about 0.4 % / 1 % of the cubes
with values 0..3 / 0..2, lewiner only).

Conventions (as scikit-image's ``measure.marching_cubes``): computed from the float32 samples;
vertices in index coordinates times ``spacing`` (float32; float64 when spacing is not 1);
faces int32; with ``gradient_direction="descent"`` (default) the right-hand normal of each face
``(v0, v1, v2)`` points towards higher values (``"ascent"`` reverses the winding); ``values``
are scikit-image's (the largest corner range of the cells using a vertex). ``normals`` point
towards *lower* values (``-grad f / |grad f|``), from central differences of the samples
(one-sided at the border or next to a NaN) interpolated along the edge, in physical coordinates
(divided by ``spacing``); ``compat=True`` gives scikit-image's instead (cell-local one-sided
differences accumulated over the faces, in index space; see `marching_cubes`).

Modules: `.cubes_host` (`marching_cubes`), `.cubes_dense` (the dense static form, `Triangles`,
`surface_area`, `signed_volume`), `.cubes_sparse` (the sparse static form, `SparseTriangles`),
`.cube_rules` (what they share: classification, tie rules, interior test, gradients) and the
table `.cube_table`; this module holds `marching_cubes_static`, which dispatches to the two
static forms, and re-exports the rest.

Two entry points:

* `marching_cubes`: the convenience call, returning ``(verts, faces, normals, values)`` NumPy
  arrays; blocks of 8^3 cells are screened by the min and max of their samples, the sample
  windows of the blocks that can hold a crossing are classified by one jit-compiled XLA kernel
  (windows on the last axis, so that it vectorizes over them; every cell at once when most
  blocks are active), and the crossed cells are put in C order and the vertices deduplicated
  with NumPy on the host (faster on the CPU than XLA's ``nonzero(size=)``; see
  ``benchmarks/bench_isosurface.py``);
* `marching_cubes_static`: fixed-capacity triangle soup for use under `jax.jit` and `jax.grad`:
  vertex positions are differentiable with respect to the volume and the level; with
  `surface_area` and `signed_volume` on its result. Dense (``max_triangles=T``: every cell
  classified, compacted over the whole volume) or sparse (``capacity=K``: 4^3 blocks screened
  by their min and max in one pass, the crossed cells of the crossed blocks listed in a loop
  over 256 blocks at a time, and the interior tests and the geometry evaluated only for the
  listed cells, from one gather of each cell's 32-sample stencil, whose transpose is one
  scatter-add into the volume).

NaN samples: every cell touching a NaN (or an infinite value) emits nothing, so no output is ever
NaN (scikit-image emits NaN vertices there); the surface stops at such cells and is open there.
A ``mask`` selects the cells whose far corner (offset (1, 1, 1)) is True, as scikit-image.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from .cube_rules import (
    check_direction,
    check_method,
    check_spacing,
    check_volume,
    positive_int,
)
from .cubes_dense import Triangles as Triangles
from .cubes_dense import dense_triangles
from .cubes_dense import signed_volume as signed_volume
from .cubes_dense import surface_area as surface_area
from .cubes_host import NoSurfaceError as NoSurfaceError
from .cubes_host import marching_cubes as marching_cubes
from .cubes_sparse import SparseTriangles as SparseTriangles
from .cubes_sparse import sparse_triangles
from .squares import CapacityWarning as CapacityWarning

__all__ = [
    "CapacityWarning",
    "NoSurfaceError",
    "SparseTriangles",
    "Triangles",
    "marching_cubes",
    "marching_cubes_static",
    "signed_volume",
    "surface_area",
]


def marching_cubes_static(
    volume: Float[ArrayLike, "M N P"],
    level: Float[ArrayLike, ""],
    *,
    max_triangles: int | None = None,
    capacity: int | Literal["auto"] | None = None,
    spacing=(1.0, 1.0, 1.0),
    mask: Bool[ArrayLike, "M N P"] | None = None,
    gradient_direction: str = "descent",
    method: str = "lewiner",
) -> Triangles | SparseTriangles:
    """Marching cubes with static output shapes: works under `jax.jit`, `jax.grad`, `jax.vmap`.

    Same table, ambiguity rule and conventions as `marching_cubes`, but returns a triangle soup
    (vertices not shared) of fixed capacity. Two forms, the same triangles:

    * dense (``max_triangles=T``): every cell is classified and the crossed ones compacted
      with XLA's ``nonzero(size=)`` over the whole volume; `Triangles`, cells in C order and
      within a cell the table's order. For small volumes and `jax.vmap`.
    * sparse (``capacity=K``): blocks of 4^3 cells are screened by the min and max of their
      samples in one pass, the crossed cells of the blocks whose range holds the level (or a
      NaN) are listed (a loop over 256 blocks at a time; the cells' keys, cheap, are
      computed for the whole volume at once), and the interior tests and triangles are
      evaluated only for the listed cells (on 5/8 of K cell slots when the cells fit there
      and K >= 8192, else on K); `SparseTriangles` with K slots, ``count``, ``total`` and
      ``overflow``. Beyond the keys, the work grows with the blocks the surface passes
      through, not with the volume. A call outside
      `jax.jit` that overflows warns (`CapacityWarning`), and ``to_numpy()`` of an overflowed
      result raises. ``capacity="auto"`` counts the triangles first (a second, cheaper pass
      over the cells' keys; not on traced values; a cell with an interior test counts with
      the larger of its two triangulations, so the count is an upper bound) and rounds up to
      a quarter octave (few compilations).

    Differentiability: vertex positions ``p_a + t e`` with ``t = (level - f_a) / (f_b - f_a)``
    are differentiable with respect to ``volume``, ``level`` and ``spacing`` (the triangulation,
    a discrete choice, has zero derivative). The division is guarded on both sides of a
    ``where`` (never divides by 0, also in padding slots), and NaN samples are replaced by 0
    before any arithmetic, so gradients are finite everywhere; the gradient with respect to a
    NaN sample is 0.

    Args:
        volume: (M, N, P) float samples (NaN allowed: cells touching one emit nothing).
        level: scalar iso value.
        max_triangles: capacity T of the dense form (static int > 0).
        capacity: capacity K of the sparse form (static int > 0) or "auto"; give one of
            ``max_triangles`` and ``capacity``.
        spacing: (3,) positive spacing (may be traced).
        mask: optional (M, N, P) bool; a cell is processed when True at its far corner
            (offset (1, 1, 1)), as `marching_cubes`.
        gradient_direction: "descent" (default) or "ascent", see `marching_cubes`.
        method: "lewiner" (default), "lorensen" or "asymptotic": the same tables and tests as
            `marching_cubes` (static). Lewiner's centre vertex uses the weights
            ``1 / (eps + |f - level|)`` with the dtype's eps (scikit-image: float64's), so
            that its gradient stays finite.

    Returns:
        `Triangles` (dense) with (T, 3, 3) vertices and normals, (T,) valid, count and
        overflow; `SparseTriangles` (sparse) with (K, 3, 3) vertices and normals, (K,) valid
        and cell, count, total and overflow.

    Raises:
        ValueError: bad ``volume``, ``level``, ``spacing``, ``mask``, ``method`` or
            ``gradient_direction``; neither or both of ``max_triangles`` and ``capacity``, or
            one that is not a positive int (or "auto" for ``capacity``); ``capacity="auto"`` on
            traced values.
    """
    check_volume(volume)
    if (max_triangles is None) == (capacity is None):
        raise ValueError("give one of `max_triangles` (dense form) and `capacity` (sparse "
                         f"form), got max_triangles={max_triangles!r}, capacity={capacity!r}")
    if capacity is not None:
        if capacity != "auto" and not positive_int(capacity):
            raise ValueError(f"`capacity` must be a positive int or 'auto', got {capacity!r}")
    elif not positive_int(max_triangles):
        raise ValueError(f"`max_triangles` must be a positive int, got {max_triangles!r}")
    check_direction(gradient_direction)
    check_method(method)
    if not isinstance(spacing, jax.core.Tracer):
        check_spacing(spacing)
    if not isinstance(level, jax.core.Tracer):
        lv = np.asarray(level)
        if lv.shape != ():
            raise ValueError(f"`level` must be a scalar, got shape {lv.shape}")
        if not np.isfinite(lv):
            raise ValueError(f"`level` must be finite, got {lv}")
    vol = jnp.asarray(volume)
    if not jnp.issubdtype(vol.dtype, jnp.floating):
        vol = vol.astype(jnp.result_type(float))
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != vol.shape or mask.dtype != jnp.bool_:
            raise ValueError(
                f"`mask` must be a bool array of shape {vol.shape}, got {mask.dtype}{mask.shape}"
            )
    level = jnp.asarray(level, vol.dtype)
    spacing = jnp.asarray(spacing, vol.dtype)
    if capacity is not None:
        return sparse_triangles(vol, level, spacing, mask, capacity,
                                      gradient_direction == "ascent", method)
    return dense_triangles(vol, level, spacing, mask, int(max_triangles),
                        gradient_direction == "ascent", method)


