"""Tests for diffshade.isosurface (marching cubes).

References, none written here: scikit-image's ``measure.marching_cubes`` (both methods) and
``mesh_surface_area``; closed forms (sphere area and volume, unit normals of analytic fields,
Euler characteristics 2 / 0 / -2 of a sphere / torus / genus-2 surface, linear interpolation along
an edge); combinatorial invariants of closed oriented surfaces; float64 central finite
differences for gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes as sk_marching_cubes
from skimage.measure import mesh_surface_area

from diffshade.iso import cube_table as T
from diffshade.iso.cubes import (
    marching_cubes,
    marching_cubes_static,
    signed_volume,
    surface_area,
)

# ------------------------------------------------------------------------------------------
# fields


def grid(n, lo=-1.0, hi=1.0):
    x = np.linspace(lo, hi, n)
    return np.meshgrid(x, x, x, indexing="ij")


def sphere_field(n=24, radius=8.0, centre=(11.3, 11.6, 11.1)):
    """Positive inside a sphere of ``radius`` (index units)."""
    idx = np.indices((n, n, n)).astype(float)
    c = np.asarray(centre)[:, None, None, None]
    return radius - np.sqrt(((idx - c) ** 2).sum(0))


def ellipsoid_field(n=26, axes=(9.0, 6.0, 4.5)):
    idx = np.indices((n, n, n)).astype(float) - (n - 1) / 2 - 0.21
    a = np.asarray(axes)[:, None, None, None]
    return 1.0 - np.sqrt(((idx / a) ** 2).sum(0))


def smooth_noise(n, seed, sigma=2.0, pad=True):
    from scipy.ndimage import gaussian_filter

    g = gaussian_filter(np.random.default_rng(seed).standard_normal((n, n, n)), sigma)
    g = g / g.std()
    return np.pad(g, 1, constant_values=-10.0) if pad else g


def torus_field(n=28, R=0.6, r=0.25):
    X, Y, Z = grid(n)
    return r**2 - ((np.sqrt(X**2 + Y**2) - R) ** 2 + Z**2)


def genus2_field(n=30):
    """Union of two overlapping tori: a closed surface of genus 2."""
    X, Y, Z = grid(n, -1.2, 1.2)
    t1 = 0.2**2 - ((np.sqrt((X - 0.5) ** 2 + Y**2) - 0.45) ** 2 + Z**2)
    t2 = 0.2**2 - ((np.sqrt((X + 0.5) ** 2 + Y**2) - 0.45) ** 2 + Z**2)
    return np.maximum(t1, t2)


def gyroid_crop(n=32):
    X, Y, Z = grid(n, -1.1, 1.1)
    k = 2 * np.pi
    gy = (np.sin(k * X) * np.cos(k * Y) + np.sin(k * Y) * np.cos(k * Z)
          + np.sin(k * Z) * np.cos(k * X))
    box = 1.0 - np.maximum.reduce([abs(X), abs(Y), abs(Z)])
    return np.pad(np.minimum(gy, box), 1, constant_values=-3.0)


# ------------------------------------------------------------------------------------------
# mesh invariants


def undirected_edges(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, 1), axis=0, return_counts=True)


def euler(verts, faces):
    edges, _ = undirected_edges(faces)
    return len(verts) - len(edges) + len(faces)


def assert_closed_oriented(verts, faces):
    """Every edge in exactly two faces, traversed once in each direction; no unused vertex."""
    _, counts = undirected_edges(faces)
    assert counts.min() == 2 and counts.max() == 2, np.unique(counts)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert np.array_equal(np.unique(faces), np.arange(len(verts)))


def match_vertices(a, b, tol):
    """Max distance from each of a to the nearest of b and back (a symmetric Hausdorff)."""
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return max(da.max(), db.max())


# ------------------------------------------------------------------------------------------
# the table


def test_table_every_row_is_a_surface_with_the_face_segments_as_boundary():
    """All 16384 rows (256 cases x 64 face words): combinatorial closed-surface checks.

    Reference: the definition of marching squares on each face (a segment joins the crossing
    points of two face edges and cuts off one corner or a pair of adjacent corners of one sign)
    and of the asymptotic-decider word (an ambiguous face with its bit set cuts off its
    non-positive corners, else its positive ones).
    """
    corner_xyz = np.array([[(c >> d) & 1 for d in range(3)] for c in range(8)])
    edge_c = []  # documented numbering: e = 4 a + m, m = o_u + 2 o_v with u < v != a
    for a in range(3):
        u, v = [d for d in range(3) if d != a]
        for m in range(4):
            lo = ((m & 1) << u) | ((m >> 1) << v)
            edge_c.append((lo, lo | (1 << a)))
    faces = [[c for c in range(8) if corner_xyz[c, f // 2] == f % 2] for f in range(6)]
    for row in range(16384):
        case, word = row >> 6, row & 63
        sign = [(case >> c) & 1 for c in range(8)]
        crossed = {e for e, (p, q) in enumerate(edge_c) if sign[p] != sign[q]}
        nt = int(T.NTRI[row])
        tris = [tuple(int(x) for x in T.TRIS[row, i]) for i in range(nt)]
        assert all(x == -1 for x in T.TRIS[row, nt:].ravel())
        used = {x for t in tris for x in t}
        has_centre = T.CENTER in used
        assert used - {T.CENTER} == crossed
        if has_centre:
            mask = int(T.CENTER_MASK[row])
            assert mask and {e for e in range(12) if (mask >> e) & 1} <= crossed
        directed = {}
        for t in tris:
            for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
                directed[(a, b)] = directed.get((a, b), 0) + 1
        assert max(directed.values(), default=1) == 1
        boundary = {(a, b) for (a, b) in directed if (b, a) not in directed}
        # boundary edges: exactly the face segments, each on a common face
        seen_pts = set()
        per_face = {f: [] for f in range(6)}
        for a, b in boundary:
            assert T.CENTER not in (a, b)
            common = [f for f in range(6) if set(edge_c[a]) <= set(faces[f])
                      and set(edge_c[b]) <= set(faces[f])]
            assert len(common) == 1, (row, a, b)
            per_face[common[0]].append((a, b))
            seen_pts.update((a, b))
        assert seen_pts == crossed
        for f in range(6):
            fc = faces[f]
            face_crossed = {e for e in crossed if set(edge_c[e]) <= set(fc)}
            segs = per_face[f]
            assert {x for s in segs for x in s} == face_crossed
            assert len(segs) == len(face_crossed) // 2
            s = [sign[c] for c in fc]
            ambiguous = sum(s) == 2 and len(face_crossed) == 4
            if ambiguous:
                for a, b in segs:
                    # the corner shared by the two edges of a segment is the one cut off
                    (cut,) = set(edge_c[a]) & set(edge_c[b])
                    joined = bool((word >> f) & 1)
                    assert sign[cut] == (0 if joined else 1), (row, f)


def test_table_is_built_fast():
    """The table is constructed at import: it must stay cheap (measured, not asserted tight)."""
    import time

    t0 = time.perf_counter()
    T.build_table()
    assert time.perf_counter() - t0 < 5.0


# ------------------------------------------------------------------------------------------
# against scikit-image


CASES = {
    "sphere": lambda: sphere_field(),
    "ellipsoid": lambda: ellipsoid_field(),
    "noise0": lambda: smooth_noise(20, 0),
    "noise1": lambda: smooth_noise(20, 1, sigma=1.5),
    "torus": lambda: torus_field(),
}


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("method", ["lewiner", "lorensen"])
def test_matches_skimage_vertices_and_area(name, dtype, method):
    """Reference: skimage.measure.marching_cubes (same method), mesh_surface_area.

    Both compute from the float32 samples: same dtypes, same face and vertex counts, the same
    vertex set (to two float32 ulps of the largest coordinate), areas equal up to the choice of
    diagonals (see tests/test_skimage_cubes.py). The default level is the midpoint of the
    float32 data range in both.
    """
    vol = CASES[name]().astype(dtype)
    level = 0.0 if name != "ellipsoid" else 0.05
    v, f, n, val = marching_cubes(vol, level, method=method)
    sv, sf, sn, sval = sk_marching_cubes(vol, level, method=method)
    assert (v.dtype, f.dtype, n.dtype, val.dtype) == (sv.dtype, sf.dtype, sn.dtype, sval.dtype)
    assert len(f) == len(sf) and len(v) == len(sv)
    ulp2 = 2 * float(np.spacing(np.float32(np.abs(v).max())))
    assert match_vertices(v.astype(np.float64), sv.astype(np.float64), 0) <= ulp2
    assert mesh_surface_area(v, f) == pytest.approx(mesh_surface_area(sv, sf), rel=5e-3)
    vd, fd, _, _ = marching_cubes(vol, method=method)
    sd, sfd, _, _ = sk_marching_cubes(vol, method=method)
    assert len(fd) == len(sfd)
    assert match_vertices(vd.astype(np.float64), sd.astype(np.float64), 0) <= ulp2


@pytest.mark.parametrize("direction", ["descent", "ascent"])
def test_winding_and_normals_follow_skimage(direction):
    """Reference: scikit-image's winding (signed volume of its mesh) and its normals' direction."""
    vol = sphere_field()
    v, f, n, _ = marching_cubes(vol, 0.0, gradient_direction=direction)
    sv, sf, sn, _ = sk_marching_cubes(vol, 0.0, gradient_direction=direction)

    def svol(vv, ff):
        p = vv[ff].astype(np.float64)
        return np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6

    assert np.sign(svol(v, f)) == np.sign(svol(sv, sf))
    assert svol(v, f) == pytest.approx(svol(sv, sf), rel=2e-3)
    # per-vertex normals: same hemisphere as scikit-image's at the same vertex
    _, idx = cKDTree(sv).query(v)
    cos = np.einsum("ij,ij->i", n, sn[idx])
    assert cos.min() > 0.95


def test_normals_match_the_analytic_normal_and_are_unit():
    """Reference: the exact unit normal of a sphere, -grad f / |grad f| = (x - c) / |x - c|."""
    centre = np.array([11.3, 11.6, 11.1])
    vol = sphere_field(centre=centre)
    v, f, n, _ = marching_cubes(vol, 0.0)
    exact = (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    assert np.einsum("ij,ij->i", n, exact).min() > 0.995


def test_normals_with_spacing_are_physical():
    """Reference: the analytic gradient of the linear field f = x/s0 + y/s1 + z/s2 in physical
    coordinates (x = i0 * s0, ...), i.e. (1, 1, 1)/sqrt(3) in physical space."""
    sp = (0.5, 2.0, 1.5)
    idx = np.indices((6, 7, 8)).astype(float)
    vol = idx[0] + idx[1] + idx[2]  # in physical coordinates: x/s0 + y/s1 + z/s2
    v, f, n, val = marching_cubes(vol, 7.3, spacing=sp)
    g = np.array([1 / sp[0], 1 / sp[1], 1 / sp[2]])
    np.testing.assert_allclose(n, np.broadcast_to(-g / np.linalg.norm(g), n.shape), atol=1e-6)
    # vertices scale with the spacing: compare with the unit-spacing mesh
    v1, f1, _, _ = marching_cubes(vol, 7.3)
    assert v.dtype == np.float64 and v1.dtype == np.float32  # as scikit-image
    np.testing.assert_array_equal(v, v1 * np.asarray(sp))
    np.testing.assert_array_equal(f, f1)


@pytest.mark.parametrize("coef", [(1.0, 0.0, 0.0), (1.0, 2.0, 3.0), (-1.0, 2.0, 0.5)])
def test_values_match_skimage_on_linear_fields(coef):
    """Reference: skimage's ``values`` (|df/di0| + |df/di1| + |df/di2|), exact on linear fields."""
    idx = np.indices((7, 7, 7)).astype(float)
    vol = coef[0] * idx[0] + coef[1] * idx[1] + coef[2] * idx[2]
    level = float(vol.mean()) + 0.123
    v, f, n, val = marching_cubes(vol, level)
    _, _, _, sval = sk_marching_cubes(vol, level)
    np.testing.assert_allclose(val, sum(abs(c) for c in coef), rtol=1e-6)
    np.testing.assert_allclose(val, sval, rtol=1e-6)


