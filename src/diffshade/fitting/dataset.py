"""Datasets: many targets fitted to one start scene, in batches, resumable, with nothing lost.

`fit_dataset(targets, scene, free_paths, out_dir)` (the engine of `diffshade fit-batch`) fits
every target file to the same start scene through `fit_batch`, a batch at a time, and records each
finished target at once:

    out_dir/results.jsonl           one JSON object per line and target: target, params, stderr,
                                    loss, steps, converged, explained, reduced_chi2, message
    out_dir/fitted/<stem>.toml      the fitted scene (written atomically, before its record)
    out_dir/summary.json            counts and timings of the whole dataset (atomically, at the end)

Safety:

* **Resumable.** A target whose line is in `results.jsonl` is skipped. Lines are appended with
  flush and fsync, one `write` each; a run killed at any moment (SIGKILL) leaves at most a
  partial last line, which the next run removes before it appends. A target is recorded once:
  a run loses at most the batch in flight.
* **One writer.** `out_dir/.lock` names the process that holds the folder (pid, host, start). A
  second run on the same folder while the first is alive refuses with that name (`FolderBusy`);
  a lock left by a dead process on this host is taken over.
* **Same numbers as one fit.** Targets are read by `load_target` and fitted on their RGB channels
  exactly as `diffshade fit` does; each record equals that command's result on its target
  (`fit_batch` equals separate `fit` calls, with the same step counts). The last batch is padded to
  the batch size (its last target repeated, the copies dropped), so one compiled solve serves the
  whole dataset.
* **Several processes.** After `jax.distributed.initialize`, pass a `jax.sharding.Mesh` over all
  processes' devices: every batch is split over them, every process gets every result, and only
  process 0 writes (and holds the lock).
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["fit_dataset", "DatasetSummary", "FolderBusy", "list_targets", "check_targets",
           "read_results", "TARGET_SUFFIXES"]

TARGET_SUFFIXES = (".png", ".npy")
RESULTS = "results.jsonl"
LOCK = ".lock"


class FolderBusy(RuntimeError):
    """Another live process holds the output folder's lock."""


@dataclasses.dataclass
class DatasetSummary:
    """What a `fit_dataset` run did.

    Attributes:
        targets: targets in the dataset. skipped: already recorded before this run.
        fitted: fitted by this run. explained / not_explained / unknown: of those, by the
            goodness-of-fit test (unknown: no noise known). failed: not converged.
        seconds: wall time of this run; seconds_per_target: of the fitted ones.
        results: path of results.jsonl.
    """

    targets: int
    skipped: int
    fitted: int
    explained: int
    not_explained: int
    unknown: int
    failed: int
    seconds: float
    seconds_per_target: float
    results: str

    def line(self) -> str:
        return (f"{self.fitted} fitted ({self.explained} explained, {self.not_explained} not "
                f"explained, {self.unknown} of unknown noise, {self.failed} not converged), "
                f"{self.skipped} already recorded, of {self.targets}; "
                f"{self.seconds_per_target:.3g} s per target")


# ----------------------------------------------------------------------------------------------
# Inputs


def list_targets(folder: str | os.PathLike) -> list[Path]:
    """The target files of a folder (PNG and .npy), sorted by name.

    Raises:
        FileNotFoundError: no such folder. NotADirectoryError: not a folder. ValueError: no
            targets in it."""
    p = Path(folder)
    if not p.exists():
        raise FileNotFoundError(f"target folder {os.fspath(folder)!r} does not exist")
    if not p.is_dir():
        raise NotADirectoryError(f"target folder {os.fspath(folder)!r} is not a folder")
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in TARGET_SUFFIXES
                   and not f.name.startswith("."))
    if not files:
        raise ValueError(f"target folder {os.fspath(folder)!r} holds no PNG or .npy files")
    return files


def _shape(path: Path) -> tuple:
    if path.stat().st_size == 0:
        raise ValueError(f"target {path.name!r} is empty (0 bytes)")
    try:
        if path.suffix.lower() == ".npy":
            return tuple(np.load(path, mmap_mode="r", allow_pickle=False).shape)
        import imageio.v3 as iio

        # from the bytes: a file that fails to decode leaves no open handle
        return tuple(iio.improps(path.read_bytes(), extension=path.suffix.lower()).shape)
    except Exception as err:
        raise ValueError(f"target {path.name!r} cannot be read: {err}") from None


def check_targets(files: Sequence[Path], height: int, width: int) -> None:
    """Every target readable and of the scene's size (from its header: no pixels are read).

    Raises:
        ValueError: naming the first file that is not."""
    for f in files:
        shape = _shape(f)
        if len(shape) not in (2, 3) or (len(shape) == 3 and shape[-1] not in (3, 4)):
            raise ValueError(f"target {f.name!r} must be an (H, W, 3) or (H, W, 4) image, got "
                             f"shape {shape}")
        if shape[:2] != (height, width):
            raise ValueError(f"target {f.name!r} is {shape[1]}x{shape[0]} pixels but the scene "
                             f"renders {width}x{height}")


