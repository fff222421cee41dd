"""Isosurfaces of implicit functions with marching cubes: topology, convergence, pictures.

    .venv/bin/python experiments/isosurfaces.py [--out out/isosurfaces] [--quick]

* four closed surfaces sampled on [-1, 1]^3 (sphere, torus, genus-2 = two fused tori, a gyroid
  cropped by a sphere): vertex/face counts, watertightness (every edge in exactly two faces, each
  direction once), Euler characteristic against 2 - 2g (the gyroid crop against scikit-image's
  Lewiner mesh, which resolves the MC33 ambiguities), timings next to scikit-image;
* convergence of the sphere's mesh area and enclosed volume to 4 pi R^2 and 4/3 pi R^3 as the grid
  is refined, with the fitted order (expected 2: the mesh interpolates the surface linearly);
* figures: the four surfaces shaded with matplotlib (Poly3DCollection, Lambert shading with the
  mesh's vertex normals), the same rendered by ``diffshade.render`` (Phong shading) when it is
  available, and the convergence plot.

Writes results/isosurfaces.json (atomically) and PNGs under --out. Seeded; about a minute.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402
from skimage.measure import marching_cubes as sk_marching_cubes  # noqa: E402
from skimage.measure import mesh_surface_area  # noqa: E402

from diffshade.io import save_figure, save_json  # noqa: E402
from diffshade.iso.cubes import marching_cubes  # noqa: E402
from diffshade.timing import median_ms  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
R_SPHERE = 0.7


# ------------------------------------------------------------------------------------------
# implicit functions, positive inside


def sphere(X, Y, Z):
    return R_SPHERE - np.sqrt(X**2 + Y**2 + Z**2)


def torus(X, Y, Z, R=0.6, r=0.25):
    return r - np.sqrt((np.sqrt(X**2 + Y**2) - R) ** 2 + Z**2)


def genus2(X, Y, Z):
    """Two overlapping tori fused (max of their signed distances): genus 2."""
    return np.maximum(torus(X - 0.42, Y, Z, 0.38, 0.16), torus(X + 0.42, Y, Z, 0.38, 0.16))


def gyroid_ball(X, Y, Z):
    """A gyroid sheet (thickened level set) intersected with a ball: a closed surface."""
    k = 2.0 * np.pi / 0.9
    g = (np.sin(k * X) * np.cos(k * Y) + np.sin(k * Y) * np.cos(k * Z)
         + np.sin(k * Z) * np.cos(k * X))
    return np.minimum(0.6 - np.abs(g), 3.0 * (0.85 - np.sqrt(X**2 + Y**2 + Z**2)))


SURFACES = {
    "sphere": (sphere, 0),
    "torus": (torus, 1),
    "genus-2": (genus2, 2),
    "gyroid ball": (gyroid_ball, None),
}


def sample(fn, n, lo=-1.0, hi=1.0):
    x = np.linspace(lo, hi, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    return fn(X, Y, Z), (hi - lo) / (n - 1), lo


# ------------------------------------------------------------------------------------------
# mesh measures


def edge_stats(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    und, counts = np.unique(np.sort(e, 1), axis=0, return_counts=True)
    directed_unique = len(np.unique(e, axis=0)) == len(e)
    return len(und), bool(counts.min() == 2 and counts.max() == 2 and directed_unique)


def euler(verts, faces):
    n_edges, _ = edge_stats(faces)
    return int(len(verts) - n_edges + len(faces))


def enclosed_volume(verts, faces):
    """Divergence theorem; the "ascent" winding points outwards for fields positive inside."""
    p = verts[faces]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


# ------------------------------------------------------------------------------------------
# figures


def lambert_colors(normals_face, base=(0.85, 0.55, 0.25)):
    light = np.array([0.4, -0.5, 0.75])
    light /= np.linalg.norm(light)
    d = np.clip(normals_face @ light, 0.0, 1.0)
    return np.clip(0.2 + 0.8 * d[:, None] * np.asarray(base)[None], 0, 1)


def plot_matplotlib(meshes, path):
    fig = plt.figure(figsize=(8, 8), dpi=90)
    for i, (name, (v, f, n)) in enumerate(meshes.items()):
        ax = fig.add_subplot(2, 2, i + 1, projection="3d")
        fn = n[f].mean(1)
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        # painter's order along the view direction keeps the Agg rendering clean
        ax.view_init(elev=25, azim=-60)
        coll = Poly3DCollection(v[f], facecolors=lambert_colors(fn), edgecolor="none")
        ax.add_collection3d(coll)
        ax.set_xlim(-0.8, 0.8)
        ax.set_ylim(-0.8, 0.8)
        ax.set_zlim(-0.8, 0.8)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
        ax.set_title(f"{name}: {len(f)} faces")
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95, wspace=0, hspace=0.05)
    save_figure(fig, path)


def plot_render(meshes, path, size=256):
    """diffshade.render (Phong shading, one point light) of each mesh, if the renderer exists."""
    try:
        import diffshade as ds
        from diffshade.geometry import Mesh
        from diffshade.geometry.transforms import look_at, perspective
        from diffshade.raster import render
    except ImportError as err:  # the renderer is optional here
        return f"diffshade.render not available: {err}"
    mv = look_at((2.2, 1.9, 2.6), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    proj = perspective(34.0, 1.0, 0.5, 10.0)
    light = ds.PointLight(position=(2.0, 3.0, 2.0), ambient=0.15, diffuse=1.0, specular=0.6)
    mat = ds.Material(ambient=(0.9, 0.6, 0.3), diffuse=(0.85, 0.55, 0.25), specular=0.5,
                      shininess=40.0)
    fig, axes = plt.subplots(2, 2, figsize=(8, 8), dpi=90)
    times = {}
    for ax, (name, (v, f, n)) in zip(axes.ravel(), meshes.items(), strict=True):
        mesh = Mesh(v, f, n)
        t0 = time.perf_counter()
        img = np.asarray(render(mesh, [light], mat, model_view=mv, projection=proj, width=size,
                                height=size, shading="phong", background=(1, 1, 1, 1),
                                clamp=True))
        times[name] = round((time.perf_counter() - t0) * 1e3, 1)
        ax.imshow(img[..., :3])
        ax.set_axis_off()
        ax.set_title(f"{name} (diffshade.render, phong)")
    fig.tight_layout()
    save_figure(fig, path)
    return times


# ------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/isosurfaces"))
    ap.add_argument("--results", type=Path, default=ROOT / "results" / "isosurfaces.json")
    ap.add_argument("--n", type=int, default=96, help="grid size for the four surfaces")
    ap.add_argument("--quick", action="store_true", help="smaller grids, no render figure")
    args = ap.parse_args(argv)
    np.random.seed(0)  # nothing random below; kept for reproducibility of future additions
    n = 48 if args.quick else args.n

    surfaces = {}
    meshes_fig = {}
    for name, (fn, genus) in SURFACES.items():
        vol, h, lo = sample(fn, n)
        spacing = (h, h, h)
        v, f, nrm, _ = marching_cubes(vol, 0.0, spacing=spacing, gradient_direction="ascent")
        v = v + lo
        n_edges, watertight = edge_stats(f)
        chi = euler(v, f)
        sv, sf, _, _ = sk_marching_cubes(vol, 0.0, spacing=spacing)
        sk_chi = euler(sv, sf)
        surfaces[name] = {
            "grid": n,
            "vertices": int(len(v)),
            "faces": int(len(f)),
            "edges": n_edges,
            "watertight": watertight,
            "euler_characteristic": chi,
            "expected_euler_characteristic": None if genus is None else 2 - 2 * genus,
            "skimage_lewiner_euler_characteristic": sk_chi,
            "skimage_lewiner_faces": int(len(sf)),
            "area": float(mesh_surface_area(v, f)),
            "skimage_area": float(mesh_surface_area(sv, sf)),
            "enclosed_volume": enclosed_volume(v, f),
            "ms": median_ms(lambda vol=vol, spacing=spacing: marching_cubes(vol, 0.0,
                                                                            spacing=spacing)),
            "skimage_ms": median_ms(lambda vol=vol, spacing=spacing: sk_marching_cubes(
                vol, 0.0, spacing=spacing)),
        }
        print(f"{name:12s} V={len(v):7d} F={len(f):7d} watertight={watertight} chi={chi} "
              f"(skimage {sk_chi}) {surfaces[name]['ms']:.1f} ms "
              f"(skimage {surfaces[name]['skimage_ms']:.1f} ms)", flush=True)
        meshes_fig[name] = (v, f, nrm)

    # convergence of the sphere
    sizes = [12, 16, 24, 32, 48, 64] if args.quick else [12, 16, 24, 32, 48, 64, 96, 128, 192]
    conv = []
    A, V = 4 * np.pi * R_SPHERE**2, 4 / 3 * np.pi * R_SPHERE**3
    for m in sizes:
        vol, h, lo = sample(sphere, m)
        v, f, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h), gradient_direction="ascent")
        sv, sf, _, _ = sk_marching_cubes(vol, 0.0, spacing=(h, h, h))
        conv.append({
            "n": m, "h": h,
            "area_rel_error": float(mesh_surface_area(v, f) / A - 1),
            "volume_rel_error": float(enclosed_volume(v + lo, f) / V - 1),
            "skimage_area_rel_error": float(mesh_surface_area(sv, sf) / A - 1),
        })
    hs = np.array([c["h"] for c in conv])

    def order(key):
        e = np.abs([c[key] for c in conv])
        half = len(hs) // 2  # the finer half: asymptotic regime
        return float(np.polyfit(np.log(hs[half:]), np.log(e[half:]), 1)[0])

    orders = {k: order(k) for k in ("area_rel_error", "volume_rel_error",
                                    "skimage_area_rel_error")}
    print("sphere convergence orders:", {k: round(v, 2) for k, v in orders.items()})

    args.out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.loglog(hs, np.abs([c["area_rel_error"] for c in conv]), "o-", label="area (diffshade)")
    ax.loglog(hs, np.abs([c["skimage_area_rel_error"] for c in conv]), "x--",
              label="area (scikit-image)")
    ax.loglog(hs, np.abs([c["volume_rel_error"] for c in conv]), "s-", label="volume (diffshade)")
    ax.loglog(hs, 0.5 * hs**2, "k:", label="h^2")
    ax.set_xlabel("grid step h")
    ax.set_ylabel("relative error")
    ax.set_title(f"sphere R = {R_SPHERE}: mesh vs exact")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, args.out / "isosurface_convergence.png")
    plot_matplotlib(meshes_fig, args.out / "isosurface_matplotlib.png")

    render_info = "skipped (--quick)"
    if not args.quick:
        small = {}
        for name, (fn, _) in SURFACES.items():
            vol, h, lo = sample(fn, 64)
            v, f, nrm, _ = marching_cubes(vol, 0.0, spacing=(h, h, h), gradient_direction="ascent")
            small[name] = (v + lo, f, nrm)
        render_info = plot_render(small, args.out / "isosurface_render.png")
        print("render:", render_info, flush=True)

    result = {
        "surfaces": surfaces,
        "sphere_convergence": {"radius": R_SPHERE, "domain": [-1.0, 1.0], "runs": conv,
                               "fitted_orders_finer_half": orders},
        "render_first_call_ms_including_compile": render_info,
        "ambiguity_rule": "face: asymptotic decider; interior (MC33) ambiguities not resolved",
        "command": " ".join(["experiments/isosurfaces.py"] + (argv or sys.argv[1:])),
    }
    save_json(args.results, result)
    print("wrote", args.results, "and figures under", args.out)


if __name__ == "__main__":
    main()