def test_vertices_lie_on_the_isosurface_of_the_edge_interpolant():
    """Reference: linear interpolation along each vertex's grid edge equals the level (to the
    float32 rounding of the output)."""
    vol = smooth_noise(14, 3, sigma=1.0).astype(np.float32).astype(np.float64)
    level = 0.17
    v, f, _, _ = marching_cubes(vol, level)
    v = v.astype(np.float64)
    frac = v - np.floor(v)
    on_axis = np.abs(frac) > 0
    n_centre = int((on_axis.sum(1) > 1).sum())  # Lewiner's centre vertices come last
    assert np.all(on_axis[: len(v) - n_centre].sum(1) <= 1)
    for p in v[: len(v) - n_centre]:
        ax = np.flatnonzero(p != np.floor(p))
        if ax.size == 0:  # vertex on a grid point (t == 0): its value is the level
            assert vol[tuple(p.astype(int))] == pytest.approx(level, abs=1e-6)
            continue
        (a,) = ax
        lo = np.floor(p).astype(int)
        hi = lo.copy()
        hi[a] += 1
        t = p[a] - lo[a]
        interp = (1 - t) * vol[tuple(lo)] + t * vol[tuple(hi)]
        slope = abs(vol[tuple(hi)] - vol[tuple(lo)])
        assert interp == pytest.approx(level, abs=4e-7 * 14 * slope + 1e-12)