# ----------------------------------------------------------------------------------------------
# The results file and the lock


def read_results(path: str | os.PathLike, *, repair: bool = False) -> list[dict]:
    """The records of a results.jsonl. A partial last line (a run killed mid-write) is dropped,
    and with `repair=True` cut from the file. A bad line elsewhere raises ValueError."""
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    records, good_end, pos = [], 0, 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        if end < 0:                                  # no newline: the write was cut short
            break
        line = data[pos:end]
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise ValueError(f"{os.fspath(path)!r} line {len(records) + 1} is not JSON "
                                 f"({err}); the file was edited or corrupted") from None
        pos = good_end = end + 1
    if repair and good_end < len(data):
        with open(path, "r+b") as fh:
            fh.truncate(good_end)
            fh.flush()
            os.fsync(fh.fileno())
    return records


def _append(path: Path, record: dict) -> None:
    line = (json.dumps(record, allow_nan=True) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)                  # one write: a kill leaves a prefix of this line
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


class _Lock:
    """`out_dir/.lock`, created exclusively; a dead holder's lock (same host) is taken over."""

    def __init__(self, folder: Path):
        self.path = folder / LOCK
        self.held = False

    def acquire(self):
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                try:
                    other = json.loads(self.path.read_text() or "{}")
                except (OSError, json.JSONDecodeError):
                    other = {}
                pid, host = other.get("pid"), other.get("host")
                if (isinstance(pid, int) and host == me["host"] and not _pid_alive(pid)) or \
                        not other:
                    try:                                  # stale: its holder is gone
                        self.path.unlink()
                    except FileNotFoundError:
                        pass
                    continue
                raise FolderBusy(
                    f"{os.fspath(self.path.parent)!r} is in use by process {pid} on {host} "
                    f"(started {other.get('started')}); wait for it to finish, or remove "
                    f"{os.fspath(self.path)!r} if that process is gone") from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            self.held = True
            return self
        raise FolderBusy(f"could not take the lock {os.fspath(self.path)!r}")

    def release(self):
        if self.held:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            self.held = False


# ----------------------------------------------------------------------------------------------
# The run


def _integer_file(path: Path) -> bool:
    """Whether `load_target` reads `path` as quantised integers (its noise is then known)."""
    if path.suffix.lower() == ".npy":
        a = np.load(path, mmap_mode="r", allow_pickle=False)
        return bool(np.issubdtype(a.dtype, np.integer) or a.dtype == bool)
    return True


def _uniform(targets):
    """Stackable Targets: a missing mask or censoring filled with its neutral value, fields
    of different shapes broadcast to the image's (the noise is known for all or for none)."""
    import jax.numpy as jnp

    from .targets import Target

    def same(field):
        vals = [getattr(t, field) for t in targets]
        return all(v is None for v in vals) or (
            all(v is not None for v in vals) and len({np.shape(v) for v in vals}) == 1)

    if all(same(f) for f in ("mask", "noise", "censored")):
        return targets
    out = []
    for t in targets:
        shape = t.image.shape
        m = np.ones(shape, bool) if t.mask is None else np.broadcast_to(
            np.asarray(t.mask).reshape(np.shape(t.mask) + (1,) * (3 - np.ndim(t.mask))), shape)
        out.append(Target(image=t.image, mask=m,
                          noise=None if t.noise is None else jnp.broadcast_to(t.noise, shape),
                          censored=(np.zeros(shape, np.int8) if t.censored is None
                                    else np.broadcast_to(t.censored, shape))))
    return out


def _index(tree, i):
    import jax

    return jax.tree_util.tree_map(lambda x: x[i] if np.ndim(x) else x, tree)


def _value(x):
    a = np.asarray(x, dtype=float)
    return a.tolist()


