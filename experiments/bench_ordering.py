"""Fill-reducing orderings for the sparse-LU preconditioner: SuperLU's minimum degree, the
package's breadth-first nested dissection and METIS's nested dissection (``pymetis``), on the
patterns the solver factorises.

Reproduce (writes experiments/results/bench_ordering.json and prints a markdown table)::

    OMP_NUM_THREADS=1 python experiments/bench_ordering.py            # sphere n = 16, 32, 64; crypt n = 2, 3
    OMP_NUM_THREADS=1 python experiments/bench_ordering.py --smoke    # tiny sizes (the tests run this)

Patterns: the preconditioner of the first Newton step of a direct relax of a free cell (the
slaved sphere of ``experiments/bench_relax.py``, whose cell-vertex coordinates are dense rows)
and of the default crypt on the rigid substrate (no dense rows), captured from
:func:`cryptinfer.solver.precond._factorise`. Columns: the ordering's time, the numeric
factorisation's time on the pre-permuted matrix (what every later build with the kept
ordering pays), the factors' nonzeros, and each time over minimum degree's (whose ordering
and first factorisation are one SuperLU call, ``order_s`` holds both). CHOLMOD
(``scikit-sparse``) is not measured: it needs SuiteSparse's system library, which pip does
not install.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cryptinfer.benchmark import machine, markdown_table, write_json  # noqa: E402
from cryptinfer.solver import precond as P  # noqa: E402
from cryptinfer.solver.ordering import dense_rows, metis_nested_dissection, nested_dissection  # noqa: E402

COLUMNS = ["pattern", "n", "nnz", "dense_rows", "ordering", "order_s", "factor_s", "total_s", "fill",
           "total_over_mmd", "fill_over_mmd"]
_OPTS = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _capture(run) -> sp.csc_matrix:
    """The largest matrix :func:`~cryptinfer.solver.precond._factorise` sees while ``run()`` runs."""
    seen = []
    orig = P._factorise

    def grab(A):
        if not seen or A.shape[0] > seen[0].shape[0]:
            seen[:] = [A.copy()]
        return orig(A)

    P._factorise = grab
    try:
        run()
    finally:
        P._factorise = orig
    A = seen[0].tocsc()
    A.sort_indices()
    return A


def sphere_pattern(n: int):
    from bench_relax import KAPPA, single_cell
    from cryptinfer.model import VertexModel
    from cryptinfer.solver import RelaxOptions, relax
    vm = VertexModel(single_cell(n=n))
    p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
    return _capture(lambda: relax(vm, p, vm.free_dofs(), options=RelaxOptions(max_outer=1)))


def crypt_pattern(n: int):
    from cryptinfer.scene import default_scene
    from cryptinfer.scene.run import simulate
    scene = default_scene().updated({"tissue.refinement": n, "solver.continuation": 0, "solver.max_outer": 1,
                                     "output.vtu": False})
    return _capture(lambda: simulate(scene))


def compare(name: str, A: sp.csc_matrix, skip_bfs_above: int | None = None) -> list[dict]:
    rows = []
    t = time.perf_counter()
    lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", **_OPTS)
    mmd_total = time.perf_counter() - t
    perm = np.argsort(lu.perm_c)
    t = time.perf_counter()
    spla.splu(A[perm][:, perm].tocsc(), permc_spec="NATURAL", **_OPTS)
    rows.append({"ordering": "mmd", "order_s": mmd_total, "factor_s": time.perf_counter() - t,
                 "fill": int(lu.L.nnz + lu.U.nnz)})
    orderings = [("metis-nd", metis_nested_dissection)]
    if skip_bfs_above is None or A.shape[0] <= skip_bfs_above:
        orderings.insert(0, ("bfs-nd", nested_dissection))
    for label, order in orderings:
        t = time.perf_counter()
        perm = order(A)
        t_order = time.perf_counter() - t
        t = time.perf_counter()
        lu = spla.splu(A[perm][:, perm].tocsc(), permc_spec="NATURAL", **_OPTS)
        rows.append({"ordering": label, "order_s": t_order, "factor_s": time.perf_counter() - t,
                     "fill": int(lu.L.nnz + lu.U.nnz)})
    base = rows[0]
    for r in rows:
        r.update(pattern=name, n=int(A.shape[0]), nnz=int(A.nnz), dense_rows=int(dense_rows(A).sum()))
        r["total_s"] = r["order_s"] + r["factor_s"] if r["ordering"] != "mmd" else r["order_s"]
        r["total_over_mmd"] = r["total_s"] / base["total_s"]
        r["fill_over_mmd"] = r["fill"] / base["fill"]
        print({k: r[k] for k in COLUMNS}, flush=True)
    return rows


def main(smoke: bool = False, out: str | Path | None = None) -> dict:
    torch.set_num_threads(1)
    spheres, crypts = ((8,), (1,)) if smoke else ((16, 32, 64), (2, 3))
    rows = []
    for n in spheres:
        # the breadth-first dissection's factors at n = 64 (50 000 rows) take minutes: left out there
        rows += compare(f"free sphere n={n}", sphere_pattern(n), skip_bfs_above=20000)
    for n in crypts:
        rows += compare(f"crypt n={n}", crypt_pattern(n))
    result = {"machine": machine("float64"), "rows": rows, "smoke": smoke}
    print(markdown_table(rows, COLUMNS))
    write_json(result, out, __file__, "bench_ordering", smoke)   # None: results/bench_ordering[_smoke].json
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_ordering[_smoke].json)")
    a = ap.parse_args()
    main(a.smoke, a.out)
