"""The frictionless punch on a unit cube: a standard gel benchmark through the package's own
gel energy and solver, to compare with other finite-element codes.

Reproduce (writes experiments/results/bench_punch.json and prints a markdown table)::

    OMP_NUM_THREADS=1 python experiments/bench_punch.py            # 48 000 and 162 000 tets
    OMP_NUM_THREADS=1 python experiments/bench_punch.py --smoke    # tiny sizes (the tests run this)
    OMP_NUM_THREADS=1 python experiments/bench_punch.py --solvers amg --out F   # multigrid and the peer only

The problem (:func:`cryptinfer.gel.verify.solve_punch`): ``n^3`` hexahedra of 6 linear
tetrahedra (n = 20: 48 000, n = 30: 162 000), bottom clamped, the central 0.4 x 0.4 patch
of the top pushed down by 20% of the height (frictionless), compressible neo-Hookean with
``E = 1``, ``nu = 0.49`` (nodal-pressure formulation), gradient tolerance 1e-8 relative to
the start. Each solver runs in a fresh process: the package's Newton-CG with its multigrid
preconditioner (``amg``: one smoothed-aggregation V-cycle, the projected-Newton step where CG
meets negative curvature), its sparse-LU one and a Jacobi one, and its L-BFGS-B peer (scipy on the same torch energy
and gradient, to the same tolerance). Columns: wall time (mesh to answer), Newton steps (or
L-BFGS iterations), CG iterations per Newton step, the peer's restarts (from where its line
search stopped without a decrease, with an empty memory: :func:`cryptinfer.gel.verify._lbfgs`), the punch force (units of ``E`` times the
unit area; every solver must give the same), peak memory, and each run's time over the
L-BFGS-B peer's at the same size (``success`` says whether a run reached the tolerance; the
peer's ratio is given where it stopped short of it too).
"""
from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from cryptinfer.benchmark import machine, markdown_table, run_fresh, write_json

COLUMNS = ["n", "tets", "free_dofs", "method", "precond", "success", "wall_s", "newton", "cg_per_newton", "nproj_cg",
           "restarts", "force", "peak_rss_MB", "time_over_lbfgs", "conditions"]

_CHILD = """
import json, sys, torch
torch.set_num_threads(1)
from cryptinfer.benchmark import peak_rss_mb
from cryptinfer.gel.verify import solve_punch
n, method, precond = int(sys.argv[1]), sys.argv[2], sys.argv[3]
r = solve_punch(n, method=method, precond=precond)
r.pop("res")
r["peak_rss_MB"] = peak_rss_mb()
print(json.dumps(r))
"""


def run_case(n: int, method: str, precond: str = "lu", timeout: float = 1800.0) -> dict:
    """One solve in a fresh Python process (its own peak memory, no warm caches)."""
    try:
        r = run_fresh(_CHILD, n, method, precond, timeout=timeout)
    except (RuntimeError, subprocess.TimeoutExpired) as exc:   # a failed or too long run is a row, not a crash
        return {"n": n, "method": method, "precond": precond if method == "newton-cg" else "-", "success": False,
                "error": str(exc)[:200]}
    r["wall_s"] = r.pop("wall_time")
    r["cg_per_newton"] = r["ncg"] / r["newton"] if method == "newton-cg" and r["newton"] else None
    if method != "newton-cg":
        r["precond"] = "-"
    return r


SOLVERS = ("amg", "lu", "jacobi", "l-bfgs-b")   # Newton-CG with each preconditioner, and the peer


def main(smoke: bool = False, out: str | Path | None = None,
         sizes=None, conditions: str = "alone", solvers=SOLVERS) -> dict:
    """Each size's group of solves (``solvers``, a subset of :data:`SOLVERS`; the L-BFGS-B
    peer always runs, last); ``conditions`` is stamped on every row (what else ran on the
    machine meanwhile, e.g. "beside another benchmark")."""
    if isinstance(solvers, str):
        solvers = solvers.split(",")
    solvers = tuple(s.strip() for s in solvers)
    bad = set(solvers) - set(SOLVERS)
    if bad:
        raise ValueError(f"unknown solvers {sorted(bad)}: expected some of {SOLVERS}")
    sizes = sizes or ((3, 4) if smoke else (20, 30))
    rows = []
    for n in sizes:
        group = [run_case(n, "newton-cg", p) for p in SOLVERS[:3] if p in solvers] + [run_case(n, "l-bfgs-b")]
        peer = group[-1].get("wall_s")   # the peer's time, whether or not it reached the tolerance
        for r in group:
            r["time_over_lbfgs"] = r["wall_s"] / peer if peer and "wall_s" in r else None
            r["conditions"] = conditions
            print(json.dumps({k: r.get(k) for k in COLUMNS}), flush=True)
        rows += group
    result = {"machine": machine("float64"), "rows": rows, "smoke": smoke,
              "problem": "unit cube, 6 n^3 tets, bottom clamped, central 0.4 x 0.4 punch to 20%, E = 1, nu = 0.49, "
                         "nodal volumetric, gtol 1e-8 relative to the start",
              "peers_reported_elsewhere": {"newton_cg_jacobi_s": {"48000": 41, "162000": 194},
                                           "lbfgsb_s": {"48000": 61}}}
    print(markdown_table(rows, COLUMNS))
    write_json(result, out, __file__, "bench_punch", smoke)   # None: results/bench_punch[_smoke].json
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--sizes", default=None, help="comma-separated n (default 20,30)")
    ap.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_punch[_smoke].json)")
    ap.add_argument("--conditions", default="alone", help="what else ran meanwhile, stamped on every row")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help="comma-separated subset of " + ", ".join(SOLVERS)
                    + " (the L-BFGS-B peer always runs)")
    a = ap.parse_args()
    main(a.smoke, a.out, tuple(int(s) for s in a.sizes.split(",")) if a.sizes else None, a.conditions,
         tuple(a.solvers.split(",")))
