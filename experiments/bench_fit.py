"""Cost of the fits against the forward relaxes they are made of.

Three comparisons, each against its peer in the same run (fastest of ``--reps``):

1. **Rigid gamma_max fit of 20 crypts** (``data/tractions/``, synthetic): one relax, one
   observation and a closed-form least-squares solve with a 1000-sample bootstrap, against
   one forward relax (``cryptinfer.scene.run.simulate``); aim within 1.2x.
2. **One adjoint gradient** of a profile misfit with respect to three parameters
   (``gamma_max``, ``apical_peak``, ``lateral``) at a converged equilibrium, preconditioner
   build included (:meth:`cryptinfer.inference.Equilibrium.vjp`), against one forward relax
   (aim under 0.2x) and against central finite differences (two warm-started relaxes per
   parameter).
3. **Gel gamma_max fit** (pooled, 20 crypts made by the gel model itself at known
   tensions): warm-started relaxes with forward-sensitivity Jacobians
   (:func:`cryptinfer.inference.fit_nonlinear`), against one joint tissue-gel relax; aim
   within 4x.

Reproduce::

    python experiments/bench_fit.py                 # default crypt; gel at refinement 1
    python experiments/bench_fit.py --smoke         # small scenes (tests)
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
from cryptinfer.inference import (Equilibrium, ForwardModel, TractionDataset, fit_nonlinear, fit_rigid,
                                  read_traction_dataset)
from cryptinfer.inference.forward import FIT_TRACTION_TOL_KPA
from cryptinfer.inference.observe import observe_normal_traction
from cryptinfer.scene import default_scene
from cryptinfer.scene.pipeline import relax_options
from cryptinfer.scene.run import simulate
from cryptinfer.solver import relax

DATA = Path(__file__).resolve().parents[1] / "data" / "tractions" / "synthetic_normal_tractions.csv"
GRAD_PARAMS = ("gamma_max", "apical_peak", "lateral")


def _best(fn, reps):
    out, ts = None, []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, min(ts)


def _rigid_fit(scene, reps):
    data = read_traction_dataset(DATA)
    sim, t_relax = _best(lambda: simulate(scene), reps)
    res, t_fit = _best(lambda: fit_rigid(scene, data, bootstrap=1000, seed=0), reps)
    return sim, res, [{"comparison": "rigid fit", "case": "forward relax (peer)", "wall_s": t_relax, "ratio": 1.0},
                      {"comparison": "rigid fit", "case": f"fit of {data.n_crypts} crypts + 1000 bootstrap",
                       "wall_s": t_fit, "ratio": t_fit / t_relax}]


def _adjoint(sim, t_relax, reps):
    mono, scene = sim.mono, sim.scene
    r = np.arange(1.0, 0.6 * scene.tissue.rings * scene.tissue.cell_width_um, 2.0)

    def misfit(eq, x, th):
        m = observe_normal_traction(eq.force(x, th), x, mono, r, 6.0, on_support=mono.boundary)
        return ((m - 0.1) ** 2).sum()

    def adjoint():
        eq = Equilibrium.from_simulation(sim)
        th = eq.theta(requires_grad=True)
        x = eq.x.clone().requires_grad_(True)
        L = misfit(eq, x, th)
        gx, *gth = torch.autograd.grad(L, [x] + [th[k] for k in GRAD_PARAMS])
        adj = eq.vjp(gx, names=GRAD_PARAMS)
        return {k: float(adj[k] + g) for k, g in zip(GRAD_PARAMS, gth)}

    grad, t_adj = _best(adjoint, reps)
    eq = Equilibrium.from_simulation(sim)
    dofs = sim.model.rigid_substrate_dofs(rim=scene.substrate.rim)
    opts = relax_options(scene)

    def fd():
        out = {}
        for k in GRAD_PARAMS:
            h = 1e-4 * abs(eq.theta0[k])
            vals = []
            for s in (1, -1):
                th = eq.parameters.theta(dict(eq.theta0, **{k: eq.theta0[k] + s * h}))
                res = relax(sim.model, eq.parameters(th), dofs, x0=sim.result.x, options=opts)
                vals.append(float(misfit(eq, res.x.clone().requires_grad_(True), th)))
            out[k] = (vals[0] - vals[1]) / (2 * h)
        return out

    g_fd, t_fd = _best(fd, 1)
    rel = max(abs(grad[k] - g_fd[k]) / abs(g_fd[k]) for k in GRAD_PARAMS)
    rows = [{"comparison": "gradient (3 parameters)", "case": "forward relax (peer)", "wall_s": t_relax, "ratio": 1.0},
            {"comparison": "gradient (3 parameters)", "case": "adjoint (one solve)", "wall_s": t_adj,
             "ratio": t_adj / t_relax},
            {"comparison": "gradient (3 parameters)", "case": "central FD (6 warm relaxes)", "wall_s": t_fd,
             "ratio": t_fd / t_relax}]
    return rows, {"adjoint": grad, "fd": g_fd, "max_rel_difference": rel}


def _gel_fit(scene, reps):
    sim, _ = _best(lambda: simulate(scene), 1)
    coupled = sim.coupled
    opts = relax_options(scene)
    _, t_relax = _best(lambda: relax(coupled, sim.gel_params, coupled.dofs(), x0=coupled.x0(), options=opts), reps)
    r = np.arange(1.0, 0.6 * scene.tissue.rings * scene.tissue.cell_width_um, 2.0)
    fm = ForwardModel(scene, r, 6.0, sim=sim)
    truth = np.random.default_rng(0).normal(3.4, 0.3, 20)
    base = fm.profile({"gamma_max": 3.4})
    T = np.stack([base * g / 3.4 for g in truth])       # crypt-to-crypt scale, the shape of the model at 3.4
    data = TractionDataset(r, T, None, [f"c{i}" for i in range(20)], ["<synthetic>"] * 20)

    def fit():
        f = ForwardModel(scene, r, 6.0, sim=sim)
        return fit_nonlinear(f, data, ["gamma_max"], start={"gamma_max": scene.tension.gamma_max_mN_per_m},
                             per_crypt=False, bootstrap=1000)

    out, t_fit = _best(fit, reps)
    rows = [{"comparison": "gel fit", "case": "joint tissue-gel relax (peer)", "wall_s": t_relax, "ratio": 1.0},
            {"comparison": "gel fit", "case": f"pooled gamma_max fit, 20 crypts ({out.nfev} evaluations, "
                                              f"{out.n_relax - 1} relaxes)", "wall_s": t_fit, "ratio": t_fit / t_relax}]
    return rows, {"estimate": float(out.pooled[0]), "truth_mean": float(truth.mean()),
                  "gel_tetrahedra": int(coupled.gel.n_tets)}


def main(smoke: bool = False, reps: int = 2, out=None) -> dict:
    torch.set_num_threads(1)
    # every scene at the fits' equilibrium tolerance (FIT_TRACTION_TOL_KPA): the finite
    # differences the adjoint is checked against need it
    tight = {"solver.traction_tol_kPa": FIT_TRACTION_TOL_KPA, "solver.xtol": 1e-8}
    scene = default_scene().updated({"tissue.refinement": 1, **tight} if smoke else tight)
    sim, fit, rows = _rigid_fit(scene, reps)
    r2, grad = _adjoint(sim, rows[0]["wall_s"], reps)
    rows += r2[1:]
    gel = default_scene().updated({"tissue.refinement": 1, "substrate.kind": "neo-hookean", "substrate.E_kPa": 1.0,
                                   "substrate.layers": 3 if smoke else 4, **tight,
                                   **({"tissue.rings": 4, "substrate.rim": "rollers"} if smoke else {})})
    r3, gel_out = _gel_fit(gel, reps)
    rows += r3
    print(markdown_table(rows, ["comparison", "case", "wall_s", "ratio"]))
    print(f"adjoint against FD: largest relative difference {grad['max_rel_difference']:.2e}")
    result = {"rows": rows, "gamma_max_mN_per_m": fit.fit.pooled, "relax_success": bool(sim.result.success),
              "gradient": grad, "gel_fit": gel_out, "scene": scene.to_dict(), "gel_scene": gel.to_dict(), "reps": reps,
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
