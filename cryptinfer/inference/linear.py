"""``gamma_max`` from normal tractions on a rigid substrate: a weighted linear least-squares fit.

On a rigid substrate every tension and the volume stiffness scale with ``gamma_max``
(``kappa_phys = kappa gamma_max / w^4``), so the energy is ``gamma_max`` times a fixed
function of the positions: the equilibrium shape does not depend on ``gamma_max`` and the
tractions are proportional to it (``tests/test_inference.py`` checks both). One relax gives
the model's profile per unit tension, ``m(r)`` (kPa per mN/m), and a crypt's data ``T_i(r)``
(kPa) fit ``T_i ~ g_i m`` in closed form:

``g_i = sum_k w_ik m_k T_ik / sum_k w_ik m_k^2``, ``w_ik = 1 / sd_ik^2`` (1 without sd).

Three uncertainty estimates are reported side by side (docs/inference.md):

* **across crypts**: the per-crypt estimates' standard deviation ``sd`` (the spread a lab
  reports, crypt-to-crypt variation plus noise) and the standard error of their mean,
  ``sd / sqrt(P)``;
* **bootstrap over crypts**: resample crypts with replacement, refit the pooled estimate,
  take percentiles (reproducible with ``seed``); it needs no relax;
* **Gauss-Newton (Laplace)**: the curvature of the pooled least-squares misfit,
  ``se = sqrt(s^2 / sum w m^2)`` with ``s^2`` the reduced chi-square (the residual variance
  without sd). It treats every bin of every crypt as an independent measurement of one
  common ``gamma_max``: it ignores crypt-to-crypt variation and the spatial correlation of
  TFM noise, so it is smaller than the other two whenever crypts truly differ.

The pooled estimate is the joint fit of all crypts (``sum_ik w m T / sum_ik w m^2``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .datasets import TractionDataset

__all__ = ["LinearFit", "fit_gamma_max_linear", "bootstrap_pooled"]


@dataclass(frozen=True)
class LinearFit:
    """Result of :func:`fit_gamma_max_linear` (tensions in mN/m).

    per_crypt : (P,) estimates ``g_i``; pooled : joint estimate; sd : standard deviation of
    ``per_crypt`` (ddof 1; NaN for one crypt); se : ``sd / sqrt(P)``; se_gauss_newton :
    Laplace standard error of ``pooled``; bootstrap : dict ``low``, ``high``, ``level``,
    ``n``, ``seed`` (None if not asked for); chi2_reduced : the pooled fit's reduced
    chi-square (with sd) or residual variance in kPa^2 (without); model_profile : (M,) kPa per
    mN/m; fitted : (P, M) ``per_crypt[:, None] * model_profile``; residuals : data minus fitted.
    """

    per_crypt: np.ndarray
    pooled: float
    sd: float
    se: float
    se_gauss_newton: float
    bootstrap: dict | None
    chi2_reduced: float
    model_profile: np.ndarray
    fitted: np.ndarray
    residuals: np.ndarray

    def summary(self) -> dict:
        """JSON-able scalars (arrays as lists)."""
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def _weights(data: TractionDataset) -> np.ndarray:
    return np.ones_like(data.T) if data.sd is None else 1.0 / data.sd**2


def _pooled(m, T, w) -> float:
    return float((w * m * T).sum() / (w * m * m).sum())


def bootstrap_pooled(model_profile, data: TractionDataset, n: int, seed: int = 0, level: float = 0.95) -> dict:
    """Percentile bootstrap of the pooled estimate over crypts.

    ``n`` resamples of ``P`` crypts drawn with replacement (``numpy.random.default_rng(seed)``),
    each refitted jointly. Returns ``low``, ``high`` (the ``(1 - level)/2`` and
    ``(1 + level)/2`` percentiles, mN/m), ``level``, ``n``, ``seed`` and ``sd`` (the
    standard deviation of the resampled estimates).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"bootstrap n must be an integer >= 1, got {n!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    m = np.asarray(model_profile, dtype=np.float64)
    w = _weights(data)
    num = (w * m * data.T).sum(1)   # (P,) per-crypt sums: a resample is an index sum
    den = (w * m * m).sum(1)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, data.n_crypts, size=(int(n), data.n_crypts))
    est = num[idx].sum(1) / den[idx].sum(1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(est, [a, 1.0 - a])
    return {"low": float(lo), "high": float(hi), "level": float(level), "n": int(n), "seed": int(seed),
            "sd": float(est.std(ddof=1)) if n > 1 else float("nan")}


def fit_gamma_max_linear(model_profile, data: TractionDataset, bootstrap: int = 0, seed: int = 0,
                         level: float = 0.95) -> LinearFit:
    """Fit ``gamma_max`` (mN/m) per crypt and pooled, with three uncertainty estimates.

    Parameters
    ----------
    model_profile : (M,) the model's normal-traction profile at ``gamma_max = 1`` mN/m, at
        the data radii (kPa per mN/m; :func:`~cryptinfer.inference.observe.observe_normal_traction`
        of a relax divided by its ``gamma_max``).
    data : the measured profiles (P, M), kPa.
    bootstrap : number of bootstrap resamples (0: none). seed, level : of the bootstrap.

    Returns
    -------
    LinearFit
    """
    m = np.asarray(model_profile, dtype=np.float64)
    if m.shape != (data.T.shape[1],):
        raise ValueError(f"model_profile must have shape ({data.T.shape[1]},) like the data radii, got {m.shape}")
    if not np.isfinite(m).all() or not np.any(m != 0):
        raise ValueError("the model profile is zero or not finite: the data cannot scale it")
    w = _weights(data)
    den = (w * m * m).sum(1)
    g = (w * m * data.T).sum(1) / den
    P = data.n_crypts
    pooled = _pooled(m, data.T, w)
    sd = float(g.std(ddof=1)) if P > 1 else float("nan")
    fitted = g[:, None] * m[None, :]
    res_pooled = data.T - pooled * m[None, :]
    dof = max(data.T.size - 1, 1)
    chi2 = float((w * res_pooled**2).sum() / dof)
    se_gn = math.sqrt(chi2 / float((w * m * m).sum()))
    boot = bootstrap_pooled(m, data, bootstrap, seed, level) if bootstrap else None
    return LinearFit(per_crypt=g, pooled=pooled, sd=sd, se=sd / math.sqrt(P) if P > 1 else float("nan"),
                     se_gauss_newton=se_gn, bootstrap=boot, chi2_reduced=chi2, model_profile=m,
                     fitted=fitted, residuals=data.T - fitted)
