"""Cameras: where the eye is and how eye space maps to pixels.

A `Camera` holds OpenGL's two matrices and the image size:

* `model_view` (4, 4): object (world) coordinates -> eye space (right-handed, the eye at the
  origin looking down -z, +y up), as `gluLookAt` builds it;
* `projection` (4, 4): eye space -> clip space, as `gluPerspective` / `glOrtho` build it;
* `width`, `height`: the image in pixels (static: they fix array shapes under `jit`).

Build one from the matrices, or with `Camera.look_at(eye, target, up, fov_y=..., ...)` and
`Camera.orthographic(...)`. Cameras made by those constructors remember their arguments
(`recipe`), so that a scene file can write them back in that readable form.

A camera is a pytree: its matrices are differentiable leaves, but rendering holds coverage fixed,
so gradients with respect to the camera only flow through shading (eye-space positions), not
through silhouettes.

Look-at cameras as parameters. `Camera.look_at` also keeps `eye`, `target` and `up` as (3,)
leaves, and the view it renders with, `camera.view_matrix`, is derived from them:
`look_at(eye, target, up)`. So `fit(scene, target, free=lambda s: s.camera.eye)` moves the
camera (it re-rasterizes at every evaluation, as any free camera leaf does). `model_view` keeps
the matrix they gave at construction (for reading, and for scene files); while `eye`, `target`
and `up` hold their construction values, a concrete camera renders with `model_view` itself
(bit for bit the matrix `look_at` built). A camera built from matrices (`Camera(model_view=...)`,
`Camera.orthographic`) has `eye = target = up = None` and renders with `model_view`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._validate import as_float_array, check_finite, is_concrete
from ..geometry import transforms as T

__all__ = ["Camera"]


def _size(x, name: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int | np.integer) or int(x) <= 0:
        raise ValueError(f"`{name}` must be a positive integer number of pixels, got {x!r}")
    return int(x)


def _matrix(x, name: str):
    m = as_float_array(x, name)
    if m.shape != (4, 4):
        raise ValueError(f"`{name}` must be a 4x4 matrix, got shape {tuple(m.shape)}")
    check_finite(m, name)
    return m


def _check_view(eye, target, up) -> None:
    """ValueError naming `eye`, `target` or `up` when gluLookAt's frame does not exist: a
    non-finite or misshapen vector, eye == target (no viewing direction), a zero `up` or one
    parallel to the viewing direction (no sideways axis). Skipped for traced values."""
    vecs = {}
    for name, x in (("eye", eye), ("target", target), ("up", up)):
        if not is_concrete(x):
            return
        try:
            v = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise TypeError(f"`{name}` must be 3 real numbers, got {x!r}") from err
        if v.shape != (3,):
            raise ValueError(f"`{name}` must have shape (3,), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"`{name}` must be finite, got {v}")
        vecs[name] = v
    f = vecs["target"] - vecs["eye"]
    scale = max(np.abs(vecs["eye"]).max(), np.abs(vecs["target"]).max(), 1.0)
    if np.linalg.norm(f) <= 1e-12 * scale:
        raise ValueError(f"`eye` and `target` must differ (the camera looks from `eye` towards "
                         f"`target`), got both {vecs['eye']}")
    u = vecs["up"]
    if not np.any(u):
        raise ValueError(f"`up` must be a non-zero vector, got {u}")
    fu = f / np.linalg.norm(f)
    uu = u / np.linalg.norm(u)
    if np.linalg.norm(np.cross(fu, uu)) <= 1e-6:      # within 0.2 arc seconds
        raise ValueError(f"`up` must not be parallel to the viewing direction target - eye = "
                         f"{f}, got up = {u}")


def _floats(x) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(x, dtype=np.float64).reshape(-1))


class Camera(eqx.Module):
    """A pinhole (or orthographic) camera: OpenGL's model-view and projection matrices.

    Args:
        model_view: (4, 4) object/world -> eye matrix.
        projection: (4, 4) eye -> clip matrix.
        width, height: image size in pixels (static fields).
        recipe: how the camera was built, for scene files; set by `look_at` / `orthographic`
            (a tuple of (name, value) pairs), else None.
    """

    model_view: Float[Array, "4 4"]
    projection: Float[Array, "4 4"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    recipe: tuple | None = eqx.field(static=True, default=None)
    eye: Float[Array, "3"] | None = None
    target: Float[Array, "3"] | None = None
    up: Float[Array, "3"] | None = None

    def __init__(self, model_view: Float[ArrayLike, "4 4"], projection: Float[ArrayLike, "4 4"],
                 width: int, height: int, recipe: tuple | None = None, *,
                 eye: Float[ArrayLike, "3"] | None = None,
                 target: Float[ArrayLike, "3"] | None = None,
                 up: Float[ArrayLike, "3"] | None = None):
        self.model_view = _matrix(model_view, "model_view")
        self.projection = _matrix(projection, "projection")
        self.width = _size(width, "width")
        self.height = _size(height, "height")
        self.recipe = recipe
        given = [x is not None for x in (eye, target, up)]
        if any(given) and not all(given):
            raise ValueError("`eye`, `target` and `up` go together (a look-at camera): give all "
                             "three or none")
        if all(given):
            _check_view(eye, target, up)
            eye, target, up = (as_float_array(x, n) for x, n in ((eye, "eye"),
                                                                  (target, "target"), (up, "up")))
        self.eye, self.target, self.up = eye, target, up

    @property
    def view_matrix(self) -> Float[Array, "4 4"]:
        """(4, 4) the object/world -> eye matrix the camera renders with: `model_view`, or for a
        look-at camera `look_at(eye, target, up)` (`model_view` itself while they keep their
        construction values and are concrete; see the module docstring)."""
        if self.eye is None:
            return self.model_view
        vecs = (self.eye, self.target, self.up)
        if all(is_concrete(x) for x in vecs):
            rec = self.recipe_dict() or {}
            if all(k in rec and np.array_equal(np.asarray(x),
                                               np.asarray(rec[k], np.asarray(x).dtype))
                   for k, x in zip(("eye", "target", "up"), vecs, strict=True)):
                return self.model_view
            _check_view(*vecs)          # errors name eye / target / up
        return T.look_at(*vecs).astype(self.model_view.dtype)

    def refreshed(self) -> Camera:
        """A concrete look-at camera rebuilt from its current `eye`, `target`, `up` (its
        `model_view` and recipe up to date, e.g. after a fit moved them); other cameras as
        they are."""
        if self.eye is None or not all(is_concrete(x) for x in (self.eye, self.target, self.up)):
            return self
        rec = self.recipe_dict() or {}
        if rec.get("kind") != "look_at" or self.view_matrix is self.model_view:
            return self
        return Camera.look_at(self.eye, self.target, self.up, fov_y=rec["fov_y"],
                              width=self.width, height=self.height, near=rec["near"],
                              far=rec["far"])

    @property
    def aspect(self) -> float:
        """width / height."""
        return self.width / self.height

    @classmethod
    def look_at(cls, eye: Float[ArrayLike, "3"], target: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
                up: Float[ArrayLike, "3"] = (0.0, 1.0, 0.0), *, fov_y: float = 45.0,
                width: int = 256, height: int = 256, near: float = 0.1,
                far: float = 100.0) -> Camera:
        """A perspective camera at `eye` looking at `target` (`gluLookAt` + `gluPerspective`).

        `eye`, `target` and `up` are kept as (3,) leaves that the camera's view is derived from
        (`free=lambda s: s.camera.eye` in `fit`).

        Args:
            eye, target, up: (3,) world-space points / direction: finite, `eye != target`,
                `up` non-zero and not parallel to `target - eye` (else a ValueError names
                which; the matrix would be NaN).
            fov_y: vertical field of view in degrees, in (0, 180).
            width, height: image size in pixels; the aspect ratio is width / height.
            near, far: clip distances, 0 < near < far.
        """
        width, height = _size(width, "width"), _size(height, "height")
        if not 0.0 < float(fov_y) < 180.0:
            raise ValueError(f"`fov_y` must be in (0, 180) degrees, got {fov_y!r}")
        if not 0.0 < float(near) < float(far):
            raise ValueError(f"`near` and `far` must satisfy 0 < near < far, got {near!r}, {far!r}")
        _check_view(eye, target, up)
        recipe = (("kind", "look_at"), ("eye", _floats(eye)), ("target", _floats(target)),
                  ("up", _floats(up)), ("fov_y", float(fov_y)), ("near", float(near)),
                  ("far", float(far)))
        return cls(T.look_at(eye, target, up), T.perspective(float(fov_y), width / height,
                                                             float(near), float(far)),
                   width, height, recipe, eye=eye, target=target, up=up)

    @classmethod
    def orthographic(cls, *, width: int = 256, height: int = 256, left: float = -1.0,
                     right: float = 1.0, bottom: float = -1.0, top: float = 1.0,
                     near: float = -1.0, far: float = 1.0,
                     model_view: Float[ArrayLike, "4 4"] | None = None) -> Camera:
        """An orthographic camera (`glOrtho`); the eye looks down -z from the origin.

        The default maps the square [-1, 1]^2 onto the image and keeps eye-space z in [-1, 1]:
        the camera of photometric stereo, where the viewer is infinitely far away.

        Args:
            width, height: image size in pixels.
            left, right, bottom, top, near, far: the view volume in eye space, as glOrtho.
            model_view: (4, 4) object -> eye matrix (default identity).
        """
        width, height = _size(width, "width"), _size(height, "height")
        box = (float(left), float(right), float(bottom), float(top), float(near), float(far))
        if box[0] == box[1] or box[2] == box[3] or box[4] == box[5]:
            raise ValueError(f"`left`/`right`, `bottom`/`top` and `near`/`far` must differ, "
                             f"got {box}")
        mv = jnp.eye(4) if model_view is None else _matrix(model_view, "model_view")
        recipe = (("kind", "orthographic"), ("left", box[0]), ("right", box[1]),
                  ("bottom", box[2]), ("top", box[3]), ("near", box[4]), ("far", box[5]))
        if model_view is not None:
            recipe = recipe + (("model_view", _floats(mv)),)
        return cls(mv, T.ortho(*box), width, height, recipe)

    def recipe_dict(self) -> dict | None:
        """The constructor arguments as a dict (None for a camera built from matrices)."""
        return None if self.recipe is None else dict(self.recipe)
