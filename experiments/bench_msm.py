"""Benchmark of the batched MSM solver against scipy, dense torch and numpy Thomas.

For B = 1, 100, 10 000 profiles at M = 200 nodes and B = 1 at M = 20 000, in one run:

* ``layer fwd`` / ``layer fwd+bwd``: :class:`cryptinfer.msm.MSMLayer` (shared moduli: the fused
  autograd Function of ``cryptinfer.msm.fused`` with the cached factorisation), forward, and
  forward + backward of a scalar loss w.r.t. ``T_r``, ``lam``, ``mu`` (learnable);
  ``fwd no-mid``: forward with ``midpoints=False``.
* ``scipy loop fwd`` / ``numpy batched fwd``: the same forward (load, solve, nodal and midpoint
  stresses, ``sigma_0`` by the "min" rule) written without the layer, with the layer's own
  coefficient arrays so that all three compute the same discrete map (checked: the largest
  difference relative to the peer's largest value is in the JSON): a Python loop over the
  profiles with ``scipy.linalg.solve_banded`` and numpy per profile, and numpy vectorised
  over the batch with one Thomas sweep (the practical floor of a CPU implementation without
  custom kernels). These are the peers for the layer's forward; the solve-only rows below
  compare the tridiagonal solvers alone.
* ``layer solve`` / ``layer solve fwd+bwd``: the solver the layer uses at that batch size
  (``fused.SharedSolver``: Thomas sweeps for B >= 1024, else cyclic reduction), solve of a
  fresh right-hand side, and factorise + solve + adjoint solve + ``dL/d diag`` (the same work
  as the numpy Thomas fwd+bwd below).
* ``solve`` / ``solve fwd+bwd``: the tridiagonal solve alone (``n = M - 2``) with
  (a) cryptinfer cyclic reduction ``tridiag_solve_rows`` (factorisation cached for solve;
  refactorised for fwd+bwd, gradients w.r.t. diag, off, rhs), (b) a hand-vectorised numpy
  Thomas sweep over the batch (fwd+bwd = factor + 2 solves), (c) a Python loop of
  ``scipy.linalg.solve_banded`` (fwd+bwd = 2 banded solves per profile), (d) dense batched
  ``torch.linalg.solve`` on per-profile (B, n, n) matrices with autograd; where those would
  exceed ``--dense-max-gb`` (default 2 GB), or B > 500, the dense timing is measured on a
  subsample of 500 profiles and scaled linearly (marked ``~``), or skipped (M = 20 000: 3.2 GB per matrix).
  The dense baseline always runs on one thread (with two, MKL's batched LU of this torch
  build errored with "DLASWP parameter 6" and stalled on the project machine).

Prints a markdown table (times in ms; ``(x)`` = other method / the layer for the same
quantity: the layer's forward for the two forward peers, the layer's solver for the solve
rows) and writes JSON with the machine (platform, CPU count, load average,
versions, dtype, torch threads).  Threads are set explicitly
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
from cryptinfer.msm import fem, fused
from cryptinfer.msm.layer import prepare_moduli
from cryptinfer.msm.tridiag import tridiag_factor_rows, tridiag_solve_rows


WARMUPS = []   # (calls, total s) of each timeit warm-up, reported in the JSON
LAST_MIN = [None]  # fastest timed call (ms) of the last timeit


def timeit(fn, reps, min_warm=3, max_warm_s=15.0):
    """Median of ``reps`` timed calls after a warm-up.

    The warm-up runs at least ``min_warm`` calls and goes on (up to ``max_warm_s``) until two
    consecutive calls agree within 1.5x: on the project's VM the first calls that touch fresh
    memory with 2 threads took 1-2.5 s each (against ~30-50 ms in steady state).
    """
    prev, n, t_start = None, 0, time.perf_counter()
    while True:
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        n += 1
        done = n >= min_warm and prev is not None and max(dt, prev) <= 1.5 * min(dt, prev)
        prev = dt
        if done or time.perf_counter() - t_start > max_warm_s:
            break
    WARMUPS.append((n, round(time.perf_counter() - t_start, 3)))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    LAST_MIN[0] = 1e3 * float(min(ts))
    return 1e3 * float(np.median(ts))


def timed(out: dict, key: str, fn, reps, **kw) -> None:
    """``out[key]`` = median ms of :func:`timeit`; the fastest call goes to ``out["min_ms"]``."""
    out[key] = timeit(fn, reps, **kw)
    out.setdefault("min_ms", {})[key] = LAST_MIN[0]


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


def peer_coefficients(r, lam, mu):
    """Numpy copies of the layer's shared coefficients (load stencil, K, stress stencils),
    so that the peers below compute the same discrete map.

    ``r`` (M,) node radii (um), ``lam``, ``mu`` (M-1,) element Lame moduli (mN/m). Returns
    the arrays of :func:`cryptinfer.msm.fused.shared_coefficients` as numpy.
    """
    g = fem.geometry(r)
    lr, mr = prepare_moduli(lam, mu, r.shape[0] - 1, r.dtype, r.device)
    jumps = fem.material_jumps(lr, mr, 0.25)
    co = fused.shared_coefficients(g, lr, mr, jumps if bool(jumps.any()) else None)
    return {k: v.detach().numpy() for k, v in co.items()}


def scipy_loop_forward(T, co):
    """The MSM forward one profile at a time (``scipy.linalg.solve_banded`` per profile, numpy
    for the load and the stresses): what a script without a batched solver does.
    ``T`` (B, M) kPa; returns ``u`` (B, M) um, ``sigma_rr``, ``sigma_tt`` (B, M) mN/m, the two
    midpoint tensions (B, M-1) mN/m and ``sigma_0`` (B,) mN/m (rule "min", ``U = 0``)."""
    B, M = T.shape
    A, rr, tt, rrm, ttm = co["A"], co["rr_st"], co["tt_st"], co["rr_m"], co["tt_m"]
    d, e = co["diag"], co["off"]
    ab = np.zeros((3, M - 2))
    ab[0, 1:], ab[1], ab[2, :-1] = e, d, e
    out = {k: np.empty((B, M)) for k in ("u", "sigma_rr", "sigma_tt")}
    out.update({k: np.empty((B, M - 1)) for k in ("sigma_rr_mid", "sigma_tt_mid")})
    s0 = np.empty(B)
    up = np.zeros(M + 4)
    for b in range(B):
        t = T[b]
        rhs = A[1:-1, 0] * t[:-2] + A[1:-1, 1] * t[1:-1] + A[1:-1, 2] * t[2:]
        up[3:M + 1] = scipy.linalg.solve_banded((1, 1), ab, rhs)
        u = up[2:M + 2]
        srr = sum(rr[:, o] * up[o:o + M] for o in range(5))
        stt = sum(tt[:, o] * up[o:o + M] for o in range(5))
        s = -srr.min()
        out["u"][b] = u
        out["sigma_rr"][b] = srr + s
        out["sigma_tt"][b] = stt + s
        out["sigma_rr_mid"][b] = rrm[:, 0] * u[:-1] + rrm[:, 1] * u[1:] + s
        out["sigma_tt_mid"][b] = ttm[:, 0] * u[:-1] + ttm[:, 1] * u[1:] + s
        s0[b] = s
    out["sigma_0"] = s0
    return out


def numpy_batched_forward(T, co, thomas=None):
    """The same forward hand-vectorised over the batch in numpy (node-first arrays, one
    Thomas sweep over all profiles): the practical floor for a CPU implementation without
    custom kernels. Same outputs and units as :func:`scipy_loop_forward`, shaped (B, ...) as
    views. ``thomas``: a precomputed ``thomas_factor(diag, off)`` (else factorised here)."""
    B, M = T.shape
    A, rr, tt, rrm, ttm = co["A"], co["rr_st"], co["tt_st"], co["rr_m"], co["tt_m"]
    e = co["off"]
    cp, inv = thomas if thomas is not None else thomas_factor(co["diag"], e)
    Tt = np.ascontiguousarray(T.T)
    rhs = A[1:-1, 0:1] * Tt[:-2] + A[1:-1, 1:2] * Tt[1:-1] + A[1:-1, 2:3] * Tt[2:]
    up = np.zeros((M + 4, B))
    up[3:M + 1] = thomas_solve(e, cp, inv, rhs)
    u = up[2:M + 2]
    srr = rr[:, 0:1] * up[0:M]
    stt = tt[:, 0:1] * up[0:M]
    for o in range(1, 5):
        srr += rr[:, o:o + 1] * up[o:o + M]
        stt += tt[:, o:o + 1] * up[o:o + M]
    s = -srr.min(0)
    srr += s
    stt += s
    srm = rrm[:, 0:1] * u[:-1] + rrm[:, 1:2] * u[1:] + s
    stm = ttm[:, 0:1] * u[:-1] + ttm[:, 1:2] * u[1:] + s
    return {"u": u.T, "sigma_rr": srr.T, "sigma_tt": stt.T, "sigma_rr_mid": srm.T,
            "sigma_tt_mid": stm.T, "sigma_0": s}


def _max_rel_diff(res, ref):
    """max over outputs of max|layer - peer| / max|peer| (``res``: an MSMResult)."""
    worst = 0.0
    for k, v in ref.items():
        a = getattr(res, k).detach().numpy()
        worst = max(worst, float(np.abs(a - v).max() / max(np.abs(v).max(), 1e-300)))
    return worst


def bench_case(B, M, reps, dense_max_gb, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    r = radial_grid(100.0, M, crypt_radius=25.0, dtype=dtype)
    lam, mu = element_moduli(r, crypt_radius=25.0, crypt_factor=10.0)
    T = 0.1 * torch.randn(B, M, generator=g, dtype=dtype)
    out = {"B": B, "M": M}
    layer = MSMLayer(r, lam, mu, learnable=True)
    timed(out, "layer_fwd", lambda: layer(T), reps)

    def fb():
        Tg = T.detach().requires_grad_()
        res = layer(Tg)
        (res.sigma_rr.square().sum() + res.sigma_tt.sum()).backward()
        layer.zero_grad(set_to_none=True)
    timed(out, "layer_fwd_bwd", fb, reps)
    timed(out, "layer_fwd_nomid", lambda: layer(T, midpoints=False), reps)
    # the whole forward written without the layer: a per-profile scipy loop and numpy
    # vectorised over the batch, with the layer's own coefficients (same discrete map)
    co = peer_coefficients(r, lam, mu)
    Tn = T.numpy()
    loop_reps = max(1, min(reps, 3)) if B > 1000 else reps
    timed(out, "scipy_loop_fwd", lambda: scipy_loop_forward(Tn, co), loop_reps)
    timed(out, "numpy_batched_fwd", lambda: numpy_batched_forward(Tn, co), reps)
    with torch.no_grad():
        res = layer(T)
    out["scipy_loop_fwd_max_rel_diff"] = _max_rel_diff(res, scipy_loop_forward(Tn, co))
    out["numpy_batched_fwd_max_rel_diff"] = _max_rel_diff(res, numpy_batched_forward(Tn, co))
    # solve only
    geo = fem.geometry(r)
    lr, mr = prepare_moduli(lam, mu, M - 1, dtype, r.device)
    diag, off, _ = fem.assemble(geo, lr, mr)
    n = M - 2
    brows = torch.randn(n, B, generator=g, dtype=dtype)
    fac = tridiag_factor_rows(diag, off)
    timed(out, "cr_solve", lambda: tridiag_solve_rows(diag, off, brows, fac), reps)

    def cr_fb():
        dd, oo, bb = (x.detach().requires_grad_() for x in (diag, off, brows))
        tridiag_solve_rows(dd, oo, bb).square().sum().backward()
    timed(out, "cr_fwd_bwd", cr_fb, reps)
    sol = fused.shared_solver(diag, off)
    out["layer_solver"] = "thomas" if sol.use_thomas(B) else "cr"

    timed(out, "layer_solve", lambda: fused.shared_solve(sol, brows), reps)

    def lay_fb():
        s2 = fused.shared_solver(diag, off)
        x = fused.shared_solve(s2, brows)
        a = fused.shared_solve(s2, x).mul_(2)
        return -(a * x).sum(1)
    timed(out, "layer_solve_fwd_bwd", lay_fb, reps)
    dn, en, bn = diag[:, 0].numpy(), off[:, 0].numpy(), brows.numpy()
    cp, inv = thomas_factor(dn, en)
    timed(out, "numpy_thomas_solve", lambda: thomas_solve(en, cp, inv, bn), reps)

    def th_fb():
        c2, i2 = thomas_factor(dn, en)
        x = thomas_solve(en, c2, i2, bn)
        a = thomas_solve(en, c2, i2, 2 * x)
        return -(a * x).sum(1)
    timed(out, "numpy_thomas_fwd_bwd", th_fb, reps)
    ab = np.zeros((3, n))
    ab[0, 1:], ab[1], ab[2, :-1] = en, dn, en
    bT = np.ascontiguousarray(bn.T)

    def sp():
        for k in range(B):
            scipy.linalg.solve_banded((1, 1), ab, bT[k])
    timed(out, "scipy_loop_solve", sp, loop_reps)

    def sp_fb():
        for k in range(B):
            x = scipy.linalg.solve_banded((1, 1), ab, bT[k])
            scipy.linalg.solve_banded((1, 1), ab, 2 * x)
    timed(out, "scipy_loop_fwd_bwd", sp_fb, loop_reps)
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

        def d_fb():
            Kg, bg = Kb.detach().requires_grad_(), bd.detach().requires_grad_()
            torch.linalg.solve(Kg, bg).square().sum().backward()
        # the dense baseline always runs on one thread: with 2 threads the batched MKL
        # getrf of this torch build printed "Parameter 6 was incorrect on entry to DLASWP"
        # and did not finish within minutes at B = 100 on the project machine
        nt = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            out["dense_solve"] = scale * timeit(lambda: torch.linalg.solve(Kb, bd),
                                                max(1, reps // 2))
            out["dense_fwd_bwd"] = scale * timeit(d_fb, max(1, reps // 2))
        finally:
            torch.set_num_threads(nt)
        out["dense_note"] = "dense on 1 thread" + (
            "" if Bd == B else f"; ~ measured on B={Bd}, scaled x{scale:g}")
    # accuracy check of the solve against scipy on one profile
    ref = scipy.linalg.solve_banded((1, 1), ab, bT[0])
    x = tridiag_solve_rows(diag, off, brows, fac)[:, 0].numpy()
    out["max_abs_diff_vs_scipy"] = float(np.abs(x - ref).max())
    out["layer_solve_max_abs_diff_vs_scipy"] = float(np.abs(fused.shared_solve(sol, brows)[:, 0].numpy() - ref).max())
    return out


def fmt(v):
    return "-" if v is None else f"{v:.3g}"


def table(rows):
    hdr = ("| threads | B | M | layer fwd | layer fwd+bwd | layer fwd no-mid | scipy loop fwd (x) | "
           "numpy batched fwd (x) | layer solve (solver) | layer solve fwd+bwd | numpy Thomas solve (x) | "
           "numpy Thomas fwd+bwd (x) | scipy loop solve (x) | scipy loop fwd+bwd (x) | "
           "CR solve (x) | CR solve fwd+bwd (x) | dense solve (x) | dense fwd+bwd (x) | note |")
    lines = [hdr, "|" + "---|" * 19]
    for o in rows:
        def rat(k, base):
            v = o[k]
            return "-" if v is None else f"{v:.3g} ({v / o[base]:.2g}x)"
        lines.append(
            f"| {o['threads']} | {o['B']} | {o['M']} | {fmt(o['layer_fwd'])} | "
            f"{fmt(o['layer_fwd_bwd'])} | {fmt(o['layer_fwd_nomid'])} | "
            f"{rat('scipy_loop_fwd', 'layer_fwd')} | {rat('numpy_batched_fwd', 'layer_fwd')} | "
            f"{fmt(o['layer_solve'])} ({o['layer_solver']}) | {fmt(o['layer_solve_fwd_bwd'])} | "
            f"{rat('numpy_thomas_solve', 'layer_solve')} | "
            f"{rat('numpy_thomas_fwd_bwd', 'layer_solve_fwd_bwd')} | "
            f"{rat('scipy_loop_solve', 'layer_solve')} | "
            f"{rat('scipy_loop_fwd_bwd', 'layer_solve_fwd_bwd')} | "
            f"{rat('cr_solve', 'layer_solve')} | {rat('cr_fwd_bwd', 'layer_solve_fwd_bwd')} | "
            f"{rat('dense_solve', 'layer_solve')} | "
            f"{rat('dense_fwd_bwd', 'layer_solve_fwd_bwd')} | "
            f"{o.get('dense_note', '')} |")
    return "\n".join(lines)


def main(out="experiments/results/bench_msm.json", smoke=False, threads=(1, 2), reps=None,
         dense_max_gb=2.0, progress=None):
    """Run the benchmark; returns {'machine', 'rows', 'table'} and writes JSON to ``out``."""
    sizes = [(1, 50), (10, 50), (1, 500)] if smoke else [(1, 200), (100, 200), (10000, 200),
                                                          (1, 20000)]
    reps = reps or (2 if smoke else 7)
    old = torch.get_num_threads()
    load_start = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    rows = []
    try:
        for nt in threads:
            torch.set_num_threads(int(nt))
            for B, M in sizes:
                del WARMUPS[:]
                o = bench_case(B, M, reps, dense_max_gb)
                o["threads"] = int(nt)
                o["warmup_calls_s"] = list(WARMUPS)
                rows.append(o)
                if progress is not None:
                    progress(o)
    finally:
        torch.set_num_threads(old)
    machine = {"platform": platform.platform(), "processor": platform.processor(),
               "cpu_count": os.cpu_count(), "python": platform.python_version(),
               "torch": torch.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
               "dtype": "float64", "threads": list(threads), "reps": reps,
               "statistic": "median ms (fastest call of each in rows[i]['min_ms'])", "dense_max_gb": dense_max_gb,
               "loadavg_1_5_15_start": load_start,
               "loadavg_1_5_15_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
               "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MALLOC_MMAP_THRESHOLD_",
                                                       "MALLOC_TRIM_THRESHOLD_")}}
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
