"""scikit-image's ``marching_cubes`` contract, point by point, for methods "lewiner" and
"lorensen".

Reference in every test: ``skimage.measure.marching_cubes`` (0.26) called on the same input.
What must agree exactly: output dtypes, errors, face counts, vertex sets (to float32 rounding),
values, the mask rule, step_size, allow_degenerate. What may differ: the order of the vertices,
and the diagonal along which a polygon of crossing points is split (our tables are constructed
from the cube's geometry, not copied), hence the area, by a bounded amount measured here.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes as sk_mc
from skimage.measure import mesh_surface_area

from diffshade.iso import cube_table as T
from diffshade.iso.cubes import marching_cubes

METHODS = ["lewiner", "lorensen"]


def hausdorff(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())


def assert_same_mesh(ours, ref, tol=2e-6):
    """Same dtypes, face and vertex counts, vertex sets; returns (area ours, area ref)."""
    assert [x.dtype for x in ours] == [x.dtype for x in ref]
    assert ours[1].shape == ref[1].shape, (len(ours[1]), len(ref[1]))
    assert ours[0].shape == ref[0].shape
    assert hausdorff(ours[0], ref[0]) <= tol * max(1.0, float(np.abs(ref[0]).max()))
    return mesh_surface_area(ours[0], ours[1]), mesh_surface_area(ref[0], ref[1])


def cube(case, mags):
    """A 2x2x2 volume with the sign pattern of ``case`` (corner c at offset bits of c)."""
    vol = np.zeros((2, 2, 2), np.float32)
    for c in range(8):
        vol[c & 1, (c >> 1) & 1, (c >> 2) & 1] = mags[c] if (case >> c) & 1 else -mags[c]
    return vol


@pytest.mark.parametrize("method", METHODS)
def test_every_cube_configuration_matches_skimage(method):
    """All 254 non-empty sign cases x 4 random magnitude draws: same face count and vertex
    set (including Lewiner's centre vertex) as scikit-image; the area differs only by the
    choice of diagonals (measured: median ~0.005, at most ~0.7 on skewed corner values, of
    surfaces whose areas reach ~2), and is identical where every polygon is a triangle."""
    rng = np.random.default_rng(7)
    diffs = []
    for case in range(1, 255):
        for _ in range(4):
            vol = cube(case, rng.uniform(0.05, 1.0, 8) ** rng.integers(1, 4))
            a, b = assert_same_mesh(marching_cubes(vol, 0.0, method=method),
                                    sk_mc(vol, 0.0, method=method))
            diffs.append(abs(a - b))
            if T.base_case(case) == 1 or (T.base_case(case) == 4 and len(
                    marching_cubes(vol, 0.0, method=method)[1]) == 2):
                assert a == pytest.approx(b, abs=1e-6)
    assert max(diffs) < 1.0
    assert np.median(diffs) < 0.02


def test_ambiguous_cube_with_a_centre_vertex():
    """Case 10.2 / 12.2 of MC33: 8 faces around Lewiner's centre vertex, as scikit-image."""
    vol = np.array([[[-2, 6], [9, -4]], [[-1, -5], [4, 3]]], np.float32)
    ours, ref = marching_cubes(vol, 0.5), sk_mc(vol, 0.5)
    a, b = assert_same_mesh(ours, ref)
    assert len(ours[1]) == 8 and b == pytest.approx(1.782, abs=1e-3)
    assert a == pytest.approx(b, abs=0.1)
    # the asymptotic variant: no interior resolution, 6 faces
    assert len(marching_cubes(vol, 0.5, method="asymptotic")[1]) == 6


def noise(seed, n=20, power=1):
    g = np.random.default_rng(seed).standard_normal((n, n, n))
    return (np.sign(g) * np.abs(g) ** power).astype(np.float32)


@pytest.mark.parametrize("method", METHODS)
def test_random_volumes_match_skimage(method):
    """White noise (every case and subcase, tunnels included), skewed noise, binary and
    half-integer volumes (exact ties of the face tests: a tie joins the positive corners)."""
    vols = [(noise(0), 0.0), (noise(1, power=3), 0.0), (noise(2), 0.4),
            ((noise(3) > 0).astype(np.float32), 0.5)]
    for vol, level in vols:
        a, b = assert_same_mesh(marching_cubes(vol, level, method=method),
                                sk_mc(vol, level, method=method))
        assert a == pytest.approx(b, rel=0.05 if level == 0.5 else 0.01)


def test_mask_checks_the_far_corner_of_each_cell():
    vol = noise(5, 12)
    for seed in range(3):
        mask = np.random.default_rng(seed).random(vol.shape) < 0.6
        for method in METHODS:
            assert_same_mesh(marching_cubes(vol, 0.0, method=method, mask=mask),
                             sk_mc(vol, 0.0, method=method, mask=mask))
    # only corner (1, 1, 1) of a single cell matters
    c = np.array([[[-2, 6], [9, -4]], [[-1, -5], [4, 3]]], np.float32)
    for k in range(8):
        m = np.zeros((2, 2, 2), bool)
        m.flat[k] = True
        if k == 7:
            assert len(marching_cubes(c, 0.5, mask=m)[1]) == len(sk_mc(c, 0.5, mask=m)[1])
        else:
            for call in (marching_cubes, sk_mc):
                with pytest.raises(RuntimeError):
                    call(c, 0.5, mask=m)


@pytest.mark.parametrize("step", [2, 3])
def test_step_size_matches_skimage(step):
    x = np.linspace(-1, 1, 23, dtype=np.float32)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    vol = (0.7 - np.sqrt(X**2 + (1.3 * Y) ** 2 + Z**2)).astype(np.float32)
    for method in METHODS:
        a, b = assert_same_mesh(marching_cubes(vol, 0.0, method=method, step_size=step),
                                sk_mc(vol, 0.0, method=method, step_size=step))
        assert a == pytest.approx(b, rel=1e-2)
    sp = (0.5, 1.0, 2.0)
    ours = marching_cubes(vol, 0.0, step_size=step, spacing=sp)
    ref = sk_mc(vol, 0.0, step_size=step, spacing=sp)
    assert ours[0].dtype == ref[0].dtype == np.float64
    assert hausdorff(ours[0], ref[0]) < 1e-5


def test_allow_degenerate_false_matches_skimage():
    """Samples equal to the level make zero-area triangles; removing them (faces int64)."""
    x = np.linspace(-1, 1, 17)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    # a smooth field rounded to quarters: many samples exactly at the level
    smooth = (np.round(4 * (0.7 - np.sqrt(X**2 + (1.2 * Y) ** 2 + Z**2)) * 4) / 4).astype(
        np.float32)
    integers = np.random.default_rng(6).integers(-1, 2, (12, 12, 12)).astype(np.float32)
    for method, vol in (("lewiner", smooth), ("lorensen", smooth), ("lorensen", integers)):
        ours = marching_cubes(vol, 0.0, method=method, allow_degenerate=False)
        ref = sk_mc(vol, 0.0, method=method, allow_degenerate=False)
        assert [x.dtype for x in ours] == [x.dtype for x in ref]
        v = ours[0][ours[1]]
        assert not ((v[:, 0] == v[:, 1]).all(1) | (v[:, 1] == v[:, 2]).all(1)
                    | (v[:, 0] == v[:, 2]).all(1)).any()
        assert len(ours[0]) == len(ref[0]) and len(ours[1]) == len(ref[1])
        assert hausdorff(ours[0], ref[0]) < 1e-6
        full = marching_cubes(vol, 0.0, method=method)
        assert len(ours[1]) < len(full[1])


def test_values_are_skimages():
    vol = noise(8, 14)
    for method in METHODS:
        ours, ref = marching_cubes(vol, 0.2, method=method), sk_mc(vol, 0.2, method=method)
        _, idx = cKDTree(ref[0]).query(ours[0])
        np.testing.assert_allclose(ours[3], ref[3][idx], rtol=1e-6)


def test_compat_normals_are_skimages_up_to_the_diagonals():
    """compat=True accumulates scikit-image's per-face gradients; a vertex whose polygon is
    split along another diagonal collects another set of faces, so the agreement is close but
    not exact there; the default normals are the field's gradient direction."""
    x = np.linspace(-1, 1, 20)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    vol = (0.6 - np.sqrt(X**2 + Y**2 + (0.8 * Z) ** 2)).astype(np.float32)
    ours = marching_cubes(vol, 0.0, compat=True)
    ref = sk_mc(vol, 0.0)
    _, idx = cKDTree(ref[0]).query(ours[0])
    cos = np.einsum("ij,ij->i", ours[2], ref[2][idx])
    assert np.median(cos) > 0.999 and cos.min() > 0.98
    assert ours[2].dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(ours[2], axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(level=5.0),
        dict(level=-5.0),
        dict(method="marching"),
        dict(step_size=0),
        dict(spacing=(1.0, 1.0)),
        dict(gradient_direction="up"),
        dict(mask=np.ones((2, 2, 2), bool)),
    ],
)
def test_errors_have_skimage_types(kwargs):
    vol = noise(9, 6)
    args = dict(level=0.0) | kwargs
    with pytest.raises(Exception) as ref:
        sk_mc(vol, **args)
    with pytest.raises(type(ref.value)):
        marching_cubes(vol, **args)
    for bad in (np.zeros((3, 3)), np.zeros((1, 3, 3))):
        for call in (sk_mc, marching_cubes):
            with pytest.raises(ValueError):
                call(bad, 0.0)
    for call in (sk_mc, marching_cubes):
        with pytest.raises(RuntimeError, match="No surface"):
            call(np.ones((3, 3, 3), np.float32))