# ------------------------------------------------------------------------------------------
# topology


@pytest.mark.parametrize(
    "name,field,chi",
    [
        ("sphere", lambda: sphere_field(), 2),
        ("torus", lambda: np.pad(torus_field(), 1, constant_values=-1.0), 0),
        ("genus2", lambda: genus2_field(), -2),
    ],
)
def test_closed_surfaces_are_watertight_with_the_right_euler_characteristic(name, field, chi):
    """Reference: closed-form Euler characteristics 2 - 2g of a sphere, torus, genus-2 surface."""
    v, f, _, _ = marching_cubes(field(), 0.0)
    assert_closed_oriented(v, f)
    assert euler(v, f) == chi


def test_gyroid_crop_is_watertight_and_has_skimage_topology():
    """Reference: skimage's Lewiner mesh (MC33, topologically correct) gives the same Euler
    characteristic on this crop."""
    vol = gyroid_crop()
    v, f, _, _ = marching_cubes(vol, 0.0)
    assert_closed_oriented(v, f)
    sv, sf, _, _ = sk_marching_cubes(vol, 0.0)
    assert euler(v, f) == euler(sv, sf)


@pytest.mark.parametrize("seed", range(3))
def test_white_noise_is_watertight(seed):
    """Many ambiguous faces (white noise): closed-surface invariants hold everywhere, in both
    precisions; this fails if the two cells sharing a face decided it differently."""
    rng = np.random.default_rng(seed)
    vol = np.pad(rng.standard_normal((12, 12, 12)), 1, constant_values=-5.0)
    if seed % 2:
        vol = vol.astype(np.float32)
    v, f, n, _ = marching_cubes(vol, 0.2)
    assert_closed_oriented(v, f)
    assert np.all(np.isfinite(n)) and np.all(np.isfinite(v))