def fit_dataset(targets: Sequence[str | os.PathLike] | str | os.PathLike, scene, free_paths:
                Sequence[str], out_dir: str | os.PathLike, *, batch_size: int = 8,
                encoding: str | None = None, mask=None, noise: float | None = None,
                max_steps: int = 100, mesh=None, progress: bool = True,
                on_record: Callable[[dict], None] | None = None) -> DatasetSummary:
    """Fit every target to `scene` (the free leaves named by `free_paths`), `batch_size` at a
    time, recording each result as it finishes (see the module docstring).

    Args:
        targets: a folder (its PNG and .npy files, sorted by name) or a list of files.
        scene: the start `Scene`, shared by every target.
        free_paths: parameter paths as `diffshade fit --free` takes them ("material.diffuse",
            "lights[0].position", ...).
        out_dir: the output folder (created).
        batch_size: targets per `fit_batch` call (the last batch is padded to it).
        encoding, mask, noise: as `load_target` (one mask and one noise for every target).
        max_steps: the solver's step limit.
        mesh: a `jax.sharding.Mesh` to split each batch over (several devices or processes).
        progress: a progress bar with the ETA on stderr (tqdm).
        on_record: called with each record after it is written.

    Returns:
        A `DatasetSummary`.

    Raises:
        FolderBusy: another live process holds `out_dir`. ValueError / FileNotFoundError: bad
            input (named), before any fit.
    """
    import jax

    from ..scene_file import leaf_selector, save_scene
    from .batch import fit_batch
    from .scene_fit import rgb_target
    from .targets import load_target

    t_run = time.perf_counter()
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"`batch_size` must be an integer >= 1, got {batch_size!r}")
    files = (list_targets(targets) if isinstance(targets, str | os.PathLike)
             else [Path(f) for f in targets])
    stems = [f.stem for f in files]
    if len(set(stems)) != len(stems):
        dup = sorted({s for s in stems if stems.count(s) > 1})
        raise ValueError(f"targets with the same name would share a fitted file: {dup}")
    h, w = scene.size
    check_targets(files, h, w)
    selectors = [leaf_selector(scene, p) for p in free_paths]
    free = lambda s: tuple(sel(s) for sel in selectors)  # noqa: E731
    out = Path(out_dir)
    writer = jax.process_index() == 0
    lock = _Lock(out)
    busy, done = None, set()
    if writer:
        out.mkdir(parents=True, exist_ok=True)
        (out / "fitted").mkdir(exist_ok=True)
        try:
            lock.acquire()
            done = {r.get("target") for r in read_results(out / RESULTS, repair=True)}
        except (FolderBusy, ValueError) as err:
            busy = err
    if jax.process_count() > 1:
        # process 0 alone reads the folder (other hosts may not see it): every process gets
        # its verdict and its list of finished targets, so all run the same batches
        from jax.experimental import multihost_utils

        flags = np.array([busy is not None] + [f.name in done for f in files], np.int32)
        flags = np.asarray(multihost_utils.broadcast_one_to_all(flags))
        if flags[0] and busy is None:
            busy = FolderBusy(f"process 0 could not use {os.fspath(out)!r} (see its message)")
        done = {f.name for f, d in zip(files, flags[1:], strict=True) if d}
    if busy is not None:
        lock.release()
        raise busy
    try:
        todo = [f for f in files if f.name not in done]
        dtype = scene.objects[0].material.diffuse.dtype
        bar = None
        if progress and todo:
            from tqdm import tqdm

            bar = tqdm(total=len(files), initial=len(files) - len(todo), unit="target",
                       desc="fit-batch", dynamic_ncols=True, disable=not writer)
        counts = dict(explained=0, not_explained=0, unknown=0, failed=0)
        fit_seconds = 0.0
        # targets of known noise (integer images) and of unknown noise (float arrays) are
        # batched apart: a batch shares one kind of problem, as their separate fits do
        is_known = [noise is not None or _integer_file(f) for f in todo]
        groups = ([f for f, k in zip(todo, is_known, strict=True) if k],
                  [f for f, k in zip(todo, is_known, strict=True) if not k])
        chunks = [g[i:i + batch_size] for g in groups for i in range(0, len(g), batch_size)]
        for chunk in chunks:
            batch = [rgb_target(load_target(f, encoding=encoding, mask=mask, noise=noise), dtype)
                     for f in chunk]
            batch = _uniform(batch + [batch[-1]] * (batch_size - len(batch)))
            t = time.perf_counter()
            res = fit_batch(scene, batch, free=free, max_steps=max_steps, mesh=mesh)
            fit_seconds += time.perf_counter() - t
            for i, f in enumerate(chunk):
                fitted = res[i]
                explained = None if res.explained is None else bool(res.explained[i])
                rec = {"target": f.name,
                       "params": {p: _value(sel(fitted)) for p, sel in
                                  zip(free_paths, selectors, strict=True)},
                       "stderr": ({p: _value(sel(_index(res.stderr, i))) for p, sel in
                                   zip(free_paths, selectors, strict=True)}
                                  if res.stderr is not None else None),
                       "loss": float(res.loss[i]), "steps": int(res.steps[i]),
                       "converged": bool(res.converged[i]), "explained": explained,
                       "reduced_chi2": (None if res.reduced_chi2 is None
                                        else float(res.reduced_chi2[i])),
                       "fitted": f"fitted/{f.stem}.toml"}
                if not rec["converged"]:
                    counts["failed"] += 1
                key = {True: "explained", False: "not_explained", None: "unknown"}[explained]
                counts[key] += 1
                if writer:
                    save_scene(fitted, out / "fitted" / f"{f.stem}.toml")
                    _append(out / RESULTS, rec)
                if on_record is not None:
                    on_record(rec)
                if bar is not None:
                    bar.update(1)
        if bar is not None:
            bar.close()
        fitted_n = len(todo)
        summary = DatasetSummary(
            targets=len(files), skipped=len(files) - len(todo), fitted=fitted_n,
            explained=counts["explained"], not_explained=counts["not_explained"],
            unknown=counts["unknown"], failed=counts["failed"],
            seconds=time.perf_counter() - t_run,
            seconds_per_target=(fit_seconds / fitted_n) if fitted_n else 0.0,
            results=os.fspath(out / RESULTS))
        if writer:
            from ..io import save_json

            save_json(out / "summary.json", dataclasses.asdict(summary))
        return summary
    finally:
        lock.release()
