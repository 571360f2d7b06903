"""Benchmark of the neo-Hookean gel: locking, accuracy against time, solver against a peer,
and the soft-gel crypt scene under gel refinement.

Reproduce (writes experiments/results/bench_gel.json and prints markdown tables)::

    OMP_NUM_THREADS=1 python experiments/bench_gel.py            # ~10-20 min on 2 cores
    OMP_NUM_THREADS=1 python experiments/bench_gel.py --smoke    # tiny sizes (the tests run this)
    OMP_NUM_THREADS=1 python experiments/bench_gel.py --scene-only   # table 3 alone -> bench_gel_scene.json
    OMP_NUM_THREADS=1 python experiments/bench_gel.py --scene-only --preconds amg --layers 2,4,8 --graded 8
        # its rows chosen; --graded: those layer counts with the grading as given too (flat top layer)

Tables:

1. Locking on the known-answer problem (elastic layer on a rigid base under a harmonic
   load, :mod:`cryptinfer.gel.analytic`): relative max error of the top displacement for
   standard tetrahedra ("element") and the nodal-pressure formulation ("nodal") at
   nu = 0.3, 0.45, 0.49, 0.499.
2. Accuracy against time on the same problem (nodal, nu = 0.45) under refinement, with our
   Newton-CG (element HVP, sparse-LU preconditioner) and scipy L-BFGS-B on the same torch
   energy, both to the same gradient tolerance; the ratio of wall times.
3. The soft-gel crypt scene (default crypt, E = 1 kPa) at 2, 4 and 8 gel layers and
   interface (tissue) refinements 1 and 2, each with the multigrid preconditioner (``amg``,
   the default on a gel) and the sparse-LU one (``lu``, the peer) in a fresh process: gel
   tetrahedra, outer and Newton steps, CG per Newton step, wall time, time per Newton step
   (and per tetrahedron: flat is linear in the size), the ratio to the LU run, the
   indentation (the same for both) and peak memory (RSS).
"""
from __future__ import annotations

import argparse
import warnings

import torch

from cryptinfer.benchmark import machine, markdown_table, run_fresh, write_json
from cryptinfer.gel.verify import solve_layer

warnings.filterwarnings("ignore")


def locking_table(ns, nus):
    rows = []
    for vol in ("element", "nodal"):
        for nu in nus:
            for n in ns:
                r = solve_layer(n, nu, vol)
                rows.append({"volumetric": vol, "nu": nu, "n": n, "tets": r["tets"], "err": r["err"],
                             "err_l2": r["err_l2"], "newton": r["newton"], "ncg": r["ncg"],
                             "converged": bool(r["res"].success), "wall_s": r["wall_time"]})
    return rows


def accuracy_table(ns, nu=0.45):
    rows = []
    for n in ns:
        ours, peer = solve_layer(n, nu), solve_layer(n, nu, method="l-bfgs-b")
        rows.append({"n": n, "tets": ours["tets"], "err": ours["err"], "newton_wall_s": ours["wall_time"],
                     "newton": ours["newton"], "hvp": ours["nhvp"], "lbfgs_wall_s": peer["wall_time"],
                     "lbfgs_it": peer["newton"], "lbfgs_reached_tol": bool(peer["res"].success),
                     "lbfgs_err": peer["err"], "speedup_vs_lbfgs": peer["wall_time"] / ours["wall_time"]})
    return rows


