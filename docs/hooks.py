"""mkdocs hooks: the front page from README.md and one API page per pipeline stage, generated
from everything `diffshade/__init__.py` re-exports (a new public name appears without editing
the docs), and a griffe extension (`ApiSignatures`) that makes the API reference show true
signatures and defaults:

* a docstring entry that documents several parameters at once (`width, height: image size`) is
  split into one entry per parameter, each with the description, so that each gets its own type
  and default (a grouped entry matches no parameter, and mkdocstrings marked it "required");
* an equinox Module (or other dataclass) without a hand-written `__init__` gets the `__init__`
  that the dataclass machinery generates at run time, with the source's annotations and
  defaults (griffe reads source statically and saw none: `BoundedLevenbergMarquardt` showed no
  signature).

`python docs/hooks.py --execute-notebooks` executes the notebooks and stores their outputs
(figures included) in them; the docs build (`execute: false`) shows the stored outputs, and
tests/test_docs.py checks that they are current (a hash of the code cells).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import json
import re
import sys
import types
from pathlib import Path

import griffe
from mkdocs.plugins import event_priority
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
Rendering is differentiable with respect to every light and material parameter; with
`antialias=True` the silhouette and occlusion edges are blended and carry gradients to the
vertices, poses (`Transform`) and camera too (without it coverage is piecewise constant)."""),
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


def _site_link(m: re.Match) -> str:
    """A README link in the site: `docs/x.md#a` (GitHub's path) becomes `x.md#a` (the site's
    pages live in docs/); a link to any other file of the repository becomes plain text."""
    label, target = m.group(1), m.group(2)
    if target.startswith("docs/"):
        return f"[{label}]({target.removeprefix('docs/')})"
    return f"{label} (`{target}`)"


def front_page() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    # links into docs/ become links between pages; links to other files of the repository
    # become plain text, and so do images outside docs/img/; images move from docs/img/ to img/
    text = LINK.sub(_site_link, text)
    text = IMAGE.sub(lambda m: f"{m.group(1)} (`{m.group(2)}`)", text)
    return text.replace("](docs/img/", "](img/")


def on_files(files, config):
    files.append(File.generated(config, "index.md", content=front_page()))
    for path in API_PAGES:
        files.append(File.generated(config, path, content=api_page(path)))
    return files


# ----------------------------------------------------------------------------------------------
# True signatures and defaults in the API reference

_ARGS_SECTION = re.compile(r"^(\s*)(Args|Arguments|Parameters|Params|Keyword Args|"
                           r"Keyword Arguments|Other Parameters):\s*$")
_GROUPED = re.compile(r"^(\s+)(\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)+)(\s*\([^)]*\))?:(.*)$")


def split_grouped_args(text: str) -> str:
    """One Args entry per parameter: `a, b: text` (with its continuation lines) becomes
    `a: text` and `b: text`. Only Args-like sections change; other text is kept as it is."""
    lines = text.splitlines()
    out, i = [], 0
    while i < len(lines):
        line = lines[i]
        out.append(line)
        i += 1
        head = _ARGS_SECTION.match(line)
        if not head:
            continue
        outer = len(head.group(1))
        entry = None                                  # the indentation of the section's entries
        while i < len(lines):
            line = lines[i]
            indent = len(line) - len(line.lstrip())
            if line.strip() and indent <= outer:      # the section ended
                break
            if line.strip() and entry is None:
                entry = indent
            m = _GROUPED.match(line) if line.strip() and indent == entry else None
            if m is None:
                out.append(line)
                i += 1
                continue
            body = [m.group(4)]
            i += 1
            while i < len(lines) and (not lines[i].strip()
                                      or len(lines[i]) - len(lines[i].lstrip()) > entry):
                body.append(lines[i])
                i += 1
            while len(body) > 1 and not body[-1].strip():   # blank lines stay between entries
                body.pop()
                i -= 1
            for name in re.split(r"\s*,\s*", m.group(2)):
                out.append(f"{m.group(1)}{name}{m.group(3) or ''}:{body[0]}")
                out.extend(body[1:])
    return "\n".join(out) + ("\n" if text.endswith("\n") else "")


def _runtime(obj: griffe.Object):
    """The live Python object behind a griffe object of the package (None if not importable)."""
    try:
        value = importlib.import_module(obj.module.path)
    except Exception:
        return None
    for part in obj.path[len(obj.module.path):].strip(".").split("."):
        if part:
            value = getattr(value, part, None)
    return value


def _field_default(attr: griffe.Attribute | None, field: dataclasses.Field):
    """The source expression of a dataclass field's default (`x: int = 3`, `eqx.field(default=3)`,
    `field(default_factory=list)`), or its run-time value's repr."""
    value = None if attr is None else attr.value
    if isinstance(value, griffe.ExprCall) and str(value.function).split(".")[-1] == "field":
        args = {a.name: a.value for a in value.arguments if hasattr(a, "name")}
        if "default" in args:
            return args["default"]
        if "default_factory" in args:
            return f"{args['default_factory']}()"
        value = None
    if value is not None:
        return value
    if field.default is not dataclasses.MISSING:
        return repr(field.default)
    if field.default_factory is not dataclasses.MISSING:
        return f"{getattr(field.default_factory, '__name__', 'factory')}()"
    return None


