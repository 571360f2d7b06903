"""gamma_max from the SYNTHETIC traction dataset of data/tractions/, on a rigid substrate and on a gel.

The dataset holds 20 crypts made by the model itself (jittered Voronoi tissues and tension
patterns, per-crypt gamma_max drawn around 4.6 mN/m, TFM-like correlated noise; see
data/tractions/README.md). This script

1. fits the dataset with the built-in crypt given the lateral tension and rim the data were
   made with (``--smoke``: at refinement 1), printing truth against estimate for each
   uncertainty method
   (spread of per-crypt fits, bootstrap over crypts, Gauss-Newton);
2. repeats the fit on ``--repeats`` new datasets (new gamma_max draws and noise on the same
   20 tissues, fitted with the tissues' mean model profile, no relax) and reports how often
   the bootstrap interval covers the population mean;
3. fits the same dataset with the crypt bonded to a soft gel (``--gel-E`` kPa, 30 um): a
   nonlinear least-squares fit with the Jacobian from forward sensitivities of the
   equilibrium, pooled and (without ``--smoke``) per crypt. The data were made on a rigid
   substrate, so the gel's estimate differs from the rigid one by what a soft substrate
   does to the tractions: how much the fitted tension depends on the substrate model.

The model of step 1 is not the tissues that made the data (a regular hexagonal patch
against jittered Voronoi tissues), so its estimate carries that model error; step 2 isolates
the statistics.

Reproduce::

    python experiments/fit_gamma_max.py --out experiments/results/fit_gamma_max
    python experiments/fit_gamma_max.py --smoke       # tests
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from cryptinfer.benchmark import markdown_table
from cryptinfer.inference import (ForwardModel, TractionDataset, fit_gamma_max_linear, fit_nonlinear, fit_rigid,
                                  read_traction_dataset)
from cryptinfer.inference.synthetic import draw_gammas, synthetic_tractions
from cryptinfer.scene import default_scene

DATA = Path(__file__).resolve().parents[1] / "data" / "tractions"


def main(out: str | Path | None = None, smoke: bool = False, repeats: int = 40, bootstrap: int = 1000,
         seed: int = 0, gel_E: float = 1.0) -> dict:
    """Run the three steps; returns (and writes to ``out``/fit_gamma_max.json) the tables."""
    torch.set_num_threads(1)
    data = read_traction_dataset(DATA / "synthetic_normal_tractions.csv")
    units = read_traction_dataset(DATA / "unit_profiles.csv")
    truth = json.loads((DATA / "truth.json").read_text())
    g_true = np.array([truth["gamma_max_mN_per_m"][n.split(":")[1]] for n in data.names])
    made = next(iter(truth["scene_overrides"].values()))        # the tissue physics the data came from
    ov = {k: made[k] for k in ("tension.lateral", "substrate.rim")}
    scene = default_scene().updated({**ov, **({"tissue.refinement": 1} if smoke else {})})
    fw = truth["observation"]["filter_width_um"]
    res = fit_rigid(scene, data, filter_width=fw, bootstrap=bootstrap, seed=seed)
    f = res.fit
    b = f.bootstrap
    rows = [
        {"method": "per-crypt spread (SD, SE of mean)", "estimate": f.pooled, "sd": f.sd, "se": f.se,
         "low": f.pooled - 1.96 * f.se, "high": f.pooled + 1.96 * f.se},
        {"method": f"bootstrap over crypts ({b['n']})", "estimate": f.pooled, "sd": None, "se": b["sd"],
         "low": b["low"], "high": b["high"]},
        {"method": "Gauss-Newton (bins independent)", "estimate": f.pooled, "sd": None, "se": f.se_gauss_newton,
         "low": f.pooled - 1.96 * f.se_gauss_newton, "high": f.pooled + 1.96 * f.se_gauss_newton},
    ]
    per = [{"crypt": n, "truth": float(t), "estimate": float(e)} for n, t, e in zip(data.names, g_true, f.per_crypt)]
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    m = units.T.mean(0)
    n_rep = 10 if smoke else repeats
    cover = {"bootstrap": 0, "se_of_mean": 0, "gauss_newton": 0}
    for _ in range(n_rep):
        g = draw_gammas(units.n_crypts, truth["population"]["mean"], truth["population"]["sd"], rng)
        T = synthetic_tractions(units.T, g, units.r, truth["noise"]["amplitude_Pa"] * 1e-3,
                                truth["noise"]["correlation_length_um"], rng)
        fr = fit_gamma_max_linear(m, TractionDataset(units.r, T, None, units.names, units.sources),
                                  bootstrap=200 if smoke else bootstrap, seed=int(rng.integers(1 << 31)))
        mu = truth["population"]["mean"]
        cover["bootstrap"] += fr.bootstrap["low"] <= mu <= fr.bootstrap["high"]
        cover["se_of_mean"] += abs(fr.pooled - mu) <= 1.96 * fr.se
        cover["gauss_newton"] += abs(fr.pooled - mu) <= 1.96 * fr.se_gauss_newton
    gel_scene = scene.updated({"substrate.kind": "neo-hookean", "substrate.E_kPa": float(gel_E),
                               **({"substrate.layers": 3} if smoke else {})})
    fm = ForwardModel(gel_scene, data.r, fw)
    fg = fit_nonlinear(fm, data, ["gamma_max"], start={"gamma_max": f.pooled}, per_crypt=not smoke,
                       bootstrap=bootstrap)
    gel_row = {"substrate": f"gel, E = {gel_E:g} kPa", "estimate": float(fg.pooled[0]),
               "se_gauss_newton": float(fg.se_gauss_newton[0]), "sd_across_crypts": float(fg.sd[0]),
               "bootstrap_low": fg.bootstrap["gamma_max"]["low"], "bootstrap_high": fg.bootstrap["gamma_max"]["high"],
               "evaluations": fg.nfev, "relaxes": fg.n_relax, "converged": fg.success}
    rigid_row = {"substrate": "rigid", "estimate": f.pooled, "se_gauss_newton": f.se_gauss_newton,
                 "sd_across_crypts": f.sd, "bootstrap_low": b["low"], "bootstrap_high": b["high"], "evaluations": 1,
                 "relaxes": 1, "converged": True}
    result = {"truth": {"sample_mean": float(g_true.mean()), "sample_sd": float(g_true.std(ddof=1)),
                        "population_mean": truth["population"]["mean"], "population_sd": truth["population"]["sd"]},
              "methods": rows, "per_crypt": per, "coverage": {k: v / n_rep for k, v in cover.items()},
              "repeats": n_rep, "scene": scene.to_dict(), "filter_width_um": fw,
              "relax_wall_time_s": float(res.sim.result.wall_time),
              "substrates": [rigid_row, gel_row], "gel_scene": gel_scene.to_dict()}
    print(f"truth: sample mean {g_true.mean():.3f}, SD {g_true.std(ddof=1):.3f} mN/m "
          f"(population {truth['population']['mean']} +- {truth['population']['sd']})")
    print(markdown_table(rows, ["method", "estimate", "sd", "se", "low", "high"]))
    print(f"coverage of the population mean over {n_rep} repeated datasets (95% intervals): "
          + ", ".join(f"{k} {100 * v:.0f}%" for k, v in result["coverage"].items()))
    print(markdown_table(result["substrates"], ["substrate", "estimate", "se_gauss_newton", "sd_across_crypts",
                                                "bootstrap_low", "bootstrap_high", "evaluations", "relaxes"]))
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "fit_gamma_max.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results/fit_gamma_max")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--gel-E", type=float, default=1.0, help="Young's modulus of the gel of step 3 (kPa)")
    a = ap.parse_args()
    main(a.out, a.smoke, a.repeats, gel_E=a.gel_E)
