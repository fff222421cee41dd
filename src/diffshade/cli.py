"""The `diffshade` command: demo, render, fit, fit-batch, contour and isosurface.

    diffshade demo --out out
    diffshade render scene.toml -o image.png
    diffshade fit target.png scene.toml --free material.diffuse --free 'lights[0].position' -o fitted.toml
    diffshade fit-batch targets/ scene.toml --free material.diffuse -o fits/ --batch-size 8
    diffshade contour field.npy --level 0.5 -o lines.json
    diffshade isosurface volume.npy --level 0.0 -o mesh.ply

Every subcommand has `--help`. Bad input (a missing or unreadable file, an unknown parameter
path, a value out of range, an output path that cannot be written) ends with one line
`diffshade <command>: error: ...` naming the culprit and exit status 2, before any work; outputs
are written atomically, and their folders are created. `fit` exits 3 when its fitted model does
not explain the target.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
import warnings
from pathlib import Path

import click

# diffshade.raster.renderer.SHADINGS, spelled out: importing the renderer imports JAX, and
# `--help` must not wait for it (tests/test_cli.py checks that the two agree)
SHADINGS = ("flat", "gouraud", "phong", "phong_varyings")

__all__ = ["main", "cli"]

_CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}
_MESH_FORMATS = (".ply", ".obj", ".stl", ".off", ".glb")


class InputError(click.ClickException):
    """Bad input from the command line: one line on stderr, exit status 2."""

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(message)
        self.ctx = click.get_current_context(silent=True)


def _fail(message: str):
    raise InputError(message)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _echo(message: str) -> None:
    click.echo(message, err=False)


def _x64(enable: bool) -> None:
    import jax

    jax.config.update("jax_enable_x64", bool(enable))


def _existing(path: str, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        _fail(f"{what} {path!r} does not exist")
    if not p.is_file():
        _fail(f"{what} {path!r} is not a file")
    return p


def _writable(path: str, what: str, suffixes: tuple[str, ...] | None = None) -> Path:
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        _fail(f"{what} {path!r} must end in {' or '.join(suffixes)}")
    if p.exists() and p.is_dir():
        _fail(f"{what} {path!r} is a folder, not a file")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        _fail(f"{what} {path!r}: {str(parent)!r} is not a folder")
    # before any work: the folder is created (as the writers would) and must take a file
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p.parent, prefix=f".{p.name}.probe-"):
            pass
    except OSError as err:
        _fail(f"{what} {path!r} cannot be written: {err.strerror or err}")
    return p


def _load_scene(path: str):
    from .scene_file import SceneFileError, load_scene

    p = _existing(path, "scene file")
    try:
        return load_scene(p)
    except SceneFileError as err:
        _fail(str(err))
    except (ValueError, TypeError, OSError) as err:
        _fail(f"scene file {path!r}: {err}")


def _load_field(path: str, what: str, key: str | None):
    from .io import load_field

    p = _existing(path, what)
    try:
        return load_field(p, key=key)
    except (ValueError, OSError) as err:
        _fail(f"{what} {path!r}: {err}")


# ----------------------------------------------------------------------------------------------
# The command group


@click.group(context_settings=_CONTEXT)
@click.version_option(package_name="diffshade", prog_name="diffshade")
def cli():
    """diffshade: differentiable classic shading, contours and isosurfaces on JAX.

    Run `diffshade COMMAND --help` for the options of each command.
    """


@cli.command(context_settings=_CONTEXT)
@click.option("--out", "out", default="out", show_default=True, metavar="DIR",
              help="Folder for the PNGs, summary.json and index.html.")
@click.option("--only", multiple=True, metavar="SECTION",
              help="Run only this section (repeatable): lighting, render, contours, "
                   "isosurface, fit.")
def demo(out, only):
    """Render the course figures, fit a scene, write PNGs, summary.json and an index.html.

    About one to two minutes on two CPU cores.
    """
    from . import demo as demo_module

    names = [n for n, _ in demo_module.SECTIONS]
    for name in only:
        if name not in names:
            _fail(f"--only {name!r} is not a section (sections: {', '.join(names)})")
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        _fail(f"--out {out!r} is a file, not a folder")
    _x64(True)
    demo_module.run(out_dir, log=_echo, only=list(only) or None)


@cli.command(context_settings=_CONTEXT)
@click.argument("scene", metavar="SCENE")
@click.option("-o", "--output", default=None, metavar="PNG",
              help="Image to write (default: SCENE with .png; folders are created).")
@click.option("--shading", type=click.Choice(list(SHADINGS)), default=None,
              help="Override the scene's shading.")
@click.option("--x64/--no-x64", default=False, show_default=True,
              help="Render in float64.")
def render(scene, output, shading, x64):
    """Render a scene file (TOML; see diffshade.scene_file) to a PNG (RGBA)."""
    _x64(x64)
    sc = _load_scene(scene)
    out = _writable(output or str(Path(scene).with_suffix(".png")), "-o/--output", (".png",))
    import diffshade as ds

    from .io import save_png

    t = time.perf_counter()
    img = ds.render(sc) if shading is None else ds.render(sc, shading=shading)
    save_png(out, img)
    h, w = img.shape[:2]
    _echo(f"wrote {out} ({w}x{h}) in {time.perf_counter() - t:.2f} s")


def _load_target(path: str, encoding: str | None, mask: str | None, noise: float | None):
    from .fitting.targets import load_target

    p = _existing(path, "target")
    if mask is not None:
        _existing(mask, "--mask")
    try:
        tgt = load_target(p, encoding=encoding, mask=mask, noise=noise)
    except (ValueError, TypeError, OSError) as err:
        _fail(f"{err}" if str(path) in str(err) else f"target {path!r}: {err}")
    if tgt.image.shape[-1] not in (3, 4):
        _fail(f"target {path!r} must be an RGB or RGBA image (H, W, 3) or (H, W, 4), got shape "
              f"{tgt.image.shape}")
    return tgt


_FIT_EPILOG = """\b
Targets: PNG (8 or 16 bit) and other images, or .npy/.npz arrays (linear floats). An
integer image's samples are quantised: the noise of each is 1/(255*sqrt(12)) in the
file's encoding (or --noise), and samples at 255 (or 0) are clipped: they count only
where the model falls below (rises above) them. --encoding auto reads the file's own
record (diffshade's PNGs say linear; none means linear); photographs: --encoding srgb.

\b
Exit status:
  0  fitted, and the model explains the target (or its noise is unknown)
  3  fitted, but the model does not explain the target (reduced chi^2 above its
     99.9% limit): one line says by how much; the error bars are inflated
  2  bad input (a missing or unreadable file, a --free path that names nothing, ...)
"""


def _target_options(command):
    """The options `fit` and `fit-batch` share: the solver's step limit and how targets read."""
    for option in reversed([
            click.option("--max-steps", default=100, show_default=True,
                         type=click.IntRange(min=1), help="Levenberg-Marquardt step limit."),
            click.option("--encoding", type=click.Choice(["auto", "linear", "srgb"]),
                         default="auto", show_default=True,
                         help="How the target's integer values encode linear light."),
            click.option("--mask", default=None, metavar="IMAGE",
                         help="Usable pixels: an image or .npy of the target's size (one for "
                              "every target), non-zero = use."),
            click.option("--noise", type=float, default=None, metavar="SIGMA",
                         help="Per-sample noise (standard deviation, linear units); default: "
                              "an integer image's quantisation noise, unknown for float "
                              "arrays.")]):
        command = option(command)
    return command


class _NotExplained(click.ClickException):
    """A finished fit whose model does not explain its target: one line, exit status 3."""

    exit_code = 3

    def __init__(self, message: str):
        super().__init__(message)
        self.ctx = click.get_current_context(silent=True)


@cli.command(context_settings=_CONTEXT, epilog=_FIT_EPILOG)
@click.argument("target", metavar="TARGET")
@click.argument("scene", metavar="SCENE")
@click.option("--free", "free_paths", multiple=True, required=True, metavar="PATH",
              help="A parameter to fit, e.g. material.diffuse, 'lights[0].position', "
                   "global_ambient, 'objects[1].transform.translation', camera.eye "
                   "(repeatable).")
@click.option("-o", "--output", default="fitted.toml", show_default=True, metavar="TOML",
              help="The fitted scene file; also writes <name>_comparison.png and "
                   "<name>_loss.png beside it (folders are created).")
@_target_options
@click.option("--coarse-to-fine", "coarse_to_fine", default=None, metavar="WIDTHS",
              help="Blur widths in pixels, coarse first, e.g. 4,2,1: fit blurred images first, "
                   "then the plain fit (poses, cameras and shapes from farther away); at most "
                   "--max-steps steps per stage.")
def fit(target, scene, free_paths, output, max_steps, encoding, mask, noise, coarse_to_fine):
    """Fit the --free parameters of SCENE so that its image matches TARGET (PNG or .npy).

    Prints the loss per step, the fitted values with their standard errors, the reduced
    chi^2 and whether the model explains the target; writes the fitted scene file, a start /
    target / fit comparison figure and the loss curve.
    """
    if noise is not None and not (math.isfinite(noise) and noise > 0):
        _fail(f"--noise {noise!r} must be a positive number")
    widths = None
    if coarse_to_fine is not None:
        from .fitting.least_squares import check_coarse_to_fine

        try:
            widths = check_coarse_to_fine(float(w) for w in coarse_to_fine.split(","))
        except ValueError as err:
            _fail(f"--coarse-to-fine {coarse_to_fine!r}: blur widths in pixels, positive and "
                  f"decreasing, e.g. 4,2,1 ({err})")
    _x64(True)
    sc = _load_scene(scene)
    tgt = _load_target(target, None if encoding == "auto" else encoding, mask, noise)
    out = _writable(output, "-o/--output", (".toml",))
    from .scene_file import leaf_selector

    selectors = []
    for path in free_paths:
        try:
            selectors.append(leaf_selector(sc, path))
        except ValueError as err:
            _fail(f"--free {path!r}: {err}")
    h, w = sc.size
    if tgt.shape[:2] != (h, w):
        _fail(f"target {target!r} is {tgt.shape[1]}x{tgt.shape[0]} pixels but the scene "
              f"renders {w}x{h}")
    free = lambda s: tuple(sel(s) for sel in selectors)
    from .raster.scene import changes_coverage

    if changes_coverage(sc, free):
        _echo("note: a free parameter moves geometry, a pose or the camera; every evaluation "
              "re-rasterizes" + ("" if sc.options.antialias else ", and silhouettes give no "
                                 "gradient ([options] antialias = true gives them one)"))

    import diffshade as ds

    from .io import save_figure
    from .plot import comparison_figure, loss_curve
    from .scene_file import save_scene

    _echo(f"fitting {', '.join(free_paths)} to {target} ({w}x{h})")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)    # not explained: said below, once
        from .fitting.scene_fit import fit_scene

        try:
            # no per-step callback inside the solve: a host callback keeps the compiled solve
            # out of JAX's persistent cache (every run would compile it again, 5-8 s); the
            # loss per step is printed from the history once the solve is done
            result = fit_scene(sc, tgt, free, progress=False, max_steps=max_steps,
                               coarse_to_fine=widths)
        except ValueError as err:
            _fail(str(err))
    import numpy as np

    best = np.inf
    for k, loss in enumerate(np.asarray(result.history, dtype=float), start=1):
        best = min(best, loss)
        _echo(f"  step {k:4d}  loss {loss:.6e}  best {best:.6e}")
    for w_ in caught:
        _echo(f"warning: {w_.message}")
    fitted = result.params
    save_scene(fitted, out)
    stem = out.with_suffix("")
    fig = comparison_figure([ds.render(sc), tgt.image, ds.render(fitted)],
                            ["start", "target", "fit"], suptitle=f"fit of {', '.join(free_paths)}")
    cmp_path = save_figure(fig, f"{stem}_comparison.png", dpi=90, bbox_inches="tight")
    loss_path = save_figure(loss_curve(result.history, xlabel="Levenberg-Marquardt step"),
                            f"{stem}_loss.png", dpi=90, bbox_inches="tight")
    import numpy as np

    for path, sel in zip(free_paths, selectors, strict=True):
        value = np.array2string(np.asarray(sel(fitted)), precision=6)
        err = ""
        if result.stderr is not None:
            err = "  ± " + np.array2string(np.asarray(sel(result.stderr)),
                                           formatter={"float_kind": lambda x: f"{x:.2g}"})
        _echo(f"  {path} = {value}{err}")
    good = result.goodness
    head = result.message.split("; the model does not explain")[0]
    _echo(f"{head}; wrote {out}, {cmp_path}, {loss_path}")
    if good is None:
        _echo("goodness of fit: not tested (the target's noise is unknown: give --noise)")
        return
    _echo(f"chi^2 {good.chi2:.6g} over {good.samples} samples, {good.dof} degrees of freedom: "
          f"reduced chi^2 {good.reduced_chi2:.4g} (99.9% limit {good.limit:.4g})")
    if good.explained is False:
        inflate = (f"; the standard errors above are inflated by sqrt(reduced chi^2) = "
                   f"{good.reduced_chi2 ** 0.5:.3g}" if result.stderr_inflated else "")
        raise _NotExplained(
            f"the model does not explain the target: RMS residual {good.rms_residual:.3g} "
            f"against noise {good.rms_noise:.3g} (reduced chi^2 {good.reduced_chi2:.4g}); "
            f"{good.where}{inflate}")
    _echo("the model explains the target (residuals consistent with its noise)")


