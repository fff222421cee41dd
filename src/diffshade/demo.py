"""The course figures in one run: `diffshade demo --out out` (also `make demo`).

Sections (each writes its PNGs and a part of `summary.json`):

1. lighting: Phong vs Blinn highlights with the matched Blinn exponent, the light types,
   a modified-Phong material grid (an analytic sphere G-buffer shaded through `render(scene)`);
2. render: flat / Gouraud / Phong shading of a coarse and a fine sphere, the teapot material grid
   (one `jax.vmap` over nine materials), a spotlight with distance attenuation on a plane;
3. contours: marching squares on the ovals of Cassini in their three regimes, and a contour map
   of a real terrain (matplotlib's Jacksboro fault DEM) over diffshade's hill shading;
4. isosurface: marching cubes of implicit surfaces, shaded with `render`;
5. fit: a material and a light position recovered from a rendered image with
   Levenberg-Marquardt through `fit` on a `Scene`.

Finally `index.html`, a gallery of every figure with its caption. All files are written
atomically. Small sizes keep the run to a minute or two on two CPU cores.
"""

from __future__ import annotations

import html
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["SECTIONS", "run", "lighting_section", "render_section", "contours_section",
           "isosurface_section", "fit_section", "write_index"]

BACKGROUND = (0.06, 0.06, 0.08, 1.0)


def _ds():
    import diffshade as ds

    return ds


def _save(fig, path: Path) -> str:
    from .io import save_figure

    save_figure(fig, path, dpi=90, bbox_inches="tight")
    return path.name


def _with(module, **changes):
    """A copy of an equinox module with some array fields replaced (broadcast to their shape)."""
    import equinox as eqx
    import jax.numpy as jnp

    names = list(changes)
    old = [getattr(module, n) for n in names]
    return eqx.tree_at(lambda m: [getattr(m, n) for n in names], module,
                       [jnp.broadcast_to(jnp.asarray(changes[n], o.dtype), o.shape)
                        for n, o in zip(names, old, strict=True)])


# ----------------------------------------------------------------------------------------------
# 1. Lighting


def sphere_scene(lights, material, *, size: int = 128, model: str = "blinn"):
    """A ray-cast sphere (exact G-buffer) lit by `lights`, as a Scene."""
    ds = _ds()
    g = ds.sphere_gbuffer(size, size, center=(0.0, 0.0, -3.0), radius=1.0, fovy=45.0)
    return ds.Scene(g, lights, material, None, global_ambient=0.1, background=BACKGROUND,
                    model=model, local_viewer=True)