def euler(v, f):
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1),
                  axis=0, return_counts=True)
    return len(v) - len(e[0]) + len(f), e[1]


@pytest.mark.parametrize("method", METHODS + ["asymptotic"])
def test_closed_surfaces_are_watertight_with_the_euler_characteristic(method):
    """Sphere (2), torus (0), noise blobs inside a negative border: every edge in two faces,
    Euler characteristic equal to scikit-image's (same topology)."""
    x = np.linspace(-1, 1, 26)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    torus = 0.25**2 - ((np.sqrt(X**2 + Y**2) - 0.6) ** 2 + Z**2)
    blobs = np.pad(noise(10, 18), 1, constant_values=-5.0)
    for vol, chi in ((0.7 - np.sqrt(X**2 + Y**2 + Z**2), 2), (torus, 0), (blobs, None)):
        vol = np.asarray(vol, np.float32)
        v, f, _, _ = marching_cubes(vol, 0.0, method=method)
        x_ours, counts = euler(v, f)
        assert counts.min() == counts.max() == 2
        if chi is not None:
            assert x_ours == chi
        if method != "asymptotic":
            sv, sf, _, _ = sk_mc(vol, 0.0, method=method)
            assert x_ours == euler(sv, sf)[0]


# ------------------------------------------------------------------------------------------
# integer, binary and tie inputs (the differential fuzz of the issue)