_FIT_BATCH_EPILOG = """\b
Writes, as each target finishes (nothing finished is lost if the run dies):
  OUT_DIR/results.jsonl        one JSON object per line: target, params, stderr,
                               loss, steps, converged, explained, reduced_chi2
  OUT_DIR/fitted/<stem>.toml   the fitted scene (folders are created)
  OUT_DIR/summary.json         counts and time per target, at the end
Running the same command again skips the targets already in results.jsonl (a
partial last line left by a killed run is repaired). A second run on the same
OUT_DIR while one is alive refuses (OUT_DIR/.lock names the other process).

\b
Several processes or hosts (JAX's distributed runtime): start the same command
in every process with --coordinator HOST:PORT --num-processes N --process-id I,
or with none of them under SLURM (its environment is read). Each batch is split
over all processes' devices; process 0 writes.

\b
Exit status:
  0  every target fitted; none that the model does not explain
  3  every target fitted, some not explained by the model (see results.jsonl)
  2  bad input: a missing folder, an unreadable image, a target of another size,
     OUT_DIR in use by another run, ...
"""


@cli.command("fit-batch", context_settings=_CONTEXT, epilog=_FIT_BATCH_EPILOG)
@click.argument("target_dir", metavar="TARGET_DIR")
@click.argument("scene", metavar="SCENE")
@click.option("--free", "free_paths", multiple=True, required=True, metavar="PATH",
              help="A parameter to fit, as for `diffshade fit` (repeatable).")