def lighting_section(out: Path, log: Callable[[str], None] = print) -> dict:
    ds = _ds()
    from .plot import image_grid

    key = ds.PointLight(position=(2.0, 2.0, 1.0), ambient=0.1, diffuse=1.0, specular=1.0)
    mat = ds.Material(ambient=(0.3, 0.1, 0.1), diffuse=(0.8, 0.2, 0.2), specular=0.8,
                      shininess=30.0)
    alphas = [5.0, 30.0, 150.0]
    betas = [float(b) for b in ds.blinn_exponent(np.array(alphas))]
    images, titles = [], []
    for a, b in zip(alphas, betas, strict=True):
        for model, s, title in (("phong", a, f"Phong α={a:g}"), ("blinn", a, f"Blinn β=α={a:g}"),
                                ("blinn", b, f"Blinn matched β={b:.1f}")):
            images.append(ds.render(sphere_scene(key, _with(mat, shininess=s), model=model)))
            titles.append(title)
    figures = [_save(image_grid(images, titles, 3, "Phong vs Blinn highlights, β matched to α"),
                     out / "phong_vs_blinn.png")]
    log("  phong_vs_blinn.png")

    lights = {
        "point (attenuated)": ds.PointLight(position=(1.5, 1.5, -1.5), diffuse=1.5, specular=1.0,
                                            attenuation=(0.5, 0.3, 0.2)),
        "directional (w = 0)": ds.from_homogeneous((1.0, 1.0, 1.0, 0.0), diffuse=1.0,
                                                   specular=1.0),
        "spot, hard edge": ds.SpotLight(position=(0.0, 0.0, 0.0), direction=(0.1, 0.1, -1.0),
                                        cutoff=12.0, exponent=10.0, diffuse=1.5, specular=1.0),
        "spot, softness 6°": ds.SpotLight(position=(0.0, 0.0, 0.0), direction=(0.1, 0.1, -1.0),
                                          cutoff=12.0, exponent=10.0, diffuse=1.5, specular=1.0,
                                          softness=6.0),
    }
    images = [ds.render(sphere_scene(light, mat)) for light in lights.values()]
    figures.append(_save(image_grid(images, list(lights), 4, "Light types"),
                         out / "light_types.png"))
    log("  light_types.png")

    shin, ks = [2.0, 10.0, 50.0, 250.0], [0.1, 0.4, 0.9]
    images = [ds.render(sphere_scene(key, _with(mat, specular=k, shininess=s)))
              for k in ks for s in shin]
    titles = [f"ks={k:g}, s={s:g}" for k in ks for s in shin]
    figures.append(_save(image_grid(images, titles, len(shin), "Modified-Phong material grid"),
                         out / "material_grid.png"))
    log("  material_grid.png")
    table = [1.0, 2, 5, 10, 20, 50, 100, 200, 500]
    return {"figures": figures,
            "captions": ["Phong (v·r)^α against Blinn (n·h)^β with β = α and with the matched β",
                         "Point (attenuated), directional, hard and soft-edged spotlights",
                         "Materials differing only in ks (down) and shininess (across)"],
            "blinn_over_phong_exponent": {f"{a:g}": float(b / a) for a, b in zip(
                table, ds.blinn_exponent(np.array(table)), strict=True)}}


# ----------------------------------------------------------------------------------------------
# 2. Render


