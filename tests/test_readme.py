"""Every python block of README.md runs as written, in order, in one namespace (as a reader
pasting them one after another would), and the tour's fit recovers what it rendered."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```", re.S | re.M)


def python_blocks(text: str) -> list[tuple[int, str]]:
    """(line number, code) of every ```python block."""
    return [(text[:m.start()].count("\n") + 1, m.group(1)) for m in BLOCK.finditer(text)]


def test_there_are_blocks_beyond_the_tour():
    blocks = python_blocks(README.read_text(encoding="utf-8"))
    assert len(blocks) >= 2
    assert "ds.Scene(" in blocks[0][1] and "ds.fit(start" in blocks[0][1]


def test_every_python_block_runs_and_the_tour_recovers_the_material(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                       # the tour writes scene.toml
    scope: dict = {}
    for line, code in python_blocks(README.read_text(encoding="utf-8")):
        # pad so that a traceback's line numbers are README.md's
        exec(compile("\n" * line + code, "README.md", "exec"), scope)
    result, true = scope["result"], scope["mat"]
    assert result.converged
    fitted = result.params.material
    assert abs(float(fitted.shininess) / float(true.shininess) - 1) < 1e-4
    assert float(abs(fitted.diffuse - true.diffuse).max()) < 1e-4
    assert (tmp_path / "scene.toml").is_file()
