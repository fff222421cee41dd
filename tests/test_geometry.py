"""Tests of diffshade.geometry.

References: closed forms (right-hand-rule normals, hand-computed vertex-normal averages, analytic
normals of spheres/ellipsoids/tori, volumes by the divergence theorem), an independent de Casteljau
evaluation written here, float64 central finite differences, and topological invariants (Euler
characteristic, every edge shared by two oppositely oriented faces).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffshade import geometry as g
from diffshade.geometry import surfaces


def _edges_consistent(faces):
    """Closed, consistently oriented: each directed edge once, its reverse exactly once."""
    f = np.asarray(faces)
    directed = [tuple(e) for tri in f
                for e in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))]
    s = set(directed)
    return len(s) == len(directed) and all((b, a) in s for a, b in directed)


def _volume(mesh):
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() / 6.0


# ------------------------------------------------------------------------------------------
# Normals


def test_face_normal_right_hand_rule_closed_form():
    v = jnp.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0], [0, 0, 5]])
    f = jnp.array([[0, 1, 2], [0, 2, 1], [0, 1, 3]])
    n = g.face_normals(v, f)
    np.testing.assert_allclose(n, [[0, 0, 1], [0, 0, -1], [0, -1, 0]], atol=1e-15)
    raw = g.face_normals(v, f, normalized=False)
    np.testing.assert_allclose(np.linalg.norm(raw, axis=1), [6, 6, 10])    # twice the areas
    np.testing.assert_allclose(g.face_areas(v, f), [3, 3, 5])


@settings(max_examples=40)
@given(st.lists(st.floats(-10, 10), min_size=9, max_size=9))
def test_face_normals_properties_and_degenerate_safety(xs):
    v = jnp.asarray(np.reshape(xs, (3, 3)))
    f = jnp.array([[0, 1, 2]])
    n = np.asarray(g.face_normals(v, f))[0]
    e1, e2 = np.asarray(v[1] - v[0]), np.asarray(v[2] - v[0])
    c = np.cross(e1, e2)
    if np.linalg.norm(c) > 1e-6:
        np.testing.assert_allclose(np.linalg.norm(n), 1.0, rtol=1e-12)
        assert abs(n @ e1) < 1e-9 * (1 + np.linalg.norm(e1)) and abs(n @ e2) < 1e-9 * (
            1 + np.linalg.norm(e2))
        assert np.linalg.det(np.stack([e1, e2, n])) > 0
    grad = jax.grad(lambda vv: jnp.sum(g.face_normals(vv, f) * jnp.array([1.0, 2.0, 3.0])))(v)
    assert np.all(np.isfinite(grad))


def test_degenerate_triangle_zero_normal_finite_gradient():
    v = jnp.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])       # collinear
    f = jnp.array([[0, 1, 2]])
    np.testing.assert_array_equal(g.face_normals(v, f), 0.0)
    for fn in (lambda vv: jnp.sum(g.face_normals(vv, f)), lambda vv: jnp.sum(g.face_areas(vv, f)),
               lambda vv: jnp.sum(g.vertex_normals(vv, f))):
        assert np.all(np.isfinite(jax.grad(fn)(v)))


def test_vertex_normals_hand_computed():
    # Vertex 0 at the origin shared by: A in z = 0 (normal +z, area 2) and B in x = 0
    # (normal +x, area 0.5).
    v = jnp.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 1, 0], [0, 0, 1]])
    f = jnp.array([[0, 1, 2], [0, 3, 4]])
    area = np.asarray(g.vertex_normals(v, f, weighting="area"))[0]
    uniform = np.asarray(g.vertex_normals(v, f, weighting="uniform"))[0]
    np.testing.assert_allclose(area, np.array([0.5, 0, 2]) / math.hypot(0.5, 2), rtol=1e-14)
    np.testing.assert_allclose(uniform, np.array([1, 0, 1]) / math.sqrt(2), rtol=1e-14)
    # vertices of one face only get that face's normal
    np.testing.assert_allclose(np.asarray(g.vertex_normals(v, f))[1], [0, 0, 1])


@pytest.mark.parametrize("weighting", ["area", "uniform"])
def test_vertex_normals_of_unused_vertex_and_bad_weighting(weighting):
    v = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    f = jnp.array([[0, 1, 2]])
    np.testing.assert_array_equal(g.vertex_normals(v, f, weighting=weighting)[3], 0.0)
    with pytest.raises(ValueError, match="weighting"):
        g.vertex_normals(v, f, weighting="angle")


def test_implicit_normals_against_analytic():
    rng = np.random.default_rng(0)
    p = jnp.asarray(rng.normal(size=(50, 3)))
    # sphere |p|^2 - 1: p / |p|
    n = g.implicit_normals(lambda q: q @ q - 1.0, p)
    np.testing.assert_allclose(n, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-14)
    # ellipsoid: grad = 2 (x/a^2, y/b^2, z/c^2)
    r = np.array([1.0, 2.0, 0.5])
    ref = np.asarray(p) / r**2
    np.testing.assert_allclose(g.implicit_normals(surfaces.ellipsoid(r), p),
                               ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-14)
    # torus: (p - R (x, y, 0) / rho) / |...|
    R = 1.0
    q = np.asarray(p)
    rho = np.hypot(q[:, 0], q[:, 1])
    ref = q - R * np.stack([q[:, 0] / rho, q[:, 1] / rho, 0 * rho], 1)
    np.testing.assert_allclose(g.implicit_normals(surfaces.implicit_torus(R, 0.3), p),
                               ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-12)
    # zero gradient -> zero normal, no NaN
    np.testing.assert_array_equal(g.implicit_normals(lambda q: q @ q, jnp.zeros((1, 3))), 0.0)


def test_parametric_normals_against_analytic():
    u = jnp.linspace(0.1, 6.0, 17)
    v = jnp.linspace(0.2, 2.9, 17)
    sph = surfaces.sphere_param(2.0)
    n = g.parametric_normals(sph, u, v)      # v from 0 to pi: inward
    p = jax.vmap(sph)(u, v)
    np.testing.assert_allclose(n, -p / 2.0, atol=1e-13)
    tor = surfaces.torus_param(1.0, 0.3)
    ref = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
    np.testing.assert_allclose(g.parametric_normals(tor, u, v), ref, atol=1e-13)
    r = np.array([1.0, 2.0, 0.5])
    ell = surfaces.ellipsoid_param(r)
    q = np.asarray(jax.vmap(ell)(u, v)) / r**2
    np.testing.assert_allclose(g.parametric_normals(ell, u, v),
                               -q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-13)


def test_parametric_mesh_sphere_outward_with_poles():
    m = surfaces.parametric_mesh(surfaces.sphere_param(1.0), (0, 2 * math.pi), (math.pi, 0),
                                 nu=24, nv=12)
    v, n = np.asarray(m.vertices), np.asarray(m.normals)
    np.testing.assert_allclose(n, v, atol=1e-3)        # poles: a tiny step inside the domain
    fn = np.asarray(g.face_normals(m.vertices, m.faces, normalized=False))
    c = v[np.asarray(m.faces)].mean(1)
    nondeg = np.linalg.norm(fn, axis=1) > 1e-9      # the pole triangles collapse (up to rounding)
    assert np.all(np.einsum("ij,ij->i", fn, c)[nondeg] > 0)


def test_implicit_mesh_projects_onto_ellipsoid():
    r = np.array([1.5, 1.0, 0.6])
    f = surfaces.ellipsoid(r)
    m = surfaces.implicit_mesh(f, g.tetra_sphere(3))
    v = np.asarray(m.vertices)
    np.testing.assert_allclose(((v / r) ** 2).sum(1), 1.0, atol=1e-12)
    q = v / r**2
    np.testing.assert_allclose(m.normals, q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-12)
    assert _edges_consistent(m.faces) and _volume(m) > 0


# ------------------------------------------------------------------------------------------
# Primitives


@pytest.mark.parametrize("make, faces, chi", [
    (lambda: g.tetra_sphere(0), 4, 2), (lambda: g.tetra_sphere(3), 256, 2),
    (lambda: g.icosphere(2), 320, 2), (lambda: g.uv_sphere(8, 12), 2 * 12 * 7, 2),
    (lambda: g.torus(1.0, 0.3, 16, 8), 256, 0),
])
def test_closed_primitives_topology_and_outward_orientation(make, faces, chi):
    m = make()
    assert m.n_faces == faces and m.faces.dtype == jnp.int32
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    edges = {tuple(sorted(e)) for t in f for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert len(v) - len(edges) + len(f) == chi
    assert _edges_consistent(f)
    assert _volume(m) > 0          # outward orientation encloses positive volume
    fn = np.asarray(m.face_normals())
    vn = np.asarray(m.normals)[f].mean(1)
    assert np.all(np.einsum("ij,ij->i", fn, vn) > 0)


def test_sphere_vertices_normals_and_volume_convergence():
    exact = 4 / 3 * math.pi
    vols = []
    for k in range(1, 5):
        m = g.tetra_sphere(k, radius=2.0, center=(1, 0, 0))
        v = np.asarray(m.vertices) - [1, 0, 0]
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 2.0, rtol=1e-14)
        np.testing.assert_allclose(m.normals, v / 2.0, atol=1e-14)
        assert m.n_vertices == 2 + 2 * 4**k
        vols.append(_volume(m) / 8.0)
    assert all(a < b < exact for a, b in zip(vols, vols[1:], strict=False))
    assert exact - vols[-1] < 0.02 * exact


def test_cube_and_torus_closed_form_volume_and_normals():
    c = g.cube(3.0, center=(1, 1, 1))
    assert c.n_vertices == 24 and c.n_faces == 12
    np.testing.assert_allclose(_volume(c), 27.0, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(c.normals)[np.asarray(c.faces)[:, 0]],
                               c.face_normals(), atol=1e-15)
    R, r = 1.0, 0.3
    t = g.torus(R, r, 96, 48)
    np.testing.assert_allclose(_volume(t), 2 * math.pi**2 * R * r**2, rtol=5e-3)


def test_plane_and_height_field():
    p = g.plane(2.0, 4.0, 3, 2)
    assert p.n_vertices == 12 and p.n_faces == 12
    np.testing.assert_allclose(p.face_normals(), np.tile([0, 0, 1.0], (12, 1)), atol=1e-15)
    np.testing.assert_allclose(np.asarray(g.face_areas(p.vertices, p.faces)).sum(), 8.0)
    # planar terrain z = a x + b y: every normal is (-a, -b, 1) / norm
    a, b = 0.3, -0.7
    x, y = np.linspace(-1, 1, 7), np.linspace(-2, 2, 5)
    X, Y = np.meshgrid(x, y)
    h = g.height_field(a * X + b * Y, x_range=(-1, 1), y_range=(-2, 2))
    ref = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1)
    np.testing.assert_allclose(h.normals, np.tile(ref, (35, 1)), atol=1e-13)
    np.testing.assert_allclose(np.asarray(h.vertices)[:, 2], (a * X + b * Y).ravel(), atol=1e-15)
    with pytest.raises(ValueError, match="`z`"):
        g.height_field(np.zeros(5))
    with pytest.raises(ValueError, match="finite"):
        g.height_field(np.full((3, 3), np.nan))


# ------------------------------------------------------------------------------------------
# Bezier


def _de_casteljau(points, t):
    pts = [np.asarray(p, float) for p in points]
    while len(pts) > 1:
        pts = [(1 - t) * a + t * b for a, b in zip(pts, pts[1:], strict=False)]
    return pts[0]


def test_bezier_curve_and_patch_vs_de_casteljau():
    rng = np.random.default_rng(1)
    ctrl = rng.normal(size=(4, 4, 3))
    for u, v in rng.random((10, 2)):
        ref = _de_casteljau([_de_casteljau(row, v) for row in ctrl], u)
        np.testing.assert_allclose(g.bezier_patch(ctrl, u, v), ref, atol=1e-13)
    curve = rng.normal(size=(6, 2))      # quintic
    for t in (0.0, 0.3, 1.0):
        np.testing.assert_allclose(g.bezier_curve(curve, t), _de_casteljau(curve, t), atol=1e-13)
    np.testing.assert_allclose(sum(g.bernstein(3, i, 0.37) for i in range(4)), 1.0, rtol=1e-15)


def test_bezier_patch_normals_vs_finite_differences():
    rng = np.random.default_rng(2)
    ctrl = rng.normal(size=(4, 4, 3))
    h = 1e-6
    for u, v in rng.uniform(0.1, 0.9, (5, 2)):
        p = lambda a, b: np.asarray(g.bezier_patch(ctrl, a, b))
        pu = (p(u + h, v) - p(u - h, v)) / (2 * h)
        pv = (p(u, v + h) - p(u, v - h)) / (2 * h)
        ref = np.cross(pu, pv)
        np.testing.assert_allclose(g.bezier_patch_normals(ctrl, u, v), ref / np.linalg.norm(ref),
                                   atol=1e-7)


def test_revolved_patches_lie_on_surface_of_revolution():
    profile = np.array([(0.0, 0.0), (1.0, 0.0), (1.5, 1.0), (1.0, 2.0)])
    nets = g.revolve_profile(profile)
    assert nets.shape == (4, 4, 4, 3)
    t = np.linspace(0, 1, 9)
    for net in nets:
        for v in t:
            r_ref, z_ref = _de_casteljau(profile, v)
            pts = np.asarray(g.bezier_patch(net, t, np.full_like(t, v)))
            np.testing.assert_allclose(pts[:, 2], z_ref, atol=1e-13)
            # the cubic quarter circle deviates from the circle by at most 2.8e-4 (relative)
            np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), r_ref, rtol=3e-4,
                                       atol=1e-13)


def test_teapot_normals_point_outwards():
    m = g.teapot(6)
    v, n, f = np.asarray(m.vertices), np.asarray(m.normals), np.asarray(m.faces)
    assert m.n_faces == 2 * 36 * 28 and np.all(np.isfinite(n))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-12)
    # body and lid (first 20 patches): normals point away from the z axis or up/down at the caps
    body = slice(0, 20 * 49)
    radial = np.hypot(v[body, 0], v[body, 1])
    side = radial > 0.5
    out = (v[body, 0] * n[body, 0] + v[body, 1] * n[body, 1])[side]
    assert np.mean(out > 0) > 0.97
    # faces agree with their vertex normals
    fn = np.asarray(m.face_normals())
    ok = np.linalg.norm(fn, axis=1) > 0
    assert np.mean(np.einsum("ij,ij->i", fn, n[f].mean(1))[ok] > 0) > 0.99


# ------------------------------------------------------------------------------------------
# Mesh validation and I/O


@pytest.mark.parametrize("args, err, match", [
    ((np.zeros((3, 2)), [[0, 1, 2]]), ValueError, "vertices"),
    ((np.zeros((3, 3)), [[0, 1, 3]]), ValueError, "faces"),
    ((np.zeros((3, 3)), [[0, 1]]), ValueError, "faces"),
    ((np.zeros((3, 3)), [[0.0, 1.0, 2.0]]), TypeError, "integer"),
    ((np.full((3, 3), np.nan), [[0, 1, 2]]), ValueError, "finite"),
])
def test_mesh_validation(args, err, match):
    with pytest.raises(err, match=match):
        g.Mesh(*args)
    with pytest.raises(ValueError, match="normals"):
        g.Mesh(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((2, 3)))


def test_mesh_transformed_and_concatenate():
    m = g.tetra_sphere(1)
    M = np.diag([2.0, 1.0, 1.0, 1.0])
    t = m.transformed(M)
    np.testing.assert_allclose(np.asarray(t.vertices)[:, 0], 2 * np.asarray(m.vertices)[:, 0])
    both = g.concatenate([m, g.cube()])
    assert both.n_faces == m.n_faces + 12 and both.normals is not None


def test_load_mesh_obj(tmp_path):
    from diffshade.geometry.io import load_mesh

    path = tmp_path / "tri.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n")
    try:
        import trimesh  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="trimesh"):
            load_mesh(path)
        return
    m = load_mesh(path)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 1, 3]])


def test_png_roundtrip(tmp_path):
    from diffshade.io import load_png, save_png, to_uint8

    img = np.zeros((4, 5, 4))
    img[..., 0] = np.linspace(-0.5, 1.5, 5)
    img[..., 3] = 1.0
    u8 = to_uint8(img)
    np.testing.assert_array_equal(u8[0, :, 0], [0, 0, 128, 255, 255])
    p = save_png(tmp_path / "sub" / "a.png", img)
    np.testing.assert_allclose(load_png(p), u8 / 255.0)
    assert sorted(x.name for x in (tmp_path / "sub").iterdir()) == ["a.png"]
    with pytest.raises(ValueError, match="image"):
        to_uint8(np.zeros((2, 2, 2)))