def mesh_key(out):
    """Face count and vertex set (float32 coordinates) of a marching_cubes result."""
    v, f = out[0], out[1]
    return len(f), {tuple(x) for x in np.round(v.astype(np.float64), 4)}


def both(vol, level, method, **kw):
    res = []
    for call in (marching_cubes, sk_mc):
        try:
            res.append(mesh_key(call(vol, level, method=method, **kw)))
        except RuntimeError:
            res.append(None)
    return res


@pytest.mark.parametrize("method", METHODS)
def test_face_saddle_exactly_at_the_level(method):
    """An int16 cube whose ambiguous face has A C = B D at the default level 1.5 (the saddle
    exactly at the level): scikit-image joins the positive corners, 9 faces (lorensen 3)."""
    vol = np.array([[[3, 1], [1, 1]], [[1, 2], [3, 0]]], np.int16)
    ours, ref = both(vol, None, method)
    assert ours == ref and ours[0] == (9 if method == "lewiner" else 3)


def test_samples_equal_to_the_level_compare_in_float64():
    """float32 samples against the float64 level, as scikit-image: 0.1 rounds up in float32
    (a surface), 0.7 rounds down (none), 0.5 is exact (none: equal counts as below)."""
    for lev, has in ((0.1, True), (0.7, False), (0.5, False), (1 / 3, True)):
        vol = np.zeros((3, 3, 3))
        vol[1, 1, 1] = lev
        ours, ref = both(vol, lev, "lewiner")
        assert ours == ref and (ours is not None) == has
        vol = np.ones((3, 3, 3))
        vol[1, 1, 1], vol[0, 0, 0] = lev, 0.0
        ours, ref = both(vol, lev, "lewiner")
        assert ours == ref


