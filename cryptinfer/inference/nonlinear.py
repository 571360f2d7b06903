"""Nonlinear least-squares fits: ``gamma_max`` on a gel, or several parameters at once.

The misfit of parameters ``theta`` against ``P`` crypts' profiles ``T_i`` (kPa) is

``r_ik(theta) = sqrt(w_ik) (m_k(theta) - T_ik)``,  ``w_ik = 1 / sd_ik^2`` (1 without sd),

minimised by :func:`scipy.optimize.least_squares` (trust-region reflective, bounds) with the
Jacobian ``dm/dtheta`` from forward sensitivities of the equilibrium (:mod:`.implicit`), every
relax warm-started from the nearest equilibrium computed so far (:class:`.ForwardModel`).

Uncertainty, side by side (docs/inference.md):

* **across crypts**: each crypt fitted on its own (warm-started from the pooled estimate);
  the standard deviation of those estimates and its standard error of the mean;
* **bootstrap over crypts**, linearised: each resample's pooled estimate is one Gauss-Newton
  step from the pooled fit with the pooled Jacobian (no relax per resample);
* **Gauss-Newton (Laplace)**: ``cov = s^2 (J^T W J)^-1`` with ``s^2`` the reduced chi-square,
  the parameter correlation matrix, and the condition number of the Jacobian with columns
  scaled by the parameter values (the factor by which a relative error of the data can
  grow in the parameters). A condition number above :data:`COND_LIMIT` means the data
  cannot tell the parameters apart whatever the residual (noise-free data have a zero
  residual and so a zero standard error, but not a trustworthy estimate); a standard error
  above :data:`REL_SE_LIMIT` of the value means the noise cannot. Either way the result
  says ``identifiable = False`` and why.
"""
from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np
import scipy.optimize as so

from .datasets import TractionDataset
from .forward import ForwardModel

__all__ = ["NonlinearFit", "fit_nonlinear", "COND_LIMIT", "REL_SE_LIMIT", "DEFAULT_BOUNDS"]

log = logging.getLogger(__name__)

#: condition number of the parameter-scaled Jacobian above which parameters are not identifiable
COND_LIMIT = 1e3
#: Gauss-Newton standard error, relative to the value, above which a parameter is not determined
REL_SE_LIMIT = 0.5
#: default (low, high) bounds per parameter
DEFAULT_BOUNDS = {"gamma_max": (1e-3, 1e3), "E_kPa": (1e-3, 1e4), "lateral": (1e-3, 10.0)}


