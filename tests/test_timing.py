"""The shared timing helpers of benchmarks/ and experiments/."""

import time

import jax.numpy as jnp
import numpy as np
import pytest

from diffshade.timing import (
    first_and_median_ms,
    interleaved_ms,
    interleaved_wall_cpu_ms,
    median_ms,
)


def test_median_ms_measures_the_call_and_accepts_any_result():
    assert median_ms(lambda: time.sleep(0.02), reps=3) >= 20.0
    assert median_ms(lambda: [np.zeros(3), "text", None], reps=2) >= 0.0
    first, med = first_and_median_ms(lambda: jnp.ones(4) * 2, reps=2)
    assert first >= 0.0 and med >= 0.0


def test_interleaved_ms_times_every_function():
    out = interleaved_ms({"slow": lambda: time.sleep(0.02), "fast": lambda: None}, reps=3)
    assert set(out) == {"slow", "fast"}
    assert out["slow"] >= 20.0 > out["fast"]


def test_interleaved_wall_cpu_ms_separates_waiting_from_work():
    # sleeping takes wall time but (almost) no CPU time; a busy loop takes both
    def busy():
        t = time.process_time()
        while time.process_time() - t < 0.02:
            pass

    out = interleaved_wall_cpu_ms({"sleep": lambda: time.sleep(0.02), "busy": busy}, reps=3)
    (sleep_wall, sleep_cpu), (busy_wall, busy_cpu) = out["sleep"], out["busy"]
    assert sleep_wall >= 20.0 and sleep_cpu < 10.0
    assert busy_cpu >= 20.0 and busy_wall >= busy_cpu * 0.9


def test_bad_reps_named():
    with pytest.raises(ValueError, match="reps"):
        median_ms(lambda: None, reps=0)
    with pytest.raises(ValueError, match="reps"):
        interleaved_wall_cpu_ms({"f": lambda: None}, reps=0)
