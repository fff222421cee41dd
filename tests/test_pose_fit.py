"""Pose fits from real OpenGL images: the Utah teapot's translation and rotation from its edges.

Reference: Mesa's llvmpipe (`diffshade.reference`, GLSL per-fragment Blinn-Phong) draws the
teapot posed in NumPy with SciPy's rotation (not with diffshade's Transform); the fit starts
10% of the teapot's size and 10 degrees away (experiments/fit_pose.py's start, seed 0) and must
come back to the truth of the target's own pose.
"""

from __future__ import annotations

import pathlib
import sys
import warnings

import jax.numpy as jnp
import pytest

import diffshade as ds

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "tests"))

import fit_pose as F  # noqa: E402

import gl_reference as glr  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _gl():
    glr.require_gl()


def test_silhouette_only_pose_fit_recovers_translation_and_rotation():
    # white on black: only the edges carry the pose (issue: at 128^2, within 5e-3 units and 1
    # degree; at 64^2 the float64 fit reaches 5e-4 / 0.16 degrees but then creeps along the
    # floor of the aliased target's misfit past 60 steps)
    n = 128
    target = F.mesa_target(F.TRUE_POSE, n, F.MATERIALS["silhouette"])
    start = F.scene(F.start_pose(0), n, F.MATERIALS["silhouette"], True)
    assert F.pose_errors(start.objects[0].transform)[1] > 9.9
    result = ds.fit(start, jnp.asarray(target), free=F.FREE, max_steps=60, progress=False,
                    uncertainty=False)
    dt, dr = F.pose_errors(result.params.objects[0].transform)
    assert result.steps <= 60
    assert dt <= 5e-3 and dr <= 1.0, (dt, dr)


def test_the_same_fit_without_antialias_does_not_move():
    # the aliased image is piecewise constant in the pose: no gradient, the fit stays put
    n = 24
    target = F.mesa_target(F.TRUE_POSE, n, F.MATERIALS["silhouette"])
    start = F.scene(F.start_pose(0), n, F.MATERIALS["silhouette"], False)
    result = ds.fit(start, jnp.asarray(target), free=F.FREE, max_steps=5, progress=False,
                    uncertainty=False)
    assert F.pose_errors(result.params.objects[0].transform) == pytest.approx(
        F.pose_errors(start.objects[0].transform), abs=1e-9)


def test_shaded_pose_fit_coarse_to_fine_recovers_translation_and_rotation():
    # per-fragment Blinn-Phong, translation and rotation from 10% / 10 degrees: the plain fit
    # ends in another minimum (12.3 degrees off at 128^2); matching blurred images first
    # (4, 2, 1 px) brings it back (the issue, at its 128^2: 5e-3 units, 0.5 degrees, at most
    # 60 steps in all; at 64^2 the aliased target's pixels, twice as large, leave 8e-3 units)
    n = 128
    target = F.mesa_target(F.TRUE_POSE, n, F.MATERIALS["shaded"])
    start = F.scene(F.start_pose(0), n, F.MATERIALS["shaded"], True)
    with warnings.catch_warnings():
        # the last stage may end at its 15-step limit (reported, not raised) within the bounds
        warnings.simplefilter("ignore", RuntimeWarning)
        result = ds.fit(start, jnp.asarray(target), free=F.FREE, max_steps=15, progress=False,
                        uncertainty=False, coarse_to_fine=(4, 2, 1))
    dt, dr = F.pose_errors(result.params.objects[0].transform)
    assert result.steps <= 60 and result.message.startswith("coarse to fine")
    assert len(result.history) == result.steps
    assert dt <= 5e-3 and dr <= 0.5, (dt, dr)
