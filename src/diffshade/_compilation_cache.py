"""JAX's persistent compilation cache, on by default in a per-user folder.

Compiling the rasterizer and the shaders takes seconds on a CPU; every new Python process would
pay it again. diffshade therefore points JAX's persistent compilation cache at a folder of the
current user, before its first compilation (at `import diffshade` when JAX is already imported,
else when the first of its subpackages is, i.e. when any `diffshade` name is first used),

    $XDG_CACHE_HOME/diffshade/jax      (~/.cache/diffshade/jax when XDG_CACHE_HOME is unset)

and lowers JAX's thresholds (minimum compile time, minimum entry size) to zero, so that small
programs are stored too: a later process loads the executables instead of compiling them.

Switches:

* `DIFFSHADE_COMPILATION_CACHE=0` (or `false`, `no`, `off`) in the environment before
  `import diffshade`: leave JAX's configuration alone (no persistent cache unless the user set
  one). A value that is not a switch word is taken as the cache folder.
* `diffshade.compilation_cache.disable()` / `diffshade.compilation_cache.enable(path)` at run
  time (before the first compilation for the setting to apply to everything);
  `diffshade.compilation_cache.cache_dir()` tells the folder in use.
* A cache folder the user configured already (`jax.config.update("jax_compilation_cache_dir",
  ...)` or `JAX_COMPILATION_CACHE_DIR`) is respected: diffshade then changes nothing, neither the
  folder nor the thresholds.

JAX's cache still traces and lowers every program before it can look it up, which costs more than
loading the executable. The programs of `render` (the rasterizer's counting pass and raster
program, the shading's vertex and fragment stages) therefore also keep their serialized
executables in `<cache folder>/diffshade-executables`, keyed by the arguments' shapes, dtypes
and tree structure, the static options, the jax/jaxlib versions, the backend and the source of
every diffshade module, and call them without tracing in a later process (only in diffshade's own
folder, and only for concrete arguments: under jit, grad or vmap the programs are traced as
usual). A program whose executable file is missing (a first run, or any change to diffshade's
source) is compiled past JAX's cache, whose executables cannot be serialized again, so that the
file is written and later processes load it.

Entries are keyed by JAX on the program, the compile options, the backend and the jax/jaxlib
versions, so a cached executable computes exactly what a freshly compiled one does. The folder is
created private to the user (mode 0700): a compilation cache is trusted code.
"""

from __future__ import annotations

import os
import pathlib

import jax

__all__ = ["ENV_VAR", "default_cache_dir", "enable", "disable", "cache_dir", "executable_dir"]

ENV_VAR = "DIFFSHADE_COMPILATION_CACHE"
_OFF = ("0", "false", "no", "off")
_ON = ("", "1", "true", "yes", "on")
_THRESHOLD_ENV = ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                  "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES")

_owned: str | None = None          # the folder diffshade configured, None when it did not


def default_cache_dir() -> pathlib.Path:
    """`$XDG_CACHE_HOME/diffshade/jax`, or `~/.cache/diffshade/jax`."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    root = pathlib.Path(base) if base else pathlib.Path.home() / ".cache"
    return root / "diffshade" / "jax"


def cache_dir() -> str | None:
    """The persistent cache folder JAX uses now (diffshade's or the user's), or None."""
    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir or None


def _reset_jax_cache() -> None:
    from jax.experimental.compilation_cache import compilation_cache as cc

    cc.reset_cache()


def enable(path: str | os.PathLike | None = None) -> str | None:
    """Store compiled programs in `path` (default: `default_cache_dir()`); returns the folder,
    or None when it cannot be created. Also stores programs of any compile time and size."""
    global _owned
    folder = pathlib.Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK | os.X_OK):
        return None
    folder = str(folder)
    if jax.config.jax_compilation_cache_dir != folder:
        if jax.config.jax_compilation_cache_dir:
            _reset_jax_cache()         # re-read the folder at the next compilation
        jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_enable_compilation_cache", True)
    if not any(os.environ.get(name) for name in _THRESHOLD_ENV):
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _owned = folder
    return folder


def executable_dir() -> pathlib.Path | None:
    """diffshade's folder of serialized executables (inside the cache folder it configured), or
    None when diffshade does not own the cache in use (switched off, or the user's folder)."""
    if _owned is None or cache_dir() != _owned:
        return None
    return pathlib.Path(_owned) / "diffshade-executables"


def disable() -> None:
    """Stop using the folder that diffshade configured (a user's own folder stays)."""
    global _owned
    if _owned is not None and jax.config.jax_compilation_cache_dir == _owned:
        jax.config.update("jax_compilation_cache_dir", None)
        _reset_jax_cache()
    _owned = None


def configure_from_environment() -> str | None:
    """What `import diffshade` does: enable the default cache unless switched off or the user
    configured one. Returns the folder in use, or None. Never raises."""
    value = os.environ.get(ENV_VAR, "").strip()
    if value.lower() in _OFF:
        return None
    try:
        if jax.config.jax_compilation_cache_dir:          # the user's own choice
            return cache_dir()
        return enable(None if value.lower() in _ON else value)
    except Exception:         # a cache is an optimization: never break the import
        return None


configure_from_environment()
