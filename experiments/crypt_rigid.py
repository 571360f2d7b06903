"""The default crypt on a rigid substrate: from the regular monolayer to equilibrium, its
cell shapes and its normal-traction profile (docs/physics.md §4, §6).

A 127-cell hexagonal patch (6 rings, cells 6 um wide and 18 um tall) carries an apical
tension peak at the crypt centre and a basal tension ring in the transit-amplifying zone
(``cryptinfer/scenes/default.toml``), scaled by gamma_max = 4.6 mN/m. Basal nodes slide on
z = 0, the outer rim is on rollers (held in the plane, free in z). The normal traction
(positive = pushing into the substrate) is the basal reaction per lumped area, Gaussian
filtered over one cell width and averaged in radial bins around the crypt axis.

Reproduce::

    python experiments/crypt_rigid.py --out experiments/results/crypt_rigid
    python experiments/crypt_rigid.py --smoke          # 61 cells, refinement 1 (tests)
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path


from cryptinfer.scene import default_scene
from cryptinfer.scene.run import run_scene


def main(out: str | Path = "experiments/results/crypt_rigid", smoke: bool = False, overrides: dict | None = None) -> dict:
    """Run the crypt and write ``crypt.h5``, ``crypt.vtu``, ``crypt.png`` and ``summary.json`` to ``out``."""
    ov = {"tissue.rings": 4, "tissue.refinement": 1, "substrate.rim": "rollers"} if smoke else {}
    ov.update(overrides or {})
    scene = default_scene().updated(ov) if ov else default_scene()
    summary = run_scene(scene, out)
    Path(out, "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results/crypt_rigid")
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    s = main(a.out, a.smoke)
    print(json.dumps({k: v for k, v in s.items() if k != "files"}, indent=2))
