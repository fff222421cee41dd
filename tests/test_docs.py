"""The documentation site builds with `mkdocs build --strict` (a broken reference, a missing
object or a page outside the nav fails), every public name of `diffshade` is documented, the
API reference shows true signatures and defaults, and the notebook pages show their figures
(stored in the notebooks by `docs/hooks.py --execute-notebooks`, checked current here).

The site is built once per test session (`site` fixture, about 20 s) and shared by the tests
that read it."""

import html
import inspect
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mkdocs():
    exe = shutil.which("mkdocs", path=os.path.dirname(sys.executable)) or shutil.which("mkdocs")
    if exe is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("mkdocs is not installed (pip install -e '.[docs]'); required under CI")
        pytest.skip("mkdocs is not installed (pip install -e '.[docs]')")
    return exe


def _hooks():
    _mkdocs()                                         # docs/hooks.py imports mkdocs
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import hooks
    finally:
        sys.path.pop(0)
    return hooks


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site, built once with `mkdocs build --strict`."""
    exe = _mkdocs()
    site = tmp_path_factory.mktemp("docs") / "site"
    p = subprocess.run([exe, "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600,
                       env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    return site


def test_every_public_name_has_an_api_page():
    assert _hooks().unplaced_names() == []


def test_mkdocs_build_strict(site):
    import diffshade as ds

    documented = set()
    for page in (site / "api").glob("*/index.html"):
        documented |= set(re.findall(r'id="diffshade\.([A-Za-z_][A-Za-z0-9_]*)"',
                                     page.read_text(encoding="utf-8")))
    public = {n for n in dir(ds) if not n.startswith("_")
              and not isinstance(getattr(ds, n), type(ds))}
    assert public - documented == set()
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert (site / "notebooks" / nb.stem / "index.html").is_file(), nb.name
    index = (site / "index.html").read_text(encoding="utf-8")
    assert "A tour of the API" in index and 'src="img/' in index
    # the README's links into docs/ (GitHub paths) are links between the site's pages
    for page in ("conventions", "benchmarks", "skimage-compatibility"):
        assert f'href="{page}/' in index, page
        assert (site / page / "index.html").is_file(), page
    assert 'href="docs/' not in index


# ----------------------------------------------------------------------------------------------
# The API reference: true signatures and defaults

_HEADING = re.compile(r'<h[1-6] id="(diffshade\.[A-Za-z0-9_.]+)"')
_PARAMETERS = re.compile(r'<span class="doc-section-title">Parameters:</span></p>\s*<table>'
                         r"(.*?)</table>", re.S)
_ROW = re.compile(r'<tr class="doc-section-item">(.*?)</tr>', re.S)
_CELL = re.compile(r"<td>(.*?)</td>", re.S)


def _text(fragment: str) -> str:
    return html.unescape(re.sub(r"<[^>]+>", "", fragment)).strip()


def _sections(page: Path):
    """(object path, its HTML up to the next object's heading) for every documented object."""
    text = page.read_text(encoding="utf-8")
    heads = [(m.start(), m.group(1)) for m in _HEADING.finditer(text)]
    for k, (start, name) in enumerate(heads):
        yield name, text[start:heads[k + 1][0] if k + 1 < len(heads) else len(text)]


def _live(path: str):
    """The object behind a heading id such as `diffshade.Camera.look_at` (None if none)."""
    if path.startswith("diffshade.scene_file."):
        import diffshade.scene_file as obj

        parts = path.split(".")[2:]
    else:
        import diffshade as obj

        parts = path.split(".")[1:]
    for part in parts:
        obj = getattr(obj, part, None)
    return obj


def _api_pages(site):
    return sorted((site / "api").glob("*/index.html")) + [site / "scene-files" / "index.html",
                                                          site / "plot" / "index.html"]


def test_api_pages_mark_no_parameter_with_a_default_as_required(site):
    """Each row of a Parameters table names one parameter of the object's signature, and a
    parameter with a default is not marked "required" (a grouped "width, height" entry was:
    it matches no parameter, so its default was never found)."""
    problems, rows = [], 0
    for page in _api_pages(site):
        for name, section in _sections(page):
            obj = _live(name)
            try:
                sig = inspect.signature(obj)
            except (TypeError, ValueError):
                continue
            var_kw = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
            for table in _PARAMETERS.findall(section):
                for row in _ROW.findall(table):
                    cells = [_text(c) for c in _CELL.findall(row)]
                    pname, default = cells[0], cells[-1]
                    rows += 1
                    p = sig.parameters.get(pname.lstrip("*"))
                    if p is None and not var_kw:
                        problems.append(f"{name}: {pname!r} is not a parameter of {sig}")
                    elif p is None and default == "required":
                        problems.append(f"{name}: {pname!r} (a keyword of **kwargs) is marked "
                                        f"required")
                    elif p is not None and default == "required" and p.default is not p.empty:
                        problems.append(f"{name}: {pname!r} is marked required, its default "
                                        f"is {p.default!r}")
    assert rows > 100                                 # the tables were found and read
    assert problems == [], "\n".join(problems)


def test_api_pages_show_dataclass_signatures(site):
    """Equinox Modules without a written __init__ (BoundedLevenbergMarquardt, FitResult, ...)
    show the signature their dataclass __init__ has, with its defaults."""
    import dataclasses

    def signature(section):                            # between the heading and the text
        head = section.split('class="doc doc-contents', 1)[0]
        return _text(head) if 'class="doc-signature' in head else None

    missing = [name for page in _api_pages(site) for name, section in _sections(page)
               if isinstance(_live(name), type) and dataclasses.is_dataclass(_live(name))
               and signature(section) is None]
    assert missing == []
    fitting = dict(_sections(site / "api" / "fitting" / "index.html"))
    sig = signature(fitting["diffshade.BoundedLevenbergMarquardt"])
    for part in ("rtol: float", "atol: float", "norm: Callable = optx.max_norm",
                 "lambda0: float = 1.0", 'jacobian: str = "auto"',
                 'linear_solver: str = "cholesky"', "cg_max_steps: int | None = None"):
        assert part in sig, (part, sig)


def test_grouped_args_entries_are_split():
    hooks = _hooks()
    doc = ("Summary.\n\nArgs:\n    eye, target, up: points: finite,\n        not equal.\n"
           "    fov_y: degrees.\n\n    width, height (int): size.\n\nReturns:\n"
           "    a, b: left alone.\n")
    assert hooks.split_grouped_args(doc) == (
        "Summary.\n\nArgs:\n    eye: points: finite,\n        not equal.\n"
        "    target: points: finite,\n        not equal.\n    up: points: finite,\n"
        "        not equal.\n    fov_y: degrees.\n\n    width (int): size.\n"
        "    height (int): size.\n\nReturns:\n    a, b: left alone.\n")


# ----------------------------------------------------------------------------------------------
# Notebook pages with their figures

def _notebooks():
    return sorted((ROOT / "notebooks").glob("*.ipynb"))


def _images(nb: dict) -> int:
    return sum("image/png" in out.get("data", {}) for cell in nb["cells"]
               if cell["cell_type"] == "code" for out in cell.get("outputs", []))


def test_stored_notebook_outputs_are_current():
    """The docs build shows the outputs stored in the notebooks (executing five notebooks at
    build time would cost minutes); they must come from the notebooks' current code."""
    hooks = _hooks()
    stale = []
    for path in _notebooks():
        nb = json.loads(path.read_text(encoding="utf-8"))
        if hooks.stored_hash(nb) != hooks.code_hash(nb):
            stale.append(path.name)
            continue
        errors = [out for cell in nb["cells"] if cell["cell_type"] == "code"
                  for out in cell.get("outputs", []) if out.get("output_type") == "error"]
        assert errors == [], path.name
        for cell in nb["cells"]:                      # every figure a cell shows is stored
            if cell["cell_type"] == "code" and re.search(r"^plt\.show\(\)", "".join(
                    cell["source"]), re.M):
                assert any("image/png" in out.get("data", {}) for out in cell["outputs"]), (
                    path.name, "".join(cell["source"])[:200])
    assert stale == [], (f"the stored outputs of {stale} are not those of their current code: "
                         f"run `{hooks.EXECUTE_COMMAND}` and commit the notebooks")


def test_built_notebook_pages_contain_their_images(site):
    for path in _notebooks():
        nb = json.loads(path.read_text(encoding="utf-8"))
        page = (site / "notebooks" / path.stem / "index.html").read_text(encoding="utf-8")
        shown = len(re.findall(r'<img[^>]+src="data:image/png;base64,', page))
        assert _images(nb) > 0, path.name
        assert shown >= _images(nb), (path.name, shown, _images(nb))
