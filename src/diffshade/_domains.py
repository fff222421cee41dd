"""Parameter domains: what each float leaf of a light, material or scene may take.

The domains are declared once on the parameter classes (`PointLight.domains`,
`Material.domains`, `Scene.domains`, ...): a `ClassVar` dict from field name to domain name.
This module sits below shading/, raster/ and fitting/ (it imports none of them), so that all
three read the same knowledge:

* the eager value checks of `shade`, `render`, `shade_fragments` and `fit`
  (`diffshade._validate.check_values`): every leaf finite and in its domain, one host pass;
* the runtime checks under `jit` (`diffshade.fitting.checks.check_params`);
* the solver's bounds and maps (`diffshade.fitting.domains`, which re-exports these names).

| domain        | fields                                   | values                      |
|---------------|------------------------------------------|-----------------------------|
| nonnegative   | colours, intensities, spot exponent, softness, global ambient | >= 0 |
| positive      | shininess                                | >= 0                        |
| scale         | a pose's uniform scale                   | > 0                         |
| attenuation   | (kc, kl, kq)                             | >= 0, not all 0             |
| cutoff        | spot cutoff (degrees)                    | [0, 90], or exactly 180     |
| unit_interval | alpha, background                        | [0, 1]                      |
| real          | positions, matrices, geometry, any other | finite                      |
| unit_vector   | directions                               | finite, non-zero            |

Every domain requires finite values.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["DOMAIN_BOUNDS", "COLOUR_FIELDS", "domain_tree", "leaf_names", "path_name", "display_path",
           "leaf_domain", "domain_error"]

COLOUR_FIELDS = ("ambient", "diffuse", "specular", "emission")
DOMAIN_BOUNDS = {
    "nonnegative": (0.0, np.inf),
    "positive": (0.0, np.inf),
    "scale": (0.0, np.inf),             # and not 0 (checked on its own)
    "attenuation": (0.0, np.inf),
    "cutoff": (0.0, 90.0),
    "unit_interval": (0.0, 1.0),
    "real": (-np.inf, np.inf),
    "unit_vector": (-np.inf, np.inf),
}


def _child(obj, key):
    if isinstance(key, jax.tree_util.GetAttrKey):
        return getattr(obj, key.name)
    if isinstance(key, jax.tree_util.SequenceKey):
        return obj[key.idx]
    if isinstance(key, jax.tree_util.DictKey):
        return obj[key.key]
    return obj


def leaf_domain(params, path, bounded_colours=False, default="real") -> str:
    """The domain of the leaf of `params` at `path` (a JAX key path): the `domains` entry of
    the class that holds it, `default` where no class declares one. `bounded_colours` turns
    the colour fields' "nonnegative" into "unit_interval" (fit's option)."""
    parent = params
    for key in path[:-1]:
        parent = _child(parent, key)
    last = path[-1] if path else None
    name = getattr(last, "name", None)
    domain = getattr(type(parent), "domains", {}).get(name, default)
    if bounded_colours and domain == "nonnegative" and name in COLOUR_FIELDS:
        domain = "unit_interval"
    return domain


def domain_tree(params, bounded_colours=False, default="real"):
    """A pytree like `params` whose leaves are domain names, from the classes' `domains`
    (`default` for fields no class declares)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _leaf: leaf_domain(params, path, bounded_colours, default), params)


def display_path(tree, path):
    """The key path of a leaf of `tree` as users read it: a root class may define
    `_display_path(self, path)` to rename (a one-object Scene drops its `objects[0].`)."""
    hook = getattr(type(tree), "_display_path", None)
    return tuple(path) if hook is None else tuple(hook(tree, tuple(path)))


def path_name(path, root: str = "") -> str:
    """A readable leaf name from a JAX key path: `lights[0].position`, `material.diffuse`;
    a top-level dict key is written bare (`{"lights": ...}` gives `lights[0].position`)."""
    parts = []
    for i, key in enumerate(path):
        if isinstance(key, jax.tree_util.GetAttrKey):
            parts.append(f".{key.name}")
        elif isinstance(key, jax.tree_util.SequenceKey):
            parts.append(f"[{key.idx}]")
        elif isinstance(key, jax.tree_util.DictKey) and i == 0 and not root:
            parts.append(str(key.key))
        else:
            parts.append(jax.tree_util.keystr((key,)))
    s = root + "".join(parts)
    s = s[1:] if s.startswith(".") else s
    return s or "params"


def leaf_names(params) -> list[str]:
    """Readable names of the leaves, e.g. "lights[0].position", "material.diffuse"."""
    out = []
    for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]:
        s = jax.tree_util.keystr(display_path(params, path))
        out.append(s[1:] if s.startswith(".") else (s or "params"))
    return out


def _show(v: np.ndarray, bad=None) -> str:
    """The value for a message: whole when small; else the first bad element, its index and
    how many are bad (a vertex array or a G-buffer would fill the screen)."""
    if v.ndim == 0:
        return str(v.item())
    if v.size <= 16 or bad is None or not bad.any():
        return str(v)
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    return (f"{v[where]} at index {list(where)} ({int(bad.sum())} of {v.size} values bad, "
            f"shape {v.shape})")


def domain_error(value, name: str, domain: str) -> str | None:
    """The message of a ValueError when the NumPy `value` is not finite or lies outside
    `domain`, naming the leaf `name`; None when it is fine. Non-numeric leaves pass."""
    v = np.asarray(value)
    if v.dtype == bool or not (np.issubdtype(v.dtype, np.floating)
                               or np.issubdtype(v.dtype, np.integer)):
        return None
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float64)
    finite = np.isfinite(v)
    if not finite.all():
        return f"`{name}` must be finite, got {_show(v, ~finite)}"
    if domain in ("nonnegative", "positive", "attenuation"):
        if (v < 0).any():
            return f"`{name}` must be >= 0, got {_show(v, v < 0)}"
        if domain == "attenuation" and not (np.atleast_1d(v).sum(-1) > 0).all():
            return f"`{name}` (kc, kl, kq) must not all be 0, got {_show(v)}"
    elif domain == "scale":
        if (v <= 0).any():
            return f"`{name}` must be > 0, got {_show(v, v <= 0)}"
    elif domain == "cutoff":
        bad = ((v < 0) | (v > 90)) & (v != 180)
        if bad.any():
            return f"`{name}` must be in [0, 90] or 180 (degrees), got {_show(v, bad)}"
    elif domain == "unit_interval":
        bad = (v < 0) | (v > 1)
        if bad.any():
            return f"`{name}` must be in [0, 1], got {_show(v, bad)}"
    elif domain == "unit_vector":
        if v.ndim and ((v * v).sum(-1) == 0).any():
            return f"`{name}` must be a non-zero direction, got {_show(v)}"
    return None