@click.option("-o", "--output", "out_dir", required=True, metavar="OUT_DIR",
              help="Folder for results.jsonl, fitted/ and summary.json.")
@click.option("--batch-size", default=8, show_default=True, type=click.IntRange(min=1),
              help="Targets per batched solve.")
@_target_options
@click.option("--coordinator", default=None, metavar="HOST:PORT",
              help="Address of process 0, for a run over several processes.")
@click.option("--num-processes", type=click.IntRange(min=1), default=None, metavar="N")
@click.option("--process-id", type=click.IntRange(min=0), default=None, metavar="I")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="A progress bar with the ETA on stderr.")
def fit_batch(target_dir, scene, free_paths, out_dir, batch_size, max_steps, encoding, mask,
              noise, coordinator, num_processes, process_id, progress):
    """Fit every PNG and .npy image in TARGET_DIR (sorted by name) to the start SCENE.

    Each target is fitted as `diffshade fit TARGET SCENE --free ...` would fit it, a batch of
    targets at a time in one compiled solve; the run can be interrupted and resumed.
    """
    if noise is not None and not (math.isfinite(noise) and noise > 0):
        _fail(f"--noise {noise!r} must be a positive number")
    distributed = [coordinator, num_processes, process_id]
    if any(v is not None for v in distributed) and coordinator is None:
        _fail("--num-processes and --process-id need --coordinator HOST:PORT")
    from .fitting.dataset import FolderBusy, list_targets

    try:
        files = list_targets(target_dir)
    except (OSError, ValueError) as err:
        _fail(str(err))
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        _fail(f"-o/--output {out_dir!r} is a file, not a folder")
    _writable(str(out / "results.jsonl"), "-o/--output")
    if mask is not None:
        _existing(mask, "--mask")
    _existing(scene, "scene file")
    mesh = None
    if coordinator is not None or _slurm():
        # before anything touches a device (loading the scene makes arrays)
        import jax

        from .fitting.batch import initialize_distributed

        try:
            initialize_distributed(coordinator, num_processes, process_id)
        except Exception as err:           # a bad address, a peer that never came
            _fail(f"--coordinator {coordinator!r}: could not join the distributed runtime: "
                  f"{' '.join(str(err).split())[:300]}")
        mesh = jax.sharding.Mesh(jax.devices(), ("batch",))
        _echo(f"process {jax.process_index()} of {jax.process_count()}, "
              f"{len(jax.devices())} devices in all")
    _x64(True)
    sc = _load_scene(scene)
    from .scene_file import leaf_selector

    for path in free_paths:
        try:
            leaf_selector(sc, path)
        except ValueError as err:
            _fail(f"--free {path!r}: {err}")
    # fit_dataset checks every target's size (from its header) before any fit: a ValueError
    from .fitting.dataset import fit_dataset

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)   # per target: in results.jsonl
            summary = fit_dataset(files, sc, free_paths, out, batch_size=batch_size,
                                  encoding=None if encoding == "auto" else encoding, mask=mask,
                                  noise=noise, max_steps=max_steps, mesh=mesh,
                                  progress=progress)
    except FolderBusy as err:
        _fail(str(err))
    except ValueError as err:
        _fail(str(err))
    _echo(f"{summary.line()}; wrote {summary.results}")
    if summary.not_explained:
        raise _NotExplained(f"{summary.not_explained} of {summary.fitted} fitted targets are "
                            f"not explained by the model (\"explained\": false in "
                            f"{summary.results})")


