"""Preconditioned truncated Newton-CG with a negative-curvature exit and a line search.

Algorithm (Nocedal & Wright, *Numerical Optimization*, 2nd ed., Alg. 7.1 with a
preconditioner):

1. At ``z_k`` prepare HVPs; build the preconditioner ``M`` (see :mod:`.precond`) at the first
   step (unless a warm one is given) and again only after a CG solve that slowed down.
2. Preconditioned CG on ``H p = -g`` to the relative residual
   ``eta_k = min(cg_rtol, ||g_k|| / ||g_0||)`` (superlinear forcing), at most
   ``max_cg`` products. If a direction of non-positive curvature ``d^T H d <= 0`` appears,
   CG stops: on its first iteration the step is the preconditioned steepest-descent
   direction ``-M g``, afterwards the last iterate. A preconditioner that offers
   ``projected_solve`` (the multigrid one, :mod:`.amg`) gives ``-A^-1 g`` instead, with
   ``A`` the PSD matrix it was assembled from (CG on ``A`` to the same ``eta_k``, counted
   in ``nproj_cg``): one V-cycle is a poor step where the sparse LU's ``-M g`` is that
   step already.
3. The step is capped so no node moves more than ``max_step`` (a length), then an
   Armijo backtracking line search; non-finite energies (inverted mesh, ``+inf`` from a
   barrier) are rejected like any failed trial. Close to round-off, where the energy can
   no longer decrease measurably, a trial whose gradient norm drops is accepted. When the
   energy knows the first step at which it becomes infinite (inverting tetrahedra,
   :meth:`~cryptinfer.energy.EnergyTerm.step_limit`) the search starts at 0.9 of it.
   Each trial point is first corrected for the energy's stiff penalties (the cell volumes):
   a minimum-norm move along their gradients puts them back on their linear prediction
   (:mod:`.correction`; ``correction=False`` turns it off).

Stopping (documented criterion, the same for every method in the benchmarks):
``max_i |g_i| / s_i <= gtol`` over the free DOFs, with per-DOF scales ``s`` (``gscale``;
default 1, and ``gtol`` is an absolute force in the energy's units). With ``s_i`` the area a
DOF carries, ``gtol`` is a traction (:func:`~cryptinfer.solver.relax`, ``traction_tol``).
A run that stops for any other reason has ``success=False`` and says why.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
from scipy.optimize import OptimizeResult

from .objective import Objective
from .precond import BLOCK_KINDS, PRECOND_KINDS

__all__ = ["NewtonOptions", "newton_cg", "pcg"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NewtonOptions:
    """Options of :func:`newton_cg`.

    max_iter : Newton steps.  max_cg : HVPs per Newton step.
    precond : "lu" | "amg" | "jacobi" | "none" (:mod:`.precond`).  hvp_mode : "auto" (default) | "reverse" |
    "element" | "forward" (see :class:`~cryptinfer.solver.objective.Objective`; all exact
    HVPs). An element HVP is the cheapest product (a fraction of a gradient, where double
    backward costs about one), but it needs the element Hessian blocks at its Newton step
    (several gradients' worth); "auto" uses element products at the Newton steps whose
    preconditioner is rebuilt (the blocks are computed then anyway) and double backward at
    the others (``experiments/bench_relax.py``; docs/solver.md); :func:`~cryptinfer.solver.relax`
    with Gauss-Newton preconditioner blocks (which do not need the exact ones) or without a
    preconditioner runs "auto" as "element" (exact blocks at every Newton step, for the
    products alone) where every term gives its Hessian as elements, else as "reverse". "forward" does not support the
    slaved parametrisation (no forward-mode AD through the sparse basis product).
    max_step : largest node displacement of one step (length; None: no cap).
    c1 : Armijo constant.  max_backtrack : halvings before the line search gives up.
    cg_rtol : largest relative CG residual (forcing term).
    max_stall : consecutive accepted steps that do not lower ``max|grad|`` (by 0.1%) and are
        shorter than 1e-6 or change the energy only in its round-off (100 eps relative),
        after which the solve stops (status 4): the energy can no longer resolve progress.
    precond_blocks : "auto" (default) | "projected" | "gauss-newton": the element blocks of
        an "lu" or "jacobi" preconditioner built by :func:`~cryptinfer.solver.relax`
        (:func:`~cryptinfer.solver.precond.build_preconditioner`). "auto" is resolved by
        ``relax``: "projected" for a single cell (free or on a substrate: its curved surfaces'
        tension is balanced by its pressure, and the Gauss-Newton blocks leave those
        curvature terms out) and wherever every coordinate is free, "gauss-newton" for a
        tissue of several cells with held nodes.
    correction : second-order correction of the trial points for the stiff penalties of the
        energy (:mod:`.correction`): the quadratic model of a step is then good at full
        steps, where without it the volume penalty's curvature cuts them (4-6x more Newton
        steps on the crypt and on a cell on a plane; docs/solver.md).
    precond_refresh : the preconditioner is rebuilt when a CG solve needs more than this
        factor times the iterations of the first solve after the last build (or at least
        8); 0 rebuilds it at every Newton step.
    """

    max_iter: int = 200
    max_cg: int = 200
    precond: str = "lu"
    hvp_mode: str = "auto"
    max_step: float | None = None
    c1: float = 1e-4
    max_backtrack: int = 40
    precond_refresh: float = 2.0
    cg_rtol: float = 0.05
    max_stall: int = 5
    precond_blocks: str = "auto"
    correction: bool = True

    def __post_init__(self):
        if self.precond not in PRECOND_KINDS:
            raise ValueError(f"precond must be one of {PRECOND_KINDS}, got {self.precond!r}")
        if self.precond_blocks not in ("auto",) + BLOCK_KINDS:
            raise ValueError(f"precond_blocks must be one of {('auto',) + BLOCK_KINDS}, got {self.precond_blocks!r}")


def pcg(hvp, b, M, rtol: float, maxiter: int):
    """Preconditioned CG for ``H p = b`` with a negative-curvature exit.

    Returns ``(p, iterations, status)`` with status "converged", "maxiter" or
    "negative_curvature" (then ``p`` is the last iterate, or ``None`` on the first iteration).
    """
    p = torch.zeros_like(b)
    r = b.clone()
    y = M(r)
    d = y.clone()
    ry = torch.dot(r, y)
    bnorm = torch.linalg.vector_norm(b)
    for i in range(maxiter):
        Hd = hvp(d)
        dHd = torch.dot(d, Hd)
        if not torch.isfinite(dHd) or dHd <= 0:
            return (None if i == 0 else p), i + 1, "negative_curvature"
        alpha = ry / dHd
        p = p + alpha * d
        r = r - alpha * Hd
        if torch.linalg.vector_norm(r) <= rtol * bnorm:
            return p, i + 1, "converged"
        y = M(r)
        ry_new = torch.dot(r, y)
        d = y + (ry_new / ry) * d
        ry = ry_new
    return p, maxiter, "maxiter"


def newton_cg(obj: Objective, z0: torch.Tensor, gtol: float, options: NewtonOptions = NewtonOptions(),
              precond_builder=None, callback=None, precond=None, gscale: torch.Tensor | None = None) -> OptimizeResult:
    """Minimise ``obj`` from ``z0`` (n_free,) until ``max|grad / gscale| <= gtol``.

    ``gscale`` (n_free,) positive per-DOF scales of the stopping measure (None: 1); the
    line search's round-off acceptance and the stall test use the same measure.

    ``precond_builder(z, obj) -> M`` (called after ``obj.set_point(z, blocks=True)``) returns a
    callable approximating the inverse Hessian (None: identity). ``precond``: a warm start
    ``(M, cg_ref)`` from an earlier solve of a nearby problem (its ``precond`` field): used
    until a CG solve needs more than ``precond_refresh * cg_ref`` iterations, then rebuilt
    as usual. ``callback(info: dict)`` is called after
    every accepted step.
    Returns an ``OptimizeResult`` with ``x`` (n_free,), ``fun``, ``jac``, ``success``,
    ``status`` (0 ok, 1 iteration limit, 2 line search failed, 3 non-finite, 4 stalled), ``message``,
    ``nit`` (Newton steps), ``nhvp``, ``ncg`` (CG iterations on the Hessian, one HVP each),
    ``nproj_cg`` (CG iterations of the preconditioner's own solves on negative curvature, one
    sparse product and one preconditioner application each, no HVP), ``nfev``, ``ngev``, ``nprecond``
    (preconditioner builds) and ``precond`` (the last preconditioner and its reference CG
    count, for a warm start; None if none was built or used).
    """
    z = z0.detach().clone()
    if gscale is not None and tuple(gscale.shape) != tuple(z.shape):
        raise ValueError(f"gscale must have the shape of z0 {tuple(z.shape)}, got {tuple(gscale.shape)}")

    def measure(gv):
        if not gv.numel():
            return 0.0
        return float((gv.abs() if gscale is None else gv.abs() / gscale).max())

    f, g = obj.f_and_grad(z)
    eps = torch.finfo(z.dtype).eps
    if not math.isfinite(f) or not torch.isfinite(g).all():
        return OptimizeResult(x=z, fun=f, jac=g, success=False, status=3, nit=0, nhvp=obj.nhvp, ncg=0,
                              nfev=obj.nfev, ngev=obj.ngev, message="energy or gradient not finite at the start point")
    g0 = float(torch.linalg.vector_norm(g))
    ncg = nproj = 0
    M, cg_ref, rebuild, stall, nbuild = None, None, True, 0, 0
    if precond is not None:
        M, cg_ref = precond
        rebuild = False
    status, message = 1, f"reached max_iter={options.max_iter} Newton steps"
    k = 0
    for k in range(options.max_iter + 1):
        gmax = measure(g)
        if gmax <= gtol:
            status, message = 0, f"converged: max|grad| = {gmax:.3e} <= gtol = {gtol:.3e}"
            break
        if k == options.max_iter:
            break
        build = rebuild or M is None
        obj.set_point(z, blocks=build and precond_builder is not None)
        if build:
            M = precond_builder(z, obj) if precond_builder is not None else (lambda r: r)
            cg_ref = None
            nbuild += precond_builder is not None
        gn = float(torch.linalg.vector_norm(g))
        eta = min(options.cg_rtol, gn / max(g0, 1e-300))
        p, it, cg_status = pcg(obj.hvp, -g, M, eta, options.max_cg)
        obj.release()
        ncg += it
        cg_ref = it if cg_ref is None else cg_ref
        # negative curvature is a property of H, not of M (M is PSD by construction), so it
        # does not call for a new preconditioner; a CG solve that slows down does
        rebuild = options.precond_refresh <= 0 or it > max(8, options.precond_refresh * cg_ref)
        if cg_status == "negative_curvature" and hasattr(M, "projected_solve"):
            p, it_proj = M.projected_solve(g, eta, options.max_cg)
            p = -p
            nproj += it_proj
        if p is None or float(torch.dot(g, p)) >= 0:
            p = -M(g)
        if options.max_step is not None:
            pm = float(p.abs().max())
            if pm > options.max_step:
                p = p * (options.max_step / pm)
        gp = float(torch.dot(g, p))
        corr = obj.stiff_correction(z) if (options.correction and hasattr(obj, "stiff_correction")) else None
        # start below the first step at which the energy is known to become +inf
        # (e.g. a tetrahedron inverting): saves the backtracking through infinite trials
        t_lim = obj.step_limit(z, p) if hasattr(obj, "step_limit") else math.inf
        t, accepted = (1.0 if t_lim > 1.0 else 0.9 * t_lim), False
        for _ in range(options.max_backtrack):
            zt = z + t * p
            if corr is not None:
                zt = corr(zt, t * p)
            ft = obj.f(zt)
            if math.isfinite(ft) and ft <= f + options.c1 * t * gp:
                accepted = True
                break
            if math.isfinite(ft) and abs(ft - f) <= 100 * eps * max(abs(f), 1e-300):
                ft2, gt = obj.f_and_grad(zt)
                if measure(gt) < gmax:
                    accepted = True
                    break
            t *= 0.5
        if not accepted:
            status, message = 2, (f"line search failed at Newton step {k} (max|grad| = {gmax:.3e}, "
                                  f"gtol = {gtol:.3e}, CG: {cg_status})")
            break
        z = zt
        f_old = f
        f, g = obj.f_and_grad(z)
        if not math.isfinite(f) or not torch.isfinite(g).all():
            status, message = 3, f"non-finite energy or gradient after Newton step {k}"
            break
        gnew = measure(g)
        # no progress: max|grad| not lowered by 0.1%, with a step too short to matter or an
        # energy that changed only in its round-off
        idle = t < 1e-6 or abs(f - f_old) <= 100 * eps * max(abs(f_old), 1e-300)
        stall = stall + 1 if (idle and gnew >= 0.999 * gmax and gnew > gtol) else 0
        if stall >= options.max_stall:
            status, message = 4, (f"stalled at Newton step {k + 1}: {stall} steps without lowering max|grad| = "
                                  f"{gnew:.3e} (gtol = {gtol:.3e}), each shorter than 1e-6 or changing the energy "
                                  "only in its round-off; round-off floor above the tolerance?")
            break
        if callback is not None:
            callback({"nit": k + 1, "fun": f, "gmax": gnew, "step": t, "cg": it,
                      "cg_status": cg_status})
        log.debug("newton %d: f=%.10e max|g|=%.3e t=%.3g cg=%d (%s)", k + 1, f, gnew, t, it, cg_status)
    return OptimizeResult(x=z, fun=f, jac=g, success=status == 0, status=status, message=message,
                          nprecond=nbuild, precond=None if M is None or cg_ref is None else (M, cg_ref),
                          nit=k, nhvp=obj.nhvp, ncg=ncg, nproj_cg=nproj, nfev=obj.nfev, ngev=obj.ngev)
