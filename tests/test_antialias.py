"""Antialiased edges (`antialias=True`): gradients across silhouettes and occlusion boundaries.

References, none of them the code under test:
* the derivative of an image loss is compared with central finite differences (float64) of the
  same loss evaluated on 8 x 8 supersampled, box-filtered renders of the aliased rasterizer
  (area coverage to 1/64 pixel), for translation, rotation, scale, the camera's eye and vertex
  positions, on silhouette-only (emission), shaded and occlusion (two objects) scenes;
* the coverage of a flat polygon against its exact projected area (closed form);
* forward mode against reverse mode (`jax.jvp` against `jax.vjp`), `vmap` against a loop;
* antialias off against the aliased render, and far from edges against antialias off, bit for bit.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import diffshade as ds
from diffshade.raster.antialias import edge_neighbours
from diffshade.raster.scene import rasterize_scene, scene_mesh

N, S = 128, 8          # image side; supersampling factor of the finite-difference reference

EMISSIVE = ds.Material(ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(0, 0, 0),
                       emission=(1.0, 1.0, 1.0))
SHINY = ds.Material(ambient=(0.1, 0.1, 0.1), diffuse=(0.7, 0.5, 0.3), specular=(0.4, 0.4, 0.4),
                    shininess=20.0)
LIGHT = ds.PointLight(position=(2.0, 2.0, 3.0))
# an ellipsoid turned off its axes: smooth, several pixels thick everywhere and asymmetric, so
# rotations move its silhouette (features thinner than a few pixels, like a teapot's handle at
# 128^2, are where any one-sample-per-pixel blend is least accurate)
_ICO = ds.icosphere(3)
BLOB = ds.Mesh(np.asarray(_ICO.vertices) * np.array([0.6, 0.35, 0.45]), _ICO.faces)
POSE = dict(translation=(0.05, -0.03, 0.0), rotation=(20.0, 30.0, 10.0), scale=1.0)


def params(**kw):
    p = {"translation": jnp.asarray(POSE["translation"], jnp.float64),
         "rotation": jnp.asarray(POSE["rotation"], jnp.float64),
         "scale": jnp.asarray(POSE["scale"], jnp.float64),
         "eye": jnp.asarray((0.0, 0.0, 3.0), jnp.float64)}
    p.update({k: jnp.asarray(v, jnp.float64) for k, v in kw.items()})
    return p


def blob_scene(p, n, material, antialias, vertices=None):
    mesh = BLOB if vertices is None else ds.Mesh(vertices, BLOB.faces)
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=30.0, width=n, height=n)
    scene = ds.Scene(mesh, [LIGHT], material, cam, shading="phong", antialias=antialias,
                     transform=ds.Transform(**POSE))
    return eqx.tree_at(lambda s: (s.objects[0].transform.translation,
                                  s.objects[0].transform.rotation,
                                  s.objects[0].transform.scale, s.camera.eye),
                       scene, (p["translation"], p["rotation"], p["scale"], p["eye"]))


def downsample(img):
    h, w, c = img.shape
    return img.reshape(h // S, S, w // S, S, c).mean((1, 3))


def supersampled(scene_at_size):
    return downsample(np.asarray(ds.render(scene_at_size(N * S)), np.float64))[..., :3]


def capacity_of(scene):
    cam = scene.camera
    counts = ds.count_chunks(scene_mesh(scene)[0], model_view=cam.view_matrix,
                             projection=cam.projection, width=cam.width, height=cam.height)
    return 2 * max(counts.values())


def image_loss(build, target, capacity):
    """loss(p) = sum of squared differences of the antialiased render to `target`; it
    re-rasterizes at every evaluation (the geometry is traced)."""
    def loss(p):
        scene = build(p)
        frags = rasterize_scene(scene, capacity=capacity)
        return jnp.sum((ds.render(scene, fragments=frags)[..., :3] - target) ** 2)
    return loss


def fd_of_supersampled(build_at_size, target, p, direction, h):
    def at(sign):
        q = jax.tree.map(lambda a, d: a + sign * h * d, p, direction)
        return float(np.sum((supersampled(lambda n: build_at_size(q, n)) - target) ** 2))
    return (at(1.0) - at(-1.0)) / (2.0 * h)


def unit(p, name, index=None):
    d = jax.tree.map(jnp.zeros_like, p)
    d[name] = jnp.ones_like(p[name]) if index is None else d[name].at[index].set(1.0)
    return d


def directional(grad, direction):
    return float(sum(jnp.vdot(grad[k], direction[k]) for k in grad))


# --- the measurement: a sphere against the sphere shifted by 0.1 in x -------------------

def sphere_scene(n, x, material, antialias):
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=30.0, width=n, height=n)
    return ds.Scene(ds.icosphere(3, radius=0.5), [LIGHT], material, cam, shading="phong",
                    antialias=antialias, transform=ds.Transform(translation=(x, 0.0, 0.0)))


@pytest.mark.parametrize("kind", ["emission", "shaded"])
def test_sphere_translation_gradient_matches_supersampled_finite_differences(kind):
    material = EMISSIVE if kind == "emission" else SHINY
    target = jnp.asarray(supersampled(lambda n: sphere_scene(n, 0.1, material, False)))
    base = sphere_scene(N, 0.0, material, True)
    cap = capacity_of(base)

    loss = image_loss(lambda x: eqx.tree_at(lambda s: s.objects[0].transform.translation, base,
                                            jnp.stack([x, 0.0, 0.0])), target, cap)

    g = float(jax.jit(jax.grad(loss))(jnp.float64(0.0)))
    h = 0.005

    def ss(x):
        return float(np.sum((supersampled(lambda n: sphere_scene(n, x, material, False))
                             - np.asarray(target)) ** 2))

    fd = (ss(h) - ss(-h)) / (2 * h)
    # the bounds: 5% silhouette-only, 10% shaded
    assert abs(g - fd) <= (0.05 if kind == "emission" else 0.10) * abs(fd), (g, fd)


# --- the ellipsoid: d loss / d pose and eye, each against a target moved along that parameter ----

CASES = {   # name: (parameter direction, target's offset along it, finite-difference step)
    "translation_x": (("translation", 0), 0.1, 0.005),
    "translation_y": (("translation", 1), 0.1, 0.005),
    "rotation_y": (("rotation", 1), 10.0, 0.5),         # degrees
    "scale": (("scale", None), 0.04, 0.002),
    "eye_x": (("eye", 0), 0.3, 0.02),
}


@pytest.fixture(scope="module", params=["emission", "shaded"])
def blob_case(request):
    """(kind, material, p0, loss(p, target), jitted grad of it)."""
    material = EMISSIVE if request.param == "emission" else SHINY
    p0 = params()
    build = lambda p: blob_scene(p, N, material, True)           # noqa: E731
    cap = capacity_of(build(p0))

    def loss(p, target):
        scene = build(p)
        frags = rasterize_scene(scene, capacity=cap)
        return jnp.sum((ds.render(scene, fragments=frags)[..., :3] - target) ** 2)

    return request.param, material, p0, loss, jax.jit(jax.grad(loss))


@pytest.mark.parametrize("case", sorted(CASES))
def test_pose_and_eye_gradients_match_supersampled_finite_differences(blob_case, case):
    kind, material, p0, _, grad = blob_case
    (name, index), offset, h = CASES[case]
    direction = unit(p0, name, index)
    moved = jax.tree.map(lambda a, d: a + offset * d, p0, direction)
    at_size = lambda q, n: blob_scene(q, n, material, False)    # noqa: E731
    target = supersampled(lambda n: at_size(moved, n))
    fd = fd_of_supersampled(at_size, target, p0, direction, h)
    g = directional(grad(p0, jnp.asarray(target)), direction)
    assert np.isfinite(g)
    # Off-centre and turned, the loss's derivative also feels how the blend spreads partial
    # coverage along an edge (d sum c^2), which a one-sample-per-pixel blend matches to a few
    # percent only: measured 1-7.4% silhouette-only, 0.1-1.5% shaded. The issue's own
    # configuration is held to 5% / 10% in
    # test_sphere_translation_gradient_matches_supersampled_finite_differences.
    tol = 0.10 if kind == "emission" else 0.05
    assert abs(g - fd) <= tol * abs(fd), (case, g, fd)


def test_the_aliased_render_sees_no_silhouette():
    # the reason for the option: without it the emission object's loss is flat in the pose
    # (coverage is piecewise constant and the colour is constant)
    p0 = params()
    target = jnp.zeros((N, N, 3))
    build = lambda p: blob_scene(p, N, EMISSIVE, False)         # noqa: E731
    g = jax.jit(jax.grad(image_loss(build, target, capacity_of(build(p0)))))(p0)
    assert float(jnp.abs(g["translation"]).max()) == 0.0


def test_vertex_gradient_matches_supersampled_finite_differences():
    # a smooth displacement field of the vertices (a bulge along x): the directional
    # derivative of the loss along it
    p0 = params()
    v0 = jnp.asarray(BLOB.vertices, jnp.float64)
    field = jnp.stack([0.2 * jnp.sin(2.0 * v0[:, 2]), 0.1 * jnp.cos(v0[:, 0]),
                       jnp.zeros(v0.shape[0])], 1)
    target = supersampled(lambda n: blob_scene(p0, n, EMISSIVE, False, v0 + 0.05 * field))
    cap = capacity_of(blob_scene(p0, N, EMISSIVE, True, v0))

    loss = image_loss(lambda v: blob_scene(p0, N, EMISSIVE, True, v), target, cap)

    g = float(jnp.vdot(jax.jit(jax.grad(loss))(v0), field))
    h = 0.01

    def ss(eps):
        img = supersampled(lambda n: blob_scene(p0, n, EMISSIVE, False, v0 + eps * field))
        return float(np.sum((img - target) ** 2))

    fd = (ss(h) - ss(-h)) / (2 * h)
    assert abs(g - fd) <= 0.05 * abs(fd), (g, fd)


# --- occlusion: one object in front of another ---------------------------------------------------

def two_spheres(n, front_x, antialias):
    back = ds.Object(ds.icosphere(3, radius=0.6), ds.Material(
        ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(0, 0, 0), emission=(0.2, 0.4, 0.9)))
    front = ds.Object(ds.icosphere(3, radius=0.25), EMISSIVE,
                      transform=ds.Transform(translation=(front_x, 0.1, 0.8)))
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=30.0, width=n, height=n)
    return ds.Scene([back, front], [LIGHT], camera=cam, antialias=antialias)


def test_occlusion_edge_gradient_matches_supersampled_finite_differences():
    # the front sphere lies wholly inside the back one's silhouette: its whole outline is an
    # occlusion edge between two surfaces (white over blue), no background involved
    target = supersampled(lambda n: two_spheres(n, 0.05, False))
    base = two_spheres(N, 0.0, True)
    cap = capacity_of(base)

    loss = image_loss(lambda x: eqx.tree_at(lambda s: s.objects[1].transform.translation, base,
                                            jnp.stack([x, 0.1, 0.8])), target, cap)

    g = float(jax.jit(jax.grad(loss))(jnp.float64(0.0)))
    h = 0.01

    def ss(x):
        return float(np.sum((supersampled(lambda n: two_spheres(n, x, False)) - target) ** 2))

    fd = (ss(h) - ss(-h)) / (2 * h)
    assert abs(g - fd) <= 0.10 * abs(fd), (g, fd)


# --- modes of differentiation ---------------------------------------------------------------

def test_forward_mode_agrees_with_reverse_mode(blob_case):
    _, _, p0, loss, grad = blob_case
    rng = np.random.default_rng(3)
    target = jnp.asarray(rng.uniform(size=(N, N, 3)))
    direction = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), p0)
    _, jvp = jax.jit(lambda p, d: jax.jvp(lambda q: loss(q, target), (p,), (d,)))(p0, direction)
    assert np.isclose(float(jvp), directional(grad(p0, target), direction), rtol=1e-9, atol=1e-9)


def test_vmap_over_poses_equals_a_loop():
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=30.0, width=24, height=24)
    base = ds.Scene(ds.icosphere(1, radius=0.5), [LIGHT], SHINY, cam, antialias=True)
    cap = 2 * capacity_of(base)

    def loss(x):
        scene = eqx.tree_at(lambda s: s.objects[0].transform.translation, base,
                            jnp.stack([x, 0.5 * x, 0.0]))
        return jnp.sum(ds.render(scene, fragments=rasterize_scene(scene, capacity=cap)) ** 2)

    xs = jnp.array([-0.1, 0.013, 0.1])
    vals, grads = jax.jit(jax.vmap(jax.value_and_grad(loss)))(xs)
    one = jax.jit(jax.value_and_grad(loss))
    for i in range(3):
        v, g = one(xs[i])
        assert np.isclose(float(vals[i]), float(v), rtol=1e-12)
        assert np.isclose(float(grads[i]), float(g), rtol=1e-9) and float(g) != 0.0


# --- the forward image -------------------------------------------------------------------------

def test_antialias_off_is_the_aliased_render_bit_for_bit():
    scene = blob_scene(params(), N, SHINY, False)
    assert ds.RenderOptions().antialias is False
    a = np.asarray(ds.render(scene))
    b = np.asarray(ds.render(scene.replace(antialias=False)))
    c = np.asarray(ds.render(scene_mesh(scene)[0], [LIGHT], SHINY, model_view=scene.camera.view_matrix,
                             projection=scene.camera.projection, width=N, height=N,
                             shading="phong"))
    assert np.array_equal(a, b) and np.array_equal(a, c)


def test_only_pixels_next_to_edges_change():
    scene = blob_scene(params(), N, SHINY, False)
    plain = np.asarray(ds.render(scene))
    smooth = np.asarray(ds.render(scene.replace(antialias=True)))
    tid = np.asarray(rasterize_scene(scene).triangle_id)
    # pixels within 2 px (Chebyshev) of a change of visible triangle (a superset of the edges)
    edge = np.zeros_like(tid, bool)
    edge[:, 1:] |= tid[:, 1:] != tid[:, :-1]
    edge[:, :-1] |= tid[:, 1:] != tid[:, :-1]
    edge[1:] |= tid[1:] != tid[:-1]
    edge[:-1] |= tid[1:] != tid[:-1]
    near = edge.copy()
    for _ in range(2):
        grown = near.copy()
        grown[1:] |= near[:-1]
        grown[:-1] |= near[1:]
        grown[:, 1:] |= near[:, :-1]
        grown[:, :-1] |= near[:, 1:]
        near = grown
    assert np.array_equal(plain[~near], smooth[~near])
    changed = np.any(plain != smooth, axis=-1)
    assert changed.any() and not (changed & ~near).any()


def test_the_image_does_not_jump_where_a_pixel_centre_changes_coverage():
    # Reference: continuity itself. A shaded sphere slides 0.8 px; every moment where the
    # aliased coverage of some pixel flips is bracketed by bisection, and the antialiased image
    # is compared 1e-9 units (1e-6 px) either side. The aliased image jumps there by the whole
    # colour step (>= 2e-2 in RGB); a blend whose colour jumps when a pixel flips (by half the
    # shading difference between neighbouring pixels: 1e-2-0.2 here) fails; what is left are
    # pixels at vertices, where two edges' shares meet (<= 1.2e-3 measured).
    n = 64
    base = sphere_scene(n, 0.0, SHINY, True)
    cap = capacity_of(base)

    @jax.jit
    def frame(x):
        scene = eqx.tree_at(lambda s: s.objects[0].transform.translation, base,
                            jnp.stack([x, 0.0, 0.0]))
        frags = rasterize_scene(scene, capacity=cap)
        plain = ds.render(scene.replace(antialias=False), fragments=frags)
        return ds.render(scene, fragments=frags)[..., :3], plain[..., :3], frags.triangle_id >= 0

    def at(x):
        return tuple(np.asarray(a) for a in frame(jnp.float64(x)))

    xs = np.linspace(0.0, 0.02, 21)          # 0.02 units = 0.8 px at 64^2
    events = 0
    for lo, hi in zip(xs[:-1], xs[1:], strict=True):
        covered = at(lo)[2]
        if np.array_equal(covered, at(hi)[2]):
            continue
        while hi - lo > 1e-13:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.array_equal(at(mid)[2], covered) else (lo, mid)
        before, after = at(lo - 1e-9), at(hi + 1e-9)
        assert np.abs(after[1] - before[1]).max() >= 2e-2        # a real flip of a pixel
        assert np.abs(after[0] - before[0]).max() <= 3e-3, (lo, np.abs(after[0] - before[0]).max())
        events += 1
    assert events >= 10


def test_coverage_of_a_flat_polygon_matches_its_exact_area():
    # a square of side 0.9 in the plane z = 0, turned 17 degrees about the view axis, seen
    # face-on by an orthographic camera: its image is a square of known area in pixels
    side, angle = 0.9, np.radians(17.0)
    c, s = np.cos(angle), np.sin(angle)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2 @ np.array([[c, s], [-s, c]])
    vertices = np.concatenate([corners + (0.031, -0.017), np.zeros((4, 1))], 1)
    mesh = ds.Mesh(vertices, np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    proj = np.diag([1.0, 1.0, -1.0, 1.0])          # glOrtho(-1, 1, -1, 1, -1, 1)
    exact = side ** 2 * (N / 2) ** 2
    sums = {}
    for aa in (False, True):
        img = ds.render(mesh, [LIGHT], EMISSIVE, model_view=np.eye(4), projection=proj,
                        width=N, height=N, antialias=aa)
        sums[aa] = float(jnp.sum(img[..., 0]))
    assert abs(sums[True] - exact) < 0.002 * exact
    assert abs(sums[True] - exact) < abs(sums[False] - exact)


@pytest.mark.parametrize("subdivisions", [2, 5])
def test_the_list_of_differing_pairs_gives_the_blend_of_every_pair(monkeypatch, subdivisions):
    # Reference: the same blend computed over every pixel pair (the list disabled). At 64^2 a
    # 320-face sphere's differing pairs fit the list; a 20,480-face one's do not (every pair).
    import diffshade.raster.antialias as aa

    mesh = ds.icosphere(subdivisions, radius=0.8)
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 3.0), fov_y=40.0, width=64, height=64)
    scene = ds.Scene(mesh, [LIGHT], SHINY, cam, shading="phong")
    frags = rasterize_scene(scene)
    rgba = ds.render(scene, fragments=frags)
    mvp = jnp.asarray(cam.projection) @ jnp.asarray(cam.view_matrix)
    args = (rgba, frags.triangle_id, frags.depth, mesh.vertices, mesh.faces, mvp,
            jnp.zeros(2, jnp.int32))
    tid = np.asarray(frags.triangle_id)
    differ = int(np.sum((tid[:, 1:] != tid[:, :-1]) & ((tid[:, 1:] >= 0) | (tid[:, :-1] >= 0))))
    assert (differ <= 1024) == (subdivisions == 2)      # the list holds max(1024, n / 4) pairs
    listed = aa._antialias.__wrapped__(*args, width=64, height=64)
    monkeypatch.setattr(aa, "_LIST_FRACTION", 1)
    every = aa._antialias.__wrapped__(*args, width=64, height=64)
    assert int(jnp.sum(jnp.any(every != rgba, -1))) > 50
    np.testing.assert_allclose(np.asarray(listed), np.asarray(every), rtol=0, atol=1e-15)


def test_tiled_render_with_antialias_equals_the_whole_frame():
    scene = blob_scene(params(), 32, SHINY, True)
    whole = np.asarray(ds.render(scene))
    # tiles of 12 on 32: full tiles and narrower ones at the right and bottom borders
    tiled = ds.render_tiled(scene, tile=12)
    np.testing.assert_allclose(tiled, whole, rtol=0, atol=1e-12)


def test_a_gbuffer_scene_refuses_antialias():
    g = ds.sphere_gbuffer(16, 16)
    with pytest.raises(ValueError, match="antialias"):
        ds.Scene(g, [LIGHT], SHINY, antialias=True)


def test_antialias_option_must_be_a_bool():
    with pytest.raises(TypeError, match="antialias"):
        ds.RenderOptions(antialias=1)


# --- the neighbour table -------------------------------------------------------------------------

def test_edge_neighbours_of_a_closed_mesh_with_seams():
    # an icosphere is closed: every edge has a neighbour; the teapot's patches have duplicated
    # seam vertices, welded by position (no false boundaries inside a patch row)
    nb = np.asarray(edge_neighbours(ds.icosphere(2).vertices, ds.icosphere(2).faces))
    assert (nb >= 0).all()
    f = np.asarray(ds.icosphere(2).faces)
    for t in range(len(f)):
        for k in range(3):
            a, b = f[t][(k + 1) % 3], f[t][(k + 2) % 3]
            assert {a, b} <= set(f[nb[t, k]].tolist())
    quad = np.asarray(edge_neighbours(np.array([[0., 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]),
                                      np.array([[0, 1, 2], [0, 2, 3]])))
    assert quad.tolist() == [[-1, 1, -1], [-1, -1, 0]]


# --- finite everywhere --------------------------------------------------------------------------

QUAD = ds.Mesh(np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0],
                         [0.2, 0.2, 0.1], [0.2, 0.2, 0.1], [0.2, 0.2, 0.1]]),   # a zero-area face
               np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]], np.int32))


@jax.jit
def _quad_grad(t, r):
    """d/d(translation, rotation) of the squared antialiased image of QUAD (one compilation for
    every example)."""
    cam = ds.Camera.look_at(eye=(0.0, 0.0, 2.0), fov_y=60.0, width=16, height=16)
    scene = ds.Scene(QUAD, [LIGHT], SHINY, cam, antialias=True, shading="phong")

    def loss(t, r):
        s = eqx.tree_at(lambda s: (s.objects[0].transform.translation,
                                   s.objects[0].transform.rotation), scene, (t, r))
        return jnp.sum(ds.render(s, fragments=rasterize_scene(s, capacity=4 * 16 * 3)) ** 2)

    return jax.grad(loss, argnums=(0, 1))(t, r)


@settings(max_examples=25)
@given(x=st.sampled_from([0.0, 1 / 32, 0.5 / 16, 1 / 16]) | st.floats(-0.4, 0.4),
       y=st.floats(-0.4, 0.4), turn=st.floats(-180.0, 180.0), z=st.floats(-4.0, 2.5))
def test_gradients_are_finite_everywhere(x, y, turn, z):
    # edges through pixel centres (x on the 16-pixel grid), edge-on and zero-area triangles,
    # geometry behind the eye (z > 2): the gradient is finite
    g = _quad_grad(jnp.array([x, y, z]), jnp.array([0.0, turn, 0.0]))
    assert all(np.isfinite(np.asarray(a)).all() for a in g)


def test_scene_files_keep_the_option(tmp_path):
    scene = blob_scene(params(), 24, SHINY, True)
    path = tmp_path / "blob.toml"
    ds.save_scene(scene, path)
    assert "antialias = true" in path.read_text()
    loaded = ds.load_scene(path)
    assert loaded.options.antialias is True
    np.testing.assert_array_equal(np.asarray(ds.render(loaded)), np.asarray(ds.render(scene)))
