"""Image output: linear float images to 8-bit, PNG files written atomically (imageio).

Images are (H, W), (H, W, 3) or (H, W, 4) float arrays, row 0 at the top, linear values where 1.0
is full intensity. `to_uint8` clips to [0, 1] and rounds (no gamma: OpenGL without sRGB does the
same when it writes a normalized 8-bit framebuffer).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np
from jaxtyping import ArrayLike

__all__ = ["to_uint8", "save_png", "load_png"]


def to_uint8(image: ArrayLike) -> np.ndarray:
    """Clip `image` (H, W[, C]) to [0, 1] and round to uint8 (same shape); NaN becomes 0."""
    a = np.asarray(image, dtype=np.float64)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"`image` must have shape (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    a = np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)


def save_png(path: str | os.PathLike, image: ArrayLike) -> str:
    """Write `image` (float in [0, 1], or uint8) as a PNG at `path`, atomically (temporary file in
    the same folder, then os.replace). Creates the folder. Returns the path as a string."""
    import imageio.v3 as iio

    a = np.asarray(image)
    data = a if a.dtype == np.uint8 else to_uint8(a)
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=folder)
    os.close(fd)
    try:
        iio.imwrite(tmp, data, extension=".png")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)      # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def load_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG as float64 in [0, 1], shape (H, W[, C])."""
    import imageio.v3 as iio

    return np.asarray(iio.imread(os.fspath(path)), dtype=np.float64) / 255.0