def render_section(out: Path, log: Callable[[str], None] = print, *, size: int = 160) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    ds = _ds()
    from .plot import image_grid

    # flat / Gouraud / Phong on a coarse and a fine tetrahedron sphere
    lights = [ds.PointLight(position=(2.0, 2.5, 2.0), ambient=0.05, diffuse=(1.0, 0.95, 0.9),
                            specular=1.0),
              ds.DirectionalLight(direction=(-1.0, -0.2, 0.6), diffuse=(0.15, 0.2, 0.3),
                                  specular=0.0)]
    mat = ds.Material(ambient=(0.25, 0.1, 0.08), diffuse=(0.75, 0.25, 0.15), specular=0.7,
                      shininess=40.0)
    cam = ds.Camera.look_at((0.0, 0.0, 3.2), fov_y=40.0, width=size, height=size, near=0.5,
                            far=20.0)
    images, titles, first, warm = [], [], {}, {}
    for k in (2, 4):
        mesh = ds.tetra_sphere(k)
        frags = ds.rasterize_scene(ds.Scene(mesh, lights, mat, cam))
        for shading in ("flat", "gouraud", "phong"):
            scene = ds.Scene(mesh, lights, mat, cam, shading=shading, background=BACKGROUND)
            key = f"{shading}_{mesh.n_faces}"
            t = time.perf_counter()           # the first call compiles (or loads the cache)
            images.append(jax.block_until_ready(ds.render(scene, fragments=frags)))
            first[key] = round(1e3 * (time.perf_counter() - t), 1)
            t = time.perf_counter()
            jax.block_until_ready(ds.render(scene, fragments=frags))
            warm[key] = round(1e3 * (time.perf_counter() - t), 2)
            titles.append(f"{shading}, {mesh.n_faces} triangles")
    figures = [_save(image_grid(images, titles, 3, "Flat vs Gouraud vs Phong shading"),
                     out / "flat_gouraud_phong.png")]
    log("  flat_gouraud_phong.png")

    # the teapot with nine modified-Phong materials: one vmap over a batched Material
    pot = ds.teapot(6)
    ss, kk = np.meshgrid([5.0, 25.0, 120.0], [0.15, 0.45, 0.9])
    mats = ds.Material(ambient=jnp.tile(jnp.array([0.2, 0.12, 0.05]), (9, 1)),
                       diffuse=jnp.tile(jnp.array([0.65, 0.4, 0.15]), (9, 1)),
                       specular=jnp.asarray(np.repeat(kk.reshape(-1, 1), 3, 1)),
                       emission=jnp.zeros((9, 3)), shininess=jnp.asarray(ss.ravel()),
                       alpha=jnp.ones(9))
    pcam = ds.Camera.look_at((0.0, -5.2, 3.0), (0.15, 0.0, 0.85), (0.0, 0.0, 1.0), fov_y=38.0,
                             width=128, height=128, near=0.5, far=30.0)
    pscene = ds.Scene(pot, [ds.PointLight(position=(-2.5, -4.0, 5.0), ambient=0.1)],
                      ds.Material(), pcam, shading="phong", lights_in="world",
                      background=BACKGROUND)
    pfrags = ds.rasterize_scene(pscene)
    pots = jax.vmap(lambda m: ds.render(eqx.tree_at(lambda s: s.material, pscene, m),
                                        fragments=pfrags))(mats)
    titles = [f"shininess {s:g}, ks {k:g}" for s, k in zip(ss.ravel(), kk.ravel(), strict=True)]
    figures.append(_save(image_grid(list(pots), titles, 3,
                                    "One teapot, materials differing in shininess and ks"),
                         out / "teapot_grid.png"))
    log("  teapot_grid.png")

    # a spotlight with attenuation on a plane
    scam = ds.Camera.look_at((0.0, -3.2, 3.0), (0.0, 0.2, 0.0), (0.0, 0.0, 1.0), fov_y=45.0,
                             width=size, height=size, near=0.5, far=30.0)
    pmat = ds.Material(ambient=0.2, diffuse=(0.8, 0.8, 0.7), specular=0.3, shininess=20.0)

    def spot(att):
        return ds.SpotLight(position=(0.3, 0.0, 1.6), direction=(-0.2, 0.3, -1.0), cutoff=28.0,
                            exponent=12.0, ambient=0.05, diffuse=(1.0, 0.9, 0.7), specular=0.8,
                            attenuation=att)

    fine, coarse = ds.plane(4.0, 4.0, 64, 64), ds.plane(4.0, 4.0, 8, 8)
    cases = [("phong, 64×64 quads", fine, "phong", (1.0, 0.0, 0.0)),
             ("gouraud, 8×8 quads", coarse, "gouraud", (1.0, 0.0, 0.0)),
             ("gouraud, 64×64 quads", fine, "gouraud", (1.0, 0.0, 0.0)),
             ("phong, kl = 0.5", fine, "phong", (1.0, 0.5, 0.0)),
             ("phong, kq = 0.5", fine, "phong", (1.0, 0.0, 0.5)),
             ("phong, kc = 2", fine, "phong", (2.0, 0.0, 0.0))]
    frag_of = {}
    images = []
    for _title, mesh, shading, att in cases:
        scene = ds.Scene(mesh, [spot(att)], pmat, scam, shading=shading, lights_in="world",
                         background=BACKGROUND)
        if id(mesh) not in frag_of:
            frag_of[id(mesh)] = ds.rasterize_scene(scene)
        images.append(ds.render(scene, fragments=frag_of[id(mesh)]))
    figures.append(_save(image_grid(images, [c[0] for c in cases], 3,
                                    "Spotlight (cutoff 28°, exponent 12) with attenuation"),
                         out / "spotlight.png"))
    log("  spotlight.png")
    return {"figures": figures,
            "captions": ["Flat, Gouraud and Phong shading of a 64- and a 1024-triangle sphere",
                         f"The teapot ({pot.n_faces} triangles) with nine materials, one vmap",
                         "A spotlight on a plane: per-pixel vs per-vertex, three attenuations"],
            "sphere_shading_ms_first_call": first,     # compilation (or cache load) included
            "sphere_shading_ms_warm": warm,            # a second call: the shading alone
            "teapot_triangles": pot.n_faces,
            "spot_attenuations": [c[3] for c in cases]}


# ----------------------------------------------------------------------------------------------
# 3. Contours


def cassini(x, y, a: float = 1.0, b: float = 1.0):
    """(x² + y² + a²)² − 4a²x² − b⁴: its zero set is the oval of Cassini with foci (±a, 0)."""
    return (x**2 + y**2 + a**2) ** 2 - 4 * a**2 * x**2 - b**4


