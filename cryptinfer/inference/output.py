"""Files of ``cryptinfer fit``: ``fit.json``, ``fit.h5`` and ``fit.png`` in one directory.

Layout (docs/inference.md):

* ``fit.json`` -- ``gamma_max_mN_per_m`` (pooled), ``gamma_max_sd_mN_per_m`` (across crypts),
  ``gamma_max_se_mN_per_m`` (their standard error of the mean), ``gamma_max_se_gauss_newton_mN_per_m``,
  ``bootstrap`` (``low``, ``high``, ``level``, ``n``, ``seed``), ``per_crypt`` (``name``,
  ``gamma_max_mN_per_m``), ``parameters``, the resolved scene, data files, units, signs and versions;
  a nonlinear fit adds ``correlation``, ``condition_number``, ``identifiable`` and ``identifiability``;
* ``fit.h5`` -- ``data/{r, T, sd, names, sources}``; a rigid ``gamma_max`` fit:
  ``model/profile_per_mN_per_m``, ``fit/{per_crypt, fitted, residuals}`` and the relax's
  outer-step history (``optimiser/*``); a nonlinear fit: ``model/profile``, ``fit/{names,
  pooled, se_gauss_newton, covariance, correlation, residuals, per_crypt}`` and every
  evaluation of the optimiser (``optimiser/{fit, values, cost}``); both
  ``equilibrium/{reference_positions, final_positions}``; units as dataset attributes;
* ``fit.png`` -- data (mean and SD band over crypts), each crypt, and the fitted model.

All three are written to temporary files beside their targets and moved into place together.
"""
from __future__ import annotations

import json
import logging
import os
import time

import numpy as np

from ..h5io import write_flat
from ..io import atomic_replace, tmp_beside, versions
from ..scene.run import SIGNS

log = logging.getLogger(__name__)

__all__ = ["fit_summary", "nonlinear_summary", "rigid_arrays", "nonlinear_arrays", "write_fit"]