def _slurm() -> bool:
    """Under a SLURM job step with several tasks (jax.distributed reads its environment)."""
    import os

    return int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1 and "SLURM_PROCID" in os.environ


def _check_levels(level, levels, field, what="--level"):
    import numpy as np

    for lv in level:
        if not math.isfinite(lv):
            _fail(f"{what} {lv!r} is not a finite number")
    finite = np.asarray(field)[np.isfinite(field)]
    if finite.size == 0:
        _fail("the field has no finite values")
    lo, hi = float(finite.min()), float(finite.max())
    for lv in level:
        if not lo < lv < hi:
            _fail(f"{what} {lv:g} lies outside the field's range ({lo:g} to {hi:g}): no contour")
    if levels is not None:
        if lo == hi:
            _fail(f"--levels {levels}: the field is constant ({lo:g}), no range to divide")
        return [float(x) for x in level] + [float(x) for x in
                                            np.linspace(lo, hi, levels + 2)[1:-1]]
    return [float(x) for x in level]


@cli.command(context_settings=_CONTEXT)
@click.argument("field", metavar="FIELD")
@click.option("--level", type=float, multiple=True, metavar="VALUE",
              help="A contour level (repeatable); default (min + max) / 2.")
@click.option("--levels", type=click.IntRange(min=1), default=None, metavar="N",
              help="N evenly spaced levels strictly between the field's min and max.")
