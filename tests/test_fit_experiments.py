"""Quick versions of the well-posed fit experiments (experiments/fit_*.py) recover their truth.

References (none produced by the code under test): the parameters that generated each noise-free
target, known by construction; exact G-buffers of planes computed in closed form (NumPy ray-plane
intersection); exact Cassini-oval points from the curve's polar form; targets rendered by real
OpenGL (Mesa llvmpipe, GLSL and fixed-function); for the spotlight, the interval of cutoffs that
give the same hard-edged image, computed in NumPy from the true cone geometry.

Each experiment writes its JSON and figure into a temporary directory (not results/).
"""

import json
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import fit_attenuation  # noqa: E402
import fit_cassini  # noqa: E402
import fit_opengl_target  # noqa: E402
import fit_real_targets  # noqa: E402
import fit_spotlight  # noqa: E402


def run(module, tmp_path):
    result = module.main(tmp_path / "out", quick=True, results_dir=tmp_path)
    name = module.NAME
    assert (tmp_path / "out" / f"{name}.png").stat().st_size > 0
    on_disk = json.loads((tmp_path / f"{name}.json").read_text())
    assert on_disk["experiment"] == name and on_disk["quick"] is True
    return result


def test_attenuation_recovered_from_a_tilted_plane(tmp_path):
    r = run(fit_attenuation, tmp_path)
    (case,) = [c for c in r["cases"] if c["case"] == "A: kc, kl, kq"]
    lo, hi = case["distance_range"]
    assert hi / lo > 3  # the scene spans depths: the premise of identifiability
    assert case["converged"], case["message"]
    for name in ("kc", "kl", "kq"):
        assert case["errors"][name] <= 1e-4, name


def test_spotlight_continuation_then_hard_edge(tmp_path):
    r = run(fit_spotlight, tmp_path)
    # The hard edge alone cannot move the cutoff (zero gradient almost everywhere) ...
    hard = r["baselines"]["hard edge from the start (softness 0)"]
    assert abs(hard["cutoff"] - r["start"]["cutoff"]) < 1e-9
    # ... continuation brings it inside the interval the pixels cannot resolve further,
    lo, hi = r["indistinguishable_cutoff_interval_deg"]
    polish = r["hard_edge_polish"]
    assert lo <= polish["cutoff"] <= hi
    # and the hard-edge polish then recovers direction and exponent exactly.
    assert polish["hard_edge"]["pixels_differing"] == 0
    assert polish["hard_edge"]["exponent_rel"] <= 1e-4
    assert polish["hard_edge"]["direction_deg"] <= 1e-4
    # Each smooth stage is biased by its band; the bias shrinks with the band.
    errs = [abs(s["errors"]["cutoff_deg"]) for s in r["stages"]]
    assert errs[-1] < errs[0] / 10


def test_cassini_from_exact_contour_points(tmp_path):
    r = run(fit_cassini, tmp_path)
    implicit = [c for c in r["cases"] if c["objective"] == "implicit"]
    assert implicit and all(c["max_error_identifiable"] <= 1e-4 for c in implicit)
    chamfer = [c for c in r["cases"] if c["objective"] == "chamfer"]
    start_err = max(abs(r["start"]["a"] - r["truth"]["a"]) / r["truth"]["a"],
                    abs(r["start"]["b"] - r["truth"]["b"]) / r["truth"]["b"])
    # Through marching squares the fit is biased by O(h^2) crossings, not exact.
    assert chamfer and all(c["max_error_identifiable"] < start_err / 5 for c in chamfer)


def test_opengl_targets_recovered_through_render(tmp_path):
    r = run(fit_opengl_target, tmp_path)
    assert r["gl_available"], f"Mesa llvmpipe is needed here: {r['gl_info']}"
    assert "llvmpipe" in r["renderer"]
    assert len(r["cases"]) == 2
    for case in r["cases"]:
        assert case["converged"], case["message"]
        # GL renders in float32: errors of a few 1e-6 are its rounding, not the fit's.
        assert case["max_rel_error"] <= 1e-4, (case["scene"], case["errors"])


def test_real_targets_are_explained_and_within_their_error_bars(tmp_path):
    r = run(fit_real_targets, tmp_path)
    assert r["clipped_fraction"] > 0.005
    c = r["cases"]
    for name in ("8-bit linear PNG (load_target)", "8-bit sRGB PNG (encoding='srgb')"):
        assert c[name]["explained"] is True, c[name]["message"]
        assert c[name]["max_error_over_stderr"] <= 4.0, name
    assert c["8-bit sRGB PNG read as linear"]["explained"] is False
    assert c["float, noise unknown"]["explained"] is None
    # without censoring the clipped highlight pulls the light far away
    assert (c["8-bit linear PNG as a plain array"]["max_abs_error"]
            > 20 * c["8-bit linear PNG (load_target)"]["max_abs_error"])