def fit_summary(out, data, scene, options: dict) -> dict:
    """The JSON-able record of a rigid fit (``out`` from :func:`~cryptinfer.inference.rigid.fit_rigid`)."""
    fit = out.fit
    return {
        "gamma_max_mN_per_m": fit.pooled,
        "gamma_max_sd_mN_per_m": fit.sd,
        "gamma_max_se_mN_per_m": fit.se,
        "gamma_max_se_gauss_newton_mN_per_m": fit.se_gauss_newton,
        "bootstrap": fit.bootstrap,
        "per_crypt": [{"name": n, "gamma_max_mN_per_m": float(g)} for n, g in zip(data.names, fit.per_crypt)],
        "parameters": {"gamma_max": {"value": fit.pooled, "se": fit.se, "unit": "mN/m",
                                     "se_method": "standard error of the mean of the per-crypt estimates"}},
        "n_crypts": data.n_crypts,
        "chi2_reduced": fit.chi2_reduced,
        "substrate": "rigid",
        "method": "weighted linear least squares (tractions are proportional to gamma_max on a rigid substrate)",
        "filter_width_um": out.filter_width_um,
        "patch_radius_um": out.patch_radius_um,
        "data_files": sorted(set(data.sources)),
        "relax": {"success": bool(out.sim.result.success), "message": out.sim.result.message,
                  "outer_steps": int(out.sim.result.n_outer), "wall_time_s": float(out.sim.result.wall_time)},
        "scene": scene.to_dict(),
        "options": options,
        "units": {"gamma_max": "mN/m (= nN/um)", "traction": "kPa (= nN/um^2)", "length": "um"},
        "signs": {"normal_traction": SIGNS["normal_traction"]},
        "versions": versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def nonlinear_summary(fm, fit, data, scene, options: dict, filter_width: float, patch_radius: float) -> dict:
    """The JSON-able record of a nonlinear fit (:func:`~cryptinfer.inference.nonlinear.fit_nonlinear`)."""
    from .parameters import UNITS
    names, j = fit.names, {k: i for i, k in enumerate(fit.names)}
    fixed = fm.parameters.values()

    def col(a, k):
        return None if a is None or k not in j else float(np.asarray(a)[j[k]])

    params = {k: {"value": float(fit.pooled[j[k]]), "se": float(fit.se_gauss_newton[j[k]]),
                  "se_method": "Gauss-Newton (Laplace)", "sd_across_crypts": col(fit.sd, k),
                  "se_of_mean_across_crypts": col(fit.se, k), "unit": UNITS[k]} for k in names}
    g = "gamma_max" in j
    per = []
    for i, n in enumerate(data.names):
        row = {"name": n}
        if fit.per_crypt is not None:
            row.update({k if k != "gamma_max" else "gamma_max_mN_per_m": float(fit.per_crypt[i, j[k]]) for k in names})
        per.append(row)
    return {
        "gamma_max_mN_per_m": float(fit.pooled[j["gamma_max"]]) if g else float(fixed["gamma_max"]),
        "gamma_max_fitted": g,
        "gamma_max_sd_mN_per_m": col(fit.sd, "gamma_max"),
        "gamma_max_se_mN_per_m": col(fit.se, "gamma_max"),
        "gamma_max_se_gauss_newton_mN_per_m": col(fit.se_gauss_newton, "gamma_max"),
        "bootstrap": None if fit.bootstrap is None or not g else fit.bootstrap["gamma_max"],
        "bootstrap_all": fit.bootstrap,
        "per_crypt": per,
        "parameters": params,
        "correlation": np.asarray(fit.correlation).tolist(),
        "condition_number": fit.condition,
        "identifiable": fit.identifiable,
        "identifiability": fit.identifiability,
        "n_crypts": data.n_crypts,
        "chi2_reduced": fit.chi2_reduced,
        "substrate": scene.substrate.kind,
        "method": "nonlinear least squares (scipy least_squares, trust-region reflective) with the Jacobian from "
                  "forward sensitivities of the equilibrium",
        "optimiser": {"success": fit.success, "message": fit.message, "evaluations": fit.nfev,
                      "relaxes": fit.n_relax},
        "filter_width_um": filter_width,
        "patch_radius_um": patch_radius,
        "data_files": sorted(set(data.sources)),
        "scene": scene.to_dict(),
        "options": options,
        "units": {"gamma_max": "mN/m (= nN/um)", "traction": "kPa (= nN/um^2)", "length": "um",
                  **{k: UNITS[k] for k in names}},
        "signs": {"normal_traction": SIGNS["normal_traction"]},
        "versions": versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _png(path, data, model, label, note="") -> str | None:
    try:
        from ..plots import _figure
        fig = _figure(figsize=(6.4, 4.2))
    except RuntimeError as exc:
        log.warning("%s: no fit.png", exc)
        return None
    tmp = tmp_beside(path, ".png")
    try:
        ax = fig.add_subplot(111)
        r, T = data.r, 1e3 * data.T
        for t in T:
            ax.plot(r, t, color="0.75", lw=0.8)
        mean, sd = T.mean(0), T.std(0, ddof=1) if T.shape[0] > 1 else np.zeros(T.shape[1])
        ax.fill_between(r, mean - sd, mean + sd, color="C0", alpha=0.25, label="data mean +- SD")
        ax.plot(r, mean, color="C0", lw=2, label=f"data mean ({data.n_crypts} crypts)")
        ax.plot(r, 1e3 * np.asarray(model), color="C3", lw=2, label=label)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("r (um)")
        ax.set_ylabel("normal traction (Pa), + = pushing")
        if note:
            ax.set_title(note, fontsize=8, color="C3")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(tmp, dpi=110, format="png")
    except Exception:
        os.unlink(tmp)
        raise
    return tmp


def rigid_arrays(out, data) -> tuple[dict, dict, np.ndarray, str]:
    """``(datasets, units, model profile, label)`` of a rigid linear fit for :func:`write_fit`."""
    fit, sim = out.fit, out.sim
    res = sim.result
    hist = res.history
    ds = {"model/profile_per_mN_per_m": fit.model_profile,
          "fit/per_crypt": fit.per_crypt, "fit/fitted": fit.fitted, "fit/residuals": fit.residuals,
          "equilibrium/reference_positions": np.asarray(sim.mono.X),
          "equilibrium/final_positions": res.x.detach().cpu().double().numpy(),
          "optimiser/energy": np.array([h["energy"] for h in hist]),
          "optimiser/grad_max": np.array([h["grad_max"] for h in hist]),
          "optimiser/step_max": np.array([h["step_max"] for h in hist])}
    units = {"model/profile_per_mN_per_m": "kPa per mN/m", "fit/per_crypt": "mN/m", "fit/fitted": "kPa",
             "fit/residuals": "kPa", "equilibrium/reference_positions": "um", "equilibrium/final_positions": "um",
             "optimiser/energy": "nN um", "optimiser/grad_max": "nN", "optimiser/step_max": "um"}
    return ds, units, fit.pooled * fit.model_profile, f"model, gamma_max = {fit.pooled:.3g} mN/m"


def nonlinear_arrays(fm, fit) -> tuple[dict, dict, np.ndarray, str]:
    """``(datasets, units, model profile, label)`` of a nonlinear fit for :func:`write_fit`."""
    eq = fm.equilibrium(dict(zip(fit.names, fit.pooled)))
    x0 = fm.model.x0().detach().cpu().double().numpy() if fm.gel else np.asarray(fm.sim.mono.X)
    ds = {"model/profile": fit.model_profile, "fit/names": np.array(fit.names), "fit/pooled": fit.pooled,
          "fit/se_gauss_newton": fit.se_gauss_newton, "fit/covariance": fit.covariance,
          "fit/correlation": fit.correlation, "fit/residuals": fit.residuals,
          "equilibrium/reference_positions": x0, "equilibrium/final_positions": eq.x.detach().cpu().double().numpy(),
          "optimiser/cost": np.array([h["cost"] for h in fit.history]),
          "optimiser/fit": np.array([h["fit"] for h in fit.history]),
          "optimiser/values": np.array([[h["values"][k] for k in fit.names] for h in fit.history])}
    if fit.per_crypt is not None:
        ds["fit/per_crypt"] = fit.per_crypt
    units = {"model/profile": "kPa", "fit/residuals": "kPa", "equilibrium/reference_positions": "um",
             "equilibrium/final_positions": "um", "optimiser/cost": "1 (0.5 sum w r^2)",
             "fit/pooled": "see /fit/names and fit.json units"}
    label = "model, " + ", ".join(f"{k} = {v:.3g}" for k, v in zip(fit.names, fit.pooled))
    return ds, units, fit.model_profile, label


def write_fit(out_dir, data, summary: dict, arrays, png: bool = True) -> list[str]:
    """Write ``fit.json``, ``fit.h5`` (and ``fit.png``) into ``out_dir`` atomically; returns the paths.

    ``arrays``: ``(datasets, units, model profile (M,) kPa, legend label)`` from
    :func:`rigid_arrays` or :func:`nonlinear_arrays`.
    """
    os.makedirs(out_dir, exist_ok=True)
    extra, extra_units, model, label = arrays
    paths = {k: os.path.join(out_dir, f"fit.{k}") for k in ("json", "h5", "png")}
    ds = {"data/r": data.r, "data/T": data.T, "data/sd": data.sd, "data/names": np.array(data.names),
          "data/sources": np.array(data.sources), **extra}
    units = {"data/r": "um", "data/T": "kPa", "data/sd": "kPa", **extra_units}
    attrs = {"software": "cryptinfer.inference", "summary": json.dumps(summary, default=float)}
    note = "" if summary.get("identifiable", True) else "NOT IDENTIFIABLE: " + summary.get("identifiability", "")[:90]
    tmp_json = tmp_beside(paths["json"], ".json")
    with open(tmp_json, "w", encoding="utf-8") as fh:
        json.dump(summary, fh, indent=2, default=float)
    pairs = [(tmp_json, paths["json"])]
    try:
        pairs.append((write_flat(paths["h5"], ds, attrs, units), paths["h5"]))
        if png:
            pairs.append((_png(paths["png"], data, model, label, note), paths["png"]))
    except BaseException:
        for t, _ in pairs:
            if t is not None and os.path.exists(t):
                os.unlink(t)
        raise
    atomic_replace(pairs)   # (results get the mode of a new file under the umask)
    if not any(p == paths["png"] and t is not None for t, p in pairs) and os.path.exists(paths["png"]):
        os.unlink(paths["png"])   # a figure of an earlier fit must not sit beside this one
    return [p for t, p in pairs if t is not None]