def _edge_corners_2d(p):
    """The two face corners (j, k) joined by the face edge that point p = (0, y, z) lies on."""
    y, z = p[1], p[2]
    if y != np.floor(y):
        return {(int(np.floor(y)), int(z)), (int(np.floor(y)) + 1, int(z))}
    return {(int(y), int(np.floor(z))), (int(y), int(np.floor(z)) + 1)}


def _face_segments_cut_corners(vol, level):
    """Corners (j, k) of face i0 = 0 cut off by the mesh's segments lying in that face."""
    v, f, _, _ = marching_cubes(vol, level)
    cut = set()
    for tri in f:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            if v[a][0] == 0 and v[b][0] == 0:
                cut |= _edge_corners_2d(v[a]) & _edge_corners_2d(v[b])
    return cut


@pytest.mark.parametrize("seed", range(8))
def test_face_ambiguity_follows_the_bilinear_interpolant(seed):
    """Reference: brute force. The bilinear interpolant of an ambiguous face is sampled on a
    401 x 401 grid and its region above the level labelled (scipy.ndimage.label): the positive
    corners are joined exactly when they share a label. The mesh's segments on that face must
    then cut off the non-positive corners (joined) or the positive ones (separated)."""
    from scipy.ndimage import label

    rng = np.random.default_rng(seed)
    if seed == 0:
        face = np.array([[1.0, -0.3], [-0.3, 0.05]])  # decider and corner-mean rules disagree
    else:
        s = rng.uniform(0.05, 1.0, 4)
        face = np.array([[s[0], -s[1]], [-s[2], s[3]]]) * rng.choice([-1, 1])
    vol = np.empty((2, 2, 2))
    vol[0] = face
    vol[1] = rng.uniform(-1, 1, (2, 2))
    u = np.linspace(0, 1, 401)
    J, K = np.meshgrid(u, u, indexing="ij")
    bil = (face[0, 0] * (1 - J) * (1 - K) + face[1, 0] * J * (1 - K)
           + face[0, 1] * (1 - J) * K + face[1, 1] * J * K)
    lab, _ = label(bil > 0)
    pos = [(j, k) for j in (0, 1) for k in (0, 1) if face[j, k] > 0]
    joined = lab[pos[0][0] * 400, pos[0][1] * 400] == lab[pos[1][0] * 400, pos[1][1] * 400]
    cut = _face_segments_cut_corners(vol, 0.0)
    expected = {c for c in [(0, 0), (0, 1), (1, 0), (1, 1)] if (face[c] > 0) != joined}
    assert cut == expected


