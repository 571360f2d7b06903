"""Relaxation to the equilibrium of ``W``: the proximal (updated-reference) outer loop.

``x_{k+1} = argmin_x W(x) + R(x; x_k)`` (docs/physics.md §3), where ``R`` is the fictitious
membrane :class:`~cryptinfer.energy.MembraneRegulariser` with reference ``x_k`` and moduli
``reg_mu = reg_eta * gamma_ref``. Each inner problem is solved by Newton-CG (or, for
comparison, scipy ``trust-krylov`` or ``L-BFGS-B`` on the same torch energy).

Stopping criteria (both must hold, checked after every outer step):

* the residual of ``W`` alone (without the regulariser), ``g = B^T grad W(x_{k+1})`` on the
  reduced coordinates of :mod:`.slaved` (with ``parametrisation="full"``: the gradient on
  the free DOFs), so the result is an equilibrium of ``W`` with the nodes distributed by
  the parametrisation, is small:

  - with ``traction_tol`` (the traction rule, the scenes' default): ``max_j |g_j| / a_j
    <= traction_tol``, where ``a_j = sum_i |B_ij| A_i`` is the area the coordinate carries
    (``A_i`` the lumped nodal areas, ``model.node_areas``; one coordinate of a node with
    every coordinate free carries ``A_i``). ``g_j / a_j`` is a force per area, a traction
    (kPa for nN and um), so the same tolerance means the same thing at every refinement
    and in the unit of the traction output; docs/solver.md;
  - otherwise (the relative rule) ``max_j |g_j| <= gtol * force_scale``, ``force_scale``
    (default ``gamma_ref * width``, ``gamma_ref`` the largest tension) a nodal force, which
    shrinks with the nodes' areas as the mesh is refined; and
* ``max|x_{k+1} - x_k| <= xtol * width``.

``traction_residual`` (the traction measure above) is reported with either rule.
With the augmented-Lagrangian volume term, multipliers are updated after every outer
step (``lambda += kappa (V - V0)``) and the volume error enters the criteria through the
gradient of ``W``.

Degeneracy is reported, never hidden: after every outer step the mesh quality relative to
the initial configuration is measured (:func:`~cryptinfer.model.mesh_quality`); a run
whose triangles collapse stops with ``success=False`` naming the cells and faces.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import scipy.optimize as so
import torch
from scipy.optimize import OptimizeResult

from ..energy import Energy
from .newton_cg import NewtonOptions, newton_cg
from .objective import DofMap, Objective
from .precond import build_preconditioner

__all__ = ["RelaxOptions", "relax", "dof_areas", "METHODS"]

log = logging.getLogger(__name__)
METHODS = ("newton-cg", "trust-krylov", "l-bfgs-b")


@dataclass(frozen=True)
class RelaxOptions:
    """Options of :func:`relax` (all lengths relative to ``width``, forces to ``force_scale``).

    gtol, xtol : stopping tolerances of the relative rule and of the step (see module
        docstring); defaults 1e-8 / 1e-8 in float64. In float32 use about 1e-4 (round-off floor).
    traction_tol : the traction rule's tolerance (force per area in the model's units: kPa
        for nN and um); None: the relative rule with ``gtol``.
    max_outer : outer (reference-update) steps.
    reg_eta : regulariser shear modulus relative to ``gamma_ref``; reg_lam_ratio: its
        ``lam / mu``. On an inner failure the modulus is raised 4x and the step retried
        (at most ``max_retries`` times).
    inner_rtol : inner tolerance relative to the current ``max|grad W|`` (inexact proximal
        steps; never below ``gtol / 2``).
    method : "newton-cg" (ours), "trust-krylov" or "l-bfgs-b" (scipy peers, same energy).
    parametrisation : "slaved" (default): each outer step works on the reduced coordinates
        of :mod:`.slaved` (nodes follow the cell vertices tangentially; the stopping rule
        uses ``B^T grad W``); "full": every free coordinate (the discrete tangential
        minimiser can be degenerate on curved heterogeneous faces).
    newton : :class:`NewtonOptions` of the inner Newton-CG.
    precond_reuse_step : after an outer step that moved no node by more than this (relative
        to ``width``), the next inner solve starts with the last preconditioner instead of
        building one (Newton-CG rebuilds it as soon as CG slows down; 0: always build).
    collapse_area, collapse_edge : area and edge-length ratios (current / initial) below
        which a triangle counts as collapsed.
    force_scale, gamma_ref, width : None = derived from params and the mesh.
    """

    gtol: float = 1e-8
    xtol: float = 1e-8
    traction_tol: float | None = None
    max_outer: int = 200
    reg_eta: float = 0.05
    reg_eta_min: float = 1e-5
    reg_shrink: float = 0.25
    reg_lam_ratio: float = 1.0
    max_retries: int = 6
    inner_rtol: float = 0.05
    method: str = "newton-cg"
    parametrisation: str = "slaved"
    newton: NewtonOptions = field(default_factory=NewtonOptions)
    precond_reuse_step: float = 1e-2
    collapse_area: float = 1e-3
    collapse_edge: float = 1e-2
    force_scale: float | None = None
    gamma_ref: float | None = None
    width: float | None = None

    def __post_init__(self):
        if self.parametrisation not in ("slaved", "full"):
            raise ValueError(f"parametrisation must be 'slaved' or 'full', got {self.parametrisation!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        for k in ("gtol", "xtol", "reg_eta"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be positive, got {v!r}")
        t = self.traction_tol
        if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
            raise ValueError(f"traction_tol must be a positive number or None, got {t!r}")


def _block_kind(model, dofs) -> str:
    """The preconditioner's element blocks for ``precond_blocks="auto"``: "projected" exact
    blocks for one cell (free, or on a substrate) and wherever every coordinate is free,
    "gauss-newton" for a tissue of several cells with held nodes.

    A single cell's surfaces are curved, their tension balanced by its pressure, so the
    tensions' curvature terms, which Gauss-Newton blocks leave out, matter: projected blocks
    took 2x fewer products and 2x less time on a cell relaxing to its cap on a plane, and
    1.6x fewer on the free sphere. A monolayer's faces stay close to flat polygons between
    its junctions, and there Gauss-Newton blocks took 10-40% fewer products (the crypt at
    refinement 2; the 37-cell crypt-like monolayer at n = 4). docs/solver.md, "Design choices".
    """
    mono = getattr(model, "mono", None)
    one_cell = mono is not None and mono.n_cells == 1
    held = dofs.n_free < 3 * dofs.n_nodes
    return "gauss-newton" if (held and not one_cell) else "projected"


def dof_areas(model, x: torch.Tensor, dk) -> torch.Tensor:
    """(n_q,) ``a_j = sum_i |B_ij| A_i`` (um^2): the area each coordinate of ``dk`` (a
    :class:`DofMap` or the slaved parametrisation) carries, from the lumped nodal areas
    ``A_i = model.node_areas(x)``. A residual force ``g_j`` (nN) over ``a_j`` is the traction
    (kPa) of the traction rule."""
    a3 = model.node_areas(x).repeat_interleave(3).detach().cpu().numpy().astype(np.float64)
    return torch.as_tensor(abs(dk.B).T @ a3, dtype=x.dtype, device=x.device).clamp_min(1e-300)


def _scipy_inner(method: str, obj: Objective, z0: torch.Tensor, gtol: float, max_iter: int):
    dt, dev = z0.dtype, z0.device
    T = lambda a: torch.as_tensor(a, dtype=dt, device=dev)
    state = {"z": None}

    def fun(zn):
        f, g = obj.f_and_grad(T(zn))
        if not math.isfinite(f):
            return math.inf, np.zeros_like(zn)
        return f, g.cpu().numpy().astype(np.float64)

    if method == "l-bfgs-b":
        r = so.minimize(fun, z0.cpu().numpy().astype(np.float64), jac=True, method="L-BFGS-B",
                        options={"maxiter": max_iter * 20, "maxfun": max_iter * 40, "gtol": gtol, "ftol": 0.0, "maxcor": 20})
    else:
        def hessp(zn, v):
            zt = T(zn)
            if state["z"] is None or not np.array_equal(state["z"], zn):
                obj.set_point(zt)
                state["z"] = zn.copy()
            return obj.hvp(T(v)).cpu().numpy().astype(np.float64)

        r = so.minimize(fun, z0.cpu().numpy().astype(np.float64), jac=True, hessp=hessp, method="trust-krylov",
                        options={"maxiter": max_iter, "gtol": gtol})
    f, g = obj.f_and_grad(T(r.x))
    ok = math.isfinite(f) and float(g.abs().max()) <= gtol * 1.0000001
    return OptimizeResult(x=T(r.x), fun=f, jac=g, success=ok, status=0 if ok else 1,
                          message=str(r.message), nit=int(r.get("nit", 0)), nhvp=obj.nhvp, ncg=0,
                          nfev=obj.nfev, ngev=obj.ngev)


def _collapse_account(quality: dict) -> str:
    """The collapse message's tail: the mechanism (``quality["collapse_reason"]``,
    :func:`~cryptinfer.model.collapse_mechanism`, which names the shrunk junctions of an
    intercalation itself) and, otherwise, the shrunk junctions (:func:`_shrunk`)."""
    reason = quality.get("collapse_reason") or ""
    kind = quality.get("collapse_mechanism")
    tail = ("" if kind == "intercalation" else
            _shrunk(quality, "junctions shrunk with it" if kind == "extrusion" else "junctions shrunk towards a T1"))
    return tail + (f"; {reason}" if reason else "")


def _shrunk(quality: dict, heading: str = "junctions shrunk towards a T1") -> str:
    """The collapse message's account of the (up to six shortest) cell junctions shrunk below
    10% of their length (heading for a T1, which the fixed topology cannot make), if the
    model reports them."""
    pairs = quality.get("shrunk_junctions") or []
    if not pairs:
        return ""
    items = ", ".join(f"{k} {tuple(p)} at {100 * r:.2g}%" for p, k, r in
                      zip(pairs, quality["shrunk_junction_kinds"], quality["shrunk_junction_ratios"]))
    return f"; {heading} (cells, length left): {items}"


def relax(model, params: dict, dofs: DofMap, x0: torch.Tensor | None = None,
          options: RelaxOptions = RelaxOptions(), callback=None) -> OptimizeResult:
    """Relax ``model`` (a :class:`~cryptinfer.model.VertexModel`) to an equilibrium of ``W``.

    Parameters
    ----------
    model : a :class:`~cryptinfer.model.VertexModel` or a model with the same interface
        (:class:`~cryptinfer.gel.TissueOnGel`): ``energy`` (W), ``regulariser``, ``mono``,
        ``n_nodes``, ``x0()``, ``volumes(x)``, ``reduced_dofs(x, dofs)``, ``quality(...)``.
    params : parameter mapping from ``model.params(...)`` (copied; multipliers updated in the copy).
    dofs : the constraints (``model.free_dofs()`` or ``model.rigid_substrate_dofs()``).
    x0 : (N, 3) start positions (default: the reference monolayer). Fixed DOFs keep x0.
    callback : called after every outer step with that step's ``history`` entry (outer step,
        energy ``W``, residuals, step, Newton steps, regulariser modulus, smallest area ratio)
        and ``x``, the (N, 3) positions after the step, N the nodes of ``model`` (the run's own
        tensor: copy it to keep it).

    Returns
    -------
    OptimizeResult with ``x`` (N, 3) tensor, ``success``, ``message``, ``n_outer``, ``nit``
    (Newton steps, all outer steps), ``nhvp``, ``ncg``, ``nproj_cg`` (:func:`newton_cg`), ``nfev``, ``ngev``, ``nprecond``
    (preconditioner builds), ``grad_max``
    (max|B^T grad W| at the end, nN), ``traction_residual`` (max_j |g_j| / a_j at the end,
    kPa for nN and um), ``gtol_abs`` (the tolerance of the rule in use: nN, or kPa with
    ``traction_tol``), ``grad_max_full`` (max|grad W| over all free DOFs), ``step_max``, ``volumes`` (C,), ``volume_rel_error`` (C,),
    ``breakdown`` (energy per term of W), ``quality`` (degeneracy report), ``history``,
    ``params`` (with final multipliers), ``options`` (resolved) and ``wall_time`` (s).
    """
    t0 = time.perf_counter()
    W: Energy = model.energy
    x0 = model.x0() if x0 is None else torch.as_tensor(x0, dtype=model.dtype, device=model.device)
    if x0.shape != (model.n_nodes, 3):
        raise ValueError(f"x0 must have shape ({model.n_nodes}, 3), got {tuple(x0.shape)}")
    if not torch.isfinite(x0).all():
        raise ValueError("x0 contains NaN or inf positions")
    if options.parametrisation == "full" and getattr(dofs, "radial", None) is not None:
        raise ValueError("a radially sliding rim (DofMap.radial) needs parametrisation='slaved': the full "
                         "parametrisation has axis-aligned coordinates only")
    params = dict(params)
    gamma_ref = options.gamma_ref or float(params["gamma"].abs().max())
    width = options.width or model.mono.width
    force_scale = options.force_scale or gamma_ref * width
    traction = options.traction_tol is not None
    gtol_abs = options.traction_tol if traction else options.gtol * force_scale
    xtol_abs = options.xtol * width
    resolved = replace(options, gamma_ref=gamma_ref, width=width, force_scale=force_scale)
    WR = Energy(list(W.terms) + [model.regulariser])
    reg_mu = options.reg_eta * gamma_ref
    x = x0.detach().clone()
    x_init = x.clone()
    counts = dict(nit=0, nhvp=0, ncg=0, nproj_cg=0, nfev=0, ngev=0, nprecond=0)
    history = []
    success, message = False, f"reached max_outer={options.max_outer} outer steps"
    newton_opts = options.newton
    if newton_opts.max_step is None:
        newton_opts = replace(newton_opts, max_step=0.5 * width)
    if newton_opts.precond_blocks == "auto":
        newton_opts = replace(newton_opts, precond_blocks=_block_kind(model, dofs))
    resolved = replace(resolved, newton=newton_opts)
    # "auto" products use the exact element blocks where the preconditioner is built from
    # them. A Gauss-Newton preconditioner does not need them, but the exact blocks (closed
    # forms for the triangle and tetrahedron terms) computed at every Newton step still make
    # cheaper products than double backward where the energy gives them all: a held tissue
    # takes 15-25 products per Newton step (docs/solver.md, "Design choices"). So does CG
    # without a preconditioner (tens of products per Newton step).
    hvp_mode = newton_opts.hvp_mode
    if hvp_mode == "auto" and (newton_opts.precond_blocks == "gauss-newton" or newton_opts.precond == "none"):
        hvp_mode = "element" if WR.hessian_from_elements else "reverse"

    def reduced(xc):
        if options.parametrisation == "full":
            return dofs
        return model.reduced_dofs(xc, dofs)

    def grad_W(xc, dk):
        """W and ``B^T grad W`` on the reduced DOFs, plus the max of the full free gradient."""
        xx = xc.detach().clone().requires_grad_(True)
        e = W(xx, params)
        (G,) = torch.autograd.grad(e, xx)
        full = float(dofs.gather(G).abs().max()) if dofs.n_free else 0.0
        return e.item(), dk.restrict(G.reshape(-1)), full

    def measures(gW, a):
        """(criterion measure, traction residual): max|g| or max|g|/a, and max|g|/a."""
        if not gW.numel():
            return 0.0, 0.0
        t = float((gW.abs() / a).max())
        return (t if traction else float(gW.abs().max())), t

    dk = reduced(x)
    _, gW, gfull = grad_W(x, dk)
    areas = dof_areas(model, x, dk)
    gmax, tres = measures(gW, areas)
    step = math.inf
    quality = model.quality(x, x_init, options.collapse_area, options.collapse_edge)
    k = 0
    warm = None  # (preconditioner, reference CG count, n_free) handed to the next inner solve
    for k in range(1, options.max_outer + 1):
        inner_gtol = max(0.5 * gtol_abs, options.inner_rtol * gmax)
        res = None
        for attempt in range(options.max_retries + 1):
            p = dict(params, X_ref=x, reg_mu=torch.tensor(reg_mu, dtype=x.dtype, device=x.device),
                     reg_lam=torch.tensor(reg_mu * options.reg_lam_ratio, dtype=x.dtype, device=x.device))
            obj = Objective(WR, p, dk, x, hvp_mode=hvp_mode)
            z0 = dk.gather(x)
            if options.method == "newton-cg":
                def pb(z, o, p=p):
                    return build_preconditioner(newton_opts.precond, WR, dk.scatter(z, x), p, dk,
                                                blocks=o.blocks, lowrank=o.lowrank,
                                                block_kind=newton_opts.precond_blocks)
                use = warm[:2] if (warm is not None and attempt == 0 and warm[2] == z0.numel()) else None
                res = newton_cg(obj, z0, inner_gtol, newton_opts, precond=use,
                                precond_builder=None if newton_opts.precond == "none" else pb,
                                gscale=areas if traction else None)
            else:   # scipy's measure is max|g|: the smallest area makes it at least as strict
                res = _scipy_inner(options.method, obj, z0,
                                   inner_gtol * (float(areas.min()) if traction else 1.0), newton_opts.max_iter)
            for c in counts:
                counts[c] += int(res.get(c, 0))
            if res.success:
                break
            log.info("outer %d: inner solve failed (%s); raising regulariser modulus to %.3g", k, res.message, 4 * reg_mu)
            reg_mu *= 4.0
        # a solve that still stalls with the stiffest regulariser keeps its point: it may
        # already be an equilibrium of W to the outer tolerance, else the run ends as stalled
        stalled = not res.success and res.get("status") == 4
        if not res.success and not stalled:
            message = f"inner solve failed at outer step {k} after {options.max_retries} retries: {res.message}"
            break
        x_new = dk.scatter(res.x, x).detach()
        step = float((x_new - x).abs().max())
        pc = res.get("precond")
        warm = (pc[0], pc[1], res.x.numel()) if (pc is not None and step <= options.precond_reuse_step * width) else None
        x = x_new
        if step < 0.1 * width:
            reg_mu = max(reg_mu * options.reg_shrink, options.reg_eta_min * gamma_ref)
        if "vol_multiplier" in params:
            with torch.no_grad():
                params["vol_multiplier"] = params["vol_multiplier"] + params["kappa"] * (model.volumes(x) - params["V0"])
        dk = reduced(x)
        fW, gW, gfull = grad_W(x, dk)
        areas = dof_areas(model, x, dk)
        gmax, tres = measures(gW, areas)
        quality = model.quality(x, x_init, options.collapse_area, options.collapse_edge)
        info = {"outer": k, "energy": fW, "grad_max": float(gW.abs().max()) if gW.numel() else 0.0,
                "traction_residual": tres, "grad_max_full": gfull, "step_max": step, "newton": int(res.nit),
                "reg_mu": reg_mu, "min_area_ratio": quality["min_area_ratio"]}
        history.append(info)
        log.debug("outer %3d: W=%.10g %s=%.3e step=%.3e newton=%d min area ratio=%.3g",
                  k, fW, "residual traction" if traction else "max|grad W|", gmax, step, res.nit,
                  quality["min_area_ratio"])
        if callback is not None:
            callback({**info, "x": x})
        if quality["collapsed"]:
            message = (f"mesh collapsed at outer step {k}: cells {quality['collapsed_cells']}, faces "
                       f"{quality['collapsed_faces']} ({', '.join(quality['collapsed_face_kinds'])}); "
                       f"min area ratio {quality['min_area_ratio']:.2e}, min edge ratio {quality['min_edge_ratio']:.2e}"
                       + _collapse_account(quality))
            break
        if not math.isfinite(fW) or not math.isfinite(gmax):
            message = f"non-finite energy or gradient at outer step {k}"
            break
        if gmax <= gtol_abs and step <= xtol_abs:
            success = True
            what = "residual traction" if traction else "max|grad W|"
            message = (f"converged in {k} outer steps: {what} = {gmax:.3e} <= {gtol_abs:.3e}, "
                       f"max step = {step:.3e} <= {xtol_abs:.3e}")
            break
        if stalled:   # the stalled point is kept (it may already meet the criteria above)
            message = (f"stalled at outer step {k}: {res.message}; the tolerance {gtol_abs:.3g}"
                       f"{' kPa' if traction else ' nN'} is below what this dtype resolves")
            break
    with torch.no_grad():
        V = model.volumes(x)
        verr = ((V - params["V0"]) / params["V0"]).abs()
    return OptimizeResult(
        x=x, success=success, status=0 if success else 1, message=message, n_outer=k, **counts,
        grad_max=float(gW.abs().max()) if gW.numel() else 0.0, grad_max_full=gfull, step_max=step,
        traction_residual=tres, gtol_abs=gtol_abs, xtol_abs=xtol_abs,
        volumes=V, volume_rel_error=verr, breakdown=W.breakdown(x, params), quality=quality,
        history=history, params=params, options=asdict(resolved), wall_time=time.perf_counter() - t0,
    )