@click.option("--key", default=None, metavar="NAME", help="The array to read from a .npz file.")
@click.option("-o", "--output", default=None, metavar="JSON|CSV",
              help="Polylines as .json or .csv (default: FIELD_contours.json; folders are "
                   "created).")
@click.option("--overlay", default=None, metavar="PNG",
              help="The overlay figure (default: the output's name with .png).")
def contour(field, level, levels, key, output, overlay):
    """Contour lines of a 2-D FIELD (.npy, .npz or an image, grey = mean of RGB).

    Polylines are (row, column) coordinates of the array, as find_contours returns them;
    JSON holds {"levels": [...], "contours": [{"level": l, "lines": [[[r, c], ...], ...]}]},
    CSV one vertex per row: level, line, vertex, row, col.
    """
    import numpy as np

    f = _load_field(field, "field", key)
    if f.ndim != 2:
        _fail(f"field {field!r} must be a 2-D array or image, got shape {f.shape}")
    lvls = _check_levels(level, levels, f)
    out = _writable(output or f"{Path(field).stem}_contours.json", "-o/--output",
                    (".json", ".csv"))
    ov = _writable(overlay or str(out.with_suffix(".png")), "--overlay", (".png",))

    import diffshade as ds

    from .io import save_figure, save_json, save_text
    from .plot import contour_overlay

    if not lvls:
        finite = f[np.isfinite(f)]
        lvls = [0.5 * (float(finite.min()) + float(finite.max()))]
    t = time.perf_counter()
    try:
        lines = [ds.find_contours(f, lv) for lv in lvls]
    except ValueError as err:
        _fail(f"field {field!r}: {err}")
    n = sum(map(len, lines))
    if out.suffix.lower() == ".json":
        save_json(out, {"field": str(field), "shape": list(f.shape), "levels": lvls,
                        "contours": [{"level": lv, "lines": [np.asarray(c).tolist() for c in ls]}
                                     for lv, ls in zip(lvls, lines, strict=True)]})
    else:
        rows = ["level,line,vertex,row,col"]
        for lv, ls in zip(lvls, lines, strict=True):
            for i, c in enumerate(ls):
                rows += [f"{lv!r},{i},{j},{r!r},{cc!r}"
                         for j, (r, cc) in enumerate(np.asarray(c).tolist())]
        save_text(out, "\n".join(rows) + "\n")
    save_figure(contour_overlay(f, lines, lvls, title=f"{Path(field).name}: "
                                                      f"{_plural(n, 'contour')} at "
                                                      f"{_plural(len(lvls), 'level')}"),
                ov, dpi=100, bbox_inches="tight")
    _echo(f"{_plural(n, 'contour')} at {_plural(len(lvls), 'level')} in "
          f"{time.perf_counter() - t:.2f} s; "
          f"wrote {out} and {ov}")