def _dataclass_init(cls: griffe.Class) -> griffe.Function | None:
    """The generated `__init__` of a dataclass (equinox Modules are dataclasses) that has none in
    its source, as griffe would read it from the source: parameters in the run-time order, with
    the source's annotations and default expressions."""
    rt = _runtime(cls)
    if not (isinstance(rt, type) and dataclasses.is_dataclass(rt)):
        return None
    try:
        sig = inspect.signature(rt)
    except (TypeError, ValueError):
        return None
    fields = {f.name: f for f in dataclasses.fields(rt)}
    params = [griffe.Parameter("self", kind=griffe.ParameterKind.positional_or_keyword)]
    for name, p in sig.parameters.items():
        attr = None
        for owner in [cls, *_griffe_bases(cls)]:
            member = owner.members.get(name)
            if isinstance(member, griffe.Attribute):
                attr = member
                break
        field = fields.get(name)
        if field is not None:
            default = _field_default(attr, field)
        else:
            default = None if p.default is p.empty else repr(p.default)
        params.append(griffe.Parameter(name, annotation=None if attr is None else attr.annotation,
                                       kind=_KINDS[p.kind], default=default))
    return griffe.Function("__init__", lineno=0, endlineno=0, parent=cls,
                           parameters=griffe.Parameters(*params), returns="None")


_KINDS = {inspect.Parameter.POSITIONAL_ONLY: griffe.ParameterKind.positional_only,
          inspect.Parameter.POSITIONAL_OR_KEYWORD: griffe.ParameterKind.positional_or_keyword,
          inspect.Parameter.VAR_POSITIONAL: griffe.ParameterKind.var_positional,
          inspect.Parameter.KEYWORD_ONLY: griffe.ParameterKind.keyword_only,
          inspect.Parameter.VAR_KEYWORD: griffe.ParameterKind.var_keyword}


def _griffe_bases(cls: griffe.Class) -> list:
    try:
        return list(cls.mro())
    except Exception:                     # a base outside the loaded packages
        return []


def _walk(obj: griffe.Object):
    yield obj
    for member in obj.members.values():
        if not member.is_alias and (member.is_module or member.is_class or member.is_function):
            yield from _walk(member)


class ApiSignatures(griffe.Extension):
    """Griffe extension registered by `on_config`: grouped Args entries split, dataclass
    `__init__`s recreated (see the module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        if pkg.name != "diffshade":
            return
        for obj in _walk(pkg):
            if obj.docstring is not None:
                obj.docstring.value = split_grouped_args(obj.docstring.value)
            if obj.is_class and "__init__" not in obj.members:
                init = _dataclass_init(obj)
                if init is not None:
                    obj.set_member("__init__", init)


@event_priority(100)                      # before mkdocstrings reads its handler options
def on_config(config):
    python = config.plugins["mkdocstrings"].config.handlers.setdefault("python", {})
    options = python.setdefault("options", {})
    ext = f"{Path(__file__).resolve()}:ApiSignatures"
    if ext not in options.setdefault("extensions", []):
        options["extensions"].append(ext)
    return config


# ----------------------------------------------------------------------------------------------
# Notebook outputs, stored: the docs build shows them without executing anything

NOTEBOOKS = ROOT / "notebooks"
EXECUTE_COMMAND = ".venv/bin/python docs/hooks.py --execute-notebooks"


def code_hash(nb) -> str:
    """sha256 of a notebook's code cells (their sources, in order): what its outputs came from."""
    sources = [c["source"] if isinstance(c["source"], str) else "".join(c["source"])
               for c in nb["cells"] if c["cell_type"] == "code"]       # a file stores lines
    return hashlib.sha256(json.dumps(sources, ensure_ascii=False).encode()).hexdigest()


def stored_hash(nb) -> str | None:
    """The code hash recorded when the outputs were stored (None: never executed by us)."""
    return nb.get("metadata", {}).get("diffshade", {}).get("outputs_of_code_sha256")


def execute_notebook(path: Path, timeout: int = 1200) -> None:
    """Execute `path` in a fresh kernel (its folder as the working folder, matplotlib's inline
    backend) and store its outputs and their code hash in it, atomically. An error in a cell
    raises (nothing is written)."""
    import os

    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    os.environ.pop("MPLBACKEND", None)     # the kernel's inline backend draws the figures
    NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                   store_widget_state=True,
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    _widgets_as_their_outputs(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.metadata.pop("execution", None)
    nb.metadata.setdefault("diffshade", {})["outputs_of_code_sha256"] = code_hash(nb)
    tmp = path.with_name(f".{path.name}.tmp")
    nbformat.write(nb, tmp)
    tmp.replace(path)


def _widgets_as_their_outputs(nb) -> None:
    """A static page cannot run a widget: each widget view in the outputs becomes what its
    Output widgets drew at the initial values (`interact`'s figure), and the widget state is
    dropped."""
    state = nb.metadata.pop("widgets", {}).get("application/vnd.jupyter.widget-state+json", {})
    models = state.get("state", {})

    def drawn(model_id, seen):
        if model_id in seen or model_id not in models:
            return []
        seen.add(model_id)
        model = models[model_id]["state"]
        outs = list(model.get("outputs", []))
        for child in model.get("children", []):
            outs += drawn(str(child).removeprefix("IPY_MODEL_"), seen)
        return outs

    import nbformat

    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        outputs = []
        for out in cell.outputs:
            view = out.get("data", {}).get("application/vnd.jupyter.widget-view+json")
            if view is None:
                outputs.append(out)
            else:
                outputs += [nbformat.from_dict(o) for o in drawn(view.get("model_id"), set())]
        cell.outputs = outputs


def main(argv: list[str]) -> int:
    if not argv or argv[0] != "--execute-notebooks":
        print(f"usage: {EXECUTE_COMMAND} [notebooks/NAME.ipynb ...]\n"
              "executes the notebooks (all by default) and stores their outputs in them, for "
              "the docs site", file=sys.stderr)
        return 2
    import time

    paths = [Path(a) for a in argv[1:]] or sorted(NOTEBOOKS.glob("*.ipynb"))
    for path in paths:
        t0 = time.perf_counter()
        execute_notebook(path.resolve())
        print(f"{path}: executed and stored in {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
