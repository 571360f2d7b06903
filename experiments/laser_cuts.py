"""Laser cuts in the stem-cell compartment and the transit-amplifying zone of the default crypt.

Four segment cuts (12 um long, 3 um wide) on the equilibrated default crypt (rigid substrate):
at the crypt centre and at the basal ring's radius (3 cell widths, the transit-amplifying
zone), each radial and tangential. For each: the largest in-plane recoil of the first step
after the cut (relative to the largest of the four: the step's viscosity sets the absolute
scale) and the decay length of the perpendicular recoil away from the cut (the distance at
which it falls to 1/e of its value next to the cut, mean of both sides).

Reproduce::

    python experiments/laser_cuts.py --out experiments/results/laser_cuts
    python experiments/laser_cuts.py --smoke       # refinement 1 (tests)
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from cryptinfer.benchmark import markdown_table, write_json
from cryptinfer.cuts import CutRegion, recoil, recoil_profile
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate


def _decay(profile) -> float:
    """1/e distance of |perpendicular recoil| from its value next to the cut, mean of both sides (um)."""
    d, u = profile["distance_um"], profile["perpendicular_um"]
    out = []
    for side in (d > 0, d < 0):
        dd, uu = np.abs(d[side & np.isfinite(u)]), np.abs(u[side & np.isfinite(u)])
        if len(dd) < 2:
            continue
        order = np.argsort(dd)
        dd, uu = dd[order], uu[order]
        target = uu[0] / math.e
        below = np.nonzero(uu <= target)[0]
        if len(below) == 0:
            out.append(float(dd[-1]))
            continue
        k = int(below[0])
        t = (uu[k - 1] - target) / (uu[k - 1] - uu[k]) if k > 0 and uu[k - 1] != uu[k] else 0.0
        out.append(float(dd[k - 1] + t * (dd[k] - dd[k - 1])) if k > 0 else float(dd[0]))
    return float(np.mean(out)) if out else float("nan")


def main(out: str | Path | None = None, smoke: bool = False) -> dict:
    torch.set_num_threads(1)
    scene = default_scene().updated({"tissue.refinement": 1} if smoke else {})
    sim = simulate(scene)
    if not sim.result.success:
        raise RuntimeError(f"the equilibrium did not converge: {sim.result.message}")
    model, res = sim.model, sim.result
    dofs = model.rigid_substrate_dofs(rim=scene.substrate.rim)
    r_ta = scene.tension.basal_peak_radius * scene.tissue.cell_width_um
    cuts = {"stem-cell compartment, radial": CutRegion(center_um=(0.0, 0.0), angle_deg=0.0, length_um=12.0, width_um=3.0),
            "stem-cell compartment, tangential": CutRegion(center_um=(0.0, 0.0), angle_deg=90.0, length_um=12.0,
                                                           width_um=3.0),
            "transit-amplifying zone, radial": CutRegion(center_um=(r_ta, 0.0), angle_deg=0.0, length_um=12.0,
                                                         width_um=3.0),
            "transit-amplifying zone, tangential": CutRegion(center_um=(r_ta, 0.0), angle_deg=90.0, length_um=12.0,
                                                             width_um=3.0)}
    rows, peaks = [], {}
    bins = np.linspace(-24.0, 24.0, 17)
    for name, reg in cuts.items():
        o = recoil(model, res.params, dofs, res.x, reg, gamma_ref=scene.tension.gamma_max_mN_per_m)
        peaks[name] = float(torch.linalg.vector_norm(o.recoil[:, :2], dim=1).max())
        rows.append({"cut": name, "triangles": int(o.cut.sum()), "peak_recoil_um": peaks[name],
                     "decay_length_um": _decay(recoil_profile(o, reg, bins)), "step_ok": bool(o.ok)})
    top = max(peaks.values())
    for r in rows:
        r["peak_relative"] = r["peak_recoil_um"] / top
    print(markdown_table(rows, ["cut", "triangles", "peak_relative", "peak_recoil_um", "decay_length_um", "step_ok"]))
    result = {"rows": rows, "viscosity_gamma_max": 20.0, "scene": scene.to_dict(),
              "note": "first-step displacement: the shape of the recoil pattern, not its physical magnitude"}
    if out is not None:
        write_json(result, Path(out) / "laser_cuts.json")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results/laser_cuts")
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args()
    main(a.out, a.smoke)