def jacksboro_dem() -> tuple[np.ndarray, float, float]:
    """matplotlib's sample DEM (elevations in m) and its cell sizes dx, dy in metres."""
    from matplotlib import cbook

    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")
    z = np.asarray(dem["elevation"], np.float64)
    lat = np.radians(0.5 * (float(dem["ymin"]) + float(dem["ymax"])))
    return z, float(dem["dx"]) * 111320.0 * np.cos(lat), float(dem["dy"]) * 110574.0


def hill_shading(z, dx: float, dy: float, *, azimuth: float = 315.0, altitude: float = 45.0,
                 vert_exag: float = 2.0) -> np.ndarray:
    """Pure-diffuse directional lighting of a height field, (H, W) in [0, 1]."""
    import jax.numpy as jnp

    ds = _ds()
    normals = ds.terrain_normals(z, dx=dx, dy=dy, vert_exag=vert_exag)
    sun = ds.DirectionalLight(direction=tuple(ds.sun_direction(azimuth, altitude)), diffuse=1.0,
                              specular=0.0)
    rgb = ds.shade(jnp.zeros_like(normals), normals, sun, ds.Material(ambient=0.0, diffuse=1.0),
                   global_ambient=0.0)
    return np.clip(np.asarray(rgb[..., 0]), 0.0, 1.0)


def contours_section(out: Path, log: Callable[[str], None] = print) -> dict:
    import matplotlib.pyplot as plt

    ds = _ds()
    from .plot import draw_contours

    y, x = np.mgrid[1.6:-1.6:161j, -2.0:2.0:201j]
    fig, ax = plt.subplots(figsize=(6, 3.6), layout="constrained")
    counts = {}
    for b, colour in ((0.8, "tab:blue"), (1.0, "tab:purple"), (1.2, "tab:red")):
        lines = ds.find_contours(cassini(x, y, 1.0, b), 0.0)
        counts[f"b={b:g}"] = len(lines)
        draw_contours(ax, lines, color=colour, extent=(-2.0, 2.0, 1.6, -1.6), shape=x.shape,
                      label=f"b = {b:g}: {len(lines)} curve(s)")
    ax.set_aspect("equal")
    # below the axes, clear of every curve (inside, it covered the b = 1.2 oval)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncols=3,
              frameon=False)
    ax.set_title("Ovals of Cassini, a = 1: two ovals, the lemniscate, one oval", fontsize=9)
    figures = [_save(fig, out / "cassini.png")]
    log("  cassini.png")

    z, dx, dy = jacksboro_dem()
    shade = hill_shading(z, dx, dy)
    levels = np.arange(np.ceil(z.min() / 50) * 50, z.max(), 50)
    t = time.perf_counter()
    lines = ds.find_contours_multi(z, levels)
    ms = 1e3 * (time.perf_counter() - t)
    from .plot import contour_overlay

    n = sum(map(len, lines))
    figures.append(_save(contour_overlay(z, lines, levels, background=shade, cmap="terrain",
                                         title=f"Jacksboro DEM: {n} contours at {len(levels)} "
                                               f"levels over hill shading",
                                         label="elevation (m), a contour every 50 m"),
                         out / "contours_dem.png"))
    log("  contours_dem.png")
    return {"figures": figures,
            "captions": ["Marching squares on the ovals of Cassini in their three regimes",
                         "A contour map every 50 m of a real DEM over diffshade's hill shading"],
            "cassini_curve_counts": counts, "dem_levels": len(levels), "dem_contours": n,
            "dem_contour_ms": round(ms, 1)}


# ----------------------------------------------------------------------------------------------
# 4. Isosurface


