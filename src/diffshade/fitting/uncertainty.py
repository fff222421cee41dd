"""Error bars and identifiability at a fitted solution (Gauss-Newton).

With J the Jacobian of the (weighted, masked) residuals with respect to the free parameters in
their own units, at the solution, and sigma^2 = 2 loss / (m - p) (m residuals with non-zero
weight, p determined parameters), the covariance of the fitted values is sigma^2 (J^T J)^-1: the
spread of the fit over noise realisations, to first order, when the noise is white.

Degenerate directions are handled in two ways:

* gauges the parametrisation has by construction: a unit direction's length does not change the
  image; those directions are projected out, so its three components get finite errors along the
  sphere;
* directions the image does not determine: singular values of the column-scaled J below
  sqrt(eps) x the largest. They are reported in words (a sparse basis of the null space, from the
  reduced row echelon form): "only material.diffuse[0] x lights[0].diffuse[0] is determined"
  when the direction keeps a product fixed, "... / ..." for a ratio, else the combination. The
  covariance rows and columns, and the standard errors, of the parameters involved are inf.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

__all__ = ["Identifiability", "uncertainty", "component_names"]


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """What the image determines about the free parameters.

    Attributes:
        names: (n,) component names, in covariance order, e.g. "material.diffuse[0]".
        singular_values: singular values of J in the parameters' units (gauges removed).
        relative: singular values of the column-scaled J, divided by the largest (unit-free;
            the ones below `tolerance` are the undetermined directions).
        tolerance: the threshold on `relative`.
        undetermined: one sentence per undetermined direction.
        null_vectors: (q, n) those directions in the parameters' units (sparse basis).
    """

    names: tuple
    singular_values: np.ndarray
    relative: np.ndarray
    tolerance: float
    undetermined: tuple
    null_vectors: np.ndarray

    @property
    def identifiable(self) -> bool:
        return not self.undetermined

    def __str__(self) -> str:
        head = (f"{len(self.names)} free parameters, relative singular values "
                f"{np.array2string(self.relative, precision=2)}")
        if not self.undetermined:
            return head + "; all determined"
        return head + "; " + "; ".join(self.undetermined)


def component_names(names, leaves) -> list[str]:
    """Names of each scalar component of the free leaves, in ravel_pytree order."""
    out = []
    for name, x in zip(names, leaves, strict=True):
        shape = np.shape(x)
        if shape == ():
            out.append(name)
            continue
        for idx in np.ndindex(*shape):
            out.append(f"{name}[{', '.join(str(i) for i in idx)}]")
    return out


def _complement(g, n):
    """(n, n - k) orthonormal basis of the complement of the columns of g (n, k)."""
    if g.shape[1] == 0:
        return np.eye(n)
    qg, _ = np.linalg.qr(g)
    u, _, _ = np.linalg.svd(np.eye(n) - qg @ qg.T)
    return u[:, : n - g.shape[1]]


def _rref_rows(a, tol=1e-9):
    """Reduced row echelon form of a (q, n) full-row-rank matrix (partial pivoting)."""
    a = np.array(a, dtype=float)
    q, n = a.shape
    row = 0
    for col in range(n):
        if row >= q:
            break
        p = row + int(np.argmax(np.abs(a[row:, col])))
        if abs(a[p, col]) <= tol * max(np.abs(a).max(), 1e-300):
            continue
        a[[row, p]] = a[[p, row]]
        a[row] /= a[row, col]
        for r in range(q):
            if r != row:
                a[r] -= a[r, col] * a[row]
        row += 1
    return a


def _describe(w, x, names):
    """A sentence for a null direction w (natural units) at parameter values x."""
    big = np.abs(w) > 1e-6 * np.abs(w).max()
    idx = np.nonzero(big)[0]
    parts = [names[i] for i in idx]
    if len(idx) == 1:
        return f"{parts[0]} is not determined"
    if len(idx) == 2 and np.all(x[idx] != 0):
        logw = w[idx] / x[idx]
        if abs(abs(logw[0]) - abs(logw[1])) <= 0.1 * np.abs(logw).max():
            op = " × " if np.sign(logw[0]) != np.sign(logw[1]) else " / "
            return f"only {parts[0]}{op}{parts[1]} is determined"
    wn = w[idx] / np.abs(w[idx]).max()
    combo = " ".join(f"{'+' if c >= 0 else '-'} {abs(c):.2g}·{n}" for c, n in zip(wn, parts,
                                                                                   strict=True))
    return (f"only combinations of {', '.join(parts)} are determined (the image does not change "
            f"along {combo.lstrip('+ ')})")


@eqx.filter_jit
def _natural_jacobian(problem, natural, args):
    """((m, n) Jacobian of the flat residuals with respect to the flat free values, (m,) the
    residuals themselves)."""
    def res(nat):
        r = problem.residuals(nat, args).ravel()
        return r, r

    jac, r = jax.jacfwd(res, has_aux=True)(natural)
    return jnp.concatenate([j.reshape(j.shape[0], -1) for j in jac], axis=1), r


def uncertainty(setup, y, loss, sigma2=None, return_residuals=False):
    """(covariance (n, n), stderr pytree like params, Identifiability) at the solution `y`;
    with `return_residuals`, also the (weighted, whitened) residuals there, shaped like the
    target (computed with the Jacobian, at no extra cost).

    `sigma2`: the variance of the (whitened) residuals; None estimates it from the fit,
    2 loss / (m - p). A fit with a known noise has whitened residuals and passes 1.0."""
    problem, args = setup.problem, setup.args
    idx = [i for i, f in enumerate(problem.free_mask) if f]
    params = problem.params(y, args[1])
    leaves = jax.tree_util.tree_leaves(params)
    natural = [jnp.asarray(leaves[i]) for i in idx]
    kinds = ["unit" if problem.kinds[i] == "unit" else "box" for i in range(len(problem.kinds))]
    kinds = tuple(k if f else None for k, f in zip(kinds, problem.free_mask, strict=True))
    nat_problem = dataclasses.replace(problem, kinds=kinds,
                                      map_bounds=tuple(None for _ in problem.kinds),
                                      checked=False)
    flat, _ = ravel_pytree(natural)
    dtype = flat.dtype
    jac, resid = _natural_jacobian(nat_problem, natural, args)
    jac = np.asarray(jac, dtype=float)
    m_eff = int(np.count_nonzero(np.asarray(args[2])))
    n = flat.shape[0]
    names = component_names([problem.names[i] for i in idx], natural)
    x = np.asarray(flat, dtype=float)

    # gauge directions: each unit vector's own direction
    gauges = []
    offset = 0
    for i, v in zip(idx, natural, strict=True):
        size = int(np.size(v))
        if problem.kinds[i] == "unit":
            vv = np.asarray(v, dtype=float).reshape(-1, 3)
            for j in range(vv.shape[0]):
                g = np.zeros(n)
                g[offset + 3 * j: offset + 3 * j + 3] = vv[j]
                gauges.append(g)
        offset += size
    colnorm = np.sqrt(np.sum(jac * jac, axis=0))
    d = np.where(colnorm > 0, colnorm, 1.0)
    js = jac / d
    g_nat = np.stack(gauges, axis=1) if gauges else np.zeros((n, 0))
    basis = _complement(g_nat * d[:, None], n)
    jr = js @ basis
    _, s, vt = np.linalg.svd(jr, full_matrices=False)
    tol = float(np.sqrt(np.finfo(np.dtype(dtype)).eps))
    smax = s[0] if s.size and s[0] > 0 else 1.0
    rel = s / smax
    det = rel > tol
    p = int(det.sum())
    if sigma2 is None:
        sigma2 = 2.0 * loss / max(m_eff - p, 1)
    vd = vt[det]
    cov_r = (vd.T / s[det] ** 2) @ vd
    cov = sigma2 * (basis @ cov_r @ basis.T) / np.outer(d, d)
    sentences, nulls = [], []
    if np.any(~det):
        ns = basis @ vt[~det].T                       # (n, q) scaled coordinates
        rows = _rref_rows(ns.T)
        involved = np.zeros(n, bool)
        for w_s in rows:
            w = w_s / d
            nulls.append(w)
            sentences.append(_describe(w, x, names))
            involved |= np.abs(w_s) > 1e-6 * np.abs(w_s).max()
        cov[involved, :] = np.inf
        cov[:, involved] = np.inf
    ident = Identifiability(names=tuple(names), singular_values=s * 1.0, relative=rel,
                            tolerance=tol, undetermined=tuple(sentences),
                            null_vectors=np.array(nulls).reshape(-1, n))
    # singular values in the parameters' own units (J itself, gauges removed)
    ident = dataclasses.replace(ident, singular_values=np.linalg.svd(
        jac @ _complement(g_nat, n), compute_uv=False))
    se = np.sqrt(np.where(np.diag(cov) >= 0, np.diag(cov), np.nan))
    se_leaves = []
    off = 0
    for v in natural:
        size = int(np.size(v))
        se_leaves.append(se[off: off + size].reshape(np.shape(v)))
        off += size
    it = iter(se_leaves)
    out = [np.asarray(next(it), dtype=float) if f else np.zeros_like(np.asarray(leaf))
           for leaf, f in zip(leaves, problem.free_mask, strict=True)]
    stderr = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(params), out)
    if return_residuals:
        return cov, stderr, ident, np.asarray(resid).reshape(np.shape(args[0]))
    return cov, stderr, ident