# ------------------------------------------------------------------------------------------
# NaN, mask, errors


def test_nan_voxels_emit_nothing_and_never_nan():
    """Cells touching a NaN emit no triangle; outputs are finite (skimage returns NaN here)."""
    vol = sphere_field()
    vol[11, 4:20, 11] = np.nan
    vol[3, 12, 12] = np.inf
    v, f, n, val = marching_cubes(vol, 0.0)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(n)) and np.all(np.isfinite(val))
    assert np.array_equal(np.unique(f), np.arange(len(v)))  # no unused vertex
    cell = np.floor(v[f].mean(1)).astype(int)  # the cell of each triangle
    for c in np.unique(cell, axis=0):
        cube = vol[c[0]:c[0] + 2, c[1]:c[1] + 2, c[2]:c[2] + 2]
        assert np.all(np.isfinite(cube))
    # away from the NaN cells the mesh is the NaN-free mesh
    v0, f0, _, _ = marching_cubes(sphere_field(), 0.0)
    assert len(f) < len(f0)
    assert cKDTree(v0).query(v)[0].max() < 1e-12
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)


def test_mask_limits_the_cells():
    """Only cells whose far corner (offset (1, 1, 1)) is in the mask emit triangles: the masked
    mesh equals the full mesh restricted to those cells."""
    vol = sphere_field()
    mask = np.zeros(vol.shape, bool)
    mask[:13] = True
    v, f, _, _ = marching_cubes(vol, 0.0, mask=mask)
    assert np.array_equal(np.unique(f), np.arange(len(v)))  # no unused vertex
    v0, f0, _, _ = marching_cubes(vol, 0.0)
    keep = v0[f0].mean(1)[:, 0] < 12.0
    assert len(f) == keep.sum()
    assert mesh_surface_area(v, f) == pytest.approx(mesh_surface_area(v0, f0[keep]), rel=1e-12)


@pytest.mark.parametrize("shape, centre, radius",
                         [((40, 37, 50), 0.8, 0.5), ((17, 9, 26), 0.8, 0.5),
                          ((41, 41, 41), 0.5, 0.3)])
def test_block_screening_equals_dense_classification(shape, centre, radius, monkeypatch):
    """The host path classifies only the windows of 8^3 blocks whose samples straddle the
    level (or hold a NaN); its output is bit-identical to classifying every cell, also with
    blocks cut by the far border or not, NaN samples, a mask, both methods and step_size."""
    import diffshade.iso.cubes_host as cubes

    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float32) for n in shape], indexing="ij"))
    c = np.array(shape, np.float32)[:, None, None, None] * centre
    v = (np.sqrt(((g - c) ** 2).sum(0)) - min(shape) * radius).astype(np.float32)
    v2 = v.copy()
    v2[rng.random(shape) < 0.01] = np.nan
    runs = [(v, {}), (v2, {}), (v, {"mask": rng.random(shape) < 0.8}),
            (v, {"method": "lorensen", "compat": True}), (v, {"step_size": 3})]
    for vol, kw in runs:
        monkeypatch.setattr(cubes, "_DENSE_FRACTION", 2.0)
        a = marching_cubes(vol, 0.0, **kw)
        monkeypatch.setattr(cubes, "_DENSE_FRACTION", -1.0)
        b = marching_cubes(vol, 0.0, **kw)
        for x, y in zip(a, b, strict=True):
            assert x.dtype == y.dtype and np.array_equal(x, y)