@dataclass
class NonlinearFit:
    """Result of :func:`fit_nonlinear`.

    names : fitted parameter names; pooled : (P_theta,) joint estimate; se_gauss_newton :
    (P_theta,) Laplace standard errors; covariance, correlation : (P_theta, P_theta);
    condition : condition number of the scaled Jacobian; identifiable : bool, with
    ``identifiability`` the reason when False; per_crypt : (P, P_theta) single-crypt
    estimates (None if not asked); sd, se : (P_theta,) across-crypt spread and its standard
    error; bootstrap : per parameter ``low``, ``high``, ``level``, ``n``, ``seed`` (linearised);
    model_profile : (M,) kPa at the pooled estimate; residuals : (P, M) data minus model;
    chi2_reduced; history : one dict per evaluation (values, cost); success, message, nfev,
    n_relax.
    """

    names: list
    pooled: np.ndarray
    se_gauss_newton: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    condition: float
    identifiable: bool
    identifiability: str
    per_crypt: np.ndarray | None
    sd: np.ndarray
    se: np.ndarray
    bootstrap: dict | None
    model_profile: np.ndarray
    residuals: np.ndarray
    chi2_reduced: float
    history: list
    success: bool
    message: str
    nfev: int
    n_relax: int

    def summary(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def _weights(data: TractionDataset) -> np.ndarray:
    return np.ones_like(data.T) if data.sd is None else 1.0 / data.sd**2


def _least_squares(fm: ForwardModel, names, T, w, start, bounds, max_nfev, history, label, progress):
    sw = np.sqrt(w)
    cache = {}

    def evaluate(p):
        key = tuple(np.round(p, 15))
        if key not in cache:
            vals = dict(zip(names, map(float, p)))
            m, J = fm.profile_and_jacobian(vals, names)
            cache.clear()
            cache[key] = (m, J)
            cost = 0.5 * float((w * (m[None, :] - T) ** 2).sum())
            history.append({"fit": label, "values": vals, "cost": cost})
            if progress:
                progress(f"{label} eval {len(history):3d}: " + ", ".join(f"{k} = {v:.6g}" for k, v in vals.items())
                         + f", cost = {cost:.6g}")
        return cache[key]

    def fun(p):
        m, _ = evaluate(p)
        return (sw * (m[None, :] - T)).ravel()

    def jac(p):
        _, J = evaluate(p)
        return (sw[:, :, None] * J[None, :, :]).reshape(-1, len(names))

    lo = np.array([bounds[k][0] for k in names])
    hi = np.array([bounds[k][1] for k in names])
    x0 = np.clip(np.asarray(start, dtype=np.float64), lo, hi)
    return so.least_squares(fun, x0, jac=jac, bounds=(lo, hi), x_scale=np.abs(x0) + 1e-12, method="trf",
                            xtol=1e-9, ftol=1e-12, gtol=1e-10, max_nfev=max_nfev)


def fit_nonlinear(fm: ForwardModel, data: TractionDataset, names: Sequence[str],
                  start: Mapping[str, float] | None = None, bounds: Mapping[str, tuple] | None = None,
                  per_crypt: bool = True, bootstrap: int = 0, seed: int = 0, level: float = 0.95,
                  max_nfev: int = 30, progress=None) -> NonlinearFit:
    """Fit ``names`` (a subset of the scene's parameters) to ``data``.

    Parameters
    ----------
    fm : the forward model (its data radii must be ``data.r``).
    data : the measured normal-traction profiles (P, M), kPa.
    names : parameters to fit (:data:`~.parameters.PARAMETERS`).
    start : start values (default: the scene's values).
    bounds : (low, high) per parameter (default :data:`DEFAULT_BOUNDS`, else (0, inf)).
    per_crypt : also fit each crypt on its own (the across-crypt spread; P more fits).
    bootstrap, seed, level : linearised bootstrap over crypts.
    max_nfev : evaluations per fit. progress : called with one line per evaluation.
    """
    names = list(names)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"names must be distinct parameter names, got {names}")
    for k in names:
        fm.parameters._check_name(k)
    if data.r.shape != fm.r.shape or not np.allclose(data.r, fm.r):
        raise ValueError("the forward model was built for other data radii")
    b = {k: (bounds or {}).get(k, DEFAULT_BOUNDS.get(k, (0.0, np.inf))) for k in names}
    s0 = fm.parameters.values()
    p0 = [float((start or {}).get(k, s0[k])) for k in names]
    T, w = data.T, _weights(data)
    history: list = []
    r = _least_squares(fm, names, T, w, p0, b, max_nfev, history, "pooled", progress)
    theta = r.x
    m, J = fm.profile_and_jacobian(dict(zip(names, theta)), names)
    P, M = T.shape
    res = T - m[None, :]
    dof = max(T.size - len(names), 1)
    chi2 = float((w * res**2).sum() / dof)
    A = np.einsum("pm,mi,mj->ij", w, J, J)
    scale = np.abs(theta) + 1e-300
    Js = np.sqrt(w.sum(0))[:, None] * J * scale[None, :]
    sv = np.linalg.svd(Js, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    try:
        Ainv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        Ainv = np.full((len(names),) * 2, np.inf)
    cov = chi2 * Ainv
    se_gn = np.sqrt(np.abs(np.diag(cov)))
    d = np.sqrt(np.abs(np.diag(Ainv)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = Ainv / np.outer(d, d)
    reasons = []
    if not cond <= COND_LIMIT:
        reasons.append(f"the Jacobian scaled by the parameter values has condition number {cond:.3g} > {COND_LIMIT:g}")
    rel = se_gn / scale
    if np.any(rel > REL_SE_LIMIT):
        j = int(np.argmax(rel))
        reasons.append(f"the Gauss-Newton standard error of {names[j]} is {100 * rel[j]:.3g}% of its value")
    identifiable = not reasons
    why = "" if identifiable else ("not identifiable from these data: " + "; ".join(reasons)
                                   + " (fix some parameters, or add data that constrain them)")
    if not identifiable:
        log.warning("%s", why)
    pc = None
    if per_crypt and P > 1:
        pc = np.empty((P, len(names)))
        for i in range(P):
            ri = _least_squares(fm, names, T[i:i + 1], w[i:i + 1], theta, b, max_nfev, history, f"crypt {i + 1}/{P}",
                                progress)
            pc[i] = ri.x
        sd = pc.std(0, ddof=1)
        se = sd / math.sqrt(P)
    else:
        sd = se = np.full(len(names), np.nan)
    boot = None
    if bootstrap:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, P, size=(int(bootstrap), P))
        gk = np.einsum("pm,mi,pm->pi", w, J, res)           # per crypt J^T W r
        Ak = np.einsum("pm,mi,mj->pij", w, J, J)             # per crypt J^T W J
        est = np.empty((int(bootstrap), len(names)))
        for b_, ix in enumerate(idx):
            est[b_] = theta + np.linalg.lstsq(Ak[ix].sum(0), gk[ix].sum(0), rcond=None)[0]
        a = (1 - level) / 2
        lo, hi = np.quantile(est, [a, 1 - a], axis=0)
        boot = {k: {"low": float(lo[j]), "high": float(hi[j]), "level": float(level), "n": int(bootstrap),
                    "seed": int(seed), "method": "linearised (one Gauss-Newton step per resample)"}
                for j, k in enumerate(names)}
    return NonlinearFit(names=names, pooled=theta, se_gauss_newton=se_gn, covariance=cov, correlation=corr,
                        condition=cond, identifiable=identifiable, identifiability=why, per_crypt=pc, sd=sd, se=se,
                        bootstrap=boot, model_profile=m, residuals=res, chi2_reduced=chi2, history=history,
                        success=bool(r.success), message=str(r.message), nfev=int(r.nfev), n_relax=fm.n_relax)
