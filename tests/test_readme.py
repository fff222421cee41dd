"""Every python block of README.md runs as written, in order, in one namespace (as a reader
pasting them one after another would), and the tour's fit recovers what it rendered. The
reference pages of the docs site (docs/*.md) continue the tour: each page's blocks run, in order,
after the README's, in a copy of the namespace the README left (so that a page needs the tour
and nothing from another page, and the tour runs once, not once per page). The README stays the
front page: short, and its links resolve on GitHub (the site's links are checked by
`mkdocs build --strict` in tests/test_docs.py)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"\]\((?!https?://|#)([^)\s]+)\)")            # links and images


def python_blocks(text: str) -> list[tuple[int, str]]:
    """(line number, code) of every ```python block."""
    return [(text[:m.start()].count("\n") + 1, m.group(1)) for m in BLOCK.finditer(text)]


def doc_pages_with_blocks() -> list[Path]:
    return [p for p in sorted(DOCS.glob("*.md"))
            if python_blocks(p.read_text(encoding="utf-8"))]


def _run(path: Path, scope: dict) -> None:
    for line, code in python_blocks(path.read_text(encoding="utf-8")):
        # pad so that a traceback's line numbers are the file's
        exec(compile("\n" * (line) + code, str(path.relative_to(ROOT)), "exec"), scope)


def test_the_tour_comes_first_and_the_pages_continue_it():
    blocks = python_blocks(README.read_text(encoding="utf-8"))
    assert blocks and "ds.Scene(" in blocks[0][1] and "ds.fit(start" in blocks[0][1]
    pages = {p.name for p in doc_pages_with_blocks()}
    # the blocks that moved out of the README with their sections
    assert {"rendering.md", "contours-and-isosurfaces.md", "fitting-real-images.md",
            "scale.md"} <= pages


def test_every_python_block_runs_and_the_tour_recovers_the_material(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)            # the tour writes scene.toml, a page target.png
    scope: dict = {}
    _run(README, scope)
    result, true = scope["result"], scope["mat"]
    assert result.converged
    fitted = result.params.material
    assert abs(float(fitted.shininess) / float(true.shininess) - 1) < 1e-4
    assert float(abs(fitted.diffuse - true.diffuse).max()) < 1e-4
    assert (tmp_path / "scene.toml").is_file()
    for page in doc_pages_with_blocks():
        _run(page, dict(scope))


def test_the_readme_is_a_front_page():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 300
    # one results table: a single table with a "ratio" column
    heads = [line for line in text.splitlines() if line.startswith("| ") and "ratio" in line]
    assert len(heads) == 1, heads


def test_the_readme_links_resolve_on_github():
    """Relative links and images name files of the repository (docs/x.md, docs/img/...)."""
    text = README.read_text(encoding="utf-8")
    targets = LINK.findall(text)
    assert any(t.startswith("docs/") and t.endswith(".md") for t in targets)
    missing = [t for t in targets if not (ROOT / t.split("#")[0]).exists()]
    assert missing == []
