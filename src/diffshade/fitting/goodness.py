"""Goodness of fit: does the fitted model explain the target, given its noise?

With the per-sample noise sigma known (a `Target` from an 8-bit file, or `fit(..., noise=)`),
the whitened residuals r_i = sqrt(w_i) (model_i - target_i) / sigma_i of a model that explains
the target are noise: their sum of squares chi^2 follows a chi-squared law with N - p degrees of
freedom (N usable samples, p determined parameters). The rule used here:

    explained  <=>  reduced chi^2 = chi^2 / (N - p)  <=  chi2.ppf(0.999, N - p) / (N - p)

i.e. the fit is rejected when the residual is larger than noise would make it 999 times in 1000
(for N - p = 10^4 the limit is 1.044; for 10^6, 1.0044). It is one-sided: a reduced chi^2 below 1
means the noise was overstated, not that the model is wrong. Quantisation noise (uniform) has a
lighter tail than a Gaussian, so for 8-bit targets the rule is conservative.

Usable samples are those with non-zero weight inside the mask; a censored sample (clipped at the
top or at 0) counts only where the model is on its wrong side (where it contributes a residual),
since elsewhere it carries no rounding error to measure.

When the fit is not explained, `describe` says by how much (RMS residual against RMS noise) and
where the residual concentrates: the fewest pixels that hold half of chi^2 (their share of the
image and their bounding box) and each channel's share.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Goodness", "goodness_of_fit", "inflate", "QUANTILE"]

QUANTILE = 0.999


@dataclasses.dataclass(frozen=True)
class Goodness:
    """The chi-squared test of a fit.

    Attributes:
        chi2: sum of the squared whitened residuals over the usable samples.
        samples: N, the usable samples (censored ones only where they contribute).
        dof: N - p.
        reduced_chi2: chi2 / dof (NaN when dof <= 0).
        limit: the largest reduced chi^2 accepted, chi2.ppf(QUANTILE, dof) / dof.
        explained: reduced_chi2 <= limit (None when dof <= 0).
        rms_residual: RMS of model - target over the usable samples, in the target's units.
        rms_noise: RMS of the noise sigma over the same samples.
        where: a sentence saying where chi^2 concentrates (pixels, channels); empty when the
            fit is explained (the sort it needs is skipped).
    """

    chi2: float
    samples: int
    dof: int
    reduced_chi2: float
    limit: float
    explained: bool | None
    rms_residual: float
    rms_noise: float
    where: str

    def describe(self) -> str:
        """One sentence: explained or not, and by how much."""
        head = (f"reduced chi^2 {self.reduced_chi2:.4g} over {self.samples} samples "
                f"(99.9% limit {self.limit:.4g}); RMS residual {self.rms_residual:.3g} against "
                f"noise {self.rms_noise:.3g}")
        if self.explained is None:
            return f"too few samples to test the fit: {head}"
        if self.explained:
            return f"the model explains the target: {head}"
        return f"the model does not explain the target: {head}; {self.where}"


def _where(contrib: np.ndarray) -> str:
    """Where chi^2 (per-sample contributions, image-shaped) concentrates."""
    total = float(contrib.sum())
    if not total > 0:
        return "no residual"
    parts = []
    if contrib.ndim >= 2:
        # pixels: the two axes before the channels (earlier axes, e.g. a batch, stack as rows)
        pix = contrib.sum(axis=-1) if contrib.ndim >= 3 else contrib
        pix = pix.reshape(-1, pix.shape[-1])
        flat = pix.ravel()
        order = np.argsort(flat, kind="stable")[::-1]
        k = min(int(np.searchsorted(np.cumsum(flat[order]), 0.5 * total)) + 1, flat.size)
        rows, cols = np.unravel_index(order[:k], pix.shape)
        parts.append(f"half of chi^2 lies in {k} pixel{'s' if k != 1 else ''} "
                     f"({100.0 * k / flat.size:.2g}% of the image), rows {rows.min()}-"
                     f"{rows.max()}, columns {cols.min()}-{cols.max()}")
    if contrib.ndim >= 3 and contrib.shape[-1] > 1:
        share = contrib.reshape(-1, contrib.shape[-1]).sum(0) / total
        names = "RGBA" if contrib.shape[-1] <= 4 else None
        parts.append("by channel " + ", ".join(
            f"{names[c] if names else c} {100.0 * share[c]:.0f}%" for c in range(share.size)))
    return "; ".join(parts)


def goodness_of_fit(residual, scale, noise, censor, p: int,
                    quantile: float = QUANTILE) -> Goodness:
    """The chi-squared test of a fit from its residuals at the solution.

    Args:
        residual: model - target per sample (censoring applied: 0 where a censored sample is
            satisfied), in the target's units; any shape, e.g. (H, W, C).
        scale: sqrt(weight) * mask / sigma per sample (same shape): the whitening of the fit.
        noise: sigma per sample (broadcastable).
        censor: the target's censoring (int8, broadcastable) or None: a censored sample whose
            residual is 0 (the model on its right side) does not count.
        p: the number of determined parameters.
        quantile: the acceptance quantile of the chi-squared law.
    """
    # chi2.ppf(q, k) = 2 P^-1(k/2, q): scipy.special's inverse regularized gamma (importing
    # scipy.stats for it costs seconds)
    from scipy.special import gammaincinv

    r = np.asarray(residual, dtype=np.float64)
    sc = np.broadcast_to(np.asarray(scale, dtype=np.float64), r.shape)
    sig = np.broadcast_to(np.asarray(noise, dtype=np.float64), r.shape)
    use = sc != 0
    if censor is not None:
        use &= ~((np.broadcast_to(np.asarray(censor), r.shape) != 0) & (r == 0))
    contrib = np.where(use, (r * sc) ** 2, 0.0)
    chi2 = float(contrib.sum())
    n = int(use.sum())
    dof = n - int(p)
    if dof > 0:
        red = chi2 / dof
        limit = float(2.0 * gammaincinv(0.5 * dof, quantile) / dof)
        explained = bool(red <= limit)
    else:
        red, limit, explained = float("nan"), float("nan"), None
    rms_r = float(np.sqrt(np.mean(r[use] ** 2))) if n else float("nan")
    rms_s = float(np.sqrt(np.mean(sig[use] ** 2))) if n else float("nan")
    # where the residual concentrates: worth its sort only when the fit is rejected
    return Goodness(chi2=chi2, samples=n, dof=dof, reduced_chi2=red, limit=limit,
                    explained=explained, rms_residual=rms_r, rms_noise=rms_s,
                    where=_where(contrib) if explained is False else "")


def inflate(covariance, stderr, good: Goodness | None):
    """(covariance, stderr, inflated): scaled by the reduced chi^2 (stderr by its square root)
    when `good` says the model does not explain the target (scipy's
    curve_fit(absolute_sigma=False) scaling: honest only to first order), else unchanged."""
    if good is None or good.explained is not False or not np.isfinite(good.reduced_chi2):
        return covariance, stderr, False
    import jax

    root = float(np.sqrt(good.reduced_chi2))
    return (covariance * good.reduced_chi2,
            jax.tree_util.tree_map(lambda e: e * root, stderr), True)
