"""Tests of diffshade.raster.

References: exact geometry written in each test — discs bounding the silhouette of a sphere mesh
(inscribed and circumscribed spheres), the pixel-centre sets OpenGL's top-left rule prescribes,
viewing rays through pixel centres (perspective-correct interpolation must reconstruct points on
them), per-triangle coverage counted one triangle at a time (each pixel exactly once inside a mesh).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffshade import transforms as T
from diffshade.geometry import Mesh, icosphere, plane
from diffshade.raster.rasterizer import Fragments, count_chunks, rasterize

W, H = 48, 40
# Window coordinates = object x, y. Fixed sizes, chunk and capacity, and meshes padded to one size
# (`pad`), so that most tests share one compilation.
FIXED = dict(width=W, height=H, chunk=8, capacity=512)
PIX = dict(model_view=np.eye(4), projection=T.ortho(0, W, 0, H, -1, 1), **FIXED)
NPAD = 64


def pad(v, f):
    """The mesh with NPAD vertices and faces; the extra faces are degenerate (never drawn)."""
    v, f = np.asarray(v, float), np.asarray(f)
    vv = np.zeros((NPAD, 3))
    vv[: len(v)] = v
    ff = np.zeros((NPAD, 3), int)
    ff[: len(f)] = f
    return Mesh(vv, ff)


def window_mask(frags):
    """Coverage indexed [window x, window y] (y up) from an image with row 0 at the top."""
    return np.asarray(frags.triangle_id >= 0)[::-1].T


def single_masks(vertices, faces, **kw):
    """Coverage of each triangle rasterized alone, (m, H, W); one compilation for all."""
    v = np.asarray(vertices, float)
    out = []
    for f in np.asarray(faces):
        out.append(np.asarray(rasterize(pad(v[f], [[0, 1, 2]]), **kw).triangle_id >= 0))
    return np.stack(out)


def test_sphere_silhouette_between_inscribed_and_circumscribed_discs():
    mesh = icosphere(3)                                         # inside the unit sphere
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    inner = np.min(np.abs(np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1, keepdims=True),
                                    v[f[:, 0]])))             # contains the ball of this radius
    size, d, fovy = 160, 3.0, 40.0
    frags = rasterize(mesh, model_view=T.translate((0, 0, -d)),
                      projection=T.perspective(fovy, 1.0, 0.5, 10.0), width=size, height=size)
    cot = 1 / math.tan(math.radians(fovy) / 2)
    # a ball of radius r at distance d projects to the disc of NDC radius cot * tan(asin(r / d))
    r_out = cot * math.tan(math.asin(1.0 / d)) * size / 2
    r_in = cot * math.tan(math.asin(inner / d)) * size / 2
    c = np.arange(size) + 0.5 - size / 2
    rho = np.hypot(c[None, :], c[:, None])
    cov = np.asarray(frags.triangle_id >= 0)
    assert np.all(cov[rho < r_in]) and not np.any(cov[rho > r_out])
    assert abs(cov.sum() - math.pi * r_out**2) < 0.02 * math.pi * r_out**2
    # the visible face is the nearer one: depth increases away from the centre
    dep = np.asarray(frags.depth)
    assert dep[size // 2, size // 2] < dep[size // 2, size // 2 + int(r_in * 0.9)]
    assert np.all(np.asarray(frags.front_facing)[cov])


@pytest.mark.parametrize("winding", [1, -1])
def test_top_left_rule_on_pixel_centres(winding):
    # Square [0.5, 4.5]^2 in window coordinates: every edge runs through pixel centres. GL's rule
    # (y up): left (x = 0.5) and top (y = 4.5) edges are in, right and bottom edges are out. The
    # diagonal through centres (1.5, 1.5), ... belongs to exactly one of the two triangles.
    v = np.array([[0.5, 0.5, 0], [4.5, 0.5, 0], [4.5, 4.5, 0], [0.5, 4.5, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])[:, ::winding]
    frags = rasterize(pad(v, f), **PIX)
    expected = np.zeros((W, H), bool)
    expected[0:4, 1:5] = True                                   # x centres 0.5..3.5, y 1.5..4.5
    np.testing.assert_array_equal(window_mask(frags), expected)
    masks = single_masks(v, f, **PIX)
    np.testing.assert_array_equal(masks.sum(0), expected[:, ::-1].T.astype(int))
    assert np.all(np.asarray(frags.front_facing)[np.asarray(frags.triangle_id) >= 0]
                  == (winding == 1))


def _fan(cx, cy, radius, spokes):
    ang = 2 * np.pi * np.arange(spokes) / spokes
    ring = np.stack([cx + np.round(radius * np.cos(ang) * 2) / 2,
                     cy + np.round(radius * np.sin(ang) * 2) / 2, 0 * ang], 1)
    v = np.concatenate([[[cx, cy, 0.0]], ring])
    f = np.array([[0, 1 + i, 1 + (i + 1) % spokes] for i in range(spokes)])
    return v, f


def _check_exactly_once(v, f, inside):
    masks = single_masks(v, f, **PIX)
    total = masks.sum(0)
    assert total.max() <= 1, "a pixel is covered twice"
    np.testing.assert_array_equal(total[inside], 1)
    owner = np.where(total == 1, masks.argmax(0), -1)
    for chunk in (8, 16):      # chunk sizes visit different pixel groups, same fragments
        ids = np.asarray(rasterize(pad(v, f), **{**PIX, "chunk": chunk}).triangle_id)
        np.testing.assert_array_equal(ids, owner)


def _inside_convex(poly, x, y):
    ok = np.ones(x.shape, bool)
    for (ax, ay), (bx, by) in zip(poly, np.roll(poly, -1, 0), strict=True):
        ok &= (bx - ax) * (y - ay) - (by - ay) * (x - ax) > 1e-9
    return ok


def test_fan_around_a_pixel_centre_covers_each_pixel_once():
    v, f = _fan(20.5, 19.5, 14.0, 12)          # centre and ring vertices on pixel centres
    yy, xx = np.meshgrid(H - 1 - np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    inside = _inside_convex(v[1:, :2], xx, yy)
    _check_exactly_once(v, f, inside)


@settings(max_examples=6)
@given(seed=st.integers(0, 2**31 - 1), step=st.sampled_from([0.5, 1.0, 1.0 / 256]))
def test_jittered_grid_covers_each_pixel_once(seed, step):
    # Interior grid vertices jittered onto a lattice of `step` pixels (0.5: pixel centres and
    # pixel corners, so that many samples lie exactly on edges and vertices).
    rng = np.random.default_rng(seed)
    nx, ny = 5, 4
    x = np.linspace(2.0, 44.0, nx + 1)
    y = np.linspace(3.0, 35.0, ny + 1)
    X, Y = np.meshgrid(x, y)
    jit = np.round(rng.uniform(-2, 2, X.shape + (2,)) / step) * step
    jit[0, :], jit[-1, :], jit[:, 0], jit[:, -1] = 0, 0, 0, 0
    v = np.stack([X + jit[..., 0], Y + jit[..., 1], np.zeros_like(X)], -1).reshape(-1, 3)
    f = np.asarray(plane(1, 1, nx, ny).faces)
    f = f[rng.permutation(len(f))]             # the draw order must not matter
    p0, p1, p2 = (v[f[:, k], :2] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    assert np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0)   # no folded triangle
    yy, xx = np.meshgrid(H - 1 - np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    inside = (xx > 2) & (xx < 44) & (yy > 3) & (yy < 35)
    _check_exactly_once(v, f, inside)


def test_perspective_correct_barycentrics_reconstruct_points_on_viewing_rays():
    # A quad tilted in depth (z from -2 to -6); interpolating the eye-space vertex positions with
    # the barycentrics must give the point where the pixel's viewing ray meets the quad.
    quad = np.array([[-1.0, -1.0, -2.0], [1.0, -1.0, -2.0], [1.0, 1.0, -6.0], [-1.0, 1.0, -6.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    size, fovy = 40, 50.0                                      # H = 40 rows, W = 48 columns
    P = T.perspective(fovy, W / H, 0.5, 20.0)
    frags = rasterize(pad(quad, f), model_view=np.eye(4), projection=P, **FIXED)
    ids, b = np.asarray(frags.triangle_id), np.asarray(frags.barycentric)
    cov = ids >= 0
    assert cov.sum() > 300
    pts = np.einsum("hwk,hwkc->hwc", b, quad[f[np.maximum(ids, 0)]])
    rows, cols = np.nonzero(cov)
    x_ndc = (cols + 0.5) / W * 2 - 1
    y_ndc = ((size - 1 - rows) + 0.5) / size * 2 - 1
    cot = 1 / math.tan(math.radians(fovy) / 2)
    p = pts[cov]
    np.testing.assert_allclose(cot / (W / H) * p[:, 0] / -p[:, 2], x_ndc, atol=1e-9)
    np.testing.assert_allclose(cot * p[:, 1] / -p[:, 2], y_ndc, atol=1e-9)
    np.testing.assert_allclose(b[cov].sum(-1), 1.0, atol=1e-12)
    # window depth of that point: (z_ndc + 1) / 2 with the projection's z row
    Pm = np.asarray(P)
    z_ndc = (Pm[2, 2] * p[:, 2] + Pm[2, 3]) / -p[:, 2]
    np.testing.assert_allclose(np.asarray(frags.depth)[cov], (z_ndc + 1) / 2, atol=1e-9)
    # the screen-affine (non-perspective) weights would miss the rays by far more
    assert np.ptp(p[:, 2]) > 2.0


def test_depth_test_nearest_wins_and_ties_go_to_the_first_triangle():
    def square(x0, x1, z):
        return [[x0, 5, z], [x1, 5, z], [x1, 30, z], [x0, 30, z]]

    sq = np.array([[0, 1, 2], [0, 2, 3]])
    for order in (1, -1):
        v = np.array(square(5, 30, 0.2) + square(15, 40, -0.3))[:: 1]   # ortho: z_ndc = -z
        f = np.concatenate([sq, sq + 4])
        if order == -1:
            f = f[::-1]
        frags = rasterize(pad(v, f), **PIX)
        ids = np.asarray(frags.triangle_id)
        owner = np.where(ids >= 0, np.asarray(f)[np.maximum(ids, 0), 0], -1)
        # overlap x in [15, 30]: the square at z = 0.2 is nearer (window depth 0.4 < 0.65)
        assert np.all(owner[H - 20, 16:30] == 0) and np.all(owner[H - 20, 31:40] == 4)
        np.testing.assert_allclose(np.asarray(frags.depth)[H - 20, 20], 0.4, atol=1e-12)
    v = np.array(square(5, 30, 0.0) + square(5, 30, 0.0))
    ids = np.asarray(rasterize(pad(v, np.concatenate([sq, sq + 4])), **PIX).triangle_id)
    assert set(np.unique(ids)) == {-1, 0, 1}


def test_back_face_culling_and_facing():
    v = np.array([[5.0, 5, 0], [30, 5, 0], [5, 30, 0]])
    ccw, cw = np.array([[0, 1, 2]]), np.array([[0, 2, 1]])
    a = rasterize(pad(v, ccw), cull_backfaces=True, **PIX)
    b = rasterize(pad(v, cw), cull_backfaces=True, **PIX)
    c = rasterize(pad(v, cw), **PIX)
    assert np.asarray(a.mask).sum() > 200 and not np.asarray(b.mask).any()
    np.testing.assert_array_equal(a.mask, c.mask)
    assert np.all(np.asarray(a.front_facing)[np.asarray(a.mask)])
    assert not np.any(np.asarray(c.front_facing))


def test_row_zero_is_the_top_of_the_window():
    v = np.array([[5.0, 30, 0], [20, 30, 0], [5, 38, 0]])       # high window y
    m = np.asarray(rasterize(pad(v, [[0, 1, 2]]), **PIX).mask)
    rows = np.nonzero(m.any(1))[0]
    assert rows.max() < 10 and rows.min() >= H - 38


def test_clipping_rules_near_plane_and_behind_the_eye():
    P = T.perspective(60.0, W / H, 1.0, 10.0)
    size = H
    kw = dict(model_view=np.eye(4), projection=P, **FIXED)
    # a vertex behind the eye (w <= 0): the whole triangle is discarded (documented rule)
    behind = np.array([[-1.0, -1.0, -3.0], [1.0, -1.0, -3.0], [0.0, 0.5, 0.5]])
    assert not np.asarray(rasterize(pad(behind, [[0, 1, 2]]), **kw).mask).any()
    # all w > 0 but part nearer than the near plane (z_eye > -1): those fragments are clipped
    quad = np.array([[-1.0, -0.3, -0.6], [1.0, -0.3, -0.6], [1.0, 0.3, -4.0], [-1.0, 0.3, -4.0]])
    frags = rasterize(pad(quad, [[0, 1, 2], [0, 2, 3]]), **kw)
    cov = np.asarray(frags.mask)
    # the ray through a pixel centre meets the quad's plane at depth z(y_ndc), closed form:
    # plane through y = -0.3 at z = -0.6 and y = 0.3 at z = -4: y = -0.3 + 0.6 (z + 0.6) / -3.4
    cot = 1 / math.tan(math.radians(30))
    rows = np.arange(size)
    y_ndc = ((size - 1 - rows) + 0.5) / size * 2 - 1
    s = y_ndc / cot                                            # y = s * (-z) on the ray
    k = 0.6 / -3.4
    z = (-0.3 + k * 0.6) / (-s - k)                            # solve y(z) = s (-z)
    col = W // 2
    expect = (z < -1.0) & (z > -4.0)
    np.testing.assert_array_equal(cov[:, col], expect)
    assert np.asarray(frags.depth)[cov].min() >= 0.0


def test_capacity_too_small_and_traced_capacity_error():
    mesh = icosphere(1)
    kw = dict(model_view=T.translate((0, 0, -3)), projection=T.perspective(45, 1, 0.5, 10),
              width=40, height=40)
    ref = rasterize(mesh, chunk=4, **kw)
    # too small for concrete geometry: replaced by the host count (the capacity `ref` used)
    small = rasterize(mesh, capacity=64, chunk=4, **kw)
    assert int(small.n_chunks) > 64
    np.testing.assert_array_equal(small.triangle_id, ref.triangle_id)
    np.testing.assert_allclose(small.barycentric, ref.barycentric, atol=1e-12)
    need = count_chunks(mesh, **kw)
    assert set(need) == {4, 8, 16} and need[4] > 64

    np.testing.assert_array_equal(jax.jit(lambda v: rasterize(
        Mesh(v, mesh.faces), chunk=4, capacity=need[4], **kw).triangle_id)(mesh.vertices),
        ref.triangle_id)
    with pytest.raises(Exception, match="capacity"):
        jax.block_until_ready(jax.jit(lambda v: rasterize(
            Mesh(v, mesh.faces), chunk=4, capacity=64, **kw).triangle_id)(mesh.vertices))
    with pytest.raises(ValueError, match="capacity"):
        jax.jit(lambda v: rasterize(Mesh(v, mesh.faces), **kw).triangle_id)(mesh.vertices)


def test_fragments_type_and_bad_arguments():
    mesh = icosphere(0)
    frags = rasterize(pad(mesh.vertices, mesh.faces), model_view=T.translate((0, 0, -3)),
                      projection=T.perspective(45, W / H, 0.5, 10), **FIXED)
    assert isinstance(frags, Fragments) and frags.triangle_id.shape == (H, W)
    assert frags.barycentric.shape == (H, W, 3) and frags.triangle_id.dtype == jnp.int32
    assert frags.depth.shape == (H, W) and frags.front_facing.dtype == jnp.bool_
    assert isinstance(eqx.filter(frags, eqx.is_array), Fragments)
    with pytest.raises(ValueError, match="width"):
        rasterize(mesh, model_view=np.eye(4), projection=np.eye(4), width=0, height=4)
    with pytest.raises(ValueError, match="projection"):
        rasterize(mesh, model_view=np.eye(4), projection=np.eye(3), width=4, height=4)
    with pytest.raises(TypeError, match="mesh"):
        rasterize(np.zeros((3, 3)), model_view=np.eye(4), projection=np.eye(4), width=4,
                  height=4)


def test_meshes_of_nearby_sizes_share_one_compiled_rasterizer(monkeypatch):
    # Reference: JAX's record of every program handed to XLA (jax.monitoring); with diffshade's
    # executable store off and JAX's caches cleared, the first rasterization must be heard
    # compiling, and a mesh of the same padded shapes must compile nothing.
    from diffshade.raster import rasterizer as R

    heard = []

    def listen(event, duration, fun_name=None, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            heard.append(fun_name)

    monkeypatch.setattr(R._compilation_cache, "executable_dir", lambda: None)
    jax.clear_caches()
    mesh = icosphere(2)                                         # 162 vertices, 320 faces
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    kw = dict(model_view=T.translate((0, 0, -3)), projection=T.perspective(45, W / H, 0.5, 10),
              width=W, height=H, chunk=8, capacity=1024)
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        ref = rasterize(mesh, **kw)
        first = [n for n in heard if "_pixels" in (n or "") or "_triangle_setup" in (n or "")]
        heard.clear()
        # extra unused vertices and a few faces fewer: the same padded shapes, the same program
        fewer = rasterize(Mesh(np.concatenate([v, np.zeros((5, 3))]), f[:-7]), **kw)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
        jax.clear_caches()
    assert first, "the first rasterization compiled nothing that was heard"
    assert not [n for n in heard if "_pixels" in (n or "") or "_triangle_setup" in (n or "")], heard
    ids = np.asarray(fewer.triangle_id)
    same = np.asarray(ref.triangle_id) < len(f) - 7
    np.testing.assert_array_equal(ids[same], np.asarray(ref.triangle_id)[same])
    np.testing.assert_allclose(np.asarray(fewer.barycentric)[same],
                               np.asarray(ref.barycentric)[same], atol=1e-12)
    assert ids.max() < len(f) - 7