_SCENE_CHILD = r"""
import json, sys, time, warnings, logging
warnings.filterwarnings("ignore")
import torch
torch.set_num_threads(1)
from cryptinfer.benchmark import peak_rss_mb
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate
rings, n, layers, precond, top = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
base = default_scene().updated({"tissue.rings": rings, "tissue.refinement": n, "solver.precond": precond,
                                "substrate.isotropic_top": top == "isotropic",
                                **({"substrate.rim": "rollers"} if rings < 5 else {})})   # too small to embed
rigid = simulate(base)
t0 = time.perf_counter()
sim = simulate(base.updated({"substrate.kind": "neo-hookean", "substrate.E_kPa": 1.0, "substrate.layers": layers}),
               rigid_start=rigid.result)
wall = time.perf_counter() - t0
res = sim.result
gel = sim.coupled.gel
print(json.dumps({"rings": rings, "n": n, "layers": layers, "top": top, "top_layer_um": float(gel.depths[1]),
                  "grading": gel.grading, "precond": precond, "gel_tets": gel.n_tets,
                  "gel_nodes": int(len(sim.coupled.gel.gel_nodes)), "success": bool(res.success),
                  "outer": int(res.n_outer), "newton": int(res.nit), "hvp": int(res.nhvp),
                  "cg_per_newton": res.ncg / max(res.nit, 1), "wall_s": wall, "s_per_newton": wall / max(res.nit, 1),
                  "rigid_wall_s": float(rigid.result.wall_time),
                  "indentation_um": float(-sim.interface["indentation"].min()),
                  "peak_rss_MB": peak_rss_mb()}))
"""


SCENE_COLUMNS = ["rings", "n", "layers", "top", "top_layer_um", "grading", "precond", "gel_tets", "success", "outer", "newton", "cg_per_newton", "wall_s",
                 "s_per_newton", "us_per_newton_per_tet", "time_over_lu", "indentation_um", "peak_rss_MB"]


def scene_table(cases, preconds=("amg", "lu"), reps: int = 1):
    """Each case ``(rings, n, layers)`` or ``(rings, n, layers, top)`` with each preconditioner
    in a fresh process. ``top``: ``"isotropic"`` (the default, ``[substrate] isotropic_top``:
    the grading lowered where the top layer would be thinner than the interface triangles) or
    ``"graded"`` (the grading 1.5 as given). ``time_over_lu``: the wall time over the
    sparse-LU run's of the same case; ``us_per_newton_per_tet``: the time per Newton step per
    gel tetrahedron (flat = linear in the size).

    ``reps``: every row is run that many times, in rounds over all rows (so that a change in
    the machine's speed during the table falls on every row alike), and the fastest run
    counts; ``wall_s_runs`` lists them all, and ``peak_rss_MB`` is the largest of the runs'. A
    solve gives the same iterates in every process, so the runs' counts agree (``same_counts``)."""
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    specs = [(*case, "isotropic")[:4] + (p,) for case in cases for p in preconds]
    runs = {spec: [] for spec in specs}
    for _ in range(reps):
        for rings, n, layers, top, p in specs:
            runs[(rings, n, layers, top, p)].append(run_fresh(_SCENE_CHILD, rings, n, layers, p, top, timeout=3600.0))
    rows = []
    for rings, n, layers, top, _ in specs[::len(preconds)]:
        group = []
        for p in preconds:
            rs = runs[(rings, n, layers, top, p)]
            r = dict(min(rs, key=lambda q: q["wall_s"]))
            r["wall_s_runs"] = [q["wall_s"] for q in rs]
            r["peak_rss_MB"] = max(q["peak_rss_MB"] for q in rs)
            r["same_counts"] = len({(q["newton"], q["hvp"]) for q in rs}) == 1
            r["s_per_newton"] = r["wall_s"] / max(r["newton"], 1)
            group.append(r)
        lu = next((r["wall_s"] for r in group if r["precond"] == "lu"), None)
        for r in group:
            r["time_over_lu"] = r["wall_s"] / lu if lu else None
            r["us_per_newton_per_tet"] = 1e6 * r["s_per_newton"] / r["gel_tets"]
        rows += group
    return rows


def per_newton_over_linear(rows, precond="amg"):
    """The time per Newton step from the fewest to the most tetrahedra of the isotropic-top
    ``precond`` rows, over the growth of the tetrahedra (1 = linear), or None."""
    rs = sorted((r for r in rows if r["precond"] == precond and r.get("top", "isotropic") == "isotropic"
                 and r["success"]), key=lambda r: r["gel_tets"])
    if len(rs) < 2 or rs[-1]["gel_tets"] == rs[0]["gel_tets"]:
        return None
    a, b = rs[0], rs[-1]
    return {"from": {k: a[k] for k in ("n", "layers", "gel_tets", "s_per_newton")},
            "to": {k: b[k] for k in ("n", "layers", "gel_tets", "s_per_newton")},
            "ratio": (b["s_per_newton"] / a["s_per_newton"]) / (b["gel_tets"] / a["gel_tets"])}


