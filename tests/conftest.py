"""Test configuration: float64 on (gradient checks need it), hypothesis profiles."""

import os
import pathlib

# One compilation-cache folder per test worker: JAX writes cache entries in place, so two
# workers compiling the same program at once could read each other's half-written entry.
if "DIFFSHADE_COMPILATION_CACHE" not in os.environ:
    _base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(pathlib.Path.home() / ".cache")
    _worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    os.environ["DIFFSHADE_COMPILATION_CACHE"] = str(
        pathlib.Path(_base) / "diffshade" / "jax-tests" / _worker)

import jax  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

jax.config.update("jax_enable_x64", True)

settings.register_profile(
    "default",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=bool(os.environ.get("CI")),
    print_blob=True,
)
settings.load_profile("default")
