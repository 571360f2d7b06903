"""Benchmark of the relaxation solver: cost of an HVP, Newton-CG against scipy peers, and
sphere accuracy against time.

Reproduce (writes experiments/results/bench_relax.json and prints markdown tables)::

    python experiments/bench_relax.py            # full run, a few minutes on 2 cores
    python experiments/bench_relax.py --smoke    # tiny sizes (the test suite runs this)

Tables:

1. HVP cost: time per gradient and per Hessian-vector product for the three exact
   autograd HVP modes (element blocks, double backward, jvp-of-grad), on a monolayer with
   the regulariser on.
2. Solvers on the same problems and the same stopping rule (max|grad| on free DOFs):
   our Newton-CG (sparse-LU block preconditioner; HVP modes "auto" (the default),
   "reverse" and "element") vs scipy ``trust-krylov`` (same torch energy, with each HVP
   mode: its faster run counts) vs scipy ``L-BFGS-B``; the outer proximal loop is the same.
   Each configuration runs ``--reps`` times (default 2) and its fastest run counts. Then ours
   and trust-krylov again with coarse-to-fine continuation from n/2
   (:func:`~cryptinfer.solver.relax_coarse_to_fine`), each compared with its own kind.
   Sphere and the 37-cell crypt-like monolayer: full relaxation to the same tolerance;
   the speed-up is against the fastest peer that reached it.
3. Free cell -> sphere: relative area error against the sphere of the same volume and
   wall time, next to Surface Evolver's figures for a unit cube (5.8e-5 at 24 576 facets in
   1.2 s; 1.4e-5 at 98 304 facets in 7.7 s on this kind of machine): a direct relax at
   tolerance 1e-8, and continuation from n = 2 through every doubling (as Surface Evolver
   refines and iterates): coarse levels to 1e-4 and the finest to 1e-8 or 1e-6 (the area
   error is the same to 3 digits), and at 24 576 and 98 304 facets faster protocols that
   loosen the tolerances and skip the fine level's preconditioner build
   (``fine_precond="none"``): what the last digits of accuracy cost in time.
4. Cell on a plane -> spherical cap at Young's angle 60, 90 and 120 degrees (basal tension
   -0.5, 0 and 0.5 of the free surface's; the rim slides on the plane): relative energy error
   against the exact cap of the same volume, contact angle and wall time at 1 536, 6 144 and
   24 576 facets, direct and by continuation from n = 2 (the rim free at every level), next
   to Surface Evolver's figures for the same caps (0.01-0.04 s at 384-1 536 facets, 0.15-0.2 s
   at 6 144, about 1 s through its protocol to 24 580 facets, with energy errors 3.3e-5,
   3.4e-5 and 4.3e-5).
5. The default crypt scene (127 cells) at refinements 1 and 2, each in a fresh process:
   wall time, Newton steps, HVPs, time per HVP against time per gradient, peak memory (RSS).
"""
from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np
import torch

from cryptinfer.benchmark import machine as _machine, markdown_table, run_fresh, write_json
from cryptinfer.energy import Energy
from cryptinfer.mesh import BASAL, hex_monolayer, single_cell
from cryptinfer.model import VertexModel
from cryptinfer.patterns import radial_pattern
from cryptinfer.solver import Objective, RelaxOptions, relax, relax_coarse_to_fine
from cryptinfer.solver.newton_cg import NewtonOptions

warnings.filterwarnings("ignore")
KAPPA = 1e4


