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

__all__ = ["solve_layer", "solve_punch"]


def _lbfgs(obj, z0, gtol, u_scale, f_scale, restarts: int = 20):
    """scipy L-BFGS-B on ``(f(z0 + u_scale y) - f0) / f_scale`` (a well-scaled problem: its
    first trial step has the size of the expected displacement, not of the gradient's
    inverse, which would invert the mesh); a trial point with an inverted element gets a huge
    finite value, from which scipy's line search backs off (at ``+inf`` it stops).

    scipy stops when a line search returns no decrease (``ftol = 0``: "relative reduction
    of f <= factr * epsmch") or fails ("abnormal termination"), which a stale curvature
    memory can cause far above the tolerance; the peer then restarts from where it
    stopped with an empty memory, at most ``restarts`` times, until the gradient is at
    ``gtol`` or a run makes no progress. Any other stop (the gradient tolerance, the
    iteration or evaluation limit, scipy's "rounding errors prevent progress") ends it. The
    limits (20 000 iterations, 40 000 evaluations) hold per run. ``nit`` counts every
    iteration, ``restarts`` the restarts taken, ``message`` is the last run's."""
    import scipy.optimize as so
    from scipy.optimize import OptimizeResult
    T = lambda a: torch.as_tensor(a, dtype=z0.dtype, device=z0.device)
    zb = z0.cpu().numpy().astype(np.float64)
    f0 = obj.f(z0)

    def fun(y):
        f, g = obj.f_and_grad(T(zb + u_scale * y))
        if not math.isfinite(f):   # an inverted element: a huge finite value makes the line search back off
            return 1e10, np.zeros_like(y)
        return (f - f0) / f_scale, g.cpu().numpy().astype(np.float64) * (u_scale / f_scale)

    opts = {"maxiter": 20000, "maxfun": 40000, "gtol": gtol * u_scale / f_scale, "ftol": 0.0, "maxcor": 20}
    y, nit, taken, fy = np.zeros_like(zb), 0, 0, 0.0
    for attempt in range(restarts + 1):
        r = so.minimize(fun, y, jac=True, method="L-BFGS-B", options=opts)
        nit += int(r.nit)
        progress = float(r.fun) < fy
        y, fy = r.x, float(r.fun)
        stuck = any(w in str(r.message).upper() for w in ("FACTR", "ABNORMAL"))   # not the pgtol stop
        if stuck and progress and attempt < restarts and float(np.abs(r.jac).max()) > opts["gtol"]:
            taken += 1
            continue
        break
    x = zb + u_scale * y
    f, g = obj.f_and_grad(T(x))
    ok = bool(float(g.abs().max()) <= gtol * 1.0000001)
    return OptimizeResult(x=T(x), fun=f, success=ok, message=str(r.message), nit=nit, nhvp=0, ncg=0,
                          nfev=obj.nfev, ngev=obj.ngev, restarts=taken)


def _minimise(method, obj, energy, params, dofs, x0, gtol, precond, options, u_scale, f_scale):
    """Minimise ``obj`` (an element-HVP :class:`Objective` of ``energy`` around ``x0``) from
    ``x0`` to ``max|grad| <= gtol``: the package's Newton-CG with the ``precond``
    preconditioner (``options``), or the L-BFGS-B peer (:func:`_lbfgs`, scaled by ``u_scale``
    and ``f_scale``)."""
    z0 = dofs.gather(x0)
    if method == "l-bfgs-b":
        return _lbfgs(obj, z0, gtol, u_scale=u_scale, f_scale=f_scale)
    return newton_cg(obj, z0, gtol, options,
                     precond_builder=lambda z, o: build_preconditioner(precond, energy, dofs.scatter(z, x0), params,
                                                                       dofs, blocks=o.blocks, lowrank=o.lowrank))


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
    res = _minimise(method, obj, energy, params, dofs, x0, gtol, precond, opts, u_scale=p0_rel * L,
                    f_scale=p0 * p0_rel * L ** 3)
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