def implicit_surfaces(n: int = 40) -> dict[str, tuple[np.ndarray, float, float]]:
    """Sampled implicit functions on [-1, 1]³, positive inside: name -> (volume, spacing, lo)."""
    x = np.linspace(-1.0, 1.0, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")

    def torus(X, Y, Z, R=0.6, r=0.25):
        return r - np.sqrt((np.sqrt(X**2 + Y**2) - R) ** 2 + Z**2)

    k = 2.0 * np.pi / 0.9
    g = (np.sin(k * X) * np.cos(k * Y) + np.sin(k * Y) * np.cos(k * Z)
         + np.sin(k * Z) * np.cos(k * X))
    h = 2.0 / (n - 1)
    return {"torus": (torus(X, Y, Z), h, -1.0),
            "genus 2": (np.maximum(torus(X - 0.42, Y, Z, 0.38, 0.16),
                                   torus(X + 0.42, Y, Z, 0.38, 0.16)), h, -1.0),
            "gyroid ball": (np.minimum(0.6 - np.abs(g),
                                       3.0 * (0.85 - np.sqrt(X**2 + Y**2 + Z**2))), h, -1.0)}


def isosurface_section(out: Path, log: Callable[[str], None] = print, *, n: int = 40,
                       size: int = 160) -> dict:
    ds = _ds()
    from .plot import image_grid

    cam = ds.Camera.look_at((2.2, 1.9, 2.6), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fov_y=34.0,
                            width=size, height=size, near=0.5, far=10.0)
    light = ds.PointLight(position=(2.0, 3.0, 2.0), ambient=0.15, diffuse=1.0, specular=0.6)
    mat = ds.Material(ambient=(0.9, 0.6, 0.3), diffuse=(0.85, 0.55, 0.25), specular=0.5,
                      shininess=40.0)
    images, titles, stats = [], [], {}
    for name, (vol, h, lo) in implicit_surfaces(n).items():
        v, f, normals, _ = ds.marching_cubes(vol, 0.0, spacing=(h, h, h))
        mesh = ds.Mesh(np.asarray(v) + lo, np.asarray(f), np.asarray(normals))
        scene = ds.Scene(mesh, [light], mat, cam, shading="phong", lights_in="world",
                         background=(1.0, 1.0, 1.0, 1.0), clamp=True)
        images.append(ds.render(scene))
        titles.append(f"{name}: {len(f)} triangles")
        stats[name] = {"vertices": int(len(v)), "faces": int(len(f))}
    figures = [_save(image_grid(images, titles, 3, f"Marching cubes on a {n}³ grid, rendered "
                                                   "with Phong shading", size=3.0),
                     out / "isosurface.png")]
    log("  isosurface.png")
    return {"figures": figures,
            "captions": ["Isosurfaces of implicit functions by marching cubes, shaded by render"],
            "meshes": stats, "grid": n}


# ----------------------------------------------------------------------------------------------
# 5. Fit


def fit_section(out: Path, log: Callable[[str], None] = print, *, size: int = 96) -> dict:
    """Recover a material and a light position from a rendered image of a sphere mesh."""
    ds = _ds()
    from .fitting.scene_fit import fit_scene
    from .plot import comparison_figure

    cam = ds.Camera.look_at((0.0, 0.0, 3.0), fov_y=40.0, width=size, height=size, near=0.5,
                            far=10.0)
    true = ds.Scene(ds.tetra_sphere(4), [ds.PointLight(position=(1.5, 2.0, 2.5), ambient=0.1)],
                    ds.Material(ambient=(0.25, 0.1, 0.1), diffuse=(0.7, 0.3, 0.2),
                                specular=(0.5, 0.6, 0.7), shininess=25.0),
                    cam, shading="phong", local_viewer=True)
    target = np.asarray(ds.render(true))[..., :3]
    start = true.replace(material=ds.Material(ambient=0.2, diffuse=0.5, specular=0.3,
                                              shininess=8.0),
                         lights=[ds.PointLight(position=(0.5, 1.0, 3.0), ambient=0.1)])
    free = lambda s: (s.material.ambient, s.material.diffuse, s.material.specular,
                      s.material.shininess, s.lights[0].position)

    # no per-step callback in the solve (it would keep the solve out of the persistent cache);
    # the loss per step comes from the history
    result = fit_scene(start, target, free, progress=False)
    for k, loss in enumerate(np.asarray(result.history, dtype=float), start=1):
        log(f"  step {k:3d}  loss {loss:.4e}")
    fitted = result.params
    fig = comparison_figure([ds.render(start), target, ds.render(fitted)],
                            ["start", "target", f"fit ({result.steps} LM steps)"],
                            history=result.history,
                            suptitle="Material + light position from one image")
    figures = [_save(fig, out / "fit.png")]
    log("  fit.png")

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))

    errors = {n: rel(getattr(fitted.material, n), getattr(true.material, n))
              for n in ("ambient", "diffuse", "specular", "shininess")}
    errors["light_position"] = rel(fitted.lights[0].position, true.lights[0].position)
    return {"figures": figures,
            "captions": ["Fitting 13 parameters (material and light position) with "
                         "Levenberg-Marquardt: start, target, fit and the loss per step"],
            "converged": bool(result.converged), "steps": int(result.steps),
            "loss": float(result.loss), "fit_seconds": round(float(result.seconds), 2),
            "max_relative_error": errors, "message": result.message}


