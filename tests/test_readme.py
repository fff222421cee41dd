"""The README's API tour runs as written, and its fit recovers the parameters it rendered."""

from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_api_tour_runs_and_recovers_the_material():
    text = README.read_text()
    start = text.index("```python", text.index("## A tour of the API")) + len("```python")
    code = text[start:text.index("```", start)]
    scope: dict = {}
    exec(compile(code, "README.md (API tour)", "exec"), scope)
    result = scope["result"]
    assert result.converged
    fitted, true = scope["result"].params[1], scope["mat"]
    assert abs(float(fitted.shininess) / float(true.shininess) - 1) < 1e-4
    assert float(abs(fitted.diffuse - true.diffuse).max()) < 1e-4