@pytest.mark.parametrize("slab", [1, 3 * 23 * 19])
def test_slab_classification_equals_one_call(slab, monkeypatch):
    """Large volumes are classified in slabs along axis 0 (the last one padded with NaN
    planes); the output is bit-identical to classifying the whole volume in one call (the
    reference), with a last slab shorter than the others (3 planes per slab: 2 cells, 15 cells
    in all), NaN samples, a mask and both methods."""
    from scipy import ndimage as ndi

    import diffshade.iso.cubes_host as cubes

    calls = []
    kernel = cubes._host_arrays_jit
    monkeypatch.setattr(cubes, "_host_arrays_jit", lambda *a: calls.append(1) or kernel(*a))
    rng = np.random.default_rng(5)
    v = ndi.gaussian_filter(rng.standard_normal((16, 23, 19)), 1.5).astype(np.float32)
    v2 = v.copy()
    v2[rng.random(v.shape) < 0.01] = np.nan
    runs = [(v, {}), (v2, {}), (v, {"mask": rng.random(v.shape) < 0.8}),
            (v, {"method": "lorensen"}), (v, {"method": "lorensen", "compat": True})]
    monkeypatch.setattr(cubes, "_DENSE_FRACTION", -1.0)  # always the dense classification
    for vol, kw in runs:
        a = marching_cubes(vol, 0.0, **kw)
        monkeypatch.setattr(cubes, "_SLAB_MIN", 0)
        monkeypatch.setattr(cubes, "_SLAB_SAMPLES", slab)
        calls.clear()
        b = marching_cubes(vol, 0.0, **kw)
        assert len(calls) == (15 if slab == 1 else 8)  # one kernel call per slab
        monkeypatch.setattr(cubes, "_SLAB_MIN", 1 << 40)
        assert len(a[1]) > 100
        for x, y in zip(a, b, strict=True):
            assert x.dtype == y.dtype and np.array_equal(x, y)


def test_empty_result_raises_as_skimage():
    for call in (sk_marching_cubes, marching_cubes):
        with pytest.raises(RuntimeError, match="No surface"):
            call(np.zeros((4, 4, 4)), 0.0)
        with pytest.raises(ValueError):
            call(np.zeros((4, 4, 4)), 1.0)


@pytest.mark.parametrize(
    "kwargs,err,match",
    [
        (dict(volume=np.zeros((4, 4))), ValueError, "3-D"),
        (dict(volume=np.zeros((4, 4, 1))), ValueError, "at least 2"),
        (dict(volume=np.zeros((4, 4, 4), complex)), TypeError, "real"),
        (dict(spacing=(1.0, 1.0)), ValueError, "spacing"),
        (dict(spacing=(1.0, -1.0, 1.0)), ValueError, "spacing"),
        (dict(spacing=(1.0, np.nan, 1.0)), ValueError, "spacing"),
        (dict(level=np.nan), RuntimeError, "No surface"),
        (dict(level=np.inf), ValueError, "level"),
        (dict(level="a"), TypeError, "level"),
        (dict(mask=np.ones((3, 3, 3), bool)), ValueError, "mask"),
        (dict(gradient_direction="up"), ValueError, "gradient_direction"),
        (dict(method="mc33"), ValueError, "method"),
        (dict(step_size=0), ValueError, "step_size"),
    ],
)
def test_bad_input_raises(kwargs, err, match):
    args = dict(volume=np.random.default_rng(0).random((4, 4, 4)), level=0.5)
    args.update(kwargs)
    vol = args.pop("volume")
    lev = args.pop("level")
    with pytest.raises(err, match=match):
        marching_cubes(vol, lev, **args)


def test_static_bad_input_raises():
    vol = np.random.default_rng(0).random((4, 4, 4))
    with pytest.raises(ValueError, match="max_triangles"):
        marching_cubes_static(vol, 0.5, max_triangles=0)
    with pytest.raises(ValueError, match="level"):
        marching_cubes_static(vol, np.nan, max_triangles=10)
    with pytest.raises(ValueError, match="3-D"):
        marching_cubes_static(vol[0], 0.5, max_triangles=10)


# ------------------------------------------------------------------------------------------
# static-shape variant and gradients


# one volume shape and one capacity for the static tests: each (shape, capacity, transform)
# triple compiles once (a few seconds)
CAP = 4000
SPHERE16 = dict(n=16, radius=6.0, centre=(7.3, 7.6, 7.1))


def tri_set(tris):
    """Triangles as a canonical set of rounded vertex triples (rotation-invariant)."""
    out = set()
    for t in np.round(np.asarray(tris), 9):
        rows = [tuple(r) for r in t]
        k = rows.index(min(rows))
        out.add(tuple(rows[k:] + rows[:k]))
    return out