SECTIONS: list[tuple[str, Callable]] = [
    ("lighting", lighting_section), ("render", render_section),
    ("contours", contours_section), ("isosurface", isosurface_section), ("fit", fit_section)]


def write_index(out: Path, summary: dict) -> str:
    """`index.html`: every figure of the summary with its caption, section by section."""
    from .io import save_text

    parts = ["<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
             "<title>diffshade demo</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
             "figure{margin:1em 0}img{max-width:100%;border:1px solid #ddd}"
             "figcaption{color:#444;font-size:0.9em}</style></head><body>",
             "<h1>diffshade demo</h1>",
             f"<p>jax {html.escape(str(summary.get('jax', '')))} on "
             f"{html.escape(str(summary.get('device', '')))}; total "
             f"{summary.get('seconds', '?')} s; numbers in "
             '<a href="summary.json">summary.json</a>.</p>']
    for name, sec in summary["sections"].items():
        parts.append(f"<h2>{html.escape(name)} <small>({sec.get('seconds', '?')} s)</small></h2>")
        captions = sec.get("captions", [])
        for i, fig in enumerate(sec.get("figures", [])):
            cap = captions[i] if i < len(captions) else fig
            parts.append(f'<figure><img src="{html.escape(fig)}" alt="{html.escape(cap)}">'
                         f"<figcaption>{html.escape(cap)}</figcaption></figure>")
    parts.append("</body></html>\n")
    return save_text(out / "index.html", "\n".join(parts))


def run(out: str | Path = "out", *, sections: list[tuple[str, Callable]] | None = None,
        log: Callable[[str], None] = print, only: list[str] | None = None) -> dict:
    """Run the demo's sections, writing figures, `summary.json` and `index.html` under `out`.

    Args:
        out: output folder (created).
        sections: (name, function(out, log) -> dict) pairs; default `SECTIONS`.
        log: where progress lines go.
        only: run just these section names.

    Returns:
        The summary (also written to `out/summary.json` after every section).
    """
    import jax

    from .io import save_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sections = list(SECTIONS if sections is None else sections)
    if only:
        unknown = sorted(set(only) - {n for n, _ in sections})
        if unknown:
            raise ValueError(f"unknown demo section(s) {unknown}; the sections are "
                             f"{[n for n, _ in sections]}")
        sections = [(n, f) for n, f in sections if n in only]
    summary = {"jax": jax.__version__, "device": str(jax.devices()[0]),
               "x64": bool(jax.config.jax_enable_x64), "sections": {}}
    t0 = time.perf_counter()
    for i, (name, fn) in enumerate(sections, 1):
        log(f"[{i}/{len(sections)}] {name} ...")
        t = time.perf_counter()
        result = fn(out, log)
        result["seconds"] = round(time.perf_counter() - t, 2)
        summary["sections"][name] = result
        log(f"[{i}/{len(sections)}] {name} done in {result['seconds']} s")
        summary["seconds"] = round(time.perf_counter() - t0, 2)
        save_json(out / "summary.json", summary)
    write_index(out, summary)
    n = sum(len(r.get("figures", [])) for r in summary["sections"].values())
    log(f"wrote {n} figures, {out / 'summary.json'} and {out / 'index.html'} "
        f"in {summary['seconds']} s")
    return summary