def _timeit(fn, reps):
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def hvp_table(rings, n, dtype, reps):
    m = hex_monolayer(rings, n=n)
    vm = VertexModel(m, dtype=dtype)
    g = radial_pattern(m, apical=lambda r: 1 + np.exp(-r**2 / 8), basal=1.0, lateral=0.5, dtype=dtype)
    p = vm.params(g, kappa=KAPPA)
    gen = torch.Generator().manual_seed(0)
    x = vm.x0() + 0.02 * torch.randn(m.n_nodes, 3, generator=gen, dtype=dtype)
    p.update(X_ref=vm.x0(), reg_mu=torch.tensor(0.05, dtype=dtype), reg_lam=torch.tensor(0.05, dtype=dtype))
    WR = Energy(list(vm.energy.terms) + [vm.regulariser])
    dofs = vm.rigid_substrate_dofs()
    z = dofs.gather(x)
    v = torch.randn(dofs.n_free, generator=gen, dtype=dtype)
    base = Objective(WR, p, dofs, x)
    t_grad = _timeit(lambda: base.f_and_grad(z), reps)
    rows = []
    for mode in ("element", "reverse", "forward"):
        o = Objective(WR, p, dofs, x, hvp_mode=mode)
        t_setup = _timeit(lambda: o.set_point(z), max(1, reps // 4))
        o.set_point(z)
        t_hvp = _timeit(lambda: o.hvp(v), reps)
        rows.append({"mode": mode, "triangles": m.n_tri, "free_dofs": dofs.n_free, "t_grad_ms": 1e3 * t_grad,
                     "t_setup_ms": 1e3 * t_setup, "t_hvp_ms": 1e3 * t_hvp, "hvp_over_grad": t_hvp / t_grad})
    return rows


def _solve(vm, p, dofs, method, opts, hvp_mode="auto", c2f=False, constraint="rigid", reps=1):
    """One solver configuration, run ``reps`` times; the fastest run's wall time is reported
    (the counts are identical between runs: the solvers are deterministic)."""
    o = RelaxOptions(method=method, newton=NewtonOptions(hvp_mode=hvp_mode), **opts)
    walls = []
    for _ in range(reps):
        r = relax_coarse_to_fine(vm, p, constraint, o, levels=1) if c2f else relax(vm, p, dofs, options=o)
        walls.append(r.wall_time)
    return {"method": method + (" +c2f" if c2f else ""), "hvp_mode": hvp_mode if method != "l-bfgs-b" else "-",
            "success": bool(r.success),
            "wall_s": min(walls), "wall_runs_s": walls, "outer": int(r.n_outer),
            "newton_or_iters": int(r.nit), "hvps": int(r.nhvp), "cg": int(r.ncg),
            "precond_builds": int(r.get("nprecond", 0)) if method == "newton-cg" else None,
            "cg_per_newton": (r.ncg / r.nit) if (method == "newton-cg" and r.nit) else None,
            "grad_max": r.grad_max, "message": r.message[:80]}


def solver_table(cases, dtype, reps=1):
    rows = []
    for name, make, constraint, opts in cases:
        vm, p = make(dtype)
        dofs = vm.free_dofs() if constraint == "free" else vm.rigid_substrate_dofs()
        # ours with each HVP mode ("auto" is the default), the trust-krylov peer with both
        # product modes (its best run counts), L-BFGS-B (gradients only); then ours and
        # trust-krylov with coarse-to-fine continuation from n/2 (relax_coarse_to_fine), where n is even
        runs = [("newton-cg", "auto", False), ("newton-cg", "reverse", False), ("newton-cg", "element", False),
                ("trust-krylov", "reverse", False), ("trust-krylov", "element", False), ("l-bfgs-b", "reverse", False)]
        if vm.mono.n % 2 == 0 and "max_outer" not in opts:
            runs += [("newton-cg", "auto", True), ("trust-krylov", "reverse", True), ("trust-krylov", "element", True)]
        res = [dict(case=name, triangles=vm.mono.n_tri, **_solve(vm, p, dofs, meth, opts, mode, c2f, constraint, reps))
               for meth, mode, c2f in runs]
        # only peers that reached the same tolerance count (L-BFGS-B stops at the first +inf);
        # each of our variants is compared with the best peer run of the same kind (direct or c2f)
        for r in res:
            kind = r["method"].endswith("+c2f")
            peers = [q["wall_s"] for q in res if not q["method"].startswith("newton-cg") and q["success"]
                     and q["method"].endswith("+c2f") == kind]
            ok = r["method"].startswith("newton-cg") and r["success"] and peers
            r["speedup_vs_best_peer"] = min(peers) / r["wall_s"] if ok else None
        rows += res
    return rows


def _sphere_error(r):
    A = float(r.breakdown["surface_tension"])  # uniform tension 1: energy = area
    V = float(r.volumes[0])
    return A / (36 * math.pi * V * V) ** (1 / 3) - 1.0


def sphere_table(ns, dtype, c2f_runs=(), reps: int = 1):
    """Free cell -> sphere: relative area error against the sphere of the same volume.

    ``ns``: a direct :func:`relax` at refinement n (tolerance 1e-8). ``c2f_runs``: tuples
    ``(n, coarse_tol, gtol, fine_precond)``, each a continuation from n = 2 through every
    doubling (Surface Evolver's protocol is the same: refine and iterate), the coarse levels
    to ``coarse_tol``, the finest to ``gtol`` with the preconditioner ``fine_precond``
    (:func:`relax_coarse_to_fine`); the fastest of ``reps`` runs counts.
    """
    rows = []
    for n in ns:
        m = single_cell(n=n)
        vm = VertexModel(m, dtype=dtype)
        p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
        r = relax(vm, p, vm.free_dofs())
        rows.append({"n": n, "facets": m.n_tri, "method": "direct", "coarse_tol": None, "gtol": 1e-8,
                     "fine_precond": "lu", "success": bool(r.success), "wall_s": r.wall_time,
                     "area_rel_error": _sphere_error(r), "newton": int(r.nit), "hvps": int(r.nhvp),
                     "outer_fine": int(r.n_outer)})
    for n, coarse_tol, tol, fine_precond in c2f_runs:
        levels = int(round(math.log2(n // 2)))
        best = None
        for _ in range(reps):
            m = single_cell(n=n)
            vm = VertexModel(m, dtype=dtype)
            p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
            r = relax_coarse_to_fine(vm, p, "free", RelaxOptions(gtol=tol, xtol=tol), levels=levels,
                                     coarse_tol=coarse_tol, fine_precond=fine_precond)
            if best is None or r.wall_time < best.wall_time:
                best = r
        r = best
        rows.append({"n": n, "facets": m.n_tri, "method": f"c2f from n=2 ({levels} levels)", "coarse_tol": coarse_tol,
                     "gtol": tol, "fine_precond": fine_precond, "success": bool(r.success), "wall_s": r.wall_time,
                     "area_rel_error": _sphere_error(r), "newton": int(r.nit), "hvps": int(r.nhvp),
                     "newton_fine": int(r.levels[-1]["newton"]), "outer_fine": int(r.n_outer)})
    return rows


def cap_energy(V: float, ratio: float) -> float:
    """Surface energy of the spherical cap of volume ``V`` at Young's angle
    ``arccos(-ratio)``: ``A_cap + ratio * A_base`` (tension 1 on the free surface, ``ratio``
    on the contact disc), the minimum over shapes on the plane at that volume."""
    c = -ratio
    R = (3 * V / (math.pi * (2 - 3 * c + c**3))) ** (1 / 3)
    return 2 * math.pi * R**2 * (1 - c) + ratio * math.pi * R**2 * (1 - c * c)


def _cap_model(n, deg, dtype):
    ratio = -math.cos(math.radians(deg))
    m = single_cell(n=n)
    vm = VertexModel(m, dtype=dtype)
    g = vm.uniform_gamma(1.0)
    g[torch.as_tensor(m.face_kind == BASAL), 0] = ratio
    return m, vm, vm.params(g, kappa=KAPPA), ratio


def cap_table(degs, direct_ns, c2f_runs, dtype, reps: int = 1):
    """A cell on a rigid plane (basal nodes slide on z = 0, rim free) relaxing to its
    Young's-law cap: relative energy error against the exact cap of the same volume,
    contact angle and wall time.

    ``direct_ns``: a direct :func:`relax` at refinement n (tolerance 1e-8); ``c2f_runs``:
    tuples ``(n, coarse_tol, gtol, fine_precond)`` as in :func:`sphere_table` (continuation
    from n = 2 with the rim free at every level). The fastest of ``reps`` runs counts.
    """
    rows = []
    specs = [(n, None, 1e-8, "lu") for n in direct_ns] + list(c2f_runs)
    for deg in degs:
        for n, coarse_tol, tol, fine_precond in specs:
            best = None
            for _ in range(reps):
                m, vm, p, ratio = _cap_model(n, deg, dtype)
                o = RelaxOptions(gtol=tol, xtol=tol)
                if coarse_tol is None:
                    r = relax(vm, p, vm.rigid_substrate_dofs(fix_boundary=False), options=o)
                else:
                    r = relax_coarse_to_fine(vm, p, "rigid", o, levels=int(round(math.log2(n // 2))), rim="free",
                                             coarse_tol=coarse_tol, fine_precond=fine_precond)
                if best is None or r.wall_time < best.wall_time:
                    best = r
            r = best
            x = r.x.detach().cpu().numpy()
            rim = m.basal & m.boundary
            a = np.linalg.norm(x[rim, :2] - x[rim, :2].mean(0), axis=1).mean()
            E = float(r.breakdown["surface_tension"])
            rows.append({"angle_deg": deg, "n": n, "facets": m.n_tri,
                         "method": "direct" if coarse_tol is None else f"c2f from n=2 ({len(r.levels) - 1} levels)",
                         "coarse_tol": coarse_tol, "gtol": tol, "fine_precond": fine_precond,
                         "success": bool(r.success), "wall_s": r.wall_time,
                         "energy_rel_error": E / cap_energy(float(r.volumes[0]), ratio) - 1.0,
                         "contact_angle_deg": 2 * math.degrees(math.atan(x[:, 2].max() / a)),
                         "outer_fine": int(r.n_outer), "newton": int(r.nit), "hvps": int(r.nhvp)})
    return rows


# Surface Evolver on the same caps, measured on this kind of machine: the time to reach
# each facet count (its refine-and-iterate protocol) and, at 24 580 facets, its energy error
SURFACE_EVOLVER_CAPS = [
    {"facets": "384-1536", "wall_s": "0.01-0.04"},
    {"facets": 6144, "wall_s": "0.15-0.2"},
    {"facets": 24580, "wall_s": "about 1", "energy_rel_error": {"60": 3.3e-5, "90": 3.4e-5, "120": 4.3e-5}},
]


# continuation protocols of the cap table: converged tightly, and the loose protocol that
# is read off the error (coarse and fine levels to 1e-3), the fine level with its LU or
# without a preconditioner (CG on the assembled element products)
_CAP_PROTOCOLS = ((1e-4, 1e-8, "lu"), (1e-3, 1e-3, "lu"), (1e-3, 1e-3, "none"))


# continuation protocols of the sphere table: (coarse_tol, gtol, fine preconditioner); the
# first two converge tightly, the others trade the fine level's tolerance for time
_STRICT = ((1e-4, 1e-8, "lu"), (1e-4, 1e-6, "lu"))
_FAST = ((1e-3, 1e-4, "none"), (1e-3, 1e-3, "lu"), (1e-3, 1e-3, "none"), (3e-3, 1e-3, "none"))


_CRYPT_CASE = r"""
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import torch
torch.set_num_threads(1)
from cryptinfer.benchmark import peak_rss_mb
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate
from cryptinfer.energy import Energy
from cryptinfer.solver import Objective
n = int(sys.argv[1])
t = time.perf_counter()
sim = simulate(default_scene().updated({"tissue.refinement": n}))
wall = time.perf_counter() - t
r, m = sim.result, sim.model
p = dict(r.params, X_ref=r.x, reg_mu=torch.tensor(0.01, dtype=r.x.dtype), reg_lam=torch.tensor(0.01, dtype=r.x.dtype))
WR = Energy(list(m.energy.terms) + [m.regulariser])
dofs = m.rigid_substrate_dofs()
o = Objective(WR, p, dofs, r.x, hvp_mode="element")  # per-product cost of the element HVP
z = dofs.gather(r.x)
def timeit(f, k=10):
    f(); t0 = time.perf_counter()
    for _ in range(k): f()
    return (time.perf_counter() - t0) / k
tg = timeit(lambda: o.f_and_grad(z))
o.set_point(z); v = torch.randn(dofs.n_free, dtype=r.x.dtype)
th = timeit(lambda: o.hvp(v))
ts = timeit(lambda: o.set_point(z), 3)
print(json.dumps({"case": f"default crypt n={n}", "cells": sim.mono.n_cells, "triangles": sim.mono.n_tri,
                  "success": bool(r.success), "wall_s": wall, "outer": int(r.n_outer), "newton": int(r.nit),
                  "hvps": int(r.nhvp), "t_grad_ms": 1e3 * tg, "t_hvp_ms": 1e3 * th, "t_setup_ms": 1e3 * ts,
                  "hvp_over_grad": th / tg, "peak_rss_MB": peak_rss_mb()}))
"""


def crypt_table(ns):
    """The default crypt scene at refinements ``ns``, each in a fresh process (peak RSS)."""
    return [run_fresh(_CRYPT_CASE, n) for n in ns]


def main(smoke: bool = False, out: str | None = None, threads: int = 1, dtype=torch.float64, reps: int = 2) -> dict:
    torch.set_num_threads(threads)

    def sphere_case(n):
        def make(dt):
            vm = VertexModel(single_cell(n=n), dtype=dt)
            return vm, vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
        return make

    def mono_case(rings, n):
        def make(dt):  # the crypt-like pattern of tests/test_relax_shapes.py
            m = hex_monolayer(rings, n=n)
            vm = VertexModel(m, dtype=dt)
            g = radial_pattern(m, apical=lambda r: 1 + 9 * np.exp(-r**2 / 32), basal=1.0, lateral=1.0, dtype=dt)
            return vm, vm.params(g, kappa=KAPPA)
        return make

    if smoke:
        hv = hvp_table(1, 1, dtype, 3)
        cases = [("sphere n=2", sphere_case(2), "free", {"max_outer": 3})]
        sph = sphere_table([2], dtype, c2f_runs=[(4, 1e-4, 1e-6, "lu"), (4, 1e-3, 1e-3, "none")])
        crypt = []
        caps = cap_table([120], [2], [(4, 1e-3, 1e-3, "lu")], dtype)
        reps = 1
    else:
        hv = hvp_table(2, 2, dtype, 20) + hvp_table(2, 4, dtype, 10)
        cases = [("sphere n=4", sphere_case(4), "free", {}), ("sphere n=8", sphere_case(8), "free", {}),
                 ("monolayer 37 cells n=2", mono_case(3, 2), "rigid", {}),
                 ("monolayer 37 cells n=4", mono_case(3, 4), "rigid", {})]
        runs = [(n,) + q for n in (8, 16) for q in _STRICT] + [(n,) + q for n in (32, 64) for q in _STRICT + _FAST]
        sph = sphere_table([4, 8, 16], dtype, c2f_runs=runs, reps=reps)
        crypt = crypt_table([1, 2])
        caps = cap_table([60, 90, 120], [8, 16], [(n,) + q for n in (8, 16, 32) for q in _CAP_PROTOCOLS], dtype, reps)
    sol = solver_table(cases, dtype, reps)
    result = {"machine": dict(_machine(str(dtype)), solver_reps=reps, solver_statistic="min wall over reps"), "hvp": hv, "solvers": sol, "sphere": sph, "crypt": crypt,
              "caps": caps, "surface_evolver_caps": SURFACE_EVOLVER_CAPS,
              "surface_evolver_reference": [{"facets": 24576, "area_rel_error": 5.8e-5, "wall_s": 1.2},
                                            {"facets": 98304, "area_rel_error": 1.4e-5, "wall_s": 7.7}]}
    print("## HVP cost\n" + markdown_table(hv, ["mode", "triangles", "free_dofs", "t_grad_ms", "t_setup_ms", "t_hvp_ms", "hvp_over_grad"]))
    print("\n## Solvers\n" + markdown_table(sol, ["case", "triangles", "method", "hvp_mode", "success", "wall_s", "outer", "newton_or_iters", "hvps",
                                      "precond_builds", "cg_per_newton", "speedup_vs_best_peer"]))
    print("\n## Sphere accuracy vs time\n" + markdown_table(sph, ["n", "facets", "method", "coarse_tol", "gtol", "fine_precond",
                                                       "success", "wall_s", "area_rel_error", "newton", "hvps",
                                                       "newton_fine", "outer_fine"]))
    print("\nSurface Evolver (unit cube -> sphere): 5.8e-5 at 24576 facets in 1.2 s; 1.4e-5 at 98304 facets in 7.7 s")
    print("\n## Caps on the plane: energy against time\n" + markdown_table(caps, ["angle_deg", "n", "facets", "method", "coarse_tol", "gtol",
                                                                  "fine_precond", "success", "wall_s", "energy_rel_error",
                                                                  "contact_angle_deg", "newton", "hvps", "outer_fine"]))
    print("Surface Evolver (same caps): 0.01-0.04 s at 384-1536 facets, 0.15-0.2 s at 6144, about 1 s to 24580 "
          "with energy errors 3.3e-5 / 3.4e-5 / 4.3e-5 at 60 / 90 / 120 deg")
    if crypt:
        print("\n## Default crypt (rigid substrate)\n" + markdown_table(crypt, ["case", "cells", "triangles", "success", "wall_s", "outer",
                                                                   "newton", "hvps", "t_grad_ms", "t_hvp_ms", "t_setup_ms",
                                                                   "hvp_over_grad", "peak_rss_MB"]))
    write_json(result, out, __file__, "bench_relax", smoke)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--out")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    ap.add_argument("--reps", type=int, default=2, help="runs per solver configuration (fastest counts)")
    a = ap.parse_args()
    main(a.smoke, a.out, a.threads, {"float64": torch.float64, "float32": torch.float32}[a.dtype], a.reps)