def solve_punch(n: int, nu: float = 0.49, E: float = 1.0, depth: float = 0.2, patch: float = 0.4,
                volumetric: str = "nodal", method: str = "newton-cg", precond: str = "lu",
                gtol_rel: float = 1e-8, dtype=torch.float64, device=None) -> dict:
    """The frictionless punch on a unit cube: a standard gel benchmark for comparing with
    other finite-element codes.

    The cube ``[0, 1]^2 x [-1, 0]`` is meshed with ``n^3`` hexahedra of 6 linear tetrahedra
    each (``6 n^3`` tetrahedra: :func:`~cryptinfer.gel.mesh.extrude_gel` of a structured
    triangulation, ``n`` uniform layers); the bottom ``z = -1`` is clamped; the top nodes in
    the central ``patch x patch`` square are pushed down by ``depth`` (their ``z`` held at
    ``-depth``, ``x`` and ``y`` free: frictionless); everything else is free. Compressible
    neo-Hookean, Young's modulus ``E`` (the unit of stress), Poisson ratio ``nu``.

    One solve from the start ``u_z = -depth (1 + z)`` under the patch (zero elsewhere; no
    tetrahedron is inverted), to ``max|grad| <= gtol_rel * max|grad(start)|``. ``method``:
    "newton-cg" (the package's Newton-CG with the ``precond`` preconditioner, element HVPs)
    or "l-bfgs-b" (scipy on the same torch energy and gradient: the peer).

    Returns a dict: ``n``, ``tets``, ``nodes``, ``free_dofs``, ``success``, ``force`` (the
    punch's total force, ``-sum dW/dz`` over the patch nodes, in units of ``E``; positive:
    the gel pushes back), ``energy``, ``newton`` (Newton steps or L-BFGS iterations),
    ``ncg`` (CG iterations on the Hessian), ``nproj_cg`` (the multigrid preconditioner's own CG
    iterations on negative curvature, :func:`~cryptinfer.solver.newton_cg.newton_cg`), ``nhvp``,
    ``restarts`` (the peer's restarts, :func:`_lbfgs`), ``message`` (the solver's last stop),
    ``wall_time`` (s, mesh to answer), ``res``.
    """
    if method not in ("newton-cg", "l-bfgs-b"):
        raise ValueError(f"method must be 'newton-cg' or 'l-bfgs-b', got {method!r}")
    if not (0 < depth < 1 and 0 < patch < 1):
        raise ValueError(f"depth and patch must lie in (0, 1), got {depth!r}, {patch!r}")
    t0 = time.perf_counter()
    Xt, tri = rectangle_triangulation(n, n, 1.0, 1.0)
    gel = extrude_gel(Xt, tri, thickness=1.0, layers=n, grading=1.0)
    X = np.array(gel.X)
    top = np.asarray(gel.top_nodes)
    half = 0.5 * patch + 1e-9
    under = (np.abs(X[:, 0] - 0.5) <= half) & (np.abs(X[:, 1] - 0.5) <= half)
    punch = np.zeros(len(X), bool)
    punch[top[under[top]]] = True
    held = np.zeros((len(X), 3), bool)
    held[np.asarray(gel.bottom)] = True
    held[punch, 2] = True
    x0 = X.copy()
    x0[under, 2] -= depth * (1.0 + X[under, 2])
    dofs = DofMap.from_masks(len(X), held=held, device=device)
    lam, mu = lame(E, nu)
    energy = Energy([NeoHookean(gel.tets, X, volumetric=volumetric, device=device, dtype=dtype)])
    params = {"gel_lam": torch.tensor(lam, dtype=dtype, device=device),
              "gel_mu": torch.tensor(mu, dtype=dtype, device=device)}
    xs = torch.as_tensor(x0, dtype=dtype, device=device)
    obj = Objective(energy, params, dofs, xs, hvp_mode="element")
    z0 = dofs.gather(xs)
    _, g0 = obj.f_and_grad(z0)
    gtol = gtol_rel * float(g0.abs().max())
    res = _minimise(method, obj, energy, params, dofs, xs, gtol, precond,
                    NewtonOptions(max_iter=200, precond=precond, max_cg=2000), u_scale=depth / n,
                    f_scale=E * depth * depth / n)
    x = dofs.scatter(res.x, xs).detach().requires_grad_(True)
    W = energy(x, params)
    (g,) = torch.autograd.grad(W, x)
    force = -float(g[torch.as_tensor(punch, device=g.device), 2].sum())   # the gel pushes back: > 0
    return {"n": n, "nu": nu, "method": method, "precond": precond if method == "newton-cg" else "-",
            "tets": gel.n_tets, "nodes": len(X), "free_dofs": int(z0.numel()), "success": bool(res.success),
            "force": force, "energy": float(W.detach()), "newton": int(res.nit), "ncg": int(res.get("ncg", 0)),
            "nproj_cg": int(res.get("nproj_cg", 0)), "restarts": int(res.get("restarts", 0)),
            "message": str(res.get("message", "")),
            "nhvp": int(res.get("nhvp", 0)), "wall_time": time.perf_counter() - t0, "res": res,
            "dtype": str(dtype).replace("torch.", "")}
