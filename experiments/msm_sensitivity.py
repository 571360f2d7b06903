"""Sensitivity of axisymmetric MSM tensions to the elastic constants (note, Suppl. 2).

Physics: eq. (9) of Supplementary note 2 (docs/msm.md) is solved for a crypt-like
radial traction profile T_r(r) (kPa; exerted by the cells on the substrate, positive
outward): an inward pull inside the crypt and an outward ring around it.  The note reports
that the tensions (sigma_0 chosen so that min sigma_rr = 0) are insensitive to lam/mu once
lam >~ 3 mu, and to lam, mu being 10x and 20x larger inside the crypt.  This script
measures both: sigma_rr, sigma_tt for lam/mu in [1, 100] against the reference lam = 10 mu,
and for crypt/outside stiffness ratios 10 and 20 (node on the crypt radius, per-element
moduli) against the homogeneous reference.

Reproduce (writes table.md, results.json, msm_sensitivity.png):

    python experiments/msm_sensitivity.py --out experiments/results/msm_sensitivity

Smoke size (used by the tests): ``main(out_dir=..., smoke=True)``.
"""
from __future__ import annotations

import argparse
import json
import logging
import os

import torch

from cryptinfer.msm import element_moduli, msm_solve, radial_grid

log = logging.getLogger(__name__)

RATIOS = [1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0]
CRYPT_FACTORS = [10.0, 20.0]


def crypt_traction(r, crypt_radius=25.0, peak=0.15):
    """Crypt-like T_r (kPa) on r (um): inward inside the crypt, outward ring outside."""
    x = r / crypt_radius
    return peak * (-1.6 * x * torch.exp(-x ** 2) + 1.2 * x ** 3 * torch.exp(-(x / 1.2) ** 4))


def rel_diff(a, ref):
    return float((a - ref).abs().max() / ref.abs().max())


def main(out_dir="experiments/results/msm_sensitivity", smoke=False, n_nodes=None,
         crypt_radius=25.0, r_max=100.0, ratios=None, crypt_factors=None, plot=True):
    """Run the sensitivity study; returns a dict of results (also written to out_dir).

    Parameters
    ----------
    out_dir : str     Output directory (created).
    smoke : bool      Small grid and fewer ratios (for the tests).
    n_nodes : int     Radial nodes (default 801, smoke 101).
    crypt_radius, r_max : float   um.
    ratios : list     lam/mu values (default 1..100).
    crypt_factors : list   crypt/outside modulus factors (default [10, 20]).
    """
    n = n_nodes or (101 if smoke else 801)
    ratios = ratios or ([1.0, 3.0, 10.0, 100.0] if smoke else RATIOS)
    crypt_factors = crypt_factors or CRYPT_FACTORS
    os.makedirs(out_dir, exist_ok=True)
    r = radial_grid(r_max, n, crypt_radius=crypt_radius)
    T = crypt_traction(r, crypt_radius)
    # one batched solve over all material variants (per-profile moduli)
    lams, mus, labels = [], [], []
    for q in ratios:
        lam, mu = element_moduli(r, mu=1.0, lam_mu_ratio=q)
        lams.append(lam), mus.append(mu), labels.append(f"lam/mu={q:g}")
    for f in crypt_factors:
        lam, mu = element_moduli(r, mu=1.0, lam_mu_ratio=10.0, crypt_radius=crypt_radius,
                                 crypt_factor=f)
        lams.append(lam), mus.append(mu), labels.append(f"crypt x{f:g}")
    B = len(labels)
    res = msm_solve(r, T.expand(B, -1), torch.stack(lams), torch.stack(mus))
    i_ref = ratios.index(10.0) if 10.0 in ratios else len(ratios) // 2
    ref_rr, ref_tt = res.sigma_rr[i_ref], res.sigma_tt[i_ref]
    rows = []
    for b, lab in enumerate(labels):
        rows.append({"case": lab, "d_sigma_rr": rel_diff(res.sigma_rr[b], ref_rr),
                     "d_sigma_tt": rel_diff(res.sigma_tt[b], ref_tt),
                     "max_sigma_rr": float(res.sigma_rr[b].max()),
                     "sigma_0": float(res.sigma_0[b])})
    ge3 = [row for row, q in zip(rows, ratios) if q >= 3.0]
    out = {
        "n_nodes": n, "crypt_radius_um": crypt_radius, "r_max_um": r_max,
        "reference": labels[i_ref], "rows": rows,
        "spread_ge3": max(max(x["d_sigma_rr"], x["d_sigma_tt"]) for x in ge3),
        "spread_lt3": max([max(x["d_sigma_rr"], x["d_sigma_tt"])
                           for x, q in zip(rows, ratios) if q < 3.0] or [0.0]),
        "hetero_max": max(max(x["d_sigma_rr"], x["d_sigma_tt"]) for x in rows[len(ratios):]),
        "metric": "max_r |sigma - sigma_ref| / max_r |sigma_ref| (sigma_0: min sigma_rr = 0)",
    }
    lines = ["| case | max rel. diff sigma_rr | max rel. diff sigma_tt | max sigma_rr (mN/m) "
             "| sigma_0 (mN/m) |", "|---|---|---|---|---|"]
    lines += [f"| {x['case']} | {x['d_sigma_rr']:.3g} | {x['d_sigma_tt']:.3g} | "
              f"{x['max_sigma_rr']:.4g} | {x['sigma_0']:.4g} |" for x in rows]
    table = "\n".join(lines)
    out["table"] = table
    with open(os.path.join(out_dir, "table.md"), "w") as fh:
        fh.write(f"Reference: {labels[i_ref]}; {out['metric']}\n\n{table}\n")
    with open(os.path.join(out_dir, "results.json"), "w") as fh:
        json.dump(out, fh, indent=2)
    if plot:
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
            fig, ax = plt.subplots(1, 3, figsize=(12, 3.4))
            ax[0].plot(r, T, "k")
            ax[0].set(xlabel="r (um)", ylabel="T_r (kPa)", title="traction (outward > 0)")
            for b, lab in enumerate(labels):
                ls = "--" if b >= len(ratios) else "-"
                ax[1].plot(r, res.sigma_rr[b], ls, lw=1, label=lab)
                ax[2].plot(r, res.sigma_tt[b], ls, lw=1, label=lab)
            ax[1].set(xlabel="r (um)", ylabel="sigma_rr (mN/m)")
            ax[2].set(xlabel="r (um)", ylabel="sigma_tt (mN/m)")
            for a in ax[1:]:
                a.axvline(crypt_radius, color="0.7", lw=0.6)
            ax[2].legend(fontsize=6)
            fig.tight_layout()
            fig.savefig(os.path.join(out_dir, "msm_sensitivity.png"), dpi=120)
            plt.close(fig)
        except ImportError:
            log.warning("matplotlib not importable: no figure")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="experiments/results/msm_sensitivity")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n-nodes", type=int)
    a = ap.parse_args()
    res = main(out_dir=a.out, smoke=a.smoke, n_nodes=a.n_nodes)
    print(res["table"])
    print(f"spread (lam/mu >= 3): {res['spread_ge3']:.3g}; lam/mu < 3: {res['spread_lt3']:.3g};"
          f" crypt stiffer: {res['hetero_max']:.3g}")
