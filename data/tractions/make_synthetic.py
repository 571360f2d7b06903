"""Make the SYNTHETIC normal-traction dataset of data/tractions/ (see README.md there).

    python data/tractions/make_synthetic.py          # about 3-5 minutes on 2 cores

20 crypts, each a jittered-Voronoi tissue (seed = crypt index) with a jittered tension
pattern (lateral tension 0.25 gamma_max), relaxed on a rigid substrate with a clamped rim at
gamma_max = 1 mN/m (refinement 1, 6 rings); the
model's normal traction per unit tension is observed at r = 2, 4, ..., 30 um with the
6 um filter; per-crypt gamma_max ~ N(4.6, 1.7) mN/m (redrawn below 0.5); plus TFM-like noise
(20 Pa pointwise, correlated over 4 um). Seed: numpy SeedSequence(20261218).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from cryptinfer.inference import unit_profile
from cryptinfer.inference.synthetic import draw_gammas, synthetic_tractions
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate

HERE = Path(__file__).resolve().parent
SEED = 20261218
N_CRYPTS = 20
R_UM = np.arange(2.0, 30.0 + 1e-9, 2.0)
FILTER_UM = 6.0
NOISE_KPA, CORR_UM = 0.020, 4.0
GAMMA_MEAN, GAMMA_SD = 4.6, 1.7


def jittered_overrides(i: int, rng: np.random.Generator) -> dict:
    """Scene overrides of crypt ``i``: its Voronoi seed and a jittered pattern."""
    z = rng.standard_normal(4)
    return {"tissue.tessellation": "voronoi", "tissue.seed": i, "tissue.refinement": 1,
            "tension.gamma_max_mN_per_m": 1.0, "tension.lateral": 0.25, "substrate.rim": "clamped",
            "tension.apical_width": round(3.0 * (1 + 0.10 * z[0]), 4),
            "tension.apical_peak": round(1.0 * (1 + 0.05 * z[1]), 4),
            "tension.basal_peak": round(0.45 * (1 + 0.05 * z[2]), 4),
            "tension.basal_peak_radius": round(3.0 * (1 + 0.05 * z[3]), 4)}


def main() -> None:
    torch.set_num_threads(1)
    ss = np.random.SeedSequence(SEED)
    rng_pattern, rng_gamma, rng_noise = (np.random.default_rng(s) for s in ss.spawn(3))
    units, overrides = [], []
    for i in range(N_CRYPTS):
        ov = jittered_overrides(i, rng_pattern)
        sim = simulate(default_scene().updated(ov))
        if not sim.result.success:
            raise SystemExit(f"crypt {i}: relax failed: {sim.result.message}")
        units.append(unit_profile(sim, R_UM, FILTER_UM).detach().numpy())
        overrides.append(ov)
        print(f"crypt {i + 1:2d}/{N_CRYPTS}: peak {1e3 * units[-1].max():.1f} Pa per mN/m", flush=True)
    U = np.array(units)
    g = draw_gammas(N_CRYPTS, GAMMA_MEAN, GAMMA_SD, rng_gamma)
    T = synthetic_tractions(U, g, R_UM, NOISE_KPA, CORR_UM, rng_noise)
    names = [f"crypt{i + 1:02d}" for i in range(N_CRYPTS)]
    head = ("# SYNTHETIC normal tractions (positive = pushing into the substrate), made by "
            "data/tractions/make_synthetic.py, seed 20261218; truth in truth.json\n"
            "# length_unit: um\n# traction_unit: Pa\n")
    cols = ["r"] + [f"T_{n}" for n in names] + [f"sd_{n}" for n in names]
    rows = [[f"{r:g}"] + [f"{1e3 * T[p, k]:.3f}" for p in range(N_CRYPTS)] + [f"{1e3 * NOISE_KPA:g}"] * N_CRYPTS
            for k, r in enumerate(R_UM)]
    (HERE / "synthetic_normal_tractions.csv").write_text(head + ",".join(cols) + "\n" + "\n".join(",".join(x) for x in rows) + "\n")
    ucols = ["r"] + [f"T_{n}" for n in names]
    urows = [[f"{r:g}"] + [f"{U[p, k]:.9g}" for p in range(N_CRYPTS)] for k, r in enumerate(R_UM)]
    (HERE / "unit_profiles.csv").write_text(
        "# SYNTHETIC: model normal traction per unit gamma_max (kPa per mN/m) of each crypt's tissue, no noise\n"
        "# length_unit: um\n# traction_unit: kPa\n" + ",".join(ucols) + "\n" + "\n".join(",".join(x) for x in urows) + "\n")
    truth = {"synthetic": True, "script": "data/tractions/make_synthetic.py", "seed": SEED,
             "gamma_max_mN_per_m": dict(zip(names, g.round(6).tolist())),
             "population": {"mean": GAMMA_MEAN, "sd": GAMMA_SD, "sample_mean": float(g.mean()),
                            "sample_sd": float(g.std(ddof=1))},
             "noise": {"amplitude_Pa": 1e3 * NOISE_KPA, "correlation_length_um": CORR_UM},
             "observation": {"r_um": R_UM.tolist(), "filter_width_um": FILTER_UM},
             "scene_overrides": dict(zip(names, overrides))}
    (HERE / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    print(f"wrote {HERE}/synthetic_normal_tractions.csv, unit_profiles.csv, truth.json; "
          f"sample mean gamma_max {g.mean():.3f} mN/m")


if __name__ == "__main__":
    main()
