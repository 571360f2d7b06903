"""The gel's known-answer problem solved by the package's own pieces (tests and benchmarks).

:func:`solve_layer` meshes the box ``[0, L] x [0, L/n] x [-h, 0]`` with
:func:`~cryptinfer.gel.mesh.extrude_gel`, loads its top with the consistent nodal forces of
``p0 cos(pi x / L)``, holds the base, puts the sides ``x = 0, L`` on rollers and holds
``u_y = 0`` (plane strain), minimises the neo-Hookean energy minus the load potential with
the package's Newton-CG, and compares the top surface's vertical displacement with
:func:`~cryptinfer.gel.analytic.layer_harmonic_load`.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..energy import Energy
from ..solver.newton_cg import NewtonOptions, newton_cg
from ..solver.dofs import DofMap
from ..solver.objective import Objective
from ..solver.precond import build_preconditioner
from .analytic import layer_harmonic_load
from .energy import NeoHookean, NodalForces, lame
from .mesh import extrude_gel, rectangle_triangulation

__all__ = ["solve_layer"]


def _lbfgs(obj, z0, gtol, u_scale, f_scale):
    """scipy L-BFGS-B on ``(f(z0 + u_scale y) - f0) / f_scale`` (a well-scaled problem: its
    first trial step has the size of the expected displacement, not of the gradient's
    inverse, which would invert the mesh; scipy then stops at the first +inf)."""
    import scipy.optimize as so
    from scipy.optimize import OptimizeResult
    T = lambda a: torch.as_tensor(a, dtype=z0.dtype, device=z0.device)
    zb = z0.cpu().numpy().astype(np.float64)
    f0 = obj.f(z0)

    def fun(y):
        f, g = obj.f_and_grad(T(zb + u_scale * y))
        if not math.isfinite(f):
            return math.inf, np.zeros_like(y)
        return (f - f0) / f_scale, g.cpu().numpy().astype(np.float64) * (u_scale / f_scale)

    r = so.minimize(fun, np.zeros_like(zb), jac=True, method="L-BFGS-B",
                    options={"maxiter": 20000, "maxfun": 40000, "gtol": gtol * u_scale / f_scale, "ftol": 0.0,
                             "maxcor": 20})
    r.x = zb + u_scale * r.x
    f, g = obj.f_and_grad(T(r.x))
    ok = bool(float(g.abs().max()) <= gtol * 1.0000001)
    return OptimizeResult(x=T(r.x), fun=f, success=ok, message=str(r.message), nit=int(r.nit), nhvp=0, ncg=0,
                          nfev=obj.nfev, ngev=obj.ngev)


def solve_layer(n: int, nu: float, volumetric: str = "nodal", E: float = 1.0, L: float = 1.0, h: float = 0.5,
                p0_rel: float = 1e-4, dtype=torch.float64, device=None, gtol_rel: float = 1e-7,
                precond: str = "lu", method: str = "newton-cg") -> dict:
    """Solve the layer problem with ``n`` elements along x (``n/2`` layers, one element in y).

    Returns a dict with the relative max error of the top vertical displacement against the
    analytic solution (``err``), its L2 counterpart (``err_l2``), the solver result
    (``res``), counts and wall time. ``p0_rel`` is the load amplitude relative to ``E``
    (small: the linear limit of the neo-Hookean gel). ``method``: "newton-cg" (ours) or
    "l-bfgs-b" (scipy, the same torch energy and the same gradient tolerance; a peer).
    """
    if method not in ("newton-cg", "l-bfgs-b"):
        raise ValueError(f"method must be 'newton-cg' or 'l-bfgs-b', got {method!r}")
    t0 = time.perf_counter()
    k = math.pi / L
    Xt, tri = rectangle_triangulation(n, 1, L, L / n)
    gel = extrude_gel(Xt, tri, thickness=h, layers=max(1, n // 2), grading=1.0)
    X = np.array(gel.X)
    lam, mu = lame(E, nu)
    p0 = p0_rel * E
    # consistent nodal forces of the pressure field on the top triangles
    f = np.zeros((len(X), 3))
    pz = -p0 * np.cos(k * X[:, 0])
    for t in tri:
        e = X[t[1:]] - X[t[:1]]
        A = 0.5 * np.linalg.norm(np.cross(e[0], e[1]))
        Mloc = A / 12.0 * (np.ones((3, 3)) + np.eye(3))
        f[t, 2] += Mloc @ pz[t]
    held = np.zeros((len(X), 3), bool)
    held[gel.bottom] = True
    held[:, 1] = True
    side = np.isclose(X[:, 0], 0.0) | np.isclose(X[:, 0], L)
    held[side, 0] = True
    dofs = DofMap.from_masks(len(X), held=held, device=device)
    term = NeoHookean(gel.tets, X, volumetric=volumetric, device=device, dtype=dtype)
    energy = Energy([term, NodalForces(X, device=device, dtype=dtype)])
    params = {"gel_lam": torch.tensor(lam, dtype=dtype, device=device),
              "gel_mu": torch.tensor(mu, dtype=dtype, device=device),
              "nodal_forces": torch.as_tensor(f, dtype=dtype, device=device)}
    x0 = torch.as_tensor(X, dtype=dtype, device=device)
    obj = Objective(energy, params, dofs, x0, hvp_mode="element")
    opts = NewtonOptions(max_iter=50, precond=precond, precond_refresh=0.0, max_cg=2000)
    force_scale = p0 * L * L / n  # nodal force scale
    gtol = gtol_rel * force_scale
    if method == "newton-cg":
        res = newton_cg(obj, dofs.gather(x0), gtol, opts,
                        precond_builder=lambda z, o: build_preconditioner(precond, energy, dofs.scatter(z, x0), params,
                                                                          dofs, blocks=o.blocks, lowrank=o.lowrank))
    else:
        res = _lbfgs(obj, dofs.gather(x0), gtol, u_scale=p0_rel * L, f_scale=p0 * p0_rel * L ** 3)
    x = dofs.scatter(res.x, x0).detach().cpu().numpy()
    top = np.asarray(gel.top)
    _, W = layer_harmonic_load(k, h, lam, mu, p0, [0.0])
    uz = x[top, 2] - X[top, 2]
    ref = W[0] * np.cos(k * X[top, 0])
    err = float(np.abs(uz - ref).max() / abs(W[0]))
    err_l2 = float(np.sqrt(np.mean((uz - ref) ** 2) / np.mean(ref**2)))
    return {"n": n, "nu": nu, "volumetric": volumetric, "tets": gel.n_tets, "nodes": len(X), "err": err,
            "err_l2": err_l2, "W0": float(W[0]), "res": res, "newton": int(res.nit), "nhvp": int(res.nhvp),
            "ncg": int(res.ncg), "wall_time": time.perf_counter() - t0, "dtype": str(dtype).replace("torch.", "")}
