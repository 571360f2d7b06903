"""An ensemble of model crypts standing in for the single one in a rigid ``gamma_max`` fit.

The details of the model's traction profile depend on the tension pattern, which a lab
knows only up to its spread; an ensemble (:mod:`cryptinfer.ensemble`) draws the patterns.
Each member ``j`` is fitted to the same data (:func:`~cryptinfer.inference.rigid.fit_rigid`:
one relax, the closed-form fit), giving its pooled estimate ``g_j`` and the standard error
``s_j`` of the mean over crypts (the data's spread, seen through member ``j``'s profile).
The two sources of spread combine by the law of total variance: the estimate is the mean
``g = mean_j g_j``, and

``SE_total^2 = mean_j s_j^2 + var_j g_j``

(the first term the data's, the second the pattern's: the variance of the estimate across
equally likely patterns, ddof 1), with a normal interval ``g +- z SE_total``.
"""
from __future__ import annotations

import math

import numpy as np

from ..ensemble import EnsembleSpec, members
from ..scene import Scene
from .rigid import fit_rigid

__all__ = ["fit_rigid_ensemble"]


def fit_rigid_ensemble(scene: Scene, data, spec: EnsembleSpec, filter_width: float | None = None,
                       level: float = 0.95, progress=None) -> dict:
    """Fit ``gamma_max`` (mN/m) with each member of ``spec`` on ``scene`` and combine (module docstring).

    Returns a dict: ``members`` (index, overrides, ``gamma_max_mN_per_m``, ``se_mN_per_m``,
    or ``error`` for a member whose relax failed), ``gamma_max_mN_per_m`` (the mean over the
    members that converged), ``se_data_mN_per_m`` (``sqrt(mean s_j^2)``),
    ``sd_pattern_mN_per_m`` (``sd_j g_j``), ``se_total_mN_per_m``, ``interval`` (``low``,
    ``high``, ``level``; NaN with a single crypt, which has no data SE) and
    ``n_members``/``n_converged``. Raises ValueError for a sweep (one scene is fitted, not a
    family) or when fewer than two members converge.
    """
    if spec.sweep is not None:
        raise ValueError("an ensemble fit draws patterns of one scene: remove the sweep")
    from statistics import NormalDist
    rows = []
    for m in members(scene, spec):
        try:
            f = fit_rigid(m["scene"], data, filter_width=filter_width).fit
            rows.append({"index": m["index"], "overrides": m["overrides"], "gamma_max_mN_per_m": float(f.pooled),
                         "se_mN_per_m": float(f.se)})
        except Exception as exc:   # a member that does not converge or is refused; the others go on
            rows.append({"index": m["index"], "overrides": m["overrides"], "error": f"{type(exc).__name__}: {exc}"})
        if progress:
            r = rows[-1]
            progress(f"member {m['index'] + 1}/{spec.n}: " + (f"gamma_max = {r['gamma_max_mN_per_m']:.4g} mN/m"
                                                           if "error" not in r else f"FAILED: {r['error']}"))
    ok = [r for r in rows if "error" not in r]
    if len(ok) < 2:
        raise ValueError(f"only {len(ok)} of {len(rows)} ensemble members converged: no pattern spread to combine")
    g = np.array([r["gamma_max_mN_per_m"] for r in ok])
    s = np.array([r["se_mN_per_m"] for r in ok])
    se_data = float(np.sqrt(np.mean(s**2)))   # NaN with one crypt: no data spread to combine
    sd_pat = float(g.std(ddof=1))
    se_tot = math.sqrt(se_data**2 + sd_pat**2) if math.isfinite(se_data) else float("nan")
    z = NormalDist().inv_cdf(0.5 + level / 2)
    est = float(g.mean())
    return {"members": rows, "n_members": len(rows), "n_converged": len(ok), "gamma_max_mN_per_m": est,
            "se_data_mN_per_m": se_data, "sd_pattern_mN_per_m": sd_pat, "se_total_mN_per_m": se_tot,
            "interval": {"low": est - z * se_tot, "high": est + z * se_tot, "level": level},
            "spec": spec.to_dict(),
            "combination": "SE_total^2 = mean_j SE_j^2 (data, through member j) + var_j g_j (pattern, ddof 1)"}
