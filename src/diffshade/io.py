"""Output that is never left half-written: PNG images (imageio), JSON results, matplotlib figures.

Every writer creates the folder, writes a hidden temporary file beside the target
(`.<name>.tmp-<pid>-<random>`) and renames it into place (`os.replace`), so an interrupted run
leaves either the old file or the new one; a temporary file left by a killed writer is removed
by the next write to that folder (`sweep_temporary`).

Images are (H, W), (H, W, 3) or (H, W, 4) float arrays, row 0 at the top, linear values where 1.0
is full intensity. `to_uint8` clips to [0, 1] and rounds (no gamma: OpenGL without sRGB does the
same when it writes a normalized 8-bit framebuffer).
"""

from __future__ import annotations

import json
import os
import re
import tempfile

import numpy as np
from jaxtyping import ArrayLike

__all__ = ["to_uint8", "save_png", "load_png", "save_json", "save_figure", "save_text",
           "save_npy", "save_mesh", "load_field"]


_TMP = re.compile(r"^\..+\.tmp-(\d+)-[A-Za-z0-9_]+(\.[A-Za-z0-9]+)?$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True                     # someone else's live process
    return True


def sweep_temporary(folder: str | os.PathLike) -> list[str]:
    """Remove the temporary files that writers killed mid-write left in `folder`
    (`.<name>.tmp-<pid>-<random>` whose process is gone); returns their paths. A live writer's
    file is left alone."""
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _TMP.match(name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            path = os.path.join(folder, name)
            try:
                os.remove(path)
                removed.append(path)
            except OSError:
                pass
    return removed


def _atomic(path: str | os.PathLike, write, suffix: str) -> str:
    """Call `write(tmp_path)`, then rename the temporary file to `path` (same folder).

    The temporary file is hidden, `.<name>.tmp-<pid>-<random><suffix>`; the ones that writers
    killed before their rename left behind are swept first."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    sweep_temporary(folder)
    fd, tmp = tempfile.mkstemp(suffix=suffix, dir=folder,
                               prefix=f".{os.path.basename(path)}.tmp-{os.getpid()}-")
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)      # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def save_json(path: str | os.PathLike, obj, *, indent: int = 2) -> str:
    """Write `obj` as JSON (NumPy/JAX scalars and arrays converted), atomically."""

    def default(x):
        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()

    def write(tmp):
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=indent, default=default)
            fh.write("\n")

    return _atomic(path, write, ".json")


def save_text(path: str | os.PathLike, text: str) -> str:
    """Write a text file (UTF-8) atomically; returns the path."""

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)

    return _atomic(path, write, os.path.splitext(os.fspath(path))[1] or ".txt")


def save_npy(path: str | os.PathLike, array: ArrayLike) -> str:
    """Write a NumPy array as .npy atomically; returns the path."""

    def write(tmp):
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array))

    return _atomic(path, write, ".npy")


def save_mesh(path: str | os.PathLike, vertices: ArrayLike, faces: ArrayLike,
              normals: ArrayLike | None = None) -> str:
    """Write a triangle mesh (n, 3) vertices, (m, 3) faces [, (n, 3) vertex normals] through
    trimesh, atomically; the format follows the extension (.ply, .obj, .stl, .off, ...)."""
    try:
        import trimesh
    except ImportError as err:
        raise ImportError('save_mesh needs the optional package `trimesh`: install it with '
                          '`pip install "diffshade[mesh]"`') from err
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if not ext:
        raise ValueError(f"`path` {os.fspath(path)!r} needs an extension naming the mesh format "
                         f"(.ply, .obj, .stl, ...)")
    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, np.float64),
                           faces=np.asarray(faces, np.int64),
                           vertex_normals=None if normals is None else np.asarray(normals,
                                                                                  np.float64),
                           process=False)

    def write(tmp):
        mesh.export(tmp, file_type=ext[1:])

    return _atomic(path, write, ext)


def load_field(path: str | os.PathLike, *, key: str | None = None) -> np.ndarray:
    """Read a scalar field: .npy, .npz (the array `key`, or the only / first array) or an image
    (PNG, JPEG, ...: converted to grey by averaging RGB, in [0, 1]). Returns float64 (H, W) or
    (D, H, W).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file cannot be read, or `key` is not in the .npz file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path!r}")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".npy":
            a = np.load(path, allow_pickle=False)
        elif ext == ".npz":
            with np.load(path, allow_pickle=False) as z:
                names = list(z.files)
                if key is not None:
                    if key not in names:
                        raise ValueError(f"{path!r} has no array {key!r} (arrays: "
                                         f"{', '.join(names)})")
                    a = z[key]
                elif not names:
                    raise ValueError(f"{path!r} holds no arrays")
                else:
                    a = z[names[0]]
        else:
            a = _read_image(path)
            scale = 255.0 if a.dtype == np.uint8 else (65535.0 if a.dtype == np.uint16 else 1.0)
            a = a.astype(np.float64) / scale
            if a.ndim == 3:
                a = a[..., :3].mean(-1)
    except ValueError:
        raise
    except Exception as err:
        raise ValueError(f"cannot read {path!r} as an array or image: {err}") from None
    a = np.asarray(a)
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise ValueError(f"{path!r} does not hold numbers (dtype {a.dtype})")
    return a.astype(np.float64)


def save_figure(fig, path: str | os.PathLike, *, dpi: int = 100, **savefig_kwargs) -> str:
    """Save a matplotlib figure as PNG atomically, then close it."""
    import matplotlib.pyplot as plt

    try:
        return _atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png",
                                                     **savefig_kwargs), ".png")
    finally:
        plt.close(fig)


def to_uint8(image: ArrayLike) -> np.ndarray:
    """Clip `image` (H, W[, C]) to [0, 1] and round to uint8 (same shape); NaN becomes 0."""
    a = np.asarray(image, dtype=np.float64)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"`image` must have shape (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    a = np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)


def save_png(path: str | os.PathLike, image: ArrayLike) -> str:
    """Write `image` (float in [0, 1], or uint8) as a PNG at `path`, atomically (temporary file in
    the same folder, then os.replace). Creates the folder. Returns the path as a string.

    The values are linear (no gamma is applied), and the file says so: a gAMA chunk of 1.0,
    which `diffshade.load_target` reads (and viewers that honour gAMA display correctly)."""
    import struct

    import imageio.v3 as iio
    from PIL import PngImagePlugin

    a = np.asarray(image)
    data = a if a.dtype == np.uint8 else to_uint8(a)
    info = PngImagePlugin.PngInfo()
    info.add(b"gAMA", struct.pack(">I", 100000))       # gamma 1.0 in units of 1e-5
    return _atomic(path, lambda tmp: iio.imwrite(tmp, data, extension=".png", pnginfo=info),
                   ".png")


def load_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG as float64 in [0, 1], shape (H, W[, C])."""
    return np.asarray(_read_image(path), dtype=np.float64) / 255.0


def _read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file from its bytes (a file that fails to decode leaves no open handle)."""
    import imageio.v3 as iio

    path = os.fspath(path)
    with open(path, "rb") as fh:
        data = fh.read()
    ext = os.path.splitext(path)[1].lower() or None
    return np.asarray(iio.imread(data, extension=ext))