def test_static_equals_host_mesh_and_flags_overflow():
    """Reference: the host mesh (itself checked against scikit-image above). The host path
    works from float32 samples (as scikit-image): a float32-exact volume gives the same cells;
    positions agree to float32 rounding."""
    vol = smooth_noise(14, 5, sigma=1.2).astype(np.float32).astype(np.float64)
    v, f, n, _ = marching_cubes(vol, 0.1)
    res = marching_cubes_static(vol, 0.1, max_triangles=CAP)
    assert int(res.count) == len(f) and not bool(res.overflow)
    assert int(res.valid.sum()) == len(f)
    got = np.asarray(res.vertices)[np.asarray(res.valid)]
    assert_same_triangles(got, v[f])
    # normals at the same corners agree
    nn = np.asarray(res.normals)[np.asarray(res.valid)].reshape(-1, 3)
    _, idx = cKDTree(v).query(got.reshape(-1, 3))
    np.testing.assert_allclose(nn, n[idx], atol=1e-5)
    assert float(surface_area(res)) == pytest.approx(mesh_surface_area(v, f), rel=1e-6)
    # a mask: the same cells as the host path
    mask = np.zeros(vol.shape, bool)
    mask[:, :9] = True
    vm, fm, _, _ = marching_cubes(vol, 0.1, mask=mask)
    resm = marching_cubes_static(vol, 0.1, max_triangles=CAP, mask=mask)
    assert 0 < int(resm.count) == len(fm) < len(f)
    assert_same_triangles(np.asarray(resm.vertices)[np.asarray(resm.valid)], vm[fm])
    # overflow: white noise of the same shape has more than CAP triangles
    noise = np.pad(np.random.default_rng(0).standard_normal((14, 14, 14)), 1,
                   constant_values=-5.0)
    n_full = len(marching_cubes(noise, 0.0)[1])
    assert n_full > CAP
    over = marching_cubes_static(noise, 0.0, max_triangles=CAP)
    assert bool(over.overflow) and int(over.count) == CAP and bool(over.valid.all())
    # the stored triangles are the first CAP of the full list (cells in C order)
    vn, fn_, _, _ = marching_cubes(noise, 0.0)
    assert_same_triangles(np.asarray(over.vertices), vn[fn_[:CAP]])


def assert_same_triangles(a, b, tol=1e-5):
    """Same number of triangles, and each triangle of one has one of the other within tol (as
    sorted vertex triples)."""
    assert len(a) == len(b)
    ka = np.array([sorted(map(tuple, t)) for t in np.asarray(a, np.float64)]).reshape(len(a), 9)
    kb = np.array([sorted(map(tuple, t)) for t in np.asarray(b, np.float64)]).reshape(len(b), 9)
    assert cKDTree(kb).query(ka)[0].max() < tol
    assert cKDTree(ka).query(kb)[0].max() < tol


def test_static_area_and_volume_of_a_sphere():
    """Reference: 4 pi R^2 and 4/3 pi R^3; the mesh is inscribed, so slightly smaller, by
    O(h^2 / R^2) (h = 1 voxel, R = 6 here)."""
    R = SPHERE16["radius"]
    res = marching_cubes_static(sphere_field(**SPHERE16), 0.0, max_triangles=CAP)
    assert not bool(res.overflow)
    area = float(surface_area(res))
    assert 0.97 * 4 * np.pi * R**2 < area < 4 * np.pi * R**2
    # descent winding points to higher values = inwards: negative signed volume
    vol = -float(signed_volume(res))
    assert 0.97 * 4 / 3 * np.pi * R**3 < vol < 4 / 3 * np.pi * R**3
    asc = marching_cubes_static(sphere_field(**SPHERE16), 0.0, max_triangles=CAP,
                                gradient_direction="ascent")
    assert float(signed_volume(asc)) == pytest.approx(vol, rel=1e-12)


def _fd(fun, x, eps):
    return (fun(x + eps) - fun(x - eps)) / (2 * eps)


def test_vertex_gradients_match_finite_differences():
    """Reference: float64 central differences (same topology for small steps) of a random
    linear combination of all vertex coordinates, with respect to the level and to
    individual voxel values."""
    vol = jnp.asarray(sphere_field(**SPHERE16))

    def verts(v, lev):
        return marching_cubes_static(v, lev, max_triangles=CAP).vertices

    assert not bool(marching_cubes_static(vol, 0.1, max_triangles=CAP).overflow)
    # a random projection of all vertex coordinates, differentiated by one reverse pass
    w = jnp.asarray(np.random.default_rng(0).standard_normal((CAP, 3, 3)))
    obj = lambda v, lev: jnp.sum(verts(v, lev) * w)  # noqa: E731
    gv, gl = jax.grad(obj, argnums=(0, 1))(vol, 0.1)
    assert bool(jnp.all(jnp.isfinite(gv))) and float(jnp.abs(gv).max()) > 0
    assert float(gl) == pytest.approx(float(_fd(lambda l_: obj(vol, l_), 0.1, 1e-6)), rel=1e-6)
    for ijk in [(7, 7, 2), (2, 7, 7), (7, 13, 7), (5, 5, 5), (0, 0, 0)]:
        e = jnp.zeros_like(vol).at[ijk].set(1.0)
        fd = (obj(vol + 1e-6 * e, 0.1) - obj(vol - 1e-6 * e, 0.1)) / 2e-6
        assert float(gv[ijk]) == pytest.approx(float(fd), rel=1e-5, abs=1e-7)