def main(smoke: bool = False, out: str | None = None, scene_only: bool = False,
         preconds=("amg", "lu"), layers=(2, 4, 8), graded=(), reps: int = 1) -> dict:
    """Every table (``scene_only``: the crypt scene's alone, written to
    ``results/bench_gel_scene.json``, so the scene's cost can be remeasured without the
    locking and accuracy tables; ``preconds`` and ``layers`` select its rows, ``graded`` the
    layer counts also run with the grading as given, the flat-topped peer of the isotropic top;
    ``reps`` the runs per scene row, the fastest counting: :func:`scene_table`)."""
    torch.set_num_threads(1)
    cases = ([(1, 1, 2)] if smoke else
             [c for n in (1, 2) for k in layers for c in [(6, n, k)] + ([(6, n, k, "graded")] if k in graded else [])])
    if scene_only:
        result = {"machine": machine(), "reps": reps, "scene": scene_table(cases, tuple(preconds), reps)}
        result["per_newton_over_linear"] = per_newton_over_linear(result["scene"])
        print("## Soft-gel crypt scene (E = 1 kPa), fresh process per row\n")
        print(markdown_table(result["scene"], SCENE_COLUMNS))
        if result["per_newton_over_linear"] is not None:
            print(f"\ntime per Newton step over linear in the tetrahedra: {result['per_newton_over_linear']['ratio']:.2f}")
        write_json(result, out, __file__, "bench_gel_scene", smoke)
        return result
    if smoke:
        lock = locking_table([4], [0.3, 0.499])
        acc = accuracy_table([4])
        scenes = scene_table(cases, tuple(preconds), reps)
    else:
        lock = locking_table([8, 16, 32], [0.3, 0.45, 0.49, 0.499])
        acc = accuracy_table([8, 16, 32, 48, 64])
        scenes = scene_table(cases, tuple(preconds), reps)
    result = {"machine": machine(), "locking": lock, "accuracy": acc, "scene": scenes, "reps": reps,
              "per_newton_over_linear": per_newton_over_linear(scenes)}
    print("## Locking (layer problem, relative max error of the top displacement)\n")
    print(markdown_table(lock, ["volumetric", "nu", "n", "tets", "err", "newton", "ncg", "converged"]))
    print("\n## Accuracy against time (nodal, nu = 0.45): Newton-CG vs scipy L-BFGS-B, same energy and tolerance\n")
    print(markdown_table(acc, ["n", "tets", "err", "newton_wall_s", "newton", "hvp", "lbfgs_wall_s", "lbfgs_it",
                   "lbfgs_reached_tol", "speedup_vs_lbfgs"]))
    print("\n## Soft-gel crypt scene (E = 1 kPa), fresh process per row\n")
    print(markdown_table(scenes, SCENE_COLUMNS))
    write_json(result, out, __file__, "bench_gel", smoke)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--scene-only", action="store_true", help="only the crypt scene's table (bench_gel_scene.json)")
    ap.add_argument("--preconds", default="amg,lu", help="preconditioners of the scene table, comma-separated")
    ap.add_argument("--layers", default="2,4,8", help="gel layers of the scene table, comma-separated")
    ap.add_argument("--graded", default="", help="layer counts of the scene table also run with the grading as "
                    "given (isotropic_top = false), comma-separated")
    ap.add_argument("--reps", type=int, default=1, help="runs per scene row, in rounds; the fastest counts")
    a = ap.parse_args()
    main(a.smoke, a.out, a.scene_only, tuple(a.preconds.split(",")), tuple(int(k) for k in a.layers.split(",")),
         tuple(int(k) for k in a.graded.split(",") if k), a.reps)