@cli.command(context_settings=_CONTEXT)
@click.argument("volume", metavar="VOLUME")
@click.option("--level", type=float, default=None, metavar="VALUE",
              help="The isovalue; default (min + max) / 2.")
@click.option("--spacing", type=float, nargs=3, default=(1.0, 1.0, 1.0), show_default=True,
              metavar="DZ DY DX", help="Voxel size along the three axes.")
@click.option("--key", default=None, metavar="NAME", help="The array to read from a .npz file.")
@click.option("-o", "--output", default=None, metavar="MESH",
              help="Mesh file, .ply / .obj / .stl / .off (default: VOLUME with .ply; folders are "
                   "created).")
def isosurface(volume, level, spacing, key, output):
    """Triangle mesh of the isosurface VOLUME == level by marching cubes (.npy or .npz, 3-D)."""
    import numpy as np

    v = _load_field(volume, "volume", key)
    if v.ndim != 3 or min(v.shape) < 2:
        _fail(f"volume {volume!r} must be a 3-D array with at least 2 samples per axis, got "
              f"shape {v.shape}")
    if level is not None and not math.isfinite(level):
        _fail(f"--level {level!r} is not a finite number")
    for s in spacing:
        if not (math.isfinite(s) and s > 0):
            _fail(f"--spacing {spacing}: every spacing must be a positive number")
    out = _writable(output or str(Path(volume).with_suffix(".ply")), "-o/--output",
                    _MESH_FORMATS)
    if level is not None:
        lo, hi = float(np.nanmin(v)), float(np.nanmax(v))
        if not lo < level < hi:
            _fail(f"--level {level} lies outside the volume's range ({lo:g} to {hi:g})")
    _x64(True)
    import diffshade as ds

    from .io import save_mesh

    t = time.perf_counter()
    try:
        verts, faces, normals, _ = ds.marching_cubes(v, level, spacing=tuple(spacing))
    except ValueError as err:
        _fail(f"volume {volume!r}: {err}")
    try:
        save_mesh(out, verts, faces, normals)
    except ImportError as err:
        _fail(str(err))
    _echo(f"{len(verts)} vertices, {len(faces)} triangles in {time.perf_counter() - t:.2f} s; "
          f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `diffshade` console command; returns the exit status."""
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        rv = cli.main(args=args, prog_name="diffshade", standalone_mode=False)
    except click.exceptions.Exit as err:
        return err.exit_code
    except click.exceptions.Abort:
        click.echo("diffshade: aborted", err=True)
        return 1
    except click.ClickException as err:
        ctx = getattr(err, "ctx", None)
        name = ctx.command_path if ctx is not None else "diffshade"
        message = " ".join(err.format_message().split())
        if isinstance(err, _NotExplained):
            click.echo(f"{name}: {message}", err=True)
            return err.exit_code
        click.echo(f"{name}: error: {message}", err=True)
        return 2 if isinstance(err, click.UsageError | InputError) else err.exit_code
    return rv if isinstance(rv, int) else 0


if __name__ == "__main__":
    sys.exit(main())
