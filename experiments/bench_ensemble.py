"""Ensemble wall time: serial against a process pool, and the dask path's overhead.

Eight members of the default crypt at refinement 1 (apical and basal peaks jittered), run three ways in this process's machine: serially (one process, one torch thread),
on a spawn process pool of ``--workers`` processes (one thread each), and on a
dask.distributed ``LocalCluster`` with as many single-threaded worker processes. Reported: the
wall time of each, the pool's speed-up over serial (aim on 2 cores: at least 1.7x) and the
dask path's overhead per member against the pool (``(t_dask - t_pool) / members``, and
relative to the pool's time per member; aim: under 10%). Every path must give the same
per-member peak push.

Reproduce (writes experiments/results/bench_ensemble.json and prints a table)::

    python experiments/bench_ensemble.py
    python experiments/bench_ensemble.py --smoke     # 2 members of a 4-ring patch, lateral 0.15 (tests)
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from cryptinfer.benchmark import machine, markdown_table, write_json
from cryptinfer.ensemble import EnsembleSpec, run_ensemble
from cryptinfer.scene import default_scene


def main(smoke: bool = False, members: int = 8, workers: int = 2, out=None) -> dict:
    ov = {"tissue.refinement": 1, "output.vtu": False, "output.png": False}
    if smoke:
        ov.update({"tissue.rings": 4, "substrate.rim": "rollers", "tension.lateral": 0.15, "tissue.cell_height_um": 12.0})
        members = 2
    scene = default_scene().updated(ov)
    spec = EnsembleSpec(n=members, seed=0, sd={"apical_peak": 0.05, "basal_peak": 0.03})
    work = Path(tempfile.mkdtemp(prefix="bench-ensemble-"))
    rows, runs = [], {}

    def timed(name, **kw):
        t0 = time.perf_counter()
        r = run_ensemble(scene, spec, work / name, **kw)
        wall = time.perf_counter() - t0
        runs[name] = r
        rows.append({"path": name, "members": members, "workers": kw.get("workers", 1) if name != "dask" else workers,
                     "converged": r["n_converged"], "wall_s": wall, "per_member_s": wall / members})
        print(f"{name}: {wall:.1f} s", flush=True)
        return wall

    t_serial = timed("serial")
    t_pool = timed("pool", workers=workers)
    from distributed import LocalCluster
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        t_dask = timed("dask", scheduler=cluster.scheduler_address)
    same = all(abs(a["peak_push_kPa"] - b["peak_push_kPa"]) <= 1e-9 * abs(a["peak_push_kPa"])
               for name in ("pool", "dask") for a, b in zip(runs["serial"]["members"], runs[name]["members"])
               if a["ok"] and b["ok"])
    for r in rows:
        r["speedup_vs_serial"] = t_serial / r["wall_s"]
    summary = {"pool_speedup": t_serial / t_pool, "dask_overhead_per_member_s": (t_dask - t_pool) / members,
               "dask_overhead_relative": (t_dask - t_pool) / t_pool, "same_results": same}
    print(markdown_table(rows, ["path", "members", "workers", "converged", "wall_s", "per_member_s",
                                "speedup_vs_serial"]))
    print(", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in summary.items()))
    result = {"machine": machine(), "scene": scene.to_dict(), "spec": spec.to_dict(), "rows": rows,
              "summary": summary, "date": time.strftime("%Y-%m-%d"),
              "command": "python experiments/bench_ensemble.py" + (" --smoke" if smoke else "")}
    write_json(result, out, __file__, "bench_ensemble", smoke)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    main(a.smoke, a.members, a.workers, a.out)
