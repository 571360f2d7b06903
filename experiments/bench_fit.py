"""Cost of a rigid-substrate gamma_max fit against one forward relax of the same scene.

The fit of 20 crypts (``data/tractions/``, synthetic) is one relax, one observation and a
closed-form least-squares solve with a 1000-sample bootstrap, so it should cost about one
relax (aim: within 1.2x). The peer in the same run is the forward relax alone
(``cryptinfer.scene.run.simulate``); each is timed ``--reps`` times, fastest reported.

Reproduce::

    python experiments/bench_fit.py                 # default crypt, refinement 2
    python experiments/bench_fit.py --smoke         # 6 rings, refinement 1 (tests)
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import scipy
import torch

from cryptinfer.benchmark import markdown_table, write_json
from cryptinfer.inference import fit_rigid, read_traction_dataset
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate

DATA = Path(__file__).resolve().parents[1] / "data" / "tractions" / "synthetic_normal_tractions.csv"


def main(smoke: bool = False, reps: int = 2, out=None) -> dict:
    torch.set_num_threads(1)
    scene = default_scene().updated({"tissue.refinement": 1} if smoke else {})
    data = read_traction_dataset(DATA)
    t_relax, t_fit = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        sim = simulate(scene)
        t_relax.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = fit_rigid(scene, data, bootstrap=1000, seed=0)
        t_fit.append(time.perf_counter() - t0)
    rows = [{"case": "forward relax (peer)", "crypts": 0, "wall_s": min(t_relax), "ratio": 1.0},
            {"case": "rigid fit + 1000 bootstrap", "crypts": data.n_crypts, "wall_s": min(t_fit),
             "ratio": min(t_fit) / min(t_relax)}]
    print(markdown_table(rows, ["case", "crypts", "wall_s", "ratio"]))
    result = {"rows": rows, "gamma_max_mN_per_m": res["fit"].pooled, "relax_success": bool(sim["result"].success),
              "scene": scene.to_dict(), "reps": reps,
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": torch.get_num_threads(),
                          "dtype": scene.solver.dtype, "torch": torch.__version__, "numpy": np.__version__,
                          "scipy": scipy.__version__, "date": time.strftime("%Y-%m-%d")}}
    write_json(result, out, script=__file__, name="bench_fit", smoke=smoke)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    main(a.smoke, a.reps, a.out)