def test_vertex_dtypes_with_spacing_and_no_degenerate_faces():
    vol = noise(3, 8)
    for kw in ({}, {"spacing": (1.0, 2.0, 0.5)}, {"allow_degenerate": False},
               {"spacing": (1.0, 2.0, 0.5), "allow_degenerate": False}):
        ours, ref = marching_cubes(vol, 0.0, **kw), sk_mc(vol, 0.0, **kw)
        assert [x.dtype for x in ours] == [x.dtype for x in ref], kw
        assert mesh_key(ours) == mesh_key(ref)


@pytest.mark.parametrize("method", METHODS)
def test_binary_masks_match_skimage_exactly(method):
    """0/1 volumes at 0.5 (every ambiguous face a tie): all 256 single cubes and 60 random
    5^3 masks of varying density give scikit-image's face counts and vertex sets."""
    for k in range(1, 255):
        vol = np.array([(k >> c) & 1 for c in range(8)], np.uint8).reshape(2, 2, 2)
        ours, ref = both(vol, 0.5, method)
        assert ours == ref, k
    rng = np.random.default_rng(11)
    for _ in range(60):
        vol = (rng.random((5, 5, 5)) < rng.uniform(0.2, 0.8)).astype(np.uint8)
        ours, ref = both(vol, 0.5, method)
        assert ours == ref


def test_lorensen_integer_volumes_match_skimage_exactly():
    """Seeded fuzz on int16 volumes (5^3, values 0..3 at the default level 1.5 and 0..2 at
    level 1, i.e. samples equal to the level): lorensen agrees on every volume."""
    rng = np.random.default_rng(12)
    for i in range(120):
        hi, lev = (4, None) if i % 2 else (3, 1.0)
        vol = rng.integers(0, hi, (5, 5, 5)).astype(np.int16)
        ours, ref = both(vol, lev, "lorensen")
        assert ours == ref


def test_lewiner_integer_cubes_match_skimage_but_for_interior_test_ties():
    """Seeded fuzz over single int16 cubes (values 0..3 at level 1.5; 0..2 at level 1, with
    samples at the level): every cube without an MC33 interior test (cases 6, 7, 12, 13)
    agrees with scikit-image; with one, exact ties inside the test still differ on a few
    (measured on all cubes: 22 / 5966 and 80 / 6304), bounded here."""
    rng = np.random.default_rng(13)
    bad = {0: 0, 1: 0}
    for i in range(400):
        hi, lev = (4, 1.5) if i % 2 else (3, 1.0)
        vol = rng.integers(0, hi, (2, 2, 2)).astype(np.int16)
        g = vol.reshape(-1, order="F") - lev  # corner c = (c & 1, c >> 1 & 1, c >> 2)
        case = int(sum(1 << c for c in range(8) if g[c] > 0))
        if case in (0, 255):
            continue
        ours, ref = both(vol, lev, "lewiner")
        if T.base_case(case) in (6, 7, 12, 13):
            bad[i % 2] += ours != ref
        else:
            assert ours == ref, vol.tolist()
    assert bad[1] <= 3 and bad[0] <= 6, bad  # measured 0 and 1 of about 200 each


def test_probed_tie_rules_still_hold():
    """Re-probe the data of cube_table: for each (case, face, corner) of
    LEWINER_ZERO_SEPARATES in MC33 cases 3 and 6, cubes with that corner at the level and
    random other magnitudes have scikit-image's face count and vertex set. (In case 7 the
    cell's interior test, itself at a tie, also decides: about a quarter of the draws differ
    there; the integer fuzz above bounds what remains.)"""
    rng = np.random.default_rng(14)
    bad = []
    for case, f, c in T.LEWINER_ZERO_SEPARATES:
        if T.base_case(case) not in (3, 6):
            continue
        for _ in range(3):
            vol = cube(case, rng.uniform(0.2, 1.0, 8))
            vol[c & 1, (c >> 1) & 1, (c >> 2) & 1] = 0.0
            ours, ref = both(vol, 0.0, "lewiner")
            if ours != ref:
                bad.append((case, f, c))
    assert not bad, bad
