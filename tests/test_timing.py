"""The shared timing helpers of benchmarks/ and experiments/."""

import time

import jax.numpy as jnp
import numpy as np
import pytest

from diffshade.timing import first_and_median_ms, interleaved_ms, median_ms


def test_median_ms_measures_the_call_and_accepts_any_result():
    assert median_ms(lambda: time.sleep(0.02), reps=3) >= 20.0
    assert median_ms(lambda: [np.zeros(3), "text", None], reps=2) >= 0.0
    first, med = first_and_median_ms(lambda: jnp.ones(4) * 2, reps=2)
    assert first >= 0.0 and med >= 0.0


def test_interleaved_ms_times_every_function():
    out = interleaved_ms({"slow": lambda: time.sleep(0.02), "fast": lambda: None}, reps=3)
    assert set(out) == {"slow", "fast"}
    assert out["slow"] >= 20.0 > out["fast"]


def test_bad_reps_named():
    with pytest.raises(ValueError, match="reps"):
        median_ms(lambda: None, reps=0)
