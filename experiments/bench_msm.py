"""Benchmark of the batched MSM solver against scipy, dense torch and numpy Thomas.

For B = 1, 100, 10 000 profiles at M = 200 nodes and B = 1 at M = 20 000, in one run:

* ``layer fwd`` / ``layer fwd+bwd``: :class:`cryptinfer.msm.MSMLayer` (shared moduli, cached
  cyclic-reduction factorisation), forward, and forward + backward of a scalar loss w.r.t.
  ``T_r``, ``lam``, ``mu`` (learnable).
* ``solve`` / ``solve fwd+bwd``: the tridiagonal solve alone (``n = M - 2``) with
  (a) cryptinfer cyclic reduction (factorisation cached for solve; refactorised for
  fwd+bwd, gradients w.r.t. diag, off, rhs), (b) a hand-vectorised numpy Thomas sweep over
  the batch (the floor; fwd+bwd = factor + 2 solves), (c) a Python loop of
  ``scipy.linalg.solve_banded`` (fwd+bwd = 2 banded solves per profile), (d) dense batched
  ``torch.linalg.solve`` on per-profile (B, n, n) matrices with autograd; where those would
  exceed ``--dense-max-gb`` (default 2 GB), or B > 500, the dense timing is measured on a
  subsample of 500 profiles and scaled linearly (marked ``~``), or skipped (M = 20 000: 3.2 GB per matrix).

Prints a markdown table (times in ms, ratios = other / cryptinfer) and writes JSON with the
machine (platform, CPU count, versions, dtype, torch threads).  Threads are set explicitly
(``--threads 1,2``; each row records its value).

Reproduce:

    python experiments/bench_msm.py --threads 1,2 --out experiments/results/bench_msm.json

Smoke (tests): ``main(smoke=True, out=...)``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import scipy
import scipy.linalg
import torch

from cryptinfer.msm import MSMLayer, radial_grid, element_moduli
from cryptinfer.msm import fem
from cryptinfer.msm.layer import prepare_moduli
from cryptinfer.msm.tridiag import tridiag_factor_rows, tridiag_solve_rows


def timeit(fn, reps):
    fn()  # warm-up
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def thomas_factor(d, e):
    """Symmetric Thomas factor: returns (c', 1/denominators) for diag d (n,), off e (n-1,)."""
    n = d.shape[0]
    cp = np.empty(max(n - 1, 0))
    inv = np.empty(n)
    inv[0] = 1.0 / d[0]
    for i in range(1, n):
        cp[i - 1] = e[i - 1] * inv[i - 1]
        inv[i] = 1.0 / (d[i] - e[i - 1] * cp[i - 1])
    return cp, inv


def thomas_solve(e, cp, inv, b):
    """Vectorised over the batch: b (n, B) rows, returns x (n, B)."""
    n = b.shape[0]
    y = np.empty_like(b)
    y[0] = b[0] * inv[0]
    for i in range(1, n):
        y[i] = (b[i] - e[i - 1] * y[i - 1]) * inv[i]
    for i in range(n - 2, -1, -1):
        y[i] -= cp[i] * y[i + 1]
    return y


def bench_case(B, M, reps, dense_max_gb, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    r = radial_grid(100.0, M, crypt_radius=25.0, dtype=dtype)
    lam, mu = element_moduli(r, crypt_radius=25.0, crypt_factor=10.0)
    T = 0.1 * torch.randn(B, M, generator=g, dtype=dtype)
    out = {"B": B, "M": M}
    layer = MSMLayer(r, lam, mu, learnable=True)
    out["layer_fwd"] = timeit(lambda: layer(T), reps)

    def fb():
        Tg = T.detach().requires_grad_()
        res = layer(Tg)
        (res.sigma_rr.square().sum() + res.sigma_tt.sum()).backward()
        layer.zero_grad(set_to_none=True)
    out["layer_fwd_bwd"] = timeit(fb, reps)
    # solve only
    geo = fem.geometry(r)
    lr, mr = prepare_moduli(lam, mu, M - 1, dtype, r.device)
    diag, off, _ = fem.assemble(geo, lr, mr)
    n = M - 2
    brows = torch.randn(n, B, generator=g, dtype=dtype)
    fac = tridiag_factor_rows(diag, off)
    out["cr_solve"] = timeit(lambda: tridiag_solve_rows(diag, off, brows, fac), reps)

    def cr_fb():
        dd, oo, bb = (x.detach().requires_grad_() for x in (diag, off, brows))
        tridiag_solve_rows(dd, oo, bb).square().sum().backward()
    out["cr_fwd_bwd"] = timeit(cr_fb, reps)
    dn, en, bn = diag[:, 0].numpy(), off[:, 0].numpy(), brows.numpy()
    cp, inv = thomas_factor(dn, en)
    out["numpy_thomas_solve"] = timeit(lambda: thomas_solve(en, cp, inv, bn), reps)

    def th_fb():
        c2, i2 = thomas_factor(dn, en)
        x = thomas_solve(en, c2, i2, bn)
        a = thomas_solve(en, c2, i2, 2 * x)
        return -(a * x).sum(1)
    out["numpy_thomas_fwd_bwd"] = timeit(th_fb, reps)
    ab = np.zeros((3, n))
    ab[0, 1:], ab[1], ab[2, :-1] = en, dn, en
    bT = np.ascontiguousarray(bn.T)
    loop_reps = max(1, min(reps, 3)) if B > 1000 else reps

    def sp():
        for k in range(B):
            scipy.linalg.solve_banded((1, 1), ab, bT[k])
    out["scipy_loop_solve"] = timeit(sp, loop_reps)

    def sp_fb():
        for k in range(B):
            x = scipy.linalg.solve_banded((1, 1), ab, bT[k])
            scipy.linalg.solve_banded((1, 1), ab, 2 * x)
    out["scipy_loop_fwd_bwd"] = timeit(sp_fb, loop_reps)
    per = n * n * 8 / 1e9
    if per > dense_max_gb:
        out["dense_solve"] = out["dense_fwd_bwd"] = None
        out["dense_note"] = f"skipped: one {n}x{n} matrix is {per:.1f} GB"
    else:
        Bd = min(B, 500, max(1, int(dense_max_gb / per / 3)))  # K, LU, grad; time-bounded
        K = torch.diag_embed(diag[:, 0]) + torch.diag_embed(off[:, 0], 1) + \
            torch.diag_embed(off[:, 0], -1)
        Kb = K.expand(Bd, n, n).contiguous()
        bd = brows[:, :Bd].T.unsqueeze(-1).contiguous()
        scale = B / Bd
        out["dense_solve"] = scale * timeit(lambda: torch.linalg.solve(Kb, bd), max(1, reps // 2))

        def d_fb():
            Kg, bg = Kb.detach().requires_grad_(), bd.detach().requires_grad_()
            torch.linalg.solve(Kg, bg).square().sum().backward()
        out["dense_fwd_bwd"] = scale * timeit(d_fb, max(1, reps // 2))
        out["dense_note"] = "" if Bd == B else f"~ measured on B={Bd}, scaled x{scale:g}"
    # accuracy check of the solve against scipy on one profile
    x = tridiag_solve_rows(diag, off, brows, fac)[:, 0].numpy()
    out["max_abs_diff_vs_scipy"] = float(np.abs(
        x - scipy.linalg.solve_banded((1, 1), ab, bT[0])).max())
    return out


def fmt(v):
    return "-" if v is None else f"{v:.3g}"


def table(rows):
    hdr = ("| threads | B | M | layer fwd | layer fwd+bwd | CR solve | CR solve fwd+bwd | "
           "numpy Thomas solve (x) | numpy Thomas fwd+bwd (x) | scipy loop solve (x) | "
           "scipy loop fwd+bwd (x) | dense solve (x) | dense fwd+bwd (x) | note |")
    lines = [hdr, "|" + "---|" * 14]
    for o in rows:
        def rat(k, base):
            v = o[k]
            return "-" if v is None else f"{v:.3g} ({v / o[base]:.2g}x)"
        lines.append(
            f"| {o['threads']} | {o['B']} | {o['M']} | {fmt(o['layer_fwd'])} | "
            f"{fmt(o['layer_fwd_bwd'])} | {fmt(o['cr_solve'])} | {fmt(o['cr_fwd_bwd'])} | "
            f"{rat('numpy_thomas_solve', 'cr_solve')} | {rat('numpy_thomas_fwd_bwd', 'cr_fwd_bwd')} | "
            f"{rat('scipy_loop_solve', 'cr_solve')} | {rat('scipy_loop_fwd_bwd', 'cr_fwd_bwd')} | "
            f"{rat('dense_solve', 'cr_solve')} | {rat('dense_fwd_bwd', 'cr_fwd_bwd')} | "
            f"{o.get('dense_note', '')} |")
    return "\n".join(lines)


def main(out="experiments/results/bench_msm.json", smoke=False, threads=(1, 2), reps=None,
         dense_max_gb=2.0, progress=None):
    """Run the benchmark; returns {'machine', 'rows', 'table'} and writes JSON to ``out``."""
    sizes = [(1, 50), (10, 50), (1, 500)] if smoke else [(1, 200), (100, 200), (10000, 200),
                                                          (1, 20000)]
    reps = reps or (2 if smoke else 7)
    old = torch.get_num_threads()
    rows = []
    try:
        for nt in threads:
            torch.set_num_threads(int(nt))
            for B, M in sizes:
                o = bench_case(B, M, reps, dense_max_gb)
                o["threads"] = int(nt)
                rows.append(o)
                if progress is not None:
                    progress(o)
    finally:
        torch.set_num_threads(old)
    machine = {"platform": platform.platform(), "processor": platform.processor(),
               "cpu_count": os.cpu_count(), "python": platform.python_version(),
               "torch": torch.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
               "dtype": "float64", "threads": list(threads), "reps": reps,
               "statistic": "median ms", "dense_max_gb": dense_max_gb}
    res = {"machine": machine, "rows": rows, "table": table(rows)}
    if out:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as fh:
            json.dump(res, fh, indent=2)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="MSM solver benchmark")
    ap.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    ap.add_argument("--out", default="experiments/results/bench_msm.json")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--reps", type=int)
    ap.add_argument("--dense-max-gb", type=float, default=2.0)
    a = ap.parse_args()
    res = main(out=a.out, smoke=a.smoke, threads=[int(t) for t in a.threads.split(",")],
               reps=a.reps, dense_max_gb=a.dense_max_gb,
               progress=lambda o: print(json.dumps(o), flush=True))
    print(json.dumps(res["machine"]))
    print(res["table"])
