"""The documentation site builds with `mkdocs build --strict` (a broken reference, a missing
object or a page outside the nav fails), and every public name of `diffshade` is documented."""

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


def test_every_public_name_has_an_api_page():
    _mkdocs()                                         # docs/hooks.py imports mkdocs
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import hooks
    finally:
        sys.path.pop(0)
    assert hooks.unplaced_names() == []


def test_mkdocs_build_strict(tmp_path):
    exe = _mkdocs()
    site = tmp_path / "site"
    p = subprocess.run([exe, "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600,
                       env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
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