def test_area_and_volume_gradients_match_finite_differences():
    """Reference: float64 central differences of total area and enclosed (signed) volume."""
    vol = jnp.asarray(smooth_noise(14, 7, sigma=1.5))
    lev = 0.05

    def stats(v, lev):
        r = marching_cubes_static(v, lev, max_triangles=CAP)
        return jnp.stack([surface_area(r), signed_volume(r)])

    assert not bool(marching_cubes_static(vol, lev, max_triangles=CAP).overflow)
    jv, jl = jax.jacrev(stats, argnums=(0, 1))(vol, lev)  # one compile, two reverse passes
    np.testing.assert_allclose(jl, _fd(lambda l_: stats(vol, l_), lev, 1e-6), rtol=1e-5)
    # the signed (descent) volume is minus the volume above the level, which shrinks as the
    # level rises: positive derivative
    assert float(jl[1]) > 0
    assert bool(jnp.all(jnp.isfinite(jv)))
    d = jnp.asarray(np.random.default_rng(1).standard_normal(vol.shape))
    fd = _fd(lambda s: stats(vol + s * d, lev), 0.0, 1e-7)
    np.testing.assert_allclose(jnp.tensordot(jv, d, axes=3), fd, rtol=1e-4, atol=1e-6)


def test_static_under_jit_and_vmap():
    vol = jnp.asarray(sphere_field(**SPHERE16))
    f = lambda v, lev: surface_area(marching_cubes_static(v, lev, max_triangles=CAP))  # noqa
    a = f(vol, 0.0)
    b = jax.jit(jax.vmap(lambda lev: f(vol, lev)))(jnp.array([0.0, 0.5, 1.0]))
    assert float(b[0]) == pytest.approx(float(a), rel=1e-12)
    assert float(b[0]) > float(b[1]) > float(b[2])


# ------------------------------------------------------------------------------------------
# property test: degenerate inputs


_CAP = 400


def _area_plus_volume(v, lev):
    r = marching_cubes_static(v, lev, max_triangles=_CAP)
    return surface_area(r) + signed_volume(r)


_static_area_grad = jax.jit(jax.value_and_grad(_area_plus_volume, argnums=(0, 1)))


@settings(max_examples=20)
@given(
    values=st.lists(st.sampled_from([-1.0, -0.5, 0.0, 0.0, 0.5, 1.0, 0.25, np.nan]),
                    min_size=125, max_size=125),
    level=st.sampled_from([0.0, 0.5, 0.25, -1.0, 1.0]),
)
def test_property_no_nan_with_degenerate_values(values, level):
    """Voxels equal to the level, equal neighbours (a == b edges), NaN voxels: outputs and
    gradients stay finite; host and static meshes agree; the host mesh is a valid surface."""
    vol = np.array(values).reshape(5, 5, 5)
    try:
        v, f, n, val = marching_cubes(vol, level)
    except (RuntimeError, ValueError):  # no surface / level outside the data range
        v, f, n, val = np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3)), np.zeros(0)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(n)) and np.all(np.isfinite(val))
    if len(f):
        _, counts = undirected_edges(f)
        assert counts.max() <= 2
    res = marching_cubes_static(vol, level, max_triangles=_CAP)
    assert np.all(np.isfinite(np.asarray(res.vertices)))
    assert np.all(np.isfinite(np.asarray(res.normals)))
    assert int(res.count) == len(f)
    val_, (gv, gl) = _static_area_grad(jnp.asarray(vol), jnp.asarray(level))
    assert np.isfinite(float(val_))
    assert bool(jnp.all(jnp.isfinite(gv))) and bool(jnp.isfinite(gl))
    assert bool(jnp.all(gv[jnp.isnan(jnp.asarray(vol))] == 0))
