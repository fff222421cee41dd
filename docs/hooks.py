"""mkdocs hooks: the front page from README.md and one API page per pipeline stage, generated
from everything `diffshade/__init__.py` re-exports (a new public name appears without editing
the docs)."""

from __future__ import annotations

import re
import types
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]

# page -> (title, module prefixes, introduction)
API_PAGES = {
    "api/shading.md": ("Shading", ("diffshade.shading",), """
Lights and materials are equinox Modules: pytrees whose float fields are differentiable leaves.
Colours are RGB `(*batch, 3)` (a scalar broadcasts to grey), linear and unclamped; directions and
positions are `(*batch, 3)` in eye space (the camera at the origin looking down −z) unless a call
says world space; angles are in degrees. `shade` evaluates OpenGL 2.1's fixed-function lighting
equation at any batch of points `(..., 3)` with normals `(..., 3)`."""),
    "api/geometry.md": ("Geometry", ("diffshade.geometry",), """
Meshes hold `vertices (n, 3)`, `faces (m, 3)` (int32, counter-clockwise = front, outward) and
optional vertex `normals (n, 3)`. Transforms are OpenGL's 4×4 matrices (column vectors,
right-handed eye space), as `gluLookAt`, `gluPerspective`, `glOrtho`, `glFrustum` build them."""),
    "api/raster.md": ("Cameras, scenes and rendering", ("diffshade.raster",), """
A `Scene` bundles geometry (a `Mesh` or a `GBuffer`), lights, a material, a `Camera` and the
static `RenderOptions`. `render(scene)` returns `(H, W, 4)` linear RGBA with row 0 at the top.
Rendering is differentiable with respect to every light and material parameter with coverage
held fixed: silhouettes give no gradient."""),
    "api/iso.md": ("Contours and isosurfaces", ("diffshade.iso",), """
Fields are `(H, W)` (or `(M, N, P)` volumes) of samples; `field[r, c]` sits at `(row, col) =
(r, c)`, row 0 at the top. `marching_squares` and `marching_cubes_static` have static output
shapes (jit, vmap and grad); `find_contours` and `marching_cubes` run on the host with
scikit-image's contracts."""),
    "api/fitting.md": ("Fitting", ("diffshade.fitting",), """
`fit(scene, target, free=lambda s: (...))` fits the selected leaves by bounded
Levenberg-Marquardt (any optimistix solver works); `fit(render_fn, params0, target, free=...)`
takes any traceable render function. Parameter domains are declared on the parameter classes."""),
    "api/files.md": ("Files and images", ("diffshade.io", "diffshade.scene_file"), """
Every writer is atomic: a temporary file in the target folder, then a rename. Images are
`(H, W[, C])` floats in [0, 1] (no gamma). Scene files are TOML (see
[Scene files](../scene-files.md))."""),
}

LINK = re.compile(r"(?<!!)\[([^\]]+)\]\((?!https?://|#)([^)]+)\)")   # links, not images
IMAGE = re.compile(r"!\[([^\]]*)\]\((?!https?://|docs/img/)([^)]+)\)")


def _public_names():
    import diffshade as ds

    out = []
    for name in sorted(dir(ds)):
        if name.startswith("_"):
            continue
        obj = getattr(ds, name)
        if isinstance(obj, types.ModuleType):
            continue
        out.append((name, getattr(obj, "__module__", "") or ""))
    return out


def api_page(path: str) -> str:
    title, prefixes, intro = API_PAGES[path]
    names = [n for n, m in _public_names() if m.startswith(prefixes)]
    lines = [f"# {title}", "", intro.strip(), ""]
    for name in names:
        lines += [f"::: diffshade.{name}", "    options:", "        show_root_heading: true",
                  "        show_root_full_path: false", ""]
    return "\n".join(lines)


def unplaced_names() -> list[str]:
    """Public names that no API page covers (the docs test asserts there are none)."""
    prefixes = tuple(p for _, ps, _ in API_PAGES.values() for p in ps)
    return [n for n, m in _public_names() if not m.startswith(prefixes)]


def front_page() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    # links to files outside docs/ become plain text, and so do images outside docs/img/;
    # images move from docs/img/ to img/
    text = LINK.sub(lambda m: f"{m.group(1)} (`{m.group(2)}`)", text)
    text = IMAGE.sub(lambda m: f"{m.group(1)} (`{m.group(2)}`)", text)
    return text.replace("](docs/img/", "](img/")


def on_files(files, config):
    files.append(File.generated(config, "index.md", content=front_page()))
    for path in API_PAGES:
        files.append(File.generated(config, path, content=api_page(path)))
    return files
